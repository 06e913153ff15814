"""Tasks: reduced states, performance p and p_hat against independent NumPy implementations of
the reference formulas, specs, banks, and the experts' p_hat (slow)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmfd_jax import env as dmfd_env
from dmfd_jax import sim
from dmfd_jax.tasks import SpecError, bank, get_spec, make_task, spec
from dmfd_jax.tasks.straighten_rope import keypoint_indices

ALL = ("straighten_rope", "cloth_fold", "cloth_fold_diag_pinned", "cloth_fold_diag")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("banks")


def _state(q, pickers):
    return sim.make_state(np.asarray(q, np.float32), np.asarray(pickers, np.float32))


# ------------------------------------------------------------------------------------------
# NumPy references (reference_setup.md 3.1-3.3), written from the spec, not from the code
# ------------------------------------------------------------------------------------------


def np_rope(q, length=0.5):
    d = np.linalg.norm(q[0] - q[-1])
    p = -abs(d - length)
    return p, (p - (-length)) / length  # (p - reward_min) / reward_range


def np_cloth_fold(q, q_init, nx, ny):
    grid = np.arange(nx * ny).reshape(ny, nx)
    x_split = nx // 2
    a = grid[:, :x_split].flatten()
    b = np.flip(grid, axis=1)[:, :x_split].flatten()
    dist = np.mean(np.linalg.norm(q[a] - q[b], axis=1))
    fix = np.mean(np.linalg.norm(q[b] - q_init[b], axis=1))
    return -(dist + 1.2 * fix)


def np_edges(q, n, n_ref=120):
    g = q.reshape(n, n, 3)
    top, bottom, left, right = g[0, :], g[-1, :], g[:, 0], g[:, -1]
    p = -(np.linalg.norm(left - top) + np.linalg.norm(right - bottom))  # Frobenius norms
    return p * math.sqrt(n_ref / n)


def np_normalized(p, p0):
    return (p - p0) / (0.0 - p0)


# ------------------------------------------------------------------------------------------


def test_registered_names_and_aliases():
    assert set(ALL) <= set(dmfd_env.registered())
    assert get_spec("cloth_fold_diag_unpinned").name == "cloth_fold_diag"


@pytest.mark.parametrize("name, dim, act", [("straighten_rope", 36, 8), ("cloth_fold", 18, 8),
                                            ("cloth_fold_diag_pinned", 15, 4), ("cloth_fold_diag", 15, 4)])
def test_reduced_state_dims_and_contents(name, dim, act):
    task = make_task(get_spec(name))
    assert task.state_dim == dim and 4 * task.num_pickers == act
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, task.num_particles, 3))
    pk = rng.normal(size=(2, task.num_pickers, 3))
    x = np.asarray(task.reduced_state(_state(q, pk)))
    assert x.shape == (2, dim)
    if task.ny == 1:
        idx = [0, 4, 8, 12, 16, 20, 24, 28, 32, 40]
        assert list(keypoint_indices(41)) == idx
    else:
        nx, ny = task.nx, task.ny
        idx = [0, nx * (ny - 1), nx - 1, nx * ny - 1]
    np.testing.assert_allclose(x[:, : 3 * len(idx)], q[:, idx].reshape(2, -1), rtol=1e-6)
    np.testing.assert_allclose(x[:, 3 * len(idx):], pk.reshape(2, -1), rtol=1e-6)


def test_rope_performance_matches_numpy():
    task = make_task(get_spec("straighten_rope"))
    rng = np.random.default_rng(1)
    q = rng.normal(scale=0.3, size=(16, 41, 3)).astype(np.float32)
    s = _state(q, np.zeros((16, 2, 3)))
    p = np.asarray(task.performance(s, s.particle_q))
    ph = np.asarray(task.normalized(task.performance(s, s.particle_q), jnp.zeros(16)))
    for i in range(16):
        ref_p, ref_ph = np_rope(q[i])
        assert p[i] == pytest.approx(ref_p, abs=1e-6)
        assert ph[i] == pytest.approx(ref_ph, abs=1e-6)  # absolute, not relative to s0


def test_cloth_fold_performance_matches_numpy():
    task = make_task(spec.override(get_spec("cloth_fold"), {"object.resolution": 9}))
    rng = np.random.default_rng(2)
    q0 = rng.normal(scale=0.2, size=(8, 81, 3)).astype(np.float32)
    q = q0 + rng.normal(scale=0.05, size=q0.shape).astype(np.float32)
    s, s0 = _state(q, np.zeros((8, 2, 3))), _state(q0, np.zeros((8, 2, 3)))
    p = np.asarray(task.performance(s, s0.particle_q))
    p0 = np.asarray(task.performance(s0, s0.particle_q))
    ph = np.asarray(task.normalized(jnp.asarray(p), jnp.asarray(p0)))
    for i in range(8):
        assert p[i] == pytest.approx(np_cloth_fold(q[i], q0[i], 9, 9), rel=1e-5)
        assert p0[i] == pytest.approx(np_cloth_fold(q0[i], q0[i], 9, 9), rel=1e-5)
        assert ph[i] == pytest.approx(np_normalized(p[i], p0[i]), rel=1e-4)


@pytest.mark.parametrize("n", [8, 40])
def test_diagonal_performance_matches_numpy(n):
    task = make_task(spec.override(get_spec("cloth_fold_diag_pinned"), {"object.resolution": n}))
    rng = np.random.default_rng(3)
    q = rng.normal(scale=0.3, size=(4, n * n, 3)).astype(np.float32)
    p = np.asarray(task.performance(_state(q, np.zeros((4, 1, 3))), None))
    for i in range(4):
        assert p[i] == pytest.approx(np_edges(q[i], n), rel=1e-5)


def _sheet(n, side=0.74375, fold=0.0):
    """A flat sheet [n*n, 3] with the part beyond the diagonal line x + z = c reflected onto the
    other side (a partial diagonal fold of fraction ``fold``), continuous in (x, z)."""
    q = sim.flat_grid_positions(n, n, side / (n - 1), side / (n - 1), height=0.105)[0].astype(np.float64)
    # reflect about the diagonal through corners [0,0] and [-1,-1] (x = z) the points with
    # (z - x) > c, c shrinking from side (nothing) to 0 (the full fold) as ``fold`` goes 0 -> 1
    c = (1.0 - fold) * side
    d = q[:, 2] - q[:, 0]
    m = d > c + 1e-6
    q[m, 0], q[m, 2] = q[m, 2].copy(), q[m, 0].copy()
    return q.astype(np.float32)


def test_diagonal_p_hat_is_comparable_across_resolutions():
    """The sqrt(n_ref / n) factor keeps p at the reference's magnitude; p_hat is a ratio, so the
    same physical fold gives nearly the same p_hat at 40 and 120 particles per side."""
    base = get_spec("cloth_fold_diag")
    res = {}
    for n in (40, 120):
        task = make_task(spec.override(base, {"object.resolution": n}))
        flat = _sheet(n)[None]
        p0 = float(task.performance(_state(flat, np.zeros((1, 1, 3))), None)[0])
        assert p0 == pytest.approx(-13.3, abs=0.3)  # reference: about -13.3 for the flat sheet
        res[n] = [float(task.normalized(task.performance(_state(_sheet(n, fold=f)[None], np.zeros((1, 1, 3))),
                                                          None), jnp.float32(p0))[0]) for f in (0.3, 0.7, 1.0)]
    np.testing.assert_allclose(res[40], res[120], atol=0.03)
    assert res[40][-1] == pytest.approx(1.0, abs=1e-5)  # the complete diagonal fold is perfect


@pytest.mark.parametrize("pinned", [False, True])
def test_diagonal_expert_aims_at_the_same_point_of_the_cloth_at_every_resolution(pinned):
    """The plan's insets count rows of the default grid: at 60 and 120 per side the grasped particle lies where
    it lies at 40, within half a spacing of the grid in use (counted on the 120 grid, it was 6 cm off); its drop
    gap counts the default grid's radii."""
    from dmfd_jax.tasks import cloth_fold_diag as cfd

    plan = cfd.PINNED_PLAN if pinned else cfd.UNPINNED_PLAN
    base = get_spec("cloth_fold_diag_pinned" if pinned else "cloth_fold_diag")
    where = {}
    for n in (40, 60, 120):
        task = make_task(spec.override(base, {"object.resolution": n}))
        row, col = divmod(cfd.grasp_particle(plan, task.nx, task.ny), task.nx)
        where[n] = (np.array([task.ny - 1 - row, col]) * task.spacing, task.spacing)
    assert cfd.grasp_particle(plan, 40, 40) == (40 - 1 - plan.inset) * 40 + plan.col_inset  # the tuned grid's
    for n in (60, 120):
        assert np.abs(where[n][0] - where[40][0]).max() <= 0.5 * where[n][1] + 1e-9, n
    # and releases from the same height (the self radius is the spacing): the tuned grid's bit for bit
    assert cfd.default_grid_scale(40) == 1.0
    for n in (60, 120):
        assert abs(cfd.default_grid_scale(n) * where[n][1] - where[40][1]) < 1e-9, n


