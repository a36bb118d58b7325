//! The tracking study: paper Fig. 2d (tracking the predator-prey state from noisy measurements
//! with 100 particles, the generator as proposal) with numbers over many random systems, and
//! the ambiguous-start experiment that needs the mixture.
//!
//! # Fig. 2d study
//! For each of `systems` random Lotka-Volterra systems (parameters and state drawn as in
//! training), the truth is the stochastic variant of the model's system (multiplicative process
//! noise `process_noise`, see [`gantrack_core::systems::lotka_volterra`]) over `horizon` steps; every
//! step both components are measured with absolute Gaussian noise `measurement_std`. Every
//! filter starts from the true history window shifted rigidly per particle by
//! `N(0, initial_spread²)` and runs with these proposals:
//! - the generator alone (the paper's implicit proposal; its sample spread is its only noise);
//! - the generator plus additive process noise, calibrated on simulated windows of the true
//!   system ([`calibrate_generator_noise`]) unless given;
//! - the oracle: the true dynamics of that system with the truth's process noise (the correctly
//!   specified Bayesian filter, so its 90 % intervals should cover about 90 %);
//! - constant velocity, whose process noise is fitted as the RMS second difference of
//!   simulated true trajectories (the one-step prediction error of constant velocity).
//!
//! Metrics over all systems, steps and both components: RMSE of the posterior mean against
//! the truth; coverage of the equal-tailed 90 % credible interval of each marginal; average
//! effective sample size after the measurement update (summed over components).
//!
//! # Ambiguous start
//! With only the prey observed, the system `(a, b/k, c, d)` at `(x, k y)` produces exactly the
//! same prey path as `(a, b, c, d)` at `(x, y)` (see [`scenario`]). Each run starts from two
//! equally weighted hypotheses, the true window and such a decoy, measures only the prey for
//! `ambiguous_steps` steps (the exact posterior stays 1/2 : 1/2) and then the predators too,
//! which decides. A single filter (one component) resamples both hypotheses together and drifts
//! to one of them; the mixture keeps one component per hypothesis. Counted per run: whether the
//! mass on the true mode stayed at or above 1 % until the decision, and whether it ends above 1/2.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use crate::plot::{
    BandOptions, BandPanel, Figure, LegendPosition, LinePlotOptions, PlotError, Rgb, ScatterOptions, Series, band_plot,
    line_plot, palette_color, scatter_plot,
};
use gantrack_core::model::tracking::TrackingDefaults;
use gantrack_core::seeds::sub_seed;
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::lotka_volterra::{self, LvParams, LvSettings, LvTrajectory};
use gantrack_infer::model::LoadedModel;
use gantrack_infer::rollout::ActionSampler;
use gantrack_infer::tracking::{
    ClusteringOptions, ConstantVelocityProposal, FilterOptions, GaussianMeasurement, GeneratorProposal, Hypothesis,
    InitialBelief, LvOracleProposal, Measurement, MeasurementModel, MixtureFilter, ProcessNoise, Proposal,
    TrackingError, TrackingSetup,
};

/// Errors of the study.
#[derive(Debug, thiserror::Error)]
pub enum TrackingStudyError {
    /// Options that cannot run.
    #[error("invalid study options: {0}")]
    InvalidOptions(String),
    /// The model does not fit the study.
    #[error("model: {0}")]
    Model(String),
    /// A filter failed where the study cannot continue.
    #[error(transparent)]
    Tracking(#[from] TrackingError),
    /// A figure could not be drawn or written.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// The report could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}

/// The generator and its system, as the study uses them.
#[derive(Clone)]
pub struct TrackedModel {
    /// The generator (or any action sampler for the Lotka-Volterra system).
    pub sampler: Arc<dyn ActionSampler>,
    /// The system it acts on.
    pub system: Arc<dyn DynamicSystem>,
    /// The Lotka-Volterra settings it was trained with.
    pub settings: LvSettings,
    /// One line describing the model, for the report.
    pub description: String,
    /// The card's tracking defaults (what a scene that gives only `measurement_std` gets).
    pub tracking: Option<TrackingDefaults>,
}

impl TrackedModel {
    /// From a loaded model directory; it must be a Lotka-Volterra model.
    pub fn from_loaded(model: LoadedModel) -> Result<Self, TrackingStudyError> {
        let card = &model.card;
        if card.system.kind != lotka_volterra::KIND {
            return Err(TrackingStudyError::Model(format!("'{}' is not a Lotka-Volterra model", card.system.kind)));
        }
        let settings: LvSettings = serde_json::from_value(card.system.settings.clone())
            .map_err(|e| TrackingStudyError::Model(format!("Lotka-Volterra settings: {e}")))?;
        let training = &card.training;
        let iterations = training.get("iterations_run").and_then(|v| v.as_u64());
        let gamma = training.get("settings").and_then(|s| s.get("gamma")).and_then(|v| v.as_f64());
        let description = format!(
            "`{}` (card name `{}`, {} training iterations, γ = {}, test MAE {})",
            model.dir.display(),
            card.name,
            iterations.map_or("?".into(), |i| i.to_string()),
            gamma.map_or("?".into(), |g| format!("{g}")),
            card.metrics.get("test_mae").map_or("?".into(), |m| format!("{m:.4}"))
        );
        let tracking = card.tracking.clone();
        Ok(Self {
            sampler: Arc::new(model.predictor),
            system: Arc::from(model.system),
            settings,
            description,
            tracking,
        })
    }
}

/// Settings of the study. Defaults are the documented study (see `docs/results/tracking.md`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrackingStudyOptions {
    /// Random systems of the Fig. 2d study.
    pub systems: usize,
    /// Particles per filter.
    pub particles: usize,
    /// Tracked steps per system.
    pub horizon: usize,
    /// Standard deviation of the absolute measurement noise on x and y.
    pub measurement_std: f64,
    /// Multiplicative process noise σ of the true system (and of the oracle).
    pub process_noise: f64,
    /// Process noise σ of the oracle proposal; `None` uses the truth's (the correctly
    /// specified filter). Needed when the truth is deterministic (`process_noise` 0).
    pub oracle_process_noise: Option<f64>,
    /// Relative process noise (both components) of the extra "generator + relative process
    /// noise" proposal; `None` calibrates it per component on simulated windows (see
    /// [`calibrate_generator_noise`]); `Some(0.0)` leaves the row out.
    pub generator_process_noise: Option<f64>,
    /// Standard deviation of the initial belief's rigid shift, per component.
    pub initial_spread: f64,
    /// Runs of the ambiguous-start experiment (0 skips it).
    pub ambiguous_runs: usize,
    /// Smallest ratio (or inverse ratio) of the decoy's predator count to the truth's.
    pub decoy_min_ratio: f64,
    /// Steps with prey-only measurements before the predators are measured too.
    pub ambiguous_steps: usize,
    /// Measurement noise of the prey count in the ambiguous experiment.
    pub ambiguous_measurement_std: f64,
    /// Relative initial spread (fraction of each component) in the ambiguous experiment.
    pub ambiguous_spread: f64,
    /// Master seed; every system and filter derives its own.
    pub seed: u64,
}

impl Default for TrackingStudyOptions {
    fn default() -> Self {
        Self {
            systems: 200,
            particles: 100,
            horizon: 50,
            measurement_std: 0.05,
            process_noise: 0.1,
            oracle_process_noise: None,
            generator_process_noise: None,
            initial_spread: 0.05,
            ambiguous_runs: 100,
            decoy_min_ratio: 1.3,
            ambiguous_steps: 30,
            ambiguous_measurement_std: 0.02,
            ambiguous_spread: 0.05,
            seed: 0,
        }
    }
}

impl TrackingStudyOptions {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), TrackingStudyError> {
        let bad = |m: &str| Err(TrackingStudyError::InvalidOptions(m.into()));
        if self.systems == 0 || self.particles == 0 || self.horizon == 0 {
            return bad("systems, particles and horizon must be positive");
        }
        if self.systems > 100_000 || self.particles > 100_000 || self.horizon > 10_000 || self.ambiguous_runs > 100_000
        {
            return bad("systems, particles, horizon or ambiguous runs are implausibly large");
        }
        let positive = [self.measurement_std, self.ambiguous_measurement_std, self.decoy_min_ratio];
        if positive.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return bad("measurement noise and decoy factor must be positive");
        }
        let oracle = self.oracle_process_noise.unwrap_or(0.0);
        let generator = self.generator_process_noise.unwrap_or(0.0);
        let non_negative = [self.process_noise, oracle, generator, self.initial_spread, self.ambiguous_spread];
        if non_negative.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return bad("process noise and spreads must be finite and >= 0");
        }
        if self.decoy_min_ratio <= 1.0 {
            return bad("decoy_min_ratio must exceed 1 (otherwise the decoy can equal the truth)");
        }
        Ok(())
    }
}

/// Which proposal a filter runs with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Generator,
    GeneratorWithNoise,
    /// The generator with the card's tracking defaults, as `gantrack-serve` runs a default scene.
    CardDefaults,
    Oracle,
    ConstantVelocity,
}

impl Kind {
    fn label(self) -> &'static str {
        match self {
            Kind::Generator => "generator",
            Kind::GeneratorWithNoise => "generator + relative process noise",
            Kind::CardDefaults => "generator with the card's tracking defaults (as served)",
            Kind::Oracle => "oracle (true dynamics + process noise)",
            Kind::ConstantVelocity => "constant velocity",
        }
    }
}

