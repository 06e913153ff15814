"""The agent interface every algorithm returns (:class:`Agent`) and the state it trains (:class:`AgentState`)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
from flax import struct

from .config import AgentConfig
from .networks import Actor, TwinCritic


@struct.dataclass
class AgentState:
    """Parameters and optimiser states (one seed). log_alpha: [] float32 (constant unless learned);
    steps: [] int32 gradient steps done."""

    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    log_alpha: jnp.ndarray
    alpha_opt_state: Any
    steps: jnp.ndarray
    aux: Any = None
    """CURL: dict(w, w_opt_state, key_encoder); a [] float32 placeholder otherwise (keeps checkpoints simple)."""


class Agent(NamedTuple):
    init: Any
    act: Any
    update: Any
    actor: Actor
    critic: TwinCritic
    config: AgentConfig
