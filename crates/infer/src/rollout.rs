//! The testing phase (paper Section III-B): sample next actions from the
//! generator and roll it forward autoregressively into K sampled multi-agent
//! futures.
//!
//! Two rollout modes:
//! - [`RolloutMode::SlidingWindow`], the paper's and the faithful one: at every
//!   step the generator sees exactly the last `history_len` states, each with
//!   its own noise draw that slides along with the window (as in the PyTorch
//!   reference). Because a window position keeps its state and noise, its LSTM
//!   input projection is computed once and cached; only the recurrence is re-run.
//! - [`RolloutMode::Carried`], a cheaper approximation: the LSTM state is carried
//!   from step to step and fed one new input per step, so after the first step
//!   the LSTM has seen more than `history_len` states. Its accuracy difference
//!   is measured in `docs/results/lotka-volterra.md`.
//!
//! All inputs and outputs are physical units; normalisation happens inside.

use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;

use crate::inference::{GeneratorWeights, InferenceError, RecurScratch};
use gantrack_core::config::{ModelConfig, NoiseKind};
use gantrack_core::model::normaliser::Normaliser;
use gantrack_core::systems::DynamicSystem;

/// Rows processed together: bounds the memory of the cached projections.
const CHUNK_ROWS: usize = 512;

/// How a rollout conditions each step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RolloutMode {
    /// Re-run the LSTM over the last `history_len` states at every step (faithful).
    #[default]
    SlidingWindow,
    /// Carry the LSTM state and feed one new state per step (approximation).
    Carried,
}

/// Errors of sampling and rollouts.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// Input of the wrong size or with non-finite values.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The network layer failed.
    #[error(transparent)]
    Inference(#[from] InferenceError),
}

