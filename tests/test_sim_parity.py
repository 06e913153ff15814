"""Warp kernels vs their pure-JAX twin: same math, so the same trajectory (max |dx| <= 1e-5 m for the
cloth, 2e-6 m for the rope, over 100 substeps) with contacts, grasps and self-collision all active."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
import scenes

from dmfd_jax import sim
from dmfd_jax.sim import jax_ops

# About 5-10x the float32 rounding the two backends' different summation orders accumulate here
# (the assertion messages print the measured error).
TOL = 1e-5
ROPE_TOL = 2e-6


def _run(model, state, acts, cfg):
    out = {}
    for backend in sim.BACKENDS:
        final, traj = sim.rollout(model, state, jnp.asarray(acts), cfg, backend)
        out[backend] = (final, np.asarray(traj))
    return out


def test_cloth_parity_contacts_grasp_self_collision():
    # 100 substeps = 5 env steps x 5 simulator steps x 4 substeps.
    cfg = dataclasses.replace(scenes.TEST_CLOTH, steps_per_action=5)
    box = [((0.1, 0.0, 0.1), (0.05, 0.02, 0.05))]  # a low box under one quarter of the cloth
    model, state = scenes.folded_cloth(num_envs=2)
    model = model.replace(box_center=jnp.asarray(np.tile(np.array([box[0][0]], np.float32), (2, 1, 1))),
                          box_half=jnp.asarray(np.tile(np.array([box[0][1]], np.float32), (2, 1, 1))))
    # picker just above corner particle 0: grasp it and lift
    picker = np.asarray(state.particle_q)[:, :1] + np.array([0.0, 0.02, 0.0], np.float32)
    state = state.replace(picker_q=jnp.asarray(picker), held=jnp.full((2, 1), -1, jnp.int32))
    acts = scenes.actions(5, 2, 1, (0.2, 0.5, 0.1, 1.0))
    acts[:, 1] = (-0.3, 0.4, 0.2, 1.0)
    out = _run(model, state, acts, cfg)
    (fw, tw), (fj, tj) = out["warp"], out["jax"]
    assert np.all(np.asarray(fw.held) >= 0), "grasp did not happen"
    np.testing.assert_array_equal(np.asarray(fw.held), np.asarray(fj.held))
    err = np.max(np.abs(tw - tj))
    assert err <= TOL, f"Warp vs JAX max |dx| = {err:.3g} m"
    np.testing.assert_allclose(np.asarray(fw.picker_q), np.asarray(fj.picker_q), atol=1e-6)
    # the scenario really exercises self-collision: without it the result is different
    off = dataclasses.replace(cfg, self_collision=False)
    f_off, _ = sim.rollout(model, state, jnp.asarray(acts), off, "jax")
    assert np.max(np.abs(np.asarray(f_off.particle_q) - np.asarray(fj.particle_q))) > 1e-3


def test_self_collision_candidates_match():
    model, state = scenes.folded_cloth(num_envs=2)
    cfg = scenes.TEST_CLOTH
    cj = np.asarray(jax_ops.self_collision_candidates(model, state.particle_q, cfg))
    assert (cj >= 0).sum() > 50, "the folded scene should have self-collision candidates"
    # Warp's list, read back through a zero-substep env step is not exposed; compare instead the
    # first solver pass of both backends, which consumes the list.
    one = dataclasses.replace(cfg, steps_per_action=1, substeps=1, iterations=1)
    a = jnp.zeros((2, 1, 4))
    sw = sim.step_jit(model, state, a, one, "warp")
    sj = sim.step_jit(model, state, a, one, "jax")
    assert np.max(np.abs(np.asarray(sw.particle_q) - np.asarray(sj.particle_q))) <= 1e-6


def test_rope_parity_grasp_pull():
    # 100 substeps = 10 env steps x 5 simulator steps x 2 substeps
    cfg = dataclasses.replace(scenes.TEST_ROPE, steps_per_action=5)
    model, state = scenes.rope(num_envs=2)
    acts = scenes.actions(10, 2, 2, 0.0)
    acts[:, :, 0] = (-0.5, 0.3, 0.2, 1.0)
    acts[:, :, 1] = (0.5, 0.1, -0.2, 1.0)
    acts[5:, 0, 1, 3] = -1.0  # env 0 releases one end halfway
    out = _run(model, state, acts, cfg)
    (fw, tw), (fj, tj) = out["warp"], out["jax"]
    assert np.all(np.asarray(fw.held)[1] >= 0)
    np.testing.assert_array_equal(np.asarray(fw.held), np.asarray(fj.held))
    err = np.max(np.abs(tw - tj))
    assert err <= ROPE_TOL, f"Warp vs JAX max |dx| = {err:.3g} m"


@pytest.mark.gpu
def test_cloth_parity_on_gpu():
    import jax

    gpu = [d for d in jax.devices() if d.platform == "gpu"][0]
    cfg = dataclasses.replace(scenes.TEST_CLOTH, steps_per_action=5)
    model, state = scenes.folded_cloth(num_envs=4)
    acts = jnp.asarray(scenes.actions(5, 4, 1, (0.2, 0.5, 0.1, 1.0)))
    model, state, acts = jax.device_put((model, state, acts), gpu)
    _, tw = sim.rollout(model, state, acts, cfg, "warp")
    _, tj = sim.rollout(model, state, acts, cfg, "jax")
    assert float(jnp.max(jnp.abs(tw - tj))) <= TOL


def test_grid_and_brute_force_self_collision_search_agree():
    # the uniform-grid search must find exactly the brute-force list, also for a crumpled cloth
    # whose bounding box overflows the cell table (cells grow)
    model, state = scenes.folded_cloth(num_envs=2)
    rng = np.random.default_rng(0)
    q = np.asarray(state.particle_q).copy()
    q[1] = rng.uniform(-0.05, 0.05, q[1].shape) + np.array([0.0, 0.1, 0.0])
    state = state.replace(particle_q=jnp.asarray(q.astype(np.float32)))
    acts = jnp.asarray(scenes.actions(2, 2, 1, (0.1, 0.2, 0.0, 1.0)))
    grid = dataclasses.replace(scenes.TEST_CLOTH, self_search="grid")
    brute = dataclasses.replace(scenes.TEST_CLOTH, self_search="brute")
    _, tg = sim.rollout(model, state, acts, grid)
    _, tb = sim.rollout(model, state, acts, brute)
    np.testing.assert_array_equal(np.asarray(tg), np.asarray(tb))
