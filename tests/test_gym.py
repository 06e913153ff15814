"""The Gymnasium adapters (dmfd_jax.gym): Gymnasium's env checker on the single env of every task,
the vector env against the functional env (same seed, same observations and rewards) and against
Gymnasium's own SyncVectorEnv (next-step autoreset), partial resets, rendering, and bad input.

Cloth tasks run at 8 x 8 particles and every bank holds at most 4 states, so all of this is quick
on the CPU."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode, SyncVectorEnv  # noqa: E402

from dmfd_jax import env as dmfd_env  # noqa: E402
from dmfd_jax import gym as dgym  # noqa: E402

SMALL = {"object.resolution": 8}
# The rope's reduced state has no clip, so its Box is unbounded and the checker says so.
EXPECTED_WARNINGS = ("minimum value is -infinity", "maximum value is infinity")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("banks")


def kwargs(name, cache, **kw):
    kw.setdefault("bank_size", 4)
    kw.setdefault("cache_dir", str(cache))
    if name != "straighten_rope":
        kw.setdefault("overrides", SMALL)
    return kw


def make_vec(name, num_envs, cache, **kw):
    return dgym.make_vec(name, num_envs, **kwargs(name, cache, **kw))


@pytest.mark.parametrize(("env_id", "obs_mode"), [
    ("dmfd_jax/StraightenRope-v0", "state"),
    ("dmfd_jax/ClothFold-v0", "state"),
    ("dmfd_jax/ClothFoldDiagonal-v0", "state"),
    ("dmfd_jax/ClothFoldDiagonalPinned-v0", "state"),
    ("dmfd_jax/StraightenRope-v0", "image"),
    ("dmfd_jax/ClothFoldDiagonal-v0", "dict"),
])
def test_check_env(env_id, obs_mode, cache):
    env = gymnasium.make(env_id, obs_mode=obs_mode, render_size=16, **kwargs(dgym.IDS[env_id], cache))
    assert isinstance(env.unwrapped, dgym.DmfdEnv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # through the spec it also remakes the env with render_mode="rgb_array"
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED_WARNINGS)]
    assert not unexpected, unexpected
    obs, info = env.reset(seed=0)
    assert set(info) == set(dgym.INFO_KEYS)
    if obs_mode == "image":
        assert obs.dtype == np.uint8 and obs.shape == env.observation_space.shape and obs.shape[-1] == 3
    env.close()


def test_vector_env_matches_functional_env(cache):
    """Same seed and actions: the vector env's outputs are the functional env's, bitwise, following
    the documented key schedule (reset, then step + reset_where on the envs due for an autoreset)."""
    e, h, seed = 3, 4, 7
    vec = make_vec("straighten_rope", e, cache, horizon=h)
    env, params = dmfd_env.make("straighten_rope", num_envs=e, horizon=h, **kwargs("straighten_rope", cache))
    obs, info = vec.reset(seed=seed)
    k_reset, key = jax.random.split(jax.random.PRNGKey(seed))
    state, ts = env.reset(k_reset, params)
    np.testing.assert_array_equal(obs, np.asarray(ts.obs.state))
    np.testing.assert_array_equal(info["performance"], np.asarray(ts.info["performance"]))
    rng = np.random.default_rng(0)
    autoreset = np.zeros(e, bool)
    for _ in range(3 * h):
        action = rng.uniform(-1, 1, (e, env.action_dim)).astype(np.float32)
        obs, reward, terminated, truncated, info = vec.step(action)
        k_step, k_auto, key = jax.random.split(key, 3)
        stepped, ts_step = env.step(k_step, state, jnp.asarray(action), params)
        forced = ts_step.replace(terminated=jnp.asarray(autoreset), truncated=jnp.zeros(e, bool))
        reset_state, ts_reset = env.reset_where(k_auto, stepped, forced, params)
        # envs due for an autoreset take the reset; the others keep their step
        want_obs = np.where(autoreset[:, None], np.asarray(ts_reset.obs.state), np.asarray(ts_step.obs.state))
        want_reward = np.where(autoreset, 0.0, np.asarray(ts_step.reward))
        want_trunc = np.where(autoreset, False, np.asarray(ts_step.truncated))
        np.testing.assert_array_equal(obs, want_obs)
        np.testing.assert_array_equal(reward, want_reward)
        np.testing.assert_array_equal(truncated, want_trunc)
        assert not terminated.any()
        np.testing.assert_array_equal(
            info["normalized_performance"],
            np.where(autoreset, np.asarray(ts_reset.info["normalized_performance"]),
                     np.asarray(ts_step.info["normalized_performance"])))
        state = reset_state
        autoreset = truncated | terminated
    assert obs.dtype == np.float32 and reward.dtype == np.float32 and truncated.dtype == np.bool_


def test_next_step_autoreset_matches_sync_vector_env(cache):
    """Gymnasium's own SyncVectorEnv over single envs is the reference for next-step autoreset. With
    one state in the bank every reset is the same state, so the two agree whatever their RNGs."""
    e, h = 2, 3
    kw = kwargs("straighten_rope", cache, horizon=h, bank_size=1)
    vec = dgym.make_vec("straighten_rope", e, **kw)
    ref = SyncVectorEnv([lambda: dgym.DmfdEnv("straighten_rope", **kw) for _ in range(e)])
    assert vec.metadata["autoreset_mode"] == ref.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    o1, i1 = vec.reset(seed=1)
    o2, i2 = ref.reset(seed=1)
    np.testing.assert_allclose(o1, o2, atol=1e-6)
    rng = np.random.default_rng(1)
    flags = []
    for t in range(2 * (h + 1) + 1):
        action = rng.uniform(-1, 1, (e, 8)).astype(np.float32)
        action[1, 3] = 1.0  # env 1 holds whatever it grasps: the two envs differ
        out1, out2 = vec.step(action), ref.step(action)
        for name, a, b in zip(("obs", "reward", "terminated", "truncated"), out1[:4], out2[:4], strict=True):
            np.testing.assert_allclose(a, b, atol=1e-5, err_msg=f"{name} at step {t}")
        for k in dgym.INFO_KEYS:
            np.testing.assert_allclose(out1[4][k], out2[4][k], atol=1e-5, err_msg=f"info {k} at step {t}")
            np.testing.assert_array_equal(out1[4][f"_{k}"], out2[4][f"_{k}"])
        flags.append((bool(out1[3][0]), float(out1[1][0])))
    # truncated at step h, the reset step after it has reward 0, then a new episode of h steps
    assert [f[0] for f in flags] == [False, False, True, False, False, False, True, False, False]
    assert flags[3][1] == 0.0 and flags[7][1] == 0.0 and flags[2][1] != 0.0


def test_autoreset_ignores_the_action(cache):
    """On the reset step the env's action is ignored: two runs that differ only there agree."""
    h = 2
    runs = []
    for reset_action in (-1.0, 1.0):
        vec = make_vec("cloth_fold", 2, cache, horizon=h)
        vec.reset(seed=3)
        out = [vec.step(np.full((2, 8), 0.5, np.float32)) for _ in range(h)]
        assert out[-1][3].all()
        out.append(vec.step(np.full((2, 8), reset_action, np.float32)))
        out.append(vec.step(np.full((2, 8), 0.5, np.float32)))
        runs.append(out)
    for a, b in zip(runs[0], runs[1], strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    assert (runs[0][h][1] == 0).all() and not runs[0][h][3].any()


def test_seeding(cache):
    vec = make_vec("straighten_rope", 3, cache)
    a = vec.reset(seed=5)[0]
    steps_a = [vec.step(np.zeros((3, 8), np.float32))[0] for _ in range(2)]
    b1 = vec.reset()[0]
    np.testing.assert_array_equal(vec.reset(seed=5)[0], a)
    for want in steps_a:
        np.testing.assert_array_equal(vec.step(np.zeros((3, 8), np.float32))[0], want)
    np.testing.assert_array_equal(vec.reset()[0], b1)  # reset() continues the seeded stream
    draws = {vec.reset(seed=s)[0].tobytes() for s in range(6)}
    assert len(draws) > 1, "different seeds never gave different initial states"
    # make_vec's seed seeds the first unseeded reset
    v1, v2 = make_vec("straighten_rope", 3, cache, seed=11), make_vec("straighten_rope", 3, cache, seed=11)
    first = v1.reset()[0]
    np.testing.assert_array_equal(first, v2.reset()[0])
    np.testing.assert_array_equal(first, make_vec("straighten_rope", 3, cache).reset(seed=11)[0])


def test_partial_reset(cache):
    vec = make_vec("straighten_rope", 3, cache, horizon=2)
    vec.reset(seed=0)
    obs = vec.step(np.full((3, 8), 0.3, np.float32))[0]
    obs, _, _, trunc, _ = vec.step(np.full((3, 8), 0.3, np.float32))
    assert trunc.all()
    mask = np.array([True, False, True])
    obs2, info = vec.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(obs2[1], obs[1])  # untouched env keeps its observation
    np.testing.assert_array_equal(info["_performance"], mask)
    # the reset envs are not autoreset again on the next step; env 1 still is (reward 0)
    _, reward, _, trunc, _ = vec.step(np.zeros((3, 8), np.float32))
    assert reward[1] == 0.0 and reward[0] != 0.0 and reward[2] != 0.0 and not trunc.any()
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.zeros(3, bool)})
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": [True, False, True]})
    with pytest.raises(ValueError, match="unknown keys"):
        vec.reset(options={"foo": 1})


