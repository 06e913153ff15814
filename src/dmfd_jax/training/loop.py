"""The outer training loop (Brax's shape): :func:`train` initialises or resumes the seeds' runner state, then
runs the :class:`~dmfd_jax.training.trainer.Trainer`'s jitted chunks and, between them, logs, evaluates and
checkpoints, with ``progress_fn`` / ``on_eval`` callbacks; :func:`check_resume` checks a checkpoint folder
before anything is written. Everything here runs on the host between the compiled programs of
:mod:`dmfd_jax.training.trainer`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import numpy as np

from ..agents.dmfd import policy_params
from ..stats import describe as episode_stats
from ..types import Transition
from .config import RESUMABLE_FIELDS, TrainConfig, config_from_dict, config_to_dict, num_chunks
from .parallel import put_replicated, put_seeds, resolve_num_devices, seed_sharding
from .trainer import RunnerState, Trainer, eval_keys, jitted_train, make_train, seed_keys


class TrainResult(NamedTuple):
    runner: RunnerState  # batched over seeds
    history: list  # eval records
    chunks_done: int
    metrics: dict  # the last chunk's train metrics (mean over seeds)


def _host_scalars(tree) -> dict:
    """Mean over seeds of every metric; per-seed values kept for p_hat."""
    out = {}
    for k, v in jax.device_get(tree).items():
        v = np.asarray(v)
        out[k] = float(v.mean())
    return out


def _shape_of(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype)


def _check_resume_devices(saved_cfg: dict, directory: str, c: TrainConfig) -> None:
    """One-line CheckpointError when the checkpoint split the seeds over another device count
    (see RESUMABLE_FIELDS: the split changes per-seed results in the last bits)."""
    from .checkpoint import CheckpointError

    saved = saved_cfg.get("num_devices") or 1  # saved before sharding existed: one device
    if saved != c.num_devices:
        raise CheckpointError(f"checkpoint in {directory} split the {c.num_seeds} seeds over {saved} "
                              f"device(s), this run over {c.num_devices}: a resume keeps the split (it changes "
                              f"results in the last bits); set num_devices={saved}, or use another run_dir or "
                              "--no-resume")


def _upgrade(saved: dict) -> dict:
    """A checkpoint's config as this code writes one: a field added since the run was saved takes its
    default (config_from_dict), which keeps the saved run's behaviour, so the comparison sees no change."""
    return config_to_dict(config_from_dict(saved))


def check_resume(config: TrainConfig, directory: str):
    """What a run of ``config`` would resume from in the checkpoint folder ``directory``, checked
    before anything is written (:func:`dmfd_jax.training.checkpoint.plan_resume`: the newest complete
    checkpoint verifies and matches the config and device count); one-line CheckpointError
    otherwise. ``config.resume`` off: nothing to check."""
    from .checkpoint import ResumePlan, plan_resume, read_saved_config

    if not config.resume:
        return ResumePlan(None, [], [])
    c = dataclasses.replace(config, num_devices=resolve_num_devices(config.num_devices, config.num_seeds))
    plan = plan_resume(directory, config_to_dict(c), ignore=RESUMABLE_FIELDS + ("num_devices",), upgrade=_upgrade)
    if plan.step is not None:
        import os

        _check_resume_devices(read_saved_config(os.path.join(directory, str(plan.step))), directory, c)
    return plan


def _crossed(prev_steps: int, steps: int, every: int) -> bool:
    return every > 0 and steps // every > prev_steps // every


