"""Why does the scripted diagonal-fold expert score lower on a finer cloth grid? (issue 15, simulator fidelity)

Runs the diagonal experts (one deterministic episode each) at several grid resolutions and reports, per run:

* p_hat, and the metric's two components: the RMS distance (m) between the edges the fold should pair
  (column 0 vs row 0, "left-top"; row -1 vs column -1, "bottom-right"), and their profiles along the edge
  (normalised edge coordinate s in [0, 1]). p = -sqrt(n_ref) (rms_lt + rms_br), so p_hat = 1 - (rms_lt + rms_br) /
  (rms_lt0 + rms_br0): the metric is a pair of RMS distances, its resolution dependence is only the sampling.
* the metric recomputed on the same final shape with each edge resampled (linear interpolation in s) to
  ``--resample`` points, so a coarse and a fine run are scored on the same number of edge points;
  the p_hat of an ideal fold (the carried triangle mirrored exactly onto the other, one self radius up) at that
  grid, the metric's own ceiling.
* the grasp: which particle the picker holds (the simulator holds exactly one particle per picker, the
  nearest within reach), where it lies on the cloth (grid and metres from the carried corner), how many
  particles were within reach when it grasped, its share of the cloth's mass, and the grasp / release steps.
* the carried corner and the held particle at release and at the end: their error from their mirror targets
  (3-D and horizontal), the stretch of the cloth between the held particle and the corner, the largest stretch
  of a structural spring, and the shape of the final state (heights of the folded and the lower layer, drag
  of the lower layer from its reset position, the share of particles piled more than a layer high).

Plan variations (``--plan field=value``, fields of tasks.cloth_fold_diag.DiagonalPlan) test the expert's
knobs (drop_gap, speed, hover, inset, col_inset, crease); ``--configs 40 80:20 120`` picks resolutions and
Jacobi passes (RES[:ITERATIONS], 0 or absent: the task's default, 10 below 120 and 30 at 120).

    python experiments/expert_gap_report.py --configs 40 60 80 --out /tmp/gap/trend.json
    python experiments/expert_gap_report.py --tasks cloth_fold_diag --configs 80 --plan drop_gap=3 --out /tmp/gap/x.json

``--set dotted.field=value ...`` replaces task-spec fields (tasks.spec.parse_overrides), e.g. a point-sized
picker with the same reach, ``--set pickers.radius=0.001 pickers.threshold=0.054``, to see what the picker
sphere's contact with the cloth does to the gap.

``--save-final DIR`` writes each run's q0 and final particle positions (npz) for cross-resolution analysis.
Prints one JSON record per run and writes them all to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from dmfd_jax import env as envs
from dmfd_jax import provenance
from dmfd_jax.tasks import cloth_fold_diag as cfd
from dmfd_jax.tasks.spec import parse_overrides

S_PROFILE = np.linspace(0.0, 1.0, 11)


# ---------------------------------------------------------------------------------------------
# metric helpers (NumPy; the task's formula, see ClothFoldDiagonal.performance)
# ---------------------------------------------------------------------------------------------

def edges(q: np.ndarray, n: int):
    g = q.reshape(n, n, 3)
    return g[0], g[-1], g[:, 0], g[:, -1]  # top (row 0), bottom (row -1), left (col 0), right (col -1)


def resample_edge(e: np.ndarray, m: int) -> np.ndarray:
    """An edge [n, 3] (uniform in s) linearly interpolated at m uniform points of s."""
    n = e.shape[0]
    s, t = np.linspace(0, 1, n), np.linspace(0, 1, m)
    return np.stack([np.interp(t, s, e[:, k]) for k in range(3)], -1)


def components(q: np.ndarray, n: int, m: int | None = None) -> dict:
    top, bottom, left, right = edges(q, n)
    if m:
        top, bottom, left, right = (resample_edge(x, m) for x in (top, bottom, left, right))
    d_lt = np.linalg.norm(left - top, axis=-1)
    d_br = np.linalg.norm(bottom - right, axis=-1)
    s = np.linspace(0, 1, d_lt.shape[0])
    return {"rms_lt": float(np.sqrt(np.mean(d_lt ** 2))), "rms_br": float(np.sqrt(np.mean(d_br ** 2))),
            "profile_lt": [round(float(v), 4) for v in np.interp(S_PROFILE, s, d_lt)],
            "profile_br": [round(float(v), 4) for v in np.interp(S_PROFILE, s, d_br)]}


def p_hat(q, q0, n, m=None) -> float:
    c, c0 = components(q, n, m), components(q0, n, m)
    return 1.0 - (c["rms_lt"] + c["rms_br"]) / (c0["rms_lt"] + c0["rms_br"])


def ideal_fold(q0: np.ndarray, n: int, gap: float) -> np.ndarray:
    """The carried triangle (row > col, the (-x, +z) corner's side) placed exactly on its mirror, gap up."""
    g = q0.reshape(n, n, 3).copy()
    r, c = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up = r > c
    g[up] = g[c[up], r[up]] + np.asarray([0.0, gap, 0.0])
    return g.reshape(-1, 3)


# ---------------------------------------------------------------------------------------------
# one run
# ---------------------------------------------------------------------------------------------

def rollout_fn(e, expert):
    """jit(key, params) -> per-step records of one expert episode."""
    @jax.jit
    def run(key, params):
        state, ts = e.reset(key, params)
        es = expert.init(state, params)

        def body(carry, k):
            state, ts, es = carry
            es, action = expert.act(k, es, state, params)
            state, ts = e.step(k, state, action, params)
            rec = {"q": state.sim.particle_q[0], "picker": state.sim.picker_q[0], "held": state.sim.held[0],
                   "phase": es.phase[0], "p_hat": ts.info["normalized_performance"][0],
                   "pick": action[0, 3] > 0}
            return (state, ts, es), rec

        (state, ts, _), rec = jax.lax.scan(body, (state, ts, es), jax.random.split(key, e.horizon))
        return rec, state.q0[0], state.model, state.sim.inv_mass[0]

    return run


def measure(task: str, res: int, iters: int, plan_items: dict, resample: int, save_dir: str | None,
            spec_items: dict | None = None) -> dict:
    t0 = time.perf_counter()
    ov = {**(spec_items or {}), "object.resolution": res, **({"object.iterations": iters} if iters else {})}
    e, params = envs.make(task, num_envs=1, overrides=ov)
    tk = e.task
    n = tk.nx
    base = cfd.PINNED_PLAN if tk.spec.object.pinned else cfd.UNPINNED_PLAN
    plan = dataclasses.replace(base, **plan_items)
    expert = tk.expert(e, plan)
    rec, q0, model, inv_mass = jax.device_get(rollout_fn(e, expert)(jax.random.key(0), params))
    q = np.asarray(rec["q"])            # [T, N, 3] after each step
    held = np.asarray(rec["held"])[:, 0]
    picker = np.asarray(rec["picker"])[:, 0]
    phase = np.asarray(rec["phase"])
    q0 = np.asarray(q0)
    qf = q[-1]
    spacing = float(tk.spacing)
    self_radius = float(np.asarray(model.self_radius)[0])
    reach = float(np.asarray(model.pick_distance)[0])

    out = {"task": task, "resolution": n, "iterations": tk.sim_config.iterations,
           "substeps": tk.sim_config.substeps, "plan": {k: getattr(plan, k) for k in
                                                       ("inset", "col_inset", "drop_gap", "speed", "hover", "press",
                                                        "crease", "hold_steps", "rise")}
                    | {"approach": list(plan.approach)},
           "spacing_m": spacing, "self_radius_m": self_radius, "pick_reach_m": reach,
           "p_hat_env": float(rec["p_hat"][-1]),
           "p_hat_trace_every5": [round(float(v), 3) for v in np.asarray(rec["p_hat"])[4::5]]}

    # metric: components, resampled, ideal fold
    out["p_hat_numpy"] = p_hat(qf, q0, n)
    out["final"] = components(qf, n)
    out["reset"] = {k: v for k, v in components(q0, n).items() if k.startswith("rms")}
    out[f"p_hat_resampled_{resample}"] = p_hat(qf, q0, n, resample)
    out["p_hat_ideal_fold_gap_self_radius"] = p_hat(ideal_fold(q0, n, self_radius), q0, n)
    out["p_hat_ideal_fold_gap_0"] = p_hat(ideal_fold(q0, n, 0.0), q0, n)

    # grasp
    t_grasp = int(np.argmax(held >= 0)) if (held >= 0).any() else -1
    t_release = int(np.nonzero(held >= 0)[0].max()) if (held >= 0).any() else -1
    corner, target_corner = n * (n - 1), n - 1          # (row n-1, col 0) onto (row 0, col n-1)
    g_aim = cfd.grasp_particle(plan, n, n)
    out["phases_first_step"] = {name: (int(np.argmax(phase == i)) if (phase == i).any() else -1)
                                for i, name in enumerate(["approach", "descend", "grasp", "fold", "hold", "release"])}
    if t_grasp >= 0:
        h = int(held[t_grasp])
        r, c = divmod(h, n)
        mirror = c * n + r
        qb = q[t_grasp - 1] if t_grasp > 0 else q0
        pb = picker[t_grasp - 1] if t_grasp > 0 else picker[0]
        dists = np.linalg.norm(qb - pb, axis=-1)
        within = int(np.sum((dists <= reach) & (inv_mass > 0)))
        # the stencil neighbourhood the picker covers physically: particles within the sphere's footprint
        foot = int(np.sum(np.linalg.norm((qb - pb)[:, [0, 2]], axis=-1) <= 0.05))
        qr = q[t_release]
        out["grasp"] = {
            "step": t_grasp, "release_step": t_release, "steps_held": int(np.sum(held >= 0)),
            "aimed_particle_rc": list(divmod(g_aim, n)), "held_particle_rc": [r, c],
            "held_particle_uv": [round(c / (n - 1), 4), round((n - 1 - r) / (n - 1), 4)],
            "held_from_corner_m": float(np.linalg.norm(q0[h] - q0[corner])),
            "held_is_aimed": h == g_aim,
            "held_particles": 1,  # the simulator's rule: one particle per picker
            "particles_within_reach_at_grasp": within, "particles_under_sphere_footprint": foot,
            "picker_minus_held_at_grasp_m": [round(float(v), 4) for v in (picker[t_grasp] - q[t_grasp][h])],
            "at_release": {
                "held_to_mirror_m": float(np.linalg.norm(qr[h] - qr[mirror])),
                "held_to_mirror_xz_m": float(np.linalg.norm((qr[h] - qr[mirror])[[0, 2]])),
                "held_height_over_mirror_m": float(qr[h, 1] - qr[mirror, 1]),
                "corner_to_target_m": float(np.linalg.norm(qr[corner] - qr[target_corner])),
                "corner_to_target_xz_m": float(np.linalg.norm((qr[corner] - qr[target_corner])[[0, 2]])),
                "corner_height_over_target_m": float(qr[corner, 1] - qr[target_corner, 1]),
                "held_corner_dist_over_rest": float(np.linalg.norm(qr[h] - qr[corner]) /
                                                    max(np.linalg.norm(q0[h] - q0[corner]), 1e-9)),
                "picker_y_m": float(picker[t_release, 1]),
            },
        }
        # largest structural-spring stretch during the hold (worst step between grasp and release)
        g = q[t_grasp:t_release + 1].reshape(-1, n, n, 3)
        sh = np.linalg.norm(g[:, :, 1:] - g[:, :, :-1], axis=-1) / spacing
        sv = np.linalg.norm(g[:, 1:] - g[:, :-1], axis=-1) / spacing
        out["grasp"]["max_spring_stretch_while_held"] = float(max(sh.max(), sv.max()))
        stretches = np.concatenate([sh.ravel(), sv.ravel()])
        out["grasp"]["p99_spring_stretch_while_held"] = float(np.percentile(stretches, 99))
        # stretch of the cloth next to the held particle, worst step
        gh = q[t_grasp:t_release + 1]
        nb = [j for j in (h - 1, h + 1, h - n, h + n) if 0 <= j < n * n and abs(j % n - h % n) <= 1]
        out["grasp"]["max_neighbour_stretch_of_held"] = float(
            np.max(np.linalg.norm(gh[:, nb] - gh[:, [h]], axis=-1)) / spacing)
        out["final_held_to_mirror_m"] = float(np.linalg.norm(qf[h] - qf[mirror]))

    # final shape
    gf, g0 = qf.reshape(n, n, 3), q0.reshape(n, n, 3)
    rr, cc = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up, low = rr > cc, rr < cc
    table = float(np.median(q0[:, 1]))
    out["final_shape"] = {
        "corner_to_target_m": float(np.linalg.norm(qf[corner] - qf[target_corner])),
        "corner_to_target_xz_m": float(np.linalg.norm((qf[corner] - qf[target_corner])[[0, 2]])),
        "corner_height_over_target_m": float(qf[corner, 1] - qf[target_corner, 1]),
        "other_corners_moved_m": [float(np.linalg.norm(qf[i] - q0[i])) for i in (0, n * n - 1)],
        "target_corner_moved_m": float(np.linalg.norm(qf[target_corner] - q0[target_corner])),
        "rest_height_m": table,
        "upper_layer_height_mean_m": float(gf[up][:, 1].mean() - table),
        "upper_layer_height_std_m": float(gf[up][:, 1].std()),
        "lower_layer_height_mean_m": float(gf[low][:, 1].mean() - table),
        "lower_layer_drag_mean_m": float(np.linalg.norm((gf[low] - g0[low])[:, [0, 2]], axis=-1).mean()),
        "lower_layer_drag_max_m": float(np.linalg.norm((gf[low] - g0[low])[:, [0, 2]], axis=-1).max()),
        # carried triangle vs its ideal (mirror, horizontally): how far it lies from where it should
        "upper_vs_mirror_xz_mean_m": float(np.linalg.norm((gf[up] - gf[cc[up], rr[up]])[:, [0, 2]], axis=-1).mean()),
        "upper_vs_mirror_xz_p90_m": float(np.percentile(np.linalg.norm((gf[up] - gf[cc[up], rr[up]])[:, [0, 2]],
                                                                        axis=-1), 90)),
        "share_above_2cm": float(np.mean(qf[:, 1] - table > 0.02)),
        "share_above_5cm": float(np.mean(qf[:, 1] - table > 0.05)),
        "max_height_m": float(qf[:, 1].max() - table),
        # the carried edges' length over the rest length (stretch or slack of the folded edges)
        "left_edge_length_over_rest": float(np.linalg.norm(np.diff(gf[:, 0], axis=0), axis=-1).sum() /
                                            np.linalg.norm(np.diff(g0[:, 0], axis=0), axis=-1).sum()),
        "bottom_edge_length_over_rest": float(np.linalg.norm(np.diff(gf[-1], axis=0), axis=-1).sum() /
                                              np.linalg.norm(np.diff(g0[-1], axis=0), axis=-1).sum()),
        # the carried edges' chord over rest (a compressed, wrinkled edge has a short chord)
        "left_edge_chord_over_rest": float(np.linalg.norm(gf[-1, 0] - gf[0, 0]) / np.linalg.norm(g0[-1, 0] - g0[0, 0])),
        "bottom_edge_chord_over_rest": float(np.linalg.norm(gf[-1, -1] - gf[-1, 0]) /
                                             np.linalg.norm(g0[-1, -1] - g0[-1, 0])),
    }
    if save_dir:
        Path(save_dir).mkdir(parents=True, exist_ok=True)
        tag = "_".join(f"{k}{v}" for k, v in sorted(plan_items.items()))
        path = Path(save_dir) / f"{task}_{n}_it{out['iterations']}{'_' + tag if tag else ''}.npz"
        np.savez_compressed(path, q0=q0, qf=qf, q=q[::5], held=held, picker=picker, phase=phase)
        out["saved"] = str(path)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def parse_plan(items) -> dict:
    """``["inset=3", "approach=0,0.05,0"]`` as DiagonalPlan fields: values read as TOML by the task layer's
    field=value parser (tasks.spec.parse_overrides), a comma list (or TOML array) as a tuple of floats."""
    try:
        out = parse_overrides(items or [])
    except ValueError as err:
        raise SystemExit(f"--plan: {err}") from None
    fields = {f.name for f in dataclasses.fields(cfd.DiagonalPlan)}
    for k, v in out.items():
        if k not in fields:
            raise SystemExit(f"unknown plan field {k!r}")
        if isinstance(v, list) or (isinstance(v, str) and "," in v):
            out[k] = tuple(float(x) for x in (v if isinstance(v, list) else v.split(",")))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["cloth_fold_diag_pinned", "cloth_fold_diag"])
    ap.add_argument("--configs", nargs="+", default=["40", "60", "80"], help="RES[:ITERATIONS]")
    ap.add_argument("--plan", nargs="*", default=[], help="DiagonalPlan field=value overrides")
    ap.add_argument("--resample", type=int, default=40, help="edge points of the resampled metric")
    ap.add_argument("--set", nargs="*", default=[], dest="spec_items",
                    help="task-spec overrides, dotted.field=value (as make train SET=), e.g. pickers.radius=0.001")
    ap.add_argument("--save-final", default=None, help="directory for npz of q0 / final / trajectory")
    ap.add_argument("--out", default="experiments/results/expert_gap_cpu.json")
    argv = sys.argv[1:] if argv is None else argv
    args = ap.parse_args(argv)
    plan_items = parse_plan(args.plan)
    spec_items = parse_overrides(args.spec_items)
    stamp = {"device": jax.default_backend(), "commit": provenance.commit(),
             "command": provenance.command(["experiments/expert_gap_report.py", *argv])}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records = []
    for task in args.tasks:
        for c in args.configs:
            res, _, it = c.partition(":")
            rec = measure(task, int(res), int(it or 0), plan_items, args.resample, args.save_final, spec_items)
            rec["spec_overrides"] = list(args.spec_items)
            rec.update(stamp)
            records.append(rec)
            print(json.dumps(rec), flush=True)
            out.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
