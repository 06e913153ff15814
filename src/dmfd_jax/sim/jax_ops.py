"""Pure-JAX twin of the Warp kernels in :mod:`dmfd_jax.sim.kernels`: the same math, in the
same order of accumulation.

Two uses: the parity oracle for the tests (Warp vs JAX, max |dx| <= 1e-4 m over 100
substeps), and the peer a user would otherwise write, which the benchmark times side by side.
Each function here mirrors one kernel; keep them in step when either changes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .model import (
    BEND_DIRECTIONS,
    NUM_XPBD_GS_SLOTS,
    NUM_XPBD_SLOTS,
    NUM_XPBD_STENCIL,
    SELF_COLLISION_FILTER,
    STENCIL,
    XPBD_GS_SLOTS,
    Model,
)
from .state import SimConfig, SimState, xpbd_coefficients

_EPS = 1e-9
# Distance to a surface (m) within which a particle counts as touching it for friction.
CONTACT_TOL = 1e-4


def _norm(d):
    return jnp.sqrt(jnp.sum(d * d, axis=-1))


def effective_inv_mass(inv_mass, held):
    """[E, N] inverse mass with held particles kinematic (0)."""
    n = inv_mass.shape[1]
    is_held = jnp.any(jnp.arange(n)[None, None, :] == held[:, :, None], axis=1)
    return jnp.where(is_held, 0.0, inv_mass)


def push_out_of_boxes(model: Model, p, prev, r):
    """Mirror of ``push_out_of_boxes``: points p [E, K, 3] of radius r [E, 1] pushed out of each
    box in turn through the face entered from ``prev`` [E, K, 3] (the nearest if prev was inside)."""
    for b in range(model.box_center.shape[1]):
        c = model.box_center[:, b][:, None, :]
        h = model.box_half[:, b][:, None, :] + r[..., None]
        loc = p - c
        depth = h - jnp.abs(loc)
        inside = jnp.all(depth > 0.0, axis=-1)
        dx, dy, dz = depth[..., 0], depth[..., 1], depth[..., 2]
        near = jnp.where((dx <= dy) & (dx <= dz), 0, jnp.where(dy <= dz, 1, 2))
        ploc = prev - c
        out = jnp.abs(ploc) - h
        den = out + depth
        t = jnp.where(out >= 0.0, out / jnp.where(den > 0.0, den, 1.0), -1.0)
        entered = jnp.any(out >= 0.0, axis=-1)
        ax = jnp.where(entered, jnp.argmax(t, axis=-1), near)
        side = jnp.take_along_axis(jnp.where(entered[..., None], ploc, loc), ax[..., None], axis=-1)
        sgn = jnp.where(side >= 0.0, 1.0, -1.0)
        pushed = jnp.where(jnp.arange(3) == ax[..., None], c + sgn * h, p)
        p = jnp.where(inside[..., None], pushed, p)
    return p


def picker_step(model: Model, q, picker_q, held, action, inv_mass, cfg: SimConfig):
    """Mirror of ``picker_kernel``: release, move (then out of the boxes), grasp (never a pinned
    particle), carry (out of the boxes, not below the floor); pickers in index order."""
    n = q.shape[1]
    idx = jnp.arange(n)[None, :]
    for p in range(picker_q.shape[1]):
        a = action[:, p]
        pick = a[:, 3] > 0.0
        old = picker_q[:, p]
        new = jnp.clip(old + a[:, :3] * cfg.picker_speed, model.picker_low, model.picker_high)
        new = push_out_of_boxes(model, new[:, None, :], old[:, None, :], model.contact_radius[:, None])[:, 0]
        h = jnp.where(pick, held[:, p], -1)
        taken = jnp.zeros(q.shape[:2], bool)
        for o in range(picker_q.shape[1]):
            if o != p:
                taken = taken | (idx == held[:, o][:, None])
        d = _norm(q - old[:, None, :])
        cand = (d <= model.pick_distance[:, None]) & ~taken & (inv_mass > 0.0)
        dm = jnp.where(cand, d, jnp.inf)
        j = jnp.argmin(dm, axis=1).astype(jnp.int32)
        found = jnp.any(cand, axis=1)
        h = jnp.where(pick & (h < 0) & found, j, h)
        delta = new - old
        onehot = (idx == h[:, None]) & (h[:, None] >= 0)
        moved = push_out_of_boxes(model, q + delta[:, None, :], q, model.contact_radius[:, None])
        moved = moved.at[..., 1].set(jnp.maximum(moved[..., 1], model.contact_radius[:, None]))
        q = jnp.where(onehot[..., None], moved, q)
        picker_q = picker_q.at[:, p].set(new)
        held = held.at[:, p].set(h)
    return q, picker_q, held


def self_collision_candidates(model: Model, q, cfg: SimConfig):
    """Mirror of ``candidates_kernel``: per particle, the ``self_neighbours`` nearest particles
    outside the stencil filter within ``self_radius + self_margin``, nearest first, -1 padded."""
    e, n, _ = q.shape
    nx = model.nx
    row = jnp.arange(n) // nx
    col = jnp.arange(n) % nx
    near = (jnp.abs(row[:, None] - row[None, :]) <= SELF_COLLISION_FILTER) & (
        jnp.abs(col[:, None] - col[None, :]) <= SELF_COLLISION_FILTER
    )
    d = _norm(q[:, :, None, :] - q[:, None, :, :])
    radius = (model.self_radius + cfg.self_margin)[:, None, None]
    ok = (~near)[None] & (d < radius)
    k = min(cfg.self_neighbours, n)
    vals, ids = jax.lax.top_k(jnp.where(ok, -d, -jnp.inf), k)
    ids = jnp.where(jnp.isfinite(vals), ids, -1).astype(jnp.int32)
    if k < cfg.self_neighbours:
        ids = jnp.pad(ids, ((0, 0), (0, 0), (0, cfg.self_neighbours - k)), constant_values=-1)
    return ids


def _shift(a, dr, dc, ny, nx):
    """a: [E, ny, nx, ...]; returns a[:, r+dr, c+dc] (zeros outside) and the validity mask."""
    pad = [(0, 0), (2, 2), (2, 2)] + [(0, 0)] * (a.ndim - 3)
    ap = jnp.pad(a, pad)
    out = ap[:, 2 + dr: 2 + dr + ny, 2 + dc: 2 + dc + nx]
    r = jnp.arange(ny)[:, None] + dr
    c = jnp.arange(nx)[None, :] + dc
    valid = (r >= 0) & (r < ny) & (c >= 0) & (c < nx)
    return out, valid


def project_contacts(model: Model, p, prev, picker_q):
    """Mirror of ``project_contacts``: picker spheres, then boxes (entered from ``prev``), then
    the ground last."""
    r = model.contact_radius[:, None]
    for k in range(picker_q.shape[1]):
        c = picker_q[:, k][:, None, :]
        rad = (model.picker_radius[:, None] + model.contact_radius[:, None])[..., None]
        d = p - c
        length = _norm(d)[..., None]
        hit = (length < rad) & (length > _EPS)
        p = jnp.where(hit, c + d * (rad / jnp.where(hit, length, 1.0)), p)
    p = push_out_of_boxes(model, p, prev, r)
    p = p.at[..., 1].set(jnp.maximum(p[..., 1], r))
    return p


def contact_normal(model: Model, x):
    """Mirror of ``contact_normal``: (normal [E,N,3], touching [E,N]) for friction."""
    r = model.contact_radius[:, None]
    touching = x[..., 1] <= r + CONTACT_TOL
    normal = jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0], x.dtype), x.shape)
    for b in range(model.box_center.shape[1]):
        c = model.box_center[:, b][:, None, :]
        h = model.box_half[:, b][:, None, :] + (r[..., None] + CONTACT_TOL)
        loc = x - c
        depth = h - jnp.abs(loc)
        inside = jnp.all(depth > 0.0, axis=-1)
        dx, dy, dz = depth[..., 0], depth[..., 1], depth[..., 2]
        ax = jnp.where((dx <= dy) & (dx <= dz), 0, jnp.where(dy <= dz, 1, 2))
        sgn = jnp.where(loc >= 0.0, 1.0, -1.0)
        nb = jnp.where(jnp.arange(3) == ax[..., None], sgn, 0.0)
        normal = jnp.where(inside[..., None], nb, normal)
        touching = touching | inside
    return normal, touching


def predicted_velocity(qd, cfg: SimConfig):
    dt = cfg.substep_dt
    damp = max(0.0, 1.0 - cfg.damping * dt)
    g = jnp.asarray([0.0, -cfg.gravity * dt, 0.0], qd.dtype)
    return (qd + g) * damp


def predict(q, qd, w, cfg: SimConfig):
    """Mirror of ``predict_kernel``: x0 = q, x_pred = q + v dt for free particles."""
    v = jnp.where((w > 0.0)[..., None], predicted_velocity(qd, cfg), 0.0)
    return q, q + v * cfg.substep_dt


def self_collision(model: Model, x, x0, w, cand, cfg: SimConfig, acc, cnt):
    """Mirror of ``self_collision``: the self-collision corrections [E, N, 3] and their count [E, N]
    added to ``acc``, ``cnt`` in the candidate list's order."""
    rs = model.self_radius[:, None]
    for kk in range(cand.shape[2]):
        j = cand[:, :, kk]
        jc = jnp.maximum(j, 0)
        xj = jnp.take_along_axis(x, jc[..., None], axis=1)
        wj = jnp.take_along_axis(w, jc, axis=1)
        d = x - xj
        length = _norm(d)
        wsum = w + wj
        ok = (j >= 0) & (length < rs) & (length > _EPS) & (wsum > 0.0)
        wr = w / jnp.where(ok, wsum, 1.0)
        s = wr * ((rs - length) / jnp.where(ok, length, 1.0))
        corr = d * s[..., None]
        # particle friction, as the kernel
        n = d / jnp.where(ok, length, 1.0)[..., None]
        x0j = jnp.take_along_axis(x0, jc[..., None], axis=1)
        rel = (x - x0) - (xj - x0j)
        rel_t = rel - n * jnp.sum(rel * n, axis=-1, keepdims=True)
        lt = _norm(rel_t)
        lim = cfg.self_friction * (rs - length)
        frac = jnp.where(lt > lim, lim / jnp.where(lt > 0.0, lt, 1.0), 1.0)
        corr = jnp.where((lt > _EPS)[..., None], corr - rel_t * (wr * frac)[..., None], corr)
        acc = acc + jnp.where(ok[..., None], corr, 0.0)
        cnt = cnt + ok.astype(x.dtype)
    return acc, cnt


