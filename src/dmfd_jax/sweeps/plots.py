"""Every figure of the package: a training run's learning curve and diagnostics (from the run folder's
eval.jsonl / train.jsonl that :class:`dmfd_jax.training.logging.Logger` writes), and a sweep's learning curves.

Learning curves of a sweep as the paper's Fig. 3 draws them: p_hat(H) vs env steps, one line
per method (the mean over seeds) with one standard deviation over seeds shaded, and the paper's
expert as a solid black line where Table I has it. PNG through matplotlib's Agg backend.

A seed's point on the curve is its mean p_hat over that evaluation's episodes; mean and std are
then taken over the seeds (with one seed the band is empty).
"""

from __future__ import annotations

import json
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
    plt = _pyplot()
    if plt is None:
        raise ImportError("plot_learning_curves needs matplotlib")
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
    setting = setting_label(env, obs, results.get("env_overrides", ()))  # results before the field: none
    ax.set_title(title or setting + (f" ({n} seeds, mean ± 1 std)" if n else ""))
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------------
# One training run (its run folder)
def read_jsonl(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _pyplot():
    """matplotlib.pyplot on the file-only Agg backend, or None when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _by_step(recs: list[dict]) -> tuple[dict, list]:
    """Records by env step (a resumed run may re-log a step: the last record of each step wins), and the steps."""
    by_step = {r["env_steps"]: r for r in recs}
    return by_step, sorted(by_step)


def plot_learning_curve(run_dir: str, out: str | None = None, title: str | None = None) -> str | None:
    """Eval p_hat (mean over seeds, min-max band of the seed means) vs env steps, as a PNG.
    Returns the path, or None when matplotlib is missing or there are no eval records."""
    recs = read_jsonl(os.path.join(run_dir, "eval.jsonl"))
    if not recs:
        return None
    plt = _pyplot()
    if plt is None:
        return None
    by_step, steps = _by_step(recs)
    mean = [by_step[s]["eval_mean"] for s in steps]
    lo = [min(by_step[s].get("eval_seed_means", [by_step[s]["eval_mean"]])) for s in steps]
    hi = [max(by_step[s].get("eval_seed_means", [by_step[s]["eval_mean"]])) for s in steps]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, mean, label="mean over seeds")
    ax.fill_between(steps, lo, hi, alpha=0.25, label="seed range")
    ax.set_xlabel("env steps")
    ax.set_ylabel("normalized performance p_hat(H)")
    ax.set_title(title or os.path.basename(os.path.normpath(run_dir)))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    out = out or os.path.join(run_dir, "learning_curve.png")
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# (key, title): what the diagnostics figure shows when the run logged it (BC has no critic terms)
DIAGNOSTIC_PANELS = (
    (("demo_q", "demo_mc_return"), "Q(s, a_demo) vs its discounted return"),
    (("critic_loss_rel",), "critic loss / var(target)"),
    (("adv_weight_ess", "adv_weight_max"), "advantage weights: ESS / B, max"),
    (("demo_log_prob",), "log pi(a_demo | s)"),
    (("demo_action_mse",), "policy action error to demo actions (MSE)"),
    (("policy_entropy",), "policy entropy"),
    (("batch_demo_fraction", "demo_fraction", "rsi_fraction"), "demo share: batch, buffer; RSI starts"),
    (("train_normalized_performance",), "training episodes' p_hat(H)"),
)


def plot_diagnostics(run_dir: str, out: str | None = None) -> str | None:
    """The training diagnostics of train.jsonl against env steps (the panels of ``DIAGNOSTIC_PANELS`` the
    run logged), as diagnostics.png beside the learning curve. None without matplotlib or records."""
    recs = read_jsonl(os.path.join(run_dir, "train.jsonl"))
    panels = [(keys, title) for keys, title in DIAGNOSTIC_PANELS if any(k in r for r in recs for k in keys)]
    if not recs or not panels:
        return None
    plt = _pyplot()
    if plt is None:
        return None
    by_step, steps = _by_step(recs)
    cols = 2
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(10, 2.6 * rows), squeeze=False)
    for ax, (keys, title) in zip(axes.ravel(), panels, strict=False):
        for k in keys:
            pts = [(s, by_step[s][k]) for s in steps if k in by_step[s]]
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=".", label=k)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("env steps")
    fig.tight_layout()
    out = out or os.path.join(run_dir, "diagnostics.png")
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
