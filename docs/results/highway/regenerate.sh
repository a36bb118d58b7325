#!/usr/bin/env bash
# Regenerates docs/results/highway.md and its figures from the shipped models
# (about 4 minutes on one core). Run from the repository root.
set -euo pipefail
cargo run --release --bin gantrack-train -- highway-study \
  --model models/highway --pretrained-model models/highway/pretrained \
  --baseline cam=models/highway/baselines/cam --baseline gmr=models/highway/baselines/gmr \
  --baseline p-mlp=models/highway/baselines/p-mlp --baseline p-lstm=models/highway/baselines/p-lstm \
  --curve "pre-training (simulated, lr 1e-4)=docs/results/highway/runs/pretrain" \
  --curve "fine-tuning (real, lr 3e-4; shipped)=docs/results/highway/runs/finetune" \
  --curve "fine-tuning (real, lr 1e-4; not chosen)=docs/results/highway/runs/finetune-lr1e-4" \
  --curve "pre-training (simulated, lr 3e-4; not chosen)=docs/results/highway/runs/pretrain-lr3e-4" \
  --note "Proposed: pre-trained 30,000 iterations on simulated scenes (lr 1e-4, γ 0.1, batch 64), fine-tuned 5,000 iterations on the 7 real training windows (lr 3e-4, γ 0.1); the paper ran 100,000 iterations." \
  --note "Settings were chosen on the real validation windows (gantrack-train highway-study --on-validation) among: fine-tuning at lr 1e-4 x 3,000 and lr 3e-4 x 5,000 iterations, and a second pre-training at lr 3e-4 x 25,000 iterations (better on simulated validation, worse on real validation after fine-tuning). The test windows were scored once, by this command." \
  --note "Baselines: GMR (8 components, EM on 3-step history + action), P-MLP (100,000 + 10,000 iterations), P-LSTM (30,000 + 5,000 iterations), all with the same relative action normalisation and RMSProp lr 1e-4; CAM needs no training." \
  "$@"