def solve(model: Model, x, x0, w, cand, picker_q, cfg: SimConfig):
    """Mirror of ``solve_kernel``: one Jacobi pass of all stencil and self-collision
    constraints with FleX's local (averaged) relaxation, then contact projection."""
    e, n, _ = x.shape
    ny, nx = model.ny, model.nx
    xg = x.reshape(e, ny, nx, 3)
    wg = w.reshape(e, ny, nx)
    acc = jnp.zeros_like(xg)
    cnt = jnp.zeros((e, ny, nx), x.dtype)
    for k, (dr, dc, _) in enumerate(STENCIL):
        xj, valid = _shift(xg, dr, dc, ny, nx)
        wj, _ = _shift(wg, dr, dc, ny, nx)
        d = xg - xj
        length = _norm(d)
        wsum = wg + wj
        stiff = model.stiffness[:, k][:, None, None]
        rest = model.rest[:, k][:, None, None]
        ok = valid[None] & (wsum > 0.0) & (length > _EPS) & (stiff > 0.0)
        s = -stiff * (wg / jnp.where(ok, wsum, 1.0)) * ((length - rest) / jnp.where(ok, length, 1.0))
        acc = acc + jnp.where(ok[..., None], d * s[..., None], 0.0)
        cnt = cnt + ok.astype(x.dtype)
    acc = acc.reshape(e, n, 3)
    cnt = cnt.reshape(e, n)
    if cand is not None:
        acc, cnt = self_collision(model, x, x0, w, cand, cfg, acc, cnt)
    p = x + jnp.where((cnt > 0.0)[..., None], acc * (cfg.relaxation / jnp.maximum(cnt, 1.0))[..., None], 0.0)
    p = project_contacts(model, p, x0, picker_q)
    return jnp.where((w > 0.0)[..., None], p, x)


