"""Experiment machinery: the Table I generator against statistics computed here by hand, the paper's
numbers against the paper's TeX, every ablation resolving to its knob and building, every ablation
and two algorithms running a few env steps through the sweep CLI on the probe (the knobs checked in
what the trainer reports), the notebook executed top to bottom with its parameters shrunk through
DMFD_SWEEP_PARAMS, and same seed -> same result across two processes (the CLI and the notebook).

Compile time dominates on a CPU, so the subprocesses share a persistent compilation cache (the notebook
re-uses the CLI's programs) and compile with fewer optimisations (JAX_DISABLE_MOST_OPTIMIZATIONS for
the state runs; XLA's backend level 1 for the image run, where level 0 makes the convolutions slow)."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from helpers import load_script

from dmfd_jax.agents.dmfd import ALGOS
from dmfd_jax.sweeps import ablations, table
from dmfd_jax.sweeps.sweep import SweepConfig, method_config, methods, parse_overrides, plan, results_header
from dmfd_jax.training.inputs import make_env
from dmfd_jax.training.trainer import make_train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, "tests", "fixtures", "sweep_records.json")
PAPER_TEX = os.path.join(ROOT, "..", "shared", "paper", "dmfd_paper.tex")
TABLE_I_TEX = os.path.join(ROOT, "tests", "fixtures", "paper_table_i.tex")


# ------------------------------------------------------------------------------------------------
# Table I from evaluation records
def hand_stats(values) -> tuple[float, float, float, float, float]:
    """mean, population std, and the 25/50/75th percentiles by linear interpolation between the
    sorted values (numpy's default definition), in plain Python."""
    v = sorted(float(x) for x in values)
    n = len(v)
    mean = sum(v) / n
    std = math.sqrt(sum((x - mean) ** 2 for x in v) / n)

    def pct(q):
        pos = (n - 1) * q / 100.0
        lo = int(math.floor(pos))
        hi = min(lo + 1, n - 1)
        return v[lo] + (v[hi] - v[lo]) * (pos - lo)

    return mean, std, pct(25), pct(50), pct(75)


def fixture_records() -> list[dict]:
    with open(FIXTURE) as f:
        return json.load(f)


def test_table_statistics_match_hand_computation():
    recs = fixture_records()
    rows = table.table_rows(recs)
    # order: Table I's settings first (rope image, rope state, ..., unpinned image), Table I's columns
    # within a setting, then the settings / methods the paper does not have
    got = [(r.env, r.obs_mode, r.method) for r in rows]
    assert got == [("straighten_rope", "image", "bc"), ("straighten_rope", "state", "awac"),
                   ("straighten_rope", "state", "bc"), ("straighten_rope", "state", "dmfd"),
                   ("cloth_fold_diag", "image", "dmfd"), ("probe", "state", "entropy_off")]
    for r in rows:
        names = ("cloth_fold_diag", "cloth_fold_diag_unpinned") if r.env == "cloth_fold_diag" else (r.env,)
        group = [rec for rec in recs
                 if rec["env"] in names and (rec["obs_mode"], rec["method"]) == (r.obs_mode, r.method)]
        mine = [x for rec in group for x in rec["phat"]]
        assert (r.seeds, r.n) == (len(group), len(mine))
        np.testing.assert_allclose([r.ours[k] for k in table.PAPER_STATS], hand_stats(mine), rtol=0, atol=1e-12)
    # the paper's numbers beside ours, where Table I has them
    by = {(r.env, r.obs_mode, r.method): r for r in rows}
    assert by["straighten_rope", "state", "dmfd"].paper == dict(mean=0.902, std=0.123, q25=0.878, median=0.935,
                                                                q75=0.970)
    assert by["straighten_rope", "state", "bc"].label == "BC-state" and by["straighten_rope", "image", "bc"].label == \
        "BC-image"
    assert by["cloth_fold_diag", "image", "dmfd"].paper["median"] == 0.951  # alias -> Unpinned
    assert by["probe", "state", "entropy_off"].paper is None


def test_table_markdown_and_csv():
    rows = table.table_rows(fixture_records())
    md = table.to_markdown(rows)
    lines = md.strip().splitlines()
    assert len(lines) == 2 + len(rows) and all(line.count("|") == 13 for line in lines)
    dmfd = next(r for r in rows if (r.env, r.obs_mode, r.method) == ("straighten_rope", "state", "dmfd"))
    line = next(line for line in lines if "Straighten Rope, state | DMfD" in line)
    assert f"{dmfd.ours['mean']:.3f} ± {dmfd.ours['std']:.3f}" in line and "0.902 ± 0.123" in line
    assert "| 5 × 20 |" in line
    assert "| 26 |" in next(line for line in lines if "entropy_off" in line)  # 7 + 7 + 12 episodes
    parsed = list(csv.DictReader(io.StringIO(table.to_csv(rows))))
    assert [p["method"] for p in parsed] == [r.method for r in rows]
    for p, r in zip(parsed, rows, strict=True):
        for k in table.PAPER_STATS:
            assert float(p[k]) == r.ours[k]  # full precision in the CSV
            assert (p[f"paper_{k}"] == "") == (r.paper is None)


def test_full_table_with_paper_entries():
    rows = table.table_rows(fixture_records(), include_paper_only=True)
    paper_rows = [r for r in rows if r.paper is not None]
    assert len(paper_rows) == sum(len(v) for v in table.PAPER_TABLE_I.values()) == 40
    expert = next(r for r in rows if (r.env, r.obs_mode, r.method) == ("cloth_fold", "state", "expert"))
    assert expert.ours is None and expert.paper["mean"] == 0.706 and expert.label == "Expert (state)"
    assert "Cloth Fold Diagonal Pinned, image | DMfD |  |  |  |" in table.to_markdown(rows)


def test_table_cli_and_bad_records(tmp_path, capsys):
    make_table = load_script("make_table")
    md = make_table.main([FIXTURE, "--out", str(tmp_path / "t1")])
    assert (tmp_path / "t1.md").read_text() == md and (tmp_path / "t1.csv").exists()
    with pytest.raises(SystemExit) as e:
        make_table.main([str(tmp_path / "missing.json")])
    assert e.value.code == 2 and capsys.readouterr().err.count("\n") == 1
    with pytest.raises(ValueError, match="without phat"):
        table.table_rows([{"env": "probe", "obs_mode": "state", "method": "dmfd"}])
    rec = {"env": "probe", "obs_mode": "state", "method": "dmfd", "phat": [0.1]}
    with pytest.raises(ValueError, match="different lengths"):
        table.table_rows([{**rec, "env_steps": 100}, {**rec, "env_steps": 200}])
    with pytest.raises(ValueError, match="non-finite"):
        table.table_rows([{"env": "probe", "obs_mode": "state", "method": "dmfd", "phat": [0.1, float("nan")]}])


def test_table_takes_a_learning_results_file_with_its_episodes(tmp_path, capsys):
    # learning_gpu.json's records (one per run) go into Table I beside the paper's entry, pooled over every
    # seed's episodes; a run recorded with per-seed means only is left out with a line that says so
    run = {"env": "straighten_rope", "obs_mode": "state", "algo": "dmfd", "env_steps": 1000,
           "per_seed_final_p_hat": [0.5, 0.9], "per_episode_p_hat": [[0.4, 0.6], [0.8, 1.0]]}
    means_only = {**run, "env_steps": 50, "obs_mode": "image"}
    del means_only["per_episode_p_hat"]
    path = tmp_path / "learning.json"
    shorter = {**run, "env_steps": 500, "per_episode_p_hat": [[0.0, 0.0]]}  # the same setting, an earlier run
    path.write_text(json.dumps([shorter, run, means_only]))
    rows = table.table_rows(table.load_records([str(path)]))
    err = capsys.readouterr().err
    assert "per-seed means only" in err and "shorter or earlier run" in err  # not pooled with the longer run
    (row,) = rows
    assert (row.env, row.obs_mode, row.method, row.seeds, row.n, row.env_steps) == (
        "straighten_rope", "state", "dmfd", 2, 4, 1000)
    assert row.ours["mean"] == pytest.approx(0.7) and row.ours["median"] == pytest.approx(0.7)
    assert row.paper == table.paper_stats("straighten_rope", "state", "dmfd")


def test_table_keeps_a_gpu_run_with_another_encoder_or_reward_scale_as_its_own_setting(tmp_path, capsys):
    # learning_gpu.json: the paper encoder's 50k run and the public code encoder's 60k run of one task are two
    # settings (the longer one must not stand in for the paper's network); the encoder shows in the label
    run = {"env": "cloth_fold_diag", "obs_mode": "image", "algo": "dmfd", "env_steps": 50000, "encoder": "paper",
           "compute_dtype": "float32", "per_seed_final_p_hat": [0.9], "per_episode_p_hat": [[0.9, 0.9]]}
    code = {**run, "env_steps": 60000, "encoder": "code", "per_episode_p_hat": [[0.6, 0.6]]}
    bf16 = {**code, "compute_dtype": "bfloat16", "per_episode_p_hat": [[0.5, 0.5]]}
    # the CPU budget's reward normalisation on a paper-budget run is another setting too
    rnorm = {**run, "budget": "paper", "reward_norm": True, "env_steps": 40000, "per_episode_p_hat": [[0.8, 0.8]]}
    hold = {**rnorm, "demo_noise_holding": True, "env_steps": 30000, "per_episode_p_hat": [[0.7, 0.7]]}
    # demos of the expert with a flag zone: another setting (a zone of 0, the field's backfill, is none)
    zone = {**rnorm, "demo_expert_zone": 0.03, "env_steps": 20000, "per_episode_p_hat": [[0.6, 0.6]]}
    # the public code's LeakyReLU heads on the paper's budget: another setting (tanh, the backfill, is the budget's)
    leaky = {**code, "budget": "paper", "activation": "leaky_relu", "env_steps": 10000,
             "per_episode_p_hat": [[0.4, 0.4]]}
    (tmp_path / "learning.json").write_text(json.dumps([run, {**code, "activation": "tanh"}, bf16,
                                                        {**rnorm, "demo_expert_zone": 0.0}, hold, zone, leaky]))
    rows = table.table_rows(table.load_records([str(tmp_path / "learning.json")]))
    assert "left out" not in capsys.readouterr().err
    assert [(r.setting, r.env_steps, r.ours["mean"]) for r in rows] == [
        ("Cloth Fold Diagonal Unpinned, image", 50000, pytest.approx(0.9)),
        ("Cloth Fold Diagonal Unpinned, image [agent.encoder=code]", 60000, pytest.approx(0.6)),
        ("Cloth Fold Diagonal Unpinned, image [agent.encoder=code, agent.activation=leaky_relu]", 10000,
         pytest.approx(0.4)),
        ("Cloth Fold Diagonal Unpinned, image [agent.encoder=code, agent.compute_dtype=bfloat16]", 60000,
         pytest.approx(0.5)),
        ("Cloth Fold Diagonal Unpinned, image [reward_norm=True]", 40000, pytest.approx(0.8)),
        ("Cloth Fold Diagonal Unpinned, image [reward_norm=True, demo_expert_zone=0.03]", 20000, pytest.approx(0.6)),
        ("Cloth Fold Diagonal Unpinned, image [reward_norm=True, demo_noise_holding=True]", 30000,
         pytest.approx(0.7))]
    assert all(r.paper == table.paper_stats("cloth_fold_diag", "image", "dmfd") for r in rows)


def test_sweep_takes_env_overrides_through_set_and_checks_them_before_training():
    # --set env_overrides=... gives one string (or a JSON list): every method trains on the overridden task, and
    # a wrong field stops the sweep in plan(), before any method is trained
    s = SweepConfig(env="cloth_fold_diag", methods=("dmfd", "awac"), budget="cpu",
                    overrides=parse_overrides(["env_overrides=object.resolution=12"]))
    assert {c.env_overrides for _, c in plan(s)} == {("object.resolution=12",)}
    bad = dataclasses.replace(s, overrides=parse_overrides(['env_overrides=["object.resolutoin=12"]']))
    with pytest.raises(ValueError, match="unknown field"):
        plan(bad)


def test_table_labels_runs_that_differ_only_by_env_overrides_as_two_settings(tmp_path, capsys):
    # the same task, method and length with and without object.resolution=120: two rows, each pooled over its own
    # runs, the overridden one labelled with its overrides (in the Markdown, the CSV and the sweep's results);
    # the other keeps the label it always had
    def results(overrides, phat):
        return {"format": "dmfd_jax.sweep/1", "env": "cloth_fold_diag", "obs_mode": "image",
                "methods": {"dmfd": {"algo": "dmfd", "config": {"env_overrides": overrides},
                                     "final": {"env_steps": 8, "phat": phat}}}}

    for name, over, phat in (("plain", [], [[0.1, 0.2]]), ("res120", ["object.resolution=120"], [[0.7, 0.9]])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(results(over, phat)))
    md = load_script("make_table").main([str(tmp_path), "--out", str(tmp_path / "t1")])
    plain = next(line for line in md.splitlines() if line.startswith("| Cloth Fold Diagonal Unpinned, image | DMfD"))
    res120 = next(line for line in md.splitlines()
                  if line.startswith("| Cloth Fold Diagonal Unpinned, image [object.resolution=120] | DMfD"))
    assert "0.150 ± 0.050" in plain and "0.800 ± 0.100" in res120 and "| 0.940 ± 0.035 |" in res120  # the paper's
    settings = [r["setting"] for r in csv.DictReader(io.StringIO((tmp_path / "t1.csv").read_text()))]
    assert settings == ["Cloth Fold Diagonal Unpinned, image", "Cloth Fold Diagonal Unpinned, image "
                        "[object.resolution=120]"]
    full = table.table_rows(table.load_records([str(tmp_path)]), include_paper_only=True)
    assert [r.method for r in full if r.env_overrides] == ["dmfd"]  # the paper-only entries once, in the spec's
    # a learning results file: a run on the overridden task is another setting, not a shorter run left out
    run = {"env": "straighten_rope", "obs_mode": "state", "algo": "dmfd", "env_steps": 1000,
           "per_seed_final_p_hat": [0.5], "per_episode_p_hat": [[0.4, 0.6]]}
    other = {**run, "env_steps": 500, "env_overrides": ["object.num_particles=21"], "per_episode_p_hat": [[0.0]]}
    (tmp_path / "learning.json").write_text(json.dumps([run, other]))
    rows = table.table_rows(table.load_records([str(tmp_path / "learning.json")]))
    assert "left out" not in capsys.readouterr().err
    assert [(r.setting, r.env_steps) for r in rows] == [
        ("Straighten Rope, state", 1000), ("Straighten Rope, state [object.num_particles=21]", 500)]
    with pytest.raises(ValueError, match="expected a list"):  # a bare string would label one item per character
        table.table_rows([{"env": "probe", "obs_mode": "state", "method": "dmfd", "phat": [0.1],
                           "env_overrides": "object.resolution=120"}])
    # the sweep's own results carry them too (its header, before any method is trained)
    s = SweepConfig(env="cloth_fold_diag", methods=("dmfd",), budget="cpu",
                    overrides=parse_overrides(["env_overrides=object.resolution=12"]))
    head = results_header(s, plan(s), None)
    assert head["setting"] == "Cloth Fold Diagonal Unpinned, state [object.resolution=12]"
    assert head["env_overrides"] == ["object.resolution=12"]
    plain_head = results_header(dataclasses.replace(s, overrides=()), plan(dataclasses.replace(s, overrides=())), None)
    assert plain_head["setting"] == "Cloth Fold Diagonal Unpinned, state" and plain_head["env_overrides"] == []


def test_notebook_takes_env_overrides_and_passes_them_as_the_cli_does(monkeypatch):
    """The notebook's parameter cell names env_overrides and its sweep cell puts them into the SweepConfig as
    ``--set env_overrides=...`` does: both cells executed as written, with run_sweep replaced by a recorder (the
    notebook's whole run is the test above, on the probe env, which has no spec to override)."""
    import types

    import nbformat

    from dmfd_jax.sweeps import sweep as sweep_lib

    nb = nbformat.read(os.path.join(ROOT, "experiments", "sweep.ipynb"), as_version=4)
    nbformat.validate(nb)
    params_cell, sweep_cell = [c.source for c in nb.cells if c.cell_type == "code"][:2]
    assert "env_overrides=" in params_cell and "run_sweep(config" in sweep_cell
    seen = []
    monkeypatch.setattr(sweep_lib, "run_sweep", lambda s, command=None: seen.append(s) or types.SimpleNamespace(
        path=None))

    def notebook_config(**params):
        monkeypatch.setenv("DMFD_SWEEP_PARAMS", json.dumps({"env": "cloth_fold_diag", "out_dir": None, **params}))
        ns: dict = {}  # the notebook's own cells, in one namespace as the kernel runs them
        exec(params_cell, ns)
        exec(sweep_cell, ns)
        return seen[-1]

    for form in (["object.resolution=12"], "object.resolution=12"):  # a list, or one item, as TrainConfig takes
        s = notebook_config(env_overrides=form)
        assert {c.env_overrides for _, c in plan(s)} == {("object.resolution=12",)}, form
    cli = SweepConfig(env="cloth_fold_diag", methods=("dmfd", "awac"), num_seeds=2, budget="cpu", total_env_steps=1000,
                      eval_every=500, eval_episodes=5, final_eval_episodes=10,
                      overrides=parse_overrides(["demo_episodes=8", "agent.hidden_dim=128",
                                                 'env_overrides=["object.resolution=12"]']),
                      out_dir=None)
    assert notebook_config(env_overrides=["object.resolution=12"]) == cli  # what --set gives, field for field
    assert "env_overrides" not in dict(notebook_config().overrides)  # the default: the task as its spec has it
    with pytest.raises(ValueError, match="unknown field"):
        plan(notebook_config(env_overrides=["object.resolutoin=12"]))


def _table_i_tex(tex: str) -> str:
    return tex[tex.index(r"\begin{table*}"):tex.index(r"\end{table*}") + len(r"\end{table*}")]


@pytest.mark.skipif(not os.path.exists(PAPER_TEX), reason="the paper's TeX is not next to the repository")
def test_shipped_table_i_is_the_papers():
    """tests/fixtures/paper_table_i.tex is Table I of the paper's source, verbatim."""
    assert _table_i_tex(open(TABLE_I_TEX).read()) == _table_i_tex(open(PAPER_TEX).read())


def test_paper_numbers_match_the_paper_tex():
    """Our transcription of Table I against the numbers in the paper's source (its Table I, shipped with
    the tests), cell by cell."""
    body = _table_i_tex(open(TABLE_I_TEX).read())
    num = r"-?\d+\.\d+"
    blocks, cur = [], None
    for line in body.splitlines():
        if r"\multicolumn{6}{c}{\textbf{" in line:
            cur = {"names": re.findall(r"\\textbf\{([A-Za-z ]+)\}", line), "rows": []}
            blocks.append(cur)
        elif cur is not None and r"\mu \pm" in line:
            pairs = re.findall("(" + num + r")\\\\ \$\\pm\$(" + num + ")", line)
            cur["rows"].append([float(a) for pair in pairs for a in pair])
        elif cur is not None and "&" in line and any(k in line for k in ("25^{th}", r"\textbf{median}", "75^{th}")):
            cur["rows"].append([float(x) for x in re.findall(num, line)])
    names = {"Straighten Rope": "straighten_rope", "Cloth Fold": "cloth_fold",
             "Cloth Fold Diagonal Pinned": "cloth_fold_diag_pinned", "Cloth Fold Diagonal Unpinned": "cloth_fold_diag"}
    # Table I's columns: the image methods, the expert (of both halves), the state methods
    cols = list(table.PAPER_COLUMNS["image"]) + list(table.PAPER_COLUMNS["state"][1:])
    checked = 0
    for b in blocks:
        envs = [names[n.rsplit(" ", 1)[0]] for n in b["names"]]  # "Straighten Rope Image" -> straighten_rope
        mu_sd, q25, med, q75 = b["rows"]
        assert len(mu_sd) == 2 * len(q25) and len(q25) in (7, 12)
        for i, method in enumerate(cols[: len(q25)]):
            settings = [(envs[0], "image")] if i < 7 else [(envs[1], "state")]
            if method == "expert" and len(envs) == 2:
                settings.append((envs[1], "state"))
            for setting in settings:
                assert table.PAPER_TABLE_I[setting][method] == (mu_sd[2 * i], mu_sd[2 * i + 1], q25[i], med[i],
                                                                q75[i]), (setting, method)
                checked += 1
    assert checked == sum(len(v) for v in table.PAPER_TABLE_I.values()) == 40


# ------------------------------------------------------------------------------------------------
# Ablations: names, knobs, builds
def _knob(c, field):
    return getattr(c.agent, field[6:]) if field.startswith("agent.") else getattr(c, field)


EXPECTED_KNOBS = {  # at demo_scale 1 (state value, image value)
    "entropy_on": {"agent.entropy_weight": 0.1}, "entropy_off": {"agent.entropy_weight": 0.0},
    "rsi_0": {"rsi_prob": 0.0}, "rsi_p": {"rsi_prob": (0.2, 0.3)}, "rsi_100": {"rsi_prob": 1.0},
    "crop_on": {"crop_pad": 2}, "crop_off": {"crop_pad": 0},
    "demos_1000": {"demo_episodes": 1000, "demo_copies": 1}, "demos_4000": {"demo_episodes": 4000},
    "demos_8000": {"demo_episodes": 8000}, "demos_100x80": {"demo_episodes": 100, "demo_copies": 80},
    "critic_image": {"agent.critic_inputs": "image"}, "critic_state": {"agent.critic_inputs": "state"},
    "critic_image_state": {"agent.critic_inputs": "image+state"},
}


def test_ablations_cover_fig4():
    assert set(EXPECTED_KNOBS) == set(ablations.ABLATIONS)
    assert [p.figure for p in ablations.PANELS.values()] == [f"Fig. 4{c}" for c in "abcdef"]
    assert not set(ablations.ABLATIONS) & set(ALGOS) and not set(ablations.PANELS) & set(ALGOS)
    s = SweepConfig(methods=("dmfd", "rsi_state", "rsi_0", "critic_inputs"), obs_mode="image")
    assert methods(s) == ["dmfd", "rsi_0", "rsi_p", "rsi_100", "critic_image", "critic_state", "critic_image_state"]


@pytest.mark.parametrize("obs_mode", ["state", "image"])
def test_every_ablation_resolves_to_its_knob_and_builds(obs_mode):
    env, params = make_env("probe", 4, obs_mode)
    for name, knobs in EXPECTED_KNOBS.items():
        s = SweepConfig(env="probe", obs_mode=obs_mode, methods=(name,), budget="cpu", num_seeds=3)
        if ablations.ABLATIONS[name].image_only and obs_mode == "state":
            with pytest.raises(ValueError, match="needs obs_mode 'image'"):
                method_config(s, name)
            continue
        c = method_config(s, name)
        assert c.algo == "dmfd" and c.num_seeds == 3 and c.use_demos
        for field, want in knobs.items():
            want = want[obs_mode == "image"] if isinstance(want, tuple) else want
            assert _knob(c, field) == want, (name, field)
        # the knobs of other panels stay at DMfD's values
        assert c.agent.awac_beta == 2.0 and c.agent.gamma == 0.9
        if "rsi_prob" not in knobs:
            assert c.rsi_prob == (0.3 if obs_mode == "image" else 0.2)
        if "agent.entropy_weight" not in knobs:
            assert c.agent.entropy_weight == 0.1
        make_train(dataclasses.replace(c, num_envs=4), env, params, None, check=False)  # builds agent + buffer
    c = method_config(SweepConfig(env="probe", methods=("demos_100x80",), budget="cpu", demo_scale=0.05),
                      "demos_100x80")
    assert (c.demo_episodes, c.demo_copies) == (5, 80)  # scaled episodes, same copies


def test_bad_sweep_settings_are_one_line_errors():
    def err(**kw):
        with pytest.raises(ValueError) as e:
            plan(SweepConfig(**{"env": "probe", "budget": "cpu", **kw}))
        assert "\n" not in str(e.value)
        return str(e.value)

    msg = err(methods=("dmfd", "dmfdd"))
    assert "'dmfdd'" in msg and "sac_curl" in msg and "entropy_off" in msg and "critic_inputs" in msg
    assert "needs obs_mode 'image'" in err(methods=("crop_off",))
    assert "image method" in err(methods=("sac_drq",))
    assert "final_eval_episodes" in err(final_eval_episodes=0)
    assert "demo_scale" in err(demo_scale=0.0)
    assert "no methods" in err(methods=())
    assert "unknown environment 'rope'" in err(env="rope") and "straighten_rope" in err(env="rope")
    with pytest.raises(ValueError, match="unknown override 'num_env'.*num_envs"):
        parse_overrides(["num_env=3"])
    with pytest.raises(ValueError, match="set by the sweep"):
        parse_overrides(["seed=3"])
    with pytest.raises(ValueError, match="not FIELD=VALUE"):
        parse_overrides(["num_envs"])
    assert parse_overrides(["num_envs=8", "agent.hidden_dim=64", "rsi_prob=none", "protect_demos=true"]) == (
        ("num_envs", 8), ("agent.hidden_dim", 64), ("rsi_prob", None), ("protect_demos", True))


# ------------------------------------------------------------------------------------------------
# Runs: the CLI and the notebook on the probe
TINY = ["--num-seeds", "2", "--total-env-steps", "8", "--eval-every", "4", "--eval-episodes", "3",
        "--final-eval-episodes", "3", "--horizon", "2", "--seed", "3"]
TINY_SET = ["num_envs=2", "chunk_env_steps=4", "demo_episodes=8", "buffer_capacity=500", "agent.hidden_dim=16",
            "agent.batch_size=8"]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("jax_cache"))


