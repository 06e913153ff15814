"""Sharding scenarios on several CPU host devices, for tests/test_parallel.py.

The device count is fixed when JAX starts (XLA_FLAGS=--xla_force_host_platform_device_count=N), so
the test runs this script in a subprocess. It only records what each scenario produced (arrays as
.npz, shardings and error messages as report.json in OUT); the assertions live in test_parallel.py.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
        python tests/parallel_worker.py OUT [train] [warp] [errors]
"""

from __future__ import annotations

import json
import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from helpers import probe_setup, small_config  # noqa: E402  (the same small probe settings)

from dmfd_jax.training import parallel  # noqa: E402
from dmfd_jax.training.checkpoint import Checkpointer, CheckpointError  # noqa: E402
from dmfd_jax.training.config import num_chunks  # noqa: E402
from dmfd_jax.training.inputs import make_env  # noqa: E402
from dmfd_jax.training.loop import train  # noqa: E402
from dmfd_jax.training.trainer import eval_keys, make_train, seed_keys, train_mesh  # noqa: E402

SEEDS = 4


def leaves(tree) -> dict:
    """Every leaf as a host array, named by its path in the tree (".agent.actor_params[...]")."""
    return {jax.tree_util.keystr(path): np.asarray(x) for path, x in jax.tree_util.tree_leaves_with_path(tree)}


def num_devices_of(tree) -> list[int]:
    return sorted({len(x.sharding.device_set) for x in jax.tree.leaves(tree)})


def config(**kw):
    base = dict(num_seeds=SEEDS, total_env_steps=200, chunk_env_steps=100, eval_every=100, checkpoint_every=100)
    base.update(kw)
    return small_config(**base)


def reference_run(c, env, params, demos) -> tuple:
    """The single-device program as the trainer ran it before sharding: plain jit(vmap(...))."""
    fns = make_train(c, env, params, demos)
    init = jax.jit(jax.vmap(fns.init, in_axes=(0, None, None)))
    chunk = jax.jit(jax.vmap(fns.train_chunk, in_axes=(0, None)), donate_argnums=0)
    evaluate = jax.jit(jax.vmap(fns.evaluate, in_axes=(0, 0, None)))
    runner = init(seed_keys(c), params, demos)
    seed_means = []
    for i in range(num_chunks(c)):  # eval_every == chunk_env_steps: an evaluation after every chunk
        runner, _ = chunk(runner, params)
        phat = np.asarray(evaluate(runner, eval_keys(c, i), params)["normalized_performance"])
        seed_means.append([float(x) for x in phat.mean(axis=1)])
    return runner, seed_means


def scenario_train(out: str, report: dict) -> None:
    c = config()
    env, params, demos = probe_setup(c)
    runner, means = reference_run(c, env, params, demos)
    np.savez(os.path.join(out, "train_reference.npz"), **leaves(runner))
    report["train_reference"] = {"eval_seed_means": means}
    for n in (1, 2, None):  # None: every visible device
        cn = config(num_devices=n)
        res = train(cn, env, params, demos)
        name = f"train_{n or 'all'}"
        np.savez(os.path.join(out, name + ".npz"), **leaves(res.runner))
        report[name] = {"eval_seed_means": [r["eval_seed_means"] for r in res.history],
                        "mesh_size": train_mesh(cn).size, "devices_per_leaf": num_devices_of(res.runner),
                        "seeds_per_shard": sorted({s.data.shape[0] for x in jax.tree.leaves(res.runner)
                                                   for s in x.addressable_shards})}

    # CHECKPOINTS: interrupted on every device; restored onto other meshes; resumed
    ck_dir = os.path.join(out, "ckpt")
    part = train(config(), env, params, demos, checkpointer=Checkpointer(ck_dir), stop_after_chunks=1)
    np.savez(os.path.join(out, "ckpt_saved.npz"), **leaves(part.runner))
    ck = Checkpointer(ck_dir)
    rec = {"saved_devices_per_leaf": num_devices_of(part.runner), "steps": ck.steps(),
           "saved_num_devices": ck.read_config()["num_devices"]}
    for n in (1, 2):
        restored, _, _ = ck.restore(part.runner, sharding=parallel.seed_sharding(parallel.seed_mesh(n)))
        np.savez(os.path.join(out, f"ckpt_restored_{n}.npz"), **leaves(restored))
        rec[f"restored_{n}_devices_per_leaf"] = num_devices_of(restored)
    # as experiments/eval.py asks: shapes without a sharding (they land on the first device)
    bare = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), part.runner.agent.actor_params)
    policy, _ = ck.restore_policy(bare)
    np.savez(os.path.join(out, "ckpt_policy.npz"), **leaves(policy))
    rec["policy_devices_per_leaf"] = num_devices_of(policy)
    try:
        ck.restore(part.runner, sharding=parallel.seed_sharding(parallel.seed_mesh(3)))  # 4 seeds on 3 devices
        rec["restore_3_error"] = None
    except CheckpointError as err:
        rec["restore_3_error"] = str(err)
    try:  # the trainer keeps the device count of the run it resumes
        train(config(num_devices=2), env, params, demos, checkpointer=Checkpointer(ck_dir))
        rec["resume_2_error"] = None
    except CheckpointError as err:
        rec["resume_2_error"] = str(err)
    resumed = train(config(), env, params, demos, checkpointer=Checkpointer(ck_dir))
    np.savez(os.path.join(out, "ckpt_resumed.npz"), **leaves(resumed.runner))
    rec["resumed_chunks_done"] = resumed.chunks_done
    rec["resumed_eval_seed_means"] = [r["eval_seed_means"] for r in resumed.history]
    rec["resumed_devices_per_leaf"] = num_devices_of(resumed.runner)
    report["ckpt"] = rec


