"""The XPBD solver (SimConfig.solver = "xpbd"), both sweeps (Jacobi and graph-coloured Gauss-Seidel):
compliance limits on two particles, Warp vs its pure-JAX twin on a scene with contacts, a grasp and
self-collision (and the Gauss-Seidel colours kernel by kernel), an undisturbed cloth that stays at rest,
energy that does not grow on a free cloth, and the same hanging cloth at several resolutions."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
import scenes

from dmfd_jax import sim
from dmfd_jax.sim import jax_ops, scripted
from dmfd_jax.sim.defaults import cloth_config
from dmfd_jax.sim.model import NUM_XPBD_GS_SLOTS, NUM_XPBD_STENCIL, XPBD_GS_SLOTS
from dmfd_jax.sim.state import XPBD_SWEEPS, xpbd_coefficients

# as test_sim_parity: ~5-10x the float32 rounding of the two backends' summation orders
TOL = 1e-5
XPBD = cloth_config(0, solver="xpbd", sweep="jacobi")
GS = cloth_config(0, solver="xpbd")
SWEEPS = {"jacobi": XPBD, "gauss_seidel": GS}
assert tuple(SWEEPS) == XPBD_SWEEPS


def _pair(rest: float = 0.1):
    """Two particles joined by one stretch constraint (a 1 x 2 grid), the first pinned."""
    model = sim.rope_model(1, num_particles=3, stiffness=(1.0, 0.0)).replace(nx=2)
    model = model.replace(rest=model.rest.at[:, 0:2].set(rest))
    q = np.array([[[0.0, 1.0, 0.0], [2.0 * rest, 1.0, 0.0]]], np.float32)
    state = sim.make_state(q, np.array([[[5.0, 5.0, 5.0]]], np.float32), inv_mass=np.array([[0.0, 1.0]], np.float32))
    return model, state


def _pair_cfg(compliance: float, iterations: int = 30, sweep: str = "jacobi"):
    return dataclasses.replace(SWEEPS[sweep], gravity=0.0, damping=0.0, steps_per_action=1, substeps=1,
                               iterations=iterations, sleep_speed=0.0, self_collision=False,
                               stretch_compliance=compliance)


@pytest.mark.parametrize("sweep", XPBD_SWEEPS)
@pytest.mark.parametrize("backend", sim.BACKENDS)
def test_compliance_limits_on_two_particles(backend, sweep):
    rest = 0.1
    model, state = _pair(rest)
    a = jnp.zeros((1, 1, 4))

    def gap(compliance):
        out = sim.step_jit(model, state, a, _pair_cfg(compliance, sweep=sweep), backend)
        return float(jnp.linalg.norm(out.particle_q[0, 1] - out.particle_q[0, 0]))

    # compliance 0: a hard constraint, back to its rest length in one substep
    assert gap(0.0) == pytest.approx(rest, abs=1e-6)
    # very compliant: barely moves (the constraint's force is tiny against the particle's inertia)
    assert gap(1e6) - 2 * rest == pytest.approx(0.0, abs=1e-3 * rest)
    # in between: XPBD's fixed point C = C0 alpha~ / (w + alpha~) for one free particle of weight 1
    cfg = _pair_cfg(1e-3)
    alpha = xpbd_coefficients(cfg)[0] * rest * rest
    assert gap(1e-3) - rest == pytest.approx(rest * alpha / (1.0 + alpha), rel=1e-4)


@pytest.mark.parametrize("sweep", XPBD_SWEEPS)
def test_xpbd_parity_contacts_grasp_self_collision(sweep):
    # 100 substeps = 5 env steps x 5 simulator steps x 4 substeps, 3 passes each
    cfg = dataclasses.replace(SWEEPS[sweep], steps_per_action=5, substeps=4, iterations=3)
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
    if sweep == "gauss_seidel":
        # Gauss-Seidel hands each colour's rounding to the next within a pass, so on this folded scene a
        # one-ulp nudge of the start moves Warp's own trajectory by more than TOL by the last step: the twin
        # is held to TOL over the first three env steps and to twice that nudge's effect over all five
        q = np.asarray(state.particle_q)
        away = np.where(np.random.default_rng(0).random(q.shape) < 0.5, -np.inf, np.inf).astype(np.float32)
        _, tn = sim.rollout(model, state.replace(particle_q=jnp.asarray(np.nextafter(q, away))), jnp.asarray(acts),
                            cfg, "warp")
        nudge = float(jnp.max(jnp.abs(tn - tw)))
        early = float(jnp.max(jnp.abs(tw[:3] - tj[:3])))
        assert early <= TOL, f"Warp vs JAX max |dx| over 3 env steps = {early:.3g} m"
        assert err <= max(TOL, 2.0 * nudge), f"Warp vs JAX max |dx| = {err:.3g} m, a one-ulp nudge {nudge:.3g} m"
    else:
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


@pytest.mark.parametrize("sweep", XPBD_SWEEPS)
def test_undisturbed_cloth_stays_at_rest(sweep):
    model, state = scenes.cloth(height=0.005)
    final, traj = sim.rollout(model, state, jnp.zeros((10, 1, 1, 4)), SWEEPS[sweep])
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


def _gs_constraints(slot: int, residue: int, ny: int, nx: int) -> list[tuple[int, ...]]:
    """The particles of each constraint of one Gauss-Seidel colour (model.XPBD_GS_SLOTS)."""
    dr, dc, _, kind, axis, period = XPBD_GS_SLOTS[slot]
    out = []
    for r in range(ny):
        for c in range(nx):
            if (c if axis == 1 else r) % period != residue:
                continue
            ends = [(r, c), (r + dr, c + dc)] if kind == 0 else [(r - dr, c - dc), (r, c), (r + dr, c + dc)]
            if all(0 <= a < ny and 0 <= b < nx for a, b in ends):
                out.append(tuple(a * nx + b for a, b in ends))
    return out


def test_gauss_seidel_colours_cover_every_constraint_once_and_share_no_particle():
    ny, nx = 7, 8
    for slot, (dr, dc, _, kind, _, period) in enumerate(XPBD_GS_SLOTS):
        seen = []
        for residue in range(period):
            cons = _gs_constraints(slot, residue, ny, nx)
            particles = [p for con in cons for p in con]
            assert len(particles) == len(set(particles)), f"slot {slot} colour {residue} shares a particle"
            seen += cons
        span = (ny - abs(dr) * (1 + kind)) * (nx - abs(dc) * (1 + kind))  # owners with all ends in the grid
        assert len(seen) == len(set(seen)) == span


def test_gauss_seidel_kernels_match_their_twin_colour_by_colour():
    # each launch of the sweep against jax_ops.xpbd_gs_colour on the same input, with a pinned and a
    # held particle; then the whole pass (colours + self-collision and contacts) against solve_xpbd_gs,
    # the contacts kernel included
    import warp as wp

    from dmfd_jax.sim import kernels as K
    from dmfd_jax.sim import warp_ops

    n = 9
    model, state = scenes.folded_cloth(n=n)
    rng = np.random.default_rng(1)
    q = (np.asarray(state.particle_q) + rng.normal(0.0, 0.2 * scenes.SPACING, (1, n * n, 3))).astype(np.float32)
    inv_mass = np.ones((1, n * n), np.float32)
    inv_mass[0, 3] = 0.0
    held = np.array([[17]], np.int32)
    w = jax_ops.effective_inv_mass(jnp.asarray(inv_mass), jnp.asarray(held))
    cfg = dataclasses.replace(GS, relaxation=0.9)
    dev = "cpu"
    x = wp.array(q, dtype=wp.vec3, device=dev)
    lam = wp.zeros((1, n * n, NUM_XPBD_GS_SLOTS), dtype=float, device=dev)
    args = [wp.array(inv_mass, dtype=float, device=dev), wp.array(held, dtype=wp.int32, device=dev),
            wp.array(np.asarray(model.rest), dtype=float, device=dev),
            wp.array(np.asarray(model.stiffness), dtype=float, device=dev), n, n]
    xg = jnp.asarray(q).reshape(1, n, n, 3)
    lg = jnp.zeros((1, n, n, NUM_XPBD_GS_SLOTS))
    colours = warp_ops.gs_colours(cfg, n, n)
    assert len(colours) == sum(p for *_, p in XPBD_GS_SLOTS)
    for dims, scalars in colours:
        wp.launch(K.xpbd_gs_kernel, dim=(1, *dims), inputs=[x, *args, *scalars], outputs=[lam], device=dev)
        xg, lg = jax_ops.xpbd_gs_colour(model, xg, w.reshape(1, n, n), lg, scalars[0], scalars[7], cfg)
        np.testing.assert_allclose(x.numpy(), np.asarray(xg).reshape(1, -1, 3), rtol=0, atol=1e-7)
        np.testing.assert_allclose(lam.numpy(), np.asarray(lg).reshape(1, n * n, -1), rtol=0, atol=1e-7)
    assert np.abs(np.asarray(lg)).max() > 0.0
    np.testing.assert_array_equal(np.asarray(xg).reshape(-1, 3)[[3, 17]], q[0, [3, 17]])  # pinned, held
    # the whole pass through the twin: the same colours, then self-collision and contacts
    cand = jax_ops.self_collision_candidates(model, jnp.asarray(q), cfg)
    xj, lj = jax_ops.solve_xpbd_gs(model, jnp.asarray(q), jnp.asarray(q), w, jnp.zeros((1, n * n, NUM_XPBD_GS_SLOTS)),
                                   cand, state.picker_q, cfg)
    np.testing.assert_allclose(np.asarray(lj), lam.numpy(), rtol=0, atol=1e-7)
    assert int((np.asarray(cand) >= 0).sum()) > 0, "the folded scene should have self-collision candidates"
    assert float(jnp.max(jnp.abs(xj - xg.reshape(1, -1, 3)))) > 0.0  # self-collision acted
    # ... and the kernel of that last part, on the colours' output, against the twin's pass
    f1 = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device=dev)  # noqa: E731
    v2 = lambda a: wp.array(np.asarray(a, np.float32), dtype=wp.vec3, device=dev)  # noqa: E731
    x_out = wp.zeros_like(x)
    wp.launch(K.xpbd_gs_contacts_kernel, dim=(1, n * n),
              inputs=[x, v2(q), args[0], args[1], wp.array(np.asarray(cand, np.int32), dtype=wp.int32, device=dev),
                      f1(model.self_radius), 1, cfg.self_friction, cfg.relaxation, f1(model.contact_radius),
                      v2(model.box_center), v2(model.box_half), v2(state.picker_q), f1(model.picker_radius)],
              outputs=[x_out], device=dev)
    np.testing.assert_allclose(x_out.numpy(), np.asarray(xj), rtol=0, atol=1e-7)


def _energy(model: sim.Model, cfg: sim.SimConfig, q: np.ndarray, qd: np.ndarray) -> float:
    """Kinetic + elastic energy (J) of a free cloth of XPBD's material: particle mass density x cell
    area, each constraint C^2 / (2 compliance) with the compliances of state.SimConfig (no gravity)."""
    ny, nx = model.ny, model.nx
    rest = np.asarray(model.rest)[0].astype(np.float64)
    sx, sz = rest[0], rest[2]
    area = sx * sz
    g = np.asarray(q, np.float64).reshape(ny, nx, 3)
    e = 0.5 * cfg.density * area * float(np.sum(np.asarray(qd, np.float64) ** 2))
    for k in (0, 2, 4, 5):  # each stretch and shear constraint once
        dr, dc, kind = sim.STENCIL[k]
        c0, c1 = max(0, -dc), nx - max(0, dc)
        d = g[dr:, c0 + dc:c1 + dc] - g[:ny - dr, c0:c1]
        alpha = (cfg.stretch_compliance if kind == 0 else cfg.shear_compliance) * rest[k] ** 2 / area
        e += float(np.sum((np.linalg.norm(d, axis=-1) - rest[k]) ** 2)) / (2.0 * alpha)
    for v, s, o in ((g[:, :-2] - 2.0 * g[:, 1:-1] + g[:, 2:], sx, sz), (g[:-2] - 2.0 * g[1:-1] + g[2:], sz, sx)):
        e += float(np.sum(v * v)) / (2.0 * cfg.bend_compliance * s ** 3 / o)
    return e


@pytest.mark.parametrize("sweep", XPBD_SWEEPS)
def test_energy_does_not_grow_on_a_free_cloth(sweep):
    # a cloth in free fall (no gravity, damping, contacts or sleep), released from rest out of its rest
    # shape: the implicit (XPBD) step may only dissipate the elastic energy it starts with
    cfg = dataclasses.replace(SWEEPS[sweep], gravity=0.0, damping=0.0, sleep_speed=0.0, self_collision=False,
                              steps_per_action=2)
    model, state = scenes.cloth(n=8, height=0.5)
    rng = np.random.default_rng(0)
    q = np.asarray(state.particle_q) + rng.normal(0.0, 0.05 * scenes.SPACING, state.particle_q.shape)
    state = state.replace(particle_q=jnp.asarray(q, jnp.float32))
    energies = [_energy(model, cfg, state.particle_q[0], state.particle_qd[0])]
    for _ in range(10):
        state = sim.step_jit(model, state, jnp.zeros((1, 1, 4)), cfg)
        energies.append(_energy(model, cfg, state.particle_q[0], state.particle_qd[0]))
    e = np.asarray(energies)
    assert e[0] > 0.0
    assert np.all(np.diff(e) <= 1e-3 * e[0]), f"energy grew: {e}"
    assert e[-1] < 0.5 * e[0], f"no dissipation: {e}"


def test_gauss_seidel_hanging_cloth_settles_to_the_same_sag_at_three_resolutions():
    # issue 15's convergence target on grids small enough for CI: the diagonal tasks' cloth hung by its
    # two top corners, damped so that it settles (damping leaves the equilibrium as it is) and without
    # sleep (which freezes a swinging cloth wherever it is slow). Measured against the top edge's inner
    # points (scripted.hang_measures): the drop below the corner particles themselves grows like
    # log(particles per side) for any converged solver, since a point-held membrane is singular there
    sags, drops = [], []
    for n in (12, 20, 28):
        cfg = dataclasses.replace(cloth_config(n, solver="xpbd"), damping=10.0, sleep_speed=0.0)
        model, state = scripted.hanging_cloth(n, 0.74375)
        final, _ = sim.rollout(model, state, jnp.zeros((14, 1, 1, 4)), cfg)
        m = scripted.hang_measures(state.particle_q[0], final.particle_q[0], n)
        sags.append(m["inner_sag_m"])
        drops.append(m["top_sag_m"])
    assert min(sags) > 0.002, f"the top edge should sag between its corners: {sags}"
    assert max(sags) <= 1.05 * min(sags), f"inner sag (m) at 12, 20, 28 per side: {sags}"
    assert drops[0] < drops[1] < drops[2], f"the point-held drop should grow with the grid: {drops}"
