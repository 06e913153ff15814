"""The one module that touches Warp's JAX interface.

Warp's JAX bridge (``wp.jax_callable``) is experimental and changes between minor releases
(it moved from ``warp.jax_experimental`` to the top level in 1.10 and gained CPU support
later), so every other module goes through :func:`callable_` and :func:`init` here. If the
bridge changes, this is the only file to mend.

Why ``jax_callable`` and not ``jax_kernel``: one env step is ~100-400 kernel launches
(8 simulator steps x substeps x solver iterations). A ``jax_callable`` runs them all inside
one XLA custom call, and on CUDA it can be captured once as a graph by Warp and replayed, so
a step costs one custom call instead of hundreds (the issue's yardstick: ~100 us per call).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

# Before anything touches Warp: its banner and per-module load lines would interleave with
# progress bars. DMFD_WARP_VERBOSE=1 brings them back.
if os.environ.get("DMFD_WARP_VERBOSE", "0") != "1":
    wp.config.log_level = wp.LOG_WARNING


def kernel_module_options() -> dict:
    """Options of the project's Warp kernel modules. Nothing differentiates through them (JAX never asks
    Warp for gradients), so no adjoints, which are most of a module's first-load compile time
    (experiments/bench_compile.py). ``DMFD_WARP_FAST_MATH=1`` compiles them with CUDA's fast math
    on a GPU (approximate division, square root and reciprocal: different rounding, so the Warp kernels then
    match their pure-JAX twins only to a tolerance; Warp's CPU build has no such flag and ignores it); the
    simulator benchmark records which was used."""
    return {"enable_backward": False, "fast_math": fast_math()}


def fast_math() -> bool:
    env = os.environ.get("DMFD_WARP_FAST_MATH", "0")
    if env not in ("0", "1"):
        raise ValueError(f"DMFD_WARP_FAST_MATH={env!r}; expected 0 or 1")
    return env == "1"


GRAPH_MODES = {
    "none": wp.JaxCallableGraphMode.NONE,
    "jax": wp.JaxCallableGraphMode.JAX,
    "warp": wp.JaxCallableGraphMode.WARP,
    "warp_staged": wp.JaxCallableGraphMode.WARP_STAGED,
}


@functools.cache
def init() -> None:
    """Initialise Warp once."""
    wp.init()


def default_graph_mode() -> str:
    """Warp graph capture on GPUs (one graph replay per env step), none on the CPU.

    ``DMFD_WARP_GRAPH_MODE`` overrides it (benchmarks compare the modes).
    """
    env = os.environ.get("DMFD_WARP_GRAPH_MODE")
    if env:
        if env not in GRAPH_MODES:
            raise ValueError(f"DMFD_WARP_GRAPH_MODE={env!r}; expected one of {sorted(GRAPH_MODES)}")
        return env
    import jax

    return "warp" if jax.default_backend() == "gpu" else "jax"


def callable_(func: Callable, num_outputs: int, graph_mode: str | None = None):
    """Wrap an annotated Python function that launches Warp kernels as a jit-able JAX op.

    Array arguments arrive as Warp arrays viewing JAX buffers (zero copy); scalar arguments
    are static. Outputs are allocated by JAX, so scratch buffers are declared as extra outputs
    rather than allocated inside (allocation would break graph capture).
    """
    init()
    mode = GRAPH_MODES[graph_mode or default_graph_mode()]
    # Under jax.vmap, "broadcast_all" folds the vmapped axes into the leading axis. Every
    # kernel here takes an explicit leading env axis and derives its launch size from the
    # array shapes, so folding [seed, env, ...] into [seed*env, ...] is exactly right; a
    # kernel without that axis would silently read environment 0's data (tests guard this).
    return wp.jax_callable(func, num_outputs=num_outputs, graph_mode=mode, vmap_method="broadcast_all")


def cpu_threads() -> int:
    """Threads a CPU step splits its env batch over: ``DMFD_WARP_CPU_THREADS``, else the cores this process
    may run on."""
    env = os.environ.get("DMFD_WARP_CPU_THREADS")
    if env:
        if not env.isdigit() or int(env) < 1:
            raise ValueError(f"DMFD_WARP_CPU_THREADS={env!r}; expected an integer >= 1")
        return int(env)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@functools.cache
def _pool(threads: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(threads, thread_name_prefix="dmfd-warp-cpu")


def over_env_slices(body: Callable, arrays: Sequence[wp.array], parallel: bool = True) -> None:
    """Run ``body(*arrays)`` (Warp launches over arrays whose leading axis is the env) on the CPU as
    contiguous env slices in parallel threads; on a GPU, with one thread, or with ``parallel`` False, as
    one call. ``parallel`` must be False where ``body`` launches tile kernels: on x86-64 Warp keeps the
    CPU's "shared memory" arena behind one process-wide pointer (warp/native/tile.h, not thread-local),
    so two tile kernels running at once on two threads use each other's stack and crash.

    Why: Warp runs a CPU kernel on a single thread, and the environments never read each other's rows,
    so slices of the batch are independent programs. ctypes releases the GIL while a compiled kernel
    runs, so the slices use separate cores; each env's arithmetic is unchanged, so the result is
    bitwise the same as one call. The first call of a ``body`` runs unsplit: it loads (and may compile)
    the kernel modules, which Warp does not guard against concurrent first use.
    """
    envs = arrays[0].shape[0]
    threads = min(cpu_threads(), envs) if arrays[0].device.is_cpu and parallel else 1
    if threads <= 1 or not getattr(body, "_dmfd_loaded", False):
        body(*arrays)
        body._dmfd_loaded = True
        return
    bounds = np.linspace(0, envs, threads + 1).astype(int)
    futures = [_pool(threads).submit(body, *(a[int(lo):int(hi)] for a in arrays))
               for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
    for f in futures:
        f.result()  # re-raises a slice's exception here
