"""DMfD trainer: PureJaxRL's shape (everything on device, vmapped over seeds) with Brax's outer loop
(log, evaluate and checkpoint between jitted chunks).

    train = make_train(config, env, params, demos)          # pure functions, nothing compiled yet
    runner = jax.jit(jax.vmap(train.init, (0, None, None)))(seed_keys, params, demos)
    chunk = jax.jit(jax.vmap(train.train_chunk, (0, None)), donate_argnums=0)
    runner, metrics = chunk(runner, params)                  # chunk_env_steps env steps per seed
    result = jax.vmap(train.evaluate, (0, 0, None))(runner, eval_keys, params)

Env params and demos are explicit arguments (not closures), so large arrays (RSI banks, demo
images) are never baked into the compiled program as constants; ``in_axes=None`` shares them across
seeds. :func:`jitted_train` returns a :class:`Trainer` that owns those programs, jitted once, with the
seed axis split over ``num_devices`` devices (:mod:`dmfd_jax.training.parallel`: each device runs the vmap above
on its seeds); :func:`train` is the outer Python loop over them, with ``progress_fn`` / ``on_eval``
callbacks. The configuration and its resolution are :mod:`dmfd_jax.training.config` (re-exported here).

One *iteration* = every one of ``num_envs`` envs takes one step (the transitions go to the buffer,
finished envs are reset, with RSI where a Bernoulli(rsi_prob) draw says so), then
``updates_per_step * num_envs`` gradient updates. The paper's "collect 50 env steps, then do 50
updates" is ``num_envs=50, updates_per_step=1``. A *chunk* is a ``lax.scan`` over
``chunk_env_steps / num_envs`` iterations.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import env as env_lib
from .agents import losses
from .agents.dmfd import ALGOS, AgentState, agent_augments, make_agent
from .data.buffer import BufferState, make_buffer
from .stats import describe as episode_stats  # noqa: F401  (re-exported: experiments/eval.py)
from .training.config import (  # noqa: F401  (re-exported: the config's names were train's before config.py)
    CPU_BUDGET,
    CPU_BUDGET_PER_ENV,
    CPU_LEARNING,
    PROBE_ENVS,
    RESUMABLE_FIELDS,
    TrainConfig,
    apply_budget,
    budget_values,
    check_config,
    config_from_dict,
    config_to_dict,
    num_chunks,
    resolve_budget,
    resolve_config,
)
from .training.parallel import put_replicated, put_seeds, resolve_num_devices, seed_mesh, seed_sharding, vmap_seeds
from .types import Observation, TimeStep, Transition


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
            from .agents.bc import bc_pretrain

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
        return agent_state, jax.tree.map(jnp.nanmean, m)  # NaN: a metric of a step skipped (every-k updates)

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
        metrics = jax.tree.map(jnp.nanmean, m)  # as in _update_steps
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


EVAL_KEY_OFFSET = 7919
"""Evaluation keys come from PRNGKey(seed + this): a stream apart from training's PRNGKey(seed)."""


def eval_key_split(seed: int, index: int, num_seeds: int) -> jnp.ndarray:
    """[num_seeds] evaluation keys that depend only on (seed, index): evaluating never perturbs training.
    The trainer's index is the chunk (:func:`eval_keys`), the sweep's curve the env step."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed + EVAL_KEY_OFFSET), index), num_seeds)


def eval_keys(config: TrainConfig, chunk: int) -> jnp.ndarray:
    """The trainer's evaluation keys after ``chunk``."""
    return eval_key_split(config.seed, chunk, config.num_seeds)


class TrainResult(NamedTuple):
    runner: RunnerState  # batched over seeds
    history: list  # eval records
    chunks_done: int
    metrics: dict  # the last chunk's train metrics (mean over seeds)


# The resumable fields but the demo ones shape no program: the number of demo episodes sets the shape of
# the RSI bank in ``params``, so another count needs another trainer (it would retrace the chunk).
_PROGRAM_FREE_FIELDS = tuple(f for f in RESUMABLE_FIELDS if f not in ("demo_episodes", "demos_path"))


