"""Checkpoints of the training state: the ONLY module that imports Orbax.

A checkpoint (``<dir>/<env_step>/``) is self-describing: it holds

* ``state``: the whole vmapped :class:`~dmfd_jax.training.trainer.RunnerState` (agent, optimisers, replay
  buffer, env state, keys), so a resumed run continues bit for bit;
* ``policy``: the actor parameters alone (small; what ``experiments/eval.py`` reads);
* ``config``: the training config as JSON;
* ``dmfd_manifest.json``: size of every file (and a SHA-256 of the files under 16 MiB), checked
  before restoring so truncated or corrupted checkpoints give a clear :class:`CheckpointError`
  instead of a deep Orbax/TensorStore traceback (or silently wrong numbers).

Saving is synchronous on purpose: the trainer donates the runner state to the next chunk, and an
asynchronous save could still be reading those buffers.

Sharded state (seeds split over a device mesh, :mod:`dmfd_jax.training.parallel`) is saved as one global
array per leaf (Orbax writes each device's shard), so a checkpoint does not depend on the device
count that wrote it: :meth:`Checkpointer.restore` places it onto whatever sharding it is given.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import orbax.checkpoint as ocp

MANIFEST = "dmfd_manifest.json"
HASH_LIMIT = 16 * 2**20  # files up to this size are hashed; larger ones are checked by size


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, corrupted or does not match the run."""


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(root: str) -> list[str]:
    out = []
    for d, _, names in os.walk(root):
        for n in names:
            rel = os.path.relpath(os.path.join(d, n), root)
            if rel != MANIFEST:
                out.append(rel)
    return sorted(out)


def _json_roundtrip(d: dict) -> dict:
    return json.loads(json.dumps(d))


class Checkpointer:
    """Save every call to :meth:`save`, keep the last ``max_to_keep``, restore the latest."""

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 3):
        self.directory = os.path.abspath(os.fspath(directory))
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                               enable_async_checkpointing=False)
        self._mngr = ocp.CheckpointManager(self.directory, options=options,
                                           item_names=("state", "policy", "config"))

    # ----------------------------------------------------------------------------------------
    def steps(self) -> list[int]:
        return sorted(self._mngr.all_steps())

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def save(self, step: int, state: Any, config: dict, policy: Any = None) -> None:
        items = {"state": ocp.args.StandardSave(state), "config": ocp.args.JsonSave(_json_roundtrip(config))}
        if policy is not None:
            items["policy"] = ocp.args.StandardSave(policy)
        self._mngr.save(int(step), args=ocp.args.Composite(**items), force=True)
        self._mngr.wait_until_finished()
        self._write_manifest(int(step))

    def _write_manifest(self, step: int) -> None:
        root = self.step_dir(step)
        entries = {}
        for rel in _files(root):
            p = os.path.join(root, rel)
            size = os.path.getsize(p)
            entries[rel] = {"size": size, "sha256": _sha256(p) if size <= HASH_LIMIT else None}
        tmp = os.path.join(root, MANIFEST + ".tmp")
        with open(tmp, "w") as f:
            json.dump({"step": step, "files": entries}, f)
        os.replace(tmp, os.path.join(root, MANIFEST))

    def verify(self, step: int) -> None:
        """Raise :class:`CheckpointError` if the files of checkpoint ``step`` differ from its manifest."""
        verify_dir(self.step_dir(step))

    def _resolve_step(self, step: int | None) -> int:
        step = self.latest_step() if step is None else int(step)
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        if step not in self.steps():
            raise CheckpointError(f"no checkpoint at step {step} in {self.directory}; have {self.steps()}")
        return step

    def read_config(self, step: int | None = None) -> dict:
        step = self._resolve_step(step)
        self.verify(step)
        try:
            return self._mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config
        except Exception as err:  # noqa: BLE001 - any Orbax failure means an unreadable checkpoint
            raise CheckpointError(f"checkpoint {self.step_dir(step)}: cannot read config ({err})") from err

    def _restore_item(self, step: int, name: str, target: Any, sharding: Any = None) -> Any:
        if sharding is None:
            abstract = jax.tree.map(_abstract, target)
        elif isinstance(sharding, jax.sharding.Sharding):
            abstract = jax.tree.map(lambda x: _abstract(x, sharding), target)
        else:  # a pytree of shardings, one per leaf of target
            abstract = jax.tree.map(_abstract, target, sharding)
        for path, x in jax.tree_util.tree_leaves_with_path(abstract):
            try:
                x.sharding.shard_shape(x.shape)
            except ValueError as err:  # e.g. 6 seeds onto 4 devices: Orbax's own error is far from the cause
                raise CheckpointError(f"checkpoint {self.step_dir(step)}: cannot place {name}"
                                      f"{jax.tree_util.keystr(path)} of shape {x.shape} on {x.sharding} "
                                      f"({str(err).splitlines()[0] if str(err) else type(err).__name__})") from err
        try:
            out = self._mngr.restore(step, args=ocp.args.Composite(**{name: ocp.args.StandardRestore(abstract)}))
        except Exception as err:  # noqa: BLE001
            raise CheckpointError(f"checkpoint {self.step_dir(step)}: cannot restore {name!r} "
                                  f"(corrupted, or saved by a run with other shapes): {type(err).__name__}: "
                                  f"{str(err).splitlines()[0] if str(err) else ''}") from err
        return out[name]

    def restore(self, target: Any, step: int | None = None, config: dict | None = None,
                ignore: tuple[str, ...] = (), sharding: Any = None,
                upgrade: Callable[[dict], dict] | None = None) -> tuple[Any, dict, int]:
        """``(state, saved_config, step)``; ``target`` gives the tree structure, shapes and dtypes
        (arrays or ``jax.ShapeDtypeStruct``). With ``config``, fields other than ``ignore`` must match
        the saved config, read through ``upgrade`` (see :func:`plan_resume`). ``sharding`` (one
        :class:`jax.sharding.Sharding` for every leaf, or a pytree of them like ``target``) places the
        restored arrays, e.g. seeds split over this run's mesh, whatever mesh saved them; None: the
        target's own shardings, else the first device."""
        step = self._resolve_step(step)
        saved = self.read_config(step)
        if config is not None:
            diff = _config_diff(_json_roundtrip(config), _upgraded(saved, upgrade), ignore)
            if diff:
                raise CheckpointError(f"checkpoint {self.step_dir(step)} was saved with another config "
                                      f"({'; '.join(diff)}); use another run_dir or --no-resume")
        return self._restore_item(step, "state", target, sharding), saved, step

    def restore_policy(self, target: Any, step: int | None = None, sharding: Any = None) -> tuple[Any, int]:
        step = self._resolve_step(step)
        self.verify(step)
        return self._restore_item(step, "policy", target, sharding), step

    def close(self) -> None:
        self._mngr.close()


