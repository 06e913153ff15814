"""agents/bc.py: BC clones the expert (state and image) and ignores online rows; SAC-BC starts from the
BC-pretrained actor and SAC fine-tunes it (short trainings on the probe env)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import probe_phat, probe_train, probe_train_setup

from dmfd_jax.env import Observation


def test_bc_reproduces_expert_and_ignores_online_rows():
    c, fns, params, demos, runner, first, last, m = probe_train("bc", 1, batch_size=128)
    assert c.protect_demos and c.agent.objective == "bc"
    act = fns.agent.act(runner.agent.actor_params, Observation(state=demos.obs.state))
    err = jnp.abs(act - demos.action)
    assert float(err.mean()) < 0.05 and float(jnp.quantile(err, 0.95)) < 0.15, (float(err.mean()),)
    assert last > first + 0.5 and last > 0.9, (first, last)
    # the demo rows are still at the front (protected) and only they were sampled (size = protected)
    n = demos.action.shape[0]
    assert int(runner.buffer.protected) == n
    np.testing.assert_array_equal(runner.buffer.data.action[:n], demos.action)


@pytest.mark.slow
def test_bc_image_learns_probe():
    """BC-image (the reference's 3-conv BC CNN, at half its widths) clones the expert from 16 px probe images
    in 200 updates (kept short: the gradients of its 4 x 4 convolutions are costly on a CPU)."""
    c, fns, params, demos, runner, first, last, m = probe_train("bc", 1, "image", batch_size=32, env_steps=200,
                                                                encoder_channels=16)
    assert c.agent.encoder == "bc" and "ImageEncoder_0" in runner.agent.actor_params["params"]
    assert last > first + 0.3, (first, last)


def test_sac_bc_starts_from_bc_actor():
    c, fns, params, demos = probe_train_setup("sac_bc", bc_pretrain_steps=300, bc_batch_size=64)
    r_bc = jax.jit(fns.init)(jax.random.PRNGKey(0), params, demos)
    _, fns0, _, _ = probe_train_setup("sac_lfd")
    r_rand = jax.jit(fns0.init)(jax.random.PRNGKey(0), params, demos)
    p_bc, p_rand = probe_phat(fns, r_bc, params), probe_phat(fns0, r_rand, params)
    assert p_bc > p_rand + 0.5 and p_bc > 0.9, (p_bc, p_rand)
    # then SAC fine-tunes it and stays well above the untrained actor
    r, _ = jax.jit(fns.train_chunk)(r_bc, params)
    assert probe_phat(fns, r, params) > p_rand + 0.4
