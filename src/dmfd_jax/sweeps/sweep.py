"""Sweeps: several methods (algorithms or named ablations) x N seeds on one environment setting.

    s = SweepConfig(env="straighten_rope", obs_mode="state", methods=("dmfd", "awac", "sac"), num_seeds=5)
    out = run_sweep(s)                                  # trains, evaluates, writes <out_dir>/results.json
    out.results["methods"]["dmfd"]["final"]["phat"]     # [seed][episode] p_hat(H) of the trained policies

* A *method* is an algorithm preset (``dmfd_jax.agents.dmfd.ALGOS``), an ablation of DMfD or a panel
  of them (:mod:`dmfd_jax.sweeps.ablations`). Each one is ONE call of :func:`dmfd_jax.training.loop.train` with
  ``num_seeds`` seeds, i.e. one vmapped program; methods that resolve to the same configuration
  (``dmfd`` and ``entropy_on``, say) are trained once and reported under every name.
* Demonstrations are generated once per setting and reused by every method that asks for the
  same ones (same env, episodes, seed); the buffer copies (``demo_copies``) are made per method.
* Evaluation, per episode: every ``eval_every`` env steps each seed's deterministic policy runs
  ``eval_episodes`` fresh episodes (the learning curve; the same keys for every method at a given
  step), and at the end ``final_eval_episodes`` more with separate keys (Table I's numbers: the
  paper pools 5 seeds x 20 episodes). ``p_hat`` is the normalized performance at the horizon.

The results JSON (``results.json``; no pickle)::

    {"format": "dmfd_jax.sweep/1", "env", "obs_mode", "env_overrides", "setting", "num_seeds", "command", "device",
     "sweep": {SweepConfig fields}, "wall_s",
     "methods": {name: {"algo", "ablation", "label", "same_run_as", "config": {resolved TrainConfig},
                        "curve": [{"env_steps", "phat": [seed][episode]}, ...],
                        "final": {"env_steps", "phat": [seed][episode]}, "stats": {pooled},
                        "train_metrics": {last chunk, mean over seeds}, "wall_s"}}}

:func:`dmfd_jax.sweeps.table.evaluation_records` turns it into the table's input; :mod:`dmfd_jax.sweeps.plots`
draws the curves.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import time
from typing import Any, NamedTuple

import jax
import numpy as np

from .. import env as env_lib
from ..agents.dmfd import ALGOS, AgentConfig, make_agent, policy_params
from ..provenance import device_info
from ..training import loop as loop_lib
from ..training import trainer as trainer_lib
from ..training.config import TrainConfig, config_to_dict, num_chunks, resolve_config
from ..training.inputs import get_demos, make_env, repeat_demos
from ..training.parallel import put_replicated, put_seeds
from .ablations import ABLATIONS, PANELS, apply_ablation, expand
from .table import RESULTS_FILE, evaluation_records, pooled_stats, setting_label

FORMAT = "dmfd_jax.sweep/1"
FINAL_EVAL_SEED = 100  # final evaluation keys: split(PRNGKey(this + seed), num_seeds); 100: the reference's first

# TrainConfig fields a sweep sets itself (SweepConfig has a field for them, or the sweep manages them).
SWEEP_FIELDS = ("env", "obs_mode", "algo", "budget", "total_env_steps", "num_seeds", "seed", "horizon", "eval_every",
                "eval_episodes", "checkpoint_every", "keep_checkpoints", "run_dir", "resume", "progress",
                "tensorboard", "agent")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """Methods x seeds on one environment setting (fields left ``None`` take the budget's value)."""

    env: str = "probe"
    """Environment name (as training.inputs.make_env: the tasks of envs/, or 'probe' / 'probe_state')."""
    obs_mode: str = "state"
    """'state' or 'image'."""
    methods: tuple[str, ...] = ("dmfd",)
    """Algorithms (dmfd, awac, sac, sac_lfd, bc, sac_bc, sac_drq, sac_curl), ablations (ablations.ABLATIONS)
    or ablation panels (ablations.PANELS: every variant of one sub-figure of Fig. 4)."""
    num_seeds: int = 5
    """Seeds per method, trained in one vmapped program."""
    budget: str = "auto"
    """TrainConfig.budget: 'paper', 'cpu' or 'auto' (paper on a GPU)."""
    total_env_steps: int | None = None
    """Env steps per seed (None: the budget's)."""
    seed: int = 0
    """Base seed of every method (seed i of a method: split(PRNGKey(seed), num_seeds)[i]; demos from it too)."""
    horizon: int | None = None
    """Episode horizon (None: the env's; 75 in the paper)."""
    eval_every: int | None = None
    """Learning-curve evaluation every this many env steps (None: the budget's; 0: only at the end)."""
    eval_episodes: int | None = None
    """Episodes per seed at each learning-curve point (None: TrainConfig's 10, as the reference validates)."""
    final_eval_episodes: int = 20
    """Episodes per seed of the final evaluation that Table I pools (the paper: 5 seeds x 20)."""
    demo_scale: float = 1.0
    """Multiplies the episode counts of the dataset-size ablations (1000/4000/8000/100x80), for small budgets."""
    overrides: tuple[tuple[str, Any], ...] = ()
    """Further (field, value) pairs for every method: TrainConfig fields, or 'agent.<field>' for AgentConfig."""
    out_dir: str | None = None
    """Folder for results.json and the per-method logs (None: write nothing)."""
    progress: bool = False
    """Show each method's progress bar."""


class Policy(NamedTuple):
    """A method's trained policies, for rollouts: ``agent.act(actor_params[i], obs)`` is seed i's."""

    agent: Any
    actor_params: Any  # batched over seeds
    env: Any
    params: Any


class SweepResult(NamedTuple):
    results: dict  # the JSON content (see the module docstring)
    policies: dict  # method name -> Policy (in memory only)
    path: str | None  # results.json, when out_dir was given


# ------------------------------------------------------------------------------------------------
def parse_value(text: str) -> Any:
    """'3' -> 3, '0.5' -> 0.5, 'true' -> True, 'none' -> None, '"x"' / x -> 'x'."""
    low = text.strip().lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_overrides(items) -> tuple[tuple[str, Any], ...]:
    """``["num_envs=8", "agent.hidden_dim=64"]`` -> (("num_envs", 8), ("agent.hidden_dim", 64)), checked."""
    pairs = []
    for item in items:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not FIELD=VALUE")
        k, v = item.split("=", 1)
        pairs.append((k.strip(), parse_value(v)))
    check_overrides(pairs)
    return tuple(pairs)


def check_overrides(pairs) -> None:
    train_ok = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in SWEEP_FIELDS]
    agent_ok = [f"agent.{f.name}" for f in dataclasses.fields(AgentConfig)]
    for k, _ in pairs:
        if k in SWEEP_FIELDS:
            raise ValueError(f"override {k!r} is set by the sweep itself (use the sweep's own option)")
        if k not in train_ok and k not in agent_ok:
            raise ValueError(f"unknown override {k!r}; valid: {', '.join(train_ok)}, or agent.FIELD with FIELD one "
                             f"of {', '.join(f.name for f in dataclasses.fields(AgentConfig))}")


