"""Does `make train` learn? Runs the CPU-budget training of the given environments and algorithms as
`make train ENV=... ALGO=... SEEDS=3` runs them (experiments/train.py, default budget), times each,
and merges one record per (env, algo, budget) into experiments/results/learning_cpu.json:

    {env, algo, budget, seeds, per_seed_final_p_hat, mean, min, wall_s, env_steps, random_p_hat,
     expert_p_hat, commit, command, device, versions}

    python experiments/learning_check.py --envs cloth_fold_diag straighten_rope --algos dmfd
    python experiments/learning_check.py --envs straighten_rope --algos dmfd awac sac_lfd --seeds 3

Every seed is counted: per_seed_final_p_hat is each seed's mean p_hat(H) over its evaluation episodes
at the end of training. random_p_hat: uniform random actions on the same evaluation protocol;
expert_p_hat: the task's expert on the same start states (both measured here, not copied).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results" / "learning_cpu.json"


def baselines(env_name: str, episodes: int) -> dict:
    """p_hat(H) of uniform random actions and of the expert over ``episodes`` evaluation episodes."""
    import jax

    from dmfd_jax.data import demos
    from dmfd_jax.training.inputs import make_env
    from dmfd_jax.training.trainer import evaluate_policy

    env, params = make_env(env_name, episodes, "state")
    rand = evaluate_policy(env, params, lambda o, k: jax.random.uniform(k, (episodes, env.action_dim), minval=-1,
                                                                         maxval=1), jax.random.PRNGKey(3))
    expert = demos.generate(env, params, jax.random.PRNGKey(4), episodes).final_normalized_performance
    return {"random_p_hat": float(rand["normalized_performance"].mean()), "expert_p_hat": float(expert.mean())}


def eval_episodes(env_name: str) -> int:
    """Evaluation episodes per seed of the default budget's run (random and expert use as many)."""
    from dmfd_jax.training.config import TrainConfig, resolve_config

    return resolve_config(TrainConfig(env=env_name)).eval_episodes


def run_one(env: str, algo: str, seeds: int, run_root: Path, extra: list[str]) -> dict:
    run_dir = run_root / f"{env}_{algo}_s{seeds}"
    cmd = [sys.executable, "experiments/train.py", "--env", env, "--algo", algo, "--obs-mode", "state",
           "--num-seeds", str(seeds), "--run-dir", str(run_dir), "--no-resume", "--no-progress", *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    final = json.loads((run_dir / "final_eval.json").read_text())
    cfg = json.loads((run_dir / "config.json").read_text())
    ev = final["final_eval"]
    per_seed = [round(x, 4) for x in ev["eval_seed_means"]]
    return {"env": env, "algo": algo, "budget": cfg["budget"], "seeds": seeds, "per_seed_final_p_hat": per_seed,
            "mean": round(sum(per_seed) / len(per_seed), 4), "min": min(per_seed), "episodes_per_seed":
            cfg["eval_episodes"], "env_steps": final["env_steps"], "wall_s": round(wall, 1),
            "command": " ".join(["python", *cmd[1:]]), "run_dir": str(run_dir),
            **({"per_episode_p_hat": ev["eval_phat"]} if "eval_phat" in ev else {})}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", nargs="+", default=["straighten_rope", "cloth_fold_diag", "cloth_fold_diag_pinned"])
    ap.add_argument("--algos", nargs="+", default=["dmfd"])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--run-root", type=Path, default=ROOT / "runs" / "learning_check")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--no-baselines", action="store_true", help="skip the random / expert measurement")
    ap.add_argument("extra", nargs="*", help="more experiments/train.py arguments (after --)")
    a = ap.parse_args(argv)
    import jax

    device = jax.devices()[0].platform
    from dmfd_jax.provenance import commit, merge_record, package_versions

    stamp = commit()
    done = []
    for env in a.envs:
        base = {} if a.no_baselines else baselines(env, eval_episodes(env))
        for algo in a.algos:
            rec = {**run_one(env, algo, a.seeds, a.run_root, a.extra), **base, "commit": stamp, "device": device,
                   "date": time.strftime("%Y-%m-%d"), "versions": package_versions()}
            print(json.dumps(rec), flush=True)
            # merged just before writing: another learning_check (or an edit) may have changed it since this began
            merge_record(a.out, rec, ("env", "algo", "budget", "seeds"))
            done.append(rec)
    return done


if __name__ == "__main__":
    main()
