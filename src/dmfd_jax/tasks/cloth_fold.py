"""Cloth Fold (reference ``ClothFold``, reference_setup.md 3.2 and 5.2).

Object: a rectangular cloth of ``resolution x resolution`` particles whose physical size
follows the reference distribution: dimx, dimy ~ U{60..119} particles at 0.00625 m, i.e.
0.37-0.74 m per side, so each env has its own spacings (sx, sz) = ((dimx - 1), (dimy - 1)) x
0.00625 / (resolution - 1) (per-env rest lengths and self-collision radius in the Model).
It lies flat on the floor, centred, rotated about the vertical by U(-45, 45) deg, settled.
Two pickers (radius 0.05 m, reach 0.06125 m) start at (cx, 0.1, cz +- 0.1) around the midpoint
c of the grid corners 0 and nx (ny - 1) (the column-0 edge); bounds x in cx +- 0.65,
z in cz +- 0.35, y in [0.05, 0.45].

Reduced state (18): corners by grid index [0, nx (ny - 1), nx - 1, nx ny - 1] (12), pickers (6).
Fold groups: A = columns [0, nx // 2), B = the mirrored columns nx - 1 - c, paired element-wise.
Performance: p = -[mean ||a_i - b_i|| + 1.2 mean ||b_i - b_i(reset)||];
p_hat = (p - p0) / (0 - p0) with p0 = p at reset (0 there, 1 for a perfect fold).
Both terms are means, so p and p_hat do not depend on the particle count.

Expert (closed loop, by grid index): each picker grasps a column-0 corner from the sphere's
surface, carries it over a half circle about the fold line (the cloth's centre line) onto its
partner corner in column nx - 1, holds, releases and lifts away -- see :func:`fold_expert`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .. import sim
from ..sim import Model, SimState
from ..sim.defaults import cloth_config
from .base import Bank, Expert, Task, move_towards, to_numpy
from .spec import Vec3, field, non_negative, positive


@dataclasses.dataclass(frozen=True)
class ClothFoldObject:
    resolution: int = field("particles per side of the simulated grid (fixed; spacing varies per env)",
                            32, check=lambda v: 4 <= v <= 256, why="must be in 4..256")
    particles_min: int = field("reference particles per side, lowest (reference 60)", 60, **positive)
    particles_max: int = field("reference particles per side, highest (reference 119)", 119, **positive)
    reference_spacing: float = field("reference particle spacing (m)", 0.00625, **positive)
    rotation_deg: float = field("rotation about the vertical ~ U(-r, r) (deg)", 45.0,
                                check=lambda v: 0 <= v <= 180, why="must be in [0, 180]")
    contact_radius: float = field("particle collision distance (m)", 0.005, **positive)
    stiffness: Vec3 = field("PBD stiffness (stretch, shear, bend) (reference 0.8, 0.9, 1.0)", sim.REFERENCE_STIFFNESS)
    fixation_weight: float = field("weight of the fixation term (reference 1.2)", 1.2, **non_negative)
    settle_steps: int = field("simulator steps to settle each initial state", 16, **positive)
    iterations: int = field("Jacobi passes per substep; 0: sim.defaults.cloth_config's choice", 0,
                            **non_negative)

    def validate(self):
        if self.particles_min > self.particles_max:
            return "particles_min", f"must be <= particles_max ({self.particles_max}), got {self.particles_min}"
        if not all(0.0 <= k <= 1.0 for k in self.stiffness):
            return "stiffness", f"each must be in [0, 1], got {self.stiffness}"
        return None


# ------------------------------------------------------------------------------------------
# The fold-arc expert, shared with the diagonal tasks
# ------------------------------------------------------------------------------------------

APPROACH, DESCEND, GRASP, FOLD, HOLD, RELEASE = range(6)


@struct.dataclass
class FoldExpertState:
    """phase: [E] int32 (APPROACH, DESCEND, GRASP, FOLD, HOLD, RELEASE)
    k:        [E] int32 env steps spent in the phase
    start:    [E, P, 3] picker centres where the fold arc starts (m)
    end:      [E, P, 3] picker centres where it ends (m)
    steps:    [E] int32 env steps of the arc
    """

    phase: jnp.ndarray
    k: jnp.ndarray
    start: jnp.ndarray
    end: jnp.ndarray
    steps: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class FoldPlan:
    """Knobs of :func:`fold_expert` (m, env steps)."""

    hover: float = 0.1           # flight height to above the grasp points
    speed: float = 0.03          # arc speed of the carried point (m per env step)
    min_steps: int = 8           # the shortest arc
    lift: float = 0.0            # extra arc height over the half circle (m)
    hold_steps: int = 2          # steps holding still at the end of the arc
    rise: float = 0.5            # normalised upward speed after release
    tol: float = 2e-3            # position tolerance of the approach phases (m)
    grasp_tol: float = 0.0       # grasp once this close to the grasp point (m); 0: ``tol``
    press: float = 0.0           # descend this far below the grasp point with the flag up (m); 0: flag at GRASP
    grasp_steps: int = 1         # env steps holding still with the flag up before the fold starts
    zone: float = 0.0            # flag up wherever every picker is this close (3-D) to its grasp point, any phase
                                 # before the fold; a grasp made there starts it (m); 0: off


def arc_point(start, end, u, y_max, lift=0.0):
    """Point [E, P, 3] at progress u [E] in [0, 1] of a half circle from ``start`` to ``end`` about
    their midpoint's horizontal axis (the fold line), heights capped at ``y_max`` (m): the carried
    part of the cloth is never pulled taut. ``u`` is eased so the arc starts and stops gently."""
    theta = jnp.pi * (0.5 - 0.5 * jnp.cos(jnp.pi * u))[:, None, None]
    mid = 0.5 * (start + end)
    half = 0.5 * (start - end)
    radius = jnp.linalg.norm(half[..., [0, 2]], axis=-1, keepdims=True)
    pos = mid + jnp.cos(theta) * half
    top = jnp.maximum(start[..., 1:2], end[..., 1:2])
    height = jnp.minimum(radius + lift, jnp.maximum(y_max - top, 0.0))
    return pos.at[..., 1:2].add(jnp.sin(theta) * height)


def fold_expert(env, grasp_fn, target_fn, plan: FoldPlan = FoldPlan()) -> Expert:
    """A closed-loop fold: fly over the grasp points, descend, grasp, carry the grasped
    particles over a half circle to the targets, hold, release and rise.

    ``grasp_fn(env_state) -> [E, P, 3]``: picker centres from which each picker grasps its
    particle (the particle must be the nearest within reach). ``target_fn(env_state) -> [E, P, 3]``:
    picker centres at the end of the fold (clipped to the picker bounds here).
    """
    cfg = env.task.sim_config
    e = env.num_envs
    p = env.task.num_pickers

    def init(env_state, params):
        z = jnp.zeros((e, p, 3), jnp.float32)
        return FoldExpertState(phase=jnp.zeros((e,), jnp.int32), k=jnp.zeros((e,), jnp.int32),
                               start=z, end=z, steps=jnp.ones((e,), jnp.int32))

    def act(key, es: FoldExpertState, env_state, params):
        s, model = env_state.sim, env_state.model
        pk = s.picker_q
        low, high = model.picker_low[:, None], model.picker_high[:, None]
        grasp = jnp.clip(grasp_fn(env_state), low, high)
        over = grasp.at[..., 1].set(jnp.maximum(grasp[..., 1], plan.hover))
        # ``press``: the descent ends below the grasp point with the flag up. The simulator tries the grasp at
        # every simulator step while the flag is up, so a picker a few millimetres too high still grasps on
        # the way down; a flag raised only at the grasp point needs the height right to the reach's margin.
        grasp = jnp.clip(grasp.at[..., 1].add(-plan.press), low, high)
        # PHASE TRANSITIONS (evaluated on the current state)
        phase, k = es.phase, es.k
        xz_ok = jnp.all(jnp.linalg.norm((over - pk)[..., [0, 2]], axis=-1) < plan.tol, axis=-1)
        at_grasp = jnp.all(jnp.linalg.norm(grasp - pk, axis=-1) < (plan.grasp_tol or plan.tol), axis=-1)
        if plan.press > 0:  # the descent ends at the pressed height, whatever the horizontal tolerance
            at_grasp = at_grasp & jnp.all(jnp.abs((grasp - pk)[..., 1]) < 0.25 * plan.press, axis=-1)
        nxt = jnp.where((phase == APPROACH) & xz_ok, DESCEND, phase)
        nxt = jnp.where((nxt == DESCEND) & at_grasp, GRASP, nxt)
        # ``zone``: with DART noise the flight passes near the grasp point with the flag down, where the first held
        # steps of the arc are (the eased arc barely lifts): in a 32 x 32 image such states look alike and a
        # policy let go after grasping (experiments/flag_alias_report.py). With a zone, every state within it is
        # labelled flag up, and a particle grasped anywhere in it (the nearest within reach) moves on to GRASP, so
        # the fold starts from wherever the grasp was made.
        in_zone = jnp.zeros((e,), bool)
        if plan.zone > 0:
            pre_fold = (nxt == APPROACH) | (nxt == DESCEND)
            in_zone = pre_fold & jnp.all(jnp.linalg.norm(grasp - pk, axis=-1) < plan.zone, axis=-1)
            nxt = jnp.where(pre_fold & jnp.all(s.held >= 0, axis=-1), GRASP, nxt)
        # ``grasp_steps``: still steps with the flag up between the descent and the arc's first rise; with one,
        # an imitator that blends the grasp step into its neighbours lifts before its flag is up
        start_fold = (phase == GRASP) & (k >= plan.grasp_steps)
        end = jnp.clip(target_fn(env_state), low, high)
        arc_len = jnp.pi * jnp.max(jnp.linalg.norm((end - pk)[..., [0, 2]], axis=-1), axis=-1) / 2
        steps = jnp.maximum(plan.min_steps, jnp.ceil(arc_len / plan.speed)).astype(jnp.int32)
        start = jnp.where(start_fold[:, None, None], pk, es.start)
        end = jnp.where(start_fold[:, None, None], end, es.end)
        steps = jnp.where(start_fold, steps, es.steps)
        nxt = jnp.where(start_fold, FOLD, nxt)
        nxt = jnp.where((phase == FOLD) & (k >= steps), HOLD, nxt)
        nxt = jnp.where((phase == HOLD) & (k >= plan.hold_steps), RELEASE, nxt)
        k = jnp.where(nxt == phase, k, 0)
        # ACTIONS
        wp = arc_point(start, end, jnp.minimum(k + 1, steps) / steps, model.picker_high[:, None, 1:2], plan.lift)
        target = pk
        target = jnp.where((nxt == APPROACH)[:, None, None], over, target)
        target = jnp.where((nxt == DESCEND)[:, None, None], grasp, target)
        target = jnp.where((nxt == FOLD)[:, None, None], wp, target)
        move = move_towards(target, pk, cfg)
        move = jnp.where((nxt == RELEASE)[:, None, None], jnp.asarray([0.0, plan.rise, 0.0]), move)
        hold = (nxt == GRASP) | (nxt == FOLD) | (nxt == HOLD) | ((nxt == DESCEND) & (plan.press > 0)) | in_zone
        pick = jnp.broadcast_to(jnp.where(hold, 1.0, -1.0)[:, None, None], (e, p, 1))
        return (es.replace(phase=nxt, k=k + 1, start=start, end=end, steps=steps),
                jnp.concatenate([move, pick], -1).reshape(e, 4 * p))

    return Expert(init=init, act=act, plan=plan)


@dataclasses.dataclass(frozen=True)
class ClothFoldPlan(FoldPlan):
    """Cloth Fold expert knobs (see :func:`fold_expert`)."""

    crease: float = 3.0      # end short of the partner corner by this many grid spacings
    drop_gap: float = 1.0    # end height over the partner corner, x self-collision radius
    out: float = 0.02        # grasp from this far outside the edge (m), see ClothFold.expert
    margin: float = 0.01     # a partner this close to the pickers' z bound counts as out of reach (m)
    lift: float = 0.05


# The pickers fly in at grasp height (the spheres just clear the cloth, where every particle within ~2.6 cm
# horizontally is in reach) and grasp from straight above the corners once within 1.5 cm: an imitating policy
# a centimetre off still grasps when it raises the flag. The first plan grasped from 2 cm outside the edge
# after a 2 mm approach, a bottleneck its imitators could not hit. (``press``, the pinned diagonal expert's
# pressing grasp, is not used here: with it the CPU budget's policies learned worse,
# experiments/results/learning_cpu_press_cloth_fold.json.) The flags rise on still pickers that stay still for
# three steps before the arc lifts them: with one, the imitators' lift began a step early, before their flags
# were up, and a picker a few millimetres high never grasped (experiments/results/
# learning_cpu_grasp_hold_cloth_fold.json: 3 steps beat 1 and 5).
CLOTH_FOLD_PLAN = ClothFoldPlan(out=0.0, hover=0.062, tol=0.01, grasp_tol=0.015, grasp_steps=3)


# ------------------------------------------------------------------------------------------
# The task
# ------------------------------------------------------------------------------------------


def take(q, idx):
    """Per-env particles: q [E, N, 3], idx [E, K] -> [E, K, 3]."""
    return jnp.take_along_axis(q, idx[..., None], axis=1)


def grid_corners(nx: int, ny: int) -> np.ndarray:
    """Corner indices [0, nx (ny - 1), nx - 1, nx ny - 1] (the reference's key points)."""
    return np.asarray([0, nx * (ny - 1), nx - 1, nx * ny - 1], np.int32)


@dataclasses.dataclass(frozen=True)
class ClothFold(Task):
    Object = ClothFoldObject
    kind = "cloth_fold"

    @property
    def nx(self) -> int:
        return self.spec.object.resolution

    @property
    def ny(self) -> int:
        return self.spec.object.resolution

    @property
    def state_dim(self) -> int:
        return 12 + 3 * self.num_pickers

    @property
    def sim_config(self):
        o = self.spec.object
        return cloth_config(o.resolution, iterations=o.iterations or None)

    def groups(self) -> tuple[np.ndarray, np.ndarray]:
        """Particle indices of fold groups A (columns < nx // 2) and B (mirrored), paired."""
        grid = np.arange(self.nx * self.ny).reshape(self.ny, self.nx)
        half = self.nx // 2
        return grid[:, :half].reshape(-1), np.flip(grid, axis=1)[:, :half].reshape(-1)

    def model(self, sx, sz, low, high) -> Model:
        o, p = self.spec.object, self.spec.pickers
        return sim.cloth_model(len(sx), self.nx, self.ny, spacing_x=sx, spacing_z=sz, stiffness=o.stiffness,
                               contact_radius=o.contact_radius, picker_radius=p.radius,
                               pick_distance=p.pick_distance, picker_low=low, picker_high=high)

    # -- bank -------------------------------------------------------------------------------
    def generate_bank(self, size: int, seed: int, backend: str = "warp", chunk: int = 256) -> Bank:
        banks = [self._generate(min(chunk, size - i), seed + i, backend) for i in range(0, size, chunk)]
        return jax.tree.map(lambda *x: jnp.concatenate(x, 0), *banks)

    def sample_sizes(self, rng, e: int):
        """Per-env spacings (sx, sz) (m) and rotations (rad) of the reference distribution."""
        o = self.spec.object
        dims = rng.integers(o.particles_min, o.particles_max + 1, (e, 2))
        side = (dims - 1) * o.reference_spacing
        s = side / (self.nx - 1)
        theta = rng.uniform(-math.radians(o.rotation_deg), math.radians(o.rotation_deg), e)
        return s[:, 0].astype(np.float32), s[:, 1].astype(np.float32), theta

    def _generate(self, e: int, seed: int, backend: str) -> Bank:
        o = self.spec.object
        rng = np.random.default_rng(seed)
        sx, sz, theta = self.sample_sizes(rng, e)
        q = sim.flat_grid_positions(self.nx, self.ny, sx, sz, height=o.contact_radius)
        c, s_ = np.cos(theta)[:, None], np.sin(theta)[:, None]
        x, z = q[..., 0].copy(), q[..., 2].copy()
        q[..., 0], q[..., 2] = c * x - s_ * z, s_ * x + c * z
        idle = np.tile(np.array([[[0.0, 3.0, 0.0]]], np.float32), (e, self.num_pickers, 1))
        far = np.full((e, 3), 5.0, np.float32)
        gen = self.model(sx, sz, -far, far)
        state = sim.make_state(q, idle)
        settle = dataclasses.replace(self.sim_config, steps_per_action=o.settle_steps)
        state = sim.step_jit(gen, state, sim.Control(jnp.zeros((e, self.num_pickers, 4))), settle, backend)
        q = np.asarray(state.particle_q).copy()
        q[..., [0, 2]] -= q[..., [0, 2]].mean(axis=1, keepdims=True)
        edge = grid_corners(self.nx, self.ny)[:2]
        center = q[:, edge].mean(axis=1)
        pickers, low, high = self.picker_layout(center)
        return to_numpy(Bank(sim=sim.make_state(q, pickers), model=self.model(sx, sz, low, high)))

    # -- observation, performance, scene ----------------------------------------------------
    def reduced_state(self, s: SimState) -> jnp.ndarray:
        e = s.particle_q.shape[0]
        corners = s.particle_q[:, grid_corners(self.nx, self.ny)]
        return jnp.concatenate([corners.reshape(e, -1), s.picker_q.reshape(e, -1)], -1)

    def performance(self, s: SimState, q0) -> jnp.ndarray:
        a, b = self.groups()
        q = s.particle_q
        pair = jnp.mean(jnp.linalg.norm(q[:, a] - q[:, b], axis=-1), axis=-1)
        fix = jnp.mean(jnp.linalg.norm(q[:, b] - q0[:, b], axis=-1), axis=-1)
        return -(pair + self.spec.object.fixation_weight * fix)

    def scene(self, s: SimState, model: Model):
        from .. import render

        return render.make_scene(s.particle_q, self.nx, self.ny, picker_q=s.picker_q,
                                 picker_radius=self.spec.pickers.radius)

    # -- expert -------------------------------------------------------------------------------
    def expert(self, env, plan: ClothFoldPlan = CLOTH_FOLD_PLAN) -> Expert:
        nx, ny = self.nx, self.ny
        up = self.spec.pickers.radius + self.spec.object.contact_radius + 0.002
        half = ny // 2

        def rows(env_state):
            """[E, 2] grid row grasped by each picker (fixed per episode: computed from q0).

            Picker 0 starts on the +z side of the edge midpoint (reference layout), so it takes
            the column-0 corner with the larger z. A strongly rotated cloth puts a partner corner
            outside the pickers' z range (the reference's bounds are c +- 0.35 m); then the
            picker takes the row nearest to its corner whose partner is in reach."""
            q0 = env_state.q0.reshape(-1, ny, nx, 3)
            low, high = env_state.model.picker_low, env_state.model.picker_high
            zt = q0[:, :, nx - 1, 2]                                  # partner column at reset
            miss = jnp.maximum(jnp.maximum(low[:, 2:3] + plan.margin - zt, zt - high[:, 2:3] + plan.margin), 0.0)

            def first_best(order):  # the first row in ``order`` that misses least (0: in reach)
                m = miss[:, order]
                return order[jnp.argmax(m <= m.min(axis=1, keepdims=True) + 1e-6, axis=1)]

            r_top = first_best(jnp.arange(ny - 1, half - 1, -1))     # rows ny - 1 ... ny // 2
            r_bottom = first_best(jnp.arange(0, ny - half))           # rows 0 ... ny - half - 1
            top_first = q0[:, ny - 1, 0, 2] >= q0[:, 0, 0, 2]
            return jnp.where(top_first[:, None], jnp.stack([r_top, r_bottom], 1),
                             jnp.stack([r_bottom, r_top], 1))

        def outward(env_state):
            """[E, 1, 3] unit vector from column 1 to column 0 in xz at reset (away from the cloth)."""
            q0 = env_state.q0.reshape(-1, ny, nx, 3)
            d = (q0[:, :, 0] - q0[:, :, 1]).mean(axis=1).at[:, 1].set(0.0)
            return (d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-9))[:, None]

        def offset(env_state):
            # picker - particle at the grasp: above and ``plan.out`` outside the edge, so the picker trails
            # the particle and reaches ``plan.out`` further at the end of the fold (CLOTH_FOLD_PLAN: 0)
            return plan.out * outward(env_state) + jnp.asarray([0.0, 1.0, 0.0]) * jnp.sqrt(up**2 - plan.out**2)

        def grasp_fn(env_state):
            q = env_state.sim.particle_q
            return take(q, rows(env_state) * nx) + offset(env_state)

        def target_fn(env_state):
            q = env_state.sim.particle_q
            r = rows(env_state)
            t, src = take(q, r * nx + nx - 1), take(q, r * nx)
            # short of the partner by the cloth the crease takes up: the bend springs (i, i + 2)
            # keep a fold's crease a loop about 2 spacings across, so it consumes ~pi spacings;
            # putting the corner on its partner anyway pulls the lower layer into the crease and
            # leaves the top layer that far past its partners
            span = (t - src).at[..., 1].set(0.0)
            unit = span / jnp.maximum(jnp.linalg.norm(span, axis=-1, keepdims=True), 1e-6)
            t = t - plan.crease * env_state.model.rest[:, None, 0:1] * unit
            gap = plan.drop_gap * env_state.model.self_radius[:, None, None]  # top layer ~1 radius up
            return t + offset(env_state) + jnp.asarray([0.0, 1.0, 0.0]) * gap

        return fold_expert(env, grasp_fn, target_fn, plan)
