"""The remaining baselines (reference_setup.md §9): BC, SAC-BC, SAC-DrQ, SAC-CURL. Losses against
hand-computed values, the presets, one update of each, and short trainings on the probe env."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmfd_jax.agents import ALGOS, BASELINES, PRESETS, AgentConfig, losses, make_agent, resolve_agent_config
from dmfd_jax.data.buffer import Transition
from dmfd_jax.env import Observation
from dmfd_jax.tasks.probe import collect_demos, make_probe, rsi_bank_from_demos
from dmfd_jax.training.config import TrainConfig, resolve_config
from dmfd_jax.training.trainer import make_train


# ------------------------------------------------------------------------------------------------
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


def test_presets_and_unknown_algo():
    assert list(ALGOS) == ["dmfd", "awac", "sac", "sac_lfd", "bc", "sac_bc", "sac_drq", "sac_curl"]
    assert set(PRESETS) == {"dmfd", "awac", "sac", "sac_lfd"} and set(BASELINES) == set(ALGOS) - set(PRESETS)
    bc = resolve_agent_config(AgentConfig(), "bc")
    assert (bc.objective, bc.hidden_dim, bc.batch_size, bc.bc_lr, bc.bc_adam_b1, bc.bc_adam_b2, bc.encoder) == (
        "bc", 512, 512, 5e-4, 0.95, 0.9, "bc")
    drq = resolve_agent_config(AgentConfig(), "sac_drq")
    assert (drq.target_augs, drq.q_augs, drq.batch_size, drq.actor_lr, drq.critic_lr, drq.tau, drq.learn_alpha) == (
        2, 2, 128, 1e-3, 1e-3, 0.01, True)
    curl = resolve_agent_config(AgentConfig(), "sac_curl")
    assert (curl.curl_weight, curl.encoder_tau, curl.encoder, curl.actor_lr) == (1.0, 0.05, "code", 3e-4)
    assert resolve_agent_config(AgentConfig(), "sac_curl", "cloth_fold").actor_lr == 1e-4
    # the SAC family's published settings (reference_setup.md §9), incl. the per-task lr and trainer values
    for algo in ("sac", "sac_lfd", "sac_bc", "sac_drq"):
        a = resolve_agent_config(AgentConfig(), algo, "straighten_rope")
        assert (a.batch_size, a.gamma, a.tau, a.actor_lr, a.actor_update_every, a.learn_alpha, a.entropy_alpha) == (
            128, 0.99, 0.01, 1e-3, 2, True, 0.1), algo
        cfg = resolve_config(TrainConfig(env="straighten_rope", algo=algo, obs_mode="image", budget="paper"))
        assert (cfg.buffer_capacity, cfg.random_steps) == (100_000, 1000), algo
    assert resolve_agent_config(AgentConfig(), "sac", "cloth_fold_diag").actor_lr == 5e-4
    dm = resolve_config(TrainConfig(env="cloth_fold", algo="dmfd", budget="paper"))
    assert (dm.agent.gamma, dm.agent.batch_size, dm.agent.actor_update_every, dm.random_steps, dm.buffer_capacity) == (
        0.9, 256, 1, 0, 2_000_000)
    assert resolve_agent_config(AgentConfig(batch_size=64), "sac_drq").batch_size == 64  # user wins
    assert resolve_agent_config(AgentConfig(), "sac_bc").bc_pretrain_steps > 0
    assert resolve_agent_config(AgentConfig(), "dmfd").target_augs == 0  # the paper's presets are unchanged
    with pytest.raises(ValueError, match="unknown ALGO 'ppo'; valid: dmfd, awac, sac, sac_lfd, bc, sac_bc, sac_drq"):
        resolve_config(TrainConfig(algo="ppo"))
    with pytest.raises(ValueError, match="image method"):
        resolve_config(TrainConfig(algo="sac_drq", obs_mode="state"))
    with pytest.raises(ValueError, match="needs use_demos"):
        resolve_config(TrainConfig(algo="bc", use_demos=False))
    with pytest.raises(ValueError, match="encoder 'code'"):
        make_agent(dataclasses.replace(curl, encoder="paper"), 2, True)


# ------------------------------------------------------------------------------------------------
def _image_batch(b=8, size=16, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 6)
    img = lambda kk: jax.random.randint(kk, (b, size, size, 3), 0, 256).astype(jnp.uint8)  # noqa: E731
    o = Observation(state=jax.random.normal(k[0], (b, 5)), image=img(k[1]))
    o2 = Observation(state=jax.random.normal(k[2], (b, 5)), image=img(k[3]))
    return Transition(obs=o, action=jax.random.uniform(k[4], (b, 2), minval=-1, maxval=1),
                      reward=jax.random.normal(k[5], (b,)), next_obs=o2, terminated=jnp.zeros(b, bool),
                      truncated=jnp.zeros(b, bool), is_demo=jnp.zeros(b, bool))


def test_actor_update_every():
    """SAC's actor / temperature / target critics move on steps 0, 2, 4, ... only; the critics every step."""
    c = resolve_agent_config(AgentConfig(hidden_dim=16, batch_size=8), "sac")
    assert c.actor_update_every == 2
    agent = make_agent(c, 2, False)
    b = _image_batch()
    batch = b.replace(obs=b.obs.replace(image=None), next_obs=b.next_obs.replace(image=None))
    upd = jax.jit(agent.update)
    s0 = agent.init(jax.random.PRNGKey(0), batch.obs)
    s1, m1 = upd(s0, batch, jax.random.PRNGKey(1))
    s2, m2 = upd(s1, batch, jax.random.PRNGKey(2))
    # the skipped step reports NaN for the actor's metrics (same pytree), the critic's as always
    assert jax.tree.structure(m1) == jax.tree.structure(m2)
    assert np.isnan(float(m2["actor_loss"])) and np.isnan(float(m2["awac_loss"]))
    assert np.isfinite(float(m2["critic_loss"])) and np.isfinite(float(m2["alpha"]))
    # under a vmap over seeds the every-k cond runs as a select: the same states
    two = jax.tree.map(lambda x: jnp.stack([x, x]), s1)
    sv, _ = jax.jit(jax.vmap(agent.update, (0, None, None)))(two, batch, jax.random.PRNGKey(2))
    for a, b in zip(jax.tree.leaves(s2), jax.tree.leaves(sv), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[1], rtol=1e-6, atol=1e-7)

    def same(a, b):
        return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))
    assert not same(s0.actor_params, s1.actor_params) and same(s1.actor_params, s2.actor_params)
    assert float(s0.log_alpha) != float(s1.log_alpha) and float(s1.log_alpha) == float(s2.log_alpha)
    assert not same(s0.target_critic_params, s1.target_critic_params)
    assert same(s1.target_critic_params, s2.target_critic_params)
    assert not same(s1.critic_params, s2.critic_params) and int(s2.steps) == 2
    with pytest.raises(ValueError, match="actor_update_every"):
        make_agent(dataclasses.replace(c, actor_update_every=0), 2, False)


