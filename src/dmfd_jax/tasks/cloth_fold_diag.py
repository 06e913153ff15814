"""Cloth Fold Diagonal Pinned / Unpinned (reference ``ClothFoldRobot`` / ``ClothFoldRobotHard``,
reference_setup.md 3.3 and 5.3).

Object: a square cloth of ``resolution`` particles per side over 0.744 m (the reference's
120 x 120 at 0.00625 m), lying on a table (box half (0.8, 0.1, 0.8) at the origin, top y = 0.1),
resting on it at y = 0.1 + contact radius. The reference flattens every reset (and every RSI
state) to y = 0.1; here the bank holds one state settled on the table and RSI states are
restored as stored. Pinned: the pin box (half (0.1, 0.04, 0.1) at (0.25, 0.12, -0.25))
intersects the cloth near the (+x, -z) corner and the particles under it are pinned (inverse
mass 0, :func:`dmfd_jax.sim.pin_inside_box`). Unpinned: the same box moved to x = 3.25 (out of
the scene), nothing pinned. One picker starts at (-0.372, 0.165, 0) (the column-0 edge midpoint),
bounds x in [-1.022, 0.278], z in [-0.35, 0.35], y in [0.05, 0.45].

Two deviations from the reference, both for a cloth that does what cloth does:

* Contacts: the reference's picker bounds reach y = 0.05, 5 cm into the table, and its held
  particles meet no static box, so a policy could carry a particle into the table (to the floor),
  tear the edges around it and shoot particles out on release. Here the picker centre and a held
  particle are pushed out of the table and the pin box like any particle
  (:func:`dmfd_jax.sim.kernels.push_out_of_boxes`, through the face they entered by), so no
  particle is ever inside a box. The picker's sphere itself may still overlap the table: keeping
  it out by its 5 cm radius would stop the expert, which grasps from 4.3 cm above the particle.
* Reset: the reference's start height 0.15 puts the picker sphere (radius 0.05 + contact 0.005)
  1 cm into the cloth lying at 0.105, so a zero action moved 800 particles in the first step
  (p_hat 0.0023 for an idle agent). The picker starts at 0.165, clear of the cloth: the reset is
  at rest and a zero action leaves p_hat at exactly 0.

Reduced state (15): corners [0, nx (ny - 1), nx - 1, nx ny - 1] (12) and the picker (3).

Performance ("edges"): p = -(||E_left - E_top||_F + ||E_right - E_bottom||_F) x sqrt(n_ref / n)
with E_top = row 0, E_bottom = row -1, E_left = column 0, E_right = column -1 (n x 3 each).
A Frobenius norm over an edge of n particles grows like sqrt(n) times the RMS distance, so at a
coarser grid the same fold gives a smaller norm; the factor sqrt(n_ref / n) (n_ref = 120)
rescales it to the reference's 120-particle edges, so p (and the reward) keep the reference's
magnitude (p(s0) ~ -13.3 for the flat sheet) at any resolution. p_hat = (p - p0) / (0 - p0)
is a ratio, so the factor cancels in it: p_hat depends on the resolution only through the
discretisation of the edges (see tests/test_tasks.py, which checks it against a NumPy
implementation at two resolutions).

The fold target is the reflection about the diagonal through corners [0, 0] and [-1, -1]:
corner [-1, 0] (-x, +z) onto corner [0, -1] (+x, -z).

Expert (closed loop; improves on the reference's open-loop script): grasp a particle near the
(-x, +z) corner, from the outside of the cloth so that the picker trails the particle (the
picker's x <= 0.278 m bound would otherwise stop the corner ~9 cm short of its target), carry
it over a half circle about the diagonal (capped by the picker's height bound) onto its mirror
particle, hold, release, rise.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .. import sim
from ..sim import Model, SimState
from ..sim.defaults import DEFAULT_CLOTH_RESOLUTION, REFERENCE_CLOTH_RESOLUTION, cloth_config
from .base import Bank, Expert, Task, to_numpy
from .cloth_fold import FoldPlan, fold_expert, grid_corners, take
from .spec import Vec3, field, non_negative, positive


@dataclasses.dataclass(frozen=True, kw_only=True)
class DiagonalObject:
    resolution: int = field(
        "particles per side; 0: sim.defaults.DEFAULT_CLOTH_RESOLUTION (provisional 40)", 0,
        check=lambda v: v == 0 or 4 <= v <= 256, why="must be 0 or in 4..256")
    side: float = field("cloth side length (m) (reference 119 x 0.00625)", 0.74375, **positive)
    reference_resolution: int = field("particles per edge that p is scaled to (reference 120)",
                                      REFERENCE_CLOTH_RESOLUTION, **positive)
    table_center: Vec3 = field("table box centre (m)", (0.0, 0.0, 0.0))
    table_half: Vec3 = field("table box half extents (m)", (0.8, 0.1, 0.8))
    pin_center: Vec3 = field("pin box centre (m) (pinned 0.25, 0.12, -0.25; unpinned x = 3.25)")
    pin_half: Vec3 = field("pin box half extents (m)", (0.1, 0.04, 0.1))
    pinned: bool = field("pin the particles under the pin box")
    contact_radius: float = field("particle collision distance (m)", 0.005, **positive)
    stiffness: Vec3 = field("PBD stiffness (stretch, shear, bend)", sim.REFERENCE_STIFFNESS)
    settle_steps: int = field("simulator steps to settle the initial state on the table", 16, **positive)
    iterations: int = field("Jacobi passes per substep; 0: sim.defaults.cloth_config's choice", 0,
                            **non_negative)

    def validate(self):
        if any(h <= 0 for h in self.table_half + self.pin_half):
            return "table_half", "box half extents must be > 0"
        if not all(0.0 <= k <= 1.0 for k in self.stiffness):
            return "stiffness", f"each must be in [0, 1], got {self.stiffness}"
        return None


@dataclasses.dataclass(frozen=True)
class DiagonalPlan(FoldPlan):
    """The diagonal expert's knobs: which particle to grasp and from where.

    ``inset`` and ``col_inset`` count rows and columns of the default grid (DEFAULT_CLOTH_RESOLUTION) and are
    scaled to the grid in use (:func:`grasp_particle`), so the expert grasps the same point of the cloth at
    every resolution; ``drop_gap`` counts self radii of the default grid (:func:`default_grid_scale`), so it
    releases from the same height. The picker aims ``approach`` (picker - particle, m) off particle
    (row ny - 1 - inset, col 0): outside the -x edge and towards +z, so that the picker trails the particle it
    carries. The picker's bounds (x <= 0.278, z >= -0.35) are inside the cloth's far corner (0.372, -0.372),
    so a picker straight above the particle would leave it ~9 cm short of its mirror. Whichever
    particle is the nearest (and so grasped), the fold carries it onto its own mirror.
    """

    inset: int = 3
    col_inset: int = 0                        # the grasped particle's column
    approach: tuple = (-0.037, 0.043, 0.022)
    drop_gap: float = 1.0                     # end height over the mirror particle, x default grid's self radius
    crease: float = 0.0                       # end short of (< 0: past) the mirror particle, default-grid spacings
    speed: float = 0.035
    hover: float = 0.2


# Tuned at the 40 x 40 default (one deterministic episode each; experiments/experts.py measures).
# The grasp comes from straight above a particle 5 rows and 2 columns in from the corner, whose mirror lies
# inside the picker's bounds, after a flight at grasp height (hover 0.161 m: the sphere just clears the
# cloth): anywhere over the cloth at that height a particle is within reach, so a policy that imitates the
# expert to a centimetre still grasps when it raises the flag, and the flight in (pick off, at grasp height)
# never shares an observation with the lift after the grasp (which does not say whether a particle is held).
# The first expert grasped from outside the edge with half a millimetre of reach to spare; imitating
# policies missed that grasp. The height still has only ~6 mm to spare (the sphere rests on the cloth at
# 5.5 cm from the particles, the reach is 6.125 cm): a policy that drifted upward during the flight and raised
# the flag as it began the lift missed. ``press`` makes the grasp a descent with the flag up, so a policy that
# imitates it grasps on the way down from a few millimetres too high. It is the pinned plan's only: on the
# unpinned task it learned worse with it (experiments/results/learning_cpu_press_unpinned.json; the runs of
# the plans as they are here are in learning_cpu.json). DART noise on every move breaks the flight's separation from
# the lift: noisy flight states (flag down) came closer to the first held ones than a 32 x 32 image resolves, and an
# image policy let go a few steps after its grasp. ``zone`` labels every state that near the grasp point flag up
# (experiments/results/flag_alias_cpu.json against flag_alias_zone_cpu.json); the clean flight's last step before the
# grasp lies outside it, so the clean episode is unchanged (tests/test_tasks.py). The pinned plan keeps none: its
# pressing descent is flag up already, and a zone there is unmeasured.
UNPINNED_PLAN = DiagonalPlan(inset=5, col_inset=2, approach=(0.0, 0.055, 0.0), hover=0.161, tol=0.01,
                             grasp_tol=0.015, zone=0.03)
# the layer lands over the pin box: release higher
PINNED_PLAN = dataclasses.replace(UNPINNED_PLAN, drop_gap=3.0, press=0.012, zone=0.0)


def default_grid_scale(n: int) -> float:
    """The default grid's spacing over the spacing of a grid of ``n`` per side (the side is fixed): 1.0 at the
    default, 3.05 at 120 x 120. Lengths the plan counts in grid units are multiplied by it."""
    return (n - 1) / (DEFAULT_CLOTH_RESOLUTION - 1)


def grasp_particle(plan: DiagonalPlan, nx: int, ny: int) -> int:
    """Index of the particle ``plan.inset`` rows in from the far edge and ``plan.col_inset`` columns in from the
    -x edge, both counted on the default grid and scaled to this one (:func:`default_grid_scale`). Counted on
    the grid in use, the 120 x 120 expert aimed 3x nearer the corner, and that point's mirror lies outside the
    picker's bounds."""
    row = ny - 1 - round(plan.inset * default_grid_scale(ny))
    col = round(plan.col_inset * default_grid_scale(nx))
    return row * nx + col


