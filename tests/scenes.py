"""Small scenes shared by the simulator tests (kept small: CI has 2 CPU cores)."""

from __future__ import annotations

import dataclasses

import numpy as np

from dmfd_jax import sim

CLOTH_N = 12
SIDE = 0.3
SPACING = sim.spacing_for(SIDE, CLOTH_N)
# Fewer passes than the reference: these tests check the mechanics, not convergence.
TEST_CLOTH = dataclasses.replace(sim.CLOTH_CONFIG, iterations=8)
TEST_ROPE = sim.ROPE_CONFIG


def cloth(num_envs=1, n=CLOTH_N, height=0.005, boxes=None, picker=None, num_pickers=1, **kw):
    s = sim.spacing_for(SIDE, n)
    model = sim.cloth_model(num_envs, n, n, spacing_x=s, spacing_z=s, boxes=boxes, **kw)
    q = np.repeat(sim.flat_grid_positions(n, n, s, s, height=height), num_envs, 0)
    if picker is None:
        picker = np.tile(np.array([[0.6, 0.3, 0.6]], np.float32), (num_envs, num_pickers, 1))
    return model, sim.make_state(q, picker)


def folded_cloth(num_envs=1, n=CLOTH_N, gap_frac=0.6):
    """A cloth whose upper half (rows >= n/2) lies folded over the lower half, ``gap_frac``
    spacings above it: self-collision is active from the first step."""
    model, state = cloth(num_envs, n)
    q = np.asarray(state.particle_q).reshape(num_envs, n, n, 3).copy()
    half = n // 2
    s = sim.spacing_for(SIDE, n)
    for r in range(half, n):
        mirror = n - 1 - r
        q[:, r, :, 0] = q[:, mirror, :, 0]
        q[:, r, :, 2] = q[:, mirror, :, 2] + 0.1 * s
        q[:, r, :, 1] = q[:, mirror, :, 1] + gap_frac * s * (1 + (r - half) * 0.05)
    return model, state.replace(particle_q=np.asarray(q.reshape(num_envs, n * n, 3)))


def rope(num_envs=1, n=41, height=0.05):
    model = sim.rope_model(num_envs, n)
    q = np.zeros((num_envs, n, 3), np.float32)
    q[..., 0] = np.linspace(-0.25, 0.25, n)
    q[..., 1] = height
    picker = np.stack([q[:, 0], q[:, -1]], 1) + np.array([0.0, 0.015, 0.0], np.float32)
    return model, sim.make_state(q, picker, inv_mass=2.0)


def actions(num_steps, num_envs, num_pickers, value):
    a = np.zeros((num_steps, num_envs, num_pickers, 4), np.float32)
    a[...] = np.asarray(value, np.float32)
    return a
