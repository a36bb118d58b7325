//! Per-component affine normalisation of states and actions.
//!
//! The networks see `(value - mean) / std`. Statistics come from the training
//! set and are stored in the model card, so a loaded model normalises exactly
//! as it was trained. Components with (near) zero spread, such as presence
//! flags that never change, get `std = 1` so they pass through unscaled.
//!
//! An action component with a reference state component (see
//! `DynamicSystem::action_reference`) is normalised as
//! `(action - state[ref] - mean) / std` with the statistics of that difference:
//! a next velocity of 25 m/s is learnt as a change of a few cm/s, not as a
//! value spread over the whole data set's range of speeds.

use serde::{Deserialize, Serialize};

use crate::train::dataset::WindowedDataset;

/// Smallest standard deviation treated as a real spread.
const MIN_STD: f32 = 1e-6;

/// Mean and standard deviation per state and action component.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normaliser {
    /// Mean of each state component.
    pub state_mean: Vec<f32>,
    /// Standard deviation of each state component.
    pub state_std: Vec<f32>,
    /// Mean of each action component.
    pub action_mean: Vec<f32>,
    /// Standard deviation of each action component.
    pub action_std: Vec<f32>,
    /// For each action component, the state component it is taken relative to
    /// (empty: every action absolute). Statistics above are of the differences.
    #[serde(default)]
    pub action_reference: Vec<Option<usize>>,
    /// Root-mean-square change of each state component between consecutive
    /// window positions; empty when the model does not take state changes as
    /// inputs (see `ModelConfig::input_deltas`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub delta_std: Vec<f32>,
}

fn mean_std(values: impl Iterator<Item = f32> + Clone, dim: usize, index: usize) -> (f32, f32) {
    let mut n = 0f64;
    let mut sum = 0f64;
    let mut sum_sq = 0f64;
    for v in values.skip(index).step_by(dim) {
        let v = v as f64;
        n += 1.0;
        sum += v;
        sum_sq += v * v;
    }
    if n == 0.0 {
        return (0.0, 1.0);
    }
    let mean = sum / n;
    let var = (sum_sq / n - mean * mean).max(0.0);
    let std = var.sqrt() as f32;
    (mean as f32, if std < MIN_STD { 1.0 } else { std })
}

impl Normaliser {
    /// The identity map for the given sizes.
    pub fn identity(state_dim: usize, action_dim: usize) -> Self {
        Self {
            state_mean: vec![0.0; state_dim],
            state_std: vec![1.0; state_dim],
            action_mean: vec![0.0; action_dim],
            action_std: vec![1.0; action_dim],
            action_reference: Vec::new(),
            delta_std: Vec::new(),
        }
    }

    /// Statistics of a training set (states over every window position),
    /// every action absolute.
    pub fn fit(data: &WindowedDataset) -> Self {
        Self::fit_with_reference(data, Vec::new())
    }

    /// Statistics of a training set with actions relative to the current
    /// state's `reference` components (see the module documentation).
    pub fn fit_with_reference(data: &WindowedDataset, reference: Vec<Option<usize>>) -> Self {
        let (s, a) = (data.state_dim, data.action_dim);
        let (state_mean, state_std) = (0..s).map(|i| mean_std(data.histories.iter().copied(), s, i)).unzip();
        let mut shell = Self {
            state_mean,
            state_std,
            action_mean: vec![0.0; a],
            action_std: vec![1.0; a],
            action_reference: reference,
            delta_std: Vec::new(),
        };
        let mut offsets = Vec::with_capacity(data.actions.len());
        for i in 0..data.len() {
            let current = &data.history(i)[(data.history_len - 1) * s..];
            for (k, &v) in data.action(i).iter().enumerate() {
                offsets.push(v - shell.reference_value(k, current));
            }
        }
        let (action_mean, action_std) = (0..a).map(|i| mean_std(offsets.iter().copied(), a, i)).unzip();
        shell.action_mean = action_mean;
        shell.action_std = action_std;
        shell
    }

