#!/usr/bin/env bash
# The synthetic streets of the training recipes (scripts/train_shipped.sh, scripts/train_real.sh):
# train1-12 (300 frames) and the held-out test1 / test2 (150), each generated once into ROOT.
# The generator draws the same streets for the same seeds.
#   bash scripts/synth_streets.sh ROOT
set -euo pipefail
ROOT=$1
for spec in test1:101:mixed test2:102:lead train1:1:mixed train2:2:traffic train3:3:lead \
            train4:4:static train5:5:mixed train6:6:traffic train7:7:mixed train8:8:lead \
            train9:9:traffic train10:10:mixed train11:11:static train12:12:mixed; do
  IFS=: read -r name seed scenario <<<"$spec"
  frames=300; case $name in test*) frames=150;; esac
  if [ ! -f "$ROOT/poses/$name.txt" ]; then
    vo-synth "$name" --data-root "$ROOT" --frames "$frames" --seed "$seed" --scenario "$scenario" --size 416x128 --quiet
  fi
done
