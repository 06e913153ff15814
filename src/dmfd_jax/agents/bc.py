"""Behaviour cloning (reference_setup.md §9, ``run_bc.py``) as an :class:`~.core.Agent`, and the BC
pre-training of SAC-BC. The losses themselves are in :mod:`.losses` (``bc_mse_loss``, ``bc_nll_loss``);
SAC-DrQ and SAC-CURL are extensions of the actor-critic update (:mod:`.actor_critic`, :mod:`.extensions`).

BC reuses the project's actor (``hidden_dim`` from the preset: 512, as the reference's 512-512 MLP;
the image actor keeps the project's encoder instead of the reference's 3-layer 4x4 CNN, so that
the image methods share one encoder). Adam lr 5e-4, betas (0.95, 0.9), batch 512. Not reproduced:
the reference's StepLR(5, 0.99) per epoch and its 90/10 split (the trainer's evaluation in the
env is the held-out measure here). The trainer samples BC batches from the demo rows only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from ..types import Observation, Transition
from . import losses
from .config import AgentConfig
from .core import Agent, AgentState, average_actor, make_act, make_actor
from .networks import Actor, set_state_norm


def bc_loss_fn(c: AgentConfig, actor: Actor):
    """(actor_params, batch) -> (loss, metrics) for the configured BC loss."""

    def loss_fn(params, batch: Transition):
        mean, log_std = actor.apply(params, batch.obs)
        if c.bc_loss == "nll":
            loss = losses.bc_nll_loss(mean, log_std, batch.action)
        else:
            loss = losses.bc_mse_loss(mean, batch.action)
        return loss, dict(bc_loss=loss, bc_mse=jnp.mean((mean - batch.action) ** 2),
                          sigma=jnp.mean(jnp.exp(log_std)))

    return loss_fn


def bc_tx(c: AgentConfig):
    return optax.adam(c.bc_lr, b1=c.bc_adam_b1, b2=c.bc_adam_b2)


def make_bc_agent(config: AgentConfig, action_dim: int, use_image: bool) -> Agent:
    """BC with the :class:`Agent` interface; the critic fields of its state are [] placeholders."""
    c = config
    actor = make_actor(c, action_dim, use_image)
    tx = bc_tx(c)
    loss_fn = bc_loss_fn(c, actor)
    zero = jnp.zeros((), jnp.float32)

    def init(key, obs: Observation, states=None) -> AgentState:
        params = set_state_norm(actor.init(key, obs), obs.state if states is None else states)
        return AgentState(actor_params=params, critic_params=zero, target_critic_params=zero,
                          actor_opt_state=tx.init(params), critic_opt_state=zero, log_alpha=zero,
                          alpha_opt_state=zero, steps=jnp.zeros((), jnp.int32), aux=zero,
                          averaged_actor=params if c.actor_ema > 0 else None)

    def update(state: AgentState, batch: Transition, key) -> tuple[AgentState, dict]:
        del key
        (_, m), g = jax.value_and_grad(loss_fn, has_aux=True)(state.actor_params, batch)
        upd, opt_state = tx.update(g, state.actor_opt_state, state.actor_params)
        params = optax.apply_updates(state.actor_params, upd)
        return state.replace(actor_params=params, actor_opt_state=opt_state, steps=state.steps + 1,
                             averaged_actor=average_actor(state.averaged_actor, params, c.actor_ema)), m

    return Agent(init=init, act=make_act(actor), update=update, actor=actor, critic=None, config=config)


def bc_pretrain(agent: Agent, state: AgentState, demos: Transition, key) -> tuple[AgentState, dict]:
    """SAC-BC: ``bc_pretrain_steps`` BC steps of ``state.actor_params`` on uniformly drawn demo rows
    (with its own BC optimiser, then discarded: the RL actor optimiser starts fresh, as loading a
    BC checkpoint into a new SAC agent does). Returns the state and the last BC metrics."""
    c = agent.config
    tx = bc_tx(c)
    loss_fn = bc_loss_fn(c, agent.actor)
    n = jax.tree.leaves(demos)[0].shape[0]

    def step(carry, k):
        params, opt_state = carry
        idx = jax.random.randint(k, (c.bc_batch_size,), 0, n)
        batch = jax.tree.map(lambda x: x[idx], demos)
        (_, m), g = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
        upd, opt_state = tx.update(g, opt_state, params)
        return (optax.apply_updates(params, upd), opt_state), m

    carry = (state.actor_params, tx.init(state.actor_params))
    (params, _), m = jax.lax.scan(step, carry, jax.random.split(key, c.bc_pretrain_steps))
    averaged = None if state.averaged_actor is None else params  # the average starts from the pre-trained actor
    return state.replace(actor_params=params, averaged_actor=averaged), jax.tree.map(lambda x: x[-1], m)
