"""Stable-Baselines3 SAC on Straighten Rope (state) through the dmfd_jax Gymnasium vector env.

    pip install -e ".[gym]" torch stable-baselines3
    python examples/sb3_straighten_rope.py --steps 4000 --num-envs 4

SB3 drives its own ``VecEnv`` interface, whose autoreset is same-step (the observation returned
with ``done`` is already the next episode's, the last one goes into ``info["terminal_observation"]``).
The dmfd_jax vector env autoresets on the next step (Gymnasium 1.x's convention), so the small
adapter below resets the finished environments at once with ``reset(options={"reset_mask": done})``
(one jitted partial reset; the other environments are untouched). Everything else is stock SB3.

Prints and writes (``--out``, JSON) p_hat(H) of the trained deterministic policy and of uniform
random actions over ``--eval-episodes`` episodes each.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from dmfd_jax import gym as dgym


class SB3VecEnv(VecEnv):
    """A Gymnasium 1.x next-step-autoreset vector env as an SB3 ``VecEnv`` (same-step resets)."""

    def __init__(self, venv):
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions = None

    def reset(self):
        seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        obs, _ = self.venv.reset(seed=seed)
        self._reset_seeds()
        return obs

    def step_async(self, actions):
        self._actions = actions

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        done = terminated | truncated
        infos = [{"normalized_performance": float(p)} for p in info["normalized_performance"]]
        if done.any():
            for i in np.flatnonzero(done):
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            obs, _ = self.venv.reset(options={"reset_mask": done})
        return obs, reward.astype(np.float32), done, infos

    def close(self):
        self.venv.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        raise NotImplementedError("the dmfd_jax vector env has no per-env attributes")

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise NotImplementedError("the dmfd_jax vector env has no per-env methods")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices


def final_phat(venv, act, episodes: int, seed: int) -> list[float]:
    """p_hat at the end of ``episodes`` episodes (run num_envs at a time) under ``act(obs)``."""
    out = []
    obs, _ = venv.reset(seed=seed)
    while len(out) < episodes:
        obs, _, term, trunc, info = venv.step(act(obs))
        done = term | trunc
        out += [float(p) for p in info["normalized_performance"][done]]
        if done.any():
            obs, _ = venv.reset(options={"reset_mask": done})
    return out[:episodes]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=4000, help="env steps (all envs together)")
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--out", type=Path, default=None, help="JSON with the evaluation")
    args = ap.parse_args()

    venv = dgym.make_vec("straighten_rope", args.num_envs, seed=args.seed)
    env = VecMonitor(SB3VecEnv(venv))
    model = SAC("MlpPolicy", env, gamma=0.9, batch_size=256, learning_starts=500, seed=args.seed, verbose=1,
                device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps, log_interval=10)
    train_s = time.perf_counter() - t0

    eval_env = dgym.make_vec("straighten_rope", args.num_envs)
    rng = np.random.default_rng(args.seed)
    trained = final_phat(eval_env, lambda o: model.predict(o, deterministic=True)[0], args.eval_episodes, 100)
    random = final_phat(eval_env, lambda o: rng.uniform(-1, 1, (args.num_envs, 8)).astype(np.float32),
                        args.eval_episodes, 100)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parent).stdout.strip() or "unknown"
    result = {"commit": commit, "command": "python " + shlex.join(sys.argv), "env": "straighten_rope",
              "obs_mode": "state", "algo": "sb3_sac", "env_steps": args.steps,
              "num_envs": args.num_envs, "seed": args.seed, "train_seconds": round(train_s, 1),
              "eval_episodes": args.eval_episodes, "trained_phat_mean": float(np.mean(trained)),
              "trained_phat_std": float(np.std(trained)), "random_phat_mean": float(np.mean(random)),
              "random_phat_std": float(np.std(random))}
    print(json.dumps(result, indent=1))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
