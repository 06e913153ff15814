"""Gradient updates/s and env steps/s of the vmapped DMfD trainer (compile excluded), on the
probe env (so the number is the agent's cost, not the simulator's) or on a real task.

    python experiments/bench_train.py                                   # paper-size state agent
    python experiments/bench_train.py --obs-mode image --image-size 32  # paper image agent
    python experiments/bench_train.py --env cloth_fold --obs-mode image # with the simulator

Writes a JSON record to experiments/results/bench_train_<tag>.json.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time

import jax
import numpy as np

from dmfd_jax.agents import AgentConfig
from dmfd_jax.train import TrainConfig, get_demos, jitted_train, make_env, resolve_config, seed_keys


@dataclasses.dataclass(frozen=True)
class BenchArgs:
    """Benchmark the trainer."""

    env: str = "probe"
    """Environment (probe: agent cost only)."""
    obs_mode: str = "state"
    """state or image."""
    num_envs: int = 50
    """Parallel envs (the paper's 50 steps then 50 updates)."""
    num_seeds: int = 1
    """Seeds vmapped in one program."""
    chunk_env_steps: int = 500
    """Env steps per timed chunk."""
    chunks: int = 3
    """Timed chunks (after one untimed compile chunk)."""
    hidden_dim: int = 1024
    """Actor/critic width."""
    batch_size: int = 256
    """Batch size."""
    encoder: str = "paper"
    """Image encoder: paper or code."""
    compute_dtype: str = "float32"
    """float32 or bfloat16."""
    image_size: int = 32
    """Probe image size (image mode)."""
    buffer_capacity: int = 100_000
    """Replay capacity."""
    demo_episodes: int = 100
    """Demo episodes pre-filled."""
    tag: str = ""
    """Suffix of the output file name."""


def main(a: BenchArgs) -> dict:
    cfg = resolve_config(TrainConfig(
        env=a.env, obs_mode=a.obs_mode, num_envs=a.num_envs, num_seeds=a.num_seeds, chunk_env_steps=a.chunk_env_steps,
        total_env_steps=a.chunk_env_steps * (a.chunks + 1), buffer_capacity=a.buffer_capacity,
        demo_episodes=a.demo_episodes, progress=False, tensorboard=False,
        agent=AgentConfig(hidden_dim=a.hidden_dim, batch_size=a.batch_size, encoder=a.encoder,
                          compute_dtype=a.compute_dtype)))
    if a.env == "probe":
        from dmfd_jax.agents.probe_env import make_probe

        env, params = make_probe(a.num_envs, a.obs_mode, image_size=a.image_size)
    else:
        env, params = make_env(a.env, a.num_envs, a.obs_mode)
    demos, params = get_demos(cfg, env, params)
    init_v, chunk_v, _ = jitted_train(cfg, env)
    t0 = time.perf_counter()
    runner = init_v(seed_keys(cfg), params, demos)
    runner, m = chunk_v(runner, params)
    jax.block_until_ready(m)
    t_compile = time.perf_counter() - t0
    times = []
    for _ in range(a.chunks):
        t = time.perf_counter()
        runner, m = chunk_v(runner, params)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    dt = float(np.median(times))
    updates = cfg.chunk_env_steps * cfg.updates_per_step * cfg.num_seeds
    rec = {"device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
           "host": platform.node(), "args": dataclasses.asdict(a), "first_chunk_s (compile + run)": t_compile,
           "chunk_s_median": dt, "updates_per_s": updates / dt,
           "env_steps_per_s": cfg.chunk_env_steps * cfg.num_seeds / dt,
           "critic_loss": float(np.mean(jax.device_get(m["critic_loss"])))}
    print(json.dumps(rec, indent=2))
    os.makedirs("experiments/results", exist_ok=True)
    tag = a.tag or f"{a.env}_{a.obs_mode}_{a.compute_dtype}_{jax.devices()[0].platform}"
    with open(f"experiments/results/bench_train_{tag}.json", "w") as f:
        json.dump(rec, f, indent=2)
    return rec


if __name__ == "__main__":
    import tyro

    main(tyro.cli(BenchArgs))
