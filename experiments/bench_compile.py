"""First-load compile time of the Warp kernel modules, with and without Warp's adjoint code.

A fresh machine (a new clone's first `make train`, every GPU session's first call) compiles every Warp
module it launches before the first step: for the CPU with Warp's LLVM, for a GPU with NVRTC. The
kernels are never differentiated through Warp, so their modules set ``enable_backward`` False; this
script times both settings, each in its own process with an empty kernel cache, for the CPU and (ahead
of time, no GPU needed) for sm_90, the H100 / H200:

    python experiments/bench_compile.py            # writes experiments/results/bench_compile_cpu.json

Records: {module, enable_backward, cpu_s, sm90_s, host_cpus, commit, command}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from dmfd_jax.provenance import command, commit

MODULES = ["dmfd_jax.sim.kernels", "dmfd_jax.render.kernels", "shared:1600:256"]

_CHILD = r"""
import json, sys, tempfile, time
import warp as wp
wp.config.kernel_cache_dir = tempfile.mkdtemp()
wp.config.quiet = True
wp.init()
name, backward = sys.argv[1], sys.argv[2] == "1"
if name.startswith("shared:"):
    from dmfd_jax.sim import kernels
    kernel = kernels.substeps_shared_kernel(*map(int, name.split(":")[1:]))
    kernel.options["enable_backward"] = backward  # the kernel's own flag wins over its module's
    module = kernel.module
else:
    import importlib
    module = importlib.import_module(name)
    wp.set_module_options({"enable_backward": backward}, module)
t = time.perf_counter(); wp.load_module(module, device="cpu"); cpu = time.perf_counter() - t
t = time.perf_counter()
wp.compile_aot_module(module, arch=90, module_dir=tempfile.mkdtemp())
gpu = time.perf_counter() - t
print(json.dumps({"cpu_s": round(cpu, 2), "sm90_s": round(gpu, 2)}))
"""


def time_module(name: str, backward: bool) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, name, "1" if backward else "0"], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modules", nargs="+", default=MODULES,
                    help="python modules of Warp kernels, or shared:N:B (kernels.substeps_shared_kernel(N, B))")
    ap.add_argument("--out", type=str, default=str(Path(__file__).parent / "results" / "bench_compile_cpu.json"))
    args = ap.parse_args(argv)
    records = []
    print(f"{'module':28s} {'backward':>8s} {'cpu s':>8s} {'sm90 s':>8s}", flush=True)
    for name in args.modules:
        for backward in (False, True):
            t = time_module(name, backward)
            records.append({"module": name, "enable_backward": backward, **t, "host_cpus": os.cpu_count(),
                            "commit": commit(), "command": command(argv)})
            print(f"{name:28s} {backward!s:>8s} {t['cpu_s']:8.1f} {t['sm90_s']:8.1f}", flush=True)
            Path(args.out).write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
