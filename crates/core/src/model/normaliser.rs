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
//!
//! With the logarithmic encoding (`log_scale`, for positive states whose
//! actions are their increments, such as populations) the affine map acts on
//! `ln s` and on the log-ratio `ln((s + a) / s)` of each action: an error of
//! the network is then relative, so a population of 0.05 is predicted as
//! carefully as one of 2, and a decoded action never makes a state negative.

use serde::{Deserialize, Serialize};

use crate::dataset::WindowedDataset;

/// Smallest standard deviation treated as a real spread.
const MIN_STD: f32 = 1e-6;

/// Smallest state value the logarithmic encoding takes the log of: smaller
/// (or non-positive) inputs are encoded as this value instead of `-inf`/NaN.
const LOG_FLOOR: f32 = 1e-6;

/// Largest decoded log-ratio: keeps `exp` finite for any network output.
const MAX_LOG_RATIO: f32 = 20.0;

/// Whether `v` is a positive finite number (false for NaN).
fn is_positive(v: f32) -> bool {
    v.is_finite() && v > 0.0
}

/// `ln` of a state value as the logarithmic encoding sees it.
fn log_of(v: f32) -> f32 {
    v.max(LOG_FLOOR).ln()
}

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
    /// Logarithmic encoding (see the module documentation and
    /// `ModelConfig::log_encoding`): every statistic above is of `ln s` and of
    /// the actions' log-ratios.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub log_scale: bool,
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
            log_scale: false,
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
        Self::fit_encoded(data, reference, false)
    }

    /// Statistics of a training set under the logarithmic encoding. Every
    /// action must be the increment of the state component with its index,
    /// and every state and every next state `s + a` of `data` positive.
    pub fn fit_log(data: &WindowedDataset) -> Result<Self, String> {
        let (s, a) = (data.state_dim, data.action_dim);
        if s != a {
            return Err(format!(
                "the logarithmic encoding needs one action per state component (increments), got {a} actions for {s} states"
            ));
        }
        if let Some(v) = data.histories.iter().find(|v| !is_positive(**v)) {
            return Err(format!("the logarithmic encoding needs positive states, the training set has {v}"));
        }
        for i in 0..data.len() {
            let current = &data.history(i)[(data.history_len - 1) * s..];
            if let Some((v, d)) = current.iter().zip(data.action(i)).find(|(v, d)| !is_positive(**v + **d)) {
                return Err(format!(
                    "the logarithmic encoding needs positive next states, training example {i} goes from {v} to {}",
                    v + d
                ));
            }
        }
        Ok(Self::fit_encoded(data, Vec::new(), true))
    }

    fn fit_encoded(data: &WindowedDataset, reference: Vec<Option<usize>>, log_scale: bool) -> Self {
        let (s, a) = (data.state_dim, data.action_dim);
        let mut shell = Self { action_reference: reference, log_scale, ..Self::identity(s, a) };
        let (state_mean, state_std) =
            (0..s).map(|i| mean_std(data.histories.iter().map(|&v| shell.state_feature(v)), s, i)).unzip();
        shell.state_mean = state_mean;
        shell.state_std = state_std;
        let mut offsets = Vec::with_capacity(data.actions.len());
        for i in 0..data.len() {
            let current = &data.history(i)[(data.history_len - 1) * s..];
            for (k, &v) in data.action(i).iter().enumerate() {
                offsets.push(shell.action_offset(k, v, current));
            }
        }
        let (action_mean, action_std) = (0..a).map(|i| mean_std(offsets.iter().copied(), a, i)).unzip();
        shell.action_mean = action_mean;
        shell.action_std = action_std;
        shell
    }

    /// What action component `k` is normalised from: the action itself, its
    /// difference to the reference state component, or its log-ratio.
    fn action_offset(&self, k: usize, action: f32, current_state: &[f32]) -> f32 {
        if self.log_scale {
            let s = current_state.get(k).copied().unwrap_or(1.0);
            log_of(s + action) - log_of(s)
        } else {
            action - self.reference_value(k, current_state)
        }
    }

    /// A state component as the networks' encoding sees it before scaling.
    fn state_feature(&self, v: f32) -> f32 {
        if self.log_scale { log_of(v) } else { v }
    }

    /// The state the encoding maps to zero (the training mean): a typical
    /// input, for smoke tests.
    pub fn typical_state(&self) -> Vec<f32> {
        self.state_mean.iter().map(|&m| if self.log_scale { m.exp() } else { m }).collect()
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
                    let d =
                        (self.state_feature(window[k * s + j]) - self.state_feature(window[(k - 1) * s + j])) as f64;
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
                    out.extend(
                        state
                            .iter()
                            .zip(prev)
                            .zip(&self.delta_std)
                            .map(|((v, p), d)| (self.state_feature(*v) - self.state_feature(*p)) / d),
                    );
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
            _ if config.log_encoding != self.log_scale => Err(format!(
                "the model {} the logarithmic encoding but its normalisation {}",
                if config.log_encoding { "uses" } else { "does not use" },
                if self.log_scale { "is logarithmic" } else { "is not" }
            )),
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
        if self.log_scale && (state_dim != action_dim || self.action_reference.iter().any(Option::is_some)) {
            return Err(
                "the logarithmic encoding needs one increment action per state component and no action reference"
                    .into(),
            );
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
            *v = (self.state_feature(*v) - m) / s;
        }
    }

    /// Normalises one action in place, given the state it follows.
    pub fn normalise_action(&self, action: &mut [f32], current_state: &[f32]) {
        for (k, v) in action.iter_mut().enumerate() {
            *v = (self.action_offset(k, *v, current_state) - self.action_mean[k]) / self.action_std[k];
        }
    }

    /// Maps one normalised action back to physical units in place, given the
    /// state it follows.
    pub fn denormalise_action(&self, action: &mut [f32], current_state: &[f32]) {
        for (k, v) in action.iter_mut().enumerate() {
            let offset = *v * self.action_std[k] + self.action_mean[k];
            *v = if self.log_scale {
                // s' = s exp(u) > 0; a floored state decodes from the floor.
                let s = current_state.get(k).copied().unwrap_or(1.0);
                s.max(LOG_FLOOR) * offset.min(MAX_LOG_RATIO).exp() - s
            } else {
                offset + self.reference_value(k, current_state)
            };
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
    #[test]
    fn log_encoding_is_relative_round_trips_and_keeps_states_positive() {
        // Two positive components; action k is the increment of state k.
        let mut data = WindowedDataset::new(2, 2, 2);
        data.push(&[1.0, 2.0, 2.0, 4.0], &[2.0, -2.0]);
        data.push(&[0.1, 0.2, 0.2, 0.4], &[0.2, -0.2]);
        let n = Normaliser::fit_log(&data).unwrap();
        assert!(n.log_scale);
        // Both examples double state 0 and halve state 1: the same log-ratio,
        // so the action statistics have no spread (std 1 by the MIN_STD rule).
        assert!((n.action_mean[0] - 2f32.ln()).abs() < 1e-6, "{:?}", n.action_mean);
        assert!((n.action_mean[1] + 2f32.ln()).abs() < 1e-6);
        let mut small = [0.2f32, -0.2];
        let mut large = [2.0f32, -2.0];
        n.normalise_action(&mut small, &[0.2, 0.4]);
        n.normalise_action(&mut large, &[2.0, 4.0]);
        assert!(small.iter().zip(&large).all(|(a, b)| (a - b).abs() < 1e-6), "{small:?} {large:?}");
        let mut back = small;
        n.denormalise_action(&mut back, &[0.2, 0.4]);
        assert!((back[0] - 0.2).abs() < 1e-6 && (back[1] + 0.2).abs() < 1e-6, "{back:?}");
        // Any network output decodes to a finite action that keeps the state positive.
        for v in [-1e6f32, -30.0, 0.0, 30.0, 1e6] {
            let mut a = [v, v];
            n.denormalise_action(&mut a, &[0.5, 1e-9]);
            assert!(a.iter().all(|x| x.is_finite()), "{a:?}");
            assert!(0.5 + a[0] >= 0.0 && 1e-9 + a[1] >= 0.0, "{a:?}");
        }
        // Non-positive inputs encode as the floor, not as NaN.
        let mut out = Vec::new();
        n.encode_state(&[0.0, -3.0], None, &mut out);
        assert!(out.iter().all(|v| v.is_finite()));
        // The typical state is the geometric mean of the training states.
        let typical = n.typical_state();
        assert!((typical[0] - (1.0f32 * 2.0 * 0.1 * 0.2).powf(0.25)).abs() < 1e-5, "{typical:?}");

        let config = crate::config::ModelConfig { log_encoding: true, ..crate::config::ModelConfig::toy() };
        assert!(n.validate_for(&config).is_ok());
        assert!(n.validate_for(&crate::config::ModelConfig::toy()).is_err());
        assert!(Normaliser::fit(&data).validate_for(&config).is_err());
        assert!(n.validate(2, 1).is_err());
        let referenced = Normaliser { action_reference: vec![Some(0), None], ..n };
        assert!(referenced.validate(2, 2).unwrap_err().contains("logarithmic"));
    }

    #[test]
    fn log_encoding_refuses_data_it_cannot_encode() {
        let mut negative = WindowedDataset::new(2, 2, 1);
        negative.push(&[1.0, -1.0], &[0.0, 0.0]);
        assert!(Normaliser::fit_log(&negative).unwrap_err().contains("positive states"));
        let mut crossing = WindowedDataset::new(2, 2, 1);
        crossing.push(&[1.0, 1.0], &[-2.0, 0.0]);
        assert!(Normaliser::fit_log(&crossing).unwrap_err().contains("positive next states"));
        let mut absolute = WindowedDataset::new(2, 1, 1);
        absolute.push(&[1.0, 1.0], &[0.5]);
        assert!(Normaliser::fit_log(&absolute).unwrap_err().contains("one action per state"));
    }
}
