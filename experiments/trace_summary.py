"""What a ``jax.profiler.trace`` spent its time on, as numbers a benchmark record can keep.

    python experiments/trace_summary.py /tmp/prof     # the folder given to jax.profiler.trace

Reads the Perfetto JSON that ``jax.profiler.trace(..., create_perfetto_trace=True)`` writes and returns, per
device process (a GPU's ``/device:GPU:0``): how many events (kernels, copies) ran, the sum of their durations,
the time at least one of them was running (``busy_s``, overlaps counted once) over the span from the first
start to the last end, and the names that took the most time. ``busy_s`` well under ``span_s`` says the device
sat idle between kernels: the program is bound by the host issuing them (launch-bound), not by the kernels.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import sys


def load_events(trace_dir: str) -> list[dict]:
    """The trace's events: the newest ``perfetto_trace.json.gz`` under ``trace_dir``."""
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True),
                   key=os.path.getmtime)
    if not paths:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {trace_dir} (was the trace made with "
                                f"create_perfetto_trace=True?)")
    with gzip.open(paths[-1], "rt") as f:
        data = json.load(f)
    return data["traceEvents"] if isinstance(data, dict) else data


def busy_time(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of [start, end) intervals (overlapping events counted once)."""
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if e <= end:
            continue
        total += e - max(s, end)
        end = e
    return total


def summarize(events: list[dict], top: int = 12, device_match: str = "/device:") -> dict:
    """Per process whose name contains ``device_match``: event count, summed and busy seconds, span and the
    ``top`` names by summed time (the trace's times are microseconds; the summary's are seconds)."""
    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    spans = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and device_match in names.get(e.get("pid"), "") and "dur" in e:
            spans[e["pid"]].append(e)
    out = {}
    for pid, evs in spans.items():
        iv = [(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in evs]
        by_name = collections.Counter()
        count = collections.Counter()
        for e in evs:
            by_name[e["name"]] += float(e["dur"])
            count[e["name"]] += 1
        span = max(b for _, b in iv) - min(a for a, _ in iv)
        busy = busy_time(iv)
        out[names[pid]] = {
            "events": len(evs), "sum_s": sum(b - a for a, b in iv) / 1e6, "busy_s": busy / 1e6,
            "span_s": span / 1e6, "busy_fraction": busy / span if span > 0 else float("nan"),
            "top": [{"name": n[:120], "s": t / 1e6, "count": count[n]} for n, t in by_name.most_common(top)]}
    return out


def traced(fn, trace_dir: str, top: int = 12):
    """``fn()`` under ``jax.profiler.trace(trace_dir)``, then its summary (:func:`summarize`) and the trace
    folder deleted (a trace runs to tens of megabytes). ``fn`` must block until its device work is done.
    Returns ``(fn's result, wall seconds of the traced call, per-device summary)``."""
    import shutil
    import time

    import jax

    t = time.perf_counter()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        out = fn()
    wall = time.perf_counter() - t
    devices = summarize(load_events(trace_dir), top=top)
    shutil.rmtree(trace_dir, ignore_errors=True)
    return out, wall, devices


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    print(json.dumps(summarize(load_events(argv[0])), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
