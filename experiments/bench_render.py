"""Frames/s of the batched renderer per task and batch size.

    python experiments/bench_render.py                       # B in {1, 1024, 4096}, all tasks
    python experiments/bench_render.py --batch 1 8 --tasks rope cloth_fold
    python experiments/bench_render.py --accel brute --batch 1   # the no-acceleration baseline

Each (task, batch) is jitted, warmed up, then timed ``repeats`` times with block_until_ready;
the median is reported. Records ``{device, task, batch, frames_per_s, ...}`` are merged into
``experiments/results/bench_render_<device>.json`` (device = "cpu" or the GPU name), replacing
earlier records of the same configuration.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import tyro

from dmfd_jax.provenance import device_name
from dmfd_jax.render import cloth_fold_camera, diagonal_camera, make_scene, render, rope_camera
from dmfd_jax.sim.model import flat_grid_positions

TASKS = ("rope", "cloth_fold", "diagonal")


@dataclasses.dataclass(frozen=True)
class Config:
    batch: tuple[int, ...] = (1, 1024, 4096)
    """batch sizes (envs rendered per call)"""
    tasks: tuple[str, ...] = TASKS
    """scenes: rope (41 particles, top-down), cloth_fold (grid x grid cloth, oblique),
    diagonal (grid x grid cloth on a table with the pin box, far oblique)"""
    height: int = 32
    width: int = 32
    supersample: int = 4
    """rays per pixel side"""
    grid: int = 40
    """cloth particles per side"""
    accel: str = "raster"
    """raster (default) or brute (every primitive per sample)"""
    repeats: int = 10
    warmup: int = 2
    out_dir: str = "experiments/results"
    """where bench_render_<device>.json goes; empty string: do not write"""
    env_tasks: tuple[str, ...] = ("cloth_fold", "cloth_fold_diag")
    """tasks whose whole env step is timed in state and in image mode (image_over_state); () = skip"""
    env_batch: tuple[int, ...] = (1024,)
    """batch sizes of the env-step comparison"""
    env_steps: int = 20
    """env steps per timed block of the env-step comparison"""


def make_task(task: str, batch: int, grid: int, key):
    """A batch of crumpled (random) states of one task's scene and its reference camera."""
    if task == "rope":
        s = jnp.linspace(0.0, 1.0, 41)
        phase = jax.random.uniform(key, (batch, 1), minval=0.0, maxval=2 * math.pi)
        amp = jax.random.uniform(jax.random.fold_in(key, 1), (batch, 1), minval=0.02, maxval=0.15)
        q = jnp.stack([jnp.broadcast_to(0.5 * s - 0.25, (batch, 41)), jnp.full((batch, 41), 0.0125),
                       amp * jnp.sin(2 * math.pi * s + phase)], -1)
        pk = jnp.broadcast_to(jnp.array([[0.1, 0.1, 0.04], [-0.1, 0.1, -0.04]]), (batch, 2, 3))
        return make_scene(q, 41, 1, picker_q=pk, picker_radius=0.02), rope_camera()
    side = 0.5 if task == "cloth_fold" else 0.744
    height = 0.005 if task == "cloth_fold" else 0.105
    base = jnp.asarray(flat_grid_positions(grid, grid, side / (grid - 1), side / (grid - 1), height))
    noise = jax.random.normal(key, (batch, grid * grid, 3)) * jnp.array([0.004, 0.0, 0.004])
    lift = jnp.abs(jax.random.normal(jax.random.fold_in(key, 2), (batch, grid * grid))) * 0.02
    q = (base + noise).at[..., 1].add(lift)
    if task == "cloth_fold":
        pk = jnp.broadcast_to(jnp.array([[-0.25, 0.1, 0.1], [-0.25, 0.1, -0.1]]), (batch, 2, 3))
        return make_scene(q, grid, grid, picker_q=pk, picker_radius=0.05), cloth_fold_camera()
    pk = jnp.broadcast_to(jnp.array([[-0.372, 0.15, 0.0]]), (batch, 1, 3))
    boxes = [((0.0, 0.0, 0.0), (0.8, 0.1, 0.8)), ((0.25, 0.12, -0.25), (0.1, 0.04, 0.1))]
    return (make_scene(q, grid, grid, picker_q=pk, picker_radius=0.05, boxes=boxes,
                       box_color=[(0.55, 0.45, 0.35), (0.3, 0.3, 0.35)]), diagonal_camera())


