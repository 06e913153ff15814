#!/usr/bin/env bash
# On the GPU machine (after .devwarp/b/unpack.sh): the self-collision grid's block kernels (SimConfig.grid_block)
# checked (the gpu-marked parity tests) and timed beside the one-thread loops, Warp and the twin in one process.
#   COMMIT=<sha> bash experiments/device/gpu_grid.sh        -> $OUT/tests_gpu.txt, $OUT/bench_sim_gpu.json
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export DMFD_COMMIT=${COMMIT:-unknown}
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
timeout "${TEST_LIMIT:-150}" python3 -m pytest -q -p no:cacheprovider -m gpu tests/test_sim_parity.py 2>&1 \
  | tail -n 15 | tee "$OUT/tests_gpu.txt"
timeout "${BENCH_LIMIT:-400}" python3 experiments/bench_sim.py --tasks cloth cloth_reference rope --grid-blocks 0 256 \
  --out "$OUT/bench_sim_gpu.json" 2>&1 | tee "$OUT/bench_sim.txt"
