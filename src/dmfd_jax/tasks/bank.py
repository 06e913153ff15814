"""The on-disk cache of initial-state banks: ``<dir>/<env>-<hash12>-<size>.npz`` + ``.json``.

A bank is generated once per (task, object spec, pickers, solver settings, seed, size) with
the simulator and stored as a plain npz (no pickle) next to a JSON manifest holding the
full hash, shapes, dtypes and a sha256 per array. Loading checks the manifest; a missing,
mismatched or damaged file is regenerated. The directory is ``$DMFD_CACHE`` if set, else
``~/.cache/dmfd_jax/banks``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import warnings
import zipfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np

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


def array_sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).view(np.uint8).reshape(-1).data).hexdigest()


def save(bank: Bank, path: Path, meta: dict) -> None:
    arrays = _flatten(bank)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    manifest = {**meta, "arrays": {k: {"shape": list(v.shape), "dtype": str(v.dtype), "sha256": array_sha256(v)}
                                   for k, v in arrays.items()}}
    os.replace(tmp, path)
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
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"{path}: truncated or corrupted ({err})") from None
    want = manifest.get("arrays", {})
    if set(want) != set(arrays):
        raise ValueError(f"{path}: arrays {sorted(arrays)} != manifest {sorted(want)}")
    for k, v in arrays.items():
        w = want[k]
        if list(v.shape) != w["shape"] or str(v.dtype) != w["dtype"] or array_sha256(v) != w["sha256"]:
            raise ValueError(f"{path}: array {k} does not match its manifest (shape, dtype or checksum)")
    return _unflatten(arrays, nx, ny)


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
