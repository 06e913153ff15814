"""Seed throughput of the trainer for 1..N devices (seeds split over a device mesh, dmfd_jax.training.parallel).

Weak scaling by default: ``--seeds-per-device`` seeds on every device, so n devices train n times as
many seeds; ``--num-seeds`` fixes the seed count instead (strong scaling; every device count must
divide it). Each device count compiles its own program; one untimed chunk warms it up, then
``--repeats`` chunks are timed and the median is kept.

* ``seeds_per_s``: env steps x seeds per second of train_chunk (every seed's steps counted);
* ``env_steps_per_s``: env steps per second of one seed (how fast each seed's run advances);
* ``scaling_efficiency``: ``seeds_per_s / (n * seeds_per_s at the fewest devices measured / that count)``,
  1.0 = linear.

    python experiments/bench_scaling.py                                   # every visible device
    python experiments/bench_scaling.py --host-devices 4                  # CPU: 4 forced host devices
    python experiments/bench_scaling.py --env straighten_rope --num-envs 16 --device-counts 1 2 4 8

Prints a table and writes JSON records {device, num_devices, num_seeds, env, obs_mode, seeds_per_s,
env_steps_per_s, scaling_efficiency, ...} to experiments/results/bench_scaling_<device>.json (records
of the same env, obs_mode, num_devices and num_seeds are replaced, others kept). Forced CPU host
devices share the machine's cores (and Warp's JAX bridge runs CPU kernels under one lock), so a CPU
run checks the mechanics, not GPU scaling.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="probe", help="environment (probe: the agent's cost only; or a task name)")
    p.add_argument("--obs-mode", default="state", choices=("state", "image"))
    p.add_argument("--algo", default="dmfd")
    p.add_argument("--num-envs", type=int, default=10, help="parallel envs per seed")
    p.add_argument("--seeds-per-device", type=int, default=1, help="weak scaling: seeds on every device")
    p.add_argument("--num-seeds", type=int, default=None, help="strong scaling: this many seeds at every count")
    p.add_argument("--device-counts", type=int, nargs="+", default=None, help="default: 1..all visible")
    p.add_argument("--host-devices", type=int, default=None,
                   help="CPU only: force this many host devices (sets XLA_FLAGS before JAX starts)")
    p.add_argument("--chunk-env-steps", type=int, default=200, help="env steps per seed per timed chunk")
    p.add_argument("--repeats", type=int, default=3, help="timed chunks (after one warm-up chunk)")
    p.add_argument("--updates-per-step", type=float, default=1.0)
    p.add_argument("--hidden-dim", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--buffer-capacity", type=int, default=20_000)
    p.add_argument("--demo-episodes", type=int, default=8)
    p.add_argument("--out", default=None, help="JSON path (default experiments/results/bench_scaling_<device>.json)")
    a = p.parse_args(argv)
    if a.repeats < 1 or a.seeds_per_device < 1 or (a.num_seeds is not None and a.num_seeds < 1):
        p.error("--repeats, --seeds-per-device and --num-seeds must be >= 1")
    return a


def measure(a, n: int, env, params, demos) -> dict:
    """Median chunk time with the seeds split over ``n`` devices."""
    import jax

    from dmfd_jax.agents import AgentConfig
    from dmfd_jax.training.config import TrainConfig, resolve_config
    from dmfd_jax.training.parallel import put_replicated, put_seeds
    from dmfd_jax.training.trainer import jitted_train, seed_keys, train_mesh

    seeds = a.num_seeds if a.num_seeds is not None else n * a.seeds_per_device
    cfg = resolve_config(TrainConfig(
        env=a.env, algo=a.algo, obs_mode=a.obs_mode, num_envs=a.num_envs, num_seeds=seeds, num_devices=n,
        chunk_env_steps=a.chunk_env_steps, total_env_steps=a.chunk_env_steps * (a.repeats + 1),
        updates_per_step=a.updates_per_step, buffer_capacity=a.buffer_capacity, demo_episodes=a.demo_episodes,
        eval_every=0, checkpoint_every=0, progress=False, tensorboard=False,
        agent=AgentConfig(hidden_dim=a.hidden_dim, batch_size=a.batch_size)))
    mesh = train_mesh(cfg)
    trainer = jitted_train(cfg, env)
    init_v, chunk_v = trainer.init, trainer.train_chunk
    params, demos = put_replicated((params, demos if cfg.use_demos else None), mesh)
    t0 = time.perf_counter()
    runner = init_v(put_seeds(seed_keys(cfg), mesh), params, demos)
    runner, m = chunk_v(runner, params)  # compile + warm-up
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    times = []
    for _ in range(a.repeats):
        t = time.perf_counter()
        runner, m = chunk_v(runner, params)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    dt = statistics.median(times)
    return {"num_devices": mesh.size, "num_seeds": seeds, "seeds_per_device": seeds // mesh.size,
            "chunk_s_median": dt, "chunk_s_all": times, "first_chunk_s (compile + run)": first,
            "seeds_per_s": a.chunk_env_steps * seeds / dt, "env_steps_per_s": a.chunk_env_steps / dt}


def main(argv=None) -> list[dict]:
    a = parse_args(argv)
    if a.host_devices:  # must precede the first JAX import (the device count is fixed at start-up)
        if "jax" in sys.modules:
            raise SystemExit("error: --host-devices must be set before JAX is imported")
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={a.host_devices}".strip()
    import jax

    from dmfd_jax.agents import AgentConfig
    from dmfd_jax.provenance import device_name
    from dmfd_jax.training.config import PROBE_ENVS, TrainConfig, resolve_config
    from dmfd_jax.training.inputs import get_demos, make_env

    visible = len(jax.devices())
    counts = a.device_counts or list(range(1, visible + 1))
    bad = [n for n in counts if not 0 < n <= visible or (a.num_seeds is not None and a.num_seeds % n)]
    if bad:
        raise SystemExit(f"error: device counts {bad} are not usable with {visible} visible device(s)"
                         + (f" and --num-seeds {a.num_seeds}" if a.num_seeds is not None else ""))
    env, params = make_env(a.env, a.num_envs, a.obs_mode)
    demo_cfg = resolve_config(TrainConfig(env=a.env, algo=a.algo, obs_mode=a.obs_mode, num_envs=a.num_envs,
                                          demo_episodes=a.demo_episodes, num_devices=1,
                                          agent=AgentConfig(hidden_dim=a.hidden_dim, batch_size=a.batch_size)))
    demos, params = get_demos(demo_cfg, env, params)  # the same demos at every device count

    dev = jax.devices()[0]
    cpu = dev.platform == "cpu"
    warp = "" if a.env in PROBE_ENVS else " (and Warp's JAX bridge runs CPU kernels under one lock)"
    note = (f"CPU host devices forced by --xla_force_host_platform_device_count on a {os.cpu_count()}-core "
            f"machine: they share its cores{warp}, so this shows the mechanics, not GPU scaling"
            ) if cpu else f"{visible} x {dev.device_kind}"
    rows = []
    for n in sorted(counts):
        r = measure(a, n, env, params, demos)
        rows.append(r)
        print(f"  {n} device(s): {r['seeds_per_s']:.1f} seed-env-steps/s "
              f"(first chunk {r['first_chunk_s (compile + run)']:.1f} s)", flush=True)
    base = rows[0]["seeds_per_s"] / rows[0]["num_devices"]
    records = []
    for r in rows:
        rec = {"device": device_name(), "num_devices": r["num_devices"], "num_seeds": r["num_seeds"],
               "env": a.env, "obs_mode": a.obs_mode, "seeds_per_s": round(r["seeds_per_s"], 2),
               "env_steps_per_s": round(r["env_steps_per_s"], 2),
               "scaling_efficiency": round(r["seeds_per_s"] / (r["num_devices"] * base), 3),
               "seeds_per_device": r["seeds_per_device"], "algo": a.algo, "num_envs": a.num_envs,
               "chunk_env_steps": a.chunk_env_steps, "repeats": a.repeats,
               "chunk_s_median": round(r["chunk_s_median"], 4),
               "first_chunk_s": round(r["first_chunk_s (compile + run)"], 2),
               "hidden_dim": a.hidden_dim, "batch_size": a.batch_size, "platform": dev.platform,
               "device_kind": dev.device_kind, "host": platform.node(), "cpu_count": os.cpu_count(),
               "jax": jax.__version__, "note": note}
        records.append(rec)

    print(f"\n{a.env} ({a.obs_mode}, {a.algo}), {a.num_envs} envs/seed, {a.chunk_env_steps} steps/chunk; {note}")
    print(f"{'devices':>7} {'seeds':>5} {'seed-steps/s':>13} {'steps/s/seed':>13} {'efficiency':>10}")
    for r in records:
        print(f"{r['num_devices']:>7} {r['num_seeds']:>5} {r['seeds_per_s']:>13.1f} {r['env_steps_per_s']:>13.1f} "
              f"{r['scaling_efficiency']:>10.3f}")

    out = Path(a.out) if a.out else ROOT / "experiments" / "results" / f"bench_scaling_{device_name()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    old = json.loads(out.read_text()) if out.exists() else []
    key = lambda r: (r["env"], r["obs_mode"], r["num_devices"], r["num_seeds"])  # noqa: E731
    new = {key(r) for r in records}
    merged = [r for r in old if key(r) not in new] + records
    out.write_text(json.dumps(merged, indent=1) + "\n")
    print(f"wrote {out}")
    return records


if __name__ == "__main__":
    main()
