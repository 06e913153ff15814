"""The paper's Table I from evaluation records: per environment setting and method, mean ± std,
25th percentile, median and 75th percentile of p_hat(H) pooled over seeds x evaluation episodes
(the paper: 5 seeds x 20 episodes = 100 evaluations), with the paper's published numbers beside ours.

An *evaluation record* is one trained seed's final evaluation (what :mod:`dmfd_jax.sweeps.sweep` writes)::

    {"env": "straighten_rope", "obs_mode": "state", "method": "dmfd", "seed": 0, "phat": [0.91, ...]}

with ``"env_overrides": ["object.resolution=120", ...]`` where the run replaced task-spec fields
(TrainConfig.env_overrides): such a run is a setting of its own, labelled with its overrides.

    rows = table_rows(records)          # one Row per (setting, method), paper order first
    print(to_markdown(rows)); open("table.csv", "w").write(to_csv(rows))

Nothing here imports JAX: tables can be made on any machine from the results JSON.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import sys

import numpy as np

from ..stats import describe

# ------------------------------------------------------------------------------------------------
# The paper's numbers. Source: DMfD paper, Table I ("End of training performance comparison",
# label tab:sota-comparisons-all in /work/shared/paper/dmfd_paper.tex; summarised in
# /work/shared/spec/reference_setup.md). Normalized performance p_hat(H) of the models at the end of
# training, 5 seeds, 100 evaluations per method. Each entry: (mean, std, q25, median, q75).
# Method keys are this package's algorithm names (dmfd_jax.agents.dmfd.ALGOS) plus 'expert'
# (the paper's "Expert (state)" column, the same oracle for a task's image and state settings).
PAPER_STATS = ("mean", "std", "q25", "median", "q75")

_ROPE_EXPERT = (0.829, 0.099, 0.751, 0.821, 0.911)
_FOLD_EXPERT = (0.706, 0.159, 0.637, 0.726, 0.815)

PAPER_TABLE_I: dict[tuple[str, str], dict[str, tuple[float, float, float, float, float]]] = {
    ("straighten_rope", "image"): {
        "bc": (0.454, 0.256, 0.242, 0.364, 0.659),
        "sac_bc": (0.600, 0.085, 0.539, 0.581, 0.675),
        "sac_lfd": (0.519, 0.280, 0.283, 0.506, 0.768),
        "dmfd": (0.668, 0.256, 0.471, 0.719, 0.888),
        "sac_drq": (0.536, 0.259, 0.324, 0.527, 0.740),
        "sac_curl": (0.551, 0.262, 0.311, 0.582, 0.762),
        "expert": _ROPE_EXPERT,
    },
    ("straighten_rope", "state"): {
        "expert": _ROPE_EXPERT,
        "sac": (0.701, 0.246, 0.593, 0.761, 0.898),
        "awac": (0.623, 0.298, 0.329, 0.708, 0.898),
        "bc": (0.731, 0.211, 0.632, 0.806, 0.865),
        "sac_lfd": (0.493, 0.268, 0.262, 0.462, 0.714),
        "dmfd": (0.902, 0.123, 0.878, 0.935, 0.970),
    },
    ("cloth_fold", "image"): {
        "bc": (0.137, 0.096, 0.090, 0.159, 0.210),
        "sac_bc": (-0.632, 1.264, 0.000, 0.000, 0.000),
        "sac_lfd": (0.000, 0.000, 0.000, 0.000, 0.000),
        "dmfd": (0.395, 0.318, 0.000, 0.493, 0.668),
        "sac_drq": (-0.530, 0.605, -0.789, -0.350, -0.039),
        "sac_curl": (-0.021, 0.237, -0.001, 0.000, 0.000),
        "expert": _FOLD_EXPERT,
    },
    ("cloth_fold", "state"): {
        "expert": _FOLD_EXPERT,
        "sac": (-0.277, 0.719, -0.538, -0.145, 0.038),
        "awac": (0.599, 0.246, 0.506, 0.669, 0.774),
        "bc": (0.212, 0.431, -0.083, 0.002, 0.661),
        "sac_lfd": (-0.154, 0.491, -0.255, -0.025, 0.063),
        "dmfd": (0.771, 0.117, 0.720, 0.776, 0.846),
    },
    ("cloth_fold_diag_pinned", "image"): {
        "bc": (0.570, 0.349, 0.276, 0.743, 0.896),
        "sac_bc": (0.379, 0.249, 0.448, 0.454, 0.461),
        "sac_lfd": (0.521, 0.080, 0.454, 0.460, 0.614),
        "dmfd": (0.895, 0.010, 0.892, 0.896, 0.899),
        "sac_drq": (0.775, 0.035, 0.763, 0.775, 0.785),
        "sac_curl": (0.679, 0.044, 0.657, 0.678, 0.695),
        "expert": (0.906, 0.009, 0.898, 0.905, 0.914),
    },
    ("cloth_fold_diag", "image"): {  # Cloth Fold Diagonal Unpinned
        "bc": (0.905, 0.009, 0.903, 0.907, 0.911),
        "sac_bc": (0.309, 0.255, 0.000, 0.500, 0.520),
        "sac_lfd": (0.546, 0.065, 0.499, 0.505, 0.582),
        "dmfd": (0.940, 0.035, 0.912, 0.951, 0.975),
        "sac_drq": (0.835, 0.047, 0.811, 0.846, 0.870),
        "sac_curl": (0.789, 0.036, 0.771, 0.784, 0.811),
        "expert": (0.927, 0.011, 0.918, 0.930, 0.937),
    },
}

# Table I's column order (image block, then the expert, then the state block) and row-block order.
PAPER_COLUMNS = {"image": ("bc", "sac_bc", "sac_lfd", "dmfd", "sac_drq", "sac_curl", "expert"),
                 "state": ("expert", "sac", "awac", "bc", "sac_lfd", "dmfd")}
PAPER_SETTINGS = (("straighten_rope", "image"), ("straighten_rope", "state"), ("cloth_fold", "image"),
                  ("cloth_fold", "state"), ("cloth_fold_diag_pinned", "image"), ("cloth_fold_diag", "image"))
assert set(PAPER_SETTINGS) == set(PAPER_TABLE_I)
assert all(tuple(PAPER_TABLE_I[s]) == PAPER_COLUMNS[s[1]] for s in PAPER_SETTINGS)

ENV_LABELS = {"straighten_rope": "Straighten Rope", "cloth_fold": "Cloth Fold",
              "cloth_fold_diag_pinned": "Cloth Fold Diagonal Pinned", "cloth_fold_diag": "Cloth Fold Diagonal Unpinned"}
ENV_ALIASES = {"cloth_fold_diag_unpinned": "cloth_fold_diag"}  # envs/cloth_fold_diag.toml
METHOD_LABELS = {"dmfd": "DMfD", "awac": "AWAC", "sac": "SAC", "sac_lfd": "SAC-LfD", "sac_bc": "SAC-BC",
                 "sac_drq": "DrQ", "sac_curl": "CURL", "expert": "Expert (state)"}


def method_label(method: str, obs_mode: str) -> str:
    """The paper's column name (BC is 'BC-image' / 'BC-state'); other names unchanged."""
    if method == "bc":
        return f"BC-{obs_mode}"
    return METHOD_LABELS.get(method, method)


