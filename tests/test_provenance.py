"""Results files: a re-measured record replaces its old one by key, the others stay."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import load_script

from dmfd_jax import provenance
from dmfd_jax.provenance import merge_record

ROOT = Path(__file__).resolve().parents[1]


def test_merge_record_replaces_by_key_and_keeps_the_rest(tmp_path):
    path = tmp_path / "sub" / "results.json"
    merge_record(path, {"env": "b", "algo": "dmfd", "mean": 0.1}, ("env", "algo"))
    merge_record(path, {"env": "a", "algo": "dmfd", "mean": 0.2}, ("env", "algo"))
    rows = merge_record(path, {"env": "b", "algo": "dmfd", "mean": 0.3}, ("env", "algo"))
    assert rows == json.loads(path.read_text())
    assert [(r["env"], r["mean"]) for r in rows] == [("a", 0.2), ("b", 0.3)]
    rows = merge_record(path, {"env": "0", "algo": "awac", "mean": 0.4}, ("env", "algo"), sort=True)
    assert [r["env"] for r in rows] == ["0", "a", "b"]


def test_merge_record_refuses_a_file_that_is_not_a_list(tmp_path):
    path = tmp_path / "results.json"
    path.write_text('{"env": "a"}')
    with pytest.raises(ValueError, match="JSON list"):
        merge_record(path, {"env": "a"}, ("env",))
    assert path.read_text() == '{"env": "a"}'


def _gpu_run(files_at, evals, final=None):
    """A gpu_learn.sh files folder: config, eval curve, wall line, card; final_eval.json only when given."""
    run = files_at / "r"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"env": "cloth_fold_diag", "obs_mode": "image", "algo": "dmfd",
                                                 "num_seeds": 2, "total_env_steps": 30, "budget": "paper"}))
    (run / "eval.jsonl").write_text("".join(json.dumps(e) + "\n" for e in evals))
    (run / "train.jsonl").write_text("".join(json.dumps({"env_steps": e["env_steps"], "env_steps_per_s": 100.0 + i,
                                                        "adv_weight_ess": 0.5 + i, "not_a_diagnostic": 1.0})
                                             + "\n" for i, e in enumerate(evals)))
    (files_at / "r.wall.txt").write_text("wall_s 12 commit abc limit 540 args --x 1\n")
    (files_at / "gpu.txt").write_text("NVIDIA H200\n")
    if final is not None:
        (run / "final_eval.json").write_text(json.dumps(final))


def _ev(steps, a, b):
    return {"env_steps": steps, "eval_mean": (a + b) / 2, "eval_seed_means": [a, b], "eval_n": 2,
            "eval_phat": [[a], [b]]}


def test_collect_learn_keeps_a_run_its_limit_stopped_and_every_redone_step(tmp_path):
    mod = load_script("device/collect_learn")
    # call 1 killed after its first evaluation, before a checkpoint; call 2 started again and got one further
    _gpu_run(tmp_path, [_ev(10, 0.0, 0.2), _ev(10, 0.4, 0.6), _ev(20, 0.1, 0.3)])
    (tmp_path / "r.demos.json").write_text(json.dumps({"episodes": 7, "noise": 0.08, "generated_s": 3.5,
                                                       "expert_plan": {"zone": 0.03, "tol": 0.01}}))
    rec = mod.collect(tmp_path, "r", "a note")
    assert rec["demo_expert_zone"] == 0.03  # the manifest's expert plan
    assert rec["complete"] is False and rec["target_env_steps"] == 30 and rec["env_steps"] == 20
    assert rec["per_seed_final_p_hat"] == [0.1, 0.3] and rec["mean"] == 0.2 and rec["min"] == 0.1
    assert [c["eval_mean"] for c in rec["curve"]] == [0.5, 0.2]  # the redone step's last evaluation
    assert rec["superseded_evals"] == [{"env_steps": 10, "eval_mean": 0.1, "eval_seed_means": [0.0, 0.2]}]
    assert rec["episodes_per_seed"] == 1 and rec["device"] == "NVIDIA_H200" and rec["note"] == "a note"
    # the script's variables the run changed (config.json: 2 seeds, 30 steps) are in the command that reruns it
    assert rec["command"] == "COMMIT=abc LIMIT=540 NAME=r ENV=cloth_fold_diag OBS=image SEEDS=2 TOTAL=30 bash " \
                             "experiments/device/gpu_learn.sh --x 1" and rec["wall_s"] == 12.0
    assert (rec["demo_episodes"], rec["demo_noise"], rec["demo_generated_s"]) == (7, 0.08, 3.5)  # the manifest's
    assert rec["chunk_env_steps_per_s"] == [101.0, 102.0]  # one per step, the last logged
    assert rec["last_chunk_diagnostics"] == {"adv_weight_ess": 2.5}  # the last chunk's, the listed ones only
    assert rec["per_episode_p_hat"] == [[0.1], [0.3]]  # the last evaluation's episodes, for make_table.py
    assert "machine_lost" not in rec  # its LIMIT stopped it; the wall line is there


def test_collect_learn_records_a_run_whose_machine_was_taken_back_only_when_told(tmp_path):
    mod = load_script("device/collect_learn")
    _gpu_run(tmp_path, [_ev(10, 0.0, 0.2), _ev(20, 0.1, 0.9)])
    (tmp_path / "r.wall.txt").unlink()  # gpu_learn.sh writes it at its end, which a lost machine never reaches
    with pytest.raises(FileNotFoundError):  # an unexplained missing wall line is a broken folder, not a record
        mod.collect(tmp_path, "r")
    rec = mod.collect(tmp_path, "r", "lost", lost_run="def --x 1")
    assert rec["machine_lost"] is True and rec["wall_s"] is None and rec["commit"] == "def"
    assert rec["complete"] is False and rec["env_steps"] == 20 and rec["per_seed_final_p_hat"] == [0.1, 0.9]
    assert rec["command"].startswith("COMMIT=def NAME=r ") and rec["command"].endswith("gpu_learn.sh --x 1")


@pytest.mark.parametrize("lost", [[], [""], ["--baselines"]])
def test_collect_learn_cli_refuses_lost_without_a_commit(tmp_path, lost):
    # --lost must name the commit the run was started at: nothing, an empty string or the next flag is a
    # one-line error before any folder is read
    script = Path(__file__).resolve().parents[1] / "experiments" / "device" / "collect_learn.py"
    out = subprocess.run([sys.executable, str(script), str(tmp_path), "r", "--lost", *lost],
                         capture_output=True, text=True, check=False)
    assert out.returncode == 1 and out.stderr.strip() == (
        'error: --lost needs "COMMIT [ARGS]", the commit and arguments the run was started with')


def test_collect_learn_reads_a_complete_run_and_refuses_an_empty_one(tmp_path):
    mod = load_script("device/collect_learn")
    evals = [_ev(10, 0.0, 0.2), _ev(30, 0.5, 0.7)]
    final = {"env": "cloth_fold_diag", "obs_mode": "image", "algo": "dmfd", "num_seeds": 2, "env_steps": 30,
             "final_eval": evals[-1]}
    _gpu_run(tmp_path / "done", evals, final)
    rec = mod.collect(tmp_path / "done", "r")
    assert rec["complete"] is True and rec["mean"] == 0.6 and "superseded_evals" not in rec and "note" not in rec
    assert "grasps" not in rec  # no grasp report
    ep = lambda g, gap, held: {"first_grasp_step": [g], "least_reach_gap_flag_up_m": [gap],  # noqa: E731
                               "last_held_step": [g + held - 1 if g >= 0 else -1], "steps_held": [held]}
    summary = {"episodes": 2, "no_picker_held": 1}
    (tmp_path / "done" / "r" / "grasp_report.json").write_text(json.dumps(
        {"policy": [[ep(4, -0.005, 3)], [ep(-1, 0.008, 0)]], "policy_summary": summary, "expert": []}))
    rec = mod.collect(tmp_path / "done", "r")
    # a seed that grasped at step 4 and let go after 3 steps, and one that never grasped
    assert rec["grasps"] == {"first_grasp_step": [[[4]], [[-1]]], "least_reach_gap_flag_up_m": [[[-0.005]], [[0.008]]],
                             "last_held_step": [[[6]], [[-1]]], "steps_held": [[[3]], [[0]]], "summary": summary}
    # config.json without the fields: the paper budget's defaults
    assert rec["reward_norm"] is False and rec["demo_noise_holding"] is False
    assert rec["demo_expert_zone"] == 0.0  # no manifest: the zone's field is newer than any such run
    assert rec["demo_episodes"] is None  # no manifest and no count in config.json: unknown, not made up
    _gpu_run(tmp_path / "empty", [])
    with pytest.raises(ValueError, match="no evaluation"):
        mod.collect(tmp_path / "empty", "r")


def test_collect_learn_takes_the_chunk_speeds_from_train_csv_without_train_jsonl(tmp_path):
    # the device tool caps the files one call brings back: train.jsonl may stay behind, train.csv has the same rows
    mod = load_script("device/collect_learn")
    _gpu_run(tmp_path, [_ev(10, 0.0, 0.2), _ev(20, 0.1, 0.3)])
    (tmp_path / "r" / "train.jsonl").unlink()
    (tmp_path / "r" / "train.csv").write_text("env_steps,time,env_steps_per_s\n10,1.5,120.5\n20,2.5,130.25\n")
    assert mod.collect(tmp_path, "r")["chunk_env_steps_per_s"] == [120.5, 130.2]
    (tmp_path / "r" / "train.csv").unlink()
    assert "chunk_env_steps_per_s" not in mod.collect(tmp_path, "r")  # neither: no speeds, not made-up ones


def test_commit_prefers_dmfd_commit_over_the_checkout(monkeypatch):
    # the GPU machine's copy of the tree may carry a stale .git: the commit passed in must win
    from dmfd_jax import provenance

    monkeypatch.setenv("DMFD_COMMIT", "abc1234")
    assert provenance.commit() == "abc1234"
    monkeypatch.delenv("DMFD_COMMIT")
    assert provenance.commit() != "abc1234"


def test_bench_train_counts_and_times_one_update_and_stamps_its_record(tmp_path):
    # the trainer benchmark's record explains its speed (XLA's flops and bytes of one update, its time) and
    # says where it came from; a wider net must count more flops, so the count is the update's, not a constant
    mod = load_script("bench_train")
    recs = [mod.main(mod.BenchArgs(num_envs=10, chunk_env_steps=20, chunks=1, hidden_dim=h, batch_size=16,
                                   demo_episodes=2, buffer_capacity=1000, out_dir=str(tmp_path), tag="t"))
            for h in (16, 64)]
    for r in recs:
        assert r["update_flops"] > 0 and r["update_bytes"] > 0 and r["update_s_median"] > 0
        assert r["commit"] and r["command"].startswith("python ")
    assert recs[1]["update_flops"] > 2 * recs[0]["update_flops"]
    assert len(json.loads((tmp_path / "bench_train_t.json").read_text())) == 2  # one record per setting, both kept


def test_collect_learn_command_names_the_scripts_changed_variables_and_overrides():
    mod = load_script("device/collect_learn")
    cfg = {"demo_episodes": 8000, "demo_noise": 0.0, "num_seeds": 3, "total_env_steps": 60000,
           "chunk_env_steps": 20000, "env_overrides": ["object.resolution=120"]}
    assert mod.script_vars(cfg) == 'DEMOS=8000 NOISE=0 CHUNK=20000 SET="object.resolution=120"'
    assert mod.script_vars({"num_seeds": 3, "env_overrides": []}) == ""  # the script's defaults: nothing to add
    assert mod.script_vars({"demo_noise_holding": True}) == "NOISE_HOLDING=1"  # as gpu_learn.sh reads it
    assert mod.script_vars({"demo_noise_holding": False}) == ""


def test_collect_learn_keeps_runs_that_differ_by_encoder_dtype_or_reward_norm_as_two_records(tmp_path, monkeypatch):
    # --agent.encoder code (or --reward-norm True, or --agent.activation leaky_relu) on the same task and length is
    # another result, not a re-measurement of the paper's
    mod = load_script("device/collect_learn")
    monkeypatch.setattr(mod, "RESULTS", tmp_path / "learning_gpu.json")
    evals = [_ev(10, 0.0, 0.2)]
    recs = []
    tanh = {"activation": "tanh"}
    for i, (agent, rnorm) in enumerate((({"encoder": "paper", "compute_dtype": "float32", **tanh}, False),
                                        ({"encoder": "code", "compute_dtype": "float32", **tanh}, False),
                                        ({"encoder": "code", "compute_dtype": "bfloat16", **tanh}, False),
                                        ({"encoder": "code", "compute_dtype": "bfloat16", **tanh}, True),
                                        ({"encoder": "code", "compute_dtype": "bfloat16",
                                          "activation": "leaky_relu"}, True))):
        _gpu_run(tmp_path / str(i), evals)
        cfg_path = tmp_path / str(i) / "r" / "config.json"
        cfg_path.write_text(json.dumps({**json.loads(cfg_path.read_text()), "agent": agent, "reward_norm": rnorm}))
        recs.append(mod.collect(tmp_path / str(i), "r"))
        mod.merge(recs[-1])
    assert [(r["encoder"], r["compute_dtype"], r["reward_norm"], r["activation"]) for r in recs] == [
        ("paper", "float32", False, "tanh"), ("code", "float32", False, "tanh"), ("code", "bfloat16", False, "tanh"),
        ("code", "bfloat16", True, "tanh"), ("code", "bfloat16", True, "leaky_relu")]
    assert len(json.loads((tmp_path / "learning_gpu.json").read_text())) == 5
    mod.merge({**recs[1], "mean": 0.9})  # the same run measured again replaces its record only
    rows = json.loads((tmp_path / "learning_gpu.json").read_text())
    assert len(rows) == 5 and sorted(r["mean"] for r in rows) == [0.1, 0.1, 0.1, 0.1, 0.9]


def test_reference_convergence_pairs_folds_of_one_grid_only(tmp_path):
    # two study files, each with its reference fold at 120 (30 and 60 passes) and one at another grid; the
    # distances are the corners' Euclidean ones, and the grid-40 reference has no partner
    mod = load_script("reference_convergence")
    ref = {"reference": True, "measure": "fold", "solver": "pbd", "substeps": 4, "self_collision": True,
           "resolution": 120, "commit": "c"}
    a = [{**ref, "iterations": 30, "corners": [[0, 0, 0], [1, 0, 0]]},
         {**ref, "resolution": 40, "iterations": 10, "corners": [[5, 5, 5], [5, 5, 5]]},
         {"reference": False, "measure": "fold", "resolution": 40, "mean_corner_error_m": 0.01}]
    b = [{**ref, "iterations": 60, "corners": [[0, 3, 4], [1, 0, 0]]}]
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    rows = mod.pairs(mod.reference_folds([str(tmp_path / "a.json"), str(tmp_path / "b.json")]))
    assert len(rows) == 1
    r = rows[0]
    assert (r["resolution"], r["iterations_a"], r["iterations_b"]) == (120, 30, 60)
    assert r["corner_distances_m"] == [5.0, 0.0]
    assert r["mean_corner_distance_m"] == 2.5 and r["max_corner_distance_m"] == 5.0
    with pytest.raises(ValueError, match="JSON list"):
        (tmp_path / "c.json").write_text("{}")
        mod.reference_folds([str(tmp_path / "c.json")])


def test_pick_kernel_takes_the_shared_kernel_only_when_its_gpu_tests_passed_and_it_is_faster():
    mod = load_script("device/pick_kernel")

    def row(block, shared, speed, batch=1):
        return {"task": "cloth", "backend": "warp", "batch": batch, "substep_block": block,
                "substep_shared": shared, "env_steps_per_s": speed}

    ok = "2 passed, 3 deselected in 40.1s"
    rows = [row(0, False, 190.0), row(256, False, 59.0), row(256, True, 400.0), row(0, False, 9000.0, 1024)]
    assert mod.pick(rows, ok, 1.2)[0] == "shared"
    assert mod.pick(rows, "1 failed, 1 passed", 1.2)[0] == "passes"
    assert mod.pick(rows, "", 1.2)[0] == "passes"  # the tests ran out of time: no summary line
    assert mod.pick([row(0, False, 190.0), row(256, True, 200.0)], ok, 1.2)[0] == "passes"  # not faster enough
    assert mod.pick([row(0, False, 190.0)], ok, 1.2)[0] == "passes"  # the shared timing is missing


def _constraints() -> dict:
    """constraints.txt's pins, {name: version}."""
    from packaging.requirements import Requirement

    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", line
            pins[req.name] = spec.version
    return pins