def test_random_steps_act_uniformly():
    """The first random_steps env steps ignore the policy (SAC's seed steps)."""
    c = resolve_config(TrainConfig(env="probe", algo="sac", num_envs=4, total_env_steps=8, chunk_env_steps=8,
                                   random_steps=4, updates_per_step=0.0, buffer_capacity=64, eval_every=0,
                                   progress=False,
                                   tensorboard=False, agent=AgentConfig(hidden_dim=16, batch_size=8)))
    assert c.random_steps == 4
    env, params = make_probe(4, "state")
    fns = make_train(c, env, params, None)
    runner = jax.jit(fns.init)(jax.random.PRNGKey(0), params, None)
    runner, _ = jax.jit(fns.train_chunk)(runner, params)
    rows = jax.tree.map(lambda x: x[:8], runner.buffer.data)  # 2 iterations x 4 envs
    # no updates: the policy is the initial one, sigma = e^-3, so its actions lie near its mean
    dev = np.abs(np.asarray(rows.action) - np.asarray(fns.agent.act(runner.agent.actor_params, rows.obs)))
    assert dev[4:].max() < 0.25 and dev[:4].mean() > 0.3, dev
    with pytest.raises(ValueError, match="random_steps"):
        resolve_config(dataclasses.replace(c, random_steps=-1))


