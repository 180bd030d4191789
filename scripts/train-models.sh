#!/usr/bin/env bash
# Reproduces the twin models of models/MANIFEST.json (`make models`): records the twin datasets, trains the
# annotation retrieval model, the Critic (tiny recipe), the Cerebellum and the Brain, calibrates and evaluates them,
# exports the checkpoints. Stages: `collect` (the 90 episodes of the Critic and the annotation model), `critic`,
# `annotation`, `data` (the paper-size set, scripts/collect-data.sh), `cerebellum` (the flow policy on that set, and
# the Single baseline's), `brain`, or `all` (default), in that order; `critic-paper` (the Critic on the paper set, an
# experiment that does not replace the committed one; services/critic/learned/README.md), `takeover` (recoveries
# from the dev policy's states, services/cerebellum/README.md) and `stall` (attempts cut short by a reset to home,
# the Brain's parts i and j; services/brain/README.md) run only when named; `park` (arms parked mid-task, the
# Brain's parts e and f) and `late` (knocked cups righted after the subtask beside them, parts g and h) run in `all`
# before `brain`.
# Hours of CPU on 2 cores: collection runs two recorders side by side.
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/trisystem
DATA=${DATA:-data/models}
export MUJOCO_GL=egl

collect() {  # collect DIR SCENARIO SEED FAULTS: one episode, appended unless DIR holds it (the dataset is complete
  # after every call, so a killed stage run again records only what is missing)
  $T twin collect --scenario "$2" --episodes 1 --seed-start "$3" --faults "$4" --out "$1" --resume --no-progress
}
recorder() {  # recorder DIR SEED...: every scenario for each seed, plus a second Fallen layout (the <aci> examples)
  local dir=$1; shift
  for seed in "$@"; do
    for sc in fallen ordered scattered left_cup; do collect "$dir" "$sc" "$seed" 0.5; done
    collect "$dir" fallen $((seed + 500)) 0.5
  done
}

stage_collect() {
  recorder "$DATA/train_a" $(seq 100 2 117) &
  recorder "$DATA/train_b" $(seq 101 2 117) &
  for seed in 1000 1001; do
    for sc in fallen ordered scattered left_cup; do collect "$DATA/eval" "$sc" "$seed" 0.3; done
  done &
  wait
}

PAPER=${PAPER:-data/paper}
CRITIC_DATA=("$PAPER/a" "$PAPER/b" "$DATA/critic-left/a" "$DATA/critic-left/b")
stage_critic() {  # the committed Critic: on the 90 episodes of `collect`
  $T critic train --recipe tiny --data "$DATA/train_a" "$DATA/train_b" --out "$DATA/critic" --frame-stride 3 \
    --epochs 12 --aci-oversample 4 --val-fraction 0.1 --seed 0 --threads 2
  $T critic calibrate --checkpoint "$DATA/critic" --data "$DATA/train_a" "$DATA/train_b"
  $T critic eval --checkpoint "$DATA/critic" --data "$DATA/eval" --json "$DATA/critic-eval.json"
  held_out_sets  # 40 held-out episodes (seeds 1100-1109 of every scenario), scored against the twin's truth
  $T critic eval --checkpoint "$DATA/critic" --data "${HELD_OUT[@]}" --source gt --json "$DATA/critic-eval-40.json"
  $T critic export --checkpoint "$DATA/critic" --out models/critic/tiny --dtype float16
  cp "$DATA/critic-eval.json" models/critic/tiny/eval.json
  cp "$DATA/critic-eval.png" models/critic/tiny/eval.png
  cp "$DATA/critic-eval-40.json" models/critic/tiny/eval-held-out-40.json
}

stage_critic_paper() {  # an experiment, not exported: the paper set's auto labels plus Left-cup episodes (faults 0.5)
  left_cup() { $T twin collect --scenario left_cup --seed-start "$2" --episodes 12 --faults 0.5 --out "$1" --resume \
    --batch 6 --no-progress && $T annotate run --data "$1"; }
  left_cup "$DATA/critic-left/a" 0 & left_cup "$DATA/critic-left/b" 12 & wait
  held_out_sets
  $T critic train --recipe tiny --data "${CRITIC_DATA[@]}" --source auto --out "$DATA/critic-paper" --resume \
    --frame-stride 6 --other-stride 8 --epochs 2 --aci-oversample 4 --val-fraction 0.1 --seed 0 --threads 2 \
    --cache "$DATA/critic-cache"
  $T critic calibrate --checkpoint "$DATA/critic-paper" --data "${CRITIC_DATA[@]}"
  $T critic eval --checkpoint "$DATA/critic-paper" --data "${HELD_OUT[@]}" --source gt \
    --json "$DATA/critic-paper-eval-40.json"
}

