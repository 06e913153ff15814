"""The config pipeline (dmfd_jax.training.config): budget -> preset -> per env -> user, where only None means unset."""

from __future__ import annotations

import json

import pytest

from dmfd_jax.agents.config import AGENT_DEFAULTS, AgentConfig, resolve_agent_config
from dmfd_jax.training.config import CPU_BUDGET, PAPER_LOOP, TrainConfig, resolve_config


def test_unset_fields_take_budget_then_paper_values():
    cpu = resolve_config(TrainConfig(env="probe", budget="cpu"))
    assert (cpu.num_envs, cpu.chunk_env_steps, cpu.eval_every) == tuple(
        CPU_BUDGET[k] for k in ("num_envs", "chunk_env_steps", "eval_every"))
    paper = resolve_config(TrainConfig(env="probe", budget="paper"))
    assert {k: getattr(paper, k) for k in PAPER_LOOP} == PAPER_LOOP
    assert {k: getattr(paper.agent, k) for k in AGENT_DEFAULTS} == AGENT_DEFAULTS  # dmfd's preset sets none of them


def test_an_explicit_default_wins_over_budget_and_preset():
    c = resolve_config(TrainConfig(env="probe", budget="cpu", num_envs=PAPER_LOOP["num_envs"],
                                   eval_every=PAPER_LOOP["eval_every"], chunk_env_steps=PAPER_LOOP["chunk_env_steps"]))
    assert {k: getattr(c, k) for k in PAPER_LOOP} == PAPER_LOOP
    # bc's preset is 512 wide; the paper's 1024, set explicitly, is kept (it used to be replaced)
    assert resolve_agent_config(AgentConfig(), "bc").hidden_dim == 512
    assert resolve_agent_config(AgentConfig(hidden_dim=AGENT_DEFAULTS["hidden_dim"]), "bc").hidden_dim == 1024
    # the cpu budget's agent values fill only what neither the user nor the preset set
    cpu = resolve_config(TrainConfig(env="straighten_rope", budget="cpu", agent=AgentConfig(actor_lr=3e-4)))
    assert cpu.agent.actor_lr == 3e-4 and cpu.agent.critic_lr == 1e-3 and cpu.agent.hidden_dim == 256
    sac = resolve_config(TrainConfig(env="straighten_rope", algo="sac", budget="cpu"))
    assert sac.agent.actor_lr == 1e-3 and sac.agent.batch_size == 128  # the preset's, not the budget's


def test_rope_demo_noise_only_while_holding_on_the_cpu_budget():
    cpu = resolve_config(TrainConfig(env="straighten_rope", budget="cpu"))
    assert cpu.demo_noise > 0 and cpu.demo_noise_holding and cpu.offline_updates > 0
    paper = resolve_config(TrainConfig(env="straighten_rope", budget="paper"))
    assert paper.demo_noise == 0.0 and not paper.demo_noise_holding and paper.demo_episodes == 8000
    cloth = resolve_config(TrainConfig(env="cloth_fold_diag", budget="cpu"))
    assert cloth.demo_noise > 0 and not cloth.demo_noise_holding  # the cloth tasks keep noise on every move


def test_the_rope_and_cloth_fold_cpu_budgets_give_dmfd_awacs_offline_phase_only():
    def oew(env="straighten_rope", algo="dmfd", budget="cpu", **kw):
        return resolve_config(TrainConfig(env=env, algo=algo, budget=budget, **kw)).offline_entropy_weight

    assert oew() == 0.0
    # the baselines keep their own offline loss; the diagonal tasks and the paper's budget set nothing
    assert oew(algo="awac") is None and oew(algo="sac_lfd") is None
    assert oew(env="cloth_fold_diag") is None and oew(budget="paper") is None
    assert oew(env="cloth_fold") == 0.0 and oew(env="cloth_fold", algo="awac") is None
    assert oew(offline_entropy_weight=0.1) == 0.1  # the user's value wins


