"""Demonstration datasets: generation contents, save/load round trip, and clear errors for
mismatched, truncated or corrupted files; the experts CLI end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from dmfd_jax import env as dmfd_env
from dmfd_jax.data import demos
from dmfd_jax.data.demos import DatasetError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("banks")


@pytest.fixture(scope="module")
def rope(cache):
    env, params = dmfd_env.make("straighten_rope", num_envs=2, horizon=5, bank_size=4, cache_dir=cache)
    return env, params, demos.generate(env, params, jax.random.key(0), 3)  # 2 batches, trimmed to 3


def test_dataset_contents(rope):
    env, _, data = rope
    a = data.arrays
    assert data.episodes == 3 and data.horizon == 5
    assert a["obs"].shape == (3, 6, 36) and a["actions"].shape == (3, 5, 8) and a["rewards"].shape == (3, 5)
    assert a["particle_q"].shape == (3, 5, 41, 3) and a["held"].dtype == np.int32 and a["inv_mass"].shape == (3, 41)
    assert "images" not in a
    np.testing.assert_array_equal(a["truncated"][:, -1], True)
    np.testing.assert_array_equal(a["truncated"][:, :-1], False)
    assert not a["terminated"].any()
    np.testing.assert_allclose(a["rewards"], 50 * a["performance"], rtol=1e-6)
    # obs[t] is the state the action was taken in: it matches the stored simulator state
    np.testing.assert_allclose(a["obs"][:, :, :3][:, :5], a["particle_q"][:, :, 0], rtol=1e-6)
    tr = data.transitions()
    assert tr["obs"].shape == (15, 36) and tr["next_obs"].shape == (15, 36) and tr["done"].sum() == 3
    np.testing.assert_array_equal(tr["next_obs"][0], a["obs"][0, 1])
    assert data.meta["normalized_performance"]["mean"] == pytest.approx(a["normalized_perf"][:, -1].mean())


def test_round_trip(rope, tmp_path):
    env, _, data = rope
    npz, man = demos.save(data, tmp_path / "rope")
    assert npz.name == "rope.npz" and man.name == "rope.json"
    m = json.loads(man.read_text())
    for k in ("env_hash", "episodes", "horizon", "format_version", "arrays"):
        assert k in m
    assert m["arrays"]["particle_q"]["shape"] == [3, 5, 41, 3] and len(m["arrays"]["actions"]["sha256"]) == 64
    back = demos.load(tmp_path / "rope", env=env)
    assert set(back.arrays) == set(data.arrays)
    for k, v in data.arrays.items():
        np.testing.assert_array_equal(back.arrays[k], v, err_msg=k)
    assert back.meta["env_hash"] == data.meta["env_hash"]


def test_mismatched_env_is_refused(rope, cache, tmp_path):
    env, _, data = rope
    demos.save(data, tmp_path / "rope")
    other, _ = dmfd_env.make("straighten_rope", num_envs=2, horizon=6, bank_size=4, cache_dir=cache)
    with pytest.raises(DatasetError, match=r"made for env 'straighten_rope' \(horizon 5.*not for this env .*horizon 6"):
        demos.load(tmp_path / "rope", env=other)
    image_env, _ = dmfd_env.make("straighten_rope", num_envs=2, horizon=5, bank_size=4, cache_dir=cache,
                                 obs_mode="image")
    with pytest.raises(DatasetError, match="has no images"):
        demos.load(tmp_path / "rope", env=image_env)


def test_truncated_and_corrupted_files(rope, tmp_path):
    _, _, data = rope
    npz, man = demos.save(data, tmp_path / "rope")
    raw = npz.read_bytes()
    npz.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match="truncated"):
        demos.load(tmp_path / "rope")
    # same size, one byte flipped inside an array
    bad = bytearray(raw)
    bad[len(raw) // 2] ^= 0xFF
    npz.write_bytes(bytes(bad))
    with pytest.raises(DatasetError, match="corrupted"):
        demos.load(tmp_path / "rope")
    npz.write_bytes(raw)
    demos.load(tmp_path / "rope")  # intact again
    man.write_text(man.read_text()[:50])
    with pytest.raises(DatasetError, match="corrupted manifest"):
        demos.load(tmp_path / "rope")
    man.unlink()
    with pytest.raises(DatasetError, match="manifest not found"):
        demos.load(tmp_path / "rope")


def test_image_dataset(cache):
    env, params = dmfd_env.make("straighten_rope", num_envs=2, horizon=3, bank_size=4, cache_dir=cache,
                                obs_mode="image")
    data = demos.generate(env, params, jax.random.key(0), 2)
    assert data.arrays["images"].shape == (2, 4, 32, 32, 3) and data.arrays["images"].dtype == np.uint8
    tr = data.transitions()
    assert tr["image"].shape == (6, 32, 32, 3)
    np.testing.assert_array_equal(tr["next_image"][0], data.arrays["images"][0, 1])


def test_experts_cli_writes_dataset(tmp_path, cache):
    out = tmp_path / "cli"
    env = {**os.environ, "DMFD_CACHE": str(cache), "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "experts.py"), "--env", "straighten_rope",
                        "--episodes", "2", "--horizon", "4", "--bank-size", "4", "--out", str(out),
                        "--noise", "0.1", "--noise-holding"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "p_hat(H): mean" in r.stdout
    data = demos.load(out)
    assert data.episodes == 2 and data.horizon == 4
    # the noise settings reach the generator, and its manifest says so (what gpu_learn.sh's NOISE_HOLDING relies on)
    assert data.meta["noise"] == 0.1 and data.meta["noise_holding"] is True


def test_dart_noise_moves_only_the_pickers(rope):
    env, params, clean = rope
    noisy = demos.generate(env, params, jax.random.key(0), 3, noise=0.5)
    a, b = clean.arrays["actions"], noisy.arrays["actions"]
    # the first env of each batch keeps sigma 0: its episode is the clean expert's, bit for bit
    np.testing.assert_array_equal(a[0], b[0])
    pick = np.arange(env.action_dim) % 4 == 3
    assert not np.allclose(a[1][..., ~pick], b[1][..., ~pick])  # the moves of env 1 got noise
    assert set(np.unique(b[..., pick])) <= {-1.0, 1.0}  # the grasp flags did not
    assert np.all(np.abs(b) <= 1.0)
    assert noisy.meta["noise"] == 0.5
    # the stored action is the executed one: replaying it reproduces the noisy episode's observations
    batch_key = jax.random.split(jax.random.key(0), 2)[0]  # generate's key of the first batch of envs
    state, ts = env.reset(jax.random.split(batch_key)[0], params)
    for t in range(env.horizon):
        np.testing.assert_allclose(np.asarray(ts.obs.state)[:2], noisy.arrays["obs"][:2, t], atol=1e-5)
        state, ts = env.step(jax.random.key(t), state, b[:2, t], params)
    with pytest.raises(ValueError, match="noise"):
        demos.generate(env, params, jax.random.key(0), 1, noise=-0.1)


def test_dart_noise_only_while_holding(cache):
    env, params = dmfd_env.make("straighten_rope", num_envs=2, horizon=8, bank_size=4, cache_dir=cache)
    clean = demos.generate(env, params, jax.random.key(0), 3)
    held = demos.generate(env, params, jax.random.key(0), 3, noise=0.5, noise_holding=True)
    a, b = clean.arrays["actions"], held.arrays["actions"]
    assert held.meta["noise_holding"] is True
    assert clean.meta["expert_plan"] is None  # the rope's expert has no plan dataclass
    # until a picker first holds a particle the episode is the clean expert's (same key, no noise yet)
    free = ~(held.arrays["held"] >= 0).any(-1)                     # [J, T]: no picker holds anything
    first = np.argmin(free, axis=1)                                # the step of the first grasp
    assert (first > 0).all() and not free[:, -1].any()
    for j in range(3):
        np.testing.assert_array_equal(a[j, :first[j]], b[j, :first[j]])
    # afterwards the moves of a holding picker of env 1 (sigma 0.5) got noise, the grasp flags none
    pick = np.arange(env.action_dim) % 4 == 3
    assert not np.allclose(a[1, first[1]:][..., ~pick], b[1, first[1]:][..., ~pick])
    assert set(np.unique(b[..., pick])) <= {-1.0, 1.0}


def test_demo_batch_generates_the_demos_that_many_envs_at_a_time():
    """get_demos with demo_batch != num_envs: the set demos.generate makes on a demo_batch-wide env from the
    same key (the DART noise spread over that batch), not the training env's batches."""
    import dataclasses

    from dmfd_jax.training.config import TrainConfig, resolve_config
    from dmfd_jax.training.inputs import get_demos, make_env, transitions_from_dataset

    c = resolve_config(TrainConfig(env="straighten_rope", budget="cpu", num_envs=2, chunk_env_steps=2,
                                   demo_episodes=4, demo_batch=4, demo_noise=0.2, demo_noise_holding=False,
                                   reward_norm=False, horizon=6))
    env, params = make_env(c.env, c.num_envs, c.obs_mode, c.horizon)
    got, _ = get_demos(c, env, params, key=jax.random.PRNGKey(5))
    wide, wide_params = make_env(c.env, 4, c.obs_mode, c.horizon)
    want = transitions_from_dataset(demos.generate(wide, wide_params, jax.random.PRNGKey(5), 4, noise=0.2))
    np.testing.assert_array_equal(np.asarray(got.action), np.asarray(want.action))
    narrow, _ = get_demos(dataclasses.replace(c, demo_batch=2), env, params, key=jax.random.PRNGKey(5))
    assert np.asarray(narrow.action).shape == np.asarray(got.action).shape
    assert not np.array_equal(np.asarray(narrow.action), np.asarray(got.action))  # the batch shapes the set
    capped, _ = get_demos(dataclasses.replace(c, demo_batch=8), env, params, key=jax.random.PRNGKey(5))
    np.testing.assert_array_equal(np.asarray(capped.action), np.asarray(got.action))  # no wider than the episodes
