"""Simulator throughput: env-steps/s, Warp kernels and the pure-JAX twin side by side.

One env step = 8 simulator steps of 0.01 s with all their substeps and iterations. The cloth
scene is the diagonal tasks' 0.744 m square lying on the floor with a picker dragging a corner
(grasps, contacts and self-collision all active); the rope is the 41-particle, 0.5 m rope.

    python experiments/bench_sim.py                       # default sweep, this machine
    python experiments/bench_sim.py --tasks rope --batches 1 64 --backends warp

Prints a table and writes JSON records {device, task, resolution, batch, backend,
env_steps_per_s, ...} to experiments/results/bench_sim_<device>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dmfd_jax import sim, warp_bridge
from dmfd_jax.provenance import command, commit, device_name
from dmfd_jax.sim.defaults import DEFAULT_CLOTH_RESOLUTION, cloth_config

SIDE = 0.74375  # 120 particles at 0.00625 m


def cloth_scene(batch: int, n: int):
    s = sim.spacing_for(SIDE, n)
    model = sim.cloth_model(batch, n, n, spacing_x=s, spacing_z=s,
                            picker_low=(-1.0, 0.05, -0.35), picker_high=(0.3, 0.45, 0.35))
    q = np.repeat(sim.flat_grid_positions(n, n, s, s, height=0.005), batch, 0)
    # picker just above corner 0 (-x, -z): grasp it, then lift and drag it across the cloth
    picker = q[:, :1, :] + np.array([0.0, 0.03, 0.0], np.float32)
    state = sim.make_state(q, picker)
    action = np.zeros((batch, 1, 4), np.float32)
    action[..., :] = (0.5, 0.3, 0.5, 1.0)
    return model, state, jnp.asarray(action), cloth_config(n)


def rope_scene(batch: int, n: int = 41):
    model = sim.rope_model(batch, n)
    q = np.zeros((batch, n, 3), np.float32)
    q[..., 0] = np.linspace(-0.25, 0.25, n)
    q[..., 1] = 0.001
    picker = np.stack([q[:, 0], q[:, -1]], 1) + np.array([0.0, 0.02, 0.0], np.float32)
    state = sim.make_state(q, picker, inv_mass=2.0)
    action = np.zeros((batch, 2, 4), np.float32)
    action[:, 0] = (-0.3, 0.2, 0.1, 1.0)
    action[:, 1] = (0.3, 0.2, -0.1, 1.0)
    return model, state, jnp.asarray(action), sim.ROPE_CONFIG


def jax_twin_fits(task: str, batch: int, n: int) -> bool:
    """The twin's self-collision search is dense [E, N, N]: skip sizes it cannot hold."""
    if task == "rope":
        return True
    limit = float(os.environ.get("BENCH_JAX_MAX_PAIRS", 4e9))
    return batch * float(n * n) ** 2 <= limit


def time_steps(model, state, action, cfg, backend, min_time: float, repeats: int) -> float:
    st = sim.step_jit(model, state, action, cfg, backend)
    jax.block_until_ready(st)
    st = sim.step_jit(model, st, action, cfg, backend)
    jax.block_until_ready(st)
    # steps per timed block: about min_time seconds
    t0 = time.perf_counter()
    st = sim.step_jit(model, st, action, cfg, backend)
    jax.block_until_ready(st)
    one = max(time.perf_counter() - t0, 1e-6)
    reps = max(1, int(min_time / one))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(reps):
            st = sim.step_jit(model, st, action, cfg, backend)
        jax.block_until_ready(st)
        rates.append(reps * model.num_envs / (time.perf_counter() - t0))
    assert bool(jnp.all(jnp.isfinite(st.particle_q))), "non-finite state in benchmark"
    return statistics.median(rates)


def profile_steps(model, state, action, cfg, backend, steps: int, trace_dir: str) -> dict:
    """``steps`` more (warm) steps under jax.profiler.trace, summarised by trace_summary.py: the device's busy
    fraction and the kernels that took its time, per env step (the trace itself is deleted)."""
    import sys

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from trace_summary import traced

    st = sim.step_jit(model, state, action, cfg, backend)
    jax.block_until_ready(st)

    def run():
        s = st
        for _ in range(steps):
            s = sim.step_jit(model, s, action, cfg, backend)
        return jax.block_until_ready(s)

    _, _, devices = traced(run, trace_dir, top=24)
    for d in devices.values():  # per env step of the whole batch: what one call of the step costs
        d["busy_ms_per_step"] = 1e3 * d["busy_s"] / steps
        d["events_per_step"] = d["events"] / steps
        for t in d["top"]:
            t["us_per_step"] = 1e6 * t["s"] / steps
            t["per_step"] = t["count"] / steps
    return {"steps": steps, "devices": devices}


def block_variants(backend: str, task: str, values: list[int] | None) -> list:
    """The block sizes to time for this backend and task ([None]: the config's own)."""
    return values if backend == "warp" and task != "rope" and values else [None]


