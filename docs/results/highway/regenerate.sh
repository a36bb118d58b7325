#!/usr/bin/env bash
# Regenerates docs/results/highway.md and its figures from the shipped models
# (about 5 minutes on one core). Run from the repository root.
set -euo pipefail
cargo run --release --bin gantrack-train -- highway-study \
  --model models/highway --pretrained-model models/highway/pretrained \
  --baseline cam=models/highway/baselines/cam --baseline gmr=models/highway/baselines/gmr \
  --baseline p-mlp=models/highway/baselines/p-mlp --baseline p-lstm=models/highway/baselines/p-lstm \
  --extra-model "Proposed (paper inputs)=models/highway/paper-inputs" \
  --extra-baseline "P-MLP (state changes)=models/highway/baselines/p-mlp-deltas" \
  --extra-baseline "P-LSTM (state changes)=models/highway/baselines/p-lstm-deltas" \
  --curve "pre-training (simulated, lr 1e-4; shipped)=docs/results/highway/runs/pretrain" \
  --curve "fine-tuning (real, lr 1e-4; shipped)=docs/results/highway/runs/finetune" \
  --curve "fine-tuning (real, lr 3e-4; not chosen)=docs/results/highway/runs/finetune-lr3e-4" \
  --curve "paper inputs: pre-training (simulated, lr 1e-4)=docs/results/highway/runs/paper-inputs-pretrain" \
  --curve "paper inputs: fine-tuning (real, lr 3e-4)=docs/results/highway/runs/paper-inputs-finetune" \
  --note "Proposed: the core G and D with state-change inputs (ModelConfig::input_deltas: each window position also carries its change since the previous one, scaled by its RMS on the training set, zero at the window start; not in the paper). Pre-trained 30,000 iterations on simulated scenes (lr 1e-4, γ 0.1, batch 64, seed 1), fine-tuned 5,000 iterations on the 7 real training windows (lr 1e-4, γ 0.1, seed 3); the paper ran 100,000 iterations." \
  --note "The fine-tuning learning rate was chosen on the real validation windows by the best one-step validation MAE: 0.00596 at lr 1e-4 against 0.00772 at lr 3e-4 (the paper-inputs model reached 0.0918). Drawing lane-change windows 5 or 10 times as often in fine-tuning (--lane-change-weight) was tried and judged on the real validation windows (highway-study --on-validation): not better for the lane-change centre car (weight 10: 0.18 / 0.87 m at 1 / 2 s against 0.21 / 0.95 m, but 5.63 m against 5.04 m at 5 s), so not shipped. The test windows were scored once, by this command." \
  --note "Proposed (paper inputs): the previously shipped model with the paper's inputs only (same schedule, fine-tuned at lr 3e-4, chosen on the real validation windows among lr 1e-4 x 3,000, lr 3e-4 x 5,000 and a second pre-training at lr 3e-4 x 25,000)." \
  --note "Baselines: GMR (8 components, EM on 3-step history + action), P-MLP (100,000 + 10,000 iterations), P-LSTM (30,000 + 5,000 iterations), all with the same relative action normalisation and RMSProp lr 1e-4; CAM needs no training. The paper's baselines see the same history windows, without the state-change encoding; P-MLP (state changes) and P-LSTM (state changes) are the same baselines trained with it (train-baseline --input-deltas), so the encoding's effect can be told apart from the adversarial model's." \
  "$@"