/// Metrics of one proposal over all systems.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ProposalMetrics {
    /// Proposal name.
    pub proposal: String,
    /// Systems tracked to the end.
    pub runs: usize,
    /// Systems where the filter failed (error), left out of the metrics.
    pub failures: usize,
    /// RMSE of the posterior mean over systems, steps and both components.
    pub rmse: f64,
    /// RMSE of x and of y.
    pub rmse_per_component: [f64; 2],
    /// Fraction of truths inside the 90 % credible interval (both components).
    pub coverage: f64,
    /// Coverage of x and of y.
    pub coverage_per_component: [f64; 2],
    /// Mean effective sample size after the update (summed over components).
    pub mean_ess: f64,
    /// Mean number of mixture components.
    pub mean_components: f64,
    /// Mean wall time of one filter step in milliseconds.
    pub ms_per_step: f64,
    /// RMSE at each step (over systems and components).
    pub rmse_by_step: Vec<f64>,
    /// Coverage at each step.
    pub coverage_by_step: Vec<f64>,
    /// Per-system RMSE: median, 90th percentile and maximum over the systems.
    pub system_rmse_quantiles: [f64; 3],
}

/// One tracked system for the figure.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrackExample {
    /// Proposal name.
    pub proposal: String,
    /// Time of each step.
    pub time: Vec<f64>,
    /// True state per step.
    pub truth: Vec<[f64; 2]>,
    /// Measurement per step.
    pub measurements: Vec<[f64; 2]>,
    /// Posterior mean per step.
    pub mean: Vec<[f64; 2]>,
    /// Lower edge of the 90 % interval per step.
    pub lower: Vec<[f64; 2]>,
    /// Upper edge of the 90 % interval per step.
    pub upper: Vec<[f64; 2]>,
}

/// Outcome counts of one filter in the ambiguous experiment.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AmbiguousMetrics {
    /// Filter description (single or mixture, proposal).
    pub filter: String,
    /// Runs completed.
    pub runs: usize,
    /// Runs that failed with an error.
    pub failures: usize,
    /// Runs whose mass on the true mode never fell below 1 % before the decision step.
    pub kept_until_decision: usize,
    /// Mean number of particles on the true mode at the last prey-only step.
    pub mean_true_particles_at_decision: f64,
    /// Runs with at least 5 % of the particles on the true mode at the last prey-only step
    /// (the true hypothesis is still represented when the decisive measurement comes).
    pub represented_at_decision: usize,
    /// Mean of |mass on the true mode - 1/2| at the last prey-only step (the exact posterior
    /// there is 1/2: both systems explain every prey measurement equally well).
    pub mean_imbalance_at_decision: f64,
    /// Runs with more than half of the mass on the true mode right after the first predator
    /// measurement.
    pub decided_at_once: usize,
    /// RMSE of the posterior mean over the first five steps with predator measurements.
    pub rmse_after_decision: f64,
    /// Runs ending with more than half of the mass on the true mode.
    pub ended_on_truth: usize,
    /// Mean mass on the true mode at each step.
    pub mean_true_mass_by_step: Vec<f64>,
}

/// One ambiguous run for the figure: posterior draws of the predator count over time.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AmbiguousExample {
    /// Filter description.
    pub filter: String,
    /// Time of each step.
    pub time: Vec<f64>,
    /// True predator count.
    pub truth_y: Vec<f64>,
    /// The decoy's predator count (noise-free continuation).
    pub decoy_y: Vec<f64>,
    /// Posterior draws `(time, y)`.
    pub draws: Vec<(f64, f64)>,
}

/// Everything the report shows.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrackingStudy {
    /// The options run.
    pub options: TrackingStudyOptions,
    /// Model description.
    pub model: String,
    /// The card's tracking defaults (the "as served" row's setup).
    pub card_tracking: Option<TrackingDefaults>,
    /// Sample period of the system.
    pub sample_period: f64,
    /// Fitted process noise of the constant-velocity proposal.
    pub cv_noise_std: f64,
    /// Relative noise of the "generator + relative process noise" proposal (calibrated or given).
    pub generator_noise_std: [f64; 2],
    /// The generator's one-step statistics on simulated windows (always measured).
    pub calibration: GeneratorCalibration,
    /// Process noise of the system the model was trained on (from its card).
    pub model_process_noise: f64,
    /// RMSE of the raw measurements against the truth (reference).
    pub measurement_rmse: f64,
    /// Per proposal.
    pub proposals: Vec<ProposalMetrics>,
    /// The example system for the figures, per proposal.
    pub examples: Vec<TrackExample>,
    /// Ambiguous experiment per filter.
    pub ambiguous: Vec<AmbiguousMetrics>,
    /// The example ambiguous run per filter.
    pub ambiguous_examples: Vec<AmbiguousExample>,
    /// Index of the ambiguous run shown in the figures.
    pub ambiguous_example_run: usize,
    /// Wall time of the whole study in seconds.
    pub elapsed_s: f64,
}

/// RMS of the true second differences `x_{t+1} - 2 x_t + x_{t-1}` over simulated trajectories:
/// the one-step prediction error of a constant-velocity model.
fn fit_constant_velocity_noise(settings: &LvSettings, horizon: usize, seed: u64) -> f64 {
    let mut rng = StdRng::seed_from_u64(seed);
    let (mut sum, mut count) = (0.0, 0usize);
    for _ in 0..500 {
        let traj = LvTrajectory::sample(settings, horizon, &mut rng);
        let states: Vec<[f64; 2]> = traj.history.iter().chain(&traj.future).copied().collect();
        for w in states.windows(3) {
            sum += (0..2).map(|k| (w[2][k] - 2.0 * w[1][k] + w[0][k]).powi(2)).sum::<f64>();
            count += 2;
        }
    }
    (sum / count.max(1) as f64).sqrt()
}

/// Per-component relative (log-scale) noise that makes the generator's one-step spread match
/// its one-step error, on 2000 windows simulated from the true system (cut like the training
/// windows, up to `train_offset_span` samples along the orbit), in log space: the proposal's
/// variance `Var[G] + q²` should equal the squared error of the generator's mean prediction,
/// `E[(y - E G)²]`. With two draws `g1, g2` per window, `E[(y - g1)²] = E[(y - E G)²] + Var[G]`
/// and `E[(g1 - g2)²] = 2 Var[G]`, so `q² = max(0, E[(y - g1)²] - E[(g1 - g2)²])`. (A generator
/// that samples the true conditional distribution gets `q = 0`.) Windows where a draw is not
/// positive are skipped (the log is undefined there).
pub fn calibrate_generator_noise(
    model: &TrackedModel,
    settings: &LvSettings,
    seed: u64,
) -> Result<GeneratorCalibration, TrackingStudyError> {
    let n = 2000;
    let h = settings.history_len;
    let mut rng = StdRng::seed_from_u64(seed);
    let mut windows = Vec::with_capacity(n * h * 2);
    let mut truth_next = Vec::with_capacity(n);
    for _ in 0..n {
        let offset = rng.random_range(0..=settings.train_offset_span);
        let traj = LvTrajectory::sample(settings, offset + 1, &mut rng);
        let states: Vec<[f64; 2]> = traj.history.iter().chain(&traj.future).copied().collect();
        let end = h - 1 + offset;
        windows.extend(window_f32(&states[end + 1 - h..=end]));
        truth_next.push(states[end + 1]);
    }
    let draw = |rng: &mut StdRng| -> Result<Vec<f32>, TrackingStudyError> {
        let mut actions = vec![0.0f32; n * 2];
        model.sampler.sample_actions(&windows, n, rng, &mut actions).map_err(TrackingError::from)?;
        let mut next = vec![0.0f32; n * 2];
        for r in 0..n {
            let newest = &windows[(r * h + h - 1) * 2..(r * h + h) * 2];
            model.system.apply_action(newest, &actions[r * 2..r * 2 + 2], &mut next[r * 2..r * 2 + 2]);
        }
        Ok(next)
    };
    let (first, second) = (draw(&mut rng)?, draw(&mut rng)?);
    let mut c = GeneratorCalibration { noise: [0.0; 2], mean_error_rms: [0.0; 2], spread: [0.0; 2] };
    for k in 0..2 {
        let (mut sq, mut var, mut used) = (0.0, 0.0, 0usize);
        for r in 0..n {
            let (g1, g2) = (first[r * 2 + k] as f64, second[r * 2 + k] as f64);
            if g1 > 0.0 && g2 > 0.0 && truth_next[r][k] > 0.0 {
                sq += (truth_next[r][k].ln() - g1.ln()).powi(2);
                var += (g1.ln() - g2.ln()).powi(2) / 2.0;
                used += 1;
            }
        }
        if used == 0 {
            return Err(TrackingStudyError::Model("the generator drew no positive states to calibrate on".into()));
        }
        let used = used as f64;
        c.noise[k] = ((sq - 2.0 * var) / used).max(0.0).sqrt();
        c.mean_error_rms[k] = ((sq - var) / used).max(0.0).sqrt();
        c.spread[k] = (var / used).sqrt();
    }
    Ok(c)
}

/// The generator's one-step statistics (log scale, per component) and the noise they call for.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GeneratorCalibration {
    /// Calibrated relative process noise `q`.
    pub noise: [f64; 2],
    /// RMS error of the generator's mean one-step prediction, `sqrt(E[(ln y - E ln G)²])`.
    pub mean_error_rms: [f64; 2],
    /// The generator's own one-step spread, `sqrt(Var[ln G])`.
    pub spread: [f64; 2],
}

/// Per-step record of one filter run.
struct Track {
    mean: Vec<[f64; 2]>,
    lower: Vec<[f64; 2]>,
    upper: Vec<[f64; 2]>,
    ess: Vec<f64>,
    components: Vec<usize>,
    seconds: f64,
}

