"""The actor-critic agent: DMfD, AWAC, SAC and SAC-LfD are configurations of it (:mod:`.dmfd` tables the
presets), SAC-DrQ and SAC-CURL add pieces from :mod:`.extensions`, picked once in :func:`make_actor_critic`.

One ``update`` = critic step, then the *slow step*: actor (with the freshly updated critics, frozen),
temperature (only when learned), CURL's parts, Polyak averaging of the target critics. The slow step
runs on every ``actor_update_every``-th gradient step only (SAC/CURL/DrQ: 2; DMfD/AWAC: every step).
Adam for both networks; the actor's weight decay is the reference's coupled L2 (PyTorch
``Adam(weight_decay=1e-4)``: decay added to the gradient before Adam).
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from ..types import Observation, Transition
from . import losses
from .config import AgentConfig, agent_augments
from .core import Agent, AgentState, average_actor, compute_dtype, make_act, make_actor
from .extensions import critic_encoder, curl, no_aux_loss, own_encoder, shift_views
from .networks import ImageEncoder, TwinCritic, set_state_norm


@struct.dataclass
class SlowParts:
    """What the slow step moves (the fields of :class:`AgentState` of the same names)."""

    actor_params: Any
    actor_opt_state: Any
    log_alpha: jnp.ndarray
    alpha_opt_state: Any
    aux: Any
    target_critic_params: Any


def temperature_step(c: AgentConfig, action_dim: int):
    """``(tx, step)``: the temperature's optimiser (its state is kept even when alpha is fixed, so every
    preset has one checkpoint layout) and ``step(log_alpha, opt_state, log_prob_pi)``, the identity unless
    alpha is learned (SAC's temperature loss towards ``target_entropy``, default -action_dim)."""
    tx = optax.adam(c.alpha_lr)
    target_entropy = -float(action_dim) if c.target_entropy is None else c.target_entropy

    def learned(log_alpha, opt_state, log_prob_pi):
        g = jax.grad(losses.alpha_loss)(log_alpha, log_prob_pi, target_entropy)
        upd, opt_state = tx.update(g, opt_state, log_alpha)
        return optax.apply_updates(log_alpha, upd), opt_state

    def fixed(log_alpha, opt_state, log_prob_pi):
        return log_alpha, opt_state

    return tx, learned if c.learn_alpha else fixed


def make_actor_critic(config: AgentConfig, action_dim: int, use_image: bool) -> Agent:
    c = config
    if agent_augments(c) and not use_image:
        raise ValueError("DrQ / CURL augmentations (target_augs, q_augs, curl_weight) need image observations")
    if c.critic_inputs == "image" and not use_image:
        raise ValueError("critic_inputs 'image' needs image observations (obs_mode 'image')")
    dtype = compute_dtype(c)
    actor = make_actor(c, action_dim, use_image)
    critic = TwinCritic(use_image, c.hidden_dim, c.activation, c.encoder, c.feature_dim, dtype,
                        inputs=c.critic_inputs, obs_norm=c.obs_norm, encoder_channels=c.encoder_channels, conv=c.conv)

    # weight decay on the trained parameters only (not on the obs_norm constants)
    def decay_mask(p):
        return {k: jax.tree.map(lambda _, k=k: k == "params", v) for k, v in p.items()}

    actor_tx = optax.chain(optax.add_decayed_weights(c.actor_weight_decay, mask=decay_mask), optax.adam(c.actor_lr))
    critic_tx = optax.adam(c.critic_lr)
    alpha_tx, temperature = temperature_step(c, action_dim)

    # EXTENSIONS: chosen here once; each is the identity when its preset does not use it
    views = shift_views(c.target_augs, c.q_augs, c.aug_pad)
    actor_encoder = critic_encoder() if use_image and c.actor_encoder == "critic" else own_encoder()
    aux_loss = no_aux_loss()
    if c.curl_weight > 0:
        key_encoder = ImageEncoder(c.encoder, c.encoder_channels, c.feature_dim, dtype, c.conv)
        aux_loss = curl(c.curl_weight, c.feature_dim, key_encoder, c.actor_lr, c.encoder_tau, c.aug_pad)

    def init(key, obs: Observation, states: jnp.ndarray | None = None) -> AgentState:
        """``states`` [N, D]: what ``obs_norm`` standardises by (the demo rows; None: ``obs.state``)."""
        ka, kc, kw = jax.random.split(key, 3)
        b = obs.state.shape[0]
        states = obs.state if states is None else states
        actor_params = set_state_norm(actor.init(ka, obs), states)
        critic_params = set_state_norm(critic.init(kc, obs, jnp.zeros((b, action_dim), jnp.float32)), states)
        actor_params = actor_encoder.sync(actor_params, critic_params)
        log_alpha = jnp.asarray(jnp.log(c.entropy_alpha), jnp.float32)
        return AgentState(actor_params=actor_params, critic_params=critic_params,
                          target_critic_params=critic_params, actor_opt_state=actor_tx.init(actor_params),
                          critic_opt_state=critic_tx.init(critic_params), log_alpha=log_alpha,
                          alpha_opt_state=alpha_tx.init(log_alpha), steps=jnp.zeros((), jnp.int32),
                          aux=aux_loss.init(kw, actor_params),
                          averaged_actor=actor_params if c.actor_ema > 0 else None)

    def critic_step(state: AgentState, batch: Transition, next_views, obs_views, k_next):
        """y = r + gamma (1 - d) min Q'(s', a'), a' ~ pi(.|s') of the current actor (DrQ: averaged over
        K views of s', each with its own a'); one Adam step on the (view-averaged) twin MSE."""
        alpha = jnp.exp(state.log_alpha)
        terminal = batch.terminated if c.bootstrap_at_horizon else (batch.terminated | batch.truncated)
        discount = 1.0 - terminal.astype(jnp.float32)
        q_nexts, logp_nexts = [], []
        for i, nobs in enumerate(next_views):
            mean_n, log_std_n = actor.apply(state.actor_params, nobs)
            a_next = losses.gaussian_sample(k_next if i == 0 else jax.random.fold_in(k_next, i), mean_n, log_std_n)
            logp_nexts.append(losses.gaussian_log_prob(mean_n, log_std_n, a_next))
            q_nexts.append(critic.apply(state.target_critic_params, nobs, a_next))
        logp_arg = jnp.stack(logp_nexts) if c.backup_entropy else None
        target = losses.drq_target(batch.reward, discount, jnp.stack(q_nexts), c.gamma, logp_arg, alpha)

        def loss_fn(params):
            q = jnp.stack([critic.apply(params, o, batch.action) for o in obs_views])  # [M, C, B]
            return losses.drq_critic_loss(q, target), q[0]

        (l_q, q_buf), g = jax.value_and_grad(loss_fn, has_aux=True)(state.critic_params)
        upd, opt_state = critic_tx.update(g, state.critic_opt_state, state.critic_params)
        # critic loss over the targets' variance: ~1 means the critic explains nothing of the returns
        metrics = dict(critic_loss=l_q, q=jnp.mean(q_buf), target=jnp.mean(target),
                       critic_loss_rel=l_q / q_buf.shape[0] / jnp.maximum(jnp.var(target), 1e-12))
        return optax.apply_updates(state.critic_params, upd), opt_state, metrics

    def slow_step(slow: SlowParts, critic_params, batch: Transition, obs_pi: Observation, k_pi, k_pos):
        """Actor, temperature, CURL's parts and target critics; critics frozen (no gradient to
        ``critic_params``); one a~ serves both actor terms as in the reference."""
        alpha = jnp.exp(slow.log_alpha)
        actor_in = actor_encoder.sync(slow.actor_params, critic_params)
        q_old = jnp.min(critic.apply(critic_params, obs_pi, batch.action), axis=0)
        aux_inputs = aux_loss.prepare(slow.aux, batch, k_pos)

        def loss_fn(params, w):
            mean, log_std = actor.apply(params, obs_pi)
            a_pi = losses.gaussian_sample(k_pi, mean, log_std)
            logp_pi = losses.gaussian_log_prob(mean, log_std, a_pi)
            q_pi = jnp.min(critic.apply(critic_params, obs_pi, a_pi), axis=0)
            wts = losses.advantage_weights(q_old - q_pi, c.awac_beta)
            logp_buf = losses.gaussian_log_prob(mean, log_std, batch.action)
            l_a = losses.awac_loss(logp_buf, wts)
            l_e = losses.entropy_loss(logp_pi, q_pi, alpha)
            m = dict(awac_loss=l_a, entropy_loss=l_e, log_prob_pi=jnp.mean(logp_pi),
                     log_prob_buffer=jnp.mean(logp_buf), adv_weight_max=jnp.max(wts),
                     adv_weight_ess=losses.effective_sample_size(wts),
                     advantage=jnp.mean(q_old - q_pi), sigma=jnp.mean(jnp.exp(log_std)),
                     policy_entropy=jnp.mean(losses.gaussian_entropy(log_std)))
            loss, m_aux = aux_loss.add(losses.actor_loss(l_a, l_e, c.entropy_weight), params, w, aux_inputs, obs_pi)
            return loss, {**m, **m_aux}

        w = aux_loss.params(slow.aux)
        (l_pi, m), (g_a, g_w) = jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True)(actor_in, w)
        upd, actor_opt_state = actor_tx.update(g_a, slow.actor_opt_state, actor_in)
        actor_params = optax.apply_updates(actor_in, upd)
        log_alpha, alpha_opt_state = temperature(slow.log_alpha, slow.alpha_opt_state, m["log_prob_pi"])
        new = SlowParts(actor_params=actor_params, actor_opt_state=actor_opt_state, log_alpha=log_alpha,
                        alpha_opt_state=alpha_opt_state, aux=aux_loss.update(slow.aux, g_w, w, actor_params),
                        target_critic_params=optax.incremental_update(critic_params, slow.target_critic_params,
                                                                      c.tau))
        return new, dict(actor_loss=l_pi, **m)

    def every_k_slow_step(steps, *operands):
        """The slow step on steps 0, k, 2k, ...; on the others the parts stay and its metrics are NaN
        (same pytree; the trainer averages them with nanmean). Under the trainer's vmap over seeds the
        predicate is batched and ``lax.cond`` becomes a select (both branches run, as a ``jnp.where``
        would); unbatched (one seed, or one seed per device) the skipped branch costs nothing."""
        nan_metrics = jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype),
                                   jax.eval_shape(slow_step, *operands)[1])
        return jax.lax.cond(steps % c.actor_update_every == 0, slow_step,
                            lambda slow, *_: (slow, nan_metrics), *operands)

    def update(state: AgentState, batch: Transition, key) -> tuple[AgentState, dict]:
        chex.assert_rank(batch.reward, 1)
        k_next, k_pi = jax.random.split(key)  # the DMfD/SAC keys, unchanged by the baselines' extra draws
        k_tv, k_qv, k_pos = (jax.random.fold_in(key, i) for i in (1, 2, 3))
        next_views = views.target(k_tv, batch.next_obs)
        obs_views = views.critic(k_qv, batch.obs)

        # CRITIC
        critic_params, critic_opt_state, m_critic = critic_step(state, batch, next_views, obs_views, k_next)

        # ACTOR, TEMPERATURE, CURL, TARGETS
        slow = SlowParts(actor_params=state.actor_params, actor_opt_state=state.actor_opt_state,
                         log_alpha=state.log_alpha, alpha_opt_state=state.alpha_opt_state, aux=state.aux,
                         target_critic_params=state.target_critic_params)
        operands = (slow, critic_params, batch, obs_views[0], k_pi, k_pos)
        if c.actor_update_every == 1:
            slow, m_actor = slow_step(*operands)
        else:
            slow, m_actor = every_k_slow_step(state.steps, *operands)

        actor_params = actor_encoder.sync(slow.actor_params, critic_params)
        new = AgentState(actor_params=actor_params,
                         averaged_actor=average_actor(state.averaged_actor, actor_params, c.actor_ema),
                         critic_params=critic_params, target_critic_params=slow.target_critic_params,
                         actor_opt_state=slow.actor_opt_state, critic_opt_state=critic_opt_state,
                         log_alpha=slow.log_alpha, alpha_opt_state=slow.alpha_opt_state, steps=state.steps + 1,
                         aux=slow.aux)
        metrics = dict(**m_critic, batch_demo_fraction=jnp.mean(batch.is_demo.astype(jnp.float32)),
                       alpha=jnp.exp(slow.log_alpha), **m_actor)
        return new, metrics

    return Agent(init=init, act=make_act(actor), update=update, actor=actor, critic=critic, config=config)
