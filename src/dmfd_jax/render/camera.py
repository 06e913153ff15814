"""Pinhole cameras in the reference (FleX / SoftGym) convention.

``angle = (yaw, pitch, roll)`` in radians. FleX builds its view matrix as
``R_y(-yaw) R_right(-pitch) T(-pos)``, so the camera-to-world rotation is ``R_y(yaw) R_x(pitch)``
applied to OpenGL camera axes (right +x, up +y, looking down -z):

    forward = (-sin yaw cos pitch, sin pitch, -cos yaw cos pitch)
    right   = ( cos yaw,           0,         -sin yaw)
    up      = ( sin yaw sin pitch, cos pitch,  cos yaw sin pitch)

The basis is written out from the angles rather than from ``cross(forward, world_up)``: that
cross product is zero for the top-down rope camera (pitch = -90 deg, forward = -y) and the
basis would be NaN. At pitch = -90 deg this gives right = +x, up = -z, i.e. the image's top edge
looks towards -z, as in FleX. FleX ignores roll; here roll turns right and up about forward
(counter-clockwise as seen looking along the view direction).

Image convention everywhere in :mod:`dmfd_jax.render`: row 0 is the top of the image (SoftGym
flips the OpenGL read-back the same way), column 0 the left.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

DEFAULT_FOV_Y = math.pi / 4  # FleX: 45 deg vertical field of view


@struct.dataclass
class Camera:
    """position: [..., 3] camera centre (m); a leading env axis gives per-env cameras
    angle:       [..., 3] (yaw, pitch, roll) (rad)
    fov_y:       [...] vertical field of view (rad); horizontal follows from width / height
    """

    position: jnp.ndarray
    angle: jnp.ndarray
    fov_y: jnp.ndarray

    def basis(self):
        """(right, up, forward), each [..., 3], orthonormal, right-handed (right x up = -forward)."""
        return camera_basis(self.angle)


def make_camera(position, angle, fov_y: float = DEFAULT_FOV_Y) -> Camera:
    """A camera from a position (m) and (yaw, pitch, roll) angles (rad); float32 leaves."""
    pos = jnp.asarray(position, jnp.float32)
    ang = jnp.asarray(angle, jnp.float32)
    if pos.shape[-1:] != (3,) or ang.shape[-1:] != (3,):
        raise ValueError(f"camera position and angle must end in 3, got {pos.shape} and {ang.shape}")
    if not isinstance(fov_y, jax.core.Tracer):  # a traced fov cannot be checked here
        f = np.asarray(fov_y, np.float64)
        if not bool(np.all((f > 0) & (f < math.pi))):
            raise ValueError(f"camera fov_y must be in (0, pi) rad, got {fov_y}")
    return Camera(position=pos, angle=ang, fov_y=jnp.asarray(fov_y, jnp.float32))


def camera_basis(angle):
    """(right, up, forward) from (yaw, pitch, roll) [..., 3]; works on numpy or jax arrays."""
    xp = jnp if isinstance(angle, jnp.ndarray) else np
    angle = angle if xp is jnp else np.asarray(angle, np.float64)
    if angle.shape[-1:] != (3,):
        raise ValueError(f"camera angle must have shape [..., 3] (yaw, pitch, roll), got {angle.shape}")
    yaw, pitch, roll = angle[..., 0], angle[..., 1], angle[..., 2]
    sy, cy, sp, cp = xp.sin(yaw), xp.cos(yaw), xp.sin(pitch), xp.cos(pitch)
    zero = xp.zeros_like(yaw)
    forward = xp.stack([-sy * cp, sp, -cy * cp], -1)
    right0 = xp.stack([cy, zero, -sy], -1)
    up0 = xp.stack([sy * sp, cp, cy * sp], -1)
    sr, cr = xp.sin(roll)[..., None], xp.cos(roll)[..., None]
    right = cr * right0 + sr * up0
    up = -sr * right0 + cr * up0
    return right, up, forward


# Reference poses (SoftGym task configs, spec reference_setup.md section 3).
def rope_camera() -> Camera:
    """Straighten Rope: top-down from 0.85 m."""
    return make_camera((0.0, 0.85, 0.0), (0.0, -math.pi / 2, 0.0))


def cloth_fold_camera() -> Camera:
    """Cloth Fold: oblique view from (0, 0.82, 0.82), pitched down 45 deg."""
    return make_camera((0.0, 0.82, 0.82), (0.0, -math.pi / 4, 0.0))


def diagonal_camera() -> Camera:
    """Cloth Fold Diagonal Pinned / Unpinned: far oblique view from (0, 2, 2)."""
    return make_camera((0.0, 2.0, 2.0), (0.0, -math.pi / 4, 0.0))


__all__ = ["Camera", "make_camera", "camera_basis", "rope_camera", "cloth_fold_camera",
           "diagonal_camera", "DEFAULT_FOV_Y"]
