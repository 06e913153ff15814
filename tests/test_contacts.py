"""Contacts and resets (issue 16, points 2 and 3): pickers and held particles stay out of static
boxes on both backends, and the diagonal tasks' reset is at rest (a zero action leaves p_hat at 0)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scenes

from dmfd_jax import sim

CFG = dataclasses.replace(scenes.TEST_CLOTH, steps_per_action=4)
TABLE = ((0.0, 0.0, 0.0), (0.5, 0.1, 0.5))      # top at y = 0.1
STEP_BOX = ((0.25, 0.14, 0.0), (0.05, 0.04, 0.05))  # beside the cloth, on the table
TOL = 1e-5


def _scene():
    model, state = scenes.cloth(num_envs=2, height=0.105, boxes=[TABLE, STEP_BOX])
    q = np.asarray(state.particle_q)
    # env 0 grasps corner particle 0 (nearest to a picker 2 cm above it); env 1 hovers over the centre
    picker = np.stack([q[0, :1] + np.array([0.0, 0.02, 0.0]), q[1, 66:67] + np.array([0.0, 0.06, 0.0])])
    return model, state.replace(picker_q=jnp.asarray(picker.astype(np.float32)))


def _actions():
    """Down into the table at full speed (env 0 holding a particle, env 1 free), then sideways at
    the lowest height into the raised box, then release and keep pushing down."""
    a = []
    a += [[(0.0, -1.0, 0.0, 1.0), (0.0, -1.0, 0.0, -1.0)]] * 6
    a += [[(1.0, -1.0, 0.3, 1.0), (1.0, -1.0, 0.0, -1.0)]] * 12
    a += [[(0.2, -1.0, 0.0, -1.0), (-1.0, -1.0, 0.0, -1.0)]] * 4
    return np.asarray(a, np.float32)[:, :, None, :]


def _inside(points, model, margin):
    """[E, K] True where a point is inside a box inflated by ``margin`` (m)."""
    c, h = np.asarray(model.box_center), np.asarray(model.box_half) + margin
    d = np.abs(points[:, :, None, :] - c[:, None]) < h[:, None]
    return np.any(np.all(d, -1), -1)


@pytest.mark.parametrize("backend", sim.BACKENDS)
def test_pickers_and_held_particles_stay_out_of_boxes(backend):
    model, state = _scene()
    r = float(model.contact_radius[0])
    held_ever = False
    for a in _actions():
        state = sim.step_jit(model, state, jnp.asarray(a), CFG, backend)
        q, pk, held = (np.asarray(x) for x in (state.particle_q, state.picker_q, state.held))
        held_ever |= bool(held[0, 0] >= 0)
        assert np.all(np.isfinite(q))
        assert not _inside(q, model, r - TOL).any(), f"{int(_inside(q, model, r - TOL).sum())} particles in a box"
        assert not _inside(pk, model, r - TOL).any(), f"picker centre in a box: {pk}"
        assert q[..., 1].min() >= r - TOL
    assert held_ever, "env 0 never held a particle: the scene does not test carrying"


def test_box_pushout_parity():
    """Warp vs JAX on env 0 (a held corner pressed into the table, then dragged into the raised box,
    its neighbours with it). Env 1 is left out: its free picker sits centred in the cloth layer and
    pushes particles radially from its centre, a direction that is ill-conditioned for a particle a
    fraction of a millimetre from the centre, so the backends' float32 rounding grows there."""
    model, state = _scene()
    acts = jnp.asarray(_actions()[:8])
    fw, tw = sim.rollout(model, state, acts, CFG, "warp")
    fj, tj = sim.rollout(model, state, acts, CFG, "jax")
    np.testing.assert_array_equal(np.asarray(fw.held), np.asarray(fj.held))
    np.testing.assert_allclose(np.asarray(fw.picker_q), np.asarray(fj.picker_q), atol=1e-6)
    assert float(np.max(np.abs(np.asarray(tw)[:, 0] - np.asarray(tj)[:, 0]))) <= 1e-5


@pytest.mark.parametrize("name", ["cloth_fold_diag", "cloth_fold_diag_pinned"])
def test_diagonal_reset_is_at_rest(name):
    from dmfd_jax import env as dmfd_env

    env, params = dmfd_env.make(name, num_envs=1)
    state, ts = env.reset(jax.random.key(0), params)
    q0 = np.asarray(state.sim.particle_q)
    assert float(ts.info["normalized_performance"][0]) == 0.0
    for _ in range(2):
        state, ts = env.step(jax.random.key(1), state, jnp.zeros((1, env.action_dim)), params)
        assert float(ts.info["normalized_performance"][0]) == 0.0
        np.testing.assert_array_equal(np.asarray(state.sim.particle_q), q0)
        assert float(np.abs(np.asarray(state.sim.particle_qd)).max()) == 0.0