def sub_env(cache: str, image: bool = False) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_DISABLE_MOST_OPTIMIZATIONS")}
    env.update(JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    if image:
        env["XLA_FLAGS"] = "--xla_backend_optimization_level=1"
    else:
        env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
    return env


def run_cli(out, cache, args, image=False) -> dict:
    cmd = [sys.executable, os.path.join(ROOT, "experiments", "sweep.py"), *args, "--out", str(out)]
    p = subprocess.run(cmd, cwd=ROOT, env=sub_env(cache, image), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    for f in ("results.json", "learning_curves.png", "table.md", "table.csv"):
        assert os.path.getsize(os.path.join(out, f)) > 0, f
    with open(os.path.join(out, "results.json")) as f:
        res = json.load(f)
    assert res["format"] == "dmfd_jax.sweep/1" and res["device"]["backend"] == "cpu"
    assert "experiments/sweep.py" in res["command"] and "--methods" in res["command"]
    return res


def check_shapes(res: dict, seeds: int, episodes: int = 3, steps=(4, 8)) -> None:
    for name, m in res["methods"].items():
        assert [p["env_steps"] for p in m["curve"]] == list(steps), name
        for phat in [p["phat"] for p in m["curve"]] + [m["final"]["phat"]]:
            a = np.asarray(phat)
            assert a.shape == (seeds, episodes) and np.all(np.isfinite(a)), name


@pytest.fixture(scope="module")
def state_sweep(tmp_path_factory, cache_dir):
    """dmfd, awac and the entropy panel, with gradient updates (the notebook re-runs dmfd and awac)."""
    out = tmp_path_factory.mktemp("sweep_state")
    res = run_cli(out, cache_dir, ["--env", "probe", "--methods", "dmfd", "awac", "entropy", *TINY,
                                   "--set", *TINY_SET, "updates_per_step=0.5"])
    return out, res


def test_cli_state_sweep_algorithms_and_entropy(state_sweep):
    out, res = state_sweep
    m = res["methods"]
    assert list(m) == ["dmfd", "awac", "entropy_on", "entropy_off"]
    check_shapes(res, seeds=2)
    assert m["entropy_on"]["same_run_as"] == "dmfd" and m["entropy_on"]["final"] == m["dmfd"]["final"]
    assert m["entropy_off"]["config"]["agent"]["entropy_weight"] == 0.0 and m["awac"]["config"]["rsi_prob"] == 0.0
    # w_E reached the actor loss (the runs are otherwise identical: same keys, same demos)
    assert m["entropy_off"]["train_metrics"]["actor_loss"] != m["dmfd"]["train_metrics"]["actor_loss"]
    # the table has one line per method, the pooled stats of the final evaluation
    md = open(os.path.join(out, "table.md")).read()
    assert len(md.strip().splitlines()) == 2 + 4
    s = m["awac"]["stats"]
    awac = next(line for line in md.splitlines() if "| AWAC |" in line)
    assert f"{s['mean']:.3f} ± {s['std']:.3f}" in awac and "| AWAC | 8 | 2 × 3 |" in awac
    np.testing.assert_allclose(hand_stats(np.ravel(m["awac"]["final"]["phat"])),
                               [s[k] for k in table.PAPER_STATS], atol=1e-12)


def test_cli_rsi_and_dataset_ablations_reach_the_trainer(tmp_path, cache_dir):
    """No gradient updates here (the knobs act on resets and on the buffer; a cheaper program)."""
    res = run_cli(tmp_path, cache_dir, ["--env", "probe", "--methods", "dmfd", "rsi_state", "dataset_size", *TINY,
                                        "--demo-scale", "0.001", "--set", *TINY_SET, "updates_per_step=0"])
    m = res["methods"]
    assert list(m) == ["dmfd", "rsi_0", "rsi_p", "rsi_100", "demos_1000", "demos_4000", "demos_8000", "demos_100x80"]
    check_shapes(res, seeds=2)
    assert m["rsi_p"]["same_run_as"] == "dmfd" and m["demos_8000"]["same_run_as"] == "dmfd"
    assert m["rsi_0"]["train_metrics"]["rsi_fraction"] == 0.0
    assert m["rsi_100"]["train_metrics"]["rsi_fraction"] == 1.0  # every finished episode restarted by RSI
    # buffer rows = demo episodes x horizon x copies + the env steps taken (demo_scale 0.001: 1000 -> 1, ...)
    for name, (episodes, copies) in {"dmfd": (8, 1), "demos_1000": (1, 1), "demos_4000": (4, 1),
                                     "demos_100x80": (1, 80)}.items():
        assert m[name]["train_metrics"]["buffer_size"] == episodes * 2 * copies + 8, name


def test_cli_image_ablations_reach_the_trainer(tmp_path, cache_dir):
    """Random crop and critic inputs on image observations (one seed, the cheaper 'code' encoder)."""
    res = run_cli(tmp_path, cache_dir, ["--env", "probe", "--obs-mode", "image", "--methods", "dmfd", "random_crop",
                                        "critic_inputs", *TINY, "--num-seeds", "1", "--set", *TINY_SET,
                                        "updates_per_step=0.5", "agent.encoder=code"], image=True)
    m = res["methods"]
    assert list(m) == ["dmfd", "crop_on", "crop_off", "critic_image", "critic_state", "critic_image_state"]
    check_shapes(res, seeds=1)
    assert m["crop_on"]["same_run_as"] == "dmfd" and m["critic_image_state"]["same_run_as"] == "dmfd"
    assert m["crop_off"]["config"]["crop_pad"] == 0 and m["critic_state"]["config"]["agent"]["critic_inputs"] == "state"
    for name in ("crop_off", "critic_image", "critic_state"):  # the knob changed what the critic was trained on
        assert m[name]["train_metrics"]["critic_loss"] != m["dmfd"]["train_metrics"]["critic_loss"], name


def test_cli_bad_method_is_one_error_line(capsys):
    sweep_cli = load_script("sweep")
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(["--env", "probe", "--methods", "dmfd,nope"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "unknown method 'nope'" in err and "awac" in err


def test_notebook_runs_top_to_bottom_and_matches_the_cli(state_sweep, cache_dir, tmp_path, monkeypatch):
    """The notebook with a tiny probe budget (same settings and seed as the CLI run): it trains, plots,
    writes a GIF and prints the table, and its p_hat values equal the CLI's bit for bit."""
    import nbclient  # the dev extra (pyproject.toml)
    import nbformat

    _, cli = state_sweep
    out = tmp_path / "nb"
    params = dict(env="probe", obs_mode="state", methods=["dmfd", "awac"], num_seeds=2, budget="cpu",
                  total_env_steps=8, eval_every=4, eval_episodes=3, final_eval_episodes=3, demo_scale=1.0,
                  overrides=[*TINY_SET, "updates_per_step=0.5"], seed=3, horizon=2, out_dir=str(out))
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    for k, v in sub_env(cache_dir).items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("DMFD_SWEEP_PARAMS", json.dumps(params))
    nb = nbformat.read(os.path.join(ROOT, "experiments", "sweep.ipynb"), as_version=4)
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    tables = [o["data"]["text/markdown"] for o in outputs if "text/markdown" in o.get("data", {})]
    assert len(tables) == 1 and "| probe, state | DMfD | 8 | 2 × 3 |" in tables[0] and "| AWAC |" in tables[0]
    images = [k for o in outputs for k in o.get("data", {}) if k.startswith("image/")]
    assert images == ["image/png", "image/gif"]  # the learning curves, the rollout
    assert (out / "learning_curves.png").stat().st_size > 0 and (out / "rollout_dmfd.gif").stat().st_size > 0
    nb_res = json.loads((out / "results.json").read_text())
    for name in ("dmfd", "awac"):
        assert nb_res["methods"][name]["final"] == cli["methods"][name]["final"], name
        assert nb_res["methods"][name]["curve"] == cli["methods"][name]["curve"], name


def test_cli_sweep_resumes_from_its_checkpoints(tmp_path, cache_dir):
    """A sweep cut short (here: run to 4 of 8 env steps) and run again with the full length resumes from
    its checkpoints and curve: the same curve and final evaluation as one uninterrupted run; run a third
    time it trains nothing and reports the same again."""
    args = ["--env", "probe", "--methods", "dmfd", "--seed", "5", "--num-seeds", "2", "--budget", "cpu",
            "--horizon", "2", "--eval-every", "4", "--eval-episodes", "3", "--final-eval-episodes", "3",
            "--set", *TINY_SET, "updates_per_step=0.5"]
    whole = run_cli(tmp_path / "whole", cache_dir, [*args, "--total-env-steps", "8"])["methods"]["dmfd"]
    cut = run_cli(tmp_path / "cut", cache_dir, [*args, "--total-env-steps", "4"])["methods"]["dmfd"]
    assert [p["env_steps"] for p in cut["curve"]] == [4] and cut["curve"] == whole["curve"][:1]
    # mark the saved curve point: a resumed run reads it back instead of training those steps again
    curve_file = tmp_path / "cut" / "dmfd" / "curve.json"
    saved = json.loads(curve_file.read_text())
    sentinel = [[9.0, 9.0, 9.0], [9.0, 9.0, 9.0]]
    saved["curve"][0]["phat"] = sentinel
    curve_file.write_text(json.dumps(saved))
    resumed = run_cli(tmp_path / "cut", cache_dir, [*args, "--total-env-steps", "8"])["methods"]["dmfd"]
    again = run_cli(tmp_path / "cut", cache_dir, [*args, "--total-env-steps", "8"])["methods"]["dmfd"]
    for r in (resumed, again):
        assert r["curve"][0]["phat"] == sentinel
        assert r["curve"][1:] == whole["curve"][1:] and r["final"] == whole["final"]
    # other settings into the same folder: one error line, the checkpoints left alone
    cmd = [sys.executable, os.path.join(ROOT, "experiments", "sweep.py"), *args, "agent.gamma=0.5",  # (in --set)
           "--total-env-steps", "8", "--out", str(tmp_path / "cut")]
    p = subprocess.run(cmd, cwd=ROOT, env=sub_env(cache_dir), capture_output=True, text=True, timeout=600)
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2 and len(lines) == 1 and "another --out" in lines[0], p.stderr[-2000:]
    assert json.loads(curve_file.read_text())["curve"][0]["phat"] == sentinel
