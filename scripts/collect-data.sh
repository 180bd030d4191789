#!/usr/bin/env bash
# The paper-size training set on the twin (`make data`): 200 whole-task demonstrations over Ordered and Scattered
# and 100 Fallen recoveries, recorded by the scripted expert with cups only on the right (served by the right arm,
# so Left cup stays out of distribution) and faults at rate 0.3 (the Critic's accidents; trainers of the policy
# leave the flagged attempts out), then annotated (`subtask_auto`). Seeds 0-99 of each scenario; evaluation seeds
# start at 1000 and no trainer sees them. Two recorders run side by side, each writing its own dataset part (a
# dataset has one writer); trainers read the parts as one. Resumable: run it again and it records what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/trisystem
DATA=${DATA:-data/paper}
FAULTS=${FAULTS:-0.3}
export MUJOCO_GL=egl
mkdir -p "$DATA"

part() {  # part NAME SCENARIO SEED_START EPISODES [SCENARIO SEED_START EPISODES ...]
  local name=$1; shift
  while [ $# -gt 0 ]; do
    $T twin collect --scenario "$1" --seed-start "$2" --episodes "$3" --faults "$FAULTS" --cups-right-only \
      --out "$DATA/$name" --resume --batch 10
    shift 3
  done
}

t0=$(date +%s)
part a ordered 0 100 fallen 0 50 2> "$DATA/collect-a.log" &
part b scattered 0 100 fallen 50 50 2> "$DATA/collect-b.log" &
wait
t1=$(date +%s)
for p in a b; do
  $T annotate run --data "$DATA/$p" 2> "$DATA/annotate-$p.log" &
done
wait
t2=$(date +%s)
echo "collected in $(( (t1 - t0) / 60 )) min, annotated in $(( (t2 - t1) / 60 )) min: $DATA/a $DATA/b"
