"""Merge a GPU learning run that gpu_learn.sh brought back into experiments/results/learning_gpu.json.

    python experiments/device/collect_learn.py FILES_AT NAME [NOTE]   # FILES_AT: the run's files folder

Reads NAME/final_eval.json, NAME/config.json and NAME/eval.jsonl (the learning curve), NAME.wall.txt
(wall clock, commit, extra arguments), gpu.txt (the card) and NAME/train.jsonl (each chunk's
training speed). One record per (env, obs_mode, algo,
env_steps, device), replaced when measured again; the curve is kept in the record.

A run its LIMIT stopped has no final_eval.json: it is recorded at its last evaluation with
``"complete": false`` and its ``target_env_steps``. A run folder used by several calls (a run that started
again because the kill came before its first checkpoint) has one curve per attempt: an evaluation at fewer
env steps than the one before marks a new attempt; the figures are the last attempt's, every attempt is kept.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dmfd_jax.provenance import merge_record

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "results" / "learning_gpu.json"


def split_attempts(curve: list[dict]) -> list[list[dict]]:
    """The evaluations of each attempt: a new one starts where env_steps does not grow."""
    attempts: list[list[dict]] = []
    for c in curve:
        if not attempts or c["env_steps"] <= attempts[-1][-1]["env_steps"]:
            attempts.append([])
        attempts[-1].append(c)
    return attempts


def _point(c: dict) -> dict:
    return {"env_steps": c["env_steps"], "eval_mean": c["eval_mean"], "eval_seed_means": c.get("eval_seed_means")}


def collect(files_at: Path, name: str, note: str = "") -> dict:
    run = files_at / name
    cfg = json.loads((run / "config.json").read_text())
    curve = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines() if line.strip()]
    attempts = split_attempts(curve)
    complete = (run / "final_eval.json").exists()
    if complete:
        final = json.loads((run / "final_eval.json").read_text())
    else:  # stopped by its LIMIT: the last evaluation of the last attempt stands for the run
        if not attempts:
            raise ValueError("no final_eval.json and no evaluation in eval.jsonl")
        last = attempts[-1][-1]
        final = {"env": cfg["env"], "obs_mode": cfg["obs_mode"], "algo": cfg["algo"], "num_seeds": cfg["num_seeds"],
                 "env_steps": last["env_steps"], "final_eval": last}
    wall = (files_at / f"{name}.wall.txt").read_text().split()
    fields = dict(zip(wall[0::2], wall[1::2], strict=False))  # "wall_s N commit SHA args ..."
    extra = " ".join(wall[wall.index("args") + 1:]) if "args" in wall else ""
    device = (files_at / "gpu.txt").read_text().strip().splitlines()[0].replace(" ", "_")
    ev = final["final_eval"]
    rec = {"env": final["env"], "obs_mode": final["obs_mode"], "algo": final["algo"], "budget": cfg.get("budget"),
           "seeds": final["num_seeds"], "episodes_per_seed": ev["eval_n"] // final["num_seeds"],
           "per_seed_final_p_hat": ev["eval_seed_means"], "mean": ev["eval_mean"],
           "min": min(ev["eval_seed_means"]), "env_steps": final["env_steps"],
           "demo_episodes": cfg.get("demo_episodes"), "demo_noise": cfg.get("demo_noise"),
           "wall_s": float(fields["wall_s"]), "device": device, "commit": fields.get("commit", "unknown"),
           "command": f"COMMIT={fields.get('commit')} NAME={name} ENV={final['env']} OBS={final['obs_mode']} "
                      f"bash experiments/device/gpu_learn.sh {extra}".strip(),
           "complete": complete, "target_env_steps": cfg.get("total_env_steps"),
           "curve": [_point(c) for c in attempts[-1]] if attempts else []}
    train_log = run / "train.jsonl"  # the training speed of each chunk of the last attempt
    if train_log.exists():
        chunks = split_attempts([json.loads(line) for line in train_log.read_text().splitlines() if line.strip()])
        if chunks:
            rec["train_env_steps_per_s"] = [round(c["env_steps_per_s"], 1) for c in chunks[-1]
                                            if "env_steps_per_s" in c]
    if len(attempts) > 1:
        rec["earlier_attempts"] = [[_point(c) for c in a] for a in attempts[:-1]]
    if note:
        rec["note"] = note
    return rec


def merge(rec: dict) -> None:
    merge_record(RESULTS, rec, ("env", "obs_mode", "algo", "env_steps", "device"), sort=True)


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    try:
        r = collect(Path(sys.argv[1]), sys.argv[2], sys.argv[3] if len(sys.argv) == 4 else "")
    except (OSError, KeyError, ValueError, IndexError) as err:  # a missing or partial run folder
        sys.exit(f"error: {sys.argv[1]}/{sys.argv[2]} is not a complete gpu_learn.sh run: {err!r}")
    merge(r)
    print(json.dumps({k: v for k, v in r.items() if k not in ("curve", "earlier_attempts")}, indent=1))
