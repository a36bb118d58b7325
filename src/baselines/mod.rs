//! Baseline predictors (CAM, GMR, P-MLP, P-LSTM) with the same inputs and outputs as the generator.
