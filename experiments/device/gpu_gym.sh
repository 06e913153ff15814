#!/usr/bin/env bash
# Issue 17's GPU figures: tests/test_gym.py on the GPU (the torch DLPack test included: the machine has
# torch) and bench_gym.py. Run after .devwarp/b/unpack.sh (see ../shared/device/README.md); the pure-Python
# wheels of gymnasium and its dependencies travel in .devwarp/py. COMMIT names the measured commit.
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_PLATFORMS=cuda
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
for w in .devwarp/py/*.whl; do python3 -m zipfile -e "$w" /tmp/site >/dev/null; done
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
lim() { local t=$1; shift; timeout "$t" "$@"; echo "[rc=$? $*]" | cut -c1-160; }
lim 200 python3 -m pytest -q -o addopts= -rs -p no:cacheprovider tests/test_gym.py > "$OUT/tests_gym_gpu.txt" 2>&1
tail -n 8 "$OUT/tests_gym_gpu.txt"
lim 330 python3 experiments/bench_gym.py --batches 64 1024 4096 --cloth-batches 64 1024 --min-time 1 \
  --modes functional gym_vector gym_vector_jax gym_vector_torch --commit "${COMMIT:-unknown}" \
  --out "$OUT/bench_gym_gpu.json" 2>&1 | grep -v "^Warp" | tee "$OUT/bench_gym_gpu.txt"
ls -la "$OUT"
