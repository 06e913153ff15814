"""Console commands (``[project.scripts]`` in pyproject.toml): the Makefile's targets without make.

    dmfd-train   --env straighten_rope --algo dmfd ...   = make train    (experiments/train.py)
    dmfd-eval    --run-dir runs/...                      = make eval     (experiments/eval.py)
    dmfd-experts --env cloth_fold --episodes 100         = make experts  (experiments/experts.py)
    dmfd-bench   {sim,render,train,scaling,demos,gym} [args]  = make bench-<what> (experiments/bench_<what>.py)

Each command runs the repository's script as ``python experiments/<script>.py ARGS`` would (its
``__main__`` block, with the same arguments and exit status), so there is one implementation of
each and ``--help`` prints the script's own documentation. The scripts, like the task specs in
``envs/``, live in the repository checkout beside ``src/``: install with ``pip install -e .`` from
the checkout (what ``make setup`` does).
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

BENCHES = ("sim", "render", "train", "scaling", "demos", "gym")


def experiments_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "experiments"


def run_script(name: str, argv: list[str] | None = None, prog: str | None = None) -> None:
    """Run ``experiments/<name>.py`` as ``__main__`` with ``argv`` (default: the command line's)."""
    path = experiments_dir() / f"{name}.py"
    if not path.is_file():
        raise SystemExit(f"error: {path} not found: the dmfd-* commands run the repository's experiments/ "
                         "scripts; install the package from its checkout with pip install -e .")
    argv = sys.argv[1:] if argv is None else list(argv)
    saved = sys.argv
    sys.argv = [prog or str(path), *argv]
    try:
        runpy.run_path(str(path), run_name="__main__")
    finally:
        sys.argv = saved


def train(argv: list[str] | None = None) -> None:
    """``dmfd-train``: train DMfD or a baseline (``experiments/train.py``)."""
    run_script("train", argv, "dmfd-train")


def evaluate(argv: list[str] | None = None) -> None:
    """``dmfd-eval``: evaluate a run's checkpoint, the paper's protocol (``experiments/eval.py``)."""
    run_script("eval", argv, "dmfd-eval")


def experts(argv: list[str] | None = None) -> None:
    """``dmfd-experts``: expert datasets and expert evaluation (``experiments/experts.py``)."""
    run_script("experts", argv, "dmfd-experts")


def bench(argv: list[str] | None = None) -> None:
    """``dmfd-bench WHAT [args]``: one of the benchmarks (``experiments/bench_<WHAT>.py``)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: dmfd-bench {{{','.join(BENCHES)}}} [args]   (dmfd-bench WHAT --help for each)")
        raise SystemExit(0 if argv else 2)
    what, rest = argv[0], argv[1:]
    if what not in BENCHES:
        raise SystemExit(f"error: dmfd-bench: unknown benchmark {what!r}; choose one of {', '.join(BENCHES)}")
    run_script(f"bench_{what}", rest, f"dmfd-bench {what}")
