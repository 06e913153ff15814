"""One episode of a trained policy as video frames (uint8 [T + 1, H, W, 3], env 0 of the batch),
for GIFs of sweep results. The probe renders itself (``env.render(state, params, size)``); the
simulator tasks are ray-cast from their camera at ``size`` (larger than the 32 px observation).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np


def frame_fn(env, params, size: int):
    """``state -> uint8 [H, W, 3]`` of env 0, for the probe and for the simulator tasks."""
    if hasattr(env, "task"):  # a TaskEnv: render the scene from the task's camera, bigger
        from . import render

        def frame(state):
            scene = env.task.scene(state.sim, state.model)
            return render.render(scene, env.task.camera(), size, size, 2)[0]

        return frame
    return lambda state: env.render(state, params, size)[0]


def episode_frames_fn(env, params, act, size: int = 128):
    """Jitted ``(key, actor) -> frames`` (uint8 [T + 1, H, W, 3], the first frame the reset) of one episode under
    ``act(actor, obs) -> action [E, A]``. The actor is an argument, not a constant of the program, so one compile
    films every seed of a run. The env is rebuilt with one env (only env 0 is filmed: rendering the others would
    be wasted)."""
    if dataclasses.is_dataclass(env) and getattr(env, "num_envs", 1) != 1:
        env = dataclasses.replace(env, num_envs=1)
    frame = frame_fn(env, params, size)

    @jax.jit
    def run(key, actor):
        state, ts = env.reset(key, params)

        def body(carry, k):
            state, ts = carry
            state, ts = env.step(k, state, jnp.clip(act(actor, ts.obs), -1.0, 1.0), params)
            return (state, ts), frame(state)

        _, frames = jax.lax.scan(body, (state, ts), jax.random.split(key, env.horizon))
        return jnp.concatenate([frame(state)[None], frames], axis=0)

    return run


def policy_frames(env, params, act, key, size: int = 128) -> np.ndarray:
    """Frames of one episode under ``act(obs) -> action [E, A]`` (:func:`episode_frames_fn`)."""
    return np.asarray(episode_frames_fn(env, params, lambda _, obs: act(obs), size)(key, None))


VIDEO_SIZE = 256
"""Pixels per side of policy videos: a size a person can watch (the observation is 32 px)."""


def write_episode_gif(env, params, act, path: str, key=None, size: int = VIDEO_SIZE, fps: float = 12.5) -> str:
    """GIF of one episode of env 0 under ``act(obs) -> action``, rendered from the task camera at ``size``."""
    from .render.video import write_gif

    frames = policy_frames(env, params, act, jax.random.PRNGKey(0) if key is None else key, size)
    return write_gif(frames, path, fps=fps)


def seed_gif_name(seed_index: int) -> str:
    """``final_policy.gif`` for seed 0 (the name a one-seed run has always written), ``final_policy_seed{k}.gif``
    for the others."""
    return "final_policy.gif" if seed_index == 0 else f"final_policy_seed{seed_index}.gif"


def write_seed_gifs(env, params, act, actors, run_dir: str, size: int = VIDEO_SIZE, fps: float = 12.5) -> list:
    """One GIF per trained seed (``actors``: actor parameters with a leading seed axis; ``act(actor, obs)``), each
    one deterministic episode from the same start (reset key 0), in ``run_dir`` under :func:`seed_gif_name`: where
    the seeds end apart (one folds, another misses its grasp) the videos show how. The paths written, None for
    a video that could not be (the reason printed: a video is a by-product of a run, and a missing renderer or
    writer must not lose the run's results)."""
    from .render.video import write_gif

    n = jax.tree.leaves(actors)[0].shape[0]
    try:
        run = episode_frames_fn(env, params, act, size)
    except Exception as err:  # noqa: BLE001
        print(f"gif: skipped ({type(err).__name__}: {err})")
        return [None] * n
    out = []
    for k in range(n):
        path = os.path.join(run_dir, seed_gif_name(k))
        try:
            frames = np.asarray(run(jax.random.PRNGKey(0), jax.tree.map(lambda x, k=k: x[k], actors)))
            out.append(write_gif(frames, path, fps=fps))
            print(f"gif: {out[-1]}")
        except Exception as err:  # noqa: BLE001
            print(f"gif: skipped ({type(err).__name__}: {err})")
            out.append(None)
    return out


def write_policy_gif(policy, path: str, seed_index: int = 0, key=None, size: int = 128, fps: float = 12.5) -> str:
    """GIF of seed ``seed_index``'s deterministic policy from a :class:`dmfd_jax.sweeps.sweep.Policy`."""
    actor = jax.tree.map(lambda x: x[seed_index], policy.actor_params)
    return write_episode_gif(policy.env, policy.params, lambda obs: policy.agent.act(actor, obs), path, key, size, fps)