def bench_one(cfg: Config, task: str, batch: int) -> dict:
    scene, camera = make_task(task, batch, cfg.grid, jax.random.key(batch))
    fn = jax.jit(lambda s: render(s, camera, cfg.height, cfg.width, cfg.supersample, accel=cfg.accel))
    for _ in range(cfg.warmup):
        fn(scene).block_until_ready()
    times = []
    for _ in range(cfg.repeats):
        t0 = time.perf_counter()
        fn(scene).block_until_ready()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"device": device_name(slug=False), "task": task, "batch": batch, "frames_per_s": batch / med,
            "height": cfg.height, "width": cfg.width, "supersample": cfg.supersample,
            "grid": cfg.grid if task != "rope" else 41, "accel": cfg.accel, "median_s": med}


def env_step_rate(task: str, obs_mode: str, batch: int, steps: int, repeats: int, cache_dir: str) -> float:
    """Env-steps/s of the whole jitted env.step (simulator + observation; image mode also renders the
    32x32 observation), ``steps`` steps per timed block after a warm-up, median over ``repeats``."""
    from dmfd_jax.env import make

    env, params = make(task, num_envs=batch, obs_mode=obs_mode, bank_size=8, cache_dir=cache_dir)
    state, ts = env.reset(jax.random.key(0), params)
    act = jax.random.uniform(jax.random.key(1), (batch, env.action_dim), minval=-1.0, maxval=1.0)
    step = jax.jit(lambda st: env.step(jax.random.key(2), st, act, params))

    def block(st):
        for _ in range(steps):
            st, ts = step(st)
        jax.block_until_ready(ts.reward)
        return st

    state = block(state)  # compile + warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = block(state)
        times.append(time.perf_counter() - t0)
    return batch * steps / statistics.median(times)


def bench_env(cfg: Config, task: str, batch: int, cache_dir: str) -> dict:
    rates = {m: env_step_rate(task, m, batch, cfg.env_steps, max(3, cfg.repeats // 3), cache_dir)
             for m in ("state", "image")}
    return {"device": device_name(slug=False), "task": task, "batch": batch, "kind": "env_step",
            "state_env_steps_per_s": rates["state"], "image_env_steps_per_s": rates["image"],
            "image_over_state": rates["image"] / rates["state"], "env_steps_per_block": cfg.env_steps}


def _key(r: dict) -> tuple:
    return tuple(r.get(k) for k in ("task", "batch", "height", "width", "supersample", "grid", "accel", "kind"))


def main(cfg: Config) -> list[dict]:
    for t in cfg.tasks:
        if t not in TASKS:
            raise ValueError(f"unknown task {t!r}; expected one of {TASKS}")
    records = []
    print(f"{'device':<24} {'task':<11} {'batch':>6} {'frames/s':>12} {'median ms':>10}")
    for task in cfg.tasks:
        for b in cfg.batch:
            r = bench_one(cfg, task, b)
            records.append(r)
            print(f"{r['device']:<24} {task:<11} {b:>6} {r['frames_per_s']:>12.1f} "
                  f"{1e3 * r['median_s']:>10.2f}", flush=True)
    if cfg.env_tasks:
        import tempfile

        print(f"{'device':<24} {'task':<16} {'batch':>6} {'state steps/s':>14} {'image steps/s':>14} {'ratio':>6}")
        with tempfile.TemporaryDirectory() as cache:
            for task in cfg.env_tasks:
                for b in cfg.env_batch:
                    r = bench_env(cfg, task, b, cache)
                    records.append(r)
                    print(f"{r['device']:<24} {task:<16} {b:>6} {r['state_env_steps_per_s']:>14.1f} "
                          f"{r['image_env_steps_per_s']:>14.1f} {r['image_over_state']:>6.2f}", flush=True)
    if cfg.out_dir:
        dev = re.sub(r"[^A-Za-z0-9._-]+", "_", device_name(slug=False))
        path = Path(cfg.out_dir) / f"bench_render_{dev}.json"
        old = json.loads(path.read_text()) if path.exists() else []
        new_keys = {_key(r) for r in records}
        merged = [r for r in old if _key(r) not in new_keys] + records
        os.makedirs(path.parent, exist_ok=True)
        path.write_text(json.dumps(merged, indent=1))
        print(f"wrote {path}")
    return records


if __name__ == "__main__":
    main(tyro.cli(Config))
