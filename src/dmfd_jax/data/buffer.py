"""Functional replay buffer (flashbax/optax style): ``make_buffer(...)`` returns a NamedTuple of
pure functions ``(init, add, sample)`` over a :class:`BufferState` pytree of device arrays.

* One pytree for demos and online data, with a per-row ``is_demo`` flag (the reference's single
  FIFO ring buffer pre-filled with all demo transitions in episode order).
* Explicit next observations (``next_obs``), images stored as uint8 (4x less memory than float).
* FIFO: once full, new rows overwrite the oldest (demos first). ``protect_demos=True`` keeps the
  demo rows forever (the ring then runs over the rows after them).
* Random-shift augmentation at sample time (the reference's ``ReplicationPad2d(pad)`` +
  ``RandomCrop(H)``): obs and next_obs images get independent draws; one offset for the whole batch
  (torchvision's behaviour in the reference) or, with ``per_sample_crop``, one per row.

Everything is jit/vmap-safe; ``add`` takes a batch with a leading row axis [n, ...].
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from ..types import Transition


@struct.dataclass
class BufferState:
    """data: :class:`Transition` with leading axis [capacity]; ptr: [] int32 next write offset inside
    the ring [protected, capacity); size: [] int32 filled rows; protected: [] int32 rows at the front
    that are never overwritten (demos under ``protect_demos``)."""

    data: Transition
    ptr: jnp.ndarray
    size: jnp.ndarray
    protected: jnp.ndarray


class Buffer(NamedTuple):
    init: Any  # (example_row: Transition, demos: Transition | None) -> BufferState
    add: Any  # (state, batch: Transition [n, ...]) -> state
    sample: Any  # (state, key, n) -> Transition [n, ...]
    capacity: int


def random_shift(key, images, pad: int, per_sample: bool = False):
    """Replicate-pad ``images`` uint8 [B, H, W, C] by ``pad`` and crop back to [H, W] at a random
    offset in {0..2 pad}^2: the same offset for the batch, or one per image with ``per_sample``."""
    if pad <= 0:
        return images
    b, h, w, c = images.shape
    padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    if per_sample:
        off = jax.random.randint(key, (b, 2), 0, 2 * pad + 1)
        crop = lambda im, o: jax.lax.dynamic_slice(im, (o[0], o[1], 0), (h, w, c))  # noqa: E731
        return jax.vmap(crop)(padded, off)
    off = jax.random.randint(key, (2,), 0, 2 * pad + 1)
    return jax.lax.dynamic_slice(padded, (0, off[0], off[1], 0), (b, h, w, c))


def make_buffer(capacity: int, *, protect_demos: bool = False, crop_pad: int = 2,
                per_sample_crop: bool = False) -> Buffer:
    """``capacity`` rows; see the module docstring for the options."""
    if capacity <= 0:
        raise ValueError(f"buffer capacity must be > 0, got {capacity}")

    def init(example: Transition, demos: Transition | None = None) -> BufferState:
        """``example``: one row without a leading axis (shapes/dtypes); ``demos``: rows [N, ...] to
        pre-fill (the last ``capacity`` are kept when N > capacity)."""
        data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
        zero = jnp.zeros((), jnp.int32)
        state = BufferState(data=data, ptr=zero, size=zero, protected=zero)
        if demos is None:
            return state
        n = jax.tree.leaves(demos)[0].shape[0]
        if protect_demos and n >= capacity:
            raise ValueError(f"protect_demos needs capacity ({capacity}) > number of demo rows ({n})")
        state = add(state, demos)
        if protect_demos:
            state = state.replace(protected=jnp.asarray(n, jnp.int32), ptr=zero)
        return state

    def add(state: BufferState, batch: Transition) -> BufferState:
        n = jax.tree.leaves(batch)[0].shape[0]
        if n > capacity:  # only the newest rows can survive (static shapes: slice first)
            batch = jax.tree.map(lambda x: x[n - capacity:], batch)
            n = capacity
        ring = capacity - state.protected
        idx = state.protected + (state.ptr + jnp.arange(n, dtype=jnp.int32)) % ring
        data = jax.tree.map(lambda buf, x: buf.at[idx].set(x.astype(buf.dtype)), state.data, batch)
        return state.replace(data=data, ptr=(state.ptr + n) % ring,
                             size=jnp.minimum(state.size + n, capacity).astype(jnp.int32))

    def sample(state: BufferState, key, n: int) -> Transition:
        """``n`` rows uniformly (with replacement) from the filled part, images shifted."""
        k_idx, k_obs, k_next = jax.random.split(key, 3)
        idx = jax.random.randint(k_idx, (n,), 0, jnp.maximum(state.size, 1))
        batch = jax.tree.map(lambda x: x[idx], state.data)
        if batch.obs.image is not None and crop_pad > 0:
            batch = batch.replace(
                obs=batch.obs.replace(image=random_shift(k_obs, batch.obs.image, crop_pad, per_sample_crop)),
                next_obs=batch.next_obs.replace(
                    image=random_shift(k_next, batch.next_obs.image, crop_pad, per_sample_crop)))
        return batch

    return Buffer(init=init, add=add, sample=sample, capacity=capacity)


def example_row(batch: Transition) -> Transition:
    """Row 0 of a batch (a shape/dtype template for :func:`Buffer.init`)."""
    return jax.tree.map(lambda x: x[0], batch)
