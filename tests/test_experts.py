"""The Python API for experts and datasets (dmfd_jax.experts) and the console commands
(dmfd_jax.cli, pyproject's [project.scripts]): a dataset from rollout, saved, loaded with its
checks, bitwise reproducible; the commands run the experiments/ scripts with their arguments."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

from dmfd_jax import cli, experts

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("banks")


def rope(cache, **kw):
    kw.setdefault("batch", 2)
    return experts.rollout("straighten_rope", kw.pop("episodes", 3), horizon=6, bank_size=4, cache_dir=cache, **kw)


def test_rollout_save_load(cache, tmp_path):
    data = rope(cache, seed=1)
    a = data.arrays
    assert data.episodes == 3 and data.horizon == 6  # 3 episodes in batches of 2: the last batch is cut
    assert a["obs"].shape == (3, 7, 36) and a["actions"].shape == (3, 6, 8) and a["actions"].dtype == np.float32
    assert np.abs(a["actions"]).max() <= 1.0 and a["truncated"][:, -1].all() and not a["truncated"][:, :-1].any()
    t = data.transitions()
    assert t["obs"].shape == (18, 36) and t["action"].shape == (18, 8)
    np.testing.assert_array_equal(t["next_obs"][0], a["obs"][0, 1])
    # the rope expert straightens the rope: p_hat rises over the episode
    assert (data.final_normalized_performance > a["normalized_perf"][:, 0]).all()
    npz, man = experts.save(data, tmp_path / "rope")
    back = experts.load(tmp_path / "rope")
    assert back.meta["env"] == "straighten_rope" and back.meta["episodes"] == 3
    for k, v in a.items():
        np.testing.assert_array_equal(back.arrays[k], v)
    with np.load(npz, allow_pickle=False) as z:  # plain NumPy reads it too
        np.testing.assert_array_equal(z["actions"], a["actions"])
    npz.write_bytes(npz.read_bytes()[:-100])
    with pytest.raises(experts.DatasetError, match="truncated"):
        experts.load(tmp_path / "rope")


def test_rollout_is_reproducible(cache):
    a, b, c = rope(cache, seed=4), rope(cache, seed=4), rope(cache, seed=5)
    for k in a.arrays:
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k])
    assert not np.array_equal(a.arrays["obs"][:, 0], c.arrays["obs"][:, 0]), "seeds 4 and 5 drew the same states"


def test_rollout_bad_input(cache):
    for kw, match in (({"episodes": 0}, "episodes"), ({"seed": -1}, "seed"), ({"seed": "0"}, "seed"),
                      ({"batch": 0}, "batch"), ({"obs_mode": "pixels"}, "obs_mode")):
        with pytest.raises(ValueError, match=match):
            rope(cache, **kw)
    with pytest.raises(ValueError, match="unknown environment"):
        experts.rollout("rope", 1)


def test_console_scripts_exist():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == {"dmfd-train", "dmfd-eval", "dmfd-experts", "dmfd-bench"}
    for target in scripts.values():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), target
    for what in cli.BENCHES:
        assert (cli.experiments_dir() / f"bench_{what}.py").is_file(), what


def test_experts_command_writes_a_dataset(cache, tmp_path, monkeypatch):
    monkeypatch.setenv("DMFD_CACHE", str(cache))
    out = tmp_path / "d"
    cli.experts(["--env", "straighten_rope", "--episodes", "2", "--horizon", "4", "--bank-size", "4",
                 "--out", str(out)])
    data = experts.load(out)
    assert data.episodes == 2 and data.horizon == 4


def test_bench_command_bad_input(capsys):
    with pytest.raises(SystemExit, match="unknown benchmark 'nope'"):
        cli.bench(["nope"])
    with pytest.raises(SystemExit) as err:
        cli.bench([])
    assert err.value.code == 2 and "usage: dmfd-bench" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        cli.train(["--env", "straighten_rope", "--algo", "nope"])
    assert err.value.code == 2
