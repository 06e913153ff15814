"""Position-based-dynamics cloth and rope, batched over a leading env axis (Newton's split).

    model = cloth_model(num_envs, nx, ny, ...)         # Model, static: topology, rest lengths, obstacles
    state = make_state(positions, picker_positions)    # SimState, dynamic: particles, pickers, grasps
    state = step(model, state, Control(action), CLOTH_CONFIG)   # one env step (8 simulator steps)

``Control.picker_action`` is [E, P, 4] = (dx, dy, dz, pick) per picker in [-1, 1] (a bare array of that
shape is accepted too); it is sanitised by the solver (NaN -> 0, +-inf -> +-1, clipped) so bad values
never reach the state. ``backend`` picks a solver from :data:`BACKEND_STEPS`: the Warp kernels ("warp",
default) or their pure-JAX twin ("jax"); both are jit-compatible (:mod:`.solver`).
"""

from __future__ import annotations

from .model import (
    REFERENCE_STIFFNESS,
    STENCIL,
    Model,
    cloth_model,
    flat_grid_positions,
    reference_count,
    rope_model,
    spacing_for,
)
from .solver import BACKEND_STEPS, BACKENDS, rollout, sanitize_action, step, step_jit, validate
from .state import (
    CLOTH_CONFIG,
    ROPE_CONFIG,
    SOLVERS,
    Control,
    SimConfig,
    SimState,
    as_control,
    make_state,
    pin_inside_box,
)

__all__ = [
    "BACKENDS", "CLOTH_CONFIG", "ROPE_CONFIG", "SOLVERS", "BACKEND_STEPS", "REFERENCE_STIFFNESS", "STENCIL",
    "Control", "Model", "SimConfig", "SimState",
    "as_control", "cloth_model", "flat_grid_positions", "make_state", "pin_inside_box", "reference_count",
    "rope_model", "rollout", "sanitize_action", "spacing_for", "step", "step_jit", "validate",
]
