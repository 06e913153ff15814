"""Gymnasium adapters over the functional environment (the only module that imports gymnasium).

    pip install "dmfd_jax[gym]"

    from dmfd_jax import gym as dgym
    envs = dgym.make_vec("straighten_rope", num_envs=64)               # gymnasium.vector.VectorEnv
    obs, info = envs.reset(seed=0)                                      # obs float32 [64, 36]
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())

    import gymnasium
    env = gymnasium.make("dmfd_jax/StraightenRope-v0")                  # after ``import dmfd_jax.gym``
    env = gymnasium.make("dmfd_jax.gym:dmfd_jax/ClothFold-v0", obs_mode="image")   # imports it for you
    envs = gymnasium.make_vec("dmfd_jax/ClothFoldDiagonal-v0", num_envs=16)        # = make_vec(...)

**Vector env** (:class:`DmfdVectorEnv`). All ``num_envs`` environments advance in one jitted call
(``TaskEnv.step`` followed by ``TaskEnv.reset_where``), on whichever JAX device holds them.

* Autoreset: **next-step** (``AutoresetMode.NEXT_STEP``, Gymnasium 1.x's default), exactly as
  Gymnasium's ``SyncVectorEnv``: the step at which an environment's episode ends returns its last
  observation with ``terminated`` / ``truncated`` set; on the following ``step`` call that
  environment's action is ignored and it is reset instead, returning its reset observation, reward 0,
  ``terminated = truncated = False`` and the reset's ``info``. ``reset(options={"reset_mask": m})``
  resets only the environments where the bool array ``m`` [num_envs] is set (the others keep their
  state and observation; ``info`` entries are masked by ``m``), as ``SyncVectorEnv`` does.
* Episodes end by truncation at the horizon (75 env steps by default; the tasks have no failure
  states, so ``terminated`` is always False). No demos are attached, so no episode is an RSI episode
  and the reward is ``reward_scale x p(s')``.
* Spaces: actions ``Box(-1, 1, (4 P,), float32)`` per env (P pickers: dx, dy, dz, pick);
  observations by ``obs_mode``: ``"state"`` the reduced state ``Box(float32, (D,))`` (bounded by the
  task's observation clip where it has one), ``"image"`` the camera image ``Box(0, 255, (S, S, 3),
  uint8)`` (HWC), ``"dict"`` both as ``Dict(state=..., image=...)`` (the paper's image agents give the
  critic the reduced state).
* ``info``: ``performance`` p(s) and ``normalized_performance`` p_hat [num_envs] float32 with their
  ``_performance`` / ``_normalized_performance`` masks (Gymnasium's vector-info convention).
* Seeding: ``reset(seed=s)`` (a non-negative int) sets one JAX key ``PRNGKey(s)`` for the whole batch;
  every later reset and autoreset draws from that key's stream, so the same seed and actions give the
  same observations and rewards (bitwise on the CPU backend). Key schedule, for reproducing a run with
  the functional env: ``k_reset, key = split(PRNGKey(s))`` then ``env.reset(k_reset, params)``; each
  ``step`` does ``k_step, k_auto, key = split(key, 3)``, ``env.step(k_step, ...)`` and
  ``env.reset_where(k_auto, ...)`` on the environments due for an autoreset (see :func:`_advance`).
  ``reset()`` without a seed continues the stream (the first one seeds it from ``make_vec``'s ``seed``,
  or from fresh entropy when that is None).
* Actions are checked in Python before any compiled code runs: a wrong shape, a non-numeric dtype
  (bool, complex, strings, objects) or a ragged list raises one ``ValueError`` / ``TypeError`` naming
  ``action``. Lists and integer arrays of the right shape are accepted (cast to float32). NaN / inf
  entries become 0 and values outside [-1, 1] are clipped, by the simulator's own sanitising
  (:func:`dmfd_jax.sim.sanitize_action`).
* ``render()`` returns one RGB frame uint8 [H, W, 3] per environment (a tuple, as Gymnasium's vector
  envs do) from the task's camera at ``render_size`` pixels.
* ``output``: ``"numpy"`` (default, writable NumPy arrays), ``"jax"`` (device arrays, no copy) or
  ``"torch"`` (zero-copy DLPack views of the device arrays as PyTorch tensors; needs torch).
  Actions may be NumPy, JAX or any DLPack-capable tensor (a PyTorch tensor on the same device).

**Single env** (:class:`DmfdEnv`, ``gymnasium.Env``): the same with one environment, NumPy out,
Python ``float`` reward and ``bool`` flags, and no autoreset: stepping past the end of an episode
raises an error that says to call ``reset()``. Registered ids: :data:`IDS`.
"""

