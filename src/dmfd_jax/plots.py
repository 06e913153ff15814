"""Learning curves of a sweep as the paper's Fig. 3 draws them: p_hat(H) vs env steps, one line
per method (the mean over seeds) with one standard deviation over seeds shaded, and the paper's
expert as a solid black line where Table I has it. PNG through matplotlib's Agg backend.

A seed's point on the curve is its mean p_hat over that evaluation's episodes; mean and std are
then taken over the seeds (with one seed the band is empty).
"""

from __future__ import annotations

import os

import numpy as np

from .table import method_label, paper_stats, setting_label


def curves(results: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """method -> (env_steps [T], seed means [T, S]) from sweep results (methods that were trained
    once under several names appear once per name)."""
    out = {}
    for name, m in results["methods"].items():
        pts = sorted(m["curve"], key=lambda p: p["env_steps"])
        if not pts:
            continue
        steps = np.asarray([p["env_steps"] for p in pts], dtype=np.int64)
        seed_means = np.asarray([[np.mean(ep) for ep in p["phat"]] for p in pts], dtype=np.float64)
        out[name] = (steps, seed_means)
    return out


def curve_band(seed_means: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) over seeds of [T, S] seed means (std: population, as numpy's default)."""
    return seed_means.mean(axis=1), seed_means.std(axis=1)


def plot_learning_curves(results: dict, path: str, title: str | None = None, expert: bool = True) -> str:
    """Write the PNG to ``path`` and return it. ``expert``: draw the paper's expert mean (Table I)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env, obs = results["env"], results["obs_mode"]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, (steps, seed_means) in curves(results).items():
        mean, std = curve_band(seed_means)
        (line,) = ax.plot(steps, mean, marker="o" if len(steps) < 3 else None, label=method_label(name, obs))
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2, linewidth=0)
    ref = paper_stats(env, obs, "expert") if expert else None
    if ref is not None:
        ax.axhline(ref["mean"], color="black", linewidth=1.5, label="expert (paper, Table I)")
    ax.set_xlabel("env steps")
    ax.set_ylabel(r"normalized performance $\hat{p}(H)$")
    n = results.get("num_seeds")
    ax.set_title(title or f"{setting_label(env, obs)}" + (f" ({n} seeds, mean ± 1 std)" if n else ""))
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