def _in_grid(r, c, ny, nx):
    return (r >= 0) & (r < ny) & (c >= 0) & (c < nx)


def xpbd_valence(model: Model):
    """Mirror of ``xpbd_valence``: [E, ny, nx] number of XPBD constraints on each particle, in the
    kernel's order (stretch and shear entries, then per direction the bends centred on the
    particle, on its +1 and on its -1 neighbour)."""
    ny, nx = model.ny, model.nx
    r = jnp.arange(ny)[:, None]
    c = jnp.arange(nx)[None, :]
    n = jnp.zeros((model.num_envs, ny, nx), jnp.float32)
    for k in range(NUM_XPBD_STENCIL):
        dr, dc, _ = STENCIL[k]
        on = (model.stiffness[:, k] > 0.0)[:, None, None]
        n = n + (_in_grid(r + dr, c + dc, ny, nx)[None] & on).astype(jnp.float32)
    for dr, dc, kb in BEND_DIRECTIONS:
        on = (model.stiffness[:, kb] > 0.0)[:, None, None]
        for o in (0, 1, -1):
            rc, cc = r + o * dr, c + o * dc
            valid = _in_grid(rc - dr, cc - dc, ny, nx) & _in_grid(rc + dr, cc + dc, ny, nx)
            n = n + (valid[None] & on).astype(jnp.float32)
    return n


