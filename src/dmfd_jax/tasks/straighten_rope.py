"""Straighten Rope (reference ``RopeFlatten``, reference_setup.md 3.1 and 5.1).

Object: a 41-particle, 0.5 m rope (spacing 0.0125 m, 7.5 % slack in every spring), inverse
mass 2. Two pickers (radius 0.02 m, grasp reach 0.05 m), start (cx, 0.1, cz +- 0.04) around the
rope's bounding-box centre, bounds re-centred there: x, z in c +- 0.33, y in [0.02, 0.28].

Reset distribution (the bank): the straight rope with ``drops`` random pick-and-drops (a random
particle is lifted by d = (U[-1,1], U[0,2], U[-1,1]) x 0.005 m per simulator step for 60 steps,
released, 100 steps to fall), then 500 settle steps and centring (xz mean 0).

Reduced state (36): 10 keypoints [0, 4, 8, ..., 32, 40] (30) and both picker centres (6).
Performance: p = -| ||x_0 - x_40|| - L |; p_hat = 1 - |d_end - L| / L (absolute, not relative to
s0; the rope's slack lets d_end exceed L, which lowers p_hat again).

Expert (closed loop, improves on the reference's; Markov in the reduced state, see
``StraightenRope.expert``): each picker comes down over its end particle along a funnel, grasps it
from the sphere's surface, then both pull the ends apart along their joining line until
``d_end = L``, with a little lift so the rope does not drag over itself.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .. import sim
from ..sim import Model, SimState
from .base import Bank, Expert, Task, move_towards, stack_models, to_numpy
from .spec import field, positive


@dataclasses.dataclass(frozen=True)
class RopeObject:
    num_particles: int = field("particles (reference 41)", 41, check=lambda v: v >= 10, why="must be >= 10")
    length: float = field("rope length L (m)", 0.5, **positive)
    slack: float = field("spring rest-length slack (reference give 0.075)", 0.075,
                         check=lambda v: 0 <= v < 0.5, why="must be in [0, 0.5)")
    inv_mass: float = field("per-particle inverse mass (reference 2)", 2.0, **positive)
    contact_radius: float = field("particle collision distance (m)", 0.001, **positive)
    drops: int = field("random pick-and-drops per initial state (reference 4)", 4,
                       check=lambda v: v >= 0, why="must be >= 0")
    drop_scale: float = field("lift displacement per simulator step, x U-box (m)", 0.005, **positive)
    drop_steps: int = field("simulator steps of each lift (reference 60)", 60, **positive)
    fall_steps: int = field("simulator steps after each release (reference <= 100)", 100, **positive)
    settle_steps: int = field("simulator steps of the final settle (reference <= 500)", 500, **positive)


def keypoint_indices(n: int) -> np.ndarray:
    """SoftGym's ``_get_key_point_idx``: 0, 8 multiples of (n - 2) // 8, and n - 1."""
    interval = (n - 2) // 8
    return np.asarray([0] + [i * interval for i in range(1, 9)] + [n - 1], np.int32)