def test_diagonal_plan_crease_is_the_same_length_at_every_grid(cache):
    """``crease`` counts default-grid spacings, as ``inset`` and ``drop_gap`` do: a plan ends the same distance
    short of its mirror particle on a coarse and a fine grid (counted in the grid's own spacings, it was twice as
    far on the 14 grid as on the 27 one). The end is where the picker stays after the release (it rises straight):
    two creases' ends lie their difference in default-grid spacings apart."""
    import dataclasses

    from dmfd_jax.tasks import cloth_fold_diag as cfd

    base = get_spec("cloth_fold_diag")
    spacing40 = make_task(spec.override(base, {"object.resolution": 40})).spacing
    for n in (14, 27):
        e, params = dmfd_env.make("cloth_fold_diag", num_envs=1, bank_size=1, cache_dir=cache,
                                  overrides={"object.resolution": n})
        step = jax.jit(lambda k, s, a, e=e, params=params: e.step(k, s, a, params))
        ends = []
        for crease in (2.0, 4.0):  # both ends inside the picker's bounds (crease 0 is clipped on the 27 grid)
            expert = e.task.expert(e, dataclasses.replace(cfd.UNPINNED_PLAN, crease=crease))
            state, _ = e.reset(jax.random.key(0), params)
            es = expert.init(state, params)
            for t in range(e.horizon):
                es, action = expert.act(jax.random.key(t), es, state, params)
                state, _ = step(jax.random.key(t), state, action)
            ends.append(np.asarray(state.sim.picker_q)[0, 0, [0, 2]])
        assert np.linalg.norm(ends[1] - ends[0]) == pytest.approx(2 * spacing40, rel=0.02), n


