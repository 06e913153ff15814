"""Warp kernels of the position-based-dynamics solver. No JAX in this file.

Layout: every array is ``[env, particle]`` (vec3 for positions), launches are 2-D
``(env, particle)`` or 1-D ``(env,)``, so one launch covers all environments and env ``e``
only ever reads env ``e``'s data. Every kernel here has a pure-JAX twin of the same name in
:mod:`dmfd_jax.sim.jax_ops`, with the same operations in the same order.

Constraints are gathered per particle from the fixed grid stencil (no atomics), so results do
not depend on thread scheduling.
"""

from __future__ import annotations

import functools
from typing import Any

import warp as wp

from ..warp_bridge import kernel_module_options

# no adjoints (nothing differentiates through these kernels); fast math only when asked for
wp.set_module_options(kernel_module_options())
# The solve pass's CUDA launch bounds: 256-thread blocks, at least 4 resident per SM. That caps its registers
# at 64 a thread (65,536 per SM over 4 x 256 threads); uncapped, the compiler gives it more, so fewer blocks
# share an SM and fewer warps hide its memory latency. The same instructions either way, so the same result
# bit for bit (experiments/results/bench_pass_<device>.json, experiments/device/gpu_pass.sh).
SOLVE_LAUNCH_BOUNDS = (256, 4)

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


@wp.func
def box_axis(depth: wp.vec3):
    ax = int(2)
    if depth[0] <= depth[1] and depth[0] <= depth[2]:
        ax = 0
    elif depth[1] <= depth[2]:
        ax = 1
    return ax


@wp.func
def push_out_of_boxes(
    p: wp.vec3,
    prev: wp.vec3,
    e: int,
    r: float,
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
):
    """A point of radius r pushed out of each box in turn through the face it entered by: of the
    slabs ``prev`` (where it came from) lay outside, the one it entered last. The nearest face
    would push a particle sliding sideways into a box that stands on the table down through the
    box's bottom, into the table. ``prev`` inside too: the nearest face."""
    for b in range(box_center.shape[1]):
        c = box_center[e, b]
        h = box_half[e, b] + wp.vec3(r, r, r)
        loc = p - c
        depth = wp.vec3(h[0] - wp.abs(loc[0]), h[1] - wp.abs(loc[1]), h[2] - wp.abs(loc[2]))
        if depth[0] > 0.0 and depth[1] > 0.0 and depth[2] > 0.0:
            ploc = prev - c
            ax = int(box_axis(depth))
            side = float(loc[ax])
            best = float(-1.0)
            for k in range(3):
                out = wp.abs(ploc[k]) - h[k]
                if out >= 0.0:
                    t = out / (out + depth[k])  # share of the move made before entering slab k
                    if t > best:
                        best = t
                        ax = k
                        side = ploc[k]
            sgn = 1.0
            if side < 0.0:
                sgn = -1.0
            p[ax] = c[ax] + sgn * h[ax]
    return p


@wp.kernel
def picker_kernel(
    action: wp.array2d(dtype=wp.vec4),
    pick_distance: wp.array(dtype=float),
    picker_low: wp.array(dtype=wp.vec3),
    picker_high: wp.array(dtype=wp.vec3),
    contact_radius: wp.array(dtype=float),
    inv_mass: wp.array2d(dtype=float),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    speed: float,
    q: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    held: wp.array2d(dtype=wp.int32),
):
    """Per env, pickers in order: release if the pick flag is off, move (clipped to bounds, then
    the sphere pushed out of the static boxes: the reference's bounds reach 5 cm into the table),
    grasp the nearest free particle within reach of the *old* centre, carry the held one (pushed
    out of the boxes and kept above the floor: a kinematic particle meets no other contact, so
    a picker low over a surface would otherwise bury it)."""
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
        new = push_out_of_boxes(new, old, e, contact_radius[e], box_center, box_half)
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
                # pinned particles (inverse mass 0, e.g. under the pin box) cannot be picked up
                if not taken and inv_mass[e, j] > 0.0:
                    d = wp.length(q[e, j] - old)
                    if d <= reach and d < best:
                        best = d
                        bj = j
            if bj >= 0:
                h = bj
        if h >= 0:
            x = push_out_of_boxes(q[e, h] + (new - old), q[e, h], e, contact_radius[e], box_center, box_half)
            q[e, h] = wp.vec3(x[0], wp.max(x[1], contact_radius[e]), x[2])
        picker_q[e, p] = new
        held[e, p] = h


@wp.kernel
def free_inv_mass_kernel(
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    w: wp.array2d(dtype=float),
):
    """w <- eff_w: the inverse masses with the held particles' set to 0, once per simulator step
    (``held`` changes only in picker_kernel). The per-particle kernels after it get ``w`` as their
    inverse masses and an empty ``held`` (no columns), so each of their eff_w calls is one load
    instead of a loop over the pickers: the same values, so the same result bit for bit. Twin:
    jax_ops.effective_inv_mass (also once per simulator step there)."""
    e, i = wp.tid()
    w[e, i] = eff_w(inv_mass, held, e, i)


@wp.func
def insert_candidate(cand: wp.array3d(dtype=wp.int32), cand_d: wp.array3d(dtype=float), e: int, i: int,
                     cnt: int, j: int, d: float):
    """Insert (d, j) into the sorted list of (e, i); returns the new count. Ordered by distance,
    then index, so the list does not depend on the order candidates are visited in."""
    k_max = cand.shape[2]
    pos = int(-1)
    new_cnt = cnt
    if cnt < k_max:
        pos = cnt
        new_cnt = cnt + 1
    else:
        dl = cand_d[e, i, k_max - 1]
        if d < dl or (d == dl and j < cand[e, i, k_max - 1]):
            pos = k_max - 1
    if pos >= 0:
        while pos > 0 and (cand_d[e, i, pos - 1] > d or (cand_d[e, i, pos - 1] == d and cand[e, i, pos - 1] > j)):
            cand_d[e, i, pos] = cand_d[e, i, pos - 1]
            cand[e, i, pos] = cand[e, i, pos - 1]
            pos = pos - 1
        cand_d[e, i, pos] = d
        cand[e, i, pos] = j
    return new_cnt