    /// Adds the scale of state changes between consecutive window positions
    /// of `data` (root mean square, so a zero change stays zero).
    pub fn with_deltas(mut self, data: &WindowedDataset) -> Self {
        let (s, h) = (data.state_dim, data.history_len);
        let mut sum_sq = vec![0f64; s];
        let mut count = 0f64;
        for i in 0..data.len() {
            let window = data.history(i);
            for k in 1..h {
                for (j, acc) in sum_sq.iter_mut().enumerate() {
                    let d = (window[k * s + j] - window[(k - 1) * s + j]) as f64;
                    *acc += d * d;
                }
                count += 1.0;
            }
        }
        self.delta_std = sum_sq
            .iter()
            .map(|&q| {
                let rms = if count > 0.0 { (q / count).sqrt() as f32 } else { 0.0 };
                if rms < MIN_STD { 1.0 } else { rms }
            })
            .collect();
        self
    }

    /// Whether encoded states carry their change (`delta_std` is set).
    pub fn has_deltas(&self) -> bool {
        !self.delta_std.is_empty()
    }

    /// Appends the network's encoding of `state` to `out`: the normalised
    /// state, then (with deltas) its change since `previous` scaled by
    /// `delta_std`, zero when there is no previous position in the window.
    pub fn encode_state(&self, state: &[f32], previous: Option<&[f32]>, out: &mut Vec<f32>) {
        let start = out.len();
        out.extend_from_slice(state);
        self.normalise_state(&mut out[start..]);
        if self.has_deltas() {
            match previous {
                Some(prev) => {
                    out.extend(state.iter().zip(prev).zip(&self.delta_std).map(|((v, p), d)| (v - p) / d));
                }
                None => out.resize(start + 2 * state.len(), 0.0),
            }
        }
    }

    /// The value action component `k` is taken relative to (0 when absolute).
    fn reference_value(&self, k: usize, current_state: &[f32]) -> f32 {
        match self.action_reference.get(k) {
            Some(Some(j)) => current_state.get(*j).copied().unwrap_or(0.0),
            _ => 0.0,
        }
    }

    /// Number of state components.
    pub fn state_dim(&self) -> usize {
        self.state_mean.len()
    }

    /// Number of action components.
    pub fn action_dim(&self) -> usize {
        self.action_mean.len()
    }

    /// [`Normaliser::validate`] against a generator configuration, which also
    /// fixes whether state changes are part of the input.
    pub fn validate_for(&self, config: &crate::config::ModelConfig) -> Result<(), String> {
        self.validate(config.state_dim, config.action_dim)?;
        match (config.input_deltas, self.has_deltas()) {
            (true, false) => {
                Err("the model takes state changes as inputs but the normalisation has no delta_std".into())
            }
            (false, true) => Err("the normalisation has delta_std but the model does not take state changes".into()),
            _ => Ok(()),
        }
    }

    /// Checks sizes and that every value is finite and every std positive.
    pub fn validate(&self, state_dim: usize, action_dim: usize) -> Result<(), String> {
        if self.state_mean.len() != state_dim || self.state_std.len() != state_dim {
            return Err(format!(
                "state normalisation has {} components, model expects {state_dim}",
                self.state_mean.len()
            ));
        }
        if self.action_mean.len() != action_dim || self.action_std.len() != action_dim {
            return Err(format!(
                "action normalisation has {} components, model expects {action_dim}",
                self.action_mean.len()
            ));
        }
        if !self.delta_std.is_empty() && self.delta_std.len() != state_dim {
            return Err(format!(
                "state-change normalisation has {} components, model expects {state_dim}",
                self.delta_std.len()
            ));
        }
        let all = self
            .state_mean
            .iter()
            .chain(&self.state_std)
            .chain(&self.action_mean)
            .chain(&self.action_std)
            .chain(&self.delta_std);
        if all.clone().any(|v| !v.is_finite()) {
            return Err("normalisation contains a non-finite value".into());
        }
        if self.state_std.iter().chain(&self.action_std).chain(&self.delta_std).any(|&v| v <= 0.0) {
            return Err("normalisation has a non-positive standard deviation".into());
        }
        if !self.action_reference.is_empty() && self.action_reference.len() != action_dim {
            return Err(format!(
                "action reference has {} entries, model expects {action_dim}",
                self.action_reference.len()
            ));
        }
        if let Some(bad) = self.action_reference.iter().flatten().find(|&&j| j >= state_dim) {
            return Err(format!("action reference points at state component {bad} of {state_dim}"));
        }
        Ok(())
    }

    /// Normalises one state in place.
    pub fn normalise_state(&self, state: &mut [f32]) {
        for ((v, m), s) in state.iter_mut().zip(&self.state_mean).zip(&self.state_std) {
            *v = (*v - m) / s;
        }
    }