@dataclasses.dataclass(frozen=True)
class StraightenRope(Task):
    Object = RopeObject
    kind = "straighten_rope"

    @property
    def nx(self) -> int:
        return self.spec.object.num_particles

    @property
    def ny(self) -> int:
        return 1

    @property
    def state_dim(self) -> int:
        return 3 * len(keypoint_indices(self.nx)) + 3 * self.num_pickers

    @property
    def sim_config(self):
        return sim.ROPE_CONFIG

    def model(self, num_envs: int, low=None, high=None) -> Model:
        o, p = self.spec.object, self.spec.pickers
        kw = {} if low is None else {"picker_low": low, "picker_high": high}
        return sim.rope_model(num_envs, o.num_particles, o.length, o.slack, contact_radius=o.contact_radius,
                              picker_radius=p.radius, pick_distance=p.pick_distance, **kw)

    # -- bank -------------------------------------------------------------------------------
    def generate_bank(self, size: int, seed: int, backend: str = "warp", chunk: int = 1024) -> Bank:
        banks = [self._generate(min(chunk, size - i), seed + i, backend) for i in range(0, size, chunk)]
        return jax.tree.map(lambda *x: jnp.concatenate(x, 0), *banks)

    def _generate(self, e: int, seed: int, backend: str) -> Bank:
        o = self.spec.object
        rng = np.random.default_rng(seed)
        n = o.num_particles
        cfg = sim.ROPE_CONFIG
        # a generator model: pickers free to go anywhere (they only carry one particle)
        gen = self.model(e, low=(-5.0, 0.0, -5.0), high=(5.0, 5.0, 5.0))
        q = np.zeros((e, n, 3), np.float32)
        q[..., 0] = np.linspace(-0.5 * o.length, 0.5 * o.length, n)
        q[..., 1] = o.contact_radius
        far = np.tile(np.array([[[0.0, 4.0, 0.0]]], np.float32), (e, 1, 1))
        s = sim.make_state(q, far, inv_mass=o.inv_mass)
        lift_cfg = dataclasses.replace(cfg, steps_per_action=o.drop_steps)
        wait_cfg = dataclasses.replace(cfg, steps_per_action=o.fall_steps)
        settle_cfg = dataclasses.replace(cfg, steps_per_action=o.settle_steps)
        step = jax.jit(sim.step, static_argnames=("cfg", "backend"))
        zero = jnp.zeros((e, 1, 4), jnp.float32)
        above = gen.picker_radius[0] + gen.contact_radius[0] + 1e-3
        for _ in range(o.drops):
            j = rng.integers(0, n, e)
            qn = np.asarray(s.particle_q)
            # the picker sits on top of the particle so that particle is the nearest one
            pk = qn[np.arange(e), j][:, None, :] + np.array([0.0, float(above), 0.0], np.float32)
            s = s.replace(picker_q=jnp.asarray(pk), held=jnp.full((e, 1), -1, jnp.int32))
            d = np.stack([rng.uniform(-1, 1, e), rng.uniform(0, 2, e), rng.uniform(-1, 1, e)], -1)
            a = np.concatenate([d * (o.drop_scale / cfg.picker_speed), np.ones((e, 1))], -1)
            s = step(gen, s, sim.Control(jnp.asarray(a[:, None, :], jnp.float32)), cfg=lift_cfg, backend=backend)
            # release (pick flag off) with the picker moved out of the way: the particle falls
            s = s.replace(picker_q=jnp.asarray(far))
            s = step(gen, s, sim.Control(zero.at[..., 3].set(-1.0)), cfg=wait_cfg, backend=backend)
        s = step(gen, s, sim.Control(zero), cfg=settle_cfg, backend=backend)
        q = np.asarray(s.particle_q).copy()
        q[..., [0, 2]] -= q[..., [0, 2]].mean(axis=1, keepdims=True)
        center = 0.5 * (q.min(axis=1) + q.max(axis=1))
        pickers, low, high = self.picker_layout(center)
        model = self.model(e, low=low, high=high)
        state = sim.make_state(q, pickers, inv_mass=o.inv_mass)
        return to_numpy(Bank(sim=state, model=stack_models([model])))

    # -- observation, performance, scene ----------------------------------------------------
    def reduced_state(self, s: SimState) -> jnp.ndarray:
        e = s.particle_q.shape[0]
        kp = s.particle_q[:, keypoint_indices(self.nx)]
        return jnp.concatenate([kp.reshape(e, -1), s.picker_q.reshape(e, -1)], -1)

    def end_distance(self, s: SimState) -> jnp.ndarray:
        return jnp.linalg.norm(s.particle_q[:, 0] - s.particle_q[:, -1], axis=-1)

    def performance(self, s: SimState, q0) -> jnp.ndarray:
        return -jnp.abs(self.end_distance(s) - self.spec.object.length)

    def normalized(self, p, p0):
        """Absolute, as the reference: (p - reward_min) / reward_range = 1 + p / L."""
        del p0
        return 1.0 + p / self.spec.object.length

    def scene(self, s: SimState, model: Model):
        from .. import render

        return render.make_scene(s.particle_q, self.nx, 1, picker_q=s.picker_q,
                                 picker_radius=self.spec.pickers.radius)

    # -- expert -------------------------------------------------------------------------------
    def expert(self, env) -> Expert:
        """Markov in the reduced state: the action is a function of the end particles' and the pickers'
        positions alone (the held particle it reads is visible there too: a held end rides ``grasp_h``
        below its picker), so behaviour cloning on its demos fits one function of the observation
        instead of a phase machine's hidden switches, and it steers back from any state a policy's
        errors lead to (a picker on the wrong particle lets go and comes back to its end).

        * APPROACH: each picker flies to a point over its end whose height above the grasp point grows
          with the horizontal distance (a funnel, ``funnel`` m per m, capped at the start height): the
          move is continuous in the positions, and a picker comes down only once it is over its end,
          so a grasp flag raised early still takes the end or a neighbour.
        * GRASP: the flag is on where the picker is within ``grasp_tol`` of the grasp point on the
          end's sphere surface, and while it holds its end (the same condition: the end moves with it).
        * PULL: once both hold their ends, both move apart along the ends' joining line until
          ``d_end = L``, with a little lift so the rope does not drag over itself; then hold still."""
        cfg = self.sim_config
        length = self.spec.object.length
        p = self.spec.pickers
        ends = jnp.asarray([0, self.nx - 1])
        grasp_h = p.radius + self.spec.object.contact_radius + 0.002  # on the sphere's surface
        hover = p.start_height
        lift = 0.03  # carry height of the ends while pulling
        funnel = 1.0  # approach height above the grasp point per metre of horizontal distance
        grasp_tol = 4e-3  # picker-to-grasp-point distance at which the flag goes on

        def init(env_state, params):
            return ()

        def act(key, es, env_state, params):
            s = env_state.sim
            pk = s.picker_q                                     # [E, 2, 3]
            end = s.particle_q[:, ends]                         # [E, 2, 3]
            touch = end.at[..., 1].add(grasp_h)
            xz_err = jnp.linalg.norm((touch - pk)[..., [0, 2]], axis=-1)
            height = jnp.minimum(funnel * xz_err, jnp.maximum(hover - touch[..., 1], 0.0))
            approach = touch.at[..., 1].add(height)
            holding = s.held == ends[None]
            grasp = holding | (jnp.linalg.norm(touch - pk, axis=-1) < grasp_tol)
            # PULL: both ends apart along their joining line until d_end = L
            d = end[:, 0] - end[:, 1]
            dist = jnp.linalg.norm(d[:, [0, 2]], axis=-1, keepdims=True)
            u = d.at[:, 1].set(0.0) / jnp.maximum(dist, 1e-6)
            gap = (length - self.end_distance(s))[:, None]
            both = jnp.all(holding, axis=-1, keepdims=True)
            out = jnp.where(both, 0.5 * gap, 0.0)               # each end covers half the gap
            target_pull = pk + jnp.stack([u * out, -u * out], 1)
            target_pull = target_pull.at[..., 1].set(self.spec.object.contact_radius + grasp_h + lift)
            target = jnp.where(grasp[..., None], target_pull, approach)
            move = move_towards(target, pk, cfg)
            pick = jnp.where(grasp, 1.0, -1.0)[..., None]
            return es, jnp.concatenate([move, pick], -1).reshape(env.num_envs, -1)

        return Expert(init=init, act=act)