def methods(s: SweepConfig) -> list[str]:
    """The sweep's method names, panels expanded; one-line ValueError for an unknown name."""
    if not s.methods:
        raise ValueError("no methods given")
    for m in s.methods:
        if m not in ALGOS and m not in ABLATIONS and m not in PANELS:
            raise ValueError(f"unknown method {m!r}; valid algorithms: {', '.join(ALGOS)}; ablations: "
                             f"{', '.join(ABLATIONS)}; panels: {', '.join(PANELS)}")
    return expand(s.methods)


def method_config(s: SweepConfig, method: str) -> TrainConfig:
    """The resolved TrainConfig of one method of the sweep (ValueError, one line, on a bad setting).

    The sweep evaluates through train()'s ``on_eval`` callback (see :class:`_Curve`) at ``eval_every``,
    and checkpoints at the same steps (a resumed sweep's curve then continues where its checkpoint is)."""
    check_overrides(s.overrides)
    train_kw = {k: v for k, v in s.overrides if not k.startswith("agent.")}
    agent_kw = {k[len("agent."):]: v for k, v in s.overrides if k.startswith("agent.")}
    for name in ("eval_every", "eval_episodes"):
        if getattr(s, name) is not None:
            train_kw[name] = getattr(s, name)
    run_dir = os.path.join(s.out_dir, method) if s.out_dir else os.path.join("runs", "sweep", method)
    base = TrainConfig(env=s.env, obs_mode=s.obs_mode, algo=method if method in ALGOS else "dmfd", budget=s.budget,
                       total_env_steps=s.total_env_steps, num_seeds=s.num_seeds, seed=s.seed, horizon=s.horizon,
                       run_dir=run_dir, resume=bool(s.out_dir), progress=s.progress, tensorboard=False,
                       agent=AgentConfig(**agent_kw), **train_kw)
    if method in ABLATIONS:
        base = apply_ablation(base, method, s.demo_scale)
    c = resolve_config(base)
    return dataclasses.replace(c, checkpoint_every=c.eval_every)


