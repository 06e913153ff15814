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

from dmfd_jax import provenance
from dmfd_jax.agents import AgentConfig
from dmfd_jax.agents.dmfd import make_agent
from dmfd_jax.training.config import TrainConfig, resolve_config
from dmfd_jax.training.inputs import get_demos, make_env
from dmfd_jax.training.trainer import jitted_train, seed_keys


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
    conv: str = "xla"
    """How the image encoders convolve: xla or matmul (AgentConfig.conv)."""
    image_size: int = 32
    """Probe image size (image mode)."""
    buffer_capacity: int = 100_000
    """Replay capacity."""
    demo_episodes: int = 100
    """Demo episodes pre-filled."""
    algo: str = "dmfd"
    """Algorithm preset."""
    out_dir: str = "experiments/results"
    """Folder of the JSON records."""
    tag: str = ""
    """Suffix of the output file name (default: the device)."""
    profile: bool = False
    """After the timed chunks, trace one more with jax.profiler and keep trace_summary.py's account of the
    device's time in the record (its ``profile``): how much of the chunk the device was busy, and with what."""
    count_only: bool = False
    """Only count one update's operations and bytes (XLA's cost analysis on this backend), no timing, into
    update_count_<tag>.json. Run it on the CPU: a GPU compile hands the convolutions and matmuls to cuDNN and
    cuBLAS, whose operations XLA's count leaves out, so a GPU record's own count is too low."""


def update_cost(cfg: TrainConfig, env, demos, repeats: int = 20) -> dict:
    """One seed's gradient update alone (no env, no buffer): XLA's count of its floating-point operations
    and bytes, and its median time over ``repeats`` calls (none: the count only). Beside the loop's time per
    env step it shows what vmapping the seeds and the rest of the loop cost; the count over the time, against
    the card's rate, says how far the update is from its arithmetic floor."""
    agent = make_agent(cfg.agent, env.action_dim, cfg.obs_mode == "image")
    idx = np.arange(cfg.agent.batch_size) % demos.reward.shape[0]
    batch = jax.tree.map(lambda x: jax.device_put(np.asarray(x)[idx]), demos)
    key = jax.random.PRNGKey(0)
    state = agent.init(key, batch.obs)
    compiled = jax.jit(agent.update).lower(state, batch, key).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost  # a list of one dict in older JAX
    times = []
    if repeats:  # a warm-up call first
        out = compiled(state, batch, key)
        jax.block_until_ready(out)
    for i in range(repeats):
        t = time.perf_counter()
        out = compiled(out[0], batch, jax.random.fold_in(key, i))
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t)
    flops = float(cost.get("flops", float("nan")))
    nbytes = float(cost.get("bytes accessed", float("nan")))
    rec = {"update_flops": flops, "update_bytes": nbytes}
    if times:
        dt = float(np.median(times))
        rec.update(update_s_median=dt, update_tflops_per_s=flops / dt / 1e12, update_gbytes_per_s=nbytes / dt / 1e9)
    return rec


def profile_chunk(chunk_v, runner, params, trace_dir: str) -> dict:
    """One more (warm) chunk under jax.profiler.trace, summarised per device by trace_summary.py; the trace
    itself is deleted (it runs to tens of megabytes)."""
    import sys

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # its sibling script, however this one was loaded
    from trace_summary import traced

    _, wall, devices = traced(lambda: jax.block_until_ready(chunk_v(runner, params)[1]), trace_dir)
    return {"chunk_wall_s (traced)": wall, "devices": devices}


def count_key(args: dict) -> tuple:
    """What fixes an update's operation count (not the seeds or the loop): a count record matches a timed one by it."""
    # a record from before BenchArgs.conv ran XLA's convolution
    return tuple(args.get(k, "xla") if k == "conv" else args[k]
                 for k in ("env", "obs_mode", "hidden_dim", "batch_size", "encoder", "compute_dtype", "image_size",
                           "algo", "conv"))