# ------------------------------------------------------------------------------------------
# Specs
# ------------------------------------------------------------------------------------------


def test_unknown_env_lists_valid_names():
    with pytest.raises(ValueError, match="valid names: .*cloth_fold.*straighten_rope"):
        dmfd_env.make("cloth_folds")


@pytest.mark.parametrize("dotted, value, msg", [
    ("pickers.radius", -0.05, "pickers.radius: must be > 0"),
    ("horizon", 0, "horizon: must be > 0"),
    ("rsi_prob_state", 1.5, r"rsi_prob_state: must be in \[0, 1\]"),
    ("object.resolution", 2, "object.resolution: must be in 4..256"),
    ("object.particles_min", 200, "object.particles_min: must be <= particles_max"),
    ("camera.position", [0.0, 1.0], "camera.position: expected 3 values"),
    ("pickers.count", "two", "pickers.count: expected an integer"),
])
def test_invalid_spec_fields_are_named(dotted, value, msg):
    with pytest.raises(SpecError, match=msg):
        spec.override(get_spec("cloth_fold"), {dotted: value})


def test_spec_file_errors(tmp_path):
    from dmfd_jax.tasks import OBJECT_TYPES

    good = get_spec("straighten_rope")
    text = (dmfd_env_dir() / "straighten_rope.toml").read_text()
    (tmp_path / "rope_bad.toml").write_text(text.replace("\nradius = 0.02\n", "\nradius = 0.02\nradiuss = 1\n"))
    with pytest.raises(SpecError, match=r"rope_bad.toml: pickers.radiuss: unknown field; valid fields of pickers"):
        spec.load(tmp_path / "rope_bad.toml", OBJECT_TYPES)
    (tmp_path / "rope_missing.toml").write_text(text.replace("count = 2\n", ""))
    with pytest.raises(SpecError, match="pickers.count: missing required field"):
        spec.load(tmp_path / "rope_missing.toml", OBJECT_TYPES)
    (tmp_path / "rope_task.toml").write_text(text.replace('task = "straighten_rope"', 'task = "rope"'))
    with pytest.raises(SpecError, match="task: unknown task implementation 'rope'; valid: cloth_fold"):
        spec.load(tmp_path / "rope_task.toml", OBJECT_TYPES)
    (tmp_path / "rope_copy.toml").write_text(text)  # adding a variant = adding a file
    copy = spec.load(tmp_path / "rope_copy.toml", OBJECT_TYPES)
    assert copy.name == "rope_copy" and copy.object == good.object


