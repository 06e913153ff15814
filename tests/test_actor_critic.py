"""agents/actor_critic.py: the one actor-critic update -- every-k slow steps (SAC's actor / temperature /
targets), SAC's uniform seed steps, and a short training of each state RL configuration on the probe env."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import image_batch, probe_setup, probe_train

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


@pytest.mark.parametrize("kernel,strides,padding", [((3, 3), (1, 1), "VALID"), ((3, 3), (2, 2), "VALID"),
                                                    ((4, 4), (2, 2), ((1, 1), (1, 1)))])
def test_matmul_conv_is_nn_conv_with_the_same_parameters(kernel, strides, padding):
    # the matmul form is a drop-in for the encoders' nn.Conv: same parameter tree and initial values from the
    # same key, and the same function of them (up to float32 rounding), also vmapped over parameter sets as the
    # twin critics and the seeds are
    from dmfd_jax.agents.networks import MatmulConv, conv_layer

    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 13, 11, 3))  # [set, batch, H, W, C]
    ref = conv_layer("xla", 7, kernel, strides, padding, jnp.float32, "Conv_0")
    mm = conv_layer("matmul", 7, kernel, strides, padding, jnp.float32, "Conv_0")
    assert isinstance(mm, MatmulConv)
    p_ref = jax.vmap(lambda k: ref.init(k, x[0]))(jax.random.split(jax.random.PRNGKey(1), 2))
    p_mm = jax.vmap(lambda k: mm.init(k, x[0]))(jax.random.split(jax.random.PRNGKey(1), 2))
    assert jax.tree.structure(p_ref) == jax.tree.structure(p_mm)
    for a, b in zip(jax.tree.leaves(p_ref), jax.tree.leaves(p_mm), strict=True):
        np.testing.assert_array_equal(a, b)
    p_mm = jax.tree.map(lambda v: v + 0.1, p_mm)  # a non-zero bias too
    y_ref = jax.vmap(ref.apply)(p_mm, x)
    y_mm = jax.vmap(mm.apply)(p_mm, x)
    assert y_ref.shape == y_mm.shape
    np.testing.assert_allclose(y_mm, y_ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("encoder", ["paper", "code", "bc"])
def test_agents_with_either_conv_share_their_parameters_and_act_alike(encoder):
    # a checkpoint of one conv choice loads into the other: AgentConfig.conv changes how, not what, is computed
    from dmfd_jax.agents.networks import MatmulConv

    batch = image_batch(b=4, size=32)
    agents = [make_agent(resolve_agent_config(AgentConfig(encoder=encoder, conv=conv, hidden_dim=32,
                                                          encoder_channels=4), "dmfd", "probe"), 2, True)
              for conv in ("xla", "matmul")]
    states = [a.init(jax.random.PRNGKey(3), batch.obs) for a in agents]
    for a, b in zip(jax.tree.leaves(states[0].actor_params), jax.tree.leaves(states[1].actor_params), strict=True):
        np.testing.assert_array_equal(a, b)
    acts = [a.act(s.actor_params, batch.obs) for a, s in zip(agents, states, strict=True)]
    np.testing.assert_allclose(acts[0], acts[1], rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(states[0].critic_params), jax.tree.leaves(states[1].critic_params), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="padding 'VALID' or"):
        MatmulConv(4, (3, 3), padding="SAME").init(jax.random.PRNGKey(0), batch.obs.image[..., :1].astype(jnp.float32))
    with pytest.raises(ValueError, match="unknown conv 'fft'"):
        make_agent(resolve_agent_config(AgentConfig(conv="fft"), "dmfd", "probe"), 2, True)


def _leaves_equal(a, b, rtol=0.0, atol=0.0):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


@pytest.mark.parametrize("algo", ["dmfd", "bc"])
def test_averaged_actor_is_the_polyak_average_the_policy_uses(algo):
    """actor_ema: avg' = ema * actor' + (1 - ema) * avg after every update, from avg = actor at init; what
    evaluations and saved policies read (policy_params). Off (0, the paper's) there is no average at all, so the
    state keeps the leaves, and the checkpoints the layout, they had without the field."""
    from dmfd_jax.agents.dmfd import policy_params

    b = image_batch()
    batch = b.replace(obs=b.obs.replace(image=None), next_obs=b.next_obs.replace(image=None))
    base = resolve_agent_config(AgentConfig(hidden_dim=16, batch_size=8, obs_norm=True), algo)
    assert base.actor_ema == 0.0 and "obs_norm" in make_agent(base, 2, False).init(
        jax.random.PRNGKey(0), image_batch().obs.replace(image=None)).actor_params
    off = make_agent(base, 2, False)
    s_off = off.init(jax.random.PRNGKey(0), batch.obs)
    assert s_off.averaged_actor is None and policy_params(s_off) is s_off.actor_params
    agent = make_agent(dataclasses.replace(base, actor_ema=0.25), 2, False)
    s0 = agent.init(jax.random.PRNGKey(0), batch.obs)
    assert len(jax.tree.leaves(s0)) == len(jax.tree.leaves(s_off)) + len(jax.tree.leaves(s0.actor_params))
    _leaves_equal(s0.averaged_actor, s0.actor_params)
    s1, _ = jax.jit(agent.update)(s0, batch, jax.random.PRNGKey(1))
    s2, _ = jax.jit(agent.update)(s1, batch, jax.random.PRNGKey(2))
    want = jax.tree.map(lambda a0, a1, a2: 0.25 * a2 + 0.75 * (0.25 * a1 + 0.75 * a0),
                        s0.actor_params, s1.actor_params, s2.actor_params)
    _leaves_equal(s2.averaged_actor, want, rtol=1e-5, atol=1e-7)
    for k in s2.actor_params:  # obs_norm's constants are copied, not averaged: rounding cannot move them
        if k != "params":
            _leaves_equal(s2.averaged_actor[k], s2.actor_params[k])
    assert policy_params(s2) is s2.averaged_actor
    assert not all(np.allclose(np.asarray(x), np.asarray(y))
                   for x, y in zip(jax.tree.leaves(s2.averaged_actor), jax.tree.leaves(s2.actor_params), strict=True))
    # the trained actor itself is the one without the average
    s_off2, _ = jax.jit(off.update)(jax.jit(off.update)(s_off, batch, jax.random.PRNGKey(1))[0], batch,
                                    jax.random.PRNGKey(2))
    _leaves_equal(s_off2.actor_params, s2.actor_params)
    with pytest.raises(ValueError, match="actor_ema"):
        make_agent(dataclasses.replace(base, actor_ema=-0.1), 2, False)


def test_evaluation_reads_the_averaged_actor():
    """The trainer's evaluation acts with policy_params: an average set apart from the actor changes it."""
    c = resolve_config(TrainConfig(env="probe", algo="dmfd", num_envs=4, total_env_steps=8, chunk_env_steps=8,
                                   demo_episodes=4, buffer_capacity=64, eval_every=0, eval_episodes=4,
                                   progress=False, tensorboard=False,
                                   agent=AgentConfig(hidden_dim=16, batch_size=8, actor_ema=0.5)))
    env, params, demos = probe_setup(c)
    fns = make_train(c, env, params, demos)
    runner = jax.jit(fns.init)(jax.random.PRNGKey(0), params, demos)
    key = jax.random.PRNGKey(3)
    same = jax.jit(fns.evaluate)(runner, key, params)["normalized_performance"]
    moved = runner.replace(agent=runner.agent.replace(
        averaged_actor=jax.tree.map(lambda x: x + 1.0, runner.agent.averaged_actor)))
    other = jax.jit(fns.evaluate)(moved, key, params)["normalized_performance"]
    assert not np.allclose(np.asarray(same), np.asarray(other))
