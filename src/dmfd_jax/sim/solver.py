"""The one solver entry point: ``step(model, state, control, cfg, backend) -> state``.

A backend is a function ``(model, state, picker_action, cfg) -> state`` that runs
``cfg.steps_per_action`` simulator steps with an already checked and sanitised action [E, P, 4];
:data:`BACKEND_STEPS` names them. Everything both backends share (argument checks, sanitising, jit,
the rollout scan) lives here, once.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from . import jax_ops
from .model import STENCIL, Model
from .state import CLOTH_CONFIG, Control, SimConfig, SimState, as_control


def _warp_env_step(model: Model, state: SimState, action, cfg: SimConfig) -> SimState:
    from . import warp_ops  # imported lazily: importing Warp is slow and prints on some setups

    return warp_ops.env_step(model, state, action, cfg)


BACKEND_STEPS: dict[str, Callable[[Model, SimState, jnp.ndarray, SimConfig], SimState]] = {
    "warp": _warp_env_step,  # the Warp kernels (sim/kernels.py) in one jax_callable
    "jax": jax_ops.env_step,  # their pure-JAX twin: the parity oracle, and a peer on any JAX device
}
BACKENDS = tuple(BACKEND_STEPS)


def sanitize_action(action) -> jnp.ndarray:
    """NaN -> 0 (a NaN must never reach the state), +-inf -> +-1 (as +-1e6 clips), then clip to [-1, 1]."""
    a = jnp.asarray(action, jnp.float32)
    a = jnp.nan_to_num(a, nan=0.0, posinf=1.0, neginf=-1.0)
    return jnp.clip(a, -1.0, 1.0)


def _check(name: str, x, shape: tuple, dtype) -> None:
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(x.shape)}")
    if jnp.dtype(x.dtype) != jnp.dtype(dtype):
        raise TypeError(f"{name} must have dtype {jnp.dtype(dtype).name}, got {jnp.dtype(x.dtype).name}")


def validate(model: Model, state: SimState, action) -> None:
    """Shape and dtype checks at trace time, naming the offending argument. ``action``: the picker
    action array [E, P, 4] (``Control.picker_action``)."""
    e, n = model.num_envs, model.num_particles
    p = state.picker_q.shape[1] if state.picker_q.ndim == 3 else -1
    _check("state.particle_q", state.particle_q, (e, n, 3), jnp.float32)
    _check("state.particle_qd", state.particle_qd, (e, n, 3), jnp.float32)
    _check("state.inv_mass", state.inv_mass, (e, n), jnp.float32)
    _check("state.picker_q", state.picker_q, (e, max(p, 1), 3), jnp.float32)
    _check("state.held", state.held, (e, max(p, 1)), jnp.int32)
    if tuple(jnp.shape(action)) != (e, p, 4):
        raise ValueError(f"action must have shape (E={e}, P={p}, 4) = (dx, dy, dz, pick) per picker, "
                         f"got {tuple(jnp.shape(action))}")
    if not (jnp.issubdtype(jnp.result_type(action), jnp.floating)):
        raise TypeError(f"action must be floating point, got {jnp.result_type(action)}")
    for f, shape in (("rest", (e, len(STENCIL))), ("stiffness", (e, len(STENCIL))),
                     ("contact_radius", (e,)), ("self_radius", (e,)), ("picker_radius", (e,)),
                     ("pick_distance", (e,)), ("picker_low", (e, 3)), ("picker_high", (e, 3))):
        _check(f"model.{f}", getattr(model, f), shape, jnp.float32)
    if model.box_center.shape != model.box_half.shape or model.box_center.shape[::2] != (e, 3):
        raise ValueError(f"model.box_center/box_half must have shape (E={e}, B, 3), got "
                         f"{model.box_center.shape} and {model.box_half.shape}")


def step(model: Model, state: SimState, control: Control | jnp.ndarray, cfg: SimConfig = CLOTH_CONFIG,
         backend: str = "warp") -> SimState:
    """One env step: ``cfg.steps_per_action`` simulator steps with the same control. ``control``: a
    :class:`Control`, or its picker-action array [E, P, 4] alone."""
    if backend not in BACKEND_STEPS:
        raise ValueError(f"unknown simulator backend {backend!r}; expected one of {BACKENDS}")
    action = as_control(control).picker_action
    validate(model, state, action)
    return BACKEND_STEPS[backend](model, state, sanitize_action(action), cfg)


@functools.partial(jax.jit, static_argnames=("cfg", "backend"))
def step_jit(model: Model, state: SimState, control: Control | jnp.ndarray, cfg: SimConfig = CLOTH_CONFIG,
             backend: str = "warp") -> SimState:
    """:func:`step`, jitted once per (grid size, config, backend); the model is an argument, so
    one compiled function serves every batch of the same shape."""
    return step(model, state, control, cfg, backend)


@functools.partial(jax.jit, static_argnames=("cfg", "backend"))
def rollout(model: Model, state: SimState, controls: Control | jnp.ndarray, cfg: SimConfig = CLOTH_CONFIG,
            backend: str = "warp"):
    """Env steps for controls with a leading time axis (picker actions [T, E, P, 4]) in one
    ``lax.scan``; returns the final state and the particle positions after every step, [T, E, N, 3]."""

    def body(s, c):
        s = step(model, s, c, cfg, backend)
        return s, s.particle_q

    return jax.lax.scan(body, state, as_control(controls))
