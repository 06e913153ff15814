"""agents/config.py: the ALGO presets (PRESETS, BASELINES, ALGOS), their published settings and the
one-line errors of a bad ALGO / observation / encoder choice."""

from __future__ import annotations

import dataclasses

import pytest

from dmfd_jax.agents import ALGOS, BASELINES, PRESETS, AgentConfig, make_agent, resolve_agent_config
from dmfd_jax.training.config import TrainConfig, resolve_config


def test_presets_and_unknown_algo():
    assert list(ALGOS) == ["dmfd", "awac", "sac", "sac_lfd", "bc", "sac_bc", "sac_drq", "sac_curl"]
    assert set(PRESETS) == {"dmfd", "awac", "sac", "sac_lfd"} and set(BASELINES) == set(ALGOS) - set(PRESETS)
    bc = resolve_agent_config(AgentConfig(), "bc")
    assert (bc.objective, bc.hidden_dim, bc.batch_size, bc.bc_lr, bc.bc_adam_b1, bc.bc_adam_b2, bc.encoder) == (
        "bc", 512, 512, 5e-4, 0.95, 0.9, "bc")
    drq = resolve_agent_config(AgentConfig(), "sac_drq")
    assert (drq.target_augs, drq.q_augs, drq.batch_size, drq.actor_lr, drq.critic_lr, drq.tau, drq.learn_alpha) == (
        2, 2, 128, 1e-3, 1e-3, 0.01, True)
    curl = resolve_agent_config(AgentConfig(), "sac_curl")
    assert (curl.curl_weight, curl.encoder_tau, curl.encoder, curl.actor_lr) == (1.0, 0.05, "code", 3e-4)
    assert resolve_agent_config(AgentConfig(), "sac_curl", "cloth_fold").actor_lr == 1e-4
    # the SAC family's published settings (reference_setup.md §9), incl. the per-task lr and trainer values
    for algo in ("sac", "sac_lfd", "sac_bc", "sac_drq"):
        a = resolve_agent_config(AgentConfig(), algo, "straighten_rope")
        assert (a.batch_size, a.gamma, a.tau, a.actor_lr, a.actor_update_every, a.learn_alpha, a.entropy_alpha) == (
            128, 0.99, 0.01, 1e-3, 2, True, 0.1), algo
        cfg = resolve_config(TrainConfig(env="straighten_rope", algo=algo, obs_mode="image", budget="paper"))
        assert (cfg.buffer_capacity, cfg.random_steps) == (100_000, 1000), algo
    assert resolve_agent_config(AgentConfig(), "sac", "cloth_fold_diag").actor_lr == 5e-4
    dm = resolve_config(TrainConfig(env="cloth_fold", algo="dmfd", budget="paper"))
    assert (dm.agent.gamma, dm.agent.batch_size, dm.agent.actor_update_every, dm.random_steps, dm.buffer_capacity) == (
        0.9, 256, 1, 0, 2_000_000)
    assert resolve_agent_config(AgentConfig(batch_size=64), "sac_drq").batch_size == 64  # user wins
    assert resolve_agent_config(AgentConfig(), "sac_bc").bc_pretrain_steps > 0
    assert resolve_agent_config(AgentConfig(), "dmfd").target_augs == 0  # the paper's presets are unchanged
    with pytest.raises(ValueError, match="unknown ALGO 'ppo'; valid: dmfd, awac, sac, sac_lfd, bc, sac_bc, sac_drq"):
        resolve_config(TrainConfig(algo="ppo"))
    with pytest.raises(ValueError, match="image method"):
        resolve_config(TrainConfig(algo="sac_drq", obs_mode="state"))
    with pytest.raises(ValueError, match="needs use_demos"):
        resolve_config(TrainConfig(algo="bc", use_demos=False))
    with pytest.raises(ValueError, match="encoder 'code'"):
        make_agent(dataclasses.replace(curl, encoder="paper"), 2, True)