def solve_xpbd(model: Model, x, x0, w, lam, cand, picker_q, cfg: SimConfig):
    """Mirror of ``solve_xpbd_kernel``: one Jacobi pass of the XPBD stencil constraints (mass
    split over each particle's constraint count), then self-collision averaged as in :func:`solve`,
    then contact projection. ``lam`` [E, N, NUM_XPBD_SLOTS] is each particle's copy of the
    multipliers of its constraints; returns the new positions and multipliers."""
    e, n, _ = x.shape
    ny, nx = model.ny, model.nx
    a_stretch, a_shear, a_bend = xpbd_coefficients(cfg)
    xg = x.reshape(e, ny, nx, 3)
    wg = w.reshape(e, ny, nx)
    nw = xpbd_valence(model) * wg
    lam = lam.reshape(e, ny, nx, NUM_XPBD_SLOTS)
    acc = jnp.zeros_like(xg)
    new_lam = []
    for k in range(NUM_XPBD_STENCIL):
        dr, dc, kind = STENCIL[k]
        xj, valid = _shift(xg, dr, dc, ny, nx)
        nwj, _ = _shift(nw, dr, dc, ny, nx)
        d = xg - xj
        length = _norm(d)
        rest = model.rest[:, k][:, None, None]
        alpha = (a_stretch if kind == 0 else a_shear) * rest * rest
        den = nw + nwj + alpha
        ok = valid[None] & (model.stiffness[:, k] > 0.0)[:, None, None] & (length > _EPS) & (den > 0.0)
        dl = cfg.relaxation * (-(length - rest) - alpha * lam[..., k]) / jnp.where(ok, den, 1.0)
        dl = jnp.where(ok, dl, 0.0)
        acc = acc + d * (wg * dl / jnp.where(ok, length, 1.0))[..., None]
        new_lam.append(lam[..., k] + dl)
    slot = NUM_XPBD_STENCIL
    for dr, dc, kb in BEND_DIRECTIONS:
        spacing = model.rest[:, 0 if dc else 2][:, None, None]
        alpha = a_bend * (spacing * spacing) * (spacing * spacing)
        on = (model.stiffness[:, kb] > 0.0)[:, None, None]
        for o in (0, 1, -1):
            xm, vm = _shift(xg, o * dr - dr, o * dc - dc, ny, nx)
            xc, _ = _shift(xg, o * dr, o * dc, ny, nx)
            xp, vp = _shift(xg, o * dr + dr, o * dc + dc, ny, nx)
            nwm, _ = _shift(nw, o * dr - dr, o * dc - dc, ny, nx)
            nwc, _ = _shift(nw, o * dr, o * dc, ny, nx)
            nwp, _ = _shift(nw, o * dr + dr, o * dc + dc, ny, nx)
            v = xm - 2.0 * xc + xp
            length = _norm(v)
            den = nwm + 4.0 * nwc + nwp + alpha
            ok = (vm & vp)[None] & on & (length > _EPS) & (den > 0.0)
            dl = cfg.relaxation * (-length - alpha * lam[..., slot]) / jnp.where(ok, den, 1.0)
            dl = jnp.where(ok, dl, 0.0)
            coef = -2.0 if o == 0 else 1.0
            acc = acc + v * (coef * wg * dl / jnp.where(ok, length, 1.0))[..., None]
            new_lam.append(lam[..., slot] + dl)
            slot += 1
    lam = jnp.stack(new_lam, -1).reshape(e, n, NUM_XPBD_SLOTS)
    return xpbd_self_and_contacts(model, x + acc.reshape(e, n, 3), x, x0, w, cand, picker_q, cfg), lam


