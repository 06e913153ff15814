#!/usr/bin/env bash
# Issue 12 section 4 on the GPU machine (after .devwarp/b/unpack.sh): Cloth Fold Diagonal Unpinned from
# images, the paper's budget (1024-wide nets, x50 rewards, no offline phase), 3 seeds, 60,000 env steps (the
# paper's real-robot checkpoint). Deviations, named: DEMOS (default 2000, not 8000, to fit one 10-minute
# command) DART-noised at 0.08 (the paper's demos are noise-free; experts.py spreads the noise 0..0.08 over
# each batch of 100 episodes, train.py's own demos over its 50 envs). Extra arguments go to train.py (they win).
#   COMMIT=<sha> NAME=diag_image_60k [ENV=cloth_fold_diag OBS=image] bash experiments/device/gpu_learn.sh [--reward-norm True ...]
# Other runs set what differs: NOISE (demo noise, 0.08), NOISE_HOLDING (1: the noise only on the moves of a picker
# that holds a particle, so the approach and the grasp are the expert's; 0, the default, every move; on the CPU
# budget's diagonal state runs it left the approach uncovered and every seed missed its grasp,
# experiments/results/learning_cpu_noise_holding_diag.json), SEEDS (3),
# TOTAL (60000 env steps), CHUNK (10000: the chunk, evaluation and checkpoint period), e.g. Straighten Rope with
# the paper's 8000 noise-free demos:
#   COMMIT=<sha> NAME=rope_5seeds ENV=straighten_rope OBS=state DEMOS=8000 NOISE=0 SEEDS=5 TOTAL=3000000 \
#     CHUNK=20000 bash experiments/device/gpu_learn.sh
# (the first run passed --buffer-capacity 250000, below the preset's 600,000 image transitions; the record
# keeps the capacity)
# The run folder lives under /tmp (its checkpoint holds the image replay buffer, gigabytes); its logs,
# curves and final_eval.json are copied to $OUT.
# A run longer than one command goes over several calls on the same warm machine: the demos are made once
# (experiments/experts.py, into /tmp/demos) and loaded by every call, and a checkpoint every chunk lets the
# next call resume where the last one's LIMIT stopped it (without both, each call started again and spent
# most of its 10 minutes regenerating 2000 image demos).
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_PLATFORMS=${JAX_PLATFORMS:-cuda}
export DMFD_COMMIT=${COMMIT:-unknown}  # the machine's tree has no .git or a stale one (provenance.commit)
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
NAME=${NAME:-diag_image_60k} ENV=${ENV:-cloth_fold_diag} OBS=${OBS:-image} DEMOS=${DEMOS:-2000} LIMIT=${LIMIT:-540}
NOISE=${NOISE:-0.08} NOISE_HOLDING=${NOISE_HOLDING:-0} SEEDS=${SEEDS:-3} TOTAL=${TOTAL:-60000} CHUNK=${CHUNK:-10000}
SET=${SET:-}
HOLD_DEMO=(); HOLD_RUN=(); HOLD_NAME=""
if [[ $NOISE_HOLDING == 1 || $NOISE_HOLDING == True ]]; then
  HOLD_DEMO=(--noise-holding); HOLD_RUN=(--demo-noise-holding True); HOLD_NAME=_holding
fi
# SET: spec overrides for the demos and the run alike (e.g. SET=object.resolution=120), in the demo set's name
SET_ARGS=(); [[ -n $SET ]] && SET_ARGS=(--env-overrides $SET)
RUN=/tmp/runs/$NAME
if [[ -d .devwarp/py ]]; then
  for w in .devwarp/py/*.whl; do python3 -m zipfile -e "$w" /tmp/site >/dev/null; done
fi
# Start-state banks carried from the workstation (.devbank/<env>-<hash>-<size>.npz and .json, git-ignored; see
# tasks/bank.py): a fresh machine otherwise spends device time settling the cloth at B = 1 (launch-bound)
# before the demos; the bank's manifest names its spec hash, so a bank of another spec is regenerated, not used.
# With it the GPU run starts from the very state the CPU runs start from. Before the call (any make train or
# make experts run on the workstation has cached them):
#   mkdir -p .devbank && cp ~/.cache/dmfd_jax/banks/cloth_fold_diag* .devbank/   # then carry ".devbank"
if [[ -d .devbank ]]; then
  BANKS=${DMFD_CACHE:-$HOME/.cache/dmfd_jax/banks}  # tasks/bank.cache_dir's rule, without importing jax for it
  mkdir -p "$BANKS" && cp -n .devbank/* "$BANKS/"
fi
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
start=$(date +%s)
DEMO_SET=/tmp/demos/${ENV}_${OBS}_${DEMOS}_noise${NOISE}${HOLD_NAME}${SET:+_${SET// /_}}  # what the set is, in its name
if [[ ! -f $DEMO_SET.npz ]]; then  # written under another name and renamed once whole: a kill leaves no set
  if ! timeout "$LIMIT" python3 experiments/experts.py --env "$ENV" --obs "$OBS" \
      --episodes "$DEMOS" --noise "$NOISE" "${HOLD_DEMO[@]}" "${SET_ARGS[@]}" --out "$DEMO_SET.partial" 2>&1 | tee "$OUT/$NAME.demos.log" | tail -n 3; then
    echo "gpu_learn: the demo set was not made (log: $NAME.demos.log)"; exit 1
  fi
  mv "$DEMO_SET.partial.json" "$DEMO_SET.json" && mv "$DEMO_SET.partial.npz" "$DEMO_SET.npz"
fi
cp "$DEMO_SET.json" "$OUT/$NAME.demos.json"
left=$(( LIMIT - ($(date +%s) - start) ))
timeout $(( left > 1 ? left : 1 )) python3 experiments/train.py --env "$ENV" --obs-mode "$OBS" \
  --algo dmfd --budget paper --num-seeds "$SEEDS" --total-env-steps "$TOTAL" --chunk-env-steps "$CHUNK" \
  --eval-every "$CHUNK" --checkpoint-every "$CHUNK" --demos-path "$DEMO_SET" --demo-episodes "$DEMOS" \
  --demo-noise "$NOISE" "${HOLD_RUN[@]}" --run-dir "$RUN" "${SET_ARGS[@]}" \
  --no-progress "$@" 2>&1 | tee -a "$OUT/$NAME.log" | tail -n 30
echo "wall_s $(( $(date +%s) - start )) commit ${COMMIT:-unknown} limit $LIMIT args $*" | tee "$OUT/$NAME.wall.txt"
# a finished run: each seed's final evaluation replayed with its grasps (grasp_report.json in the run folder): where
# a seed scores 0 it says whether, and by how much, its picker was out of reach when it raised the flag
if [[ -f $RUN/final_eval.json ]]; then
  left=$(( LIMIT - ($(date +%s) - start) ))
  timeout $(( left > 1 ? left : 1 )) python3 experiments/grasp_report.py "$RUN" 2>&1 | tail -n 3
fi
mkdir -p "$OUT/$NAME"
find "$RUN" -maxdepth 1 -type f -size -20M -exec cp {} "$OUT/$NAME/" \;
