"""The functional environment contract (gymnax/Jumanji style, batched over a leading env axis)
and the registry ``make(name)``: the one environment factory.

Contract (every array has a leading env axis E; ``num_envs`` is static):

    env, params = make("cloth_fold_diag", num_envs=64, obs_mode="image")
    state, ts = env.reset(key, params)                       # from the bank of settled states
    state, ts = env.step(key, state, action, params)         # action [E, A] in [-1, 1]
    state, ts = env.reset_where(key, state, ts, params, rsi_mask)   # auto-reset finished envs

* ``TimeStep.obs`` is an :class:`Observation`: ``state`` [E, D] float32 (the reduced state of
  the reference, D = 36 rope, 18 Cloth Fold, 15 diagonal tasks) and ``image`` [E, H, W, 3]
  uint8 in image mode (``None`` in state mode). In image mode the actor sees the image and
  the critic the image and the reduced state.
* ``reward`` [E] float32 = performance x reward scale (+ the imitation reward in RSI
  episodes); ``terminated`` [E] bool (never set by these tasks: they have no failure states);
  ``truncated`` [E] bool at the horizon; ``info`` holds ``performance`` p and
  ``normalized_performance`` p_hat [E].
* ``step`` never resets; ``reset_where`` replaces the environments whose episode ended by a
  fresh reset, or, where ``rsi_mask`` is set, by reference-state initialisation from demos.
* Params are a pytree argument, so one compiled function serves every variant of a task.

Every environment is made here: the tasks of ``envs/*.toml`` (:mod:`dmfd_jax.tasks`) and the
test envs ``probe`` / ``probe_state`` (:mod:`dmfd_jax.tasks.probe`), registered on first use. The
registry imports the tasks, never the reverse; the contract's types live in :mod:`dmfd_jax.types`
(re-exported here).
"""

from __future__ import annotations

import functools
from typing import Any

from .types import Env, Observation, TimeStep

TEST_ENVS = ("probe", "probe_state")
"""The point-mass test envs (:mod:`dmfd_jax.tasks.probe`; probe_state has state observations only)."""

_REGISTRY: dict[str, Any] = {}
_ALIASES: dict[str, str] = {}
_ERRORS: dict[str, Exception] = {}  # broken specs: make(name) raises the error naming the file and field
_PROBLEM: list[str] = []  # why built-in environments are missing (e.g. DMFD_ENVS names no folder)
_LOADED: list[bool] = []


def register(name: str, factory, aliases: tuple[str, ...] = ()) -> None:
    """Register ``factory(**kwargs) -> (env, params)`` under ``name`` (and its aliases)."""
    _REGISTRY[name] = factory
    for a in aliases:
        _ALIASES[a] = name


def registered() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def check_name(name: str) -> None:
    """One-line ValueError for an unknown (or broken) environment name, without building anything
    (a task's bank is costly)."""
    _load_builtin()
    key = _ALIASES.get(name, name)
    if key in _ERRORS:
        raise _ERRORS[key]
    if key not in _REGISTRY:
        if _PROBLEM:
            raise ValueError(_PROBLEM[0])
        valid = ", ".join(sorted(set(_REGISTRY) | set(_ALIASES)))
        raise ValueError(f"unknown environment {name!r}; valid names: {valid}")


def make(name: str, num_envs: int | None = None, obs_mode: str | None = None, horizon: int | None = None,
         **kwargs):
    """``(env, params)`` for a registered environment; unknown names list the valid ones. ``num_envs``,
    ``obs_mode`` and ``horizon`` left ``None`` take the factory's defaults; the rest goes to the factory
    (the tasks': ``bank_size``, ``cache_dir``, ``backend``, ``overrides``, ``verbose``, ``sim_kernel``). One-line
    ValueError for an unknown name, a horizon below 1 or an obs_mode the env does not have."""
    check_name(name)
    if horizon is not None and horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    given = dict(num_envs=num_envs, obs_mode=obs_mode, horizon=horizon)
    env, params = _REGISTRY[_ALIASES.get(name, name)](**{k: v for k, v in given.items() if v is not None}, **kwargs)
    modes = getattr(env, "obs_modes", None)
    if obs_mode is not None and modes is not None and obs_mode not in modes:
        raise ValueError(f"env {name!r} has no {obs_mode!r} observations (supported: {', '.join(modes)})")
    return env, params


def _broken(err: Exception, **_):
    raise err


def _load_builtin() -> None:
    """Register the built-in environments on first use: the test envs, then every valid spec of
    ``envs/`` (a broken one as its own error; a missing spec directory makes ``make`` say so)."""
    if _LOADED:
        return
    _LOADED.append(True)
    from . import tasks
    from .tasks import probe

    register(TEST_ENVS[0], probe.make_probe)
    register(TEST_ENVS[1], functools.partial(probe.make_probe, obs_modes=("state",)))
    for name, spec in tasks.specs().items():
        register(name, functools.partial(tasks.make_from_spec, spec), aliases=spec.aliases)
    for name, err in tasks.spec_errors().items():
        register(name, functools.partial(_broken, err))
        _ERRORS[name] = err
    problem = tasks.spec_dir_problem()
    if problem:
        _PROBLEM[:] = [problem]


__all__ = ["TEST_ENVS", "Env", "Observation", "TimeStep", "check_name", "make", "register", "registered"]
