#!/usr/bin/env bash
# Reproduce the shipped checkpoint (docs/training.md): generate the synthetic training and
# held-out sequences, train stage 1 (configs/shipped.json: supervised by the synthetic ground
# truth + struct2depth's self-supervised losses), stage 2 (configs/shipped_finetune.json:
# from stage 1's weights, self-supervised on synthetic streets and the real KITTI colour clip
# 04, oversampled) and stage 3 (configs/shipped_416.json: stage 2's data and losses at
# 416x128, from stage 2's weights), then export the weights-only file vo-run uses.
#   bash scripts/train_shipped.sh [SYNTH_ROOT] [OUT_DIR] [KITTI_ROOT] [STEPS1] [STEPS2] [STEPS3]
# KITTI_ROOT: a KITTI odometry root holding sequences/04 (default ../shared/data/kitti-odometry-mini);
# 06, 01, 07 and 09/10 are never trained on. Re-running resumes each stage in OUT_DIR.
# The generator draws the same streets for the same seeds. The shipped file's own schedule
# differed in stage 1 (docs/training.md): 1,000 steps on train1-8 with depth_lambda 0.85, then
# 1,000 steps on train1-12 with lambda 1 from those weights; this script runs the corrected
# stage 1 in one go, so it reproduces the recipe, not the bytes.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/recipe_common.sh
ROOT=${1:-/tmp/struct2depth-synth}
OUT=${2:-runs/train-shipped}
KITTI=${3:-../shared/data/kitti-odometry-mini}
STEPS1=${4:-2000}
STEPS2=${5:-2600}
STEPS3=${6:-3000}
prepare_streets "$ROOT"
# stage 1: supervised + self-supervised on synthetic streets
train_stage1 "$ROOT" "$OUT" "$STEPS1"
# stage 2: a data root of symlinks (synthetic train1-12 + 20 copies of KITTI 04, ~21% real)
MIX="$OUT/mix"
mkdir -p "$MIX/sequences" "$MIX/poses"
SEQS=""
for t in $(seq 1 12); do
  ln -sfn "$(realpath "$ROOT/sequences/train$t")" "$MIX/sequences/train$t"
  ln -sf "$(realpath "$ROOT/poses/train$t.txt")" "$MIX/poses/train$t.txt"
  SEQS="$SEQS,train$t"
done
for c in a b c d e f g h i j k l m n o p q r s t; do
  ln -sfn "$(realpath "$KITTI/sequences/04")" "$MIX/sequences/04$c"
  ln -sf "$(realpath "$KITTI/poses/04.txt")" "$MIX/poses/04$c.txt"
  SEQS="$SEQS,04$c"
done
RESUME="--init $OUT/stage1/last.safetensors"; [ -f "$OUT/stage2/last.safetensors" ] && RESUME="--resume"
vo-train --config configs/shipped_finetune.json --data-root "$MIX" --sequences "${SEQS#,}" \
  --out "$OUT/stage2" --steps "$STEPS2" $RESUME
# stage 3: the same mix at 416x128 (the size KITTI results are reported at)
RESUME="--init $OUT/stage2/last.safetensors"; [ -f "$OUT/stage3/last.safetensors" ] && RESUME="--resume"
vo-train --config configs/shipped_416.json --data-root "$MIX" --sequences "${SEQS#,}" \
  --out "$OUT/stage3" --steps "$STEPS3" $RESUME
python3 -m vo.export "$OUT/stage3/last.safetensors" vo/checkpoints/struct2depth_synth.safetensors
