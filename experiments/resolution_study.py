"""Which cloth resolution (particles per side) and how many Jacobi passes reproduce the
reference resolution (0.00625 m spacing, 120 x 120 over 0.744 m, 30 passes)?

A scripted diagonal fold of the diagonal tasks' square cloth on the table: one picker grasps
the (-x, +z) corner, lifts it, carries it over the (+x, -z) corner, lowers, releases, and the
cloth settles. The measure is the issue's: the mean distance between the four grid corners'
final positions at a resolution and at the reference resolution (target <= 1 cm).

``--solvers pbd xpbd`` runs each solver against its own reference grid and, for XPBD, also
against the PBD reference (the reference FleX solver at 120 x 120, 30 passes). ``--measures hang``
measures the hanging-cloth sag at every resolution (and the reference): the same cloth hung by its
two top corners, the drop of its top edge's midpoint below them after ``--hang-steps`` env steps
(target: within 5 % across resolutions), and its drop below the top edge's inner points
(``scripted.hang_measures``: the drop below the corner particles grows like log(resolution) for any
converged solver, since a point-held membrane is singular there). ``--hang-damping`` and
``--hang-sleep 0`` let the cloth settle to its equilibrium instead of measuring a snapshot of its swing.
``--measures cantilever`` is the fabric cantilever test (``scripted.cantilever_cloth``): a strip clamped along one
edge with ``--cantilever-overhang`` m sticking out, settled (damped, no sleep), its free edge's droop and the
standard's bending length, at every resolution and each PBD bend stiffness of ``--bends`` (the reference grid at
the task's 1.0 only): which bend stiffness gives a grid the reference grid's bending. ``--bends`` sets the
non-reference grids' bend stiffness in the fold too.
XPBD runs at ``sim.defaults``' substeps and iterations for each resolution (``--xpbd-sweep``) whatever
``--iterations`` says.

    python experiments/resolution_study.py                    # default sweep (PBD)
    python experiments/resolution_study.py --resolutions 30 40 --iterations 10 20
    python experiments/resolution_study.py --solvers pbd xpbd --resolutions 40 --iterations 10 --measures fold hang
    python experiments/resolution_study.py --solvers xpbd pbd --resolutions 40 60 --iterations 10 --measures hang \
        --hang-steps 24 --hang-damping 10 --hang-sleep 0 --out experiments/results/resolution_hang_gs_cpu.json
    python experiments/resolution_study.py --resolutions 40 60 --iterations 10 --measures cantilever fold \
        --bends 1.0 0.1 0.02 --out /tmp/bend.json

Writes JSON records, each stamped with the commit and the command, to
experiments/results/resolution_study_<device>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dmfd_jax import provenance, sim
from dmfd_jax.sim import scripted
from dmfd_jax.sim.defaults import cloth_config
from dmfd_jax.sim.state import XPBD_SWEEPS

SIDE = 0.74375  # 120 particles at 0.00625 m
TABLE = ((0.0, 0.0, 0.0), (0.8, 0.1, 0.8))
GRASP_OFFSET = 0.056  # picker centre above the particle: on the sphere's surface
PEAK = 0.28           # height of the carried corner over its start at mid-fold (m); picker stays <= 0.45
# the cantilever strip: clamped over two spacings of the 40 grid (so its +-2 bend constraints are clamped too),
# wide enough that its middle row is no edge
CLAMP, STRIP_WIDTH = 0.04, 0.08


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


def solver_config(solver: str, iterations: int, substeps: int = 4, resolution: int = 0,
                  sweep: str = "gauss_seidel", self_collision: bool = True) -> sim.SimConfig:
    """PBD at the given passes and substeps; XPBD at sim.defaults' choice for the resolution and sweep."""
    if solver == "xpbd":
        return cloth_config(resolution, solver="xpbd", sweep=sweep, self_collision=self_collision)
    return dataclasses.replace(sim.CLOTH_CONFIG, iterations=iterations, substeps=substeps,
                               self_collision=self_collision)