from __future__ import annotations

import functools
import numbers
from typing import Any

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode
    from gymnasium.vector.utils import batch_space
except ImportError as _err:  # pragma: no cover - only without the extra
    raise ImportError("dmfd_jax.gym needs gymnasium: pip install 'dmfd_jax[gym]'") from _err

import jax
import jax.numpy as jnp
import numpy as np

from . import env as dmfd_env
from .tasks.base import tree_where
from .tasks.spec import override_items, parse_overrides

IDS = {
    "dmfd_jax/StraightenRope-v0": "straighten_rope",
    "dmfd_jax/ClothFold-v0": "cloth_fold",
    "dmfd_jax/ClothFoldDiagonal-v0": "cloth_fold_diag",
    "dmfd_jax/ClothFoldDiagonalPinned-v0": "cloth_fold_diag_pinned",
}
OBS_MODES = ("state", "image", "dict")
OUTPUTS = ("numpy", "jax", "torch")
INFO_KEYS = ("performance", "normalized_performance")
RENDER_FPS = 12.5  # one env step is 8 simulator steps of 0.01 s
MAX_SEED = 2**63 - 1  # what jax.random.PRNGKey takes


# ------------------------------------------------------------------------------------------
# Jitted calls (the functional env is a frozen, hashable dataclass: one compile per env)
# ------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=0)
def _reset(env, key, params):
    k_reset, key = jax.random.split(key)
    state, ts = env.reset(k_reset, params)
    return key, state, ts


@functools.partial(jax.jit, static_argnums=0)
def _reset_masked(env, key, state, ts, mask, params):
    """Reset the envs where ``mask`` is set (through ``reset_where``); the others keep ``ts``."""
    k_reset, key = jax.random.split(key)
    forced = ts.replace(terminated=mask, truncated=jnp.zeros_like(mask))
    state, rts = env.reset_where(k_reset, state, forced, params)
    return key, state, tree_where(mask, rts, ts)


@functools.partial(jax.jit, static_argnums=0)
def _advance(env, key, state, action, autoreset, params):
    """One vector step with next-step autoreset: every env steps, then those whose episode ended
    on the previous call (``autoreset``) are replaced by a reset (their step is discarded, so their
    action is ignored). Returns the next key, state, timestep and the next call's ``autoreset``."""
    k_step, k_auto, key = jax.random.split(key, 3)
    stepped, ts = env.step(k_step, state, action, params)
    forced = ts.replace(terminated=autoreset, truncated=jnp.zeros_like(autoreset))
    merged, rts = env.reset_where(k_auto, stepped, forced, params)
    ts = tree_where(autoreset, rts, ts)
    return key, merged, ts, ts.done


@functools.partial(jax.jit, static_argnums=(0, 1))
def _frames(env, size: int, state):
    from . import render

    return render.render(env.task.scene(state.sim, state.model), env.task.camera(), size, size, 2)


# ------------------------------------------------------------------------------------------
# Input checks
# ------------------------------------------------------------------------------------------


def check_seed(seed) -> int | None:
    """``seed`` as a Python int in [0, 2**63), or None; anything else is one clear error."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed must be an int or None, got {type(seed).__name__} {seed!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise ValueError(f"seed must be in [0, 2**63), got {seed}")
    return int(seed)


def check_action(action, shape: tuple[int, ...], device=None):
    """A float32 JAX array of ``shape`` (on ``device`` if given) from NumPy / JAX / DLPack /
    nested-list input, or one ``TypeError`` / ``ValueError`` naming ``action``. NaN and out-of-range
    values are left to the simulator's sanitising."""
    if isinstance(action, jax.Array) or (hasattr(action, "__dlpack__") and not isinstance(action, np.ndarray)):
        # a JAX array, or e.g. a PyTorch tensor (zero-copy on its device); moved if on another device
        a = action if isinstance(action, jax.Array) else jnp.from_dlpack(action)
        if device is not None and a.devices() != {device}:
            a = jax.device_put(a, device)
    else:
        try:
            a = np.asarray(action)
        except (ValueError, TypeError) as err:
            raise ValueError(f"action must be an array of shape {shape}, got {type(action).__name__} "
                             f"that is not one ({err})") from None
    dtype = np.dtype(a.dtype)
    if dtype == np.bool_ or not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)):
        raise TypeError(f"action must hold real numbers (a float array in [-1, 1]), got dtype {dtype}")
    if tuple(a.shape) != tuple(shape):
        raise ValueError(f"action must have shape {tuple(shape)}, got {tuple(a.shape)}")
    return jnp.asarray(a, jnp.float32)


