"""DMfD trainer: PureJaxRL's shape (everything on device, vmapped over seeds) with Brax's outer loop
(log, evaluate and checkpoint between jitted chunks).

    train = make_train(config, env, params, demos)          # pure functions, nothing compiled yet
    runner = jax.jit(jax.vmap(train.init, (0, None, None)))(seed_keys, params, demos)
    chunk = jax.jit(jax.vmap(train.train_chunk, (0, None)), donate_argnums=0)
    runner, metrics = chunk(runner, params)                  # chunk_env_steps env steps per seed
    result = jax.vmap(train.evaluate, (0, 0, None))(runner, eval_keys, params)

Env params and demos are explicit arguments (not closures), so large arrays (RSI banks, demo
images) are never baked into the compiled program as constants; ``in_axes=None`` shares them across
seeds. :func:`train` is the outer Python loop; :func:`jitted_train` splits the seed axis over
``num_devices`` devices (:mod:`dmfd_jax.parallel`: each device runs the vmap above on its seeds).

One *iteration* = every one of ``num_envs`` envs takes one step (the transitions go to the buffer,
finished envs are reset, with RSI where a Bernoulli(rsi_prob) draw says so), then
``updates_per_step * num_envs`` gradient updates. The paper's "collect 50 env steps, then do 50
updates" is ``num_envs=50, updates_per_step=1``. A *chunk* is a ``lax.scan`` over
``chunk_env_steps / num_envs`` iterations.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .agents import losses
from .agents.dmfd import (
    ALGOS,
    AgentConfig,
    AgentState,
    agent_augments,
    check_agent_config,
    make_agent,
    resolve_agent_config,
)
from .buffer import BufferState, Transition, make_buffer
from .env import TimeStep
from .parallel import put_replicated, put_seeds, resolve_num_devices, seed_mesh, seed_sharding, vmap_seeds

PROBE_ENVS = ("probe", "probe_state")  # accepted until the real tasks land (probe_state: state-only)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """DMfD / AWAC / SAC / SAC-LfD training run (defaults: the paper's protocol).
    Fields left ``None`` take the ALGO preset's or the observation mode's value."""

    env: str = "probe"
    """Environment name (dmfd_jax.env.make lists the valid ones; 'probe' / 'probe_state' are test envs)."""
    budget: str = "auto"
    """'paper' (the paper's protocol: 3M state / 1M image steps, 8000 demos, 1024-wide nets), 'cpu' (a
    run that finishes in minutes on 2 CPU cores: 256-wide nets, few demos and steps; see CPU_BUDGET), or
    'auto' (paper on a GPU, cpu otherwise). Fields set explicitly win over the budget."""
    algo: str = "dmfd"
    """Algorithm preset: dmfd, awac, sac, sac_lfd, bc, sac_bc, sac_drq or sac_curl (dmfd_jax.agents.dmfd.ALGOS)."""
    obs_mode: str = "state"
    """Observation mode: 'state' (reduced state) or 'image' (actor: image; critics: image + state)."""
    total_env_steps: int | None = None
    """Env steps per seed (None: 3M state, 1M image as in the paper). Rounded up to whole chunks."""
    num_envs: int = 50
    """Parallel envs; every iteration steps each once, then does updates_per_step * num_envs updates."""
    updates_per_step: float = 1.0
    """Gradient updates per env step (UTD ratio; the reference does 1)."""
    chunk_env_steps: int = 5000
    """Env steps per jitted chunk (per seed); logging, evaluation and checkpoints happen between chunks."""
    num_seeds: int = 1
    """Independent seeds trained in one vmapped program."""
    num_devices: int | None = None
    """Devices the seeds are split over, num_seeds / num_devices each (None: every visible device,
    reduced to the largest count that divides num_seeds). A resumed run must use the same count."""
    seed: int = 0
    """Base random seed (seed i of the run uses split(PRNGKey(seed), num_seeds)[i])."""
    horizon: int | None = None
    """Episode horizon passed to the env factory (None: the env's default, 75 in the paper)."""
    rsi_prob: float | None = None
    """Probability that a finished training episode restarts by RSI (None: preset; dmfd 0.2 state / 0.3 image)."""
    use_demos: bool | None = None
    """Pre-fill the buffer with demonstrations (None: preset; all but sac)."""
    demo_episodes: int | None = None
    """Expert episodes to generate when no demos_path is given (None: 8000 as the paper, or the budget's)."""
    demo_noise: float | None = None
    """DART noise of the generated demos: std of the Gaussian added to the expert's executed picker moves,
    spread from 0 to this over each batch (None: the budget's; the paper's demos are noise-free, 0)."""
    reward_norm: bool | None = None
    """Divide every reward (demos and online) by the demo transitions' mean |reward|, so returns are O(1)
    and the critic fits within a short run (None: the budget's; the paper keeps the raw x50 rewards). Needs
    demos; p_hat is unchanged."""
    offline_updates: int | None = None
    """Gradient updates of the agent's own loss on the demo rows alone before the first env step (AWAC's
    offline phase; None: the budget's; the paper has none, 0)."""
    demo_copies: int = 1
    """Each demo transition is put this many times in the buffer (the paper's ablation: 100 episodes x 80)."""
    demos_path: str | None = None
    """An .npz of demonstration transitions (dmfd_jax.train.save_demos format) instead of generating them."""
    buffer_capacity: int | None = None
    """Replay capacity in transitions (None: the preset's, else 2M state, 600k image as in the reference)."""
    random_steps: int | None = None
    """First env steps (per seed) taken with uniformly random actions (None: preset; SAC baselines 1,000)."""
    protect_demos: bool = False
    """Never overwrite demo rows (the reference's FIFO overwrites them, oldest first)."""
    crop_pad: int = 2
    """Random-shift augmentation of images at sample time: replicate-pad by this and crop back (0 = off)."""
    per_sample_crop: bool = False
    """One crop offset per sample instead of one per batch (the reference: one per batch)."""
    eval_every: int = 10_000
    """Evaluate (deterministic actions, p_hat at the horizon) every this many env steps (0 = only at the end)."""
    eval_episodes: int = 10
    """Episodes per seed in each evaluation (the reference validates on 10)."""
    checkpoint_every: int = 100_000
    """Checkpoint every this many env steps (0 = only at the end)."""
    keep_checkpoints: int = 3
    """Checkpoints kept (older ones are deleted)."""
    run_dir: str | None = None
    """Output folder for logs, checkpoints and plots (None: runs/<env>_<obs_mode>_<algo>_seed<seed>)."""
    resume: bool = True
    """Resume from the last checkpoint in run_dir when there is one."""
    progress: bool = True
    """Show a progress bar with rate and ETA."""
    tensorboard: bool = True
    """Write TensorBoard events when tensorboardX is installed."""
    gif: bool = True
    """experiments/train.py: write final_policy.gif (seed 0's final policy, 256 px from the task camera)."""
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    """Agent hyper-parameters."""


# Fields that may change between a run and its resumption (they do not shape the runner state).
# num_devices is NOT one, although each seed runs the same ops on the same keys whatever the split:
# a device's vmap batches num_seeds / num_devices seeds, and XLA reduces and fuses a batch of 1, 2
# or 4 differently (measured on CPU, tests/test_sharding.py: after 200 env steps the parameters agree
# to ~1e-7 relative, the Adam moments to ~1e-6; training amplifies that). A resume keeps the device
# count, so it continues bit for bit (train() says so in one line when the count differs; the
# Checkpointer itself can restore onto any mesh).
RESUMABLE_FIELDS = ("total_env_steps", "eval_every", "eval_episodes", "checkpoint_every", "keep_checkpoints",
                    "run_dir", "resume", "progress", "tensorboard", "demos_path", "demo_episodes", "gif")


# Valid placeholder values of the resumable fields (the memo key of the compiled programs ignores them).
_NEUTRAL = dict(total_env_steps=1, eval_every=0, eval_episodes=1, checkpoint_every=0, keep_checkpoints=1,
                run_dir="", resume=False, progress=False, tensorboard=False, demos_path=None, demo_episodes=0,
                gif=False)
assert set(_NEUTRAL) == set(RESUMABLE_FIELDS)
# The compiled programs' memo ignores the resumable fields except the demo ones: the number of demo
# episodes sets the shape of the RSI bank in ``params``, so another count is another program (sharing
# the memo entry would retrace the chunk and trip its guard).
_MEMO_NEUTRAL = {k: v for k, v in _NEUTRAL.items() if k not in ("demo_episodes", "demos_path")}


# The 'cpu' budget: a run that finishes within 15 minutes on a 2-core machine (`make train` there), so the
# learning has to come from the demonstrations. What differs from the paper, and why:
# * demo_noise (DART): one start state and a deterministic expert give one trajectory; noisy executions
#   with the expert steering back show the policy how to recover from its own small errors;
# * offline_updates (AWAC's offline phase): the agent's own loss on the demos before the first env step,
#   because the cloth simulates only a few env steps per second on a CPU;
# * reward_norm: the x50 rewards put Q in the thousands; scaled to O(1) the critic fits in a short run;
# * agent: 256-wide relu networks (the public code's state activation), standardised states (obs_norm),
#   learning rate 1e-3 - applied only where the ALGO preset sets nothing (baselines keep their settings).
# The figures these give are in experiments/results/learning_cpu.json (experiments/learning_check.py).
# Only fields left at None (or, for the agent and the loop sizes, at their defaults) are filled from it.
CPU_BUDGET = dict(total_env_steps_state=2_000, total_env_steps_image=1_000, demo_episodes=8, eval_every=500,
                  eval_episodes=10, chunk_env_steps=500, num_envs=10, agent=dict(hidden_dim=256))
# The learning knobs, for the paper's tasks (the probe env's tests check the paper's algorithm itself).
CPU_LEARNING = dict(demo_noise=0.0, offline_updates=2_000, reward_norm=True,
                    agent=dict(obs_norm=True, activation="relu", actor_lr=1e-3, critic_lr=1e-3))
# The diagonal tasks: 40 noisy demos give the coverage (with 20, one seed in three never grasped); they start
# from one state and are evaluated with the mean action, so every evaluation episode of a seed is the same
# episode: 4 of them instead of 10 (each costs as much simulation as a demo on a CPU).
_CPU_CLOTH_DIAG = dict(total_env_steps_state=100, chunk_env_steps=100, demo_episodes=40, demo_noise=0.05,
                       offline_updates=10_000, eval_every=0, eval_episodes=4)
# Cloth Fold: the same recipe; its starts are random (size, rotation), so all 10 evaluation episodes count.
_CPU_CLOTH_FOLD = dict(_CPU_CLOTH_DIAG, eval_episodes=10)
# The rope simulates far faster than the cloth on a CPU, so its CPU run can be longer.
CPU_BUDGET_PER_ENV = {"straighten_rope": dict(total_env_steps_state=20_000, demo_episodes=64, eval_every=2_000,
                                              chunk_env_steps=2_000),
                      "cloth_fold": _CPU_CLOTH_FOLD, "cloth_fold_diag": _CPU_CLOTH_DIAG,
                      "cloth_fold_diag_pinned": _CPU_CLOTH_DIAG, "cloth_fold_diag_unpinned": _CPU_CLOTH_DIAG}


def budget_values(config: TrainConfig) -> dict:
    """The resolved budget's values for this env ({} for the paper's budget)."""
    if resolve_budget(config.budget) == "paper":
        return {}
    learning = {} if config.env in PROBE_ENVS else CPU_LEARNING
    return {**CPU_BUDGET, **learning, **CPU_BUDGET_PER_ENV.get(config.env, {}),
            "agent": {**CPU_BUDGET["agent"], **learning.get("agent", {})}}


def resolve_budget(budget: str) -> str:
    if budget not in ("auto", "paper", "cpu"):
        raise ValueError(f"budget must be 'auto', 'paper' or 'cpu', got {budget!r}")
    if budget == "auto":
        return "paper" if jax.default_backend() == "gpu" else "cpu"
    return budget


def apply_budget(config: TrainConfig) -> TrainConfig:
    """Fill the budget's values into fields the user left unset (None, or at their paper default)."""
    budget = resolve_budget(config.budget)
    if budget == "paper":
        return dataclasses.replace(config, budget=budget)
    image = config.obs_mode == "image"
    b = budget_values(config)
    fill: dict[str, Any] = {"budget": budget}
    if config.total_env_steps is None:
        fill["total_env_steps"] = b["total_env_steps_image"] if image else b["total_env_steps_state"]
    for name in ("demo_episodes", "demo_noise"):
        if getattr(config, name) is None and name in b:
            fill[name] = b[name]
    # the offline phase and the reward scale come from the demos: only where the method has demos
    preset = ALGOS.get(config.algo, ALGOS["dmfd"])  # an unknown ALGO is reported by resolve_config
    uses_demos = config.use_demos if config.use_demos is not None else preset.use_demos
    if config.reward_norm is None and "reward_norm" in b:
        fill["reward_norm"] = b["reward_norm"] and uses_demos
    if config.offline_updates is None and "offline_updates" in b:
        fill["offline_updates"] = b["offline_updates"] if uses_demos else 0
    defaults = TrainConfig()
    for name in ("eval_every", "eval_episodes", "chunk_env_steps", "num_envs"):
        if getattr(config, name) == getattr(defaults, name):
            fill[name] = b[name]
    return dataclasses.replace(config, **fill)


def apply_budget_agent(agent: AgentConfig, config: TrainConfig) -> AgentConfig:
    """The budget's agent values, after the ALGO preset: only fields still at their AgentConfig default that
    the preset does not set (so the baselines keep their published widths and learning rates)."""
    values = budget_values(config).get("agent", {})
    preset = ALGOS[config.algo]
    per_env = {k for prefix, extra in preset.per_env.items() if config.env.startswith(prefix) for k in extra}
    defaults = AgentConfig()
    fill = {k: v for k, v in values.items()
            if getattr(agent, k) == getattr(defaults, k) and k not in preset.agent and k not in per_env}
    return dataclasses.replace(agent, **fill)


def resolve_config(config: TrainConfig) -> TrainConfig:
    """Validate names and fill every ``None`` from the budget, the ALGO preset and the observation
    mode. Raises ValueError with one line on a bad setting (before anything is compiled)."""
    config = apply_budget(config)
    if config.num_seeds < 1:  # before the device count is resolved from it
        raise ValueError(f"num_seeds must be > 0, got {config.num_seeds}")
    if config.algo not in ALGOS:
        raise ValueError(f"unknown ALGO {config.algo!r}; valid: {', '.join(ALGOS)}")
    if config.obs_mode not in ("state", "image"):
        raise ValueError(f"obs_mode must be 'state' or 'image', got {config.obs_mode!r}")
    preset = ALGOS[config.algo]
    image = config.obs_mode == "image"
    if preset.image_only and not image:
        raise ValueError(f"ALGO {config.algo!r} is an image method: it needs obs_mode 'image'")
    fill: dict[str, Any] = {}
    if preset.demo_only:  # BC samples the demo rows only: keep them at the front of the buffer
        fill["protect_demos"] = True
    if config.total_env_steps is None:
        fill["total_env_steps"] = 1_000_000 if image else 3_000_000
    if config.rsi_prob is None:
        fill["rsi_prob"] = (0.3 if image else 0.2) if preset.rsi else 0.0
    if config.use_demos is None:
        fill["use_demos"] = preset.use_demos
    if config.buffer_capacity is None:
        fill["buffer_capacity"] = preset.train.get("buffer_capacity", 600_000 if image else 2_000_000)
    if config.random_steps is None:
        fill["random_steps"] = preset.train.get("random_steps", 0)
    if config.demo_episodes is None:
        fill["demo_episodes"] = 8000
    if config.demo_noise is None:
        fill["demo_noise"] = 0.0
    if config.offline_updates is None:
        fill["offline_updates"] = 0
    if config.reward_norm is None:
        fill["reward_norm"] = False
    if config.run_dir is None:
        fill["run_dir"] = f"runs/{config.env}_{config.obs_mode}_{config.algo}_seed{config.seed}"
    fill["agent"] = apply_budget_agent(resolve_agent_config(config.agent, config.algo, config.env), config)
    fill["num_devices"] = resolve_num_devices(config.num_devices, config.num_seeds)
    c = dataclasses.replace(config, **fill)
    check_config(c)
    return c


def check_config(c: TrainConfig) -> None:
    if c.total_env_steps <= 0:
        raise ValueError(f"total_env_steps must be > 0, got {c.total_env_steps}")
    for name in ("num_envs", "num_seeds", "chunk_env_steps", "buffer_capacity", "eval_episodes",
                 "keep_checkpoints", "demo_copies"):
        if getattr(c, name) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(c, name)}")
    for name in ("eval_every", "checkpoint_every", "crop_pad", "demo_episodes", "random_steps", "offline_updates"):
        if getattr(c, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(c, name)}")
    if c.chunk_env_steps % c.num_envs:
        raise ValueError(f"chunk_env_steps ({c.chunk_env_steps}) must be a multiple of num_envs ({c.num_envs})")
    u = c.updates_per_step * c.num_envs
    if c.updates_per_step < 0 or abs(u - round(u)) > 1e-9:
        raise ValueError(f"updates_per_step * num_envs must be a non-negative integer, got {u}")
    if not 0.0 <= c.demo_noise <= 1.0:
        raise ValueError(f"demo_noise must be in [0, 1] (a std of the normalised action), got {c.demo_noise}")
    if c.reward_norm and not c.use_demos:
        raise ValueError("reward_norm takes its scale from the demos: it needs use_demos")
    if c.offline_updates > 0 and not c.use_demos:
        raise ValueError("offline_updates train on the demo rows: they need use_demos")
    if not 0.0 <= c.rsi_prob <= 1.0:
        raise ValueError(f"rsi_prob must be in [0, 1], got {c.rsi_prob}")
    if c.rsi_prob > 0 and not c.use_demos:
        raise ValueError("RSI (rsi_prob > 0) restarts from demo states: it needs use_demos")
    if (ALGOS[c.algo].demo_only or c.agent.bc_pretrain_steps > 0) and not c.use_demos:
        raise ValueError(f"ALGO {c.algo!r} learns from demonstrations: it needs use_demos")
    if c.num_devices is not None:  # None: resolved where the programs are built (train_mesh)
        resolve_num_devices(c.num_devices, c.num_seeds)
    check_agent_config(c.agent)


def num_chunks(c: TrainConfig) -> int:
    return math.ceil(c.total_env_steps / c.chunk_env_steps)


def config_to_dict(c: TrainConfig) -> dict:
    return dataclasses.asdict(c)


def config_from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    agent = AgentConfig(**d.pop("agent"))
    return TrainConfig(agent=agent, **d)


# ------------------------------------------------------------------------------------------------
@struct.dataclass
class RunnerState:
    """Everything one seed's training carries between iterations (all device arrays).

    key: [2] uint32; env_steps: [] int32 env steps taken (this seed); ep_return: [E] float32 return of
    the running episodes; rsi_episode: [E] bool the running episode was started by RSI."""

    agent: AgentState
    buffer: BufferState
    env_state: Any
    timestep: TimeStep
    key: jnp.ndarray
    env_steps: jnp.ndarray
    ep_return: jnp.ndarray
    rsi_episode: jnp.ndarray
    probe: Transition
    probe_return: jnp.ndarray


PROBE_ROWS = 256
"""Demo rows (evenly spaced) that the per-chunk diagnostics evaluate: Q(s, a_demo) against their
discounted Monte-Carlo return, log pi(a_demo|s) and the policy's action error."""


def probe_rows(demos: Transition, gamma: float, n: int = PROBE_ROWS) -> tuple[Transition, jnp.ndarray]:
    """``n`` evenly spaced demo rows and the discounted return of each from its episode's rewards
    (the horizon ends an episode, as DMfD's critic treats it)."""
    done = demos.terminated | demos.truncated
    returns = losses.discounted_returns(demos.reward, done, gamma)
    total = demos.reward.shape[0]
    idx = jnp.round(jnp.linspace(0, total - 1, min(n, total))).astype(jnp.int32)
    return jax.tree.map(lambda x: x[idx], demos), returns[idx]


def probe_metrics(agent, agent_state, probe: Transition, probe_return: jnp.ndarray) -> dict:
    """The diagnostics of issue-tracker #12 on the probe rows: what the critic thinks of the demo actions
    against what they earned, and how far the policy is from imitating them."""
    mean, log_std = agent.actor.apply(agent_state.actor_params, probe.obs)
    out = dict(demo_log_prob=jnp.mean(losses.gaussian_log_prob(mean, log_std, probe.action)),
               demo_action_mse=jnp.mean((mean - probe.action) ** 2),
               demo_mc_return=jnp.mean(probe_return))
    if agent.critic is not None:
        q = jnp.min(agent.critic.apply(agent_state.critic_params, probe.obs, probe.action), axis=0)
        out.update(demo_q=jnp.mean(q), demo_q_minus_return=jnp.mean(q - probe_return))
    return out


class Train(NamedTuple):
    init: Any  # (key, params, demos) -> RunnerState
    train_chunk: Any  # (runner, params) -> (runner, metrics: dict of [] float32)
    evaluate: Any  # (runner, key, params) -> {"normalized_performance": [E_eval], "return": [E_eval]}
    agent: Any
    config: TrainConfig


def rsi_mask(key, done: jnp.ndarray, prob: float) -> jnp.ndarray:
    """Bernoulli(prob) per env, only where the episode finished. done: [E] bool -> [E] bool."""
    return done & jax.random.bernoulli(key, prob, done.shape)


def evaluate_policy(env, params, policy, key) -> dict:
    """Run ``env.num_envs`` episodes from fresh resets (no RSI) for ``env.horizon`` steps under
    ``policy(obs, key) -> action``; p_hat and the return at the horizon, each [E]."""
    k0, key = jax.random.split(key)
    state, ts = env.reset(k0, params)

    def body(carry, k):
        state, ts, ret = carry
        ka, ks = jax.random.split(k)
        state, ts = env.step(ks, state, jnp.clip(policy(ts.obs, ka), -1.0, 1.0), params)
        return (state, ts, ret + ts.reward), None

    (state, ts, ret), _ = jax.lax.scan(body, (state, ts, jnp.zeros(env.num_envs)), jax.random.split(key, env.horizon))
    return {"normalized_performance": ts.info["normalized_performance"], "return": ret}


def check_demos(demos: Transition, env, source: str = "demos") -> None:
    """A demo set against the env: every array's leading length against the others, shapes, dtypes
    (images uint8) and values (actions in [-1, 1], finite observations and rewards). One-line
    ValueError naming ``source`` (the file) and the array."""
    if demos is None:
        return
    if (env.obs_mode == "image") != (demos.obs.image is not None):
        raise ValueError(f"{source}: image observations {'missing' if env.obs_mode == 'image' else 'present'} "
                         f"for obs_mode {env.obs_mode!r}")
    fields = {"action": demos.action, "reward": demos.reward, "obs.state": demos.obs.state,
              "next_obs.state": demos.next_obs.state, "terminated": demos.terminated, "truncated": demos.truncated,
              "is_demo": demos.is_demo, "obs.image": demos.obs.image, "next_obs.image": demos.next_obs.image}
    fields = {k: np.asarray(v) for k, v in fields.items() if v is not None}
    n = fields["action"].shape[0] if fields["action"].ndim else -1
    for k, v in fields.items():
        if v.ndim == 0 or v.shape[0] != n:
            raise ValueError(f"{source}: array {k} has {v.shape[0] if v.ndim else 'no'} rows, action has {n}: "
                             "the arrays do not belong together")
    want = {"action": (env.action_dim,), "obs.state": (env.state_dim,), "next_obs.state": (env.state_dim,),
            "reward": (), "terminated": (), "truncated": ()}
    if env.obs_mode == "image":
        shape = getattr(env, "image_shape", None) or fields["obs.image"].shape[1:]
        want.update({"obs.image": tuple(shape), "next_obs.image": tuple(shape)})
    for k, shape in want.items():
        if fields[k].shape[1:] != shape:
            raise ValueError(f"{source}: array {k} has rows of shape {fields[k].shape[1:]}, the env needs {shape}")
    for k in ("obs.image", "next_obs.image"):
        if k in fields and fields[k].dtype != np.uint8:
            raise ValueError(f"{source}: array {k} is {fields[k].dtype}, images must be uint8")
    for k in ("action", "reward", "obs.state", "next_obs.state"):
        if not np.issubdtype(fields[k].dtype, np.floating):
            raise ValueError(f"{source}: array {k} is {fields[k].dtype}, expected floating point")
        bad = int(np.sum(~np.isfinite(fields[k])))
        if bad:
            raise ValueError(f"{source}: array {k} holds {bad} non-finite values")
    if fields["action"].size and float(np.max(np.abs(fields["action"]))) > 1.0:
        raise ValueError(f"{source}: array action has values up to {float(np.max(np.abs(fields['action']))):.4g} "
                         "in magnitude; actions must be in [-1, 1]")


def make_train(config: TrainConfig, env, params, demos: Transition | None, eval_env=None, check: bool = True
               ) -> Train:
    """Pure ``init`` / ``train_chunk`` / ``evaluate`` for one seed (vmap them over seeds).
    ``config`` must be resolved; ``params`` and ``demos`` are used here for checks only."""
    c = config
    check_config(c)
    if env.num_envs != c.num_envs:
        raise ValueError(f"env has num_envs={env.num_envs}, config says {c.num_envs}")
    if env.obs_mode != c.obs_mode:
        raise ValueError(f"env has obs_mode={env.obs_mode!r}, config says {c.obs_mode!r}")
    if c.use_demos and check:
        if demos is None:
            raise ValueError(f"ALGO {c.algo!r} pre-fills the buffer with demos, but none were given")
        check_demos(demos, env)
    eval_env = env if eval_env is None else eval_env
    agent = make_agent(c.agent, env.action_dim, c.obs_mode == "image")
    # DrQ / CURL draw their own views of the raw images inside the update
    buffer = make_buffer(c.buffer_capacity, protect_demos=c.protect_demos,
                         crop_pad=0 if agent_augments(c.agent) else c.crop_pad, per_sample_crop=c.per_sample_crop)
    demo_only = ALGOS[c.algo].demo_only
    iterations = c.chunk_env_steps // c.num_envs
    num_updates = int(round(c.updates_per_step * c.num_envs))
    batch_size = c.agent.batch_size
    e = c.num_envs

    def init(key, params, demos) -> RunnerState:
        k_agent, k_env, key = jax.random.split(key, 3)
        env_state, ts = env.reset(k_env, params)
        row = lambda x: x[0]  # noqa: E731
        obs_row = jax.tree.map(row, ts.obs)
        example = Transition(obs=obs_row, action=jnp.zeros(env.action_dim, jnp.float32),
                             reward=jnp.zeros((), jnp.float32), next_obs=obs_row,
                             terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool),
                             is_demo=jnp.zeros((), bool))
        demo_rows = None
        if c.use_demos:
            demo_rows = demos.replace(is_demo=jnp.ones_like(demos.is_demo, dtype=bool))
        buf = buffer.init(example, demo_rows)
        # obs_norm standardises by the demo rows (the states the agent first learns from), else the resets
        states = demo_rows.obs.state if demo_rows is not None else ts.obs.state
        agent_state = agent.init(k_agent, jax.tree.map(lambda x: x[:1], ts.obs), states)
        if c.agent.bc_pretrain_steps > 0:  # SAC-BC: the actor starts from a BC fit of the demos
            from .agents.baselines import bc_pretrain

            agent_state, _ = bc_pretrain(agent, agent_state, demo_rows, jax.random.fold_in(k_agent, 1))
        if c.offline_updates > 0:  # AWAC's offline phase: the agent's own loss on the demo rows alone
            agent_state, _ = _update_steps(agent_state, buf, jax.random.fold_in(k_agent, 2), c.offline_updates)
        if demo_rows is not None:
            probe, probe_return = probe_rows(demo_rows, c.agent.gamma)
        else:  # no demos: a placeholder of the same kind (keeps the checkpoint layout fixed); never read
            probe, probe_return = jax.tree.map(lambda x: x[None], example), jnp.zeros((1,), jnp.float32)
        return RunnerState(agent=agent_state, buffer=buf, env_state=env_state, timestep=ts, key=key,
                           env_steps=jnp.zeros((), jnp.int32), ep_return=jnp.zeros(e, jnp.float32),
                           rsi_episode=jnp.zeros(e, bool), probe=probe, probe_return=probe_return)

    def _update_steps(agent_state, buf, key, n: int):
        """``n`` gradient steps; the buffer is read-only here (closed over, not carried)."""

        # BC: the filled part seen by sample() is the protected demo rows (online rows are never drawn)
        src = buf.replace(size=buf.protected) if demo_only else buf

        def step(agent_state, key):
            k_sample, k_update = jax.random.split(key)
            batch = buffer.sample(src, k_sample, batch_size)
            return agent.update(agent_state, batch, k_update)

        agent_state, m = jax.lax.scan(step, agent_state, jax.random.split(key, n))
        return agent_state, jax.tree.map(jnp.mean, m)

    def _updates(agent_state, buf, key):
        return _update_steps(agent_state, buf, key, num_updates)

    def _iteration(runner: RunnerState, params):
        key, k_act, k_step, k_rsi, k_reset, k_upd = jax.random.split(runner.key, 6)
        ts = runner.timestep

        # STEP ENV
        action = jnp.clip(agent.act(runner.agent.actor_params, ts.obs, k_act), -1.0, 1.0)
        if c.random_steps > 0:  # SAC's seed steps: uniform actions before the policy acts
            uniform = jax.random.uniform(jax.random.fold_in(k_act, 1), action.shape, minval=-1.0, maxval=1.0)
            action = jnp.where(runner.env_steps < c.random_steps, uniform, action)
        env_state, ts_next = env.step(k_step, runner.env_state, action, params)
        transition = Transition(obs=ts.obs, action=action, reward=ts_next.reward, next_obs=ts_next.obs,
                                terminated=ts_next.terminated, truncated=ts_next.truncated,
                                is_demo=jnp.zeros(e, bool))
        buf = buffer.add(runner.buffer, transition)

        # EPISODE STATISTICS (before the reset replaces the finished envs; RSI episodes apart:
        # they start mid-demo, so their return and p_hat are not comparable)
        done = ts_next.done
        ep_return = runner.ep_return + ts_next.reward
        donef = done.astype(jnp.float32)
        plain = (done & ~runner.rsi_episode).astype(jnp.float32)
        stats = dict(episodes=jnp.sum(donef), plain_episodes=jnp.sum(plain),
                     episode_return_sum=jnp.sum(ep_return * plain),
                     episode_phat_sum=jnp.sum(ts_next.info["normalized_performance"] * plain))

        # RESET FINISHED ENVS (RSI where the Bernoulli mask says so)
        mask = rsi_mask(k_rsi, done, c.rsi_prob)
        env_state, ts_new = env.reset_where(k_reset, env_state, ts_next, params, mask if c.rsi_prob > 0 else None)
        stats["rsi_resets"] = jnp.sum(mask.astype(jnp.float32))

        # UPDATE NETWORK
        agent_state, upd_metrics = runner.agent, {}
        if num_updates > 0:
            agent_state, upd_metrics = _updates(agent_state, buf, k_upd)

        runner = runner.replace(agent=agent_state, buffer=buf, env_state=env_state, timestep=ts_new, key=key,
                                env_steps=runner.env_steps + e, ep_return=jnp.where(done, 0.0, ep_return),
                                rsi_episode=jnp.where(done, mask, runner.rsi_episode))
        return runner, (upd_metrics, stats)

    def train_chunk(runner: RunnerState, params):
        runner, (m, stats) = jax.lax.scan(lambda r, _: _iteration(r, params), runner, None, iterations)
        metrics = jax.tree.map(jnp.mean, m)
        n = jnp.sum(stats["episodes"])
        n_plain = jnp.maximum(jnp.sum(stats["plain_episodes"]), 1.0)
        metrics.update(episodes=n, train_return=jnp.sum(stats["episode_return_sum"]) / n_plain,
                       train_normalized_performance=jnp.sum(stats["episode_phat_sum"]) / n_plain,
                       rsi_fraction=jnp.sum(stats["rsi_resets"]) / jnp.maximum(n, 1.0),
                       buffer_size=runner.buffer.size.astype(jnp.float32),
                       demo_fraction=jnp.sum(runner.buffer.data.is_demo.astype(jnp.float32))
                       / jnp.maximum(runner.buffer.size, 1),
                       env_steps=runner.env_steps.astype(jnp.float32))
        if c.use_demos:
            metrics.update(probe_metrics(agent, runner.agent, runner.probe, runner.probe_return))
        return runner, metrics

    def evaluate(runner: RunnerState, key, params):
        policy = lambda obs, k: agent.act(runner.agent.actor_params, obs)  # noqa: E731  (deterministic: mean)
        return evaluate_policy(eval_env, params, policy, key)

    return Train(init=init, train_chunk=train_chunk, evaluate=evaluate, agent=agent, config=c)


