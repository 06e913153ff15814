"""Command sinks: where a run's robot commands go. A sink is any callable
``sink(step: int, command: Command) -> None``; a user's arm driver is one such function."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable

from .workspace import Command, format_command

Sink = Callable[[int, Command], None]


def stdout_sink(step: int, cmd: Command) -> None:
    """The dry-run printer."""
    print(format_command(cmd, step), file=sys.stdout, flush=True)


class JsonlSink:
    """One JSON line per step: {"step", "target", "gripper", "picker_sim", "clipped"}."""

    def __init__(self, path: str):
        self.path = path
        self._f = open(path, "w")

    def __call__(self, step: int, cmd: Command) -> None:
        self._f.write(json.dumps({"step": int(step), **cmd.to_dict()}) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def make_sink(spec: str) -> Sink:
    """'stdout', 'jsonl:<path>', or 'module:function' (a user's callable)."""
    if spec == "stdout":
        return stdout_sink
    if spec.startswith("jsonl:"):
        return JsonlSink(spec[len("jsonl:"):])
    if ":" in spec:
        import importlib

        mod, fn = spec.split(":", 1)
        try:
            return getattr(importlib.import_module(mod), fn)
        except (ImportError, AttributeError) as err:
            raise ValueError(f"sink {spec!r}: cannot import {fn} from {mod} ({err})") from None
    raise ValueError(f"sink must be 'stdout', 'jsonl:<path>' or 'module:function', got {spec!r}")


__all__ = ["Sink", "stdout_sink", "JsonlSink", "make_sink"]
