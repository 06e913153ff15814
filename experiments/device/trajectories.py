"""Warp trajectories of the simulator's configurations, saved to one npz, to compare two trees (or two
settings) bit for bit: experiments/device/gpu_pass.sh runs it on a GPU for the commit before a change
and after it. From a tree's root:

    PYTHONPATH=src python experiments/device/trajectories.py OUT.npz
    python experiments/device/trajectories.py --compare A.npz B.npz   # exit 1 unless bitwise equal

The scenes: the tests' folded cloth (self-collision contacts) under the PBD per-pass, fused and
shared-memory kernels and both XPBD sweeps; the benchmark's dragged cloth (a grasp: held particles)
under PBD and XPBD; the benchmark's rope held at both ends.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path.cwd()


def trajectories() -> dict[str, np.ndarray]:
    import jax.numpy as jnp

    sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "experiments")]
    import bench_sim
    import scenes

    from dmfd_jax import sim

    out = {}
    model, state = scenes.folded_cloth(num_envs=3)
    acts = jnp.asarray(scenes.actions(6, 3, 1, (0.2, 0.5, 0.1, 1.0)))
    base = dataclasses.replace(scenes.TEST_CLOTH, steps_per_action=3)
    runs = {"folded_pbd": base, "folded_fused": dataclasses.replace(base, substep_block=64),
            "folded_shared": dataclasses.replace(base, substep_block=64, substep_shared=True),
            "folded_xpbd": dataclasses.replace(base, solver="xpbd"),
            "folded_xpbd_gs": dataclasses.replace(base, solver="xpbd", xpbd_sweep="gauss_seidel")}
    scenes_ = {name: (model, state, acts, cfg) for name, cfg in runs.items()}
    for name, (m, s, a, cfg) in {"drag": bench_sim.cloth_scene(2, 12), "rope": bench_sim.rope_scene(2)}.items():
        a = jnp.broadcast_to(a, (5, *a.shape))
        if name == "drag":
            cfg = dataclasses.replace(cfg, steps_per_action=3)
            scenes_["drag_xpbd"] = (m, s, a, dataclasses.replace(cfg, solver="xpbd"))
        scenes_[name] = (m, s, a, cfg)
    for name, (m, s, a, cfg) in scenes_.items():
        final, traj = sim.rollout(m, s, a, cfg, "warp")
        out[name] = np.asarray(traj)
        out[name + "_qd"] = np.asarray(final.particle_qd)
        out[name + "_held"] = np.asarray(final.held)
    return out


def compare(a: Path, b: Path) -> bool:
    x, y = np.load(a), np.load(b)
    same = sorted(x.files) == sorted(y.files)
    for k in sorted(set(x.files) & set(y.files)):
        if not np.array_equal(x[k], y[k]):
            same = False
            print(f"{k}: max |diff| {float(np.max(np.abs(x[k].astype(np.float64) - y[k]))):.3e}")
    print(f"{a.name} vs {b.name}: {'bitwise equal' if same else 'DIFFERENT'} ({len(x.files)} arrays)")
    return same


if __name__ == "__main__":
    if len(sys.argv) not in (2, 4) or (len(sys.argv) == 4) != (sys.argv[1] == "--compare"):
        sys.exit(__doc__)
    if sys.argv[1] == "--compare":
        sys.exit(0 if compare(Path(sys.argv[2]), Path(sys.argv[3])) else 1)
    out = trajectories()
    held = {k: v.ravel().tolist() for k, v in out.items() if k.endswith("_held")}
    np.savez(sys.argv[1], **out)
    print("wrote", sys.argv[1], "held:", held)