def dmfd_env_dir():
    from dmfd_jax.tasks import envs_dir

    return envs_dir()


def test_envs_found_from_a_checkout_or_an_installed_wheel(monkeypatch, tmp_path):
    import sys
    from pathlib import Path

    from dmfd_jax import tasks

    root = Path(__file__).resolve().parents[1]
    monkeypatch.delenv("DMFD_ENVS", raising=False)
    path = tasks.envs_search_path()
    assert path[0] == root / "envs" and tasks.envs_dir() == root / "envs"
    assert path[-1] == Path(sys.prefix) / "share" / "dmfd_jax" / "envs"  # pyproject's data-files
    # installed (not a checkout): the wheel's copy
    share = tmp_path / "share" / "dmfd_jax" / "envs"
    share.mkdir(parents=True)
    monkeypatch.setattr(sys, "prefix", str(tmp_path))
    installed = tmp_path / "lib" / "site-packages" / "dmfd_jax" / "tasks" / "__init__.py"
    monkeypatch.setattr(tasks, "__file__", str(installed))
    assert tasks.envs_search_path() == [share] and tasks.envs_dir() == share
    monkeypatch.setenv("DMFD_ENVS", str(tmp_path / "mine"))
    assert tasks.envs_dir() == tmp_path / "mine"


def test_spec_hash_tracks_dynamics_not_text():
    s = get_spec("cloth_fold")
    assert spec.spec_hash(s) == spec.spec_hash(spec.override(s, {"description": "other words"}))
    assert spec.spec_hash(s) != spec.spec_hash(spec.override(s, {"horizon": 100}))
    assert spec.spec_hash(s) != spec.spec_hash(spec.override(s, {"object.resolution": 16}))


# ------------------------------------------------------------------------------------------
# Banks
# ------------------------------------------------------------------------------------------


def test_cloth_fold_bank_follows_the_reference_distribution(cache):
    s = spec.override(get_spec("cloth_fold"), {"object.resolution": 8})
    task = make_task(s)
    b = bank.load_or_generate(task, 24, cache)
    q = np.asarray(b.sim.particle_q).reshape(24, 8, 8, 3)
    width = np.linalg.norm(q[:, :, -1] - q[:, :, 0], axis=-1).mean(1)   # along the columns
    height = np.linalg.norm(q[:, -1] - q[:, 0], axis=-1).mean(1)
    for side in (width, height):
        assert np.all(side >= 59 * 0.00625 - 2e-3) and np.all(side <= 118 * 0.00625 + 2e-3)
    assert side.std() > 0.03  # sizes vary
    angle = np.degrees(np.arctan2(q[:, 0, -1, 2] - q[:, 0, 0, 2], q[:, 0, -1, 0] - q[:, 0, 0, 0]))
    assert np.all(np.abs(angle) <= 45.5) and angle.max() - angle.min() > 20
    np.testing.assert_allclose(q[..., [0, 2]].mean(axis=(1, 2)), 0.0, atol=1e-5)  # centred
    np.testing.assert_allclose(q[..., 1], 0.005, atol=1e-3)                        # flat on the floor
    # pickers at (cx, 0.1, cz +- 0.1) around the column-0 edge's midpoint; bounds x +- 0.65, z +- 0.35
    c = 0.5 * (q[:, 0, 0] + q[:, -1, 0])
    pk = np.asarray(b.sim.picker_q)
    np.testing.assert_allclose(pk[:, 0], c * [1, 0, 1] + [0, 0.1, 0.1], atol=1e-5)
    np.testing.assert_allclose(np.asarray(b.model.picker_high) - c * [1, 0, 1], np.tile([0.65, 0.45, 0.35], (24, 1)),
                               atol=1e-5)
    # per-env rest lengths = spacings
    sx = np.asarray(b.model.rest)[:, 0]
    np.testing.assert_allclose(sx, width / 7, rtol=2e-3)


