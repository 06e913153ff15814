"""Run a sweep: methods (algorithms, ablations or ablation panels) x N seeds on one env setting.

    python experiments/sweep.py --env straighten_rope --obs-mode state --methods dmfd awac sac --num-seeds 5
    python experiments/sweep.py --env straighten_rope --obs-mode image --methods random_crop critic_inputs \\
        --num-seeds 3                                  # the paper's Fig. 4d and 4f ablations
    python experiments/sweep.py --env probe --methods dmfd sac --num-seeds 2 --total-env-steps 400 \\
        --set num_envs=4 chunk_env_steps=200 agent.hidden_dim=64     # seconds, on a CPU

Writes to --out: results.json (per-seed, per-episode p_hat(H) of every evaluation; the exact
command and the device are in it), learning_curves.png (Fig. 3 style), table.md and table.csv
(Table I layout, the paper's numbers beside ours), and one log folder per method. Bad settings exit
with one error line before anything is trained. argparse, not tyro: tyro is not on the GPU machine.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="straighten_rope", help="environment (a task of envs/, or probe / probe_state)")
    p.add_argument("--obs-mode", default="state", choices=("state", "image"))
    p.add_argument("--methods", nargs="+", default=["dmfd"],
                   help="algorithms (dmfd awac sac sac_lfd bc sac_bc sac_drq sac_curl), ablations (e.g. entropy_off, "
                        "rsi_100, crop_off, demos_100x80, critic_state) or panels (entropy, rsi_state, rsi_image, "
                        "random_crop, dataset_size, critic_inputs); commas work too")
    p.add_argument("--num-seeds", type=int, default=5, help="seeds per method, in one vmapped program")
    p.add_argument("--budget", default="auto", choices=("auto", "paper", "cpu"),
                   help="TrainConfig.budget: paper on a GPU, a minutes-long one on a CPU (auto)")
    p.add_argument("--total-env-steps", type=int, default=None, help="env steps per seed (default: the budget's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=None, help="episode horizon (default: the env's, 75)")
    p.add_argument("--eval-every", type=int, default=None, help="learning-curve evaluation period in env steps")
    p.add_argument("--eval-episodes", type=int, default=None, help="episodes per seed at each curve point")
    p.add_argument("--final-eval-episodes", type=int, default=20, help="episodes per seed of the final evaluation")
    p.add_argument("--demo-scale", type=float, default=1.0, help="scales the dataset-size ablations' episode counts")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="TrainConfig fields (num_envs=8) or agent.FIELD (agent.hidden_dim=64) for every method")
    p.add_argument("--out", default=None, help="output folder (default: runs/sweep_<env>_<obs-mode>)")
    p.add_argument("--progress", action="store_true", help="progress bar per method")
    return p


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    command = " ".join(shlex.quote(a) for a in [sys.executable, os.path.abspath(__file__), *argv])
    from dmfd_jax.sweeps.plots import plot_learning_curves
    from dmfd_jax.sweeps.sweep import SweepConfig, device_info, parse_overrides, plan, run_sweep
    from dmfd_jax.sweeps.table import evaluation_records, table_rows, to_csv, to_markdown

    out = args.out or os.path.join("runs", f"sweep_{args.env}_{args.obs_mode}")
    try:
        methods = tuple(m for arg in args.methods for m in arg.split(",") if m)
        s = SweepConfig(env=args.env, obs_mode=args.obs_mode, methods=methods, num_seeds=args.num_seeds,
                        budget=args.budget, total_env_steps=args.total_env_steps, seed=args.seed, horizon=args.horizon,
                        eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                        final_eval_episodes=args.final_eval_episodes, demo_scale=args.demo_scale,
                        overrides=parse_overrides(args.set), out_dir=out, progress=args.progress)
        plan(s)  # every method resolved before anything is built or trained
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"command: {command}")
    print(f"device: {device_info()['devices']}")
    from dmfd_jax.training.checkpoint import CheckpointError

    try:
        res = run_sweep(s, command=command)
    except CheckpointError as err:  # e.g. --out holds checkpoints of other settings: nothing is overwritten
        print(f"error: {err} (a sweep resumes from its --out folder: give another --out)", file=sys.stderr)
        raise SystemExit(2) from None
    curve = plot_learning_curves(res.results, os.path.join(out, "learning_curves.png"))
    rows = table_rows(evaluation_records(res.results))
    md = to_markdown(rows)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(md)
    with open(os.path.join(out, "table.csv"), "w") as f:
        f.write(to_csv(rows))
    print(md)
    print(f"results: {res.path}\nlearning curves: {curve}\ntable: {os.path.join(out, 'table.md')} (+ .csv)")
    return res.results


if __name__ == "__main__":
    main()
