"""Expert p̂(H) of the diagonal tasks at the default and at the reference resolution (120 x 120).

The diagonal tasks have one initial state and a deterministic CPU simulator, so one episode per
task and resolution is the whole distribution. Usage:

    python experiments/experts_reference_resolution.py [--resolutions 40 120] [--iterations 10 6] [--out PATH]

``--iterations``: the Jacobi passes per substep to try below the reference grid (0: the task's default,
sim.defaults.DEFAULT_CLOTH_ITERATIONS); the reference grid runs ``--reference-iterations`` (0: its own 30), to
see whether its expert still changes with more passes (a Jacobi pass moves a correction one particle, so the
120 grid needs more passes than the 40 grid for the same convergence).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

from dmfd_jax import env, provenance
from dmfd_jax.data import demos
from dmfd_jax.sim.defaults import REFERENCE_CLOTH_RESOLUTION


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["cloth_fold_diag_pinned", "cloth_fold_diag"])
    ap.add_argument("--resolutions", nargs="+", type=int, default=[40, 120])
    ap.add_argument("--iterations", nargs="+", type=int, default=[0])
    ap.add_argument("--reference-iterations", nargs="+", type=int, default=[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    device = provenance.device_name()
    records = []
    for task in args.tasks:
        for res in args.resolutions:
            for it in (args.iterations if res < REFERENCE_CLOTH_RESOLUTION else args.reference_iterations):
                t0 = time.perf_counter()
                e, params = env.make(task, num_envs=1, overrides={"object.resolution": res,
                                                                  **({"object.iterations": it} if it else {})})
                data = demos.generate(e, params, jax.random.key(0), 1)
                p = float(data.final_normalized_performance.mean())
                rec = {"task": task, "resolution": res, "iterations": e.task.sim_config.iterations, "episodes": 1,
                       "p_hat": p, "horizon": e.horizon, "device": device,
                       "seconds": round(time.perf_counter() - t0, 1),
                       "commit": provenance.commit(), "command": provenance.command(argv)}
                records.append(rec)
                print(json.dumps(rec), flush=True)
    out = Path(args.out) if args.out else (Path(__file__).parent / "results" /
                                           f"experts_reference_resolution_{device}.json")
    out.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
