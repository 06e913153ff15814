"""Bad inputs end with one line naming the argument (issue 16, points 1 and 5): demo datasets whose
arrays do not belong together, and the messages of the CLI, the spec loader and the env."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmfd_jax import env as dmfd_env
from dmfd_jax.data import demos
from dmfd_jax.data.demos import DatasetError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rope(tmp_path_factory):
    cache = tmp_path_factory.mktemp("banks")
    env, params = dmfd_env.make("straighten_rope", num_envs=2, horizon=5, bank_size=4, cache_dir=cache)
    return env, params, demos.generate(env, params, jax.random.key(0), 3)


def _rewrite(data: demos.Dataset, path: Path, **arrays) -> Path:
    """Save ``data`` with some arrays replaced, its manifest rewritten to match (shapes, sha256, size)."""
    edited = demos.Dataset(arrays={**data.arrays, **arrays}, meta=data.meta)
    npz, _ = demos.save(edited, path)
    return npz


def test_arrays_of_different_lengths_are_refused(rope, tmp_path):
    env, _, data = rope
    npz = _rewrite(data, tmp_path / "short", actions=data.arrays["actions"][:2])
    with pytest.raises(DatasetError, match=r"short.npz: array actions has leading shape \(2, 5\), expected \(3, 5\)"):
        demos.load(npz, env=env)
    npz = _rewrite(data, tmp_path / "late", rewards=data.arrays["rewards"][:, :4])
    with pytest.raises(DatasetError, match="late.npz: array rewards has leading shape"):
        demos.load(npz, env=env)


@pytest.mark.parametrize("name,value,msg", [
    ("actions", lambda a: a * 3.0, "array actions has values up to .* actions must be in \\[-1, 1\\]"),
    ("obs", lambda a: np.where(np.arange(a.shape[-1]) == 0, np.nan, a).astype(np.float32),
     "array obs holds 18 non-finite values"),
    ("actions", lambda a: a.astype(np.float64), "array actions is float64, expected float32"),
])
def test_bad_values_and_dtypes_are_refused(rope, tmp_path, name, value, msg):
    env, _, data = rope
    npz = _rewrite(data, tmp_path / "bad", **{name: value(data.arrays[name])})
    with pytest.raises(DatasetError, match=msg):
        demos.load(npz, env=env)


def _train_cli(tmp_path, *args) -> tuple[subprocess.CompletedProcess, Path]:
    run = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "experiments" / "train.py"), "--run-dir", str(run), "--no-progress",
           "--no-tensorboard", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300), run


def test_cli_refuses_a_bad_dataset_before_creating_the_run_folder(rope, tmp_path):
    env, _, data = rope
    npz = _rewrite(data, tmp_path / "short", rewards=data.arrays["rewards"][:2])
    from helpers import load_script

    main = load_script("train").main

    from dmfd_jax.training.config import TrainConfig

    run = tmp_path / "run"
    cfg = TrainConfig(env="straighten_rope", horizon=5, demos_path=str(npz), run_dir=str(run), num_envs=2,
                      chunk_env_steps=2, total_env_steps=2, progress=False, tensorboard=False)
    with pytest.raises(SystemExit) as err:
        main(cfg)
    assert err.value.code == 2
    assert not run.exists()


def test_probe_dataset_of_different_lengths(tmp_path):
    from dmfd_jax.tasks.probe import collect_demos, dataset, make_probe

    env, params = make_probe(4, "state")
    data = dataset(env, jax.device_get(collect_demos(env, params, jax.random.PRNGKey(0), 4)))
    data.arrays["rewards"] = data.arrays["rewards"][:, :-3]  # a consistent manifest, arrays that do not fit
    npz, _ = demos.save(data, tmp_path / "probe_demos")
    res, run = _train_cli(tmp_path, "--env", "probe", "--demos-path", str(npz), "--total-env-steps", "8",
                          "--num-envs", "4", "--chunk-env-steps", "4")
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [x for x in res.stderr.strip().splitlines() if x.strip()]
    assert lines[-1].startswith("error: ") and "probe_demos.npz: array rewards has leading shape" in lines[-1], \
        res.stderr[-2000:]
    assert not run.exists()


def test_probe_dataset_round_trip_and_env_check(tmp_path):
    from dmfd_jax.tasks.probe import collect_demos, dataset, make_probe
    from dmfd_jax.training.config import TrainConfig, resolve_config
    from dmfd_jax.training.inputs import get_demos

    env, params = make_probe(4, "state")
    d = jax.device_get(collect_demos(env, params, jax.random.PRNGKey(0), 8))
    npz, _ = demos.save(dataset(env, d), tmp_path / "probe_demos")
    c = resolve_config(TrainConfig(env="probe", num_envs=4, demos_path=str(npz), demo_episodes=8))
    back, bank = get_demos(c, env, params)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(d), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert bank.rsi_x.shape == (8 * env.horizon, env.dim)
    other, _ = make_probe(4, "state", horizon=env.horizon + 1)
    with pytest.raises(DatasetError, match="not for this ProbeEnv"):
        demos.load(npz, env=other)


# -- point 5: messages ------------------------------------------------------------------------------
def test_num_seeds_zero_names_the_argument():
    from dmfd_jax.training.config import TrainConfig, resolve_config

    with pytest.raises(ValueError, match="num_seeds must be > 0, got 0"):
        resolve_config(TrainConfig(env="probe", num_seeds=0))


def test_probe_horizon_zero_names_the_argument():
    from dmfd_jax.training.inputs import make_env

    with pytest.raises(ValueError, match="horizon must be >= 1, got 0"):
        make_env("probe", 2, "state", horizon=0)


def _run(code: str, env: dict) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **env})


def test_missing_spec_directory_is_one_line(tmp_path):
    missing = tmp_path / "no_such_dir"
    res = subprocess.run([sys.executable, str(ROOT / "experiments" / "train.py"), "--env", "cloth_fold",
                          "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=300,
                         env={**__import__("os").environ, "DMFD_ENVS": str(missing)})
    assert res.returncode == 2, res.stderr[-2000:]
    assert "Traceback" not in res.stderr, res.stderr[-2000:]
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("error: DMFD_ENVS") and str(missing) in last and "not found" in last, last


def test_a_broken_spec_breaks_only_its_own_env(tmp_path):
    import shutil

    specs = tmp_path / "envs"
    shutil.copytree(ROOT / "envs", specs)
    text = (specs / "cloth_fold.toml").read_text()
    assert "reward_scale" in text
    (specs / "cloth_fold.toml").write_text(text.replace("reward_scale", "reward_scal", 1))
    code = ("from dmfd_jax import env, tasks\n"
            "print('registered', sorted(env.registered()))\n"
            "print('spec', tasks.get_spec('straighten_rope').name)\n"
            "try:\n    env.make('cloth_fold')\nexcept ValueError as e:\n    print('error', e)\n")
    res = _run(code, {"DMFD_ENVS": str(specs)})
    assert res.returncode == 0, res.stderr[-2000:]
    out = res.stdout.splitlines()
    assert "'straighten_rope'" in out[0] and "'cloth_fold_diag'" in out[0], out
    assert out[1] == "spec straighten_rope"
    assert out[2].startswith("error ") and "cloth_fold.toml: reward_scal: unknown field" in out[2], out
    assert len(out) == 3


def test_python_list_action(rope):
    env, params, _ = rope
    state, _ = env.reset(jax.random.key(0), params)
    action = [[0.5, 0.0, -0.5, 1.0, 0.1, 0.2, 0.3, -1.0]] * env.num_envs
    s_list, ts_list = env.step(jax.random.key(1), state, action, params)
    s_arr, ts_arr = env.step(jax.random.key(1), state, jnp.asarray(action, jnp.float32), params)
    np.testing.assert_array_equal(np.asarray(s_list.sim.particle_q), np.asarray(s_arr.sim.particle_q))
    with pytest.raises(ValueError, match=r"action must have shape \(E=2, 8\), got \(2, 3\)"):
        env.step(jax.random.key(1), state, [[0.0, 0.0, 0.0]] * 2, params)


def test_inf_actions_clip_and_nan_is_zero():
    from dmfd_jax.sim import sanitize_action

    a = sanitize_action(np.array([np.inf, -np.inf, np.nan, 1e6, -1e6, 0.25], np.float32))
    np.testing.assert_array_equal(np.asarray(a), np.array([1.0, -1.0, 0.0, 1.0, -1.0, 0.25], np.float32))
