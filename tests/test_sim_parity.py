"""Warp kernels vs their pure-JAX twin: same math, so the same trajectory (max |dx| <= 1e-5 m for the
cloth, 2e-6 m for the rope, over 100 substeps) with contacts, grasps and self-collision all active."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
import scenes

from dmfd_jax import sim
from dmfd_jax.sim import jax_ops

# About 5-10x the float32 rounding the two backends' different summation orders accumulate here
# (the assertion messages print the measured error).
TOL = 1e-5
ROPE_TOL = 2e-6


def _run(model, state, acts, cfg):
    out = {}
    for backend in sim.BACKENDS:
        final, traj = sim.rollout(model, state, jnp.asarray(acts), cfg, backend)
        out[backend] = (final, np.asarray(traj))
    return out


def test_cloth_parity_contacts_grasp_self_collision():
    # 100 substeps = 5 env steps x 5 simulator steps x 4 substeps.
    cfg = dataclasses.replace(scenes.TEST_CLOTH, steps_per_action=5)
    box = [((0.1, 0.0, 0.1), (0.05, 0.02, 0.05))]  # a low box under one quarter of the cloth
    model, state = scenes.folded_cloth(num_envs=2)
    model = model.replace(box_center=jnp.asarray(np.tile(np.array([box[0][0]], np.float32), (2, 1, 1))),
                          box_half=jnp.asarray(np.tile(np.array([box[0][1]], np.float32), (2, 1, 1))))
    # picker just above corner particle 0: grasp it and lift
    picker = np.asarray(state.particle_q)[:, :1] + np.array([0.0, 0.02, 0.0], np.float32)
    state = state.replace(picker_q=jnp.asarray(picker), held=jnp.full((2, 1), -1, jnp.int32))
    acts = scenes.actions(5, 2, 1, (0.2, 0.5, 0.1, 1.0))
    acts[:, 1] = (-0.3, 0.4, 0.2, 1.0)
    out = _run(model, state, acts, cfg)
    (fw, tw), (fj, tj) = out["warp"], out["jax"]
    assert np.all(np.asarray(fw.held) >= 0), "grasp did not happen"
    np.testing.assert_array_equal(np.asarray(fw.held), np.asarray(fj.held))
    err = np.max(np.abs(tw - tj))
    assert err <= TOL, f"Warp vs JAX max |dx| = {err:.3g} m"
    np.testing.assert_allclose(np.asarray(fw.picker_q), np.asarray(fj.picker_q), atol=1e-6)
    # the scenario really exercises self-collision: without it the result is different
    off = dataclasses.replace(cfg, self_collision=False)
    f_off, _ = sim.rollout(model, state, jnp.asarray(acts), off, "jax")
    assert np.max(np.abs(np.asarray(f_off.particle_q) - np.asarray(fj.particle_q))) > 1e-3


def test_free_inverse_masses_match_the_twin():
    # the Warp solver zeroes the held particles' inverse masses once per simulator step and hands the
    # result to every per-particle kernel (with no held list); the twin's effective_inv_mass is the oracle
    import warp as wp

    from dmfd_jax import warp_bridge
    from dmfd_jax.sim import kernels as K

    warp_bridge.init()
    rng = np.random.default_rng(3)
    e, n = 4, 50
    inv_mass = rng.choice([0.0, 0.5, 1.0], (e, n)).astype(np.float32)  # pinned particles stay 0
    held = np.asarray([[-1, -1], [0, 49], [7, -1], [7, 7]], np.int32)  # none, both ends, one, both on one
    w = wp.zeros((e, n), dtype=float, device="cpu")
    wp.launch(K.free_inv_mass_kernel, dim=(e, n), inputs=[wp.array(inv_mass, device="cpu"),
              wp.array(held, device="cpu")], outputs=[w], device="cpu")
    expect = np.asarray(jax_ops.effective_inv_mass(jnp.asarray(inv_mass), jnp.asarray(held)))
    np.testing.assert_array_equal(w.numpy(), expect)
    assert (w.numpy()[1, [0, 49]] == 0).all() and w.numpy()[0].tolist() == inv_mass[0].tolist()


def test_self_collision_candidates_match():
    model, state = scenes.folded_cloth(num_envs=2)
    cfg = scenes.TEST_CLOTH
    cj = np.asarray(jax_ops.self_collision_candidates(model, state.particle_q, cfg))
    assert (cj >= 0).sum() > 50, "the folded scene should have self-collision candidates"
    # Warp's list, read back through a zero-substep env step is not exposed; compare instead the
    # first solver pass of both backends, which consumes the list.
    one = dataclasses.replace(cfg, steps_per_action=1, substeps=1, iterations=1)
    a = jnp.zeros((2, 1, 4))
    sw = sim.step_jit(model, state, a, one, "warp")
    sj = sim.step_jit(model, state, a, one, "jax")
    assert np.max(np.abs(np.asarray(sw.particle_q) - np.asarray(sj.particle_q))) <= 1e-6


def test_rope_parity_grasp_pull():
    # 100 substeps = 10 env steps x 5 simulator steps x 2 substeps
    cfg = dataclasses.replace(scenes.TEST_ROPE, steps_per_action=5)
    model, state = scenes.rope(num_envs=2)
    acts = scenes.actions(10, 2, 2, 0.0)
    acts[:, :, 0] = (-0.5, 0.3, 0.2, 1.0)
    acts[:, :, 1] = (0.5, 0.1, -0.2, 1.0)
    acts[5:, 0, 1, 3] = -1.0  # env 0 releases one end halfway
    out = _run(model, state, acts, cfg)
    (fw, tw), (fj, tj) = out["warp"], out["jax"]
    assert np.all(np.asarray(fw.held)[1] >= 0)
    np.testing.assert_array_equal(np.asarray(fw.held), np.asarray(fj.held))
    err = np.max(np.abs(tw - tj))
    assert err <= ROPE_TOL, f"Warp vs JAX max |dx| = {err:.3g} m"


def gpu_parity_error() -> float:
    """Max |dx| (m) between the Warp and JAX trajectories of the folded cloth on the first GPU (also run by the
    fast-math test's child process, under its own module options)."""
    import jax

    gpu = [d for d in jax.devices() if d.platform == "gpu"][0]
    cfg = dataclasses.replace(scenes.TEST_CLOTH, steps_per_action=5)
    model, state = scenes.folded_cloth(num_envs=4)
    acts = jnp.asarray(scenes.actions(5, 4, 1, (0.2, 0.5, 0.1, 1.0)))
    model, state, acts = jax.device_put((model, state, acts), gpu)
    _, tw = sim.rollout(model, state, acts, cfg, "warp")
    _, tj = sim.rollout(model, state, acts, cfg, "jax")
    return float(jnp.max(jnp.abs(tw - tj)))


@pytest.mark.gpu
def test_cloth_parity_on_gpu():
    assert gpu_parity_error() <= TOL


def test_grid_and_brute_force_self_collision_search_agree():
    # the uniform-grid search must find exactly the brute-force list, also for a crumpled cloth
    # whose bounding box overflows the cell table (cells grow)
    model, state = scenes.folded_cloth(num_envs=2)
    rng = np.random.default_rng(0)
    q = np.asarray(state.particle_q).copy()
    q[1] = rng.uniform(-0.05, 0.05, q[1].shape) + np.array([0.0, 0.1, 0.0])
    state = state.replace(particle_q=jnp.asarray(q.astype(np.float32)))
    acts = jnp.asarray(scenes.actions(2, 2, 1, (0.1, 0.2, 0.0, 1.0)))
    grid = dataclasses.replace(scenes.TEST_CLOTH, self_search="grid")
    brute = dataclasses.replace(scenes.TEST_CLOTH, self_search="brute")
    _, tg = sim.rollout(model, state, acts, grid)
    _, tb = sim.rollout(model, state, acts, brute)
    np.testing.assert_array_equal(np.asarray(tg), np.asarray(tb))


def _grid_passes(device: str, block: int):
    """The grid's per-env passes (bounding box + cell sizes, cell scan) on random inputs, serial
    (block 0) or one thread block per env (launched directly: warp_ops.grid_launch keeps the CPU on
    the loops; the GPU dispatch is covered by the grid-vs-brute-force test below)."""
    import warp as wp

    from dmfd_jax import warp_bridge
    from dmfd_jax.sim import kernels as K

    warp_bridge.init()
    rng = np.random.default_rng(1)
    e, n, cells = 3, 777, 2049  # neither a multiple of the block
    q = wp.array(rng.uniform(-0.3, 0.3, (e, n, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    radius = wp.array(np.asarray([0.01, 0.02, 0.2], np.float32), device=device)  # the last one grows its cells
    count = wp.array(rng.integers(0, 5, (e, cells)).astype(np.int32), device=device)
    origin, cell = wp.zeros(e, dtype=wp.vec3, device=device), wp.zeros(e, dtype=float, device=device)
    dims, start = wp.zeros((e, 3), dtype=wp.int32, device=device), wp.zeros((e, cells), dtype=wp.int32, device=device)
    for serial, tiled, inputs, outputs in ((K.grid_setup_kernel, K.grid_setup_block_kernel, [q, radius, 0.01, 64],
                                            [origin, cell, dims]),
                                           (K.grid_scan_kernel, K.grid_scan_block_kernel, [count], [start])):
        if block:
            wp.launch_tiled(tiled, dim=[e], inputs=inputs, outputs=outputs, block_dim=block, device=device)
        else:
            wp.launch(serial, dim=e, inputs=inputs, outputs=outputs, device=device)
    return [x.numpy() for x in (origin, cell, dims, start)], (q.numpy(), count.numpy())


def _check_grid_passes(device: str, block: int):
    (origin, cell, dims, start), (q, count) = _grid_passes(device, block)
    # independent of both kernels: numpy's box, exclusive cumsum, and the cell rule (>= radius, <= 64 cells)
    np.testing.assert_array_equal(origin, q.min(axis=1))
    np.testing.assert_array_equal(start, np.cumsum(count, axis=1) - count)
    ext = q.max(axis=1) - q.min(axis=1)
    for k, r in enumerate([0.02, 0.03, 0.21]):
        assert cell[k] >= r - 1e-7 and np.prod(dims[k]) <= 64, (cell[k], dims[k])
        np.testing.assert_array_equal(dims[k], (ext[k] / cell[k]).astype(np.int32) + 1)
    serial = _grid_passes(device, 0)[0]
    for a, b in zip((origin, cell, dims, start), serial, strict=True):
        np.testing.assert_array_equal(a, b)


def test_grid_block_kernels_match_the_loops_on_cpu():
    # on the CPU a block is one thread: this checks the block kernels' logic against numpy and the loops
    _check_grid_passes("cpu", 64)


@pytest.mark.gpu
def test_grid_block_kernels_match_the_loops_on_gpu():
    # many threads per env: the tile reductions and the chunked scan against numpy and the one-thread loops
    _check_grid_passes("cuda:0", 256)
    _check_grid_passes("cuda:0", 96)


@pytest.mark.gpu
def test_grid_and_brute_force_search_agree_on_gpu():
    import jax

    gpu = [d for d in jax.devices() if d.platform == "gpu"][0]
    model, state = scenes.folded_cloth(num_envs=2)
    acts = jnp.asarray(scenes.actions(2, 2, 1, (0.1, 0.2, 0.0, 1.0)))
    model, state, acts = jax.device_put((model, state, acts), gpu)
    out = [np.asarray(sim.rollout(model, state, acts, dataclasses.replace(scenes.TEST_CLOTH, **kw))[1])
           for kw in (dict(self_search="grid", grid_block=256), dict(self_search="grid", grid_block=0),
                      dict(self_search="brute"))]
    np.testing.assert_array_equal(out[0], out[2])
    np.testing.assert_array_equal(out[1], out[2])


def _fused_vs_passes(device=None, blocks=(64,), iterations=8, shared=False):
    """The cloth scene of the parity test (contacts, a grasp, self-collision) through the per-pass
    kernels and through the fused substep kernel (``shared``: its shared-memory version): trajectories
    [T, E, N, 3] of both."""
    import jax

    cfg = dataclasses.replace(scenes.TEST_CLOTH, steps_per_action=3, iterations=iterations)
    model, state = scenes.folded_cloth(num_envs=2)
    picker = np.asarray(state.particle_q)[:, :1] + np.array([0.0, 0.02, 0.0], np.float32)
    state = state.replace(picker_q=jnp.asarray(picker), held=jnp.full((2, 1), -1, jnp.int32))
    acts = jnp.asarray(scenes.actions(3, 2, 1, (0.2, 0.5, 0.1, 1.0)))
    if device is not None:
        model, state, acts = jax.device_put((model, state, acts), device)
    runs = [np.asarray(sim.rollout(model, state, acts, dataclasses.replace(cfg, substep_block=b,
                                                                            substep_shared=shared and b > 0),
                                   "warp")[1])
            for b in (0, *blocks)]
    return runs[0], runs[1:]


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("iterations", [8, 7])
def test_fused_substeps_match_the_per_pass_kernels_on_cpu(monkeypatch, iterations, shared):
    # same funcs in the same order per particle: bitwise equal, with an even and an odd pass count (the
    # last pass lands in q or in its ping-pong partner), positions in global or in shared memory. Two
    # envs on a multi-core CPU also check that tile kernels are not run from parallel threads (Warp's
    # CPU tile arena is process-wide: that crashed at 5+ passes, warp_bridge.over_env_slices)
    from dmfd_jax.sim import kernels, warp_ops

    calls = []
    launch = warp_ops.launch_substeps
    monkeypatch.setattr(warp_ops, "launch_substeps", lambda *a: calls.append(a[-2:]) or launch(*a))
    passes, (fused,) = _fused_vs_passes(iterations=iterations, shared=shared)
    want = kernels.substeps_shared_kernel(passes.shape[2], 64) if shared else kernels.substeps_block_kernel
    assert calls and {c[0] for c in calls} == {64} and all(c[1] is want for c in calls), "the fused kernel did not run"
    np.testing.assert_array_equal(fused, passes)
    assert np.max(np.abs(passes[-1] - passes[0])) > 1e-2, "the scene should move"


@pytest.mark.parametrize("shared", [False, True])
def test_fused_substeps_match_with_many_lanes_per_block_on_cpu(monkeypatch, shared):
    # Warp's CPU fibers run a block's lanes as the GPU's threads would (wp.config.enable_cpu_blocks): 64
    # lanes over the scene's 144 particles leave the last chunk partly masked, 7 lanes run 21 chunks.
    # This checks the lane / chunk / mask arithmetic and the barriers' placement; the fibers do not model
    # a block that deadlocks on a barrier inside unequal per-thread loops (the gpu test below runs on a GPU)
    import warp as wp

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    passes, fused = _fused_vs_passes(blocks=(64, 7), shared=shared)
    for f in fused:
        np.testing.assert_array_equal(f, passes)


def test_fused_substeps_reject_xpbd():
    with pytest.raises(ValueError, match="substep_block fuses the PBD passes only"):
        sim.SimConfig(solver="xpbd", substep_block=64)
    with pytest.raises(ValueError, match="substep_block must be in 0..1024"):
        sim.SimConfig(substep_block=-1)
    with pytest.raises(ValueError, match="substep_shared runs in the fused substep kernel"):
        sim.SimConfig(substep_shared=True)


def test_shared_substeps_refuse_a_grid_too_large_for_shared_memory():
    # 120 x 120 particles need 3 x 12 x 14,400 bytes, more than a block's shared memory: a clear error,
    # before any launch
    from dmfd_jax.sim import warp_ops

    warp_ops.check_shared_fits(40 * 40)
    with pytest.raises(ValueError, match="substep_shared needs 518400 bytes"):
        warp_ops.check_shared_fits(120 * 120)


@pytest.mark.gpu
def test_fused_substeps_match_the_per_pass_kernels_on_gpu():
    # many threads per env, the block barrier between passes: a missing barrier reads a half-written pass
    import jax

    gpu = [d for d in jax.devices() if d.platform == "gpu"][0]
    for shared in (False, True):
        passes, fused = _fused_vs_passes(gpu, blocks=(256, 96, 32), shared=shared)
        for f in fused:
            np.testing.assert_array_equal(f, passes)


def test_kernel_modules_compile_without_adjoints():
    # nothing differentiates through Warp here; the adjoints were most of a module's first-load compile
    # (experiments/bench_compile.py) and part of what kept the shared kernel's first GPU timing from ending
    import warp as wp

    from dmfd_jax.render import kernels as render_kernels
    from dmfd_jax.sim import kernels

    for module in (kernels, render_kernels):
        assert wp.get_module(module.__name__).options["enable_backward"] is False, module.__name__
    assert kernels.substeps_shared_kernel(16, 32).module.options["enable_backward"] is False  # its own "unique" module


def test_fast_math_setting_is_checked_and_reaches_every_kernel_module(monkeypatch):
    import warp as wp

    from dmfd_jax import warp_bridge
    from dmfd_jax.sim import kernels

    monkeypatch.setenv("DMFD_WARP_FAST_MATH", "yes")
    with pytest.raises(ValueError, match="DMFD_WARP_FAST_MATH"):
        warp_bridge.kernel_module_options()
    monkeypatch.setenv("DMFD_WARP_FAST_MATH", "1")
    assert warp_bridge.kernel_module_options() == {"enable_backward": False, "fast_math": True}
    # a kernel built after the setting (sizes no other test asks for: the builder is cached)
    assert kernels.substeps_shared_kernel(24, 48).module.options["fast_math"] is True
    monkeypatch.delenv("DMFD_WARP_FAST_MATH")
    assert wp.get_module(kernels.__name__).options["fast_math"] is False  # this process imported them without it


FAST_MATH_CHILD = """
import sys
import warp as wp
sys.path.insert(0, "tests")
from dmfd_jax.sim import kernels
from test_sim_parity import gpu_parity_error
assert wp.get_module(kernels.__name__).options["fast_math"] is True
print(gpu_parity_error())
"""


@pytest.mark.gpu
def test_fast_math_kernels_stay_near_the_twin_on_gpu():
    # CUDA fast math (approximate division and square root) changes the rounding, not the physics: the
    # trajectory stays within 10x the IEEE parity tolerance of the twin. Its own process: a module's options
    # are fixed when it is first imported. GPU only: Warp's CPU build takes no fast-math flag.
    import os
    import subprocess
    import sys

    env = {**os.environ, "DMFD_WARP_FAST_MATH": "1", "JAX_PLATFORMS": "cuda,cpu"}
    out = subprocess.run([sys.executable, "-c", FAST_MATH_CHILD], env=env, capture_output=True, text=True,
                         timeout=900, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr[-2000:]
    err = float(out.stdout.strip().splitlines()[-1])
    assert err <= 10 * TOL, f"fast-math Warp vs JAX max |dx| = {err:.3g} m"