@pytest.mark.parametrize("algo", ["sac_drq", "sac_curl"])
def test_image_baseline_update(algo):
    c = resolve_agent_config(AgentConfig(hidden_dim=32, batch_size=8), algo)
    agent = make_agent(c, 2, True)
    batch = _image_batch()
    s0 = agent.init(jax.random.PRNGKey(0), batch.obs)
    s1, m = jax.jit(agent.update)(s0, batch, jax.random.PRNGKey(1))
    assert all(np.isfinite(float(v)) for v in m.values())
    assert all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(s1))
    if algo == "sac_drq":  # the actor acts through the first critic's (updated) encoder
        assert c.actor_encoder == "critic"
        want = jax.tree.map(lambda x: x[0], s1.critic_params["params"]["VmapCritic_0"]["ImageEncoder_0"])
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(s1.actor_params["params"]["ImageEncoder_0"]),
                        strict=True):
            np.testing.assert_array_equal(a, b)
        with pytest.raises(ValueError, match="actor_encoder"):
            make_agent(dataclasses.replace(c, critic_inputs="state"), 2, True)
    if algo == "sac_curl":
        assert "curl_loss" in m and float(m["curl_loss"]) > 0
        assert not bool(jnp.array_equal(s0.aux["w"], s1.aux["w"]))
        # momentum key encoder: k <- (1 - 0.05) k + 0.05 (updated actor encoder)
        enc1 = s1.actor_params["params"]["ImageEncoder_0"]
        want = jax.tree.map(lambda k, q: 0.95 * k + 0.05 * q, s0.aux["key_encoder"]["params"], enc1)
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(s1.aux["key_encoder"]["params"]), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    else:
        # the reported target is DrQ's K = 2 average: view k of s' (per-sample shifts), its own a'_k
        from dmfd_jax.data.buffer import random_shift

        key = jax.random.PRNGKey(1)
        k_next, _ = jax.random.split(key)
        qs, lps = [], []
        for i, kv in enumerate(jax.random.split(jax.random.fold_in(key, 1), 2)):
            nobs = batch.next_obs.replace(image=random_shift(kv, batch.next_obs.image, 2, per_sample=True))
            mean, log_std = agent.actor.apply(s0.actor_params, nobs)
            a = losses.gaussian_sample(k_next if i == 0 else jax.random.fold_in(k_next, i), mean, log_std)
            lps.append(losses.gaussian_log_prob(mean, log_std, a))
            qs.append(agent.critic.apply(s0.target_critic_params, nobs, a))
        y = losses.drq_target(batch.reward, jnp.ones(8), jnp.stack(qs), c.gamma, jnp.stack(lps), jnp.exp(s0.log_alpha))
        assert float(m["target"]) == pytest.approx(float(jnp.mean(y)), rel=1e-4, abs=1e-5)
    with pytest.raises(ValueError, match="image observations"):
        make_agent(c, 2, False)


# ------------------------------------------------------------------------------------------------
def _setup(algo, obs_mode="state", after=None, env_steps=1000, **agent_kw):
    """``agent_kw`` go in before the preset (it fills only fields left at their defaults); ``after``
    replaces agent fields of the resolved config (for values equal to a default, e.g. gamma 0.9);
    ``env_steps`` is the chunk's length (one update per env step)."""
    base = dict(hidden_dim=64, batch_size=64, actor_lr=1e-3, critic_lr=1e-3)
    base.update(agent_kw)
    c = resolve_config(TrainConfig(env="probe", algo=algo, obs_mode=obs_mode, num_envs=4, total_env_steps=env_steps,
                                   chunk_env_steps=env_steps, demo_episodes=16, buffer_capacity=4000, eval_every=0,
                                   random_steps=100,
                                   eval_episodes=16, checkpoint_every=0, progress=False, tensorboard=False,
                                   agent=AgentConfig(**base)))
    if after:
        c = dataclasses.replace(c, agent=dataclasses.replace(c.agent, **after))
    env, params = make_probe(4, obs_mode, image_size=16)
    demos = None
    if c.use_demos:
        demos = collect_demos(env, params, jax.random.PRNGKey(1), c.demo_episodes)
        params = rsi_bank_from_demos(env, demos)
    eval_env, _ = make_probe(16, obs_mode, image_size=16)
    fns = make_train(c, env, params, demos, eval_env)
    return c, fns, params, demos


def _phat(fns, runner, params):
    return float(jax.jit(fns.evaluate)(runner, jax.random.PRNGKey(5), params)["normalized_performance"].mean())


def _train(algo, chunks, obs_mode="state", after=None, env_steps=1000, **agent_kw):
    c, fns, params, demos = _setup(algo, obs_mode, after, env_steps, **agent_kw)
    runner = jax.jit(fns.init)(jax.random.PRNGKey(0), params, demos)
    first = _phat(fns, runner, params)
    chunk = jax.jit(fns.train_chunk)
    for _ in range(chunks):
        runner, m = chunk(runner, params)
    return c, fns, params, demos, runner, first, _phat(fns, runner, params), m


