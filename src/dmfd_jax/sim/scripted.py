"""Open-loop picker motions for tests, studies and demos (not task experts), and the hanging-cloth and
cantilever scenes that the resolution tests and study share.

A grasped particle moves exactly with its picker, so a waypoint path for the particle is a
picker path: action = displacement / (steps_per_action x picker_speed), clipped to [-1, 1].
"""

from __future__ import annotations

import numpy as np

from .model import REFERENCE_STIFFNESS, Model, cloth_model, flat_grid_positions, spacing_for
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


def hanging_cloth(n: int, side: float, top: float = 1.0, clip: float = 0.0) -> tuple[Model, SimState]:
    """A square cloth of n x n particles hung by its two top corners at height ``top`` (m),
    vertical in the xy plane and unstretched at the start; the picker is parked out of reach.

    ``clip`` (m): each corner is held by a clip that pins every particle within ``clip`` of it along
    both grid axes; 0 pins the corner particle alone. A membrane held at a point is ill-posed: the
    stretch around the point grows like log(side / spacing), so refining the grid of the same material
    lets a point-hung cloth sag further without bound. A clip of fixed physical size is the same
    support at every resolution (keep it at least one spacing of the coarsest grid compared)."""
    s = spacing_for(side, n)
    model = cloth_model(1, n, n, spacing_x=s, spacing_z=s)
    g = flat_grid_positions(n, n, s, s, height=top).reshape(1, n, n, 3)
    g[..., 1] = top - (g[..., 2] - g[..., 2].min())
    g[..., 2] = 0.0
    k = int(np.floor(clip / s + 1e-6)) + 1  # rows and columns under each clip
    w = np.ones((1, n, n), np.float32)
    w[0, :k, :k] = w[0, :k, n - k:] = 0.0
    return model, make_state(g.reshape(1, -1, 3), np.array([[[2.0, 2.0, 2.0]]], np.float32),
                             inv_mass=w.reshape(1, -1))