def verify_dir(root: str) -> None:
    """Raise :class:`CheckpointError` if the files of the checkpoint folder ``root`` differ from
    its manifest (read-only)."""
    mpath = os.path.join(root, MANIFEST)
    if not os.path.isfile(mpath):
        raise CheckpointError(f"checkpoint {root} is incomplete: no {MANIFEST} (the save was interrupted?)")
    try:
        with open(mpath) as f:
            manifest = json.load(f)
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {root} is corrupted: unreadable {MANIFEST} ({err})") from err
    for rel, meta in manifest["files"].items():
        p = os.path.join(root, rel)
        if not os.path.isfile(p):
            raise CheckpointError(f"checkpoint {root} is incomplete: missing file {rel}")
        size = os.path.getsize(p)
        if size != meta["size"]:
            raise CheckpointError(f"checkpoint {root} is truncated or corrupted: {rel} has {size} bytes, "
                                  f"expected {meta['size']}")
        if meta["sha256"] is not None and _sha256(p) != meta["sha256"]:
            raise CheckpointError(f"checkpoint {root} is corrupted: checksum mismatch in {rel}")


def step_dirs(directory: str) -> list[int]:
    """The steps of the checkpoint folders in ``directory``, oldest first (Orbax's unfinished
    ``<step>.orbax-checkpoint-tmp-*`` folders are not steps)."""
    if not os.path.isdir(directory):
        return []
    return sorted(int(n) for n in os.listdir(directory) if n.isdigit() and os.path.isdir(os.path.join(directory, n)))


