"""Position-based-dynamics cloth and rope, batched over a leading env axis.

    model = cloth_model(num_envs, nx, ny, ...)         # static: topology, rest lengths, obstacles
    state = make_state(positions, picker_positions)    # dynamic: particles, pickers, grasps
    state = step(model, state, action, CLOTH_CONFIG)   # one env step (8 simulator steps)

``action`` is [E, P, 4] = (dx, dy, dz, pick) per picker in [-1, 1]; it is sanitised here
(NaN -> 0, +-inf -> +-1, clipped) so bad values never reach the state. ``backend`` picks the Warp kernels
("warp", default) or their pure-JAX twin ("jax"); both are jit-compatible.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from . import jax_ops
from .model import STENCIL, Model, cloth_model, flat_grid_positions, reference_count, rope_model, spacing_for
from .state import CLOTH_CONFIG, ROPE_CONFIG, SOLVERS, SimConfig, SimState, make_state, pin_inside_box

BACKENDS = ("warp", "jax")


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
    """Shape and dtype checks at trace time, naming the offending argument."""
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


def step(model: Model, state: SimState, action, cfg: SimConfig = CLOTH_CONFIG,
         backend: str = "warp") -> SimState:
    """One env step: ``cfg.steps_per_action`` simulator steps with the same action."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown simulator backend {backend!r}; expected one of {BACKENDS}")
    validate(model, state, action)
    a = sanitize_action(action)
    if backend == "jax":
        return jax_ops.env_step(model, state, a, cfg)
    from . import warp_ops  # imported lazily: importing Warp is slow and prints on some setups

    return warp_ops.env_step(model, state, a, cfg)


@functools.partial(jax.jit, static_argnames=("cfg", "backend"))
def step_jit(model: Model, state: SimState, action, cfg: SimConfig = CLOTH_CONFIG,
             backend: str = "warp") -> SimState:
    """:func:`step`, jitted once per (grid size, config, backend); the model is an argument, so
    one compiled function serves every batch of the same shape."""
    return step(model, state, action, cfg, backend)


@functools.partial(jax.jit, static_argnames=("cfg", "backend"))
def rollout(model: Model, state: SimState, actions, cfg: SimConfig = CLOTH_CONFIG,
            backend: str = "warp"):
    """Env steps for actions [T, E, P, 4] in one ``lax.scan``; returns the final state and the
    particle positions after every step, [T, E, N, 3]."""

    def body(s, a):
        s = step(model, s, a, cfg, backend)
        return s, s.particle_q

    return jax.lax.scan(body, state, actions)


__all__ = [
    "BACKENDS", "CLOTH_CONFIG", "ROPE_CONFIG", "SOLVERS", "Model", "SimConfig", "SimState", "cloth_model",
    "flat_grid_positions", "make_state", "pin_inside_box", "reference_count", "rope_model", "sanitize_action",
    "rollout", "spacing_for", "step", "step_jit", "validate",
]
