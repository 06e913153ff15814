"""Env-steps/s of the Gymnasium vector env (dmfd_jax.gym, NumPy in and out) beside the functional
env it wraps, per task and batch size B.

Three ways of stepping the same B environments with random actions in [-1, 1] (75-step episodes,
so autoresets happen inside the timed blocks):

* ``functional_scan``: ``env.step`` + ``env.reset_where`` inside one ``lax.scan`` of K steps (no Python
  between steps; how the trainer collects experience);
* ``functional_step``: one jitted ``env.step`` + ``env.reset_where`` call per step from Python, device
  arrays in and out;
* ``gym_vector``: ``DmfdVectorEnv.step`` with a NumPy action [B, A], returning NumPy observations,
  rewards, flags and info (the adapter's checks, its jitted step and the host copies).

    python experiments/bench_gym.py                                   # rope B = 64, 1024; cloth_fold_diag B = 64
    python experiments/bench_gym.py --tasks straighten_rope --batches 64 1024 4096

Each figure is the median of ``--repeats`` timed blocks of about ``--min-time`` seconds after a warm-up.
Records {device, task, batch, mode, env_steps_per_s, ...} go to
experiments/results/bench_gym_<device>.json with the commit, the command and the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dmfd_jax import gym as dgym
from dmfd_jax.provenance import commit, device_name

ROOT = Path(__file__).resolve().parents[1]

# Steps per lax.scan block: a cloth env step is ~1000x dearer than a rope step on the CPU.
SCAN_STEPS = {"straighten_rope": 25}
CLOTH_SCAN_STEPS = 2


def timed(step_block, steps_per_block: int, batch: int, min_time: float, repeats: int) -> tuple[float, int]:
    """Median env-steps/s of ``step_block(n)`` (n blocks of ``steps_per_block`` steps, blocking)."""
    step_block(1)  # compile + warm up
    t0 = time.perf_counter()
    step_block(1)
    one = max(time.perf_counter() - t0, 1e-6)
    n = max(1, int(min_time / one))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        step_block(n)
        rates.append(n * steps_per_block * batch / (time.perf_counter() - t0))
    return statistics.median(rates), n * steps_per_block


def bench_functional(env, params, actions, min_time, repeats):
    """(scan rate, per-call rate) of the functional env with the trainer's step + reset_where."""

    def one(carry, a):
        key, state, ts = carry
        k_step, k_reset, key = jax.random.split(key, 3)
        state, ts = env.step(k_step, state, a, params)
        state, ts = env.reset_where(k_reset, state, ts, params)
        return (key, state, ts), ts.reward

    step = jax.jit(lambda carry, a: one(carry, a)[0])
    scan = jax.jit(lambda carry, acts: jax.lax.scan(one, carry, acts)[0])
    key = jax.random.PRNGKey(0)
    state, ts = env.reset(key, params)
    carry = [(key, state, ts)]
    acts = jnp.asarray(actions)
    per_step = [jnp.asarray(a) for a in actions]  # on the device before timing

    def scan_block(n):
        for _ in range(n):
            carry[0] = scan(carry[0], acts)
        jax.block_until_ready(carry[0])

    def step_block(n):
        for i in range(n):
            carry[0] = step(carry[0], per_step[i % len(per_step)])
        jax.block_until_ready(carry[0])

    return timed(scan_block, len(actions), env.num_envs, min_time, repeats), \
        timed(step_block, 1, env.num_envs, min_time, repeats)


def bench_vector(vec, actions, min_time, repeats):
    vec.reset(seed=0)
    outs = []

    def block(n):
        for i in range(n):
            outs.append(vec.step(actions[i % len(actions)]))
        jax.block_until_ready(vec._core.state)  # NumPy out is on the host already; device outputs may not be
        outs.clear()

    return timed(block, 1, vec.num_envs, min_time, repeats)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["straighten_rope", "cloth_fold_diag"])
    ap.add_argument("--batches", nargs="+", type=int, default=None,
                    help="batch sizes for the rope (default 64 1024); the cloth tasks use --cloth-batches")
    ap.add_argument("--cloth-batches", nargs="+", type=int, default=[64])
    ap.add_argument("--modes", nargs="+", default=["functional", "gym_vector"],
                    choices=["functional", "gym_vector", "gym_vector_jax", "gym_vector_torch"],
                    help="gym_vector: NumPy in and out; _jax: JAX arrays in and out; _torch: PyTorch tensors (DLPack)")
    ap.add_argument("--min-time", type=float, default=3.0, help="seconds per timed block")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bank-size", type=int, default=None, help="default: the spec's")
    ap.add_argument("--out", type=str, default=None)
    ap.add_argument("--commit", type=str, default=None, help="commit measured (default: git rev-parse of this tree)")
    args = ap.parse_args(argv)

    dev = device_name()
    out = Path(args.out) if args.out else ROOT / "experiments" / "results" / f"bench_gym_{dev}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    command = "python " + shlex.join(["experiments/bench_gym.py", *(sys.argv[1:] if argv is None else argv)])
    stamp = {"commit": args.commit or commit(), "command": command,
             "device": dev, "jax": jax.__version__, "python": platform.python_version(),
             "cpu_count": os.cpu_count(), "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    records = []
    print(f"device={dev} commit={stamp['commit']}", flush=True)
    print(f"{'task':18s} {'batch':>6s} {'mode':>16s} {'env-steps/s':>12s}", flush=True)
    rng = np.random.default_rng(0)
    for task in args.tasks:
        batches = (args.batches or [64, 1024]) if task == "straighten_rope" else args.cloth_batches
        for batch in batches:
            vec = dgym.make_vec(task, batch, bank_size=args.bank_size)
            env, params = vec.functional_env
            k = SCAN_STEPS.get(task, CLOTH_SCAN_STEPS)
            actions = rng.uniform(-1, 1, (k, batch, env.action_dim)).astype(np.float32)
            results = []
            if "functional" in args.modes:
                (r_scan, n_scan), (r_step, n_step) = bench_functional(env, params, actions, args.min_time,
                                                                      args.repeats)
                results += [("functional_scan", r_scan, n_scan), ("functional_step", r_step, n_step)]
            if "gym_vector" in args.modes:
                results.append(("gym_vector", *bench_vector(vec, actions, args.min_time, args.repeats)))
            for output in ("jax", "torch"):
                if f"gym_vector_{output}" in args.modes:
                    v = dgym.make_vec(task, batch, bank_size=args.bank_size, output=output)
                    acts = [jnp.asarray(a) for a in actions]
                    if output == "torch":
                        import torch

                        acts = [torch.from_dlpack(a) for a in acts]
                    results.append((f"gym_vector_{output}", *bench_vector(v, acts, args.min_time, args.repeats)))
                    v.close()
            for mode, rate, steps in results:
                rec = {"task": task, "batch": batch, "mode": mode, "env_steps_per_s": round(rate, 1),
                       "steps_per_block": steps, "repeats": args.repeats, "horizon": env.horizon,
                       "resolution": env.task.nx, "backend": env.backend, "load_avg_1min": round(os.getloadavg()[0], 2),
                       **stamp}
                records.append(rec)
                print(f"{task:18s} {batch:6d} {mode:>16s} {rate:12.1f}", flush=True)
                out.write_text(json.dumps(records, indent=1) + "\n")  # after each record: a cut-off run keeps its rows
            vec.close()
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
