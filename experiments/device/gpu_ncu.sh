#!/usr/bin/env bash
# Why a cloth solver pass is slow, in one device command after .devwarp/b/unpack.sh (issue 15):
#   COMMIT=<sha> bash experiments/device/gpu_ncu.sh
# 1. the GPU-marked fast-math test (its drift from the twin);
# 2. registers, stack and spills of every Warp kernel built by a short cloth benchmark (cuobjdump on Warp's cache);
# 3. Nsight Compute on two solve passes at B = 1,024 and at B = 1 (occupancy, warp stalls, issue rate,
#    instructions executed), after the first env steps so the kernels are warm.
set -uo pipefail
source "$(dirname "$0")/common.sh"
JAX_PLATFORMS=cuda,cpu lim 200 python3 -m pytest -q -o addopts= -p no:cacheprovider -m gpu tests/test_sim_parity.py \
  -k fast_math 2>&1 | tail -n 3
BENCH=(experiments/bench_sim.py --tasks cloth --backends warp --grid-blocks 256 --min-time 0.2 --repeats 1)
lim 120 python3 "${BENCH[@]}" --batches 1 --out /tmp/warm.json 2>&1 | tail -n 2
cache=$(python3 -c "import warp as wp; wp.init(); print(wp.config.kernel_cache_dir)" 2>/dev/null | tail -n 1)
for f in $(find "$cache" -name '*.cubin' 2>/dev/null); do
  echo "== $f"; cuobjdump --dump-resource-usage "$f" 2>&1 | grep -B1 -E 'REG:' | grep -E 'Function|REG' | sed 's/^ *//'
done > "$OUT/resources.txt"
grep -A1 -E 'solve_kernel|substeps|finalize_kernel|predict_kernel|grid_candidates' "$OUT/resources.txt" | head -n 40
NCU=(ncu --clock-control none -k regex:solve_kernel -c 2 --section SpeedOfLight --section Occupancy
     --section LaunchStats --section WarpStateStats --section SchedulerStats --section InstructionStats
     --section MemoryWorkloadAnalysis --section ComputeWorkloadAnalysis)
for b in 1024 1; do
  lim 200 "${NCU[@]}" --launch-skip 700 python3 "${BENCH[@]}" --batches $b --out /tmp/ncu$b.json \
    > "$OUT/ncu_b$b.txt" 2>&1
  grep -E 'Registers Per|Achieved Occupancy|Theoretical Occupancy|Block Limit|Executed Ipc A|Issue Slots Busy|No Eligible|Warp Cycles Per Issued|Executed Instructions  |Duration|Compute \(SM\) Thr|Memory Thr|L1/TEX Hit|L2 Hit|Stall' \
    "$OUT/ncu_b$b.txt" | head -n 40
done