def middle(n: int) -> list[int]:
    """The middle index of n (odd), or the two middle ones (even)."""
    return [n // 2] if n % 2 else [n // 2 - 1, n // 2]


# the inner reference points of a hanging cloth's top edge, as a fraction of the side from each corner
HANG_INNER = 0.125


def _row_height(row: np.ndarray, frac: float) -> float:
    """Height (m) of a grid row [n, 3] at ``frac`` of its length from each end (linear between
    particles), the mean of the two ends."""
    n = row.shape[0]
    t = frac * (n - 1)
    i = min(int(np.floor(t)), n - 2)
    a = t - i
    left = (1.0 - a) * row[i, 1] + a * row[i + 1, 1]
    right = (1.0 - a) * row[n - 1 - i, 1] + a * row[n - 2 - i, 1]
    return float(0.5 * (left + right))


def hang_measures(q0: np.ndarray, qf: np.ndarray, n: int, inner: float = HANG_INNER) -> dict[str, float]:
    """Sag of a :func:`hanging_cloth` from its start ``q0`` to ``qf`` (positions [n * n, 3]), in m:
    ``top_sag_m`` the drop of the top edge's middle below the corners, ``inner_sag_m`` its drop below
    the top edge's points ``inner`` x side in from the corners, ``bottom_drop_m`` the drop of the bottom
    edge's middle below its start.

    Hung at a point (``clip`` 0), a membrane stretches around the point by a term that grows like
    log(side / spacing), so even a converged solver's ``top_sag_m`` grows with the grid; away from the
    corners that term is a rigid drop of the whole cloth, which ``inner_sag_m`` subtracts out."""
    q0 = np.asarray(q0).reshape(n, n, 3)
    qf = np.asarray(qf).reshape(n, n, 3)
    mid = middle(n)
    return {"top_sag_m": float(q0[0, mid, 1].mean() - qf[0, mid, 1].mean()),
            "inner_sag_m": float(_row_height(qf[0], inner) - qf[0, mid, 1].mean()),
            "bottom_drop_m": float(q0[-1, mid, 1].mean() - qf[-1, mid, 1].mean())}


def cantilever_cloth(n: int, side: float, overhang: float, clamp: float, width: float, height: float = 0.5,
                     stiffness=REFERENCE_STIFFNESS) -> tuple[Model, SimState, tuple[int, int, int]]:
    """A flat strip of the cloth of n x n particles over ``side`` (its spacing), clamped along one edge and
    sticking out ``overhang`` m beyond the clamp, ``height`` m over the ground; the picker is parked out of reach.
    ``stiffness``: PBD (stretch, shear, bend) as :func:`cloth_model`. Returns the model, the state and the strip's
    (rows, columns, last clamped column).

    The fabric cantilever test (ASTM D1388): the droop of a strip's free edge under its own weight measures its
    bending stiffness alone, which PBD's bend constraints set per grid hinge, so it shows how the material depends
    on the grid. The clamp pins every particle within ``clamp`` m of the strip's back edge (keep it at least two
    spacings of the coarsest grid compared, so the +-2 bend constraints are clamped too); ``width`` (m, across the
    strip) only needs to be wide enough that the middle row is not an edge. The overhang is rounded to the grid:
    :func:`cantilever_measures` reports the one simulated."""
    s = spacing_for(side, n)
    kc = int(round(clamp / s))
    nx = kc + 1 + int(round(overhang / s))
    ny = int(round(width / s)) + 1
    if clamp < 0 or nx - 1 - kc < 1 or ny < 3:
        raise ValueError(f"a cantilever needs clamp >= 0, an overhang and a width of at least 1 and 2 spacings "
                         f"({s:.4f} m), got clamp {clamp}, overhang {overhang}, width {width}")
    model = cloth_model(1, nx, ny, spacing_x=s, spacing_z=s, stiffness=stiffness)
    q = flat_grid_positions(nx, ny, s, s, height=height).reshape(1, ny, nx, 3)
    w = np.ones((1, ny, nx), np.float32)
    w[0, :, :kc + 1] = 0.0
    return model, make_state(q.reshape(1, -1, 3), np.array([[[2.0, 2.0, 2.0]]], np.float32),
                             inv_mass=w.reshape(1, -1)), (ny, nx, kc)


def cantilever_measures(q0: np.ndarray, qf: np.ndarray, shape: tuple[int, int, int]) -> dict[str, float]:
    """Droop of a :func:`cantilever_cloth` of ``shape`` (its rows, columns, last clamped column) from its start
    ``q0`` to ``qf`` (positions [rows * columns, 3]), in m and degrees,
    on the strip's middle row(s): ``overhang_m`` the free length simulated, ``tip_drop_m`` the free edge's drop,
    ``tip_reach_m`` its horizontal distance from the clamp's edge, ``chord_angle_deg`` the angle below horizontal of
    the line from the clamp's edge to the tip, and ``bending_length_m`` the standard's
    c = L (cos(theta / 2) / (8 tan theta))^(1/3) (L the overhang, theta the chord angle), a length that grows with
    the bending stiffness (c^3 = B / w, w the weight per area) and does not depend on L for a uniform strip; NaN for
    a strip that has not drooped or has swung past the vertical (theta 0 or over 90 degrees: not settled)."""
    ny, nx, kc = shape
    q0 = np.asarray(q0).reshape(ny, nx, 3)[middle(ny)]
    qf = np.asarray(qf).reshape(ny, nx, 3)[middle(ny)]
    length = float(np.mean(q0[:, -1, 0] - q0[:, kc, 0]))
    drop = float(np.mean(q0[:, -1, 1] - qf[:, -1, 1]))
    reach = float(np.mean(qf[:, -1, 0] - qf[:, kc, 0]))
    theta = float(np.arctan2(drop, reach))
    bend = length * (np.cos(theta / 2) / (8 * np.tan(theta))) ** (1 / 3) if 0 < theta < np.pi / 2 else float("nan")
    return {"overhang_m": length, "tip_drop_m": drop, "tip_reach_m": reach,
            "chord_angle_deg": float(np.degrees(theta)), "bending_length_m": float(bend)}
