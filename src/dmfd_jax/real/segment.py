"""Cloth segmentation of a camera frame, in NumPy (no OpenCV): which pixels are cloth.

The method, and why:

1. **Colour space.** Pixels go to CIE L*a*b* (sRGB, D65) and the lightness axis is scaled by
   ``lightness_weight`` (< 1). Lab distances follow perceived colour differences, and down-weighting
   L makes the distance less sensitive to what a real workspace varies most: illumination
   gradients, vignetting and shading of the folds. A cloth whose colour differs from the table
   only in brightness (grey on white) still separates, through the remaining L term.
2. **Background model from a band.** The paper's setup (and any sensible one) puts the cloth in
   the middle of the workspace, so a band of ``border`` x side pixels is background: the ring
   along the crop's edge (a top-down camera that sees only the table), or, with a calibrated
   ``region`` (the convex outline of the table top in the image, four clicked corners), the band
   on both sides of that outline; pixels outside the region are background by definition.
   The band's colours are clustered by k-means (``clusters`` centres, deterministic
   farthest-point initialisation) because it holds several surfaces: a table, a floor beyond it,
   a table edge in shadow. A colour estimate of the empty workspace (:func:`background_colours`
   of an empty frame) can replace it.
3. **Threshold by Otsu.** Each pixel's distance to its nearest background centre is
   bimodal (background near 0, cloth far); Otsu's threshold splits it without a tuned constant,
   whatever the two colours. ``min_contrast`` is a floor on the threshold (Lab units), so a frame
   with no cloth (a unimodal histogram that Otsu would still split) gives an empty mask.

Chosen over a global 2-cluster k-means because the workspace seen by an oblique camera (the
simulator's diagonal camera, or a real table with its surroundings) has more than two colours;
over GrabCut because it needs no seed rectangle and no OpenCV. Limits: a cloth of the table's
colour cannot be segmented (the paper's users pick a contrasting cloth), the cloth must not cover
the band, and the robot's gripper, if it contrasts with the table, is labelled cloth
(mask it with ``exclude``).
"""

from __future__ import annotations

import numpy as np

# sRGB (D65) -> XYZ, and the D65 white point
_RGB_TO_XYZ = np.array([[0.4124564, 0.3575761, 0.1804375],
                        [0.2126729, 0.7151522, 0.0721750],
                        [0.0193339, 0.1191920, 0.9503041]])