def substep_variant(text: str) -> tuple[int, bool]:
    """``N`` or ``N:shared`` (--substep-blocks): threads per env of the fused kernel, and whether it holds
    the positions in shared memory."""
    block, _, kind = text.partition(":")
    if kind not in ("", "shared") or not block.isdigit() or (kind and int(block) == 0):
        raise argparse.ArgumentTypeError(f"expected N or N:shared with N > 0 for shared, got {text!r}")
    return int(block), kind == "shared"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["rope", "cloth", "cloth_reference"],
                    choices=["rope", "cloth", "cloth_reference"])
    ap.add_argument("--batches", nargs="+", type=int, default=None,
                    help="batch sizes (default 1 64 1024 4096 on a GPU, 1 16 on the CPU)")
    ap.add_argument("--reference-batches", nargs="+", type=int, default=None,
                    help="batch sizes for the 120x120 reference resolution (default: 1 64 on a GPU, 1 on the CPU)")
    ap.add_argument("--backends", nargs="+", default=["warp", "jax"], choices=list(sim.BACKENDS))
    ap.add_argument("--resolution", type=int, default=DEFAULT_CLOTH_RESOLUTION)
    ap.add_argument("--grid-blocks", nargs="+", type=int, default=None,
                    help="cloth, warp: time each SimConfig.grid_block side by side (e.g. 0 256; default: the config's)")
    ap.add_argument("--substep-blocks", nargs="+", type=substep_variant, default=None,
                    help="cloth, warp: time each SimConfig.substep_block (the fused substep kernel; e.g. 0 128 256; "
                         "N:shared for its shared-memory version, SimConfig.substep_shared) side by side, crossed "
                         "with --grid-blocks (default: the config's)")
    ap.add_argument("--min-time", type=float, default=None, help="seconds per timed block")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=str, default=None)
    ap.add_argument("--profile", type=int, default=0, metavar="STEPS",
                    help="after timing each row, trace STEPS more steps with jax.profiler and keep the device's "
                         "busy time and top kernels per step in the record (its 'profile')")
    args = ap.parse_args(argv)

    dev = device_name()
    gpu = dev != "cpu"
    batches = args.batches or ([1, 64, 1024, 4096] if gpu else [1, 16])
    ref_batches = args.reference_batches or ([1, 64] if gpu else [1])
    min_time = args.min_time or (1.0 if gpu else 2.0)
    out = Path(args.out) if args.out else Path(__file__).parent / "results" / f"bench_sim_{dev}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    records = []
    print(f"device={dev} jax={jax.__version__} python={platform.python_version()}", flush=True)
    print(f"{'task':16s} {'res':>5s} {'batch':>6s} {'backend':>7s} {'env-steps/s':>14s}", flush=True)
    for task in args.tasks:
        res = 41 if task == "rope" else (120 if task == "cloth_reference" else args.resolution)
        for batch in (ref_batches if task == "cloth_reference" else batches):
            runs = [(b, g, f) for b in args.backends for g in block_variants(b, task, args.grid_blocks)
                    for f in block_variants(b, task, args.substep_blocks)]
            for backend, grid_block, substep_block in runs:
                if backend == "jax" and not jax_twin_fits(task, batch, res):
                    print(f"{task:16s} {res:5d} {batch:6d} {backend:>7s} {'skipped (memory)':>14s}", flush=True)
                    continue
                model, state, action, cfg = rope_scene(batch, res) if task == "rope" else cloth_scene(batch, res)
                if grid_block is not None:
                    cfg = dataclasses.replace(cfg, grid_block=grid_block)
                if substep_block is not None:
                    cfg = dataclasses.replace(cfg, substep_block=substep_block[0], substep_shared=substep_block[1])
                rate = time_steps(model, state, action, cfg, backend, min_time, args.repeats)
                rec = {"device": dev, "task": "rope" if task == "rope" else "cloth",
                       "resolution": res, "batch": batch, "backend": backend,
                       "env_steps_per_s": round(rate, 2),
                       "substeps": cfg.substeps, "iterations": cfg.iterations,
                       "self_collision": cfg.self_collision, "grid_block": cfg.grid_block,
                       "substep_block": cfg.substep_block, "substep_shared": cfg.substep_shared,
                       "graph_mode": os.environ.get("DMFD_WARP_GRAPH_MODE", "default"),
                       "fast_math": warp_bridge.fast_math(),
                       "jax": jax.__version__, "commit": commit(), "command": command(argv)}
                if args.profile > 0:
                    rec["profile"] = profile_steps(model, state, action, cfg, backend, args.profile,
                                                   str(out.parent / f"trace_{os.getpid()}"))
                records.append(rec)
                sub = None if substep_block is None else f"{substep_block[0]}{'s' if substep_block[1] else ''}"
                label = "/".join([backend] + [str(v) for v in (grid_block, sub) if v is not None])
                print(f"{task:16s} {res:5d} {batch:6d} {label:>7s} {rate:14.1f}", flush=True)
                out.write_text(json.dumps(records, indent=1) + "\n")  # after each record: a cut-off run keeps its rows
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
