"""Dynamic simulator state, its control input and the solver configuration.

The state is a frozen pytree with an explicit leading env axis on every field. Mass is not
mutated on grasp: a held particle is kinematic because ``held`` names it, so releasing it
restores its mass by construction (the reference's "held particle left frozen" bug cannot
happen).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class SimState:
    """particle_q:  [E, N, 3] positions (m)
    particle_qd:    [E, N, 3] velocities (m/s)
    inv_mass:       [E, N] inverse mass (1/kg); 0 pins a particle (e.g. under the pin box)
    picker_q:       [E, P, 3] picker sphere centres (m)
    held:           [E, P] int32 index of the particle each picker holds, -1 for none
    """

    particle_q: jnp.ndarray
    particle_qd: jnp.ndarray
    inv_mass: jnp.ndarray
    picker_q: jnp.ndarray
    held: jnp.ndarray

    @property
    def num_envs(self) -> int:
        return int(self.particle_q.shape[0])

    @property
    def num_pickers(self) -> int:
        return int(self.picker_q.shape[1])


@struct.dataclass
class Control:
    """What drives one env step (beside the static :class:`~.model.Model` and the dynamic :class:`SimState`).

    picker_action:  [E, P, 4] float32 (dx, dy, dz, pick) per picker, in [-1, 1]: the picker moves by
                    (dx, dy, dz) * ``SimConfig.picker_speed`` (m) per simulator step (clamped to the
                    model's picker box); pick > 0 grasps the nearest free particle in reach (or keeps
                    the one held), pick <= 0 releases. The solver sanitises it (NaN -> 0, +-inf -> +-1,
                    clipped), so bad values never reach the state.
    """

    picker_action: jnp.ndarray

    @property
    def num_pickers(self) -> int:
        return int(self.picker_action.shape[-2])


def as_control(control) -> Control:
    """A :class:`Control` as given, or one made from a bare picker-action array [E, P, 4]."""
    return control if isinstance(control, Control) else Control(picker_action=control)


def make_state(particle_q, picker_q, inv_mass=1.0, particle_qd=None) -> SimState:
    """A state at rest with nothing held. ``inv_mass`` may be a scalar or [E, N]."""
    q = jnp.asarray(particle_q, jnp.float32)
    if q.ndim != 3 or q.shape[-1] != 3:
        raise ValueError(f"particle_q must have shape [E, N, 3], got {q.shape}")
    pk = jnp.asarray(picker_q, jnp.float32)
    if pk.ndim != 3 or pk.shape[0] != q.shape[0] or pk.shape[-1] != 3:
        raise ValueError(f"picker_q must have shape [E={q.shape[0]}, P, 3], got {pk.shape}")
    w = jnp.broadcast_to(jnp.asarray(inv_mass, jnp.float32), q.shape[:2])
    qd = jnp.zeros_like(q) if particle_qd is None else jnp.asarray(particle_qd, jnp.float32)
    held = jnp.full(pk.shape[:2], -1, jnp.int32)
    return SimState(particle_q=q, particle_qd=qd, inv_mass=w, picker_q=pk, held=held)


SOLVERS = ("pbd", "xpbd")
XPBD_SWEEPS = ("jacobi", "gauss_seidel")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Solver settings. Static (hashable): they set loop counts, so a change recompiles.

    dt:               simulator step (s); the reference's pyflex.step() is 0.01 s
    steps_per_action: simulator steps per env step (reference action_repeat = 8)
    substeps:         substeps per simulator step (reference cloth 4, rope 2)
    iterations:       Jacobi constraint passes per substep (reference cloth 30, rope 4)
    relaxation:       FleX 'local' relaxation factor: each particle moves by the mean of its
                      constraint corrections times this factor
    gravity:          (m/s^2) along -y
    damping:          viscous damping (1/s), v *= max(0, 1 - damping dt) each substep
    friction:         Coulomb coefficient for the ground and boxes
    max_speed:        particle speed clamp (m/s), keeps random-action rollouts finite
    sleep_speed:      FleX sleepThreshold: slower particles keep their position (m/s). PBD tests
                      each substep, as FleX does; XPBD tests the whole simulator step instead,
                      because its small substeps are too short for gravity alone to beat the
                      threshold from rest (every particle would stay asleep)
    picker_speed:     picker displacement per simulator step at |action| = 1 (m)
    self_collision:   cloth self-collision on/off
    self_neighbours:  candidates per particle in the self-collision list
    self_margin:      extra search radius over self_radius when building that list (m);
                      the list is rebuilt every simulator step, so the margin covers the
                      relative motion within one step
    self_friction:    friction between colliding cloth particles: their relative tangential
                      motion per substep is cancelled up to this times the penetration depth.
                      FleX uses particleFriction 1.0; 0.3 here stops an unfinished Cloth Fold from
                      sliding open (without friction a held fold slid flat again) while the
                      diagonal expert still lays its corner flat (chosen by one-episode CPU checks)
    self_search:      how Warp builds that list: "grid" (a uniform grid per env, O(N)) or
                      "brute" (all pairs, O(N^2)); both give the same list
    grid_block:       threads per env of the grid's two per-env passes (bounding box, cell scan)
                      on a GPU (kernels.grid_setup_block_kernel); 0: one thread each, the plain
                      loops the CPU runs whatever this says. Same list either way (tests/test_sim_parity.py's
                      gpu tests); 256, the faster choice on an H100 at the default grid
                      (experiments/results/bench_sim_<device>.json, bench_sim.py --grid-blocks)
    substep_block:    threads per env of the fused substep kernel (kernels.substeps_block_kernel: all
                      substeps and passes of a simulator step in one launch, one thread block per env);
                      0: one launch per pass. PBD only; bitwise the same result either way (on a GPU too,
                      the gpu tests). Off: slower than the per-pass launches on an H100 (one block runs a
                      whole env's passes on one SM; bench_sim_<device>.json and
                      bench_fused_threads_<device>.json in experiments/results/). On the CPU a block is one
                      thread, so any value > 0 runs the fused loop serially per env
    substep_shared:   the fused kernel holds the env's positions (q, its ping-pong partner, the substep
                      start) in the block's shared memory across the simulator step
                      (kernels.substeps_shared_kernel), so the passes' neighbour reads do not go to
                      global memory; needs substep_block > 0 and 36 bytes per particle of shared memory
                      (the default 40 x 40 grid fits, the 120 x 120 one does not). Bitwise the per-pass
                      launches' result on the CPU and on a GPU (the gpu tests); no faster than them at
                      any batch measured (bench_shared_<device>.json), so off
    solver:           "pbd": the stencil's PBD stiffness in [0, 1] (the reference FleX solver, whose
                      material depends on the grid and the pass count); "xpbd": the material below,
                      in physical units, so the cloth is the same at every resolution. Under "xpbd"
                      the model's ``stiffness`` only says which stencil entries exist (> 0), and the
                      +-2 entries become grid-line bending (see kernels.solve_xpbd_kernel)
    density:          (xpbd) areal density of the cloth (kg/m^2); a free particle's mass is
                      density x its grid cell's area, times 1 / the state's inv_mass (1 = free)
    stretch_compliance: (xpbd) inverse of the membrane's 2-D Young's modulus (m/N); each +-1
                      constraint's compliance is this x rest length^2 / cell area
    shear_compliance: (xpbd) the same for the diagonal constraints (m/N)
    bend_compliance:  (xpbd) inverse of the bending stiffness (1/(N m)); each grid-line bend's
                      compliance is this x spacing^3 / the other spacing
    xpbd_sweep:       (xpbd) how a pass visits the constraints: "jacobi" (all at once, each particle's
                      mass split over its constraints: kernels.solve_xpbd_kernel) or "gauss_seidel"
                      (one graph colour at a time, no mass splitting: kernels.xpbd_gs_kernel), which
                      converges in far fewer passes
    """

    dt: float = 0.01
    steps_per_action: int = 8
    substeps: int = 4
    iterations: int = 30
    relaxation: float = 1.0
    gravity: float = 9.8
    damping: float = 1.0
    friction: float = 0.75
    max_speed: float = 10.0
    sleep_speed: float = 0.02
    picker_speed: float = 0.01
    self_collision: bool = True
    self_neighbours: int = 8
    self_margin: float = 0.01
    self_friction: float = 0.3
    self_search: str = "grid"
    grid_block: int = 256
    substep_block: int = 0
    substep_shared: bool = False
    solver: str = "pbd"
    density: float = 0.2
    stretch_compliance: float = 0.01
    shear_compliance: float = 0.01
    bend_compliance: float = 2e4
    xpbd_sweep: str = "jacobi"

    def __post_init__(self):
        for name in ("steps_per_action", "substeps", "iterations", "self_neighbours"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SimConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= int(self.grid_block) <= 1024:
            raise ValueError(f"SimConfig.grid_block must be in 0..1024 (threads per block), got {self.grid_block}")
        if not 0 <= int(self.substep_block) <= 1024:
            raise ValueError(f"SimConfig.substep_block must be in 0..1024 (threads per block), got "
                             f"{self.substep_block}")
        if self.self_search not in ("grid", "brute"):
            raise ValueError(f"SimConfig.self_search must be 'grid' or 'brute', got {self.self_search!r}")
        if self.xpbd_sweep not in XPBD_SWEEPS:
            raise ValueError(f"SimConfig.xpbd_sweep must be one of {XPBD_SWEEPS}, got {self.xpbd_sweep!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"SimConfig.solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.substep_shared and not self.substep_block:
            raise ValueError("SimConfig.substep_shared runs in the fused substep kernel: set substep_block > 0 "
                             "(threads per env) with it")
        if self.substep_block and self.solver != "pbd":
            raise ValueError(f"SimConfig.substep_block fuses the PBD passes only; set it to 0 for solver "
                             f"{self.solver!r}")
        for name in ("stretch_compliance", "shear_compliance", "bend_compliance"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"SimConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("dt", "max_speed", "picker_speed", "density"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"SimConfig.{name} must be > 0, got {getattr(self, name)}")

    @property
    def substep_dt(self) -> float:
        return self.dt / self.substeps

    @property
    def substep_sleep_speed(self) -> float:
        return self.sleep_speed if self.solver == "pbd" else 0.0

    @property
    def step_sleep_speed(self) -> float:
        return self.sleep_speed if self.solver == "xpbd" else 0.0


CLOTH_CONFIG = SimConfig()
ROPE_CONFIG = SimConfig(substeps=2, iterations=4, damping=0.0, friction=1.0, sleep_speed=0.0,
                        self_collision=False)


def state_to_numpy(state: SimState) -> dict[str, np.ndarray]:
    return {f.name: np.asarray(getattr(state, f.name)) for f in dataclasses.fields(state)}


def pin_inside_box(state: SimState, center, half, margin: float = 0.0) -> SimState:
    """Pin (inverse mass 0) every particle inside the box ``center`` +- ``half`` (+ margin).

    The reference's pin box is a static FleX box that intersects the cloth: particles that start
    inside it are trapped between box and table. Pinning them explicitly gives the same effect
    without depending on how a solver resolves particles that start inside an obstacle.
    ``center``/``half`` are [3] or [E, 3] (m).
    """
    c = jnp.asarray(center, jnp.float32).reshape(-1, 1, 3)
    h = jnp.asarray(half, jnp.float32).reshape(-1, 1, 3) + margin
    inside = jnp.all(jnp.abs(state.particle_q - c) <= h, axis=-1)
    return state.replace(inv_mass=jnp.where(inside, 0.0, state.inv_mass))


def xpbd_coefficients(cfg: SimConfig) -> tuple[float, float, float]:
    """(stretch, shear, bend) compliance x density / substep dt^2: a constraint's compliance over
    the substep, in units of its particles' mass, is this times rest length^2 (stretch, shear) or
    spacing^4 (bend), because a particle's mass is density x cell area and the area cancels."""
    s = cfg.density / cfg.substep_dt ** 2
    return cfg.stretch_compliance * s, cfg.shear_compliance * s, cfg.bend_compliance * s
