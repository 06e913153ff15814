"""Host-side sinks for training metrics: a tqdm progress bar (rate, ETA), console lines, JSONL and
CSV files, TensorBoard events (when tensorboardX is installed) and a learning-curve PNG (when
matplotlib is installed). Nothing here touches device arrays: the trainer passes Python floats.

Files in ``run_dir``: ``train.jsonl`` / ``train.csv`` (one record per chunk), ``eval.jsonl`` /
``eval.csv`` (one record per evaluation), ``tb/`` (TensorBoard), ``learning_curve.png``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time

CONSOLE_KEYS = ("critic_loss", "actor_loss", "q", "demo_action_mse", "adv_weight_ess", "train_normalized_performance",
                "updates_per_s")


def _scalar_items(record: dict):
    for k, v in record.items():
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)) and math.isfinite(float(v)):
            yield k, float(v)


class Logger:
    """``start`` / ``log`` / ``advance`` / ``message`` / ``finish``; usable as a context manager."""

    def __init__(self, run_dir: str, *, progress: bool = True, tensorboard: bool = True, console: bool = True,
                 console_every_s: float = 30.0):
        self.run_dir = run_dir
        os.makedirs(run_dir, exist_ok=True)
        self.progress = progress
        self.console = console
        self.console_every_s = console_every_s
        self._bar = None
        self._csv: dict[str, tuple] = {}
        self._last_console = 0.0
        self._tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(os.path.join(run_dir, "tb"))
            except ImportError:
                self._tb = None

    # ----------------------------------------------------------------------------------------
    def start(self, total: int, initial: int = 0) -> None:
        if self.progress:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=initial, unit="step", unit_scale=True, dynamic_ncols=True,
                             desc="train", file=sys.stderr)

    def message(self, text: str) -> None:
        if self._bar is not None:
            self._bar.write(text)
        elif self.console:
            print(text, flush=True)

    def log(self, step: int, record: dict, kind: str = "train") -> None:
        rec = {"env_steps": int(step), "time": time.time(), **{k: v for k, v in record.items() if k != "env_steps"}}
        with open(os.path.join(self.run_dir, f"{kind}.jsonl"), "a") as f:
            f.write(json.dumps(rec) + "\n")
        self._write_csv(kind, rec)
        if self._tb is not None:
            for k, v in _scalar_items(rec):
                if k not in ("env_steps", "time"):
                    self._tb.add_scalar(f"{kind}/{k}", v, int(step))
        if kind == "eval":
            self.message(f"[eval @ {step}] p_hat mean {rec.get('eval_mean', float('nan')):.3f} "
                         f"median {rec.get('eval_median', float('nan')):.3f} "
                         f"(q25 {rec.get('eval_q25', float('nan')):.3f}, q75 {rec.get('eval_q75', float('nan')):.3f})")
        elif self.console and time.time() - self._last_console > self.console_every_s:
            self._last_console = time.time()
            parts = [f"{k} {rec[k]:.4g}" for k in CONSOLE_KEYS if k in rec]
            self.message(f"[train @ {step}] " + ", ".join(parts))

    def _write_csv(self, kind: str, rec: dict) -> None:
        path = os.path.join(self.run_dir, f"{kind}.csv")
        if kind not in self._csv:
            if os.path.exists(path) and os.path.getsize(path) > 0:  # resumed run: keep the header
                with open(path) as f:
                    fields = tuple(next(csv.reader(f)))
            else:
                fields = tuple(k for k, _ in _scalar_items(rec))
                with open(path, "w", newline="") as f:
                    csv.writer(f).writerow(fields)
            self._csv[kind] = fields
        fields = self._csv[kind]
        with open(path, "a", newline="") as f:
            csv.writer(f).writerow([rec.get(k, "") for k in fields])

    def advance(self, n: int, record: dict | None = None) -> None:
        if self._bar is None:
            return
        if record:
            post = {k: f"{record[k]:.3g}" for k in ("critic_loss", "train_normalized_performance", "updates_per_s")
                    if k in record}
            self._bar.set_postfix(post, refresh=False)
        self._bar.update(n)

    def finish(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._tb is not None:
            self._tb.flush()
        plot_learning_curve(self.run_dir)
        plot_diagnostics(self.run_dir)

    def close(self) -> None:
        self.finish()
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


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
