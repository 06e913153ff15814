#!/usr/bin/env bash
# On the GPU machine (device tool), after .devwarp/b/unpack.sh: the GPU tests and benchmarks.
# Usage: bash experiments/device/gpu_sim.sh [tests|grid|shared|bench|study|render|train_state|train_image|train|all]...
# (grid: the self-collision grid's block kernels and the fused substep kernel, SimConfig.grid_block and
# SimConfig.substep_block, checked by the gpu-marked parity tests and
# timed beside the one-thread loops, Warp and the twin in one process; COMMIT=<sha> stamps the records)
# Pure-Python wheels the machine lacks (tyro, tensorboardX), carried in .devwarp/py, are unpacked into /tmp/site.
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export DMFD_COMMIT=${COMMIT:-unknown}  # the machine's tree has no .git or a stale one (provenance.commit)
export JAX_PLATFORMS=${JAX_PLATFORMS:-cuda,cpu}  # tests/conftest.py defaults to the CPU: the gpu tests would skip
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
if [[ -d .devwarp/py ]]; then
  for w in .devwarp/py/*.whl; do python3 -m zipfile -e "$w" /tmp/site >/dev/null; done
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
# every section under its own limit (seconds), so one slow part cannot eat a 10-minute command. The pytest calls
# clear the project's addopts ("-q"): a second -q hides the "N passed" line that pick_kernel.py reads
T=${SECTION_LIMIT:-240}
python3() { timeout "$T" /usr/bin/env python3 "$@"; }
for what in "${@:-all}"; do
  if [[ $what == tests || $what == all ]]; then
    python3 -m pytest -q -o addopts= -p no:cacheprovider tests/test_sim_parity.py tests/test_sim_api.py tests/test_sim_physics.py \
      tests/test_render.py 2>&1 | tail -n 25 | tee "$OUT/tests_gpu.txt"
  fi
  if [[ $what == grid ]]; then
    python3 -m pytest -q -o addopts= -p no:cacheprovider -m gpu tests/test_sim_parity.py 2>&1 | tail -n 15 | tee "$OUT/tests_gpu.txt"
    python3 experiments/bench_sim.py --tasks cloth cloth_reference rope --grid-blocks 0 256 --substep-blocks 0 256 \
      --out "$OUT/bench_sim_gpu.json" 2>&1 | tee "$OUT/bench_sim.txt"
  fi
  if [[ $what == shared ]]; then  # the fused kernel, positions in global or shared memory (SimConfig.substep_shared)
    python3 -m pytest -q -o addopts= -p no:cacheprovider -m gpu tests/test_sim_parity.py -k fused 2>&1 | tail -n 5 | tee "$OUT/tests_gpu.txt"
    # Warp alone first (its B = 1 rows decide the kernel below, written after each record), then the twin
    # beside it at B = 1024 in a second process
    python3 experiments/bench_sim.py --tasks cloth --backends warp --batches 1 64 1024 4096 --grid-blocks 256 \
      --substep-blocks 0 256 256:shared 1024:shared --out "$OUT/bench_shared_gpu.json" 2>&1 | tee "$OUT/bench_shared.txt"
    python3 experiments/bench_sim.py --tasks cloth --backends warp jax --batches 1024 --grid-blocks 256 \
      --substep-blocks 0 256:shared --out "$OUT/bench_shared_twin_gpu.json" 2>&1 | tee "$OUT/bench_shared_twin.txt"
    # the kernel a learning run on this machine should take: --sim-kernel "$(cat $OUT/kernel.txt)"
    /usr/bin/env python3 experiments/device/pick_kernel.py "$OUT/bench_shared_gpu.json" "$OUT/tests_gpu.txt" \
      > "$OUT/kernel.txt"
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
  # the trainer's speed on the probe env (agent cost) at the paper's sizes, each timed over >= 5 % of its protocol
  B="python3 experiments/bench_train.py --out-dir $OUT --tag gpu"
  if [[ $what == train_state || $what == train || $what == all ]]; then
    $B --num-seeds 1 --chunk-env-steps 50000 --chunks 3 2>&1 | tail -n 1 | tee -a "$OUT/bench_train.txt"
    $B --num-seeds 5 --chunk-env-steps 50000 --chunks 3 --compute-dtype bfloat16 2>&1 | tail -n 1 \
      | tee -a "$OUT/bench_train.txt"
    $B --num-seeds 5 --chunk-env-steps 50000 --chunks 3 2>&1 | tail -n 1 | tee -a "$OUT/bench_train.txt"
  fi
  if [[ $what == train_image || $what == train || $what == all ]]; then
    $B --obs-mode image --num-seeds 1 --chunk-env-steps 10000 --chunks 5 --compute-dtype bfloat16 2>&1 | tail -n 1 \
      | tee -a "$OUT/bench_train.txt"
  fi
done
# (sweep) a short DMfD run of the paper's state protocol on the GPU, for experiments/results/:
#   SWEEP_STEPS=50000 bash experiments/device/gpu_sim.sh sweep
if [[ " $* " == *" sweep "* ]]; then
  python3 experiments/sweep.py --env straighten_rope --obs-mode state --methods dmfd --num-seeds 5 \
    --budget paper --total-env-steps "${SWEEP_STEPS:-50000}" --eval-every "${SWEEP_EVAL:-10000}" \
    --set demo_episodes="${SWEEP_DEMOS:-1000}" chunk_env_steps=5000 --out "$OUT/sweep_straighten_rope_state" \
    2>&1 | tail -n 30 | tee "$OUT/sweep.txt"
fi
