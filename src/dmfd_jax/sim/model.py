"""Static description of a batch of deformable objects: topology, rest lengths, obstacles, pickers.

Cloth and rope share one topology: a regular grid of ``ny x nx`` particles (a rope is a
``1 x 41`` grid), particle index ``i = row * nx + col``. Constraints are the fixed grid
stencil of :data:`STENCIL` (stretch to +-1 neighbours, shear to diagonals, bending to +-2),
so no constraint list is stored and every solver pass is a gather with no atomics: the
result does not depend on thread order, which keeps Warp and the pure-JAX twin in step and
the CPU backend bitwise deterministic.

Every array has a leading env axis ``E``; rest lengths are per env so that cloths of
different physical sizes (Cloth Fold samples 0.375-0.74 m per side) batch together at one
particle count.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from flax import struct

# (d_row, d_col, kind) for the 12 stencil neighbours; kind 0 stretch, 1 shear, 2 bend.
# The order is part of the numerics: both backends accumulate corrections in this order.
STENCIL: tuple[tuple[int, int, int], ...] = (
    (0, 1, 0), (0, -1, 0), (1, 0, 0), (-1, 0, 0),
    (1, 1, 1), (1, -1, 1), (-1, 1, 1), (-1, -1, 1),
    (0, 2, 2), (0, -2, 2), (2, 0, 2), (-2, 0, 2),
)
NUM_STENCIL = len(STENCIL)
# The XPBD solver (SimConfig.solver = "xpbd") keeps the first 8 entries (stretch, shear) as distance
# constraints and replaces the +-2 distance entries by grid-line bending: per direction
# (d_row, d_col, the +-2 stencil entry whose stiffness > 0 enables it), one constraint on each
# particle triple (i - d, i, i + d). Each particle holds a multiplier for each constraint it is in:
# the 8 stencil entries, then per direction the bends centred on it, on its +1 and on its -1 neighbour.
NUM_XPBD_STENCIL = 8
BEND_DIRECTIONS: tuple[tuple[int, int, int], ...] = ((0, 1, 8), (1, 0, 10))
NUM_XPBD_SLOTS = NUM_XPBD_STENCIL + 3 * len(BEND_DIRECTIONS)
# The Gauss-Seidel sweep of that XPBD solver (SimConfig.xpbd_sweep = "gauss_seidel") stores each
# constraint once, with the particle it starts at: (d_row, d_col, stencil entry that enables it (> 0)
# and holds its rest length, kind 0 distance / 1 bend). A distance constraint joins i and i + d, a
# bend is centred on i (i - d, i, i + d). The slot's colours are the residues of the owner's column
# (axis 1) or row (axis 0) modulo ``period``: constraints of one colour share no particle, so a colour
# is one race-free parallel launch, and the sweep runs the colours in this order.
XPBD_GS_SLOTS: tuple[tuple[int, int, int, int, int, int], ...] = (
    # (d_row, d_col, stencil entry, kind, axis, period)
    (0, 1, 0, 0, 1, 2),
    (1, 0, 2, 0, 0, 2),
    (1, 1, 4, 0, 0, 2),
    (1, -1, 5, 0, 0, 2),
    (0, 1, 8, 1, 1, 3),
    (1, 0, 10, 1, 0, 3),
)
NUM_XPBD_GS_SLOTS = len(XPBD_GS_SLOTS)
# Particles this close in the grid (|d_row| <= 2 and |d_col| <= 2) never self-collide: they
# are held apart by the stencil constraints already (FleX's self-collide filter does the same).
SELF_COLLISION_FILTER = 2
# A box far below the floor, used to pad scenes without obstacles (kernels need >= 1 box).
_NO_BOX_CENTER = (0.0, -100.0, 0.0)
_NO_BOX_HALF = (0.01, 0.01, 0.01)


@struct.dataclass
class Model:
    """Per-env static data. Shapes use E = envs, B = boxes (>= 1), K = 12 stencil entries.

    rest:             [E, K] rest length of each stencil constraint (m)
    stiffness:        [E, K] PBD stiffness in [0, 1] of each stencil constraint
    contact_radius:   [E] particle-vs-shape collision distance (m): ground, boxes, pickers
    self_radius:      [E] particle-particle self-collision distance (m); 0 disables
    box_center:       [E, B, 3] static boxes (table, pin box) centres (m)
    box_half:         [E, B, 3] box half extents (m)
    picker_radius:    [E] picker sphere radius (m), pushes particles
    pick_distance:    [E] grasp reach: threshold + picker radius + particle radius (m)
    picker_low:       [E, 3] lowest allowed picker centre (m), radius already applied
    picker_high:      [E, 3] highest allowed picker centre (m)
    nx, ny:           grid columns / rows (static)
    """

    rest: jnp.ndarray
    stiffness: jnp.ndarray
    contact_radius: jnp.ndarray
    self_radius: jnp.ndarray
    box_center: jnp.ndarray
    box_half: jnp.ndarray
    picker_radius: jnp.ndarray
    pick_distance: jnp.ndarray
    picker_low: jnp.ndarray
    picker_high: jnp.ndarray
    nx: int = struct.field(pytree_node=False)
    ny: int = struct.field(pytree_node=False)

    @property
    def num_envs(self) -> int:
        return int(self.rest.shape[0])

    @property
    def num_particles(self) -> int:
        return self.nx * self.ny


def grid_rest_lengths(spacing_x, spacing_z) -> np.ndarray:
    """Rest lengths [E, 12] of the stencil for per-env grid spacings (m)."""
    sx = np.asarray(spacing_x, np.float64).reshape(-1)
    sz = np.asarray(spacing_z, np.float64).reshape(-1)
    cols = [np.hypot(dc * sx, dr * sz) for dr, dc, _ in STENCIL]
    return np.stack(cols, axis=-1).astype(np.float32)


def _broadcast(value, n: int, shape: tuple[int, ...] = ()) -> jnp.ndarray:
    arr = np.asarray(value, np.float32)
    return jnp.asarray(np.broadcast_to(arr, (n, *shape)).copy())


def _boxes(boxes, n: int):
    """boxes: None, a list of (center, half) pairs shared by all envs, or arrays [E, B, 3] x 2."""
    if boxes is None or (isinstance(boxes, (list, tuple)) and len(boxes) == 0):
        boxes = [(_NO_BOX_CENTER, _NO_BOX_HALF)]
    if isinstance(boxes, (list, tuple)) and not hasattr(boxes[0], "shape"):
        c = np.asarray([b[0] for b in boxes], np.float32)
        h = np.asarray([b[1] for b in boxes], np.float32)
        return _broadcast(c, n, c.shape), _broadcast(h, n, h.shape)
    c, h = (np.asarray(b, np.float32) for b in boxes)
    if c.ndim != 3 or c.shape[0] != n or c.shape != h.shape or c.shape[-1] != 3:
        raise ValueError(f"boxes must be arrays of shape [E={n}, B, 3]; got {c.shape} and {h.shape}")
    return jnp.asarray(c), jnp.asarray(h)


# the reference scene's FleX ClothStiff in PBD units, (stretch, shear, bend)
REFERENCE_STIFFNESS = (0.8, 0.9, 1.0)


def cloth_model(
    num_envs: int,
    nx: int,
    ny: int,
    spacing_x=0.00625,
    spacing_z=0.00625,
    stiffness=REFERENCE_STIFFNESS,
    contact_radius: float = 0.005,
    self_radius=None,
    boxes=None,
    picker_radius: float = 0.05,
    pick_distance: float = 0.005 + 0.05 + 0.00625,
    picker_low=(-0.35, 0.05, -0.35),
    picker_high=(0.35, 0.45, 0.35),
) -> Model:
    """A batch of rectangular cloths of ``ny x nx`` particles.

    ``stiffness`` is (stretch, shear, bend) in PBD units, the reference FleX values
    (ClothStiff = [stretch 0.8, bend 1.0, shear 0.9]). ``spacing_*`` may be per env (m).
    ``self_radius`` defaults to the grid spacing: at coarse resolutions the two layers of a
    fold must stay at least ~0.7 spacing apart or particles slip through the other layer's
    grid cells (a particle over a cell centre is 0.71 spacing from its corners).
    """
    if nx < 3 or ny < 3:
        raise ValueError(f"a cloth needs at least 3 x 3 particles, got nx={nx}, ny={ny}")
    sx = np.broadcast_to(np.asarray(spacing_x, np.float32), (num_envs,))
    sz = np.broadcast_to(np.asarray(spacing_z, np.float32), (num_envs,))
    if not all(0.0 <= k <= 1.0 for k in stiffness):  # PBD's per-pass fraction (XPBD reads only which are > 0)
        raise ValueError(f"PBD stiffness must be in [0, 1], got {tuple(stiffness)}")
    stretch, shear, bend = stiffness
    stiff = np.asarray([[stretch, shear, bend][kind] for _, _, kind in STENCIL], np.float32)
    if self_radius is None:
        self_radius = 0.5 * (sx + sz)
    bc, bh = _boxes(boxes, num_envs)
    return Model(
        rest=jnp.asarray(grid_rest_lengths(sx, sz)),
        stiffness=_broadcast(stiff, num_envs, stiff.shape),
        contact_radius=_broadcast(contact_radius, num_envs),
        self_radius=_broadcast(self_radius, num_envs),
        box_center=bc,
        box_half=bh,
        picker_radius=_broadcast(picker_radius, num_envs),
        pick_distance=_broadcast(pick_distance, num_envs),
        picker_low=_broadcast(picker_low, num_envs, (3,)),
        picker_high=_broadcast(picker_high, num_envs, (3,)),
        nx=int(nx),
        ny=int(ny),
    )


def rope_model(
    num_envs: int,
    num_particles: int = 41,
    length: float = 0.5,
    slack: float = 0.075,
    stiffness=(0.9, 0.4),
    contact_radius: float = 0.001,
    boxes=None,
    picker_radius: float = 0.02,
    pick_distance: float = 0.005 + 0.02 + 0.025,
    picker_low=(-0.33, 0.02, -0.33),
    picker_high=(0.33, 0.28, 0.33),
) -> Model:
    """A batch of ropes (the reference: 41 particles over 0.5 m, 7.5 % slack in every spring).

    ``stiffness`` is (stretch, bend); the reference bend springs join i-1 and i+1 with
    stiffness 0.8 x 0.5 = 0.4. Rest lengths are (1 + slack) x the spacing, as in FleX's
    ``CreateRope``: a straight rope relaxes to (1 + slack) x ``length``.
    """
    if num_particles < 3:
        raise ValueError(f"a rope needs at least 3 particles, got {num_particles}")
    spacing = length / (num_particles - 1)
    rest = grid_rest_lengths(np.full(num_envs, spacing * (1.0 + slack)), np.full(num_envs, 1.0))
    stretch, bend = stiffness
    # Only horizontal stencil entries exist in a 1-row grid; the others are never valid.
    stiff = np.asarray([[stretch, 0.0, bend][kind] if dr == 0 else 0.0 for dr, _, kind in STENCIL],
                       np.float32)
    bc, bh = _boxes(boxes, num_envs)
    return Model(
        rest=jnp.asarray(rest),
        stiffness=_broadcast(stiff, num_envs, stiff.shape),
        contact_radius=_broadcast(contact_radius, num_envs),
        self_radius=_broadcast(0.0, num_envs),
        box_center=bc,
        box_half=bh,
        picker_radius=_broadcast(picker_radius, num_envs),
        pick_distance=_broadcast(pick_distance, num_envs),
        picker_low=_broadcast(picker_low, num_envs, (3,)),
        picker_high=_broadcast(picker_high, num_envs, (3,)),
        nx=int(num_particles),
        ny=1,
    )


def flat_grid_positions(nx: int, ny: int, spacing_x, spacing_z, height: float = 0.0,
                        center=(0.0, 0.0)) -> np.ndarray:
    """Positions [E, ny*nx, 3] of flat grids in the xz plane centred at ``center`` (m)."""
    sx = np.asarray(spacing_x, np.float32).reshape(-1, 1, 1)
    sz = np.asarray(spacing_z, np.float32).reshape(-1, 1, 1)
    cols = np.arange(nx, dtype=np.float32)[None, None, :] - 0.5 * (nx - 1)
    rows = np.arange(ny, dtype=np.float32)[None, :, None] - 0.5 * (ny - 1)
    e = max(sx.shape[0], sz.shape[0])
    x = np.broadcast_to(cols * sx, (e, ny, nx)) + center[0]
    z = np.broadcast_to(rows * sz, (e, ny, nx)) + center[1]
    y = np.full((e, ny, nx), height, np.float32)
    return np.stack([x, y, z], -1).reshape(e, ny * nx, 3).astype(np.float32)


def spacing_for(side_length: float, count: int) -> float:
    """Grid spacing that spans ``side_length`` metres with ``count`` particles."""
    return side_length / max(count - 1, 1)


def reference_count(side_length: float, spacing: float = 0.00625) -> int:
    """Particles per side of the reference FleX scene (spacing 0.00625 m)."""
    return int(math.floor(side_length / spacing + 1e-6)) + 1
