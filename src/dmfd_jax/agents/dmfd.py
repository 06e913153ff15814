"""The DMfD agent and its baselines as configurations of the same parts.

``make_agent(config, action_dim, use_image)`` returns ``Agent(init, act, update)``, pure functions:

    agent_state = agent.init(key, obs_example)                   # obs_example: Observation [B, ...]
    action = agent.act(agent_state.actor_params, obs, key)        # sample; key=None -> mean
    agent_state, metrics = agent.update(agent_state, batch, key)  # one gradient step

One ``update`` = critic step, then actor step (with the freshly updated critics, frozen), then the
SAC temperature (only when learned), then Polyak averaging of the target critics (tau = 0.005).
Adam 3e-4 for both; the actor's weight decay is the reference's coupled L2 (PyTorch
``Adam(weight_decay=1e-4)``: decay added to the gradient before Adam).

Presets (``PRESETS``): the differences between the algorithms are only these knobs:

| preset  | w_E | alpha            | entropy in backup | bootstrap at horizon | demos | RSI         |
|---------|-----|------------------|-------------------|----------------------|-------|-------------|
| dmfd    | 0.1 | 0.5 fixed        | no                | no (terminal)        | yes   | 0.2 / 0.3   |
| awac    | 0   | (unused)         | no                | no                   | yes   | 0           |
| sac     | 1   | learned, init 0.1| yes               | yes                  | no    | 0           |
| sac_lfd | 1   | learned, init 0.1| yes               | yes                  | yes   | 0           |

The SAC presets also carry the SAC reference's own settings (§9): batch 128, gamma 0.99, critic tau
0.01, actor / temperature / targets updated every 2nd step, lr 1e-3 (5e-4 on the cloth tasks), a 100k
buffer (so a large demo set is truncated to its last 100k rows, as in the reference) and 1,000 uniformly
random first env steps. DMfD and AWAC keep the paper's (gamma 0.9, batch 256, lr 3e-4, every step).

Baselines (``BASELINES``, reference_setup.md §9; ``ALGOS`` = both tables) add these knobs:

| preset   | on top of     | what changes                                                                   |
|----------|---------------|--------------------------------------------------------------------------------|
| bc       | -             | ``objective='bc'``: actor only, MSE to demo actions, demo rows only, 512 wide;  |
|          |               | images through the reference's BC CNN (encoder 'bc': 64/128/256, 4x4, stride 2) |
| sac_bc   | sac_lfd       | actor first trained by BC for ``bc_pretrain_steps`` on the demos (same run)     |
| sac_drq  | sac (image)   | K = M = 2 shift views averaged in target / critic loss (DrQ's config.yml = SAC's values) |
| sac_curl | sac (image)   | one random-shift view (RAD) + CURL InfoNCE on the actor's encoder (momentum key |
|          |               | encoder); lr 3e-4 (1e-4 on the cloth tasks)                                    |

Preset values fill the fields left ``None`` (:mod:`.config`): a value set explicitly always wins.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import optax

from ..buffer import random_shift
from ..types import Observation, Transition
from . import losses
from .baselines import make_bc_agent
from .config import (  # noqa: F401  (re-exported: the agent's public names)
    ALGOS,
    BASELINES,
    PRESETS,
    AgentConfig,
    Preset,
    agent_augments,
    check_agent_config,
    resolve_agent_config,
)
from .core import Agent, AgentState
from .networks import Actor, ImageEncoder, TwinCritic, set_state_norm


def make_agent(config: AgentConfig, action_dim: int, use_image: bool) -> Agent:
    check_agent_config(config)
    c = config
    if c.objective == "bc":
        return make_bc_agent(config, action_dim, use_image)
    if agent_augments(c) and not use_image:
        raise ValueError("DrQ / CURL augmentations (target_augs, q_augs, curl_weight) need image observations")
    dtype = jnp.bfloat16 if c.compute_dtype == "bfloat16" else jnp.float32
    actor = Actor(action_dim, use_image, c.hidden_dim, c.activation, c.encoder, c.feature_dim,
                  c.log_std_min, c.log_std_max, dtype, obs_norm=c.obs_norm)
    if c.critic_inputs == "image" and not use_image:
        raise ValueError("critic_inputs 'image' needs image observations (obs_mode 'image')")
    critic = TwinCritic(use_image, c.hidden_dim, c.activation, c.encoder, c.feature_dim, dtype,
                        inputs=c.critic_inputs, obs_norm=c.obs_norm)
    # weight decay on the trained parameters only (not on the obs_norm constants)
    def decay_mask(p):
        return {k: jax.tree.map(lambda _, k=k: k == "params", v) for k, v in p.items()}

    actor_tx = optax.chain(optax.add_decayed_weights(c.actor_weight_decay, mask=decay_mask), optax.adam(c.actor_lr))
    critic_tx = optax.adam(c.critic_lr)
    alpha_tx = optax.adam(c.alpha_lr)
    target_entropy = -float(action_dim) if c.target_entropy is None else c.target_entropy

    use_curl = c.curl_weight > 0
    encoder = ImageEncoder(c.encoder, feature_dim=c.feature_dim, dtype=dtype)
    curl_tx = optax.adam(c.actor_lr)

    def actor_encoder_params(actor_params):
        return {"params": actor_params["params"]["ImageEncoder_0"]}

    share = use_image and c.actor_encoder == "critic"

    def with_critic_encoder(actor_params, critic_params):
        """The actor's encoder replaced by the first critic's (stacked [2, ...] by the critic vmap), detached."""
        enc = critic_params["params"]["VmapCritic_0"]["ImageEncoder_0"]
        enc = jax.tree.map(lambda x: jax.lax.stop_gradient(x[0]), enc)
        return {**actor_params, "params": {**actor_params["params"], "ImageEncoder_0": enc}}

    def init(key, obs: Observation, states: jnp.ndarray | None = None) -> AgentState:
        """``states`` [N, D]: what ``obs_norm`` standardises by (the demo rows; None: ``obs.state``)."""
        ka, kc, kw = jax.random.split(key, 3)
        b = obs.state.shape[0]
        states = obs.state if states is None else states
        actor_params = set_state_norm(actor.init(ka, obs), states)
        critic_params = set_state_norm(critic.init(kc, obs, jnp.zeros((b, action_dim), jnp.float32)), states)
        if share:
            actor_params = with_critic_encoder(actor_params, critic_params)
        log_alpha = jnp.asarray(jnp.log(c.entropy_alpha), jnp.float32)
        aux = jnp.zeros((), jnp.float32)
        if use_curl:  # CURL initialises W ~ U[0, 1) (torch.rand) and the key encoder as a copy
            w = jax.random.uniform(kw, (c.feature_dim, c.feature_dim), jnp.float32)
            aux = dict(w=w, w_opt_state=curl_tx.init(w), key_encoder=actor_encoder_params(actor_params))
        return AgentState(actor_params=actor_params, critic_params=critic_params,
                          target_critic_params=critic_params, actor_opt_state=actor_tx.init(actor_params),
                          critic_opt_state=critic_tx.init(critic_params), log_alpha=log_alpha,
                          alpha_opt_state=alpha_tx.init(log_alpha), steps=jnp.zeros((), jnp.int32), aux=aux)

    def act(actor_params, obs: Observation, key=None) -> jnp.ndarray:
        """Stochastic action mean + sigma eps, or the mean when ``key`` is None; [B, A]."""
        mean, log_std = actor.apply(actor_params, obs)
        if key is None:
            return mean
        return losses.gaussian_sample(key, mean, log_std)

    def views(key, obs: Observation, n: int) -> list[Observation]:
        """n independent random-shift views (one offset per sample, as DrQ's/CURL's crops); n = 0: obs."""
        if n == 0:
            return [obs]
        return [obs.replace(image=random_shift(k, obs.image, c.aug_pad, per_sample=True))
                for k in jax.random.split(key, n)]

    def update(state: AgentState, batch: Transition, key) -> tuple[AgentState, dict]:
        chex.assert_rank(batch.reward, 1)
        k_next, k_pi = jax.random.split(key)  # the DMfD/SAC keys, unchanged by the baselines' extra draws
        k_tv, k_qv, k_pos = (jax.random.fold_in(key, i) for i in (1, 2, 3))
        alpha = jnp.exp(state.log_alpha)
        next_views = views(k_tv, batch.next_obs, c.target_augs)
        obs_views = views(k_qv, batch.obs, c.q_augs)

        # CRITIC: y = r + gamma (1 - d) min Q'(s', a'), a' ~ pi(.|s') of the current actor
        # (DrQ: averaged over K views of s', each with its own a')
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

        def critic_loss_fn(params):
            q = jnp.stack([critic.apply(params, o, batch.action) for o in obs_views])  # [M, C, B]
            return losses.drq_critic_loss(q, target), q[0]

        (l_q, q_buf), g_c = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic_params)
        upd, critic_opt_state = critic_tx.update(g_c, state.critic_opt_state, state.critic_params)
        critic_params = optax.apply_updates(state.critic_params, upd)

        # ACTOR: critics frozen (no gradient to critic_params); one a~ serves both terms as in the reference
        obs_pi = obs_views[0]
        actor_in = with_critic_encoder(state.actor_params, critic_params) if share else state.actor_params
        q_old = jnp.min(critic.apply(critic_params, obs_pi, batch.action), axis=0)
        z_pos = None
        if use_curl:  # positive: another view of the same s through the momentum key encoder
            pos = views(k_pos, batch.obs, 1)[0]
            z_pos = encoder.apply(state.aux["key_encoder"], pos.image)

        def actor_loss_fn(params, w):
            mean, log_std = actor.apply(params, obs_pi)
            a_pi = losses.gaussian_sample(k_pi, mean, log_std)
            logp_pi = losses.gaussian_log_prob(mean, log_std, a_pi)
            q_pi = jnp.min(critic.apply(critic_params, obs_pi, a_pi), axis=0)
            wts = losses.advantage_weights(q_old - q_pi, c.awac_beta)
            logp_buf = losses.gaussian_log_prob(mean, log_std, batch.action)
            l_a = losses.awac_loss(logp_buf, wts)
            l_e = losses.entropy_loss(logp_pi, q_pi, alpha)
            aux = dict(awac_loss=l_a, entropy_loss=l_e, log_prob_pi=jnp.mean(logp_pi),
                       log_prob_buffer=jnp.mean(logp_buf), adv_weight_max=jnp.max(wts),
                       adv_weight_ess=losses.effective_sample_size(wts),
                       advantage=jnp.mean(q_old - q_pi), sigma=jnp.mean(jnp.exp(log_std)),
                       policy_entropy=jnp.mean(losses.gaussian_entropy(log_std)))
            loss = losses.actor_loss(l_a, l_e, c.entropy_weight)
            if use_curl:  # InfoNCE on the actor's encoder (anchor: the view the actor is trained on)
                z_anchor = encoder.apply(actor_encoder_params(params), obs_pi.image)
                l_c = losses.curl_loss(losses.curl_logits(z_anchor, z_pos, w))
                aux["curl_loss"] = l_c
                loss = loss + c.curl_weight * l_c
            return loss, aux

        w0 = state.aux["w"] if use_curl else jnp.zeros(())
        (l_pi, aux), (g_a, g_w) = jax.value_and_grad(actor_loss_fn, argnums=(0, 1), has_aux=True)(actor_in, w0)
        upd, actor_opt_state = actor_tx.update(g_a, state.actor_opt_state, actor_in)
        actor_params = optax.apply_updates(actor_in, upd)
        agent_aux = state.aux
        if use_curl:
            upd, w_opt_state = curl_tx.update(g_w, state.aux["w_opt_state"], w0)
            key_encoder = optax.incremental_update(actor_encoder_params(actor_params), state.aux["key_encoder"],
                                                   c.encoder_tau)
            agent_aux = dict(w=optax.apply_updates(w0, upd), w_opt_state=w_opt_state, key_encoder=key_encoder)

        # TEMPERATURE (SAC baselines)
        log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state
        if c.learn_alpha:
            g_al = jax.grad(losses.alpha_loss)(log_alpha, aux["log_prob_pi"], target_entropy)
            upd, alpha_opt_state = alpha_tx.update(g_al, alpha_opt_state, log_alpha)
            log_alpha = optax.apply_updates(log_alpha, upd)

        # TARGETS
        target_critic_params = optax.incremental_update(critic_params, state.target_critic_params, c.tau)

        if c.actor_update_every > 1:  # SAC/CURL/DrQ: the slow parts move on every k-th step only
            do = (state.steps % c.actor_update_every) == 0
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(do, a, b), new, old)  # noqa: E731
            actor_params, actor_opt_state = keep((actor_params, actor_opt_state),
                                                 (state.actor_params, state.actor_opt_state))
            log_alpha, alpha_opt_state = keep((log_alpha, alpha_opt_state), (state.log_alpha, state.alpha_opt_state))
            agent_aux = keep(agent_aux, state.aux)
            target_critic_params = keep(target_critic_params, state.target_critic_params)
        if share:  # the critic owns the encoder: the acting copy is always the current critic's (this also
            actor_params = with_critic_encoder(actor_params, critic_params)  # undoes weight decay's move of it)

        new = AgentState(actor_params=actor_params, critic_params=critic_params,
                         target_critic_params=target_critic_params, actor_opt_state=actor_opt_state,
                         critic_opt_state=critic_opt_state, log_alpha=log_alpha,
                         alpha_opt_state=alpha_opt_state, steps=state.steps + 1, aux=agent_aux)
        # critic loss over the targets' variance: ~1 means the critic explains nothing of the returns
        metrics = dict(critic_loss=l_q, actor_loss=l_pi, q=jnp.mean(q_buf), target=jnp.mean(target),
                       critic_loss_rel=l_q / q_buf.shape[0] / jnp.maximum(jnp.var(target), 1e-12),
                       batch_demo_fraction=jnp.mean(batch.is_demo.astype(jnp.float32)),
                       alpha=jnp.exp(log_alpha), **aux)
        return new, metrics

    return Agent(init=init, act=act, update=update, actor=actor, critic=critic, config=config)