_WHITE = np.array([0.95047, 1.0, 1.08883])
_EPS = (6.0 / 29.0) ** 3


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIE L*a*b* [..., 3] (L in 0..100) of sRGB colours [..., 3] in [0, 1]."""
    rgb = np.asarray(rgb, np.float64)
    lin = np.where(rgb > 0.04045, ((rgb + 0.055) / 1.055) ** 2.4, rgb / 12.92)
    xyz = (lin @ _RGB_TO_XYZ.T) / _WHITE
    f = np.where(xyz > _EPS, np.cbrt(xyz), xyz / (3.0 * (6.0 / 29.0) ** 2) + 4.0 / 29.0)
    return np.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]),
                     200.0 * (f[..., 1] - f[..., 2])], -1)


def kmeans(x: np.ndarray, k: int, iters: int = 20) -> np.ndarray:
    """Deterministic k-means centres [k', 3] of points x [N, D] (k' <= k: duplicates dropped).
    Farthest-point initialisation from the point nearest the mean, then Lloyd iterations."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"kmeans needs points [N, D] with N > 0, got shape {x.shape}")
    first = int(np.argmin(((x - x.mean(0)) ** 2).sum(1)))
    centres = [x[first]]
    d = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        i = int(np.argmax(d))
        if d[i] <= 1e-12:
            break
        centres.append(x[i])
        d = np.minimum(d, ((x - x[i]) ** 2).sum(1))
    c = np.stack(centres)
    for _ in range(iters):
        lab = ((x[:, None, :] - c[None]) ** 2).sum(-1).argmin(1)
        new = np.stack([x[lab == j].mean(0) if np.any(lab == j) else c[j] for j in range(len(c))])
        if np.allclose(new, c):
            break
        c = new
    return c


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of a 1-D sample: the cut that maximises the between-class variance."""
    v = np.asarray(values, np.float64).ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-12:
        return hi
    hist, edges = np.histogram(v, bins=bins, range=(lo, hi))
    p = hist / hist.sum()
    mid = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * mid)
    mt = m0[-1]
    w1 = 1.0 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - m0) ** 2 / (w0 * w1)
    between = np.where((w0 > 0) & (w1 > 0), between, -1.0)
    return float(edges[int(np.argmax(between)) + 1])


def _features(rgb: np.ndarray, lightness_weight: float) -> np.ndarray:
    return rgb_to_lab(rgb) * np.array([lightness_weight, 1.0, 1.0])


def polygon_depth(points, height: int, width: int) -> np.ndarray:
    """[H, W] signed distance (pixels) of each pixel centre inside a convex polygon ``points``
    [[x, y], ...] (x = column, y = row, continuous pixel coordinates): > 0 inside, < 0 outside
    (exact inside; outside, the largest violation over the edges)."""
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"region must be >= 3 finite (x, y) points, got shape {p.shape}")
    area2 = np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
    if abs(area2) < 1e-9:
        raise ValueError("region polygon has zero area")
    if area2 < 0:
        p = p[::-1]
    yy, xx = np.mgrid[0:height, 0:width] + 0.5
    depth = np.full((height, width), np.inf)
    for a, b in zip(p, np.roll(p, -1, axis=0), strict=True):
        e = b - a
        n = np.array([-e[1], e[0]]) / np.linalg.norm(e)  # inward normal for a counter-clockwise polygon
        depth = np.minimum(depth, (xx - a[0]) * n[0] + (yy - a[1]) * n[1])
    return depth


def background_band(shape: tuple[int, int], border: float, region=None) -> tuple[np.ndarray, np.ndarray]:
    """(band, valid) bool [H, W]: where the background colours are sampled, and where cloth may be.
    Without a region: the ring ``border`` x min(H, W) wide along the image's edge, everything valid.
    With a convex region polygon: the band of that half-width around its outline (both sides, so
    it holds the surface the cloth lies on and what surrounds it), valid = inside the region."""
    h, w = shape
    b = max(1, int(round(border * min(h, w))))
    if region is None:
        ring = np.zeros((h, w), bool)
        ring[:b] = ring[-b:] = True
        ring[:, :b] = ring[:, -b:] = True
        return ring, np.ones((h, w), bool)
    depth = polygon_depth(region, h, w)
    return np.abs(depth) <= b, depth >= 0


def background_colours(rgb: np.ndarray, clusters: int = 4, lightness_weight: float = 0.5,
                       band: np.ndarray | None = None, max_points: int = 4096) -> np.ndarray:
    """Background colour centres [K, 3] (weighted Lab) of an RGB image [H, W, 3] in [0, 1]: of
    the pixels where ``band`` is set, else of the whole image (an empty-workspace frame)."""
    px = rgb[band] if band is not None else rgb.reshape(-1, 3)
    if len(px) == 0:
        raise ValueError("the background band holds no pixels (region outside the crop?)")
    step = max(1, len(px) // max_points)  # a strided subsample: deterministic, and k-means stays fast
    return kmeans(_features(px[::step], lightness_weight), clusters)


def cloth_mask(rgb: np.ndarray, clusters: int = 4, lightness_weight: float = 0.5, border: float = 0.06,
               min_contrast: float = 8.0, centres: np.ndarray | None = None, region=None) -> np.ndarray:
    """bool [H, W]: the cloth pixels of one RGB image [H, W, 3] in [0, 1] (see the module doc).
    ``centres``: background colours from :func:`background_colours` (None: from the band);
    ``region``: a convex polygon of the workspace in this image's pixels (None: the whole image)."""
    band, valid = background_band(rgb.shape[:2], border, region)
    if centres is None:
        centres = background_colours(rgb, clusters, lightness_weight, band)
    feat = _features(rgb, lightness_weight)
    d2 = np.full(rgb.shape[:2], np.inf)
    for c in np.asarray(centres, np.float64):
        d2 = np.minimum(d2, ((feat - c) ** 2).sum(-1))
    dist = np.sqrt(d2)
    t = max(otsu_threshold(dist[valid]), float(min_contrast))
    return (dist > t) & valid


__all__ = ["rgb_to_lab", "kmeans", "otsu_threshold", "polygon_depth", "background_band", "background_colours",
           "cloth_mask"]