@wp.func
def pad_candidates(cand: wp.array3d(dtype=wp.int32), cand_d: wp.array3d(dtype=float), e: int, i: int, cnt: int):
    for k in range(cnt, cand.shape[2]):
        cand[e, i, k] = -1
        cand_d[e, i, k] = 0.0


@wp.func
def filtered(i: int, j: int, nx: int):
    """True for grid neighbours within the stencil filter (they never self-collide)."""
    ri = i // nx
    rj = j // nx
    return wp.abs(ri - rj) <= FILTER and wp.abs((i - ri * nx) - (j - rj * nx)) <= FILTER


@wp.kernel
def candidates_kernel(
    q: wp.array2d(dtype=wp.vec3),
    self_radius: wp.array(dtype=float),
    margin: float,
    nx: int,
    cand: wp.array3d(dtype=wp.int32),
    cand_d: wp.array3d(dtype=float),
):
    """Self-collision list by brute force (O(N^2) per env): the K nearest particles outside the
    stencil filter within self_radius + margin, ordered by (distance, index), -1 padded.
    Kept as the simple oracle of the grid search below."""
    e, i = wp.tid()
    xi = q[e, i]
    radius = self_radius[e] + margin
    cnt = int(0)
    for j in range(q.shape[1]):
        if not filtered(i, j, nx):
            d = wp.length(xi - q[e, j])
            if d < radius:
                cnt = insert_candidate(cand, cand_d, e, i, cnt, j, d)
    pad_candidates(cand, cand_d, e, i, cnt)


# --- the same list through a uniform grid per env (O(N) per env) ---------------------------
# grid_setup (per env: bounding box -> origin, cell size >= search radius, dims with at most
# T cells), grid_count (atomic slot per particle in its cell), grid_scan (per-env prefix sum),
# grid_scatter (particles sorted by cell), grid_candidates (27 neighbour cells). The atomics
# make the order inside a cell arbitrary on a GPU; insert_candidate's (distance, index) order
# makes the resulting list independent of it.


@wp.func
def grid_fit(lo: wp.vec3, hi: wp.vec3, h0: float, num_cells: int, e: int, origin: wp.array(dtype=wp.vec3),
             cell: wp.array(dtype=float), dims: wp.array2d(dtype=wp.int32)):
    """Env e's grid over the box [lo, hi]: cells of at least h0, grown until at most num_cells."""
    h = float(h0)
    ext = hi - lo
    nxc = int(ext[0] / h) + 1
    nyc = int(ext[1] / h) + 1
    nzc = int(ext[2] / h) + 1
    # too many cells for the table: grow the cells (still >= the search radius)
    while nxc * nyc * nzc > num_cells:
        h = h * 1.25
        nxc = int(ext[0] / h) + 1
        nyc = int(ext[1] / h) + 1
        nzc = int(ext[2] / h) + 1
    origin[e] = lo
    cell[e] = h
    dims[e, 0] = nxc
    dims[e, 1] = nyc
    dims[e, 2] = nzc


@wp.kernel
def grid_setup_kernel(
    q: wp.array2d(dtype=wp.vec3),
    self_radius: wp.array(dtype=float),
    margin: float,
    num_cells: int,
    origin: wp.array(dtype=wp.vec3),
    cell: wp.array(dtype=float),
    dims: wp.array2d(dtype=wp.int32),
):
    e = wp.tid()
    lo = q[e, 0]
    hi = q[e, 0]
    for j in range(1, q.shape[1]):
        lo = wp.min(lo, q[e, j])
        hi = wp.max(hi, q[e, j])
    grid_fit(lo, hi, self_radius[e] + margin, num_cells, e, origin, cell, dims)


@wp.func
def cell_coord(x: wp.vec3, o: wp.vec3, h: float, dims: wp.array2d(dtype=wp.int32), e: int):
    cx = wp.clamp(int((x[0] - o[0]) / h), 0, dims[e, 0] - 1)
    cy = wp.clamp(int((x[1] - o[1]) / h), 0, dims[e, 1] - 1)
    cz = wp.clamp(int((x[2] - o[2]) / h), 0, dims[e, 2] - 1)
    return wp.vec3i(cx, cy, cz)


@wp.kernel
def grid_count_kernel(
    q: wp.array2d(dtype=wp.vec3),
    origin: wp.array(dtype=wp.vec3),
    cell: wp.array(dtype=float),
    dims: wp.array2d(dtype=wp.int32),
    count: wp.array2d(dtype=wp.int32),
    pcell: wp.array2d(dtype=wp.int32),
    slot: wp.array2d(dtype=wp.int32),
):
    e, i = wp.tid()
    c = cell_coord(q[e, i], origin[e], cell[e], dims, e)
    flat = (c[2] * dims[e, 1] + c[1]) * dims[e, 0] + c[0]
    pcell[e, i] = flat
    slot[e, i] = wp.atomic_add(count, e, flat, 1)


@wp.kernel
def grid_scan_kernel(count: wp.array2d(dtype=wp.int32), start: wp.array2d(dtype=wp.int32)):
    e = wp.tid()
    total = int(0)
    for c in range(count.shape[1]):
        start[e, c] = total
        total = total + count[e, c]