fn run_track(
    proposal: Arc<dyn Proposal>,
    model: Arc<dyn MeasurementModel>,
    belief: &InitialBelief,
    options: FilterOptions,
    measurements: &[Measurement],
) -> Result<Track, TrackingError> {
    let mut filter = MixtureFilter::new(proposal, model, belief, options)?;
    let n = measurements.len();
    let mut track = Track {
        mean: Vec::with_capacity(n),
        lower: Vec::with_capacity(n),
        upper: Vec::with_capacity(n),
        ess: Vec::with_capacity(n),
        components: Vec::with_capacity(n),
        seconds: 0.0,
    };
    for z in measurements {
        let start = Instant::now();
        let report = filter.step(Some(z), None)?;
        track.seconds += start.elapsed().as_secs_f64();
        let ci = filter.credible_intervals(0.9)?;
        let e = &report.estimate;
        track.mean.push([e.mean[0], e.mean[1]]);
        track.lower.push([ci[0].0, ci[1].0]);
        track.upper.push([ci[0].1, ci[1].1]);
        track.ess.push(e.components.iter().map(|c| c.ess).sum());
        track.components.push(e.components.len());
    }
    Ok(track)
}

fn build_proposal(
    kind: Kind,
    model: &TrackedModel,
    params: LvParams,
    oracle_settings: &LvSettings,
    cv_noise: f64,
    generator_noise: [f64; 2],
) -> Result<Arc<dyn Proposal>, TrackingError> {
    Ok(match kind {
        Kind::Generator => Arc::new(GeneratorProposal::new(model.sampler.clone(), model.system.clone())?),
        Kind::CardDefaults => Arc::new(
            GeneratorProposal::new(model.sampler.clone(), model.system.clone())?
                .with_process_noise(card_setup(model.tracking.as_ref()).process_noise())?,
        ),
        Kind::GeneratorWithNoise => Arc::new(
            GeneratorProposal::new(model.sampler.clone(), model.system.clone())?
                .with_process_noise(ProcessNoise::Relative(generator_noise.iter().map(|q| *q as f32).collect()))?,
        ),
        Kind::Oracle => Arc::new(LvOracleProposal::new(params, oracle_settings.clone())?),
        Kind::ConstantVelocity => {
            Arc::new(ConstantVelocityProposal::new(oracle_settings.history_len, vec![cv_noise as f32; 2])?)
        }
    })
}

/// The card-defaults row's setup in words.
fn describe_card_setup(study: &TrackingStudy) -> String {
    let setup = card_setup(study.card_tracking.as_ref());
    let origin =
        if study.card_tracking.is_some() { "the card's defaults" } else { "no defaults in the card: the fallback" };
    format!(
        "{origin}: {} particles, process noise {:?}, roughening {}, gate level {} per agent and jointly, re-acquisition after {} rejections",
        setup.particles, setup.noise, setup.roughening, setup.gate_level, setup.reacquire_after
    )
}

/// The filter setup of a default scene of `model` (the card's defaults, else the fallback).
fn card_setup(tracking: Option<&TrackingDefaults>) -> TrackingSetup {
    TrackingSetup::for_card(tracking, 2, super::tracking_defaults::DEFAULT_PARTICLES)
}

/// Filter options of `kind`: the card's setup (gate per agent and jointly, roughening, its
/// particle count) for [`Kind::CardDefaults`], the plain filter with the study's particles
/// otherwise.
fn filter_options_for(
    kind: Kind,
    model: &TrackedModel,
    particles: usize,
    seed: u64,
) -> Result<FilterOptions, TrackingError> {
    match kind {
        Kind::CardDefaults => card_setup(model.tracking.as_ref()).filter_options(
            seed,
            ClusteringOptions::default(),
            vec![vec![0], vec![1]],
        ),
        _ => Ok(FilterOptions::new(particles, seed)),
    }
}

#[derive(Default)]
struct Accumulator {
    sq: [f64; 2],
    inside: [usize; 2],
    values: usize,
    ess: f64,
    components: f64,
    steps: usize,
    seconds: f64,
    runs: usize,
    failures: usize,
    sq_by_step: Vec<f64>,
    system_rmse: Vec<f64>,
    inside_by_step: Vec<usize>,
}

impl Accumulator {
    fn add(&mut self, track: &Track, truth: &[[f64; 2]]) {
        if self.sq_by_step.len() < truth.len() {
            self.sq_by_step.resize(truth.len(), 0.0);
            self.inside_by_step.resize(truth.len(), 0);
        }
        let mut system_sq = 0.0;
        for (t, x) in truth.iter().enumerate() {
            for (k, &truth_k) in x.iter().enumerate() {
                let e = track.mean[t][k] - truth_k;
                system_sq += e * e;
                self.sq[k] += e * e;
                self.sq_by_step[t] += e * e;
                let inside = track.lower[t][k] <= truth_k && truth_k <= track.upper[t][k];
                self.inside[k] += usize::from(inside);
                self.inside_by_step[t] += usize::from(inside);
            }
        }
        self.system_rmse.push((system_sq / (2 * truth.len().max(1)) as f64).sqrt());
        self.values += truth.len();
        self.ess += track.ess.iter().sum::<f64>();
        self.components += track.components.iter().sum::<usize>() as f64;
        self.steps += truth.len();
        self.seconds += track.seconds;
        self.runs += 1;
    }

    fn finish(mut self, proposal: &str) -> ProposalMetrics {
        let v = self.values.max(1) as f64;
        let runs = self.runs.max(1) as f64;
        self.system_rmse.sort_by(f64::total_cmp);
        let at = |p: f64| {
            let n = self.system_rmse.len();
            if n == 0 { f64::NAN } else { self.system_rmse[((p * (n - 1) as f64).round() as usize).min(n - 1)] }
        };
        ProposalMetrics {
            system_rmse_quantiles: [at(0.5), at(0.9), at(1.0)],
            proposal: proposal.into(),
            runs: self.runs,
            failures: self.failures,
            rmse: ((self.sq[0] + self.sq[1]) / (2.0 * v)).sqrt(),
            rmse_per_component: [(self.sq[0] / v).sqrt(), (self.sq[1] / v).sqrt()],
            coverage: (self.inside[0] + self.inside[1]) as f64 / (2.0 * v),
            coverage_per_component: [self.inside[0] as f64 / v, self.inside[1] as f64 / v],
            mean_ess: self.ess / self.steps.max(1) as f64,
            mean_components: self.components / self.steps.max(1) as f64,
            ms_per_step: 1e3 * self.seconds / self.steps.max(1) as f64,
            rmse_by_step: self.sq_by_step.iter().map(|s| (s / (2.0 * runs)).sqrt()).collect(),
            coverage_by_step: self.inside_by_step.iter().map(|c| *c as f64 / (2.0 * runs)).collect(),
        }
    }
}

