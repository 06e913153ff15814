"""Warp kernels of the batched renderer. No JAX in this file.

Layout: every array has a leading env axis and every launch has an explicit env dimension
(``(env, primitive)`` or ``(env, row, col)``), so one launch renders all envs and env ``e``
only ever reads env ``e``'s scene. Cameras are per env too: ``cam[e] = (position, right, up,
forward)``, ``tan_half[e] = tan(fov_y / 2)``.

Images are cast at S x supersampling: sample (i, j) of an [SH, SW] = [S H, S W] grid shoots
a ray through its centre; output pixel (y, x) is the mean of its S x S samples (area
averaging, the anti-aliased down-sizing of a 720 x 720 render).

Why a rasteriser for the deformable object (chosen by measurement,
``experiments/bench_render.py --accel brute``): a 40 x 40 cloth has 3042 triangles and a
32 x 32 image at S = 4 has 16384 samples, so testing every triangle per sample is 5e7
ray-triangle tests per frame: 1.5 frames/s on one CPU core here, against ~490 frames/s for the
rasteriser (same image, bit for bit); on a GPU that is ~5e10 tests per 1024-env batch, i.e.
tens of ms (estimate, not measured). A cloth triangle covers only ~1-2 samples, so instead each
primitive (triangle or rope capsule) bounds its screen footprint and ray-tests only the samples
inside. Two passes keep it exact and deterministic without 64-bit atomics (JAX without x64
has no int64 buffers to pack depth and id into): pass 0 takes ``atomic_min`` of the hit
distance per sample, pass 1 lets the primitives that reach that distance ``atomic_min`` their
index (lowest index wins exact ties, independent of thread order). The shading pass then
re-intersects only the winning primitive with the same ray, so the image equals a brute-force
ray cast. A per-env BVH or uniform grid would also be exact but needs a build pass with
prefix sums per frame (the cloth moves every step) and still tests ~log(T) boxes per sample.
Pickers, boxes and the floor are few and analytic: they are tested per sample directly.
"""

# Warp idiom: a local that a dynamic loop or branch reassigns is declared with its type
# constructor (``float(0.0)``, ``int(0)``, ``bool(False)``) so codegen gives it a mutable slot.
# ruff: noqa: UP018

from __future__ import annotations

import warp as wp

# Nothing differentiates through these kernels (JAX never asks Warp for gradients), so Warp is told not
# to generate their adjoints, which are most of a module's first-load compile time for the CPU and the
# GPU alike (experiments/bench_compile.py).
wp.set_module_options({"enable_backward": False})

NEAR = wp.constant(0.01)  # FleX near plane (m); hits closer than this are ignored
INF = wp.constant(1.0e30)
NO_PRIM = wp.constant(2147483647)
FOOTPRINT_SLACK = wp.constant(0.02)  # samples; see raster_kernel


@wp.func
def sample_dir(cam: wp.array2d(dtype=wp.vec3), tan_half: wp.array(dtype=float), e: int,
               i: int, j: int, sh: int, sw: int):
    """Unit direction of the ray through the centre of sample (row i, col j), row 0 at top."""
    ty = tan_half[e]
    tx = ty * float(sw) / float(sh)
    u = (2.0 * (float(j) + 0.5) / float(sw) - 1.0) * tx
    v = (1.0 - 2.0 * (float(i) + 0.5) / float(sh)) * ty
    return wp.normalize(cam[e, 3] + u * cam[e, 1] + v * cam[e, 2])