# --- the same two per-env steps with one thread block per env (CUDA; warp_ops.grid_launch) --------
# grid_setup and grid_scan loop over a whole env in one thread (N particles, 4 N cells): on a GPU
# that is thousands of memory reads in a row per simulator step, where every other kernel's thread
# makes a few dozen, so at small batches they set the step's pace. Here the block's threads split the loop and combine
# their parts with tile reductions and a tile scan. Same results: min / max and integer sums do not
# depend on the order. On the CPU a block is one thread (Warp's CPU tile semantics), i.e. the loops
# above.


@wp.kernel
def grid_setup_block_kernel(
    q: wp.array2d(dtype=wp.vec3),
    self_radius: wp.array(dtype=float),
    margin: float,
    num_cells: int,
    origin: wp.array(dtype=wp.vec3),
    cell: wp.array(dtype=float),
    dims: wp.array2d(dtype=wp.int32),
):
    e, lane = wp.tid()
    lo = q[e, 0]
    hi = q[e, 0]
    for j in range(lane, q.shape[1], wp.block_dim()):
        lo = wp.min(lo, q[e, j])
        hi = wp.max(hi, q[e, j])
    lo = wp.tile_extract(wp.tile_reduce(wp.min, wp.tile(lo, preserve_type=True)), 0)
    hi = wp.tile_extract(wp.tile_reduce(wp.max, wp.tile(hi, preserve_type=True)), 0)
    if lane == 0:
        grid_fit(lo, hi, self_radius[e] + margin, num_cells, e, origin, cell, dims)


@wp.kernel
def grid_scan_block_kernel(count: wp.array2d(dtype=wp.int32), start: wp.array2d(dtype=wp.int32)):
    e, lane = wp.tid()
    width = wp.block_dim()
    n = count.shape[1]
    total = int(0)
    for base in range(0, n, width):  # the same trip count in every thread: all reach the tile ops
        c = base + lane
        v = int(0)
        if c < n:
            v = count[e, c]
        t = wp.tile(v)
        before = wp.untile(wp.tile_scan_exclusive(t))
        if c < n:
            start[e, c] = total + before
        total = total + wp.tile_extract(wp.tile_sum(t), 0)


@wp.kernel
def grid_scatter_kernel(
    pcell: wp.array2d(dtype=wp.int32),
    slot: wp.array2d(dtype=wp.int32),
    start: wp.array2d(dtype=wp.int32),
    order: wp.array2d(dtype=wp.int32),
):
    e, i = wp.tid()
    order[e, start[e, pcell[e, i]] + slot[e, i]] = i


@wp.kernel
def grid_candidates_kernel(
    q: wp.array2d(dtype=wp.vec3),
    self_radius: wp.array(dtype=float),
    margin: float,
    nx: int,
    origin: wp.array(dtype=wp.vec3),
    cell: wp.array(dtype=float),
    dims: wp.array2d(dtype=wp.int32),
    count: wp.array2d(dtype=wp.int32),
    start: wp.array2d(dtype=wp.int32),
    order: wp.array2d(dtype=wp.int32),
    cand: wp.array3d(dtype=wp.int32),
    cand_d: wp.array3d(dtype=float),
):
    e, i = wp.tid()
    xi = q[e, i]
    radius = self_radius[e] + margin
    c = cell_coord(xi, origin[e], cell[e], dims, e)
    cnt = int(0)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                x = c[0] + dx
                y = c[1] + dy
                z = c[2] + dz
                if x >= 0 and x < dims[e, 0] and y >= 0 and y < dims[e, 1] and z >= 0 and z < dims[e, 2]:
                    flat = (z * dims[e, 1] + y) * dims[e, 0] + x
                    s0 = start[e, flat]
                    for k in range(count[e, flat]):
                        j = order[e, s0 + k]
                        if not filtered(i, j, nx):
                            d = wp.length(xi - q[e, j])
                            if d < radius:
                                cnt = insert_candidate(cand, cand_d, e, i, cnt, j, d)
    pad_candidates(cand, cand_d, e, i, cnt)


# Each per-particle kernel of a substep (predict, solve, finalize) is a wp.func called by its
# one-pass kernel and by the fused substep kernel below, so both paths run the same code.
@wp.func
def predicted(
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    qd: wp.array2d(dtype=wp.vec3),
    gdt: float,
    damp: float,
    dt: float,
    x: wp.vec3,
    e: int,
    i: int,
):
    """Particle i's predicted position from x: x + v dt for a free particle, x for a held one."""
    if eff_w(inv_mass, held, e, i) > 0.0:
        v = (qd[e, i] + wp.vec3(0.0, -gdt, 0.0)) * damp
        return x + v * dt
    return x


@wp.func
def predict_particle(
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    qd: wp.array2d(dtype=wp.vec3),
    gdt: float,
    damp: float,
    dt: float,
    x0: wp.array2d(dtype=wp.vec3),
    q: wp.array2d(dtype=wp.vec3),
    e: int,
    i: int,
):
    x = q[e, i]
    x0[e, i] = x
    q[e, i] = predicted(inv_mass, held, qd, gdt, damp, dt, x, e, i)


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
    predict_particle(inv_mass, held, qd, gdt, damp, dt, x0, q, e, i)


@wp.func
def project_contacts(
    p: wp.vec3,
    prev: wp.vec3,
    e: int,
    r: float,
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    picker_radius: float,
):
    """Picker spheres, then each box (push out through the face entered from ``prev``, the
    substep's start), then the ground (y >= r) last, so no projection can leave a particle below
    the floor."""
    rad = picker_radius + r
    for k in range(picker_q.shape[1]):
        c = picker_q[e, k]
        d = p - c
        length = wp.length(d)
        if length < rad and length > EPS:
            p = c + d * (rad / length)
    p = push_out_of_boxes(p, prev, e, r, box_center, box_half)
    p = wp.vec3(p[0], wp.max(p[1], r), p[2])
    return p


