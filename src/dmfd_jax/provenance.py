"""Where a measured number came from: the commit and the command, stamped into every results JSON
(the README quotes numbers only from such files)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def commit() -> str:
    """Short hash of HEAD, ``+dirty`` when tracked files differ from it; ``unknown`` outside a git checkout.
    DMFD_COMMIT, when set, wins: the GPU machine's copy of the tree has no .git or a stale one (there the
    scripts pass the commit in)."""
    if os.environ.get("DMFD_COMMIT"):
        return os.environ["DMFD_COMMIT"]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def command(argv: list[str] | None = None) -> str:
    """The command line that ran this process (``python script args``)."""
    args = sys.argv if argv is None else argv
    return " ".join(["python", *args])


def device_name(slug: bool = True) -> str:
    """``cpu``, or the first device's kind (``NVIDIA H100 80GB HBM3``; with ``slug`` spaces become ``_``, as
    the results files' names have it)."""
    import jax

    d = jax.devices()[0]
    if d.platform == "cpu":
        return "cpu"
    return d.device_kind.replace(" ", "_") if slug else d.device_kind


def device_info() -> dict:
    """The backend and every visible device (what a sweep's results record)."""
    import jax

    devs = jax.devices()
    return {"backend": jax.default_backend(), "device_kind": devs[0].device_kind, "count": len(devs),
            "devices": [str(d) for d in devs], "jax": jax.__version__}


def merge_record(path, rec: dict, key_fields: tuple[str, ...], sort: bool = False) -> list[dict]:
    """Write ``rec`` into the results JSON list at ``path``, replacing the record with the same values of
    ``key_fields`` (a measurement re-run replaces its old figure; the others stay). The file is read just
    before writing, so a concurrent writer's records are kept. Returns the records written."""
    path = Path(path)
    key = lambda r: tuple(r[f] for f in key_fields)  # noqa: E731
    rows = json.loads(path.read_text()) if path.exists() else []
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected a JSON list of records, got {type(rows).__name__}")
    rows = [r for r in rows if key(r) != key(rec)] + [rec]
    if sort:
        rows = sorted(rows, key=key)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows, indent=1) + "\n")
    return rows


# The packages whose versions change the numbers (constraints.txt pins them; results records name them).
NUMERIC_PACKAGES = ("jax", "jaxlib", "warp-lang", "flax", "optax", "chex", "numpy", "ml_dtypes", "orbax-checkpoint")


def package_versions(names=NUMERIC_PACKAGES) -> dict:
    """Installed version of each package (None where it is not installed): what a CPU result is reproducible
    against, since the same seed gives the same result only within one set of versions."""
    from importlib import metadata

    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out