/// Something that samples next actions for a batch of history windows: the
/// generator, or a baseline model. The filter and the evaluation go through this.
pub trait ActionSampler: Send + Sync {
    /// States per history window.
    fn history_len(&self) -> usize;
    /// State components.
    fn state_dim(&self) -> usize;
    /// Action components.
    fn action_dim(&self) -> usize;
    /// For `rows` windows `histories [rows, H, S]` (oldest first) writes one
    /// sampled next action per window into `out [rows, A]`.
    fn sample_actions(
        &self,
        histories: &[f32],
        rows: usize,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError>;

    /// Samples one future of `horizon` states per window by the sliding-window
    /// rollout, returning `[rows, horizon, S]`. The default re-samples every
    /// window from scratch; the generator overrides it with a cached version.
    fn rollout(
        &self,
        system: &dyn DynamicSystem,
        histories: &[f32],
        rows: usize,
        horizon: usize,
        rng: &mut StdRng,
    ) -> Result<Vec<f32>, RolloutError> {
        generic_sliding_rollout(self, system, histories, rows, horizon, rng)
    }
}

/// Checks the `[rows, A]` output buffer of [`ActionSampler::sample_actions`].
pub fn check_actions_out(out: &[f32], rows: usize, action_dim: usize) -> Result<(), RolloutError> {
    if out.len() != rows * action_dim {
        return Err(RolloutError::InvalidInput(format!(
            "action buffer has {} values, expected {rows} x {action_dim}",
            out.len()
        )));
    }
    Ok(())
}

/// Checks a `[rows, H, S]` history buffer.
pub fn check_histories(
    histories: &[f32],
    rows: usize,
    history_len: usize,
    state_dim: usize,
) -> Result<(), RolloutError> {
    let expected = rows * history_len * state_dim;
    if histories.len() != expected {
        return Err(RolloutError::InvalidInput(format!(
            "histories have {} values, expected {rows} x {history_len} x {state_dim} = {expected}",
            histories.len()
        )));
    }
    if let Some(pos) = histories.iter().position(|v| !v.is_finite()) {
        let per_row = history_len * state_dim;
        return Err(RolloutError::InvalidInput(format!(
            "history {} step {} component {} is not finite",
            pos / per_row,
            (pos % per_row) / state_dim,
            pos % state_dim
        )));
    }
    Ok(())
}

/// Sliding-window rollout through any [`ActionSampler`] (re-samples each window).
pub fn generic_sliding_rollout<S: ActionSampler + ?Sized>(
    sampler: &S,
    system: &dyn DynamicSystem,
    histories: &[f32],
    rows: usize,
    horizon: usize,
    rng: &mut StdRng,
) -> Result<Vec<f32>, RolloutError> {
    let (h, s, a) = (sampler.history_len(), sampler.state_dim(), sampler.action_dim());
    check_histories(histories, rows, h, s)?;
    check_system(system, s, a)?;
    let mut windows = histories.to_vec();
    let mut actions = vec![0.0f32; rows * a];
    let mut out = vec![0.0f32; rows * horizon * s];
    let mut next = vec![0.0f32; s];
    for t in 0..horizon {
        sampler.sample_actions(&windows, rows, rng, &mut actions)?;
        for r in 0..rows {
            let window = &mut windows[r * h * s..(r + 1) * h * s];
            system.apply_action(&window[(h - 1) * s..], &actions[r * a..(r + 1) * a], &mut next);
            window.copy_within(s.., 0);
            window[(h - 1) * s..].copy_from_slice(&next);
            out[(r * horizon + t) * s..(r * horizon + t + 1) * s].copy_from_slice(&next);
        }
    }
    Ok(out)
}

fn check_system(system: &dyn DynamicSystem, state_dim: usize, action_dim: usize) -> Result<(), RolloutError> {
    if system.state_dim() != state_dim || system.action_dim() != action_dim {
        return Err(RolloutError::InvalidInput(format!(
            "system '{}' has state/action {}/{}, the model {state_dim}/{action_dim}",
            system.name(),
            system.state_dim(),
            system.action_dim()
        )));
    }
    Ok(())
}

/// Fills `buf` with noise of the given kind.
pub fn fill_noise<R: Rng + ?Sized>(kind: NoiseKind, rng: &mut R, buf: &mut [f32]) {
    match kind {
        NoiseKind::Normal => buf.iter_mut().for_each(|v| *v = rng.sample(StandardNormal)),
        NoiseKind::Uniform => buf.iter_mut().for_each(|v| *v = rng.random::<f32>()),
    }
}

/// The trained generator with its normalisation: samples actions and futures
/// in physical units.
#[derive(Debug, Clone)]
pub struct Predictor {
    config: ModelConfig,
    weights: GeneratorWeights,
    normaliser: Normaliser,
}

impl Predictor {
    /// Combines weights and normalisation; checks that their sizes agree.
    pub fn new(config: ModelConfig, weights: GeneratorWeights, normaliser: Normaliser) -> Result<Self, RolloutError> {
        normaliser.validate_for(&config).map_err(RolloutError::InvalidInput)?;
        if weights.input_dim() != config.generator_input_dim() || weights.action_dim() != config.action_dim {
            return Err(RolloutError::InvalidInput("generator weights do not match the model configuration".into()));
        }
        Ok(Self { config, weights, normaliser })
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The normalisation.
    pub fn normaliser(&self) -> &Normaliser {
        &self.normaliser
    }

    /// The generator's weights.
    pub fn weights(&self) -> &GeneratorWeights {
        &self.weights
    }

    /// The same predictor with the generator's large products on `kernel`
    /// ([`GeneratorWeights::with_kernel`]).
    pub fn with_kernel(self, kernel: dnnl_bf16::Kernel) -> Result<Self, RolloutError> {
        Ok(Self { weights: self.weights.with_kernel(kernel)?, ..self })
    }

    /// Writes `[encoded state, noise]` rows for one window position of `rows`
    /// rows; each state comes with the one before it in its window, if any.
    fn input_rows<'a>(
        &self,
        states: impl Iterator<Item = (&'a [f32], Option<&'a [f32]>)>,
        rng: &mut StdRng,
        out: &mut Vec<f32>,
    ) {
        let (f, z) = (self.config.encoded_state_dim(), self.config.noise_dim);
        out.clear();
        for (state, previous) in states {
            let start = out.len();
            self.normaliser.encode_state(state, previous, out);
            out.resize(start + f + z, 0.0);
            fill_noise(self.config.noise, rng, &mut out[start + f..]);
        }
    }

