"""Expert demonstration generation speed: episodes/s of one task's expert, batched.

    python experiments/bench_demos.py --env cloth_fold_diag --episodes 1024 --batch 1024 --obs state

One untimed warm-up generation of ``batch`` episodes compiles the rollout; then ``episodes``
episodes are generated and timed (wall clock, results on the host). The record projects the
paper's 8,000-episode dataset from that rate and says so (``projected_8000_s``, ``projection``).
Writes/merges a JSON record into ``--out`` (default experiments/results/bench_demos_<device>.json).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax

from dmfd_jax import env as dmfd_env
from dmfd_jax import provenance
from dmfd_jax.data import demos

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="cloth_fold_diag")
    ap.add_argument("--obs", choices=("state", "image"), default="state")
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--commit", default=None, help="commit stamped into the record (default: this checkout's)")
    a = ap.parse_args(argv)
    env, params = dmfd_env.make(a.env, num_envs=a.batch, obs_mode=a.obs)
    dev = jax.devices()[0]
    name = "cpu" if dev.platform == "cpu" else dev.device_kind.replace(" ", "_")
    t0 = time.perf_counter()
    demos.generate(env, params, jax.random.key(1), a.batch)  # compile + warm up
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = demos.generate(env, params, jax.random.key(0), a.episodes)
    sec = time.perf_counter() - t0
    rate = a.episodes / sec
    rec = {"device": name, "env": env.name, "obs": a.obs, "episodes": a.episodes, "batch": a.batch,
           "horizon": env.horizon, "seconds": round(sec, 2), "episodes_per_s": round(rate, 2),
           "env_steps_per_s": round(rate * env.horizon, 1), "warmup_s (compile + one batch)": round(warm, 2),
           "projected_8000_s": round(8000 / rate, 1),
           "projection": f"8000 episodes at the rate of {a.episodes} timed episodes (batch {a.batch})",
           "expert_p_hat_mean": float(data.final_normalized_performance.mean()),
           "commit": a.commit or provenance.commit(), "command": provenance.command(),
           "jax": jax.__version__, "host": platform.node()}
    print(json.dumps(rec))
    out = a.out or ROOT / "experiments" / "results" / f"bench_demos_{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    old = json.loads(out.read_text()) if out.exists() else []
    key = lambda r: (r["env"], r["obs"], r["episodes"], r["batch"])  # noqa: E731
    out.write_text(json.dumps([r for r in old if key(r) != key(rec)] + [rec], indent=1) + "\n")
    return rec


if __name__ == "__main__":
    main()
