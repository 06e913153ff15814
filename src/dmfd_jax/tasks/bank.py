"""The on-disk cache of initial-state banks: ``<dir>/<env>-<hash12>-<size>.npz`` + ``.json``.

A bank is generated once per (task, object spec, pickers, solver settings, seed, size) with
the simulator and stored as a plain npz (no pickle) next to a JSON manifest holding the
full hash, shapes, dtypes and a sha256 per array. Loading checks the manifest; a missing,
mismatched or damaged file is regenerated. The directory is ``$DMFD_CACHE`` if set, else
``~/.cache/dmfd_jax/banks``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..archive import array_entries, read_npz, write_npz
from ..sim import Model, SimState
from .base import Bank, Task
from .spec import digest

# Bump when a generator changes what it produces for the same spec.
BANK_VERSION = 1


def cache_dir(override: str | os.PathLike | None = None) -> Path:
    if override is not None:
        return Path(override)
    env = os.environ.get("DMFD_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "dmfd_jax" / "banks"


def bank_hash(task: Task, size: int) -> str:
    return digest({"version": BANK_VERSION, "size": int(size), **task.bank_key()})


def _flatten(bank: Bank) -> dict[str, np.ndarray]:
    out = {}
    for group, obj in (("sim", bank.sim), ("model", bank.model)):
        for f in dataclasses.fields(obj):
            if f.metadata.get("pytree_node", True):
                out[f"{group}.{f.name}"] = np.ascontiguousarray(np.asarray(getattr(obj, f.name)))
    return out


def _unflatten(arrays: dict[str, np.ndarray], nx: int, ny: int) -> Bank:
    s = {k.split(".", 1)[1]: jnp.asarray(v) for k, v in arrays.items() if k.startswith("sim.")}
    m = {k.split(".", 1)[1]: jnp.asarray(v) for k, v in arrays.items() if k.startswith("model.")}
    return Bank(sim=SimState(**s), model=Model(**m, nx=nx, ny=ny))


def save(bank: Bank, path: Path, meta: dict) -> None:
    arrays = _flatten(bank)
    write_npz(path, arrays)
    manifest = {**meta, "arrays": array_entries(arrays)}
    path.with_suffix(".json").write_text(json.dumps(manifest, indent=1, sort_keys=True))


def load(path: Path, expect_hash: str, nx: int, ny: int) -> Bank:
    """Load a cached bank; raises ValueError when it does not match or is damaged."""
    man_path = path.with_suffix(".json")
    try:
        manifest = json.loads(man_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{man_path}: unreadable manifest ({err})") from None
    if manifest.get("hash") != expect_hash:
        raise ValueError(f"{path}: spec hash {manifest.get('hash')!r} != expected {expect_hash!r}")
    return _unflatten(read_npz(path, manifest.get("arrays", {})), nx, ny)


def load_or_generate(task: Task, size: int | None = None, directory=None, backend: str = "warp",
                     verbose: bool = False) -> Bank:
    """The task's bank of ``size`` (default ``spec.bank_size``) states, from the cache or freshly
    generated (and then cached)."""
    size = int(task.spec.bank_size if size is None else size)
    if size < 1:
        raise ValueError(f"bank size must be >= 1, got {size}")
    h = bank_hash(task, size)
    path = cache_dir(directory) / f"{task.spec.name}-{h[:12]}-{size}.npz"
    if path.exists():
        try:
            return load(path, h, task.nx, task.ny)
        except ValueError as err:
            warnings.warn(f"regenerating the initial-state bank: {err}", stacklevel=2)
    t0 = time.perf_counter()
    bank = task.generate_bank(size, task.spec.bank_seed, backend=backend)
    seconds = time.perf_counter() - t0
    if verbose:
        print(f"[bank] {task.spec.name}: generated {size} initial states in {seconds:.1f} s -> {path}")
    try:
        save(bank, path, {"hash": h, "env": task.spec.name, "size": size, "version": BANK_VERSION,
                          "generated_s": round(seconds, 2), "key": task.bank_key()})
    except OSError as err:  # a read-only cache must not stop training
        warnings.warn(f"could not cache the bank at {path}: {err}", stacklevel=2)
    return _unflatten(_flatten(bank), task.nx, task.ny)