/// Runs the whole study; `progress` receives one line per finished block of work.
pub fn run_tracking_study(
    model: &TrackedModel,
    options: &TrackingStudyOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<TrackingStudy, TrackingStudyError> {
    options.validate()?;
    let started = Instant::now();
    let base = &model.settings;
    base.validate().map_err(TrackingStudyError::Model)?;
    if model.sampler.history_len() != base.history_len || model.sampler.state_dim() != 2 {
        return Err(TrackingStudyError::Model(format!(
            "the sampler has history {} and state {}, the Lotka-Volterra settings history {} and state 2",
            model.sampler.history_len(),
            model.sampler.state_dim(),
            base.history_len
        )));
    }
    let truth_settings = LvSettings { process_noise: options.process_noise, ..base.clone() };
    let oracle_settings =
        LvSettings { process_noise: options.oracle_process_noise.unwrap_or(options.process_noise), ..base.clone() };
    let cv_noise = fit_constant_velocity_noise(&truth_settings, options.horizon, sub_seed(options.seed, 1, 0));
    let measurement_model: Arc<dyn MeasurementModel> =
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], options.measurement_std)?);
    let mut kinds = vec![Kind::Generator, Kind::CardDefaults, Kind::Oracle, Kind::ConstantVelocity];
    let calibration = calibrate_generator_noise(model, &truth_settings, sub_seed(options.seed, 6, 0))?;
    let generator_noise = options.generator_process_noise.map_or(calibration.noise, |q| [q, q]);
    if generator_noise.iter().any(|q| *q > 0.0) {
        kinds.insert(1, Kind::GeneratorWithNoise);
    }
    let mut acc: Vec<Accumulator> = kinds.iter().map(|_| Accumulator::default()).collect();
    let mut examples = Vec::new();
    let (mut meas_sq, mut meas_n) = (0.0, 0usize);
    let sample_period = base.sample_period();
    for i in 0..options.systems {
        let mut rng = StdRng::seed_from_u64(sub_seed(options.seed, 2, i as u64));
        let traj = LvTrajectory::sample(&truth_settings, options.horizon, &mut rng);
        let mut zs = Vec::with_capacity(options.horizon);
        let mut raw = Vec::with_capacity(options.horizon);
        for x in &traj.future {
            let z = [
                x[0] + options.measurement_std * rng.sample::<f64, _>(StandardNormal),
                x[1] + options.measurement_std * rng.sample::<f64, _>(StandardNormal),
            ];
            meas_sq += (z[0] - x[0]).powi(2) + (z[1] - x[1]).powi(2);
            meas_n += 2;
            raw.push(z);
            zs.push(Measurement::full(z.to_vec()));
        }
        let spread = vec![options.initial_spread as f32; 2];
        let belief = InitialBelief::history(traj.history_f32(), spread);
        for (k, &kind) in kinds.iter().enumerate() {
            let proposal = build_proposal(kind, model, traj.params, &oracle_settings, cv_noise, generator_noise)?;
            let filter_options =
                filter_options_for(kind, model, options.particles, sub_seed(options.seed, 3, i as u64))?;
            match run_track(proposal, measurement_model.clone(), &belief, filter_options, &zs) {
                Ok(track) => {
                    acc[k].add(&track, &traj.future);
                    if i == 0 {
                        examples.push(TrackExample {
                            proposal: kind.label().into(),
                            time: (1..=options.horizon).map(|t| t as f64 * sample_period).collect(),
                            truth: traj.future.clone(),
                            measurements: raw.clone(),
                            mean: track.mean,
                            lower: track.lower,
                            upper: track.upper,
                        });
                    }
                }
                Err(e) => {
                    acc[k].failures += 1;
                    tracing::warn!(system = i, proposal = kind.label(), error = %e, "tracking failed");
                }
            }
        }
        if (i + 1) % 20 == 0 || i + 1 == options.systems {
            progress(&format!("Fig. 2d study: {}/{} systems", i + 1, options.systems));
        }
    }
    let proposals: Vec<ProposalMetrics> = acc.into_iter().zip(&kinds).map(|(a, k)| a.finish(k.label())).collect();
    let (ambiguous, ambiguous_examples, ambiguous_example_run) =
        run_ambiguous(model, options, &truth_settings, generator_noise, progress)?;
    Ok(TrackingStudy {
        options: options.clone(),
        model: model.description.clone(),
        card_tracking: model.tracking.clone(),
        sample_period,
        cv_noise_std: cv_noise,
        generator_noise_std: generator_noise,
        calibration,
        model_process_noise: base.process_noise,
        measurement_rmse: (meas_sq / meas_n.max(1) as f64).sqrt(),
        proposals,
        examples,
        ambiguous,
        ambiguous_examples,
        ambiguous_example_run,
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}

/// One ambiguous scenario: the truth and a decoy system with the same prey counts.
struct Scenario {
    /// Parameters of the truth.
    params: LvParams,
    /// Parameters of the decoy: `b / k` instead of `b`.
    decoy_params: LvParams,
    /// Ratio `k` of the decoy's predator count to the truth's.
    ratio: f64,
    /// The truth's history window and future (stochastic).
    truth_history: Vec<[f64; 2]>,
    truth: Vec<[f64; 2]>,
}

impl Scenario {
    /// The decoy's state at a truth state: the same prey, `k` times the predators.
    fn decoy(&self, s: [f64; 2]) -> [f64; 2] {
        [s[0], self.ratio * s[1]]
    }
}

/// Draws the decoy's predation rate `b'` in the parameter range with `b / b'` at least
/// `min_ratio` away from 1 (either side; the farther end of the range if neither side can).
fn decoy_predation(b: f64, settings: &LvSettings, min_ratio: f64, rng: &mut StdRng) -> f64 {
    let (lo, hi) = (settings.param_low, settings.param_high);
    let below = (lo, (b / min_ratio).min(hi));
    let above = ((b * min_ratio).max(lo), hi);
    let len = |r: (f64, f64)| (r.1 - r.0).max(0.0);
    let total = len(below) + len(above);
    if total <= 0.0 {
        return if b - lo > hi - b { lo } else { hi };
    }
    let u = rng.random::<f64>() * total;
    if u < len(below) { below.0 + u } else { above.0 + (u - len(below)) }
}

/// `x' = x (a - b y)` and `y' = y (c x - d)`: with only `x` observed, the system
/// `(a, b / k, c, d)` from `(x, k y)` produces exactly the same prey path as `(a, b, c, d)` from
/// `(x, y)` for any `k`, also with the multiplicative process noise (scaling `y` commutes with
/// it). So the decoy is a second, equally valid explanation of every prey measurement.
fn scenario(options: &TrackingStudyOptions, settings: &LvSettings, rng: &mut StdRng) -> Scenario {
    let traj = LvTrajectory::sample(settings, options.horizon, rng);
    let b_decoy = decoy_predation(traj.params.b, settings, options.decoy_min_ratio, rng);
    let ratio = traj.params.b / b_decoy;
    Scenario {
        params: traj.params,
        decoy_params: LvParams { b: b_decoy, ..traj.params },
        ratio,
        truth_history: traj.history,
        truth: traj.future,
    }
}

/// The exact model of the ambiguous scenario: it knows the candidate systems but not which
/// one is true. Each particle moves by the true dynamics (with the truth's process noise) of
/// the candidate that best explains its own last transition, so the particles of each
/// hypothesis keep their system, as the generator's particles do through their histories.
struct CandidateOracle {
    candidates: [LvParams; 2],
    settings: LvSettings,
}

impl Proposal for CandidateOracle {
    fn name(&self) -> &str {
        "two-system oracle"
    }
    fn state_dim(&self) -> usize {
        2
    }
    fn history_len(&self) -> usize {
        self.settings.history_len
    }
    fn propagate(
        &self,
        windows: &[f32],
        rows: usize,
        _exterior: Option<&gantrack_infer::tracking::Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
    ) -> Result<(), TrackingError> {
        let h = self.settings.history_len;
        if h < 2 || windows.len() != rows * h * 2 || next.len() != rows * 2 {
            return Err(TrackingError::InvalidConfig("two-system oracle: bad buffers or a one-state history".into()));
        }
        let deterministic = LvSettings { process_noise: 0.0, ..self.settings.clone() };
        for r in 0..rows {
            let w = &windows[r * h * 2..(r + 1) * h * 2];
            let state = |t: usize| [w[t * 2] as f64, w[t * 2 + 1] as f64];
            let (previous, newest) = (state(h - 2), state(h - 1));
            let miss = |p: &LvParams| {
                let predicted = p.advance(&deterministic, previous, false);
                (predicted[0] - newest[0]).powi(2) + (predicted[1] - newest[1]).powi(2)
            };
            let params = if miss(&self.candidates[0]) <= miss(&self.candidates[1]) {
                &self.candidates[0]
            } else {
                &self.candidates[1]
            };
            let n = params.advance_noisy(&self.settings, newest, rng);
            next[r * 2] = n[0] as f32;
            next[r * 2 + 1] = n[1] as f32;
        }
        Ok(())
    }
}

fn window_f32(states: &[[f64; 2]]) -> Vec<f32> {
    states.iter().flat_map(|s| [s[0] as f32, s[1] as f32]).collect()
}

fn relative_spread(states: &[[f64; 2]], fraction: f64) -> Vec<f32> {
    let last = states.last().copied().unwrap_or([1.0, 1.0]);
    vec![(fraction * last[0].abs()) as f32, (fraction * last[1].abs()) as f32]
}

/// Posterior mass and number of the particles closer to the true predator count than to the
/// decoy's.
fn true_mode(filter: &MixtureFilter, truth_y: f64, decoy_y: f64) -> (f64, usize) {
    let p = filter.particles();
    p.states
        .chunks_exact(2)
        .zip(&p.log_weights)
        .filter(|(x, _)| (x[1] as f64 - truth_y).abs() < (x[1] as f64 - decoy_y).abs())
        .fold((0.0, 0), |(m, n), (_, l)| (m + l.exp(), n + 1))
}

/// Per step of one ambiguous run.
struct AmbiguousTrack {
    /// Mass on the true mode.
    masses: Vec<f64>,
    /// Particles on the true mode.
    particles: Vec<usize>,
    /// Squared error of the posterior mean, summed over both components.
    squared_errors: Vec<f64>,
    /// Posterior draws `(time, y)`.
    draws: Vec<(f64, f64)>,
}

fn ambiguous_track(
    mut filter: MixtureFilter,
    sc: &Scenario,
    zs: &[Measurement],
    time: &[f64],
    draw_seed: u64,
) -> Result<AmbiguousTrack, TrackingError> {
    let mut draw_rng = StdRng::seed_from_u64(draw_seed);
    let mut track =
        AmbiguousTrack { masses: Vec::new(), particles: Vec::new(), squared_errors: Vec::new(), draws: Vec::new() };
    for (t, z) in zs.iter().enumerate() {
        let report = filter.step(Some(z), None)?;
        let (mass, particles) = true_mode(&filter, sc.truth[t][1], sc.decoy(sc.truth[t])[1]);
        track.masses.push(mass);
        track.particles.push(particles);
        let m = &report.estimate.mean;
        track.squared_errors.push((m[0] - sc.truth[t][0]).powi(2) + (m[1] - sc.truth[t][1]).powi(2));
        for y in filter.sample_states(DRAWS_PER_STEP, &mut draw_rng)?.chunks_exact(2) {
            track.draws.push((time[t], y[1] as f64));
        }
    }
    Ok(track)
}

type AmbiguousOutput = (Vec<AmbiguousMetrics>, Vec<AmbiguousExample>, usize);

/// How the filters of the ambiguous experiment are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// One component: a plain particle filter.
    Single,
    /// The default mixture (re-clustering every 5 steps, merge, split, cap 4).
    Mixture,
    /// A mixture whose components stay the initial hypotheses (no re-clustering).
    FixedMixture,
}

impl Layout {
    fn label(self) -> &'static str {
        match self {
            Layout::Single => "single PF",
            Layout::Mixture => "mixture",
            Layout::FixedMixture => "mixture, no re-clustering",
        }
    }

    fn options(self, particles: usize, seed: u64) -> FilterOptions {
        match self {
            Layout::Single => FilterOptions::single(particles, seed),
            Layout::Mixture => FilterOptions::new(particles, seed),
            Layout::FixedMixture => {
                let mut o = FilterOptions::new(particles, seed);
                o.clustering.every = 0;
                o
            }
        }
    }
}

/// Posterior draws of y per step in the ambiguous figures.
const DRAWS_PER_STEP: usize = 25;

/// True-mode mass below which a filter has lost the true mode (one particle of 100).
const LOST_MASS: f64 = 0.01;

