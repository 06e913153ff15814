"""A tiny point-mass environment that implements the :mod:`dmfd_jax.env` contract, for testing
the agents and the trainer without the simulator (CleanRL/Brax-style "probe" env).

Task: a point x in [-1, 1]^k must reach a goal g in [-1, 1]^k within ``horizon`` steps.

* action a [E, k] in [-1, 1] (clipped): x' = clip(x + step_size * a, -1, 1).
* performance p(s) = -||x - g||_2 (p_opt = 0); p_hat = (p(s_t) - p(s_0)) / (0 - p(s_0)).
* reward = reward_scale * p(s') (or the constant ``constant_reward`` when set: the Q -> r probe).
* reduced state [E, 2k + 1] = (x, g, t / horizon); image [E, S, S, 3] uint8: a Gaussian blob at x
  in the red channel, one at g in green, t / horizon as a flat blue level (image mode only).
* truncated at t = horizon; never terminated. ``step`` never resets; ``reset_where`` replaces the
  finished envs by a fresh reset or, where ``rsi_mask`` is set, by a state from the RSI bank in
  ``params`` (reference-state initialisation: the episode then lasts horizon - t_ref steps).
  The probe adds no imitation reward (the real tasks do).
* ``expert_action`` moves straight to the goal (p_hat = 1 when the goal is reachable).

:func:`collect_demos` rolls out any contract env under a policy into replay-buffer transitions
(with ``env.expert_action`` it makes the demonstrations that pre-fill the buffer).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..types import Observation, TimeStep, Transition


@struct.dataclass
class ProbeState:
    """x, g: [E, k] positions (unitless, in [-1, 1]); t: [E] int32 step in episode;
    p0: [E] float32 performance at the episode start; rsi: [E] bool episode started by RSI."""

    x: jnp.ndarray
    g: jnp.ndarray
    t: jnp.ndarray
    p0: jnp.ndarray
    rsi: jnp.ndarray


@struct.dataclass
class ProbeParams:
    """RSI bank of reference states taken from demonstrations: x, g [N, k], t [N] int32."""

    rsi_x: jnp.ndarray
    rsi_g: jnp.ndarray
    rsi_t: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class ProbeEnv:
    num_envs: int = 4
    obs_mode: str = "state"
    dim: int = 2
    horizon: int = 10
    step_size: float = 0.25
    reward_scale: float = 1.0
    image_size: int = 16
    constant_reward: float | None = None
    obs_modes: tuple[str, ...] = ("state", "image")

    @property
    def action_dim(self) -> int:
        return self.dim

    def dataset_key(self) -> dict:
        """What a demonstration dataset of this env must match (:func:`dmfd_jax.data.demos.env_hash`)."""
        return {"probe": {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                          if f.name not in ("num_envs", "obs_mode", "obs_modes")}}

    @property
    def state_dim(self) -> int:
        return 2 * self.dim + 1

    # ----------------------------------------------------------------------------------------
    def _perf(self, x, g):
        return -jnp.linalg.norm(x - g, axis=-1)

    def _obs(self, s: ProbeState) -> Observation:
        tfrac = (s.t.astype(jnp.float32) / self.horizon)[:, None]
        state = jnp.concatenate([s.x, s.g, tfrac], axis=-1).astype(jnp.float32)
        image = self.render_obs(s) if self.obs_mode == "image" else None
        return Observation(state=state, image=image)

    def render_obs(self, s: ProbeState, size: int | None = None) -> jnp.ndarray:
        """uint8 [E, S, S, 3]: blobs at x (red) and g (green) of the first two coordinates."""
        size = size or self.image_size
        grid = jnp.arange(size, dtype=jnp.float32)
        sigma = max(size / 16.0, 0.75)

        def blob(p):  # p [E, k] -> [E, S, S]
            u = (p[:, 0] + 1.0) * 0.5 * (size - 1)
            v = (p[:, min(1, self.dim - 1)] + 1.0) * 0.5 * (size - 1)
            d2 = (grid[None, None, :] - u[:, None, None]) ** 2 + (grid[None, :, None] - v[:, None, None]) ** 2
            return jnp.exp(-d2 / (2 * sigma**2))

        tfrac = jnp.broadcast_to((s.t.astype(jnp.float32) / self.horizon)[:, None, None], (s.x.shape[0], size, size))
        img = jnp.stack([blob(s.x), blob(s.g), tfrac], axis=-1)
        return jnp.clip(jnp.round(img * 255.0), 0, 255).astype(jnp.uint8)

    def render(self, state: ProbeState, params=None, size: int = 64) -> jnp.ndarray:
        """Video frames uint8 [E, size, size, 3] (larger than the observation)."""
        return self.render_obs(state, size)

    def _timestep(self, s: ProbeState, reward, truncated) -> TimeStep:
        p = self._perf(s.x, s.g)
        denom = jnp.maximum(-s.p0, 0.05)  # RSI can start next to the goal
        info = {"performance": p, "normalized_performance": (p - s.p0) / denom, "rsi": s.rsi}
        e = s.x.shape[0]
        return TimeStep(obs=self._obs(s), reward=reward.astype(jnp.float32), terminated=jnp.zeros(e, bool),
                        truncated=truncated, info=info)

    # ----------------------------------------------------------------------------------------
    def reset(self, key, params) -> tuple[ProbeState, TimeStep]:
        kx, kg = jax.random.split(key)
        e, k = self.num_envs, self.dim
        x = jax.random.uniform(kx, (e, k), minval=-1.0, maxval=1.0)
        g = jax.random.uniform(kg, (e, k), minval=-1.0, maxval=1.0)
        s = ProbeState(x=x, g=g, t=jnp.zeros(e, jnp.int32), p0=self._perf(x, g), rsi=jnp.zeros(e, bool))
        return s, self._timestep(s, jnp.zeros(e), jnp.zeros(e, bool))

    def step(self, key, state: ProbeState, action, params) -> tuple[ProbeState, TimeStep]:
        del key
        a = jnp.clip(action, -1.0, 1.0)
        x = jnp.clip(state.x + self.step_size * a, -1.0, 1.0)
        s = state.replace(x=x, t=state.t + 1)
        if self.constant_reward is None:
            reward = self.reward_scale * self._perf(s.x, s.g)
        else:
            reward = jnp.full((self.num_envs,), self.constant_reward, jnp.float32)
        return s, self._timestep(s, reward, s.t >= self.horizon)

    def reset_where(self, key, state: ProbeState, timestep: TimeStep, params: ProbeParams, rsi_mask=None):
        k_reset, k_rsi = jax.random.split(key)
        fresh, _ = self.reset(k_reset, params)
        if rsi_mask is not None:
            n = params.rsi_x.shape[0]
            idx = jax.random.randint(k_rsi, (self.num_envs,), 0, n)
            ref = ProbeState(x=params.rsi_x[idx], g=params.rsi_g[idx], t=params.rsi_t[idx],
                             p0=self._perf(params.rsi_x[idx], params.rsi_g[idx]), rsi=jnp.ones(self.num_envs, bool))
            fresh = jax.tree.map(lambda r, f: _where_env(rsi_mask, r, f), ref, fresh)
        done = timestep.done
        new = jax.tree.map(lambda f, s: _where_env(done, f, s), fresh, state)
        e = self.num_envs
        fresh_ts = self._timestep(new, jnp.zeros(e), jnp.zeros(e, bool))
        ts = jax.tree.map(lambda f, o: _where_env(done, f, o), fresh_ts, timestep)
        return new, ts

    # ----------------------------------------------------------------------------------------
    def expert_action(self, key, state: ProbeState, params) -> jnp.ndarray:
        del key, params
        return jnp.clip((state.g - state.x) / self.step_size, -1.0, 1.0)


def _where_env(mask, a, b):
    """Select per env (leading axis) between two arrays of the same shape."""
    m = mask.reshape(mask.shape + (1,) * (a.ndim - 1))
    return jnp.where(m, a, b)


def collect_demos(env, params, key, num_episodes: int, policy=None) -> Transition:
    """Roll out ``policy(key, env_state, timestep, params) -> action`` (default: ``env.expert_action``)
    from fresh resets for whole episodes; returns a :class:`Transition` with a leading row axis
    [num_episodes * horizon] in episode order (``is_demo`` True). ``num_episodes`` is rounded up to a
    multiple of ``env.num_envs``. Compiled once per (env, rounds, policy)."""
    rounds = -(-num_episodes // env.num_envs)
    return _collect(env, policy, rounds, params, key)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _collect(env, policy, rounds: int, params, key) -> Transition:
    if policy is None:
        policy = lambda k, s, ts, p: env.expert_action(k, s, p)  # noqa: E731

    def one_round(key):
        k0, key = jax.random.split(key)
        s, ts = env.reset(k0, params)

        def body(carry, k):
            s, ts = carry
            ka, ks = jax.random.split(k)
            a = policy(ka, s, ts, params)
            s2, ts2 = env.step(ks, s, a, params)
            tr = Transition(obs=ts.obs, action=a.astype(jnp.float32), reward=ts2.reward, next_obs=ts2.obs,
                            terminated=ts2.terminated, truncated=ts2.truncated,
                            is_demo=jnp.ones(env.num_envs, bool))
            return (s2, ts2), tr

        _, trs = jax.lax.scan(body, (s, ts), jax.random.split(key, env.horizon))
        return trs  # [T, E, ...]

    trs = jax.vmap(one_round)(jax.random.split(key, rounds))  # [R, T, E, ...]
    # episode order: [R, E, T] -> rows
    return jax.tree.map(lambda x: jnp.swapaxes(x, 1, 2).reshape((-1,) + x.shape[3:]), trs)


def dataset(env: ProbeEnv, demos: Transition):
    """:func:`collect_demos`' transitions as a :mod:`dmfd_jax.data.demos` dataset (``demos.save`` writes it;
    ``TrainConfig.demos_path`` reads it back)."""
    from ..data import demos as demos_lib

    name = "probe" if "image" in env.obs_modes else "probe_state"
    return demos_lib.from_transitions(demos, env.horizon, {"env": name, "env_hash": demos_lib.env_hash(env),
                                                           "obs_mode": env.obs_mode})


def rsi_bank_from_demos(env: ProbeEnv, demos: Transition) -> ProbeParams:
    """Reference states for RSI from demo observations (the probe's reduced state is invertible)."""
    st = demos.obs.state
    k = env.dim
    t = jnp.round(st[:, 2 * k] * env.horizon).astype(jnp.int32)
    return ProbeParams(rsi_x=st[:, :k], rsi_g=st[:, k:2 * k], rsi_t=t)


def make_probe(num_envs: int = 4, obs_mode: str = "state", *, demo_episodes: int = 64, seed: int = 0,
               **kwargs: Any) -> tuple[ProbeEnv, ProbeParams]:
    """``(env, params)`` with an RSI bank built from ``demo_episodes`` expert episodes."""
    if obs_mode not in ("state", "image"):
        modes = kwargs.get("obs_modes", ("state", "image"))
        raise ValueError(f"probe: obs_mode must be {' or '.join(map(repr, modes))}, got {obs_mode!r}")
    env = ProbeEnv(num_envs=num_envs, obs_mode=obs_mode, **kwargs)
    # the expert's states in closed form (NumPy: no compilation for a test fixture)
    rng = np.random.default_rng(seed + 12345)
    x = rng.uniform(-1, 1, (demo_episodes, env.dim)).astype(np.float32)
    g = rng.uniform(-1, 1, (demo_episodes, env.dim)).astype(np.float32)
    xs, ts = [], []
    for t in range(env.horizon):
        xs.append(x)
        ts.append(np.full(demo_episodes, t, np.int32))
        x = np.clip(x + env.step_size * np.clip((g - x) / env.step_size, -1, 1), -1, 1).astype(np.float32)
    bank = ProbeParams(rsi_x=jnp.asarray(np.concatenate(xs)), rsi_g=jnp.asarray(np.tile(g, (env.horizon, 1))),
                       rsi_t=jnp.asarray(np.concatenate(ts)))
    return env, bank
