"""Pure loss functions of DMfD (paper Sec. III, reference code awac.py), rlax-style names.

Shapes: B = batch, A = action dim, C = number of critics (2). Nothing here knows about networks:
the agent (:mod:`.actor_critic`) evaluates the networks and combines these terms by config weights, so
DMfD, AWAC, SAC and SAC-LfD are configurations of the same parts.

* critic:   y = r_t + gamma * discount_t * (min_c Q'_c(s', a') - alpha_backup * log pi(a'|s')),
            a' ~ pi(.|s') (current policy); discount_t = 0 at terminal steps (DMfD: at the horizon);
            L_Q = sum_c mean_B (Q_c(s, a) - y)^2.
* AWAC:     A = min_c Q_c(s, a_buf) - min_c Q_c(s, a~), a~ ~ pi(.|s);
            w = B * softmax_B(A / beta) (treated as a constant); L_A = mean_B(-log pi(a_buf|s) * w).
* entropy:  L_E = mean_B(alpha * log pi(a~|s) - min_c Q_c(s, a~)), a~ reparameterised.
* actor:    L_pi = (1 - w_E) L_A + w_E L_E.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(mean: jnp.ndarray, log_std: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """log N(x; mean, exp(log_std)^2) summed over the last (action) axis; no tanh correction.
    mean, x: [B, A]; log_std: [A] or [B, A] -> [B]."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * LOG_2PI, axis=-1)


