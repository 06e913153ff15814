"""DMfD losses against hand-computed values, the actor/critic networks, and one agent update."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmfd_jax.agents import losses
from dmfd_jax.agents.dmfd import PRESETS, AgentConfig, make_agent, resolve_agent_config
from dmfd_jax.agents.networks import Actor, ImageEncoder, TwinCritic
from dmfd_jax.data.buffer import Transition
from dmfd_jax.env import Observation


def test_gaussian_log_prob_matches_formula():
    mean = np.array([[0.1, -0.3], [0.5, 0.0]], np.float32)
    log_std = np.array([-1.0, 0.5], np.float32)
    x = np.array([[0.0, 0.2], [1.0, -1.0]], np.float32)
    sd = np.exp(log_std)
    want = np.sum(-0.5 * ((x - mean) / sd) ** 2 - np.log(sd) - 0.5 * np.log(2 * np.pi), axis=-1)
    np.testing.assert_allclose(losses.gaussian_log_prob(mean, log_std, x), want, rtol=1e-6)


def test_bellman_target_terminal_and_entropy():
    r = jnp.array([1.0, 2.0])
    d = jnp.array([1.0, 0.0])  # discount: row 0 continues, row 1 terminal (b = r)
    q_next = jnp.array([[3.0, 5.0], [4.0, 1.0]])  # min over critics = [3, 1]
    np.testing.assert_allclose(losses.bellman_target(r, d, q_next, 0.9), [3.7, 2.0], rtol=1e-6)
    logp = jnp.array([1.0, 2.0])
    np.testing.assert_allclose(losses.bellman_target(r, d, q_next, 0.9, logp, 0.5), [3.25, 2.0], rtol=1e-6)
    # alpha = 0 in the backup (DMfD) ignores log pi
    np.testing.assert_allclose(losses.bellman_target(r, d, q_next, 0.9, logp, 0.0), [3.7, 2.0], rtol=1e-6)


def test_critic_loss_sums_twin_mse():
    q = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    y = jnp.array([1.0, 1.0])
    assert float(losses.critic_loss(q, y)) == pytest.approx(0.5 + 6.5)


def test_advantage_weights_softmax_times_batch():
    a = jnp.array([0.0, 2.0 * math.log(3.0)])  # exp(A / 2) = [1, 3]
    np.testing.assert_allclose(losses.advantage_weights(a, 2.0), [0.5, 1.5], rtol=1e-6)
    np.testing.assert_allclose(losses.advantage_weights(jnp.full(7, 3.3), 2.0), np.ones(7), rtol=1e-6)
    w = losses.advantage_weights(jax.random.normal(jax.random.PRNGKey(0), (256,)) * 5, 2.0)
    assert float(jnp.sum(w)) == pytest.approx(256.0, rel=1e-5)
    # the weights are constants (no gradient flows through them)
    g = jax.grad(lambda x: jnp.sum(losses.advantage_weights(x, 2.0) * x))(a)
    np.testing.assert_allclose(g, losses.advantage_weights(a, 2.0), rtol=1e-6)


def test_awac_entropy_actor_losses_by_hand():
    l_a = losses.awac_loss(jnp.array([-1.0, -2.0]), jnp.array([0.5, 1.5]))
    assert float(l_a) == pytest.approx(1.75)
    l_e = losses.entropy_loss(jnp.array([1.0, 3.0]), jnp.array([2.0, 2.0]), 0.5)
    assert float(l_e) == pytest.approx(-1.0)
    assert float(losses.actor_loss(l_a, l_e, 0.1)) == pytest.approx(0.9 * 1.75 + 0.1 * -1.0)
    assert float(losses.actor_loss(l_a, l_e, 0.0)) == pytest.approx(1.75)


# ------------------------------------------------------------------------------------------------
def _obs(b=3, d=5, image=None):
    st = jax.random.normal(jax.random.PRNGKey(1), (b, d))
    img = None if image is None else jax.random.randint(jax.random.PRNGKey(2), (b, image, image, 3), 0, 256
                                                        ).astype(jnp.uint8)
    return Observation(state=st, image=img)


def test_actor_gaussian_head():
    actor = Actor(action_dim=4, hidden_dim=32)
    obs = _obs()
    p = actor.init(jax.random.PRNGKey(0), obs)
    mean, log_std = actor.apply(p, obs)
    assert mean.shape == (3, 4) and log_std.shape == (4,)
    assert bool(jnp.all(jnp.abs(mean) < 1))
    np.testing.assert_allclose(log_std, -3.0)  # -6 + 6 sigmoid(0)
    big = jax.tree.map(lambda x: x, p)
    big["params"]["log_std_theta"] = jnp.full(4, 50.0)
    assert float(actor.apply(big, obs)[1][0]) == pytest.approx(0.0, abs=1e-5)
    agent = make_agent(resolve_agent_config(AgentConfig(hidden_dim=32), "dmfd"), 4, False)
    np.testing.assert_allclose(agent.act(p, obs), mean)  # deterministic = mean
    sample = agent.act(p, obs, jax.random.PRNGKey(3))
    assert float(jnp.max(jnp.abs(sample - mean))) < 0.5 and not bool(jnp.allclose(sample, mean))


@pytest.mark.parametrize("kind,feat", [("paper", 24 * 24 * 32), ("code", 50)])
def test_image_encoders(kind, feat):
    enc = ImageEncoder(kind)
    img = _obs(image=32).image
    p = enc.init(jax.random.PRNGKey(0), img)
    f = enc.apply(p, img)
    assert f.shape == (3, feat)
    if kind == "code":
        assert bool(jnp.all(jnp.abs(f) <= 1))
        n_conv = sum(1 for k in p["params"] if k.startswith("Conv"))
        assert n_conv == 4 and "LayerNorm_0" in p["params"]


@pytest.mark.parametrize("kind,widths", [("paper", (8, 8, 8, 8)), ("code", (8, 8, 8, 8)), ("bc", (16, 32, 64))])
def test_encoder_channels_reach_every_encoder(kind, widths):
    """AgentConfig.encoder_channels sets the filters of the actor's and both critics' encoders (the BC CNN
    at 2x, 4x, 8x); the default stays the paper's 32."""
    assert resolve_agent_config(AgentConfig(), "dmfd").encoder_channels == 32
    c = resolve_agent_config(AgentConfig(hidden_dim=16, encoder=kind, encoder_channels=8), "dmfd")
    agent = make_agent(c, 4, True)
    s = agent.init(jax.random.PRNGKey(0), _obs(image=32))
    actor = s.actor_params["params"]["ImageEncoder_0"]
    critics = s.critic_params["params"]["VmapCritic_0"]["ImageEncoder_0"]
    assert tuple(actor[f"Conv_{i}"]["kernel"].shape[-1] for i in range(len(widths))) == widths
    assert tuple(critics[f"Conv_{i}"]["kernel"].shape[-1] for i in range(len(widths))) == widths
    assert f"Conv_{len(widths)}" not in actor
    with pytest.raises(ValueError, match="encoder_channels"):
        make_agent(resolve_agent_config(AgentConfig(encoder_channels=0), "dmfd"), 4, True)


