"""Resume (issue 16, point 4): the checkpoint and the config are checked before anything is written;
a corrupt last checkpoint names the older valid one and the ways out; a run killed with SIGKILL while
writing a checkpoint resumes from the last complete one, bitwise equal to an uninterrupted run."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--env", "probe", "--num-envs", "4", "--total-env-steps", "24", "--chunk-env-steps", "8",
        "--checkpoint-every", "8", "--eval-every", "0", "--eval-episodes", "2", "--demo-episodes", "4",
        "--buffer-capacity", "200", "--agent.hidden-dim", "8", "--agent.batch-size", "4", "--no-progress",
        "--no-tensorboard"]

# Runs experiments/train.py's main; dumps the final runner state's leaves; with KILL_AT set, SIGKILLs
# itself inside the checkpoint save of that step: after Orbax wrote the step, before its manifest.
SCRIPT = r'''
import os, signal, sys
import importlib.util
import jax, numpy as np, tyro
import dmfd_jax.training.loop as T
from dmfd_jax.training.config import TrainConfig
from dmfd_jax.training import checkpoint as C
kill_at = int(os.environ.get("KILL_AT", "-1"))
real_manifest = C.Checkpointer._write_manifest
def manifest(self, step):
    if step == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)
    real_manifest(self, step)
C.Checkpointer._write_manifest = manifest
real_train = T.train
def train(*a, **k):
    r = real_train(*a, **k)
    np.savez(sys.argv[2], *[np.asarray(x) for x in jax.tree.leaves(jax.device_get(r.runner))])
    return r
T.train = train
spec = importlib.util.spec_from_file_location("exp_train", os.path.join(sys.argv[1], "train.py"))
script = importlib.util.module_from_spec(spec)
spec.loader.exec_module(script)
main = script.main
main(tyro.cli(TrainConfig, args=sys.argv[3:]))
'''


def _run(tmp_path, run_dir, out, kill_at=None):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if kill_at is not None:
        env["KILL_AT"] = str(kill_at)
    script = tmp_path / "run_train.py"
    script.write_text(SCRIPT)
    cmd = [sys.executable, str(script), str(ROOT / "experiments"), str(out), *ARGS, "--run-dir", str(run_dir)]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes() if p.is_file() else b"")
            for p in sorted(folder.rglob("*"))}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("resume")
    res = _run(tmp, tmp / "a", tmp / "a.npz")
    assert res.returncode == 0, res.stderr[-3000:]
    return tmp


def test_sigkill_during_a_checkpoint_write_resumes_bitwise(uninterrupted, tmp_path):
    killed = _run(tmp_path, tmp_path / "b", tmp_path / "unused.npz", kill_at=16)
    assert killed.returncode == -9, killed.stderr[-3000:]
    ck = tmp_path / "b" / "checkpoints"
    assert (ck / "16").is_dir() and not (ck / "16" / "dmfd_manifest.json").exists()  # the kill hit mid-save
    res = _run(tmp_path, tmp_path / "b", tmp_path / "b.npz")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming from step 8" in res.stdout, res.stdout[-2000:]
    a, b = np.load(uninterrupted / "a.npz"), np.load(tmp_path / "b.npz")
    assert a.files == b.files and len(a.files) > 10
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_corrupt_last_checkpoint_changes_nothing_and_names_the_valid_one(uninterrupted, tmp_path, capsys):
    import shutil

    import tyro
    from helpers import load_script

    main = load_script("train").main

    from dmfd_jax.training.config import TrainConfig

    run = tmp_path / "a"
    shutil.copytree(uninterrupted / "a", run)
    ck = run / "checkpoints"
    assert sorted(os.listdir(ck)) == ["16", "24", "8"]
    victim = max((p for p in (ck / "24").rglob("*") if p.is_file() and p.name != "dmfd_manifest.json"),
                 key=lambda p: p.stat().st_size)
    with open(victim, "r+b") as f:
        f.truncate(victim.stat().st_size // 2)
    before = _snapshot(run)
    cfg = tyro.cli(TrainConfig, args=[*ARGS, "--run-dir", str(run), "--total-env-steps", "32"])
    with pytest.raises(SystemExit) as err:
        main(cfg)
    assert err.value.code == 2
    msg = capsys.readouterr().err.strip()
    assert "\n" not in msg and msg.startswith("error: checkpoint ") and "truncated or corrupted" in msg, msg
    assert "step 16 is valid" in msg and "--no-resume" in msg, msg
    assert _snapshot(run) == before  # config.json, learning_curve.png, tb/, checkpoints/: untouched

    # the way out it names: --no-resume starts afresh and keeps the old checkpoints aside
    main(dataclasses.replace(cfg, resume=False))
    assert sorted(os.listdir(run / "checkpoints.old1")) == ["16", "24", "8"]
    assert sorted(os.listdir(ck)) == ["16", "24", "32"]

    # another config: refused before anything is written, too
    cfg = tyro.cli(TrainConfig, args=[*ARGS, "--run-dir", str(uninterrupted / "a"), "--agent.hidden-dim", "16"])
    before = _snapshot(uninterrupted / "a")
    with pytest.raises(SystemExit):
        main(cfg)
    assert "hidden_dim" in capsys.readouterr().err
    assert _snapshot(uninterrupted / "a") == before


def test_a_run_saved_before_a_field_was_added_still_resumes(tmp_path):
    """A checkpoint whose config lacks fields added since (agent.encoder_channels, demo_batch: every run
    saved before them) is compared in this code's form, so it resumes; a real difference is still refused."""
    import hashlib
    import json

    from dmfd_jax.training.checkpoint import MANIFEST, CheckpointError
    from dmfd_jax.training.config import TrainConfig, config_to_dict, resolve_config
    from dmfd_jax.training.loop import check_resume

    c = resolve_config(TrainConfig(env="probe", budget="cpu", run_dir=str(tmp_path)))
    saved = config_to_dict(c)
    del saved["agent"]["encoder_channels"], saved["demo_batch"]
    root = tmp_path / "checkpoints" / "8"
    (root / "config").mkdir(parents=True)
    data = json.dumps(saved).encode()
    (root / "config" / "metadata").write_bytes(data)
    (root / MANIFEST).write_text(json.dumps({"files": {"config/metadata": {
        "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}}}))
    assert check_resume(c, str(tmp_path / "checkpoints")).step == 8
    wider = dataclasses.replace(c, agent=dataclasses.replace(c.agent, encoder_channels=16))
    with pytest.raises(CheckpointError, match="encoder_channels: saved 32, now 16"):
        check_resume(wider, str(tmp_path / "checkpoints"))
