"""Camera frame -> the simulator's 32 x 32 observation (the paper's sim-to-real recipe, section V).

    calib = Calibration(crop=None)                  # centre square crop; or (top, left, height, width)
    x = preprocess(frame, calib)                    # uint8 [32, 32, 3]; a batch [B, H, W, 3] -> [B, 32, 32, 3]
    x = preprocess(frame, calib, task_palette(...)) # fill with the simulated scene's own colours

Steps: crop; read the crop on the simulator renderer's sample grid (``supersample`` x
``supersample`` points per output pixel, at the positions the renderer casts its rays); segment
the cloth there (:mod:`.segment`: Otsu on the Lab distance to the background colours); average
each pixel's samples into its cloth fraction f, as the renderer averages its rays; fill with the
palette, ``f c + (1 - f) b``: what the renderer would give for a two-colour scene. Segmenting on
the sample grid rather than the full frame is what makes the mask the renderer's (same sample
points) and keeps a 480 x 640 frame cheap (128 x 128 samples). Where the palette has
an occluder (the simulated picker drawn over the cloth), it covers the cloth.

The crop must correspond to the simulator camera's view (for the diagonal tasks' oblique camera
the calibrated region is the image of the simulated field of view); a centre crop of a
4:3 frame rendered with the simulator's camera (vertical field of view fixed) is exactly the
square observation's view.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .palette import Palette, flat_palette
from .segment import background_colours, cloth_mask


@dataclasses.dataclass(frozen=True)
class Calibration:
    """How a camera frame maps to the observation.

    crop:            (top, left, height, width) pixels of the frame; None: the centred square of
                     side min(H, W)
    size:            output side (the task's image_size, 32)
    supersample:     samples per output pixel and side (the task camera's supersample, 4): the
                     cloth is segmented on that grid of the crop and averaged per pixel
    border:          width of the background ring, as a fraction of the crop's side
    clusters:        k-means centres of the background colours
    lightness_weight: weight of L* in the Lab distance (< 1: less sensitive to lighting)
    min_contrast:    lowest threshold on the Lab distance (a frame without cloth gives no cloth)
    background_lab:  background colour centres [K, 3] (weighted Lab) measured on an empty
                     workspace (:func:`calibrate_background`); None: estimated per frame
    region:          convex polygon ((x, y), ...) of the workspace (the table top) in the crop's
                     pixels; None: the whole crop, background sampled along its edge
    """

    crop: tuple[int, int, int, int] | None = None
    size: int = 32
    supersample: int = 4
    border: float = 0.06
    clusters: int = 4
    lightness_weight: float = 0.5
    min_contrast: float = 8.0
    background_lab: tuple | None = None
    region: tuple | None = None

    def __post_init__(self):
        if self.crop is not None:
            if len(self.crop) != 4 or any(int(v) != v for v in self.crop):
                raise ValueError(f"Calibration.crop must be (top, left, height, width) ints, got {self.crop!r}")
            if self.crop[0] < 0 or self.crop[1] < 0 or self.crop[2] < 1 or self.crop[3] < 1:
                raise ValueError(f"Calibration.crop must have top, left >= 0 and height, width >= 1, got {self.crop!r}")
        if not isinstance(self.size, int) or self.size < 1:
            raise ValueError(f"Calibration.size must be an int >= 1, got {self.size!r}")
        if not 0.0 < self.border < 0.5:
            raise ValueError(f"Calibration.border must be in (0, 0.5), got {self.border}")
        if not isinstance(self.supersample, int) or self.supersample < 1:
            raise ValueError(f"Calibration.supersample must be an int >= 1, got {self.supersample!r}")
        if not isinstance(self.clusters, int) or self.clusters < 1:
            raise ValueError(f"Calibration.clusters must be an int >= 1, got {self.clusters!r}")
        if not self.lightness_weight >= 0 or not self.min_contrast >= 0:
            raise ValueError("Calibration.lightness_weight and min_contrast must be >= 0")
        if self.background_lab is not None and np.shape(self.background_lab)[-1:] != (3,):
            raise ValueError(f"Calibration.background_lab must be [K, 3], got shape {np.shape(self.background_lab)}")
        if self.region is not None and (np.ndim(self.region) != 2 or np.shape(self.region)[1] != 2
                                        or len(self.region) < 3):
            raise ValueError(f"Calibration.region must be >= 3 (x, y) points, got {self.region!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        d = dict(d)
        for k in ("crop", "background_lab", "region"):
            if d.get(k) is not None:
                d[k] = tuple(tuple(r) if isinstance(r, (list, tuple)) else r for r in d[k])
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"calibration: unknown fields {sorted(unknown)}")
        return cls(**d)


def check_frames(frames, name: str = "frame") -> tuple[np.ndarray, bool]:
    """(float64 [B, H, W, 3] in [0, 1], batched?) of uint8 or float frames [H, W, 3] / [B, H, W, 3];
    ValueError naming ``name`` on anything else (wrong rank, channels, dtype, range, NaN)."""
    x = np.asarray(frames)
    if x.ndim not in (3, 4) or x.shape[-1] != 3:
        raise ValueError(f"{name} must be RGB [H, W, 3] or [B, H, W, 3], got shape {x.shape}")
    if x.shape[-3] < 2 or x.shape[-2] < 2 or (x.ndim == 4 and x.shape[0] < 1):
        raise ValueError(f"{name} must be at least 2 x 2 pixels, got shape {x.shape}")
    if x.dtype == np.uint8:
        f = x.astype(np.float64) / 255.0
    elif np.issubdtype(x.dtype, np.floating):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} has NaN or infinite values")
        if x.min() < 0.0 or x.max() > 1.0:
            raise ValueError(f"{name}: float frames must be in [0, 1], got [{x.min():.3g}, {x.max():.3g}]")
        f = x.astype(np.float64)
    else:
        raise ValueError(f"{name} must be uint8 or float in [0, 1], got dtype {x.dtype}")
    return (f if x.ndim == 4 else f[None]), x.ndim == 4


def crop(img: np.ndarray, calib: Calibration) -> np.ndarray:
    """The calibrated region of img [..., H, W, C]."""
    h, w = img.shape[-3], img.shape[-2]
    if calib.crop is None:
        s = min(h, w)
        top, left, ch, cw = (h - s) // 2, (w - s) // 2, s, s
    else:
        top, left, ch, cw = (int(v) for v in calib.crop)
        if top + ch > h or left + cw > w:
            raise ValueError(f"calibration crop {calib.crop} does not fit a {h} x {w} frame")
    return img[..., top:top + ch, left:left + cw, :]


def sample_grid(img: np.ndarray, n: int) -> np.ndarray:
    """img [H, W, C] read at the centres of an n x n grid of samples over it (nearest pixel): the
    ray positions of the simulator's renderer, which casts ``supersample`` x ``supersample`` rays
    per output pixel at the centres of a (size x supersample)^2 grid and averages them."""
    h, w = img.shape[:2]
    rows = np.minimum(((np.arange(n) + 0.5) * (h / n)).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(n) + 0.5) * (w / n)).astype(np.int64), w - 1)
    return img[rows][:, cols]


def calibrate_background(empty_frame, calib: Calibration) -> Calibration:
    """``calib`` with ``background_lab`` measured on a frame of the empty workspace (no cloth)."""
    f, _ = check_frames(empty_frame, "empty_frame")
    c = background_colours(crop(f[0], calib), calib.clusters, calib.lightness_weight)  # every pixel
    return dataclasses.replace(calib, background_lab=tuple(tuple(float(v) for v in r) for r in c))


def cloth_fraction(frames, calib: Calibration, exclude=None) -> np.ndarray:
    """float [size, size] (or [B, size, size]): the cloth fraction of each output pixel.
    ``exclude``: bool [H, W] (or [B, H, W]) frame pixels never counted as cloth (e.g. the gripper)."""
    f, batched = check_frames(frames)
    centres = None if calib.background_lab is None else np.asarray(calib.background_lab, np.float64)
    ex = None
    if exclude is not None:
        ex = np.asarray(exclude, bool)
        if ex.shape[-2:] != f.shape[1:3]:
            raise ValueError(f"exclude must have the frame's [H, W] = {f.shape[1:3]}, got {ex.shape}")
        ex = np.broadcast_to(ex, f.shape[:3])
    s, ss = calib.size, calib.supersample
    n = s * ss
    out = []
    for i, img in enumerate(f):
        c = crop(img, calib)
        region = None
        if calib.region is not None:  # crop pixels -> sample-grid units
            region = np.asarray(calib.region, np.float64) * np.array([n / c.shape[1], n / c.shape[0]])
        m = cloth_mask(sample_grid(c, n), calib.clusters, calib.lightness_weight, calib.border,
                       calib.min_contrast, centres, region)
        if ex is not None:
            m &= ~sample_grid(crop(ex[i][..., None], calib), n)[..., 0]
        out.append(m.reshape(s, ss, s, ss).mean(axis=(1, 3)))
    out = np.stack(out)
    return out if batched else out[0]


def fill(fraction: np.ndarray, palette: Palette) -> np.ndarray:
    """uint8 [..., S, S, 3]: cloth fraction [..., S, S] painted with the palette (see module doc)."""
    f = np.asarray(fraction, np.float64)
    if palette.occluder is not None:
        f = f * (1.0 - np.asarray(palette.occluder, np.float64))
    bg = np.asarray(palette.background, np.float64)
    img = f[..., None] * np.asarray(palette.cloth, np.float64) + (1.0 - f[..., None]) * bg
    return np.floor(np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def preprocess(frames, calib: Calibration | None = None, palette: Palette | None = None,
               exclude=None) -> np.ndarray:
    """uint8 [size, size, 3] (or [B, size, size, 3] for a batch) observation of camera frames
    (uint8, or float in [0, 1], [H, W, 3] or [B, H, W, 3]). ``palette`` None: the simulator's
    default cloth colour on its table colour, flat-lit (:func:`.palette.flat_palette`)."""
    calib = Calibration() if calib is None else calib
    if not isinstance(calib, Calibration):
        raise ValueError(f"calib must be a dmfd_jax.real.Calibration, got {type(calib).__name__}")
    palette = flat_palette(calib.size) if palette is None else palette
    frac = cloth_fraction(frames, calib, exclude)
    bg_shape = np.shape(palette.background)
    if bg_shape[-3:] != (calib.size, calib.size, 3) and bg_shape != (3,):
        raise ValueError(f"palette.background must be [3] or [..., {calib.size}, {calib.size}, 3], got {bg_shape}")
    return fill(frac, palette)


__all__ = ["Calibration", "preprocess", "cloth_fraction", "fill", "crop", "sample_grid",
           "calibrate_background", "check_frames"]