HELD_OUT=("$DATA/brain-eval" "$DATA/brain-eval-left" "$DATA/critic-eval-extra/a" "$DATA/critic-eval-extra/b" \
  "$DATA/critic-eval-extra/c")
held_out_sets() {  # seeds 1100-1107 of each scenario (the Brain's), 1108-1109 too for the Critic's 40; resumable
  for sc in ordered scattered fallen; do held_out "$DATA/brain-eval" "$sc" 1100 8; done
  held_out "$DATA/brain-eval-left" left_cup 1100 8
  for sc in ordered scattered; do held_out "$DATA/critic-eval-extra/a" "$sc" 1108 2; done
  held_out "$DATA/critic-eval-extra/b" fallen 1108 2
  held_out "$DATA/critic-eval-extra/c" left_cup 1108 2
}
held_out() {  # DIR SCENARIO SEED EPISODES: held-out episodes, cups on the right as in training, faults 0.3
  $T twin collect --scenario "$2" --seed-start "$3" --episodes "$4" --faults 0.3 --cups-right-only --out "$1" \
    --resume --no-progress
}

stage_cerebellum() {  # the Tri/Dual policy (subtask prompts) and the Single baseline's (the instruction only)
  # exported under flow-dev until the Ordered goal is met: a checkpoint in models/cerebellum/flow becomes the default
  local out=${FLOW_OUT:-models/cerebellum/flow-dev}
  local args=(--data "$PAPER/a" "$PAPER/b" --recipe grasp --seed 0 --threads 2 --cache "$DATA/flow-cache")
  $T cerebellum train "${args[@]}" --out "$DATA/cerebellum/flow"
  $T cerebellum train "${args[@]}" --phrasing instruction --out "$DATA/cerebellum/single"
  $T cerebellum eval --checkpoint "$DATA/cerebellum/flow" --scenario ordered scattered --episodes 20 \
    --option noise_scale=0 --robots 2 --json "$DATA/cerebellum/flow-eval.json"
  $T cerebellum export --checkpoint "$DATA/cerebellum/flow" --out "$out" \
    --manifest models/MANIFEST.json --metrics "$DATA/cerebellum/flow-eval.json"
  $T cerebellum export --checkpoint "$DATA/cerebellum/single" --out models/cerebellum/single \
    --manifest models/MANIFEST.json
}

