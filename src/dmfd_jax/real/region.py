"""Where the workspace is in the image: pinhole projection with the renderer's camera model, and
the table-top outline of a task (what a real user clicks: the table's four corners).

Pixel convention (:mod:`dmfd_jax.render`): row 0 at the top; continuous coordinates with pixel
(i, j) covering [j, j + 1) x [i, i + 1); ``x`` is the column, ``y`` the row. The vertical field of
view spans the height; the horizontal one follows from width / height.
"""

from __future__ import annotations

import math

import numpy as np

from ..render.camera import camera_basis


def project(camera, points, height: int, width: int) -> np.ndarray:
    """[N, 2] (x, y) pixel coordinates of world points [N, 3] (m) in a height x width image of an
    (unbatched) :class:`dmfd_jax.render.Camera`. Points behind the camera give a ValueError."""
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got shape {pts.shape}")
    pos = np.asarray(camera.position, np.float64)
    ang = np.asarray(camera.angle, np.float64)
    if pos.shape != (3,) or ang.shape != (3,):
        raise ValueError("project needs one camera (no env axis)")
    right, up, fwd = camera_basis(ang)
    v = pts - pos
    z = v @ fwd
    if np.any(z <= 1e-9):
        raise ValueError("some points are behind the camera")
    tan = math.tan(0.5 * float(camera.fov_y))
    xn = (v @ right) / z / (tan * width / height)
    yn = (v @ up) / z / tan
    return np.stack([(xn + 1.0) * 0.5 * width, (1.0 - yn) * 0.5 * height], -1)


def table_region(task, height: int, width: int, crop=None) -> tuple:
    """The convex outline ((x, y), ...) of a task's table top (its first box) in the pixels of a
    height x width frame of the task's camera, shifted into ``crop`` = (top, left, h, w) (None: the
    centred square), as :class:`Calibration.region` takes it."""
    c = np.asarray(task.spec.object.table_center, np.float64)
    h = np.asarray(task.spec.object.table_half, np.float64)
    top = c[1] + h[1]
    corners = np.array([[c[0] - h[0], top, c[2] - h[2]], [c[0] + h[0], top, c[2] - h[2]],
                        [c[0] + h[0], top, c[2] + h[2]], [c[0] - h[0], top, c[2] + h[2]]])
    px = project(task.camera(), corners, height, width)
    if crop is None:
        s = min(height, width)
        crop = ((height - s) // 2, (width - s) // 2, s, s)
    px = px - np.array([crop[1], crop[0]], np.float64)
    return tuple((float(x), float(y)) for x, y in px)


__all__ = ["project", "table_region"]
