"""Final evaluation of a trained run (the paper's protocol): every trained seed's deterministic
policy on 5 evaluation seeds x 20 episodes (reference seeds 100, 201, 302, 403, 504); mean, std,
median and quartiles of p_hat(H); the learning-curve PNG; a GIF of the final policy when the env
renders (``env.render(state, params)``).

    python experiments/eval.py --run-dir runs/probe_state_dmfd_seed0
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import jax
import numpy as np


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Evaluate the checkpoint of a training run."""

    run_dir: str
    """Training run folder (holds checkpoints/)."""
    episodes: int = 20
    """Episodes per evaluation seed."""
    eval_seeds: tuple[int, ...] = (100, 201, 302, 403, 504)
    """Evaluation seeds (the reference's five)."""
    step: int | None = None
    """Checkpoint (env step) to evaluate; None = the latest."""
    horizon: int | None = None
    """Override the episode horizon (None: the training run's)."""
    gif: bool = True
    """Write a GIF of one episode per trained seed (final_policy.gif, final_policy_seed1.gif, ...) when the env
    can render."""
    out: str | None = None
    """Output JSON (None: <run_dir>/final_eval_protocol.json)."""


def main(args: EvalArgs) -> dict:
    from dmfd_jax.agents.dmfd import make_agent
    from dmfd_jax.stats import describe as episode_stats
    from dmfd_jax.sweeps.plots import plot_learning_curve
    from dmfd_jax.training.checkpoint import Checkpointer, CheckpointError
    from dmfd_jax.training.config import config_from_dict
    from dmfd_jax.training.inputs import make_env
    from dmfd_jax.training.trainer import evaluate_policy

    try:
        if args.episodes <= 0 or not args.eval_seeds:
            raise ValueError("episodes must be > 0 and eval_seeds non-empty")
        ckpt_dir = os.path.join(args.run_dir, "checkpoints")
        if not os.path.isdir(ckpt_dir):
            raise ValueError(f"no checkpoints in {args.run_dir}")
        ckpt = Checkpointer(ckpt_dir)
        config = config_from_dict(ckpt.read_config(args.step))
        horizon = args.horizon if args.horizon is not None else config.horizon
        env, params = make_env(config.env, args.episodes, config.obs_mode, horizon, config.env_overrides)
        agent = make_agent(config.agent, env.action_dim, config.obs_mode == "image")
        _, ts = env.reset(jax.random.PRNGKey(0), params)
        obs1 = jax.tree.map(lambda x: x[:1], ts.obs)
        target = jax.eval_shape(jax.vmap(lambda k: agent.init(k, obs1).actor_params),
                                jax.random.split(jax.random.PRNGKey(0), config.num_seeds))
        actor_params, step = ckpt.restore_policy(target, args.step)
    except (ValueError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None

    def eval_one(p, key):
        return evaluate_policy(env, params, lambda obs, k: agent.act(p, obs), key)

    run = jax.jit(jax.vmap(eval_one, in_axes=(0, None)))
    phat = np.stack([np.asarray(run(actor_params, jax.random.PRNGKey(s))["normalized_performance"])
                     for s in args.eval_seeds], axis=1)  # [train_seeds, eval_seeds, episodes]
    result = {"run_dir": args.run_dir, "env": config.env, "algo": config.algo, "obs_mode": config.obs_mode,
              "checkpoint_step": int(step), "eval_seeds": list(args.eval_seeds), "episodes_per_seed": args.episodes,
              "pooled": episode_stats(phat),
              "per_training_seed": [episode_stats(phat[i]) for i in range(phat.shape[0])]}
    print(f"{config.algo} on {config.env} ({config.obs_mode}) @ {step} env steps, "
          f"{phat.shape[0]} trained seed(s) x {len(args.eval_seeds)} x {args.episodes} episodes")
    print(f"{'seed':>6} {'mean':>7} {'std':>7} {'median':>7} {'q25':>7} {'q75':>7}")
    rows = [("all", result["pooled"])] + [(str(i), s) for i, s in enumerate(result["per_training_seed"])]
    for name, s in rows:
        print(f"{name:>6} {s['mean']:7.3f} {s['std']:7.3f} {s['median']:7.3f} {s['q25']:7.3f} {s['q75']:7.3f}")
    curve = plot_learning_curve(args.run_dir)
    if curve:
        result["learning_curve"] = curve
        print(f"learning curve: {curve}")
    if args.gif:
        from dmfd_jax.rollout import write_seed_gifs

        result["gifs"] = write_seed_gifs(env, params, agent.act, actor_params, args.run_dir)
    out = args.out or os.path.join(args.run_dir, "final_eval_protocol.json")
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"results: {out}")
    return result


if __name__ == "__main__":
    import tyro

    main(tyro.cli(EvalArgs))
