"""Replay buffer: add/sample, FIFO wrap-around, demo pre-fill and protection, random-shift crops."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmfd_jax.data.buffer import Transition, example_row, make_buffer, random_shift
from dmfd_jax.env import Observation


def _rows(values, image=None, demo=False):
    v = jnp.asarray(values, jnp.float32)
    n = v.shape[0]
    img = None if image is None else jnp.broadcast_to(jnp.asarray(image, jnp.uint8), (n,) + jnp.shape(image))
    obs = Observation(state=jnp.stack([v, -v], axis=1), image=img)
    nxt = Observation(state=jnp.stack([v + 1, -v - 1], axis=1), image=img)
    return Transition(obs=obs, action=v[:, None], reward=v, next_obs=nxt, terminated=jnp.zeros(n, bool),
                      truncated=(v % 3 == 2), is_demo=jnp.full(n, demo))


def test_add_sample_and_wraparound():
    buf = make_buffer(5)
    s = buf.init(example_row(_rows([0.0])))
    assert int(s.size) == 0 and s.data.obs.state.shape == (5, 2)
    s = buf.add(s, _rows([0, 1, 2]))
    assert (int(s.size), int(s.ptr)) == (3, 3)
    batch = buf.sample(s, jax.random.PRNGKey(0), 64)
    assert set(np.asarray(batch.reward).tolist()) <= {0.0, 1.0, 2.0}  # only filled rows
    # rows stay consistent (obs, next_obs, reward of the same transition)
    np.testing.assert_array_equal(batch.next_obs.state[:, 0], batch.reward + 1)
    np.testing.assert_array_equal(batch.truncated, batch.reward % 3 == 2)
    s = buf.add(s, _rows([3, 4, 5, 6]))  # FIFO: 5, 6 overwrite the oldest rows 0, 1
    np.testing.assert_array_equal(s.data.reward, [5, 6, 2, 3, 4])
    assert (int(s.size), int(s.ptr)) == (5, 2)
    s = buf.add(s, _rows(np.arange(10, 22)))  # more than the capacity at once: the newest survive
    assert sorted(np.asarray(s.data.reward).tolist()) == [17, 18, 19, 20, 21]


def test_jit_and_vmap_over_seeds():
    buf = make_buffer(8)
    init = jax.vmap(lambda _: buf.init(example_row(_rows([0.0]))))(jnp.arange(3))
    add = jax.jit(jax.vmap(buf.add))
    batch = jax.tree.map(lambda x: jnp.stack([x, x + 0, x]), _rows([1, 2]))
    s = add(init, batch)
    assert s.size.tolist() == [2, 2, 2]
    out = jax.jit(jax.vmap(buf.sample, in_axes=(0, 0, None)), static_argnums=2)(s, jax.random.split(
        jax.random.PRNGKey(0), 3), 4)
    assert out.reward.shape == (3, 4)


def test_demo_prefill_fifo_overwrites_demos_first():
    buf = make_buffer(6)
    demos = _rows([100, 101, 102, 103], demo=True)
    s = buf.init(example_row(demos), demos)
    assert int(s.size) == 4 and bool(s.data.is_demo[:4].all()) and not bool(s.data.is_demo[4:].any())
    s = buf.add(s, _rows([0, 1, 2]))
    # rows 4, 5 then the oldest demo (row 0) are overwritten
    np.testing.assert_array_equal(s.data.reward, [2, 101, 102, 103, 0, 1])
    np.testing.assert_array_equal(s.data.is_demo, [False, True, True, True, False, False])


def test_protected_demos_survive():
    buf = make_buffer(6, protect_demos=True)
    demos = _rows([100, 101], demo=True)
    s = buf.init(example_row(demos), demos)
    for i in range(5):
        s = buf.add(s, _rows([10 * i, 10 * i + 1, 10 * i + 2]))
    np.testing.assert_array_equal(s.data.reward[:2], [100, 101])
    assert bool(s.data.is_demo[:2].all()) and not bool(s.data.is_demo[2:].any())
    assert int(s.size) == 6
    # the ring [2, 6) holds the 4 newest online rows
    assert sorted(np.asarray(s.data.reward[2:]).tolist()) == [32, 40, 41, 42]
    with pytest.raises(ValueError, match="protect_demos"):
        make_buffer(2, protect_demos=True).init(example_row(demos), demos)


def test_demos_longer_than_capacity_keep_the_last():
    buf = make_buffer(3)
    demos = _rows(np.arange(10), demo=True)
    s = buf.init(example_row(demos), demos)
    assert sorted(np.asarray(s.data.reward).tolist()) == [7, 8, 9] and int(s.size) == 3


def _np_shift(img, pad, oy, ox):
    p = np.pad(img, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    return p[oy:oy + img.shape[0], ox:ox + img.shape[1]]


def test_random_shift_matches_replicate_pad_crop():
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    offsets = set()
    for seed in range(40):
        out = np.asarray(random_shift(jax.random.PRNGKey(seed), jnp.asarray(imgs), 2))
        assert out.shape == imgs.shape and out.dtype == np.uint8
        hits = [(oy, ox) for oy in range(5) for ox in range(5)
                if all(np.array_equal(out[i], _np_shift(imgs[i], 2, oy, ox)) for i in range(6))]
        assert hits, "one offset for the whole batch"
        offsets.add(hits[0])
    assert len(offsets) > 10  # offsets in {0..4}^2 are all drawn over time
    per = np.asarray(random_shift(jax.random.PRNGKey(1), jnp.asarray(np.repeat(imgs[:1], 16, 0)), 2,
                                  per_sample=True))
    assert len({per[i].tobytes() for i in range(16)}) > 1  # one offset per sample
    for i in range(16):
        assert any(np.array_equal(per[i], _np_shift(imgs[0], 2, oy, ox)) for oy in range(5) for ox in range(5))


def test_sample_crops_obs_and_next_obs_independently():
    img = np.random.default_rng(1).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    buf = make_buffer(4, crop_pad=2)
    rows = _rows([0, 1], image=img)
    s = buf.add(buf.init(example_row(rows)), rows)
    differ = 0
    for seed in range(8):
        b = buf.sample(s, jax.random.PRNGKey(seed), 3)
        assert b.obs.image.dtype == jnp.uint8 and b.obs.image.shape == (3, 32, 32, 3)
        differ += not bool(jnp.array_equal(b.obs.image, b.next_obs.image))
    assert differ >= 4
    s0 = make_buffer(4, crop_pad=0)
    b = s0.sample(s0.add(s0.init(example_row(rows)), rows), jax.random.PRNGKey(0), 3)
    np.testing.assert_array_equal(b.obs.image[0], img)  # no augmentation when off
