"""The tasks' hand-engineered experts and their demonstration datasets, as a Python API that needs
neither the trainer nor the Makefile.

    from dmfd_jax import experts
    data = experts.rollout("straighten_rope", episodes=64, seed=0)          # a demos.Dataset (NumPy)
    data.final_normalized_performance                                        # p_hat(H) per episode [64]
    t = data.transitions()                                                   # flat obs, action, reward, next_obs, done
    experts.save(data, "data/demos/rope_64")                                 # rope_64.npz + rope_64.json
    data = experts.load("data/demos/rope_64")                                # checked against its manifest

    # behaviour cloning in your own code: regress t["action"] [J T, A] on t["obs"] [J T, D]

``rollout`` runs the task's expert (a jit-compiled, batched policy, ``batch`` episodes at a time)
from bank resets and returns a :class:`~dmfd_jax.data.demos.Dataset`: plain NumPy arrays plus a metadata
dict (the array table is in :mod:`dmfd_jax.data.demos`). ``obs_mode="image"`` adds the camera images
(uint8 [J, T + 1, S, S, 3]). A saved dataset is an uncompressed ``.npz`` (no pickle, readable with
``numpy.load`` alone) beside a JSON manifest holding each array's shape, dtype and sha256 and the
hash of the env it was made for; :func:`load` checks them (and, given ``env``, that the dataset fits
that env) and raises :class:`~dmfd_jax.data.demos.DatasetError` with one clear line otherwise.

This module wraps :mod:`dmfd_jax.data.demos` (generation and storage) and :func:`dmfd_jax.env.make`;
``experiments/experts.py`` (``make experts``, ``dmfd-experts``) is the command-line form.
"""

from __future__ import annotations

import numbers

import jax

from . import env as _env
from .data import demos as _demos
from .data.demos import Dataset, DatasetError, load, save, summary

# Expert p_hat(H) the paper reports (reference_setup.md), for comparison only.
PAPER_EXPERT = {"straighten_rope": 0.829, "cloth_fold": 0.706, "cloth_fold_diag_pinned": 0.906,
                "cloth_fold_diag": 0.927}


def default_batch(episodes: int) -> int:
    """Episodes simulated at once: up to 100 on a GPU, 8 on the CPU (as ``experiments/experts.py``)."""
    return max(1, min(int(episodes), 100 if jax.default_backend() == "gpu" else 8))


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def rollout(name: str, episodes: int, obs_mode: str = "state", seed: int = 0, *, batch: int | None = None,
            horizon: int | None = None, backend: str = "warp", bank_size: int | None = None, cache_dir=None,
            overrides: dict | None = None, progress=None) -> Dataset:
    """``episodes`` full-horizon episodes of task ``name``'s expert as a :class:`Dataset`.

    ``seed`` (int) draws the initial states (same seed, same dataset on the CPU backend); ``batch``
    episodes run at once (default :func:`default_batch`); ``horizon``, ``backend``, ``bank_size``,
    ``cache_dir`` and ``overrides`` go to :func:`dmfd_jax.env.make`; ``progress(done, total,
    seconds)`` is called after each batch."""
    episodes = _positive_int("episodes", episodes)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    batch = default_batch(episodes) if batch is None else _positive_int("batch", batch)
    env, params = _env.make(name, num_envs=batch, obs_mode=obs_mode, horizon=horizon, bank_size=bank_size,
                            cache_dir=cache_dir, backend=backend, overrides=overrides)
    return _demos.generate(env, params, jax.random.key(int(seed)), episodes, progress=progress)


__all__ = ["PAPER_EXPERT", "Dataset", "DatasetError", "default_batch", "load", "rollout", "save",
           "summary"]
