"""Physical behaviour of the Warp solver (the twin is checked against it in test_sim_parity)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
import scenes

from dmfd_jax import sim
from dmfd_jax.sim import scripted
from dmfd_jax.sim.model import SELF_COLLISION_FILTER, STENCIL

CFG = scenes.TEST_CLOTH
STEPS_2S = 25  # env steps of 0.08 s


def _stretch(q, model):
    """Max relative elongation of the stretch (+-1) constraints of a grid."""
    n, m = model.ny, model.nx
    g = q.reshape(-1, n, m, 3)
    dx = np.linalg.norm(g[:, :, 1:] - g[:, :, :-1], axis=-1) / float(model.rest[0, 0])
    dz = np.linalg.norm(g[:, 1:, :] - g[:, :-1, :], axis=-1) / float(model.rest[0, 2])
    return max(dx.max(), dz.max()) - 1.0


def test_cloth_hanging_from_two_corners_settles_with_little_stretch():
    model, state = scenes.cloth(height=0.5)
    q = np.asarray(state.particle_q).copy()
    n = model.nx
    # hang it vertically: rows become heights, so it starts unstretched
    g = q.reshape(1, n, n, 3)
    g[..., 1] = 0.5 - (g[..., 2] - g[..., 2].min())
    g[..., 2] = 0.0
    w = np.ones((1, n * n), np.float32)
    w[0, 0] = w[0, n - 1] = 0.0  # the two top corners
    state = sim.make_state(g.reshape(1, -1, 3), state.picker_q, inv_mass=w)
    cfg = dataclasses.replace(sim.CLOTH_CONFIG, iterations=20)
    final, traj = sim.rollout(model, state, jnp.zeros((2 * STEPS_2S, 1, 1, 4)), cfg)
    traj = np.asarray(traj)
    assert _stretch(traj[-1], model) <= 0.10
    # settled: the last env step moves particles by < 1 mm
    assert np.abs(traj[-1] - traj[-2]).max() < 1e-3
    np.testing.assert_array_equal(traj[-1][0, [0, n - 1]], g.reshape(-1, 3)[[0, n - 1]])


def test_flat_cloth_on_ground_stays_flat_and_at_rest():
    model, state = scenes.cloth(height=0.005)
    final, traj = sim.rollout(model, state, jnp.zeros((STEPS_2S, 1, 1, 4)), CFG)
    q = np.asarray(final.particle_q)
    assert np.abs(np.asarray(final.particle_qd)).max() < 1e-3
    np.testing.assert_allclose(q[..., 1], 0.005, atol=1e-4)
    np.testing.assert_allclose(q[..., [0, 2]], np.asarray(state.particle_q)[..., [0, 2]], atol=1e-4)


def test_cloth_dropped_on_table_rests_on_it():
    table = [((0.0, 0.0, 0.0), (0.8, 0.1, 0.8))]
    model, state = scenes.cloth(height=0.2, boxes=table)
    final, _ = sim.rollout(model, state, jnp.zeros((STEPS_2S, 1, 1, 4)), CFG)
    y = np.asarray(final.particle_q)[..., 1]
    top = 0.1 + 0.005
    assert y.min() >= top - 1e-4, "a particle sank into the table"
    assert y.max() <= top + 2e-3, "the cloth did not come to rest on the table"
    assert np.abs(np.asarray(final.particle_qd)).max() < 1e-2


def test_grasped_particle_follows_picker_and_gets_mass_back():
    model, state = scenes.cloth(height=0.005)
    corner = np.asarray(state.particle_q)[0, 0]
    state = state.replace(picker_q=jnp.asarray(corner + np.array([0.0, 0.04, 0.0], np.float32))[None, None])
    lift = scenes.actions(4, 1, 1, (0.3, 0.6, -0.2, 1.0))
    final, traj = sim.rollout(model, state, jnp.asarray(lift), CFG)
    assert int(final.held[0, 0]) == 0
    moved = np.asarray(final.particle_q)[0, 0] - corner
    picker_moved = np.asarray(final.picker_q)[0, 0] - np.asarray(state.picker_q)[0, 0]
    np.testing.assert_allclose(moved, picker_moved, atol=1e-6)
    assert moved[1] > 0.15
    # release: the particle is free again (its mass back) and falls
    release = scenes.actions(3, 1, 1, (0.0, 0.0, 0.0, -1.0))
    after, _ = sim.rollout(model, final, jnp.asarray(release), CFG)
    assert int(after.held[0, 0]) == -1
    assert float(after.inv_mass[0, 0]) == 1.0
    assert float(after.particle_q[0, 0, 1]) < float(final.particle_q[0, 0, 1]) - 0.02


def test_pinned_particles_stay_under_the_pin_box():
    # the diagonal task's layout, scaled to the test cloth: table, pin box over one corner
    r = 0.5 * scenes.SIDE
    pin_c, pin_h = (0.8 * r, 0.12, -0.8 * r), (0.25 * r, 0.04, 0.25 * r)
    boxes = [((0.0, 0.0, 0.0), (0.8, 0.1, 0.8)), (pin_c, pin_h)]
    model, state = scenes.cloth(height=0.1 + 0.005, boxes=boxes)
    state = sim.pin_inside_box(state, pin_c, pin_h)
    pinned = np.asarray(state.inv_mass)[0] == 0
    assert pinned.sum() >= 4
    # drag the opposite corner (+x... -x, +z) away and up
    far = int(np.argmin(np.asarray(state.particle_q)[0, :, 0] - np.asarray(state.particle_q)[0, :, 2]))
    p0 = np.asarray(state.particle_q)[0, far] + np.array([0, 0.03, 0], np.float32)
    state = state.replace(picker_q=jnp.asarray(p0)[None, None])
    final, _ = sim.rollout(model, state, jnp.asarray(scenes.actions(6, 1, 1, (-0.5, 0.5, 0.5, 1.0))), CFG)
    q0, q1 = np.asarray(state.particle_q)[0], np.asarray(final.particle_q)[0]
    np.testing.assert_array_equal(q1[pinned], q0[pinned])
    assert np.abs(q1[~pinned] - q0[~pinned]).max() > 0.05


def _fold_in_half(cfg, n=16):
    """Two pickers grasp the two corners of the -x edge, carry them over a half circle onto the
    +x edge and release. Returns the model, the final positions, which particles were carried,
    and the final state."""
    model, state = scenes.cloth(n=n, height=0.005, num_pickers=2,
                                picker_low=(-0.5, 0.05, -0.5), picker_high=(0.5, 0.45, 0.5))
    q = np.asarray(state.particle_q)[0]
    grasp, target = [0, (n - 1) * n], [n - 1, n * n - 1]  # -x edge corners -> +x edge corners
    # grasp from the sphere's surface (radius + contact distance), as the reference's expert
    # does: a particle released deep inside the sphere would be shot out of it
    offset = np.array([0.0, 0.056, 0.0], np.float32)
    state = state.replace(picker_q=jnp.asarray(q[grasp] + offset)[None],
                          held=jnp.full((1, 2), -1, jnp.int32))
    # a first step that only closes the grippers, then the fold, then release and rise
    close = np.zeros((1, 2, 4), np.float32)
    close[..., 3] = 1.0
    end = q[target] + np.array([0.0, 0.02, 0.0], np.float32)
    carry = scripted.path_to_actions(scripted.fold_path(q[grasp], end, steps=10), cfg)
    plan = np.concatenate([close, carry, scripted.hold_then_release(2)])
    final, _ = sim.rollout(model, state, jnp.asarray(plan[:, None]), cfg)
    col = np.arange(n * n) % n
    return model, np.asarray(final.particle_q)[0], col < n // 2, final


@pytest.mark.slow
def test_self_collision_keeps_folded_layers_apart():
    model, q, moving, final = _fold_in_half(CFG)
    n = model.nx
    # the fold happened: the carried half lies over the other half, which stayed in place
    assert q[moving, 0].mean() > 0.02
    assert np.all(q[moving, 1] > q[~moving, 1].min())
    row, col = np.arange(n * n) // n, np.arange(n * n) % n
    far = (np.abs(row[:, None] - row[None]) > SELF_COLLISION_FILTER) | (
        np.abs(col[:, None] - col[None]) > SELF_COLLISION_FILTER)
    pairs = far & moving[:, None] & ~moving[None]
    d = np.linalg.norm(q[:, None] - q[None], axis=-1)[pairs]
    radius = float(model.self_radius[0])
    assert d.min() >= 0.5 * radius, f"layers {d.min():.4f} m apart, radius {radius:.4f} m"
    # negative control: without self-collision the layers pass through each other
    _, q_off, _, _ = _fold_in_half(dataclasses.replace(CFG, self_collision=False))
    d_off = np.linalg.norm(q_off[:, None] - q_off[None], axis=-1)[pairs]
    assert d_off.min() < 0.5 * radius


def test_stencil_rest_lengths():
    model, _ = scenes.cloth()
    s = scenes.SPACING
    expect = [np.hypot(dc * s, dr * s) for dr, dc, _ in STENCIL]
    np.testing.assert_allclose(np.asarray(model.rest)[0], expect, rtol=1e-6)
    rope, _ = scenes.rope()
    assert float(rope.rest[0, 0]) == pytest.approx(0.5 / 40 * 1.075, rel=1e-6)
    assert float(rope.rest[0, 8]) == pytest.approx(0.5 / 40 * 2 * 1.075, rel=1e-6)


def _rotated_strip(theta: float):
    """A cantilever strip's start and its free part turned rigidly theta down about the clamp's edge."""
    model, state, shape = scripted.cantilever_cloth(10, 0.45, overhang=0.1, clamp=0.1, width=0.1)
    ny, nx, kc = shape
    q0 = np.asarray(state.particle_q)[0].reshape(ny, nx, 3)
    x0 = q0[0, kc, 0]
    qf = q0.copy()
    arm = q0[:, kc:, 0] - x0
    qf[:, kc:, 0] = x0 + arm * np.cos(theta)
    qf[:, kc:, 1] = q0[:, kc:, 1] - arm * np.sin(theta)
    return q0.reshape(-1, 3), qf.reshape(-1, 3), shape, float(arm[0, -1])


def test_cantilever_measures_match_the_standards_fixed_angle_rule():
    # ASTM D1388's fixed-angle instrument reads the bending length as half the overhang at a 41.5 degree chord
    # (c = L / 2, the standard's rounding of its own formula, which gives 0.509 L there)
    q0, qf, shape, length = _rotated_strip(np.radians(41.5))
    m = scripted.cantilever_measures(q0, qf, shape)
    assert m["overhang_m"] == pytest.approx(length, rel=1e-6)
    assert m["chord_angle_deg"] == pytest.approx(41.5, abs=1e-3)
    assert m["tip_drop_m"] == pytest.approx(length * np.sin(np.radians(41.5)), rel=1e-5)
    assert m["bending_length_m"] == pytest.approx(0.5 * length, rel=0.02)
    # a strip that has not drooped has no finite bending length to report; one that swung past vertical none at all
    flat = scripted.cantilever_measures(q0, q0, shape)
    assert flat["chord_angle_deg"] == 0.0 and np.isnan(flat["bending_length_m"])
    assert np.isnan(scripted.cantilever_measures(q0, _rotated_strip(np.radians(100))[1], shape)["bending_length_m"])


def test_cantilever_rejects_a_strip_without_overhang_or_width_and_stiffness_outside_pbds_range():
    for kw in (dict(overhang=0.0), dict(clamp=-0.1), dict(width=0.0), dict(stiffness=(0.8, 0.9, 2.0))):
        args = {"overhang": 0.1, "clamp": 0.04, "width": 0.08, **kw}
        with pytest.raises(ValueError, match="cantilever needs|stiffness must be in"):
            scripted.cantilever_cloth(40, 0.74375, **args)


def test_cantilever_droops_less_with_stiffer_bending_and_the_clamp_holds():
    cfg = dataclasses.replace(sim.CLOTH_CONFIG, damping=10.0, sleep_speed=0.0)
    lengths = []
    for bend in (1.0, 0.02):
        model, state, shape = scripted.cantilever_cloth(20, 0.5, overhang=0.1, clamp=0.06, width=0.08,
                                                        stiffness=(0.8, 0.9, bend))
        final, _ = sim.rollout(model, state, jnp.zeros((30, 1, 1, 4)), cfg)
        q0, qf = np.asarray(state.particle_q)[0], np.asarray(final.particle_q)[0]
        clamped = np.asarray(state.inv_mass)[0] == 0
        np.testing.assert_array_equal(qf[clamped], q0[clamped])
        m = scripted.cantilever_measures(q0, qf, shape)
        assert 0.0 < m["chord_angle_deg"] < 90.0, m
        lengths.append(m["bending_length_m"])
    assert lengths[0] > 1.2 * lengths[1], lengths