def _check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def _check_mask(mask, num_envs: int) -> np.ndarray:
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (num_envs,):
        raise ValueError(f"options['reset_mask'] must be a bool NumPy array of shape ({num_envs},), got "
                         f"{type(mask).__name__} {getattr(mask, 'dtype', '')}{getattr(mask, 'shape', '')}")
    if not mask.any():
        raise ValueError("options['reset_mask'] must set at least one environment")
    return mask


# ------------------------------------------------------------------------------------------
# What both adapters share
# ------------------------------------------------------------------------------------------


def _observation_space(env, obs_mode: str) -> spaces.Space:
    c = float(env.spec.clip_obs)
    bound = c if c > 0 else np.inf
    state = spaces.Box(-bound, bound, (env.state_dim,), np.float32)
    image = spaces.Box(0, 255, env.image_shape, np.uint8)
    return {"state": state, "image": image, "dict": spaces.Dict({"state": state, "image": image})}[obs_mode]


def _resolve_device(device):
    if device is None or isinstance(device, jax.Device):
        return device
    if isinstance(device, str):
        platform, _, index = device.partition(":")
        try:
            return jax.devices(platform)[int(index or 0)]
        except (RuntimeError, IndexError, ValueError) as err:
            raise ValueError(f"device {device!r} is not available ({err})") from None
    raise TypeError(f"device must be a jax.Device, a string such as 'cpu' or 'gpu:0', or None; got {device!r}")


def spec_overrides(overrides) -> dict | None:
    """``overrides`` as the dict :func:`dmfd_jax.env.make` takes: a dict (or None) as it is, and the forms
    TrainConfig.env_overrides takes (``"object.resolution=120"`` or a tuple / list of such items) read by the
    normaliser and parser the config's check uses (:mod:`dmfd_jax.tasks.spec`), so a Gymnasium env and a
    training run accept the same strings. One-line ValueError for a malformed item or another type."""
    if overrides is None or isinstance(overrides, dict):
        return overrides
    return parse_overrides(override_items(overrides))


class _Core:
    """The functional env, its params and state on one device, the JAX key stream, and conversions."""

    def __init__(self, name: str, num_envs: int, obs_mode: str, seed, render_size: int, device, **make_kwargs):
        _check_choice("obs_mode", obs_mode, OBS_MODES)
        if "overrides" in make_kwargs:  # before the env is built: a malformed item costs no bank
            make_kwargs["overrides"] = spec_overrides(make_kwargs["overrides"])
        if isinstance(num_envs, bool) or not isinstance(num_envs, numbers.Integral) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if isinstance(render_size, bool) or not isinstance(render_size, numbers.Integral) or render_size < 1:
            raise ValueError(f"render_size must be a positive int, got {render_size!r}")
        self.default_seed = check_seed(seed)
        self.device = _resolve_device(device)
        env_obs = "state" if obs_mode == "state" else "image"
        self.env, params = dmfd_env.make(name, num_envs=int(num_envs), obs_mode=env_obs, **make_kwargs)
        self.params = params if self.device is None else jax.device_put(params, self.device)
        # where the envs live: device-array actions from elsewhere (a CPU tensor, say) are moved here
        self.home = next(iter(jax.tree.leaves(self.params)[0].devices()))
        self.obs_mode = obs_mode
        self.render_size = int(render_size)
        self.single_observation_space = _observation_space(self.env, obs_mode)
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.env.action_dim,), np.float32)
        self.key = None
        self.state = None
        self.ts = None

    @property
    def num_envs(self) -> int:
        return self.env.num_envs

    def seed_key(self, seed: int | None, np_random: np.random.Generator) -> None:
        """Start the key stream at ``seed``; without one, keep the stream (or start it)."""
        if seed is None and self.key is not None:
            return
        if seed is None:
            seed = self.default_seed
        if seed is None:
            seed = int(np_random.integers(0, MAX_SEED))
        key = jax.random.PRNGKey(seed)
        self.key = key if self.device is None else jax.device_put(key, self.device)

    def reset(self) -> None:
        self.key, self.state, self.ts = _reset(self.env, self.key, self.params)

    def reset_masked(self, mask: np.ndarray) -> None:
        self.key, self.state, self.ts = _reset_masked(self.env, self.key, self.state, self.ts, jnp.asarray(mask),
                                                      self.params)

    def obs_tree(self):
        o = self.ts.obs
        return {"state": o.state, "image": o.image, "dict": {"state": o.state, "image": o.image}}[self.obs_mode]

    def info_tree(self) -> dict:
        return {k: self.ts.info[k] for k in INFO_KEYS}

    def frames(self) -> np.ndarray:
        if self.state is None:
            raise RuntimeError("render() before reset(): call reset() first")
        return np.asarray(_frames(self.env, self.render_size, self.state))