def xpbd_self_and_contacts(model: Model, p, x, x0, w, cand, picker_q, cfg: SimConfig):
    """The tail of both XPBD passes (the Jacobi pass's own; xpbd_gs_contacts_kernel's after the colours):
    self-collision measured at the pass's input ``x`` and averaged into
    ``p``, then contact projection; particles without inverse mass keep ``x``."""
    if cand is not None:
        acc_s, cnt_s = self_collision(model, x, x0, w, cand, cfg, jnp.zeros_like(x), jnp.zeros_like(w))
        p = p + jnp.where((cnt_s > 0.0)[..., None],
                          acc_s * (cfg.relaxation / jnp.maximum(cnt_s, 1.0))[..., None], 0.0)
    p = project_contacts(model, p, x0, picker_q)
    return jnp.where((w > 0.0)[..., None], p, x)


def xpbd_gs_colour(model: Model, xg, wg, lam, slot: int, residue: int, cfg: SimConfig):
    """Mirror of ``xpbd_gs_kernel``: one colour of one Gauss-Seidel slot (model.XPBD_GS_SLOTS) on the
    grid: xg [E, ny, nx, 3], wg [E, ny, nx] effective inverse masses, lam [E, ny, nx, slots]. The
    colour's constraints share no particle, so their corrections apply at once."""
    ny, nx = model.ny, model.nx
    dr, dc, k, kind, axis, period = XPBD_GS_SLOTS[slot]
    a_stretch, a_shear, a_bend = xpbd_coefficients(cfg)
    rows = jnp.arange(ny)[:, None]
    cols = jnp.arange(nx)[None, :]
    own = jnp.broadcast_to(((cols if axis == 1 else rows) % period) == residue, (ny, nx))
    on = (model.stiffness[:, k] > 0.0)[:, None, None]
    ls = lam[..., slot]
    if kind == 0:
        rl = model.rest[:, k][:, None, None]
        alpha = (a_stretch if k < 4 else a_shear) * rl * rl
        xj, valid = _shift(xg, dr, dc, ny, nx)
        wj, _ = _shift(wg, dr, dc, ny, nx)
        d = xg - xj
        length = _norm(d)
        den = wg + wj + alpha
        ok = (own & valid)[None] & on & (length > _EPS) & (den > 0.0)
        dl = jnp.where(ok, cfg.relaxation * (-(length - rl) - alpha * ls) / jnp.where(ok, den, 1.0), 0.0)
        safe = jnp.where(ok, length, 1.0)
        ci = d * (wg * dl / safe)[..., None]
        cj, _ = _shift(d * (wj * dl / safe)[..., None], -dr, -dc, ny, nx)
        ok_j, _ = _shift(ok, -dr, -dc, ny, nx)
        xg = jnp.where(ok[..., None], xg + ci, xg)
        xg = jnp.where(ok_j[..., None], xg - cj, xg)
    else:
        sp = model.rest[:, 0 if dc else 2][:, None, None]
        alpha = a_bend * (sp * sp) * (sp * sp)
        xm, vm = _shift(xg, -dr, -dc, ny, nx)
        xp, vp = _shift(xg, dr, dc, ny, nx)
        wm, _ = _shift(wg, -dr, -dc, ny, nx)
        wpp, _ = _shift(wg, dr, dc, ny, nx)
        v = xm - 2.0 * xg + xp
        length = _norm(v)
        den = wm + 4.0 * wg + wpp + alpha
        ok = (own & vm & vp)[None] & on & (length > _EPS) & (den > 0.0)
        dl = jnp.where(ok, cfg.relaxation * (-length - alpha * ls) / jnp.where(ok, den, 1.0), 0.0)
        safe = jnp.where(ok, length, 1.0)
        cm, _ = _shift(v * (wm * dl / safe)[..., None], dr, dc, ny, nx)
        cc = v * (-2.0 * wg * dl / safe)[..., None]
        cp, _ = _shift(v * (wpp * dl / safe)[..., None], -dr, -dc, ny, nx)
        ok_m, _ = _shift(ok, dr, dc, ny, nx)
        ok_p, _ = _shift(ok, -dr, -dc, ny, nx)
        xg = jnp.where(ok[..., None], xg + cc, xg)
        xg = jnp.where(ok_m[..., None], xg + cm, xg)
        xg = jnp.where(ok_p[..., None], xg + cp, xg)
    lam = lam.at[..., slot].set(jnp.where(ok, ls + dl, ls))
    return xg, lam


