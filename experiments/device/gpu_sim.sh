#!/usr/bin/env bash
# On the GPU machine (device tool), after .devwarp/b/unpack.sh: the simulator's GPU tests and
# benchmarks. Usage: bash experiments/device/gpu_sim.sh [tests|bench|study|render|all]
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
what=${1:-all}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
if [[ $what == tests || $what == all ]]; then
  python3 -m pytest -q -p no:cacheprovider tests/test_sim_parity.py tests/test_sim_api.py tests/test_sim_physics.py \
    tests/test_render.py 2>&1 | tail -n 25 | tee "$OUT/tests_gpu.txt"
fi
if [[ $what == bench || $what == all ]]; then
  python3 experiments/bench_sim.py ${BENCH_ARGS:-} --out "$OUT/bench_sim_gpu.json" 2>&1 | tee "$OUT/bench_sim.txt"
fi
if [[ $what == study || $what == all ]]; then
  python3 experiments/resolution_study.py --out "$OUT/resolution_study_gpu.json" 2>&1 | tee "$OUT/study.txt"
fi
if [[ $what == render || $what == all ]]; then
  python3 experiments/bench_render.py ${RENDER_ARGS:-} --out-dir "$OUT" 2>&1 | tee "$OUT/bench_render.txt"
fi
