#!/usr/bin/env bash
# Regenerates docs/results/highway.md and its figures from the shipped models
# (about 6 minutes on one core). Run from the repository root.
set -euo pipefail
${GANTRACK_TRAIN:-cargo run --release --bin gantrack-train --} highway-study \
  --model models/highway --pretrained-model study-models/highway/pretrained \
  --baseline cam=models/highway/baselines/cam --baseline gmr=models/highway/baselines/gmr \
  --baseline p-mlp=models/highway/baselines/p-mlp --baseline p-lstm=models/highway/baselines/p-lstm \
  --extra-model "Proposed (one-step selection)=study-models/highway/one-step-selection" \
  --extra-model "Proposed (paper inputs)=study-models/highway/paper-inputs" \
  --extra-baseline "P-MLP (state changes)=study-models/highway/baselines/p-mlp-deltas" \
  --extra-baseline "P-LSTM (state changes)=study-models/highway/baselines/p-lstm-deltas" \
  --curve "pre-training (simulated, lr 1e-4; shipped)=docs/results/highway/runs/pretrain" \
  --curve "fine-tuning (real, averaged, by rollout, seed 4; shipped)=docs/results/highway/runs/finetune-average" \
  --curve "fine-tuning (real, not averaged, by rollout, seed 4; not chosen)=docs/results/highway/runs/finetune-plain-by-rollout" \
  --curve "fine-tuning from the averaged pre-training (real, seed 4; not chosen)=docs/results/highway/runs/averaged-pretrain-finetune" \
  --curve "averaged pre-training (simulated, by rollout; not chosen)=docs/results/highway/runs/averaged-pretrain" \
  --curve "fine-tuning (real, lr 1e-4, one-step selection; previous)=docs/results/highway/runs/finetune" \
  --curve "fine-tuning (real, lr 3e-4; not chosen)=docs/results/highway/runs/finetune-lr3e-4" \
  --curve "paper inputs: pre-training (simulated, lr 1e-4)=docs/results/highway/runs/paper-inputs-pretrain" \
  --curve "paper inputs: fine-tuning (real, lr 3e-4)=docs/results/highway/runs/paper-inputs-finetune" \
  --note "Proposed: the core G and D with state-change inputs (ModelConfig::input_deltas: each window position also carries its change since the previous one, scaled by its RMS on the training set, zero at the window start; not in the paper). Pre-trained 30,000 iterations on simulated scenes (lr 1e-4, γ 0.1, batch 64, seed 1), fine-tuned 10,000 iterations on the 7 real training windows (lr 1e-4, γ 0.1, seed 4) with an exponential moving average of the generator's weights (decay 0.999; not in the paper), the snapshot chosen by its rollout errors on the real validation windows (highway-train --select-by-rollout: the mean over lane keeping and lane change of the centre and surrounding MAE at 1-5 s, 20 samples, all 4 validation lane changes and 40 lane-keeping cases); the paper ran 100,000 iterations." \
  --note "How the fine-tuning was chosen, on the real validation windows only (best rollout selection score of each run, m): the previous recipe (5,000 iterations, seed 3, snapshot by one-step MAE at iteration 4,600) 1.92 at that iteration in a re-run of the recipe with the score on; by rollout without the average 1.82 (5,000, seed 3), 1.66 (10,000, seed 3), 1.66 (10,000, seed 4); with the average 1.60 (decay 0.995, 5,000), 1.54 (0.995, 10,000), 1.54 (0.999, 10,000, seed 3), 1.47 (0.999, 10,000, seed 4; shipped); from a second pre-training that also averaged and chose by rollout 1.48 / 1.47 (seeds 3 / 4), within the score's 0.01-0.02 noise between evaluations, so the simpler recipe on the existing pre-trained model was kept. Drawing lane-change windows 5 or 10 times as often (--lane-change-weight) with the shipped recipe (seed 4) scored 1.87 and 1.87: worse, not shipped. Without the average the score jumps between about 1.7 and 3.5 from one evaluation to the next (the rollout curves below)." \
  --note "Proposed (one-step selection): the previously shipped model: the same pre-training, fine-tuned 5,000 iterations (lr 1e-4, seed 3) without the average, snapshot by the one-step validation MAE. Drawing lane-change windows 5 or 10 times as often in fine-tuning (--lane-change-weight) was tried with that recipe and was not better on the validation lane changes." \
  --note "Proposed (paper inputs): an earlier shipped model with the paper's inputs only (same schedule, fine-tuned at lr 3e-4, chosen on the real validation windows among lr 1e-4 x 3,000, lr 3e-4 x 5,000 and a second pre-training at lr 3e-4 x 25,000)." \
  --note "Baselines: GMR (8 components, EM on 3-step history + action), P-MLP (100,000 + 10,000 iterations), P-LSTM (30,000 + 5,000 iterations), all with the same relative action normalisation and RMSProp lr 1e-4, snapshots by the one-step validation MAE and no weight average (the proposed model's averaging and rollout selection were not given to them); CAM needs no training. The paper's baselines see the same history windows, without the state-change encoding; P-MLP (state changes) and P-LSTM (state changes) are the same baselines trained with it (train-baseline --input-deltas), so the encoding's effect can be told apart from the adversarial model's." \
  --note "Only 4 real lane-change cases fall in this split's test windows; docs/results/highway-crossval.md cross-validates the same recipes over all 22 real windows (5 folds by window, all 27 real lane-change cases of the case rule it was run with tested once) with paired bootstrap intervals against CAM." \
  "$@"
