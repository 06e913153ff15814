"""One episode of a trained policy as video frames (uint8 [T + 1, H, W, 3], env 0 of the batch),
for GIFs of sweep results. The probe renders itself (``env.render(state, params, size)``); the
simulator tasks are ray-cast from their camera at ``size`` (larger than the 32 px observation).
"""

from __future__ import annotations

import dataclasses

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


def policy_frames(env, params, act, key, size: int = 128) -> np.ndarray:
    """Frames of one episode (the first frame is the reset) under ``act(obs) -> action [E, A]``.
    The env is rebuilt with one env (only env 0 is filmed: rendering the others would be wasted)."""
    if dataclasses.is_dataclass(env) and getattr(env, "num_envs", 1) != 1:
        env = dataclasses.replace(env, num_envs=1)
    frame = frame_fn(env, params, size)

    @jax.jit
    def run(key):
        state, ts = env.reset(key, params)

        def body(carry, k):
            state, ts = carry
            state, ts = env.step(k, state, jnp.clip(act(ts.obs), -1.0, 1.0), params)
            return (state, ts), frame(state)

        _, frames = jax.lax.scan(body, (state, ts), jax.random.split(key, env.horizon))
        return jnp.concatenate([frame(state)[None], frames], axis=0)

    return np.asarray(run(key))


VIDEO_SIZE = 256
"""Pixels per side of policy videos: a size a person can watch (the observation is 32 px)."""


def write_episode_gif(env, params, act, path: str, key=None, size: int = VIDEO_SIZE, fps: float = 12.5) -> str:
    """GIF of one episode of env 0 under ``act(obs) -> action``, rendered from the task camera at ``size``."""
    from .render.video import write_gif

    frames = policy_frames(env, params, act, jax.random.PRNGKey(0) if key is None else key, size)
    return write_gif(frames, path, fps=fps)


def try_write_episode_gif(env, params, act, path: str, size: int = VIDEO_SIZE) -> str | None:
    """:func:`write_episode_gif`, or None with the reason printed when it cannot be written (a video is a
    by-product of a run: a missing renderer or writer must not lose the run's results)."""
    try:
        out = write_episode_gif(env, params, act, path, size=size)
    except Exception as err:  # noqa: BLE001
        print(f"gif: skipped ({type(err).__name__}: {err})")
        return None
    print(f"gif: {out}")
    return out


def write_policy_gif(policy, path: str, seed_index: int = 0, key=None, size: int = 128, fps: float = 12.5) -> str:
    """GIF of seed ``seed_index``'s deterministic policy from a :class:`dmfd_jax.sweeps.sweep.Policy`."""
    actor = jax.tree.map(lambda x: x[seed_index], policy.actor_params)
    return write_episode_gif(policy.env, policy.params, lambda obs: policy.agent.act(actor, obs), path, key, size, fps)
