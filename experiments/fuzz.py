"""Fuzz the four tasks with hostile actions and count what must never happen.

    python experiments/fuzz.py                               # 1e5 env steps per task (the acceptance run)
    python experiments/fuzz.py --steps 2000 --env cloth_fold_diag --batch 16
    python experiments/fuzz.py --resolution 12 --bank-size 8 # coarse cloths (the CI test's setting)

Each env draws one action mode per episode: ``random`` (uniform in [-1, 1]), ``extreme`` (+-1e6
per component), ``nonfinite`` (uniform, with NaN / +inf / -inf in about a third of the components)
and ``dive`` (pick flag on, full speed down, random sideways: a grasped particle pressed into the
table). Episodes run to the spec's horizon and restart from the bank. After every env step it
counts non-finite values (particles, velocities, pickers, observations, rewards), particles below
the floor, free or held particles inside a static box (inflated by the contact radius less 1e-5 m;
pinned particles, which lie under the pin box by construction, are not counted) and picker centres
inside one, and records the largest particle speed and the distribution of stretch-edge lengths
over their rest lengths (edges between two held particles left out: the pickers set them).

Writes ``experiments/results/fuzz_<device>.json`` (one record per task, stamped with the commit and
the command); a run with fewer than 1e5 steps per task is labelled as such.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dmfd_jax import env as dmfd_env
from dmfd_jax.provenance import device_name

ROOT = Path(__file__).resolve().parents[1]

TASKS = ("straighten_rope", "cloth_fold", "cloth_fold_diag_pinned", "cloth_fold_diag")
MODES = ("random", "extreme", "nonfinite", "dive")
FULL_STEPS = 100_000
TOL = 1e-5
BINS = np.linspace(0.0, 20.0, 2001)  # edge stretch histogram: length / rest in steps of 0.01
COUNTS = ("nonfinite", "below_floor", "inside_box", "picker_inside_box")


def actions(key, mode, e: int, pickers: int):
    """[E, 4 P] actions of each env's mode [E] (indices into MODES)."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    shape = (e, pickers, 4)
    uniform = jax.random.uniform(k1, shape, minval=-1.0, maxval=1.0)
    extreme = jnp.where(jax.random.bernoulli(k2, 0.5, shape), 1e6, -1e6)
    bad = jnp.asarray([jnp.nan, jnp.inf, -jnp.inf])[jax.random.randint(k3, shape, 0, 3)]
    nonfinite = jnp.where(jax.random.bernoulli(k4, 1 / 3, shape), bad, uniform)
    dive = uniform.at[..., 1].set(-1.0).at[..., 3].set(1.0)
    m = mode[:, None, None]
    a = jnp.where(m == 0, uniform, jnp.where(m == 1, extreme, jnp.where(m == 2, nonfinite, dive)))
    return a.reshape(e, 4 * pickers)


def _inside(points, model, margin):
    """[E, K] points inside any box inflated by ``margin`` [E]."""
    c = model.box_center[:, None]          # [E, 1, B, 3]
    h = model.box_half[:, None] + margin[:, None, None, None]
    return jnp.any(jnp.all(jnp.abs(points[:, :, None, :] - c) < h, -1), -1)


def step_metrics(task, s, model, ts):
    """Counts and extremes of one post-step state (see the module docstring)."""
    e, n = s.particle_q.shape[:2]
    r = model.contact_radius
    finite = lambda x: jnp.sum(~jnp.isfinite(x))  # noqa: E731
    nonfinite = (finite(s.particle_q) + finite(s.particle_qd) + finite(s.picker_q) + finite(ts.obs.state)
                 + finite(ts.reward))
    held = jnp.any(jnp.arange(n)[None, None, :] == s.held[:, :, None], axis=1)  # [E, N]
    counted = (s.inv_mass > 0.0) | held
    inside = jnp.sum(_inside(s.particle_q, model, r - TOL) & counted)
    below = jnp.sum(s.particle_q[..., 1] < r[:, None] - TOL)
    picker_in = jnp.sum(_inside(s.picker_q, model, r - TOL))
    speed = jnp.max(jnp.linalg.norm(s.particle_qd, axis=-1))
    g = s.particle_q.reshape(e, task.ny, task.nx, 3)
    hg = held.reshape(e, task.ny, task.nx)
    ratios, keep = [], []
    for axis, k in ((2, 0), (1, 2)):  # row edges (STENCIL 0: dc = 1), column edges (STENCIL 2: dr = 1)
        if g.shape[axis] < 2:
            continue
        a, b = (jax.lax.slice_in_dim(g, 1, None, axis=axis), jax.lax.slice_in_dim(g, 0, -1, axis=axis))
        ha, hb = (jax.lax.slice_in_dim(hg, 1, None, axis=axis), jax.lax.slice_in_dim(hg, 0, -1, axis=axis))
        rest = model.rest[:, k].reshape(e, 1, 1)
        ratios.append((jnp.linalg.norm(a - b, axis=-1) / rest).reshape(-1))
        keep.append(~(ha & hb).reshape(-1))
    ratio, keep = jnp.concatenate(ratios), jnp.concatenate(keep)
    hist = jnp.histogram(jnp.where(keep, jnp.nan_to_num(ratio, nan=1e9), -1.0), bins=jnp.asarray(BINS))[0]
    top = jnp.max(jnp.where(keep, ratio, 0.0))
    return {"nonfinite": nonfinite, "below_floor": below, "inside_box": inside, "picker_inside_box": picker_in,
            "max_speed": speed, "max_stretch": top, "hist": hist,
            "over_range": jnp.sum(keep & ~(ratio <= BINS[-1]))}


