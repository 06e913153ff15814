"""Declarative environment specs: one TOML file per environment under ``envs/``.

A spec is a frozen (hashable) dataclass tree read from a TOML file. The top level holds what
every task has (horizon, reward scale, RSI probabilities, pickers, camera, bank size); the
``[object]`` table holds the task's own knobs, with a schema that the task class supplies
(``Task.Object``). Loading checks every field: a missing, unknown, mistyped or out-of-range
field raises :class:`SpecError` naming the file and the dotted field, e.g.
``envs/cloth_fold.toml: pickers.radius: must be > 0, got -0.05``.

Adding a variant is adding a file: ``envs/<name>.toml`` with ``task = "<implementation>"``.

The spec hash (:func:`spec_hash`) identifies everything that changes the environment's
dynamics, observations or rewards; demonstration datasets store it and refuse to load into
an environment with another hash. Text-only fields (``description``, ``aliases``) are not
hashed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import typing
from pathlib import Path
from typing import Any

try:  # the standard library from Python 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

SPEC_FORMAT = 1
_NOT_HASHED = ("description", "aliases")


class SpecError(ValueError):
    """An invalid environment spec; the message names the file and the field."""


Vec3 = tuple[float, float, float]


def field(doc: str, default=dataclasses.MISSING, check=None, why: str = ""):
    """A spec field with its documentation and an optional validity check ``check(value) -> bool``
    (``why`` is the error text, e.g. "must be > 0")."""
    meta = {"doc": doc, "check": check, "why": why}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


positive = dict(check=lambda v: v > 0, why="must be > 0")
non_negative = dict(check=lambda v: v >= 0, why="must be >= 0")
probability = dict(check=lambda v: 0.0 <= v <= 1.0, why="must be in [0, 1]")


@dataclasses.dataclass(frozen=True)
class PickerSpec:
    """The reference's picker end-effectors (spheres that push and grasp)."""

    count: int = field("number of pickers (action dim = 4 x count)", check=lambda v: 1 <= v <= 4,
                       why="must be in 1..4")
    radius: float = field("sphere radius (m)", **positive)
    threshold: float = field("grasp threshold beyond sphere + particle radius (m)", **non_negative)
    particle_radius: float = field("particle radius the grasp reach adds (m)", **non_negative)
    low: Vec3 = field("lower picker bound before re-centring on the start centre (m)")
    high: Vec3 = field("upper picker bound before re-centring on the start centre (m)")
    start_height: float = field("height of the picker start centre (m)", **positive)

    @property
    def pick_distance(self) -> float:
        return self.threshold + self.radius + self.particle_radius


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """Pinhole camera in the FleX convention (see dmfd_jax.render.camera)."""

    position: Vec3 = field("camera centre (m)")
    angle_deg: Vec3 = field("(yaw, pitch, roll) in degrees")
    fov_deg: float = field("vertical field of view (deg)", 45.0, check=lambda v: 0 < v < 180,
                           why="must be in (0, 180)")
    supersample: int = field("rays per pixel per axis (anti-aliasing)", 4, **positive)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str = field("environment name (the file name); ENV= selects it")
    task: str = field("task implementation (straighten_rope, cloth_fold, cloth_fold_diag)")
    pickers: PickerSpec = field("pickers")
    camera: CameraSpec = field("image-observation camera")
    object: Any = field("task-specific object and reset-distribution knobs ([object] table)")
    description: str = field("one-line description", "")
    aliases: tuple[str, ...] = field("other names for make()", ())
    horizon: int = field("episode length in env steps (paper 75; the reference code's cloth 100)", 75,
                         **positive)
    reward_scale: float = field("reward = scale x (performance + imitation reward)", 50.0, **positive)
    rsi_prob_state: float = field("RSI + imitation-reward probability per training reset, state mode",
                                  0.2, **probability)
    rsi_prob_image: float = field("the same for image mode", 0.3, **probability)
    ir_offset: int = field(
        "demo obs index compared by the imitation reward, relative to the step index t of the "
        "action: 1 compares the state after the action with the demo's state after its action "
        "(same time); 0 is the reference code's one-step lag (the demo's state before it)",
        1, check=lambda v: v in (0, 1), why="must be 0 or 1")
    image_size: int = field("image observation height = width (px)", 32, **positive)
    clip_obs: float = field("clip the reduced state to [-c, c] (reference cloth tasks 3); 0: no clip",
                            0.0, **non_negative)
    bank_size: int = field("initial states generated and cached per task", 1000, **positive)
    bank_seed: int = field("seed of the bank generator", 0, **non_negative)

    @property
    def rsi_prob(self) -> dict[str, float]:
        return {"state": self.rsi_prob_state, "image": self.rsi_prob_image}


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value, tp, where: str):
    """Check/convert one TOML value against an annotation; raise SpecError naming ``where``."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise SpecError(f"{where}: expected a table, got {value!r}")
        return _build(tp, value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise SpecError(f"{where}: expected an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise SpecError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise SpecError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SpecError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise SpecError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise SpecError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Any:
        return value
    raise SpecError(f"{where}: unsupported field type {_type_name(tp)}")  # pragma: no cover


def _build(cls, data: dict, where: str = ""):
    """A ``cls`` instance from a dict, checking names, types and each field's ``check``."""
    prefix = f"{where}." if where else ""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise SpecError(f"{prefix}{unknown[0]}: unknown field; valid fields of "
                        f"{where or 'the top level'}: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, f in fields.items():
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise SpecError(f"{prefix}{name}: missing required field ({f.metadata.get('doc', '')})")
            continue
        value = _convert(data[name], hints[name], prefix + name)
        check = f.metadata.get("check")
        if check is not None and not check(value):
            raise SpecError(f"{prefix}{name}: {f.metadata.get('why') or 'invalid value'}, got {value!r}")
        kwargs[name] = value
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        err = validate()  # cross-field checks: returns (field, message) or None
        if err:
            raise SpecError(f"{prefix}{err[0]}: {err[1]}")
    return obj


def from_dict(data: dict, object_types: dict[str, type], name: str | None = None,
              source: str = "<dict>") -> TaskSpec:
    """A validated :class:`TaskSpec` from a plain dict (the parsed TOML).

    ``object_types`` maps each task implementation name to its ``[object]`` schema.
    """
    data = dict(data)
    if name is not None:
        data.setdefault("name", name)
    try:
        task = data.get("task")
        if task not in object_types:
            raise SpecError(f"task: unknown task implementation {task!r}; valid: {', '.join(sorted(object_types))}")
        if "object" not in data:
            raise SpecError("object: missing required table [object]")
        obj = _convert(data["object"], object_types[task], "object")
        spec = _build(TaskSpec, {**data, "object": obj})  # ``object`` is typed Any: passed through
    except SpecError as err:
        raise SpecError(f"{source}: {err}") from None
    return spec


def load(path: str | Path, object_types: dict[str, type]) -> TaskSpec:
    """Read and validate ``envs/<name>.toml`` (the name is the file's stem)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise SpecError(f"{path}: not valid TOML: {err}") from None
    if "name" in data and data["name"] != path.stem:
        raise SpecError(f"{path}: name: must match the file name {path.stem!r}, got {data['name']!r}")
    return from_dict(data, object_types, name=path.stem, source=str(path))


def override_items(overrides) -> tuple[str, ...]:
    """TrainConfig.env_overrides in any form it takes (a tuple or list of ``"dotted.field=value"`` items, as JSON
    and a sweep's --set give them, or one such string for a single item) as the tuple the config keeps;
    :func:`parse_overrides` reads the items. Anything else (a dict, :func:`override`'s form; a number from
    ``--set env_overrides=5``) is a one-line ValueError, the error every CLI reports as one line."""
    if isinstance(overrides, str):
        return (overrides,)
    if not isinstance(overrides, (tuple, list)):
        raise ValueError(f"env overrides must be 'dotted.field=value' strings (a tuple, a list or one string), "
                        f"got {overrides!r}")
    return tuple(str(x) for x in overrides)


def parse_overrides(items) -> dict[str, Any]:
    """``("object.resolution=120", ...)`` (TrainConfig.env_overrides, ``make train SET=...``) as the dict
    :func:`override` takes: each value read as TOML (numbers, booleans, quoted strings, arrays), a bare word as
    a string. One-line ValueError for an item without '=', an empty name or value, a name given twice, or a
    quoted string or array that is not valid TOML; :func:`override` checks the names and the values."""
    out = {}
    for item in items:
        name, sep, text = str(item).partition("=")
        name, text = name.strip(), text.strip()
        if not sep or not name or not text:
            raise ValueError(f"env override {item!r}: expected 'dotted.field=value', e.g. object.resolution=120")
        if name in out:
            raise ValueError(f"env override {name!r} given twice")
        try:
            out[name] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError as err:
            if text[0] in "\"'[{":  # meant as TOML: a bare word is taken as a string, a broken literal is not
                raise ValueError(f"env override {item!r}: not a TOML value ({err})") from None
            out[name] = text
    return out


def override(spec: TaskSpec, overrides: dict[str, Any]) -> TaskSpec:
    """A copy of ``spec`` with dotted fields replaced (``{"object.resolution": 16}``), validated
    like a file."""
    if not overrides:
        return spec
    data = to_dict(spec)
    for dotted, value in overrides.items():
        node = data
        parts = dotted.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise SpecError(f"override {dotted!r}: {p}: no such table")
            node = node[p]
        if parts[-1] not in node:
            raise SpecError(f"override {dotted!r}: {parts[-1]}: unknown field; valid: {', '.join(sorted(node))}")
        node[parts[-1]] = list(value) if isinstance(value, tuple) else value
    return from_dict(data, {spec.task: type(spec.object)}, source=f"{spec.name} (overrides)")


def to_dict(spec) -> dict:
    """Plain (JSON/TOML-able) dict of a spec tree; tuples become lists."""

    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(spec)


def digest(obj) -> str:
    """sha256 of the canonical JSON of a plain structure."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def spec_hash(spec: TaskSpec) -> str:
    """Hash of everything that defines the environment (not its description or aliases)."""
    d = {k: v for k, v in to_dict(spec).items() if k not in _NOT_HASHED}
    return digest({"format": SPEC_FORMAT, "spec": d})


def describe(cls, prefix: str = "") -> list[str]:
    """One line per field, ``name (type, default): doc`` — the schema's documentation."""
    lines = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        default = "" if f.default is dataclasses.MISSING else f" = {f.default!r}"
        lines.append(f"{prefix}{f.name} ({_type_name(hints[f.name])}{default}): {f.metadata.get('doc', '')}")
    return lines