class Trainer:
    """The compiled programs of one training configuration, owned by this object (nothing is memoised
    at module level: build one trainer and hand it to every :func:`train` call that should share the
    programs, e.g. a run and its resumption):

    * ``init(seed_keys [S, 2], params, demos) -> runner [S, ...]``
    * ``train_chunk(runner, params) -> (runner, metrics [S])`` (donates ``runner``)
    * ``evaluate(runner, eval_keys [S, 2], params) -> {p_hat, return} [S, E_eval]`` on ``eval_env``
      (:meth:`evaluator` gives the same program for another eval env)

    The seed axis is split over :attr:`mesh` (``config.num_devices``): each device runs the vmap on
    its ``S / num_devices`` seeds (:func:`dmfd_jax.training.parallel.vmap_seeds`), and every output stays split
    that way. Host arrays and uncommitted device arrays are moved by jit; arrays committed to other
    devices are jit's "incompatible devices" error, so :func:`train` places everything once up front
    (:func:`dmfd_jax.training.parallel.put_seeds`, :func:`~dmfd_jax.training.parallel.put_replicated`). ``train_chunk``
    carries a retrace guard (:func:`max_traces`, n=1): a second trace of the same program is a bug (it
    would recompile the whole chunk; another demo count, hence RSI-bank shape, needs another trainer)."""

    def __init__(self, config: TrainConfig, env, eval_env=None):
        self.config = dataclasses.replace(config, num_devices=resolve_num_devices(config.num_devices,
                                                                                  config.num_seeds))
        self.env, self.eval_env = env, eval_env
        self.mesh = seed_mesh(self.config.num_devices)
        fns = make_train(self.config, env, None, None, None, check=False)
        self.init = jax.jit(vmap_seeds(fns.init, self.mesh, in_axes=(0, None, None)))
        chunk = max_traces(fns.train_chunk, n=1)
        self.train_chunk = jax.jit(vmap_seeds(chunk, self.mesh, in_axes=(0, None)), donate_argnums=0)
        self._evaluators: dict = {}
        self.evaluate = self.evaluator(eval_env)

    def evaluator(self, eval_env=None):
        """The jitted, seed-vmapped ``evaluate`` on ``eval_env`` (None: the training env), built once per env."""
        if eval_env not in self._evaluators:
            fns = make_train(self.config, self.env, None, None, eval_env, check=False)
            self._evaluators[eval_env] = jax.jit(vmap_seeds(fns.evaluate, self.mesh, in_axes=(0, 0, None)))
        return self._evaluators[eval_env]

    def serves(self, config: TrainConfig, env, eval_env=None) -> bool:
        """Whether these programs are the ones ``config`` on ``env`` needs (the resumable fields aside)."""
        def key(c: TrainConfig) -> dict:
            c = dataclasses.replace(c, num_devices=resolve_num_devices(c.num_devices, c.num_seeds))
            return {k: v for k, v in config_to_dict(c).items() if k not in _PROGRAM_FREE_FIELDS}
        return env == self.env and eval_env == self.eval_env and key(config) == key(self.config)


def jitted_train(config: TrainConfig, env, eval_env=None) -> Trainer:
    """A new :class:`Trainer` (its programs compile on first call)."""
    return Trainer(config, env, eval_env)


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
    from .training.checkpoint import CheckpointError

    saved = saved_cfg.get("num_devices") or 1  # saved before sharding existed: one device
    if saved != c.num_devices:
        raise CheckpointError(f"checkpoint in {directory} split the {c.num_seeds} seeds over {saved} "
                              f"device(s), this run over {c.num_devices}: a resume keeps the split (it changes "
                              f"results in the last bits); set num_devices={saved}, or use another run_dir or "
                              "--no-resume")


