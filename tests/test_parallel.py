"""Seeds split over a device mesh (dmfd_jax.training.parallel) on 4 CPU host devices: the same per-seed
results as one device, the Warp env under shard_map, sharded checkpoints, bad num_devices.

JAX fixes its device count when it starts, so the multi-device runs happen in a subprocess
(tests/parallel_worker.py, started once for this module with
XLA_FLAGS=--xla_force_host_platform_device_count=4); it writes what it produced and the
assertions are here. Settings are test_train.py's small probe config (4 seeds, 200 env steps).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmfd_jax.training.config import TrainConfig
from dmfd_jax.training.parallel import resolve_num_devices
from dmfd_jax.training.trainer import max_traces

HERE = os.path.dirname(os.path.abspath(__file__))
DEVICES = 4
SEEDS = 4  # parallel_worker.SEEDS


@pytest.fixture(scope="module")
def worker(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("sharding"))
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={DEVICES}".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, os.path.join(HERE, "parallel_worker.py"), out], env=env,
                          capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        pytest.fail(f"parallel_worker.py failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}")
    with open(os.path.join(out, "report.json")) as f:
        report = json.load(f)
    assert report["devices"] == DEVICES

    def load(name):
        with np.load(os.path.join(out, name + ".npz")) as z:
            return {k: z[k] for k in z.files}

    return report, load


def assert_same(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def assert_close_per_seed(ref: dict, got: dict) -> None:
    """Integer / boolean leaves (keys, step counters, buffer pointers, flags) exactly; floats to 1e-6,
    Adam moments to 1e-5. Not bitwise: each device vmaps fewer seeds (4, 2 or 1), and XLA:CPU fuses
    and vectorises a batch of 4, 2 or 1 differently (a batch of 1 is folded away entirely), so the
    rounding differs in the last bits, and 200 gradient updates carry it along. The moments are EMAs
    of raw gradients (sums with cancellation), so their relative error is the largest: measured up to
    1.6x the 1e-6 tolerance, while every parameter stays within 0.15x of it."""
    assert sorted(ref) == sorted(got)
    for k in ref:
        a, b = ref[k], got[k]
        if not np.issubdtype(a.dtype, np.floating):
            np.testing.assert_array_equal(a, b, err_msg=k)
        else:
            tol = 1e-5 if "opt_state" in k else 1e-6
            np.testing.assert_allclose(b, a, rtol=tol, atol=tol, err_msg=k)


# ------------------------------------------------------------------------------------------------
def test_one_device_is_the_unsharded_program(worker):
    """1 device = the same code path on a 1-device mesh, bitwise the plain jit(vmap(...)) trainer."""
    report, load = worker
    assert report["train_1"]["mesh_size"] == 1 and report["train_1"]["devices_per_leaf"] == [1]
    assert_same(load("train_reference"), load("train_1"))
    assert report["train_1"]["eval_seed_means"] == report["train_reference"]["eval_seed_means"]


@pytest.mark.parametrize("name,n", [("train_2", 2), ("train_all", DEVICES)])
def test_seeds_over_devices_match_one_device(worker, name, n):
    report, load = worker
    rec = report[name]
    # really split: every leaf spans n devices, each holding SEEDS / n seeds
    assert rec["mesh_size"] == n and rec["devices_per_leaf"] == [n] and rec["seeds_per_shard"] == [SEEDS // n]
    assert_close_per_seed(load("train_1"), load(name))
    ref = np.asarray(report["train_1"]["eval_seed_means"])  # [evals, seeds]
    assert ref.shape == (2, SEEDS) and np.ptp(ref[-1]) > 1e-3  # seeds differ: a mixed-up seed would show
    np.testing.assert_allclose(np.asarray(rec["eval_seed_means"]), ref, rtol=1e-6, atol=1e-6)


def test_sharded_checkpoint_restore_and_resume(worker):
    report, load = worker
    rec = report["ckpt"]
    assert rec["saved_devices_per_leaf"] == [DEVICES] and rec["steps"] == [100]
    assert rec["saved_num_devices"] == DEVICES  # the count actually used, though the config said None
    saved = load("ckpt_saved")
    for n in (1, 2):  # the Checkpointer places a 4-device save onto any mesh that divides the seeds
        assert rec[f"restored_{n}_devices_per_leaf"] == [n]
        assert_same(saved, load(f"ckpt_restored_{n}"))
    assert rec["policy_devices_per_leaf"] == [1]  # eval.py's target (no sharding): the first device
    assert_same({k: v for k, v in saved.items() if k.startswith(".agent.actor_params")},
                {".agent.actor_params" + k: v for k, v in load("ckpt_policy").items()})
    assert "cannot place" in rec["restore_3_error"] and "(4, 2)" in rec["restore_3_error"]
    err = rec["resume_2_error"]  # the trainer refuses another split (it would change results)
    assert err and "\n" not in err and "over 4 device(s), this run over 2" in err and "num_devices=4" in err
    # resumed on the same 4 devices: bit for bit the uninterrupted run
    assert rec["resumed_chunks_done"] == 2 and rec["resumed_devices_per_leaf"] == [DEVICES]
    assert_same(load("train_all"), load("ckpt_resumed"))
    assert rec["resumed_eval_seed_means"] == report["train_all"]["eval_seed_means"][-1:]


def test_warp_env_under_shard_map(worker):
    """straighten_rope (Warp custom calls) stepped per device: bitwise the unsharded call, and every
    device's custom call sees only its own seeds (the result arrays' leading axis is the local seeds)."""
    report, load = worker
    rec = report["warp"]
    plain = load("warp_plain")
    assert plain["['reward']"].shape[:2] == (SEEDS, 3) and np.isfinite(plain["['reward']"]).all()
    assert rec["plain_ffi_leading_dims"] and set(rec["plain_ffi_leading_dims"]) == {SEEDS}
    for n in (2, DEVICES):
        assert rec[f"sharded_{n}_devices_per_leaf"] == [n]
        assert rec[f"sharded_{n}_ffi_leading_dims"] and set(rec[f"sharded_{n}_ffi_leading_dims"]) == {SEEDS // n}
        assert_same(plain, load(f"warp_{n}"))


def test_bad_num_devices_on_four_devices(worker):
    report, _ = worker
    rec = report["errors"]
    assert rec["3"] == "num_devices=3 does not divide num_seeds=4 (every device trains the same number of seeds)"
    assert rec["8"].startswith("num_devices=8 exceeds the 4 visible device(s)")
    assert rec["0"] == "num_devices must be > 0, got 0"
    # None: all 4 devices, reduced to the largest count dividing num_seeds
    assert rec["default_mesh_size"] == {"1": 1, "4": 4, "5": 1, "6": 3, "8": 4}


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("requested,seeds,available,expect", [
    (None, 4, 4, 4), (None, 6, 4, 3), (None, 5, 4, 1), (None, 2, 8, 2), (None, 1, 1, 1), (2, 4, 4, 2), (4, 8, 4, 4),
])
def test_resolve_num_devices(requested, seeds, available, expect):
    assert resolve_num_devices(requested, seeds, available) == expect


@pytest.mark.parametrize("requested,seeds,available,msg", [
    (3, 4, 4, "does not divide num_seeds=4"), (5, 5, 4, "exceeds the 4 visible"), (0, 4, 4, "must be > 0"),
    (-2, 4, 4, "must be > 0"),
])
def test_resolve_num_devices_errors(requested, seeds, available, msg):
    with pytest.raises(ValueError, match=msg) as exc:
        resolve_num_devices(requested, seeds, available)
    assert "\n" not in str(exc.value)


def test_cli_bad_num_devices_one_line_error(capsys):
    from helpers import load_script

    n = len(jax.devices()) + 1
    with pytest.raises(SystemExit) as exc:
        load_script("train").main(TrainConfig(env="probe", num_seeds=n, num_devices=n))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and f"num_devices={n} exceeds" in err and "\n" not in err


def test_retrace_guard_is_per_program():
    """The trainer's guard counts traces per wrapped function (chex's counter is keyed on the call
    site, so a second device count or config built from the same line would trip it)."""
    def build():
        return jax.jit(max_traces(lambda x: x * 2, n=1))

    f, g = build(), build()  # two programs from one call site
    f(jnp.ones(3))
    g(jnp.ones(3))
    f(jnp.ones(3))  # cached: no new trace
    with pytest.raises(AssertionError, match="traced 2 times"):
        f(jnp.ones(4))  # new shape: a retrace
