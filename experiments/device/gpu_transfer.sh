#!/usr/bin/env bash
# Issue 18's transfer table on the GPU machine, in parts that each fit one 10-minute device command.
#   bash experiments/device/gpu_transfer.sh train   # a short BC-image run on Cloth Fold Diagonal (3 seeds)
#   bash experiments/device/gpu_transfer.sh eval    # experiments/transfer_eval.py on it -> $OUT/transfer_gpu.json
# Run after .devwarp/b/unpack.sh (see ../shared/device/README.md); .devwarp/py holds tyro's wheels.
# RUN (default /tmp/runs/bc_image_diag) survives between calls while the machine is warm.
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_PLATFORMS=cuda
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
RUN=${RUN:-/tmp/runs/bc_image_diag}
STEPS=${STEPS:-20000}
DEMOS=${DEMOS:-200}
EVAL_SEEDS=${EVAL_SEEDS:-100 201 302}
if [[ -d .devwarp/py ]]; then
  for w in .devwarp/py/*.whl; do python3 -m zipfile -e "$w" /tmp/site >/dev/null; done
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
part=${1:-train}
if [[ $part == train ]]; then
  timeout ${TRAIN_LIMIT:-500} python3 experiments/train.py --env cloth_fold_diag --obs-mode image --algo bc \
    --num-seeds 3 --total-env-steps "$STEPS" --num-envs 50 --chunk-env-steps 5000 --demo-episodes "$DEMOS" \
    --buffer-capacity 20000 --eval-every 5000 --eval-episodes 10 --checkpoint-every 5000 --run-dir "$RUN" \
    --no-progress --no-tensorboard 2>&1 | grep -v "^Warp" | tail -n 40 | tee "$OUT/train.txt"
  cp "$RUN"/*.json "$OUT/" 2>/dev/null; ls "$RUN/checkpoints"
fi
if [[ $part == eval ]]; then
  # shellcheck disable=SC2086
  timeout ${EVAL_LIMIT:-560} python3 experiments/transfer_eval.py --run-dir "$RUN" --episodes 20 \
    --eval-seeds $EVAL_SEEDS --out "$OUT/transfer_gpu.json" --note "${NOTE:-}" 2>&1 | grep -v "^Warp" | tee "$OUT/transfer.txt"
fi
ls -la "$OUT"
