"""Helpers shared by the tests (not a test module: tests import this, never each other): the small
probe-env training settings, short probe trainings of any ALGO, a random image batch, and the
experiments/ scripts loaded as modules without touching sys.path."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from dmfd_jax.agents import AgentConfig
from dmfd_jax.data.buffer import Transition
from dmfd_jax.env import Observation
from dmfd_jax.tasks.probe import collect_demos, make_probe, rsi_bank_from_demos
from dmfd_jax.training.config import TrainConfig, resolve_config
from dmfd_jax.training.trainer import make_train

ROOT = Path(__file__).resolve().parents[1]


def small_config(**kw) -> TrainConfig:
    base = dict(env="probe", algo="dmfd", num_envs=4, total_env_steps=400, chunk_env_steps=200, num_seeds=2,
                demo_episodes=16, buffer_capacity=3000, eval_every=0, eval_episodes=8, checkpoint_every=200,
                progress=False, tensorboard=False, agent=AgentConfig(hidden_dim=64, batch_size=32))
    base.update(kw)
    return resolve_config(TrainConfig(**base))


def probe_setup(c: TrainConfig, **env_kw):
    env, params = make_probe(c.num_envs, c.obs_mode, **env_kw)
    demos = None
    if c.use_demos:
        demos = collect_demos(env, params, jax.random.PRNGKey(1), c.demo_episodes)
        params = rsi_bank_from_demos(env, demos)
    return env, params, demos


def load_script(name: str):
    """experiments/<name>.py as a module (``exp_<name>``; loaded once per process)."""
    mod_name = f"exp_{name}"
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    spec = importlib.util.spec_from_file_location(mod_name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = mod
    spec.loader.exec_module(mod)
    return mod


def image_batch(b=8, size=16, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 6)
    img = lambda kk: jax.random.randint(kk, (b, size, size, 3), 0, 256).astype(jnp.uint8)  # noqa: E731
    o = Observation(state=jax.random.normal(k[0], (b, 5)), image=img(k[1]))
    o2 = Observation(state=jax.random.normal(k[2], (b, 5)), image=img(k[3]))
    return Transition(obs=o, action=jax.random.uniform(k[4], (b, 2), minval=-1, maxval=1),
                      reward=jax.random.normal(k[5], (b,)), next_obs=o2, terminated=jnp.zeros(b, bool),
                      truncated=jnp.zeros(b, bool), is_demo=jnp.zeros(b, bool))


def probe_train_setup(algo, obs_mode="state", after=None, env_steps=1000, **agent_kw):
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
    env, params, demos = probe_setup(c, image_size=16)
    eval_env, _ = make_probe(16, obs_mode, image_size=16)
    fns = make_train(c, env, params, demos, eval_env)
    return c, fns, params, demos


def probe_phat(fns, runner, params):
    return float(jax.jit(fns.evaluate)(runner, jax.random.PRNGKey(5), params)["normalized_performance"].mean())


def probe_train(algo, chunks, obs_mode="state", after=None, env_steps=1000, **agent_kw):
    c, fns, params, demos = probe_train_setup(algo, obs_mode, after, env_steps, **agent_kw)
    runner = jax.jit(fns.init)(jax.random.PRNGKey(0), params, demos)
    first = probe_phat(fns, runner, params)
    chunk = jax.jit(fns.train_chunk)
    for _ in range(chunks):
        runner, m = chunk(runner, params)
    return c, fns, params, demos, runner, first, probe_phat(fns, runner, params), m
