"""The training diagnostics (issue #12 section 2): the advantage weights' ESS, the Monte-Carlo return
helper, the state standardisation, and every diagnostic in the logged records of a probe run."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load_script, probe_setup

from dmfd_jax.agents import AgentConfig, losses
from dmfd_jax.agents.networks import OBS_NORM_MIN_STD, Actor, set_state_norm
from dmfd_jax.env import Observation
from dmfd_jax.training.config import TrainConfig, resolve_config
from dmfd_jax.training.logging import Logger
from dmfd_jax.training.loop import train


def test_ess_equal_and_dominant_weights():
    b = 64
    assert float(losses.effective_sample_size(jnp.ones(b))) == pytest.approx(1.0)
    w = losses.advantage_weights(jnp.zeros(b).at[3].set(1e4), 2.0)  # one advantage dominates
    assert float(losses.effective_sample_size(w)) == pytest.approx(1.0 / b, rel=1e-5)
    w = losses.advantage_weights(jnp.linspace(-1, 1, b), 2.0)
    assert 1.0 / b < float(losses.effective_sample_size(w)) < 1.0


def test_discounted_returns_by_hand():
    r = jnp.array([1.0, 2.0, 3.0, 10.0, 20.0])
    done = jnp.array([False, False, True, False, True])  # two episodes: [1, 2, 3] and [10, 20]
    g = 0.9
    want = [1 + g * 2 + g * g * 3, 2 + g * 3, 3.0, 10 + g * 20, 20.0]
    np.testing.assert_allclose(losses.discounted_returns(r, done, g), want, rtol=1e-6)


def test_gaussian_entropy_matches_formula():
    log_std = jnp.array([-1.0, 0.5])
    want = sum(0.5 * np.log(2 * np.pi * np.e * np.exp(2 * s)) for s in (-1.0, 0.5))
    assert float(losses.gaussian_entropy(log_std)) == pytest.approx(want, rel=1e-6)


def test_state_norm_standardises_and_is_not_trained():
    actor = Actor(2, hidden_dim=8, obs_norm=True)
    states = jnp.array([[0.0, 1.0, 5.0], [2.0, 1.0, 7.0]])
    v = set_state_norm(actor.init(jax.random.PRNGKey(0), Observation(state=states)), states)
    np.testing.assert_allclose(v["obs_norm"]["StateNorm_0"]["mean"], [1.0, 1.0, 6.0])
    # std floored: the constant coordinate is divided by the floor, not by ~0
    np.testing.assert_allclose(v["obs_norm"]["StateNorm_0"]["std"], [1.0, OBS_NORM_MIN_STD, 1.0])
    g = jax.grad(lambda p: jnp.sum(actor.apply(p, Observation(state=states))[0]))(v)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g["obs_norm"]))


DIAGNOSTICS = ("adv_weight_ess", "adv_weight_max", "policy_entropy", "critic_loss_rel", "batch_demo_fraction",
               "demo_q", "demo_mc_return", "demo_q_minus_return", "demo_log_prob", "demo_action_mse",
               "demo_fraction", "rsi_fraction")


def test_every_diagnostic_is_logged(tmp_path):
    c = resolve_config(TrainConfig(env="probe", algo="dmfd", num_envs=4, total_env_steps=80, chunk_env_steps=40,
                                   num_seeds=1, demo_episodes=8, buffer_capacity=2000, eval_every=40,
                                   eval_episodes=4, progress=False, tensorboard=False, offline_updates=20,
                                   reward_norm=False, agent=AgentConfig(hidden_dim=32, batch_size=16,
                                                                        obs_norm=True)))
    env, params, demos = probe_setup(c)
    with Logger(str(tmp_path), progress=False, tensorboard=False, console=False) as log:
        train(c, env, params, demos, logger=log)
    recs = [json.loads(x) for x in open(os.path.join(tmp_path, "train.jsonl"))]
    for k in DIAGNOSTICS:
        assert all(k in r and np.isfinite(r[k]) for r in recs), k
    assert 0.0 < recs[-1]["adv_weight_ess"] <= 1.0
    assert os.path.exists(os.path.join(tmp_path, "diagnostics.png"))


# ------------------------------------------------------------------------------------------------
def test_grasp_report_reach_gap_and_episode_records():
    """experiments/grasp_report.py: the reach gap against a hand computation, and the per-episode record of a
    grasp after two flag-up steps out of reach and of a picker that never grasps."""
    gr = load_script("grasp_report")
    particles = jnp.asarray([[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]]])           # [E=1, N=2, 3]
    pickers = jnp.asarray([[[0.0, 0.08, 0.0], [0.3, 0.0, 0.04]]])            # [E=1, P=2, 3]
    np.testing.assert_allclose(gr.reach_gap(particles, pickers, jnp.asarray([0.06])), [[0.02, -0.02]], atol=1e-7)

    t = 6  # picker 0 raises the flag at step 1, is in reach at step 3 and holds from then; picker 1 never holds
    held = np.full((t, 1, 2), -1)
    held[3:, 0, 0] = 7
    pick = np.zeros((t, 1, 2), bool)
    pick[1:, 0, 0] = True
    pick[2:4, 0, 1] = True
    gap = np.zeros((t, 1, 2))
    gap[:, 0, 0] = [0.03, 0.02, 0.01, -0.001, -0.002, -0.003]   # the later (held) steps do not count
    gap[:, 0, 1] = [0.0, 0.0, 0.009, 0.004, -0.05, -0.05]       # flag down when it would have been in reach
    phat = np.linspace(0, 0.5, t)[:, None]
    (ep,) = gr._episodes(held, pick, phat, gap)
    assert ep["first_flag_step"] == [1, 2] and ep["first_grasp_step"] == [3, -1] and ep["first_particle"] == [7, -1]
    assert ep["steps_held"] == [3, 0] and ep["final_p_hat"] == pytest.approx(0.5)
    assert ep["reach_gap_at_first_flag_m"] == pytest.approx([0.02, 0.009])
    assert ep["least_reach_gap_flag_up_m"] == pytest.approx([-0.001, 0.004])


def test_flag_alias_report_distances_against_a_hand_made_set():
    """experiments/flag_alias_report.py on a 3-episode set of one picker: episode 0 and 1 are the clean expert
    (identical actions), episode 2 noisy; distances to the nearest flag-down state before a grasp, by hand."""
    fa = load_script("flag_alias_report")
    j, t = 3, 6
    act = np.zeros((j, t, 4), np.float32)
    act[..., 3] = -1.0
    act[:, 2:, 3] = 1.0                       # every episode raises the flag at step 2 ...
    held = np.full((j, t, 1), -1, np.int32)
    held[:, 3:] = 7                           # ... and holds from step 3
    pk = np.zeros((j, t, 1, 3), np.float32)
    pk[:, :, 0, 2] = np.arange(t) * 0.01      # the clean path: 1 cm a step along z
    act[2, 0, 0] = 0.5                        # episode 2 is noisy: its flag-down step 1 sits at z 0.035
    pk[2, 1, 0, 2] = 0.035
    rep = fa.report({"actions": act, "held": held, "picker_q": pk}, lift=2)
    assert rep["clean_episodes"] == 2 and rep["clean_first_grasp_step"] == 3
    assert rep["flag_down_pre_grasp_states"] == {"all": 6, "clean": 4}   # steps 0 and 1 of each episode
    (s3, s4) = rep["steps"]
    assert s3["step"] == 3 and s4["step"] == 4
    # held step 3 (z 0.03): the clean flag-down states end at z 0.01; the noisy one is 5 mm away
    assert s3["picker_m"]["flag_down_clean"] == pytest.approx(0.02)
    assert s3["picker_m"]["flag_down_all"] == pytest.approx(0.005)
    assert s4["picker_m"]["flag_down_all"] == pytest.approx(0.005)       # z 0.04 against 0.035
    assert s4["picker_m"]["flag_down_clean"] == pytest.approx(0.03)
    images = np.zeros((j, t + 1, 2, 2, 3), np.uint8)
    images[0, 3] = 10                         # the first held image differs from the flag-down ones by 10 per pixel
    rep = fa.report({"actions": act, "held": held, "picker_q": pk, "images": images}, lift=1)
    assert rep["steps"][0]["image_rms"]["flag_down_all"] == pytest.approx(10.0)
    act[:, :, 3] = -1.0                      # a clean episode that never grasps: nothing to compare
    with pytest.raises(ValueError, match="never grasps"):
        fa.report({"actions": act, "held": np.full((j, t, 1), -1, np.int32), "picker_q": pk})