def test_cloth_folds_cpu_budget_evaluates_the_averaged_actor_for_every_algo():
    def ema(env="cloth_fold", algo="dmfd", budget="cpu", **kw):
        return resolve_config(TrainConfig(env=env, algo=algo, budget=budget, **kw)).agent.actor_ema

    assert ema() == ema(algo="awac") == ema(algo="sac_lfd") == 0.002  # one budget for the methods compared
    assert ema(budget="paper") == 0.0 and ema(env="cloth_fold_diag") == 0.0 and ema(env="straighten_rope") == 0.0
    assert ema(agent=AgentConfig(actor_ema=0.0)) == 0.0  # the user's value wins
    # the budget's other agent values still apply beside the per-task one
    assert resolve_config(TrainConfig(env="cloth_fold", budget="cpu")).agent.hidden_dim == 256


def test_an_unresolved_agent_config_is_refused():
    from dmfd_jax.agents.dmfd import make_agent

    with pytest.raises(ValueError, match="not resolved"):
        make_agent(AgentConfig(), 2, False)


def test_a_config_saved_before_a_new_agent_field_loads_with_its_default():
    """A run's config.json written by code without a later agent field (here encoder_channels) loads as the
    agent it trained: the field takes its default, and the resolved config passes the agent's checks."""
    import dataclasses

    from dmfd_jax.agents.config import check_agent_config
    from dmfd_jax.training.config import config_from_dict

    c = resolve_config(TrainConfig(env="straighten_rope", algo="dmfd", obs_mode="image", budget="cpu"))
    saved = dataclasses.asdict(c)
    del saved["agent"]["encoder_channels"]
    back = config_from_dict(saved)
    assert back.agent.encoder_channels == AGENT_DEFAULTS["encoder_channels"] == 32
    assert back == c
    check_agent_config(back.agent)
    with pytest.raises(TypeError):  # a field this code does not know is not silently dropped
        config_from_dict({**saved, "agent": {**saved["agent"], "no_such_field": 1}})


def test_demo_batch_defaults_to_num_envs_and_is_checked():
    assert resolve_config(TrainConfig(env="probe", budget="cpu")).demo_batch == CPU_BUDGET["num_envs"]
    assert resolve_config(TrainConfig(env="probe", budget="paper")).demo_batch == PAPER_LOOP["num_envs"]
    assert resolve_config(TrainConfig(env="probe", budget="cpu", num_envs=20)).demo_batch == 20
    assert resolve_config(TrainConfig(env="probe", budget="cpu", demo_batch=40)).demo_batch == 40
    with pytest.raises(ValueError, match="demo_batch must be > 0"):
        resolve_config(TrainConfig(env="probe", demo_batch=0))


def test_cloth_fold_makes_its_cpu_demos_in_one_batch_the_diagonal_tasks_ten_at_a_time():
    c = resolve_config(TrainConfig(env="cloth_fold", budget="cpu"))
    assert c.demo_batch == c.demo_episodes > c.num_envs
    for env in ("cloth_fold_diag", "cloth_fold_diag_pinned"):
        c = resolve_config(TrainConfig(env=env, budget="cpu"))
        assert c.demo_batch == c.num_envs < c.demo_episodes, env
    assert resolve_config(TrainConfig(env="cloth_fold", budget="cpu", demo_batch=8)).demo_batch == 8  # user wins


def test_env_overrides_parse_as_toml_values_and_refuse_a_malformed_item():
    from dmfd_jax.tasks.spec import parse_overrides

    got = parse_overrides(("object.resolution=120", "object.pinned = true", "object.stiffness=[0.8, 0.9, 1.0]",
                           "description=a bare word"))
    assert got == {"object.resolution": 120, "object.pinned": True, "object.stiffness": [0.8, 0.9, 1.0],
                   "description": "a bare word"}
    for bad in ("object.resolution", "=3"):
        with pytest.raises(ValueError, match="dotted.field=value"):
            parse_overrides((bad,))


def test_env_overrides_reach_the_task_and_survive_a_saved_config():
    # the reference grid as a setting of a cloth task: the env is built on the overridden spec, a wrong field is
    # one clear error, the probe test envs take none, and a run's config.json gives the same overrides back
    from dmfd_jax.training.config import config_from_dict, config_to_dict
    from dmfd_jax.training.inputs import make_env

    env, _ = make_env("cloth_fold_diag", 1, "state", overrides=("object.resolution=12",))
    default, _ = make_env("cloth_fold_diag", 1, "state")
    assert (env.task.nx, env.task.ny) == (12, 12) and default.task.nx != 12
    with pytest.raises(ValueError, match="unknown field"):
        make_env("cloth_fold_diag", 1, "state", overrides=("object.resolutoin=12",))
    with pytest.raises(ValueError, match="test env"):
        make_env("probe", 1, "state", overrides=("object.resolution=12",))
    c = resolve_config(TrainConfig(env="cloth_fold_diag", budget="cpu", env_overrides=("object.resolution=12",)))
    saved = json.loads(json.dumps(config_to_dict(c)))
    assert config_from_dict(saved) == c and config_from_dict(saved).env_overrides == ("object.resolution=12",)
    old = {k: v for k, v in saved.items() if k != "env_overrides"}  # a run saved before the field existed
    assert config_from_dict(old).env_overrides == ()


