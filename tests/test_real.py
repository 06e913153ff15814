"""The real-camera pipeline and action mapping, tested without a robot (CPU).

Synthetic photographs: cloth states of the diagonal task (flat, rotated, partly and fully folded
about the diagonal, each shifted and turned by a random small amount so that no edge sits on a
pixel boundary) rendered at 480 x 640 with the task's camera; colours, texture, lighting and
noise randomised in NumPy (``dmfd_jax.real.photo``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys

import numpy as np
import pytest

from dmfd_jax import render, sim
from dmfd_jax.real import Calibration, cloth_fraction, photo, preprocess, table_region, workspace
from dmfd_jax.real.palette import Palette, flat_palette
from dmfd_jax.tasks import get_spec, make_task

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
H, W = 480, 640
NUM_SCENES = 100


def _rot_y(q, deg, center):
    a = np.radians(deg)
    r = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return (q - center) @ r.T + center


def _fold(q, n, phi, top):
    """Turn the particles on one side of the grid diagonal (row > col) about it by phi (rad)."""
    g = q.reshape(n, n, 3).copy()
    r, c = np.mgrid[0:n, 0:n]
    side = r > c
    k = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    p = g[side] - np.array([0.0, top, 0.0])
    p = p * np.cos(phi) + np.cross(k, p) * np.sin(phi) + np.outer(p @ k, k) * (1 - np.cos(phi))
    p[:, 1] = np.maximum(p[:, 1], 0.0) + top + 0.01 * (phi > 3.0)  # a folded layer lies on top
    g[side] = p
    return g.reshape(-1, 3)


def cloth_states(task, rng):
    n, s = task.nx, task.spacing
    top = 0.105
    flat = sim.flat_grid_positions(n, n, s, s, height=top)[0].astype(np.float64)
    base = [flat, _rot_y(flat, 25, 0), _rot_y(flat, -20, 0), _fold(flat, n, 1.2, top),
            _fold(flat, n, 2.2, top), _fold(flat, n, 3.1, top)]
    out = []
    for q in base:
        shift = np.array([rng.uniform(-0.05, 0.05), 0.0, rng.uniform(-0.05, 0.05)])
        out.append(_rot_y(q, rng.uniform(-4, 4), 0) + shift)
    return np.stack(out).astype(np.float32)


@pytest.fixture(scope="module")
def scenes():
    task = make_task(get_spec("cloth_fold_diag"))
    rng = np.random.default_rng(0)
    states = cloth_states(task, rng)
    e = len(states)
    sc = render.make_scene(states, task.nx, task.ny, picker_q=np.tile([[[-0.37, 0.15, 0.0]]], (e, 1, 1)),
                           boxes=task.boxes, picker_radius=task.spec.pickers.radius)
    cam = task.camera()
    layers = photo.render_layers(sc, cam, H, W)
    ref = photo.cloth_coverage(sc, cam, task.spec.image_size, task.spec.camera.supersample) >= 0.5
    return task, layers, ref


def _script(name):
    spec = importlib.util.spec_from_file_location(f"exp_{name}", os.path.join(ROOT, "experiments", f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the file runs
    spec.loader.exec_module(mod)
    return mod


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _calib(task):
    return Calibration(size=task.spec.image_size, supersample=task.spec.camera.supersample,
                       region=table_region(task, H, W))


def test_cloth_mask_iou_over_random_photographs(scenes):
    """>= 100 random looks: the preprocessed cloth mask matches the renderer's own 32 x 32 mask."""
    task, layers, ref = scenes
    calib = _calib(task)
    rng = np.random.default_rng(1)
    ious = []
    for i in range(NUM_SCENES):
        e = i % len(ref)
        img = photo.compose(layers.labels[e], layers.normals[e], photo.sample_photo_style(rng))
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        ious.append(_iou(cloth_fraction(img, calib) >= 0.5, ref[e]))
    ious = np.asarray(ious)
    assert ious.min() >= 0.9, (ious.min(), np.argsort(ious)[:5])


def test_centre_crop_fails_without_the_table_region(scenes):
    """The region is what makes the oblique camera's floor background: without it the border ring
    sees only floor and the table is taken for cloth (so the IoU test above can fail)."""
    task, layers, ref = scenes
    img = photo.compose(layers.labels[0], layers.normals[0], photo.sample_photo_style(np.random.default_rng(3)))
    plain = Calibration(size=task.spec.image_size, supersample=task.spec.camera.supersample)
    assert _iou(cloth_fraction(img, plain) >= 0.5, ref[0]) < 0.5


