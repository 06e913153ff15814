"""Warp kernels of the position-based-dynamics solver. No JAX in this file.

Layout: every array is ``[env, particle]`` (vec3 for positions), launches are 2-D
``(env, particle)`` or 1-D ``(env,)``, so one launch covers all environments and env ``e``
only ever reads env ``e``'s data. Every kernel here has a pure-JAX twin of the same name in
:mod:`dmfd_jax.sim.jax_ops`, with the same operations in the same order.

Constraints are gathered per particle from the fixed grid stencil (no atomics), so results do
not depend on thread scheduling.
"""

from __future__ import annotations

import warp as wp

EPS = wp.constant(1e-9)
CONTACT_TOL = wp.constant(1e-4)
FILTER = wp.constant(2)  # model.SELF_COLLISION_FILTER


@wp.func
def eff_w(inv_mass: wp.array2d(dtype=float), held: wp.array2d(dtype=wp.int32), e: int, i: int):
    w = float(inv_mass[e, i])
    for p in range(held.shape[1]):
        if held[e, p] == i:
            w = 0.0
    return w


@wp.kernel
def picker_kernel(
    action: wp.array2d(dtype=wp.vec4),
    pick_distance: wp.array(dtype=float),
    picker_low: wp.array(dtype=wp.vec3),
    picker_high: wp.array(dtype=wp.vec3),
    contact_radius: wp.array(dtype=float),
    speed: float,
    q: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    held: wp.array2d(dtype=wp.int32),
):
    """Per env, pickers in order: release if the pick flag is off, move (clipped to bounds),
    grasp the nearest free particle within reach of the *old* centre, carry the held one
    (never below the floor: a picker low over the ground would otherwise bury it)."""
    e = wp.tid()
    n = q.shape[1]
    for p in range(picker_q.shape[1]):
        a = action[e, p]
        pick = a[3] > 0.0
        old = picker_q[e, p]
        lo = picker_low[e]
        hi = picker_high[e]
        new = wp.vec3(
            wp.clamp(old[0] + a[0] * speed, lo[0], hi[0]),
            wp.clamp(old[1] + a[1] * speed, lo[1], hi[1]),
            wp.clamp(old[2] + a[2] * speed, lo[2], hi[2]),
        )
        h = int(held[e, p])
        if not pick:
            h = -1
        if pick and h < 0:
            best = float(1e30)
            bj = int(-1)
            reach = pick_distance[e]
            for j in range(n):
                taken = bool(False)
                for o in range(picker_q.shape[1]):
                    if o != p and held[e, o] == j:
                        taken = True
                if not taken:
                    d = wp.length(q[e, j] - old)
                    if d <= reach and d < best:
                        best = d
                        bj = j
            if bj >= 0:
                h = bj
        if h >= 0:
            x = q[e, h] + (new - old)
            q[e, h] = wp.vec3(x[0], wp.max(x[1], contact_radius[e]), x[2])
        picker_q[e, p] = new
        held[e, p] = h


@wp.kernel
def candidates_kernel(
    q: wp.array2d(dtype=wp.vec3),
    self_radius: wp.array(dtype=float),
    margin: float,
    nx: int,
    cand: wp.array3d(dtype=wp.int32),
    cand_d: wp.array3d(dtype=float),
):
    """Self-collision list: the K nearest particles outside the stencil filter within
    self_radius + margin, nearest first (ties: lower index first), -1 padded."""
    e, i = wp.tid()
    n = q.shape[1]
    k_max = cand.shape[2]
    xi = q[e, i]
    ri = i // nx
    ci = i - ri * nx
    radius = self_radius[e] + margin
    cnt = int(0)
    for j in range(n):
        rj = j // nx
        cj = j - rj * nx
        if wp.abs(ri - rj) > FILTER or wp.abs(ci - cj) > FILTER:
            d = wp.length(xi - q[e, j])
            if d < radius:
                pos = int(-1)
                if cnt < k_max:
                    pos = cnt
                    cnt = cnt + 1
                elif d < cand_d[e, i, k_max - 1]:
                    pos = k_max - 1
                if pos >= 0:
                    while pos > 0 and cand_d[e, i, pos - 1] > d:
                        cand_d[e, i, pos] = cand_d[e, i, pos - 1]
                        cand[e, i, pos] = cand[e, i, pos - 1]
                        pos = pos - 1
                    cand_d[e, i, pos] = d
                    cand[e, i, pos] = j
    for k in range(cnt, k_max):
        cand[e, i, k] = -1
        cand_d[e, i, k] = 0.0


