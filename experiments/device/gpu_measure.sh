#!/usr/bin/env bash
# Issue 13's GPU figures, in two parts that each fit one 10-minute device command.
#   bash experiments/device/gpu_measure.sh sim    # GPU tests, bench-sim (+ graph modes), bench-render
#   bash experiments/device/gpu_measure.sh train  # bench-train (probe agent + whole loop), demo generation
# Run after .devwarp/b/unpack.sh (see ../shared/device/README.md). COMMIT names the measured commit.
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_PLATFORMS=cuda
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
COMMIT=${COMMIT:-unknown}
if [[ -d .devwarp/py ]]; then
  for w in .devwarp/py/*.whl; do python3 -m zipfile -e "$w" /tmp/site >/dev/null; done
fi
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv,noheader | tee "$OUT/gpu.txt"
lim() { local t=$1; shift; timeout "$t" "$@"; echo "[rc=$? $*]" | cut -c1-160; }
part=${1:-sim}
if [[ $part == sim ]]; then
  # -rs lists skips: the gpu-marked tests must show as passed, not skipped
  lim 110 python3 -m pytest -q -o addopts= -rs -p no:cacheprovider tests/test_sim_parity.py tests/test_sim_api.py \
    tests/test_sim_physics.py tests/test_render.py > "$OUT/tests_gpu.txt" 2>&1; tail -n 8 "$OUT/tests_gpu.txt"
  lim 170 python3 experiments/bench_sim.py --out "$OUT/bench_sim.json" > "$OUT/bench_sim.txt" 2>&1; cat "$OUT/bench_sim.txt"
  for m in none jax warp warp_staged; do
    DMFD_WARP_GRAPH_MODE=$m lim 32 python3 experiments/bench_sim.py --tasks rope cloth --batches 1 1024 \
      --backends warp --repeats 3 --min-time 0.5 --out "$OUT/gm_$m.json" 2>&1 | grep -E "^(rope|cloth) "
  done
  python3 - "$OUT" <<'PY'
import json, sys, glob, os
out = sys.argv[1]; rows = []
for f in sorted(glob.glob(f"{out}/gm_*.json")):
    rows += json.load(open(f)); os.remove(f)
json.dump(rows, open(f"{out}/bench_sim_graph_modes.json", "w"), indent=1)
PY
  lim 130 python3 experiments/bench_render.py --out-dir "$OUT" > "$OUT/bench_render.txt" 2>&1; tail -n 20 "$OUT/bench_render.txt"
fi
if [[ $part == train ]]; then
  B="python3 experiments/bench_train.py --out-dir $OUT --tag gpu"
  lim 70 $B --num-seeds 1 --chunk-env-steps 20000 --chunks 3
  lim 80 $B --num-seeds 5 --chunk-env-steps 20000 --chunks 3
  lim 80 $B --num-seeds 5 --chunk-env-steps 20000 --chunks 3 --compute-dtype bfloat16
  lim 80 $B --obs-mode image --num-seeds 1 --chunk-env-steps 5000 --chunks 3 --encoder paper
  lim 80 $B --obs-mode image --num-seeds 1 --chunk-env-steps 5000 --chunks 3 --encoder code
  lim 70 $B --env cloth_fold_diag --num-seeds 1 --chunk-env-steps 2000 --chunks 3 --demo-episodes 100
  lim 80 $B --env cloth_fold_diag --obs-mode image --num-seeds 1 --chunk-env-steps 1000 --chunks 3 --demo-episodes 100
  lim 90 python3 experiments/bench_demos.py --env cloth_fold_diag --episodes 2048 --batch 1024 --commit "$COMMIT" \
    --out "$OUT/bench_demos.json"
fi
ls -la "$OUT"