def test_empty_workspace_and_calibrated_background(scenes):
    """Without a cloth, few pixels read as cloth; a background calibrated on an empty frame (the
    same lighting, other noise) keeps every look under 2 % of the image and still finds the cloth.
    Per-frame estimation alone can be fooled by a strongly textured table (the band sees only the
    table's edge): the median look gives no false pixel, the worst one tens."""
    import dataclasses

    from dmfd_jax.real import calibrate_background

    task, layers, ref = scenes
    calib = _calib(task)
    labels = layers.labels[3].copy()
    cloth = (labels == photo.CLOTH_FRONT) | (labels == photo.CLOTH_BACK)
    labels[cloth] = photo.TABLE  # the same view with the cloth taken away
    per_frame, calibrated = [], []
    for seed in range(4, 16):
        ps = photo.sample_photo_style(np.random.default_rng(seed))
        other = dataclasses.replace(ps, seed=ps.seed + 1)  # same look, other noise and texture draw
        cal = calibrate_background(photo.compose(labels, layers.normals[3], ps), calib)
        empty = photo.compose(labels, layers.normals[3], other)
        per_frame.append(int((cloth_fraction(empty, calib) >= 0.5).sum()))
        calibrated.append(int((cloth_fraction(empty, cal) >= 0.5).sum()))
        img = photo.compose(layers.labels[3], layers.normals[3], other)
        assert _iou(cloth_fraction(img, cal) >= 0.5, ref[3]) >= 0.9
    assert max(calibrated) <= 0.02 * 32 * 32, calibrated
    assert np.median(per_frame) == 0, per_frame


def test_preprocess_paints_the_palette_and_batches(scenes):
    task, layers, ref = scenes
    calib = _calib(task)
    rng = np.random.default_rng(5)
    frames = np.stack([photo.compose(layers.labels[e], layers.normals[e], photo.sample_photo_style(rng))
                       for e in range(2)])
    pal = flat_palette()
    out = preprocess(frames, calib, pal)
    assert out.shape == (2, 32, 32, 3) and out.dtype == np.uint8
    for e in range(2):
        np.testing.assert_array_equal(preprocess(frames[e], calib, pal), out[e])
        frac = cloth_fraction(frames[e], calib)
        expect = frac[..., None] * pal.cloth + (1 - frac[..., None]) * pal.background
        np.testing.assert_array_equal(out[e], np.floor(expect * 255 + 0.5).astype(np.uint8))
        # pure pixels carry exactly the two palette colours
        c8 = np.floor(np.asarray(pal.cloth) * 255 + 0.5)
        np.testing.assert_array_equal(out[e][frac == 1.0], np.broadcast_to(c8, out[e][frac == 1.0].shape))
    # an occluder (the simulated picker) covers the cloth
    occ = np.zeros((32, 32))
    occ[ref[0]] = 1.0
    covered = preprocess(frames[0], calib, Palette(pal.cloth, np.full((32, 32, 3), 0.5), occ))
    assert np.all(covered[ref[0]] == 128)


@pytest.mark.parametrize("frame, words", [
    (np.zeros((48, 64), np.uint8), "shape"),
    (np.zeros((48, 64, 4), np.uint8), "shape"),
    (np.zeros((2, 3, 48, 64, 3), np.uint8), "shape"),
    (np.zeros((48, 64, 3), np.int32), "dtype"),
    (np.full((48, 64, 3), np.nan, np.float32), "NaN"),
    (np.full((48, 64, 3), 2.0, np.float32), "[0, 1]"),
])
def test_bad_frames_give_one_clear_error(frame, words):
    with pytest.raises(ValueError, match="frame") as err:
        preprocess(frame, Calibration())
    assert words in str(err.value)


def test_bad_calibration_is_rejected():
    with pytest.raises(ValueError, match="crop"):
        preprocess(np.zeros((48, 64, 3), np.uint8), Calibration(crop=(0, 0, 100, 100)))
    with pytest.raises(ValueError, match="border"):
        Calibration(border=0.7)
    with pytest.raises(ValueError, match="region"):
        Calibration(region=((0, 0), (1, 1)))
    cal = Calibration(crop=(1, 2, 30, 30), region=((0, 0), (30, 0), (30, 30)))
    assert Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal


# ------------------------------------------------------------------------------------------------
# action mapping
# ------------------------------------------------------------------------------------------------

def _random_workspace(rng):
    from dmfd_jax.real import workspace_from_yaw

    return workspace_from_yaw(rng.uniform(0.3, 2.0), rng.uniform(-180, 180), rng.uniform(-1, 1, 3),
                              (0.2, -0.4, 0.02), (0.8, 0.4, 0.5))