def test_spaces_render_and_outputs(cache):
    vec = make_vec("cloth_fold_diag", 2, cache, obs_mode="dict", render_mode="rgb_array", render_size=24)
    obs, info = vec.reset(seed=0)
    assert obs in vec.observation_space
    assert obs["image"].dtype == np.uint8 and obs["image"].shape == (2, 32, 32, 3)
    assert vec.action_space.shape == (2, 4) and vec.single_action_space.low.min() == -1.0
    obs["state"][:] = 0.0  # NumPy out is writable and owned by the caller
    frames = vec.render()
    assert len(frames) == 2 and frames[0].shape == (24, 24, 3) and frames[0].dtype == np.uint8
    assert frames[0].std() > 0, "blank frame"
    jvec = make_vec("straighten_rope", 2, cache, output="jax")
    o, _ = jvec.reset(seed=0)
    assert isinstance(o, jax.Array)
    o, r, *_ = jvec.step(jnp.zeros((2, 8)))
    assert isinstance(r, jax.Array) and r.shape == (2,)
    via_gym = gymnasium.make_vec("dmfd_jax/StraightenRope-v0", num_envs=2, **kwargs("straighten_rope", cache))
    assert isinstance(via_gym.unwrapped, dgym.DmfdVectorEnv) and via_gym.num_envs == 2


