//! Tracking defaults of a pedestrian model (`gantrack-train tracking-fit` for
//! a pedestrian card), fitted on held-out state-level examples of its own
//! system: the ETH/UCY validation windows of [`super::eth_ucy::calibration_sets`]
//! (the fit half only; never a training file).
//!
//! # The fit
//! 1. **Shape**: per state component, two one-step generator draws `g1`, `g2`
//!    from each example's history give the squared error of a draw
//!    `E[(y - g1)²]` and twice its spread `E[(g1 - g2)²]`;
//!    `q_k² = max(0, E[(y - g1)²] - E[(g1 - g2)²])` is the variance the
//!    generator lacks (as the Lotka-Volterra fit does), absolute noise in the
//!    component's unit (m, m/s); presence flags get none. Only scored truths
//!    count (a neighbour slot where its neighbour is seen).
//! 2. **Scale**: each example becomes a stream as a state-level scene sees it:
//!    its 7 history states measured with Gaussian noise `measurement_std` on
//!    every continuous component (flags exact) are the first window (moved
//!    into the system's domains, particles spread by the noise), then its 12
//!    true future states measured the same way (only the scored components)
//!    are tracked by the filter a default scene gets, with process noise `κ q`
//!    for each `κ` of [`SCALE_GRID`] and no gate (every measurement counts),
//!    with the guided proposal (measured components drawn from their
//!    posterior given the measurement): blind, the 10-18 measured components
//!    of a pedestrian scene leave one particle with weight (on the first
//!    validation fit, at every scale the posterior mean was 2 x the raw
//!    measurements' RMSE, 0.20 against 0.10, 90 % coverage 4-33 %).
//!    The `κ` with the highest mean log evidence per measurement is written
//!    to the card, if its posterior mean beats the raw measurements (RMSE over
//!    the measured components); otherwise the fit refuses (no defaults).

use std::sync::Arc;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use super::calibration::{SERVICE_COMPONENTS, StateExample};
use super::tracking_defaults::{DEFAULT_PARTICLES, DEFAULT_ROUGHENING, SCALE_GRID};
use gantrack_core::model::tracking::{ComponentNoiseSpec, FitCandidate, NoiseKind, TrackingDefaults, TrackingFit};
use gantrack_core::systems::ValueDomain;
use gantrack_infer::model::LoadedModel;
use gantrack_infer::rollout::{ActionSampler, RolloutError};
use gantrack_infer::tracking::gating::{DEFAULT_GATE_LEVEL, DEFAULT_REACQUIRE_AFTER};
use gantrack_infer::tracking::{
    ClusteringOptions, GaussianMeasurement, GeneratorProposal, InitialBelief, Measurement, MeasurementOutcome,
    MixtureFilter, TrackingError, TrackingSetup,
};
use gantrack_learn::train::trainer::mix_seed;

/// Seed of the fit's draws and filters.
pub const FIT_SEED: u64 = 4343;

/// Errors of the fit.
#[derive(Debug, thiserror::Error)]
pub enum PedestrianFitError {
    /// Inputs that cannot be fitted, or a fit that found no usable defaults.
    #[error("{0}")]
    Invalid(String),
    /// Rolling out failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// The filter failed.
    #[error(transparent)]
    Tracking(#[from] TrackingError),
}

/// Settings of the fit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PedestrianFitOptions {
    /// Measurement noise of the streams (m and m/s, every continuous component).
    pub measurement_std: f64,
    /// Examples of the shape (evenly spread over the given ones).
    pub shape_examples: usize,
    /// Streams of the scale (evenly spread).
    pub streams: usize,
}

impl Default for PedestrianFitOptions {
    fn default() -> Self {
        Self { measurement_std: 0.1, shape_examples: 2000, streams: 200 }
    }
}

/// Every `k`-th of `examples` so that at most `n` remain.
fn spread(examples: &[StateExample], n: usize) -> Vec<&StateExample> {
    let stride = examples.len().div_ceil(n.max(1)).max(1);
    examples.iter().step_by(stride).collect()
}