fn run_ambiguous(
    model: &TrackedModel,
    options: &TrackingStudyOptions,
    truth_settings: &LvSettings,
    generator_noise: [f64; 2],
    progress: &mut dyn FnMut(&str),
) -> Result<AmbiguousOutput, TrackingStudyError> {
    if options.ambiguous_runs == 0 {
        return Ok((Vec::new(), Vec::new(), 0));
    }
    // The exact model of the scenario, and the generator (with its noise if it has one).
    let generator = if generator_noise.iter().any(|q| *q > 0.0) { Kind::GeneratorWithNoise } else { Kind::Generator };
    let filters: Vec<(Kind, Layout)> = [Kind::Oracle, generator]
        .into_iter()
        .flat_map(|k| [Layout::Single, Layout::Mixture, Layout::FixedMixture].map(|l| (k, l)))
        .collect();
    let name = |(kind, layout): (Kind, Layout)| {
        let proposal = match kind {
            Kind::Oracle => "two-system oracle",
            Kind::GeneratorWithNoise => "generator + rel. noise",
            _ => "generator",
        };
        format!("{}, {proposal}", layout.label())
    };
    let measurement_model: Arc<dyn MeasurementModel> =
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], options.ambiguous_measurement_std)?);
    let horizon = options.horizon;
    let decision = options.ambiguous_steps.min(horizon);
    let mut metrics: Vec<AmbiguousMetrics> = filters
        .iter()
        .map(|&f| AmbiguousMetrics {
            filter: name(f),
            runs: 0,
            failures: 0,
            kept_until_decision: 0,
            mean_true_particles_at_decision: 0.0,
            represented_at_decision: 0,
            mean_imbalance_at_decision: 0.0,
            decided_at_once: 0,
            rmse_after_decision: 0.0,
            ended_on_truth: 0,
            mean_true_mass_by_step: vec![0.0; horizon],
        })
        .collect();
    let mut after_sq = vec![(0.0f64, 0usize); filters.len()];
    let mut example: Option<(usize, Vec<AmbiguousExample>)> = None;
    let mut first_examples: Option<Vec<AmbiguousExample>> = None;
    let sample_period = truth_settings.sample_period();
    let time: Vec<f64> = (1..=horizon).map(|t| t as f64 * sample_period).collect();
    for run in 0..options.ambiguous_runs {
        let mut rng = StdRng::seed_from_u64(sub_seed(options.seed, 4, run as u64));
        let sc = scenario(options, truth_settings, &mut rng);
        let noise = options.ambiguous_measurement_std;
        let zs: Vec<Measurement> = sc
            .truth
            .iter()
            .enumerate()
            .map(|(t, x)| {
                let zx = x[0] + noise * rng.sample::<f64, _>(StandardNormal);
                let zy = x[1] + noise * rng.sample::<f64, _>(StandardNormal);
                // Prey only while ambiguous; from the decision step on, the predators too.
                if t < decision { Measurement::new(vec![0], vec![zx]) } else { Measurement::full(vec![zx, zy]) }
            })
            .collect();
        let decoy_history: Vec<[f64; 2]> = sc.truth_history.iter().map(|s| sc.decoy(*s)).collect();
        let mut hyps = vec![
            Hypothesis {
                window: window_f32(&sc.truth_history),
                spread: relative_spread(&sc.truth_history, options.ambiguous_spread),
                weight: 1.0,
            },
            Hypothesis {
                window: window_f32(&decoy_history),
                spread: relative_spread(&decoy_history, options.ambiguous_spread),
                weight: 1.0,
            },
        ];
        if rng.random::<bool>() {
            hyps.swap(0, 1);
        }
        let belief = InitialBelief::Hypotheses(hyps);
        let mut run_examples = Vec::new();
        let (mut single_lost, mut mixture_kept) = (false, false);
        for (f, &(kind, layout)) in filters.iter().enumerate() {
            let seed = sub_seed(options.seed, 5, run as u64);
            let filter_options = layout.options(options.particles, seed);
            let proposal: Arc<dyn Proposal> = if kind == Kind::Oracle {
                Arc::new(CandidateOracle { candidates: [sc.params, sc.decoy_params], settings: truth_settings.clone() })
            } else {
                build_proposal(kind, model, sc.params, truth_settings, 0.0, generator_noise)?
            };
            let filter = MixtureFilter::new(proposal, measurement_model.clone(), &belief, filter_options);
            match filter.and_then(|f| ambiguous_track(f, &sc, &zs, &time, seed ^ 0xA5A5)) {
                Ok(track) => {
                    let m = &mut metrics[f];
                    m.runs += 1;
                    let last_ambiguous = decision.max(1) - 1;
                    let kept = track.masses[..=last_ambiguous].iter().all(|&x| x >= LOST_MASS);
                    m.kept_until_decision += usize::from(kept);
                    m.mean_true_particles_at_decision += track.particles[last_ambiguous] as f64;
                    let represented = 20 * track.particles[last_ambiguous] >= options.particles;
                    m.represented_at_decision += usize::from(represented);
                    m.mean_imbalance_at_decision += (track.masses[last_ambiguous] - 0.5).abs();
                    m.decided_at_once += usize::from(track.masses.get(decision).is_some_and(|&x| x > 0.5));
                    for e in track.squared_errors.iter().skip(decision).take(5) {
                        after_sq[f].0 += e;
                        after_sq[f].1 += 2;
                    }
                    m.ended_on_truth += usize::from(track.masses.last().is_some_and(|&x| x > 0.5));
                    m.mean_true_mass_by_step.iter_mut().zip(&track.masses).for_each(|(a, b)| *a += b);
                    // The figures show the generator's single filter and mixture.
                    if kind != Kind::Oracle && layout != Layout::FixedMixture {
                        match layout {
                            Layout::Single => single_lost = !represented,
                            Layout::Mixture => mixture_kept = represented,
                            Layout::FixedMixture => {}
                        }
                        run_examples.push(AmbiguousExample {
                            filter: name((kind, layout)),
                            time: time.clone(),
                            truth_y: sc.truth.iter().map(|s| s[1]).collect(),
                            decoy_y: sc.truth.iter().map(|s| sc.decoy(*s)[1]).collect(),
                            draws: track.draws,
                        });
                    }
                }
                Err(e) => {
                    metrics[f].failures += 1;
                    tracing::warn!(run, filter = %name((kind, layout)), error = %e, "ambiguous run failed");
                }
            }
        }
        let complete = run_examples.len() == 2;
        if first_examples.is_none() && complete {
            first_examples = Some(run_examples.clone());
        }
        // Show the first run where the single filter loses the true mode and the mixture keeps it.
        if example.is_none() && single_lost && mixture_kept && complete {
            example = Some((run, run_examples));
        }
        if (run + 1) % 20 == 0 || run + 1 == options.ambiguous_runs {
            progress(&format!("ambiguous start: {}/{} runs", run + 1, options.ambiguous_runs));
        }
    }
    for (m, (sq, n)) in metrics.iter_mut().zip(after_sq) {
        let runs = m.runs.max(1) as f64;
        m.mean_true_mass_by_step.iter_mut().for_each(|v| *v /= runs);
        m.mean_true_particles_at_decision /= runs;
        m.mean_imbalance_at_decision /= runs;
        m.rmse_after_decision = (sq / n.max(1) as f64).sqrt();
    }
    let (run, examples) = match (example, first_examples) {
        (Some((run, ex)), _) => (run, ex),
        (None, Some(ex)) => (0, ex),
        (None, None) => (0, Vec::new()),
    };
    Ok((metrics, examples, run))
}

pub(crate) fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> TrackingStudyError + '_ {
    move |source| TrackingStudyError::Io { path: path.display().to_string(), source }
}

/// The link to a figure from the report: relative to the report's directory if possible.
pub(crate) fn link(markdown: &Path, figure: &Path) -> String {
    let dir = markdown.parent().unwrap_or_else(|| Path::new(""));
    figure.strip_prefix(dir).unwrap_or(figure).display().to_string()
}

fn band_panels(example: &TrackExample) -> Vec<BandPanel> {
    (0..2)
        .map(|k| BandPanel {
            y_label: if k == 0 { "x (prey)".into() } else { "y (predator)".into() },
            time: example.time.clone(),
            truth: Some(example.truth.iter().map(|v| v[k]).collect()),
            measurements: example.time.iter().zip(&example.measurements).map(|(t, z)| (*t, z[k])).collect(),
            mean: example.mean.iter().map(|v| v[k]).collect(),
            lower: example.lower.iter().map(|v| v[k]).collect(),
            upper: example.upper.iter().map(|v| v[k]).collect(),
        })
        .collect()
}