def read_saved_config(root: str) -> dict:
    """The training config saved in checkpoint folder ``root`` (Orbax's JsonSave file)."""
    try:
        with open(os.path.join(root, "config", "metadata")) as f:
            return json.load(f)
    except (OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint {root} is corrupted: unreadable config ({err})") from err


class ResumePlan(NamedTuple):
    step: int | None          # the checkpoint to resume from (None: nothing to resume)
    incomplete: list[int]     # newer checkpoints whose save was interrupted (no manifest): to discard
    notes: list[str]          # what the user is told


def _upgraded(saved: dict, upgrade: Callable[[dict], dict] | None) -> dict:
    try:
        return _json_roundtrip(upgrade(saved)) if upgrade is not None else saved
    except (TypeError, ValueError, KeyError) as err:  # a field this code does not know: a real mismatch
        raise CheckpointError(f"the checkpoint's config cannot be read by this code: {err}") from None


def plan_resume(directory: str, config: dict, ignore: tuple[str, ...] = (),
                upgrade: Callable[[dict], dict] | None = None) -> ResumePlan:
    """Check the checkpoints of ``directory`` against ``config`` WITHOUT changing anything (no Orbax
    manager is made: making one creates and tidies folders). The newest checkpoint with a manifest
    must verify and match the config; newer ones without a manifest are saves a kill interrupted
    (the manifest is written last): they are skipped. Raises :class:`CheckpointError` in one line
    naming the problem, the older valid checkpoint if there is one, and the way out. ``upgrade`` maps a
    saved config to this code's form before the comparison (a field added since that run was saved
    takes the value that keeps the old behaviour, so the run still resumes)."""
    steps = step_dirs(directory)
    incomplete, notes = [], []
    for step in reversed(steps):
        root = os.path.join(directory, str(step))
        if not os.path.isfile(os.path.join(root, MANIFEST)):
            incomplete.append(step)
            continue
        try:
            verify_dir(root)
            saved = read_saved_config(root)
        except CheckpointError as err:
            older = [s for s in steps if s < step and _valid(os.path.join(directory, str(s)))]
            way = (f"the checkpoint at step {older[-1]} is valid: delete {root} to resume from it, "
                   if older else "no older checkpoint is valid: ")
            raise CheckpointError(f"{err}; {way}or pass --no-resume to start afresh "
                                  "(the old checkpoints are moved aside, not deleted)") from None
        diff = _config_diff(_json_roundtrip(config), _upgraded(saved, upgrade), ignore)
        if diff:
            raise CheckpointError(f"checkpoint {root} was saved with another config ({'; '.join(diff)}); "
                                  "use another run_dir, or --no-resume to start afresh")
        if incomplete:
            notes.append(f"checkpoint(s) at step {', '.join(map(str, sorted(incomplete)))} in {directory} were "
                         f"not completed (interrupted while saving): resuming from step {step}")
        return ResumePlan(step, sorted(incomplete), notes)
    if incomplete:
        notes.append(f"no complete checkpoint in {directory} (interrupted while saving the first): starting afresh")
    return ResumePlan(None, sorted(incomplete), notes)


def _valid(root: str) -> bool:
    try:
        verify_dir(root)
        return True
    except CheckpointError:
        return False


def discard(directory: str, steps: list[int]) -> None:
    """Delete the checkpoint folders of ``steps`` (the interrupted saves :func:`plan_resume` found)."""
    import shutil

    for step in steps:
        shutil.rmtree(os.path.join(directory, str(step)))


def move_aside(directory: str) -> str | None:
    """Rename a checkpoint folder that holds checkpoints to ``<directory>.old<k>`` (a fresh run
    would otherwise mix its steps with them); returns the new name."""
    if not step_dirs(directory):
        return None
    k = 1
    while os.path.exists(f"{directory}.old{k}"):
        k += 1
    os.rename(directory, f"{directory}.old{k}")
    return f"{directory}.old{k}"


def _abstract(x, sharding: Any = None):
    """The Orbax restore target of one leaf: its shape and dtype on ``sharding`` (None: the leaf's own
    sharding, else the first device)."""
    if sharding is not None:
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
    if isinstance(x, jax.ShapeDtypeStruct):
        if getattr(x, "sharding", None) is None:
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=jax.sharding.SingleDeviceSharding(jax.devices()[0]))
        return x
    return ocp.utils.to_shape_dtype_struct(x)


def _config_diff(new: dict, old: dict, ignore: tuple[str, ...], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(new) | set(old)):
        if not prefix and k in ignore:
            continue
        a, b = new.get(k), old.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _config_diff(a, b, (), prefix + k + ".")
        elif a != b:
            out.append(f"{prefix}{k}: saved {b!r}, now {a!r}")
    return out