def test_round_trip_robot_sim_robot():
    rng = np.random.default_rng(0)
    for _ in range(50):
        ws = _random_workspace(rng)
        x = rng.uniform(-1, 1, (100, 3))
        assert np.abs(ws.to_robot(ws.to_sim(x)) - x).max() <= 1e-6
        assert np.abs(ws.to_sim(ws.to_robot(x)) - x).max() <= 1e-6
        # robot target -> sim action -> robot target, within one step's reach
        p = ws.to_sim(rng.uniform(ws.low, ws.high, (2, 3)))
        target = ws.to_robot(p + rng.uniform(-1, 1, (2, 3)) * ws.reach)
        inside = np.all((target >= ws.low) & (target <= ws.high), axis=1)
        grip = rng.uniform(size=2) > 0.5
        cmd = workspace.command(ws, p, workspace.action_for(ws, p, target, grip))
        np.testing.assert_allclose(cmd.target[inside], target[inside], atol=1e-6)
        np.testing.assert_array_equal(cmd.gripper, grip)


def test_commands_never_leave_the_bounds():
    rng = np.random.default_rng(1)
    for _ in range(50):
        ws = _random_workspace(rng)
        p = ws.to_sim(rng.uniform(ws.low, ws.high, (1, 3)))
        lo, hi = np.asarray(ws.low), np.asarray(ws.high)
        for _ in range(40):  # a random walk that pushes against the walls
            a = rng.uniform(-3, 3, 4)
            cmd = workspace.command(ws, p, a)
            assert np.all(cmd.target >= lo - 1e-12) and np.all(cmd.target <= hi + 1e-12)
            np.testing.assert_allclose(ws.to_robot(cmd.picker), cmd.target, atol=1e-9)
            p = cmd.picker
    with pytest.raises(ValueError, match="NaN"):
        workspace.command(ws, p, [np.nan, 0, 0, 1])
    with pytest.raises(ValueError, match="action"):
        workspace.command(ws, p, [0, 0, 1])


def test_fit_workspace_recovers_the_calibration():
    rng = np.random.default_rng(2)
    ws = _random_workspace(rng)
    pts = rng.uniform(-0.4, 0.4, (6, 3))
    fit, rms = workspace.fit_workspace(pts, ws.to_robot(pts), ws.low, ws.high)
    assert rms < 1e-9
    np.testing.assert_allclose(fit.matrix, ws.matrix, atol=1e-9)
    assert abs(fit.scale - ws.scale) < 1e-9
    with pytest.raises(ValueError, match="collinear"):
        workspace.fit_workspace(np.outer(np.arange(4), [1, 0, 0]), np.outer(np.arange(4), [0, 1, 0]), ws.low, ws.high)
    with pytest.raises(ValueError, match="rotation"):
        workspace.Workspace(1.0, ((1, 0, 0), (0, 1, 0), (0, 0, -1)), (0, 0, 0), (0, 0, 0), (1, 1, 1))
    assert workspace.Workspace.from_dict(json.loads(json.dumps(ws.to_dict()))) == ws


def test_command_follows_the_simulators_picker():
    """The mapped sim target is where sim.step moves the picker (reach = steps x speed, box clip)."""
    import jax.numpy as jnp
    from scenes import TEST_CLOTH, cloth

    rng = np.random.default_rng(3)
    low, high = np.array([-0.3, 0.02, -0.3]), np.array([0.3, 0.4, 0.3])
    model, state = cloth(1, picker=np.array([[[0.1, 0.2, -0.1]]], np.float32), picker_low=low[None],
                         picker_high=high[None])
    ws = workspace.workspace_from_yaw(1.0, 30.0, (0.5, 0.0, 0.0), (-5, -5, -5), (5, 5, 5),
                                      TEST_CLOTH.steps_per_action * TEST_CLOTH.picker_speed)
    for _ in range(4):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        a[:3] *= 3.0  # some steps run into the picker's box
        cmd = workspace.command(ws, np.asarray(state.picker_q[0], np.float64), np.clip(a, -1, 1), low, high)
        state = sim.step_jit(model, state, jnp.asarray(np.clip(a, -1, 1))[None, None], TEST_CLOTH, "warp")
        np.testing.assert_allclose(np.asarray(state.picker_q[0]), cmd.picker, atol=2e-6)


def test_dry_run_printer():
    ws = workspace.workspace_from_yaw(1.0, 0.0, (0.5, 0.0, 0.0), (0, -1, 0), (1, 1, 1))
    cmd = workspace.command(ws, np.zeros((1, 3)), [1, -1, 0, 1])
    line = workspace.format_command(cmd, 7)
    assert "step    7" in line and "gripper close" in line and "x=+0.5800" in line