def make_chunk(env, params, steps: int):
    task, e, p = env.task, env.num_envs, env.task.num_pickers

    @jax.jit
    def chunk(carry):
        def body(c, _):
            state, ts, mode, key = c
            key, k_a, k_r, k_m = jax.random.split(key, 4)
            state, ts = env.step(k_a, state, actions(k_a, mode, e, p), params)
            m = step_metrics(task, state.sim, state.model, ts)
            done = ts.done
            mode = jnp.where(done, jax.random.randint(k_m, (e,), 0, len(MODES)), mode)
            state, ts = env.reset_where(k_r, state, ts, params)
            return (state, ts, mode, key), m

        carry, m = jax.lax.scan(body, carry, None, length=steps)
        sums = {k: jnp.sum(m[k]) for k in (*COUNTS, "over_range")}
        return carry, {**sums, "max_speed": jnp.max(m["max_speed"]), "max_stretch": jnp.max(m["max_stretch"]),
                       "hist": jnp.sum(m["hist"], 0)}

    return chunk


def fuzz_task(name: str, steps: int, batch: int, *, seed: int = 0, resolution: int | None = None,
              bank_size: int | None = None, backend: str = "warp", chunk_steps: int = 25, cache_dir=None) -> dict:
    """Run ``steps`` env steps (rounded up to whole chunks of ``batch x chunk_steps``) of task ``name``."""
    overrides = {"object.resolution": resolution} if resolution and name != "straighten_rope" else {}
    env, params = dmfd_env.make(name, num_envs=batch, bank_size=bank_size, backend=backend, overrides=overrides,
                                cache_dir=cache_dir)
    key = jax.random.PRNGKey(seed)
    k0, k1, key = jax.random.split(key, 3)
    state, ts = env.reset(k0, params)
    carry = (state, ts, jax.random.randint(k1, (batch,), 0, len(MODES)), key)
    chunk = make_chunk(env, params, chunk_steps)
    total = {k: 0 for k in (*COUNTS, "over_range")}
    hist = np.zeros(len(BINS) - 1, np.int64)
    speed = stretch = 0.0
    t0 = time.perf_counter()
    done = 0
    while done < steps:
        carry, m = chunk(carry)
        m = jax.device_get(m)
        for k in total:
            total[k] += int(m[k])
        hist += np.asarray(m["hist"], np.int64)
        speed, stretch = max(speed, float(m["max_speed"])), max(stretch, float(m["max_stretch"]))
        done += batch * chunk_steps
    seconds = time.perf_counter() - t0
    # edges longer than the histogram's range count in the total: p99 is None if they are over 1 %
    cdf = np.cumsum(hist) / max(hist.sum() + total["over_range"], 1)
    p99 = float(BINS[1:][np.searchsorted(cdf, 0.99)]) if cdf[-1] >= 0.99 else None
    return {"task": name, "env_steps": done, "batch": batch, "resolution": env.task.nx, "backend": backend,
            "horizon": env.horizon, "modes": list(MODES), **total, "max_speed": speed,
            "max_speed_clamp": env.task.sim_config.max_speed, "p99_edge_stretch": p99,
            "max_edge_stretch": stretch, "seconds": round(seconds, 1),
            "env_steps_per_s": round(done / max(seconds, 1e-9), 1)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", nargs="*", default=list(TASKS), help=f"tasks (default: {' '.join(TASKS)})")
    ap.add_argument("--steps", type=int, default=FULL_STEPS, help="env steps per task (default 1e5)")
    ap.add_argument("--batch", type=int, default=64, help="envs stepped at once")
    ap.add_argument("--chunk-steps", type=int, default=25, help="env steps per jitted chunk (per env)")
    ap.add_argument("--resolution", type=int, default=None, help="cloth particles per side (default: the specs')")
    ap.add_argument("--bank-size", type=int, default=None, help="initial states per task (default: the specs')")
    ap.add_argument("--backend", choices=("warp", "jax"), default="warp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="default experiments/results/fuzz_<device>.json")
    args = ap.parse_args(argv)
    for name, value in (("--steps", args.steps), ("--batch", args.batch), ("--chunk-steps", args.chunk_steps)):
        if value < 1:
            ap.error(f"{name} must be >= 1, got {value}")
    out = args.out or ROOT / "experiments" / "results" / f"fuzz_{device_name()}.json"
    records = []
    for name in args.env:
        rec = fuzz_task(name, args.steps, args.batch, seed=args.seed, resolution=args.resolution,
                        bank_size=args.bank_size, backend=args.backend, chunk_steps=args.chunk_steps)
        records.append(rec)
        print(f"[fuzz] {name}: {rec['env_steps']} steps, " + ", ".join(f"{k} {rec[k]}" for k in COUNTS)
              + f", max speed {rec['max_speed']:.3g} m/s, p99 edge stretch {rec['p99_edge_stretch']} "
              f"(max {rec['max_edge_stretch']:.2f}), {rec['seconds']} s", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout
    doc = {"commit": commit.strip(), "command": "python experiments/fuzz.py " + " ".join(argv or sys.argv[1:]),
           "device": device_name(), "host": platform.node(), "date": time.strftime("%Y-%m-%d"),
           "full_run": all(r["env_steps"] >= FULL_STEPS for r in records),
           "label": ("acceptance run (>= 1e5 env steps per task)" if all(r["env_steps"] >= FULL_STEPS for r in records)
                     else f"REDUCED run: {args.steps} env steps per task requested, fewer than the 1e5 of the "
                          "acceptance (this machine is too slow for the full count)"),
           "tasks": records}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    print(f"[fuzz] wrote {out}")


if __name__ == "__main__":
    main()
