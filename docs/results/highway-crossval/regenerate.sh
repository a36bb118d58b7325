#!/usr/bin/env bash
# Regenerates docs/results/highway-crossval.md and its figures from the per-fold
# models in study-models/highway/crossval/ (about 10 minutes on one core). Run from the
# repository root. `--retrain` first re-creates those models (about 225
# CPU-minutes): per fold, the shipped fine-tuning recipe and the three other
# candidate recipes of the nested selection from the shipped simulated
# pre-training, and the three trained baselines fine-tuned from their
# simulated stage (that stage never sees real data, so every fold starts from
# the same one; put its checkpoints in runs/baselines/{p-mlp,p-lstm}/pretrain by
# running the README's train-baseline commands first).
set -euo pipefail
FOLDS=5
if [[ "${1:-}" == "--retrain" ]]; then
  shift
  for k in $(seq 1 $FOLDS); do
    out=study-models/highway/crossval/fold-$k
    cargo run --release --bin gantrack-train -- highway-train --phase finetune \
      --init-model study-models/highway/pretrained --run-dir runs/crossval/fold-$k/proposed \
      --iterations 10000 --lr 1e-4 --seed 4 --eval-every 100 --generator-average 0.999 \
      --select-by-rollout --fold $k/$FOLDS --export $out/proposed --quiet \
      --card-note "cross-validation fold $k of $FOLDS (the shipped fine-tuning recipe: 10,000 iterations at lr 1e-4, gamma 0.1, seed 4, generator average 0.999, snapshot by the rollout selection score on the fold's validation windows)"
    # The other candidates of the nested selection: the recipes the shipped one
    # was chosen from (on the shipped split's validation windows).
    for name in s3-avg999 s3-avg995 s4-noavg; do
      case $name in
        s3-avg999) extra=(--seed 3 --generator-average 0.999); desc="seed 3, generator average 0.999";;
        s3-avg995) extra=(--seed 3 --generator-average 0.995); desc="seed 3, generator average 0.995";;
        s4-noavg) extra=(--seed 4); desc="seed 4, no generator average";;
      esac
      cargo run --release --bin gantrack-train -- highway-train --phase finetune \
        --init-model study-models/highway/pretrained --run-dir runs/crossval/fold-$k/$name \
        --iterations 10000 --lr 1e-4 --eval-every 100 "${extra[@]}" \
        --select-by-rollout --fold $k/$FOLDS --export $out/candidates/$name --quiet \
        --card-note "cross-validation fold $k of $FOLDS, nested-selection candidate $name (10,000 iterations at lr 1e-4, gamma 0.1, $desc, snapshot by the rollout selection score on the fold's validation windows)"
    done
    for kind in p-mlp p-lstm; do
      mkdir -p runs/crossval/fold-$k/baselines/$kind
      cp -r runs/baselines/$kind/pretrain runs/crossval/fold-$k/baselines/$kind/
    done
    cargo run --release --bin gantrack-train -- train-baseline --kind gmr,p-mlp --fold $k/$FOLDS \
      --run-dir runs/crossval/fold-$k/baselines --out $out
    cargo run --release --bin gantrack-train -- train-baseline --kind p-lstm --pretrain-iterations 30000 \
      --finetune-iterations 5000 --fold $k/$FOLDS --run-dir runs/crossval/fold-$k/baselines --out $out
  done
fi
args=()
for k in $(seq 1 $FOLDS); do
  d=study-models/highway/crossval/fold-$k
  args+=(--fold-candidate "seed 4, average 0.999 (shipped)=$d/proposed"
    --fold-candidate "seed 3, average 0.999=$d/candidates/s3-avg999"
    --fold-candidate "seed 3, average 0.995=$d/candidates/s3-avg995"
    --fold-candidate "seed 4, no average=$d/candidates/s4-noavg"
    --fold-baseline gmr=$d/gmr --fold-baseline p-mlp=$d/p-mlp --fold-baseline p-lstm=$d/p-lstm)
done
cargo run --release --bin gantrack-train -- highway-crossval "${args[@]}" \
  --pretrained-model study-models/highway/pretrained --cam models/highway/baselines/cam \
  --note "Why: the shipped split has 5 real lane-change test cases, and a verdict on 5 cases moves with the case draw (the per-fold table below shows single folds flipping it). Here all 27 real lane-change cases and 653 lane-keeping cases are test cases once." \
  --note "Proposed (nested): four candidate fine-tuning recipes were run once per fold from the shipped simulated pre-training (study-models/highway/pretrained), each highway-train --phase finetune --iterations 10000 --lr 1e-4 --select-by-rollout --fold K/5 with: seed 4 and generator average 0.999 (the shipped recipe), seed 3 and average 0.999, seed 3 and average 0.995, seed 4 without the average. These are the recipes the shipped one was chosen from, on the shipped split's validation windows USA_US101-12, -18, -27, -3 and -8, which are test windows of folds 5, 2, 4, 4 and 3 here. Each fold takes the candidate with the lowest selection score on its own validation windows (split off the other folds), so the choice among these recipes is re-made without the fold's test windows. A 5,000-iteration variant of a recipe is the first half of its 10,000-iteration run (constant learning rate, batches seeded by iteration), so its validation score is never lower and the choice would not take it. Not re-made here: the state-change inputs and the simulated pre-training, fixed before (the pre-training's snapshot was chosen on simulated validation scenes), and the previous one-step-selection recipe, which records no rollout score (it scored 1.92 on the shipped validation windows against 1.47-1.66 for these). Each fine-tune took about 10 minutes with two jobs on the 2-core machine (logs under docs/results/highway-crossval/runs/)." \
  --note "Baselines (per fold): GMR, P-MLP and P-LSTM with the shipped baselines' recipes (train-baseline --fold K/5: GMR refitted by EM on the fold's training windows from its simulated fit; P-MLP 10,000 and P-LSTM 5,000 fine-tuning iterations from the shipped simulated pre-training checkpoints, snapshot by the one-step MAE on the fold's validation windows). CAM and Proposed (sim only) never see real data, so one model serves every fold." \
  "$@"
