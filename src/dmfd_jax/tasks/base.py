"""The batched task environment shared by the four DMfD tasks (the :mod:`dmfd_jax.env` contract).

A :class:`Task` (one file per task) supplies the behaviour: its object and reset
distribution (``generate_bank``), reduced state, performance p(s) and its normalisation,
scene for rendering, and expert. :class:`TaskEnv` turns it into the batched, pure, jit-able
environment:

* **reset** indexes a bank of pre-settled initial states (``params.bank``, generated once with
  the simulator and cached on disk, see :mod:`.bank`), so a reset costs a gather.
* **step** runs one env step of the simulator (8 simulator steps), then computes the reduced
  state, p(s), p_hat and the reward ``reward_scale x (p(s') + IR)``; ``truncated`` is set when
  the time counter reaches the horizon; ``terminated`` is never set (no failure states).
* **reset_where** replaces the environments whose episode ended by a bank reset or, where
  ``rsi_mask`` is set, by reference-state initialisation (RSI) from the expert demos in
  ``params.demos`` -- both inside one jitted call.

RSI restores a stored expert simulator state exactly: particle positions and velocities,
inverse masses, picker positions and the held particle of each picker, with the time counter
at the demo step k (the episode then lasts ``horizon - k`` steps). Two reference bugs are not
reproduced (reference_setup.md section 6): a particle the expert held is *not* left frozen
(the simulator marks a grasp by the ``held`` index, not by zeroing the particle's mass, so
releasing it restores its mass), and the diagonal tasks' states are *not* flattened onto the
table. The fixation term and the p_hat baseline of an RSI episode are those of the demo
episode's own reset state (step 0), so p_hat stays comparable to normal episodes.

The imitation reward (IR) of an RSI episode is ``1 / (1 + exp(||o_ref - o||))`` with ``o``
the reduced state after the agent's action at step t and ``o_ref`` the demo's reduced state
at index ``t + spec.ir_offset`` (1: the same time; 0: the reference code's one-step lag).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .. import sim
from ..sim import Model, SimConfig, SimState
from ..sim.defaults import with_kernel
from ..types import Observation, TimeStep
from .spec import PickerSpec, TaskSpec, to_dict

OBS_MODES = ("state", "image")
INFO_KEYS = ("performance", "normalized_performance", "imitation_reward", "is_rsi")


# ------------------------------------------------------------------------------------------
# Pytrees: bank, demos, params, env state
# ------------------------------------------------------------------------------------------


@struct.dataclass
class Bank:
    """B pre-settled initial states and the per-state static data (Cloth Fold's cloths differ
    in size, so rest lengths and picker bounds are per state).

    sim:   SimState with leading axis [B] (at rest, nothing held)
    model: Model with leading axis [B]
    """

    sim: SimState
    model: Model

    @property
    def size(self) -> int:
        return int(self.sim.particle_q.shape[0])


@struct.dataclass
class Demos:
    """Expert states for RSI and the reference observations of the imitation reward.

    particle_q:  [J, T, N, 3] positions before the action of step k (m)
    particle_qd: [J, T, N, 3] velocities (m/s)
    inv_mass:    [J, N] inverse masses (constant within an episode: grasps do not change them)
    picker_q:    [J, T, P, 3] picker centres (m)
    held:        [J, T, P] int32 held particle per picker (-1 none)
    model:       Model with leading axis [J] (the episode's static data)
    obs:         [J, T+1, D] reduced-state observations o_0 .. o_T
    """

    particle_q: jnp.ndarray
    particle_qd: jnp.ndarray
    inv_mass: jnp.ndarray
    picker_q: jnp.ndarray
    held: jnp.ndarray
    model: Model
    obs: jnp.ndarray

    @property
    def num_episodes(self) -> int:
        return int(self.particle_q.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.particle_q.shape[1])


@struct.dataclass
class EnvParams:
    """Everything an env call reads besides its state; one compiled function serves all variants.

    bank:         initial-state bank
    demos:        RSI references (None until demos are attached, see dmfd_jax.data.demos.with_demos)
    reward_scale: [] float32 (reference 50)
    rsi_prob:     [] float32 RSI probability for this observation mode (0.2 state / 0.3 image);
                  the trainer draws ``rsi_mask = bernoulli(key, rsi_prob, [E])``
    """

    bank: Bank
    demos: Any
    reward_scale: jnp.ndarray
    rsi_prob: jnp.ndarray


@struct.dataclass
class EnvState:
    """sim:   simulator state [E, ...]
    model:    per-env static simulator data [E, ...]
    t:        [E] int32 env steps taken (an RSI episode starts at the demo step k)
    q0:       [E, N, 3] particle positions at the episode's reset (m): Cloth Fold's fixation term
    p0:       [E] performance at the episode's reset: the p_hat baseline of the cloth tasks
    demo:     [E] int32 demo episode of an RSI episode (imitation reward on), -1 otherwise
    """

    sim: SimState
    model: Model
    t: jnp.ndarray
    q0: jnp.ndarray
    p0: jnp.ndarray
    demo: jnp.ndarray


class Expert(NamedTuple):
    """A batched, jit-able expert as a pair of pure functions (optax style).

    init(env_state, params) -> expert_state
    act(key, expert_state, env_state, params) -> (expert_state, action [E, A] in [-1, 1])
    plan: the frozen dataclass of knobs it was built with, if it has one (a demo set's manifest records it,
          so a set made by another plan of the same task says so)
    """

    init: Any
    act: Any
    plan: Any = None


# ------------------------------------------------------------------------------------------
# Helpers shared by the tasks
# ------------------------------------------------------------------------------------------


def tree_take(tree, idx):
    """Rows ``idx`` of every leaf (leading axis)."""
    return jax.tree.map(lambda x: x[idx], tree)


def tree_where(mask, a, b):
    """Per-env select between two pytrees of the same structure (mask [E])."""

    def sel(x, y):
        m = mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
        return jnp.where(m, x, y)

    return jax.tree.map(sel, a, b)


def picker_bounds(p: PickerSpec, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference's picker-centre bounds [E, 3]: the box ``low..high`` re-centred in x and z
    on the picker start centre [E, 3] (``offset = center - (high + low) / 2``), then shrunk by
    the sphere radius."""
    low = np.asarray(p.low, np.float64)
    high = np.asarray(p.high, np.float64)
    c = np.asarray(center, np.float64)
    off = c - 0.5 * (high + low)
    off[..., 1] = 0.0
    return ((low + off + p.radius).astype(np.float32), (high + off - p.radius).astype(np.float32))


def centered_pickers(center: np.ndarray, p: PickerSpec) -> np.ndarray:
    """The reference's start layout (``_get_centered_picker_pos``) [E, P, 3]: picker i at
    ``c + r (sin(2 pi i / P), 0, cos(2 pi i / P))`` with ``r = sqrt(P - 1) x 2 x radius``."""
    n = p.count
    r = math.sqrt(n - 1) * p.radius * 2.0
    ang = 2.0 * np.pi * np.arange(n) / n
    off = np.stack([np.sin(ang) * r, np.zeros(n), np.cos(ang) * r], -1)
    c = np.asarray(center, np.float64).copy()
    c[..., 1] = p.start_height
    return (c[:, None, :] + off[None]).astype(np.float32)


def stack_models(models: list[Model]) -> Model:
    return jax.tree.map(lambda *x: jnp.concatenate(x, 0), *models)


def to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def move_towards(target, current, cfg: SimConfig, gain: float = 1.0):
    """Normalised picker action [..., 3] that moves ``current`` to ``target`` in one env step
    where possible (``reach = steps_per_action x picker_speed`` per axis), else at full speed."""
    reach = cfg.steps_per_action * cfg.picker_speed
    return jnp.clip(gain * (target - current) / reach, -1.0, 1.0)


# ------------------------------------------------------------------------------------------
# Task: the behaviour a task file supplies
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Task:
    """Static, hashable description of one task. Subclasses set ``Object`` (the ``[object]``
    schema) and implement the methods below; shapes use E envs, N particles, P pickers."""

    spec: TaskSpec
    Object: ClassVar[type]
    kind: ClassVar[str]

    # -- sizes ------------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        raise NotImplementedError

    @property
    def ny(self) -> int:
        raise NotImplementedError

    @property
    def num_particles(self) -> int:
        return self.nx * self.ny

    @property
    def num_pickers(self) -> int:
        return self.spec.pickers.count

    @property
    def state_dim(self) -> int:
        raise NotImplementedError

    @property
    def sim_config(self) -> SimConfig:
        raise NotImplementedError

    # -- reset distribution -----------------------------------------------------------------
    def bank_key(self) -> dict:
        """What the bank depends on (hashed into the cache file's name)."""
        return {"task": self.kind, "object": to_dict(self.spec.object),
                "pickers": to_dict(self.spec.pickers), "seed": self.spec.bank_seed,
                "config": dataclasses.asdict(self.sim_config)}

    def generate_bank(self, size: int, seed: int, backend: str = "warp") -> Bank:
        """``size`` settled initial states, generated in batch with the simulator."""
        raise NotImplementedError

    # -- observation, performance -----------------------------------------------------------
    def reduced_state(self, s: SimState) -> jnp.ndarray:
        """[E, D] float32: the reference's key_point observation."""
        raise NotImplementedError

    def performance(self, s: SimState, q0: jnp.ndarray) -> jnp.ndarray:
        """[E] p(s), p_opt = 0 (higher is better)."""
        raise NotImplementedError

    def normalized(self, p: jnp.ndarray, p0: jnp.ndarray) -> jnp.ndarray:
        """[E] p_hat = (p - p0) / (p_opt - p0) with p_opt = 0 (the cloth tasks), as 1 - p / p0: the
        compiler may contract p's last product into p - p0 as a fused multiply-add, so an unmoved
        state would score ~1e-9 instead of exactly 0; the ratio of equal values is exactly 1."""
        return 1.0 - p / jnp.minimum(p0, -1e-9)

    # -- rendering, expert --------------------------------------------------------------------
    def camera(self):
        from .. import render

        c = self.spec.camera
        return render.make_camera(c.position, tuple(math.radians(a) for a in c.angle_deg),
                                  math.radians(c.fov_deg))

    def scene(self, s: SimState, model: Model):
        raise NotImplementedError

    def expert(self, env: TaskEnv) -> Expert:
        raise NotImplementedError

    # -- shared pieces --------------------------------------------------------------------------
    def picker_layout(self, center: np.ndarray):
        """(start positions [E, P, 3], low [E, 3], high [E, 3]) around start centres [E, 3]."""
        low, high = picker_bounds(self.spec.pickers, center)
        return centered_pickers(center, self.spec.pickers), low, high


# ------------------------------------------------------------------------------------------
# The batched environment
# ------------------------------------------------------------------------------------------


def _jit_method(fn):
    """jit a TaskEnv method with ``self`` static (TaskEnv is a frozen, hashable dataclass)."""
    return functools.partial(jax.jit, static_argnums=0)(fn)


@dataclasses.dataclass(frozen=True)
class TaskEnv:
    """The :class:`dmfd_jax.env.Env` implementation for a :class:`Task`.

    Action [E, 4 P] in [-1, 1]: per picker (dx, dy, dz, pick); a picker moves
    ``0.01 m x a`` per simulator step (8 per env step) and grasps while pick > 0.
    Observation: ``state`` [E, D] the reduced state (clipped to +-clip_obs for the cloth tasks);
    ``image`` [E, S, S, 3] uint8 from the task's reference camera in image mode.
    Reward: ``reward_scale x (p(s') + IR)``. Episodes end by truncation at ``horizon``.
    """

    task: Task
    num_envs: int
    obs_mode: str = "state"
    horizon: int = 75
    backend: str = "warp"
    # how Warp runs the simulator's passes (sim.defaults.SIM_KERNELS): the same result, a speed choice
    sim_kernel: str = "passes"

    def __post_init__(self):
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {self.obs_mode!r}")
        if int(self.num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        if int(self.horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.backend not in sim.BACKENDS:
            raise ValueError(f"backend must be one of {sim.BACKENDS}, got {self.backend!r}")
        with_kernel(self.task.sim_config, self.sim_kernel)  # an unknown kernel, or one the solver lacks, fails here

    # -- sizes --------------------------------------------------------------------------------
    @property
    def spec(self) -> TaskSpec:
        return self.task.spec

    @property
    def name(self) -> str:
        return self.task.spec.name

    @property
    def action_dim(self) -> int:
        return 4 * self.task.num_pickers

    @property
    def state_dim(self) -> int:
        return self.task.state_dim

    @property
    def step_config(self) -> SimConfig:
        """The task's simulator settings run by :attr:`sim_kernel` (what ``step`` simulates with; the bank is
        settled with the task's own, which gives the same states)."""
        return with_kernel(self.task.sim_config, self.sim_kernel)

    @property
    def image_shape(self) -> tuple[int, int, int]:
        s = self.spec.image_size
        return (s, s, 3)

    @property
    def rsi_prob(self) -> float:
        return self.spec.rsi_prob[self.obs_mode]

    @property
    def expert(self) -> Expert:
        return self.task.expert(self)

    # -- pieces ---------------------------------------------------------------------------------
    def render(self, s: SimState, model: Model) -> jnp.ndarray:
        """uint8 [E, S, S, 3] image of the scene from the task's camera."""
        from .. import render

        size = self.spec.image_size
        return render.render(self.task.scene(s, model), self.task.camera(), size, size,
                             self.spec.camera.supersample)

    def observe(self, s: SimState, model: Model) -> Observation:
        x = self.task.reduced_state(s).astype(jnp.float32)
        c = self.spec.clip_obs
        if c > 0:
            x = jnp.clip(x, -c, c)
        image = self.render(s, model) if self.obs_mode == "image" else None
        return Observation(state=x, image=image)

    def _info(self, p, p0, ir, demo) -> dict:
        return {"performance": p, "normalized_performance": self.task.normalized(p, p0),
                "imitation_reward": ir, "is_rsi": demo >= 0}

    def _fresh(self, state: EnvState, obs: Observation) -> TimeStep:
        e = self.num_envs
        p = self.task.performance(state.sim, state.q0)
        return TimeStep(obs=obs, reward=jnp.zeros((e,), jnp.float32),
                        terminated=jnp.zeros((e,), bool), truncated=state.t >= self.horizon,
                        info=self._info(p, state.p0, jnp.zeros((e,), jnp.float32), state.demo))

    def _from_bank(self, key, params: EnvParams) -> EnvState:
        e = self.num_envs
        idx = jax.random.randint(key, (e,), 0, params.bank.size)
        s = tree_take(params.bank.sim, idx)
        return EnvState(sim=s, model=tree_take(params.bank.model, idx), t=jnp.zeros((e,), jnp.int32),
                        q0=s.particle_q, p0=self.task.performance(s, s.particle_q),
                        demo=jnp.full((e,), -1, jnp.int32))

    def _from_demos(self, params: EnvParams, episode, step) -> EnvState:
        d = params.demos
        if d is None:
            raise ValueError("RSI needs expert demos in params.demos; attach a dataset with "
                             "dmfd_jax.data.demos.with_demos(params, dataset)")
        episode = jnp.asarray(episode, jnp.int32)
        step = jnp.asarray(step, jnp.int32)
        s = SimState(particle_q=d.particle_q[episode, step], particle_qd=d.particle_qd[episode, step],
                     inv_mass=d.inv_mass[episode], picker_q=d.picker_q[episode, step],
                     held=d.held[episode, step])
        q0 = d.particle_q[episode, 0]
        s0 = SimState(particle_q=q0, particle_qd=d.particle_qd[episode, 0], inv_mass=d.inv_mass[episode],
                      picker_q=d.picker_q[episode, 0], held=d.held[episode, 0])
        return EnvState(sim=s, model=tree_take(d.model, episode), t=step, q0=q0,
                        p0=self.task.performance(s0, q0), demo=episode)

    # -- the contract -----------------------------------------------------------------------------
    @_jit_method
    def reset(self, key, params: EnvParams) -> tuple[EnvState, TimeStep]:
        """Every env from a uniformly drawn bank state (no RSI)."""
        state = self._from_bank(key, params)
        return state, self._fresh(state, self.observe(state.sim, state.model))

    @_jit_method
    def reset_to(self, key, episode, step, params: EnvParams) -> tuple[EnvState, TimeStep]:
        """RSI: every env restored to the stored expert state of demo ``episode`` [E] at step
        ``step`` [E] (positions, velocities, masses, pickers and held particles exactly), time
        counter at ``step``, imitation reward on. The held particle keeps being held while the
        agent's pick flag is on and gets its mass back when released (it is not frozen); cloth
        states are not flattened."""
        del key  # the state is given; kept for the contract's (key, ...) signature
        e = self.num_envs
        episode = jnp.broadcast_to(jnp.asarray(episode, jnp.int32), (e,))
        step = jnp.broadcast_to(jnp.asarray(step, jnp.int32), (e,))
        state = self._from_demos(params, episode, step)
        return state, self._fresh(state, self.observe(state.sim, state.model))

    def step(self, key, state: EnvState, action, params: EnvParams) -> tuple[EnvState, TimeStep]:
        """One env step. Never resets (see :meth:`reset_where`). ``action``: anything
        ``jnp.asarray`` takes (a nested list too: jit would trace a list as a tree of scalars)."""
        return self._step(key, state, jnp.asarray(action, jnp.float32), params)

    @_jit_method
    def _step(self, key, state: EnvState, action, params: EnvParams) -> tuple[EnvState, TimeStep]:
        del key  # the dynamics are deterministic
        e, p = self.num_envs, self.task.num_pickers
        if tuple(jnp.shape(action)) != (e, 4 * p):
            raise ValueError(f"action must have shape (E={e}, {4 * p}), got {tuple(jnp.shape(action))}")
        a = jnp.reshape(action, (e, p, 4))
        s = sim.step(state.model, state.sim, sim.Control(picker_action=a), self.step_config, self.backend)
        t = state.t + 1
        perf = self.task.performance(s, state.q0)
        obs = self.observe(s, state.model)
        ir = self._imitation(params, state, obs.state)
        reward = params.reward_scale * (perf + ir)
        new = state.replace(sim=s, t=t)
        ts = TimeStep(obs=obs, reward=reward.astype(jnp.float32), terminated=jnp.zeros((e,), bool),
                      truncated=t >= self.horizon, info=self._info(perf, state.p0, ir, state.demo))
        return new, ts

    def _imitation(self, params: EnvParams, state: EnvState, o) -> jnp.ndarray:
        e = self.num_envs
        d = params.demos
        if d is None:
            return jnp.zeros((e,), jnp.float32)
        last = d.obs.shape[1] - 1
        idx = state.t + self.spec.ir_offset
        on = (state.demo >= 0) & (idx <= last)
        o_ref = d.obs[jnp.maximum(state.demo, 0), jnp.clip(idx, 0, last)]
        dist = jnp.linalg.norm(o_ref - o, axis=-1)
        return jnp.where(on, jax.nn.sigmoid(-dist), 0.0).astype(jnp.float32)  # 1 / (1 + exp(d))

    @_jit_method
    def reset_where(self, key, state: EnvState, timestep: TimeStep, params: EnvParams,
                    rsi_mask=None) -> tuple[EnvState, TimeStep]:
        """Replace the envs whose episode ended (``timestep.done``): by RSI from the demos where
        ``rsi_mask`` [E] is set (uniform demo episode j and step k), else from the bank. The other
        envs and their timestep are returned unchanged; a replaced env's timestep is its reset
        timestep (reward 0, not done). The image is rendered only when some env was reset."""
        e = self.num_envs
        k_bank, k_ep, k_step = jax.random.split(key, 3)
        done = timestep.done
        fresh = self._from_bank(k_bank, params)
        if rsi_mask is not None:
            d = params.demos
            if d is None:
                raise ValueError("rsi_mask given but params.demos is None; attach expert demos with "
                                 "dmfd_jax.data.demos.with_demos(params, dataset) or pass rsi_mask=None")
            ep = jax.random.randint(k_ep, (e,), 0, d.num_episodes)
            k = jax.random.randint(k_step, (e,), 0, min(d.horizon, self.horizon))
            fresh = tree_where(jnp.asarray(rsi_mask, bool), self._from_demos(params, ep, k), fresh)
        merged = tree_where(done, fresh, state)
        if self.obs_mode == "image":
            obs = jax.lax.cond(jnp.any(done), lambda m: self.observe(m.sim, m.model),
                               lambda m: timestep.obs, merged)
        else:
            obs = self.observe(merged.sim, merged.model)
        new_ts = self._fresh(merged, obs)
        return merged, tree_where(done, new_ts, timestep)
