"""agents/extensions.py: DrQ's views and averaged target, the actor reading the critic's encoder, CURL's
momentum key encoder -- one update of each against hand-derived values, and SAC-DrQ / SAC-CURL through
the trainer and learning on 16 px probe images."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import image_batch, probe_train

from dmfd_jax.agents import AgentConfig, losses, make_agent, resolve_agent_config
from dmfd_jax.tasks.probe import make_probe
from dmfd_jax.training.config import TrainConfig, resolve_config
from dmfd_jax.training.trainer import make_train


@pytest.mark.parametrize("algo", ["sac_drq", "sac_curl"])
def test_image_baseline_update(algo):
    c = resolve_agent_config(AgentConfig(hidden_dim=32, batch_size=8), algo)
    agent = make_agent(c, 2, True)
    batch = image_batch()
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


# DrQ's probe p_hat dips in its first chunk, then recovers: with constraints.txt's versions it ends its 2nd chunk
# about where it began and passes the +0.3 only in its 5th, so it gets 5 chunks at the same threshold (the
# expected failure it was at 2 chunks could not fail, so it showed nothing either way)
_PROBE_CHUNKS = {"sac_drq": 5, "sac_curl": 2}


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["sac_drq", "sac_curl"])
def test_image_baselines_learn_probe(algo):
    """Pixels only for the actor (16 px probe images, in-update random shifts): 2,000 env steps (DrQ 5,000), with
    gamma 0.9 for the 10-step probe (the presets' 0.99 is for 75-step tasks; with it sac_curl was seen
    at -0.23 -> -0.05 after 2 chunks, sac_drq at -0.34 -> 0.47)."""
    *_, first, last, m = probe_train(algo, _PROBE_CHUNKS[algo], "image", after=dict(gamma=0.9), hidden_dim=64,
                                      batch_size=32, encoder_channels=16)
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