@dataclasses.dataclass(frozen=True)
class ClothFoldDiagonal(Task):
    Object = DiagonalObject
    kind = "cloth_fold_diag"

    @property
    def resolution(self) -> int:
        return self.spec.object.resolution or DEFAULT_CLOTH_RESOLUTION

    @property
    def nx(self) -> int:
        return self.resolution

    @property
    def ny(self) -> int:
        return self.resolution

    @property
    def state_dim(self) -> int:
        return 12 + 3 * self.num_pickers

    @property
    def sim_config(self):
        return cloth_config(self.resolution, iterations=self.spec.object.iterations or None)

    @property
    def spacing(self) -> float:
        return sim.spacing_for(self.spec.object.side, self.resolution)

    @property
    def boxes(self):
        o = self.spec.object
        return [(o.table_center, o.table_half), (o.pin_center, o.pin_half)]

    def bank_key(self) -> dict:
        return {**super().bank_key(), "resolution": self.resolution}

    def model(self, e: int, low, high) -> Model:
        o, p = self.spec.object, self.spec.pickers
        s = self.spacing
        return sim.cloth_model(e, self.nx, self.ny, spacing_x=s, spacing_z=s, stiffness=o.stiffness,
                               contact_radius=o.contact_radius, boxes=self.boxes, picker_radius=p.radius,
                               pick_distance=p.pick_distance, picker_low=low, picker_high=high)

    # -- bank: one settled state (the reference has one variation), replicated by indexing ------
    def generate_bank(self, size: int, seed: int, backend: str = "warp") -> Bank:
        del seed  # deterministic: one variation
        o = self.spec.object
        s = self.spacing
        top = o.table_center[1] + o.table_half[1]
        q = sim.flat_grid_positions(self.nx, self.ny, s, s, height=top + o.contact_radius)
        idle = np.array([[[0.0, 3.0, 0.0]]], np.float32)
        far = np.full((1, 3), 5.0, np.float32)
        state = sim.make_state(q, idle)
        if o.pinned:
            # margin = contact radius: FleX traps what lies within the box's collision distance
            state = sim.pin_inside_box(state, o.pin_center, o.pin_half, margin=o.contact_radius)
        settle = dataclasses.replace(self.sim_config, steps_per_action=o.settle_steps)
        state = sim.step_jit(self.model(1, -far, far), state, sim.Control(jnp.zeros((1, 1, 4))), settle, backend)
        qn = np.asarray(state.particle_q)
        center = qn[:, grid_corners(self.nx, self.ny)[:2]].mean(axis=1)
        pickers, low, high = self.picker_layout(center)
        one = Bank(sim=sim.make_state(qn, pickers, inv_mass=state.inv_mass), model=self.model(1, low, high))
        rep = np.zeros(size, np.int32)
        return to_numpy(jax.tree.map(lambda x: x[rep], one))

    # -- observation, performance, scene ----------------------------------------------------
    def reduced_state(self, s: SimState) -> jnp.ndarray:
        e = s.particle_q.shape[0]
        corners = s.particle_q[:, grid_corners(self.nx, self.ny)]
        return jnp.concatenate([corners.reshape(e, -1), s.picker_q.reshape(e, -1)], -1)

    def performance(self, s: SimState, q0) -> jnp.ndarray:
        e = s.particle_q.shape[0]
        g = s.particle_q.reshape(e, self.ny, self.nx, 3)
        top, bottom, left, right = g[:, 0], g[:, -1], g[:, :, 0], g[:, :, -1]
        fro = lambda d: jnp.sqrt(jnp.sum(d * d, axis=(-2, -1)))
        scale = math.sqrt(self.spec.object.reference_resolution / self.nx)
        return -scale * (fro(left - top) + fro(right - bottom))

    def scene(self, s: SimState, model: Model):
        from .. import render

        return render.make_scene(s.particle_q, self.nx, self.ny, picker_q=s.picker_q,
                                 boxes=(model.box_center, model.box_half),
                                 picker_radius=self.spec.pickers.radius)

    # -- expert -------------------------------------------------------------------------------
    def expert(self, env, plan: DiagonalPlan | None = None) -> Expert:
        if plan is None:
            plan = PINNED_PLAN if self.spec.object.pinned else UNPINNED_PLAN
        nx, ny = self.nx, self.ny
        g = jnp.asarray([grasp_particle(plan, nx, ny)])   # the particle the approach aims at
        approach = jnp.asarray(plan.approach, jnp.float32)

        def grasp_fn(env_state):
            return env_state.sim.particle_q[:, g] + approach

        def target_fn(env_state):
            # read at the grasp: the particle actually held (the nearest to the picker), its
            # mirror (row, col) -> (col, row) about the diagonal, and the picker - particle offset
            q = env_state.sim.particle_q
            held = env_state.sim.held
            held = jnp.where(held >= 0, held, g[None])
            mirror = (held % nx) * nx + held // nx
            qg, qm = take(q, held), take(q, mirror)
            offset = env_state.sim.picker_q - qg
            # counted on the default grid (the 120 grid's radius is a third of it: it released from a third as high)
            gap = plan.drop_gap * default_grid_scale(nx) * env_state.model.self_radius[:, None, None]
            # short of the mirror particle by the cloth the crease takes up (see ClothFold.expert), or past it
            # (crease < 0); counted in default-grid spacings like inset and drop_gap, the same length at every grid
            span = (qm - qg).at[..., 1].set(0.0)
            unit = span / jnp.maximum(jnp.linalg.norm(span, axis=-1, keepdims=True), 1e-6)
            back = plan.crease * default_grid_scale(nx) * env_state.model.rest[:, None, 0:1] * unit
            return qm - back + offset + jnp.asarray([0.0, 1.0, 0.0]) * gap

        return fold_expert(env, grasp_fn, target_fn, plan)
