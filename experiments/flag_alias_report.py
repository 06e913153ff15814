"""Is the demos' pick flag a function of what the policy sees after the grasp? A diagnosis of the early release.

A GPU image run of Cloth Fold Diagonal Unpinned (learning_gpu.json, reward-norm row) had a seed grasp at the
expert's step and let go three steps later. The diagonal expert flies in at grasp height with the flag down,
raises it over the grasp point, and begins a slow (eased) arc: for its first steps the picker is within a
centimetre of where it grasped and the cloth is still flat. DART noise on every move puts flag-down states of
the flight around the grasp point too. This report measures how close those come to the lift.

For a demo set of one start state (the diagonal tasks), the clean episodes are those identical to episode 0 (the
first of each generation batch has noise 0). For each of the clean episode's first ``--lift`` held steps it gives
the distance from its observation to the nearest demo observation labelled flag down before that episode's
first grasp, over

* ``all``: every episode of the set (DART noise on every move, what the set holds), and
* ``clean``: the clean episodes only, i.e. what noise on the holding moves only (``--noise-holding``) leaves
  flag down before the grasp: such episodes are the clean expert's until the first grasp, bit for bit
  (tests/test_demos.py),

with distances in the image (RMS over pixels, 0-255; only for image sets) and of the picker's position (m). A
policy whose path strays from the clean one by more than the ``all`` distance sees states the demos label flag
down while it holds; the run's grasp report says how far it strays (which particle it grasped). (The nearest
flag-up state is not reported: the low-noise episodes of a batch are near copies of the clean one, so it is always
near.)

    python experiments/flag_alias_report.py DEMO_PATH [--lift 6] [--out experiments/results/flag_alias_cpu.json]

flag_alias_cpu.json was made on the CPU from a set like gpu_learn.sh's (noise spread 0..0.08 over each batch):
    python experiments/experts.py --env cloth_fold_diag --obs image --episodes 100 --batch 50 --noise 0.08 \
        --out /tmp/alias/diag_image_100_n08
    python experiments/flag_alias_report.py /tmp/alias/diag_image_100_n08 --out experiments/results/flag_alias_cpu.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def first_grasp(held: np.ndarray) -> np.ndarray:
    """held [J, T, P] (-1 none) -> [J]: the first step at whose start some picker holds a particle (T if none)."""
    any_held = (held >= 0).any(-1)
    return np.where(any_held.any(1), np.argmax(any_held, axis=1), held.shape[1])


def nearest(query: np.ndarray, pool: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Euclidean distance from each row of ``query`` [Q, D] to its nearest row of ``pool`` [N, D] ([Q]; inf when
    the pool is empty), in chunks of the pool."""
    best = np.full(len(query), np.inf)
    q = query.astype(np.float64)
    for i in range(0, len(pool), chunk):
        p = pool[i:i + chunk].astype(np.float64)
        d2 = (q**2).sum(1)[:, None] - 2.0 * q @ p.T + (p**2).sum(1)[None, :]
        best = np.minimum(best, np.sqrt(np.maximum(d2, 0.0)).min(1))
    return best


def report(arrays: dict, lift: int = 6) -> dict:
    """The report's numbers from a dataset's arrays (``actions``, ``held``, ``picker_q``, optional ``images``)."""
    act, held, pk = arrays["actions"], arrays["held"], arrays["picker_q"]
    j, t = act.shape[:2]
    flag = (act[..., 3::4] > 0).any(-1)                                    # [J, T] some picker's flag up
    clean = np.all(act.reshape(j, -1) == act[0].reshape(1, -1), axis=1)    # [J] episodes equal to episode 0
    g = first_grasp(held)
    pre = (~flag) & (np.arange(t)[None, :] < g[:, None])                   # flag down before the first grasp
    g0 = int(g[0])
    if g0 >= t:
        raise ValueError("the clean episode (episode 0) never grasps: nothing to compare")
    steps = [s for s in range(g0, min(g0 + lift, t)) if (held[0, s] >= 0).any()]
    feats = {"picker_m": pk.reshape(j, t, -1)}  # every picker's position (the diagonal tasks have one)
    if "images" in arrays:  # o_t before action t: images[:, :T]
        feats["image_rms"] = arrays["images"][:, :t].reshape(j, t, -1)
    out = {"episodes": int(j), "clean_episodes": int(clean.sum()), "clean_first_grasp_step": g0,
           "flag_down_pre_grasp_states": {"all": int(pre.sum()), "clean": int((pre & clean[:, None]).sum())},
           "steps": []}
    for s in steps:
        row = {"step": s, "picker_height_over_grasp_m": float(pk[0, s, 0, 1] - pk[0, g0, 0, 1])}
        for name, f in feats.items():
            scale = 1.0 / np.sqrt(f.shape[-1]) if name == "image_rms" else 1.0   # RMS per pixel channel
            q = f[0, s][None]
            d_all = nearest(q, f[pre])[0] * scale
            d_clean = nearest(q, f[pre & clean[:, None]])[0] * scale
            row[name] = {"flag_down_all": float(d_all), "flag_down_clean": float(d_clean)}
        out["steps"].append(row)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("path", help="demo dataset path without suffix (experiments/experts.py --out)")
    ap.add_argument("--lift", type=int, default=6, help="held steps of the clean episode to report")
    ap.add_argument("--out", default=None, help="JSON to write (default: print only)")
    args = ap.parse_args(argv)
    from dmfd_jax import provenance
    from dmfd_jax.data import demos

    data = demos.load(args.path)
    rep = report(data.arrays, args.lift)
    rep = {"env": data.meta.get("env"), "obs_mode": data.meta.get("obs_mode"), "noise": data.meta.get("noise"),
           "noise_holding": data.meta.get("noise_holding"),
           # the set's own p_hat(H) and the expert plan that made it (None: a set made before manifests recorded it)
           "demo_normalized_performance": data.meta.get("normalized_performance"),
           "demo_expert_plan": data.meta.get("expert_plan"), **rep,
           "command": "python experiments/flag_alias_report.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "commit": provenance.commit(), "device": provenance.device_name()}
    for r in rep["steps"]:
        print(f"held step {r['step']} (picker {100 * r['picker_height_over_grasp_m']:+.2f} cm over its grasp): nearest "
              "flag-down state before a grasp: " + ", ".join(
                  f"{k} {v['flag_down_all']:.3g} (clean episodes only {v['flag_down_clean']:.3g})"
                  for k, v in r.items() if isinstance(v, dict)))
    if args.out:
        Path(args.out).write_text(json.dumps(rep, indent=1) + "\n")
        print(f"wrote {args.out}")
    return rep


if __name__ == "__main__":
    main()