def run_hang(n: int, cfg: sim.SimConfig, steps: int, top: float = 1.0, clip: float = 0.0) -> dict:
    """The cloth hung by its two top corners ``top`` m up, vertical and unstretched at the start,
    after ``steps`` env steps: scripted.hang_measures (m) and the wall time."""
    # top 1 m: XPBD's small substeps move a particle by ~g dt^2 per substep, a few float32 steps at
    # 2 m (where the spacing of float32 values is twice that below 1 m): rounding there kept the
    # cloth from settling
    model, state = scripted.hanging_cloth(n, SIDE, top=top, clip=clip)
    t0 = time.perf_counter()
    final, _ = sim.rollout(model, state, jnp.zeros((steps, 1, 1, 4)), cfg)
    qf = np.asarray(jax.block_until_ready(final.particle_q))[0]
    return {**scripted.hang_measures(np.asarray(state.particle_q)[0], qf, n),
            "seconds": round(time.perf_counter() - t0, 2)}


def run_cantilever(n: int, cfg: sim.SimConfig, overhang: float, steps: int, bend: float = 1.0) -> dict:
    """The n x n cloth's cantilever strip (``scripted.cantilever_cloth``: clamped over CLAMP m, STRIP_WIDTH m wide)
    at PBD bend stiffness ``bend``, after ``steps`` env steps: scripted.cantilever_measures and the wall time."""
    model, state, shape = scripted.cantilever_cloth(n, SIDE, overhang, CLAMP, STRIP_WIDTH,
                                                    stiffness=(*sim.REFERENCE_STIFFNESS[:2], bend))
    t0 = time.perf_counter()
    final, _ = sim.rollout(model, state, jnp.zeros((steps, 1, 1, 4)), cfg)
    qf = np.asarray(jax.block_until_ready(final.particle_q))[0]
    return {**scripted.cantilever_measures(np.asarray(state.particle_q)[0], qf, shape),
            "seconds": round(time.perf_counter() - t0, 2)}


def run_fold(n: int, iterations: int, substeps: int = 4, self_radius: float | None = None,
             solver: str = "pbd", sweep: str = "gauss_seidel", self_collision: bool = True,
             bend: float = 1.0) -> tuple[np.ndarray, float]:
    """Final positions of the four grid corners [4, 3] and the wall time. ``self_radius``
    None: the grid spacing (the default of :func:`sim.cloth_model`); ``bend``: the PBD bend stiffness."""
    s = sim.spacing_for(SIDE, n)
    model = sim.cloth_model(1, n, n, spacing_x=s, spacing_z=s, boxes=[TABLE], self_radius=self_radius,
                            picker_low=(-1.0, 0.05, -1.0), picker_high=(1.0, 0.45, 1.0),
                            stiffness=(*sim.REFERENCE_STIFFNESS[:2], bend))
    cfg = solver_config(solver, iterations, substeps, n, sweep, self_collision)
    q = sim.flat_grid_positions(n, n, s, s, height=0.1 + 0.005)
    picker, acts = fold_plan(q[0], n, cfg)
    state = sim.make_state(q, picker[None])
    t0 = time.perf_counter()
    final, _ = sim.rollout(model, state, jnp.asarray(acts), cfg)
    qf = np.asarray(jax.block_until_ready(final.particle_q))[0]
    corners = [0, n - 1, (n - 1) * n, n * n - 1]
    return qf[corners], time.perf_counter() - t0


