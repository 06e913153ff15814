"""Train DMfD or a baseline (AWAC, SAC, SAC-LfD) on one environment, N seeds in one program.

    python experiments/train.py --env probe --algo dmfd --total-env-steps 20000 --num-envs 8
    python experiments/train.py --help        # every field of the config, documented

Writes to --run-dir: train/eval JSONL + CSV, TensorBoard events, learning_curve.png, checkpoints/
(resumed automatically), final_eval.json. Bad settings, a bad demo dataset and a checkpoint that
cannot be resumed (corrupt, or saved with another config) exit with one error line before anything
is compiled or written; a checkpoint whose save was interrupted (killed) is skipped, and the run
resumes from the last complete one. --no-resume starts afresh and moves old checkpoints aside.
"""

from __future__ import annotations

import json
import os
import sys

from dmfd_jax.agents.dmfd import make_agent, policy_params
from dmfd_jax.training.config import TrainConfig, config_to_dict, resolve_config
from dmfd_jax.training.inputs import get_demos, make_env


def main(config: TrainConfig) -> dict:
    try:
        config = resolve_config(config)
        env, params = make_env(config.env, config.num_envs, config.obs_mode, config.horizon, config.env_overrides,
                               config.sim_kernel)
        eval_env, _ = make_env(config.env, config.eval_episodes, config.obs_mode, config.horizon, config.env_overrides,
                               config.sim_kernel)
        demos, params = get_demos(config, env, params)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None

    from dmfd_jax.training import checkpoint as ckpt_lib
    from dmfd_jax.training.checkpoint import Checkpointer, CheckpointError
    from dmfd_jax.training.logging import Logger
    from dmfd_jax.training.loop import check_resume, train

    # Checks first: a failed start leaves the run folder as it was (nothing above wrote to it).
    ckpt_dir = os.path.join(config.run_dir, "checkpoints")
    try:
        plan = check_resume(config, ckpt_dir)
    except CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    if config.resume:
        ckpt_lib.discard(ckpt_dir, plan.incomplete)  # saves a kill interrupted
    else:
        moved = ckpt_lib.move_aside(ckpt_dir)  # a fresh run must not mix its steps with old ones
        if moved:
            plan.notes.append(f"--no-resume: the old checkpoints were moved to {moved}")
    for note in plan.notes:
        print(note, flush=True)
    os.makedirs(config.run_dir, exist_ok=True)
    with open(os.path.join(config.run_dir, "config.json"), "w") as f:
        json.dump(config_to_dict(config), f, indent=2)
    ckpt = Checkpointer(ckpt_dir, max_to_keep=config.keep_checkpoints)
    with Logger(config.run_dir, progress=config.progress, tensorboard=config.tensorboard) as logger:
        try:
            result = train(config, env, params, demos, eval_env=eval_env, logger=logger, checkpointer=ckpt)
        except CheckpointError as err:
            print(f"error: {err}", file=sys.stderr)
            raise SystemExit(2) from None
    ckpt.close()
    if config.gif:  # each seed's final policy, from the task camera at a watchable size
        from dmfd_jax.rollout import write_seed_gifs

        agent = make_agent(config.agent, env.action_dim, config.obs_mode == "image")
        write_seed_gifs(eval_env, params, agent.act, policy_params(result.runner.agent), config.run_dir)
    final = result.history[-1] if result.history else {}
    summary = {"env": config.env, "algo": config.algo, "obs_mode": config.obs_mode,
               "env_steps": result.chunks_done * config.chunk_env_steps, "num_seeds": config.num_seeds,
               "final_eval": final}
    with open(os.path.join(config.run_dir, "final_eval.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if final:
        print(f"final p_hat(H): mean {final['eval_mean']:.3f} +- {final['eval_std']:.3f}, median "
              f"{final['eval_median']:.3f} [{final['eval_q25']:.3f}, {final['eval_q75']:.3f}] "
              f"over {final['eval_n']} episodes; run dir {config.run_dir}")
    return summary


if __name__ == "__main__":
    import tyro

    main(tyro.cli(TrainConfig))
