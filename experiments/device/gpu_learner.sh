#!/usr/bin/env bash
# Where a GPU learning run's time goes (issue 12's 5-minute goal), in one device command after
# .devwarp/b/unpack.sh: the image trainer of the 60,000-step runs (code encoder, 50 envs per seed, probe env so
# the learner alone is timed), its device time traced (bench_train.py --profile: busy fraction, top kernels).
#   COMMIT=<sha> bash experiments/device/gpu_learner.sh xla      # XLA's conv: 3 seeds, 1 seed, and 3 seeds with XLA
#                                                              # command buffers that capture while loops too;
#                                                              # then the cloth simulator at the runs' batch (50, 150)
#   COMMIT=<sha> bash experiments/device/gpu_learner.sh matmul   # AgentConfig.conv matmul (3 seeds, traced) beside
#                                                              # XLA's conv at 3 seeds, in the same command
set -uo pipefail
source "$(dirname "$0")/common.sh"
B=(python3 experiments/bench_train.py --out-dir "$OUT" --tag learner --obs-mode image --encoder code
   --chunk-env-steps 500 --chunks 2)
if [[ ${1:-xla} == xla ]]; then
  lim 280 "${B[@]}" --num-seeds 3 --profile 2>&1 | tail -n 2 | cut -c1-400
  lim 100 "${B[@]}" --num-seeds 1 --profile 2>&1 | tail -n 2 | cut -c1-400
  XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUDNN,CUSTOM_CALL,CONDITIONAL,WHILE \
    lim 280 "${B[@]}" --num-seeds 3 --profile --tag learner_cmdbuf 2>&1 | tail -n 2 | cut -c1-400
  lim 90 python3 experiments/bench_sim.py --tasks cloth --backends warp --batches 50 150 --grid-blocks 256 \
    --out "$OUT/bench_sim_b150.json" 2>&1 | tail -n 4
else
  lim 200 "${B[@]}" --num-seeds 3 --conv matmul --profile 2>&1 | tail -n 1 | cut -c1-600
  lim 150 "${B[@]}" --num-seeds 3 2>&1 | tail -n 1 | cut -c1-600
fi
