"""Merge a GPU learning run that gpu_learn.sh brought back into experiments/results/learning_gpu.json.

    python experiments/device/collect_learn.py FILES_AT NAME [NOTE] [--baselines] [--lost "COMMIT [ARGS]"]
    # FILES_AT: the run's files folder

--baselines measures uniform random actions and the expert on the same evaluation protocol (this machine's
backend; learning_check.baselines), so the record stands beside them as the CPU table's rows do.

Reads NAME/final_eval.json, NAME/config.json and NAME/eval.jsonl (the learning curve), NAME.wall.txt
(the last call's wall clock, commit, limit, extra arguments), gpu.txt (the card), NAME.demos.json (the
demo set's manifest), NAME/train.jsonl, or else NAME/train.csv (each chunk's speed), and NAME/grasp_report.json
where the run finished (each seed's grasps in its final evaluation). One record per KEY (the task, its
overrides, the network and demo choices, env_steps and the card), replaced when measured again; the curve is kept
in the record.

A run its LIMIT stopped has no final_eval.json: it is recorded at its last evaluation with
``"complete": false`` and its ``target_env_steps``. A run whose machine was taken back mid-call has no NAME.wall.txt
either: ``--lost "COMMIT ARGS"`` records it the same way, with the commit and the extra arguments it was started
with (as the wall line would have named them), ``wall_s`` null and ``"machine_lost": true``.

A run folder used by several calls logs again the steps
a call redid (it resumed from an older checkpoint, or started again when the kill came before the first):
the curve keeps the last evaluation at each step and ``superseded_evals`` the ones redone.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from dmfd_jax.provenance import merge_record
from dmfd_jax.sweeps.plots import read_jsonl

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "experiments" / "results" / "learning_gpu.json"


def by_step(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """``(kept, superseded)``: the last row logged at each env_steps, in step order, and the rows a later one
    logged again (a call that resumed from an older checkpoint, or started again, repeats those steps)."""
    last: dict[int, dict] = {}
    superseded = []
    for r in rows:
        if r["env_steps"] in last:
            superseded.append(last[r["env_steps"]])
        last[r["env_steps"]] = r
    return [last[k] for k in sorted(last)], superseded


def read_csv(path: Path) -> list[dict]:
    """train.csv's rows as numbers: the fallback where the device tool did not bring train.jsonl back (it caps
    the files of one call); the Logger writes the same records to both."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]


# gpu_learn.sh's variables with the script's defaults, and the config.json field each sets: the record's command
# names those a run changed, so that it reruns the same run
SCRIPT_VARS = {"DEMOS": ("demo_episodes", 2000), "NOISE": ("demo_noise", 0.08),
               "NOISE_HOLDING": ("demo_noise_holding", False), "SEEDS": ("num_seeds", 3),
               "TOTAL": ("total_env_steps", 60000), "CHUNK": ("chunk_env_steps", 10000)}


DIAGNOSTICS = ("critic_loss", "critic_loss_rel", "q", "target", "demo_q", "demo_mc_return", "adv_weight_ess",
               "adv_weight_max", "demo_action_mse", "policy_entropy", "batch_demo_fraction", "demo_fraction",
               "rsi_fraction", "train_normalized_performance")


def script_vars(cfg: dict) -> str:
    """``"DEMOS=8000 NOISE=0 ..."``: the variables whose config value is not the script's default."""
    out = []
    for var, (field, default) in SCRIPT_VARS.items():
        if cfg.get(field) is not None and cfg[field] != default:
            v = cfg[field]
            out.append(f"{var}={int(v)}" if isinstance(v, bool) else f"{var}={v:g}" if isinstance(v, float)
                       else f"{var}={v}")
    if cfg.get("env_overrides"):  # the script's SET (spec overrides of the demos and the run)
        out.append(f'SET="{" ".join(cfg["env_overrides"])}"')
    return " ".join(out)


def _point(c: dict) -> dict:
    return {"env_steps": c["env_steps"], "eval_mean": c["eval_mean"], "eval_seed_means": c.get("eval_seed_means")}


