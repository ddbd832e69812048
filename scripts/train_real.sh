#!/usr/bin/env bash
# The real-data recipe of issue 23 (docs/training.md), NOT the shipped checkpoint's (that is
# scripts/train_shipped.sh, whose stages 2-3 trained on KITTI 04, an Eigen test drive): generate
# the synthetic training and held-out sequences, train stage 1 (configs/shipped.json: supervised by the synthetic ground
# truth + struct2depth's self-supervised losses, 208x64) and stage 2 (configs/shipped_real.json:
# from stage 1's weights, at 416x128, the synthetic streets mixed with the four cameras of the
# real KITTI raw training drive 2011_09_26_drive_0005_sync, oversampled to ~28 % of the
# triplets, self-supervised), then export the weights-only file vo-run uses.
#   bash scripts/train_real.sh [SYNTH_ROOT] [OUT_DIR] [KITTI_RAW_ROOT] [STEPS1] [STEPS2] [CKPT]
# CKPT: where the export goes (default runs/train-real/struct2depth_real.safetensors; the
# shipped file is replaced only when it is named here).
# KITTI_RAW_ROOT: a KITTI raw root holding 2011_09_26/2011_09_26_drive_0005_sync with
# image_00..03 (default ../shared/data/kitti-raw-train). No frame of KITTI 04 (an Eigen test
# drive, trained on by the recipe before this one), 06, 01, 07, raw 0009, 09 or 10 is trained
# on. Re-running resumes each stage in OUT_DIR.
# The generator draws the same streets for the same seeds. The shipped file's own schedule
# differed in stage 1 (docs/training.md): 1,000 steps on train1-8 with depth_lambda 0.85, then
# 1,000 steps on train1-12 with lambda 1 from those weights; this script runs the corrected
# stage 1 in one go, so it reproduces the recipe, not the bytes.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/recipe_common.sh
ROOT=${1:-/tmp/struct2depth-synth}
OUT=${2:-runs/train-real}
RAW=${3:-../shared/data/kitti-raw-train}
STEPS1=${4:-2000}
STEPS2=${5:-3000}
CKPT=${6:-$OUT/struct2depth_real.safetensors}
prepare_streets "$ROOT"
# stage 1: supervised + self-supervised on synthetic streets
train_stage1 "$ROOT" "$OUT" "$STEPS1"
# stage 2: synthetic train1-12 (--data-root; the names are in the config) + drive 0005's four
# cameras (data.mix, --mix-root), 416x128, from stage 1's weights
RESUME="--init $OUT/stage1/last.safetensors"; [ -f "$OUT/stage2/last.safetensors" ] && RESUME="--resume"
vo-train --config configs/shipped_real.json --data-root "$ROOT" --mix-root "$RAW" \
  --out "$OUT/stage2" --steps "$STEPS2" $RESUME
python3 -m vo.export "$OUT/stage2/last.safetensors" "$CKPT"
