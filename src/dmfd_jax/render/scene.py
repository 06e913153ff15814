"""What to draw, per env: a cloth mesh or a rope, picker spheres, boxes, and a floor.

A :class:`Scene` is a frozen pytree. Its arrays carry a leading env axis ``E``; the grid
dimensions, radii and the :class:`Style` (colours, light, floor) are static, so changing them
recompiles but they cost nothing per frame.

Geometry conventions (the simulator's, :mod:`dmfd_jax.sim.model`):

* particles form a ``ny x nx`` grid, index ``i = row * nx + col``; ``ny == 1`` is a rope.
* a cloth is drawn as its grid's triangle mesh, two triangles per cell split along the
  (row, col+1)-(row+1, col) diagonal and wound so that the *front* normal is +y for the flat
  initial grid (x = col * spacing, z = row * spacing). The front colour shows where that
  normal faces the camera, the back colour elsewhere (a fold shows the back).
* a rope is drawn as capsules of ``rope_radius`` between consecutive particles (a tube with
  rounded joints, like FleX's extruded rope).
* pickers are spheres of ``picker_radius``; boxes are axis-aligned (table, pin box).
* the floor is the plane y = 0 with a checkerboard of ``floor_tile`` metres.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct

RGB = tuple[float, float, float]


def _scaled(c: RGB, s: float = 1.5) -> RGB:
    return tuple(min(1.0, s * v) for v in c)  # FleX multiplies its palette by 1.5, then clamps


# SoftGym's PyFlex palette (bindings/main.cpp g_colors); cloth front g_colors[4]*1.5, back
# g_colors[3]*1.5, rope g_colors[0]*1.5 (spec reference_setup.md 1a/1b).
FLEX_COLORS: tuple[RGB, ...] = (
    (0.000, 0.500, 1.000), (0.875, 0.782, 0.051), (0.800, 0.100, 0.100),
    (0.673, 0.111, 0.000), (0.612, 0.194, 0.394),
)


@dataclasses.dataclass(frozen=True)
class Style:
    """Colours (linear RGB in [0, 1]) and lighting. Frozen and hashable: it is static.

    cloth_front / cloth_back: the two sides of the cloth mesh
    rope:                     rope tube colour
    picker:                   picker spheres (white, as in SoftGym)
    floor_a / floor_b:        checkerboard tiles; floor_tile is the tile size (m)
    sky:                      rays that hit nothing
    light_dir:                direction *towards* the light (normalised in the kernel)
    ambient:                  shade = colour * (ambient + (1 - ambient) * max(0, n . l)); lit
                              from one fixed directional light, no shadows
    """

    cloth_front: RGB = _scaled(FLEX_COLORS[4])
    cloth_back: RGB = _scaled(FLEX_COLORS[3])
    rope: RGB = _scaled(FLEX_COLORS[0])
    picker: RGB = (1.0, 1.0, 1.0)
    floor_a: RGB = (0.62, 0.62, 0.62)
    floor_b: RGB = (0.42, 0.42, 0.42)
    floor_tile: float = 0.1
    sky: RGB = (0.0, 0.0, 0.0)
    light_dir: RGB = (0.3, 1.0, 0.5)
    ambient: float = 0.4

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and len(v) != 3:
                raise ValueError(f"Style.{f.name} must be an (r, g, b) triple, got {v!r}")
        if not self.floor_tile > 0:
            raise ValueError(f"Style.floor_tile must be > 0 m, got {self.floor_tile}")
        if not 0.0 <= self.ambient <= 1.0:
            raise ValueError(f"Style.ambient must be in [0, 1], got {self.ambient}")
        if float(np.linalg.norm(self.light_dir)) == 0.0:
            raise ValueError("Style.light_dir must be non-zero")


DEFAULT_BOX_COLOR: RGB = (0.55, 0.55, 0.6)


@struct.dataclass
class Scene:
    """particle_q: [E, N, 3] particle positions (m), N = nx * ny
    picker_q:     [E, P, 3] picker sphere centres (m); P may be 0
    box_center:   [E, B, 3] axis-aligned box centres (m); B may be 0
    box_half:     [E, B, 3] box half extents (m)
    box_color:    [E, B, 3] box colours, linear RGB in [0, 1]
    nx, ny:       grid columns / rows (static); ny == 1 draws a rope
    rope_radius:  rope tube radius (m) (static)
    picker_radius: picker sphere radius (m) (static)
    style:        colours and light (static)
    """

    particle_q: jnp.ndarray
    picker_q: jnp.ndarray
    box_center: jnp.ndarray
    box_half: jnp.ndarray
    box_color: jnp.ndarray
    nx: int = struct.field(pytree_node=False)
    ny: int = struct.field(pytree_node=False)
    rope_radius: float = struct.field(pytree_node=False, default=0.0125)
    picker_radius: float = struct.field(pytree_node=False, default=0.05)
    style: Style = struct.field(pytree_node=False, default=Style())

    @property
    def num_envs(self) -> int:
        return int(self.particle_q.shape[0])

    @property
    def is_rope(self) -> bool:
        return self.ny == 1

    @property
    def num_primitives(self) -> int:
        """Triangles (cloth) or capsules (rope) drawn from the particles."""
        if self.is_rope:
            return self.nx - 1
        return 2 * (self.nx - 1) * (self.ny - 1)


def _shape(x) -> tuple:
    return tuple(getattr(x, "shape", np.shape(x)))


def check_scene(scene: Scene) -> None:
    """Raise ValueError naming the offending field if the scene's shapes do not fit together."""
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a dmfd_jax.render.Scene, got {type(scene).__name__}")
    nx, ny = scene.nx, scene.ny
    if not (isinstance(nx, int) and isinstance(ny, int)) or nx < 2 or ny < 1:
        raise ValueError(f"scene.nx, scene.ny must be ints with nx >= 2, ny >= 1; got nx={nx}, ny={ny}")
    q = _shape(scene.particle_q)
    if len(q) != 3 or q[2] != 3 or q[1] != nx * ny or q[0] < 1:
        raise ValueError(f"scene.particle_q must have shape [E, nx*ny={nx * ny}, 3], got {q}")
    e = q[0]
    p = _shape(scene.picker_q)
    if len(p) != 3 or p[0] != e or p[2] != 3:
        raise ValueError(f"scene.picker_q must have shape [E={e}, P, 3], got {p}")
    b = _shape(scene.box_center)
    if len(b) != 3 or b[0] != e or b[2] != 3:
        raise ValueError(f"scene.box_center must have shape [E={e}, B, 3], got {b}")
    for name in ("box_half", "box_color"):
        s = _shape(getattr(scene, name))
        if s != b:
            raise ValueError(f"scene.{name} must have the shape of box_center {b}, got {s}")
    if not scene.rope_radius > 0 or not scene.picker_radius > 0:
        raise ValueError(f"scene.rope_radius and picker_radius must be > 0 m, got "
                         f"{scene.rope_radius}, {scene.picker_radius}")


