#!/usr/bin/env bash
# Where the time of a cloth env step and of an image learner update goes, in one device command after
# .devwarp/b/unpack.sh (issue 15's speed targets, issue 12's 5-minute goal):
#   COMMIT=<sha> bash experiments/device/gpu_profile.sh
# 1. the cloth simulator (Warp, per-pass kernels, block grid) at B = 1 and 1,024, each row followed by a traced
#    block of steps (bench_sim.py --profile: busy time and top kernels per env step), with Warp's default IEEE
#    math and then with DMFD_WARP_FAST_MATH=1, side by side on the same machine;
#    (first, the GPU-marked test of fast math against the twin: how far its trajectories drift);
# 2. the image learner of the 60,000-step runs (code encoder, 3 seeds, 50 envs per seed, probe env) in float32
#    and in bfloat16 (AgentConfig.compute_dtype), XLA's conv and the matmul conv.
set -uo pipefail
source "$(dirname "$0")/common.sh"
JAX_PLATFORMS=cuda,cpu lim 240 python3 -m pytest -q -o addopts= -p no:cacheprovider -m gpu tests/test_sim_parity.py \
  -k fast_math 2>&1 | tail -n 3
for fm in 0 1; do
  DMFD_WARP_FAST_MATH=$fm lim 150 python3 experiments/bench_sim.py --tasks cloth --backends warp --batches 1 1024 \
    --grid-blocks 256 --profile 10 --out "$OUT/bench_sim_profile_fm$fm.json" 2>&1 | tail -n 3
done
B=(python3 experiments/bench_train.py --out-dir "$OUT" --tag learner_dtype --obs-mode image --encoder code
   --chunk-env-steps 500 --chunks 2 --num-seeds 3)
lim 110 "${B[@]}" 2>&1 | tail -n 1 | cut -c1-400
lim 110 "${B[@]}" --compute-dtype bfloat16 2>&1 | tail -n 1 | cut -c1-400
lim 130 "${B[@]}" --compute-dtype bfloat16 --conv matmul 2>&1 | tail -n 1 | cut -c1-400
