"""Expert demonstration datasets: generation, storage, validation, and RSI references.

    env, params = make("cloth_fold_diag", num_envs=16, obs_mode="image")
    data = generate(env, params, jax.random.key(0), episodes=1000)   # the task's expert
    save(data, "data/demos/cloth_fold_diag_image_1000")              # .npz + .json manifest
    data = load("data/demos/cloth_fold_diag_image_1000", env=env)    # validated
    params = with_demos(params, data)                                # RSI + imitation reward on

A dataset holds J full-horizon episodes (T = env horizon steps each):

==================  ======================  ===============================================
array               shape, dtype            meaning
==================  ======================  ===============================================
obs                 [J, T+1, D] float32     reduced states o_0 .. o_T (next = obs[:, 1:])
images              [J, T+1, S, S, 3] uint8 image observations (image datasets only)
actions             [J, T, A] float32       expert actions in [-1, 1]
rewards             [J, T] float32          env rewards, scaled (reward_scale x p; no IR)
terminated          [J, T] bool             never set by these tasks
truncated           [J, T] bool             True at the last step
performance         [J, T] float32          p(s_{t+1})
normalized_perf     [J, T] float32          p_hat(s_{t+1})
particle_q          [J, T, N, 3] float32    simulator state before action t (RSI)
particle_qd         [J, T, N, 3] float32    its velocities
picker_q            [J, T, P, 3] float32    picker centres
held                [J, T, P] int32         held particle per picker (-1 none)
inv_mass            [J, N] float32          inverse masses (constant in an episode)
model.<field>       [J, ...]                the episode's per-env static simulator data
==================  ======================  ===============================================

Rewards are stored as the env returns them (x reward_scale), unlike the reference, whose
demos were recorded at scale 1 and mixed with x50 online rewards (reference_setup.md 7).

The manifest (JSON, no pickle anywhere) records the format version, the env's hash (its spec
with the actual horizon and grid), episode count, horizon, observation mode, and each array's
shape, dtype and sha256. :func:`load` raises :class:`DatasetError` with a clear message for
a mismatched env, a truncated or a corrupted file.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..archive import array_entries, read_npz, write_npz
from ..sim import Model
from ..stats import describe
from ..tasks.base import Demos, EnvParams, TaskEnv
from ..tasks.spec import digest, spec_hash
from ..types import Transition

FORMAT_VERSION = 1
STATE_KEYS = ("particle_q", "particle_qd", "picker_q", "held")


class DatasetError(ValueError):
    """A demonstration dataset that cannot be used: mismatched, truncated or corrupted."""


def env_hash(env: TaskEnv) -> str:
    """What a dataset must match: the spec (with the env's actual horizon) and the grid; for a test env
    without a spec (:mod:`dmfd_jax.tasks.probe`), its ``dataset_key()``."""
    if not hasattr(env, "spec"):
        return digest({"env": env.dataset_key(), "format": FORMAT_VERSION})
    spec = dataclasses.replace(env.spec, horizon=env.horizon)
    return digest({"spec": spec_hash(spec), "grid": [env.task.nx, env.task.ny], "format": FORMAT_VERSION})


@dataclasses.dataclass
class Dataset:
    """Host-side (NumPy) demonstration data; ``arrays`` as in the module docstring."""

    arrays: dict[str, np.ndarray]
    meta: dict

    @property
    def episodes(self) -> int:
        return int(self.arrays["actions"].shape[0])

    @property
    def horizon(self) -> int:
        return int(self.arrays["actions"].shape[1])

    @property
    def final_normalized_performance(self) -> np.ndarray:
        return self.arrays["normalized_perf"][:, -1]

    def transitions(self) -> dict[str, np.ndarray]:
        """Flat [J T, ...] transitions for a replay buffer: obs, action, reward, next_obs, done
        (+ image / next_image for image datasets); ``done`` = terminated | truncated."""
        a = self.arrays
        flat = lambda x: x.reshape((-1,) + x.shape[2:])
        out = {"obs": flat(a["obs"][:, :-1]), "action": flat(a["actions"]), "reward": flat(a["rewards"]),
               "next_obs": flat(a["obs"][:, 1:]), "done": flat(a["terminated"] | a["truncated"]),
               "terminated": flat(a["terminated"])}
        if "images" in a:
            out["image"] = flat(a["images"][:, :-1])
            out["next_image"] = flat(a["images"][:, 1:])
        return out


def from_transitions(demos: Transition, horizon: int, meta: dict) -> Dataset:
    """A ``kind: transitions`` dataset (no simulator states: a test env's, which rebuilds its RSI states
    from the observations) from flat rows [J T, ...] in episode order, each episode ``horizon`` steps.
    ``meta`` adds to the manifest (``env``, ``env_hash``, ``obs_mode``)."""
    a = {k: np.asarray(v) for k, v in (("state", demos.obs.state), ("next", demos.next_obs.state),
                                        ("actions", demos.action), ("rewards", demos.reward),
                                        ("terminated", demos.terminated), ("truncated", demos.truncated))}
    n = a["actions"].shape[0]
    if n == 0 or n % horizon:
        raise ValueError(f"{n} transition rows are not whole episodes of {horizon} steps")
    j = n // horizon
    ep = lambda x: x.reshape((j, horizon) + x.shape[1:])  # noqa: E731
    arrays = {"obs": np.concatenate([ep(a["state"]), ep(a["next"])[:, -1:]], 1).astype(np.float32),
              "actions": ep(a["actions"]).astype(np.float32), "rewards": ep(a["rewards"]).astype(np.float32),
              "terminated": ep(a["terminated"]).astype(bool), "truncated": ep(a["truncated"]).astype(bool)}
    if demos.obs.image is not None:
        arrays["images"] = np.concatenate([ep(np.asarray(demos.obs.image)),
                                           ep(np.asarray(demos.next_obs.image))[:, -1:]], 1)
    return Dataset(arrays=arrays, meta={"format_version": FORMAT_VERSION, "kind": "transitions", "episodes": j,
                                        "horizon": int(horizon), **meta})


# ------------------------------------------------------------------------------------------
# Generation
# ------------------------------------------------------------------------------------------


def noisy_action(key, action: jnp.ndarray, noise: jnp.ndarray, num_pickers: int, where=None) -> jnp.ndarray:
    """The expert's action [E, 4 P] with N(0, noise^2) added to each picker's move [dx, dy, dz] (not to
    the grasp flag), clipped to [-1, 1]; ``noise`` is [] or per env [E]; ``where`` [E, P] bool (None: every
    picker) limits it to those pickers."""
    e = action.shape[0]
    n = jax.random.normal(key, (e, num_pickers, 3)) * jnp.reshape(noise, (-1, 1, 1))
    if where is not None:
        n = jnp.where(where[..., None], n, 0.0)
    n = jnp.concatenate([n, jnp.zeros((e, num_pickers, 1))], -1).reshape(action.shape)
    return jnp.clip(action + n, -1.0, 1.0)


def _rollout_fn(env: TaskEnv, expert, noise_holding: bool = False):
    """jit(key, params, noise) -> one batch of E ``expert`` episodes, time-major (see :func:`generate`)."""
    pickers = env.task.num_pickers

    @jax.jit
    def rollout(key, params, noise):
        k_reset, k_run = jax.random.split(key)
        state, ts = env.reset(k_reset, params)
        es = expert.init(state, params)

        def body(carry, k):
            state, ts, es = carry
            before = (state.sim, ts.obs)
            es, action = expert.act(k, es, state, params)
            held = state.sim.held >= 0 if noise_holding else None
            action = noisy_action(jax.random.fold_in(k, 17), action, noise, pickers, where=held)
            state, ts = env.step(k, state, action, params)
            rec = {"state": before[0], "obs": before[1], "action": action, "reward": ts.reward,
                   "terminated": ts.terminated, "truncated": ts.truncated,
                   "performance": ts.info["performance"], "normalized_perf": ts.info["normalized_performance"]}
            return (state, ts, es), rec

        (state, ts, _), rec = jax.lax.scan(body, (state, ts, es), jax.random.split(k_run, env.horizon))
        return rec, ts.obs, state.model

    return rollout


def generate(env: TaskEnv, params: EnvParams, key, episodes: int, progress=None, noise: float = 0.0,
             noise_holding: bool = False) -> Dataset:
    """``episodes`` full-horizon expert episodes from bank resets, ``env.num_envs`` at a time.

    ``noise`` > 0 makes the demos cover the states around the expert's path (DART, Laskey et al. 2017):
    the *executed* action is the expert's plus N(0, sigma^2) on the picker moves, with sigma spread
    evenly from 0 to ``noise`` over each batch of envs, so every batch keeps one clean expert episode.
    The expert is closed loop (it steers back to its grasp point, arc and targets), so the next
    actions show how to recover. The executed action is what is stored: (obs, action, next obs) stay
    one real transition for the critic, and behaviour cloning on them regresses to the expert's mean
    action (the noise has zero mean). ``progress(done, total, seconds)`` is called after each batch."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not (np.isfinite(noise) and 0.0 <= noise <= 1.0):
        raise ValueError(f"noise must be in [0, 1] (a std of the normalised action), got {noise}")
    expert = env.expert  # built once: its plan goes into the manifest
    rollout = _rollout_fn(env, expert, noise_holding)
    plan = expert.plan
    e = env.num_envs
    sigma = jnp.asarray(noise * np.arange(e) / max(e - 1, 1), jnp.float32)
    chunks: list[dict[str, np.ndarray]] = []
    t0 = time.perf_counter()
    done = 0
    for k in jax.random.split(key, -(-episodes // env.num_envs)):
        rec, last_obs, model = jax.device_get(rollout(k, params, sigma))
        tm = lambda x: np.swapaxes(np.asarray(x), 0, 1)  # [T, E, ...] -> [E, T, ...]
        c = {"obs": np.concatenate([tm(rec["obs"].state), np.asarray(last_obs.state)[:, None]], 1),
             "actions": tm(rec["action"]), "rewards": tm(rec["reward"]),
             "terminated": tm(rec["terminated"]), "truncated": tm(rec["truncated"]),
             "performance": tm(rec["performance"]), "normalized_perf": tm(rec["normalized_perf"])}
        if env.obs_mode == "image":
            c["images"] = np.concatenate([tm(rec["obs"].image), np.asarray(last_obs.image)[:, None]], 1)
        s = rec["state"]
        for name in STATE_KEYS:
            c[name] = tm(getattr(s, name))
        c["inv_mass"] = np.asarray(s.inv_mass)[0]
        for f in dataclasses.fields(Model):
            if f.metadata.get("pytree_node", True):
                c[f"model.{f.name}"] = np.asarray(getattr(model, f.name))
        chunks.append(c)
        done = min(episodes, done + env.num_envs)
        if progress is not None:
            progress(done, episodes, time.perf_counter() - t0)
    arrays = {k: np.concatenate([c[k] for c in chunks], 0)[:episodes] for k in chunks[0]}
    arrays["actions"] = arrays["actions"].astype(np.float32)
    p_hat = arrays["normalized_perf"][:, -1]
    meta = {"format_version": FORMAT_VERSION, "env": env.name, "task": env.spec.task, "env_hash": env_hash(env),
            "obs_mode": env.obs_mode, "episodes": int(episodes), "horizon": env.horizon,
            "grid": [env.task.nx, env.task.ny], "num_pickers": env.task.num_pickers,
            "generated_s": round(time.perf_counter() - t0, 2), "noise": float(noise),
            "noise_holding": bool(noise_holding),
            "expert_plan": dataclasses.asdict(plan) if dataclasses.is_dataclass(plan) else None,
            "normalized_performance": summary(p_hat)}
    return Dataset(arrays=arrays, meta=meta)


def summary(x) -> dict:
    """mean, std, median and quartiles (:func:`dmfd_jax.stats.describe`), the quartiles named p25 / p75
    as the dataset manifests and experiments/results/experts.json store them."""
    d = describe(x)
    return {"mean": d["mean"], "std": d["std"], "median": d["median"], "p25": d["q25"], "p75": d["q75"]}


# ------------------------------------------------------------------------------------------
# Storage
# ------------------------------------------------------------------------------------------


def _paths(path) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix in (".npz", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".npz"), p.with_name(p.name + ".json")


def save(data: Dataset, path) -> tuple[Path, Path]:
    """Write ``<path>.npz`` (uncompressed, no pickle) and ``<path>.json`` (the manifest)."""
    npz, man = _paths(path)
    write_npz(npz, data.arrays)
    manifest = {**data.meta, "npz_bytes": npz.stat().st_size, "arrays": array_entries(data.arrays)}
    man.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return npz, man


def load(path, env: TaskEnv | None = None, verify: bool = True) -> Dataset:
    """Read a dataset; with ``env``, check that it was made for this env (spec, horizon, grid)
    and has images if the env is in image mode. ``verify`` checks every array's sha256."""
    npz, man = _paths(path)
    try:
        manifest = json.loads(man.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{man}: manifest not found (a dataset is <name>.npz + <name>.json)") from None
    except json.JSONDecodeError as err:
        raise DatasetError(f"{man}: corrupted manifest ({err})") from None
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{man}: format version {manifest.get('format_version')!r}, "
                           f"this code reads {FORMAT_VERSION}")
    if env is not None:
        want = env_hash(env)
        if manifest.get("env_hash") != want and not hasattr(env, "task"):
            raise DatasetError(f"{npz}: made for env {manifest.get('env')!r} (horizon {manifest.get('horizon')}, "
                               f"hash {str(manifest.get('env_hash'))[:12]}), not for this {type(env).__name__} "
                               f"(horizon {env.horizon}, hash {want[:12]})")
        if manifest.get("env_hash") != want:
            raise DatasetError(
                f"{npz}: made for env {manifest.get('env')!r} (horizon {manifest.get('horizon')}, grid "
                f"{manifest.get('grid')}, hash {str(manifest.get('env_hash'))[:12]}), not for this env "
                f"{env.name!r} (horizon {env.horizon}, grid {[env.task.nx, env.task.ny]}, hash {want[:12]}): "
                "regenerate it with experiments/experts.py")
        if env.obs_mode == "image" and "images" not in manifest.get("arrays", {}):
            raise DatasetError(f"{npz}: a state-mode dataset has no images; the env is in image mode")
    if not npz.exists():
        raise DatasetError(f"{npz}: data file not found")
    size = npz.stat().st_size
    if "npz_bytes" in manifest and size != manifest["npz_bytes"]:
        raise DatasetError(f"{npz}: truncated or overwritten: {size} bytes, the manifest says {manifest['npz_bytes']}")
    arrays = read_npz(npz, manifest.get("arrays", {}), DatasetError, verify)
    check_arrays(arrays, manifest, str(npz))
    meta = {k: v for k, v in manifest.items() if k not in ("arrays", "npz_bytes")}
    return Dataset(arrays=arrays, meta=meta)


# (leading axes after J: "T" horizon, "T+1" observations, "" none; dtype; value check)
_LAYOUT = {
    "obs": ("T+1", "float32", "finite"), "images": ("T+1", "uint8", None), "actions": ("T", "float32", "unit"),
    "rewards": ("T", "float32", "finite"), "terminated": ("T", "bool", None), "truncated": ("T", "bool", None),
    "performance": ("T", "float32", "finite"), "normalized_perf": ("T", "float32", "finite"),
    "particle_q": ("T", "float32", "finite"), "particle_qd": ("T", "float32", "finite"),
    "picker_q": ("T", "float32", "finite"), "held": ("T", "int32", None), "inv_mass": ("", "float32", "finite"),
}
REQUIRED = tuple(k for k in _LAYOUT if k != "images")  # a task's dataset: with the simulator states for RSI
TRANSITION_KEYS = ("obs", "actions", "rewards", "terminated", "truncated")
"""What a ``kind: transitions`` dataset holds (a test env's, :func:`from_transitions`: no simulator)."""


def required_arrays(manifest: dict) -> tuple[str, ...]:
    return TRANSITION_KEYS if manifest.get("kind") == "transitions" else REQUIRED


def check_arrays(arrays: dict[str, np.ndarray], manifest: dict, source: str) -> None:
    """Every array's episode (and time) axis against the manifest's ``episodes`` / ``horizon``,
    its dtype, and its values (actions in [-1, 1], finite floats): one-line DatasetError naming
    ``source`` and the array. A generated dataset always passes; this catches edited files, whose
    sha256 and manifest may have been rewritten to match."""
    required = required_arrays(manifest)
    missing = [k for k in required if k not in arrays]
    if missing:
        raise DatasetError(f"{source}: array {missing[0]} is missing (a dataset holds {', '.join(required)})")
    j, t = manifest.get("episodes"), manifest.get("horizon")
    if not isinstance(j, int) or not isinstance(t, int) or j < 1 or t < 1:
        raise DatasetError(f"{source}: the manifest's episodes ({j!r}) and horizon ({t!r}) must be integers >= 1")
    for k, v in arrays.items():
        axes, dtype, values = _LAYOUT.get(k, ("", None, None))  # model.<field>: [J, ...]
        want = (j,) + {"T": (t,), "T+1": (t + 1,), "": ()}[axes]
        if v.shape[:len(want)] != want:
            raise DatasetError(f"{source}: array {k} has leading shape {v.shape[:len(want)]}, expected {want} "
                               f"(episodes {j}, horizon {t} in the manifest): the arrays do not belong together")
        if dtype is not None and str(v.dtype) != dtype:
            raise DatasetError(f"{source}: array {k} is {v.dtype}, expected {dtype}")
        if values is not None and not np.all(np.isfinite(v)):
            raise DatasetError(f"{source}: array {k} holds {int(np.sum(~np.isfinite(v)))} non-finite values")
        if values == "unit" and v.size and float(np.max(np.abs(v))) > 1.0:
            raise DatasetError(f"{source}: array {k} has values up to {float(np.max(np.abs(v))):.4g} in magnitude; "
                               "actions must be in [-1, 1]")
    if "particle_q" not in required:
        return
    n = arrays["particle_q"].shape[2] if arrays["particle_q"].ndim > 2 else -1
    for k, have in (("particle_qd", arrays["particle_qd"].shape[2:3]), ("inv_mass", arrays["inv_mass"].shape[1:2])):
        if have != (n,):
            raise DatasetError(f"{source}: array {k} is for {have} particles, particle_q for {n}")
    held = arrays["held"]
    if held.size and (held.min() < -1 or held.max() >= n):
        raise DatasetError(f"{source}: array held has particle indices outside -1..{n - 1}")


# ------------------------------------------------------------------------------------------
# RSI references
# ------------------------------------------------------------------------------------------


def rsi_demos(data: Dataset, max_episodes: int | None = None, nx: int | None = None,
              ny: int | None = None) -> Demos:
    """The :class:`~dmfd_jax.tasks.base.Demos` pytree (device arrays) of a dataset, optionally
    only its first ``max_episodes`` episodes (RSI states are [J, T, N, 3] x 2: a large dataset
    may not fit next to a replay buffer)."""
    a = data.arrays
    j = data.episodes if max_episodes is None else min(int(max_episodes), data.episodes)
    nx, ny = (nx, ny) if nx is not None else tuple(data.meta["grid"])
    model = Model(**{k.split(".", 1)[1]: jnp.asarray(v[:j]) for k, v in a.items() if k.startswith("model.")},
                  nx=int(nx), ny=int(ny))
    return Demos(particle_q=jnp.asarray(a["particle_q"][:j]), particle_qd=jnp.asarray(a["particle_qd"][:j]),
                 inv_mass=jnp.asarray(a["inv_mass"][:j]), picker_q=jnp.asarray(a["picker_q"][:j]),
                 held=jnp.asarray(a["held"][:j]), model=model, obs=jnp.asarray(a["obs"][:j]))


def with_demos(params: EnvParams, data: Dataset, max_episodes: int | None = None,
               env: TaskEnv | None = None) -> EnvParams:
    """``params`` with RSI references from ``data`` (checked against ``env`` when given)."""
    if env is not None and data.meta.get("env_hash") != env_hash(env):
        raise DatasetError(f"dataset for {data.meta.get('env')!r} (horizon {data.meta.get('horizon')}) does not "
                           f"match env {env.name!r} (horizon {env.horizon})")
    return params.replace(demos=rsi_demos(data, max_episodes))


__all__ = ["FORMAT_VERSION", "Dataset", "DatasetError", "check_arrays", "env_hash", "generate", "load", "rsi_demos",
           "from_transitions", "save", "summary", "with_demos"]
