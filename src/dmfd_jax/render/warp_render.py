"""The batched Warp renderer as one jit-able JAX op (the render package's only bridge user).

All launches of a frame (two raster passes over (env, primitive), one shading pass over
(env, pixel)) run inside one ``jax_callable``, so a batch of frames costs one custom call and,
on a GPU, one Warp graph replay. The per-sample depth and primitive-id buffers are declared as
extra outputs so JAX owns all memory (nothing is allocated inside, which graph capture needs).
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np
import warp as wp

from .. import warp_bridge
from . import kernels as K
from .camera import Camera
from .scene import Scene, Style, check_scene

ACCELS = ("raster", "brute")

_A1F = wp.array(dtype=float)
_A2V = wp.array2d(dtype=wp.vec3)
_A3F = wp.array3d(dtype=float)
_A3I = wp.array3d(dtype=wp.int32)
_A4U8 = wp.array4d(dtype=wp.uint8)


@functools.lru_cache(maxsize=64)
def _render_callable(nx: int, ny: int, rope_radius: float, picker_radius: float, style: Style,
                     num_pickers: int, num_boxes: int, ss: int, accel: str, graph_mode: str):
    warp_bridge.init()  # before any Warp object is built, so Warp starts quietly
    is_rope = 1 if ny == 1 else 0
    num_prims = nx - 1 if is_rope else 2 * (nx - 1) * (ny - 1)
    brute = 1 if accel == "brute" else 0
    v3 = lambda c: wp.vec3(*(float(x) for x in c))
    light = np.asarray(style.light_dir, np.float64)
    light = v3(light / np.linalg.norm(light))
    colors = [v3(style.cloth_front), v3(style.cloth_back), v3(style.rope), v3(style.picker),
              v3(style.floor_a), v3(style.floor_b), v3(style.sky)]

    def render_frame(
        q: _A2V, picker_q: _A2V, box_center: _A2V, box_half: _A2V, box_color: _A2V,
        cam: _A2V, tan_half: _A1F,
        depth: _A3F, prim: _A3I, image: _A4U8,
    ):
        # every argument has the env axis first: CPU frames split the batch over threads
        warp_bridge.over_env_slices(render_envs, (q, picker_q, box_center, box_half, box_color, cam, tan_half,
                                                  depth, prim, image))

    def render_envs(q, picker_q, box_center, box_half, box_color, cam, tan_half, depth, prim, image):
        num_envs = q.shape[0]
        if not brute:
            # RASTERISE: nearest distance, then nearest primitive, per sample
            depth.fill_(K.INF)
            prim.fill_(K.NO_PRIM)
            for pass_id in (0, 1):
                wp.launch(K.raster_kernel, dim=(num_envs, num_prims),
                          inputs=[q, cam, tan_half, nx, is_rope, rope_radius, pass_id],
                          outputs=[depth, prim])
        # SHADE + DOWNSAMPLE
        wp.launch(K.shade_kernel, dim=(num_envs, image.shape[1], image.shape[2]),
                  inputs=[q, picker_q, box_center, box_half, box_color, cam, tan_half, depth, prim,
                          num_pickers, num_boxes, nx, is_rope, rope_radius, picker_radius, ss,
                          brute, num_prims, *colors, float(style.floor_tile), light,
                          float(style.ambient)],
                  outputs=[image])

    return warp_bridge.callable_(render_frame, num_outputs=3, graph_mode=graph_mode)


def _check_size(name: str, value, lo: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {value!r}")
    return int(value)


def camera_arrays(camera: Camera, num_envs: int):
    """Per-env camera rows [E, 4, 3] = (position, right, up, forward) and tan(fov_y / 2) [E]."""
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a dmfd_jax.render.Camera, got {type(camera).__name__}")
    pos = jnp.asarray(camera.position, jnp.float32)
    ang = jnp.asarray(camera.angle, jnp.float32)
    fov = jnp.asarray(camera.fov_y, jnp.float32)
    for name, x, tail in (("camera.position", pos, (3,)), ("camera.angle", ang, (3,)),
                          ("camera.fov_y", fov, ())):
        if tuple(x.shape) not in ((*tail,), (num_envs, *tail)):
            raise ValueError(f"{name} must have shape {tail} or [E={num_envs}, *{tail}], "
                             f"got {tuple(x.shape)}")
    right, up, fwd = camera.basis()
    rows = jnp.stack(jnp.broadcast_arrays(pos, right, up, fwd), axis=-2)
    rows = jnp.broadcast_to(rows, (num_envs, 4, 3)).astype(jnp.float32)
    tan_half = jnp.broadcast_to(jnp.tan(0.5 * fov), (num_envs,)).astype(jnp.float32)
    return rows, tan_half


def _at_least_one(x: jnp.ndarray) -> jnp.ndarray:
    # Warp kernels need a non-empty array; the real count is passed alongside.
    if x.shape[1] > 0:
        return x
    return jnp.zeros((x.shape[0], 1, 3), jnp.float32)


def render(scene: Scene, camera: Camera, height: int = 32, width: int = 32, supersample: int = 4,
           accel: str = "raster", graph_mode: str | None = None) -> jnp.ndarray:
    """RGB frames uint8 [E, height, width, 3] of a batch of scenes (row 0 at the top).

    ``supersample`` S casts S x S rays per pixel and averages them (anti-aliasing).
    ``camera`` leaves may have a leading env axis (per-env cameras) or not (shared).
    ``accel``: "raster" (default, see kernels.py) or "brute" (every primitive per sample; a
    slow baseline for benchmarks). Sizes and ``accel`` are static under jit.
    """
    check_scene(scene)
    h = _check_size("height", height)
    w = _check_size("width", width)
    ss = _check_size("supersample", supersample)
    if accel not in ACCELS:
        raise ValueError(f"accel must be one of {ACCELS}, got {accel!r}")
    e = scene.num_envs
    cam, tan_half = camera_arrays(camera, e)
    if not math.isfinite(scene.rope_radius) or not math.isfinite(scene.picker_radius):
        raise ValueError("scene radii must be finite")
    num_pickers = int(scene.picker_q.shape[1])
    num_boxes = int(scene.box_center.shape[1])
    fn = _render_callable(scene.nx, scene.ny, float(scene.rope_radius), float(scene.picker_radius),
                          scene.style, num_pickers, num_boxes, ss, accel,
                          graph_mode or warp_bridge.default_graph_mode())
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    sample_dims = (e, h * ss, w * ss) if accel == "raster" else (e, 1, 1)
    dims = {"depth": sample_dims, "prim": sample_dims, "image": (e, h, w, 3)}
    out = fn(f32(scene.particle_q), _at_least_one(f32(scene.picker_q)),
             _at_least_one(f32(scene.box_center)), _at_least_one(f32(scene.box_half)),
             _at_least_one(f32(scene.box_color)), cam, tan_half, output_dims=dims)
    return out[2]


__all__ = ["render", "camera_arrays", "ACCELS"]
