"""DMfD learns a paper task on the CPU budget: Cloth Fold Diagonal from its DART demonstrations.

This is the regression test of issue #12: with the first diagonal expert (a grasp with half a millimetre
of reach to spare), without demo noise, the offline phase or the value/state scaling, the same run ends
at p_hat 0. One seed, the 'cpu' budget's settings, the online phase cut to one iteration (CI time)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dmfd_jax.train import TrainConfig, get_demos, make_env, resolve_config, train


@pytest.mark.slow
def test_dmfd_learns_cloth_fold_diag_from_demos():
    c = resolve_config(TrainConfig(env="cloth_fold_diag", algo="dmfd", budget="cpu", num_seeds=1, seed=1,
                                   progress=False, tensorboard=False, eval_episodes=1))
    assert c.demo_noise > 0 and c.offline_updates > 0 and c.reward_norm and c.agent.obs_norm
    c = dataclasses.replace(c, total_env_steps=c.num_envs, chunk_env_steps=c.num_envs)
    env, params = make_env(c.env, c.num_envs, c.obs_mode)
    eval_env, _ = make_env(c.env, 1, c.obs_mode)
    demos, params = get_demos(c, env, params)
    res = train(c, env, params, demos, eval_env=eval_env)
    p_hat = float(np.mean(res.history[-1]["eval_seed_means"]))
    assert p_hat >= 0.7, p_hat  # expert ~0.97, random ~0