def test_resolve_config_checks_env_overrides_against_the_spec_and_keeps_a_tuple():
    # a sweep's --set and a saved config.json give lists or one string; the config keeps a tuple (what a resumed
    # run and the trainer's cache compare), and a bad field is refused before any env is built
    c = resolve_config(TrainConfig(env="cloth_fold_diag", budget="cpu", env_overrides=["object.resolution=12"]))
    assert c.env_overrides == ("object.resolution=12",)
    one = resolve_config(TrainConfig(env="cloth_fold_diag", budget="cpu", env_overrides="object.resolution=12"))
    assert one.env_overrides == c.env_overrides
    for bad, match in ((("object.resolutoin=12",), "unknown field"), (("object.resolution=",), "dotted.field"),
                       (("object.resolution=1", "object.resolution=2"), "twice"),
                       (('description="open',), "not a TOML value"), (12, "env overrides must be"),
                       ({"object.resolution": 12}, "env overrides must be")):  # --set env_overrides=12; a dict
        with pytest.raises(ValueError, match=match):
            resolve_config(TrainConfig(env="cloth_fold_diag", budget="cpu", env_overrides=bad))
    with pytest.raises(ValueError, match="test env"):
        resolve_config(TrainConfig(env="probe", budget="cpu", env_overrides=("object.resolution=12",)))


def test_sim_kernel_is_a_speed_choice_the_env_steps_with_and_bad_names_are_refused():
    # TrainConfig.sim_kernel reaches the env's simulator config and nothing else: the same states and rewards
    # (bitwise, CPU) from the per-pass, fused and shared kernels, on a cloth task and on the rope; an unknown
    # kernel, or a fused one on a test env without a simulator, is one clear error before anything trains
    import jax
    import numpy as np

    from dmfd_jax.training.inputs import make_env

    for name, overrides in (("cloth_fold_diag", ("object.resolution=10",)), ("straighten_rope", ())):
        runs = []
        for kernel in ("passes", "fused", "shared"):
            env, params = make_env(name, 2, "state", overrides=overrides, sim_kernel=kernel)
            cfg = env.step_config
            assert (cfg.substep_block > 0, cfg.substep_shared) == (kernel != "passes", kernel == "shared")
            key = jax.random.PRNGKey(0)
            state, _ = env.reset(key, params)
            rewards = []
            for a in jax.random.uniform(jax.random.PRNGKey(1), (4, 2, env.action_dim), minval=-1, maxval=1):
                state, ts = env.step(key, state, a, params)
                rewards.append(np.asarray(ts.reward))
            runs.append((np.asarray(state.sim.particle_q), np.asarray(rewards)))
        for q, r in runs[1:]:
            np.testing.assert_array_equal(q, runs[0][0])
            np.testing.assert_array_equal(r, runs[0][1])
    with pytest.raises(ValueError, match="unknown sim kernel 'tiles'"):
        make_env("straighten_rope", 1, "state", sim_kernel="tiles")
    with pytest.raises(ValueError, match="has no simulator"):
        make_env("probe", 1, "state", sim_kernel="shared")
    with pytest.raises(ValueError, match="unknown sim_kernel 'tiles'"):
        resolve_config(TrainConfig(env="probe", budget="cpu", sim_kernel="tiles"))
    c = resolve_config(TrainConfig(env="cloth_fold_diag", budget="cpu", sim_kernel="shared"))
    assert c.sim_kernel == "shared"
    from dmfd_jax.sim.defaults import cloth_config, with_kernel

    with pytest.raises(ValueError, match="fuses the PBD passes only"):
        with_kernel(cloth_config(40, solver="xpbd"), "fused")
    assert with_kernel(cloth_config(40, solver="xpbd"), "passes").solver == "xpbd"
