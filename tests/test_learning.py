"""DMfD learns a paper task on the CPU budget: Cloth Fold Diagonal from its DART demonstrations.

The regression test of issue #12: with the first diagonal expert (a grasp with half a millimetre of reach to
spare), without demo noise, the offline phase or the value/state scaling, the policy never grasped and the
run ended at p_hat 0. One seed of the 'cpu' budget's settings with half its demos and the online phase cut
to one iteration (CI time); experiments/learning_check.py measures all seeds of the full budget."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from dmfd_jax.training.config import TrainConfig, resolve_config
from dmfd_jax.training.inputs import get_demos, make_env
from dmfd_jax.training.loop import train
from dmfd_jax.training.trainer import make_train

SEED = 1
MIN_P_HAT = 0.5  # far above random actions and the first expert's imitators (0), below the expert
DEMOS = 20  # half the budget's 40 (CI time: generating the cloth demos is most of the test)


@pytest.mark.slow
def test_dmfd_learns_to_grasp_and_fold_cloth_fold_diag():
    c = resolve_config(TrainConfig(env="cloth_fold_diag", algo="dmfd", budget="cpu", num_seeds=1, seed=SEED,
                                   progress=False, tensorboard=False, eval_episodes=1))
    assert c.demo_noise > 0 and c.offline_updates > 0 and c.reward_norm and c.agent.obs_norm
    c = dataclasses.replace(c, total_env_steps=c.num_envs, chunk_env_steps=c.num_envs, demo_episodes=DEMOS)
    env, params = make_env(c.env, c.num_envs, c.obs_mode)
    eval_env, _ = make_env(c.env, 1, c.obs_mode)
    demos, params = get_demos(c, env, params)
    res = train(c, env, params, demos, eval_env=eval_env)
    agent = make_train(c, env, params, demos).agent
    actor = jax.tree.map(lambda x: x[0], res.runner.agent.actor_params)

    @jax.jit
    def rollout(key):
        state, ts = eval_env.reset(key, params)

        def body(carry, k):
            state, ts = carry
            state, ts = eval_env.step(k, state, agent.act(actor, ts.obs), params)
            return (state, ts), (state.sim.held[0, 0], ts.info["normalized_performance"][0])

        _, out = jax.lax.scan(body, (state, ts), jax.random.split(key, eval_env.horizon))
        return out

    held, p_hat = jax.device_get(rollout(jax.random.PRNGKey(0)))
    assert (np.asarray(held) >= 0).any(), "the policy never grasps the cloth"
    assert float(p_hat[-1]) >= MIN_P_HAT, float(p_hat[-1])