def _to_numpy(tree):
    """Host copies (writable, owned by the caller; device_get alone gives read-only views)."""
    return jax.tree.map(lambda x: np.array(x, copy=True), jax.device_get(tree))


def _to_torch(tree):
    import torch

    return jax.tree.map(torch.from_dlpack, tree)


def _masked_info(info: dict, mask: np.ndarray) -> dict:
    out = {}
    for k, v in info.items():
        out[k] = v
        out[f"_{k}"] = mask.copy()
    return out


# ------------------------------------------------------------------------------------------
# The vector env
# ------------------------------------------------------------------------------------------


class DmfdVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` environments of one task stepped together (see the module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, name: str, num_envs: int = 1, obs_mode: str = "state", seed: int | None = None,
                 render_mode: str | None = None, render_size: int = 128, output: str = "numpy", device=None,
                 **make_kwargs):
        _check_choice("render_mode", render_mode, (None, "rgb_array"))
        _check_choice("output", output, OUTPUTS)
        self._core = _Core(name, num_envs, obs_mode, seed, render_size, device, **make_kwargs)
        self.name = self._core.env.name
        self.num_envs = self._core.num_envs
        self.render_mode = render_mode
        self.output = output
        self.single_observation_space = self._core.single_observation_space
        self.single_action_space = self._core.single_action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._autoreset = None

    @property
    def functional_env(self):
        """``(env, params)``: the :mod:`dmfd_jax.env` environment underneath."""
        return self._core.env, self._core.params

    def _out(self, tree):
        if self.output == "numpy":
            return _to_numpy(tree)
        return _to_torch(tree) if self.output == "torch" else tree

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        seed = check_seed(seed)
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(f"options: unknown keys {sorted(options)} (this env takes 'reset_mask' only)")
        super().reset(seed=seed)
        core = self._core
        if mask is not None:
            mask = _check_mask(mask, self.num_envs)
            if core.state is None:
                raise RuntimeError("reset(options={'reset_mask': ...}) before a full reset(): call reset() first")
            if seed is not None:
                core.seed_key(seed, self.np_random)
            core.reset_masked(mask)
            self._autoreset = self._autoreset & ~jnp.asarray(mask)
            obs, info = self._out((core.obs_tree(), core.info_tree()))
            return obs, _masked_info(info, mask)
        core.seed_key(seed, self.np_random)
        core.reset()
        self._autoreset = jnp.zeros((self.num_envs,), bool)
        obs, info = self._out((core.obs_tree(), core.info_tree()))
        return obs, _masked_info(info, np.ones(self.num_envs, bool))

    def step(self, actions):
        core = self._core
        if core.state is None:
            raise RuntimeError("step() before reset(): call reset() first")
        a = check_action(actions, (self.num_envs, core.env.action_dim), core.home)
        core.key, core.state, core.ts, self._autoreset = _advance(core.env, core.key, core.state, a, self._autoreset,
                                                                  core.params)
        ts = core.ts
        obs, reward, terminated, truncated, info = self._out(
            (core.obs_tree(), ts.reward, ts.terminated, ts.truncated, core.info_tree()))
        return obs, reward, terminated, truncated, _masked_info(info, np.ones(self.num_envs, bool))

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; make the env with render_mode='rgb_array'")
            return None
        return tuple(self._core.frames())

    def __repr__(self) -> str:
        return f"dmfd_jax.gym.DmfdVectorEnv({self.name}, num_envs={self.num_envs}, obs_mode={self._core.obs_mode})"


def make_vec(name: str, num_envs: int = 1, obs_mode: str = "state", seed: int | None = None, *,
             render_mode: str | None = None, render_size: int = 128, output: str = "numpy", device=None,
             horizon: int | None = None, backend: str = "warp", bank_size: int | None = None, cache_dir=None,
             overrides: dict | str | list | tuple | None = None, max_episode_steps: int | None = None) -> DmfdVectorEnv:
    """A Gymnasium vector env of ``num_envs`` environments of task ``name`` (an env name such as
    ``"straighten_rope"`` or a registered id such as ``"dmfd_jax/StraightenRope-v0"``).

    ``seed`` seeds the first ``reset()`` that is given none; ``horizon`` (or Gymnasium's
    ``max_episode_steps``, the same thing), ``backend``, ``bank_size``, ``cache_dir`` and ``overrides``
    go to :func:`dmfd_jax.env.make`; ``device`` ("cpu", "gpu:0" or a ``jax.Device``) holds the envs.
    ``overrides``: a dict ``{"object.resolution": 16}`` or what ``make train SET=...`` takes
    (``"object.resolution=16"`` or a list of such items; see :func:`spec_overrides`).
    """
    if max_episode_steps is not None:
        if horizon is not None and horizon != max_episode_steps:
            raise ValueError(f"horizon={horizon} and max_episode_steps={max_episode_steps} disagree; give one")
        horizon = max_episode_steps
    return DmfdVectorEnv(IDS.get(name, name), num_envs, obs_mode, seed, render_mode=render_mode,
                         render_size=render_size, output=output, device=device, horizon=horizon, backend=backend,
                         bank_size=bank_size, cache_dir=cache_dir, overrides=overrides)


# ------------------------------------------------------------------------------------------
# The single env
# ------------------------------------------------------------------------------------------


class DmfdEnv(gymnasium.Env):
    """One environment of a task as a ``gymnasium.Env`` (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, name: str, obs_mode: str = "state", render_mode: str | None = None, render_size: int = 128,
                 device=None, horizon: int | None = None, backend: str = "warp", bank_size: int | None = None,
                 cache_dir=None, overrides: dict | str | list | tuple | None = None, seed: int | None = None):
        _check_choice("render_mode", render_mode, (None, "rgb_array"))
        self._core = _Core(IDS.get(name, name), 1, obs_mode, seed, render_size, device, horizon=horizon,
                           backend=backend, bank_size=bank_size, cache_dir=cache_dir, overrides=overrides)
        self.name = self._core.env.name
        self.render_mode = render_mode
        self.observation_space = self._core.single_observation_space
        self.action_space = self._core.single_action_space
        self._done = False

    @property
    def functional_env(self):
        return self._core.env, self._core.params

    def _obs_info(self):
        obs, info = _to_numpy((self._core.obs_tree(), self._core.info_tree()))
        return jax.tree.map(lambda x: x[0], obs), {k: float(v[0]) for k, v in info.items()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        seed = check_seed(seed)
        if options:
            raise ValueError(f"options: this env takes none, got keys {sorted(options)}")
        super().reset(seed=seed)
        self._core.seed_key(seed, self.np_random)
        self._core.reset()
        self._done = False
        return self._obs_info()

    def step(self, action):
        core = self._core
        if core.state is None:
            raise RuntimeError("step() before reset(): call reset() first")
        if self._done:
            raise RuntimeError("step() after the episode ended (terminated or truncated): call reset() first")
        a = check_action(action, (core.env.action_dim,), core.home)
        core.key, k = jax.random.split(core.key)
        core.state, core.ts = core.env.step(k, core.state, a[None], core.params)
        obs, info = self._obs_info()
        reward, terminated, truncated = (np.asarray(x)[0] for x in jax.device_get(
            (core.ts.reward, core.ts.terminated, core.ts.truncated)))
        self._done = bool(terminated) or bool(truncated)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; make the env with render_mode='rgb_array'")
            return None
        return self._core.frames()[0]


def register_envs() -> None:
    """Register :data:`IDS` with Gymnasium (done on import; safe to call again)."""
    for env_id, name in IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(id=env_id, entry_point="dmfd_jax.gym:DmfdEnv", vector_entry_point="dmfd_jax.gym:make_vec",
                           kwargs={"name": name})


register_envs()

__all__ = ["IDS", "OBS_MODES", "OUTPUTS", "DmfdEnv", "DmfdVectorEnv", "check_action", "check_seed", "make_vec",
           "register_envs", "spec_overrides"]
