"""Merge a GPU learning run that gpu_learn.sh brought back into experiments/results/learning_gpu.json.

    python experiments/device/collect_learn.py FILES_AT NAME   # FILES_AT: the run's files folder

Reads NAME/final_eval.json, NAME/config.json and NAME/eval.jsonl (the learning curve), NAME.wall.txt
(wall clock, commit, extra arguments) and gpu.txt (the card). One record per (env, obs_mode, algo,
env_steps, device), replaced when measured again; the curve is kept beside it in
experiments/results/curves/NAME_<card>.jsonl.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dmfd_jax.provenance import merge_record

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "results" / "learning_gpu.json"


def collect(files_at: Path, name: str) -> dict:
    run = files_at / name
    final = json.loads((run / "final_eval.json").read_text())
    cfg = json.loads((run / "config.json").read_text())
    wall = (files_at / f"{name}.wall.txt").read_text().split()
    fields = dict(zip(wall[0::2], wall[1::2], strict=False))  # "wall_s N commit SHA args ..."
    extra = " ".join(wall[wall.index("args") + 1:]) if "args" in wall else ""
    device = (files_at / "gpu.txt").read_text().strip().splitlines()[0].replace(" ", "_")
    ev = final["final_eval"]
    curve = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines() if line.strip()]
    rec = {"env": final["env"], "obs_mode": final["obs_mode"], "algo": final["algo"], "budget": cfg.get("budget"),
           "seeds": final["num_seeds"], "episodes_per_seed": ev["eval_n"] // final["num_seeds"],
           "per_seed_final_p_hat": ev["eval_seed_means"], "mean": ev["eval_mean"],
           "min": min(ev["eval_seed_means"]), "env_steps": final["env_steps"],
           "demo_episodes": cfg.get("demo_episodes"), "demo_noise": cfg.get("demo_noise"),
           "wall_s": float(fields["wall_s"]), "device": device, "commit": fields.get("commit", "unknown"),
           "command": f"COMMIT={fields.get('commit')} NAME={name} ENV={final['env']} OBS={final['obs_mode']} "
                      f"bash experiments/device/gpu_learn.sh {extra}".strip(),
           "curve": [{"env_steps": c["env_steps"], "eval_mean": c["eval_mean"],
                      "eval_seed_means": c.get("eval_seed_means")} for c in curve]}
    return rec


def merge(rec: dict) -> None:
    merge_record(RESULTS, rec, ("env", "obs_mode", "algo", "env_steps", "device"), sort=True)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    try:
        r = collect(Path(sys.argv[1]), sys.argv[2])
    except (OSError, KeyError, ValueError, IndexError) as err:  # a missing or partial run folder
        sys.exit(f"error: {sys.argv[1]}/{sys.argv[2]} is not a complete gpu_learn.sh run: {err!r}")
    merge(r)
    print(json.dumps({k: v for k, v in r.items() if k != "curve"}, indent=1))
