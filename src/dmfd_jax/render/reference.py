"""An independent, slow, pure-NumPy ray caster of a :class:`Scene`: the tests' oracle.

Written apart from the Warp renderer on purpose, so the two share conventions (spec) but not
code: the camera comes from FleX's view matrix ``R_y(-yaw) R_right(-pitch)`` (not from the
closed-form basis), rays are built in camera space and rotated to the world, triangles are
hit through their plane and edge tests (not Moeller-Trumbore), spheres and cylinders through
the textbook quadratic, all in float64, and every primitive is tested against every ray
(no acceleration). Use only on small scenes.
"""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .scene import Scene, check_scene

NEAR = 0.01


def _rot(axis, angle) -> np.ndarray:
    """Right-handed rotation matrix about a unit axis (Rodrigues)."""
    k = np.asarray(axis, np.float64)
    k = k / np.linalg.norm(k)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def camera_to_world(angle) -> np.ndarray:
    """3 x 3 rotation whose columns are the world (right, up, backward) camera axes."""
    if np.shape(angle) != (3,):
        raise ValueError(f"angle must be (yaw, pitch, roll), got shape {np.shape(angle)}")
    yaw, pitch, roll = (float(a) for a in angle)
    # FleX: view = RotationMatrix(-yaw, y) * RotationMatrix(-pitch, (cos -yaw, 0, sin -yaw))
    view = _rot((0, 1, 0), -yaw) @ _rot((np.cos(-yaw), 0, np.sin(-yaw)), -pitch)
    m = view.T  # camera-to-world is the inverse (transpose) of the view rotation
    # roll turns the camera about its viewing axis: rotate about backward by +roll
    return _rot(m[:, 2], roll) @ m


def _cams(camera: Camera, e: int):
    pos = np.broadcast_to(np.asarray(camera.position, np.float64), (e, 3))
    ang = np.broadcast_to(np.asarray(camera.angle, np.float64), (e, 3))
    fov = np.broadcast_to(np.asarray(camera.fov_y, np.float64), (e,))
    return pos, ang, fov


def _rays(pos, ang, fov, sh: int, sw: int):
    """Origins [3] and unit directions [sh*sw, 3] through the sample centres (row 0 top)."""
    m = camera_to_world(ang)
    tan = np.tan(fov / 2)
    jj, ii = np.meshgrid(np.arange(sw), np.arange(sh))
    xc = ((jj + 0.5) / sw * 2 - 1) * tan * sw / sh
    yc = (1 - (ii + 0.5) / sh * 2) * tan
    d_cam = np.stack([xc, yc, -np.ones_like(xc)], -1).reshape(-1, 3)
    d = d_cam @ m.T
    return pos, d / np.linalg.norm(d, axis=-1, keepdims=True)


def _keep(t_new, t_best):
    return np.isfinite(t_new) & (t_new < t_best)


def _sphere(o, d, c, r):
    oc = o - c
    b = d @ oc
    disc = b * b - (oc @ oc - r * r)
    t = np.full(len(d), np.inf)
    ok = disc >= 0
    t0 = -b - np.sqrt(np.where(ok, disc, 0))
    t[ok & (t0 > NEAR)] = t0[ok & (t0 > NEAR)]
    return t


def _box(o, d, c, h):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (c - h - o) / d
        t2 = (c + h - o) / d
    tn = np.where(d == 0, np.where(np.abs(o - c) <= h, -np.inf, np.inf), np.minimum(t1, t2))
    tf = np.where(d == 0, np.where(np.abs(o - c) <= h, np.inf, -np.inf), np.maximum(t1, t2))
    t_in = tn.max(1)
    ax = tn.argmax(1)
    hit = (t_in <= tf.min(1)) & (t_in > NEAR)
    n = np.zeros_like(d)
    n[np.arange(len(d)), ax] = -np.sign(d[np.arange(len(d)), ax])
    return np.where(hit, t_in, np.inf), n


def _triangles(o, d, a, b, c):
    """[R] nearest distance and [R] triangle index over triangles [T, 3] (plane + edge tests)."""
    n = np.cross(b - a, c - a)  # [T, 3]
    denom = d @ n.T  # [R, T]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((a - o) * n).sum(-1)[None, :] / denom
    p = o[None, None, :] + t[..., None] * d[:, None, :]  # [R, T, 3]
    inside = np.ones(t.shape, bool)
    for u, v in ((a, b), (b, c), (c, a)):
        # the hit point must lie on the inner side of every edge (same side as the normal)
        s = (np.cross(v - u, p - u[None]) * n[None]).sum(-1)
        inside &= s >= -1e-12 * np.linalg.norm(n, axis=-1)[None] ** 2
    t = np.where(inside & (denom != 0) & (t > NEAR), t, np.inf)
    k = t.argmin(1)
    return t[np.arange(len(d)), k], k


def _capsules(o, d, pts, r):
    """[R] nearest distance and [R] segment index over the capsules of a polyline pts [N, 3]."""
    best = np.full(len(d), np.inf)
    seg = np.zeros(len(d), int)
    for k in range(len(pts) - 1):
        a, b = pts[k], pts[k + 1]
        t = np.minimum(_sphere(o, d, a, r), _sphere(o, d, b, r))
        axis = b - a
        length = np.linalg.norm(axis)
        if length > 1e-12:
            w = axis / length
            oa = o - a
            dp = d - np.outer(d @ w, w)
            op = oa - (oa @ w) * w
            qa = (dp * dp).sum(1)
            qb = dp @ op
            qc = op @ op - r * r
            disc = qb * qb - qa * qc
            ok = (disc >= 0) & (qa > 1e-18)
            with np.errstate(divide="ignore", invalid="ignore"):
                tb = (-qb - np.sqrt(np.where(ok, disc, 0))) / qa
            y = (oa @ w) + tb * (d @ w)
            good = ok & (tb > NEAR) & (y >= 0) & (y <= length)
            t = np.where(good & (tb < t), tb, t)
        better = t < best
        best = np.where(better, t, best)
        seg = np.where(better, k, seg)
    return best, seg


