"""Open-loop picker motions for tests, studies and demos (not task experts), and the hanging-cloth
scene that the resolution tests and study share.

A grasped particle moves exactly with its picker, so a waypoint path for the particle is a
picker path: action = displacement / (steps_per_action x picker_speed), clipped to [-1, 1].
"""

from __future__ import annotations

import numpy as np

from .model import Model, cloth_model, flat_grid_positions, spacing_for
from .state import SimConfig, SimState, make_state


def path_to_actions(waypoints: np.ndarray, cfg: SimConfig, pick: float = 1.0) -> np.ndarray:
    """waypoints [T+1, P, 3] (m) -> actions [T, P, 4]. Raises if a leg is too long for one step."""
    w = np.asarray(waypoints, np.float32)
    reach = cfg.steps_per_action * cfg.picker_speed
    delta = np.diff(w, axis=0) / reach
    if np.abs(delta).max() > 1.0 + 1e-5:
        raise ValueError(f"a waypoint leg exceeds {reach:.3f} m per axis per env step")
    pickc = np.full(delta.shape[:-1] + (1,), pick, np.float32)
    return np.concatenate([np.clip(delta, -1.0, 1.0), pickc], -1)


def fold_path(start: np.ndarray, end: np.ndarray, steps: int, lift: float = 0.0) -> np.ndarray:
    """Waypoints [steps+1, P, 3] that carry grasp points from ``start`` to ``end`` [P, 3] over a
    half circle about their midpoints' axis (the fold line), so the carried part of the cloth is
    never pulled taut. ``lift`` adds extra height at mid-fold (m)."""
    start = np.asarray(start, np.float32)
    end = np.asarray(end, np.float32)
    mid = 0.5 * (start + end)
    half = 0.5 * (start - end)
    theta = np.linspace(0.0, np.pi, steps + 1, dtype=np.float32)[:, None, None]
    radius = np.linalg.norm(half[..., [0, 2]], axis=-1, keepdims=True)[None]
    pos = mid[None] + np.cos(theta) * half[None]
    pos[..., 1:2] = (mid[None, :, 1:2] + np.sin(theta) * (radius + lift)).astype(np.float32)
    return pos


def hold_then_release(num_pickers: int, release_steps: int = 2, rise_steps: int = 3,
                      rise: float = 0.3) -> np.ndarray:
    """Actions [T, P, 4]: open the grippers, then move the pickers straight up."""
    a = np.zeros((release_steps + rise_steps, num_pickers, 4), np.float32)
    a[..., 3] = -1.0
    a[release_steps:, :, 1] = rise
    return a


def hanging_cloth(n: int, side: float, top: float = 1.0) -> tuple[Model, SimState]:
    """A square cloth of n x n particles hung by its two top corners at height ``top`` (m),
    vertical in the xy plane and unstretched at the start; the picker is parked out of reach."""
    s = spacing_for(side, n)
    model = cloth_model(1, n, n, spacing_x=s, spacing_z=s)
    g = flat_grid_positions(n, n, s, s, height=top).reshape(1, n, n, 3)
    g[..., 1] = top - (g[..., 2] - g[..., 2].min())
    g[..., 2] = 0.0
    w = np.ones((1, n * n), np.float32)
    w[0, 0] = w[0, n - 1] = 0.0
    return model, make_state(g.reshape(1, -1, 3), np.array([[[2.0, 2.0, 2.0]]], np.float32), inv_mass=w)


def middle(n: int) -> list[int]:
    """The middle index of n (odd), or the two middle ones (even)."""
    return [n // 2] if n % 2 else [n // 2 - 1, n // 2]
