"""The inverse of the action space: simulator picker actions -> robot end-effector targets.

The simulator's action per picker is ``[dx, dy, dz, pick]`` in [-1, 1]: each of the env step's
``steps_per_action`` simulator steps moves the picker by ``picker_speed x (dx, dy, dz)`` metres,
clipped per step to the picker's box bounds, and the picker grasps while ``pick > 0``
(:mod:`dmfd_jax.sim`, ``TaskEnv.step``). A constant per-axis step clipped to a box each step ends
where the clipped sum ends, so one env step moves a picker from p to
``clip(p + reach a[:3], low, high)`` with ``reach = steps_per_action x picker_speed`` (0.08 m).

A :class:`Workspace` maps simulator coordinates (m; y up) to the robot's base frame by a
calibrated similarity ``x_robot = scale R x_sim + offset`` (R a proper rotation), and enforces the
robot's end-effector box ``low..high`` (robot frame): a target outside is clipped onto it and the
tracked simulator picker follows the clipped target, so the picker the policy believes in is where
the robot was sent. The gripper closes while the pick flag is > 0. :func:`fit_workspace`
calibrates the transform from measured point pairs (Umeyama's least-squares similarity).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

# simulator (x right, y up, z towards the camera) -> a z-up robot base frame: (x, -z, y)
SIM_TO_Z_UP = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))


def _vec(name: str, v, shape=(3,)) -> np.ndarray:
    a = np.asarray(v, np.float64)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite array of shape {shape}, got {np.shape(v)}")
    return a


@dataclasses.dataclass(frozen=True)
class Workspace:
    """scale:      robot metres per simulator metre (> 0)
    rotation:   3 x 3 rows, simulator -> robot axes (a proper rotation)
    offset:     robot-frame position (m) of the simulator origin
    low, high:  robot-frame end-effector bounds (m), low < high
    reach:      simulator metres per env step at |action| = 1 (steps_per_action x picker_speed)
    """

    scale: float
    rotation: tuple
    offset: tuple
    low: tuple
    high: tuple
    reach: float = 0.08

    def __post_init__(self):
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"Workspace.scale must be finite and > 0, got {self.scale}")
        r = _vec("Workspace.rotation", self.rotation, (3, 3))
        if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
            raise ValueError("Workspace.rotation must be a proper rotation (orthonormal, det +1)")
        _vec("Workspace.offset", self.offset)
        lo, hi = _vec("Workspace.low", self.low), _vec("Workspace.high", self.high)
        if not np.all(lo < hi):
            raise ValueError(f"Workspace.low must be < high on every axis, got {self.low} and {self.high}")
        if not (math.isfinite(self.reach) and self.reach > 0):
            raise ValueError(f"Workspace.reach must be finite and > 0, got {self.reach}")

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.rotation, np.float64)

    def to_robot(self, p_sim) -> np.ndarray:
        """Robot-frame points [..., 3] of simulator points [..., 3] (no bounds applied)."""
        return self.scale * np.asarray(p_sim, np.float64) @ self.matrix.T + np.asarray(self.offset)

    def to_sim(self, p_robot) -> np.ndarray:
        """Simulator points [..., 3] of robot-frame points [..., 3]."""
        return (np.asarray(p_robot, np.float64) - np.asarray(self.offset)) @ self.matrix / self.scale

    def clip(self, p_robot) -> np.ndarray:
        return np.clip(p_robot, np.asarray(self.low), np.asarray(self.high))

    def to_dict(self) -> dict:
        return {k: (np.asarray(v).tolist() if isinstance(v, (tuple, np.ndarray)) else v)
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> Workspace:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"workspace: unknown fields {sorted(unknown)}")
        t = lambda v: tuple(tuple(r) for r in v) if np.ndim(v) == 2 else tuple(v)
        return cls(**{k: (t(v) if isinstance(v, (list, tuple)) else float(v)) for k, v in d.items()})

    @classmethod
    def load(cls, path: str) -> Workspace:
        with open(path) as f:
            return cls.from_dict(json.load(f))


def workspace_from_yaw(scale: float, yaw_deg: float, offset, low, high, reach: float = 0.08) -> Workspace:
    """A z-up robot frame turned by ``yaw_deg`` about its z axis from the simulator's axes."""
    a = math.radians(yaw_deg)
    rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    r = rz @ np.asarray(SIM_TO_Z_UP)
    return Workspace(float(scale), tuple(map(tuple, r)), tuple(map(float, offset)), tuple(map(float, low)),
                     tuple(map(float, high)), float(reach))