def test_bank_is_cached_and_regenerated_when_damaged(cache):
    task = make_task(spec.override(get_spec("cloth_fold_diag_pinned"), {"object.resolution": 8}))
    b1 = bank.load_or_generate(task, 3, cache)
    files = sorted(cache.glob("cloth_fold_diag_pinned-*-3.npz"))
    assert len(files) == 1 and files[0].with_suffix(".json").exists()
    b2 = bank.load_or_generate(task, 3, cache)
    np.testing.assert_array_equal(np.asarray(b1.sim.particle_q), np.asarray(b2.sim.particle_q))
    files[0].write_bytes(files[0].read_bytes()[:100])  # truncate
    with pytest.warns(UserWarning, match="regenerating"):
        b3 = bank.load_or_generate(task, 3, cache)
    np.testing.assert_array_equal(np.asarray(b1.sim.particle_q), np.asarray(b3.sim.particle_q))


def test_diagonal_bank_rests_on_the_table_and_pins_under_the_box(cache):
    for name, pinned in (("cloth_fold_diag_pinned", True), ("cloth_fold_diag", False)):
        task = make_task(spec.override(get_spec(name), {"object.resolution": 16}))
        b = bank.load_or_generate(task, 1, cache)
        q = np.asarray(b.sim.particle_q)[0]
        np.testing.assert_allclose(q[:, 1], 0.1 + 0.005, atol=1e-3)  # on the table, not at y = 0.1
        w = np.asarray(b.sim.inv_mass)[0]
        under = np.all(np.abs(q - [0.25, 0.12, -0.25]) <= np.asarray([0.1, 0.04, 0.1]) + 0.005, axis=-1)
        assert (w == 0).sum() == (under.sum() if pinned else 0) and (not pinned or under.sum() > 4)
        # 0.165, not the reference's 0.15: the picker starts clear of the cloth (issue 16)
        np.testing.assert_allclose(np.asarray(b.sim.picker_q)[0, 0], [-0.371875, 0.165, 0.0], atol=1e-4)
        np.testing.assert_allclose(np.asarray(b.model.picker_low)[0], [-1.021875, 0.05, -0.35], atol=1e-4)
        np.testing.assert_allclose(np.asarray(b.model.picker_high)[0], [0.278125, 0.45, 0.35], atol=1e-4)


def test_rope_bank_is_crumpled_and_centred(cache):
    task = make_task(get_spec("straighten_rope"))
    b = bank.load_or_generate(task, 8, cache)
    q = np.asarray(b.sim.particle_q)
    np.testing.assert_allclose(q[..., [0, 2]].mean(1), 0.0, atol=1e-5)
    assert np.all(q[..., 1] < 0.02)  # settled on the floor
    ph = 1 - np.abs(np.linalg.norm(q[:, 0] - q[:, -1], axis=-1) - 0.5) / 0.5
    assert ph.mean() < 0.9 and ph.std() > 0.02  # random pick-and-drops bend the rope
    pk = np.asarray(b.sim.picker_q)
    c = 0.5 * (q.min(1) + q.max(1))
    np.testing.assert_allclose(pk[:, 0], c * [1, 0, 1] + [0, 0.1, 0.04], atol=1e-5)
    np.testing.assert_allclose(pk[:, 1], c * [1, 0, 1] + [0, 0.1, -0.04], atol=1e-5)


# ------------------------------------------------------------------------------------------
# Experts (target: p_hat(H) >= paper - 0.02)
# ------------------------------------------------------------------------------------------


def _expert_p_hat(name, episodes, cache, seed=0, **kw):
    from dmfd_jax.data import demos

    e, params = dmfd_env.make(name, num_envs=episodes, cache_dir=cache, **kw)
    data = demos.generate(e, params, jax.random.key(seed), episodes)
    return data.final_normalized_performance


def test_rope_expert_reaches_target(cache):
    p = _expert_p_hat("straighten_rope", 8, cache, bank_size=16)
    assert p.mean() >= 0.829 - 0.02 and p.min() > 0.7


def test_rope_expert_is_markov_and_lets_go_of_a_wrong_particle(cache):
    e, params = dmfd_env.make("straighten_rope", num_envs=2, bank_size=4, cache_dir=cache)
    expert = e.expert
    state, _ = e.reset(jax.random.key(0), params)
    s = state.sim
    grasp_h = e.spec.pickers.radius + e.spec.object.contact_radius + 0.002
    # picker 0 on the grasp point of end 0 holding it, picker 1 holding a middle particle
    pk = s.picker_q.at[:, 0].set(s.particle_q[:, 0] + jnp.asarray([0.0, grasp_h, 0.0]))
    state = state.replace(sim=s.replace(picker_q=pk, held=jnp.asarray([[0, 20], [0, 20]], jnp.int32)))
    _, a = expert.act(jax.random.key(1), expert.init(state, params), state, params)
    _, b = expert.act(jax.random.key(2), expert.init(state, params), state, params)
    np.testing.assert_array_equal(a, b)  # a function of the state alone
    a = np.asarray(a).reshape(2, 2, 4)
    assert (a[:, 0, 3] == 1.0).all() and (a[:, 1, 3] == -1.0).all()