def test_constraints_pin_every_numeric_package_within_the_pyproject_ranges():
    from packaging.requirements import Requirement

    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    pins = _constraints()
    assert set(pins) == set(provenance.NUMERIC_PACKAGES)
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    ranges = {Requirement(d).name: Requirement(d).specifier for d in deps}
    for name, version in pins.items():
        if name in ranges:  # jaxlib and ml_dtypes come with jax
            assert ranges[name].contains(version), f"{name}=={version} outside pyproject's {ranges[name]}"


def test_the_installed_numeric_packages_are_the_pinned_ones():
    # make setup installs with -c constraints.txt; the committed CPU results were measured with these versions
    if sys.version_info < (3, 11):
        pytest.skip("the pins apply from Python 3.11 (3.10 installs take pyproject's ranges)")
    installed, pinned = provenance.package_versions(), _constraints()
    differ = {k: (installed[k], v) for k, v in pinned.items() if installed[k] != v}
    assert not differ, f"installed != constraints.txt (run make setup): {differ}"


def test_trace_summary_counts_overlaps_once_and_reads_only_device_processes(tmp_path):
    ts = load_script("trace_summary")
    assert ts.busy_time([(0, 10), (5, 15), (20, 30)]) == 25  # the overlap [5, 10) once, the gap [15, 20) not
    assert ts.busy_time([(0, 10), (2, 3)]) == 10  # one event inside another
    events = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}},
              {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/host:CPU"}},
              {"ph": "X", "pid": 1, "ts": 0.0, "dur": 4e5, "name": "fusion_1"},
              {"ph": "X", "pid": 1, "ts": 6e5, "dur": 2e5, "name": "gemm"},
              {"ph": "X", "pid": 1, "ts": 7e5, "dur": 3e5, "name": "fusion_1"},
              {"ph": "X", "pid": 2, "ts": 0.0, "dur": 9e6, "name": "host work"}]
    path = tmp_path / "plugins" / "profile" / "run"
    path.mkdir(parents=True)
    with gzip.open(path / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": events}, f)
    s = ts.summarize(ts.load_events(str(tmp_path)))
    assert list(s) == ["/device:GPU:0"]  # the host's events are not the device's time
    gpu = s["/device:GPU:0"]
    assert gpu["events"] == 3 and gpu["span_s"] == pytest.approx(1.0) and gpu["busy_s"] == pytest.approx(0.8)
    assert gpu["sum_s"] == pytest.approx(0.9) and gpu["busy_fraction"] == pytest.approx(0.8)
    assert gpu["top"][0] == {"name": "fusion_1", "s": pytest.approx(0.7), "count": 2}
    with pytest.raises(FileNotFoundError, match="create_perfetto_trace"):
        ts.load_events(str(tmp_path / "plugins" / "missing"))


NCU_TEXT = """  solve_kernel_1fcc0366_cuda_kernel_forward (6400, 1, 1)x(256, 1, 1), Context 1, Stream 14, Device 0
    Issue Slots Busy               %        64.13
    Executed Instructions                           inst  112,785,408
    Registers Per Thread             register/thread              64
    # SMs                                         SM             132
    Threads                                   thread       1,638,400
    Theoretical Occupancy                     %           50
    Achieved Occupancy                        %        45.43
"""


def test_collect_pass_reads_benchmarks_comparisons_and_nsight(tmp_path):
    cp = load_script("device/collect_pass")
    fig = cp.ncu_figures(NCU_TEXT)
    assert fig["kernel"] == "solve_kernel" and fig["registers"] == 64 and fig["sms"] == 132
    assert fig["instructions_per_thread"] == round(32 * 112785408 / 1638400, 1)  # warp instructions x 32 / threads
    # a fused kernel's thread runs many particles and passes: no per-pass figure for it
    assert "instructions_per_thread" not in cp.ncu_figures(NCU_TEXT.replace("solve_kernel", "substeps_shared"))
    (tmp_path / "gpu.txt").write_text("NVIDIA H100 80GB HBM3, 580.178.04\n")
    for name, rate in (("old", 100.0), ("new", 150.0), ("fast", 160.0)):
        recs = [{"device": "NVIDIA_H100_80GB_HBM3", "batch": b, "env_steps_per_s": rate * b, "commit": "abc",
                 "command": "python experiments/bench_sim.py"} for b in (1, 1024)]
        (tmp_path / f"pass_{name}.json").write_text(json.dumps(recs))
    (tmp_path / "ncu_new.txt").write_text(NCU_TEXT)
    (tmp_path / "bitwise_new.txt").write_text("traj_old.npz vs traj_new.npz: bitwise equal (24 arrays)\n")
    (tmp_path / "bitwise_fast.txt").write_text("traj_old.npz vs traj_fast.npz: DIFFERENT (24 arrays)\n")
    out = tmp_path / "bench_pass.json"
    cp.main([str(tmp_path), "e7dec06", "old new fast:DMFD_WARP_FAST_MATH=1", "--out", str(out)])
    recs = json.loads(out.read_text())
    by = {(r["variant"], r["batch"]): r for r in recs}
    assert len(recs) == 6 and by[("old", 1)]["bitwise_equal"] is None
    assert by[("new", 1024)]["bitwise_equal"] is True and by[("new", 1024)]["ncu"]["registers"] == 64
    assert "ncu" not in by[("new", 1)]  # Nsight profiled the B = 1,024 pass
    assert by[("fast", 1)]["bitwise_equal"] is False
    assert by[("fast", 1)]["command"] == "DMFD_WARP_FAST_MATH=1 python experiments/bench_sim.py"
    with pytest.raises(SystemExit, match="no pass_"):  # a wrong folder leaves the results file alone
        cp.main([str(tmp_path), "e7dec06", "missing", "--out", str(out)])
    assert len(json.loads(out.read_text())) == 6


def test_trajectory_comparison_is_bitwise(tmp_path):
    tr = load_script("device/trajectories")
    a = {"x": np.arange(6, dtype=np.float32).reshape(2, 3), "held": np.asarray([0, -1], np.int32)}
    np.savez(tmp_path / "a.npz", **a)
    np.savez(tmp_path / "b.npz", **a)
    assert tr.compare(tmp_path / "a.npz", tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", x=np.nextafter(a["x"], np.float32(9)), held=a["held"])  # one ulp off
    assert not tr.compare(tmp_path / "a.npz", tmp_path / "c.npz")
    np.savez(tmp_path / "d.npz", x=a["x"])  # an array missing
    assert not tr.compare(tmp_path / "a.npz", tmp_path / "d.npz")
