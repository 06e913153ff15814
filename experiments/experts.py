"""Expert demonstrations and expert evaluation for the DMfD tasks.

    python experiments/experts.py --env cloth_fold_diag --episodes 1000 [--obs image] [--out PATH]
        runs the task's expert, writes the dataset (PATH.npz + PATH.json; default
        data/demos/<env>_<obs>_<episodes>) and prints p_hat statistics.
    python experiments/experts.py --eval [--env straighten_rope cloth_fold ...] [--episodes 100]
        evaluates each expert (state mode, no dataset) and writes JSON records
        {task, resolution, episodes, mean, std, median, p25, p75, ...} to
        experiments/results/experts.json (records of other tasks/resolutions are kept).

``make experts ENV=cloth_fold_diag N=100 ARGS="--obs image"`` runs the first form.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax

from dmfd_jax import env as dmfd_env
from dmfd_jax import provenance
from dmfd_jax.data import demos
from dmfd_jax.provenance import device_name

ROOT = Path(__file__).resolve().parents[1]

RESULTS = ROOT / "experiments" / "results" / "experts.json"
# Paper's expert p_hat(H) (reference_setup.md), for the printout.
PAPER = {"straighten_rope": 0.829, "cloth_fold": 0.706, "cloth_fold_diag_pinned": 0.906, "cloth_fold_diag": 0.927}


def progress(done, total, seconds):
    rate = done / max(seconds, 1e-9)
    print(f"  {done}/{total} episodes, {seconds:.0f} s ({rate:.2f} episodes/s)", flush=True)


def make(args, name: str, obs: str):
    from dmfd_jax.tasks.spec import parse_overrides

    overrides = parse_overrides(args.env_overrides or ())  # the same items as make train SET=... takes
    if args.resolution:
        overrides["object.resolution"] = args.resolution
    return dmfd_env.make(name, num_envs=args.batch, obs_mode=obs, horizon=args.horizon, bank_size=args.bank_size,
                         backend=args.backend, overrides=overrides, verbose=True)


def fmt(s: dict) -> str:
    return (f"mean {s['mean']:.3f} +- {s['std']:.3f}, median {s['median']:.3f} "
            f"[{s['p25']:.3f}, {s['p75']:.3f}]")


def cmd_generate(args) -> None:
    name = args.env[0]
    env, params = make(args, name, args.obs)
    out = args.out or ROOT / "data" / "demos" / f"{env.name}_{args.obs}_{args.episodes}"
    print(f"[experts] {env.name}: {args.episodes} episodes x {env.horizon} steps, obs={args.obs}, "
          f"batch {env.num_envs}, grid {env.task.nx}x{env.task.ny}, {device_name()}")
    data = demos.generate(env, params, jax.random.key(args.seed), args.episodes, progress=progress, noise=args.noise,
                          noise_holding=args.noise_holding)
    npz, man = demos.save(data, out)
    mb = npz.stat().st_size / 2**20
    print(f"[experts] p_hat(H): {fmt(data.meta['normalized_performance'])} (paper expert {PAPER.get(env.name, '?')})")
    print(f"[experts] wrote {npz} ({mb:.1f} MiB, {mb / args.episodes:.2f} MiB/episode) and {man.name}")


def cmd_eval(args) -> None:
    names = args.env or list(PAPER)
    records = json.loads(RESULTS.read_text()) if RESULTS.exists() else []
    for name in names:
        env, params = make(args, name, "state")
        t0 = time.perf_counter()
        data = demos.generate(env, params, jax.random.key(args.seed), args.episodes, progress=progress)
        seconds = time.perf_counter() - t0
        p = data.final_normalized_performance
        s = demos.summary(p)
        rec = {"task": env.name, "resolution": env.task.nx, "episodes": int(args.episodes), **s,
               "horizon": env.horizon, "batch": env.num_envs, "device": device_name(), "backend": args.backend,
               "seconds": round(seconds, 1), "paper_expert": PAPER.get(env.name),
               "host": platform.node(), "date": time.strftime("%Y-%m-%d"), "commit": provenance.commit(),
               "command": provenance.command()}
        print(f"[eval] {env.name} (res {env.task.nx}, H {env.horizon}, {args.episodes} eps): {fmt(s)}; "
              f"paper {PAPER.get(env.name)}; {seconds:.0f} s", flush=True)
        key = (rec["task"], rec["resolution"], rec["horizon"])
        records = [r for r in records if (r["task"], r["resolution"], r.get("horizon")) != key] + [rec]
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(records, indent=1))
    print(f"[eval] wrote {RESULTS}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", nargs="*", default=None, help=f"environment(s); valid: {', '.join(dmfd_env.registered())}")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--obs", choices=("state", "image"), default="state")
    ap.add_argument("--out", type=Path, default=None, help="dataset path without suffix")
    ap.add_argument("--eval", action="store_true", help="evaluate the experts, write experiments/results/experts.json")
    ap.add_argument("--batch", type=int, default=None, help="envs simulated at once (default: min(episodes, 100) on a "
                    "GPU, 8 on the CPU; the diagonal tasks' single variation is deterministic on the CPU)")
    ap.add_argument("--horizon", type=int, default=None, help="default: the spec's (75)")
    ap.add_argument("--resolution", type=int, default=None, help="cloth particles per side (spec override)")
    ap.add_argument("--env-overrides", nargs="*", default=None,
                    help="spec fields replaced, 'dotted.field=value' (as make train SET=...), for demos a run with "
                         "the same overrides can load")
    ap.add_argument("--bank-size", type=int, default=None)
    ap.add_argument("--backend", choices=("warp", "jax"), default="warp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.0, help="DART noise: std of the Gaussian added to the "
                    "executed picker moves, spread from 0 to this over each batch (demos.generate)")
    ap.add_argument("--noise-holding", action="store_true", help="put the noise only on the moves of pickers that "
                    "hold a particle: the approach and the grasp stay the expert's (train.py --demo-noise-holding)")
    args = ap.parse_args(argv)
    if args.batch is None:
        args.batch = min(args.episodes, 100 if jax.default_backend() == "gpu" else 8)
    if args.eval:
        cmd_eval(args)
    else:
        if not args.env or len(args.env) != 1:
            ap.error("dataset generation takes exactly one --env")
        cmd_generate(args)


if __name__ == "__main__":
    main()