@pytest.mark.slow
def test_cloth_fold_expert_reaches_target(cache):
    p = _expert_p_hat("cloth_fold", 4, cache, bank_size=8)
    assert p.mean() >= 0.706 - 0.02


def test_cloth_fold_expert_holds_still_with_its_flags_up_before_the_fold_rises(cache):
    """CLOTH_FOLD_PLAN.grasp_steps: the flags rise on still pickers, which stay still that many steps and grasp
    there, and only then does the arc lift them (with one step, imitators lifted before their flags were up)."""
    from dmfd_jax.tasks import cloth_fold

    steps = cloth_fold.CLOTH_FOLD_PLAN.grasp_steps
    assert steps > 1
    e, params = dmfd_env.make("cloth_fold", num_envs=2, bank_size=2, cache_dir=cache)
    expert = e.expert
    state, _ = e.reset(jax.random.PRNGKey(0), params)
    es = expert.init(state, params)
    step = jax.jit(lambda k, s, a: e.step(k, s, a, params))
    acts, held = [], []
    for t in range(12):
        es, action = expert.act(jax.random.PRNGKey(t), es, state, params)
        state, _ = step(jax.random.PRNGKey(t), state, action)
        acts.append(np.asarray(action).reshape(2, 2, 4))
        held.append(np.asarray(state.sim.held))
    acts, held = np.stack(acts), np.stack(held)  # [T, E, P, 4], [T, E, P]
    for env in range(2):
        up = np.nonzero(acts[:, env, :, 3].min(-1) > 0)[0]
        assert len(up) > steps, "the expert never raised its flags"
        t0 = up[0]
        assert (acts[t0:t0 + steps, env, :, 3] > 0).all()
        np.testing.assert_array_equal(acts[t0:t0 + steps, env, :, :3], 0.0)  # still while grasping
        assert (held[t0, env] >= 0).all(), "the still flag-up step did not grasp"
        assert (acts[t0 + steps, env, :, 1] > 0).all()  # then the arc rises


@pytest.mark.slow
@pytest.mark.parametrize("name, target", [("cloth_fold_diag_pinned", 0.906), ("cloth_fold_diag", 0.927)])
def test_diagonal_expert_reaches_target(name, target, cache):
    p = _expert_p_hat(name, 1, cache)
    assert p.mean() >= target - 0.02


@pytest.mark.parametrize("name", ["cloth_fold_diag_pinned", "cloth_fold_diag"])
def test_diagonal_expert_grasps_on_a_pressing_descent_where_its_plan_presses(name, cache):
    """The pinned plan presses: its first flag-up action moves the picker down by the press (so an imitating
    policy a few millimetres too high still grasps on the way down); the unpinned plan does not (measured: it
    learned worse with it), and its flag rises with no descent. Either way that step grasps."""
    from dmfd_jax.tasks import cloth_fold_diag

    plan = cloth_fold_diag.PINNED_PLAN if name.endswith("pinned") else cloth_fold_diag.UNPINNED_PLAN
    assert (plan.press > 0) == name.endswith("pinned")
    e, params = dmfd_env.make(name, num_envs=1, cache_dir=cache)
    expert = e.expert
    state, _ = e.reset(jax.random.PRNGKey(0), params)
    es = expert.init(state, params)
    step = jax.jit(lambda k, s, a: e.step(k, s, a, params))
    reach = e.task.sim_config.steps_per_action * e.task.sim_config.picker_speed
    for t in range(20):
        es, action = expert.act(jax.random.PRNGKey(t), es, state, params)
        a = np.asarray(action).reshape(-1, 4)
        if a[0, 3] > 0:
            break
        state, _ = step(jax.random.PRNGKey(t), state, action)
    else:
        pytest.fail("the expert never raised the pick flag")
    y0 = float(state.sim.picker_q[0, 0, 1])
    state, _ = step(jax.random.PRNGKey(99), state, action)
    assert int(state.sim.held[0, 0]) >= 0, "the flag-up step did not grasp"
    dy = float(state.sim.picker_q[0, 0, 1]) - y0
    if plan.press:
        assert a[0, 1] < 0 and dy == pytest.approx(a[0, 1] * reach, abs=1e-4) and dy < -0.5 * plan.press
    else:
        assert abs(dy) < 2e-3