@wp.kernel
def predict_kernel(
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    qd: wp.array2d(dtype=wp.vec3),
    gdt: float,
    damp: float,
    dt: float,
    x0: wp.array2d(dtype=wp.vec3),
    q: wp.array2d(dtype=wp.vec3),
):
    """x0 <- q; q <- q + v dt with v = (qd + g dt) * damp for free particles (in place)."""
    e, i = wp.tid()
    x = q[e, i]
    x0[e, i] = x
    if eff_w(inv_mass, held, e, i) > 0.0:
        v = (qd[e, i] + wp.vec3(0.0, -gdt, 0.0)) * damp
        q[e, i] = x + v * dt


@wp.func
def box_axis(depth: wp.vec3):
    ax = int(2)
    if depth[0] <= depth[1] and depth[0] <= depth[2]:
        ax = 0
    elif depth[1] <= depth[2]:
        ax = 1
    return ax


@wp.func
def project_contacts(
    p: wp.vec3,
    e: int,
    r: float,
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    picker_radius: float,
):
    """Picker spheres, then each box (push out through the nearest face), then the ground
    (y >= r) last, so no projection can leave a particle below the floor."""
    rad = picker_radius + r
    for k in range(picker_q.shape[1]):
        c = picker_q[e, k]
        d = p - c
        length = wp.length(d)
        if length < rad and length > EPS:
            p = c + d * (rad / length)
    for b in range(box_center.shape[1]):
        c = box_center[e, b]
        h = box_half[e, b] + wp.vec3(r, r, r)
        loc = p - c
        depth = wp.vec3(h[0] - wp.abs(loc[0]), h[1] - wp.abs(loc[1]), h[2] - wp.abs(loc[2]))
        if depth[0] > 0.0 and depth[1] > 0.0 and depth[2] > 0.0:
            ax = box_axis(depth)
            sgn = 1.0
            if loc[ax] < 0.0:
                sgn = -1.0
            p[ax] = c[ax] + sgn * h[ax]
    p = wp.vec3(p[0], wp.max(p[1], r), p[2])
    return p


