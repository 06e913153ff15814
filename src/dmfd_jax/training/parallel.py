"""Seeds over devices: the 1-D device mesh, and the ``shard_map`` that runs every device's seeds.

The trainer vmaps one seed's program over a leading seed axis. With several devices that axis is
split over a 1-D mesh (axis :data:`SEED_AXIS`) and each device runs the *same* vmapped program on
its own slice of seeds:

    mesh = seed_mesh(resolve_num_devices(None, num_seeds))
    chunk_v = jax.jit(vmap_seeds(train_chunk, mesh, in_axes=(0, None)), donate_argnums=0)

Why ``shard_map`` and not sharding annotations left to XLA's SPMD partitioner: the envs step
through Warp custom calls (:mod:`dmfd_jax.warp_bridge`), which the partitioner cannot split (an
FFI call carries no partitioning rule). Inside ``shard_map`` each device's
custom call sees only its local ``[seeds_local * envs, ...]`` arrays. Seeds never exchange data,
so the per-device body has no collectives.

One device is the same code path on a 1-device mesh (tests/test_parallel.py checks it bitwise
against the plain ``jit(vmap(...))`` the trainer used before).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

SEED_AXIS = "seeds"


def resolve_num_devices(requested: int | None, num_seeds: int, available: int | None = None) -> int:
    """Devices to split ``num_seeds`` seeds over. ``None``: all ``available`` devices (default: the
    visible ones), reduced to the largest count that divides ``num_seeds`` (every device must train
    the same number of seeds: shard_map splits an axis evenly). An explicit count that is not
    positive, exceeds the visible devices or does not divide ``num_seeds`` is a one-line ValueError."""
    if available is None:
        available = len(jax.devices())
    if requested is None:
        return max(d for d in range(1, min(available, num_seeds) + 1) if num_seeds % d == 0)
    if requested <= 0:
        raise ValueError(f"num_devices must be > 0, got {requested}")
    if requested > available:
        raise ValueError(f"num_devices={requested} exceeds the {available} visible device(s) "
                         f"({jax.default_backend()})")
    if num_seeds % requested:
        raise ValueError(f"num_devices={requested} does not divide num_seeds={num_seeds} "
                         "(every device trains the same number of seeds)")
    return requested


@functools.lru_cache(maxsize=16)
def seed_mesh(num_devices: int) -> Mesh:
    """The 1-D mesh over the first ``num_devices`` visible devices.

    Axis type Auto (said explicitly: ``jax.make_mesh`` defaults to Explicit in recent JAX): jit then
    moves uncommitted inputs (host arrays, arrays made without a device) onto the in_specs; with an
    Explicit axis their mismatch with the in_specs is an error."""
    devices = jax.devices()
    if not 0 < num_devices <= len(devices):
        raise ValueError(f"num_devices={num_devices}, but {len(devices)} device(s) are visible")
    kw = {"axis_types": (jax.sharding.AxisType.Auto,)} if hasattr(jax.sharding, "AxisType") else {}
    return Mesh(np.array(devices[:num_devices]), (SEED_AXIS,), **kw)


def seed_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (seed) axis split over the mesh, the other axes whole."""
    return NamedSharding(mesh, PartitionSpec(SEED_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of the mesh (env params, demos)."""
    return NamedSharding(mesh, PartitionSpec())


def _shard_map(f: Callable, mesh: Mesh, in_specs, out_specs) -> Callable:
    # The replication / varying-axes check is off: the body has no collectives, so there is
    # nothing for it to catch, and the trainer's scans start from constants (zeros) that turn
    # per-device after a step, which the check rejects unless every carry is pcast by hand.
    if hasattr(jax, "shard_map"):
        return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
    from jax.experimental.shard_map import shard_map  # older JAX: only the experimental one

    return shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def vmap_seeds(fn: Callable, mesh: Mesh, in_axes: Sequence[int | None]) -> Callable:
    """``jax.vmap(fn, in_axes)`` run per device on its local seeds. ``in_axes`` entries are 0 (the
    argument has the seed axis first: split over the mesh) or None (shared by all seeds: every
    device gets the whole argument). Every output has the seed axis first and stays split."""
    if any(a not in (0, None) for a in in_axes):
        raise ValueError(f"in_axes entries must be 0 or None, got {tuple(in_axes)}")
    specs = tuple(PartitionSpec(SEED_AXIS) if a == 0 else PartitionSpec() for a in in_axes)
    return _shard_map(jax.vmap(fn, in_axes=tuple(in_axes)), mesh, specs, PartitionSpec(SEED_AXIS))


def _put(tree: Any, sharding) -> Any:
    # Arrays only: other leaves (Python scalars) reach jit as they would have without us.
    return jax.tree.map(lambda x: jax.device_put(x, sharding) if isinstance(x, (np.ndarray, jax.Array)) else x,
                        tree)


def put_seeds(tree: Any, mesh: Mesh) -> Any:
    """Place a pytree of ``[num_seeds, ...]`` arrays with its seed axis split over the mesh."""
    return _put(tree, seed_sharding(mesh))


def put_replicated(tree: Any, mesh: Mesh) -> Any:
    """Copy a pytree to every device of the mesh once (jit would otherwise re-send host arrays at
    every call of a chunk)."""
    return _put(tree, replicated(mesh))