def check_env_name(name: str) -> None:
    """One-line ValueError for an unknown environment, without building it (a task's bank is costly)."""
    env_lib.check_name(name)


def plan(s: SweepConfig) -> list[tuple[str, TrainConfig]]:
    """(method, resolved config) for every method, all checked before anything is trained."""
    check_env_name(s.env)
    if s.final_eval_episodes <= 0:
        raise ValueError(f"final_eval_episodes must be > 0, got {s.final_eval_episodes}")
    if not s.demo_scale > 0:
        raise ValueError(f"demo_scale must be > 0, got {s.demo_scale}")
    return [(m, method_config(s, m)) for m in methods(s)]


# ------------------------------------------------------------------------------------------------
class _Curve:
    """The sweep's evaluations of one method, fed by train()'s ``on_eval`` callback (every
    ``eval_every`` env steps and after the last chunk): each seed evaluated per episode on the
    curve keys, and at the last step the final evaluation.

    With ``curve_path`` (the sweep has an output folder, so train() also checkpoints at these steps)
    the curve so far is written there, and a sweep cut off (a 10-minute GPU command, say) resumes where
    its last checkpoint (``latest``) stopped when run again with the same settings."""

    def __init__(self, curve_eval, final_eval, total_steps: int, latest: int | None = None,
                 curve_path: str | None = None):
        self.curve_eval, self.final_eval, self.total_steps = curve_eval, final_eval, total_steps
        self.curve_path = curve_path
        self.curve: list[dict] = []
        self.final: dict | None = None
        if latest is not None and curve_path and os.path.exists(curve_path):
            with open(curve_path) as f:
                saved = json.load(f)
            self.curve = [p for p in saved.get("curve", []) if p["env_steps"] <= latest]
            if saved.get("final") and saved["final"]["env_steps"] == min(latest, total_steps) == total_steps:
                self.final = saved["final"]

    def on_eval(self, step, runner) -> dict:
        step = int(step)
        phat = self.curve_eval(runner, step)
        self.curve.append({"env_steps": step, "phat": phat})
        if step >= self.total_steps:
            self.final = {"env_steps": step, "phat": self.final_eval(runner)}
        if self.curve_path:
            _write(self.curve_path, {"curve": self.curve, "final": self.final})
        return {"env_steps": step, "eval_mean": float(np.mean(phat))}  # train() logs it


def _phat_lists(ev) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(jax.device_get(ev["normalized_performance"]))]