def test_bc_reproduces_expert_and_ignores_online_rows():
    c, fns, params, demos, runner, first, last, m = _train("bc", 1, batch_size=128)
    assert c.protect_demos and c.agent.objective == "bc"
    act = fns.agent.act(runner.agent.actor_params, Observation(state=demos.obs.state))
    err = jnp.abs(act - demos.action)
    assert float(err.mean()) < 0.05 and float(jnp.quantile(err, 0.95)) < 0.15, (float(err.mean()),)
    assert last > first + 0.5 and last > 0.9, (first, last)
    # the demo rows are still at the front (protected) and only they were sampled (size = protected)
    n = demos.action.shape[0]
    assert int(runner.buffer.protected) == n
    np.testing.assert_array_equal(runner.buffer.data.action[:n], demos.action)


@pytest.mark.slow
def test_bc_image_learns_probe():
    """BC-image (the reference's 3-conv BC CNN) clones the expert from 16 px probe images in 200 updates
    (kept short: the gradients of its 4 x 4 convolutions are costly on a CPU)."""
    c, fns, params, demos, runner, first, last, m = _train("bc", 1, "image", batch_size=32, env_steps=200)
    assert c.agent.encoder == "bc" and "ImageEncoder_0" in runner.agent.actor_params["params"]
    assert last > first + 0.3, (first, last)


def test_sac_bc_starts_from_bc_actor():
    c, fns, params, demos = _setup("sac_bc", bc_pretrain_steps=300, bc_batch_size=64)
    r_bc = jax.jit(fns.init)(jax.random.PRNGKey(0), params, demos)
    _, fns0, _, _ = _setup("sac_lfd")
    r_rand = jax.jit(fns0.init)(jax.random.PRNGKey(0), params, demos)
    p_bc, p_rand = _phat(fns, r_bc, params), _phat(fns0, r_rand, params)
    assert p_bc > p_rand + 0.5 and p_bc > 0.9, (p_bc, p_rand)
    # then SAC fine-tunes it and stays well above the untrained actor
    r, _ = jax.jit(fns.train_chunk)(r_bc, params)
    assert _phat(fns, r, params) > p_rand + 0.4


@pytest.mark.parametrize("algo", ["awac", "sac", "sac_lfd"])
def test_state_baselines_improve_on_probe(algo):
    """One 1,000-step chunk on the state probe: each RL configuration beats its first evaluation."""
    *_, first, last, m = _train(algo, 1)
    assert all(np.isfinite(float(v)) for v in m.values())
    assert last > first + 0.3, (first, last)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["sac_drq", "sac_curl"])
def test_image_baselines_learn_probe(algo):
    """Pixels only for the actor (16 px probe images, in-update random shifts): 2,000 env steps, with
    gamma 0.9 for the 10-step probe (the presets' 0.99 is for 75-step tasks; with it sac_curl was seen
    at -0.23 -> -0.05 after 2 chunks, sac_drq at -0.34 -> 0.47)."""
    *_, first, last, m = _train(algo, 2, "image", after=dict(gamma=0.9), hidden_dim=64, batch_size=32)
    assert all(np.isfinite(float(v)) for v in m.values())
    assert last > first + 0.3, (first, last)


@pytest.mark.parametrize("algo", [pytest.param("sac_drq", marks=pytest.mark.slow), "sac_curl"])
def test_image_baselines_train_chunk_runs(algo):
    """Through the trainer (buffer crop off, the update draws the views); sac_drq compiles ~1 min on CPU."""
    c = resolve_config(TrainConfig(env="probe", algo=algo, obs_mode="image", num_envs=4, total_env_steps=8,
                                   chunk_env_steps=8, demo_episodes=4, buffer_capacity=200, eval_every=0,
                                   eval_episodes=4, checkpoint_every=0, progress=False, tensorboard=False,
                                   agent=AgentConfig(hidden_dim=16, batch_size=8)))
    env, params = make_probe(4, "image", image_size=16)
    fns = make_train(c, env, params, None)
    runner = jax.jit(fns.init)(jax.random.PRNGKey(0), params, None)
    runner, m = jax.jit(fns.train_chunk)(runner, params)
    assert int(runner.agent.steps) == 8 and all(np.isfinite(float(v)) for v in m.values())
