"""Simulator API contract: batch independence, determinism, no retrace, finite under random
actions, sanitised actions, clear errors for bad input, vmap over an extra batch axis."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scenes

from dmfd_jax import sim

CFG = scenes.TEST_CLOTH


def _varied_batch(num_envs=8, seed=0):
    """8 different states: shifted, raised and perturbed cloths with their pickers nearby."""
    rng = np.random.default_rng(seed)
    model, state = scenes.cloth(num_envs)
    q = np.asarray(state.particle_q).copy()
    q += rng.normal(0, 0.003, q.shape).astype(np.float32)
    q[..., 1] = np.abs(q[..., 1]) + rng.uniform(0.005, 0.1, (num_envs, 1)).astype(np.float32)
    picker = q[:, :1] + np.array([0, 0.056, 0], np.float32)
    return model, sim.make_state(q, picker)


def _actions(num_steps, num_envs, seed=1):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(-1, 1, (num_steps, num_envs, 1, 4)).astype(np.float32))


def _slice(tree, i):
    return jax.tree.map(lambda x: x[i:i + 1], tree)


@pytest.mark.parametrize("backend", sim.BACKENDS)
def test_env_trajectory_is_the_same_alone_and_in_a_batch(backend):
    model, state = _varied_batch()
    acts = _actions(4, 8)
    _, traj = sim.rollout(model, state, acts, CFG, backend)
    i = 5
    _, alone = sim.rollout(_slice(model, i), _slice(state, i), acts[:, i:i + 1], CFG, backend)
    np.testing.assert_array_equal(np.asarray(traj)[:, i], np.asarray(alone)[:, 0])


def test_identical_inputs_give_identical_results():
    model, state = _varied_batch()
    acts = _actions(3, 8)
    a, _ = sim.rollout(model, state, acts, CFG)
    b, _ = sim.rollout(model, state, acts, CFG)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("threads", ["2", "3"])
def test_cpu_steps_split_over_threads_equal_one_thread(monkeypatch, threads):
    """The CPU step runs env slices on parallel threads (uneven slices with 3): bitwise one thread's result."""
    model, state = _varied_batch()
    acts = _actions(3, 8)
    monkeypatch.setenv("DMFD_WARP_CPU_THREADS", "1")
    one, _ = sim.rollout(model, state, acts, CFG)
    monkeypatch.setenv("DMFD_WARP_CPU_THREADS", threads)
    split, _ = sim.rollout(model, state, acts, CFG)
    for x, y in zip(jax.tree.leaves(one), jax.tree.leaves(split), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_cpu_thread_count_is_checked(monkeypatch):
    model, state = _varied_batch(num_envs=2)
    monkeypatch.setenv("DMFD_WARP_CPU_THREADS", "zero")
    with pytest.raises(Exception, match="DMFD_WARP_CPU_THREADS"):
        jax.block_until_ready(sim.rollout(model, state, _actions(1, 2), CFG))


def test_no_retrace_across_steps():
    model, state = _varied_batch(num_envs=2)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(s, a):
        return sim.step(model, s, a, CFG)

    rng = np.random.default_rng(0)
    for _ in range(4):
        state = step(state, jnp.asarray(rng.uniform(-1, 1, (2, 1, 4)).astype(np.float32)))
    jax.block_until_ready(state)


@pytest.mark.slow
@pytest.mark.parametrize("backend,steps", [("jax", 2000), ("warp", 300)])
def test_finite_under_random_steps(backend, steps):
    """A small cloth and the rope under uniform random actions stay finite and above the ground. The
    2,000-step run is on the pure-JAX twin (one XLA program); on Warp's CPU path each env step is ~400
    kernel launches, so it runs a shorter stretch (the twin is tested equal to it step by step)."""
    model, state = scenes.cloth(2, n=8, height=0.05, num_pickers=2)
    rng = np.random.default_rng(3)
    acts = jnp.asarray(rng.uniform(-1, 1, (steps, 2, 2, 4)).astype(np.float32))
    final, traj = sim.rollout(model, state, acts, CFG, backend)
    assert bool(jnp.all(jnp.isfinite(traj))) and bool(jnp.all(jnp.isfinite(final.particle_qd)))
    assert float(jnp.min(traj[..., 1])) >= 0.0
    rope, rstate = scenes.rope(2)
    final, traj = sim.rollout(rope, rstate, acts, scenes.TEST_ROPE, backend)
    assert bool(jnp.all(jnp.isfinite(traj))) and float(jnp.min(traj[..., 1])) >= 0.0


def test_nan_and_out_of_range_actions_are_sanitised():
    model, state = _varied_batch(num_envs=2)
    bad = jnp.asarray([[[np.nan, 5.0, -np.inf, 3.0]], [[0.2, np.nan, 0.0, np.nan]]], jnp.float32)
    good = jnp.asarray([[[0.0, 1.0, -1.0, 1.0]], [[0.2, 0.0, 0.0, 0.0]]], jnp.float32)  # -inf clips like -1e6
    np.testing.assert_array_equal(np.asarray(sim.sanitize_action(bad)), np.asarray(good))
    a = sim.step_jit(model, state, bad, CFG)
    b = sim.step_jit(model, state, good, CFG)
    assert bool(jnp.all(jnp.isfinite(a.particle_q)))
    np.testing.assert_array_equal(np.asarray(a.particle_q), np.asarray(b.particle_q))


def test_control_and_bare_action_are_the_same_step():
    """``Control`` is the solver's input; a bare [E, P, 4] array is its picker action, stepped identically
    (also through ``rollout``'s scan over a leading time axis)."""
    model, state = _varied_batch(num_envs=2)
    acts = _actions(2, 2)
    a = sim.step_jit(model, state, sim.Control(picker_action=acts[0]), CFG)
    b = sim.step_jit(model, state, acts[0], CFG)
    np.testing.assert_array_equal(np.asarray(a.particle_q), np.asarray(b.particle_q))
    fa, ta = sim.rollout(model, state, sim.Control(picker_action=acts), CFG)
    fb, tb = sim.rollout(model, state, acts, CFG)
    np.testing.assert_array_equal(np.asarray(ta), np.asarray(tb))
    assert sim.Control(picker_action=acts[0]).num_pickers == 1 and set(sim.BACKEND_STEPS) == set(sim.BACKENDS)


def test_bad_shapes_and_dtypes_name_the_argument():
    model, state = _varied_batch(num_envs=2)
    with pytest.raises(ValueError, match="action"):
        sim.step_jit(model, state, jnp.zeros((2, 4)), CFG)
    with pytest.raises(ValueError, match="action"):
        sim.step_jit(model, state, jnp.zeros((2, 2, 4)), CFG)
    with pytest.raises(TypeError, match="action"):
        sim.step_jit(model, state, jnp.zeros((2, 1, 4), jnp.int32), CFG)
    with pytest.raises(ValueError, match="state.particle_q"):
        sim.step_jit(model, state.replace(particle_q=state.particle_q[:, :-1]), jnp.zeros((2, 1, 4)), CFG)
    with pytest.raises(TypeError, match="state.held"):
        sim.step_jit(model, state.replace(held=state.held.astype(jnp.float32)), jnp.zeros((2, 1, 4)), CFG)
    with pytest.raises(ValueError, match="unknown simulator backend"):
        sim.step(model, state, jnp.zeros((2, 1, 4)), CFG, backend="flex")
    with pytest.raises(ValueError, match="particle_q"):
        sim.make_state(np.zeros((4, 3)), np.zeros((1, 1, 3)))
    with pytest.raises(ValueError, match="iterations"):
        sim.SimConfig(iterations=0)
    with pytest.raises(ValueError, match="grid_block must be in 0..1024"):
        sim.SimConfig(grid_block=2048)


@pytest.mark.parametrize("backend", sim.BACKENDS)
def test_vmap_over_a_seed_axis_equals_the_flat_batch(backend):
    # [seed, env] batches fold into the env axis: each (seed, env) pair must stay independent
    model, state = _varied_batch(num_envs=4)
    acts = _actions(1, 4)[0]
    stack = lambda t: jax.tree.map(lambda x: jnp.asarray(x).reshape(2, 2, *x.shape[1:]), t)
    vm = jax.jit(jax.vmap(lambda m, s, a: sim.step(m, s, a, CFG, backend)))
    out = vm(stack(model), stack(state), acts.reshape(2, 2, 1, 4))
    flat = sim.step_jit(model, state, acts, CFG, backend)
    np.testing.assert_array_equal(np.asarray(out.particle_q).reshape(4, -1, 3), np.asarray(flat.particle_q))