def fit_workspace(sim_points, robot_points, low, high, reach: float = 0.08) -> tuple[Workspace, float]:
    """(workspace, RMS residual in robot metres) of the least-squares similarity that maps
    simulator points [N, 3] onto measured robot points [N, 3] (N >= 3, not collinear; Umeyama 1991)."""
    x = np.asarray(sim_points, np.float64)
    y = np.asarray(robot_points, np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape or len(x) < 3:
        raise ValueError(f"sim_points and robot_points must be matching [N >= 3, 3], got {x.shape}, {y.shape}")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    var = (xc * xc).sum() / len(x)
    cov = yc.T @ xc / len(x)
    u, d, vt = np.linalg.svd(cov)
    if d[1] < 1e-9 * max(d[0], 1e-300):
        raise ValueError("calibration points are collinear: the rotation is undetermined")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1.0
    r = u @ s @ vt
    scale = float(np.trace(np.diag(d) @ s) / var)
    t = my - scale * r @ mx
    ws = Workspace(scale, tuple(map(tuple, r)), tuple(t), tuple(map(float, low)), tuple(map(float, high)),
                   float(reach))
    rms = float(np.sqrt(((ws.to_robot(x) - y) ** 2).sum(1).mean()))
    return ws, rms


@dataclasses.dataclass(frozen=True, eq=False)
class Command:
    """One env step's robot command, per picker.

    target:  [P, 3] robot-frame end-effector targets (m), inside the workspace bounds
    gripper: [P] bool, True = closed (the pick flag was > 0)
    picker:  [P, 3] the simulator picker after the step (tracks the clipped target)
    clipped: [P] bool, the target was moved onto the robot's bounds
    """

    target: np.ndarray
    gripper: np.ndarray
    picker: np.ndarray
    clipped: np.ndarray

    def to_dict(self) -> dict:
        return {"target": self.target.tolist(), "gripper": ["close" if g else "open" for g in self.gripper],
                "picker_sim": self.picker.tolist(), "clipped": self.clipped.tolist()}


def command(ws: Workspace, picker_sim, action, sim_low=None, sim_high=None) -> Command:
    """The robot command of one policy action [4 P] (or [P, 4]) from simulator pickers [P, 3]:
    sim target ``clip(p + reach clip(a, -1, 1), sim_low, sim_high)`` (the simulator's own picker
    bounds, [3] or [P, 3]; None: none), mapped to the robot, clipped to its bounds."""
    p = np.asarray(picker_sim, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"picker_sim must be finite [P, 3], got shape {p.shape}")
    a = np.asarray(action, np.float64)
    if a.size != 4 * len(p):
        raise ValueError(f"action must have 4 x {len(p)} values (dx, dy, dz, pick per picker), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("action has NaN or infinite values")
    a = np.clip(a.reshape(len(p), 4), -1.0, 1.0)
    target = p + ws.reach * a[:, :3]
    if sim_low is not None or sim_high is not None:
        target = np.clip(target, -np.inf if sim_low is None else np.asarray(sim_low, np.float64),
                         np.inf if sim_high is None else np.asarray(sim_high, np.float64))
    robot = ws.to_robot(target)
    inside = ws.clip(robot)
    clipped = np.any(np.abs(inside - robot) > 0, axis=1)
    picker = np.where(clipped[:, None], ws.to_sim(inside), target)
    return Command(target=inside, gripper=a[:, 3] > 0, picker=picker, clipped=clipped)


def action_for(ws: Workspace, picker_sim, target_robot, gripper) -> np.ndarray:
    """The action [4 P] that commands robot targets [P, 3] from simulator pickers [P, 3] (the
    inverse of :func:`command` for targets within one step's reach); gripper [P] bool."""
    p = np.asarray(picker_sim, np.float64)
    d = (ws.to_sim(target_robot) - p) / ws.reach
    flag = np.where(np.asarray(gripper, bool), 1.0, -1.0)
    return np.concatenate([d, flag[:, None]], 1).reshape(-1)


def format_command(cmd: Command, step: int) -> str:
    """A dry-run line per picker: the commanded pose and gripper state."""
    lines = []
    for i, (t, g, c) in enumerate(zip(cmd.target, cmd.gripper, cmd.clipped, strict=True)):
        lines.append(f"step {step:4d} picker {i}: x={t[0]:+.4f} y={t[1]:+.4f} z={t[2]:+.4f} m  "
                     f"gripper {'close' if g else 'open '}{'  (clipped to bounds)' if c else ''}")
    return "\n".join(lines)


__all__ = ["Workspace", "Command", "command", "action_for", "format_command", "fit_workspace",
           "workspace_from_yaw", "SIM_TO_Z_UP"]