def train(config: TrainConfig, env, params, demos: Transition | None, *, eval_env=None, logger=None,
          checkpointer=None, stop_after_chunks: int | None = None, trainer: Trainer | None = None,
          progress_fn=None, on_eval=None) -> TrainResult:
    """The outer loop: init (or resume), then chunks; between chunks log, evaluate and checkpoint.

    * ``trainer``: the compiled programs to use (:func:`~dmfd_jax.training.trainer.jitted_train`; None: new
      ones). Runs that hand the same trainer share its programs (a run and its resumption in one process compile once).
    * ``progress_fn(env_steps, metrics)`` after every chunk, with its train metrics (mean over seeds).
    * ``on_eval(env_steps, runner) -> dict | None`` replaces the built-in evaluation at the evaluation
      points (every ``eval_every`` env steps and after the last chunk): the dict it returns, if any, is
      logged and goes to the history. The built-in one runs ``eval_env`` from ``eval_keys(config, chunk)``.
    * ``stop_after_chunks`` stops early (as an interruption would; used by the resume test)."""
    # the device count actually used goes into the checkpoints' config (a resume must keep it)
    c = dataclasses.replace(config, num_devices=resolve_num_devices(config.num_devices, config.num_seeds))
    demos_arg = demos if c.use_demos else None
    make_train(c, env, params, demos_arg, eval_env)  # checks (cheap, before anything compiles)
    if trainer is None:
        trainer = jitted_train(c, env, eval_env)
    elif not trainer.serves(c, env, eval_env):
        raise ValueError("train(): the trainer was built for another configuration, env or eval env")
    init_v, chunk_v, eval_v = trainer.init, trainer.train_chunk, trainer.evaluate
    mesh = trainer.mesh
    # Params placed once on the mesh: a host (or device-0) array would otherwise be copied to every
    # device at each chunk. Seed keys are split like the runner state they seed. Demos only feed
    # init: copied to the devices for that call alone (they can be GBs of images; the buffers keep them).
    params = put_replicated(params, mesh)
    keys = put_seeds(seed_keys(c), mesh)
    total_chunks = num_chunks(c)
    start_chunk = 0
    runner = None
    if checkpointer is not None and c.resume and checkpointer.latest_step() is not None:
        _check_resume_devices(checkpointer.read_config(), checkpointer.directory, c)
        target = jax.eval_shape(init_v, keys, params, jax.tree.map(_shape_of, demos_arg))
        runner, saved_cfg, step = checkpointer.restore(target, config=config_to_dict(c), sharding=seed_sharding(mesh),
                                                       ignore=RESUMABLE_FIELDS + ("num_devices",), upgrade=_upgrade)
        start_chunk = step // c.chunk_env_steps
        if logger is not None:
            logger.message(f"resumed from checkpoint at env step {step} ({checkpointer.directory})")
    if runner is None:
        runner = init_v(keys, params, put_replicated(demos_arg, mesh))
    if logger is not None and mesh.size > 1:
        logger.message(f"{c.num_seeds} seeds split over {mesh.size} devices ({c.num_seeds // mesh.size} per device)")
    history: list = []
    if logger is not None:
        logger.start(total=total_chunks * c.chunk_env_steps, initial=start_chunk * c.chunk_env_steps)
    t_last = time.perf_counter()
    chunks_done = start_chunk
    m: dict = {}
    for chunk in range(start_chunk, total_chunks):
        if stop_after_chunks is not None and chunks_done - start_chunk >= stop_after_chunks:
            break
        runner, metrics = chunk_v(runner, params)
        chunks_done = chunk + 1
        steps = chunks_done * c.chunk_env_steps
        prev = steps - c.chunk_env_steps
        m = _host_scalars(metrics)  # blocks until the chunk is done
        dt = time.perf_counter() - t_last
        t_last = time.perf_counter()
        m["env_steps_per_s"] = c.chunk_env_steps * c.num_seeds / dt
        m["updates_per_s"] = c.chunk_env_steps * c.updates_per_step * c.num_seeds / dt
        last = chunks_done == total_chunks
        if _crossed(prev, steps, c.eval_every) or last:
            if on_eval is None:
                ev = jax.device_get(eval_v(runner, put_seeds(eval_keys(c, chunk), mesh), params))
                phat = np.asarray(ev["normalized_performance"])  # [seeds, episodes]
                rec = {"env_steps": steps, **{f"eval_{k}": v for k, v in episode_stats(phat).items()},
                       "eval_return": float(np.mean(ev["return"])),
                       "eval_seed_means": [float(x) for x in phat.mean(axis=1)],
                       # every episode, so Table I's pooled quartiles can be made from the log alone
                       "eval_phat": [[float(x) for x in row] for row in phat]}
            else:
                rec = on_eval(steps, runner)
            if rec is not None:
                history.append(rec)
                if logger is not None:
                    logger.log(steps, rec, kind="eval")
        if logger is not None:
            logger.log(steps, m, kind="train")
            logger.advance(c.chunk_env_steps, m)
        if progress_fn is not None:
            progress_fn(steps, m)
        if checkpointer is not None and (_crossed(prev, steps, c.checkpoint_every) or last):
            checkpointer.save(steps, runner, config_to_dict(c), policy=policy_params(runner.agent))
    if logger is not None:
        logger.finish()
    return TrainResult(runner=runner, history=history, chunks_done=chunks_done, metrics=m)