def test_asymmetric_twin_critic_image():
    obs = _obs(image=32)
    act = jnp.zeros((3, 4))
    critic = TwinCritic(use_image=True, hidden_dim=32, encoder="code")
    p = critic.init(jax.random.PRNGKey(0), obs, act)
    q = critic.apply(p, obs, act)
    assert q.shape == (2, 3) and not bool(jnp.allclose(q[0], q[1]))  # own params per critic
    # each critic has its own encoder: leading axis 2 on the conv kernels
    conv = p["params"]["VmapCritic_0"]["ImageEncoder_0"]["Conv_0"]["kernel"]
    assert conv.shape == (2, 3, 3, 3, 32)
    # the critic sees the state too
    q2 = critic.apply(p, obs.replace(state=obs.state + 1.0), act)
    assert not bool(jnp.allclose(q, q2))
    actor = Actor(4, use_image=True, hidden_dim=32, encoder="code")
    pa = actor.init(jax.random.PRNGKey(0), obs)
    m1, _ = actor.apply(pa, obs)
    m2, _ = actor.apply(pa, obs.replace(state=obs.state + 1.0))
    np.testing.assert_array_equal(m1, m2)  # the actor ignores the state in image mode


def test_bf16_compute_keeps_f32_params_and_outputs():
    obs = _obs()
    critic = TwinCritic(hidden_dim=32, dtype=jnp.bfloat16)
    p = critic.init(jax.random.PRNGKey(0), obs, jnp.zeros((3, 2)))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(p))
    assert critic.apply(p, obs, jnp.zeros((3, 2))).dtype == jnp.float32


def test_bf16_critic_resolves_q_at_the_return_scale():
    # DMfD's Q reaches thousands; a bfloat16 output layer rounds -2400 to steps of 16, which swamps the
    # advantages (beta = 2) that weight the actor loss. The float32 output layer keeps them.
    obs = _obs()
    act = jax.random.uniform(jax.random.PRNGKey(1), (3, 2), minval=-1, maxval=1)
    f32, bf16 = TwinCritic(hidden_dim=32), TwinCritic(hidden_dim=32, dtype=jnp.bfloat16)
    p = jax.tree.map(lambda x: x, f32.init(jax.random.PRNGKey(0), obs, act))  # a mutable copy
    head = p["params"]["VmapCritic_0"]["Dense_0"]  # the output layer [H -> 1] of both critics
    head["bias"] = head["bias"] - 2400.0
    q32, q16 = f32.apply(p, obs, act), bf16.apply(p, obs, act)
    assert float(jnp.min(q32)) < -2390.0
    np.testing.assert_allclose(q16, q32, atol=0.5)


