//! One tracked scene: its mixture particle filter (from [`gantrack_infer::tracking`]),
//! the time grid its measurements must follow, and the warm-up that collects the
//! first history window.
//!
//! Life of a scene:
//! 1. **Collecting** (unless the scene was opened with an initial history): the
//!    generator conditions on a window of `history_len` states, so the first
//!    `history_len` measurements build that window. The first must observe every
//!    agent; later ones may leave agents out (their last value is carried) and may
//!    skip steps (the gap is filled by linear interpolation). The estimate is the
//!    latest measured state with the measurement covariance.
//! 2. **Tracking**: a [`MixtureFilter`] started from the window (particles spread
//!    by `initial_spread`). Each measurement `k` steps after the previous one makes
//!    `k - 1` pure prediction steps and one step with the measurement update.
//!
//! Invariants: a rejected message leaves the scene exactly as it was (validation
//! happens before any change, and a multi-step gap runs on a copy of the filter
//! that replaces the original only when every step succeeded). Timestamps strictly
//! increase on the model's grid (within [`GRID_TOLERANCE`] of a whole number of
//! steps after the previous measurement).

use std::sync::Arc;

use rand::SeedableRng;
use rand::rngs::StdRng;

use super::error::{ErrorKind, ServiceError};
use super::models::ServedModel;
use super::request::{ExteriorState, ObservedState, PredictionPlan, ScenePlan};
use gantrack_core::stats::effective_sample_size;
use gantrack_infer::tracking::{
    ClusteringOptions, ComponentEstimate, Exterior, FilterOptions, GaussianMeasurement, InitialBelief, Measurement,
    MeasurementOutcome, MixtureFilter, ProcessNoise, TrackingError,
};

/// A measurement time may be off the grid by this fraction of a time step (clock jitter).
pub const GRID_TOLERANCE: f64 = 0.1;

/// The filter's (or the warm-up's) current estimate, protocol-free.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneEstimate {
    /// Time of the last accepted measurement (NaN before the first).
    pub timestamp: f64,
    /// Filter steps taken.
    pub step: u64,
    /// Whether the filter runs (false while collecting the first window).
    pub tracking: bool,
    /// Mixture components (empty while collecting).
    pub components: Vec<ComponentEstimate>,
    /// Effective sample size of the whole particle set.
    pub effective_sample_size: f64,
    /// Mixture mean `[S]`.
    pub mean: Vec<f64>,
    /// Mixture covariance `[S, S]`.
    pub covariance: Vec<f64>,
    /// Particles.
    pub num_particles: usize,
    /// Measurements needed before tracking starts.
    pub measurements_needed: usize,
    /// The last measurement was rejected (zero likelihood everywhere).
    pub measurement_rejected: bool,
    /// Log predictive likelihood of the last applied measurement (0 if none).
    pub log_evidence: f64,
}

enum Tracker {
    /// Measured states so far `[n, S]` (n < history_len).
    Collecting(Vec<f32>),
    Tracking(Box<MixtureFilter>),
}

/// The mutable part of a scene (behind the scene's lock).
pub struct SceneState {
    model: Arc<ServedModel>,
    plan: ScenePlan,
    measurement_model: Arc<GaussianMeasurement>,
    tracker: Tracker,
    last_timestamp: Option<f64>,
    estimate: SceneEstimate,
}

fn tracking_error(e: TrackingError) -> ServiceError {
    match e {
        TrackingError::InvalidMeasurement(m) => ServiceError::invalid("measurement", m),
        TrackingError::InvalidExterior(m) => ServiceError::invalid("measurement.exterior", m),
        TrackingError::InvalidBelief(m) => ServiceError::invalid("options", format!("invalid initial belief: {m}")),
        TrackingError::InvalidOptions(m) => ServiceError::invalid("options", m),
        TrackingError::ProposalDiverged(n) => ServiceError::new(
            ErrorKind::FailedPrecondition,
            format!("the generator moved all {n} particles to non-finite states; close and re-open the scene"),
        ),
        other => ServiceError::internal(format!("filter: {other}")),
    }
}

impl SceneState {
    /// A new scene of `model` with the (validated) plan; starts tracking at once
    /// when the plan has an initial history.
    pub fn new(model: Arc<ServedModel>, plan: ScenePlan) -> Result<Self, ServiceError> {
        let s = model.state_dim();
        let measurement_model = GaussianMeasurement::diagonal(s, (0..s).collect(), &plan.measurement_std)
            .map_err(|e| ServiceError::invalid("options.measurement_std", e.to_string()))?;
        let estimate = SceneEstimate {
            timestamp: f64::NAN,
            step: 0,
            tracking: false,
            components: Vec::new(),
            effective_sample_size: 0.0,
            mean: Vec::new(),
            covariance: Vec::new(),
            num_particles: 0,
            measurements_needed: model.history_len(),
            measurement_rejected: false,
            log_evidence: 0.0,
        };
        let mut scene = Self {
            model,
            plan,
            measurement_model: Arc::new(measurement_model),
            tracker: Tracker::Collecting(Vec::new()),
            last_timestamp: None,
            estimate,
        };
        if let Some((window, timestamp)) = scene.plan.initial_history.clone() {
            scene.start_filter(window)?;
            scene.last_timestamp = Some(timestamp);
            scene.refresh_estimate(timestamp, false, 0.0)?;
        }
        Ok(scene)
    }