    /// Normalises one action in place, given the state it follows.
    pub fn normalise_action(&self, action: &mut [f32], current_state: &[f32]) {
        for (k, v) in action.iter_mut().enumerate() {
            *v = (*v - self.reference_value(k, current_state) - self.action_mean[k]) / self.action_std[k];
        }
    }

    /// Maps one normalised action back to physical units in place, given the
    /// state it follows.
    pub fn denormalise_action(&self, action: &mut [f32], current_state: &[f32]) {
        for (k, v) in action.iter_mut().enumerate() {
            *v = *v * self.action_std[k] + self.action_mean[k] + self.reference_value(k, current_state);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_normalises_to_zero_mean_unit_std_and_round_trips() {
        let mut data = WindowedDataset::new(2, 1, 2);
        data.push(&[1.0, 5.0, 3.0, 5.0], &[10.0]);
        data.push(&[5.0, 5.0, 7.0, 5.0], &[20.0]);
        let n = Normaliser::fit(&data);
        assert!((n.state_mean[0] - 4.0).abs() < 1e-6);
        assert!((n.state_std[0] - 5f32.sqrt()).abs() < 1e-5);
        // The constant component passes through with std 1.
        assert_eq!(n.state_std[1], 1.0);
        let mut a = [20.0f32];
        n.normalise_action(&mut a, &[3.0, 5.0]);
        assert!((a[0] - 1.0).abs() < 1e-6);
        n.denormalise_action(&mut a, &[3.0, 5.0]);
        assert!((a[0] - 20.0).abs() < 1e-5);
        assert!(n.validate(2, 1).is_ok());
        assert!(n.validate(3, 1).is_err());
    }

    #[test]
    fn state_changes_are_scaled_by_their_rms_and_zero_at_the_window_start() {
        // Component 0 moves by +2 per position, component 1 never moves.
        let mut data = WindowedDataset::new(2, 1, 3);
        data.push(&[0.0, 5.0, 2.0, 5.0, 4.0, 5.0], &[6.0]);
        let n = Normaliser::fit(&data).with_deltas(&data);
        assert!((n.delta_std[0] - 2.0).abs() < 1e-6, "{:?}", n.delta_std);
        assert_eq!(n.delta_std[1], 1.0);
        let mut out = Vec::new();
        n.encode_state(&[4.0, 5.0], Some(&[2.0, 5.0]), &mut out);
        n.encode_state(&[4.0, 5.0], None, &mut out);
        assert_eq!(&out[2..4], &[1.0, 0.0]);
        assert_eq!(out.len(), 8);
        assert_eq!(&out[6..8], &[0.0, 0.0]);
        assert_eq!(out[0], out[4]);

        let with = crate::config::ModelConfig {
            state_dim: 2,
            action_dim: 1,
            input_deltas: true,
            ..crate::config::ModelConfig::toy()
        };
        assert!(n.validate_for(&with).is_ok());
        assert!(Normaliser::fit(&data).validate_for(&with).is_err());
        let without = crate::config::ModelConfig { input_deltas: false, ..with };
        assert!(n.validate_for(&without).is_err());
        assert!(Normaliser { delta_std: vec![1.0], ..n }.validate(2, 1).is_err());
    }

    #[test]
    fn referenced_actions_are_normalised_as_changes() {
        // The action is the next value of state component 1, which moves by +/-0.1.
        let mut data = WindowedDataset::new(2, 1, 1);
        for (i, v) in [10.0f32, 20.0, 30.0, 40.0].iter().enumerate() {
            let step = if i % 2 == 0 { 0.1 } else { -0.1 };
            data.push(&[0.0, *v], &[v + step]);
        }
        let absolute = Normaliser::fit(&data);
        let relative = Normaliser::fit_with_reference(&data, vec![Some(1)]);
        assert!(absolute.action_std[0] > 10.0);
        assert!((relative.action_std[0] - 0.1).abs() < 1e-5, "{}", relative.action_std[0]);
        let mut a = [40.1f32];
        relative.normalise_action(&mut a, &[0.0, 40.0]);
        assert!((a[0] - 1.0).abs() < 1e-3, "{}", a[0]);
        relative.denormalise_action(&mut a, &[0.0, 40.0]);
        assert!((a[0] - 40.1).abs() < 1e-4);
        assert!(relative.validate(2, 1).is_ok());
        assert!(Normaliser { action_reference: vec![Some(5)], ..relative.clone() }.validate(2, 1).is_err());
    }
}