def _cloth_triangles(nx: int, ny: int) -> np.ndarray:
    """[T, 3] particle indices, same order and winding as the scene docstring describes."""
    tris = []
    for row in range(ny - 1):
        for col in range(nx - 1):
            i00 = row * nx + col
            tris.append((i00, i00 + nx, i00 + 1))
            tris.append((i00 + 1, i00 + nx, i00 + nx + 1))
    return np.asarray(tris, int)


def _shade(base, n, d, light, ambient):
    n = np.where(((n * d).sum(-1) > 0)[:, None], -n, n)
    lam = np.clip(n @ light, 0, None)
    return base * (ambient + (1 - ambient) * lam)[:, None]


def render_reference(scene: Scene, camera: Camera, height: int = 32, width: int = 32,
                     supersample: int = 1) -> np.ndarray:
    """uint8 [E, height, width, 3], the same image :func:`dmfd_jax.render.render` should give."""
    check_scene(scene)
    st = scene.style
    e = scene.num_envs
    ss = int(supersample)
    sh, sw = height * ss, width * ss
    light = np.asarray(st.light_dir, np.float64)
    light = light / np.linalg.norm(light)
    q_all = np.asarray(scene.particle_q, np.float64)
    pk_all = np.asarray(scene.picker_q, np.float64)
    bc_all = np.asarray(scene.box_center, np.float64)
    bh_all = np.asarray(scene.box_half, np.float64)
    bcol_all = np.asarray(scene.box_color, np.float64)
    pos, ang, fov = _cams(camera, e)
    tris = None if scene.is_rope else _cloth_triangles(scene.nx, scene.ny)
    out = np.zeros((e, height, width, 3), np.uint8)
    for env in range(e):
        o, d = _rays(pos[env], ang[env], fov[env], sh, sw)
        r = len(d)
        t_best = np.full(r, np.inf)
        color = np.tile(np.asarray(st.sky, np.float64), (r, 1))
        lit_col = np.zeros((r, 3))
        # floor
        with np.errstate(divide="ignore", invalid="ignore"):
            tf = np.where((d[:, 1] < 0) & (o[1] > 0), -o[1] / d[:, 1], np.inf)
        tf = np.where(tf > NEAR, tf, np.inf)
        hp = o + np.where(np.isfinite(tf), tf, 0.0)[:, None] * d
        parity = (np.floor(hp[:, 0] / st.floor_tile) + np.floor(hp[:, 2] / st.floor_tile)) % 2
        floor_col = np.where((parity > 0.5)[:, None], np.asarray(st.floor_b), np.asarray(st.floor_a))
        up = np.tile([0.0, 1.0, 0.0], (r, 1))
        m = _keep(tf, t_best)
        t_best[m] = tf[m]
        lit_col[m] = _shade(floor_col[m], up[m], d[m], light, st.ambient)
        for b in range(bc_all.shape[1]):
            tb, nb = _box(o, d, bc_all[env, b], bh_all[env, b])
            m = _keep(tb, t_best)
            t_best[m] = tb[m]
            lit_col[m] = _shade(np.tile(bcol_all[env, b], (m.sum(), 1)), nb[m], d[m], light, st.ambient)
        for p in range(pk_all.shape[1]):
            c = pk_all[env, p]
            tp = _sphere(o, d, c, scene.picker_radius)
            m = _keep(tp, t_best)
            t_best[m] = tp[m]
            nrm = o + tp[m, None] * d[m] - c
            nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
            lit_col[m] = _shade(np.tile(np.asarray(st.picker, np.float64), (m.sum(), 1)), nrm, d[m],
                                light, st.ambient)
        q = q_all[env]
        if scene.is_rope:
            tk, k = _capsules(o, d, q, scene.rope_radius)
            m = _keep(tk, t_best)
            hit = o + tk[m, None] * d[m]
            a, b = q[k[m]], q[k[m] + 1]
            ab = b - a
            s = np.clip(((hit - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0, 1)
            nrm = hit - (a + s[:, None] * ab)
            nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
            base = np.tile(np.asarray(st.rope, np.float64), (m.sum(), 1))
        else:
            a, b, c = q[tris[:, 0]], q[tris[:, 1]], q[tris[:, 2]]
            tk, k = _triangles(o, d, a, b, c)
            m = _keep(tk, t_best)
            nrm = np.cross(b[k[m]] - a[k[m]], c[k[m]] - a[k[m]])
            nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
            front = (nrm * d[m]).sum(-1) < 0
            base = np.where(front[:, None], np.asarray(st.cloth_front), np.asarray(st.cloth_back))
        t_best[m] = tk[m]
        lit_col[m] = _shade(base, nrm, d[m], light, st.ambient)
        hit_any = np.isfinite(t_best)
        color[hit_any] = lit_col[hit_any]
        img = color.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
        out[env] = np.floor(np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return out


__all__ = ["render_reference", "camera_to_world"]