def test_bad_input(cache):
    vec = make_vec("straighten_rope", 2, cache)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((2, 8), np.float32))
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(2, 8\)"):
        vec.step(np.zeros((2, 4), np.float32))
    with pytest.raises(ValueError, match="action must have shape"):
        vec.step(np.zeros(8, np.float32))
    with pytest.raises(TypeError, match="action must hold real numbers"):
        vec.step(np.zeros((2, 8), bool))
    with pytest.raises(TypeError, match="action must hold real numbers"):
        vec.step([["a"] * 8] * 2)
    with pytest.raises(TypeError, match="action must hold real numbers"):
        vec.step(np.zeros((2, 8), np.complex64))
    with pytest.raises(ValueError, match="action"):
        vec.step([[0.0] * 8, [0.0] * 7])  # ragged
    for seed in ("3", 1.5, True, -1, 2**64, [1, 2]):
        with pytest.raises((TypeError, ValueError), match="seed"):
            vec.reset(seed=seed)
    # NaN -> 0 and clipping are the simulator's sanitising; a list and an int array are accepted
    ref = make_vec("straighten_rope", 2, cache)
    ref.reset(seed=0)
    vec.reset(seed=0)
    nan = np.full((2, 8), np.nan, np.float32)
    nan[:, 3] = 1.0
    zeros = np.zeros((2, 8), np.float32)
    zeros[:, 3] = 1.0
    np.testing.assert_array_equal(vec.step(nan)[0], ref.step(zeros)[0])
    np.testing.assert_array_equal(vec.step(zeros.tolist())[0], ref.step(zeros.astype(np.int64))[0])
    np.testing.assert_array_equal(vec.step(np.full((2, 8), 7.0))[0], ref.step(np.ones((2, 8), np.float32))[0])
    assert np.isfinite(vec.step(np.full((2, 8), np.inf, np.float32))[0]).all()
    with pytest.raises(ValueError, match="obs_mode"):
        make_vec("straighten_rope", 2, cache, obs_mode="pixels")
    with pytest.raises(ValueError, match="num_envs"):
        make_vec("straighten_rope", 0, cache)
    with pytest.raises(ValueError, match="render_mode"):
        make_vec("straighten_rope", 2, cache, render_mode="human")
    with pytest.raises(ValueError, match="unknown environment"):
        dgym.make_vec("rope", 2)