def check_resume(config: TrainConfig, directory: str):
    """What a run of ``config`` would resume from in the checkpoint folder ``directory``, checked
    before anything is written (:func:`dmfd_jax.training.checkpoint.plan_resume`: the newest complete
    checkpoint verifies and matches the config and device count); one-line CheckpointError
    otherwise. ``config.resume`` off: nothing to check."""
    from .training.checkpoint import ResumePlan, plan_resume, read_saved_config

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
          checkpointer=None, stop_after_chunks: int | None = None, trainer: Trainer | None = None,
          progress_fn=None, on_eval=None) -> TrainResult:
    """The outer loop: init (or resume), then chunks; between chunks log, evaluate and checkpoint.

    * ``trainer``: the compiled programs to use (:func:`jitted_train`; None: new ones). Runs that hand
      the same trainer share its programs (a run and its resumption in one process compile once).
    * ``progress_fn(env_steps, metrics)`` after every chunk, with its train metrics (mean over seeds).
    * ``on_eval(env_steps, runner) -> dict | None`` replaces the built-in evaluation at the evaluation
      points (every ``eval_every`` env steps and after the last chunk): the dict it returns, if any, is
      logged and goes to the history. The built-in one runs ``eval_env`` from ``eval_keys(config, chunk)``.
    * ``stop_after_chunks`` stops early (as an interruption would; used by the resume test)."""
    # the device count actually used goes into the checkpoints' config (a resume must keep it)
    c = dataclasses.replace(config, num_devices=resolve_num_devices(config.num_devices, config.num_seeds))
    demos_arg = demos if c.use_demos else None
    make_train(c, env, params, demos_arg, eval_env)  # checks (cheap, before anything compiles)
    if trainer is None:
        trainer = jitted_train(c, env, eval_env)
    elif not trainer.serves(c, env, eval_env):
        raise ValueError("train(): the trainer was built for another configuration, env or eval env")
    init_v, chunk_v, eval_v = trainer.init, trainer.train_chunk, trainer.evaluate
    mesh = trainer.mesh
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
            if on_eval is None:
                ev = jax.device_get(eval_v(runner, put_seeds(eval_keys(c, chunk), mesh), params))
                phat = np.asarray(ev["normalized_performance"])  # [seeds, episodes]
                rec = {"env_steps": steps, **{f"eval_{k}": v for k, v in episode_stats(phat).items()},
                       "eval_return": float(np.mean(ev["return"])),
                       "eval_seed_means": [float(x) for x in phat.mean(axis=1)]}
            else:
                rec = on_eval(steps, runner)
            if rec is not None:
                history.append(rec)
                if logger is not None:
                    logger.log(steps, rec, kind="eval")
        if logger is not None:
            logger.log(steps, m, kind="train")
            logger.advance(c.chunk_env_steps, m)
        if progress_fn is not None:
            progress_fn(steps, m)
        if checkpointer is not None and (_crossed(prev, steps, c.checkpoint_every) or last):
            checkpointer.save(steps, runner, config_to_dict(c), policy=runner.agent.actor_params)
    if logger is not None:
        logger.finish()
    return TrainResult(runner=runner, history=history, chunks_done=chunks_done, metrics=m)


# ------------------------------------------------------------------------------------------------
def make_env(name: str, num_envs: int, obs_mode: str, horizon: int | None = None):
    """``(env, params)`` by name: :func:`dmfd_jax.env.make` (the tasks and the probe test envs) with
    its error cut to one line."""
    try:
        return env_lib.make(name, num_envs=num_envs, obs_mode=obs_mode, horizon=horizon)
    except ValueError as err:
        msg = str(err).splitlines()[0] if str(err) else repr(err)
        raise ValueError(msg) from err


def get_demos(config: TrainConfig, env, params, key=None):
    """``(demos, params)``: demo transitions for the buffer, and ``params`` with the RSI references.

    * probe envs: a :mod:`dmfd_jax.data.demos` dataset (:func:`dmfd_jax.tasks.probe.dataset`) loaded from
      ``config.demos_path`` or ``demo_episodes`` generated with ``env.expert_action``; the RSI bank is
      rebuilt from them.
    * the real tasks: a :mod:`dmfd_jax.data.demos` dataset loaded from ``config.demos_path`` (checked
      against the env) or generated with the task's expert; ``demos.with_demos`` adds RSI/IR.
    ``(None, params)`` when the preset uses no demos."""
    if not config.use_demos:
        return None, params
    key = jax.random.PRNGKey(config.seed + 104729) if key is None else key
    from .data import demos as demos_lib

    if config.env in PROBE_ENVS:
        from .tasks.probe import collect_demos, rsi_bank_from_demos

        if config.demos_path:
            demos = transitions_from_dataset(demos_lib.load(config.demos_path, env=env))
        else:
            demo_env = dataclasses.replace(env, num_envs=min(max(config.demo_episodes, 1), 256))
            demos = jax.device_get(collect_demos(demo_env, params, key, max(config.demo_episodes, 1)))
        check_demos(demos, env, config.demos_path or "generated demos")
        return repeat_demos(demos, config.demo_copies), rsi_bank_from_demos(env, demos)
    if config.demos_path:
        data = demos_lib.load(config.demos_path, env=env)
    else:
        data = demos_lib.generate(env, params, key, max(config.demo_episodes, 1), noise=config.demo_noise,
                                  noise_holding=config.demo_noise_holding)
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
    """Flat buffer rows [J T, ...] from a :class:`dmfd_jax.data.demos.Dataset` (episode order)."""
    t = data.transitions()
    n = t["action"].shape[0]
    terminated = t["terminated"].astype(bool)
    return Transition(obs=Observation(state=t["obs"], image=t.get("image")), action=t["action"].astype(np.float32),
                      reward=t["reward"].astype(np.float32),
                      next_obs=Observation(state=t["next_obs"], image=t.get("next_image")),
                      terminated=terminated, truncated=t["done"].astype(bool) & ~terminated,
                      is_demo=np.ones(n, bool))