def gaussian_sample(key, mean: jnp.ndarray, log_std: jnp.ndarray) -> jnp.ndarray:
    """Reparameterised sample mean + sigma * eps (no squashing, no clipping)."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def bellman_target(r_t: jnp.ndarray, discount_t: jnp.ndarray, q_next: jnp.ndarray, gamma: float,
                   log_prob_next: jnp.ndarray | None = None, alpha_backup: float | jnp.ndarray = 0.0) -> jnp.ndarray:
    """y = r_t + gamma * discount_t * (min_c q_next_c - alpha_backup * log_prob_next), no gradient.
    r_t, discount_t: [B]; q_next: [C, B] (target critics at (s', a')); log_prob_next: [B]."""
    chex.assert_rank(q_next, 2)
    v_next = jnp.min(q_next, axis=0)
    if log_prob_next is not None:
        v_next = v_next - alpha_backup * log_prob_next
    return jax.lax.stop_gradient(r_t + gamma * discount_t * v_next)


def critic_loss(q_tm1: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
    """sum over critics of the mean squared Bellman error. q_tm1: [C, B]; target: [B]."""
    chex.assert_rank(q_tm1, 2)
    chex.assert_equal_shape((q_tm1[0], target))
    return jnp.sum(jnp.mean((q_tm1 - target[None]) ** 2, axis=-1))


def advantage_weights(advantage: jnp.ndarray, beta: float) -> jnp.ndarray:
    """B * softmax(A / beta) over the batch (mean 1), as a constant. advantage: [B]."""
    chex.assert_rank(advantage, 1)
    b = advantage.shape[0]
    return jax.lax.stop_gradient(b * jax.nn.softmax(advantage / beta))


def effective_sample_size(weights: jnp.ndarray) -> jnp.ndarray:
    """(sum w)^2 / sum w^2 over the batch, as a fraction of it: 1 for equal weights, 1/B when one
    weight carries everything (the AWAC weights' diagnostic: near 1, the actor term is plain BC)."""
    chex.assert_rank(weights, 1)
    return jnp.sum(weights) ** 2 / jnp.maximum(jnp.sum(weights**2), 1e-30) / weights.shape[0]


def gaussian_entropy(log_std: jnp.ndarray) -> jnp.ndarray:
    """Entropy of a diagonal Gaussian, summed over the action axis: sum(log sigma + 0.5 log(2 pi e))."""
    return jnp.sum(log_std + 0.5 * (LOG_2PI + 1.0), axis=-1)


def discounted_returns(reward: jnp.ndarray, done: jnp.ndarray, gamma: float) -> jnp.ndarray:
    """Monte-Carlo returns G_i = r_i + gamma (1 - done_i) G_{i+1} of flat rows in episode order (an
    episode ends at a row with done set; nothing is bootstrapped past it). reward, done: [N] -> [N]."""
    chex.assert_rank(reward, 1)

    def back(g, x):
        r, d = x
        g = r + gamma * (1.0 - d.astype(jnp.float32)) * g
        return g, g

    _, out = jax.lax.scan(back, jnp.zeros((), jnp.float32), (reward.astype(jnp.float32), done), reverse=True)
    return out


def awac_loss(log_prob_buffer: jnp.ndarray, weights: jnp.ndarray) -> jnp.ndarray:
    """mean(-log pi(a_buf|s) * w), w constant. Both [B]."""
    chex.assert_equal_shape((log_prob_buffer, weights))
    return jnp.mean(-log_prob_buffer * jax.lax.stop_gradient(weights))


def entropy_loss(log_prob_pi: jnp.ndarray, q_pi: jnp.ndarray, alpha: float | jnp.ndarray) -> jnp.ndarray:
    """mean(alpha * log pi(a~|s) - Q(s, a~)) with a~ reparameterised and Q = min over critics. [B]."""
    chex.assert_equal_shape((log_prob_pi, q_pi))
    return jnp.mean(alpha * log_prob_pi - q_pi)


def actor_loss(l_awac: jnp.ndarray, l_entropy: jnp.ndarray, entropy_weight: float) -> jnp.ndarray:
    """L_pi = (1 - w_E) L_A + w_E L_E."""
    return (1.0 - entropy_weight) * l_awac + entropy_weight * l_entropy


def alpha_loss(log_alpha: jnp.ndarray, log_prob_pi: jnp.ndarray, target_entropy: float) -> jnp.ndarray:
    """SAC temperature loss -log_alpha * (log pi + H_target), log pi constant (SAC baselines only)."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob_pi + target_entropy))


# ------------------------------------------------------------------------------------------------
# Baselines (reference_setup.md §9). Same conventions: pure, shapes in the docstrings.

def bc_mse_loss(mean: jnp.ndarray, demo_action: jnp.ndarray) -> jnp.ndarray:
    """Behaviour cloning: mean over batch and action dims of (mu(s) - a_demo)^2 (PyTorch MSELoss).
    The reference regresses a tanh-squashed *sample*; regressing the (tanh-bounded) mean is the
    same objective without the sampling noise. mean, demo_action: [B, A]."""
    chex.assert_equal_shape((mean, demo_action))
    return jnp.mean((mean - demo_action) ** 2)


def bc_nll_loss(mean: jnp.ndarray, log_std: jnp.ndarray, demo_action: jnp.ndarray) -> jnp.ndarray:
    """Behaviour cloning as Gaussian NLL: mean_B(-log pi(a_demo|s)) (also fits sigma)."""
    return -jnp.mean(gaussian_log_prob(mean, log_std, demo_action))


def drq_target(r_t: jnp.ndarray, discount_t: jnp.ndarray, q_next: jnp.ndarray, gamma: float,
               log_prob_next: jnp.ndarray | None = None, alpha_backup: float | jnp.ndarray = 0.0) -> jnp.ndarray:
    """DrQ's averaged target: (1/K) sum_k y(aug_k(s')), each y a :func:`bellman_target` with its own
    a'_k ~ pi(.|aug_k(s')). q_next: [K, C, B]; log_prob_next: [K, B] -> [B] (no gradient)."""
    chex.assert_rank(q_next, 3)
    if log_prob_next is None:
        ys = jax.vmap(lambda q: bellman_target(r_t, discount_t, q, gamma))(q_next)
    else:
        ys = jax.vmap(lambda q, lp: bellman_target(r_t, discount_t, q, gamma, lp, alpha_backup))(q_next, log_prob_next)
    return jnp.mean(ys, axis=0)


def drq_critic_loss(q_tm1: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
    """DrQ's critic loss averaged over M augmentations of s (the paper's 1/M; the DrQ code sums, i.e.
    M times this). q_tm1: [M, C, B]; target: [B]."""
    chex.assert_rank(q_tm1, 3)
    return jnp.mean(jax.vmap(lambda q: critic_loss(q, target))(q_tm1))


def curl_logits(z_anchor: jnp.ndarray, z_pos: jnp.ndarray, w: jnp.ndarray) -> jnp.ndarray:
    """CURL's bilinear similarities logits[i, j] = z_a[i]^T W z_p[j], minus the row max (as the
    reference, for stability; softmax-invariant). z_anchor, z_pos: [B, F]; w: [F, F] -> [B, B].
    z_pos comes from the momentum key encoder and gets no gradient."""
    chex.assert_equal_shape((z_anchor, z_pos))
    logits = z_anchor @ w @ jax.lax.stop_gradient(z_pos).T
    return logits - jax.lax.stop_gradient(jnp.max(logits, axis=1, keepdims=True))


def curl_loss(logits: jnp.ndarray) -> jnp.ndarray:
    """InfoNCE: cross-entropy of each row with label i (its own positive, labels = arange(B)). [B, B]."""
    chex.assert_rank(logits, 2)
    labels = jnp.arange(logits.shape[0])
    logp = jax.nn.log_softmax(logits, axis=1)
    return -jnp.mean(logp[labels, labels])