def test_unpinned_expert_raises_its_flag_anywhere_in_its_zone_and_folds_from_a_grasp_made_there(cache):
    """UNPINNED_PLAN.zone: the flag is up wherever the picker is within the zone of its grasp point before the
    fold (so DART-noised demos never label a state beside the first held ones flag down), a grasp made there
    starts the fold, and outside it (or with no zone) the approach keeps its flag down."""
    import dataclasses

    from dmfd_jax.tasks import cloth_fold, cloth_fold_diag

    plan = cloth_fold_diag.UNPINNED_PLAN
    assert plan.zone > plan.grasp_tol and cloth_fold_diag.PINNED_PLAN.zone == 0.0
    e, params = dmfd_env.make("cloth_fold_diag", num_envs=1, horizon=20, cache_dir=cache)
    state, _ = e.reset(jax.random.PRNGKey(0), params)
    g = cloth_fold_diag.grasp_particle(plan, e.task.nx, e.task.ny)
    point = state.sim.particle_q[:, g] + jnp.asarray(plan.approach)      # [E, 3]: the grasp point
    step = jax.jit(lambda k, s, a: e.step(k, s, a, params))

    def flag(p, dx):
        ex = e.task.expert(e, p)
        st = state.replace(sim=state.sim.replace(picker_q=(point + jnp.asarray([dx, 0.0, 0.0]))[:, None]))
        es, a = ex.act(jax.random.PRNGKey(0), ex.init(st, params), st, params)
        return ex, es, st, a, float(np.asarray(a).reshape(-1, 4)[0, 3])

    # 2 cm out at grasp height: outside the approach's 1 cm tolerance, inside the 3 cm zone
    ex, es, st, a, up = flag(plan, 0.02)
    assert up > 0 and int(es.phase[0]) == cloth_fold.APPROACH
    assert flag(dataclasses.replace(plan, zone=0.0), 0.02)[-1] < 0      # no zone: flag down there
    assert flag(plan, 1.2 * plan.zone)[-1] < 0                            # outside the zone: flag down
    st, _ = step(jax.random.PRNGKey(1), st, a)
    assert int(st.sim.held[0, 0]) >= 0, "the flag-up step in the zone did not grasp"
    es, a = ex.act(jax.random.PRNGKey(2), es, st, params)
    assert int(es.phase[0]) == cloth_fold.GRASP and np.asarray(a).reshape(-1, 4)[0, 3] > 0
    st, _ = step(jax.random.PRNGKey(3), st, a)
    es, a = ex.act(jax.random.PRNGKey(4), es, st, params)
    assert int(es.phase[0]) == cloth_fold.FOLD and np.asarray(a).reshape(-1, 4)[0, 3] > 0


def test_unpinned_expert_zone_leaves_the_clean_episode_as_it_was(cache):
    """The zone is smaller than the clean flight's last step to the grasp point: without noise the expert with
    the zone acts as the one without it, bit for bit, through the grasp and the arc's start."""
    import dataclasses

    from dmfd_jax.tasks import cloth_fold_diag

    e, params = dmfd_env.make("cloth_fold_diag", num_envs=1, horizon=12, cache_dir=cache)
    step = jax.jit(lambda k, s, a: e.step(k, s, a, params))

    def actions(plan):
        ex = e.task.expert(e, plan)
        state, _ = e.reset(jax.random.PRNGKey(0), params)
        es, out = ex.init(state, params), []
        for t in range(12):
            es, a = ex.act(jax.random.PRNGKey(t), es, state, params)
            state, _ = step(jax.random.PRNGKey(t), state, a)
            out.append(np.asarray(a))
        return np.stack(out), np.asarray(state.sim.held)

    (a, held), (b, held0) = actions(cloth_fold_diag.UNPINNED_PLAN), \
        actions(dataclasses.replace(cloth_fold_diag.UNPINNED_PLAN, zone=0.0))
    assert (held >= 0).all() and (a[:, 0, 3] > 0).any()  # it grasped within the 12 steps
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(held, held0)