class _Records(list):
    """The records so far, rewritten to ``path`` after each one: a long sweep cut short keeps its results."""

    def __init__(self, path: Path):
        super().__init__()
        self.path = path

    def append(self, rec) -> None:
        super().append(rec)
        self.path.write_text(json.dumps(list(self), indent=1) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolutions", nargs="+", type=int, default=[20, 30, 40, 60])
    ap.add_argument("--iterations", nargs="+", type=int, default=[5, 10, 20, 30])
    ap.add_argument("--reference", type=int, default=120)
    ap.add_argument("--reference-iterations", type=int, default=30)
    ap.add_argument("--self-radius", type=float, default=None,
                    help="self-collision distance (m) at every resolution; default: each grid's spacing")
    ap.add_argument("--solvers", nargs="+", default=["pbd"], choices=sim.SOLVERS)
    ap.add_argument("--measures", nargs="+", default=["fold"], choices=("fold", "hang", "cantilever"))
    ap.add_argument("--bends", nargs="+", type=float, default=[1.0],
                    help="PBD bend stiffness of the grids other than the reference (the fold and the cantilever)")
    ap.add_argument("--cantilever-overhang", type=float, default=0.11,
                    help="free length of the cantilever strip (m): the diagonal experts' flap beyond their grasp")
    ap.add_argument("--cantilever-steps", type=int, default=40, help="env steps the strip settles (damped, no sleep)")
    ap.add_argument("--hang-steps", type=int, default=12, help="env steps of the hanging cloth (0.08 s each)")
    ap.add_argument("--hang-damping", type=float, default=None,
                    help="viscous damping (1/s) of the hanging cloth; default: the solver's. More damping settles "
                         "it sooner and leaves its equilibrium as it is")
    ap.add_argument("--hang-sleep", type=float, default=None,
                    help="sleep threshold (m/s) of the hanging cloth; default: the solver's. 0: no particle "
                         "sleeps, so the cloth is not frozen part way through a swing")
    ap.add_argument("--hang-clips", nargs="+", type=float, default=[0.0],
                    help="sizes (m) of the clips holding the corners (scripted.hanging_cloth); 0: the corner particle")
    ap.add_argument("--xpbd-sweep", default="gauss_seidel", choices=XPBD_SWEEPS)
    ap.add_argument("--self-collision", default="on", choices=("on", "off"),
                    help="off: the fold without cloth self-collision, to tell its share of a fold's error")
    ap.add_argument("--out", type=str, default=None)
    args = ap.parse_args(argv)
    if not all(0.0 <= b <= 1.0 for b in args.bends):
        ap.error(f"--bends: PBD stiffness must be in [0, 1], got {args.bends}")
    device = provenance.device_name()
    stamp = {"device": device, "commit": provenance.commit(), "command": provenance.command(argv)}
    out = Path(args.out) if args.out else Path(__file__).parent / "results" / f"resolution_study_{device}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    records = _Records(out)
    refs = {}
    sweep = args.xpbd_sweep
    self_on = args.self_collision == "on"

    def config(solver: str, n: int, iterations: int) -> sim.SimConfig:
        return solver_config(solver, iterations, resolution=n, sweep=sweep, self_collision=self_on)

    def solver_fields(solver: str, cfg: sim.SimConfig) -> dict:
        return {"solver": solver, **({"xpbd_sweep": sweep} if solver == "xpbd" else {}),
                "iterations": cfg.iterations, "substeps": cfg.substeps, "self_collision": cfg.self_collision}

    for solver in args.solvers if "fold" in args.measures else []:
        ref_cfg = config(solver, args.reference, args.reference_iterations)
        ref, t_ref = run_fold(args.reference, args.reference_iterations, self_radius=args.self_radius, solver=solver,
                              sweep=sweep, self_collision=self_on)
        refs[solver] = (ref, ref_cfg)
        print(f"{solver} reference {args.reference}x{args.reference}: {t_ref:.1f} s")
        print("reference corners (m):\n" + np.array2string(ref, precision=4))
        records.append({**stamp, "measure": "fold", **solver_fields(solver, ref_cfg), "resolution": args.reference,
                        "reference": True, "corners": ref.tolist(), "seconds": round(t_ref, 2)})
        print(f"{'solver':>6s} {'res':>4s} {'passes':>6s} {'vs':>5s} {'mean corner err (cm)':>21s} {'max (cm)':>9s}")
        for n in args.resolutions:
            for it, bend in itertools.product(args.iterations if solver == "pbd" else [config(solver, n, 0).iterations],
                                              args.bends if solver == "pbd" else [1.0]):
                cfg = config(solver, n, it)
                corners, t = run_fold(n, it, self_radius=args.self_radius, solver=solver, sweep=sweep,
                                     self_collision=self_on, bend=bend)
                against = [solver] + (["pbd"] if solver != "pbd" and "pbd" in refs else [])
                for vs in against:
                    ref_corners, vs_cfg = refs[vs]
                    err = np.linalg.norm(corners - ref_corners, axis=-1)
                    records.append({**stamp, "measure": "fold", **solver_fields(solver, cfg), "resolution": n,
                                    "reference_solver": vs, "reference_resolution": args.reference,
                                    "reference_iterations": vs_cfg.iterations, "reference_substeps": vs_cfg.substeps,
                                    "self_radius": args.self_radius, "bend": bend,
                                    "mean_corner_error_m": float(err.mean()), "max_corner_error_m": float(err.max()),
                                    "corners": corners.tolist(), "reference_corners": ref_corners.tolist(),
                                    "seconds": round(t, 2)})
                    print(f"{solver:>6s} {n:4d} {it:6d} {vs:>5s} {100 * err.mean():21.2f} {100 * err.max():9.2f}"
                          f" (bend {bend})", flush=True)
    for solver in args.solvers if "hang" in args.measures else []:
        for clip in args.hang_clips:
            for n in sorted(set(args.resolutions) | {args.reference}):
                cfg = config(solver, n, args.reference_iterations if n >= args.reference else args.iterations[0])
                if args.hang_damping is not None:
                    cfg = dataclasses.replace(cfg, damping=args.hang_damping)
                if args.hang_sleep is not None:
                    cfg = dataclasses.replace(cfg, sleep_speed=args.hang_sleep)
                r = run_hang(n, cfg, args.hang_steps, clip=clip)
                records.append({**stamp, "measure": "hang", **solver_fields(solver, cfg), "resolution": n,
                                "env_steps": args.hang_steps, "damping": cfg.damping, "sleep_speed": cfg.sleep_speed,
                                "clip_m": clip, **r})
                print(f"hang {solver} {n}x{n} clip {clip} m ({cfg.substeps} substeps x {cfg.iterations} passes): "
                      f"top edge sags {100 * r['top_sag_m']:.3f} cm ({100 * r['inner_sag_m']:.3f} cm below its "
                      f"inner points), bottom edge drops {100 * r['bottom_drop_m']:.3f} cm ({r['seconds']:.0f} s)",
                      flush=True)
    for solver in args.solvers if "cantilever" in args.measures else []:
        for n in sorted(set(args.resolutions) | {args.reference}):
            cfg = config(solver, n, args.reference_iterations if n >= args.reference else args.iterations[0])
            # damped and never asleep: the strip's equilibrium, not a snapshot of its swing
            cfg = dataclasses.replace(cfg, damping=10.0, sleep_speed=0.0)
            for bend in [1.0] if n >= args.reference or solver != "pbd" else args.bends:
                r = run_cantilever(n, cfg, args.cantilever_overhang, args.cantilever_steps, bend)
                records.append({**stamp, "measure": "cantilever", **solver_fields(solver, cfg), "resolution": n,
                                "bend": bend, "env_steps": args.cantilever_steps, "damping": cfg.damping,
                                "clamp_m": CLAMP, "width_m": STRIP_WIDTH, **r})
                print(f"cantilever {solver} {n}x{n} bend {bend} ({cfg.substeps} substeps x {cfg.iterations} passes): "
                      f"{100 * r['overhang_m']:.2f} cm overhang drops {100 * r['tip_drop_m']:.2f} cm, chord "
                      f"{r['chord_angle_deg']:.1f} deg, bending length {100 * r['bending_length_m']:.2f} cm",
                      flush=True)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
