"""Turns what gpu_pass.sh brought back (pass.tgz unpacked into DIR, gpu.txt beside it) into one results file,
experiments/results/bench_pass_<device>.json: per variant and batch, the env-steps/s of bench_sim.py, whether its
GPU trajectories were bitwise the old tree's (trajectories.py), and Nsight Compute's figures of one solve pass at
B = 1,024 (or of the fused kernel's launch for its variants).

    python experiments/device/collect_pass.py DIR OLD_COMMIT "old new:VAR=1 ..." [--append]

The variants string is the one gpu_pass.sh ran (old first); each record keeps its settings and the full command.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results"
NCU = {"registers": r"Registers Per Thread\s+register/thread\s+([\d,.]+)",
       "achieved_occupancy_pct": r"Achieved Occupancy\s+%\s+([\d,.]+)",
       "theoretical_occupancy_pct": r"Theoretical Occupancy\s+%\s+([\d,.]+)",
       "issue_slots_busy_pct": r"Issue Slots Busy\s+%\s+([\d,.]+)",
       "executed_instructions": r"Executed Instructions\s+inst\s+([\d,.]+)",
       "threads": r"\bThreads\s+thread\s+([\d,.]+)",
       "sms": r"# SMs\s+SM\s+(\d+)",
       "sm_frequency_ghz": r"SM Frequency\s+Ghz\s+([\d.]+)"}


def ncu_figures(text: str) -> dict:
    out = {}
    for key, pat in NCU.items():
        m = re.search(pat, text)
        if m:
            v = float(m.group(1).replace(",", ""))
            out[key] = int(v) if v.is_integer() else v
    m = re.search(r"^\s+(\w+?)_[0-9a-f]{8}_cuda_kernel_forward", text, re.M)
    if m:
        out["kernel"] = m.group(1)
    # per thread (32 threads issue one warp instruction): for the solve pass, per particle and pass; the fused
    # kernels' threads run many particles and passes each, so theirs is not comparable and is left out
    per_pass = out.get("kernel") in ("solve_kernel", "solve_flat_kernel")  # the 1-D launch variant's kernel too
    if "executed_instructions" in out and "threads" in out and per_pass:
        out["instructions_per_thread"] = round(32 * out["executed_instructions"] / out["threads"], 1)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path)
    ap.add_argument("old_commit")
    ap.add_argument("variants")
    ap.add_argument("--append", action="store_true", help="add to the results file instead of replacing it")
    ap.add_argument("--out", type=Path, default=None, help="the results file (default: experiments/results/"
                                                           "bench_pass_<device>.json)")
    ap.add_argument("--ncu-from", nargs=2, action="append", default=[], metavar=("VARIANT", "FILE"),
                    help="Nsight Compute's output for VARIANT from another run of the same commit (gpu_ncu.sh), "
                         "where gpu_pass.sh did not profile it; the record names the file")
    args = ap.parse_args(argv)
    gpu = (args.dir / "gpu.txt").read_text().split(",")[0].strip()
    records = []
    for spec in args.variants.split():
        name, _, sets = spec.partition(":")
        bench = args.dir / f"pass_{name}.json"
        if not bench.exists():
            continue
        other = dict(args.ncu_from).get(name)
        ncu = Path(other) if other else args.dir / f"ncu_{name}.txt"
        bit = args.dir / f"bitwise_{name}.txt"
        same = None if name == "old" else "bitwise equal" in bit.read_text() if bit.exists() else None
        for r in json.loads(bench.read_text()):
            r.update(variant=name, settings=sets.replace(",", " ") or None, bitwise_vs_commit=args.old_commit,
                     bitwise_equal=same, command=(f"{sets.replace(',', ' ')} " if sets else "") + r["command"])
            if ncu.exists() and r["batch"] == 1024:
                r["ncu"] = ncu_figures(ncu.read_text())
                if other:
                    r["ncu"]["from"] = Path(other).name + " (an earlier run of the same commit on the same card)"
            records.append(r)
    if not records:  # a wrong folder must not replace a results file with nothing
        raise SystemExit(f"collect_pass: no pass_<variant>.json of {args.variants.split()} in {args.dir}")
    out = args.out or RESULTS / f"bench_pass_{gpu.replace(' ', '_')}.json"
    if args.append and out.exists():
        records = json.loads(out.read_text()) + records
    out.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {out} ({len(records)} records)")


if __name__ == "__main__":
    main()
