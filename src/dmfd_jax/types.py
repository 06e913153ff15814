"""The shared vocabulary of every layer: :class:`Observation`, :class:`TimeStep`, :class:`Transition`
and the :class:`Env` protocol. Imports nothing of the package, so anything may import it.

Shapes: a leading env axis E on what an env returns; a leading row axis on buffer batches
(a single :class:`Transition` row has none).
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


@struct.dataclass
class Transition:
    """One row (or a batch, with a leading axis) of experience.

    obs, next_obs: :class:`Observation` (state [D] float32, image [H, W, 3] uint8 or None);
    action [A] float32 in [-1, 1]; reward [] float32; terminated / truncated [] bool of the step
    into ``next_obs`` (truncated = horizon reached); is_demo [] bool."""

    obs: Observation
    action: jnp.ndarray
    reward: jnp.ndarray
    next_obs: Observation
    terminated: jnp.ndarray
    truncated: jnp.ndarray
    is_demo: jnp.ndarray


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
