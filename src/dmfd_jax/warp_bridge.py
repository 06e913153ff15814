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
from collections.abc import Callable

import warp as wp

# Before anything touches Warp: its banner and per-module load lines would interleave with
# progress bars. DMFD_WARP_VERBOSE=1 brings them back.
if os.environ.get("DMFD_WARP_VERBOSE", "0") != "1":
    wp.config.log_level = wp.LOG_WARNING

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
