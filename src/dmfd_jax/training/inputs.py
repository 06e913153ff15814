"""What a training run is fed, by name and config: the env (:func:`make_env`), the demo transitions for
the buffer with the RSI references in the env params (:func:`get_demos`, :func:`normalize_rewards`,
:func:`repeat_demos`, :func:`transitions_from_dataset`), and the check of a demo set against the env
(:func:`check_demos`, which :func:`~dmfd_jax.training.trainer.make_train` runs too).

Why here, in training/, and not in data/: these helpers read a :class:`~dmfd_jax.training.config.TrainConfig`
(``demos_path``, ``demo_episodes``, ``demo_copies``, ``reward_norm``, the probe envs) and join the env
registry, the tasks' experts and the one dataset format; data/ stays below training and knows no config.
Why not in the trainer: they run once per run, on the host, before the trainer is built (the sweep and the
CLIs call them directly), while the trainer is the pure, jitted part.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .. import env as env_lib
from ..tasks.spec import parse_overrides
from ..types import Observation, Transition
from .config import PROBE_ENVS, TrainConfig, check_env_overrides


def check_demos(demos: Transition, env, source: str = "demos") -> None:
    """A demo set against the env: every array's leading length against the others, shapes, dtypes
    (images uint8) and values (actions in [-1, 1], finite observations and rewards). One-line
    ValueError naming ``source`` (the file) and the array."""
    if demos is None:
        return
    if (env.obs_mode == "image") != (demos.obs.image is not None):
        raise ValueError(f"{source}: image observations {'missing' if env.obs_mode == 'image' else 'present'} "
                         f"for obs_mode {env.obs_mode!r}")
    fields = {"action": demos.action, "reward": demos.reward, "obs.state": demos.obs.state,
              "next_obs.state": demos.next_obs.state, "terminated": demos.terminated, "truncated": demos.truncated,
              "is_demo": demos.is_demo, "obs.image": demos.obs.image, "next_obs.image": demos.next_obs.image}
    fields = {k: np.asarray(v) for k, v in fields.items() if v is not None}
    n = fields["action"].shape[0] if fields["action"].ndim else -1
    for k, v in fields.items():
        if v.ndim == 0 or v.shape[0] != n:
            raise ValueError(f"{source}: array {k} has {v.shape[0] if v.ndim else 'no'} rows, action has {n}: "
                             "the arrays do not belong together")
    want = {"action": (env.action_dim,), "obs.state": (env.state_dim,), "next_obs.state": (env.state_dim,),
            "reward": (), "terminated": (), "truncated": ()}
    if env.obs_mode == "image":
        shape = getattr(env, "image_shape", None) or fields["obs.image"].shape[1:]
        want.update({"obs.image": tuple(shape), "next_obs.image": tuple(shape)})
    for k, shape in want.items():
        if fields[k].shape[1:] != shape:
            raise ValueError(f"{source}: array {k} has rows of shape {fields[k].shape[1:]}, the env needs {shape}")
    for k in ("obs.image", "next_obs.image"):
        if k in fields and fields[k].dtype != np.uint8:
            raise ValueError(f"{source}: array {k} is {fields[k].dtype}, images must be uint8")
    for k in ("action", "reward", "obs.state", "next_obs.state"):
        if not np.issubdtype(fields[k].dtype, np.floating):
            raise ValueError(f"{source}: array {k} is {fields[k].dtype}, expected floating point")
        bad = int(np.sum(~np.isfinite(fields[k])))
        if bad:
            raise ValueError(f"{source}: array {k} holds {bad} non-finite values")
    if fields["action"].size and float(np.max(np.abs(fields["action"]))) > 1.0:
        raise ValueError(f"{source}: array action has values up to {float(np.max(np.abs(fields['action']))):.4g} "
                         "in magnitude; actions must be in [-1, 1]")


def make_env(name: str, num_envs: int, obs_mode: str, horizon: int | None = None, overrides=(),
             sim_kernel: str = "passes"):
    """``(env, params)`` by name: :func:`dmfd_jax.env.make` (the tasks and the probe test envs) with
    its error cut to one line; ``overrides`` (TrainConfig.env_overrides) replace task-spec fields;
    ``sim_kernel`` (TrainConfig.sim_kernel) is how a task's simulator runs (the probe envs have none)."""
    overrides = check_env_overrides(name, overrides)  # the config's one check: a test env, a bad item
    kwargs = {"overrides": parse_overrides(overrides)} if overrides else {}
    if sim_kernel != "passes":
        if name in PROBE_ENVS:
            raise ValueError(f"env {name!r} has no simulator: sim_kernel must stay 'passes', got {sim_kernel!r}")
        kwargs["sim_kernel"] = sim_kernel
    try:
        return env_lib.make(name, num_envs=num_envs, obs_mode=obs_mode, horizon=horizon, **kwargs)
    except ValueError as err:
        msg = str(err).splitlines()[0] if str(err) else repr(err)
        raise ValueError(msg) from err