def solve_xpbd_gs(model: Model, x, x0, w, lam, cand, picker_q, cfg: SimConfig):
    """One Gauss-Seidel pass of XPBD (warp_ops' launch order): every colour of every slot of
    model.XPBD_GS_SLOTS in turn, then :func:`xpbd_self_and_contacts` (``xpbd_gs_contacts_kernel``). ``lam``
    [E, N, NUM_XPBD_GS_SLOTS]: each constraint's multiplier, kept with its owner; returns the new positions and
    multipliers."""
    e, n, _ = x.shape
    ny, nx = model.ny, model.nx
    xg = x.reshape(e, ny, nx, 3)
    wg = w.reshape(e, ny, nx)
    lg = lam.reshape(e, ny, nx, NUM_XPBD_GS_SLOTS)
    for slot, (_, _, _, _, axis, period) in enumerate(XPBD_GS_SLOTS):
        for residue in range(min(period, ny if axis == 0 else nx)):
            xg, lg = xpbd_gs_colour(model, xg, wg, lg, slot, residue, cfg)
    xg = xg.reshape(e, n, 3)
    x = xpbd_self_and_contacts(model, xg, xg, x0, w, cand, picker_q, cfg)
    return x, lg.reshape(e, n, NUM_XPBD_GS_SLOTS)