/// The one-step noise shape `q` per component (see the module docs).
pub fn noise_shape(model: &LoadedModel, examples: &[&StateExample]) -> Result<Vec<f64>, PedestrianFitError> {
    let (s, h) = (model.card.config.state_dim, model.predictor.history_len());
    let mut histories = Vec::with_capacity(examples.len() * 2 * h * s);
    for e in examples {
        if e.history.len() != h * s || e.future.len() < s || e.scored.len() != s {
            return Err(PedestrianFitError::Invalid("a state example does not fit the model's layout".into()));
        }
        histories.extend_from_slice(&e.history);
        histories.extend_from_slice(&e.history);
    }
    let mut rng = StdRng::seed_from_u64(FIT_SEED);
    let out = model.predictor.rollout(model.system.as_ref(), &histories, 2 * examples.len(), 1, &mut rng)?;
    let (mut err, mut twice_spread, mut n) = (vec![0.0; s], vec![0.0; s], vec![0usize; s]);
    for (i, e) in examples.iter().enumerate() {
        let (g1, g2) = (&out[2 * i * s..(2 * i + 1) * s], &out[(2 * i + 1) * s..(2 * i + 2) * s]);
        for c in (0..s).filter(|&c| e.scored[c]) {
            let y = f64::from(e.future[c]);
            err[c] += (y - f64::from(g1[c])).powi(2);
            twice_spread[c] += (f64::from(g1[c]) - f64::from(g2[c])).powi(2);
            n[c] += 1;
        }
    }
    Ok((0..s)
        .map(|c| if n[c] == 0 { 0.0 } else { ((err[c] - twice_spread[c]) / n[c] as f64).max(0.0).sqrt() })
        .collect())
}

/// The card defaults for absolute process noise `q` (none on flags).
pub fn pedestrian_defaults(model: &LoadedModel, q: &[f64], fit: Option<TrackingFit>) -> TrackingDefaults {
    let domains = model.system.state_domains();
    TrackingDefaults {
        particles: DEFAULT_PARTICLES,
        process_noise: q
            .iter()
            .zip(&domains)
            .map(|(&std, d)| match d {
                ValueDomain::Flag => ComponentNoiseSpec { kind: NoiseKind::None, std: 0.0 },
                _ => ComponentNoiseSpec { kind: NoiseKind::Absolute, std },
            })
            .collect(),
        roughening: DEFAULT_ROUGHENING,
        gate_level: DEFAULT_GATE_LEVEL,
        reacquire_after: DEFAULT_REACQUIRE_AFTER,
        guided: true,
        fit,
    }
}

/// Totals of one candidate over the streams.
#[derive(Debug, Clone, Default)]
struct StreamTotals {
    log_evidence: f64,
    sq_error: f64,
    raw_sq_error: f64,
    inside: usize,
    values: usize,
    measurements: usize,
}

/// Tracks every stream with `defaults` the way a default scene does (see the module docs).
fn track_streams(
    model: &LoadedModel,
    defaults: &TrackingDefaults,
    streams: &[&StateExample],
    measurement_std: f64,
) -> Result<StreamTotals, PedestrianFitError> {
    let s = model.card.config.state_dim;
    let system = gantrack_core::systems::build_system(&model.card.system)
        .map_err(|e| PedestrianFitError::Invalid(e.to_string()))?;
    let setup = TrackingSetup::for_card(Some(defaults), s, DEFAULT_PARTICLES);
    let proposal = GeneratorProposal::new(Arc::new(model.predictor.clone()), Arc::from(system))?;
    let proposal = Arc::new(proposal.with_process_noise(setup.process_noise())?);
    let groups: Vec<Vec<usize>> = model.system.agents().into_iter().map(|a| a.state_indices).collect();
    let domains = model.system.state_domains();
    let measurement = Arc::new(GaussianMeasurement::diagonal(s, (0..s).collect(), &vec![measurement_std; s])?);
    let noise =
        Normal::new(0.0, measurement_std).map_err(|e| PedestrianFitError::Invalid(format!("measurement_std: {e}")))?;
    let mut totals = StreamTotals::default();
    for (i, e) in streams.iter().enumerate() {
        let mut rng = StdRng::seed_from_u64(mix_seed(FIT_SEED + 1, i as u64));
        let measure = |v: f32, c: usize, rng: &mut StdRng| -> f64 {
            if domains[c] == ValueDomain::Flag { f64::from(v) } else { f64::from(v) + noise.sample(rng) }
        };
        let window: Vec<f32> = e
            .history
            .iter()
            .enumerate()
            .map(|(j, &v)| {
                let c = j % s;
                domains[c].nearest(measure(v, c, &mut rng)) as f32
            })
            .collect();
        let options = setup.filter_options(
            mix_seed(FIT_SEED + 2, i as u64),
            ClusteringOptions { max_components: SERVICE_COMPONENTS, ..ClusteringOptions::default() },
            groups.clone(),
        )?;
        let belief = InitialBelief::history(window, vec![measurement_std as f32; s]);
        let mut filter = MixtureFilter::new(proposal.clone(), measurement.clone(), &belief, options)?;
        let measured: Vec<usize> = (0..s).filter(|&c| e.scored[c]).collect();
        for truth in e.future.chunks(s).take(e.future.len() / s) {
            let z: Vec<f64> = measured.iter().map(|&c| measure(truth[c], c, &mut rng)).collect();
            let report = filter.step(Some(&Measurement::new(measured.clone(), z.clone())), None)?;
            if let MeasurementOutcome::Applied { log_evidence } = report.measurement {
                totals.log_evidence += log_evidence;
            }
            totals.measurements += 1;
            let ci = filter.credible_intervals(0.9)?;
            for (j, &c) in measured.iter().enumerate() {
                let y = f64::from(truth[c]);
                totals.sq_error += (report.estimate.mean[c] - y).powi(2);
                totals.raw_sq_error += (z[j] - y).powi(2);
                totals.inside += usize::from(ci[c].0 <= y && y <= ci[c].1);
                totals.values += 1;
            }
        }
    }
    Ok(totals)
}