@wp.kernel
def solve_kernel(
    x: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    rest: wp.array2d(dtype=float),
    stiffness: wp.array2d(dtype=float),
    cand: wp.array3d(dtype=wp.int32),
    self_radius: wp.array(dtype=float),
    use_self: int,
    nx: int,
    ny: int,
    relaxation: float,
    contact_radius: wp.array(dtype=float),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    picker_radius: wp.array(dtype=float),
    x_out: wp.array2d(dtype=wp.vec3),
):
    """One Jacobi pass: stencil distance constraints and self-collision, averaged (FleX local
    relaxation), then contact projection."""
    e, i = wp.tid()
    xi = x[e, i]
    wi = eff_w(inv_mass, held, e, i)
    if wi <= 0.0:
        x_out[e, i] = xi
        return
    r = i // nx
    c = i - r * nx
    acc = wp.vec3(0.0, 0.0, 0.0)
    cnt = 0.0
    for k in range(12):
        dr = 0
        dc = 0
        # STENCIL of model.py, in the same order
        if k == 0:
            dc = 1
        elif k == 1:
            dc = -1
        elif k == 2:
            dr = 1
        elif k == 3:
            dr = -1
        elif k == 4:
            dr = 1
            dc = 1
        elif k == 5:
            dr = 1
            dc = -1
        elif k == 6:
            dr = -1
            dc = 1
        elif k == 7:
            dr = -1
            dc = -1
        elif k == 8:
            dc = 2
        elif k == 9:
            dc = -2
        elif k == 10:
            dr = 2
        else:
            dr = -2
        rj = r + dr
        cj = c + dc
        stiff = stiffness[e, k]
        if rj >= 0 and rj < ny and cj >= 0 and cj < nx and stiff > 0.0:
            j = rj * nx + cj
            wj = eff_w(inv_mass, held, e, j)
            d = xi - x[e, j]
            length = wp.length(d)
            wsum = wi + wj
            if wsum > 0.0 and length > EPS:
                s = -stiff * (wi / wsum) * ((length - rest[e, k]) / length)
                acc = acc + d * s
                cnt = cnt + 1.0
    if use_self != 0:
        rs = self_radius[e]
        for kk in range(cand.shape[2]):
            j = cand[e, i, kk]
            if j >= 0:
                wj = eff_w(inv_mass, held, e, j)
                d = xi - x[e, j]
                length = wp.length(d)
                wsum = wi + wj
                if length < rs and length > EPS and wsum > 0.0:
                    s = (wi / wsum) * ((rs - length) / length)
                    acc = acc + d * s
                    cnt = cnt + 1.0
    p = xi
    if cnt > 0.0:
        p = xi + acc * (relaxation / wp.max(cnt, 1.0))
    p = project_contacts(p, e, contact_radius[e], box_center, box_half, picker_q, picker_radius[e])
    x_out[e, i] = p


@wp.kernel
def finalize_kernel(
    x0: wp.array2d(dtype=wp.vec3),
    xf: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    contact_radius: wp.array(dtype=float),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    gdt: float,
    damp: float,
    dt: float,
    friction: float,
    sleep_speed: float,
    max_speed: float,
    q: wp.array2d(dtype=wp.vec3),
    qd: wp.array2d(dtype=wp.vec3),
):
    """Coulomb friction on the substep's tangential motion (normal impulse estimated from the
    predicted approach speed), v = dx / dt, sleep threshold, speed clamp. In place on q, qd."""
    e, i = wp.tid()
    start = x0[e, i]
    if eff_w(inv_mass, held, e, i) <= 0.0:
        q[e, i] = start
        qd[e, i] = wp.vec3(0.0, 0.0, 0.0)
        return
    x = xf[e, i]
    r = contact_radius[e]
    # contact_normal
    normal = wp.vec3(0.0, 1.0, 0.0)
    touching = bool(x[1] <= r + CONTACT_TOL)
    for b in range(box_center.shape[1]):
        c = box_center[e, b]
        tol = r + CONTACT_TOL
        h = box_half[e, b] + wp.vec3(tol, tol, tol)
        loc = x - c
        depth = wp.vec3(h[0] - wp.abs(loc[0]), h[1] - wp.abs(loc[1]), h[2] - wp.abs(loc[2]))
        if depth[0] > 0.0 and depth[1] > 0.0 and depth[2] > 0.0:
            ax = box_axis(depth)
            sgn = 1.0
            if loc[ax] < 0.0:
                sgn = -1.0
            normal = wp.vec3(0.0, 0.0, 0.0)
            normal[ax] = sgn
            touching = True
    vp = (qd[e, i] + wp.vec3(0.0, -gdt, 0.0)) * damp
    vn_in = wp.max(0.0, -wp.dot(vp, normal))
    dx = x - start
    dxt = dx - normal * wp.dot(dx, normal)
    lt = wp.length(dxt)
    lim = friction * vn_in * dt
    if touching and lt > EPS:
        frac = 1.0
        if lt > lim:
            frac = lim / lt
        x = x - dxt * frac
    v = (x - start) / dt
    speed = wp.length(v)
    if speed < sleep_speed:
        x = start
        v = wp.vec3(0.0, 0.0, 0.0)
        speed = 0.0
    if speed > max_speed:
        v = v * (max_speed / wp.max(speed, EPS))
    q[e, i] = x
    qd[e, i] = v
