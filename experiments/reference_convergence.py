"""How far the reference grid's scripted fold moves with more Jacobi passes (issue 15).

resolution_study.py writes, beside each grid's corner error, the reference run's own four final corners. This
script reads the reference records of several study files (the reference grid at different
``--reference-iterations``) and writes, for each pair of pass counts, the distance between the two folds'
corners: if the fold still moves between 60 and 90 passes by as much as the default grid misses it by, the
reference is a solver-error figure rather than the cloth's.

    python experiments/reference_convergence.py experiments/results/resolution_study_pbd_passes_cpu.json \
        experiments/results/resolution_study_reference_passes_cpu.json
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from dmfd_jax import provenance


def reference_folds(paths: list[str]) -> dict[tuple, dict]:
    """``{(resolution, iterations, substeps, self_collision): record}``: the reference runs, the last one read
    standing for each setting (a study file repeats its reference in every run)."""
    out = {}
    for path in paths:
        rows = json.loads(Path(path).read_text())
        if not isinstance(rows, list):
            raise ValueError(f"{path}: expected a JSON list of resolution_study records")
        for r in rows:
            if r.get("reference") and r.get("measure") == "fold" and r.get("solver") == "pbd":
                out[(r["resolution"], r["iterations"], r["substeps"], r["self_collision"])] = {**r, "source": path}
    return out


def pairs(folds: dict[tuple, dict]) -> list[dict]:
    """Corner distances between every two reference folds of one grid (same substeps and self-collision)."""
    out = []
    for (ka, a), (kb, b) in itertools.combinations(sorted(folds.items()), 2):
        if (ka[0], ka[2], ka[3]) != (kb[0], kb[2], kb[3]):
            continue
        d = np.linalg.norm(np.asarray(a["corners"]) - np.asarray(b["corners"]), axis=-1)
        out.append({"resolution": ka[0], "substeps": ka[2], "self_collision": ka[3],
                    "iterations_a": ka[1], "iterations_b": kb[1],
                    "mean_corner_distance_m": float(d.mean()), "max_corner_distance_m": float(d.max()),
                    "corner_distances_m": [float(x) for x in d],
                    "sources": [a["source"], b["source"]], "source_commits": [a["commit"], b["commit"]]})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("studies", nargs="+", help="resolution_study.py JSON files")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "reference_convergence_cpu.json"))
    args = ap.parse_args(argv)
    rows = pairs(reference_folds(args.studies))
    if not rows:
        raise SystemExit("error: no two reference folds of one grid in " + ", ".join(args.studies))
    stamp = {"commit": provenance.commit(), "command": provenance.command(argv)}
    rows = [{**r, **stamp} for r in rows]
    for r in rows:
        print(f"{r['resolution']} x {r['resolution']}: {r['iterations_a']} vs {r['iterations_b']} passes: "
              f"mean {100 * r['mean_corner_distance_m']:.2f} cm, max {100 * r['max_corner_distance_m']:.2f} cm")
    Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