def curve_keys(seed: int, step: int, num_seeds: int):
    """The curve's evaluation keys at ``step``: the same for every method (the trainer's key stream,
    indexed by env step instead of chunk)."""
    return trainer_lib.eval_key_split(seed, step, num_seeds)


def final_keys(seed: int, num_seeds: int):
    return jax.random.split(jax.random.PRNGKey(FINAL_EVAL_SEED + seed), num_seeds)


def _run_key(c: TrainConfig) -> str:
    d = config_to_dict(c)
    for k in ("run_dir", "progress"):
        d.pop(k, None)
    return json.dumps(d, sort_keys=True, default=str)


def _write(path: str, results: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(results, f, indent=1)
    os.replace(tmp, path)  # a crash mid-write never leaves a truncated results.json


def results_header(s: SweepConfig, entries: list[tuple[str, TrainConfig]], command: str | None) -> dict:
    """results.json before any method has run. The setting's label carries the task-spec overrides (every
    method's: they come from SweepConfig.overrides, and no ablation sets them), so that two sweeps that differ
    only by them do not print as one setting."""
    env_overrides = entries[0][1].env_overrides
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    return {"format": FORMAT, "env": s.env, "obs_mode": s.obs_mode, "env_overrides": list(env_overrides),
            "setting": setting_label(s.env, s.obs_mode, env_overrides), "num_seeds": s.num_seeds, "command": command,
            "device": device_info(), "started": started, "sweep": dataclasses.asdict(s), "methods": {}}


def run_sweep(s: SweepConfig, command: str | None = None, log=print) -> SweepResult:
    """Train and evaluate every method of ``s`` (see the module docstring); ``command`` is recorded
    in the JSON. ``log(str)`` reports progress (None: silent)."""
    log = log or (lambda *_: None)
    entries = plan(s)
    t_start = time.perf_counter()
    results = results_header(s, entries, command)
    path = None
    if s.out_dir:
        os.makedirs(s.out_dir, exist_ok=True)
        path = os.path.join(s.out_dir, RESULTS_FILE)
    envs: dict[tuple, tuple] = {}
    demos_cache: dict[tuple, tuple] = {}
    runs: dict[str, str] = {}  # run key -> first method trained with it
    policies: dict[str, Policy] = {}

    def env_for(c: TrainConfig, n: int):
        k = (c.env, n, c.obs_mode, c.horizon, c.env_overrides, c.sim_kernel)
        if k not in envs:
            envs[k] = make_env(c.env, n, c.obs_mode, c.horizon, c.env_overrides, c.sim_kernel)
        return envs[k]

    for name, c in entries:
        label = ABLATIONS[name].label if name in ABLATIONS else name
        rk = _run_key(c)
        if rk in runs:  # same configuration as an earlier method: same run, reported again
            first = runs[rk]
            results["methods"][name] = {**results["methods"][first], "ablation": name if name in ABLATIONS else None,
                                        "label": label, "same_run_as": first, "wall_s": 0.0}
            policies[name] = policies[first]
            log(f"[sweep] {name}: same configuration as {first}, not trained again")
            continue
        t0 = time.perf_counter()
        env, params = env_for(c, c.num_envs)
        curve_env, _ = env_for(c, c.eval_episodes)
        final_env, _ = env_for(c, s.final_eval_episodes)
        demos = None
        if c.use_demos:
            dk = (c.env, c.env_overrides, c.obs_mode, c.horizon, c.num_envs, c.demo_episodes, c.demos_path, c.seed,
                  c.demo_noise, c.demo_noise_holding, c.demo_batch, c.reward_norm)
            if dk not in demos_cache:
                log(f"[sweep] demos: {c.demo_episodes} expert episodes of {c.env} ({c.obs_mode})")
                demos_cache[dk] = get_demos(dataclasses.replace(c, demo_copies=1), env, params)
            demos, params = demos_cache[dk]
            demos = repeat_demos(demos, c.demo_copies)

        # the trainer's own evaluation programs on the sweep's keys; inputs placed as train() places them
        # (a differently placed argument would compile the program a second time)
        trainer = trainer_lib.jitted_train(c, env, curve_env)
        curve_v, final_v, mesh = trainer.evaluate, trainer.evaluator(final_env), trainer.mesh
        placed = put_replicated(params, mesh)
        ckpt = None
        if s.out_dir:  # real checkpoints: a sweep run again with the same settings resumes (train() checks)
            from ..training.checkpoint import Checkpointer

            ckpt = Checkpointer(os.path.join(c.run_dir, "checkpoints"), max_to_keep=c.keep_checkpoints)
        recorder = _Curve(
            curve_eval=lambda r, step, c=c, f=curve_v, p=placed, m=mesh: _phat_lists(
                f(r, put_seeds(curve_keys(c.seed, step, c.num_seeds), m), p)),
            final_eval=lambda r, c=c, f=final_v, p=placed, m=mesh: _phat_lists(
                f(r, put_seeds(final_keys(c.seed, c.num_seeds), m), p)),
            total_steps=num_chunks(c) * c.chunk_env_steps, latest=None if ckpt is None else ckpt.latest_step(),
            curve_path=os.path.join(c.run_dir, "curve.json") if ckpt is not None else None)
        log(f"[sweep] {name}: {c.algo}, {c.num_seeds} seeds x {recorder.total_steps} env steps on {c.env} "
            f"({c.obs_mode})")
        logger = None
        if s.out_dir:
            from ..training.logging import Logger

            logger = Logger(c.run_dir, progress=s.progress, tensorboard=False, console=False)
        try:
            out = loop_lib.train(c, env, params, demos, eval_env=curve_env, logger=logger, checkpointer=ckpt,
                                 trainer=trainer, on_eval=recorder.on_eval)
            if recorder.final is None:  # finished before (resumed at the end): evaluate the restored policies
                recorder.final = {"env_steps": recorder.total_steps, "phat": recorder.final_eval(out.runner)}
        finally:
            if logger is not None:
                logger.close()
            if ckpt is not None:
                ckpt.close()
        final = recorder.final
        rec = {"algo": c.algo, "ablation": name if name in ABLATIONS else None, "label": label, "same_run_as": None,
               "config": config_to_dict(c), "curve": recorder.curve, "final": final,
               "stats": pooled_stats(final["phat"]),
               "train_metrics": {k: float(v) for k, v in out.metrics.items()},
               "wall_s": time.perf_counter() - t0}
        results["methods"][name] = rec
        runs[rk] = name
        agent = make_agent(c.agent, env.action_dim, c.obs_mode == "image")
        policies[name] = Policy(agent=agent, actor_params=policy_params(out.runner.agent), env=final_env, params=params)
        st = rec["stats"]
        log(f"[sweep] {name}: p_hat(H) {st['mean']:.3f} ± {st['std']:.3f}, median {st['median']:.3f} "
            f"[{st['q25']:.3f}, {st['q75']:.3f}] over {s.num_seeds} x {s.final_eval_episodes}; {rec['wall_s']:.1f} s")
        results["wall_s"] = time.perf_counter() - t_start
        if path:
            _write(path, results)  # after every method: a long sweep keeps what it has done
    results["wall_s"] = time.perf_counter() - t_start
    if path:
        _write(path, results)
    return SweepResult(results=results, policies=policies, path=path)


def load_results(path: str) -> dict:
    """A sweep's results.json (or the folder holding it)."""
    if os.path.isdir(path):
        path = os.path.join(path, RESULTS_FILE)
    with open(path) as f:
        data = json.load(f)
    if data.get("format") != FORMAT:
        raise ValueError(f"{path}: not sweep results (format {data.get('format')!r}, expected {FORMAT!r})")
    return data


__all__ = ["FORMAT", "Policy", "SweepConfig", "SweepResult", "check_overrides", "device_info", "evaluation_records",
           "load_results", "method_config", "methods", "parse_overrides", "plan", "results_header", "run_sweep"]
