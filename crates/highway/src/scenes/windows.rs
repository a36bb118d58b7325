//! The windowed training data made of cases.

use gantrack_core::dataset::WindowedDataset;
use gantrack_core::systems::highway::{ACTION_DIM, CASE_STEPS, CURRENT_STEP, HISTORY_STEPS, STATE_DIM};

use super::{Manoeuvre, SceneCase, SceneError};

/// Training examples from cases: one per prediction step. For each case and each
/// `t` in `CURRENT_STEP..CASE_STEPS - 1`, the window is the `history_len` states
/// ending at `t` (true states, also inside the future part) and the action is the
/// one taken at `t`. `history_len` must be in `1..=HISTORY_STEPS`.
pub fn to_windowed(cases: &[SceneCase], history_len: usize) -> Result<WindowedDataset, SceneError> {
    if !(1..=HISTORY_STEPS).contains(&history_len) {
        return Err(SceneError::InvalidConfig("history_len must be in 1..=HISTORY_STEPS"));
    }
    let mut data = WindowedDataset::new(STATE_DIM, ACTION_DIM, history_len);
    for case in cases {
        for t in CURRENT_STEP..CASE_STEPS - 1 {
            let window = &case.states[(t + 1 - history_len) * STATE_DIM..(t + 1) * STATE_DIM];
            data.push(window, &case.action(t));
        }
    }
    Ok(data)
}

/// Sampling weights for the examples [`to_windowed`] makes of `cases`: every
/// window of a lane-change case gets `lane_change_weight`, of a lane-keeping
/// case 1.
pub fn lane_change_weights(cases: &[SceneCase], lane_change_weight: f32) -> Vec<f32> {
    let per_case = CASE_STEPS - 1 - CURRENT_STEP;
    cases
        .iter()
        .flat_map(|case| {
            let w = if case.label == Manoeuvre::LaneKeeping { 1.0 } else { lane_change_weight };
            std::iter::repeat_n(w, per_case)
        })
        .collect()
}