def test_overrides_take_the_forms_train_config_takes(cache):
    # what make train SET=... takes (one "field=value" string, or a list / tuple of them as a saved config.json
    # gives them) builds the env the dict does, through the config's own parser; a malformed one is one ValueError
    kw = dict(bank_size=4, cache_dir=str(cache))
    for form in (SMALL, "object.resolution=8", ["object.resolution=8"], ("object.resolution = 8",)):
        vec = dgym.make_vec("dmfd_jax/ClothFoldDiagonal-v0", 1, overrides=form, **kw)
        assert (vec.functional_env[0].task.nx, vec.functional_env[0].task.ny) == (8, 8), form
    single = gymnasium.make("dmfd_jax/ClothFoldDiagonal-v0", overrides="object.resolution=8", **kw)
    assert single.unwrapped.functional_env[0].task.nx == 8
    assert dgym.spec_overrides("object.resolution=8") == dgym.spec_overrides(["object.resolution=8"]) == SMALL
    for bad, match in (("object.resolution", "dotted.field=value"), (["object.resolution=8", "object.resolution=9"],
                       "given twice"), ('description="open', "not a TOML value"), (8, "env overrides must be"),
                       ("object.resolutoin=8", "unknown field")):
        with pytest.raises(ValueError, match=match):
            dgym.make_vec("cloth_fold_diag", 1, overrides=bad, **kw)
        with pytest.raises(ValueError, match=match):
            dgym.DmfdEnv("cloth_fold_diag", overrides=bad, **kw)


def test_single_env_episode_end(cache):
    env = dgym.DmfdEnv("straighten_rope", horizon=2, **kwargs("straighten_rope", cache))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(8, np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(8,\)"):
        env.step(np.zeros((1, 8), np.float32))
    _, reward, terminated, truncated, info = env.step(np.zeros(8, np.float32))
    assert isinstance(reward, float) and truncated is False and terminated is False
    assert isinstance(info["normalized_performance"], float)
    assert env.step(np.zeros(8, np.float32))[3] is True
    with pytest.raises(RuntimeError, match="episode ended"):
        env.step(np.zeros(8, np.float32))
    env.reset()
    env.step(np.zeros(8, np.float32))


def test_torch_output(cache):
    """DLPack to PyTorch (skipped where torch is absent, as in CI): same values as NumPy out."""
    torch = pytest.importorskip("torch")
    tvec, nvec = (make_vec("straighten_rope", 2, cache, output=o) for o in ("torch", "numpy"))
    o_t, info_t = tvec.reset(seed=2)
    o_n, _ = nvec.reset(seed=2)
    assert isinstance(o_t, torch.Tensor) and isinstance(info_t["performance"], torch.Tensor)
    np.testing.assert_array_equal(o_t.cpu().numpy(), o_n)
    a = np.random.default_rng(0).uniform(-1, 1, (2, 8)).astype(np.float32)
    out_t, out_n = tvec.step(torch.from_numpy(a)), nvec.step(a)  # a CPU tensor, whatever the env's device
    for x, y in zip(out_t[:4], out_n[:4], strict=True):
        np.testing.assert_array_equal(x.cpu().numpy(), y)
