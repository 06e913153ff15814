"""Run a trained image policy on camera frames and send its commands to a robot (or print them).

    python experiments/run_real.py --run-dir runs/cloth_fold_diag_image_bc_seed0 \
        --frames photos/ --sink stdout --log-dir real_log/          # dry run on a folder of images
    python experiments/run_real.py --run-dir ... --camera 0 --workspace ws.json \
        --calibration calib.json --sink my_arm:send                  # a camera (OpenCV) and your arm

Each frame goes through :func:`dmfd_jax.real.preprocess` (painted with the task's simulated
palette, the simulated picker drawn where the robot's gripper was sent), the policy's
deterministic action is mapped to an end-effector target and gripper state by the
:class:`dmfd_jax.real.Workspace`, and the command goes to the sink: ``stdout`` (the dry-run
printer), ``jsonl:<path>``, or ``module:function`` (called as ``function(step, command)``).
With ``--log-dir`` every frame (``frames/``), preprocessed input (``inputs/``) and command
(``log.jsonl``) is written; ``--frames <log-dir>/frames`` replays the run, command for command.
The gripper is tracked open loop: each step starts where the previous command sent it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import numpy as np


@dataclasses.dataclass(frozen=True)
class RunRealArgs:
    """Run a trained image policy on frames from a folder or a camera."""

    run_dir: str
    """Training run folder (holds checkpoints/); an image policy."""
    frames: str | None = None
    """Folder of images, replayed in name order (a log's frames/ folder replays that run)."""
    camera: int | None = None
    """OpenCV camera index instead of --frames (needs the 'real' extra)."""
    workspace: str | None = None
    """Workspace JSON (dmfd_jax.real.Workspace fields); None: the simulator frame turned z-up, scale 1,
    bounds = the task's picker bounds (a dry run in simulator metres)."""
    calibration: str | None = None
    """Calibration JSON (dmfd_jax.real.Calibration fields); None: centre crop, with the task camera's
    table outline as the workspace region (right for frames rendered from the simulator camera)."""
    sink: str = "stdout"
    """'stdout', 'jsonl:<path>' or 'module:function'."""
    log_dir: str | None = None
    """Write frames/, inputs/ and log.jsonl here so the run can be replayed."""
    steps: int | None = None
    """Stop after this many frames (None: the task's horizon)."""
    seed_index: int = 0
    """Which trained seed's policy to run."""
    step: int | None = None
    """Checkpoint (env step); None: the latest."""


def default_workspace(low, high, reach: float):
    from dmfd_jax.real import workspace_from_yaw

    ws = workspace_from_yaw(1.0, 0.0, (0.0, 0.0, 0.0), (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), reach)
    corners = ws.to_robot(np.stack([low, high]))
    return dataclasses.replace(ws, low=tuple(corners.min(0)), high=tuple(corners.max(0)))


def main(args: RunRealArgs) -> list[dict]:
    import imageio.v3 as iio
    import jax

    from dmfd_jax.env import Observation
    from dmfd_jax.real import Calibration, Workspace, command, preprocess, table_region, task_palette
    from dmfd_jax.real.commands import make_sink
    from dmfd_jax.real.frames import camera_frames, folder_frames
    from dmfd_jax.real.policy import load_policy

    try:
        if (args.frames is None) == (args.camera is None):
            raise ValueError("give exactly one of --frames and --camera")
        lp = load_policy(args.run_dir, num_envs=1, step=args.step)
        if not 0 <= args.seed_index < lp.num_seeds:
            raise ValueError(f"seed_index must be in [0, {lp.num_seeds}), got {args.seed_index}")
        env, task = lp.env, lp.env.task
        state, _ = env.reset(jax.random.PRNGKey(0), lp.params)
        low, high = np.asarray(state.model.picker_low[0]), np.asarray(state.model.picker_high[0])
        cfg = task.sim_config
        reach = cfg.steps_per_action * cfg.picker_speed
        ws = Workspace.load(args.workspace) if args.workspace else default_workspace(low, high, reach)
        calib = None
        if args.calibration:
            with open(args.calibration) as f:
                calib = Calibration.from_dict(json.load(f))
        source = folder_frames(args.frames) if args.frames else camera_frames(args.camera)
        sink = make_sink(args.sink)
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None

    params_i = lp.seed_params(args.seed_index)
    act = jax.jit(lambda obs: lp.agent.act(params_i, obs))
    zeros = np.zeros((1, env.state_dim), np.float32)
    picker = np.asarray(state.sim.picker_q[0], np.float64)
    steps = env.horizon if args.steps is None else args.steps
    if args.log_dir:
        for sub in ("frames", "inputs"):
            os.makedirs(os.path.join(args.log_dir, sub), exist_ok=True)
        log = open(os.path.join(args.log_dir, "log.jsonl"), "w")
    print(f"start: move the gripper (open) to {np.round(ws.to_robot(picker), 4).tolist()} (robot frame, m)")
    records = []
    for t, frame in enumerate(source):
        if t >= steps:
            break
        if calib is None:
            calib = Calibration(size=env.spec.image_size, supersample=env.spec.camera.supersample,
                                region=table_region(task, frame.shape[0], frame.shape[1]))
        sim_now = state.sim.replace(picker_q=jax.numpy.asarray(picker[None], jax.numpy.float32))
        palette = task_palette(env, sim_now, state.model).take(0)
        try:
            x = preprocess(frame, calib, palette)
        except ValueError as err:
            print(f"error: frame {t}: {err}", file=sys.stderr)
            raise SystemExit(2) from None
        a = np.asarray(act(Observation(state=zeros, image=x[None])))[0]
        cmd = command(ws, picker, a, low, high)
        sink(t, cmd)
        rec = {"step": t, "action": a.tolist(), "picker_sim_before": picker.tolist(), **cmd.to_dict()}
        records.append(rec)
        if args.log_dir:
            iio.imwrite(os.path.join(args.log_dir, "frames", f"{t:05d}.png"), np.asarray(frame, np.uint8))
            iio.imwrite(os.path.join(args.log_dir, "inputs", f"{t:05d}.png"), x)
            log.write(json.dumps(rec) + "\n")
            log.flush()
        picker = cmd.picker
    if args.log_dir:
        log.close()
        with open(os.path.join(args.log_dir, "run.json"), "w") as f:
            json.dump({"command": " ".join(sys.argv), "run_dir": args.run_dir, "checkpoint_step": lp.step,
                       "seed_index": args.seed_index, "calibration": calib.to_dict() if calib else None,
                       "workspace": ws.to_dict(), "steps": len(records)}, f, indent=2)
    if hasattr(sink, "close"):
        sink.close()
    return records


if __name__ == "__main__":
    import tyro

    main(tyro.cli(RunRealArgs))