def setting_label(env: str, obs_mode: str, env_overrides=()) -> str:
    """'Cloth Fold Diagonal Unpinned, image', with the run's task-spec overrides where it has any
    ('... [object.resolution=120]'): two runs that differ only by them must not print as one setting."""
    env = ENV_ALIASES.get(env, env)
    label = f"{ENV_LABELS.get(env, env)}, {obs_mode}"
    return f"{label} [{', '.join(env_overrides)}]" if env_overrides else label


def record_overrides(r: dict) -> tuple[str, ...]:
    """A record's env overrides as a tuple (records written before the field existed have none); one-line
    ValueError for anything but a list of strings (a bare string would split into one item per character)."""
    items = r.get("env_overrides") or ()
    if not isinstance(items, (list, tuple)) or not all(isinstance(x, str) for x in items):
        raise ValueError(f"record of {r.get('method', r.get('algo'))} on {r.get('env')} has env_overrides {items!r}, "
                         "expected a list of 'field=value' strings")
    return tuple(items)


def paper_stats(env: str, obs_mode: str, method: str) -> dict | None:
    """The paper's Table I entry as {mean, std, q25, median, q75}, or None where it has none."""
    row = PAPER_TABLE_I.get((ENV_ALIASES.get(env, env), obs_mode), {}).get(method)
    return None if row is None else dict(zip(PAPER_STATS, row, strict=True))


# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Row:
    """One (setting, method) line. ``ours`` / ``paper``: {mean, std, q25, median, q75} or None."""

    env: str
    obs_mode: str
    method: str
    seeds: int
    n: int
    ours: dict | None
    paper: dict | None
    env_steps: int | None = None
    """Training env steps per seed behind our numbers (the paper's: 3M state, 1M image)."""
    episodes: int | None = None
    """Evaluation episodes per seed when every seed has the same number (None otherwise)."""
    env_overrides: tuple[str, ...] = ()
    """The task-spec fields the runs replaced (TrainConfig.env_overrides); () for the task as its spec has it."""

    @property
    def setting(self) -> str:
        return setting_label(self.env, self.obs_mode, self.env_overrides)

    @property
    def label(self) -> str:
        return method_label(self.method, self.obs_mode)


def pooled_stats(values) -> dict:
    """mean, std, q25, median, q75 of the pooled values (:func:`dmfd_jax.stats.describe` without n)."""
    d = describe(values)
    return {k: d[k] for k in ("mean", "std", "q25", "median", "q75")}


def check_record(r: dict) -> None:
    missing = [k for k in ("env", "obs_mode", "method", "phat") if k not in r]
    if missing:
        raise ValueError(f"evaluation record without {', '.join(missing)}: {sorted(r)}")
    if not np.all(np.isfinite(np.asarray(r["phat"], dtype=np.float64))):
        raise ValueError(f"evaluation record of {r['method']} on {r['env']} has non-finite p_hat")


def table_rows(records, include_paper_only: bool = False) -> list[Row]:
    """Group the records by (env, obs_mode, env_overrides, method) and pool each group's p_hat values.

    Order: the paper's settings in Table I's order, then other settings by name, each setting's
    overridden variants right after it; within a setting, the paper's columns in order, then the other
    methods as they first appear. The paper's numbers stand beside an overridden variant's too (the same
    task and method; its label shows what differs). ``include_paper_only`` adds the paper's entries we
    have no records for (e.g. the expert, or a whole setting) to the settings as their specs have them,
    so the output is the full Table I with our numbers filled in where they exist."""
    groups: dict[tuple[str, str, tuple[str, ...], str], list] = {}
    for r in records:
        check_record(r)
        key = (ENV_ALIASES.get(r["env"], r["env"]), r["obs_mode"], record_overrides(r), r["method"])
        groups.setdefault(key, []).append(r)
    settings = list(dict.fromkeys((e, o, v) for e, o, v, _ in groups))
    if include_paper_only:
        settings += [(e, o, ()) for e, o in PAPER_SETTINGS if (e, o, ()) not in settings]
    order = {s: i for i, s in enumerate(PAPER_SETTINGS)}
    settings.sort(key=lambda s: (order.get(s[:2], len(order)), s))  # () first: the spec's own setting
    rows = []
    for env, obs, over in settings:
        ours = [m for e, o, v, m in groups if (e, o, v) == (env, obs, over)]
        paper = list(PAPER_TABLE_I.get((env, obs), {})) if include_paper_only and not over else []
        cols = list(PAPER_COLUMNS[obs]) if (env, obs) in PAPER_TABLE_I else []
        methods = [m for m in cols if m in ours or m in paper] + [m for m in ours if m not in cols]
        for m in methods:
            recs = groups.get((env, obs, over, m), [])
            ours_stats = pooled_stats(np.concatenate([np.ravel(r["phat"]) for r in recs])) if recs else None
            steps = sorted({int(r["env_steps"]) for r in recs if r.get("env_steps") is not None})
            if len(steps) > 1:  # pooling runs of different lengths would mix two different results
                raise ValueError(f"records of {m} on {setting_label(env, obs, over)} come from runs of different "
                                 f"lengths ({', '.join(map(str, steps))} env steps)")
            lengths = {int(np.size(r["phat"])) for r in recs}
            rows.append(Row(env=env, obs_mode=obs, method=m, seeds=len(recs),
                            n=int(sum(np.size(r["phat"]) for r in recs)), ours=ours_stats,
                            paper=paper_stats(env, obs, m), env_steps=steps[0] if steps else None,
                            episodes=lengths.pop() if len(lengths) == 1 else None, env_overrides=over))
    return rows


