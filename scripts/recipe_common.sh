# Sourced by the training recipes (scripts/train_shipped.sh, scripts/train_real.sh,
# scripts/distill.sh) from the repository root, after their `cd` there.

# prepare_streets ROOT: the synthetic streets generated once into ROOT
# (scripts/synth_streets.sh), then one OpenMP thread unless OMP_NUM_THREADS is set.
prepare_streets() {
  bash scripts/synth_streets.sh "$1"
  export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
}

# train_stage1 ROOT OUT STEPS: stage 1 (configs/shipped.json: supervised + self-supervised on
# the synthetic train1-12 under ROOT) into OUT/stage1, resumed when it has a last.safetensors.
train_stage1() {
  local resume=""; [ -f "$2/stage1/last.safetensors" ] && resume="--resume"
  vo-train --config configs/shipped.json --data-root "$1" \
    --sequences train1,train2,train3,train4,train5,train6,train7,train8,train9,train10,train11,train12 --out "$2/stage1" \
    --steps "$3" $resume
}