    /// The model.
    pub fn model(&self) -> &Arc<ServedModel> {
        &self.model
    }

    /// The latest estimate.
    pub fn estimate(&self) -> &SceneEstimate {
        &self.estimate
    }

    /// Bytes of filter state (for the server-wide budget and logs).
    pub fn memory_bytes(&self) -> usize {
        match &self.tracker {
            Tracker::Collecting(states) => states.capacity() * 4,
            Tracker::Tracking(filter) => filter.memory_bytes(),
        }
    }

    fn start_filter(&mut self, window: Vec<f32>) -> Result<(), ServiceError> {
        let spread: Vec<f32> = self.plan.initial_spread.iter().map(|v| *v as f32).collect();
        let options = FilterOptions {
            clustering: ClusteringOptions { max_components: self.plan.max_components, ..ClusteringOptions::default() },
            ..FilterOptions::new(self.plan.num_particles, self.plan.seed)
        };
        // All-zero noise is inactive: the proposal then keeps the cached rollout.
        let noise = ProcessNoise::Relative(self.plan.process_noise.iter().map(|v| *v as f32).collect());
        let proposal = self.model.proposal.clone().with_process_noise(noise).map_err(tracking_error)?;
        let filter = MixtureFilter::new(
            Arc::new(proposal),
            self.measurement_model.clone(),
            &InitialBelief::history(window, spread),
            options,
        )
        .map_err(tracking_error)?;
        self.tracker = Tracker::Tracking(Box::new(filter));
        Ok(())
    }

    /// Whole time steps from the last measurement to `timestamp` (0 for the first).
    fn steps_to(&self, timestamp: f64, max_gap: usize) -> Result<usize, ServiceError> {
        let Some(last) = self.last_timestamp else {
            return Ok(0);
        };
        let dt = self.model.time_step;
        let steps = (timestamp - last) / dt;
        let field = "measurement.timestamp";
        if timestamp == last {
            return Err(ServiceError::invalid(field, format!("{timestamp} repeats the previous measurement's time")));
        }
        if timestamp < last {
            return Err(ServiceError::invalid(
                field,
                format!("{timestamp} is before the previous measurement at {last}; times must increase"),
            ));
        }
        let whole = steps.round();
        if (steps - whole).abs() > GRID_TOLERANCE || whole < 1.0 {
            return Err(ServiceError::invalid(
                field,
                format!(
                    "{timestamp} is {steps:.3} time steps after the previous measurement at {last}; measurements must be a whole number of the model's time step {dt} apart"
                ),
            ));
        }
        if whole > max_gap as f64 {
            return Err(ServiceError::invalid(
                field,
                format!(
                    "{timestamp} is {whole} time steps after the previous measurement; at most {max_gap} may be skipped"
                ),
            ));
        }
        Ok(whole as usize)
    }

