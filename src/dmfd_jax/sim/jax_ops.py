"""Pure-JAX twin of the Warp kernels in :mod:`dmfd_jax.sim.kernels`: the same math, in the
same order of accumulation.

Two uses: the parity oracle for the tests (Warp vs JAX, max |dx| <= 1e-4 m over 100
substeps), and the peer a user would otherwise write, which the benchmark times side by side.
Each function here mirrors one kernel; keep them in step when either changes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .model import SELF_COLLISION_FILTER, STENCIL, Model
from .state import SimConfig, SimState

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
            # particle friction, as solve_kernel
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
    p = x + jnp.where((cnt > 0.0)[..., None], acc * (cfg.relaxation / jnp.maximum(cnt, 1.0))[..., None], 0.0)
    p = project_contacts(model, p, x0, picker_q)
    return jnp.where((w > 0.0)[..., None], p, x)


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
    asleep = speed < cfg.sleep_speed
    xf = jnp.where(asleep[..., None], x0, xf)
    v = jnp.where(asleep[..., None], 0.0, v)
    speed = jnp.where(asleep, 0.0, speed)
    v = jnp.where((speed > cfg.max_speed)[..., None], v * (cfg.max_speed / jnp.maximum(speed, _EPS))[..., None], v)
    free = (w > 0.0)[..., None]
    return jnp.where(free, xf, x0), jnp.where(free, v, 0.0)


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
        x = jax.lax.fori_loop(0, cfg.iterations, lambda _, x: solve(model, x, x0, w, cand, picker_q, cfg), x)
        return finalize(model, x0, x, qd, w, cfg)

    q, qd = jax.lax.fori_loop(0, cfg.substeps, substep, (q, qd))
    return state.replace(particle_q=q, particle_qd=qd, picker_q=picker_q, held=held)


def env_step(model: Model, state: SimState, action, cfg: SimConfig) -> SimState:
    """``cfg.steps_per_action`` simulator steps with the same action (the reference's
    action_repeat). ``action`` must already be sanitised (see :func:`dmfd_jax.sim.sanitize_action`)."""

    def body(s, _):
        return sim_step(model, s, action, cfg), None

    state, _ = jax.lax.scan(body, state, None, length=cfg.steps_per_action)
    return state