    /// The states of window position `k` of `rows` windows, each with its predecessor.
    fn window_position<'a>(
        &self,
        histories: &'a [f32],
        rows: std::ops::Range<usize>,
        k: usize,
    ) -> impl Iterator<Item = (&'a [f32], Option<&'a [f32]>)> + 'a {
        let (h, s) = (self.config.history_len, self.config.state_dim);
        rows.map(move |r| {
            let at = |j: usize| &histories[(r * h + j) * s..(r * h + j + 1) * s];
            (at(k), k.checked_sub(1).map(at))
        })
    }

    /// Denormalises `[rows, A]` actions given the `[rows, S]` states they follow.
    fn denormalise_rows(&self, actions: &mut [f32], current_states: &[f32]) {
        let s = self.config.state_dim;
        for (a, state) in actions.chunks_exact_mut(self.config.action_dim).zip(current_states.chunks_exact(s)) {
            self.normaliser.denormalise_action(a, state);
        }
    }

    /// Rolls `rows` windows forward `horizon` steps in the given mode; `[rows, horizon, S]`.
    pub fn rollout_with_mode(
        &self,
        system: &dyn DynamicSystem,
        histories: &[f32],
        rows: usize,
        horizon: usize,
        mode: RolloutMode,
        rng: &mut StdRng,
    ) -> Result<Vec<f32>, RolloutError> {
        let (h, s) = (self.config.history_len, self.config.state_dim);
        check_histories(histories, rows, h, s)?;
        check_system(system, s, self.config.action_dim)?;
        let mut out = vec![0.0f32; rows * horizon * s];
        let mut first = 0;
        while first < rows {
            let n = CHUNK_ROWS.min(rows - first);
            let chunk = &histories[first * h * s..(first + n) * h * s];
            let dest = &mut out[first * horizon * s..(first + n) * horizon * s];
            self.rollout_chunk(system, chunk, n, horizon, mode, rng, dest)?;
            first += n;
        }
        Ok(out)
    }

    #[allow(clippy::too_many_arguments)]
    fn rollout_chunk(
        &self,
        system: &dyn DynamicSystem,
        histories: &[f32],
        rows: usize,
        horizon: usize,
        mode: RolloutMode,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError> {
        let (h, s, a) = (self.config.history_len, self.config.state_dim, self.config.action_dim);
        let (hidden, g) = (self.config.lstm_hidden, 4 * self.config.lstm_hidden);
        let step_len = rows * g;
        // Projection ring: slot (oldest + k) % h holds window position k.
        let mut ring = vec![0.0f32; h * step_len];
        // With state changes as inputs the oldest window position must see a
        // zero change, as in training: `delta_ring` holds each slot's change
        // contribution, taken off the slot while it is the oldest.
        let deltas = self.config.input_deltas;
        let mut delta_ring = vec![0.0f32; if deltas { h * step_len } else { 0 }];
        let mut oldest_proj = vec![0.0f32; if deltas { step_len } else { 0 }];
        let mut inputs = Vec::new();
        for k in 0..h {
            self.input_rows(self.window_position(histories, 0..rows, k), rng, &mut inputs);
            self.weights.project_inputs(&inputs, rows, &mut ring[k * step_len..(k + 1) * step_len])?;
            // Position 0 has a zero change, so its slot of `delta_ring` stays zero.
            if deltas && k > 0 {
                self.weights.project_deltas(&inputs, rows, s, &mut delta_ring[k * step_len..(k + 1) * step_len])?;
            }
        }
        let mut oldest = 0;
        let mut current: Vec<f32> =
            (0..rows).flat_map(|r| histories[(r * h + h - 1) * s..(r * h + h) * s].to_vec()).collect();
        let mut hidden_out = vec![0.0f32; rows * hidden];
        let mut actions = vec![0.0f32; rows * a];
        let mut scratch = RecurScratch::default();
        let mut next = vec![0.0f32; rows * s];
        let mut proj = vec![0.0f32; step_len];
        for t in 0..horizon {
            match mode {
                RolloutMode::SlidingWindow => {
                    let slot = |k: usize| ((oldest + k) % h) * step_len..((oldest + k) % h + 1) * step_len;
                    if deltas {
                        for ((o, p), d) in oldest_proj.iter_mut().zip(&ring[slot(0)]).zip(&delta_ring[slot(0)]) {
                            *o = p - d;
                        }
                        let order = std::iter::once(&oldest_proj[..]).chain((1..h).map(|k| &ring[slot(k)]));
                        self.weights.recur(order, rows, &mut hidden_out, &mut scratch)?;
                    } else {
                        self.weights.recur((0..h).map(|k| &ring[slot(k)]), rows, &mut hidden_out, &mut scratch)?;
                    }
                }
                RolloutMode::Carried if t == 0 => {
                    self.weights.recur(ring.chunks_exact(step_len), rows, &mut hidden_out, &mut scratch)?;
                }
                RolloutMode::Carried => self.weights.step(&proj, rows, &mut hidden_out, &mut scratch)?,
            }
            self.weights.head(&hidden_out, rows, &mut actions, &mut scratch)?;
            self.denormalise_rows(&mut actions, &current);
            for r in 0..rows {
                system.apply_action(
                    &current[r * s..(r + 1) * s],
                    &actions[r * a..(r + 1) * a],
                    &mut next[r * s..(r + 1) * s],
                );
                out[(r * horizon + t) * s..(r * horizon + t + 1) * s].copy_from_slice(&next[r * s..(r + 1) * s]);
            }
            std::mem::swap(&mut current, &mut next);
            if t + 1 < horizon {
                // `next` now holds the states `current` followed.
                self.input_rows(current.chunks_exact(s).zip(next.chunks_exact(s).map(Some)), rng, &mut inputs);
                self.weights.project_inputs(&inputs, rows, &mut proj)?;
                if mode == RolloutMode::SlidingWindow {
                    ring[oldest * step_len..(oldest + 1) * step_len].copy_from_slice(&proj);
                    if deltas {
                        let dest = &mut delta_ring[oldest * step_len..(oldest + 1) * step_len];
                        self.weights.project_deltas(&inputs, rows, s, dest)?;
                    }
                    oldest = (oldest + 1) % h;
                }
            }
        }
        Ok(())
    }
}