def count_only(a: BenchArgs, cfg: TrainConfig, env, demos) -> dict:
    rec = {"platform": jax.devices()[0].platform, "args": dataclasses.asdict(a), **update_cost(cfg, env, demos, 0),
           "jax": jax.__version__, "commit": provenance.commit(), "command": provenance.command()}
    print(json.dumps({k: v for k, v in rec.items() if k != "args"}))
    path = os.path.join(a.out_dir, f"update_count_{a.tag or rec['platform']}.json")
    provenance.merge_record(path, {**rec, "key": list(count_key(rec["args"]))}, ("key",))
    return rec


def main(a: BenchArgs) -> dict:
    cfg = resolve_config(TrainConfig(
        env=a.env, algo=a.algo, obs_mode=a.obs_mode, num_envs=a.num_envs, num_seeds=a.num_seeds,
        chunk_env_steps=a.chunk_env_steps,
        total_env_steps=a.chunk_env_steps * (a.chunks + 1), buffer_capacity=a.buffer_capacity,
        demo_episodes=a.demo_episodes, progress=False, tensorboard=False,
        agent=AgentConfig(hidden_dim=a.hidden_dim, batch_size=a.batch_size, encoder=a.encoder,
                          compute_dtype=a.compute_dtype, conv=a.conv)))
    if a.env == "probe":
        from dmfd_jax.tasks.probe import make_probe

        env, params = make_probe(a.num_envs, a.obs_mode, image_size=a.image_size)
    else:
        env, params = make_env(a.env, a.num_envs, a.obs_mode)
    demos, params = get_demos(cfg, env, params)
    if a.count_only:
        return count_only(a, cfg, env, demos)
    trainer = jitted_train(cfg, env)
    init_v, chunk_v = trainer.init, trainer.train_chunk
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
    # The paper's protocol per seed (3M state / 1M image env steps), projected from the timed chunks:
    # env steps per seed over the measured per-seed rate (all seeds run together, so seeds don't add time).
    protocol_steps = 1_000_000 if a.obs_mode == "image" else 3_000_000
    timed = a.chunks * cfg.chunk_env_steps
    dev = jax.devices()[0]
    rec = {"device": str(dev.device_kind), "platform": dev.platform, "host": platform.node(), "algo": a.algo,
           "env": a.env, "obs": a.obs_mode, "seeds": a.num_seeds, "steps": timed,
           "updates_per_s": updates / dt, "env_steps_per_s": cfg.chunk_env_steps * cfg.num_seeds / dt,
           "protocol_minutes": protocol_steps / (cfg.chunk_env_steps / dt) / 60.0,
           "protocol_minutes_kind": f"projected from {timed} timed env steps per seed "
                                    f"({100 * timed / protocol_steps:.2f} % of the protocol)",
           "args": dataclasses.asdict(a), "first_chunk_s (compile + run)": t_compile, "chunk_s_median": dt,
           "chunk_s_all": times, "critic_loss": float(np.mean(jax.device_get(m["critic_loss"]))),
           "jax": jax.__version__, "commit": provenance.commit(), "command": provenance.command()}
    rec["xla_flags"] = os.environ.get("XLA_FLAGS", "")  # the flags change what XLA compiles (command buffers...)
    if a.profile:
        rec["profile"] = profile_chunk(chunk_v, runner, params, os.path.join(a.out_dir, "trace"))
    if demos is not None:
        rec.update(update_cost(cfg, env, demos))
    print(json.dumps({k: v for k, v in rec.items() if k not in ("args", "chunk_s_all")}))
    os.makedirs(a.out_dir, exist_ok=True)
    tag = a.tag or dev.platform
    path = os.path.join(a.out_dir, f"bench_train_{tag}.json")
    records = []
    if os.path.exists(path):  # one file per device: records of other settings are kept
        with open(path) as f:
            old = json.load(f)
        records = [r for r in (old if isinstance(old, list) else [old]) if r.get("args") != rec["args"]]
    with open(path, "w") as f:
        json.dump(records + [rec], f, indent=1)
    return rec


if __name__ == "__main__":
    import tyro

    main(tyro.cli(BenchArgs))
