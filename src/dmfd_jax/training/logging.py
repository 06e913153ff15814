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
        from ..sweeps.plots import plot_diagnostics, plot_learning_curve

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