def ffi_leading_dims(compiled_text: str) -> list[int]:
    """Leading dimension of every array the XLA FFI custom calls (the Warp steps) return."""
    dims = []
    for line in compiled_text.splitlines():
        if "custom-call(" in line and "API_VERSION_TYPED_FFI" in line:
            result_type = line.split("custom-call(")[0]
            dims += [int(m) for m in re.findall(r"\w+\[(\d+)[,\]]", result_type)]
    return dims


def scenario_warp(out: str, report: dict) -> None:
    env, params = make_env("straighten_rope", 2, "state")

    def rollout(key, params):
        k0, key = jax.random.split(key)
        state, ts = env.reset(k0, params)

        def body(carry, k):
            state, _ = carry
            action = jax.random.uniform(k, (env.num_envs, env.action_dim), minval=-1.0, maxval=1.0)
            state, ts = env.step(k, state, action, params)
            return (state, ts), (ts.reward, ts.obs.state)

        (state, ts), (reward, obs) = jax.lax.scan(body, (state, ts), jax.random.split(key, 3))
        return {"reward": reward, "obs": obs, "state": state}

    keys = jax.random.split(jax.random.PRNGKey(0), SEEDS)
    plain = jax.jit(jax.vmap(rollout, in_axes=(0, None)))
    np.savez(os.path.join(out, "warp_plain.npz"), **leaves(plain(keys, params)))
    rec = {"plain_ffi_leading_dims": ffi_leading_dims(plain.lower(keys, params).compile().as_text())}
    for n in (2, 4):
        f = jax.jit(parallel.vmap_seeds(rollout, parallel.seed_mesh(n), in_axes=(0, None)))
        res = f(keys, params)
        np.savez(os.path.join(out, f"warp_{n}.npz"), **leaves(res))
        rec[f"sharded_{n}_ffi_leading_dims"] = ffi_leading_dims(f.lower(keys, params).compile().as_text())
        rec[f"sharded_{n}_devices_per_leaf"] = num_devices_of(res)
    report["warp"] = rec


def scenario_errors(out: str, report: dict) -> None:
    rec = {}
    for n in (3, 8, 0):
        try:
            config(num_devices=n)
            rec[str(n)] = None
        except ValueError as err:
            rec[str(n)] = str(err)
    rec["default_mesh_size"] = {str(s): train_mesh(config(num_seeds=s)).size for s in (1, 4, 5, 6, 8)}
    rec["visible"] = len(jax.devices())
    # keys stay usable as plain arrays on the mesh (what train() feeds the programs)
    rec["put_seeds_devices"] = num_devices_of(parallel.put_seeds(jnp.zeros((SEEDS, 2)), parallel.seed_mesh(4)))
    report["errors"] = rec


SCENARIOS = {"train": scenario_train, "warp": scenario_warp, "errors": scenario_errors}

if __name__ == "__main__":
    out_dir = sys.argv[1]
    names = sys.argv[2:] or list(SCENARIOS)
    os.makedirs(out_dir, exist_ok=True)
    report: dict = {"devices": len(jax.devices())}
    for name in names:
        t0 = time.perf_counter()
        SCENARIOS[name](out_dir, report)
        report.setdefault("seconds", {})[name] = round(time.perf_counter() - t0, 1)
        with open(os.path.join(out_dir, "report.json"), "w") as f:  # after each: a crash keeps the rest
            json.dump(report, f, indent=1)
