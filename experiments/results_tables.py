"""The README's result tables, generated from the committed results JSON (experiments/results/).

    python experiments/results_tables.py            # print every table
    python experiments/results_tables.py --write    # replace the tables between their markers in README.md

Each table sits in README.md between ``<!-- table:NAME -->`` and ``<!-- /table -->``;
tests/test_readme.py checks that what is there is what this script prints, so a number in the
README cannot drift from its file.
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
README = ROOT / "README.md"
PAPER_EXPERT = {"straighten_rope": 0.829, "cloth_fold": 0.706, "cloth_fold_diag_pinned": 0.906,
                "cloth_fold_diag": 0.927}


def _load(name: str) -> list[dict]:
    p = RESULTS / name
    return json.loads(p.read_text()) if p.exists() else []


def learning() -> str:
    rows = ["| env | algo | budget | seeds × episodes | per-seed final p̂(H) | mean | random | expert | env steps "
            "| wall | commit |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(_load("learning_cpu.json"), key=lambda r: (r["env"], r["algo"])):
        seeds = ", ".join(f"{x:.3f}" for x in r["per_seed_final_p_hat"])
        rows.append(f"| {r['env']} | {r['algo']} | {r['budget']} | {r['seeds']} × {r['episodes_per_seed']} | {seeds} "
                    f"| **{r['mean']:.3f}** | {r.get('random_p_hat', float('nan')):.3f} "
                    f"| {r.get('expert_p_hat', float('nan')):.3f} | {r['env_steps']:,} | {r['wall_s'] / 60:.1f} min "
                    f"| {r['commit']} |")
    return "\n".join(rows)


def _paper_entry(env: str, obs_mode: str, algo: str) -> str:
    """The paper's Table I mean ± std of this setting and method (end of training: 3M state / 1M image steps)."""
    from dmfd_jax.sweeps.table import paper_stats

    p = paper_stats(env, obs_mode, algo)
    return "—" if p is None else f"{p['mean']:.3f} ± {p['std']:.3f}"


