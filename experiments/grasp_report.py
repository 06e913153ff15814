"""Per-episode grasp report of a trained run (a diagnosis tool for the picker tasks): the run's final
evaluation episodes replayed with its policies (the trainer's evaluation keys, mean actions), and the task's
expert from the same starts. For every episode and picker: the first flag-up step, the first step it holds a
particle, which particle (grid index), the last step it holds one, the steps held, the final p_hat, and how far
out of reach the picker was when it raised the flag: the reach gap, its distance to the nearest particle at the
start of the step minus the grasp reach (m; <= 0 is within reach), at the first flag-up step and its least over
the flag-up steps up to the first grasp (all of them when it never grasps).

    python experiments/grasp_report.py RUN_DIR [--out report.json]

A grasp that never happens (held -1 throughout) after a flag-up step means the picker was out of reach when
it raised the flag; the reach gap says by how much. (The simulator tests reach in each substep from the picker's
position before its move, so a gap within a few millimetres of 0 can go either way.)
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np


def reach_gap(particle_q, picker_q, pick_distance):
    """Distance from each picker to its nearest particle minus the grasp reach (m; <= 0: a particle is in reach).
    particle_q [E, N, 3], picker_q [E, P, 3], pick_distance [E] -> [E, P]. Every particle counts, where the
    simulator's grasp (sim.jax_ops.picker_step) skips pinned ones and the other picker's: on the diagonal tasks
    the pins and the grasp are at opposite corners, so the two agree there."""
    d = jnp.linalg.norm(particle_q[:, None, :, :] - picker_q[:, :, None, :], axis=-1)  # [E, P, N]
    return jnp.min(d, axis=-1) - pick_distance[:, None]


def _episodes(held, pick, phat, gap) -> list[dict]:
    """held [T, E, P], pick [T, E, P] bool, phat [T, E], gap [T, E, P] (reach gap at each step's start) -> one
    record per episode."""
    out = []
    for e in range(held.shape[1]):
        h, f, g = held[:, e], pick[:, e], gap[:, e]
        first = lambda m: [int(np.argmax(m[:, i])) if m[:, i].any() else -1 for i in range(m.shape[1])]  # noqa: E731
        grasp, flag = first(h >= 0), first(f)
        # flag-up steps up to the first grasp (all of them when it never grasps): where the reach decided
        before = [f[:, i] & (np.arange(len(f)) <= (grasp[i] if grasp[i] >= 0 else len(f))) for i in range(f.shape[1])]
        out.append(dict(final_p_hat=float(phat[-1, e]), first_flag_step=flag, first_grasp_step=grasp,
                        first_particle=[int(h[s, i]) if s >= 0 else -1 for i, s in enumerate(grasp)],
                        last_held_step=[int(np.nonzero(h[:, i] >= 0)[0].max()) if (h[:, i] >= 0).any() else -1
                                        for i in range(h.shape[1])],
                        steps_held=[int(x) for x in (h >= 0).sum(0)],
                        reach_gap_at_first_flag_m=[float(g[s, i]) if s >= 0 else None for i, s in enumerate(flag)],
                        least_reach_gap_flag_up_m=[float(g[b, i].min()) if b.any() else None
                                                   for i, b in enumerate(before)]))
    return out


def main(argv: list[str] | None = None) -> dict:
    from dmfd_jax.real.policy import load_policy
    from dmfd_jax.training.config import num_chunks
    from dmfd_jax.training.trainer import eval_keys

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir")
    ap.add_argument("--out", default=None, help="JSON (default RUN_DIR/grasp_report.json)")
    argv = sys.argv[1:] if argv is None else argv
    a = ap.parse_args(argv)
    try:
        loaded = load_policy(a.run_dir, num_envs=None, need_image=False)  # one env per evaluation episode
        if not hasattr(loaded.env, "expert") or not hasattr(loaded.env, "task"):
            raise ValueError(f"{a.run_dir} trained on {loaded.config.env!r}, which has no pickers to report on")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    config, env, params, agent = loaded.config, loaded.env, loaded.params, loaded.agent
    actor_params, step = loaded.actor_params, loaded.step
    keys = eval_keys(config, num_chunks(config) - 1)  # the final evaluation's keys, one per seed

    def rollout(act, key):  # as trainer.evaluate_policy, recording the grasps
        k0, key = jax.random.split(key)
        state, ts = env.reset(k0, params)
        carry0 = (state, ts, env.expert.init(state, params))

        def body(carry, k):
            state, ts, es = carry
            ka, ks = jax.random.split(k)
            es, a = act(ka, es, state, ts)
            gap = reach_gap(state.sim.particle_q, state.sim.picker_q, state.model.pick_distance)  # before the move
            state, ts = env.step(ks, state, jnp.clip(a, -1.0, 1.0), params)
            pick = a.reshape(env.num_envs, -1, 4)[..., 3] > 0
            return (state, ts, es), (state.sim.held, pick, ts.info["normalized_performance"], gap)

        return jax.lax.scan(body, carry0, jax.random.split(key, env.horizon))[1]

    def policy(p):
        return lambda k, es, state, ts: (es, agent.act(p, ts.obs))

    def expert(k, es, state, ts):
        return env.expert.act(k, es, state, params)

    pol = jax.device_get(jax.jit(jax.vmap(lambda p, k: rollout(policy(p), k)))(actor_params, keys))
    exp = jax.device_get(jax.jit(jax.vmap(lambda k: rollout(expert, k)))(keys))
    from dmfd_jax.provenance import commit

    report = {"commit": commit(), "command": "python experiments/grasp_report.py " + " ".join(argv or []),
              "run_dir": a.run_dir, "env": config.env, "algo": config.algo, "checkpoint_step": int(step),
              "policy": [_episodes(*(x[s] for x in pol)) for s in range(config.num_seeds)],
              "expert": [_episodes(*(x[s] for x in exp)) for s in range(config.num_seeds)]}
    for who in ("policy", "expert"):
        eps = [e for seed in report[who] for e in seed]
        missed = sum(any(g < 0 for g in e["first_grasp_step"]) for e in eps)
        empty = sum(all(g < 0 for g in e["first_grasp_step"]) for e in eps)
        mean = float(np.mean([e["final_p_hat"] for e in eps]))
        report[f"{who}_summary"] = dict(episodes=len(eps), mean_final_p_hat=mean, some_picker_never_held=missed,
                                        no_picker_held=empty)
        print(who, report[f"{who}_summary"])
    out = a.out or os.path.join(a.run_dir, "grasp_report.json")
    with open(out, "w") as f:
        json.dump(report, f, indent=1)
    print(f"report: {out}")
    return report


if __name__ == "__main__":
    main()
