#!/usr/bin/env bash
# gpu_learn.sh detached from the device call, so a run longer than one 10-minute command goes on between calls
# without being killed and resumed (each resume reloads the image replay buffer and recompiles, time in
# which the run does not train). The first call starts it; every call (the first included) then waits until it ends
# or WAIT seconds pass, and copies what it has written to $OUT. Same variables as gpu_learn.sh, e.g.
#   COMMIT=<sha> NAME=diag_image_60k WAIT=560 bash experiments/device/gpu_bg.sh --buffer-capacity 250000
# If the detached process did not outlive the last call (nothing running, no wall.txt), it is started again
# and gpu_learn.sh resumes from the run's last checkpoint, as it does when calls are made one after another.
set -uo pipefail
NAME=${NAME:-diag_image_60k} WAIT=${WAIT:-560}
BG=/tmp/bg/$NAME; mkdir -p "$BG"
t0=$(date +%s)
alive() { [[ -f $BG/running ]] && kill -0 "$(cat "$BG/running")" 2>/dev/null; }
if alive; then
  echo "gpu_bg: $NAME is running (pid $(cat "$BG/running"))"
elif [[ -f $BG/$NAME.wall.txt ]]; then
  echo "gpu_bg: $NAME has ended"
else
  echo "gpu_bg: starting $NAME detached"
  OUT=$BG LIMIT=${LIMIT:-100000} NAME=$NAME setsid nohup bash experiments/device/gpu_learn.sh "$@" \
    > "$BG/bg.log" 2>&1 < /dev/null &
  echo $! > "$BG/running"
fi
while alive && (( $(date +%s) - t0 < WAIT )); do sleep 5; done
alive && echo "gpu_bg: still running after ${WAIT}s" || echo "gpu_bg: not running"
tail -n 8 "$BG/bg.log"
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT/$NAME"
find "$BG" -maxdepth 1 -type f -size -20M -exec cp {} "$OUT/" \;
find "/tmp/runs/$NAME" -maxdepth 1 -type f -size -20M -exec cp {} "$OUT/$NAME/" \; 2>/dev/null
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