# ------------------------------------------------------------------------------------------------
def _batch(b=16, d=5, a=2, truncated=False, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    o = Observation(state=jax.random.normal(k[0], (b, d)))
    o2 = Observation(state=jax.random.normal(k[1], (b, d)))
    return Transition(obs=o, action=jax.random.uniform(k[2], (b, a), minval=-1, maxval=1),
                      reward=jax.random.normal(k[3], (b,)), next_obs=o2, terminated=jnp.zeros(b, bool),
                      truncated=jnp.full(b, truncated), is_demo=jnp.zeros(b, bool))


def _agent(algo, **kw):
    return make_agent(resolve_agent_config(AgentConfig(hidden_dim=32, batch_size=16, **kw), algo), 2, False)


def test_update_order_and_polyak():
    agent = _agent("dmfd")
    batch = _batch()
    s0 = agent.init(jax.random.PRNGKey(0), batch.obs)
    s1, m = jax.jit(agent.update)(s0, batch, jax.random.PRNGKey(1))
    assert int(s1.steps) == 1
    # target = (1 - tau) target + tau * (updated critic)
    want = jax.tree.map(lambda t, c: 0.995 * t + 0.005 * c, s0.target_critic_params, s1.critic_params)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(s1.target_critic_params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # the reported critic loss is the pre-update loss with the initial critics
    q = agent.critic.apply(s0.critic_params, batch.obs, batch.action)
    assert float(m["critic_loss"]) == pytest.approx(float(losses.critic_loss(q, _target(agent, s0, batch))), rel=1e-5)
    assert float(m["actor_loss"]) == pytest.approx(0.9 * float(m["awac_loss"]) + 0.1 * float(m["entropy_loss"]),
                                                   rel=1e-5)
    assert float(m["alpha"]) == pytest.approx(0.5)


def _target(agent, s, batch, gamma=0.9):
    mean, log_std = agent.actor.apply(s.actor_params, batch.next_obs)
    k_next, _ = jax.random.split(jax.random.PRNGKey(1))
    a = losses.gaussian_sample(k_next, mean, log_std)
    qn = agent.critic.apply(s.target_critic_params, batch.next_obs, a)
    d = 1.0 - (batch.terminated | batch.truncated).astype(jnp.float32)
    return losses.bellman_target(batch.reward, d, qn, gamma)


def test_horizon_is_terminal_for_dmfd_but_not_sac():
    batch = _batch(truncated=True)
    for algo, bootstraps in (("dmfd", False), ("awac", False), ("sac", True)):
        agent = _agent(algo)
        s0 = agent.init(jax.random.PRNGKey(0), batch.obs)
        _, m = agent.update(s0, batch, jax.random.PRNGKey(1))
        at_r = float(m["target"]) == pytest.approx(float(jnp.mean(batch.reward)), abs=1e-6)
        assert at_r != bootstraps, algo


def test_presets_are_configurations():
    assert set(PRESETS) == {"dmfd", "awac", "sac", "sac_lfd"}
    c = resolve_agent_config(AgentConfig(), "dmfd")
    assert (c.entropy_weight, c.entropy_alpha, c.gamma, c.awac_beta, c.tau) == (0.1, 0.5, 0.9, 2.0, 0.005)
    assert resolve_agent_config(AgentConfig(), "awac").entropy_weight == 0.0
    assert resolve_agent_config(AgentConfig(entropy_weight=0.3), "dmfd").entropy_weight == 0.3  # user wins
    batch = _batch()
    agent = _agent("awac")
    s0 = agent.init(jax.random.PRNGKey(0), batch.obs)
    _, m = agent.update(s0, batch, jax.random.PRNGKey(1))
    assert float(m["actor_loss"]) == pytest.approx(float(m["awac_loss"]), rel=1e-6)
    sac = _agent("sac")
    s0 = sac.init(jax.random.PRNGKey(0), batch.obs)
    s1, m = sac.update(s0, batch, jax.random.PRNGKey(1))
    assert float(m["actor_loss"]) == pytest.approx(float(m["entropy_loss"]), rel=1e-6)
    assert float(s1.log_alpha) != float(s0.log_alpha)  # learned temperature
    with pytest.raises(ValueError, match="unknown ALGO"):
        resolve_agent_config(AgentConfig(), "ppo")
    with pytest.raises(ValueError, match="encoder"):
        make_agent(dataclasses.replace(resolve_agent_config(AgentConfig(), "dmfd"), encoder="resnet"), 2, False)


def test_update_is_finite_and_moves_all_networks():
    agent = _agent("dmfd")
    batch = _batch()
    s0 = agent.init(jax.random.PRNGKey(0), batch.obs)
    s1, m = agent.update(s0, batch, jax.random.PRNGKey(1))
    for name in ("actor_params", "critic_params", "target_critic_params"):
        a, b = getattr(s0, name), getattr(s1, name)
        assert not all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))
    assert all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(s1))
    assert all(np.isfinite(float(v)) for v in m.values())


