"""Which TrainConfig.sim_kernel a GPU learning run should use, from what gpu_sim.sh shared just measured on the
same machine: 'shared' only where its gpu parity tests passed and the shared-memory kernel (256 threads, the
kernel sim.defaults.with_kernel runs) beat the per-pass launches at B = 1 by ``--margin``; otherwise 'passes'.
Prints the choice on stdout (for ``--sim-kernel $(...)``) and the reason on stderr.
    python experiments/device/pick_kernel.py /tmp/simout/bench_shared_gpu.json /tmp/simout/tests_gpu.txt
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def pick(rows: list[dict], tests: str, margin: float) -> tuple[str, str]:
    if " passed" not in tests or "failed" in tests or "error" in tests.lower():
        return "passes", "the gpu parity tests did not all pass"
    speed = {(r["substep_block"], r["substep_shared"]): r["env_steps_per_s"] for r in rows
             if r.get("task") == "cloth" and r.get("backend") == "warp" and r.get("batch") == 1}
    passes, shared = speed.get((0, False)), speed.get((256, True))
    if passes is None or shared is None:
        return "passes", f"no B = 1 timing of both kernels (per-pass {passes}, shared {shared})"
    if shared < margin * passes:
        return "passes", f"shared {shared:.1f} < {margin} x per-pass {passes:.1f} env-steps/s at B = 1"
    return "shared", f"shared {shared:.1f} >= {margin} x per-pass {passes:.1f} env-steps/s at B = 1"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bench", help="bench_sim.py's JSON (a missing or broken file picks 'passes')")
    ap.add_argument("tests", help="the gpu parity tests' pytest summary")
    ap.add_argument("--margin", type=float, default=1.2)
    a = ap.parse_args(argv)
    try:
        rows = json.loads(Path(a.bench).read_text())
        tests = Path(a.tests).read_text()
    except (OSError, ValueError) as err:
        choice, why = "passes", f"no bench or test record ({err})"
    else:
        choice, why = pick(rows, tests, a.margin)
    print(f"pick_kernel: {choice}: {why}", file=sys.stderr)
    print(choice)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
