"""reward_norm's scale: the demo transitions' mean |reward| (train.normalize_rewards)."""

from __future__ import annotations

import numpy as np
import pytest

from dmfd_jax.data.buffer import Transition
from dmfd_jax.env import Observation
from dmfd_jax.training.inputs import normalize_rewards


class _Params:
    def __init__(self, reward_scale):
        self.reward_scale = reward_scale

    def replace(self, reward_scale):
        return _Params(reward_scale)


def _demos(rewards, horizon):
    n = len(rewards)
    obs = Observation(state=np.zeros((n, 2), np.float32), image=None)
    trunc = (np.arange(n) % horizon) == horizon - 1
    return Transition(obs=obs, action=np.zeros((n, 1), np.float32), reward=np.asarray(rewards, np.float32),
                      next_obs=obs, terminated=np.zeros(n, bool), truncated=trunc, is_demo=np.ones(n, bool))


def test_scale_is_the_demos_mean_abs_reward():
    r = [-10.0, -1.0, 0.0, 0.0, -30.0, -2.0, 0.0, 0.0]
    demos, params = normalize_rewards(_demos(r, 4), _Params(50.0))
    scale = 43.0 / 8  # by hand
    np.testing.assert_allclose(demos.reward, np.asarray(r) / scale, rtol=1e-6)
    assert params.reward_scale == pytest.approx(50.0 / scale)
    assert np.mean(np.abs(demos.reward)) == pytest.approx(1.0)


def test_all_zero_rewards_are_an_error():
    with pytest.raises(ValueError, match="mean \\|reward\\|"):
        normalize_rewards(_demos([0.0, 0.0, 0.0, 0.0], 2), _Params(50.0))
