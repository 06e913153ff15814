"""The agent interface every algorithm returns (:class:`Agent`), the state it trains (:class:`AgentState`),
and the parts every agent builds the same way (its actor, its ``act``)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import optax
from flax import struct

from ..types import Observation
from . import losses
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
    averaged_actor: Any = None
    """AgentConfig.actor_ema > 0: the Polyak-averaged actor parameters the policy is evaluated with; None (no
    leaves, so checkpoints without it keep their layout) otherwise."""


def average_actor(averaged, actor_params, rate: float):
    """The averaged actor one gradient step on (``averaged`` None: no average, None back). Only the trained
    collection is averaged; the others (obs_norm's fixed constants) are copied, so rounding cannot move them."""
    if averaged is None:
        return None
    return {k: optax.incremental_update(v, averaged[k], rate) if k == "params" else v for k, v in actor_params.items()}


def policy_params(state: AgentState):
    """The actor parameters a run evaluates, renders and saves: the averaged actor where there is one."""
    return state.actor_params if state.averaged_actor is None else state.averaged_actor


class Agent(NamedTuple):
    init: Any
    act: Any
    update: Any
    actor: Actor
    critic: TwinCritic
    config: AgentConfig


def compute_dtype(c: AgentConfig):
    return jnp.bfloat16 if c.compute_dtype == "bfloat16" else jnp.float32


def make_actor(c: AgentConfig, action_dim: int, use_image: bool) -> Actor:
    return Actor(action_dim, use_image, c.hidden_dim, c.activation, c.encoder, c.feature_dim,
                 c.log_std_min, c.log_std_max, compute_dtype(c), obs_norm=c.obs_norm,
                 encoder_channels=c.encoder_channels, conv=c.conv)


def make_act(actor: Actor):
    """``act(actor_params, obs, key=None) -> [B, A]``: mean + sigma eps, or the mean when ``key`` is None."""

    def act(actor_params, obs: Observation, key=None) -> jnp.ndarray:
        mean, log_std = actor.apply(actor_params, obs)
        return mean if key is None else losses.gaussian_sample(key, mean, log_std)

    return act
