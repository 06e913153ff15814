#!/usr/bin/env bash
# The cloth solver before and after a change, side by side in one device command after .devwarp/b/unpack.sh
# (issue 15). The tree before the change travels as an ignored folder (git archive OLD_COMMIT src tests
# experiments | tar -x -C .devwarp/old; carry .devwarp/old):
#   OLD_COMMIT=<sha> COMMIT=<sha> VARIANTS="new:DMFD_X=1 ..." bash experiments/device/gpu_pass.sh
# 1. trajectories.py on the GPU for each tree / variant, compared bit for bit with the old tree's;
# 2. bench_sim.py (cloth, Warp, block grid) at BATCHES (default 1 and 1,024) for each;
# 3. Nsight Compute on one solve pass at B = 1,024 of each variant (registers, occupancy, issue rate).
# A variant is NAME[:VAR=VALUE,...]: environment settings for that run of the current tree. TRAJ_VARIANTS and
# NCU_VARIANTS (names, old first) limit steps 1 and 3; NO_OLD=1 skips the old tree (its trajectories from an
# earlier call on the same machine); REPEATS sets bench_sim's. Everything comes back in $OUT/pass.tgz
# (experiments/device/collect_pass.py turns it into experiments/results/bench_pass_<device>.json).
set -uo pipefail
source "$(dirname "$0")/common.sh"  # run() below sets PYTHONPATH and DMFD_COMMIT per tree
OLD=${OLD:-.devwarp/old}
# lim SECONDS run NAME CMD...: common.sh's lim for a shell function (timeout cannot start one: run applies it)
lim() { local t=$1; shift; TL=$t "$@"; echo "[rc=$? ${*:1:8}]" | cut -c1-160; }
# run NAME CMD...: in the old tree for NAME=old, else in this one under the variant's settings
run() {
  local name=$1; shift
  if [[ $name == old ]]; then
    (cd "$OLD" && PYTHONPATH=/tmp/site:$PWD/src DMFD_COMMIT=${OLD_COMMIT:-old} timeout "${TL:-150}" "$@")
  else
    local sets=${SETS[$name]:-}
    (export PYTHONPATH=/tmp/site:$PWD/src DMFD_COMMIT=${COMMIT:-unknown}; for kv in ${sets//,/ }; do export "$kv"; done; timeout "${TL:-150}" "$@")
  fi
}
declare -A SETS; NAMES=(); [[ -n ${NO_OLD:-} ]] || NAMES=(old)  # NO_OLD=1: old ran earlier on this machine
for v in ${VARIANTS:-new}; do NAMES+=("${v%%:*}"); [[ $v == *:* ]] && SETS[${v%%:*}]=${v#*:}; done
T=$PWD/experiments/device/trajectories.py
for name in ${TRAJ_VARIANTS:-${NAMES[@]}}; do  # TRAJ_VARIANTS (old first): the variants whose trajectories to compare
  lim 150 run "$name" python3 "$T" "/tmp/traj_$name.npz" 2>&1 | tail -n 1 | cut -c1-200
  [[ $name != old ]] && python3 "$T" --compare /tmp/traj_old.npz "/tmp/traj_$name.npz" > "$OUT/bitwise_$name.txt"
  [[ $name != old ]] && tail -n 1 "$OUT/bitwise_$name.txt"
done
for name in "${NAMES[@]}"; do
  lim 150 run "$name" python3 experiments/bench_sim.py --tasks cloth --backends warp --batches ${BATCHES:-1 1024} \
    --grid-blocks 256 --repeats ${REPEATS:-3} --out "$OUT/pass_$name.json" 2>&1 | grep -E '^cloth' | sed "s/^/$name /"
done
for name in ${NCU_VARIANTS:-${NAMES[@]}}; do
  k=solve; skip=700; [[ $name == sh* ]] && k=substeps && skip=16  # variants sh*: the fused shared-memory kernel
  lim 150 run "$name" ncu --clock-control none -k regex:$k -c 1 --launch-skip $skip --section Occupancy \
    --section LaunchStats --section ComputeWorkloadAnalysis --section InstructionStats --section SchedulerStats \
    python3 experiments/bench_sim.py --tasks cloth --backends warp --batches 1024 --grid-blocks 256 --min-time 0.2 \
    --repeats 1 --out /tmp/ncu.json > "$OUT/ncu_$name.txt" 2>&1
  echo "$name: $(grep -E 'Registers Per|Achieved Occupancy|Issue Slots Busy|Executed Instructions  ' "$OUT/ncu_$name.txt" \
    | awk '{print $NF}' | paste -sd' ') (issue slots busy %, instructions, registers, achieved occupancy %)"
done
# one file back for all the records (the device returns at most 8)
(cd "$OUT" && tar czf pass.tgz pass_*.json ncu_*.txt bitwise_*.txt && rm -f pass_*.json ncu_*.txt bitwise_*.txt)
