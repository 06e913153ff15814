"""Which cloth resolution (particles per side) and how many Jacobi passes reproduce the
reference resolution (0.00625 m spacing, 120 x 120 over 0.744 m, 30 passes)?

A scripted diagonal fold of the diagonal tasks' square cloth on the table: one picker grasps
the (-x, +z) corner, lifts it, carries it over the (+x, -z) corner, lowers, releases, and the
cloth settles. The measure is the issue's: the mean distance between the four grid corners'
final positions at a resolution and at the reference resolution (target <= 1 cm).

    python experiments/resolution_study.py                    # default sweep
    python experiments/resolution_study.py --resolutions 30 40 --iterations 10 20

Writes JSON records to experiments/results/resolution_study_<device>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dmfd_jax import sim
from dmfd_jax.sim import scripted

SIDE = 0.74375  # 120 particles at 0.00625 m
TABLE = ((0.0, 0.0, 0.0), (0.8, 0.1, 0.8))
GRASP_OFFSET = 0.056  # picker centre above the particle: on the sphere's surface
PEAK = 0.28           # height of the carried corner over its start at mid-fold (m); picker stays <= 0.45


def fold_plan(q: np.ndarray, n: int, cfg: sim.SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """Initial picker position [1, 3] and actions [T, 1, 4] of the scripted diagonal fold.

    The grasped corner travels on a half ellipse about the fold diagonal, PEAK m high at
    mid-fold: inside the half circle of the corner's distance to the fold line, so the carried
    triangle is never pulled taut and the rest of the cloth is not dragged.
    """
    grasp, target = (n - 1) * n, n - 1  # corner (-x, +z) onto corner (+x, -z)
    up = np.array([0.0, GRASP_OFFSET, 0.0], np.float32)
    start = q[grasp] + up
    end = q[target] + up + np.array([0.0, 0.02, 0.0], np.float32)
    radius = 0.5 * float(np.linalg.norm((start - end)[[0, 2]]))
    path = scripted.fold_path(start[None], end[None], steps=16, lift=PEAK - radius)
    close = np.zeros((1, 1, 4), np.float32)
    close[..., 3] = 1.0
    carry = scripted.path_to_actions(path, cfg)
    settle = np.zeros((12, 1, 4), np.float32)
    settle[..., 3] = -1.0
    acts = np.concatenate([close, carry, scripted.hold_then_release(1), settle])
    return start[None], acts[:, None]


def run_fold(n: int, iterations: int, substeps: int = 4, self_radius: float | None = None) -> tuple[np.ndarray, float]:
    """Final positions of the four grid corners [4, 3] and the wall time. ``self_radius``
    None: the grid spacing (the default of :func:`sim.cloth_model`)."""
    s = sim.spacing_for(SIDE, n)
    model = sim.cloth_model(1, n, n, spacing_x=s, spacing_z=s, boxes=[TABLE], self_radius=self_radius,
                            picker_low=(-1.0, 0.05, -1.0), picker_high=(1.0, 0.45, 1.0))
    cfg = dataclasses.replace(sim.CLOTH_CONFIG, iterations=iterations, substeps=substeps)
    q = sim.flat_grid_positions(n, n, s, s, height=0.1 + 0.005)
    picker, acts = fold_plan(q[0], n, cfg)
    state = sim.make_state(q, picker[None])
    t0 = time.perf_counter()
    final, _ = sim.rollout(model, state, jnp.asarray(acts), cfg)
    qf = np.asarray(jax.block_until_ready(final.particle_q))[0]
    corners = [0, n - 1, (n - 1) * n, n * n - 1]
    return qf[corners], time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolutions", nargs="+", type=int, default=[20, 30, 40, 60])
    ap.add_argument("--iterations", nargs="+", type=int, default=[5, 10, 20, 30])
    ap.add_argument("--reference", type=int, default=120)
    ap.add_argument("--reference-iterations", type=int, default=30)
    ap.add_argument("--self-radius", type=float, default=None,
                    help="self-collision distance (m) at every resolution; default: each grid's spacing")
    ap.add_argument("--out", type=str, default=None)
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    device = "cpu" if dev.platform == "cpu" else dev.device_kind.replace(" ", "_")

    ref, t_ref = run_fold(args.reference, args.reference_iterations, self_radius=args.self_radius)
    print(f"reference {args.reference}x{args.reference}, {args.reference_iterations} passes: {t_ref:.1f} s")
    print("reference corners (m):\n" + np.array2string(ref, precision=4))
    records = []
    print(f"{'res':>4s} {'passes':>6s} {'mean corner err (cm)':>21s} {'max (cm)':>9s} {'time (s)':>9s}")
    for n in args.resolutions:
        for it in args.iterations:
            corners, t = run_fold(n, it, self_radius=args.self_radius)
            err = np.linalg.norm(corners - ref, axis=-1)
            rec = {"device": device, "resolution": n, "iterations": it,
                   "reference_resolution": args.reference, "reference_iterations": args.reference_iterations,
                   "self_radius": args.self_radius,
                   "mean_corner_error_m": float(err.mean()), "max_corner_error_m": float(err.max()),
                   "corners": corners.tolist(), "reference_corners": ref.tolist(), "seconds": round(t, 2)}
            records.append(rec)
            print(f"{n:4d} {it:6d} {100 * err.mean():21.2f} {100 * err.max():9.2f} {t:9.1f}", flush=True)
    out = Path(args.out) if args.out else Path(__file__).parent / "results" / f"resolution_study_{device}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
