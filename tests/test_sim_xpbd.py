"""The XPBD solver (SimConfig.solver = "xpbd"): compliance limits on two particles, Warp vs its
pure-JAX twin on a scene with contacts, a grasp and self-collision, an undisturbed cloth that stays
at rest, and the same hanging cloth at several resolutions."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
import scenes

from dmfd_jax import sim
from dmfd_jax.sim import jax_ops, scripted
from dmfd_jax.sim.defaults import cloth_config
from dmfd_jax.sim.model import NUM_XPBD_STENCIL
from dmfd_jax.sim.state import xpbd_coefficients

# as test_sim_parity: ~5-10x the float32 rounding of the two backends' summation orders
TOL = 1e-5
XPBD = cloth_config(0, solver="xpbd")


def _pair(rest: float = 0.1):
    """Two particles joined by one stretch constraint (a 1 x 2 grid), the first pinned."""
    model = sim.rope_model(1, num_particles=3, stiffness=(1.0, 0.0)).replace(nx=2)
    model = model.replace(rest=model.rest.at[:, 0:2].set(rest))
    q = np.array([[[0.0, 1.0, 0.0], [2.0 * rest, 1.0, 0.0]]], np.float32)
    state = sim.make_state(q, np.array([[[5.0, 5.0, 5.0]]], np.float32), inv_mass=np.array([[0.0, 1.0]], np.float32))
    return model, state


def _pair_cfg(compliance: float, iterations: int = 30):
    return dataclasses.replace(XPBD, gravity=0.0, damping=0.0, steps_per_action=1, substeps=1, iterations=iterations,
                               sleep_speed=0.0, self_collision=False, stretch_compliance=compliance)


@pytest.mark.parametrize("backend", sim.BACKENDS)
def test_compliance_limits_on_two_particles(backend):
    rest = 0.1
    model, state = _pair(rest)
    a = jnp.zeros((1, 1, 4))

    def gap(compliance):
        out = sim.step_jit(model, state, a, _pair_cfg(compliance), backend)
        return float(jnp.linalg.norm(out.particle_q[0, 1] - out.particle_q[0, 0]))

    # compliance 0: a hard constraint, back to its rest length in one substep
    assert gap(0.0) == pytest.approx(rest, abs=1e-6)
    # very compliant: barely moves (the constraint's force is tiny against the particle's inertia)
    assert gap(1e6) - 2 * rest == pytest.approx(0.0, abs=1e-3 * rest)
    # in between: XPBD's fixed point C = C0 alpha~ / (w + alpha~) for one free particle of weight 1
    cfg = _pair_cfg(1e-3)
    alpha = xpbd_coefficients(cfg)[0] * rest * rest
    assert gap(1e-3) - rest == pytest.approx(rest * alpha / (1.0 + alpha), rel=1e-4)


def test_xpbd_parity_contacts_grasp_self_collision():
    # 100 substeps = 5 env steps x 5 simulator steps x 4 substeps, 3 passes each
    cfg = dataclasses.replace(XPBD, steps_per_action=5, substeps=4, iterations=3)
    model, state = scenes.folded_cloth(num_envs=2)
    box = (np.array([[[0.1, 0.0, 0.1]]], np.float32), np.array([[[0.05, 0.02, 0.05]]], np.float32))
    model = model.replace(box_center=jnp.asarray(np.tile(box[0], (2, 1, 1))),
                          box_half=jnp.asarray(np.tile(box[1], (2, 1, 1))))
    picker = np.asarray(state.particle_q)[:, :1] + np.array([0.0, 0.02, 0.0], np.float32)
    state = state.replace(picker_q=jnp.asarray(picker), held=jnp.full((2, 1), -1, jnp.int32))
    acts = scenes.actions(5, 2, 1, (0.2, 0.5, 0.1, 1.0))
    acts[:, 1] = (-0.3, 0.4, 0.2, 1.0)
    fw, tw = sim.rollout(model, state, jnp.asarray(acts), cfg, "warp")
    fj, tj = sim.rollout(model, state, jnp.asarray(acts), cfg, "jax")
    assert np.all(np.asarray(fw.held) >= 0), "grasp did not happen"
    np.testing.assert_array_equal(np.asarray(fw.held), np.asarray(fj.held))
    err = float(jnp.max(jnp.abs(tw - tj)))
    assert err <= TOL, f"Warp vs JAX max |dx| = {err:.3g} m"
    # it is a different solver from PBD on the same scene
    pbd = dataclasses.replace(cfg, solver="pbd")
    fp, _ = sim.rollout(model, state, jnp.asarray(acts), pbd, "warp")
    assert float(jnp.max(jnp.abs(fp.particle_q - fw.particle_q))) > 1e-3


def test_xpbd_multipliers_agree_between_the_constraint_ends():
    # each particle holds its own copy of a constraint's multiplier: both ends must compute the same one
    model, state = scenes.cloth(n=6, height=0.3)
    rng = np.random.default_rng(0)
    q = np.asarray(state.particle_q) + rng.normal(0.0, 0.01, state.particle_q.shape).astype(np.float32)
    w = jnp.ones((1, 36))
    lam = jnp.zeros((1, 36, 14))
    x = jnp.asarray(q)
    for _ in range(3):
        x, lam = jax_ops.solve_xpbd(model, x, jnp.asarray(q), w, lam, None, state.picker_q, XPBD)
    lam = np.asarray(lam).reshape(6, 6, 14)
    np.testing.assert_array_equal(lam[:, :-1, 0], lam[:, 1:, 1])   # (0, +1) of i is (0, -1) of i + 1
    np.testing.assert_array_equal(lam[:-1, :-1, 4], lam[1:, 1:, 7])  # diagonal
    np.testing.assert_array_equal(lam[:, 1:-1, NUM_XPBD_STENCIL], lam[:, :-2, NUM_XPBD_STENCIL + 1])  # x bend
    np.testing.assert_array_equal(lam[:, 1:-1, NUM_XPBD_STENCIL], lam[:, 2:, NUM_XPBD_STENCIL + 2])
    assert np.abs(lam).max() > 0.0


def test_undisturbed_cloth_stays_at_rest():
    model, state = scenes.cloth(height=0.005)
    final, traj = sim.rollout(model, state, jnp.zeros((10, 1, 1, 4)), XPBD)
    q = np.asarray(final.particle_q)
    assert np.abs(np.asarray(final.particle_qd)).max() < 1e-3
    np.testing.assert_allclose(q[..., 1], 0.005, atol=1e-4)
    np.testing.assert_allclose(q[..., [0, 2]], np.asarray(state.particle_q)[..., [0, 2]], atol=1e-4)


def _hang(n: int, steps: int, side: float = scenes.SIDE, cfg: sim.SimConfig = XPBD) -> float:
    """Drop (m) of the top edge's middle below the two corners it hangs from (even n: the mean of
    the two middle particles)."""
    model, state = scripted.hanging_cloth(n, side)
    final, _ = sim.rollout(model, state, jnp.zeros((steps, 1, 1, 4)), cfg)
    return 1.0 - float(final.particle_q[0, np.asarray(scripted.middle(n)), 1].mean())


# Issue 15's convergence target, not met yet: with few Jacobi passes per substep the solver leaves a
# constraint error that acts as extra compliance and grows with the particle count, so a finer grid of
# the same material sags more (experiments/results/resolution_hang_cpu.json has the numbers). Strict:
# a solver that meets the target turns these into failures to remove the marks.
NOT_CONVERGED = pytest.mark.xfail(strict=True, reason="Jacobi XPBD's numerical compliance grows with the grid")


@NOT_CONVERGED
def test_hanging_cloth_sags_the_same_at_two_resolutions():
    coarse, fine = _hang(11, 12), _hang(21, 12)
    assert coarse > 0.002, "the top edge should sag between its corners"
    assert abs(coarse - fine) <= 0.05 * fine, f"sag {coarse:.4f} m at 11 x 11, {fine:.4f} m at 21 x 21"
