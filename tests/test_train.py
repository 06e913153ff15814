"""Trainer on the probe env: env contract, RSI mask, Q -> r, learning beats random, bitwise resume,
retrace guard, checkpoint errors, bad-settings errors and the CLI scripts."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load_script, probe_setup, small_config

from dmfd_jax.agents import AgentConfig
from dmfd_jax.tasks.probe import make_probe
from dmfd_jax.training.checkpoint import Checkpointer, CheckpointError
from dmfd_jax.training.config import TrainConfig, resolve_config
from dmfd_jax.training.loop import train
from dmfd_jax.training.trainer import evaluate_policy, jitted_train, make_train, rsi_mask

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------------------------
def test_probe_env_contract():
    env, params = make_probe(3, "image", horizon=4, image_size=16)
    state, ts = env.reset(jax.random.PRNGKey(0), params)
    assert ts.obs.state.shape == (3, env.state_dim) and ts.obs.state.dtype == jnp.float32
    assert ts.obs.image.shape == (3, 16, 16, 3) and ts.obs.image.dtype == jnp.uint8
    for t in range(4):
        state, ts = env.step(jax.random.PRNGKey(t), state, jnp.ones((3, 2)), params)
        assert ts.reward.shape == (3,) and bool(jnp.all(ts.truncated == (t == 3)))
        np.testing.assert_allclose(ts.reward, -jnp.linalg.norm(state.x - state.g, axis=-1), rtol=1e-6)
    assert not bool(ts.terminated.any())
    # reset_where replaces only finished envs
    done_ts = ts.replace(truncated=jnp.array([True, False, True]))
    s2, ts2 = env.reset_where(jax.random.PRNGKey(9), state, done_ts, params)
    assert s2.t.tolist() == [0, 4, 0]
    # the reset envs start afresh, env 1 keeps its own (not finished) timestep
    assert ts2.truncated.tolist() == [False, False, False]
    np.testing.assert_array_equal(ts2.obs.state[1], done_ts.obs.state[1])
    np.testing.assert_array_equal(s2.x[1], state.x[1])
    # RSI restarts from the bank (mid-episode time steps of demo states)
    s3, ts3 = env.reset_where(jax.random.PRNGKey(9), state, done_ts, params, jnp.array([True, True, False]))
    assert bool(s3.rsi[0]) and not bool(s3.rsi[1]) and not bool(s3.rsi[2])
    bank = {(float(a), float(b)) for a, b in np.asarray(params.rsi_x)}
    assert (float(s3.x[0, 0]), float(s3.x[0, 1])) in bank
    # the expert solves it
    env1, p1 = make_probe(16, "state")
    res = evaluate_policy(env1, p1, lambda o, k: jnp.clip((o.state[:, 2:4] - o.state[:, :2]) / 0.25, -1, 1),
                          jax.random.PRNGKey(0))
    assert float(res["normalized_performance"].mean()) > 0.99


def test_rsi_mask_bernoulli_on_finished_envs_only():
    done = jnp.arange(20000) % 2 == 0
    m = rsi_mask(jax.random.PRNGKey(0), done, 0.3)
    assert not bool(m[~done].any())
    assert float(m[done].mean()) == pytest.approx(0.3, abs=0.015)
    assert not bool(rsi_mask(jax.random.PRNGKey(0), done, 0.0).any())


def test_critic_learns_constant_reward():
    """One-step episodes with reward 1 everywhere: Q(s, a) -> r (terminal at the horizon)."""
    c = small_config(num_seeds=1, total_env_steps=800, chunk_env_steps=400, checkpoint_every=0,
                     agent=AgentConfig(hidden_dim=64, batch_size=64, critic_lr=1e-3))
    env, params, demos = probe_setup(c, horizon=1, constant_reward=1.0)
    res = train(c, env, params, demos)
    seed0 = jax.tree.map(lambda x: x[0], res.runner)
    n = int(seed0.buffer.size)
    rows = jax.tree.map(lambda x: x[n - 256:n], seed0.buffer.data)  # the newest (online) transitions
    assert not bool(rows.is_demo.any())
    q = make_train(c, env, params, demos).agent.critic.apply(seed0.agent.critic_params, rows.obs, rows.action)
    assert float(jnp.max(jnp.abs(q - 1.0))) < 0.25 and float(jnp.mean(jnp.abs(q - 1.0))) < 0.05


def test_end_to_end_beats_random():
    c = small_config(total_env_steps=1200, eval_every=1200, checkpoint_every=0)
    env, params, demos = probe_setup(c)
    eval_env, _ = make_probe(16, "state")
    res = train(c, env, params, demos, eval_env=eval_env)
    learned = np.asarray(res.history[-1]["eval_seed_means"])
    rand = evaluate_policy(eval_env, params, lambda o, k: jax.random.uniform(k, (16, 2), minval=-1, maxval=1),
                           jax.random.PRNGKey(3))["normalized_performance"]
    assert learned.shape == (2,)
    assert learned.min() > float(rand.mean()) + 0.4, (learned, float(rand.mean()))
    episodes = np.asarray(res.history[-1]["eval_phat"])  # every episode of every seed, for Table I's quartiles
    assert episodes.shape == (2, 16) and np.allclose(episodes.mean(axis=1), learned)
    # RSI: about rsi_prob = 0.2 of the finished episodes restarted from demo states
    assert res.metrics["episodes"] > 0 and 0.03 < res.metrics["rsi_fraction"] < 0.45


def test_image_mode_runs():
    c = small_config(obs_mode="image", num_seeds=1, total_env_steps=40, chunk_env_steps=40, checkpoint_every=0,
                     agent=AgentConfig(hidden_dim=32, batch_size=8, encoder="code"))
    env, params, demos = probe_setup(c, image_size=16)
    fns = make_train(c, env, params, demos)
    runner = jax.jit(fns.init)(jax.random.PRNGKey(0), params, demos)
    assert runner.buffer.data.obs.image.dtype == jnp.uint8
    runner, m = jax.jit(fns.train_chunk)(runner, params)
    assert all(np.isfinite(float(v)) for v in m.values())
    assert int(runner.agent.steps) == 40


def test_retrace_guard():
    """train_chunk is wrapped in a retrace guard (max_traces, n=1): repeated chunks and a second run
    handed the same trainer reuse one compiled program."""
    c = small_config(total_env_steps=600, checkpoint_every=0)
    env, params, demos = probe_setup(c)
    trainer = jitted_train(c, env)
    for _ in range(2):
        res = train(c, env, params, demos, trainer=trainer)
        assert res.chunks_done == 3
    assert trainer.train_chunk._cache_size() == 1
    with pytest.raises(ValueError, match="another configuration"):
        train(dataclasses.replace(c, rsi_prob=0.0), env, params, demos, trainer=trainer)
    fns = make_train(c, env, params, demos)
    guarded = jax.jit(chex.assert_max_traces(fns.train_chunk, n=1))
    runner = fns.init(jax.random.PRNGKey(0), params, demos)
    guarded.lower(runner, params)
    with pytest.raises(AssertionError):  # the guard fires on a retrace (here: forced by new shapes)
        guarded.lower(runner, jax.tree.map(lambda x: x[:5], params))


def test_offline_entropy_weight_makes_the_offline_phase_awacs():
    """With offline_entropy_weight 0, DMfD's offline phase is AWAC's update for update (the presets differ only
    by w_E there): the same networks after it, bit for bit; with DMfD's own w_E they differ."""
    def offline_state(algo, **kw):
        c = small_config(algo=algo, num_seeds=1, offline_updates=30, **kw)
        env, params, demos = probe_setup(c)
        return jax.jit(make_train(c, env, params, demos).init)(jax.random.PRNGKey(3), params, demos).agent

    awac = offline_state("awac")
    same = offline_state("dmfd", offline_entropy_weight=0.0)
    own = offline_state("dmfd")
    chex.assert_trees_all_equal(same.actor_params, awac.actor_params)
    chex.assert_trees_all_equal(same.critic_params, awac.critic_params)
    assert any(bool(jnp.any(a != b)) for a, b in zip(jax.tree.leaves(own.actor_params),
                                                      jax.tree.leaves(awac.actor_params), strict=True))
    with pytest.raises(ValueError, match="offline_entropy_weight must be in"):
        small_config(offline_entropy_weight=1.5)


