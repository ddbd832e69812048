#!/usr/bin/env bash
# Reproduce the distilled student (vo/checkpoints/struct2depth_synth_lite.safetensors, issue 25):
# the shipped model with its depth net's decoder at half width (vo.training.distill: the
# teacher's encoder kept and frozen, the decoder pruned from the teacher's channels, then trained
# on the teacher's multi-scale disparities), on training frames only: the synthetic train1-12
# and KITTI raw drive 0005's four cameras without its velodyne frames 0-4.
#   bash scripts/distill.sh [SYNTH_ROOT] [OUT_DIR] [RAW_ROOT] [STEPS] [TIME_LIMIT_S] [EXPORT] [STOP_AT]
# Re-running resumes from OUT_DIR/last.safetensors. One thread (OMP_NUM_THREADS=1), so a core
# stays free; the shipped student's run: see docs/training.md (distilled student).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/recipe_common.sh
ROOT=${1:-/tmp/struct2depth-synth}
OUT=${2:-runs/distill-dec050}
RAW=${3:-../shared/data/kitti-raw-train}
STEPS=${4:-2600}
LIMIT=${5:-0}
EXPORT=${6:-$OUT/student.safetensors}
STOP_AT=${7:-1500}  # the shipped file: the 2,600-step schedule stopped at step 1,500
prepare_streets "$ROOT"
python -m vo.cli.distill --teacher vo/checkpoints/struct2depth_synth.safetensors --out "$OUT" \
  --synth-root "$ROOT" --raw-root "$RAW" --width 1 --decoder-width 0.5 --steps "$STEPS" --batch 4 --lr 5e-4 \
  --grad-weight 1 --real-fraction 0.4 --seed 0 --time-limit-s "$LIMIT" --stop-at "$STOP_AT" --threads 1 \
  --export "$EXPORT"
