"""Arrays on disk, verified: an uncompressed ``.npz`` (no pickle) beside a JSON manifest that lists every
array's shape, dtype and sha256. The format of the initial-state banks (:mod:`dmfd_jax.tasks.bank`) and of
the demonstration datasets (:mod:`dmfd_jax.data.demos`), which add their own fields to the manifest."""

from __future__ import annotations

import hashlib
import os
import zipfile
from pathlib import Path

import numpy as np


def array_sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).view(np.uint8).reshape(-1).data).hexdigest()


def array_entries(arrays: dict[str, np.ndarray]) -> dict:
    """The manifest's ``arrays`` field: name -> {shape, dtype, sha256}."""
    return {k: {"shape": list(v.shape), "dtype": str(v.dtype), "sha256": array_sha256(v)} for k, v in arrays.items()}


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez`` to a temporary file, then renamed: a crash never leaves a half-written ``path``, and two
    processes writing the same cache entry at once (parallel test workers, two runs) never mix their bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def read_npz(path: Path, entries: dict, error=ValueError, verify: bool = True) -> dict[str, np.ndarray]:
    """The arrays of ``path``, checked against the manifest's ``entries`` (names, shapes, dtypes and, with
    ``verify``, sha256); ``error`` (one line naming the file and the array) otherwise."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as err:
        raise error(f"{path}: truncated or corrupted ({type(err).__name__}: {err})") from None
    if set(arrays) != set(entries):
        raise error(f"{path}: holds arrays {sorted(arrays)}, the manifest lists {sorted(entries)}")
    for k, v in arrays.items():
        w = entries[k]
        if list(v.shape) != w["shape"] or str(v.dtype) != w["dtype"]:
            raise error(f"{path}: array {k} is {v.dtype}{list(v.shape)}, the manifest says {w['dtype']}{w['shape']}")
        if verify and array_sha256(v) != w["sha256"]:
            raise error(f"{path}: array {k} is corrupted (sha256 mismatch)")
    return arrays