def test_bitwise_resume(tmp_path):
    c = small_config(total_env_steps=800, chunk_env_steps=200, checkpoint_every=200)
    env, params, demos = probe_setup(c)
    trainer = jitted_train(c, env)  # the three runs share one set of compiled programs
    full = train(c, env, params, demos, checkpointer=Checkpointer(tmp_path / "a"), trainer=trainer)
    ck = Checkpointer(tmp_path / "b", max_to_keep=2)
    part = train(c, env, params, demos, checkpointer=ck, stop_after_chunks=2, trainer=trainer)  # "interrupted"
    assert part.chunks_done == 2 and ck.latest_step() == 400
    resumed = train(c, env, params, demos, checkpointer=Checkpointer(tmp_path / "b", max_to_keep=2), trainer=trainer)
    assert resumed.chunks_done == 4
    for a, b in zip(jax.tree.leaves(full.runner), jax.tree.leaves(resumed.runner), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert Checkpointer(tmp_path / "b").steps() == [600, 800]  # keeps the last few
    cfg = Checkpointer(tmp_path / "b").read_config()
    assert cfg["algo"] == "dmfd" and cfg["agent"]["hidden_dim"] == 64  # self-describing
    # resuming with another config is refused
    other = dataclasses.replace(c, agent=dataclasses.replace(c.agent, hidden_dim=32))
    with pytest.raises(CheckpointError, match="hidden_dim"):
        train(other, env, params, demos, checkpointer=Checkpointer(tmp_path / "b"))


def test_corrupted_checkpoints_give_clear_errors(tmp_path):
    ck = Checkpointer(tmp_path / "c")
    state = {"w": jnp.arange(1000.0), "b": jnp.ones((3, 3), jnp.int32)}
    ck.save(10, state, {"algo": "dmfd"})
    restored, cfg, step = ck.restore(state)
    assert step == 10 and cfg == {"algo": "dmfd"}
    np.testing.assert_array_equal(restored["w"], state["w"])
    root = ck.step_dir(10)
    files = sorted((os.path.getsize(os.path.join(d, f)), os.path.join(d, f)) for d, _, fs in os.walk(root)
                   for f in fs if f != "dmfd_manifest.json")
    victim = files[-1][1]
    with open(victim, "r+b") as f:  # flip bytes, same size
        f.seek(0)
        b = f.read(4)
        f.seek(0)
        f.write(bytes(x ^ 0xFF for x in b))
    with pytest.raises(CheckpointError, match="corrupted"):
        ck.restore(state)
    with open(victim, "r+b") as f:
        f.truncate(max(os.path.getsize(victim) // 2, 1))
    with pytest.raises(CheckpointError, match="truncated"):
        ck.restore(state)
    os.remove(os.path.join(root, "dmfd_manifest.json"))
    with pytest.raises(CheckpointError, match="incomplete"):
        ck.restore(state)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        Checkpointer(tmp_path / "empty").restore(state)


# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kw,msg", [
    (dict(env="no_such_env"), "unknown environment 'no_such_env'"),
    (dict(algo="ppo"), "unknown ALGO 'ppo'; valid: dmfd, awac, sac, sac_lfd"),
    (dict(total_env_steps=-5), "total_env_steps must be > 0"),
    (dict(env="probe_state", obs_mode="image"), "has no 'image' observations"),
    (dict(num_envs=3, chunk_env_steps=200), "multiple of num_envs"),
])
def test_bad_settings_one_line_error(kw, msg, capsys):
    script = load_script("train")
    with pytest.raises(SystemExit) as exc:
        script.main(TrainConfig(**kw))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and msg in err and "\n" not in err


def test_cli_train_then_eval(tmp_path):
    run_dir = str(tmp_path / "run")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    args = [sys.executable, os.path.join(ROOT, "experiments", "train.py"), "--env", "probe", "--num-envs", "4",
            "--total-env-steps", "80", "--chunk-env-steps", "40", "--eval-every", "40", "--eval-episodes", "4",
            "--num-seeds", "2", "--demo-episodes", "8", "--buffer-capacity", "1000", "--agent.hidden-dim", "16",
            "--agent.batch-size", "8", "--run-dir", run_dir, "--no-progress"]
    out = subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "final p_hat(H)" in out.stdout
    for f in ("train.jsonl", "train.csv", "eval.jsonl", "eval.csv", "config.json", "final_eval.json",
              "learning_curve.png", "final_policy.gif", "final_policy_seed1.gif"):  # a video per seed
        assert os.path.exists(os.path.join(run_dir, f)), f
    ev = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "eval.py"), "--run-dir", run_dir,
                         "--episodes", "4", "--eval-seeds", "100", "201"], capture_output=True, text=True, env=env,
                        timeout=300)
    assert ev.returncode == 0, ev.stderr[-2000:]
    res = json.load(open(os.path.join(run_dir, "final_eval_protocol.json")))
    assert res["pooled"]["n"] == 16 and set(res["pooled"]) >= {"mean", "std", "median", "q25", "q75"}
    assert [os.path.basename(g) for g in res["gifs"]] == ["final_policy.gif", "final_policy_seed1.gif"]


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("inputs", ["image+state", "image", "state"])
def test_critic_inputs_ablation(inputs):
    """The critic-input ablation (paper Fig. 4): the critic's parameters show what it reads, and a
    critic without the image gives the same Q for two observations that differ only in the image."""
    from dmfd_jax.agents import make_agent
    from dmfd_jax.env import Observation

    c = resolve_config(TrainConfig(env="probe", obs_mode="image", agent=AgentConfig(hidden_dim=16,
                                                                                    critic_inputs=inputs)))
    agent = make_agent(c.agent, 2, True)
    rng = np.random.default_rng(0)
    obs = Observation(state=jnp.asarray(rng.normal(size=(3, 5)), jnp.float32),
                      image=jnp.asarray(rng.integers(0, 255, (3, 16, 16, 3)), jnp.uint8))
    st = agent.init(jax.random.PRNGKey(0), obs)
    a = jnp.zeros((3, 2))
    names = str(jax.tree_util.tree_structure(st.critic_params))
    assert ("ImageEncoder" in names) == (inputs != "state")
    q = agent.critic.apply(st.critic_params, obs, a)
    q_img = agent.critic.apply(st.critic_params, obs.replace(image=255 - obs.image), a)
    q_state = agent.critic.apply(st.critic_params, obs.replace(state=obs.state + 1.0), a)
    assert bool(jnp.allclose(q, q_img)) == (inputs == "state")
    assert bool(jnp.allclose(q, q_state)) == (inputs == "image")
    with pytest.raises(ValueError, match="critic_inputs"):
        make_agent(dataclasses.replace(c.agent, critic_inputs="depth"), 2, True)
    if inputs == "image":
        with pytest.raises(ValueError, match="needs image observations"):
            make_agent(c.agent, 2, False)