def finalize(model: Model, x0, xf, qd, w, cfg: SimConfig):
    """Mirror of ``finalize_kernel``: Coulomb friction on the substep's tangential motion,
    velocity from positions, sleep threshold, speed clamp."""
    dt = cfg.substep_dt
    normal, touching = contact_normal(model, xf)
    vp = predicted_velocity(qd, cfg)
    vn_in = jnp.maximum(0.0, -jnp.sum(vp * normal, axis=-1))
    dx = xf - x0
    dxt = dx - jnp.sum(dx * normal, axis=-1, keepdims=True) * normal
    lt = _norm(dxt)
    lim = cfg.friction * vn_in * dt
    frac = jnp.where(lt > lim, lim / jnp.where(lt > 0.0, lt, 1.0), 1.0)
    xf = jnp.where((touching & (lt > _EPS))[..., None], xf - dxt * frac[..., None], xf)
    v = (xf - x0) / dt
    speed = _norm(v)
    asleep = speed < cfg.substep_sleep_speed
    xf = jnp.where(asleep[..., None], x0, xf)
    v = jnp.where(asleep[..., None], 0.0, v)
    speed = jnp.where(asleep, 0.0, speed)
    v = jnp.where((speed > cfg.max_speed)[..., None], v * (cfg.max_speed / jnp.maximum(speed, _EPS))[..., None], v)
    free = (w > 0.0)[..., None]
    return jnp.where(free, xf, x0), jnp.where(free, v, 0.0)


def step_sleep(q_start, q, qd, w, cfg: SimConfig):
    """Mirror of ``step_sleep_kernel``: particles slower than the sleep threshold over the whole
    simulator step keep their start position and stop (XPBD's sleep test)."""
    asleep = (_norm(q - q_start) / cfg.dt < cfg.step_sleep_speed) & (w > 0.0)
    return jnp.where(asleep[..., None], q_start, q), jnp.where(asleep[..., None], 0.0, qd)


def sim_step(model: Model, state: SimState, action, cfg: SimConfig) -> SimState:
    """One simulator step (``cfg.dt``) with a sanitised action [E, P, 4]."""
    q, picker_q, held = picker_step(model, state.particle_q, state.picker_q, state.held, action,
                                    state.inv_mass, cfg)
    qd = state.particle_qd
    w = effective_inv_mass(state.inv_mass, held)
    cand = self_collision_candidates(model, q, cfg) if cfg.self_collision else None

    def substep(_, carry):
        q, qd = carry
        x0, x = predict(q, qd, w, cfg)
        if cfg.solver == "xpbd" and cfg.xpbd_sweep == "gauss_seidel":
            lam = jnp.zeros(q.shape[:2] + (NUM_XPBD_GS_SLOTS,), q.dtype)
            x, _ = jax.lax.fori_loop(
                0, cfg.iterations, lambda _, c: solve_xpbd_gs(model, c[0], x0, w, c[1], cand, picker_q, cfg),
                (x, lam))
        elif cfg.solver == "xpbd":
            # the multipliers start from zero every substep (XPBD's lambda is per time step)
            lam = jnp.zeros(q.shape[:2] + (NUM_XPBD_SLOTS,), q.dtype)
            x, _ = jax.lax.fori_loop(
                0, cfg.iterations, lambda _, c: solve_xpbd(model, c[0], x0, w, c[1], cand, picker_q, cfg), (x, lam))
        else:
            x = jax.lax.fori_loop(0, cfg.iterations, lambda _, x: solve(model, x, x0, w, cand, picker_q, cfg), x)
        return finalize(model, x0, x, qd, w, cfg)

    q_start = q
    q, qd = jax.lax.fori_loop(0, cfg.substeps, substep, (q, qd))
    if cfg.step_sleep_speed > 0.0:
        q, qd = step_sleep(q_start, q, qd, w, cfg)
    return state.replace(particle_q=q, particle_qd=qd, picker_q=picker_q, held=held)


def env_step(model: Model, state: SimState, action, cfg: SimConfig) -> SimState:
    """``cfg.steps_per_action`` simulator steps with the same action (the reference's
    action_repeat). ``action`` must already be sanitised (see :func:`dmfd_jax.sim.sanitize_action`)."""

    def body(s, _):
        return sim_step(model, s, action, cfg), None

    state, _ = jax.lax.scan(body, state, None, length=cfg.steps_per_action)
    return state