    /// Applies one validated measurement (blocking: call it on the worker pool).
    pub fn apply(
        &mut self,
        timestamp: f64,
        observed: &ObservedState,
        exterior: &ExteriorState,
        max_gap: usize,
    ) -> Result<(), ServiceError> {
        let steps = self.steps_to(timestamp, max_gap)?;
        let (h, s) = (self.model.history_len(), self.model.state_dim());
        match &mut self.tracker {
            Tracker::Collecting(states) => {
                let previous: Option<Vec<f32>> = states.chunks_exact(s).last().map(<[f32]>::to_vec);
                let mut state = match &previous {
                    Some(p) => p.clone(),
                    None => {
                        let mut seen = vec![false; s];
                        observed.indices.iter().chain(&exterior.indices).for_each(|&i| seen[i] = true);
                        if let Some(missing) = seen.iter().position(|x| !x) {
                            return Err(ServiceError::invalid(
                                "measurement.agents",
                                format!(
                                    "the first measurement of a scene must observe every agent ({} is missing); or open the scene with an initial_history",
                                    self.model.layout.state_components()[missing]
                                ),
                            ));
                        }
                        vec![0.0; s]
                    }
                };
                for (&i, v) in observed.indices.iter().zip(&observed.values) {
                    state[i] = *v as f32;
                }
                for (&i, v) in exterior.indices.iter().zip(&exterior.values) {
                    state[i] = *v;
                }
                if let Some(i) = state.iter().position(|v| !v.is_finite()) {
                    return Err(ServiceError::invalid("measurement.agents", format!("component {i} overflows f32")));
                }
                if let Err((_, message)) = self.model.layout.check_state(&state) {
                    return Err(ServiceError::invalid(
                        "measurement.agents",
                        format!(
                            "{message} (until the scene tracks, its measurements become the history window and must be possible states)"
                        ),
                    ));
                }
                if let Some(p) = &previous {
                    // Fill skipped steps linearly between the previous and this state.
                    for k in 1..steps {
                        let f = k as f32 / steps as f32;
                        states.extend(p.iter().zip(&state).map(|(a, b)| a + f * (b - a)));
                    }
                }
                states.extend_from_slice(&state);
                let n = states.len() / s;
                if n > h {
                    states.drain(..(n - h) * s);
                }
                self.last_timestamp = Some(timestamp);
                if states.len() / s == h {
                    let window = std::mem::take(states);
                    self.start_filter(window)?;
                    self.refresh_estimate(timestamp, false, 0.0)?;
                } else {
                    let mut covariance = vec![0.0; s * s];
                    for (i, sd) in self.plan.measurement_std.iter().enumerate() {
                        covariance[i * s + i] = sd * sd;
                    }
                    self.estimate = SceneEstimate {
                        timestamp,
                        mean: state.iter().map(|v| f64::from(*v)).collect(),
                        covariance,
                        measurements_needed: h - states.len() / s,
                        ..self.estimate.clone()
                    };
                }
                Ok(())
            }
            Tracker::Tracking(filter) => {
                let measurement = (!observed.indices.is_empty()).then(|| {
                    Measurement::new(observed.indices.clone(), observed.values.clone())
                        .with_covariance(observed.covariance.clone())
                });
                let ext = (!exterior.indices.is_empty())
                    .then(|| Exterior { components: exterior.indices.clone(), values: exterior.values.clone() });
                // Gaps run on a copy so that a failure midway changes nothing.
                let mut working = if steps > 1 { Some(filter.clone()) } else { None };
                let target: &mut MixtureFilter = working.as_deref_mut().unwrap_or(filter);
                for _ in 1..steps {
                    target.step(None, None).map_err(tracking_error)?;
                }
                let report = target.step(measurement.as_ref(), ext.as_ref()).map_err(tracking_error)?;
                if let Some(w) = working {
                    *filter = w;
                }
                let (rejected, evidence) = match report.measurement {
                    MeasurementOutcome::Applied { log_evidence } => (false, log_evidence),
                    MeasurementOutcome::Rejected => (true, 0.0),
                    MeasurementOutcome::NoMeasurement => (false, 0.0),
                };
                self.last_timestamp = Some(timestamp);
                self.refresh_estimate(timestamp, rejected, evidence)
            }
        }
    }

    fn refresh_estimate(&mut self, timestamp: f64, rejected: bool, log_evidence: f64) -> Result<(), ServiceError> {
        let Tracker::Tracking(filter) = &self.tracker else {
            return Ok(());
        };
        let estimate = filter.estimate();
        let ess = effective_sample_size(&filter.particles().log_weights)
            .map_err(|e| ServiceError::internal(format!("effective sample size: {e}")))?;
        self.estimate = SceneEstimate {
            timestamp,
            step: estimate.step,
            tracking: true,
            components: estimate.components,
            effective_sample_size: ess,
            mean: estimate.mean,
            covariance: estimate.covariance,
            num_particles: filter.particle_count(),
            measurements_needed: 0,
            measurement_rejected: rejected,
            log_evidence,
        };
        Ok(())
    }

    /// `K` sampled futures `[K, horizon, S]` from the posterior, or `None` while
    /// collecting (blocking).
    pub fn sample_futures(&self, plan: &PredictionPlan) -> Result<Option<Vec<f32>>, ServiceError> {
        let Tracker::Tracking(filter) = &self.tracker else {
            return Ok(None);
        };
        let mut rng = StdRng::seed_from_u64(plan.seed);
        let futures = filter.sample_futures(plan.num_samples, plan.horizon, &mut rng).map_err(tracking_error)?;
        if let Some(i) = futures.states.iter().position(|v| !v.is_finite()) {
            let s = self.model.state_dim();
            return Err(ServiceError::new(
                ErrorKind::FailedPrecondition,
                format!(
                    "a sampled future left the model's range (sample {} step {} is not finite)",
                    i / (s * plan.horizon),
                    (i / s) % plan.horizon
                ),
            ));
        }
        Ok(Some(futures.states))
    }

    /// Time of the last accepted measurement.
    pub fn last_timestamp(&self) -> Option<f64> {
        self.last_timestamp
    }
}