@wp.func
def stencil_offset(k: int):
    """(d_row, d_col) of stencil entry k: model.STENCIL, in the same order."""
    dr = 0
    dc = 0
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
    return wp.vec2i(dr, dc)


@wp.func
def in_grid(r: int, c: int, nx: int, ny: int):
    return r >= 0 and r < ny and c >= 0 and c < nx


@wp.func
def self_collision(
    acc: wp.vec3,
    cnt: float,
    x: Any,
    x0: Any,
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    cand: wp.array3d(dtype=wp.int32),
    self_radius: wp.array(dtype=float),
    self_friction: float,
    e: int,
    ep: int,
    i: int,
    xi: wp.vec3,
    wi: float,
):
    """Self-collision corrections of particle i against its candidate list, added to ``acc`` in
    the list's order, and their count added to ``cnt``."""
    rs = self_radius[e]
    for kk in range(cand.shape[2]):
        j = cand[e, i, kk]
        if j < 0:
            break  # the list is -1 padded at its end: most particles read one entry
        wj = eff_w(inv_mass, held, e, j)
        d = xi - x[ep, j]
        length = wp.length(d)
        wsum = wi + wj
        if length < rs and length > EPS and wsum > 0.0:
            s = (wi / wsum) * ((rs - length) / length)
            corr = d * s
            # particle friction (FleX particleFriction): cancel the pair's relative tangential
            # motion over the substep, up to friction x penetration, so folds do not slide open
            n = d / length
            rel = (xi - x0[ep, i]) - (x[ep, j] - x0[ep, j])
            rel_t = rel - n * wp.dot(rel, n)
            lt = wp.length(rel_t)
            if lt > EPS:
                lim = self_friction * (rs - length)
                frac = float(1.0)
                if lt > lim:
                    frac = lim / lt
                corr = corr - rel_t * ((wi / wsum) * frac)
            acc = acc + corr
            cnt = cnt + 1.0
    return acc, cnt


@wp.func
def solve_particle(
    x: Any,
    x0: Any,
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    rest: wp.array2d(dtype=float),
    stiffness: wp.array2d(dtype=float),
    cand: wp.array3d(dtype=wp.int32),
    self_radius: wp.array(dtype=float),
    use_self: int,
    self_friction: float,
    nx: int,
    ny: int,
    relaxation: float,
    contact_radius: wp.array(dtype=float),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    picker_radius: wp.array(dtype=float),
    e: int,
    ep: int,
    i: int,
):
    """One Jacobi pass: stencil distance constraints and self-collision, averaged (FleX local
    relaxation), then contact projection. x and x0 are read at row ``ep``: the env's row e of the
    global arrays, or row 0 of the shared-memory tiles of substeps_shared_kernel."""
    xi = x[ep, i]
    wi = eff_w(inv_mass, held, e, i)
    if wi <= 0.0:
        return xi
    r = i // nx
    c = i - r * nx
    acc = wp.vec3(0.0, 0.0, 0.0)
    cnt = 0.0
    for k in range(12):
        o = stencil_offset(k)
        dr = o[0]
        dc = o[1]
        rj = r + dr
        cj = c + dc
        stiff = stiffness[e, k]
        if rj >= 0 and rj < ny and cj >= 0 and cj < nx and stiff > 0.0:
            j = rj * nx + cj
            wj = eff_w(inv_mass, held, e, j)
            d = xi - x[ep, j]
            length = wp.length(d)
            wsum = wi + wj
            if wsum > 0.0 and length > EPS:
                s = -stiff * (wi / wsum) * ((length - rest[e, k]) / length)
                acc = acc + d * s
                cnt = cnt + 1.0
    if use_self != 0:
        acc, cnt = self_collision(acc, cnt, x, x0, inv_mass, held, cand, self_radius, self_friction, e, ep, i, xi,
                                  wi)
    p = xi
    if cnt > 0.0:
        p = xi + acc * (relaxation / wp.max(cnt, 1.0))
    p = project_contacts(p, x0[ep, i], e, contact_radius[e], box_center, box_half, picker_q, picker_radius[e])
    return p