# ------------------------------------------------------------------------------------------------
# BC, DrQ and CURL losses (the baselines of reference_setup.md section 9), against hand-computed values
def test_bc_losses_by_hand():
    mean = jnp.array([[0.5, 0.0], [0.0, 0.0]])
    demo = jnp.array([[0.0, 0.0], [0.0, 1.0]])
    assert float(losses.bc_mse_loss(mean, demo)) == pytest.approx((0.25 + 1.0) / 4)
    log_std = jnp.array([0.0, math.log(0.5)])
    # -log N per row, summed over dims: 0.5 z^2 + log sigma + 0.5 log 2 pi
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    row0 = (0.5 * 0.25 + 0 + half_log_2pi) + (0 + math.log(0.5) + half_log_2pi)
    row1 = (0 + 0 + half_log_2pi) + (0.5 * 4.0 + math.log(0.5) + half_log_2pi)
    assert float(losses.bc_nll_loss(mean, log_std, demo)) == pytest.approx((row0 + row1) / 2, rel=1e-6)


def test_drq_averaged_target_and_critic_loss_by_hand():
    r = jnp.array([1.0, 2.0])
    d = jnp.array([1.0, 0.0])
    # K = 2 views of s': min over critics = [3, 1] and [1, 5]
    q_next = jnp.array([[[3.0, 5.0], [4.0, 1.0]], [[1.0, 5.0], [2.0, 6.0]]])
    # y_1 = [1 + 0.9 * 3, 2] = [3.7, 2];  y_2 = [1 + 0.9 * 1, 2] = [1.9, 2]
    np.testing.assert_allclose(losses.drq_target(r, d, q_next, 0.9), [2.8, 2.0], rtol=1e-6)
    logp = jnp.array([[1.0, 0.0], [3.0, 0.0]])  # entropy backup, alpha 0.5: y_1 = 3.25, y_2 = 0.55 (row 0)
    np.testing.assert_allclose(losses.drq_target(r, d, q_next, 0.9, logp, 0.5), [1.9, 2.0], rtol=1e-6)
    # K = 1 is the plain target
    np.testing.assert_allclose(losses.drq_target(r, d, q_next[:1], 0.9),
                               losses.bellman_target(r, d, q_next[0], 0.9), rtol=1e-6)
    # M = 2 views of s: mean of the two twin-MSE losses (0.5 + 6.5 = 7, 0 + 0 = 0)
    q = jnp.array([[[1.0, 2.0], [3.0, 4.0]], [[1.0, 1.0], [1.0, 1.0]]])
    assert float(losses.drq_critic_loss(q, jnp.array([1.0, 1.0]))) == pytest.approx(3.5)


def test_curl_logits_labels_by_hand():
    z_a = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    z_p = jnp.array([[1.0, 0.0], [0.0, 2.0]])
    w = jnp.array([[1.0, 0.5], [0.0, 1.0]])
    # raw = z_a W z_p^T = [[1, 1], [0, 2]]; minus the row max -> [[0, 0], [-2, 0]]
    logits = losses.curl_logits(z_a, z_p, w)
    np.testing.assert_allclose(logits, [[0.0, 0.0], [-2.0, 0.0]], atol=1e-6)
    # labels = arange(B): row 0 -> col 0 (p = 1/2), row 1 -> col 1 (p = 1 / (1 + e^-2))
    want = 0.5 * (math.log(2.0) + math.log(1.0 + math.exp(-2.0)))
    assert float(losses.curl_loss(logits)) == pytest.approx(want, rel=1e-6)
    # the positives (key encoder) get no gradient; the anchors and W do
    g_a, g_p, g_w = jax.grad(lambda a, p, w: losses.curl_loss(losses.curl_logits(a, p, w)), argnums=(0, 1, 2))(
        z_a, z_p, w)
    assert float(jnp.abs(g_p).sum()) == 0.0 and float(jnp.abs(g_a).sum()) > 0 and float(jnp.abs(g_w).sum()) > 0
