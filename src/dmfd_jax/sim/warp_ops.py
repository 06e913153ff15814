"""One env step of the Warp solver as a single jit-able JAX op.

All launches of an env step (8 simulator steps x substeps x iterations, ~100-1000 kernels)
run inside one ``jax_callable``: on a GPU Warp captures them once as a CUDA graph and replays
it, so the step costs one custom call. Scratch buffers (substep start positions, the Jacobi
ping-pong partner, the self-collision list, the free particles' inverse masses) are declared as
extra outputs so JAX owns all memory and nothing is allocated during capture (the empty held list
handed to the kernels after the pickers has no columns, so it allocates nothing either).
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import warp as wp

from .. import warp_bridge
from . import kernels as K
from .model import NUM_XPBD_GS_SLOTS, NUM_XPBD_SLOTS, XPBD_GS_SLOTS, Model
from .state import SimConfig, SimState, xpbd_coefficients

_A2F = wp.array2d(dtype=float)
_A1F = wp.array(dtype=float)
_A2V = wp.array2d(dtype=wp.vec3)
_A1V = wp.array(dtype=wp.vec3)
_A2I = wp.array2d(dtype=wp.int32)
_A3I = wp.array3d(dtype=wp.int32)
_A3F = wp.array3d(dtype=float)


@functools.lru_cache(maxsize=64)
def _step_callable(cfg: SimConfig, nx: int, ny: int, graph_mode: str):
    dt = cfg.substep_dt
    gdt = cfg.gravity * dt
    damp = max(0.0, 1.0 - cfg.damping * dt)
    use_self = 1 if cfg.self_collision else 0
    xpbd = cfg.solver == "xpbd"
    gs = xpbd and cfg.xpbd_sweep == "gauss_seidel"
    a_stretch, a_shear, a_bend = xpbd_coefficients(cfg)
    colours = gs_colours(cfg, nx, ny) if gs else ()
    fused = cfg.substep_block > 0  # SimConfig rejects it for XPBD
    if cfg.substep_shared:
        check_shared_fits(nx * ny)
    # chosen once per callable, not per simulator step
    fused_kernel = (K.substeps_shared_kernel(nx * ny, cfg.substep_block) if cfg.substep_shared
                    else K.substeps_block_kernel)

    def env_step(
        rest: _A2F, stiffness: _A2F, contact_radius: _A1F, self_radius: _A1F,
        box_center: _A2V, box_half: _A2V, picker_radius: _A1F, pick_distance: _A1F,
        picker_low: _A1V, picker_high: _A1V,
        q_in: _A2V, qd_in: _A2V, inv_mass: _A2F, picker_in: _A2V, held_in: _A2I,
        action: wp.array2d(dtype=wp.vec4),
        q: _A2V, qd: _A2V, picker_q: _A2V, held: _A2I,
        x0: _A2V, xa: _A2V, cand: _A3I, cand_d: _A3F,
        g_origin: _A1V, g_cell: _A1F, g_dims: _A2I, g_count: _A2I, g_start: _A2I,
        g_pcell: _A2I, g_slot: _A2I, g_order: _A2I, q_start: _A2V, lam: _A3F, valence: _A2F, w_free: _A2F,
    ):
        # every argument has the env axis first: CPU steps split the batch over threads
        warp_bridge.over_env_slices(step_envs, (
            rest, stiffness, contact_radius, self_radius, box_center, box_half, picker_radius, pick_distance,
            picker_low, picker_high, q_in, qd_in, inv_mass, picker_in, held_in, action,
            q, qd, picker_q, held, x0, xa, cand, cand_d,
            g_origin, g_cell, g_dims, g_count, g_start, g_pcell, g_slot, g_order, q_start, lam, valence, w_free),
            parallel=not fused)  # the fused kernels are tile kernels (see over_env_slices)

    def step_envs(
        rest, stiffness, contact_radius, self_radius, box_center, box_half, picker_radius, pick_distance,
        picker_low, picker_high, q_in, qd_in, inv_mass, picker_in, held_in, action,
        q, qd, picker_q, held, x0, xa, cand, cand_d,
        g_origin, g_cell, g_dims, g_count, g_start, g_pcell, g_slot, g_order, q_start, lam, valence, w_free,
    ):
        num_envs, n = q_in.shape[0], q_in.shape[1]
        dims = (num_envs, n)
        no_held = wp.empty((num_envs, 0), dtype=wp.int32, device=q.device)  # no columns: no allocation
        wp.copy(q, q_in)
        wp.copy(qd, qd_in)
        wp.copy(picker_q, picker_in)
        wp.copy(held, held_in)
        if not use_self:
            cand.fill_(-1)
        if xpbd and not gs:
            wp.launch(K.xpbd_valence_kernel, dim=dims, inputs=[stiffness, nx, ny], outputs=[valence])
        for _ in range(cfg.steps_per_action):
            # PICKERS
            wp.launch(K.picker_kernel, dim=num_envs,
                      inputs=[action, pick_distance, picker_low, picker_high, contact_radius, inv_mass,
                              box_center, box_half, cfg.picker_speed],
                      outputs=[q, picker_q, held])
            # the particles' inverse masses with the held ones' zeroed: what every kernel below reads
            wp.launch(K.free_inv_mass_kernel, dim=dims, inputs=[inv_mass, held], outputs=[w_free])
            # SELF-COLLISION LIST (once per simulator step)
            if use_self and cfg.self_search == "brute":
                wp.launch(K.candidates_kernel, dim=dims,
                          inputs=[q, self_radius, cfg.self_margin, nx], outputs=[cand, cand_d])
            elif use_self:
                grid_launch(K.grid_setup_kernel, K.grid_setup_block_kernel, num_envs,
                            [q, self_radius, cfg.self_margin, g_count.shape[1]], [g_origin, g_cell, g_dims],
                            cfg.grid_block)
                g_count.zero_()
                wp.launch(K.grid_count_kernel, dim=dims, inputs=[q, g_origin, g_cell, g_dims],
                          outputs=[g_count, g_pcell, g_slot])
                grid_launch(K.grid_scan_kernel, K.grid_scan_block_kernel, num_envs, [g_count], [g_start],
                            cfg.grid_block)
                wp.launch(K.grid_scatter_kernel, dim=dims, inputs=[g_pcell, g_slot, g_start], outputs=[g_order])
                wp.launch(K.grid_candidates_kernel, dim=dims,
                          inputs=[q, self_radius, cfg.self_margin, nx, g_origin, g_cell, g_dims, g_count,
                                  g_start, g_order],
                          outputs=[cand, cand_d])
            if cfg.step_sleep_speed > 0.0:
                wp.copy(q_start, q)
            if fused:
                launch_substeps(num_envs, [w_free, no_held, rest, stiffness, cand, self_radius, use_self,
                                           cfg.self_friction, nx, ny, cfg.relaxation, contact_radius, box_center,
                                           box_half, picker_q, picker_radius, gdt, damp, dt, cfg.friction,
                                           cfg.substep_sleep_speed, cfg.max_speed, cfg.substeps, cfg.iterations],
                                [q, qd, x0, xa], cfg.substep_block, fused_kernel)
            for _ in range(0 if fused else cfg.substeps):
                # PREDICT
                wp.launch(K.predict_kernel, dim=dims,
                          inputs=[w_free, no_held, qd, gdt, damp, dt], outputs=[x0, q])
                # SOLVE (Jacobi ping-pong between q and xa)
                src, dst = q, xa
                if xpbd:
                    lam.zero_()  # XPBD's multipliers start from zero every substep
                for _ in range(cfg.iterations):
                    if gs:
                        for launch_dims, args in colours:
                            wp.launch(K.xpbd_gs_kernel, dim=(num_envs, *launch_dims),
                                      inputs=[src, w_free, no_held, rest, stiffness, nx, ny, *args], outputs=[lam])
                        wp.launch(K.xpbd_gs_contacts_kernel, dim=dims,
                                  inputs=[src, x0, w_free, no_held, cand, self_radius, use_self, cfg.self_friction,
                                          cfg.relaxation, contact_radius, box_center, box_half, picker_q,
                                          picker_radius],
                                  outputs=[dst])
                    elif xpbd:
                        wp.launch(K.solve_xpbd_kernel, dim=dims,
                                  inputs=[src, x0, w_free, no_held, rest, stiffness, cand, self_radius,
                                          use_self, cfg.self_friction, nx, ny, cfg.relaxation, a_stretch,
                                          a_shear, a_bend, contact_radius, box_center, box_half, picker_q,
                                          picker_radius, valence],
                                  outputs=[lam, dst])
                    else:
                        wp.launch(K.solve_kernel, dim=dims,
                                  inputs=[src, x0, w_free, no_held, rest, stiffness, cand, self_radius,
                                          use_self, cfg.self_friction, nx, ny, cfg.relaxation, contact_radius,
                                          box_center, box_half, picker_q, picker_radius],
                                  outputs=[dst])
                    src, dst = dst, src
                # FINALIZE (reads src, writes q and qd element-wise: in place is safe)
                wp.launch(K.finalize_kernel, dim=dims,
                          inputs=[x0, src, w_free, no_held, contact_radius, box_center, box_half,
                                  gdt, damp, dt, cfg.friction, cfg.substep_sleep_speed, cfg.max_speed],
                          outputs=[q, qd])
            if cfg.step_sleep_speed > 0.0:
                wp.launch(K.step_sleep_kernel, dim=dims,
                          inputs=[q_start, w_free, no_held, cfg.dt, cfg.step_sleep_speed], outputs=[q, qd])

    return warp_bridge.callable_(env_step, num_outputs=20, graph_mode=graph_mode)


def grid_launch(serial, block, num_envs: int, inputs: list, outputs: list, block_dim: int):
    """A per-env kernel of the self-collision grid: on a GPU the block version with ``block_dim``
    threads per env (SimConfig.grid_block), on the CPU the serial one (there a block is one thread
    anyway, and the plain loop is cheaper)."""
    if block_dim > 0 and outputs[0].device.is_cuda:
        wp.launch_tiled(block, dim=[num_envs], inputs=inputs, outputs=outputs, block_dim=block_dim)
    else:
        wp.launch(serial, dim=num_envs, inputs=inputs, outputs=outputs)


def launch_substeps(num_envs: int, inputs: list, outputs: list, block_dim: int, kernel):
    """The fused substeps (kernels.substeps_block_kernel, or its shared-memory version): one block of
    ``block_dim`` threads per env on a GPU; on the CPU Warp runs a block as one thread, unless
    ``wp.config.enable_cpu_blocks`` asks for its cooperative fibers (the tests' GPU-like blocks)."""
    cpu_lanes = block_dim if wp.config.enable_cpu_blocks else 1
    wp.launch_tiled(kernel, dim=[num_envs], inputs=inputs, outputs=outputs,
                    block_dim=block_dim if outputs[0].device.is_cuda else cpu_lanes)


# kernels.substeps_shared_kernel's shared memory per particle (q, its ping-pong partner and the substep
# start, vec3 of float32 each), and the most one block may have on a Hopper GPU (H100, H200)
SHARED_BYTES_PER_PARTICLE = 3 * 12
SHARED_BYTES_MAX = 227 * 1024


def check_shared_fits(n: int) -> None:
    if SHARED_BYTES_PER_PARTICLE * n > SHARED_BYTES_MAX:
        raise ValueError(f"SimConfig.substep_shared needs {SHARED_BYTES_PER_PARTICLE * n} bytes of shared memory "
                         f"for {n} particles, more than a block has ({SHARED_BYTES_MAX}); set substep_shared=False "
                         f"for this grid")


def gs_colours(cfg: SimConfig, nx: int, ny: int) -> list[tuple[tuple[int, int], tuple]]:
    """The Gauss-Seidel sweep's launches in order: per model.XPBD_GS_SLOTS entry and colour, the
    launch dims after the env axis and the trailing scalar arguments of kernels.xpbd_gs_kernel
    (empty colours of a small grid are left out)."""
    a_stretch, a_shear, a_bend = xpbd_coefficients(cfg)
    out = []
    for slot, (dr, dc, k, kind, axis, period) in enumerate(XPBD_GS_SLOTS):
        k_rest = k if kind == 0 else (0 if dc else 2)
        coef = a_bend if kind == 1 else (a_stretch if k < 4 else a_shear)
        for residue in range(period):
            a = ny if axis == 1 else (ny - residue + period - 1) // period
            b = nx if axis == 0 else (nx - residue + period - 1) // period
            if a > 0 and b > 0:
                out.append(((a, b), (slot, dr, dc, k, k_rest, kind, axis, residue, period, cfg.relaxation, coef)))
    return out


def env_step(model: Model, state: SimState, action: jnp.ndarray, cfg: SimConfig,
             graph_mode: str | None = None) -> SimState:
    """``cfg.steps_per_action`` simulator steps with one sanitised action [E, P, 4]."""
    e, n, _ = state.particle_q.shape
    p = state.picker_q.shape[1]
    k = cfg.self_neighbours if cfg.self_collision else 1
    gs = cfg.solver == "xpbd" and cfg.xpbd_sweep == "gauss_seidel"
    fn = _step_callable(cfg, model.nx, model.ny, graph_mode or warp_bridge.default_graph_mode())
    # the per-env cell table: 4 cells per particle keeps a flat cloth at its natural cell size
    cells = 4 * n if cfg.self_collision and cfg.self_search == "grid" else 1
    gn = n if cfg.self_collision and cfg.self_search == "grid" else 1
    dims = {"q": (e, n), "qd": (e, n), "picker_q": (e, p), "held": (e, p),
            "x0": (e, n), "xa": (e, n), "cand": (e, n, k), "cand_d": (e, n, k),
            "g_origin": (e,), "g_cell": (e,), "g_dims": (e, 3), "g_count": (e, cells), "g_start": (e, cells),
            "g_pcell": (e, gn), "g_slot": (e, gn), "g_order": (e, gn),
            "q_start": (e, n) if cfg.step_sleep_speed > 0.0 else (e, 1),
            "lam": ((e, n, NUM_XPBD_GS_SLOTS if gs else NUM_XPBD_SLOTS) if cfg.solver == "xpbd" else (e, 1, 1)),
            "valence": (e, n) if cfg.solver == "xpbd" and not gs else (e, 1), "w_free": (e, n)}
    out = fn(
        model.rest, model.stiffness, model.contact_radius, model.self_radius,
        model.box_center, model.box_half, model.picker_radius, model.pick_distance,
        model.picker_low, model.picker_high,
        state.particle_q, state.particle_qd, state.inv_mass, state.picker_q, state.held,
        action.astype(jnp.float32),
        output_dims=dims,
    )
    q, qd, picker_q, held = out[:4]
    return state.replace(particle_q=q, particle_qd=qd, picker_q=picker_q, held=held)


def is_available() -> bool:
    try:
        warp_bridge.init()
        return True
    except Exception:  # pragma: no cover - only on broken installs
        return False


__all__ = ["env_step", "is_available"]