def make_scene(
    particle_q,
    nx: int,
    ny: int,
    picker_q=None,
    boxes=None,
    box_color=DEFAULT_BOX_COLOR,
    rope_radius: float = 0.0125,
    picker_radius: float = 0.05,
    style: Style | None = None,
) -> Scene:
    """Build a checked :class:`Scene` (float32 leaves).

    particle_q: [E, nx*ny, 3] (m). picker_q: [E, P, 3] or None (no pickers).
    boxes: None, a list of (center, half) pairs shared by all envs (as sim.model.cloth_model
    takes), or a pair of [E, B, 3] arrays. box_color: one RGB, [B, 3], or [E, B, 3].
    ``rope_radius`` default: FleX draws the rope at radius 0.025 x g_ropeScale 0.5.
    """
    q = jnp.asarray(particle_q, jnp.float32)
    if q.ndim != 3:
        raise ValueError(f"particle_q must have shape [E, nx*ny, 3], got {q.shape}")
    e = q.shape[0]
    pk = jnp.zeros((e, 0, 3), jnp.float32) if picker_q is None else jnp.asarray(picker_q, jnp.float32)
    if boxes is None or (isinstance(boxes, (list, tuple)) and len(boxes) == 0):
        bc = bh = jnp.zeros((e, 0, 3), jnp.float32)
    else:
        if np.ndim(boxes[0]) == 3:  # a pair of [E, B, 3] arrays
            bc, bh = (jnp.asarray(b, jnp.float32) for b in boxes)
        else:  # a list of (center, half) pairs shared by all envs
            c = np.asarray([bx[0] for bx in boxes], np.float32)
            h = np.asarray([bx[1] for bx in boxes], np.float32)
            if c.ndim != 2 or c.shape[1] != 3 or c.shape != h.shape:
                raise ValueError(f"boxes must be (center, half) pairs of 3-vectors, got {c.shape}, {h.shape}")
            bc = jnp.broadcast_to(jnp.asarray(c), (e, *c.shape))
            bh = jnp.broadcast_to(jnp.asarray(h), (e, *h.shape))
    col = np.asarray(box_color, np.float32)
    try:
        bcol = jnp.asarray(np.broadcast_to(col, bc.shape))
    except ValueError as err:
        raise ValueError(f"box_color must broadcast to [E, B, 3] = {bc.shape}, got {col.shape}") from err
    scene = Scene(particle_q=q, picker_q=pk, box_center=bc, box_half=bh, box_color=bcol,
                  nx=int(nx), ny=int(ny), rope_radius=float(rope_radius),
                  picker_radius=float(picker_radius), style=style or Style())
    check_scene(scene)
    return scene


__all__ = ["Scene", "Style", "make_scene", "check_scene", "FLEX_COLORS", "DEFAULT_BOX_COLOR"]