# ------------------------------------------------------------------------------------------------
def seed_keys(config: TrainConfig) -> jnp.ndarray:
    return jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds)


def eval_keys(config: TrainConfig, chunk: int) -> jnp.ndarray:
    """Evaluation keys depend only on (seed, chunk): evaluating never perturbs training."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(config.seed + 7919), chunk), config.num_seeds)


def episode_stats(values) -> dict:
    """mean, std, median and quartiles of a set of p_hat values (the paper's protocol)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    q25, med, q75 = np.percentile(v, [25, 50, 75])
    return {"mean": float(v.mean()), "std": float(v.std()), "median": float(med), "q25": float(q25),
            "q75": float(q75), "n": int(v.size)}


class TrainResult(NamedTuple):
    runner: RunnerState  # batched over seeds
    history: list  # eval records
    chunks_done: int
    metrics: dict  # the last chunk's train metrics (mean over seeds)


def jitted_train(config: TrainConfig, env, eval_env=None):
    """``(init, train_chunk, evaluate)`` jitted and vmapped over seeds:

    * ``init(seed_keys [S, 2], params, demos) -> runner [S, ...]``
    * ``train_chunk(runner, params) -> (runner, metrics [S])`` (donates ``runner``)
    * ``evaluate(runner, eval_keys [S, 2], params) -> {p_hat, return} [S, E_eval]``

    The seed axis is split over :func:`train_mesh` (``config.num_devices``): each device runs the
    vmap on its ``S / num_devices`` seeds (:func:`dmfd_jax.parallel.vmap_seeds`), and every output
    stays split that way. Host arrays and uncommitted device arrays are moved by jit; arrays committed
    to other devices are jit's "incompatible devices" error, so :func:`train` places everything once
    up front (:func:`dmfd_jax.parallel.put_seeds`, :func:`~dmfd_jax.parallel.put_replicated`).

    Memoised on (config without its resumable fields but the demo ones, env[, eval_env], device count): a resumed or
    repeated run in the same process reuses the compiled programs. ``train_chunk`` carries a retrace
    guard (:func:`max_traces`, n=1): a second trace of the same program is a bug (it would recompile
    the whole chunk)."""
    key = dataclasses.replace(config, **_MEMO_NEUTRAL,
                              num_devices=resolve_num_devices(config.num_devices, config.num_seeds))
    init_v, chunk_v = _jitted_init_chunk(key, env)
    return init_v, chunk_v, _jitted_eval(key, env, eval_env)


def train_mesh(config: TrainConfig):
    """The 1-D device mesh the seeds of ``config`` are split over."""
    return seed_mesh(resolve_num_devices(config.num_devices, config.num_seeds))


def max_traces(fn, n: int = 1):
    """``fn`` that raises AssertionError when traced more than ``n`` times (as
    ``chex.assert_max_traces``, but counted per wrapper: chex keys its counter on the call stack and
    source at wrapping time, so every program built from one call site, one per device count or per
    config of a sweep, would share one counter and the second compile would trip it)."""
    traces = 0

    @functools.wraps(fn)
    def guarded(*args, **kwargs):
        nonlocal traces
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
            traces += 1
            if traces > n:
                raise AssertionError(f"{fn.__name__} traced {traces} times (max {n}): its jitted program recompiles")
        return fn(*args, **kwargs)

    return guarded


@functools.lru_cache(maxsize=8)
def _jitted_init_chunk(config: TrainConfig, env):
    fns = make_train(config, env, None, None, None, check=False)
    mesh = seed_mesh(config.num_devices)
    init_v = jax.jit(vmap_seeds(fns.init, mesh, in_axes=(0, None, None)))
    chunk = max_traces(fns.train_chunk, n=1)
    chunk_v = jax.jit(vmap_seeds(chunk, mesh, in_axes=(0, None)), donate_argnums=0)
    return init_v, chunk_v


@functools.lru_cache(maxsize=8)
def _jitted_eval(config: TrainConfig, env, eval_env):
    fns = make_train(config, env, None, None, eval_env, check=False)
    return jax.jit(vmap_seeds(fns.evaluate, seed_mesh(config.num_devices), in_axes=(0, 0, None)))


def _host_scalars(tree) -> dict:
    """Mean over seeds of every metric; per-seed values kept for p_hat."""
    out = {}
    for k, v in jax.device_get(tree).items():
        v = np.asarray(v)
        out[k] = float(v.mean())
    return out


def _shape_of(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype)


def _check_resume_devices(saved_cfg: dict, directory: str, c: TrainConfig) -> None:
    """One-line CheckpointError when the checkpoint split the seeds over another device count
    (see RESUMABLE_FIELDS: the split changes per-seed results in the last bits)."""
    from .checkpoint import CheckpointError

    saved = saved_cfg.get("num_devices") or 1  # saved before sharding existed: one device
    if saved != c.num_devices:
        raise CheckpointError(f"checkpoint in {directory} split the {c.num_seeds} seeds over {saved} "
                              f"device(s), this run over {c.num_devices}: a resume keeps the split (it changes "
                              f"results in the last bits); set num_devices={saved}, or use another run_dir or "
                              "--no-resume")


def check_resume(config: TrainConfig, directory: str):
    """What a run of ``config`` would resume from in the checkpoint folder ``directory``, checked
    before anything is written (:func:`dmfd_jax.checkpoint.plan_resume`: the newest complete
    checkpoint verifies and matches the config and device count); one-line CheckpointError
    otherwise. ``config.resume`` off: nothing to check."""
    from .checkpoint import ResumePlan, plan_resume, read_saved_config

    if not config.resume:
        return ResumePlan(None, [], [])
    c = dataclasses.replace(config, num_devices=resolve_num_devices(config.num_devices, config.num_seeds))
    plan = plan_resume(directory, config_to_dict(c), ignore=RESUMABLE_FIELDS + ("num_devices",))
    if plan.step is not None:
        import os

        _check_resume_devices(read_saved_config(os.path.join(directory, str(plan.step))), directory, c)
    return plan


def _crossed(prev_steps: int, steps: int, every: int) -> bool:
    return every > 0 and steps // every > prev_steps // every


def train(config: TrainConfig, env, params, demos: Transition | None, *, eval_env=None, logger=None,
          checkpointer=None, stop_after_chunks: int | None = None) -> TrainResult:
    """The outer loop: init (or resume), then chunks; between chunks log, evaluate and checkpoint.
    ``stop_after_chunks`` stops early (as an interruption would; used by the resume test)."""
    # the device count actually used goes into the checkpoints' config (a resume must keep it)
    c = dataclasses.replace(config, num_devices=resolve_num_devices(config.num_devices, config.num_seeds))
    demos_arg = demos if c.use_demos else None
    make_train(c, env, params, demos_arg, eval_env)  # checks (cheap, before anything compiles)
    init_v, chunk_v, eval_v = jitted_train(c, env, eval_env)
    mesh = train_mesh(c)
    # Params placed once on the mesh: a host (or device-0) array would otherwise be copied to every
    # device at each chunk. Seed keys are split like the runner state they seed. Demos only feed
    # init: copied to the devices for that call alone (they can be GBs of images; the buffers keep them).
    params = put_replicated(params, mesh)
    keys = put_seeds(seed_keys(c), mesh)
    total_chunks = num_chunks(c)
    start_chunk = 0
    runner = None
    if checkpointer is not None and c.resume and checkpointer.latest_step() is not None:
        _check_resume_devices(checkpointer.read_config(), checkpointer.directory, c)
        target = jax.eval_shape(init_v, keys, params, jax.tree.map(_shape_of, demos_arg))
        runner, saved_cfg, step = checkpointer.restore(target, config=config_to_dict(c), sharding=seed_sharding(mesh),
                                                       ignore=RESUMABLE_FIELDS + ("num_devices",))
        start_chunk = step // c.chunk_env_steps
        if logger is not None:
            logger.message(f"resumed from checkpoint at env step {step} ({checkpointer.directory})")
    if runner is None:
        runner = init_v(keys, params, put_replicated(demos_arg, mesh))
    if logger is not None and mesh.size > 1:
        logger.message(f"{c.num_seeds} seeds split over {mesh.size} devices ({c.num_seeds // mesh.size} per device)")
    history: list = []
    if logger is not None:
        logger.start(total=total_chunks * c.chunk_env_steps, initial=start_chunk * c.chunk_env_steps)
    t_last = time.perf_counter()
    chunks_done = start_chunk
    m: dict = {}
    for chunk in range(start_chunk, total_chunks):
        if stop_after_chunks is not None and chunks_done - start_chunk >= stop_after_chunks:
            break
        runner, metrics = chunk_v(runner, params)
        chunks_done = chunk + 1
        steps = chunks_done * c.chunk_env_steps
        prev = steps - c.chunk_env_steps
        m = _host_scalars(metrics)  # blocks until the chunk is done
        dt = time.perf_counter() - t_last
        t_last = time.perf_counter()
        m["env_steps_per_s"] = c.chunk_env_steps * c.num_seeds / dt
        m["updates_per_s"] = c.chunk_env_steps * c.updates_per_step * c.num_seeds / dt
        last = chunks_done == total_chunks
        if _crossed(prev, steps, c.eval_every) or last:
            ev = jax.device_get(eval_v(runner, put_seeds(eval_keys(c, chunk), mesh), params))
            phat = np.asarray(ev["normalized_performance"])  # [seeds, episodes]
            rec = {"env_steps": steps, **{f"eval_{k}": v for k, v in episode_stats(phat).items()},
                   "eval_return": float(np.mean(ev["return"])),
                   "eval_seed_means": [float(x) for x in phat.mean(axis=1)]}
            history.append(rec)
            if logger is not None:
                logger.log(steps, rec, kind="eval")
        if logger is not None:
            logger.log(steps, m, kind="train")
            logger.advance(c.chunk_env_steps, m)
        if checkpointer is not None and (_crossed(prev, steps, c.checkpoint_every) or last):
            checkpointer.save(steps, runner, config_to_dict(c), policy=runner.agent.actor_params)
    if logger is not None:
        logger.finish()
    return TrainResult(runner=runner, history=history, chunks_done=chunks_done, metrics=m)


# ------------------------------------------------------------------------------------------------
def save_demos(path: str, demos: Transition) -> None:
    """Store demonstration transitions as an .npz (flat field names)."""
    arrays = {"obs_state": demos.obs.state, "action": demos.action, "reward": demos.reward,
              "next_obs_state": demos.next_obs.state, "terminated": demos.terminated,
              "truncated": demos.truncated}
    if demos.obs.image is not None:
        arrays.update(obs_image=demos.obs.image, next_obs_image=demos.next_obs.image)
    np.savez(path, **{k: np.asarray(v) for k, v in arrays.items()})


DEMO_KEYS = ("obs_state", "action", "reward", "next_obs_state", "terminated", "truncated")


def load_demos(path: str) -> Transition:
    """Read :func:`save_demos`' .npz (no pickle); one-line ValueError for a missing, unreadable or
    incomplete file (:func:`check_demos` then checks its contents against the env)."""
    import zipfile

    from .env import Observation

    try:
        with np.load(path, allow_pickle=False) as f:
            d = {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise ValueError(f"demos_path {path}: file not found") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as err:
        raise ValueError(f"demos_path {path}: unreadable ({type(err).__name__}: {err})") from None
    missing = [k for k in DEMO_KEYS if k not in d]
    if missing:
        raise ValueError(f"demos_path {path}: array {missing[0]} is missing (holds {', '.join(sorted(d))})")
    if ("obs_image" in d) != ("next_obs_image" in d):
        raise ValueError(f"demos_path {path}: array {'next_obs_image' if 'obs_image' in d else 'obs_image'} is missing")
    n = d["action"].shape[0]
    nxt = Observation(state=d["next_obs_state"], image=d.get("next_obs_image"))
    return Transition(obs=Observation(state=d["obs_state"], image=d.get("obs_image")), action=d["action"],
                      reward=d["reward"], next_obs=nxt,
                      terminated=d["terminated"].astype(bool), truncated=d["truncated"].astype(bool),
                      is_demo=np.ones(n, bool))


# ------------------------------------------------------------------------------------------------
def make_env(name: str, num_envs: int, obs_mode: str, horizon: int | None = None):
    """``(env, params)`` by name: the probe envs here, everything else through
    :func:`dmfd_jax.env.make`. One-line ValueError for an unknown name or an unsupported obs_mode."""
    if horizon is not None and horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if name in PROBE_ENVS:
        from .agents.probe_env import make_probe

        modes = ("state",) if name == "probe_state" else ("state", "image")
        if obs_mode not in modes:
            raise ValueError(f"env {name!r} has no {obs_mode!r} observations (supported: {', '.join(modes)})")
        kw = {} if horizon is None else {"horizon": horizon}
        return make_probe(num_envs, obs_mode, obs_modes=modes, **kw)
    from . import env as env_lib

    kw = {"num_envs": num_envs, "obs_mode": obs_mode}
    if horizon is not None:
        kw["horizon"] = horizon
    try:
        env, params = env_lib.make(name, **kw)
    except ValueError as err:
        msg = str(err).splitlines()[0] if str(err) else repr(err)
        if msg.startswith("unknown environment"):
            msg += ", " + ", ".join(PROBE_ENVS)
        raise ValueError(msg) from err
    modes = getattr(env, "obs_modes", None)
    if modes is not None and obs_mode not in modes:
        raise ValueError(f"env {name!r} has no {obs_mode!r} observations (supported: {', '.join(modes)})")
    return env, params


def get_demos(config: TrainConfig, env, params, key=None):
    """``(demos, params)``: demo transitions for the buffer, and ``params`` with the RSI references.

    * probe envs: ``config.demos_path`` (.npz of :func:`save_demos`) or ``demo_episodes`` generated
      with ``env.expert_action``; the RSI bank is rebuilt from them.
    * the real tasks: a :mod:`dmfd_jax.demos` dataset loaded from ``config.demos_path`` (checked
      against the env) or generated with the task's expert; ``demos.with_demos`` adds RSI/IR.
    ``(None, params)`` when the preset uses no demos."""
    if not config.use_demos:
        return None, params
    key = jax.random.PRNGKey(config.seed + 104729) if key is None else key
    if config.env in PROBE_ENVS:
        from .agents.probe_env import collect_demos, rsi_bank_from_demos

        if config.demos_path:
            demos = load_demos(config.demos_path)
        else:
            demo_env = dataclasses.replace(env, num_envs=min(max(config.demo_episodes, 1), 256))
            demos = jax.device_get(collect_demos(demo_env, params, key, max(config.demo_episodes, 1)))
        check_demos(demos, env, config.demos_path or "generated demos")
        return repeat_demos(demos, config.demo_copies), rsi_bank_from_demos(env, demos)
    from . import demos as demos_lib

    if config.demos_path:
        data = demos_lib.load(config.demos_path, env=env)
    else:
        data = demos_lib.generate(env, params, key, max(config.demo_episodes, 1), noise=config.demo_noise)
    demos = transitions_from_dataset(data)
    check_demos(demos, env, config.demos_path or "generated demos")
    params = demos_lib.with_demos(params, data, env=env)
    if config.reward_norm:
        demos, params = normalize_rewards(demos, params)
    return repeat_demos(demos, config.demo_copies), params


def normalize_rewards(demos: Transition, params):
    """Demo rewards and the env's reward scale divided by the demos' mean |reward| (see
    ``TrainConfig.reward_norm``): every reward the agent sees, offline and online, on one O(1) scale."""
    scale = float(np.mean(np.abs(np.asarray(demos.reward, np.float64))))
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"reward_norm: the demos' mean |reward| is {scale}; nothing to normalise by")
    return (demos.replace(reward=(np.asarray(demos.reward) / scale).astype(np.float32)),
            params.replace(reward_scale=params.reward_scale / scale))


def repeat_demos(demos: Transition, copies: int) -> Transition:
    """The demo rows ``copies`` times over (whole set after whole set, so a FIFO overwrites the copies of
    the oldest rows first, as it would the rows themselves). RSI still draws from the distinct episodes."""
    if copies == 1:
        return demos
    if copies < 1:
        raise ValueError(f"demo_copies must be >= 1, got {copies}")
    return jax.tree.map(lambda x: np.concatenate([np.asarray(x)] * copies, axis=0), demos)


def transitions_from_dataset(data) -> Transition:
    """Flat buffer rows [J T, ...] from a :class:`dmfd_jax.demos.Dataset` (episode order)."""
    from .env import Observation

    t = data.transitions()
    n = t["action"].shape[0]
    terminated = t["terminated"].astype(bool)
    return Transition(obs=Observation(state=t["obs"], image=t.get("image")), action=t["action"].astype(np.float32),
                      reward=t["reward"].astype(np.float32),
                      next_obs=Observation(state=t["next_obs"], image=t.get("next_image")),
                      terminated=terminated, truncated=t["done"].astype(bool) & ~terminated,
                      is_demo=np.ones(n, bool))
