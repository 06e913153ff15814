"""Batched on-device RGB rendering of cloth / rope scenes (the image observation).

    scene = make_scene(particle_q, nx, ny, picker_q, boxes=[(center, half), ...])
    frames = render(scene, cloth_fold_camera(), height=32, width=32, supersample=4)  # uint8 [E, H, W, 3]

:func:`render` is one Warp custom call for the whole batch, jit-compatible on CPU and GPU.
:mod:`.reference` holds an independent NumPy ray caster used by the tests as the oracle;
:mod:`.video` writes frame sequences to GIF / MP4.
"""

from __future__ import annotations

from .camera import (
    DEFAULT_FOV_Y,
    Camera,
    camera_basis,
    cloth_fold_camera,
    diagonal_camera,
    make_camera,
    rope_camera,
)
from .scene import DEFAULT_BOX_COLOR, FLEX_COLORS, Scene, Style, check_scene, make_scene
from .video import VIDEO_SIZE, write_gif, write_mp4
from .warp_render import ACCELS, camera_arrays, render

__all__ = [
    "render", "Scene", "Style", "make_scene", "check_scene", "Camera", "make_camera", "camera_basis",
    "rope_camera", "cloth_fold_camera", "diagonal_camera", "camera_arrays", "write_gif", "write_mp4",
    "ACCELS", "DEFAULT_FOV_Y", "VIDEO_SIZE", "DEFAULT_BOX_COLOR", "FLEX_COLORS",
]
