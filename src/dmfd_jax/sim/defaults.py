"""Default resolutions and solver settings.

The reference FleX scenes use a particle spacing of 0.00625 m (the diagonal tasks' cloth is
120 x 120). Simulating that is ~9x the work of a 40 x 40 grid per pass, so the tasks run a
coarser grid by default. This is a speed choice, not a fidelity one: PBD's stiffness depends on the
resolution, so the 40 x 40 cloth folds stiffer than the reference grid (``experiments/resolution_study.py``
compares a scripted diagonal fold at both; its target, 1 cm mean corner error, is met at 4-7 passes per
substep but not at DEFAULT_CLOTH_ITERATIONS, which stays because the diagonal experts score far lower at the
reference grid either way: experiments/results/resolution_study_pbd_passes_cpu.json and
experts_reference_resolution_cpu.json).
``cloth_config(n, solver="xpbd")`` selects the opt-in XPBD solver, whose material is set in physical
units (state.SimConfig), with its Gauss-Seidel sweep; ``sweep="jacobi"`` the earlier Jacobi sweep.
"""

from __future__ import annotations

import dataclasses

from .state import CLOTH_CONFIG, SimConfig

REFERENCE_CLOTH_RESOLUTION = 120
DEFAULT_CLOTH_RESOLUTION = 40
# Jacobi passes per substep. The reference runs 30 at 120 x 120; information crosses a
# coarser grid in fewer passes, so fewer passes reach the same shape there.
DEFAULT_CLOTH_ITERATIONS = 10
# XPBD ("small steps"): many substeps of few Jacobi passes, the same at every resolution, since
# its material does not depend on the grid. More substeps rather than more passes: a substep
# advances the dynamics as well as the solve, and a shorter one leaves less constraint error for
# the passes to remove.
XPBD_SUBSTEPS = 20
XPBD_ITERATIONS = 2
# XPBD's Gauss-Seidel sweep: a few passes per substep converge while a substep is shorter than the
# time a stretch wave of the material takes to cross a grid cell (a CFL number), so the substeps grow
# in proportion to the particles per side (the cell shrinks), from XPBD_SUBSTEPS at the default grid.
XPBD_GS_ITERATIONS = 4


def xpbd_substeps(resolution: int) -> int:
    """Gauss-Seidel XPBD's substeps per simulator step for ``resolution`` particles per side (of the
    diagonal tasks' cloth side; a smaller cloth of the same count has a smaller cell, so it converges
    less per pass)."""
    return max(XPBD_SUBSTEPS, -(-XPBD_SUBSTEPS * int(resolution) // DEFAULT_CLOTH_RESOLUTION))


def cloth_config(resolution: int, iterations: int | None = None, solver: str = "pbd", sweep: str = "gauss_seidel",
                 **overrides) -> SimConfig:
    """Solver settings for a cloth of ``resolution`` particles per side. ``solver`` "xpbd": XPBD's
    substeps and passes (``iterations`` still overrides the passes); ``sweep`` "gauss_seidel" (its
    substeps grow with the resolution, :func:`xpbd_substeps`) or "jacobi" (the same at every grid)."""
    if solver == "xpbd" and sweep == "gauss_seidel":
        return dataclasses.replace(CLOTH_CONFIG, solver="xpbd", xpbd_sweep=sweep, substeps=xpbd_substeps(resolution),
                                   iterations=iterations or XPBD_GS_ITERATIONS, **overrides)
    if solver == "xpbd":
        return dataclasses.replace(CLOTH_CONFIG, solver="xpbd", xpbd_sweep=sweep, substeps=XPBD_SUBSTEPS,
                                   iterations=iterations or XPBD_ITERATIONS, **overrides)
    if iterations is None:
        iterations = CLOTH_CONFIG.iterations if resolution >= REFERENCE_CLOTH_RESOLUTION else DEFAULT_CLOTH_ITERATIONS
    return dataclasses.replace(CLOTH_CONFIG, iterations=iterations, **overrides)


# How Warp runs a PBD simulator step's substeps and passes; every choice gives the same result (bitwise in
# tests/test_sim_parity.py), so the choice is the run's, not the environment's: it is not in a spec, its hash
# or a start-state bank's key. "passes": one launch per predict / pass / finalize (the reference path, the
# fastest at large batches); "fused": one launch per simulator step, one thread block per env, positions in
# global memory; "shared": the same with the env's positions in the block's shared memory (a grid up to
# warp_ops.SHARED_BYTES_MAX / 36 bytes per particle). The fused kernels are for small batches, where the
# per-pass path is bound by its ~430 launches per env step (issue 15).
SIM_KERNELS = ("passes", "fused", "shared")
FUSED_THREADS = 256  # threads per env of the fused kernels (bench_sim.py --substep-blocks times others)


def with_kernel(cfg: SimConfig, kernel: str) -> SimConfig:
    """``cfg`` run by ``kernel`` (one of :data:`SIM_KERNELS`); one-line ValueError for an unknown name or a
    fused kernel asked of a solver it does not run (XPBD)."""
    if kernel not in SIM_KERNELS:
        raise ValueError(f"unknown sim kernel {kernel!r}; valid: {', '.join(SIM_KERNELS)}")
    if kernel == "passes":
        return dataclasses.replace(cfg, substep_block=0, substep_shared=False)
    if cfg.solver != "pbd":
        raise ValueError(f"sim kernel {kernel!r} fuses the PBD passes only; the {cfg.solver!r} solver runs "
                         "with kernel 'passes'")
    return dataclasses.replace(cfg, substep_block=FUSED_THREADS, substep_shared=kernel == "shared")