impl ActionSampler for Predictor {
    fn history_len(&self) -> usize {
        self.config.history_len
    }

    fn state_dim(&self) -> usize {
        self.config.state_dim
    }

    fn action_dim(&self) -> usize {
        self.config.action_dim
    }

    fn sample_actions(
        &self,
        histories: &[f32],
        rows: usize,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError> {
        let (h, s, a) = (self.config.history_len, self.config.state_dim, self.config.action_dim);
        check_histories(histories, rows, h, s)?;
        check_actions_out(out, rows, a)?;
        let g = 4 * self.config.lstm_hidden;
        let mut inputs = Vec::new();
        let mut all_inputs = Vec::new();
        let mut scratch = RecurScratch::default();
        let mut first = 0;
        while first < rows {
            let n = CHUNK_ROWS.min(rows - first);
            // Time-major inputs of this chunk, projected in one call.
            all_inputs.clear();
            for k in 0..h {
                self.input_rows(self.window_position(histories, first..first + n, k), rng, &mut inputs);
                all_inputs.extend_from_slice(&inputs);
            }
            let mut proj = vec![0.0f32; h * n * g];
            self.weights.project_inputs(&all_inputs, h * n, &mut proj)?;
            let mut hidden_out = vec![0.0f32; n * self.config.lstm_hidden];
            self.weights.recur(proj.chunks_exact(n * g), n, &mut hidden_out, &mut scratch)?;
            let dest = &mut out[first * a..(first + n) * a];
            self.weights.head(&hidden_out, n, dest, &mut scratch)?;
            let current: Vec<f32> = (first..first + n)
                .flat_map(|r| histories[(r * h + h - 1) * s..(r * h + h) * s].iter().copied())
                .collect();
            self.denormalise_rows(dest, &current);
            first += n;
        }
        Ok(())
    }

    fn rollout(
        &self,
        system: &dyn DynamicSystem,
        histories: &[f32],
        rows: usize,
        horizon: usize,
        rng: &mut StdRng,
    ) -> Result<Vec<f32>, RolloutError> {
        self.rollout_with_mode(system, histories, rows, horizon, RolloutMode::SlidingWindow, rng)
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    //! A toy system for rollout and filter tests.
    use gantrack_core::systems::DynamicSystem;

    /// `s_{t+1} = s_t + a_t`.
    pub struct Additive(pub usize);
    impl DynamicSystem for Additive {
        fn name(&self) -> &str {
            "additive"
        }
        fn state_dim(&self) -> usize {
            self.0
        }
        fn action_dim(&self) -> usize {
            self.0
        }
        fn sample_period(&self) -> f64 {
            1.0
        }
        fn apply_action(&self, state: &[f32], action: &[f32], next: &mut [f32]) {
            for ((n, s), a) in next.iter_mut().zip(state).zip(action) {
                *n = s + a;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::Additive;
    use super::*;
    use rand::SeedableRng;

    fn predictor(seed: u64) -> Predictor {
        predictor_with(seed, false)
    }

    /// A small random predictor; `deltas` also feeds the state changes.
    fn predictor_with(seed: u64, deltas: bool) -> Predictor {
        let config = ModelConfig {
            noise_dim: 4,
            history_len: 5,
            lstm_hidden: 16,
            fc_width: 8,
            input_deltas: deltas,
            ..ModelConfig::toy()
        };
        let mut rng = StdRng::seed_from_u64(seed);
        let weights = GeneratorWeights::init(&config, &mut rng).unwrap();
        let normaliser = Normaliser {
            state_mean: vec![1.0, 2.0],
            state_std: vec![0.5, 2.0],
            action_mean: vec![0.1, -0.1],
            action_std: vec![0.3, 0.2],
            action_reference: Vec::new(),
            delta_std: if deltas { vec![0.2, 0.7] } else { Vec::new() },
            log_scale: false,
        };
        Predictor::new(config, weights, normaliser).unwrap()
    }

    fn histories(rows: usize, h: usize) -> Vec<f32> {
        (0..rows * h * 2).map(|i| 1.0 + ((i as f32) * 0.37).sin()).collect()
    }

    /// The cached sliding-window rollout equals re-sampling every window from
    /// scratch with the same noise stream order... which it cannot share, so
    /// instead compare against a slow reference that keeps the noise per window
    /// position explicitly.
    #[test]
    fn cached_sliding_rollout_matches_explicit_window_rollout() {
        sliding_rollout_matches_explicit_windows(false);
    }

    /// With state changes as inputs the cache must still give every window's
    /// oldest position a zero change, as a window built from scratch has.
    #[test]
    fn cached_sliding_rollout_with_state_changes_matches_explicit_window_rollout() {
        sliding_rollout_matches_explicit_windows(true);
    }

    fn sliding_rollout_matches_explicit_windows(deltas: bool) {
        let p = predictor_with(1, deltas);
        let (rows, h, horizon, s) = (3, p.config.history_len, 6, 2);
        let hist = histories(rows, h);
        let fast = p
            .rollout_with_mode(
                &Additive(2),
                &hist,
                rows,
                horizon,
                RolloutMode::SlidingWindow,
                &mut StdRng::seed_from_u64(9),
            )
            .unwrap();

        // Reference: the same noise draws, in the same order, kept per window slot.
        let mut rng = StdRng::seed_from_u64(9);
        let z = p.config.noise_dim;
        let mut noise: Vec<Vec<f32>> = Vec::new(); // per slot: [rows, z]
        for _ in 0..h {
            let mut per = vec![0.0f32; rows * z];
            for r in 0..rows {
                fill_noise(p.config.noise, &mut rng, &mut per[r * z..(r + 1) * z]);
            }
            noise.push(per);
        }
        let mut windows = hist.clone();
        for t in 0..horizon {
            // Build time-major inputs with explicit noise and run the plain forward.
            let mut inputs = Vec::new();
            for (k, slot_noise) in noise.iter().enumerate() {
                for r in 0..rows {
                    let at = |j: usize| &windows[(r * h + j) * s..(r * h + j + 1) * s];
                    p.normaliser.encode_state(at(k), k.checked_sub(1).map(at), &mut inputs);
                    inputs.extend_from_slice(&slot_noise[r * z..(r + 1) * z]);
                }
            }
            let mut actions = vec![0.0f32; rows * 2];
            p.weights.forward(&inputs, h, rows, &mut actions).unwrap();
            let current: Vec<f32> =
                (0..rows).flat_map(|r| windows[(r * h + h - 1) * s..(r * h + h) * s].to_vec()).collect();
            p.denormalise_rows(&mut actions, &current);
            let mut new_noise = vec![0.0f32; rows * z];
            for r in 0..rows {
                let w = &mut windows[r * h * s..(r + 1) * h * s];
                let next: Vec<f32> =
                    w[(h - 1) * s..].iter().zip(&actions[r * 2..r * 2 + 2]).map(|(a, b)| a + b).collect();
                for (k, v) in next.iter().enumerate() {
                    let got = fast[(r * horizon + t) * s + k];
                    assert!((got - v).abs() < 1e-4, "row {r} step {t}: {got} vs {v}");
                }
                w.copy_within(s.., 0);
                w[(h - 1) * s..].copy_from_slice(&next);
            }
            if t + 1 < horizon {
                for r in 0..rows {
                    fill_noise(p.config.noise, &mut rng, &mut new_noise[r * z..(r + 1) * z]);
                }
                noise.remove(0);
                noise.push(new_noise.clone());
            }
            // Keep the reference windows on the fast trajectory to avoid drift from rounding.
            for r in 0..rows {
                let w = &mut windows[r * h * s..(r + 1) * h * s];
                w[(h - 1) * s..].copy_from_slice(&fast[(r * horizon + t) * s..(r * horizon + t + 1) * s]);
            }
        }
    }

    #[test]
    fn carried_and_sliding_agree_on_the_first_step_only() {
        let p = predictor(2);
        let (rows, h) = (4, p.config.history_len);
        let hist = histories(rows, h);
        let run =
            |mode| p.rollout_with_mode(&Additive(2), &hist, rows, 3, mode, &mut StdRng::seed_from_u64(5)).unwrap();
        let (a, b) = (run(RolloutMode::SlidingWindow), run(RolloutMode::Carried));
        for r in 0..rows {
            assert!((a[r * 6] - b[r * 6]).abs() < 1e-6);
        }
        assert!(a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-6));
    }

    #[test]
    fn rejects_bad_histories() {
        let p = predictor(3);
        let mut rng = StdRng::seed_from_u64(0);
        let h = p.config.history_len;
        assert!(p.rollout(&Additive(2), &[0.0; 3], 1, 2, &mut rng).is_err());
        let mut hist = histories(1, h);
        hist[3] = f32::NAN;
        let err = p.rollout(&Additive(2), &hist, 1, 2, &mut rng).unwrap_err().to_string();
        assert!(err.contains("step 1 component 1"), "{err}");
        assert!(p.rollout(&Additive(3), &histories(1, h), 1, 2, &mut rng).is_err());
    }

    #[test]
    fn generic_rollout_equals_generator_rollout_in_distribution_shape() {
        let p = predictor(4);
        let (rows, h) = (2, p.config.history_len);
        let out =
            generic_sliding_rollout(&p, &Additive(2), &histories(rows, h), rows, 4, &mut StdRng::seed_from_u64(1))
                .unwrap();
        assert_eq!(out.len(), rows * 4 * 2);
        assert!(out.iter().all(|v| v.is_finite()));
    }
}