@wp.kernel(launch_bounds=SOLVE_LAUNCH_BOUNDS)
def solve_kernel(
    x: wp.array2d(dtype=wp.vec3),
    x0: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    rest: wp.array2d(dtype=float),
    stiffness: wp.array2d(dtype=float),
    cand: wp.array3d(dtype=wp.int32),
    self_radius: wp.array(dtype=float),
    use_self: int,
    self_friction: float,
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
    x_out[e, i] = solve_particle(x, x0, inv_mass, held, rest, stiffness, cand, self_radius, use_self, self_friction,
                                 nx, ny, relaxation, contact_radius, box_center, box_half, picker_q, picker_radius,
                                 e, e, i)


# --- XPBD (SimConfig.solver = "xpbd") -------------------------------------------------------
# Material in physical units (compliance per constraint scaled by its rest length and the cell
# area, see state.xpbd_coefficients), so refining the grid refines the same cloth instead of
# stiffening it, as PBD's per-pass stiffness does.
#
# Jacobi, in the same gather layout as the PBD pass: every thread owns one particle and recomputes
# each constraint it is in from the iteration's input positions. The multiplier lambda is stored
# per (particle, constraint) pair, not per constraint: a thread writes only its own slots, so there
# are no atomics and no write races, and both (all three, for a bend) owners of a constraint evaluate
# the same expression of the same inputs, so their copies agree. Jacobi applies every constraint's
# correction at once; to keep that from overshooting, each particle's mass is split evenly over its
# constraints (mass splitting): a constraint sees particle i with inverse mass n_i w_i. This scales the
# step, not the fixed point: lambda and the positions move by the same delta-lambda, so a converged
# pass satisfies XPBD's C + alpha~ lambda = 0 exactly as Gauss-Seidel would. Few iterations per
# substep and many substeps ("small steps") then converge towards the implicit dynamics of that
# material, independent of the grid.
#
# Bending: the PBD +-2 distance springs are flat at zero bend angle (their length changes with the
# square of the angle), so their resistance depends on the pass count, not on a material constant.
# XPBD uses instead, per grid line, the discrete curvature v = x[i - d] - 2 x[i] + x[i + d] with
# constraint C = |v| and compliance spacing^3 / (D x other spacing): its energy |v|^2 / (2 alpha)
# integrates D / 2 x curvature^2 over the cell, the quadratic (isometric) bending model restricted to
# the grid lines, whose stiffness is the material's D at every resolution.


@wp.func
def bend_shift(oo: int):
    """Slot oo of a direction's three bends: centred on the particle (0), on its +1 (1), -1 (2)."""
    o = int(0)
    if oo == 1:
        o = 1
    elif oo == 2:
        o = -1
    return o


@wp.func
def xpbd_valence(stiffness: wp.array2d(dtype=float), e: int, r: int, c: int, nx: int, ny: int):
    """Number of XPBD constraints on particle (r, c): stretch and shear entries, then per direction
    the bends centred on it, on its +1 and on its -1 neighbour."""
    n = float(0.0)
    for k in range(8):
        o = stencil_offset(k)
        if stiffness[e, k] > 0.0 and in_grid(r + o[0], c + o[1], nx, ny):
            n = n + 1.0
    for dirn in range(2):
        dr = int(0)
        dc = int(1)
        kb = int(8)
        if dirn == 1:
            dr = 1
            dc = 0
            kb = 10
        if stiffness[e, kb] > 0.0:
            for oo in range(3):
                sh = bend_shift(oo)
                rc = r + sh * dr
                cc = c + sh * dc
                if in_grid(rc - dr, cc - dc, nx, ny) and in_grid(rc + dr, cc + dc, nx, ny):
                    n = n + 1.0
    return n


@wp.kernel
def xpbd_valence_kernel(stiffness: wp.array2d(dtype=float), nx: int, ny: int, valence: wp.array2d(dtype=float)):
    """valence[e, i]: xpbd_valence of every particle, once per env step (it depends on the grid and
    on which stencil entries exist only), so a pass reads it instead of recounting neighbours'."""
    e, i = wp.tid()
    r = i // nx
    valence[e, i] = xpbd_valence(stiffness, e, r, i - r * nx, nx, ny)


@wp.func
def xpbd_self_and_contacts(
    p: wp.vec3,
    x: wp.array2d(dtype=wp.vec3),
    x0: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    cand: wp.array3d(dtype=wp.int32),
    self_radius: wp.array(dtype=float),
    use_self: int,
    self_friction: float,
    relaxation: float,
    contact_radius: wp.array(dtype=float),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    picker_radius: wp.array(dtype=float),
    e: int,
    i: int,
    xi: wp.vec3,
    wi: float,
):
    """The tail of both XPBD passes (jax_ops.xpbd_self_and_contacts): self-collision measured at the
    pass's input x and averaged into p, then contact projection."""
    q = p
    if use_self != 0:
        acc_s, cnt_s = self_collision(wp.vec3(0.0, 0.0, 0.0), 0.0, x, x0, inv_mass, held, cand, self_radius,
                                      self_friction, e, e, i, xi, wi)
        if cnt_s > 0.0:
            q = q + acc_s * (relaxation / wp.max(cnt_s, 1.0))
    return project_contacts(q, x0[e, i], e, contact_radius[e], box_center, box_half, picker_q, picker_radius[e])


@wp.kernel
def solve_xpbd_kernel(
    x: wp.array2d(dtype=wp.vec3),
    x0: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    rest: wp.array2d(dtype=float),
    stiffness: wp.array2d(dtype=float),
    cand: wp.array3d(dtype=wp.int32),
    self_radius: wp.array(dtype=float),
    use_self: int,
    self_friction: float,
    nx: int,
    ny: int,
    relaxation: float,
    a_stretch: float,
    a_shear: float,
    a_bend: float,
    contact_radius: wp.array(dtype=float),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    picker_radius: wp.array(dtype=float),
    valence: wp.array2d(dtype=float),
    lam: wp.array3d(dtype=float),
    x_out: wp.array2d(dtype=wp.vec3),
):
    """One Jacobi pass of the XPBD stencil constraints (stretch, shear, grid-line bending), then
    self-collision averaged as in the PBD pass, then contact projection. ``lam`` [E, N, slots] is
    read and written in place: each thread touches only its own particle's slots."""
    e, i = wp.tid()
    xi = x[e, i]
    wi = eff_w(inv_mass, held, e, i)
    if wi <= 0.0:
        x_out[e, i] = xi
        return
    r = i // nx
    c = i - r * nx
    nwi = valence[e, i] * wi
    acc = wp.vec3(0.0, 0.0, 0.0)
    for k in range(8):
        o = stencil_offset(k)
        rj = r + o[0]
        cj = c + o[1]
        if stiffness[e, k] > 0.0 and in_grid(rj, cj, nx, ny):
            j = rj * nx + cj
            nwj = valence[e, j] * eff_w(inv_mass, held, e, j)
            d = xi - x[e, j]
            length = wp.length(d)
            rl = rest[e, k]
            alpha = a_shear * rl * rl
            if k < 4:
                alpha = a_stretch * rl * rl
            den = nwi + nwj + alpha
            if length > EPS and den > 0.0:
                dl = relaxation * (-(length - rl) - alpha * lam[e, i, k]) / den
                acc = acc + d * (wi * dl / length)
                lam[e, i, k] = lam[e, i, k] + dl
    slot = int(8)
    for dirn in range(2):
        dr = int(0)
        dc = int(1)
        kb = int(8)
        spacing = rest[e, 0]
        if dirn == 1:
            dr = 1
            dc = 0
            kb = 10
            spacing = rest[e, 2]
        alpha = a_bend * (spacing * spacing) * (spacing * spacing)
        for oo in range(3):
            sh = bend_shift(oo)
            rc = r + sh * dr
            cc = c + sh * dc
            if stiffness[e, kb] > 0.0 and in_grid(rc - dr, cc - dc, nx, ny) and in_grid(rc + dr, cc + dc, nx, ny):
                im = (rc - dr) * nx + (cc - dc)
                ic = rc * nx + cc
                ip = (rc + dr) * nx + (cc + dc)
                v = x[e, im] - 2.0 * x[e, ic] + x[e, ip]
                length = wp.length(v)
                nwm = valence[e, im] * eff_w(inv_mass, held, e, im)
                nwc = valence[e, ic] * eff_w(inv_mass, held, e, ic)
                nwp = valence[e, ip] * eff_w(inv_mass, held, e, ip)
                den = nwm + 4.0 * nwc + nwp + alpha
                if length > EPS and den > 0.0:
                    dl = relaxation * (-length - alpha * lam[e, i, slot]) / den
                    coef = float(1.0)
                    if oo == 0:
                        coef = -2.0
                    acc = acc + v * (coef * wi * dl / length)
                    lam[e, i, slot] = lam[e, i, slot] + dl
            slot = slot + 1
    p = xi + acc
    x_out[e, i] = xpbd_self_and_contacts(p, x, x0, inv_mass, held, cand, self_radius, use_self, self_friction,
                                         relaxation, contact_radius, box_center, box_half, picker_q, picker_radius,
                                         e, i, xi, wi)


# --- XPBD, Gauss-Seidel sweep (SimConfig.xpbd_sweep = "gauss_seidel") ---------------------------
# The same constraints and compliances as the Jacobi pass above, solved one colour at a time
# (model.XPBD_GS_SLOTS): every thread owns one constraint, whose particles no other constraint of its
# colour touches, so it updates them in place with no atomics and no races, and the next colour sees
# the result. No mass splitting: each constraint's step uses its particles' own inverse masses, as
# sequential XPBD does, and the multiplier lambda is stored once, with the constraint's owner. This
# converges in far fewer passes than Jacobi (whose split masses shrink every correction by the
# particle's constraint count); with substeps short against the time a stretch wave takes to cross
# a cell (defaults.xpbd_substeps), a few passes leave a solve error that does not grow with the grid.
# Self-collision and contacts stay a Jacobi pass after the colours (xpbd_gs_contacts_kernel), as in
# the other solvers.


@wp.kernel
def xpbd_gs_kernel(
    x: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    rest: wp.array2d(dtype=float),
    stiffness: wp.array2d(dtype=float),
    nx: int,
    ny: int,
    slot: int,
    dr: int,
    dc: int,
    k_enable: int,
    k_rest: int,
    kind: int,
    axis: int,
    residue: int,
    period: int,
    relaxation: float,
    alpha_coef: float,
    lam: wp.array3d(dtype=float),
):
    """One colour of one constraint slot: launch (env, a, b) owns the constraint at row a, column
    residue + period b (axis 1) or row residue + period a, column b (axis 0). ``alpha_coef`` is the
    slot's coefficient of state.xpbd_coefficients. Updates x and lam in place."""
    e, ta, tb = wp.tid()
    r = ta
    c = tb
    if axis == 0:
        r = residue + period * ta
    else:
        c = residue + period * tb
    if stiffness[e, k_enable] <= 0.0:
        return
    if kind == 0:
        rj = r + dr
        cj = c + dc
        if in_grid(r, c, nx, ny) and in_grid(rj, cj, nx, ny):
            i = r * nx + c
            j = rj * nx + cj
            wi = eff_w(inv_mass, held, e, i)
            wj = eff_w(inv_mass, held, e, j)
            d = x[e, i] - x[e, j]
            length = wp.length(d)
            rl = rest[e, k_rest]
            alpha = alpha_coef * rl * rl
            den = wi + wj + alpha
            if length > EPS and den > 0.0:
                dl = relaxation * (-(length - rl) - alpha * lam[e, i, slot]) / den
                lam[e, i, slot] = lam[e, i, slot] + dl
                x[e, i] = x[e, i] + d * (wi * dl / length)
                x[e, j] = x[e, j] - d * (wj * dl / length)
    else:
        if in_grid(r - dr, c - dc, nx, ny) and in_grid(r + dr, c + dc, nx, ny):
            im = (r - dr) * nx + (c - dc)
            ic = r * nx + c
            ip = (r + dr) * nx + (c + dc)
            wm = eff_w(inv_mass, held, e, im)
            wc = eff_w(inv_mass, held, e, ic)
            wpp = eff_w(inv_mass, held, e, ip)
            v = x[e, im] - 2.0 * x[e, ic] + x[e, ip]
            length = wp.length(v)
            spacing = rest[e, k_rest]
            alpha = alpha_coef * (spacing * spacing) * (spacing * spacing)
            den = wm + 4.0 * wc + wpp + alpha
            if length > EPS and den > 0.0:
                dl = relaxation * (-length - alpha * lam[e, ic, slot]) / den
                lam[e, ic, slot] = lam[e, ic, slot] + dl
                x[e, im] = x[e, im] + v * (wm * dl / length)
                x[e, ic] = x[e, ic] + v * (-2.0 * wc * dl / length)
                x[e, ip] = x[e, ip] + v * (wpp * dl / length)


@wp.kernel
def xpbd_gs_contacts_kernel(
    x: wp.array2d(dtype=wp.vec3),
    x0: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    cand: wp.array3d(dtype=wp.int32),
    self_radius: wp.array(dtype=float),
    use_self: int,
    self_friction: float,
    relaxation: float,
    contact_radius: wp.array(dtype=float),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    picker_radius: wp.array(dtype=float),
    x_out: wp.array2d(dtype=wp.vec3),
):
    """The pass that follows the colours: self-collision averaged as in the PBD pass, then contact
    projection (the tail of solve_xpbd_kernel)."""
    e, i = wp.tid()
    xi = x[e, i]
    wi = eff_w(inv_mass, held, e, i)
    if wi <= 0.0:
        x_out[e, i] = xi
        return
    x_out[e, i] = xpbd_self_and_contacts(xi, x, x0, inv_mass, held, cand, self_radius, use_self, self_friction,
                                         relaxation, contact_radius, box_center, box_half, picker_q, picker_radius,
                                         e, i, xi, wi)


@wp.kernel
def step_sleep_kernel(
    q_start: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    dt: float,
    sleep_speed: float,
    q: wp.array2d(dtype=wp.vec3),
    qd: wp.array2d(dtype=wp.vec3),
):
    """XPBD's sleep test, over the whole simulator step: slower free particles keep their start
    position and stop. In place on q, qd."""
    e, i = wp.tid()
    if eff_w(inv_mass, held, e, i) > 0.0:
        if wp.length(q[e, i] - q_start[e, i]) / dt < sleep_speed:
            q[e, i] = q_start[e, i]
            qd[e, i] = wp.vec3(0.0, 0.0, 0.0)


@wp.func
def finalized(
    start: wp.vec3,
    x: wp.vec3,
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
    qd: wp.array2d(dtype=wp.vec3),
    e: int,
    i: int,
):
    """Particle i's (position, velocity) at the end of a substep from its start and its solved
    position x (finalize_kernel's body, returned rather than written: the shared-memory kernel
    writes them its own way)."""
    if eff_w(inv_mass, held, e, i) <= 0.0:
        return start, wp.vec3(0.0, 0.0, 0.0)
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
    return x, v


@wp.func
def finalize_particle(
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
    e: int,
    i: int,
):
    x, v = finalized(x0[e, i], xf[e, i], inv_mass, held, contact_radius, box_center, box_half, gdt, damp, dt,
                     friction, sleep_speed, max_speed, qd, e, i)
    q[e, i] = x
    qd[e, i] = v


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
    finalize_particle(x0, xf, inv_mass, held, contact_radius, box_center, box_half, gdt, damp, dt, friction,
                      sleep_speed, max_speed, q, qd, e, i)


# --- all substeps of one simulator step in one launch (SimConfig.substep_block; warp_ops) -----------
# The per-pass path launches predict, `iterations` solve passes and finalize for every substep:
# 4 x 12 = 48 launches per simulator step, most of an env step's ~430, each too small to fill a GPU
# at small batches. Here one thread block owns one env for the whole step: its threads split the
# particles, and a block barrier between the passes stands where the launch boundary stood (a pass
# reads its neighbours' positions from the previous one). Same funcs, same order per particle, the
# same Jacobi ping-pong (q -> xa -> q ...), so the result is bitwise the per-pass path's (its JAX twin is
# therefore the per-pass twin, jax_ops.env_step). The env's arrays stay in global memory. Off by default:
# on an H100 it is slower than the per-pass launches it replaces (presumably as one block runs a whole env's
# passes on one SM, with few threads to hide memory latency; experiments/results/bench_fused_threads_*.json);
# kept as the tested starting point for a version that holds the env in shared memory.


@wp.func
def block_barrier(lane: int):
    """Waits for every thread of the block: Warp's block-wide tile reduction synchronises the block
    before it reads the shared tile (on the CPU a block is one thread and this is a no-op sum)."""
    return wp.tile_extract(wp.tile_sum(wp.tile(lane)), 0)


@wp.kernel
def substeps_block_kernel(
    inv_mass: wp.array2d(dtype=float),
    held: wp.array2d(dtype=wp.int32),
    rest: wp.array2d(dtype=float),
    stiffness: wp.array2d(dtype=float),
    cand: wp.array3d(dtype=wp.int32),
    self_radius: wp.array(dtype=float),
    use_self: int,
    self_friction: float,
    nx: int,
    ny: int,
    relaxation: float,
    contact_radius: wp.array(dtype=float),
    box_center: wp.array2d(dtype=wp.vec3),
    box_half: wp.array2d(dtype=wp.vec3),
    picker_q: wp.array2d(dtype=wp.vec3),
    picker_radius: wp.array(dtype=float),
    gdt: float,
    damp: float,
    dt: float,
    friction: float,
    sleep_speed: float,
    max_speed: float,
    substeps: int,
    iterations: int,
    q: wp.array2d(dtype=wp.vec3),
    qd: wp.array2d(dtype=wp.vec3),
    x0: wp.array2d(dtype=wp.vec3),
    xa: wp.array2d(dtype=wp.vec3),
):
    """``substeps`` x (predict, ``iterations`` PBD Jacobi passes, finalize) for env ``e``, in place
    on q and qd; xa is the ping-pong partner, x0 the substep's start (as in the per-pass path)."""
    e, lane = wp.tid()
    width = wp.block_dim()
    n = q.shape[1]
    for _s in range(substeps):
        for i in range(lane, n, width):
            predict_particle(inv_mass, held, qd, gdt, damp, dt, x0, q, e, i)
        block_barrier(lane)
        for it in range(iterations):
            # Jacobi ping-pong: even passes read q and write xa, odd passes the other way round
            src = wp.where(it % 2 == 0, q, xa)
            dst = wp.where(it % 2 == 0, xa, q)
            for i in range(lane, n, width):
                dst[e, i] = solve_particle(src, x0, inv_mass, held, rest, stiffness, cand, self_radius, use_self,
                                           self_friction, nx, ny, relaxation, contact_radius, box_center, box_half,
                                           picker_q, picker_radius, e, e, i)
            block_barrier(lane)
        # finalize reads and writes only particle i: no barrier before the next substep's predict
        xf = wp.where(iterations % 2 == 0, q, xa)  # where the last pass landed
        for i in range(lane, n, width):
            finalize_particle(x0, xf, inv_mass, held, contact_radius, box_center, box_half, gdt, damp, dt, friction,
                              sleep_speed, max_speed, q, qd, e, i)


# --- the fused substeps with the env's positions in shared memory (SimConfig.substep_shared) ------
# The same loop as substeps_block_kernel, but q, its ping-pong partner and the substep start live
# in one block's shared memory for the whole simulator step: a pass's ~20 neighbour reads per particle
# come from shared memory instead of L2 / global memory, and q goes back to global memory once per
# simulator step. Tile shapes are compile-time constants in Warp, so one kernel is built per particle
# count. 3 x 12 bytes per particle: the 40 x 40 default grid takes 57.6 KB (a Hopper block may have
# up to 227 KB), the 120 x 120 reference grid does not fit (warp_ops checks before launching). Same
# funcs in the same order on the same values: bitwise the per-pass path's result.


@functools.cache
def substeps_shared_kernel(n: int, block_dim: int):
    """The shared-memory fused substep kernel for clothes of ``n`` particles launched with ``block_dim``
    threads per env (same arguments as substeps_block_kernel; x0 and xa are unused, their shared tiles
    stand in for them). ``block_dim`` is the kernel's launch bound, so the CUDA compiler keeps its
    registers within what a block of that many threads may have (up to 1024 threads x 64 registers)
    instead of failing the launch."""

    @wp.kernel(module="unique", module_options=kernel_module_options(), launch_bounds=block_dim)
    def substeps_shared(
        inv_mass: wp.array2d(dtype=float),
        held: wp.array2d(dtype=wp.int32),
        rest: wp.array2d(dtype=float),
        stiffness: wp.array2d(dtype=float),
        cand: wp.array3d(dtype=wp.int32),
        self_radius: wp.array(dtype=float),
        use_self: int,
        self_friction: float,
        nx: int,
        ny: int,
        relaxation: float,
        contact_radius: wp.array(dtype=float),
        box_center: wp.array2d(dtype=wp.vec3),
        box_half: wp.array2d(dtype=wp.vec3),
        picker_q: wp.array2d(dtype=wp.vec3),
        picker_radius: wp.array(dtype=float),
        gdt: float,
        damp: float,
        dt: float,
        friction: float,
        sleep_speed: float,
        max_speed: float,
        substeps: int,
        iterations: int,
        q: wp.array2d(dtype=wp.vec3),
        qd: wp.array2d(dtype=wp.vec3),
        x0: wp.array2d(dtype=wp.vec3),
        xa: wp.array2d(dtype=wp.vec3),
    ):
        e, lane = wp.tid()
        width = wp.block_dim()
        # Every thread runs the same number of chunks (slot i = chunk * width + lane, masked past n):
        # writes into a shared tile are cooperative (tile_scatter_masked synchronises the block after
        # them), and an element assignment (t[0, i] = v) would synchronise inside a per-thread loop of
        # unequal trip counts, which deadlocks a GPU block. Reads (t[0, j]) do not synchronise.
        chunks = (n + width - 1) // width
        qs = wp.tile_load(q, shape=(1, n), offset=(e, 0), storage="shared")
        xs = wp.tile_zeros(shape=(1, n), dtype=wp.vec3, storage="shared")
        x0s = wp.tile_zeros(shape=(1, n), dtype=wp.vec3, storage="shared")
        block_barrier(lane)
        for _s in range(substeps):
            for c in range(chunks):
                i = c * width + lane
                k = wp.min(i, n - 1)  # a masked slot computes particle n - 1 and writes nothing
                x = qs[0, k]
                wp.tile_scatter_masked(x0s, 0, k, x, i < n)
                wp.tile_scatter_masked(qs, 0, k, predicted(inv_mass, held, qd, gdt, damp, dt, x, e, k), i < n)
            for it in range(iterations):
                # Jacobi ping-pong between the two tiles: even passes read qs and write xs. A pass only
                # writes the tile it does not read, and the scatter's synchronisation after the last chunk
                # makes the whole pass visible before the next one reads it.
                for c in range(chunks):
                    i = c * width + lane
                    k = wp.min(i, n - 1)
                    if it % 2 == 0:
                        p = solve_particle(qs, x0s, inv_mass, held, rest, stiffness, cand, self_radius, use_self,
                                           self_friction, nx, ny, relaxation, contact_radius, box_center, box_half,
                                           picker_q, picker_radius, e, 0, k)
                        wp.tile_scatter_masked(xs, 0, k, p, i < n)
                    else:
                        p = solve_particle(xs, x0s, inv_mass, held, rest, stiffness, cand, self_radius, use_self,
                                           self_friction, nx, ny, relaxation, contact_radius, box_center, box_half,
                                           picker_q, picker_radius, e, 0, k)
                        wp.tile_scatter_masked(qs, 0, k, p, i < n)
            # finalize reads and writes only particle i (as does the next predict)
            for c in range(chunks):
                i = c * width + lane
                k = wp.min(i, n - 1)
                xf = qs[0, k]
                if iterations % 2 == 1:
                    xf = xs[0, k]  # where the last pass landed
                x, v = finalized(x0s[0, k], xf, inv_mass, held, contact_radius, box_center, box_half, gdt, damp,
                                 dt, friction, sleep_speed, max_speed, qd, e, k)
                if i < n:
                    qd[e, i] = v
                wp.tile_scatter_masked(qs, 0, k, x, i < n)
        wp.tile_store(q, qs, offset=(e, 0))

    return substeps_shared
