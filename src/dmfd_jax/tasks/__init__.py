"""The four DMfD tasks, made from the specs in ``envs/`` (:func:`dmfd_jax.env.make` registers them).

    env, params = make("cloth_fold_diag", num_envs=16, obs_mode="image", horizon=75)

Every ``envs/<name>.toml`` is one environment (:func:`envs_dir` says where the folder is found); its
``task`` field picks the implementation:

=====================  ==================================  ==========================
implementation         environments                        reference (SoftGym/DMfD)
=====================  ==================================  ==========================
``straighten_rope``    straighten_rope                     RopeFlatten
``cloth_fold``         cloth_fold                          ClothFold
``cloth_fold_diag``    cloth_fold_diag_pinned,             ClothFoldRobot,
                       cloth_fold_diag (= _unpinned)       ClothFoldRobotHard
=====================  ==================================  ==========================

``make_from_spec(spec, num_envs=1, obs_mode="state", horizon=None, bank_size=None, cache_dir=None,
backend="warp", overrides=None, verbose=False, sim_kernel="passes")`` returns ``(env, params)``: a
:class:`~.base.TaskEnv` and its :class:`~.base.EnvParams` (the initial-state bank, the RSI demos once
attached, reward scale and RSI probability). ``horizon`` defaults to the spec's (75; the reference code's
cloth tasks use 100). ``overrides`` replaces spec fields by dotted name, e.g. ``{"object.resolution": 16}``;
``sim_kernel`` (sim.defaults.SIM_KERNELS) is how Warp runs the env's simulator steps.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import jax.numpy as jnp

from . import bank as _bank
from .base import Bank, Demos, EnvParams, EnvState, Expert, Task, TaskEnv
from .cloth_fold import ClothFold
from .cloth_fold_diag import ClothFoldDiagonal
from .spec import SpecError, TaskSpec, load, override, spec_hash
from .straighten_rope import StraightenRope

TASKS: dict[str, type[Task]] = {t.kind: t for t in (StraightenRope, ClothFold, ClothFoldDiagonal)}
OBJECT_TYPES = {k: t.Object for k, t in TASKS.items()}


def envs_search_path() -> list[Path]:
    """Where the spec folder is looked for, in order: ``$DMFD_ENVS`` (alone, when set); the ``envs/`` of
    the source checkout this package runs from (``<checkout>/src/dmfd_jax``: an editable install or
    PYTHONPATH=src); the copy a wheel installs in ``<prefix>/share/dmfd_jax/envs`` (pyproject's
    data-files)."""
    env = os.environ.get("DMFD_ENVS")
    if env:
        return [Path(env)]
    package = Path(__file__).resolve().parent.parent  # <checkout>/src/dmfd_jax, or site-packages/dmfd_jax
    root = package.parent.parent
    checkout = [root / "envs"] if package.parent.name == "src" and (root / "pyproject.toml").is_file() else []
    return checkout + [Path(sys.prefix) / "share" / "dmfd_jax" / "envs"]


def envs_dir() -> Path:
    """The spec directory: the first folder of :func:`envs_search_path` that exists (the first one
    when none does, for the error message)."""
    path = envs_search_path()
    return next((d for d in path if d.is_dir()), path[0])


def _dir_problem(d: Path) -> str | None:
    if d.is_dir():
        return None
    where = f"DMFD_ENVS={os.environ['DMFD_ENVS']}" if os.environ.get("DMFD_ENVS") else f"spec directory {d}"
    return f"{where}: environment spec directory not found (DMFD_ENVS names the folder of envs/*.toml)"


def spec_dir_problem() -> str | None:
    """Why no spec directory is found (None when one is)."""
    return _dir_problem(envs_dir())


@functools.cache
def _load_all(directory: str) -> tuple[dict[str, TaskSpec], dict[str, SpecError]]:
    """(valid specs, errors) by file name: each file is loaded on its own, so one broken spec
    disables only its own environment."""
    good: dict[str, TaskSpec] = {}
    bad: dict[str, SpecError] = {}
    d = Path(directory)
    if _dir_problem(d) is None:
        for p in sorted(d.glob("*.toml")):
            try:
                good[p.stem] = load(p, OBJECT_TYPES)
            except SpecError as err:
                bad[p.stem] = err
    return good, bad


def specs() -> dict[str, TaskSpec]:
    """The valid environment specs by name (a broken file is left out; :func:`spec_errors` has
    its SpecError naming the field, and ``make(name)`` raises it)."""
    return dict(_load_all(str(envs_dir()))[0])


def spec_errors() -> dict[str, SpecError]:
    """The SpecError of every broken spec file, by file name."""
    return dict(_load_all(str(envs_dir()))[1])


def get_spec(name: str) -> TaskSpec:
    all_specs = specs()
    for spec in all_specs.values():
        if name == spec.name or name in spec.aliases:
            return spec
    problem = _dir_problem(envs_dir())
    if problem:
        raise ValueError(problem)
    if name in spec_errors():
        raise spec_errors()[name]
    valid = sorted(set(all_specs) | {a for s in all_specs.values() for a in s.aliases})
    raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(valid)}")


def make_task(spec: TaskSpec) -> Task:
    return TASKS[spec.task](spec)


def make_from_spec(spec: TaskSpec, num_envs: int = 1, obs_mode: str = "state", horizon: int | None = None,
             bank_size: int | None = None, cache_dir=None, backend: str = "warp", overrides=None,
             verbose: bool = False, sim_kernel: str = "passes"):
    """(env, params) for a spec; the bank is loaded from the cache or generated there (with the task's own
    simulator settings: ``sim_kernel``, how Warp runs the env's steps, gives the same states)."""
    if isinstance(spec, str):
        spec = get_spec(spec)
    spec = override(spec, overrides or {})
    task = make_task(spec)
    env = TaskEnv(task=task, num_envs=int(num_envs), obs_mode=obs_mode,
                  horizon=int(spec.horizon if horizon is None else horizon), backend=backend, sim_kernel=sim_kernel)
    bank = _bank.load_or_generate(task, bank_size, cache_dir, backend=backend, verbose=verbose)
    params = EnvParams(bank=bank, demos=None, reward_scale=jnp.float32(spec.reward_scale),
                       rsi_prob=jnp.float32(spec.rsi_prob[obs_mode]))
    return env, params


__all__ = ["TASKS", "Bank", "Demos", "EnvParams", "EnvState", "Expert", "SpecError", "Task", "TaskEnv",
           "TaskSpec", "envs_dir", "envs_search_path", "get_spec", "make_from_spec", "make_task", "spec_dir_problem",
           "spec_errors", "spec_hash", "specs"]
