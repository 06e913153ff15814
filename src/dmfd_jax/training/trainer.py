"""DMfD trainer: PureJaxRL's shape (everything on device, vmapped over seeds), the pure and jitted part
of training; the outer loop (Brax's: log, evaluate and checkpoint between jitted chunks) is
:mod:`dmfd_jax.training.loop`.

    train = make_train(config, env, params, demos)          # pure functions, nothing compiled yet
    runner = jax.jit(jax.vmap(train.init, (0, None, None)))(seed_keys, params, demos)
    chunk = jax.jit(jax.vmap(train.train_chunk, (0, None)), donate_argnums=0)
    runner, metrics = chunk(runner, params)                  # chunk_env_steps env steps per seed
    result = jax.vmap(train.evaluate, (0, 0, None))(runner, eval_keys, params)

Env params and demos are explicit arguments (not closures), so large arrays (RSI banks, demo
images) are never baked into the compiled program as constants; ``in_axes=None`` shares them across
seeds. :func:`jitted_train` returns a :class:`Trainer` that owns those programs, jitted once, with the
seed axis split over ``num_devices`` devices (:mod:`dmfd_jax.training.parallel`: each device runs the vmap above
on its seeds); :func:`dmfd_jax.training.loop.train` is the outer Python loop over them, with ``progress_fn`` /
``on_eval`` callbacks. The configuration and its resolution are :mod:`dmfd_jax.training.config`; the env and
the demos a run is fed, :mod:`dmfd_jax.training.inputs`.

One *iteration* = every one of ``num_envs`` envs takes one step (the transitions go to the buffer,
finished envs are reset, with RSI where a Bernoulli(rsi_prob) draw says so), then
``updates_per_step * num_envs`` gradient updates. The paper's "collect 50 env steps, then do 50
updates" is ``num_envs=50, updates_per_step=1``. A *chunk* is a ``lax.scan`` over
``chunk_env_steps / num_envs`` iterations.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from ..agents import losses
from ..agents.dmfd import ALGOS, AgentState, agent_augments, make_agent, policy_params
from ..data.buffer import BufferState, make_buffer
from ..types import TimeStep, Transition
from .config import RESUMABLE_FIELDS, TrainConfig, check_config, config_to_dict
from .inputs import check_demos
from .parallel import resolve_num_devices, seed_mesh, vmap_seeds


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
    # the offline phase may use another w_E (TrainConfig.offline_entropy_weight): the same networks and state
    offline_agent = agent
    if c.offline_entropy_weight is not None and c.offline_entropy_weight != c.agent.entropy_weight:
        offline_agent = make_agent(dataclasses.replace(c.agent, entropy_weight=c.offline_entropy_weight),
                                   env.action_dim, c.obs_mode == "image")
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
            from ..agents.bc import bc_pretrain

            agent_state, _ = bc_pretrain(agent, agent_state, demo_rows, jax.random.fold_in(k_agent, 1))
        if c.offline_updates > 0:  # AWAC's offline phase: the agent's loss (w_E: offline_entropy_weight) on demos
            agent_state, _ = _update_steps(agent_state, buf, jax.random.fold_in(k_agent, 2), c.offline_updates,
                                           offline_agent)
        if demo_rows is not None:
            probe, probe_return = probe_rows(demo_rows, c.agent.gamma)
        else:  # no demos: a placeholder of the same kind (keeps the checkpoint layout fixed); never read
            probe, probe_return = jax.tree.map(lambda x: x[None], example), jnp.zeros((1,), jnp.float32)
        return RunnerState(agent=agent_state, buffer=buf, env_state=env_state, timestep=ts, key=key,
                           env_steps=jnp.zeros((), jnp.int32), ep_return=jnp.zeros(e, jnp.float32),
                           rsi_episode=jnp.zeros(e, bool), probe=probe, probe_return=probe_return)

    def _update_steps(agent_state, buf, key, n: int, agent=agent):
        """``n`` gradient steps of ``agent``'s update; the buffer is read-only here (closed over, not carried)."""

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
        policy = lambda obs, k: agent.act(policy_params(runner.agent), obs)  # noqa: E731  (deterministic: mean)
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


# The resumable fields but the demo ones shape no program: the number of demo episodes sets the shape of
# the RSI bank in ``params``, so another count needs another trainer (it would retrace the chunk).
_PROGRAM_FREE_FIELDS = tuple(f for f in RESUMABLE_FIELDS if f not in ("demo_episodes", "demos_path"))


class Trainer:
    """The compiled programs of one training configuration, owned by this object (nothing is memoised
    at module level: build one trainer and hand it to every :func:`~dmfd_jax.training.loop.train` call that
    should share the programs, e.g. a run and its resumption):

    * ``init(seed_keys [S, 2], params, demos) -> runner [S, ...]``
    * ``train_chunk(runner, params) -> (runner, metrics [S])`` (donates ``runner``)
    * ``evaluate(runner, eval_keys [S, 2], params) -> {p_hat, return} [S, E_eval]`` on ``eval_env``
      (:meth:`evaluator` gives the same program for another eval env)

    The seed axis is split over :attr:`mesh` (``config.num_devices``): each device runs the vmap on
    its ``S / num_devices`` seeds (:func:`dmfd_jax.training.parallel.vmap_seeds`), and every output stays split
    that way. Host arrays and uncommitted device arrays are moved by jit; arrays committed to other
    devices are jit's "incompatible devices" error, so :func:`~dmfd_jax.training.loop.train` places everything
    once up front (:func:`dmfd_jax.training.parallel.put_seeds`, :func:`~dmfd_jax.training.parallel.put_replicated`).
    ``train_chunk`` carries a retrace guard (:func:`max_traces`, n=1): a second trace of the same program is a bug (it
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
