"""Synthetic "photographs" of simulator states, for testing :func:`preprocess` and for the
domain-randomised transfer evaluation.

A state is rendered once per camera into *layers* at photo resolution (one ray per pixel):
a label image (which surface each pixel shows: cloth front / back, table, other box, floor
tiles, picker, sky; the renderer run with an unlit style whose colours are binary codes) and
the viewer-facing surface normal (the renderer run six times, white and unlit-ambient, lit along
+-x, +-y, +-z: ``max(0, n.e) - max(0, -n.e)`` recovers each component). A photograph is then
composed in NumPy from a random :class:`PhotoStyle` -- surface colours, a light direction and
ambient term, a low-frequency texture on the table and a weave on the cloth, an illumination
gradient and vignette, a white-balance cast, sensor noise -- so one set of renders serves any
number of colourings. Pickers are hidden (a real gripper looks nothing like the simulated sphere;
:func:`task_palette` draws the simulated one back into the observation).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..render.scene import Style
from .palette import HIDDEN
from .segment import rgb_to_lab

# label code = 4 r + 2 g + b of the unlit label render
SKY, FLOOR_A, TABLE, FLOOR_B, CLOTH_FRONT, PICKER, CLOTH_BACK, BOX = range(8)
_CODES = {"cloth_front": (1, 0, 0), "cloth_back": (1, 1, 0), "floor_a": (0, 0, 1), "floor_b": (0, 1, 1),
          "picker": (1, 0, 1), "sky": (0, 0, 0)}
_TABLE_CODE, _BOX_CODE = (0.0, 1.0, 0.0), (1.0, 1.0, 1.0)


@dataclasses.dataclass(frozen=True, eq=False)
class Layers:
    """labels: int [E, H, W] surface codes (module constants); normals: [E, H, W, 3] facing the viewer."""

    labels: np.ndarray
    normals: np.ndarray


def _hide_pickers(scene):
    return scene.replace(picker_q=np.broadcast_to(np.asarray(HIDDEN, np.float32), scene.picker_q.shape))


def render_layers(scene, camera, height: int, width: int) -> Layers:
    """Label and normal layers [E, H, W] of a :class:`dmfd_jax.render.Scene` (pickers hidden)."""
    from .. import render

    scene = _hide_pickers(scene)
    label_style = Style(**{k: tuple(float(c) for c in v) for k, v in _CODES.items()}, rope=(1.0, 0.0, 0.0),
                        ambient=1.0)
    nb = scene.box_center.shape[1]
    box_color = np.tile(np.asarray([_TABLE_CODE] + [_BOX_CODE] * (nb - 1), np.float32)[None], (scene.num_envs, 1, 1))
    lab = np.asarray(render.render(scene.replace(style=label_style, box_color=box_color[:, :nb]), camera,
                                   height, width, 1))
    bits = (lab > 127).astype(np.int64)
    labels = 4 * bits[..., 0] + 2 * bits[..., 1] + bits[..., 2]
    white = (1.0, 1.0, 1.0)
    normals = np.zeros(labels.shape + (3,))
    ones = np.ones(scene.box_color.shape, np.float32)
    for axis in range(3):
        lit = []
        for sign in (1.0, -1.0):
            d = [0.0, 0.0, 0.0]
            d[axis] = sign
            st = Style(cloth_front=white, cloth_back=white, rope=white, picker=white, floor_a=white,
                       floor_b=white, sky=(0.0, 0.0, 0.0), light_dir=tuple(d), ambient=0.0)
            lit.append(np.asarray(render.render(scene.replace(style=st, box_color=ones), camera, height,
                                                width, 1))[..., 0] / 255.0)
        normals[..., axis] = lit[0] - lit[1]
    return Layers(labels=labels, normals=normals)


@dataclasses.dataclass(frozen=True)
class PhotoStyle:
    """One random look of a scene (colours sRGB in [0, 1])."""

    cloth: tuple
    cloth_back: tuple
    table: tuple
    box: tuple
    floor_a: tuple
    floor_b: tuple
    sky: tuple
    light_dir: tuple
    ambient: float
    gain: float
    gradient: tuple        # (amplitude, angle rad): brightness ramp across the frame
    vignette: float        # brightness lost at the corners
    cast: tuple            # per-channel white-balance gain
    noise: float           # sensor noise std (fraction of full scale)
    table_texture: float   # amplitude of the table's low-frequency texture
    cloth_texture: float   # amplitude of the cloth's weave noise
    seed: int              # the texture and noise draws


def _contrast(a, b, lightness_weight: float = 0.5) -> float:
    d = (rgb_to_lab(np.asarray(a)) - rgb_to_lab(np.asarray(b))) * np.array([lightness_weight, 1.0, 1.0])
    return float(np.linalg.norm(d))


def sample_photo_style(rng: np.random.Generator, min_contrast: float = 30.0) -> PhotoStyle:
    """A random look whose cloth colour differs from every background surface by at least
    ``min_contrast`` (Lab, L weighted 0.5): a user picks a cloth that stands out from the table."""
    bgs = [rng.uniform(0.05, 0.95, 3) for _ in range(4)]  # table, box, floor a, floor b
    bgs[3] = np.clip(bgs[2] * rng.uniform(0.6, 0.9), 0, 1)  # floor tiles: one hue, two shades
    for _ in range(1000):
        cloth = rng.uniform(0.0, 1.0, 3)
        if all(_contrast(cloth, b) >= min_contrast for b in bgs):
            break
    else:  # pragma: no cover - the space of colours is large
        raise RuntimeError("no contrasting cloth colour found")
    up = rng.normal(size=3)
    up[1] = abs(up[1]) + 1.0  # light from above
    return PhotoStyle(cloth=tuple(cloth), cloth_back=tuple(cloth * rng.uniform(0.8, 1.0)),
                      table=tuple(bgs[0]), box=tuple(bgs[1]), floor_a=tuple(bgs[2]), floor_b=tuple(bgs[3]),
                      sky=tuple(rng.uniform(0, 0.3, 3)), light_dir=tuple(up / np.linalg.norm(up)),
                      ambient=float(rng.uniform(0.3, 0.7)), gain=float(rng.uniform(0.8, 1.2)),
                      gradient=(float(rng.uniform(0, 0.3)), float(rng.uniform(0, 2 * np.pi))),
                      vignette=float(rng.uniform(0, 0.3)), cast=tuple(rng.uniform(0.9, 1.1, 3)),
                      noise=float(rng.uniform(0.005, 0.03)), table_texture=float(rng.uniform(0, 0.15)),
                      cloth_texture=float(rng.uniform(0, 0.08)), seed=int(rng.integers(2 ** 31)))


def _smooth_noise(rng, h: int, w: int, cells: int) -> np.ndarray:
    """[h, w] noise in about [-1, 1], bilinearly interpolated from a cells x cells grid."""
    g = rng.uniform(-1, 1, (cells + 1, cells + 1))
    y = np.linspace(0, cells, h)
    x = np.linspace(0, cells, w)
    y0, x0 = np.minimum(y.astype(int), cells - 1), np.minimum(x.astype(int), cells - 1)
    fy, fx = (y - y0)[:, None], (x - x0)[None, :]
    return ((1 - fy) * (1 - fx) * g[y0][:, x0] + (1 - fy) * fx * g[y0][:, x0 + 1]
            + fy * (1 - fx) * g[y0 + 1][:, x0] + fy * fx * g[y0 + 1][:, x0 + 1])


def compose(labels: np.ndarray, normals: np.ndarray, ps: PhotoStyle) -> np.ndarray:
    """uint8 [H, W, 3]: one photograph of one env's layers (labels [H, W], normals [H, W, 3])."""
    rng = np.random.default_rng(ps.seed)
    h, w = labels.shape
    table = np.asarray(ps.table)
    colours = np.zeros((8, 3))
    colours[SKY], colours[FLOOR_A], colours[FLOOR_B] = ps.sky, ps.floor_a, ps.floor_b
    colours[TABLE], colours[BOX] = table, ps.box
    colours[CLOTH_FRONT], colours[CLOTH_BACK], colours[PICKER] = ps.cloth, ps.cloth_back, (0.5, 0.5, 0.5)
    base = colours[labels]
    tex = 1.0 + ps.table_texture * _smooth_noise(rng, h, w, 8)
    base = np.where((labels == TABLE)[..., None], base * tex[..., None], base)
    weave = 1.0 + ps.cloth_texture * rng.uniform(-1, 1, (h, w))
    cloth = (labels == CLOTH_FRONT) | (labels == CLOTH_BACK)
    base = np.where(cloth[..., None], base * weave[..., None], base)
    lam = np.clip(normals @ np.asarray(ps.light_dir), 0.0, None)
    shade = np.where(labels == SKY, 1.0, ps.ambient + (1.0 - ps.ambient) * lam)
    yy, xx = np.mgrid[0:h, 0:w]
    u, v = (xx / max(w - 1, 1)) * 2 - 1, (yy / max(h - 1, 1)) * 2 - 1
    amp, ang = ps.gradient
    ramp = 1.0 + amp * 0.5 * (np.cos(ang) * u + np.sin(ang) * v)
    field = ps.gain * ramp * (1.0 - ps.vignette * 0.5 * (u * u + v * v))
    img = base * (shade * field)[..., None] * np.asarray(ps.cast)
    img = img + rng.normal(0.0, ps.noise, img.shape)
    return np.floor(np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def cloth_coverage(scene, camera, size: int, supersample: int) -> np.ndarray:
    """float [E, size, size]: the cloth fraction of each pixel of the simulator's own observation
    render (its camera and supersampling; pickers hidden), exact: the renderer's uint8 average of
    its supersample^2 binary rays, rounded back to a count (half-covered pixels would read 128/255)."""
    from .. import render

    black, white = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    st = Style(cloth_front=white, cloth_back=white, rope=white, picker=black, floor_a=black, floor_b=black,
               sky=black, ambient=1.0)
    sc = _hide_pickers(scene).replace(style=st, box_color=np.zeros(scene.box_color.shape, np.float32))
    n = supersample * supersample
    img = np.asarray(render.render(sc, camera, size, size, supersample))[..., 0].astype(np.float64)
    return np.round(img / 255.0 * n) / n


__all__ = ["Layers", "PhotoStyle", "render_layers", "sample_photo_style", "compose", "cloth_coverage",
           "SKY", "FLOOR_A", "FLOOR_B", "TABLE", "BOX", "CLOTH_FRONT", "CLOTH_BACK", "PICKER"]