/// Writes the figures into `figures` and the report to `markdown`.
pub fn write_tracking_report(
    study: &TrackingStudy,
    claim: Option<&TrackingStudy>,
    markdown: &Path,
    figures: &Path,
) -> Result<(), TrackingStudyError> {
    std::fs::create_dir_all(figures).map_err(io_error(figures))?;
    let o = &study.options;
    let mut fig_links = Vec::new();
    for ex in &study.examples {
        let file = figures.join(format!("fig2d-{}.svg", slug(&ex.proposal)));
        let title = format!("Tracking with the {} proposal, {} particles", ex.proposal, o.particles);
        let fig = Figure::new(title, "time", "population").with_size(900, 650);
        let opts = BandOptions { band_name: "90% credible interval".into(), ..Default::default() };
        band_plot(&file, &fig, &band_panels(ex), &opts)?;
        fig_links.push((ex.proposal.clone(), link(markdown, &file)));
    }
    let steps: Vec<f64> = (1..=o.horizon).map(|t| t as f64).collect();
    let rmse_file = figures.join("rmse-by-step.svg");
    let series: Vec<Series> = study
        .proposals
        .iter()
        .map(|p| Series::new(p.proposal.clone(), steps.iter().copied().zip(p.rmse_by_step.iter().copied()).collect()))
        .collect();
    line_plot(
        &rmse_file,
        &Figure::new(format!("RMSE of the posterior mean over {} systems", o.systems), "step", "RMSE"),
        &series,
        &LinePlotOptions { legend: LegendPosition::UpperLeft, ..Default::default() },
    )?;
    let coverage_file = figures.join("coverage-by-step.svg");
    let mut series: Vec<Series> = study
        .proposals
        .iter()
        .map(|p| {
            Series::new(p.proposal.clone(), steps.iter().copied().zip(p.coverage_by_step.iter().copied()).collect())
        })
        .collect();
    series.push(Series::new("nominal 90%", vec![(1.0, 0.9), (o.horizon as f64, 0.9)]).with_color(Rgb(0, 0, 0)));
    line_plot(
        &coverage_file,
        &Figure::new("Coverage of the 90% credible interval", "step", "coverage"),
        &series,
        &LinePlotOptions { y_range: Some((0.0, 1.0)), legend: LegendPosition::LowerLeft, ..Default::default() },
    )?;
    let mut ambiguous_links = Vec::new();
    for ex in &study.ambiguous_examples {
        let file = figures.join(format!("ambiguous-{}.svg", slug(&ex.filter)));
        let series = vec![
            Series::new("posterior draws", ex.draws.clone()).with_color(palette_color(0)),
            Series::new("truth", dense_path(&ex.time, &ex.truth_y)).with_color(Rgb(20, 20, 20)),
            Series::new("decoy", dense_path(&ex.time, &ex.decoy_y)).with_color(palette_color(3)),
        ];
        let fig = Figure::new(
            format!("Ambiguous start, {} (run {})", ex.filter, study.ambiguous_example_run),
            "time",
            "y (predator)",
        );
        scatter_plot(&file, &fig, &series, &ScatterOptions { radius: 2, opacity: 0.35, ..Default::default() })?;
        ambiguous_links.push((ex.filter.clone(), link(markdown, &file)));
    }
    let mass_file = figures.join("ambiguous-true-mass.svg");
    if !study.ambiguous.is_empty() {
        let series: Vec<Series> = study
            .ambiguous
            .iter()
            .map(|m| {
                Series::new(
                    m.filter.clone(),
                    steps.iter().copied().zip(m.mean_true_mass_by_step.iter().copied()).collect(),
                )
            })
            .collect();
        line_plot(
            &mass_file,
            &Figure::new(format!("Posterior mass on the true mode, mean of {} runs", o.ambiguous_runs), "step", "mass"),
            &series,
            &LinePlotOptions { y_range: Some((0.0, 1.0)), legend: LegendPosition::LowerRight, ..Default::default() },
        )?;
    }
    let mut text = render_markdown(
        study,
        &fig_links,
        &link(markdown, &rmse_file),
        &link(markdown, &coverage_file),
        &ambiguous_links,
        &link(markdown, &mass_file),
    );
    if let Some(claim) = claim {
        let section = render_claim(claim);
        text = match text.find("## Reproduce") {
            Some(at) => format!("{}{section}\n{}", &text[..at], &text[at..]),
            None => format!("{text}\n{section}"),
        };
    }
    if let Some(dir) = markdown.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    }
    std::fs::write(markdown, text).map_err(io_error(markdown))
}

/// The section on the paper's claim that the generator alone is a sufficient implicit proposal:
/// the stochastic system tracked at the process noise the stochastic model was trained on.
pub fn render_claim(claim: &TrackingStudy) -> String {
    use std::fmt::Write as _;
    let o = &claim.options;
    let mut md = String::new();
    let _ = writeln!(md, "## The paper's claim: the generator alone as the proposal\n");
    let _ = writeln!(
        md,
        "The paper uses the generator as a sufficient implicit proposal. Its fair test is a truth the generator was trained on: the stochastic system at the process noise σ = {} that {} was trained on (the card's training process noise: {}), tracked with that model and no added noise, {} systems x {} steps, {} particles, the same measurements (σ_z = {}) and filter as above; beside it the same generator with relative noise calibrated as above, the oracle (the exact model) and constant velocity. Raw measurement RMSE {:.4}.\n",
        o.process_noise,
        claim.model,
        claim.model_process_noise,
        o.systems,
        o.horizon,
        o.particles,
        o.measurement_std,
        claim.measurement_rmse
    );
    let _ =
        writeln!(md, "| proposal | RMSE | per-system RMSE: median / p90 / max | 90 % coverage | mean ESS | failed |");
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for p in &claim.proposals {
        let q = p.system_rmse_quantiles;
        let _ = writeln!(
            md,
            "| {} | {:.4} | {:.4} / {:.4} / {:.4} | {:.1} % | {:.1} | {} |",
            p.proposal,
            p.rmse,
            q[0],
            q[1],
            q[2],
            100.0 * p.coverage,
            p.mean_ess,
            p.failures
        );
    }
    let oracle = claim.proposals.iter().find(|p| p.proposal.starts_with("oracle")).map_or(f64::NAN, |p| p.rmse);
    if let Some(g) = claim.proposals.iter().find(|p| p.proposal == "generator") {
        let c = &claim.calibration;
        let _ = writeln!(
            md,
            "\nThe generator alone: RMSE {:.4} = {:.2} x the oracle's, coverage {:.1} % (target 85-95 %). On 2000 simulated windows of this very system its one-step spread (log scale) is ({:.4}, {:.4}) against an error of its mean prediction of ({:.4}, {:.4}): trained on the truth's own noise, {}.",
            g.rmse,
            g.rmse / oracle,
            100.0 * g.coverage,
            c.spread[0],
            c.spread[1],
            c.mean_error_rms[0],
            c.mean_error_rms[1],
            if g.coverage >= 0.85 && g.rmse <= 1.5 * oracle {
                "its samples are as wide as its error and the claim holds here"
            } else {
                "its samples are still narrower than its error, so as the filter's only noise they leave the posterior too narrow and the claim does not hold at this particle count"
            }
        );
    }
    md
}

/// A path as closely spaced points (the scatter figure has no lines): 8 per interval.
fn dense_path(time: &[f64], values: &[f64]) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(8 * time.len());
    for i in 0..time.len() {
        out.push((time[i], values[i]));
        if i + 1 < time.len() {
            for j in 1..8 {
                let f = j as f64 / 8.0;
                out.push((time[i] + f * (time[i + 1] - time[i]), values[i] + f * (values[i + 1] - values[i])));
            }
        }
    }
    out
}

/// File-name form of a label: the part before any parenthesis, lower case, words joined by '-'.
fn slug(label: &str) -> String {
    let head = label.split('(').next().unwrap_or(label);
    head.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
        .collect::<Vec<_>>()
        .join("-")
}

fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