# ------------------------------------------------------------------------------------------------
def _f(x: float | None) -> str:
    return "" if x is None else f"{x:.3f}"


def _pm(s: dict | None) -> str:
    return "" if s is None else f"{s['mean']:.3f} ± {s['std']:.3f}"


def to_markdown(rows: list[Row]) -> str:
    """A Markdown table, one line per (setting, method); empty cells where a side has no number.
    'env steps': our training length per seed (the paper's numbers are at 3M state / 1M image steps)."""
    head = ["setting", "method", "env steps", "seeds × episodes", "ours μ ± σ", "ours 25th %", "ours median",
            "ours 75th %", "paper μ ± σ", "paper 25th %", "paper median", "paper 75th %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * 10) + "|"]
    for r in rows:
        o, p = r.ours or {}, r.paper or {}
        n = f"{r.seeds} × {r.episodes}" if r.episodes else (str(r.n) if r.n else "")
        cells = [r.setting, r.label, "" if r.env_steps is None else str(r.env_steps), n,
                 _pm(r.ours), _f(o.get("q25")), _f(o.get("median")), _f(o.get("q75")),
                 _pm(r.paper), _f(p.get("q25")), _f(p.get("median")), _f(p.get("q75"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


CSV_FIELDS = ("setting", "env", "obs_mode", "method", "paper_method", "env_steps", "seeds", "n", "mean", "std", "q25",
              "median", "q75", "paper_mean", "paper_std", "paper_q25", "paper_median", "paper_q75")


def to_csv(rows: list[Row]) -> str:
    """The same rows as CSV (full precision; empty where a side has no number)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        d = {"setting": r.setting, "env": r.env, "obs_mode": r.obs_mode, "method": r.method,
             "paper_method": r.label, "env_steps": "" if r.env_steps is None else r.env_steps, "seeds": r.seeds,
             "n": r.n}
        for k in PAPER_STATS:
            d[k] = "" if r.ours is None else repr(r.ours[k])
            d[f"paper_{k}"] = "" if r.paper is None else repr(r.paper[k])
        w.writerow(d)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------------
RESULTS_FILE = "results.json"  # what dmfd_jax.sweeps.sweep writes into its output folder


def _run_variant(r: dict) -> tuple[str, ...]:
    """What sets a learning results record's run apart from the spec's task and the budget's network: its env
    overrides, then the agent choices a GPU run may change (collect_learn.py records them), e.g.
    ``("agent.encoder=code",)``, and a paper-budget run's head activation, reward normalisation, holding-only demo
    noise and its demo expert's flag zone. A run
    with the public code's encoder is another setting of Table I, not a longer run of the paper's."""
    agent = []
    if r.get("obs_mode") == "image" and r.get("encoder", "paper") != "paper":
        agent.append(f"agent.encoder={r['encoder']}")
    if r.get("compute_dtype", "float32") != "float32":
        agent.append(f"agent.compute_dtype={r['compute_dtype']}")
    if r.get("budget") == "paper" and r.get("activation", "tanh") != "tanh":  # the public code's heads
        agent.append(f"agent.activation={r['activation']}")
    if r.get("budget") == "paper" and r.get("reward_norm"):  # the CPU budget's knob: the paper's budget has none
        agent.append("reward_norm=True")
    if r.get("budget") == "paper" and r.get("demo_noise_holding"):  # DART noise on the holding moves only
        agent.append("demo_noise_holding=True")
    if r.get("budget") == "paper" and r.get("demo_expert_zone"):  # demos of the fold expert with a flag zone
        agent.append(f"demo_expert_zone={r['demo_expert_zone']:g}")
    return record_overrides(r) + tuple(agent)


def _one_run_per_setting(data: list[dict], source: str) -> list[dict]:
    """A learning results file keeps several runs of one setting (other lengths, other cards): Table I takes
    the longest of each (env, obs_mode, variant, algo), the last listed among equals, and says which it left
    out, rather than pooling different runs' seeds as one (a run on an overridden task or with another encoder is
    another setting, not a shorter run of the spec's: :func:`_run_variant`). Evaluation records (a sweep's) pass
    through."""
    def setting(r):
        return r.get("env"), r.get("obs_mode", "state"), _run_variant(r), r.get("algo")

    runs = [r for r in data if "per_seed_final_p_hat" in r]
    keep: dict[tuple, dict] = {}
    for r in runs:
        if setting(r) not in keep or r.get("env_steps", 0) >= keep[setting(r)].get("env_steps", 0):
            keep[setting(r)] = r
    for r in runs:
        if keep[setting(r)] is not r:
            print(f"make_table: {source}: {r.get('algo')} on {r.get('env')} at {r.get('env_steps')} env steps "
                  f"({r.get('device', '?')}): a shorter or earlier run of the same setting, left out", file=sys.stderr)
    return [r for r in data if "per_seed_final_p_hat" not in r or keep[setting(r)] is r]


def _as_evaluation_records(r: dict, source: str) -> list[dict]:
    """An evaluation record as it is; a learning results record (learning_gpu.json, learning_cpu.json: one per
    run, ``per_seed_final_p_hat``) as one record per seed from its ``per_episode_p_hat``. A run recorded with
    per-seed means only cannot give Table I's pooled quartiles: it is left out, with a line on stderr."""
    if "per_seed_final_p_hat" not in r:
        return [r]
    if "per_episode_p_hat" not in r:
        print(f"make_table: {source}: {r.get('algo')} on {r.get('env')} ({r.get('obs_mode', 'state')}, "
              f"{r.get('env_steps')} env steps) has per-seed means only, no per-episode p_hat: left out",
              file=sys.stderr)
        return []
    # the variant rides in env_overrides, the field the label is made from: "[agent.encoder=code]" beside the setting
    return [{"env": r["env"], "obs_mode": r.get("obs_mode", "state"), "env_overrides": list(_run_variant(r)),
             "method": r["algo"], "algo": r["algo"], "seed": i, "env_steps": r["env_steps"], "phat": phat}
            for i, phat in enumerate(r["per_episode_p_hat"])]


def evaluation_records(results: dict) -> list[dict]:
    """One record per (method, trained seed) from a sweep's results (its ``final`` evaluation), with the env
    overrides of the method's resolved config (results written before sweeps had a label for them have them too)."""
    out = []
    for name, m in results["methods"].items():
        over = list(m.get("config", {}).get("env_overrides") or [])
        for seed, phat in enumerate(m["final"]["phat"]):
            out.append({"env": results["env"], "obs_mode": results["obs_mode"], "env_overrides": over,
                        "method": name, "algo": m["algo"], "ablation": m.get("ablation"), "seed": seed,
                        "env_steps": m["final"]["env_steps"], "phat": phat})
    return out


def load_records(paths) -> list[dict]:
    """Evaluation records from sweep results (a results.json, or a folder holding one, searched
    recursively) or from a JSON list of records. One-line ValueError for anything else."""
    out: list[dict] = []
    for path in [paths] if isinstance(paths, (str, os.PathLike)) else paths:
        path = os.fspath(path)
        if os.path.isdir(path):
            found = sorted(os.path.join(d, RESULTS_FILE) for d, _, files in os.walk(path) if RESULTS_FILE in files)
            if not found:
                raise ValueError(f"no {RESULTS_FILE} under {path}")
            out += load_records(found)
            continue
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"cannot read {path}: {err}") from None
        if isinstance(data, list):
            out += [e for r in _one_run_per_setting(data, path) for e in _as_evaluation_records(r, path)]
        elif isinstance(data, dict) and "methods" in data:
            out += evaluation_records(data)
        else:
            raise ValueError(f"{path}: neither sweep results nor a list of evaluation records")
    return out