def learning_gpu() -> str:
    rows = ["| env | obs | algo | budget | seeds × episodes | per-seed p̂(H) | mean | paper (Table I) | random | expert "
            "| env steps | demos | device | commit |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in _load("learning_gpu.json"):
        seeds = ", ".join(f"{x:.3f}" for x in r["per_seed_final_p_hat"])
        done = f"{r['env_steps']:,}" + ("" if r.get("complete", True) else f" (of {r['target_env_steps']:,})")
        env = r["env"] + (f" ({', '.join(r['env_overrides'])})" if r.get("env_overrides") else "")
        obs = r["obs_mode"] + (f", {r['encoder']} encoder" if r["obs_mode"] == "image" else "") \
            + (f", {r['compute_dtype']}" if r.get("compute_dtype", "float32") != "float32" else "") \
            + (f", {r['activation']} heads" if r.get("activation", "tanh") != "tanh" else "") \
            + (", matmul conv" if r.get("conv", "xla") == "matmul" else "")
        algo = r["algo"] + (", reward norm" if r.get("reward_norm") and r["budget"] == "paper" else "")
        demos = f"noise {r['demo_noise']}" + (", holding only" if r.get("demo_noise_holding") else "") \
            + (f", expert flag zone {100 * r['demo_expert_zone']:g} cm" if r.get("demo_expert_zone") else "")
        rows.append(f"| {env} | {obs} | {algo} | {r['budget']} | {r['seeds']} × "
                    f"{r['episodes_per_seed']} | {seeds} | **{r['mean']:.3f}** "
                    f"| {_paper_entry(r['env'], r['obs_mode'], r['algo'])} "
                    f"| {r.get('random_p_hat', float('nan')):.3f} | {r.get('expert_p_hat', float('nan')):.3f} "
                    f"| {done} | {r['demo_episodes']:,} ({demos}) "
                    f"| {r['device']} | {r['commit']} |")
    return "\n".join(rows)


def bench_train() -> str:
    """The trainer's speed (bench_train.py): one seed's update alone and the whole vmapped loop. The operations
    are XLA's count on the CPU backend (update_count_cpu.json, matched by the update's sizes): a GPU compile's
    own count leaves out what cuDNN and cuBLAS do, so it is shown apart and not used for the rate."""
    from importlib.util import module_from_spec, spec_from_file_location

    spec = spec_from_file_location("bench_train", ROOT / "experiments" / "bench_train.py")
    mod = sys.modules.setdefault("bench_train", module_from_spec(spec))  # its dataclass looks itself up there
    if not hasattr(mod, "count_key"):
        spec.loader.exec_module(mod)
    counts = {tuple(r["key"]): r["update_flops"] for r in _load("update_count_cpu.json")}
    rows = ["| device | obs | seeds | dtype | 1-seed update ms | GFLOP (CPU count) | TFLOP/s | GFLOP (device's count) "
            "| whole loop, env steps/s per seed | commit |", "|---|---|---|---|---|---|---|---|---|---|"]
    for path in sorted(RESULTS.glob("bench_train_*.json")):
        for r in json.loads(path.read_text()):
            if "update_flops" not in r:
                continue
            flops = counts.get(mod.count_key(r["args"]))
            count, rate = ("—", "—") if flops is None else (f"{flops / 1e9:,.1f}",
                                                            f"{flops / r['update_s_median'] / 1e12:.1f}")
            enc = f", {r['args']['encoder']} encoder" if r["obs"] == "image" else ""
            enc += ", matmul conv" if r["args"].get("conv", "xla") == "matmul" else ""
            enc += ", XLA command buffers with while loops" if "WHILE" in r.get("xla_flags", "") else ""
            rows.append(f"| {r['device']} | {r['env']} {r['obs']}{enc} | {r['seeds']} | {r['args']['compute_dtype']} "
                        f"| {r['update_s_median'] * 1e3:.2f} | {count} | {rate} | {r['update_flops'] / 1e9:,.1f} "
                        f"| {r['env_steps_per_s'] / r['seeds']:,.0f} | {r.get('commit', '—')} |")
    return "\n".join(rows)


def experts() -> str:
    rows = ["| task | grid | episodes | ours p̂(H) mean ± std | paper's expert | device | commit |",
            "|---|---|---|---|---|---|---|"]
    for r in _load("experts.json"):
        rows.append(f"| {r['task']} | {r['resolution']} | {r['episodes']} | {r['mean']:.3f} ± {r['std']:.3f} "
                    f"| {PAPER_EXPERT.get(r['task'], float('nan')):.3f} | {r['device']} | {r.get('commit', '—')} |")
    return "\n".join(rows)


def bench_sim() -> str:
    """One row per scene, grid and batch; records timed with SimConfig.grid_block > 0 (the self-collision
    grid's block kernels, bench_sim.py --grid-blocks) or SimConfig.substep_block > 0 (the fused substep
    kernel, --substep-blocks) go in their own columns beside the per-pass, one-thread-loop default."""
    variants = {(False, False): "warp", (True, False): "grid", (False, True): "fused", (True, True): "both"}
    rows = ["| device | scene | grid | B | Warp env-steps/s | Warp, block grid | Warp, fused substeps "
            "| Warp, both | JAX twin env-steps/s | commit |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for path in sorted(RESULTS.glob("bench_sim_*.json")):
        if path.name.startswith(("bench_sim_graph_modes", "bench_sim_profile")):
            continue
        recs = json.loads(path.read_text())
        recs = [r for r in recs if r.get("graph_mode", "default") == "default"]
        keys = sorted({(r["task"], r["resolution"], r["batch"]) for r in recs})
        for task, res, b in keys:
            cell = {}
            mine = [r for r in recs if (r["task"], r["resolution"], r["batch"]) == (task, res, b)]
            for r in mine:
                if r["backend"] == "jax":
                    cell["jax"] = f"{r['env_steps_per_s']:,.0f}"
                    continue
                g, f = r.get("grid_block", 0), r.get("substep_block", 0)
                threads = ", ".join(f"{n} {v}" for n, v in (("grid", g), ("substeps", f)) if v)
                cell[variants[g > 0, f > 0]] = f"{r['env_steps_per_s']:,.0f}" + (f" ({threads})" if threads else "")
            cols = " | ".join(cell.get(k, "—") for k in ("warp", "grid", "fused", "both", "jax"))
            commit = ", ".join(dict.fromkeys(r.get("commit", "—") for r in mine))  # the row's own records'
            rows.append(f"| {recs[0]['device']} | {task} | {res} | {b} | {cols} | {commit} |")
    return "\n".join(rows)


def sim_profile() -> str:
    """bench_sim_profile_*.json (bench_sim.py --profile, gpu_profile.sh): where a cloth env step's device time
    goes, per kernel family (the name before Warp's module hash), with IEEE and with fast math."""
    rows = ["| device | B | math | env-steps/s | device busy per env step | kernels and copies per env step "
            "| solve passes | self-collision list | the rest | commit |", "|---|---|---|---|---|---|---|---|---|---|"]
    for path in sorted(RESULTS.glob("bench_sim_profile_*.json")):
        for r in json.loads(path.read_text()):
            for d in r["profile"]["devices"].values():
                fam = collections.Counter()
                for t in d["top"]:
                    fam[t["name"].split("_cuda_kernel")[0].rsplit("_", 1)[0]] += t["us_per_step"]
                total = 1e3 * d["busy_ms_per_step"]
                solve, grid = fam.pop("solve_kernel", 0.0), fam.pop("grid_candidates_kernel", 0.0)
                rest = total - solve - grid
                rows.append(f"| {r['device']} | {r['batch']} | {'fast' if r.get('fast_math') else 'IEEE'} "
                            f"| {r['env_steps_per_s']:,.0f} | {d['busy_ms_per_step']:.2f} ms "
                            f"| {d['events_per_step']:.0f} | {solve / 1e3:.2f} ms ({solve / total:.0%}) "
                            f"| {grid / 1e3:.2f} ms ({grid / total:.0%}) | {rest / 1e3:.2f} ms | {r['commit']} |")
    return "\n".join(rows)


def sim_kernels() -> str:
    """bench_shared_*.json (bench_sim.py --substep-blocks 0 N N:shared, gpu_sim.sh shared): the cloth step's
    three kernels (sim.defaults.SIM_KERNELS) side by side per batch, threads per env in brackets."""
    rows = ["| device | grid | B | per-pass launches | fused, global memory | fused, shared memory | commit |",
            "|---|---|---|---|---|---|---|"]
    for path in sorted(RESULTS.glob("bench_shared_*.json")):
        recs = [r for r in json.loads(path.read_text()) if r["backend"] == "warp"]
        for res, b in sorted({(r["resolution"], r["batch"]) for r in recs}):
            cell: dict[str, list[str]] = {}
            for r in recs:
                if (r["resolution"], r["batch"]) == (res, b):
                    block = r.get("substep_block", 0)  # records from before the fused kernels have neither field
                    kind = "shared" if r.get("substep_shared") else "fused" if block else "passes"
                    threads = f" ({block})" if block else ""
                    cell.setdefault(kind, []).append(f"{r['env_steps_per_s']:,.1f}{threads}")
            cols = " | ".join(", ".join(cell.get(k, ["—"])) for k in ("passes", "fused", "shared"))
            rows.append(f"| {recs[0]['device']} | {res} | {b} | {cols} | {recs[0].get('commit', '—')} |")
    return "\n".join(rows)


def sim_pass() -> str:
    """bench_pass_*.json (experiments/device/gpu_pass.sh + collect_pass.py): the cloth step's solver kernels
    before and after a change, side by side on one machine: env-steps/s per batch, whether the GPU
    trajectories are bitwise the old commit's, and Nsight Compute's figures of one solve pass at B = 1,024 (of
    one fused-kernel launch for the fused variants, whose instructions per pass it does not give)."""
    batches = (1, 64, 1024, 4096)
    rows = ["| device | variant | settings | " + " | ".join(f"B = {b:,}" for b in batches) + " | bitwise | registers "
            "| occupancy | issue slots busy | instructions per particle and pass | commit |",
            "|---|---|---|" + "---|" * len(batches) + "---|---|---|---|---|---|"]
    for path in sorted(RESULTS.glob("bench_pass_*.json")):
        recs = json.loads(path.read_text())
        for name in dict.fromkeys(r["variant"] for r in recs):
            by_b = {r["batch"]: r for r in recs if r["variant"] == name}
            r = by_b.get(1024) or next(iter(by_b.values()))
            n = r.get("ncu", {})
            bit = {None: "(reference)" if name == "old" else "—", True: f"= {r['bitwise_vs_commit']}",
                   False: f"≠ {r['bitwise_vs_commit']}"}[r.get("bitwise_equal")]
            rate = " | ".join(f"{by_b[b]['env_steps_per_s']:,.0f}" if b in by_b else "—" for b in batches)
            per_pass = f"{n['instructions_per_thread']:,.0f}" if "instructions_per_thread" in n else "—"
            ncu = (f"{n['registers']} | {n['achieved_occupancy_pct']:.0f}% | {n['issue_slots_busy_pct']:.0f}% "
                   f"| {per_pass}" if n else "— | — | — | —")
            rows.append(f"| {r['device']} | {name} | {r.get('settings') or '—'} | {rate} | {bit} | {ncu} "
                        f"| {r['commit']} |")
    return "\n".join(rows)


def graph_modes() -> str:
    modes = ("none", "jax", "warp", "warp_staged")
    rows = ["| device | scene | B | " + " | ".join(f"`{m}`" for m in modes) + " | commit |",
            "|---|---|---|" + "---|" * len(modes) + "---|"]
    for path in sorted(RESULTS.glob("bench_sim_graph_modes_*.json")):
        recs = json.loads(path.read_text())
        for task, b in sorted({(r["task"], r["batch"]) for r in recs}):
            rate = {r["graph_mode"]: r["env_steps_per_s"] for r in recs if (r["task"], r["batch"]) == (task, b)}
            cells = " | ".join(f"{rate[m]:,.0f}" if m in rate else "—" for m in modes)
            rows.append(f"| {recs[0]['device']} | {task} | {b} | {cells} | {recs[0].get('commit', '—')} |")
    return "\n".join(rows)


def bench_render() -> str:
    rows = ["| device | scene | B | frames/s (32 × 32, 4 × 4 samples) | env step state / image (steps/s) | commit |",
            "|---|---|---|---|---|---|"]
    for path in sorted(RESULTS.glob("bench_render_*.json")):
        for r in json.loads(path.read_text()):
            if r.get("kind") == "env_step":
                rows.append(f"| {r['device']} | {r['task']} env step | {r['batch']} | — | "
                            f"{r['state_env_steps_per_s']:,.0f} / {r['image_env_steps_per_s']:,.0f} "
                            f"(image/state {r['image_over_state']:.2f}) | {r.get('commit', '—')} |")
            else:
                rows.append(f"| {r['device']} | {r['task']} | {r['batch']} | {r['frames_per_s']:,.0f} | — "
                            f"| {r.get('commit', '—')} |")
    return "\n".join(rows)


def bench_gym() -> str:
    rows = ["| device | task | B | functional (lax.scan) | functional (jitted step) | Gymnasium vector env | commit |",
            "|---|---|---|---|---|---|---|"]
    for path in sorted(RESULTS.glob("bench_gym_*.json")):
        recs = json.loads(path.read_text())
        for task, b in sorted({(r["task"], r["batch"]) for r in recs}):
            rate = {r["mode"]: r for r in recs if (r["task"], r["batch"]) == (task, b)}
            scan, step, vec = (f"{rate[k]['env_steps_per_s']:,.0f}" if k in rate else "—"
                               for k in ("functional_scan", "functional_step", "gym_vector"))
            any_rec = next(iter(rate.values()))
            rows.append(f"| {any_rec['device']} | {task} | {b} | {scan} | {step} | {vec} | {any_rec['commit']} |")
    return "\n".join(rows)


TABLES = {"learning": learning, "learning_gpu": learning_gpu, "bench_train": bench_train, "experts": experts,
          "bench_sim": bench_sim, "sim_profile": sim_profile, "sim_pass": sim_pass, "sim_kernels": sim_kernels,
          "graph_modes": graph_modes,
          "bench_render": bench_render, "bench_gym": bench_gym}
MARK = re.compile(r"(<!-- table:(\w+) -->\n)(.*?)(<!-- /table -->)", re.S)


def render_readme(text: str) -> str:
    return MARK.sub(lambda m: m.group(1) + TABLES[m.group(2)]() + "\n" + m.group(4), text)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help="rewrite the tables in README.md")
    a = ap.parse_args(argv)
    if a.write:
        README.write_text(render_readme(README.read_text()))
        print(f"wrote the tables of {README}")
        return
    for name, fn in TABLES.items():
        print(f"## {name}\n{fn()}\n")


if __name__ == "__main__":
    main()
