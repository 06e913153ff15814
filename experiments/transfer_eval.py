"""Predict the sim-to-real gap in simulation: a trained image policy's p_hat(H) on clean simulator
images, on domain-randomised synthetic photographs passed through ``dmfd_jax.real.preprocess``,
and on the paper's rotated starts (cloth turned -20 .. +25 deg about its centre; diagonal tasks).

    python experiments/transfer_eval.py --run-dir runs/cloth_fold_diag_image_bc_seed0      # 3 seeds x 20 episodes
    python experiments/transfer_eval.py --run-dir ... --episodes 4 --eval-seeds 100 \
        --photo-height 192 --photo-width 256                                               # a small CPU run

Conditions (each: every trained seed x every eval seed x ``episodes`` episodes):

* ``clean``: the simulator's own observations (as experiments/eval.py).
* ``randomised``: each step, every env's state is rendered as a photograph (``real.photo``: per
  episode a random cloth / table / floor colour, light, table texture, cloth weave, gradient,
  vignette, white balance, sensor noise, and a camera jittered by ``--jitter-cm`` / ``--jitter-deg``
  from the calibrated pose), preprocessed with the nominal camera's calibration (centre crop,
  table outline) and the task's palette (simulated picker drawn in), and given to the policy.
* ``rotated``: clean images, start cloth turned by an angle drawn uniformly in
  [``--rot-min``, ``--rot-max``] deg (the paper's real-robot starts).
* ``rotated_randomised``: both (the paper's real-robot experiment in simulation).

The transfer estimate is ``clean - randomised`` (the paper measured 0.913 -> 0.856 on its robot).
The randomised conditions also record a policy-free observation gap: how far each preprocessed
photograph is from the simulator's clean image of the same state.
Results: experiments/results/transfer_<device>.json (commit, command, settings, per-episode p_hat).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

CONDITIONS = ("clean", "randomised", "rotated", "rotated_randomised")


@dataclasses.dataclass(frozen=True)
class TransferArgs:
    """Domain-randomised and rotated-start evaluation of a trained image policy."""

    run_dir: str
    """Training run folder (holds checkpoints/); an image policy."""
    episodes: int = 20
    """Episodes per eval seed (run as parallel envs)."""
    eval_seeds: tuple[int, ...] = (100, 201, 302)
    """Eval seeds: each draws its own resets, looks and rotations."""
    conditions: tuple[str, ...] = CONDITIONS
    """Which of clean, randomised, rotated, rotated_randomised to run."""
    rot_min: float = -20.0
    """Rotated starts: lowest angle (deg)."""
    rot_max: float = 25.0
    """Rotated starts: highest angle (deg)."""
    photo_height: int = 480
    """Synthetic photograph height (px); the CPU may need less."""
    photo_width: int = 640
    """Synthetic photograph width (px)."""
    jitter_cm: float = 1.0
    """Camera position jitter (std, cm) of the photographs against the calibrated camera."""
    jitter_deg: float = 0.5
    """Camera angle jitter (std, deg)."""
    horizon: int | None = None
    """Episode horizon (None: the run's)."""
    step: int | None = None
    """Checkpoint (env step); None: the latest."""
    out: str | None = None
    """Output JSON (None: experiments/results/transfer_<device>.json)."""
    note: str = ""
    """Free text stored with the results (e.g. what the checkpoint is)."""


def rotate_start(env, state, angles_deg):
    """The env state with each env's cloth turned about its centre (vertical axis) by angles [E]
    (deg); q0 and p0 follow, so p_hat stays relative to the rotated start."""
    import jax.numpy as jnp

    q = state.sim.particle_q
    c = q.mean(axis=1, keepdims=True)
    a = jnp.radians(jnp.asarray(angles_deg, jnp.float32))[:, None]
    d = q - c
    x = jnp.cos(a) * d[..., 0] + jnp.sin(a) * d[..., 2]
    z = -jnp.sin(a) * d[..., 0] + jnp.cos(a) * d[..., 2]
    qr = jnp.stack([x, d[..., 1], z], -1) + c
    sim = state.sim.replace(particle_q=qr)
    return state.replace(sim=sim, q0=qr, p0=env.task.performance(sim, qr))


def jittered_camera(camera, rng, e: int, cm: float, deg: float):
    from dmfd_jax import render

    pos = np.asarray(camera.position, np.float64)[None] + rng.normal(0, cm / 100.0, (e, 3))
    ang = np.asarray(camera.angle, np.float64)[None] + rng.normal(0, math.radians(deg), (e, 3))
    return render.make_camera(pos.astype(np.float32), ang.astype(np.float32), float(camera.fov_y))


def photo_observation(env, state, styles, camera, calib, h: int, w: int) -> np.ndarray:
    """uint8 [E, S, S, 3]: each env's state photographed in its own style, then preprocessed."""
    from dmfd_jax.real import photo, preprocess, task_palette

    layers = photo.render_layers(env.task.scene(state.sim, state.model), camera, h, w)
    palette = task_palette(env, state.sim, state.model)

    def one(i):
        return preprocess(photo.compose(layers.labels[i], layers.normals[i], styles[i]), calib, palette.take(i))

    # NumPy releases the GIL in its array loops: threads spread the per-env photographs over the cores
    with ThreadPoolExecutor(max_workers=min(len(styles), os.cpu_count() or 1)) as pool:
        return np.stack(list(pool.map(one, range(len(styles)))))


def run_condition(lp, seed_params, eval_seed: int, condition: str, args: TransferArgs) -> tuple[np.ndarray, dict]:
    """(p_hat(H) [episodes], observation gap) of one trained seed under one condition and eval seed.
    The observation gap (randomised conditions; policy-free) compares, every step, the policy's
    preprocessed photograph with the simulator's clean image of the same state: mean absolute
    difference (0..255) and the fraction of pixels off by more than 32 in some channel."""
    import jax
    import jax.numpy as jnp

    from dmfd_jax.env import Observation
    from dmfd_jax.real import Calibration, photo, table_region

    env, params, task = lp.env, lp.params, lp.env.task
    e = env.num_envs
    rng = np.random.default_rng(eval_seed)
    key = jax.random.PRNGKey(eval_seed)
    k0, key = jax.random.split(key)
    state, ts = env.reset(k0, params)
    if condition.startswith("rotated"):
        state = rotate_start(env, state, rng.uniform(args.rot_min, args.rot_max, e))
        ts = ts.replace(obs=env.observe(state.sim, state.model))
    randomise = condition.endswith("randomised")
    if randomise:
        h, w = args.photo_height, args.photo_width
        styles = [photo.sample_photo_style(rng) for _ in range(e)]
        cam = jittered_camera(task.camera(), rng, e, args.jitter_cm, args.jitter_deg)
        calib = Calibration(size=env.spec.image_size, supersample=env.spec.camera.supersample,
                            region=table_region(task, h, w))
    act = jax.jit(lambda obs: jnp.clip(lp.agent.act(seed_params, obs), -1.0, 1.0))
    mad, off = [], []
    for k in jax.random.split(key, env.horizon):
        obs = ts.obs
        if randomise:
            x = photo_observation(env, state, styles, cam, calib, h, w)
            diff = np.abs(x.astype(np.int32) - np.asarray(obs.image, np.int32))
            mad.append(float(diff.mean()))
            off.append(float((diff.max(-1) > 32).mean()))
            obs = Observation(state=obs.state, image=jnp.asarray(x))
        state, ts = env.step(k, state, act(obs), params)
    gap = {"mean_abs_diff": float(np.mean(mad)), "frac_pixels_off": float(np.mean(off))} if mad else {}
    return np.asarray(ts.info["normalized_performance"], np.float64), gap


def stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64).ravel()
    return {"mean": float(x.mean()), "std": float(x.std()), "median": float(np.median(x)),
            "q25": float(np.quantile(x, 0.25)), "q75": float(np.quantile(x, 0.75)), "n": int(x.size)}


