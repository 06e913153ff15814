"""The colours a preprocessed frame is painted with: the simulated cloth's and scene's.

A :class:`Palette` holds the cloth colour, the background image (what the simulator shows where
there is no cloth) and optionally an occluder (the simulated picker, drawn over the cloth).

* :func:`flat_palette`: the paper's recipe, a flat-lit cloth colour on a flat table colour,
  computed from the renderer's own :class:`dmfd_jax.render.Style` (cloth front colour, the
  table box colour, Lambert shading of an up-facing surface under the renderer's light).
* :func:`task_palette`: the simulator's own image of the task's scene without the cloth (table,
  floor, the picker where the robot's gripper is), rendered with the task's camera and
  supersampling, so a preprocessed frame differs from the simulator's observation only where the
  cloth's shading differs (the renderer shades each triangle and shows the cloth's back side
  where it is folded over; a segmented photograph has one cloth colour).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..render.scene import DEFAULT_BOX_COLOR, Style

DEFAULT_STYLE = Style()
HIDDEN = (0.0, -10.0, 0.0)  # under the floor plane (y = 0), which then hides whatever is there


@dataclasses.dataclass(frozen=True, eq=False)
class Palette:
    """cloth:      [3] RGB in [0, 1]
    background: [3] or [..., S, S, 3] RGB in [0, 1] (a leading batch axis: one per frame)
    occluder:   None or [..., S, S] in [0, 1]: coverage of things drawn over the cloth (the picker)
    """

    cloth: np.ndarray
    background: np.ndarray
    occluder: np.ndarray | None = None

    def __post_init__(self):
        if np.shape(self.cloth) != (3,):
            raise ValueError(f"Palette.cloth must be an RGB triple, got shape {np.shape(self.cloth)}")
        for name in ("cloth", "background", "occluder"):
            v = getattr(self, name)
            if v is not None and not np.all(np.isfinite(v)):
                raise ValueError(f"Palette.{name} has NaN or infinite values")

    def take(self, i: int) -> Palette:
        """The palette of frame i of a batched palette."""
        bg = np.asarray(self.background)
        occ = None if self.occluder is None else np.asarray(self.occluder)[i]
        return Palette(self.cloth, bg[i] if bg.ndim == 4 else bg, occ)


def flat_shade(color, style: Style = DEFAULT_STYLE, normal=(0.0, 1.0, 0.0)) -> np.ndarray:
    """The renderer's Lambert shading of a colour on a surface with this normal (default: up)."""
    light = np.asarray(style.light_dir, np.float64)
    light = light / np.linalg.norm(light)
    lam = max(float(np.dot(np.asarray(normal, np.float64), light)), 0.0)
    return np.asarray(color, np.float64) * (style.ambient + (1.0 - style.ambient) * lam)


def flat_palette(size: int = 32, style: Style = DEFAULT_STYLE, table_color=DEFAULT_BOX_COLOR) -> Palette:
    """Flat-lit cloth front colour on a flat-lit table: the paper's fill colours."""
    del size  # a flat background broadcasts to any size
    return Palette(cloth=flat_shade(style.cloth_front, style), background=flat_shade(table_color, style))


def _quantised(img) -> np.ndarray:
    return np.asarray(img, np.float64) / 255.0


def task_palette(env, sim_state, model, picker: bool = True) -> Palette:
    """The palette of a :class:`dmfd_jax.tasks.TaskEnv` for states [E]: background [E, S, S, 3] =
    the task's observation render with the cloth hidden (and the pickers, unless ``picker``),
    occluder [E, S, S] = the pickers' coverage, cloth = the flat-lit cloth front colour."""
    from .. import render

    scene = env.task.scene(sim_state, model)
    size, ss = env.spec.image_size, env.spec.camera.supersample
    cam = env.task.camera()
    hidden = np.broadcast_to(np.asarray(HIDDEN, np.float32), scene.particle_q.shape)
    scene = scene.replace(particle_q=hidden)
    if not picker:
        scene = scene.replace(picker_q=np.broadcast_to(np.asarray(HIDDEN, np.float32), scene.picker_q.shape))
    bg = _quantised(render.render(scene, cam, size, size, ss))
    occ = None
    if picker and scene.picker_q.shape[1] > 0:
        black = (0.0, 0.0, 0.0)
        label = Style(cloth_front=black, cloth_back=black, rope=black, picker=(1.0, 1.0, 1.0), floor_a=black,
                      floor_b=black, sky=black, ambient=1.0)
        lab = scene.replace(style=label, box_color=np.zeros(scene.box_color.shape, np.float32))
        occ = _quantised(render.render(lab, cam, size, size, ss))[..., 0]
    return Palette(cloth=flat_shade(scene.style.cloth_front, scene.style), background=bg, occluder=occ)


__all__ = ["Palette", "flat_palette", "flat_shade", "task_palette", "HIDDEN"]
