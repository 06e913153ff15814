"""The training run's configuration and its one resolution pipeline.

    config = resolve_config(TrainConfig(env="cloth_fold_diag", algo="dmfd", budget="cpu"))

A field left ``None`` is unset, and only ``None`` is: a value set by the user, even the paper's default,
always wins. :func:`resolve_config` fills every unset field, in this order: the budget
(:func:`apply_budget`: the 'cpu' budget's ``CPU_BUDGET``, ``CPU_LEARNING`` and ``CPU_BUDGET_PER_ENV``;
the paper's budget fills nothing), then the ALGO preset and the observation mode (the paper's protocol,
``PAPER_LOOP``), then the agent: the ALGO preset with its per-environment values, the budget's agent
values, the paper's (:func:`dmfd_jax.agents.config.resolve_agent_config`). :func:`check_config` then
validates the result.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax

from .. import env as env_lib
from ..agents.config import AGENT_DEFAULTS, ALGOS, AgentConfig, check_agent_config, resolve_agent_config
from ..sim.defaults import SIM_KERNELS
from .parallel import resolve_num_devices

PROBE_ENVS = env_lib.TEST_ENVS


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """DMfD / AWAC / SAC / SAC-LfD training run (defaults: the paper's protocol).
    Fields left ``None`` take the ALGO preset's or the observation mode's value."""

    env: str = "probe"
    """Environment name (dmfd_jax.env.registered() lists them; 'probe' / 'probe_state' are test envs)."""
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
    num_envs: int | None = None
    """Parallel envs (None: the budget's, else 50); every iteration steps each once, then does
    updates_per_step * num_envs updates."""
    updates_per_step: float = 1.0
    """Gradient updates per env step (UTD ratio; the reference does 1)."""
    chunk_env_steps: int | None = None
    """Env steps per jitted chunk (per seed; None: the budget's, else 5000); logging, evaluation and
    checkpoints happen between chunks."""
    num_seeds: int = 1
    """Independent seeds trained in one vmapped program."""
    num_devices: int | None = None
    """Devices the seeds are split over, num_seeds / num_devices each (None: every visible device,
    reduced to the largest count that divides num_seeds). A resumed run must use the same count."""
    seed: int = 0
    """Base random seed (seed i of the run uses split(PRNGKey(seed), num_seeds)[i])."""
    horizon: int | None = None
    """Episode horizon passed to the env factory (None: the env's default, 75 in the paper)."""
    env_overrides: tuple[str, ...] = ()
    """Task-spec fields replaced for this run, each 'dotted.field=value' with a TOML value (fields: the env's
    file in envs/): ``object.resolution=120`` trains a cloth task on the paper's 120 x 120 grid. The demos,
    the evaluation and the checks of a resumed run use the overridden task (a resume must be given the same
    overrides again: a run is refused against a config that differs); the probe test envs take none."""
    sim_kernel: str = "passes"
    """How Warp runs the cloth simulator's passes (sim.defaults.SIM_KERNELS): 'passes', one launch each (the
    reference, fastest at large batches); 'fused' or 'shared', one launch per simulator step per env, the
    env's positions in global or shared memory (for the few envs of an image run). The same result either
    way, so a run may resume under another."""
    rsi_prob: float | None = None
    """Probability that a finished training episode restarts by RSI (None: preset; dmfd 0.2 state / 0.3 image)."""
    use_demos: bool | None = None
    """Pre-fill the buffer with demonstrations (None: preset; all but sac)."""
    demo_episodes: int | None = None
    """Expert episodes to generate when no demos_path is given (None: 8000 as the paper, or the budget's)."""
    demo_noise: float | None = None
    """DART noise of the generated demos: std of the Gaussian added to the expert's executed picker moves,
    spread from 0 to this over each batch (None: the budget's; the paper's demos are noise-free, 0)."""
    demo_batch: int | None = None
    """Envs simulated at once while the demos are generated (None: the budget's, else num_envs; a width other
    than num_envs is capped at demo_episodes). On a threaded CPU simulator a wider batch makes each demo
    cheaper; demo_noise is spread over each batch, so the batch shapes the demo set too. The probe test envs
    make theirs at their own width."""
    demo_noise_holding: bool | None = None
    """Put the DART noise (demo_noise) only on the moves of pickers that hold a particle (None: the budget's,
    else off): the grasp stays the expert's, and the demos show the expert pulling the object back into
    shape after a perturbed move while holding it, the states an imitating policy drifts into."""
    reward_norm: bool | None = None
    """Divide every reward (demos and online) by the demo transitions' mean |reward|, so returns are O(1)
    and the critic fits within a short run (None: the budget's; the paper keeps the raw x50 rewards). Needs
    demos; p_hat is unchanged."""
    offline_updates: int | None = None
    """Gradient updates of the agent's own loss (its w_E: ``offline_entropy_weight``) on the demo rows alone
    before the first env step (AWAC's offline phase; None: the budget's; the paper has none, 0)."""
    offline_entropy_weight: float | None = None
    """w_E of the actor loss during the offline phase only (None: the budget's, which sets it for DMfD only,
    else the agent's own ``entropy_weight``; the 'cpu' budget's Straighten Rope: 0). With 0 the phase is
    AWAC's: on demo rows alone the critic has seen no other action, and the entropy term's -Q(s, a~) pushes
    the policy towards actions where the critic extrapolates (AWAC's argument for weighting the buffer's
    actions instead); online, the agent's own w_E applies."""
    demo_copies: int = 1
    """Each demo transition is put this many times in the buffer (the paper's ablation: 100 episodes x 80)."""
    demos_path: str | None = None
    """A dmfd_jax.data.demos dataset (<name>.npz + <name>.json, as experiments/experts.py writes) instead of
    generating the demos."""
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
    eval_every: int | None = None
    """Evaluate (deterministic actions, p_hat at the horizon) every this many env steps (0 = only at the end;
    None: the budget's, else 10,000)."""
    eval_episodes: int | None = None
    """Episodes per seed in each evaluation (None: the budget's, else 10 as the reference validates on)."""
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
    """experiments/train.py: write each seed's final policy as a GIF, 256 px from the task camera
    (final_policy.gif for seed 0, final_policy_seed{k}.gif for the others)."""
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    """Agent hyper-parameters."""


# Fields that may change between a run and its resumption (they do not shape the runner state).
# num_devices is NOT one, although each seed runs the same ops on the same keys whatever the split:
# a device's vmap batches num_seeds / num_devices seeds, and XLA reduces and fuses a batch of 1, 2
# or 4 differently (measured on CPU, tests/test_parallel.py: after 200 env steps the parameters agree
# to ~1e-7 relative, the Adam moments to ~1e-6; training amplifies that). A resume keeps the device
# count, so it continues bit for bit (train() says so in one line when the count differs; the
# Checkpointer itself can restore onto any mesh).
RESUMABLE_FIELDS = ("total_env_steps", "eval_every", "eval_episodes", "checkpoint_every", "keep_checkpoints",
                    "run_dir", "resume", "progress", "tensorboard", "demos_path", "demo_episodes", "demo_batch",
                    "gif", "sim_kernel")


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
# Only fields left at None are filled from it.
CPU_BUDGET = dict(total_env_steps_state=2_000, total_env_steps_image=1_000, demo_episodes=8, eval_every=500,
                  eval_episodes=10, chunk_env_steps=500, num_envs=10, agent=dict(hidden_dim=256))
# The learning knobs, for the paper's tasks (the probe env's tests check the paper's algorithm itself).
CPU_LEARNING = dict(demo_noise=0.0, offline_updates=2_000, reward_norm=True,
                    agent=dict(obs_norm=True, activation="relu", actor_lr=1e-3, critic_lr=1e-3))
# The diagonal tasks: 40 noisy demos give the coverage (with 20, one seed in three never grasped); they start
# from one state and are evaluated with the mean action, so every evaluation episode of a seed is the same
# episode: 4 of them instead of 10 (each costs as much simulation as a demo on a CPU). Made 10 at a time: the
# noise spread over 10 envs keeps four clean episodes of the one start (all 40 at once, with one, lost a seed).
_CPU_CLOTH_DIAG = dict(total_env_steps_state=100, chunk_env_steps=100, demo_episodes=40, demo_noise=0.05,
                       offline_updates=10_000, eval_every=0, eval_episodes=4)
# Cloth Fold: the same recipe; its starts are random (size, rotation), so all 10 evaluation episodes count, and
# its demos are made all at once (demo_batch): the threaded CPU simulator makes a wide batch cheaper per
# episode. 128 of them: with the expert's still grasp (CLOTH_FOLD_PLAN.grasp_steps) the policies' grasps hit
# and generalising over the starts became the limit (64 demos scored less, 20,000 offline updates less still:
# experiments/results/learning_cpu_grasp_hold_cloth_fold.json).
# Its offline phase is AWAC's (offline_entropy_weight 0), as the rope's: it scored more than with the entropy
# term both on the budget's seeds and on the held-out ones of --seed 1, the first change of those tried that did
# (wider networks, larger batches, more updates or demos, moved demo copies, another actor learning rate or
# weight decay, an expert with a flag zone or a height tolerance on its grasp did not hold up on the held-out
# seeds or were not better: experiments/results/learning_cpu_cloth_fold_variants.json).
# Its policy is the actor averaged over its last updates (actor_ema 0.002: about the last 500 of the offline
# phase's), not the last iterate: of the settings tried, the second that scored more on both the budget's seeds
# and the held-out ones (learning_cpu_cloth_fold_variants.json, ema2_s0 / ema2_s1), so part of the seeds' spread
# was the last iterate's SGD noise.
_CPU_CLOTH_FOLD = dict(_CPU_CLOTH_DIAG, eval_episodes=10, demo_episodes=128, demo_batch=128,
                       offline_entropy_weight=0.0, agent=dict(actor_ema=0.002))
# Straighten Rope: its grasps and pulls take a few steps of each demo (the rest is holding the rope straight), so
# the policy's approach generalises only from many demos; DART noise on the holding pickers alone shows the expert
# pulling the rope back into shape after a perturbed move (noise on the approach makes the grasp miss). As on the
# cloth, the run is its offline phase and one short online chunk: at this budget the critic does not fit (its loss
# grows, the advantage weights collapse onto a few rows) and a longer online phase moves the policy away from the
# demos; the minutes go to the demos and to offline updates instead (the score rose with both; doubling the demos
# without more updates lowered it: experiments/results/learning_cpu_rope_budget.json). DMfD's offline phase is
# AWAC's (offline_entropy_weight 0): with its entropy term there DMfD scored below AWAC over 3 and 5 seeds (an
# earlier install, learning_cpu_rope_5seeds.json), without it above AWAC over 3 and 5 seeds (learning_cpu.json
# and the same file, constraints.txt's versions; the entropy term offline is unmeasured with them). That holds
# for this budget's short online phase: after a longer one the policy of the entropy-free offline phase scored
# lower (learning_cpu_rope_online.json, the earlier install). Cloth Fold drops it too (above); the diagonal
# tasks keep the term (their DMfD rows meet their targets with it; without it they are not measured).
CPU_BUDGET_PER_ENV = {"straighten_rope": dict(total_env_steps_state=100, chunk_env_steps=100, demo_episodes=768,
                                              demo_noise=0.2, demo_noise_holding=True, offline_updates=20_000,
                                              offline_entropy_weight=0.0, eval_every=0),
                      "cloth_fold": _CPU_CLOTH_FOLD, "cloth_fold_diag": _CPU_CLOTH_DIAG,
                      "cloth_fold_diag_pinned": _CPU_CLOTH_DIAG, "cloth_fold_diag_unpinned": _CPU_CLOTH_DIAG}


# The paper's loop sizes: num_envs, chunk_env_steps, eval_every and eval_episodes where neither the user nor
# the budget sets them.
PAPER_LOOP = dict(num_envs=50, chunk_env_steps=5000, eval_every=10_000, eval_episodes=10)


def budget_values(config: TrainConfig) -> dict:
    """The resolved budget's values for this env ({} for the paper's budget)."""
    if resolve_budget(config.budget) == "paper":
        return {}
    learning = {} if config.env in PROBE_ENVS else CPU_LEARNING
    per_env = CPU_BUDGET_PER_ENV.get(config.env, {})
    return {**CPU_BUDGET, **learning, **per_env,
            "agent": {**CPU_BUDGET["agent"], **learning.get("agent", {}), **per_env.get("agent", {})}}


def resolve_budget(budget: str) -> str:
    if budget not in ("auto", "paper", "cpu"):
        raise ValueError(f"budget must be 'auto', 'paper' or 'cpu', got {budget!r}")
    if budget == "auto":
        return "paper" if jax.default_backend() == "gpu" else "cpu"
    return budget


def apply_budget(config: TrainConfig) -> TrainConfig:
    """Fill the budget's values into the fields the user left unset (None)."""
    budget = resolve_budget(config.budget)
    if budget == "paper":
        return dataclasses.replace(config, budget=budget)
    image = config.obs_mode == "image"
    b = budget_values(config)
    fill: dict[str, Any] = {"budget": budget}
    if config.total_env_steps is None:
        fill["total_env_steps"] = b["total_env_steps_image"] if image else b["total_env_steps_state"]
    for name in ("demo_episodes", "demo_noise", "demo_noise_holding", "demo_batch"):
        if getattr(config, name) is None and name in b:
            fill[name] = b[name]
    # the offline phase and the reward scale come from the demos: only where the method has demos
    preset = ALGOS.get(config.algo, ALGOS["dmfd"])  # an unknown ALGO is reported by resolve_config
    uses_demos = config.use_demos if config.use_demos is not None else preset.use_demos
    if config.reward_norm is None and "reward_norm" in b:
        fill["reward_norm"] = b["reward_norm"] and uses_demos
    if config.offline_updates is None and "offline_updates" in b:
        fill["offline_updates"] = b["offline_updates"] if uses_demos else 0
    # only where the preset mixes both actor terms (DMfD): AWAC has no entropy term, SAC-LfD no other
    w_e = preset.agent.get("entropy_weight", 0.0)
    if config.offline_entropy_weight is None and "offline_entropy_weight" in b and 0.0 < w_e < 1.0:
        fill["offline_entropy_weight"] = b["offline_entropy_weight"]
    for name in ("eval_every", "eval_episodes", "chunk_env_steps", "num_envs"):
        if getattr(config, name) is None:
            fill[name] = b[name]
    return dataclasses.replace(config, **fill)


def check_env_overrides(env: str, overrides) -> tuple[str, ...]:
    """``overrides`` as the tuple TrainConfig keeps (a list, as JSON and a sweep's --set give it, or one string
    for a single item), checked against the env's spec without building the env: one-line ValueError for a
    malformed item or form, an unknown field or value, or a test env (it has no spec)."""
    from ..tasks.spec import override, override_items, parse_overrides

    items = override_items(overrides)  # the forms are the task layer's: dmfd_jax.gym takes the same ones
    if not items:
        return ()
    if env in PROBE_ENVS:
        raise ValueError(f"env overrides apply to the task specs (envs/*.toml); {env!r} is a test env")
    from ..tasks import get_spec

    override(get_spec(env), parse_overrides(items))
    return items


def resolve_config(config: TrainConfig) -> TrainConfig:
    """Validate names and fill every ``None`` from the budget, the ALGO preset and the observation
    mode. Raises ValueError with one line on a bad setting (before anything is compiled)."""
    config = apply_budget(config)
    config = dataclasses.replace(config, env_overrides=check_env_overrides(config.env, config.env_overrides))
    if config.num_seeds < 1:  # before the device count is resolved from it
        raise ValueError(f"num_seeds must be > 0, got {config.num_seeds}")
    if config.algo not in ALGOS:
        raise ValueError(f"unknown ALGO {config.algo!r}; valid: {', '.join(ALGOS)}")
    if config.obs_mode not in ("state", "image"):
        raise ValueError(f"obs_mode must be 'state' or 'image', got {config.obs_mode!r}")
    if config.sim_kernel not in SIM_KERNELS:
        raise ValueError(f"unknown sim_kernel {config.sim_kernel!r}; valid: {', '.join(SIM_KERNELS)}")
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
    if config.demo_noise_holding is None:
        fill["demo_noise_holding"] = False
    if config.offline_updates is None:
        fill["offline_updates"] = 0
    if config.reward_norm is None:
        fill["reward_norm"] = False
    if config.run_dir is None:
        fill["run_dir"] = f"runs/{config.env}_{config.obs_mode}_{config.algo}_seed{config.seed}"
    for name, value in PAPER_LOOP.items():
        if getattr(config, name) is None:
            fill[name] = value
    if config.demo_batch is None:
        fill["demo_batch"] = fill.get("num_envs", config.num_envs)
    # the budget's agent values go in after the ALGO preset (the baselines keep their published widths and rates)
    fill["agent"] = resolve_agent_config(config.agent, config.algo, config.env,
                                         budget=budget_values(config).get("agent"))
    fill["num_devices"] = resolve_num_devices(config.num_devices, config.num_seeds)
    c = dataclasses.replace(config, **fill)
    check_config(c)
    return c


def check_config(c: TrainConfig) -> None:
    if c.total_env_steps <= 0:
        raise ValueError(f"total_env_steps must be > 0, got {c.total_env_steps}")
    for name in ("num_envs", "num_seeds", "chunk_env_steps", "buffer_capacity", "eval_episodes",
                 "keep_checkpoints", "demo_copies", "demo_batch"):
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
    if c.offline_entropy_weight is not None and not 0.0 <= c.offline_entropy_weight <= 1.0:
        raise ValueError(f"offline_entropy_weight must be in [0, 1], got {c.offline_entropy_weight}")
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
    """The TrainConfig a run saved (its config.json). An agent field the run's code did not have yet is
    filled with its default: a new field's default keeps the behaviour of the code before it, so a run
    saved earlier still loads, as the agent it trained."""
    d = dict(d)
    if "env_overrides" in d:  # JSON keeps the tuple as a list
        d["env_overrides"] = tuple(d["env_overrides"])
    saved = d.pop("agent")
    agent = AgentConfig(**{**{k: v for k, v in AGENT_DEFAULTS.items() if k not in saved}, **saved})
    return TrainConfig(agent=agent, **d)
