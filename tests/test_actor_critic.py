"""agents/actor_critic.py: the one actor-critic update -- every-k slow steps (SAC's actor / temperature /
targets), SAC's uniform seed steps, and a short training of each state RL configuration on the probe env."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import image_batch, probe_train

from dmfd_jax.agents import AgentConfig, make_agent, resolve_agent_config
from dmfd_jax.tasks.probe import make_probe
from dmfd_jax.training.config import TrainConfig, resolve_config
from dmfd_jax.training.trainer import make_train


def test_actor_update_every():
    """SAC's actor / temperature / target critics move on steps 0, 2, 4, ... only; the critics every step."""
    c = resolve_agent_config(AgentConfig(hidden_dim=16, batch_size=8), "sac")
    assert c.actor_update_every == 2
    agent = make_agent(c, 2, False)
    b = image_batch()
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


@pytest.mark.parametrize("algo", ["awac", "sac", "sac_lfd"])
def test_state_baselines_improve_on_probe(algo):
    """One 1,000-step chunk on the state probe: each RL configuration beats its first evaluation."""
    *_, first, last, m = probe_train(algo, 1)
    assert all(np.isfinite(float(v)) for v in m.values())
    assert last > first + 0.3, (first, last)