def get_demos(config: TrainConfig, env, params, key=None):
    """``(demos, params)``: demo transitions for the buffer, and ``params`` with the RSI references.

    * probe envs: a :mod:`dmfd_jax.data.demos` dataset (:func:`dmfd_jax.tasks.probe.dataset`) loaded from
      ``config.demos_path`` or ``demo_episodes`` generated with ``env.expert_action``; the RSI bank is
      rebuilt from them.
    * the real tasks: a :mod:`dmfd_jax.data.demos` dataset loaded from ``config.demos_path`` (checked
      against the env) or generated with the task's expert; ``demos.with_demos`` adds RSI/IR.
    ``(None, params)`` when the preset uses no demos."""
    if not config.use_demos:
        return None, params
    key = jax.random.PRNGKey(config.seed + 104729) if key is None else key
    from ..data import demos as demos_lib

    if config.env in PROBE_ENVS:
        from ..tasks.probe import collect_demos, rsi_bank_from_demos

        if config.demos_path:
            demos = transitions_from_dataset(demos_lib.load(config.demos_path, env=env))
        else:
            demo_env = dataclasses.replace(env, num_envs=min(max(config.demo_episodes, 1), 256))
            demos = jax.device_get(collect_demos(demo_env, params, key, max(config.demo_episodes, 1)))
        check_demos(demos, env, config.demos_path or "generated demos")
        return repeat_demos(demos, config.demo_copies), rsi_bank_from_demos(env, demos)
    if config.demos_path:
        data = demos_lib.load(config.demos_path, env=env)
    else:
        episodes = max(config.demo_episodes, 1)
        gen_env = env  # the params (bank, reward scale) do not depend on the width
        if config.demo_batch is not None and config.demo_batch != env.num_envs:  # no wider than the episodes
            gen_env = dataclasses.replace(env, num_envs=min(config.demo_batch, episodes))
        data = demos_lib.generate(gen_env, params, key, episodes, noise=config.demo_noise,
                                  noise_holding=config.demo_noise_holding)
    demos = transitions_from_dataset(data)
    check_demos(demos, env, config.demos_path or "generated demos")
    params = demos_lib.with_demos(params, data, env=env)
    if config.reward_norm:
        demos, params = normalize_rewards(demos, params)
    return repeat_demos(demos, config.demo_copies), params


def normalize_rewards(demos: Transition, params):
    """Demo rewards and the env's reward scale divided by the demos' mean |reward| (see
    ``TrainConfig.reward_norm``): every reward the agent sees, offline and online, on one O(1) scale."""
    scale = float(np.mean(np.abs(np.asarray(demos.reward, np.float64))))
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"reward_norm: the demos' mean |reward| is {scale}; nothing to normalise by")
    return (demos.replace(reward=(np.asarray(demos.reward) / scale).astype(np.float32)),
            params.replace(reward_scale=params.reward_scale / scale))


def repeat_demos(demos: Transition, copies: int) -> Transition:
    """The demo rows ``copies`` times over (whole set after whole set, so a FIFO overwrites the copies of
    the oldest rows first, as it would the rows themselves). RSI still draws from the distinct episodes."""
    if copies == 1:
        return demos
    if copies < 1:
        raise ValueError(f"demo_copies must be >= 1, got {copies}")
    return jax.tree.map(lambda x: np.concatenate([np.asarray(x)] * copies, axis=0), demos)


def transitions_from_dataset(data) -> Transition:
    """Flat buffer rows [J T, ...] from a :class:`dmfd_jax.data.demos.Dataset` (episode order)."""
    t = data.transitions()
    n = t["action"].shape[0]
    terminated = t["terminated"].astype(bool)
    return Transition(obs=Observation(state=t["obs"], image=t.get("image")), action=t["action"].astype(np.float32),
                      reward=t["reward"].astype(np.float32),
                      next_obs=Observation(state=t["next_obs"], image=t.get("next_image")),
                      terminated=terminated, truncated=t["done"].astype(bool) & ~terminated,
                      is_demo=np.ones(n, bool))
