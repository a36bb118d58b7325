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

/// The band for the 90 % interval's coverage.
pub const COVERAGE_BAND: std::ops::RangeInclusive<f64> = 0.85..=0.95;

/// The bound on a generator filter's RMSE as a multiple of the oracle's.
pub const ORACLE_RATIO_TARGET: f64 = 1.5;

/// The targets as measured for one generator row.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct GeneratorTarget {
    /// Proposal name.
    pub proposal: String,
    /// Coverage of the 90 % interval.
    pub coverage: f64,
    /// Whether that coverage lies in [`COVERAGE_BAND`].
    pub coverage_in_band: bool,
    /// RMSE of the posterior mean.
    pub rmse: f64,
    /// RMSE over the oracle's RMSE.
    pub oracle_ratio: f64,
    /// Whether the ratio is at most [`ORACLE_RATIO_TARGET`].
    pub meets_ratio: bool,
}

/// The targets of the study: the oracle's coverage and every generator row against the oracle.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrackingTargets {
    /// Coverage of the oracle's 90 % interval.
    pub oracle_coverage: f64,
    /// Whether the oracle's coverage lies in [`COVERAGE_BAND`].
    pub oracle_in_band: bool,
    /// One entry per row whose proposal starts with "generator", in table order.
    pub generators: Vec<GeneratorTarget>,
}

/// Single filter against mixture for one proposal of the ambiguous experiment (shares of runs).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AmbiguousComparison {
    /// Proposal name as in the filter labels.
    pub proposal: &'static str,
    /// Share of runs with the true hypothesis still represented at the decision: mixture, single.
    pub represented: [f64; 2],
    /// Share of runs where the first predator measurement put the mass on the truth: mixture, single.
    pub decided_at_once: [f64; 2],
    /// RMSE over the five steps after the decision: mixture, single.
    pub rmse_after_decision: [f64; 2],
}

/// The proposals of the ambiguous experiment compared in the text, in that order.
const AMBIGUOUS_PROPOSALS: [&str; 3] = ["two-system oracle", "generator + rel. noise", "generator"];

impl TrackingStudy {
    /// The first row whose proposal is `name` or starts with it.
    pub fn proposal(&self, name: &str) -> Option<&ProposalMetrics> {
        self.proposals.iter().find(|p| p.proposal == name || p.proposal.starts_with(name))
    }

    /// The targets as measured; `None` without an oracle row.
    pub fn targets(&self) -> Option<TrackingTargets> {
        let oracle = self.proposal("oracle")?;
        let generators = self
            .proposals
            .iter()
            .filter(|p| p.proposal.starts_with("generator"))
            .map(|g| {
                let oracle_ratio = g.rmse / oracle.rmse;
                GeneratorTarget {
                    proposal: g.proposal.clone(),
                    coverage: g.coverage,
                    coverage_in_band: COVERAGE_BAND.contains(&g.coverage),
                    rmse: g.rmse,
                    oracle_ratio,
                    meets_ratio: oracle_ratio <= ORACLE_RATIO_TARGET,
                }
            })
            .collect();
        Some(TrackingTargets {
            oracle_coverage: oracle.coverage,
            oracle_in_band: COVERAGE_BAND.contains(&oracle.coverage),
            generators,
        })
    }

    /// The plain generator's row against the oracle (the paper's claim, when this study is the claim's).
    pub fn generator_target(&self) -> Option<GeneratorTarget> {
        self.targets()?.generators.into_iter().find(|g| g.proposal == Kind::Generator.label())
    }

    /// Single filter against mixture per proposal of the ambiguous experiment (proposals without both rows are left out).
    pub fn ambiguous_comparisons(&self) -> Vec<AmbiguousComparison> {
        let row = |name: &str| self.ambiguous.iter().find(|m| m.filter == name);
        let share = |m: &AmbiguousMetrics, n: usize| n as f64 / m.runs.max(1) as f64;
        AMBIGUOUS_PROPOSALS
            .iter()
            .filter_map(|&proposal| {
                let single = row(&format!("single PF, {proposal}"))?;
                let mixture = row(&format!("mixture, {proposal}"))?;
                Some(AmbiguousComparison {
                    proposal,
                    represented: [
                        share(mixture, mixture.represented_at_decision),
                        share(single, single.represented_at_decision),
                    ],
                    decided_at_once: [share(mixture, mixture.decided_at_once), share(single, single.decided_at_once)],
                    rmse_after_decision: [mixture.rmse_after_decision, single.rmse_after_decision],
                })
            })
            .collect()
    }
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

mod ambiguous;
mod report;
#[cfg(test)]
mod tests;

use ambiguous::run_ambiguous;
pub(crate) use report::{io_error, link};
pub use report::{render_claim, write_tracking_report};

fn window_f32(states: &[[f64; 2]]) -> Vec<f32> {
    states.iter().flat_map(|s| [s[0] as f32, s[1] as f32]).collect()
}