def collect(files_at: Path, name: str, note: str = "", lost_run: str | None = None) -> dict:
    run = files_at / name
    cfg = json.loads((run / "config.json").read_text())
    curve, superseded = by_step(read_jsonl(str(run / "eval.jsonl")))
    complete = (run / "final_eval.json").exists()
    if complete:
        final = json.loads((run / "final_eval.json").read_text())
    else:  # stopped by its LIMIT: its last evaluation stands for the run
        if not curve:
            raise ValueError("no final_eval.json and no evaluation in eval.jsonl")
        final = {"env": cfg["env"], "obs_mode": cfg["obs_mode"], "algo": cfg["algo"], "num_seeds": cfg["num_seeds"],
                 "env_steps": curve[-1]["env_steps"], "final_eval": curve[-1]}
    wall_txt = files_at / f"{name}.wall.txt"
    lost = lost_run is not None and not wall_txt.exists()  # the machine was taken back before the wall line
    if lost:  # no wall clock; lost_run is "COMMIT ARGS", as the caller ran it
        commit, *extra_args = lost_run.split()
        wall = ["commit", commit, "args", *extra_args]
    else:
        wall = wall_txt.read_text().split()
    fields = dict(zip(wall[0::2], wall[1::2], strict=False))  # "wall_s N commit SHA limit L args ..."
    extra = " ".join(wall[wall.index("args") + 1:]) if "args" in wall else ""
    device = (files_at / "gpu.txt").read_text().strip().splitlines()[0].replace(" ", "_")
    # the demo set's own manifest where the script made one (config.json then holds only its path)
    manifest = files_at / f"{name}.demos.json"
    demo = json.loads(manifest.read_text()) if manifest.exists() else {}
    ev = final["final_eval"]
    agent = cfg.get("agent", {})  # config.json's resolved agent (a hand-made test folder may have none)
    limit = f"LIMIT={fields['limit']} " if "limit" in fields else ""
    rec = {"env": final["env"], "obs_mode": final["obs_mode"], "algo": final["algo"], "budget": cfg.get("budget"),
           "seeds": final["num_seeds"], "episodes_per_seed": ev["eval_n"] // final["num_seeds"],
           "per_seed_final_p_hat": ev["eval_seed_means"], "mean": ev["eval_mean"],
           "min": min(ev["eval_seed_means"]), "env_steps": final["env_steps"],
           "demo_episodes": demo.get("episodes", cfg.get("demo_episodes")),
           "demo_noise": demo.get("noise", cfg.get("demo_noise")),
           "demo_noise_holding": bool(demo.get("noise_holding", cfg.get("demo_noise_holding", False))),
           # the fold expert's flag zone (FoldPlan.zone, m) the demos were made with: a manifest written before the
           # field (no "expert_plan") predates the zone; a task whose expert has no plan has none
           "demo_expert_zone": float((demo.get("expert_plan") or {}).get("zone", 0.0)),
           "buffer_capacity": cfg.get("buffer_capacity"),
           "wall_s": float(fields["wall_s"]) if "wall_s" in fields else None, "device": device,
           "commit": fields.get("commit", "unknown"),
           "command": " ".join(x for x in (f"COMMIT={fields.get('commit')} {limit}NAME={name}",
                                           f"ENV={final['env']} OBS={final['obs_mode']}", script_vars(cfg),
                                           f"bash experiments/device/gpu_learn.sh {extra}".strip()) if x),
           "complete": complete, "target_env_steps": cfg.get("total_env_steps"),
           "env_overrides": list(cfg.get("env_overrides", [])),
           # the network choices a run may change from the budget's (--agent.encoder code: the public code's
           # encoder; --agent.compute-dtype bfloat16): records of two such runs are two rows, not one replaced
           "encoder": agent.get("encoder"), "compute_dtype": agent.get("compute_dtype"),
           # --agent.activation leaky_relu: the public code's dense heads (the paper budget's are tanh)
           "activation": agent.get("activation"),
           # --agent.conv matmul: the encoders' convolutions as one batched matmul (a run from before the field: XLA's)
           "conv": agent.get("conv", "xla"),
           # --reward-norm True (the CPU budget's knob on the paper's budget): another setting, another row
           "reward_norm": bool(cfg.get("reward_norm", False)),
           "curve": [_point(c) for c in curve]}
    if "eval_phat" in ev:  # [seeds][episodes]: what make_table.py pools into Table I's statistics
        rec["per_episode_p_hat"] = ev["eval_phat"]
    if "generated_s" in demo:
        rec["demo_generated_s"] = demo["generated_s"]
    # each chunk's env steps per second of wall clock (from the end of the chunk before: the first chunk's
    # includes compiling, later ones the evaluation between chunks)
    chunks, _ = by_step(read_jsonl(str(run / "train.jsonl")) or read_csv(run / "train.csv"))
    if chunks:
        rec["chunk_env_steps_per_s"] = [round(c["env_steps_per_s"], 1) for c in chunks if "env_steps_per_s" in c]
        # the last chunk's learning diagnostics (issue 12's list), so the record says how the run ended
        rec["last_chunk_diagnostics"] = {k: chunks[-1][k] for k in DIAGNOSTICS if k in chunks[-1]}
    grasps = run / "grasp_report.json"  # gpu_learn.sh's replay of the final evaluation (a finished run only)
    if grasps.exists():
        rep = json.loads(grasps.read_text())
        # per seed, per episode, per picker: where a seed scores 0 these say whether it grasped, how far out of
        # reach it raised the flag, and whether it let go early (experiments/grasp_report.py)
        rec["grasps"] = {k: [[e.get(k) for e in seed] for seed in rep["policy"]]
                         for k in ("first_grasp_step", "least_reach_gap_flag_up_m", "last_held_step", "steps_held")}
        rec["grasps"]["summary"] = rep["policy_summary"]
    if lost:
        rec["machine_lost"] = True  # stopped by the device being taken back, not by its LIMIT or its end
    if superseded:
        rec["superseded_evals"] = [_point(c) for c in superseded]
    if note:
        rec["note"] = note
    return rec