def test_demo_copies():
    from dmfd_jax.training.inputs import get_demos, repeat_demos

    c = small_config(demo_episodes=4, demo_copies=3)
    env, params = make_probe(c.num_envs, "state")
    demos, _ = get_demos(c, env, params)
    one, _ = get_demos(dataclasses.replace(c, demo_copies=1), env, params)
    n = one.action.shape[0]
    assert demos.action.shape[0] == 3 * n
    for k in range(3):
        np.testing.assert_array_equal(demos.action[k * n:(k + 1) * n], one.action)
    with pytest.raises(ValueError, match="demo_copies"):
        small_config(demo_copies=0)
    with pytest.raises(ValueError, match="demo_copies"):
        repeat_demos(one, 0)


def test_two_demo_counts_in_one_process():
    """Another demo count is another RSI-bank shape: a second run must get its own compiled program
    (it used to share the memoised chunk, which then retraced and tripped the guard)."""
    for n in (4, 8):
        c = small_config(demo_episodes=n, num_seeds=1, total_env_steps=8, chunk_env_steps=8, checkpoint_every=0,
                         agent=AgentConfig(hidden_dim=16, batch_size=8))
        env, params, demos = probe_setup(c)
        res = train(c, env, params, demos)
        assert res.chunks_done == 1
