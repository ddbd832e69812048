#!/usr/bin/env bash
# Reproduce the shipped checkpoint: generate the synthetic training sequences, train with
# configs/shipped.json to STEPS steps (the shipped file: 3000, single-threaded, about 50 min on
# 2 CPU cores), export the weights-only file vo-run uses.
#   bash scripts/train_shipped.sh [DATA_ROOT] [OUT_DIR] [STEPS]
# Re-running resumes the training in OUT_DIR (same step numbering and data order) up to STEPS.
# The shipped training data came from vo-synth's first generator version; today's generator
# draws somewhat different streets, so a re-run reproduces the recipe, not the bytes.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=${1:-/tmp/struct2depth-synth}
OUT=${2:-runs/train-shipped}
STEPS=${3:-3000}
TRAIN="train1,train2,train3,train4,train5,train6"
i=0
for spec in train1:1:mixed train2:2:traffic train3:3:lead train4:4:static \
            train5:5:mixed train6:6:traffic test1:101:mixed test2:102:lead; do
  IFS=: read -r name seed scenario <<<"$spec"
  if [ ! -f "$ROOT/poses/$name.txt" ]; then
    vo-synth "$name" --data-root "$ROOT" --frames 150 --seed "$seed" --scenario "$scenario" --size 416x128
  fi
done
RESUME=""
[ -f "$OUT/last.safetensors" ] && RESUME="--resume"
OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} vo-train --config configs/shipped.json --data-root "$ROOT" --sequences "$TRAIN" --out "$OUT" \
  --steps "$STEPS" $RESUME
python3 -m vo.export "$OUT/last.safetensors" vo/checkpoints/struct2depth_synth.safetensors