# a run on an overridden task (another grid) or with another encoder / dtype / reward scale / demo noise is its own
# record, not a replacement of the default one's
KEY = ("env", "env_overrides", "obs_mode", "algo", "encoder", "compute_dtype", "activation", "conv", "reward_norm",
       "demo_noise_holding", "demo_expert_zone", "env_steps", "device")


def merge(rec: dict) -> None:
    merge_record(RESULTS, rec, KEY, sort=True)


def add_baselines(rec: dict) -> dict:
    """``rec`` with random_p_hat / expert_p_hat over its episodes per seed (learning_check.baselines)."""
    import importlib.util

    import jax

    if rec.get("env_overrides"):  # learning_check.baselines measures the task as its spec file has it
        raise ValueError(f"--baselines: the run overrides its task ({rec['env_overrides']}); the baselines "
                         "measure the default task only")

    spec = importlib.util.spec_from_file_location("learning_check", ROOT / "experiments" / "learning_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return {**rec, **mod.baselines(rec["env"], rec["episodes_per_seed"]), "baselines_device": jax.default_backend()}


if __name__ == "__main__":
    argv = sys.argv[1:]
    lost = None
    if "--lost" in argv:  # a run whose machine was taken back before gpu_learn.sh wrote NAME.wall.txt
        i = argv.index("--lost")
        if i + 1 >= len(argv) or not argv[i + 1].split() or argv[i + 1].startswith("--"):
            sys.exit('error: --lost needs "COMMIT [ARGS]", the commit and arguments the run was started with')
        lost = argv[i + 1]
        argv = argv[:i] + argv[i + 2:]
    args = [a for a in argv if a != "--baselines"]
    if len(args) not in (2, 3):
        sys.exit(__doc__)
    try:
        r = collect(Path(args[0]), args[1], args[2] if len(args) == 3 else "", lost)
    except (OSError, KeyError, ValueError, IndexError) as err:  # a missing or partial run folder
        sys.exit(f"error: {args[0]}/{args[1]} is not a gpu_learn.sh run folder: {err!r}")
    if "--baselines" in sys.argv:
        try:
            r = add_baselines(r)
        except ValueError as err:
            sys.exit(f"error: {err}")
    merge(r)
    print(json.dumps({k: v for k, v in r.items() if k not in ("curve", "superseded_evals")}, indent=1))