/// Fits the tracking defaults of a pedestrian model on `examples` (validation
/// data of its own system; see the module docs); `data` says where they come from.
pub fn fit_pedestrian_defaults(
    model: &LoadedModel,
    examples: &[StateExample],
    data: &str,
    options: &PedestrianFitOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<TrackingDefaults, PedestrianFitError> {
    if examples.is_empty() {
        return Err(PedestrianFitError::Invalid("no validation examples".into()));
    }
    let shape_examples = spread(examples, options.shape_examples);
    let q = noise_shape(model, &shape_examples)?;
    progress(&format!("one-step noise shape from {} examples: {q:.4?}", shape_examples.len()));
    let streams = spread(examples, options.streams);
    let mut candidates = Vec::new();
    let mut raw_rmse = f64::NAN;
    for &scale in &SCALE_GRID {
        let scaled: Vec<f64> = q.iter().map(|v| scale * v).collect();
        let defaults = TrackingDefaults { gate_level: 0.0, ..pedestrian_defaults(model, &scaled, None) };
        let (c, raw) = match track_streams(model, &defaults, &streams, options.measurement_std) {
            Ok(t) => {
                let n = t.values.max(1) as f64;
                let c = FitCandidate {
                    scale,
                    log_evidence: t.log_evidence / t.measurements.max(1) as f64,
                    rmse: (t.sq_error / n).sqrt(),
                    coverage90: t.inside as f64 / n,
                    failed_scenes: 0,
                };
                (c, (t.raw_sq_error / n).sqrt())
            }
            Err(e) => {
                progress(&format!("scale {scale}: failed: {e}"));
                let failed = FitCandidate {
                    scale,
                    log_evidence: f64::NEG_INFINITY,
                    rmse: f64::NAN,
                    coverage90: f64::NAN,
                    failed_scenes: streams.len(),
                };
                (failed, f64::NAN)
            }
        };
        if raw.is_finite() {
            raw_rmse = raw;
        }
        progress(&format!(
            "scale {scale}: log evidence {:.4}, RMSE {:.4} (raw {raw:.4}), coverage {:.3}",
            c.log_evidence, c.rmse, c.coverage90
        ));
        candidates.push(c);
    }
    let best = candidates
        .iter()
        .filter(|c| c.log_evidence.is_finite() && c.failed_scenes == 0)
        .max_by(|a, b| a.log_evidence.total_cmp(&b.log_evidence))
        .ok_or_else(|| PedestrianFitError::Invalid(format!("the filter failed at every scale of {SCALE_GRID:?}")))?
        .clone();
    if best.rmse.partial_cmp(&raw_rmse) != Some(std::cmp::Ordering::Less) {
        return Err(PedestrianFitError::Invalid(format!(
            "the best candidate (scale {}) has validation RMSE {:.4}, not below the raw measurements' {raw_rmse:.4}: no defaults",
            best.scale, best.rmse
        )));
    }
    let fit = TrackingFit {
        data: format!(
            "{data}; noise shape from {} of them, scale from {} streams (7 measured history states, then 12 measured steps), measurement noise {} on every continuous component, seed {FIT_SEED}",
            shape_examples.len(),
            streams.len(),
            options.measurement_std
        ),
        method: format!(
            "absolute process noise q = scale x one-step shape {:?} (m, m/s; none on presence flags), guided proposal on; scale {} of {:?} maximises the mean log evidence per measurement (filter without the gate, {} particles, roughening {}, {} mixture components); its posterior-mean RMSE {:.4} against the raw measurements' {raw_rmse:.4}",
            q.iter().map(|v| (v * 1e4).round() / 1e4).collect::<Vec<_>>(),
            best.scale,
            SCALE_GRID,
            DEFAULT_PARTICLES,
            DEFAULT_ROUGHENING,
            SERVICE_COMPONENTS,
            best.rmse
        ),
        candidates,
        crate_version: env!("CARGO_PKG_VERSION").to_string(),
    };
    let scaled: Vec<f64> = q.iter().map(|v| best.scale * v).collect();
    Ok(pedestrian_defaults(model, &scaled, Some(fit)))
}
