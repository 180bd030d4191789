#!/usr/bin/env bash
# Reproduces the twin models of models/MANIFEST.json (`make models`): records the twin datasets, trains the
# Critic (tiny recipe) and the annotation retrieval model, calibrates and evaluates them, exports the checkpoints.
# Hours of CPU on 2 cores: collection is ~0.5-3 min per rendered episode, Critic training ~35 min per 9 epochs.
set -euo pipefail
cd "$(dirname "$0")/.."
T=.venv/bin/trisystem
DATA=${DATA:-data/models}
export MUJOCO_GL=egl

collect() {  # collect DIR SEED FAULTS: one episode of every scenario, appended
  local app=""
  [ -f "$1/meta/info.json" ] && app="--append"
  $T twin collect --scenario all --episodes 1 --seed-start "$2" --faults "$3" --out "$1" $app --no-progress
}
for seed in 0 1 20 40 41 60 61; do collect "$DATA/train" "$seed" 0.5; done
for seed in 1000 1001; do collect "$DATA/eval" "$seed" 0.3; done

$T critic train --recipe tiny --data "$DATA/train" --out "$DATA/critic" --frame-stride 2 --epochs 9 \
  --aci-oversample 2 --val-fraction 0.15 --seed 0
$T critic calibrate --checkpoint "$DATA/critic" --data "$DATA/train"
$T critic eval --checkpoint "$DATA/critic" --data "$DATA/eval" --json "$DATA/critic-eval.json"
$T critic export --checkpoint "$DATA/critic" --out models/critic/tiny-dev --dtype float16
cp "$DATA/critic-eval.json" models/critic/tiny-dev/eval.json
cp "$DATA/critic-eval.png" models/critic/tiny-dev/eval.png

$T annotate train --data "$DATA/train" --out models/annotation/retrieval
$T annotate eval --data "$DATA/eval" --model models/annotation/retrieval --json models/annotation/retrieval/eval.json
echo "done: update models/MANIFEST.json with the new sha256 and metrics"