fn render_markdown(
    study: &TrackingStudy,
    fig_links: &[(String, String)],
    rmse_link: &str,
    coverage_link: &str,
    ambiguous_links: &[(String, String)],
    mass_link: &str,
) -> String {
    use std::fmt::Write as _;
    let o = &study.options;
    let mut s = String::new();
    let _ = writeln!(s, "# Tracking: mixture particle filter with the generator as proposal (Fig. 2d)\n");
    let _ = writeln!(
        s,
        "Generated by `gantrack-train tracking-study` (seed {}, {:.0} s). Do not edit by hand; rerun the command.\n",
        o.seed, study.elapsed_s
    );
    let _ = writeln!(s, "Model: {}.\n", study.model);
    let _ = writeln!(s, "## Setup\n");
    let _ = writeln!(
        s,
        "- {} random Lotka-Volterra systems (parameters U[3, 5], state U[1, 3]², as in training), each tracked for {} steps \
         (sample period {} time units, {} time units in all) with {} particles.",
        o.systems,
        o.horizon,
        study.sample_period,
        o.horizon as f64 * study.sample_period,
        o.particles
    );
    let _ = writeln!(
        s,
        "- Truth: the stochastic variant of the system with multiplicative process noise σ = {} (about {:.1} % relative \
         spread per sample period), so that the oracle filter is exactly the Bayesian model of the data.",
        o.process_noise,
        100.0 * o.process_noise * study.sample_period.sqrt()
    );
    let _ = writeln!(
        s,
        "- Measurements: x and y every step with absolute Gaussian noise σ_z = {} (the states' standard deviation in the \
         training data is about 0.9, so about 5 %; measured RMSE of the raw measurements {:.4}).",
        o.measurement_std, study.measurement_rmse
    );
    let _ = writeln!(
        s,
        "- Initial belief: the true history window shifted rigidly per particle by N(0, {}²) per component.",
        o.initial_spread
    );
    let _ = writeln!(
        s,
        "- Proposals: the generator alone (its own sample spread is the only noise); the generator plus relative \
         (log-normal) process noise ({:.4}, {:.4}) on (x, y); the oracle (true parameters, process noise σ = {}); constant \
         velocity with process noise {:.4}. Each noise level is fitted on simulated data of the true system, never on the \
         tracked systems: the generator's so that its one-step spread matches the squared log error of its mean \
         prediction (`Var[ln G] + q² = E[(ln y - E ln G)²]`, 2000 windows), the constant velocity's as the RMS second \
         difference of simulated trajectories.",
        study.generator_noise_std[0],
        study.generator_noise_std[1],
        o.oracle_process_noise.unwrap_or(o.process_noise),
        study.cv_noise_std
    );
    let _ = writeln!(
        s,
        "- Filter: the mixture filter with default options (systematic resampling when a component's ESS < 0.5 n, \
         re-clustering every 5 steps, at most 4 components), except for the row \"{}\": the filter `gantrack-serve` \
         builds for a scene that gives only its `measurement_std`, from the card through `TrackingSetup` ({}).\n",
        Kind::CardDefaults.label(),
        describe_card_setup(study)
    );
    let _ = writeln!(s, "## Results over {} systems\n", o.systems);
    let _ = writeln!(
        s,
        "| proposal | RMSE | RMSE x | RMSE y | per-system RMSE: median / p90 / max | 90 % coverage | coverage x | coverage y | mean ESS (of {}) | components | ms / step | failed |",
        o.particles
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for p in &study.proposals {
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.4} | {:.4} | {:.4} / {:.4} / {:.4} | {} | {} | {} | {:.1} | {:.2} | {:.2} | {} |",
            p.proposal,
            p.rmse,
            p.rmse_per_component[0],
            p.rmse_per_component[1],
            p.system_rmse_quantiles[0],
            p.system_rmse_quantiles[1],
            p.system_rmse_quantiles[2],
            pct(p.coverage),
            pct(p.coverage_per_component[0]),
            pct(p.coverage_per_component[1]),
            p.mean_ess,
            p.mean_components,
            p.ms_per_step,
            p.failures
        );
    }
    let find = |name: &str| study.proposals.iter().find(|p| p.proposal == name || p.proposal.starts_with(name));
    if let Some(or) = find("oracle") {
        let _ = writeln!(s, "\nTargets of the issue, as measured:\n");
        let band = |c: f64| if (0.85..=0.95).contains(&c) { "in the band" } else { "outside the band" };
        let _ = writeln!(s, "- Oracle 90 % coverage within 85-95 %: {} ({}).", pct(or.coverage), band(or.coverage));
        for g in study.proposals.iter().filter(|p| p.proposal.starts_with("generator")) {
            let ratio = g.rmse / or.rmse;
            let _ = writeln!(
                s,
                "- {}: coverage {} ({}); RMSE {:.4} = {:.2} x the oracle's ({} the 1.5 x target).",
                g.proposal,
                pct(g.coverage),
                band(g.coverage),
                g.rmse,
                ratio,
                if ratio <= 1.5 { "meets" } else { "misses" }
            );
        }
    }
    let c = &study.calibration;
    let _ = writeln!(
        s,
        "\nWhy the generator alone is not enough here: on 2000 simulated windows of the true system its own one-step \
         spread (log scale) is ({:.4}, {:.4}) on (x, y), while the error of its mean one-step prediction is ({:.4}, {:.4}), \
         which includes the truth's process noise that the model never saw in training (it was trained on the \
         {} system). A filter whose proposal is narrower than its error cannot follow the measurements: its particles stay \
         in a tight cloud that lags the truth, with high ESS and intervals that miss. The relative noise ({:.4}, {:.4}) \
         closes that gap; it is a property of the proposal fitted on simulated data, not of the tracked systems.",
        c.spread[0],
        c.spread[1],
        c.mean_error_rms[0],
        c.mean_error_rms[1],
        if study.model_process_noise > 0.0 { "stochastic" } else { "deterministic" },
        study.generator_noise_std[0],
        study.generator_noise_std[1]
    );
    if let Some(cv) = find("constant velocity") {
        let _ = writeln!(
            s,
            "\nConstant velocity (RMSE {:.4}, worse than the raw measurements' {:.4}) loses lock near the population peaks, \
             where the true accelerations are several times the RMS value its noise is fitted to; it then follows \
             the measurements again after a few steps (see its figure).",
            cv.rmse, study.measurement_rmse
        );
    }
    let _ = writeln!(
        s,
        "\nRMSE and coverage are over all systems, steps and both components; the 90 % interval is the equal-tailed \
         weighted-quantile interval of each marginal of the whole mixture. ESS is measured after the measurement update \
         (before resampling) and summed over components.\n"
    );
    let _ = writeln!(s, "## Figures\n");
    for (name, l) in fig_links {
        let _ = writeln!(s, "System 0 tracked with the {name} proposal (truth, measurements, mean, 90 % interval):\n");
        let _ = writeln!(s, "![{name}]({l})\n");
    }
    let _ = writeln!(s, "RMSE and coverage by step:\n\n![rmse]({rmse_link})\n\n![coverage]({coverage_link})\n");
    if !study.ambiguous.is_empty() {
        let _ = writeln!(s, "## Ambiguous start: single particle filter vs mixture\n");
        let _ = writeln!(
            s,
            "{runs} runs on random systems. With only the prey x observed, `x\' = x (a - b y)`, `y\' = y (c x - d)` cannot \
             tell the system (a, b, c, d) at (x, y) from the system (a, b/k, c, d) at (x, k y): both give exactly the same \
             prey path, also under the multiplicative process noise. Each run starts from two equally weighted hypotheses, the \
             true history window and the decoy window (the same prey, k times the predators; k = b / b\' with the decoy\'s \
             b\' drawn from the training range so that k or 1/k is at least {ratio}), each spread by {spread} % of its state. \
             For the first {amb} steps only the prey is measured (σ = {noise}); the exact posterior then gives each hypothesis \
             1/2. From step {dec} on the predators are measured too, which decides. Two proposals: the generator (with \
             its calibrated noise), for which each particle\'s own history says which system it is in; and a two-system \
             oracle, the exact model of the scenario, which knows both candidate systems and moves each particle by the \
             true dynamics of the one that fits its own last transition. Filters: a single filter (one component, both \
             hypotheses resampled together), the default mixture (one component per hypothesis to start, re-clustered \
             every 5 steps) and a mixture without re-clustering. Same {n} particles, seeds and measurements for all.\n",
            runs = o.ambiguous_runs,
            ratio = o.decoy_min_ratio,
            spread = 100.0 * o.ambiguous_spread,
            amb = o.ambiguous_steps,
            noise = o.ambiguous_measurement_std,
            dec = o.ambiguous_steps + 1,
            n = o.particles
        );
        let _ = writeln!(
            s,
            "| filter | runs | mass on the true mode >= 1 % to step {a} | >= 5 % of the particles on it at step {a} | \
             particles on it at step {a} | abs(mass - 1/2) at step {a} | right at step {d} | RMSE steps {d}-{e} | ended on it | failed |",
            a = o.ambiguous_steps,
            d = o.ambiguous_steps + 1,
            e = o.ambiguous_steps + 5
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
        for m in &study.ambiguous {
            let r = m.runs.max(1) as f64;
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {:.1} | {:.3} | {} | {:.4} | {} | {} |",
                m.filter,
                m.runs,
                pct(m.kept_until_decision as f64 / r),
                pct(m.represented_at_decision as f64 / r),
                m.mean_true_particles_at_decision,
                m.mean_imbalance_at_decision,
                pct(m.decided_at_once as f64 / r),
                m.rmse_after_decision,
                pct(m.ended_on_truth as f64 / r),
                m.failures
            );
        }
        let _ = writeln!(
            s,
            "\nMass on the true mode: the posterior weight of the particles whose predator count is closer to the truth\'s \
             than to the decoy\'s. Kept: that mass never fell below {} (one particle in 100) during the prey-only steps. \
             Right at step {}: above 1/2 right after the first predator measurement. Ended on it: above 1/2 at the last \
             step. Means over runs.\n",
            LOST_MASS,
            o.ambiguous_steps + 1
        );
        let row = |name: &str| study.ambiguous.iter().find(|m| m.filter == name);
        let share = |m: &AmbiguousMetrics, n: usize| pct(n as f64 / m.runs.max(1) as f64);
        for proposal in ["two-system oracle", "generator + rel. noise", "generator"] {
            let (Some(single), Some(mixture)) =
                (row(&format!("single PF, {proposal}")), row(&format!("mixture, {proposal}")))
            else {
                continue;
            };
            let _ = writeln!(
                s,
                "- {proposal}: the true hypothesis is still represented (>= 5 % of the particles) when the predators are \
                 first measured in {} of the runs with the mixture and {} with the single filter; the first predator \
                 measurement puts the mass on it in {} vs {}; RMSE over the next five steps {:.4} vs {:.4}.",
                share(mixture, mixture.represented_at_decision),
                share(single, single.represented_at_decision),
                share(mixture, mixture.decided_at_once),
                share(single, single.decided_at_once),
                mixture.rmse_after_decision,
                single.rmse_after_decision
            );
        }
        let _ = writeln!(
            s,
            "\nBoth kinds of filter carry the same evidence; the mixture differs in keeping a full particle budget on each \
             hypothesis whatever its weight, where the single filter\'s particles follow the weights (systematic \
             resampling adds little drift of its own). So the difference shows in the runs where the true hypothesis\'s \
             weight dips to a few percent before the decision: the single filter then has few or no particles left there. \
             The weights themselves are Monte Carlo estimates and wander away from the exact 1/2 (column abs(mass - 1/2)) \
             in all filters, and re-clustering can merge the two components where the two predator paths come close \
             (the prey trough), after which the mixture behaves like a single filter. With the generator the two \
             hypotheses are not exactly equivalent under the model (it only approximates each system\'s dynamics), so \
             the evidence can drift to one of them, not always the true one, in every filter.\n"
        );
        let _ = writeln!(s, "![true mass]({mass_link})\n");
        let _ = writeln!(
            s,
            "Run {} (the first where the generator's single filter lost the true mode and its mixture kept it, else run \
             0), {} posterior draws of y per step:\n",
            study.ambiguous_example_run, DRAWS_PER_STEP
        );
        for (name, l) in ambiguous_links {
            let _ = writeln!(s, "![{name}]({l})\n");
        }
    }
    let _ = writeln!(s, "## Reproduce\n");
    let _ = writeln!(
        s,
        "```\ncargo run --release --bin gantrack-train -- tracking-study --model <model dir> --systems {} --particles {} \
         --horizon {} --measurement-std {} --process-noise {} --ambiguous-runs {} --seed {}\n```",
        o.systems, o.particles, o.horizon, o.measurement_std, o.process_noise, o.ambiguous_runs, o.seed
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::lotka_volterra::LotkaVolterra;
    use gantrack_infer::rollout::{RolloutError, check_histories};

    /// The true one-step action of a fixed system from the newest state (an "ideal generator"
    /// that happens to know the parameters), plus small noise; no network, so tests are fast.
    struct TrueIncrement {
        params: LvParams,
        settings: LvSettings,
    }

    impl ActionSampler for TrueIncrement {
        fn history_len(&self) -> usize {
            self.settings.history_len
        }
        fn state_dim(&self) -> usize {
            2
        }
        fn action_dim(&self) -> usize {
            2
        }
        fn sample_actions(
            &self,
            histories: &[f32],
            rows: usize,
            rng: &mut StdRng,
            out: &mut [f32],
        ) -> Result<(), RolloutError> {
            let h = self.settings.history_len;
            check_histories(histories, rows, h, 2)?;
            for r in 0..rows {
                let s = [histories[(r * h + h - 1) * 2] as f64, histories[(r * h + h - 1) * 2 + 1] as f64];
                let n = self.params.advance_noisy(&self.settings, s, rng);
                out[r * 2] = (n[0] - s[0]) as f32;
                out[r * 2 + 1] = (n[1] - s[1]) as f32;
            }
            Ok(())
        }
    }

    fn tiny_model() -> TrackedModel {
        let settings = LvSettings::default();
        TrackedModel {
            sampler: Arc::new(TrueIncrement {
                params: LvParams { a: 4.0, b: 4.0, c: 4.0, d: 4.0 },
                settings: LvSettings::stochastic(0.1),
            }),
            system: Arc::new(LotkaVolterra { settings: settings.clone() }),
            settings,
            description: "test sampler".into(),
            tracking: None,
        }
    }

    fn tiny_options() -> TrackingStudyOptions {
        TrackingStudyOptions {
            systems: 3,
            particles: 30,
            horizon: 8,
            ambiguous_runs: 2,
            ambiguous_steps: 5,
            generator_process_noise: Some(0.02),
            ..Default::default()
        }
    }

    #[test]
    fn study_runs_and_writes_the_report_and_figures() {
        let dir = std::env::temp_dir().join(format!("gantrack-tracking-study-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut lines = Vec::new();
        let study = run_tracking_study(&tiny_model(), &tiny_options(), &mut |l| lines.push(l.to_string())).unwrap();
        let names: Vec<&str> = study.proposals.iter().map(|p| p.proposal.as_str()).collect();
        assert_eq!(
            names,
            [
                "generator",
                "generator + relative process noise",
                "generator with the card's tracking defaults (as served)",
                "oracle (true dynamics + process noise)",
                "constant velocity"
            ]
        );
        assert_eq!(study.generator_noise_std, [0.02, 0.02]);
        for p in &study.proposals {
            assert_eq!(p.runs + p.failures, 3);
            assert!(p.rmse.is_finite() && p.rmse > 0.0, "{p:?}");
            assert!((0.0..=1.0).contains(&p.coverage));
            // The card row runs the card's particle count (the fallback's 100: the tiny model has no defaults).
            let particles = if p.proposal == Kind::CardDefaults.label() { 100.0 } else { 30.0 };
            assert!(p.mean_ess >= 1.0 && p.mean_ess <= particles + 1e-9, "{p:?}");
            assert_eq!(p.rmse_by_step.len(), 8);
        }
        assert_eq!(study.ambiguous.len(), 6);
        assert_eq!(study.ambiguous_examples.len(), 2, "figures of the generator's single filter and mixture");
        assert!(study.ambiguous.iter().all(|m| m.runs == 2));
        assert!(lines.iter().any(|l| l.contains("3/3 systems")));
        let md = dir.join("tracking.md");
        write_tracking_report(&study, Some(&study), &md, &dir.join("tracking")).unwrap();
        let text = std::fs::read_to_string(&md).unwrap();
        assert!(text.contains("| generator |") && text.contains("tracking/fig2d-generator.svg"), "{text}");
        let claim_at = text.find("## The paper's claim").expect("the claim section");
        assert!(claim_at < text.find("## Reproduce").unwrap(), "the claim comes before the reproduce section");
        for f in [
            "fig2d-generator.svg",
            "fig2d-generator-relative-process-noise.svg",
            "fig2d-oracle.svg",
            "ambiguous-single-pf-generator-rel-noise.svg",
            "ambiguous-mixture-generator-rel-noise.svg",
            "rmse-by-step.svg",
            "coverage-by-step.svg",
            "ambiguous-true-mass.svg",
        ] {
            assert!(dir.join("tracking").join(f).exists(), "{f}");
        }
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn study_is_reproducible() {
        let a = run_tracking_study(&tiny_model(), &tiny_options(), &mut |_| {}).unwrap();
        let b = run_tracking_study(&tiny_model(), &tiny_options(), &mut |_| {}).unwrap();
        let strip =
            |s: &TrackingStudy| s.proposals.iter().map(|p| (p.rmse, p.coverage, p.mean_ess)).collect::<Vec<_>>();
        assert_eq!(strip(&a), strip(&b));
        assert_eq!(
            a.ambiguous.iter().map(|m| m.kept_until_decision).collect::<Vec<_>>(),
            b.ambiguous.iter().map(|m| m.kept_until_decision).collect::<Vec<_>>()
        );
    }

    /// The correctly specified oracle filter must be calibrated: over many systems its 90 %
    /// intervals cover close to 90 % (a loose band: 40 systems x 30 steps x 2 components).
    #[test]
    fn oracle_filter_is_calibrated() {
        let options =
            TrackingStudyOptions { systems: 40, particles: 100, horizon: 30, ambiguous_runs: 0, ..Default::default() };
        let study = run_tracking_study(&tiny_model(), &options, &mut |_| {}).unwrap();
        let oracle = study.proposals.iter().find(|p| p.proposal.starts_with("oracle")).unwrap();
        assert!((0.8..=0.97).contains(&oracle.coverage), "oracle coverage {}", oracle.coverage);
        assert!(
            oracle.rmse < study.measurement_rmse,
            "filtering beats raw measurements: {} vs {}",
            oracle.rmse,
            study.measurement_rmse
        );
    }

    /// An action sampler that always proposes "no change", optionally with relative noise.
    struct Standstill(f32);
    impl ActionSampler for Standstill {
        fn history_len(&self) -> usize {
            LvSettings::default().history_len
        }
        fn state_dim(&self) -> usize {
            2
        }
        fn action_dim(&self) -> usize {
            2
        }
        fn sample_actions(
            &self,
            histories: &[f32],
            rows: usize,
            rng: &mut StdRng,
            out: &mut [f32],
        ) -> Result<(), RolloutError> {
            let h = self.history_len();
            for r in 0..rows {
                for k in 0..2 {
                    let x = histories[(r * h + h - 1) * 2 + k];
                    out[r * 2 + k] = x * ((self.0 * rng.sample::<f32, _>(StandardNormal)).exp() - 1.0);
                }
            }
            Ok(())
        }
    }

    #[test]
    fn generator_noise_calibration_matches_the_missing_spread() {
        let settings = LvSettings::stochastic(0.1);
        let model = |spread: f32| TrackedModel { sampler: Arc::new(Standstill(spread)), ..tiny_model() };
        // A noiseless "no change" model needs all of the log increment's spread.
        let q = calibrate_generator_noise(&model(0.0), &settings, 7).unwrap().noise;
        let mut rng = StdRng::seed_from_u64(8);
        let mut sq = [0.0; 2];
        for _ in 0..4000 {
            let offset = rng.random_range(0..=settings.train_offset_span);
            let t = LvTrajectory::sample(&settings, offset + 1, &mut rng);
            let path: Vec<[f64; 2]> = t.history.iter().chain(&t.future).copied().collect();
            let end = settings.history_len - 1 + offset;
            for k in 0..2 {
                sq[k] += (path[end + 1][k].ln() - path[end][k].ln()).powi(2) / 4000.0;
            }
        }
        // Independent windows; the log increments are heavy-tailed (prey troughs), hence 25 %.
        for k in 0..2 {
            assert!((q[k] / sq[k].sqrt() - 1.0).abs() < 0.25, "component {k}: {} vs {}", q[k], sq[k].sqrt());
        }
        // A model that already spreads by 0.1 (in log) needs correspondingly less (same windows).
        let noisy = calibrate_generator_noise(&model(0.1), &settings, 7).unwrap();
        assert!((noisy.spread[0] - 0.1).abs() < 0.01 && (noisy.spread[1] - 0.1).abs() < 0.01, "{noisy:?}");
        let q_noisy = noisy.noise;
        for k in 0..2 {
            let expected = (q[k] * q[k] - 0.01).max(0.0).sqrt();
            assert!((q_noisy[k] - expected).abs() < 0.03, "component {k}: {} vs {expected}", q_noisy[k]);
        }
    }

    #[test]
    fn invalid_options_are_rejected() {
        let model = tiny_model();
        for o in [
            TrackingStudyOptions { systems: 0, ..tiny_options() },
            TrackingStudyOptions { measurement_std: 0.0, ..tiny_options() },
            TrackingStudyOptions { decoy_min_ratio: 1.0, ..tiny_options() },
            TrackingStudyOptions { process_noise: f64::NAN, ..tiny_options() },
        ] {
            assert!(run_tracking_study(&model, &o, &mut |_| {}).is_err());
        }
    }
}