@wp.func
def ray_triangle(o: wp.vec3, d: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Moeller-Trumbore: distance along the unit ray to triangle (a, b, c), INF on a miss."""
    e1 = b - a
    e2 = c - a
    p = wp.cross(d, e2)
    det = wp.dot(e1, p)
    t = float(INF)
    if det != 0.0:
        inv = 1.0 / det
        s = o - a
        u = wp.dot(s, p) * inv
        qv = wp.cross(s, e1)
        v = wp.dot(d, qv) * inv
        tt = wp.dot(e2, qv) * inv
        if u >= 0.0 and v >= 0.0 and u + v <= 1.0 and tt > NEAR:
            t = tt
    return t


@wp.func
def ray_sphere(o: wp.vec3, d: wp.vec3, c: wp.vec3, r: float):
    """Nearest entry distance into a sphere, INF on a miss. The discriminant is taken from the
    perpendicular distance (r^2 - |oc_perp|^2), which keeps float32 accurate for small spheres
    seen from metres away."""
    oc = o - c
    b = wp.dot(oc, d)
    perp = oc - b * d
    h = r * r - wp.dot(perp, perp)
    t = float(INF)
    if h >= 0.0:
        t0 = -b - wp.sqrt(h)
        if t0 > NEAR:
            t = t0
    return t


@wp.func
def ray_capsule(o: wp.vec3, d: wp.vec3, a: wp.vec3, b: wp.vec3, r: float):
    """Capsule = cylinder body between a and b plus the two end spheres; nearest hit or INF."""
    t = wp.min(ray_sphere(o, d, a, r), ray_sphere(o, d, b, r))
    ba = b - a
    length = wp.length(ba)
    if length > 1.0e-9:
        w = ba / length
        oa = o - a
        op = oa - wp.dot(oa, w) * w
        dp = d - wp.dot(d, w) * w
        qa = wp.dot(dp, dp)
        if qa > 1.0e-12:
            qb = wp.dot(op, dp)
            qc = wp.dot(op, op) - r * r
            h = qb * qb - qa * qc
            if h >= 0.0:
                tb = (-qb - wp.sqrt(h)) / qa
                y = wp.dot(oa + tb * d, w)
                if tb > NEAR and y >= 0.0 and y <= length and tb < t:
                    t = tb
    return t


@wp.func
def capsule_normal(p: wp.vec3, a: wp.vec3, b: wp.vec3):
    ba = b - a
    l2 = wp.dot(ba, ba)
    s = float(0.0)
    if l2 > 0.0:
        s = wp.clamp(wp.dot(p - a, ba) / l2, 0.0, 1.0)
    return wp.normalize(p - (a + s * ba))


@wp.func
def ray_box(o: wp.vec3, d: wp.vec3, c: wp.vec3, h: wp.vec3):
    """Slab test against an axis-aligned box: (entry distance or INF, outward entry normal)."""
    tmin = float(-INF)
    tmax = float(INF)
    ax = int(0)
    hit = bool(True)
    for k in range(3):
        if d[k] == 0.0:
            if wp.abs(o[k] - c[k]) > h[k]:
                hit = False
        else:
            t1 = (c[k] - h[k] - o[k]) / d[k]
            t2 = (c[k] + h[k] - o[k]) / d[k]
            tn = wp.min(t1, t2)
            tf = wp.max(t1, t2)
            if tn > tmin:
                tmin = tn
                ax = k
            tmax = wp.min(tmax, tf)
    n = wp.vec3(0.0, 0.0, 0.0)
    sgn = float(1.0)
    if d[ax] > 0.0:
        sgn = -1.0
    n[ax] = sgn
    t = float(INF)
    if hit and tmin <= tmax and tmin > NEAR:
        t = tmin
    return t, n


@wp.func
def tri_index(k: int, nx: int, corner: int):
    """Particle index of corner 0/1/2 of cloth triangle k. Cell c = k // 2 at (row, col);
    triangles (00, 10, 01) and (01, 10, 11) are wound so the flat grid's normal is +y."""
    c = k // 2
    row = c // (nx - 1)
    col = c - row * (nx - 1)
    i00 = row * nx + col
    idx = i00
    if k % 2 == 0:
        if corner == 1:
            idx = i00 + nx
        elif corner == 2:
            idx = i00 + 1
    else:
        if corner == 0:
            idx = i00 + 1
        elif corner == 1:
            idx = i00 + nx
        else:
            idx = i00 + nx + 1
    return idx


@wp.func
def prim_hit(q: wp.array2d(dtype=wp.vec3), e: int, k: int, nx: int, is_rope: int, radius: float,
             o: wp.vec3, d: wp.vec3):
    """Distance to primitive k of env e: rope capsule (k, k+1) or cloth triangle k."""
    t = float(INF)
    if is_rope != 0:
        t = ray_capsule(o, d, q[e, k], q[e, k + 1], radius)
    else:
        t = ray_triangle(o, d, q[e, tri_index(k, nx, 0)], q[e, tri_index(k, nx, 1)],
                         q[e, tri_index(k, nx, 2)])
    return t


@wp.func
def to_sample(p: wp.vec3, cam: wp.array2d(dtype=wp.vec3), e: int, tx: float, ty: float,
              sh: int, sw: int):
    """Sample-grid (col, row, depth) of a point; sample centres sit at integer coordinates."""
    rel = p - cam[e, 0]
    z = wp.dot(rel, cam[e, 3])
    col = float(0.0)
    row = float(0.0)
    if z > NEAR:
        x = wp.dot(rel, cam[e, 1]) / (z * tx)
        y = wp.dot(rel, cam[e, 2]) / (z * ty)
        # clamp before any int conversion: a point near the camera plane projects to huge values
        col = wp.clamp((x + 1.0) * 0.5 * float(sw) - 0.5, -4.0, float(sw) + 4.0)
        row = wp.clamp((1.0 - y) * 0.5 * float(sh) - 0.5, -4.0, float(sh) + 4.0)
    return col, row, z


@wp.kernel
def raster_kernel(
    q: wp.array2d(dtype=wp.vec3),
    cam: wp.array2d(dtype=wp.vec3),
    tan_half: wp.array(dtype=float),
    nx: int,
    is_rope: int,
    radius: float,
    pass_id: int,
    depth: wp.array3d(dtype=float),
    prim: wp.array3d(dtype=wp.int32),
):
    """One thread per (env, primitive): bound the primitive on the sample grid, intersect the
    samples inside. Pass 0 writes min depth, pass 1 the lowest index reaching it."""
    e, k = wp.tid()
    sh = depth.shape[1]
    sw = depth.shape[2]
    ty = tan_half[e]
    tx = ty * float(sw) / float(sh)
    cmin = float(INF)
    cmax = float(-INF)
    rmin = float(INF)
    rmax = float(-INF)
    behind = bool(False)
    # Conservative footprint: the projection of a convex set in front of the camera lies in the
    # 2-D bounding box of its projected hull points (triangle vertices; capsule AABB corners).
    npts = int(3)
    lo = wp.vec3(0.0)
    hi = wp.vec3(0.0)
    if is_rope != 0:
        npts = 8
        a = q[e, k]
        b = q[e, k + 1]
        rr = wp.vec3(radius, radius, radius)
        lo = wp.min(a, b) - rr
        hi = wp.max(a, b) + rr
    for m in range(npts):
        p = wp.vec3(0.0)
        if is_rope != 0:
            p = wp.vec3(lo[0], lo[1], lo[2])
            if (m & 1) != 0:
                p[0] = hi[0]
            if (m & 2) != 0:
                p[1] = hi[1]
            if (m & 4) != 0:
                p[2] = hi[2]
        else:
            p = q[e, tri_index(k, nx, m)]
        col, row, z = to_sample(p, cam, e, tx, ty, sh, sw)
        if z <= NEAR:
            behind = True
        cmin = wp.min(cmin, col)
        cmax = wp.max(cmax, col)
        rmin = wp.min(rmin, row)
        rmax = wp.max(rmax, row)
    # Samples whose centres lie in [cmin, cmax] x [rmin, rmax], widened by FOOTPRINT_SLACK to
    # absorb float32 rounding between this projection and the ray test (errors are ~1e-4
    # sample). A whole sample of margin would test ~9 samples instead of ~1-2 per triangle.
    j0 = int(wp.ceil(cmin - FOOTPRINT_SLACK))
    j1 = int(wp.floor(cmax + FOOTPRINT_SLACK))
    i0 = int(wp.ceil(rmin - FOOTPRINT_SLACK))
    i1 = int(wp.floor(rmax + FOOTPRINT_SLACK))
    if behind:
        # Part of it is behind the near plane: its footprint is unbounded, test every sample
        # (rare: only objects within 1 cm of the camera plane).
        j0 = 0
        j1 = sw - 1
        i0 = 0
        i1 = sh - 1
    j0 = wp.max(j0, 0)
    i0 = wp.max(i0, 0)
    j1 = wp.min(j1, sw - 1)
    i1 = wp.min(i1, sh - 1)
    o = cam[e, 0]
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            d = sample_dir(cam, tan_half, e, i, j, sh, sw)
            t = prim_hit(q, e, k, nx, is_rope, radius, o, d)
            if t < INF:
                if pass_id == 0:
                    wp.atomic_min(depth, e, i, j, t)
                elif t <= depth[e, i, j]:
                    # Both passes are this kernel computing t from the same inputs, so the
                    # winner's t equals the pass-0 minimum bitwise. (A relative slack here
                    # would let a slightly farther neighbour with a lower index win and differ
                    # from a true ray cast; shade_kernel covers a lost id anyway.)
                    wp.atomic_min(prim, e, i, j, k)


@wp.func
def lambert(base: wp.vec3, n: wp.vec3, d: wp.vec3, light: wp.vec3, ambient: float):
    """Two-sided diffuse: the normal is turned towards the viewer first."""
    nn = n
    if wp.dot(nn, d) > 0.0:
        nn = -nn
    lam = wp.max(wp.dot(nn, light), 0.0)
    return base * (ambient + (1.0 - ambient) * lam)


@wp.kernel
def shade_kernel(
    q: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    box_color: wp.array2d(dtype=wp.vec3),
    cam: wp.array2d(dtype=wp.vec3),
    tan_half: wp.array(dtype=float),
    depth: wp.array3d(dtype=float),
    prim: wp.array3d(dtype=wp.int32),
    num_pickers: int,
    num_boxes: int,
    nx: int,
    is_rope: int,
    radius: float,
    picker_radius: float,
    ss: int,
    brute: int,
    num_prims: int,
    c_front: wp.vec3,
    c_back: wp.vec3,
    c_rope: wp.vec3,
    c_picker: wp.vec3,
    c_floor_a: wp.vec3,
    c_floor_b: wp.vec3,
    c_sky: wp.vec3,
    tile: float,
    light: wp.vec3,
    ambient: float,
    image: wp.array4d(dtype=wp.uint8),
):
    """One thread per (env, output pixel): cast its ss x ss samples, shade, area-average.

    With ``brute`` the deformable object is intersected primitive by primitive here (the
    slow baseline the rasteriser is measured against); otherwise ``prim`` names the nearest
    primitive per sample (``depth`` is read only to detect a lost id)."""
    e, y, x = wp.tid()
    sh = image.shape[1] * ss
    sw = image.shape[2] * ss
    o = cam[e, 0]
    acc = wp.vec3(0.0)
    for si in range(ss):
        for sj in range(ss):
            i = y * ss + si
            j = x * ss + sj
            d = sample_dir(cam, tan_half, e, i, j, sh, sw)
            t_best = float(INF)
            base = wp.vec3(c_sky)
            n = wp.vec3(0.0, 1.0, 0.0)
            lit = bool(False)
            # FLOOR (y = 0, seen from above only)
            if d[1] < 0.0 and o[1] > 0.0:
                tf = -o[1] / d[1]
                if tf > NEAR:
                    t_best = tf
                    hp = o + tf * d
                    f = wp.floor(hp[0] / tile) + wp.floor(hp[2] / tile)
                    base = c_floor_a
                    if f - 2.0 * wp.floor(0.5 * f) > 0.5:
                        base = c_floor_b
                    lit = True
            # BOXES
            for b in range(num_boxes):
                tb, nb = ray_box(o, d, box_center[e, b], box_half[e, b])
                if tb < t_best:
                    t_best = tb
                    base = box_color[e, b]
                    n = nb
                    lit = True
            # PICKERS
            for p in range(num_pickers):
                c = picker_q[e, p]
                tp = ray_sphere(o, d, c, picker_radius)
                if tp < t_best:
                    t_best = tp
                    base = c_picker
                    n = wp.normalize(o + tp * d - c)
                    lit = True
            # CLOTH / ROPE
            k = int(NO_PRIM)
            tk = float(INF)
            search = brute
            if brute == 0:
                k = prim[e, i, j]
                if k != NO_PRIM:
                    tk = prim_hit(q, e, k, nx, is_rope, radius, o, d)
                elif depth[e, i, j] < INF:
                    # a depth without an id: cannot happen unless the two raster passes
                    # disagree; fall back to the exhaustive search rather than draw a hole
                    search = 1
            if search != 0:
                for kk in range(num_prims):
                    tt = prim_hit(q, e, kk, nx, is_rope, radius, o, d)
                    if tt < tk:
                        tk = tt
                        k = kk
            if k != NO_PRIM and tk < t_best:
                t_best = tk
                lit = True
                if is_rope != 0:
                    base = c_rope
                    n = capsule_normal(o + tk * d, q[e, k], q[e, k + 1])
                else:
                    va = q[e, tri_index(k, nx, 0)]
                    n = wp.normalize(wp.cross(q[e, tri_index(k, nx, 1)] - va, q[e, tri_index(k, nx, 2)] - va))
                    # the side whose (front, +y when flat) normal faces the camera shows
                    base = c_front
                    if wp.dot(n, d) > 0.0:
                        base = c_back
            col = base
            if lit:
                col = lambert(base, n, d, light, ambient)
            acc = acc + col
    acc = acc / float(ss * ss)
    for ch in range(3):
        image[e, y, x, ch] = wp.uint8(int(wp.clamp(acc[ch], 0.0, 1.0) * 255.0 + 0.5))
