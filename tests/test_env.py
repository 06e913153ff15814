"""The env contract of the tasks: reset/step/reset_where, observations, reward scale, horizon and
truncation, RSI restores and the imitation reward, images, NaN safety, one compile per shape.

Cloth tasks run at 8 x 8 particles here (the mechanics do not depend on the resolution)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmfd_jax import env as dmfd_env
from dmfd_jax.data import demos
from dmfd_jax.env import TimeStep

SMALL = {"object.resolution": 8}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("banks")


def make(name, cache, num_envs=2, **kw):
    kw.setdefault("bank_size", 4)
    if name != "straighten_rope":
        kw.setdefault("overrides", SMALL)
    return dmfd_env.make(name, num_envs=num_envs, cache_dir=cache, **kw)


@pytest.fixture(scope="module")
def rope_demo(cache):
    """A 3-episode rope dataset with horizon 12 and the env it belongs to."""
    env, params = make("straighten_rope", cache, num_envs=3, horizon=12)
    return env, params, demos.generate(env, params, jax.random.key(0), 3)


@pytest.mark.parametrize("name, dim, act", [("straighten_rope", 36, 8), ("cloth_fold", 18, 8),
                                            ("cloth_fold_diag_pinned", 15, 4), ("cloth_fold_diag_unpinned", 15, 4)])
def test_reset_step_shapes_reward_scale(name, dim, act, cache):
    env, params = make(name, cache)
    assert (env.state_dim, env.action_dim, env.horizon) == (dim, act, 75)
    state, ts = env.reset(jax.random.key(0), params)
    assert isinstance(ts, TimeStep)
    assert ts.obs.state.shape == (2, dim) and ts.obs.state.dtype == jnp.float32 and ts.obs.image is None
    assert not bool(ts.done.any()) and np.all(np.asarray(ts.reward) == 0)
    state, ts = env.step(jax.random.key(1), state, jnp.zeros((2, act)), params)
    p = np.asarray(ts.info["performance"])
    np.testing.assert_allclose(np.asarray(ts.reward), 50.0 * p, rtol=1e-6)  # no IR outside RSI
    assert ts.terminated.dtype == jnp.bool_ and not bool(ts.terminated.any())
    assert set(ts.info) == {"performance", "normalized_performance", "imitation_reward", "is_rsi"}
    np.testing.assert_array_equal(np.asarray(state.t), [1, 1])
    if name != "straighten_rope":  # cloth p_hat is relative to the reset state
        np.testing.assert_allclose(np.asarray(ts.info["normalized_performance"]), 0.0, atol=0.02)


def test_bad_arguments(cache):
    with pytest.raises(ValueError, match="obs_mode must be one of"):
        make("straighten_rope", cache, obs_mode="pixels")
    env, params = make("straighten_rope", cache)
    state, _ = env.reset(jax.random.key(0), params)
    with pytest.raises(ValueError, match=r"action must have shape \(E=2, 8\)"):
        env.step(jax.random.key(0), state, jnp.zeros((2, 4)), params)
    with pytest.raises(ValueError, match="unknown environment 'rope'; valid names: "):
        dmfd_env.make("rope")


def test_horizon_truncation_and_reset_where(cache):
    env, params = make("straighten_rope", cache, num_envs=3, horizon=3)
    state, ts = env.reset(jax.random.key(0), params)
    step = lambda s, k: env.step(jax.random.key(k), s, jnp.full((3, 8), 0.3), params)
    for k in range(3):
        state, ts = step(state, k)
        assert bool(ts.truncated.all()) == (k == 2)
    # only the done envs are replaced; the others keep their state and timestep
    ts = ts.replace(truncated=jnp.asarray([True, False, True]))
    new, ts2 = env.reset_where(jax.random.key(5), state, ts, params)
    np.testing.assert_array_equal(np.asarray(new.t), [0, 3, 0])
    np.testing.assert_array_equal(np.asarray(new.sim.particle_q[1]), np.asarray(state.sim.particle_q[1]))
    np.testing.assert_array_equal(np.asarray(ts2.reward[1]), np.asarray(ts.reward[1]))
    assert float(ts2.reward[0]) == 0.0 and not bool(ts2.done[0]) and bool(ts2.done[1]) == bool(ts.done[1])
    bank_q = np.asarray(params.bank.sim.particle_q)
    assert any(np.array_equal(np.asarray(new.sim.particle_q[0]), b) for b in bank_q)
    # a horizon-100 env runs 100 steps
    env100, _ = make("straighten_rope", cache, horizon=100)
    assert env100.horizon == 100


def test_random_actions_give_no_nan(cache):
    for name in ("straighten_rope", "cloth_fold", "cloth_fold_diag_pinned"):
        env, params = make(name, cache)
        state, ts = env.reset(jax.random.key(0), params)
        key = jax.random.key(1)
        for i in range(4):
            a = 3.0 * jax.random.normal(jax.random.fold_in(key, i), (2, env.action_dim))  # beyond [-1, 1]
            a = a.at[0, 0].set(jnp.nan)
            state, ts = env.step(key, state, a, params)
        for x in (ts.obs.state, ts.reward, state.sim.particle_q, state.sim.particle_qd):
            assert np.all(np.isfinite(np.asarray(x))), name
        assert float(jnp.min(state.sim.particle_q[..., 1])) >= 0.0


def test_image_observation(cache):
    for name in ("straighten_rope", "cloth_fold_diag"):
        env, params = make(name, cache, obs_mode="image")
        assert env.rsi_prob == pytest.approx(0.3) and float(params.rsi_prob) == pytest.approx(0.3)
        state, ts = env.reset(jax.random.key(0), params)
        img = np.asarray(ts.obs.image)
        assert img.shape == (2, 32, 32, 3) and img.dtype == np.uint8
        assert img.std() > 5  # something is drawn
        assert ts.obs.state.shape == (2, env.state_dim)  # the critic's reduced state
        state, ts = env.step(jax.random.key(1), state, jnp.zeros((2, env.action_dim)), params)
        assert np.asarray(ts.obs.image).dtype == np.uint8
        # reset_where with nothing done keeps the images
        _, ts2 = env.reset_where(jax.random.key(2), state, ts, params)
        np.testing.assert_array_equal(np.asarray(ts2.obs.image), np.asarray(ts.obs.image))
    env, params = make("cloth_fold", cache)
    assert env.rsi_prob == pytest.approx(0.2)


def test_rsi_reset_reproduces_the_stored_state_exactly(rope_demo):
    env, params, data = rope_demo
    params = demos.with_demos(params, data, env=env)
    a = data.arrays
    held = a["held"]
    both = (held >= 0).all(-1)
    both[:, -1] = False
    j, k = np.argwhere(both)[3]  # a step where the expert holds both ends (not the last)
    state, ts = env.reset_to(jax.random.key(0), jnp.full((3,), j), jnp.full((3,), k), params)
    for name in ("particle_q", "particle_qd", "picker_q", "held"):
        np.testing.assert_array_equal(np.asarray(getattr(state.sim, name))[0], a[name][j, k], err_msg=name)
    np.testing.assert_array_equal(np.asarray(state.sim.inv_mass)[0], a["inv_mass"][j])
    np.testing.assert_array_equal(np.asarray(state.t), k)
    np.testing.assert_allclose(np.asarray(ts.obs.state)[0], a["obs"][j, k], rtol=1e-6)
    assert bool(ts.info["is_rsi"].all())
    # stepping with the expert's action reproduces the demo (deterministic simulator) ...
    act = jnp.asarray(np.repeat(a["actions"][j, k][None], 3, 0))
    s1, ts1 = env.step(jax.random.key(1), state, act, params)
    np.testing.assert_allclose(np.asarray(s1.sim.particle_q)[0], a["particle_q"][j, k + 1], atol=1e-6)
    # ... and the imitation reward is then 1 / (1 + exp(0)) = 0.5, added before the x50
    np.testing.assert_allclose(np.asarray(ts1.info["imitation_reward"]), 0.5, atol=1e-3)
    np.testing.assert_allclose(np.asarray(ts1.reward), 50 * (np.asarray(ts1.info["performance"]) + 0.5), rtol=1e-5)
    # the held particle is not frozen: it follows the picker while held, falls when released
    up = jnp.tile(jnp.asarray([0.0, 1.0, 0.0, 1.0]), (3, 2))
    s2, _ = env.step(jax.random.key(2), state, up, params)
    h = int(a["held"][j, k, 0])
    moved = np.asarray(s2.sim.particle_q)[0, h] - a["particle_q"][j, k, h]
    assert moved[1] > 0.05
    release = jnp.tile(jnp.asarray([0.0, 0.0, 0.0, -1.0]), (3, 2))
    s3, _ = env.step(jax.random.key(3), s2, release, params)
    assert float(s3.sim.particle_q[0, h, 1]) < float(s2.sim.particle_q[0, h, 1]) - 0.01
    assert int(s3.sim.held[0, 0]) == -1 and float(s3.sim.inv_mass[0, h]) == 2.0


def test_imitation_reward_formula_and_offset(rope_demo):
    env, params, data = rope_demo
    params = demos.with_demos(params, data)
    state, _ = env.reset_to(jax.random.key(0), jnp.asarray([0, 1, 2]), jnp.asarray([2, 5, 11]), params)
    act = jnp.zeros((3, 8))
    s1, ts = env.step(jax.random.key(1), state, act, params)
    o_ref = data.arrays["obs"][[0, 1, 2], [3, 6, 12]]  # ir_offset 1: the demo at the same time
    d = np.linalg.norm(o_ref - np.asarray(ts.obs.state), axis=-1)
    np.testing.assert_allclose(np.asarray(ts.info["imitation_reward"]), 1 / (1 + np.exp(d)), rtol=1e-5)
    assert bool(ts.truncated[2]) and not bool(ts.truncated[0])  # RSI at k = 11 of 12 ends after 1 step
    # normal episodes get none
    s0, _ = env.reset(jax.random.key(0), params)
    _, ts0 = env.step(jax.random.key(1), s0, act, params)
    np.testing.assert_array_equal(np.asarray(ts0.info["imitation_reward"]), 0.0)


def test_reset_where_mixes_rsi_and_bank_resets(rope_demo):
    env, params, data = rope_demo
    with pytest.raises(ValueError, match="attach expert demos"):
        s, ts = env.reset(jax.random.key(0), params)
        env.reset_where(jax.random.key(0), s, ts.replace(truncated=jnp.ones(3, bool)), params,
                        jnp.ones(3, bool))
    params = demos.with_demos(params, data)
    s, ts = env.reset(jax.random.key(0), params)
    ts = ts.replace(truncated=jnp.asarray([True, True, False]))
    new, ts2 = env.reset_where(jax.random.key(3), s, ts, params, jnp.asarray([True, False, True]))
    assert bool(ts2.info["is_rsi"][0]) and not bool(ts2.info["is_rsi"][1]) and not bool(ts2.info["is_rsi"][2])
    j, k = int(new.demo[0]), int(new.t[0])
    np.testing.assert_array_equal(np.asarray(new.sim.particle_q[0]), data.arrays["particle_q"][j, k])
    np.testing.assert_array_equal(np.asarray(new.sim.particle_q[2]), np.asarray(s.sim.particle_q[2]))
    assert int(new.t[1]) == 0 and int(new.demo[1]) == -1


def test_cloth_rsi_keeps_the_episode_baseline(cache):
    """Cloth Fold RSI: fixation term and p_hat baseline are those of the demo's own reset."""
    env, params = make("cloth_fold", cache, num_envs=2, horizon=6)
    data = demos.generate(env, params, jax.random.key(0), 2)
    params = demos.with_demos(params, data)
    state, ts = env.reset_to(jax.random.key(0), jnp.asarray([0, 1]), jnp.asarray([4, 0]), params)
    np.testing.assert_array_equal(np.asarray(state.q0), data.arrays["particle_q"][:, 0])
    # at k = 4 the p_hat equals the demo's p_hat after step 3; at k = 0 it is 0
    np.testing.assert_allclose(float(ts.info["normalized_performance"][0]), data.arrays["normalized_perf"][0, 3],
                               atol=1e-5)
    assert float(ts.info["normalized_performance"][1]) == pytest.approx(0.0, abs=1e-6)


def test_one_compile_serves_pinned_and_unpinned(cache):
    pinned, p_params = make("cloth_fold_diag_pinned", cache)
    _, u_params = make("cloth_fold_diag", cache)
    a = jnp.zeros((2, 4))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(key, params):
        s, ts = pinned.reset(key, params)
        return pinned.step(key, s, a, params)

    s_p, _ = run(jax.random.key(0), p_params)
    s_u, _ = run(jax.random.key(0), u_params)  # the other variant: no retrace
    assert float(s_p.sim.inv_mass.min()) == 0.0 and float(s_u.sim.inv_mass.min()) == 1.0
    np.testing.assert_allclose(np.asarray(s_u.model.box_center[0, 1]), [3.25, 0.12, -0.25], rtol=1e-6)