stage_brain() {  # the learned Brain on the paper set's auto labels, the parked-arms parts (`park`) and the
  # late-righting parts (`late`), scored against the twin's truth held out
  # exported under tiny-dev until the accuracy goal is met: a checkpoint in models/brain/tiny becomes the default
  local out=${BRAIN_OUT:-models/brain/tiny-dev}
  $T brain train --data "$PAPER/a" "$PAPER/b" "$PAPER/e" "$PAPER/f" "$PAPER/g" "$PAPER/h" \
    --out "$DATA/brain/tiny" --epochs 4 --seed 0 --threads 2 --cache "$DATA/brain-cache"
  held_out_sets  # the Brain's: seeds 1100-1107; Left cup apart (out of distribution)
  $T brain eval --checkpoint "$DATA/brain/tiny" --data "$DATA/brain-eval" --source gt --json "$DATA/brain/eval.json"
  $T brain eval --checkpoint "$DATA/brain/tiny" --data "$DATA/brain-eval-left" --source gt \
    --json "$DATA/brain/eval-left-cup.json"
  $T brain export --checkpoint "$DATA/brain/tiny" --out "$out" --manifest models/MANIFEST.json \
    --metrics "$DATA/brain/eval.json"
  cp "$DATA/brain/eval.json" "$DATA/brain/eval.png" "$DATA/brain/eval-left-cup.json" "$out/"
}
extra_part() {  # NAME "COLLECT FLAGS" SCENARIO SEED_START EPISODES [...]: a part beside the paper set, faults 0.3
  local name=$1 how=$2; shift 2
  while [ $# -gt 0 ]; do
    # shellcheck disable=SC2086  # the flags are words
    $T twin collect --scenario "$1" --seed-start "$2" --episodes "$3" --faults 0.3 --cups-right-only $how \
      --out "$PAPER/$name" --resume
    shift 3
  done
}
stage_takeover() {  # an experiment: recoveries from a learned policy's own states (robot_agent/twin/takeover.py)
  # The policy (the dev checkpoint unless TAKEOVER_CHECKPOINT names one) drives the start of half of the fault-free
  # first attempts, then the expert takes over; seeds 200-249 (Fallen 200-219), beside the paper set as parts c, d.
  local log="$PAPER/takeover-server.log" port=${TAKEOVER_PORT:-18712}
  $T serve cerebellum --backend flow --port "$port" --no-metrics \
    --option checkpoint="${TAKEOVER_CHECKPOINT:-models/cerebellum/flow-dev}" 2> "$log" &
  TAKEOVER_SERVER=$!
  trap 'kill "$TAKEOVER_SERVER" 2> /dev/null || true' EXIT
  for _ in $(seq 120); do grep -q "ready in" "$log" && break; sleep 1; done
  grep -q "ready in" "$log" || { echo "the takeover Cerebellum did not start: $log" >&2; return 1; }
  local how="--takeover 127.0.0.1:$port --batch 10"
  extra_part c "$how" ordered 200 50 fallen 200 10 2> "$PAPER/collect-c.log" &
  local c=$!
  extra_part d "$how" scattered 200 50 fallen 210 10 2> "$PAPER/collect-d.log" &
  wait "$c" $!
  kill "$TAKEOVER_SERVER"
  for p in c d; do $T annotate run --data "$PAPER/$p" 2> "$PAPER/annotate-$p.log" & done
  wait
}
stage_park() {  # the Brain's extra data: arms parked at home after some completions (twin collect --park), parts e, f
  # Seeds 300-314 of Ordered and Scattered, 300-314 of Fallen split between the two recorders; faults 0.3 as in a, b.
  extra_part e "--park 0.5 --batch 8" ordered 300 15 fallen 300 8 2> "$PAPER/collect-e.log" &
  extra_part f "--park 0.5 --batch 8" scattered 300 15 fallen 308 7 2> "$PAPER/collect-f.log" &
  wait
  for p in e f; do $T annotate run --data "$PAPER/$p" 2> "$PAPER/annotate-$p.log" & done
  wait
}
stage_late() {  # the Brain's extra data: cups knocked beside a subtask lie until it is done (twin collect --late-right)
  # Fallen seeds 320-349, faults 0.3 as in a, b, split between the two recorders: parts g and h, for the Brain.
  extra_part g "--late-right 1.0 --batch 8" fallen 320 15 2> "$PAPER/collect-g.log" &
  extra_part h "--late-right 1.0 --batch 8" fallen 335 15 2> "$PAPER/collect-h.log" &
  wait
  for p in g h; do $T annotate run --data "$PAPER/$p" 2> "$PAPER/annotate-$p.log" & done
  wait
}
stage_annotation() {
  $T annotate train --data "$DATA/train_a" --data "$DATA/train_b" --out models/annotation/retrieval
  $T annotate eval --data "$DATA/eval" --model models/annotation/retrieval --json models/annotation/retrieval/eval.json
}
stage_stall() {  # the Brain's extra data: attempts cut short by a reset to home, parked, resumed (twin collect
  # --stall), parts i and j; Ordered, Scattered and Fallen seeds 350-364, faults 0.3, split between two recorders
  extra_part i "--stall 0.5 --batch 8" ordered 350 15 fallen 350 8 2> "$PAPER/collect-i.log" &
  extra_part j "--stall 0.5 --batch 8" scattered 350 15 fallen 358 7 2> "$PAPER/collect-j.log" &
  wait
  for p in i j; do $T annotate run --data "$PAPER/$p" 2> "$PAPER/annotate-$p.log" & done
  wait
}

case "${1:-all}" in
  collect) stage_collect ;;
  critic) stage_critic ;;
  critic-paper) stage_critic_paper ;;
  takeover) stage_takeover ;;
  park) stage_park ;;
  late) stage_late ;;
  stall) stage_stall ;;
  annotation) stage_annotation ;;
  data) bash scripts/collect-data.sh ;;
  cerebellum) stage_cerebellum ;;
  brain) stage_brain ;;
  all) stage_collect; stage_critic; stage_annotation; bash scripts/collect-data.sh; stage_cerebellum; stage_park
    stage_late; stage_brain ;;
  *) echo "usage: $0 [collect|critic|critic-paper|takeover|park|late|stall|annotation|data|cerebellum|brain|all]" >&2
    exit 2 ;;
esac
echo "done: update models/MANIFEST.json with the new sha256 and metrics"
