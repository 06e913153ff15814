"""Helpers shared by the tests (not a test module: tests import this, never each other): the small
probe-env training settings, and the experiments/ scripts loaded as modules without touching sys.path."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import jax

from dmfd_jax.agents import AgentConfig
from dmfd_jax.tasks.probe import collect_demos, make_probe, rsi_bank_from_demos
from dmfd_jax.training.config import TrainConfig, resolve_config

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