def main(args: TransferArgs) -> dict:
    import jax

    from dmfd_jax.real.policy import load_policy

    try:
        bad = [c for c in args.conditions if c not in CONDITIONS]
        if bad or not args.conditions:
            raise ValueError(f"conditions must be among {CONDITIONS}, got {args.conditions}")
        if args.episodes <= 0 or not args.eval_seeds:
            raise ValueError("episodes must be > 0 and eval_seeds non-empty")
        if not args.rot_min <= args.rot_max:
            raise ValueError(f"rot_min must be <= rot_max, got {args.rot_min}, {args.rot_max}")
        lp = load_policy(args.run_dir, num_envs=args.episodes, step=args.step, horizon=args.horizon)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    diagonal = lp.env.task.kind == "cloth_fold_diag"
    conditions = [c for c in args.conditions if diagonal or not c.startswith("rotated")]
    results: dict = {}
    for cond in conditions:
        t0 = time.time()
        runs = [[run_condition(lp, lp.seed_params(i), s, cond, args) for s in args.eval_seeds]
                for i in range(lp.num_seeds)]
        phat = np.asarray([[r[0] for r in row] for row in runs])  # [train_seeds, eval_seeds, episodes]
        results[cond] = {"pooled": stats(phat), "p_hat": phat.tolist(), "seconds": round(time.time() - t0, 1)}
        gaps = [r[1] for row in runs for r in row if r[1]]
        if gaps:
            results[cond]["observation_gap"] = {k: float(np.mean([g[k] for g in gaps])) for k in gaps[0]}
        print(f"{cond:>20}: p_hat {results[cond]['pooled']['mean']:.3f} +- {results[cond]['pooled']['std']:.3f} "
              f"({phat.size} episodes, {results[cond]['seconds']} s)", flush=True)
    gap = None
    if "clean" in results and "randomised" in results:
        c, r = results["clean"]["pooled"]["mean"], results["randomised"]["pooled"]["mean"]
        gap = {"absolute": c - r, "relative": (c - r) / c if abs(c) > 1e-9 else None}
    device = jax.default_backend()
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    out = {"commit": commit, "command": " ".join(["python"] + sys.argv), "device": device,
           "run_dir": args.run_dir, "env": lp.config.env, "algo": lp.config.algo,
           "checkpoint_step": lp.step, "trained_seeds": lp.num_seeds, "settings": dataclasses.asdict(args),
           "conditions": results, "transfer_gap_clean_minus_randomised": gap, "note": args.note}
    path = args.out or os.path.join("experiments", "results", f"transfer_{device}.json")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=2)
    print(f"results: {path}")
    return out


if __name__ == "__main__":
    import tyro

    main(tyro.cli(TransferArgs))
