#!/usr/bin/env bash
# Trains the pedestrian models of docs/results/eth-ucy.md one after another
# (about an hour each on a shared 2-core machine): the five benchmark models,
# one per leave-one-out split, into study-models/eth-ucy/<split>. SPLITS=all
# trains the served model on every scene's training files into
# models/pedestrian (shipped with 6,000 iterations: SPLITS=all bash
# docs/results/eth-ucy/train.sh --iterations 6000 --eval-every 500
# --checkpoint-every 500; its validation figures beside constant velocity are
# in the README). Each run is
# seeded and checkpointed in runs/eth-ucy/<split>; run this script again after
# an interruption and it resumes where it stopped (finished runs are skipped).
# Run from the repository root; extra arguments go to every eth-ucy-train call.
set -euo pipefail
# GANTRACK_TRAIN_BIN: a frozen copy of the binary, so that rebuilding the
# working tree while the runs go on does not change the later runs.
bin=${GANTRACK_TRAIN_BIN:-target/release/gantrack-train}
if [ -z "${GANTRACK_TRAIN_BIN:-}" ]; then cargo build --release --bin gantrack-train; fi
for split in ${SPLITS:-eth hotel univ zara1 zara2}; do
  if [ "$split" = all ]; then out=models/pedestrian; else out=study-models/eth-ucy/$split; fi
  run=runs/eth-ucy/$split
  if [ -f "$out/card.json" ]; then echo "$split: $out exists, skipped"; continue; fi
  resume=()
  if [ -f "$run/checkpoint.safetensors" ]; then resume=(--resume); fi
  echo "$split: training into $run, exporting to $out"
  "$bin" eth-ucy-train --split "$split" --run-dir "$run" --export "$out" --quiet "${resume[@]}" "$@"
  mkdir -p docs/results/eth-ucy/runs/"$split"
  cp "$run/eval.jsonl" docs/results/eth-ucy/runs/"$split"/eval.jsonl
done