# ------------------------------------------------------------------------------------------------
# the scripts, end to end on an (untrained) image policy checkpoint
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def image_run(tmp_path_factory):
    """A checkpoint of a freshly initialised BC-image policy on the diagonal task (the scripts only
    need a policy of the right shape; what it has learnt does not matter here)."""
    import jax

    from dmfd_jax.agents.dmfd import make_agent
    from dmfd_jax.training.checkpoint import Checkpointer
    from dmfd_jax.training.config import TrainConfig, config_to_dict, resolve_config
    from dmfd_jax.training.inputs import make_env

    run = tmp_path_factory.mktemp("run")
    c = resolve_config(TrainConfig(env="cloth_fold_diag", obs_mode="image", algo="bc", budget="cpu",
                                   run_dir=str(run)))
    env, params = make_env(c.env, 1, c.obs_mode, c.horizon)
    agent = make_agent(c.agent, env.action_dim, True)
    _, ts = env.reset(jax.random.PRNGKey(0), params)
    actor = jax.vmap(lambda k: agent.init(k, ts.obs).actor_params)(jax.random.split(jax.random.PRNGKey(1), 1))
    ck = Checkpointer(run / "checkpoints")
    ck.save(0, {"step": np.zeros(())}, config_to_dict(c), policy=actor)
    ck.close()
    return str(run)


def test_run_real_logs_and_replays(scenes, image_run, tmp_path):
    import imageio.v3 as iio
    rr = _script("run_real")
    RunRealArgs, main = rr.RunRealArgs, rr.main

    task, layers, _ = scenes
    frames = tmp_path / "photos"
    frames.mkdir()
    rng = np.random.default_rng(7)
    for i in range(3):
        iio.imwrite(frames / f"{i:03d}.png", photo.compose(layers.labels[i], layers.normals[i],
                                                          photo.sample_photo_style(rng)))
    log = tmp_path / "log"
    first = main(RunRealArgs(run_dir=image_run, frames=str(frames), sink=f"jsonl:{tmp_path / 'cmd.jsonl'}",
                             log_dir=str(log), steps=3))
    assert len(first) == 3
    lines = [json.loads(x) for x in (tmp_path / "cmd.jsonl").read_text().splitlines()]
    assert [x["target"] for x in lines] == [r["target"] for r in first]
    for r in first:
        assert set(r["gripper"]) <= {"open", "close"}
    # the logged input is the preprocessed logged frame; the command follows from the logged action
    calib = _calib(task)
    x0 = iio.imread(log / "inputs" / "00000.png")
    assert x0.shape == (32, 32, 3)
    frac = cloth_fraction(iio.imread(log / "frames" / "00000.png"), calib)
    assert _iou(np.abs(x0.astype(int) - np.floor(flat_palette().cloth * 255 + 0.5)).sum(-1) < 3, frac >= 0.99) > 0.8
    replay = main(RunRealArgs(run_dir=image_run, frames=str(log / "frames"), sink="stdout", steps=3))
    assert [r["target"] for r in replay] == [r["target"] for r in first]
    assert [r["action"] for r in replay] == [r["action"] for r in first]
    with pytest.raises(SystemExit):
        main(RunRealArgs(run_dir=image_run, sink="stdout"))  # no source


def test_transfer_eval_small_run_and_rotated_starts(image_run, tmp_path):
    import jax

    te = _script("transfer_eval")
    CONDITIONS, TransferArgs, main, rotate_start = te.CONDITIONS, te.TransferArgs, te.main, te.rotate_start

    out = tmp_path / "transfer.json"
    res = main(TransferArgs(run_dir=image_run, episodes=2, eval_seeds=(100,), horizon=2, photo_height=96,
                            photo_width=128, out=str(out)))
    saved = json.loads(out.read_text())
    assert set(saved["conditions"]) == set(CONDITIONS) == set(res["conditions"])
    for cond in CONDITIONS:
        phat = np.asarray(saved["conditions"][cond]["p_hat"])
        assert phat.shape == (1, 1, 2) and np.all(np.isfinite(phat))
        if cond.endswith("randomised"):
            gap = saved["conditions"][cond]["observation_gap"]
            assert 0.0 < gap["mean_abs_diff"] < 60.0 and 0.0 <= gap["frac_pixels_off"] < 0.5
    from dmfd_jax.real.policy import load_policy

    lp = load_policy(image_run, num_envs=2)
    state, _ = lp.env.reset(jax.random.PRNGKey(0), lp.params)
    rot = rotate_start(lp.env, state, np.array([25.0, -20.0]))
    np.testing.assert_allclose(np.asarray(rot.p0), np.asarray(state.p0), rtol=1e-4)  # the metric is rigid-invariant
    q, qr = np.asarray(state.sim.particle_q[0]), np.asarray(rot.sim.particle_q[0])
    d, dr = q - q.mean(0), qr - qr.mean(0)
    cos = (d[:, [0, 2]] * dr[:, [0, 2]]).sum() / (np.linalg.norm(d[:, [0, 2]]) * np.linalg.norm(dr[:, [0, 2]]))
    assert abs(np.degrees(np.arccos(cos)) - 25.0) < 0.01
