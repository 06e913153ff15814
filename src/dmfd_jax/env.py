"""The functional environment contract (gymnax/Jumanji style, batched over a leading env axis)
and the registry ``make(name)``.

Contract (every array has a leading env axis E; ``num_envs`` is static):

    env, params = make("cloth_fold_diag", num_envs=64, obs_mode="image")
    state, ts = env.reset(key, params)                       # from the bank of settled states
    state, ts = env.step(key, state, action, params)         # action [E, A] in [-1, 1]
    state, ts = env.reset_where(key, state, ts, params, rsi_mask)   # auto-reset finished envs

* ``TimeStep.obs`` is an :class:`Observation`: ``state`` [E, D] float32 (the reduced state of
  the reference, D = 36 rope, 18 Cloth Fold, 15 diagonal tasks) and ``image`` [E, H, W, 3]
  uint8 in image mode (``None`` in state mode). In image mode the actor sees the image and
  the critic the image and the reduced state.
* ``reward`` [E] float32 = performance x reward scale (+ the imitation reward in RSI
  episodes); ``terminated`` [E] bool (never set by these tasks: they have no failure states);
  ``truncated`` [E] bool at the horizon; ``info`` holds ``performance`` p and
  ``normalized_performance`` p_hat [E].
* ``step`` never resets; ``reset_where`` replaces the environments whose episode ended by a
  fresh reset, or, where ``rsi_mask`` is set, by reference-state initialisation from demos.
* Params are a pytree argument, so one compiled function serves every variant of a task.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Observation:
    """state: [E, D] float32 reduced state; image: [E, H, W, 3] uint8 or None."""

    state: jnp.ndarray
    image: Any = None


@struct.dataclass
class TimeStep:
    obs: Observation
    reward: jnp.ndarray
    terminated: jnp.ndarray
    truncated: jnp.ndarray
    info: dict

    @property
    def done(self) -> jnp.ndarray:
        return self.terminated | self.truncated


class Env(Protocol):
    """What the trainer relies on. Implementations are frozen (hashable) dataclasses."""

    num_envs: int
    obs_mode: str  # "state" | "image"
    action_dim: int
    state_dim: int
    horizon: int

    def reset(self, key, params) -> tuple[Any, TimeStep]: ...

    def step(self, key, state, action, params) -> tuple[Any, TimeStep]: ...

    def reset_where(self, key, state, timestep: TimeStep, params, rsi_mask=None) -> tuple[Any, TimeStep]: ...


_REGISTRY: dict[str, Any] = {}
_ALIASES: dict[str, str] = {}
_PROBLEM: list[str] = []  # why built-in environments are missing (e.g. DMFD_ENVS names no folder)


def set_problem(message: str) -> None:
    """Record why environments could not be registered; ``make`` of an unknown name says it."""
    _PROBLEM[:] = [message]


def register(name: str, factory, aliases: tuple[str, ...] = ()) -> None:
    """Register ``factory(**kwargs) -> (env, params)`` under ``name`` (and its aliases)."""
    _REGISTRY[name] = factory
    for a in aliases:
        _ALIASES[a] = name


def registered() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def make(name: str, **kwargs):
    """``(env, params)`` for a registered environment; unknown names list the valid ones."""
    _load_builtin()
    key = _ALIASES.get(name, name)
    if key not in _REGISTRY:
        if _PROBLEM:
            raise ValueError(_PROBLEM[0])
        valid = ", ".join(sorted(set(_REGISTRY) | set(_ALIASES)))
        raise ValueError(f"unknown environment {name!r}; valid names: {valid}")
    return _REGISTRY[key](**kwargs)


def _load_builtin() -> None:
    """Import the built-in tasks (they register themselves) on first use."""
    try:
        from . import tasks  # noqa: F401
    except ImportError as err:  # pragma: no cover - only while tasks/ is absent
        if "dmfd_jax.tasks" not in str(err):
            raise
