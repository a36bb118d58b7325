//! The tracking study: paper Fig. 2d (tracking the predator-prey state from noisy measurements
//! with 100 particles, the generator as proposal) with numbers over many random systems, and
//! the ambiguous-start experiment that needs the mixture.
//!
//! # Fig. 2d study
//! For each of `systems` random Lotka-Volterra systems (parameters and state drawn as in
//! training), the truth is the stochastic variant of the model's system (multiplicative process
//! noise `process_noise`, see [`crate::systems::lotka_volterra`]) over `horizon` steps; every
//! step both components are measured with absolute Gaussian noise `measurement_std`. Every
//! filter starts from the true history window shifted rigidly per particle by
//! `N(0, initial_spread²)` and runs with three proposals:
//! - the generator (the paper's implicit proposal);
//! - the oracle: the true dynamics of that system with the same process noise as the truth (the
//!   correctly specified Bayesian filter, so its 90 % intervals should cover about 90 %);
//! - constant velocity, whose process noise is fitted as the RMS second difference of
//!   simulated true trajectories (the one-step prediction error of constant velocity).
//!
//! Metrics over all systems, steps and both components: RMSE of the posterior mean against
//! the truth; coverage of the equal-tailed 90 % credible interval of each marginal; average
//! effective sample size after the measurement update (summed over components).
//!
//! # Ambiguous start
//! A start where the measurements cannot tell two hypotheses apart for a while: the filter
//! begins in the trough of the prey population (the sample with the smallest `x` among the
//! first `horizon` steps of a random system), where the prey count says almost nothing about
//! the predators (`x' = x (a - b y)` is small whatever `y` is). Two hypotheses: the true window
//! and a decoy whose predator count is `decoy_factor` times larger or smaller (same prey, and
//! the same parameters, integrated backwards for its window). Only the prey `x` is measured
//! (a partial measurement). When the prey recovers, the measurements decide. A single particle
//! filter (one component) resamples both hypotheses together and tends to lose one; the mixture
//! keeps one component per hypothesis until the evidence is in. Counted per run: whether the
//! posterior mass near the true trajectory (particles closer to the truth than to the decoy's
//! trajectory) ever falls below 10⁻³ ("lost"), and whether it ends above 1/2.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use crate::model::LoadedModel;
use crate::plot::{
    BandOptions, BandPanel, Figure, LegendPosition, LinePlotOptions, PlotError, Rgb, ScatterOptions, Series, band_plot,
    line_plot, palette_color, scatter_plot,
};
use crate::rollout::ActionSampler;
use crate::systems::DynamicSystem;
use crate::systems::lotka_volterra::{LvParams, LvSettings, LvTrajectory};
use crate::tracking::{
    ConstantVelocityProposal, FilterOptions, GaussianMeasurement, GeneratorProposal, Hypothesis, InitialBelief,
    LvOracleProposal, Measurement, MeasurementModel, MixtureFilter, Proposal, TrackingError,
};

/// Errors of the study.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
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
pub struct StudyModel {
    /// The generator (or any action sampler for the Lotka-Volterra system).
    pub sampler: Arc<dyn ActionSampler>,
    /// The system it acts on.
    pub system: Arc<dyn DynamicSystem>,
    /// The Lotka-Volterra settings it was trained with.
    pub settings: LvSettings,
    /// One line describing the model, for the report.
    pub description: String,
}

impl StudyModel {
    /// From a loaded model directory; it must be a Lotka-Volterra model.
    pub fn from_loaded(model: LoadedModel) -> Result<Self, StudyError> {
        let card = &model.card;
        if card.system.kind != "lotka-volterra" {
            return Err(StudyError::Model(format!("'{}' is not a Lotka-Volterra model", card.system.kind)));
        }
        let settings: LvSettings = serde_json::from_value(card.system.settings.clone())
            .map_err(|e| StudyError::Model(format!("Lotka-Volterra settings: {e}")))?;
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
        Ok(Self { sampler: Arc::new(model.predictor), system: Arc::from(model.system), settings, description })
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
    /// Standard deviation of the initial belief's rigid shift, per component.
    pub initial_spread: f64,
    /// Runs of the ambiguous-start experiment (0 skips it).
    pub ambiguous_runs: usize,
    /// Ratio of the decoy's predator count to the truth's (or its inverse, drawn per run).
    pub decoy_factor: f64,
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
            initial_spread: 0.05,
            ambiguous_runs: 100,
            decoy_factor: 1.5,
            ambiguous_measurement_std: 0.02,
            ambiguous_spread: 0.1,
            seed: 0,
        }
    }
}

impl TrackingStudyOptions {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), StudyError> {
        let bad = |m: &str| Err(StudyError::InvalidOptions(m.into()));
        if self.systems == 0 || self.particles == 0 || self.horizon == 0 {
            return bad("systems, particles and horizon must be positive");
        }
        if self.systems > 100_000 || self.particles > 100_000 || self.horizon > 10_000 || self.ambiguous_runs > 100_000
        {
            return bad("systems, particles, horizon or ambiguous runs are implausibly large");
        }
        let positive = [self.measurement_std, self.ambiguous_measurement_std, self.decoy_factor];
        if positive.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return bad("measurement noise and decoy factor must be positive");
        }
        let non_negative = [self.process_noise, self.initial_spread, self.ambiguous_spread];
        if non_negative.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return bad("process noise and spreads must be finite and >= 0");
        }
        if self.decoy_factor == 1.0 {
            return bad("decoy_factor 1 makes the decoy identical to the truth");
        }
        Ok(())
    }
}

/// Which proposal a filter runs with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Generator,
    Oracle,
    ConstantVelocity,
}

impl Kind {
    fn label(self) -> &'static str {
        match self {
            Kind::Generator => "generator",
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
    /// Runs whose mass near the true trajectory never fell below 10⁻³.
    pub never_lost: usize,
    /// Runs ending with more than half of the mass near the true trajectory.
    pub ended_on_truth: usize,
    /// Mean mass near the true trajectory at each step.
    pub mean_true_mass_by_step: Vec<f64>,
    /// RMSE of the posterior mean over the last quarter of the steps.
    pub final_rmse: f64,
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
    /// Sample period of the system.
    pub sample_period: f64,
    /// Fitted process noise of the constant-velocity proposal.
    pub cv_noise_std: f64,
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

/// Independent seed for stream `stream`, item `index` (SplitMix64 finaliser).
fn sub_seed(seed: u64, stream: u64, index: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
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
    model: &StudyModel,
    params: LvParams,
    truth_settings: &LvSettings,
    cv_noise: f64,
) -> Result<Arc<dyn Proposal>, TrackingError> {
    Ok(match kind {
        Kind::Generator => Arc::new(GeneratorProposal::new(model.sampler.clone(), model.system.clone())?),
        Kind::Oracle => Arc::new(LvOracleProposal::new(params, truth_settings.clone())?),
        Kind::ConstantVelocity => {
            Arc::new(ConstantVelocityProposal::new(truth_settings.history_len, vec![cv_noise as f32; 2])?)
        }
    })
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
    inside_by_step: Vec<usize>,
}

impl Accumulator {
    fn add(&mut self, track: &Track, truth: &[[f64; 2]]) {
        if self.sq_by_step.len() < truth.len() {
            self.sq_by_step.resize(truth.len(), 0.0);
            self.inside_by_step.resize(truth.len(), 0);
        }
        for (t, x) in truth.iter().enumerate() {
            for (k, &truth_k) in x.iter().enumerate() {
                let e = track.mean[t][k] - truth_k;
                self.sq[k] += e * e;
                self.sq_by_step[t] += e * e;
                let inside = track.lower[t][k] <= truth_k && truth_k <= track.upper[t][k];
                self.inside[k] += usize::from(inside);
                self.inside_by_step[t] += usize::from(inside);
            }
        }
        self.values += truth.len();
        self.ess += track.ess.iter().sum::<f64>();
        self.components += track.components.iter().sum::<usize>() as f64;
        self.steps += truth.len();
        self.seconds += track.seconds;
        self.runs += 1;
    }

    fn finish(self, proposal: &str) -> ProposalMetrics {
        let v = self.values.max(1) as f64;
        let runs = self.runs.max(1) as f64;
        ProposalMetrics {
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

const KINDS: [Kind; 3] = [Kind::Generator, Kind::Oracle, Kind::ConstantVelocity];

/// Runs the whole study; `progress` receives one line per finished block of work.
pub fn run_tracking_study(
    model: &StudyModel,
    options: &TrackingStudyOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<TrackingStudy, StudyError> {
    options.validate()?;
    let started = Instant::now();
    let base = &model.settings;
    base.validate().map_err(StudyError::Model)?;
    if model.sampler.history_len() != base.history_len || model.sampler.state_dim() != 2 {
        return Err(StudyError::Model(format!(
            "the sampler has history {} and state {}, the Lotka-Volterra settings history {} and state 2",
            model.sampler.history_len(),
            model.sampler.state_dim(),
            base.history_len
        )));
    }
    let truth_settings = LvSettings { process_noise: options.process_noise, ..base.clone() };
    let cv_noise = fit_constant_velocity_noise(&truth_settings, options.horizon, sub_seed(options.seed, 1, 0));
    let measurement_model: Arc<dyn MeasurementModel> =
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], options.measurement_std)?);
    let mut acc: Vec<Accumulator> = KINDS.iter().map(|_| Accumulator::default()).collect();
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
        for (k, &kind) in KINDS.iter().enumerate() {
            let proposal = build_proposal(kind, model, traj.params, &truth_settings, cv_noise)?;
            let filter_options = FilterOptions::new(options.particles, sub_seed(options.seed, 3, i as u64));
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
    let proposals: Vec<ProposalMetrics> = acc.into_iter().zip(KINDS).map(|(a, k)| a.finish(k.label())).collect();
    let (ambiguous, ambiguous_examples, ambiguous_example_run) =
        run_ambiguous(model, options, &truth_settings, progress)?;
    Ok(TrackingStudy {
        options: options.clone(),
        model: model.description.clone(),
        sample_period,
        cv_noise_std: cv_noise,
        measurement_rmse: (meas_sq / meas_n.max(1) as f64).sqrt(),
        proposals,
        examples,
        ambiguous,
        ambiguous_examples,
        ambiguous_example_run,
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}

/// One ambiguous scenario: the truth from the trough, and the decoy.
struct Scenario {
    params: LvParams,
    truth_history: Vec<[f64; 2]>,
    truth: Vec<[f64; 2]>,
    decoy_history: Vec<[f64; 2]>,
    decoy: Vec<[f64; 2]>,
}

fn scenario(options: &TrackingStudyOptions, settings: &LvSettings, rng: &mut StdRng) -> Scenario {
    let h = settings.history_len;
    let horizon = options.horizon;
    let traj = LvTrajectory::sample(settings, horizon, rng);
    let path: Vec<[f64; 2]> = traj.history.iter().chain(&traj.future).copied().collect();
    // The prey trough within the first `horizon` future samples (path index h + j is sample j).
    let trough = (h..h + horizon).min_by(|&a, &b| path[a][0].total_cmp(&path[b][0])).unwrap_or(h - 1);
    let truth_history = path[trough + 1 - h..=trough].to_vec();
    let current = path[trough];
    let truth = LvTrajectory::continue_from(settings, &traj.params, current, horizon, rng);
    let factor = if rng.random::<bool>() { options.decoy_factor } else { 1.0 / options.decoy_factor };
    let decoy_state = [current[0], current[1] * factor];
    let deterministic = LvSettings { process_noise: 0.0, ..settings.clone() };
    let decoy_traj = LvTrajectory::from_state(&deterministic, traj.params, decoy_state, horizon, rng);
    Scenario { params: traj.params, truth_history, truth, decoy_history: decoy_traj.history, decoy: decoy_traj.future }
}

fn window_f32(states: &[[f64; 2]]) -> Vec<f32> {
    states.iter().flat_map(|s| [s[0] as f32, s[1] as f32]).collect()
}

fn relative_spread(states: &[[f64; 2]], fraction: f64) -> Vec<f32> {
    let last = states.last().copied().unwrap_or([1.0, 1.0]);
    vec![(fraction * last[0].abs()) as f32, (fraction * last[1].abs()) as f32]
}

/// Mass of the particles closer to the truth than to the decoy.
fn true_mass(filter: &MixtureFilter, truth: [f64; 2], decoy: [f64; 2]) -> f64 {
    let p = filter.particles();
    let dist = |x: &[f32], y: [f64; 2]| (x[0] as f64 - y[0]).powi(2) + (x[1] as f64 - y[1]).powi(2);
    p.states
        .chunks_exact(2)
        .zip(&p.log_weights)
        .filter(|(x, _)| dist(x, truth) < dist(x, decoy))
        .map(|(_, l)| l.exp())
        .sum()
}

/// Mass near the truth per step, posterior draws of y, and the squared error of the last quarter.
type AmbiguousTrack = (Vec<f64>, Vec<(f64, f64)>, f64, usize);

fn ambiguous_track(
    mut filter: MixtureFilter,
    sc: &Scenario,
    zs: &[Measurement],
    time: &[f64],
    draw_seed: u64,
) -> Result<AmbiguousTrack, TrackingError> {
    let mut draw_rng = StdRng::seed_from_u64(draw_seed);
    let horizon = zs.len();
    let (mut masses, mut draws, mut sq, mut count) = (Vec::new(), Vec::new(), 0.0, 0);
    for (t, z) in zs.iter().enumerate() {
        let report = filter.step(Some(z), None)?;
        masses.push(true_mass(&filter, sc.truth[t], sc.decoy[t]));
        for y in filter.sample_states(40, &mut draw_rng)?.chunks_exact(2) {
            draws.push((time[t], y[1] as f64));
        }
        if 4 * t >= 3 * horizon {
            let m = &report.estimate.mean;
            sq += (m[0] - sc.truth[t][0]).powi(2) + (m[1] - sc.truth[t][1]).powi(2);
            count += 2;
        }
    }
    Ok((masses, draws, sq, count))
}

type AmbiguousOutput = (Vec<AmbiguousMetrics>, Vec<AmbiguousExample>, usize);

fn run_ambiguous(
    model: &StudyModel,
    options: &TrackingStudyOptions,
    truth_settings: &LvSettings,
    progress: &mut dyn FnMut(&str),
) -> Result<AmbiguousOutput, StudyError> {
    if options.ambiguous_runs == 0 {
        return Ok((Vec::new(), Vec::new(), 0));
    }
    let filters: [(Kind, bool); 4] =
        [(Kind::Generator, false), (Kind::Generator, true), (Kind::Oracle, false), (Kind::Oracle, true)];
    let name = |(kind, mixture): (Kind, bool)| {
        format!(
            "{}, {}",
            if mixture { "mixture" } else { "single PF" },
            if kind == Kind::Generator { "generator" } else { "oracle" }
        )
    };
    let measurement_model: Arc<dyn MeasurementModel> =
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], options.ambiguous_measurement_std)?);
    let horizon = options.horizon;
    let mut metrics: Vec<AmbiguousMetrics> = filters
        .iter()
        .map(|&f| AmbiguousMetrics {
            filter: name(f),
            runs: 0,
            failures: 0,
            never_lost: 0,
            ended_on_truth: 0,
            mean_true_mass_by_step: vec![0.0; horizon],
            final_rmse: 0.0,
        })
        .collect();
    let mut final_sq = vec![(0.0f64, 0usize); filters.len()];
    // Per run and filter: (mass curve, draws) kept only for choosing and drawing the example.
    let mut example: Option<(usize, Vec<AmbiguousExample>)> = None;
    let mut first_examples: Option<Vec<AmbiguousExample>> = None;
    let sample_period = truth_settings.sample_period();
    let time: Vec<f64> = (1..=horizon).map(|t| t as f64 * sample_period).collect();
    for run in 0..options.ambiguous_runs {
        let mut rng = StdRng::seed_from_u64(sub_seed(options.seed, 4, run as u64));
        let sc = scenario(options, truth_settings, &mut rng);
        let zs: Vec<Measurement> = sc
            .truth
            .iter()
            .map(|x| {
                Measurement::new(
                    vec![0],
                    vec![x[0] + options.ambiguous_measurement_std * rng.sample::<f64, _>(StandardNormal)],
                )
            })
            .collect();
        let mut hyps = vec![
            Hypothesis {
                window: window_f32(&sc.truth_history),
                spread: relative_spread(&sc.truth_history, options.ambiguous_spread),
                weight: 1.0,
            },
            Hypothesis {
                window: window_f32(&sc.decoy_history),
                spread: relative_spread(&sc.decoy_history, options.ambiguous_spread),
                weight: 1.0,
            },
        ];
        if rng.random::<bool>() {
            hyps.swap(0, 1);
        }
        let belief = InitialBelief::Hypotheses(hyps);
        let mut run_examples = Vec::new();
        let mut single_lost = false;
        let mut mixture_kept = false;
        for (f, &(kind, mixture)) in filters.iter().enumerate() {
            let seed = sub_seed(options.seed, 5, run as u64);
            let filter_options = if mixture {
                FilterOptions::new(options.particles, seed)
            } else {
                FilterOptions::single(options.particles, seed)
            };
            let proposal = build_proposal(kind, model, sc.params, truth_settings, 0.0)?;
            let filter = MixtureFilter::new(proposal, measurement_model.clone(), &belief, filter_options);
            match filter.and_then(|f| ambiguous_track(f, &sc, &zs, &time, seed ^ 0xA5A5)) {
                Ok((masses, draws, sq, count)) => {
                    let m = &mut metrics[f];
                    m.runs += 1;
                    let lost = masses.iter().any(|&x| x < 1e-3);
                    m.never_lost += usize::from(!lost);
                    m.ended_on_truth += usize::from(masses.last().is_some_and(|&x| x > 0.5));
                    m.mean_true_mass_by_step.iter_mut().zip(&masses).for_each(|(a, b)| *a += b);
                    final_sq[f].0 += sq;
                    final_sq[f].1 += count;
                    if kind == Kind::Generator {
                        if mixture {
                            mixture_kept = !lost;
                        } else {
                            single_lost = lost;
                        }
                    }
                    run_examples.push(AmbiguousExample {
                        filter: name((kind, mixture)),
                        time: time.clone(),
                        truth_y: sc.truth.iter().map(|s| s[1]).collect(),
                        decoy_y: sc.decoy.iter().map(|s| s[1]).collect(),
                        draws,
                    });
                }
                Err(e) => {
                    metrics[f].failures += 1;
                    tracing::warn!(run, filter = %name((kind, mixture)), error = %e, "ambiguous run failed");
                }
            }
        }
        if first_examples.is_none() && run_examples.len() == filters.len() {
            first_examples = Some(run_examples.clone());
        }
        // Show the first run where the generator's single filter loses the truth and the mixture keeps it.
        if example.is_none() && single_lost && mixture_kept && run_examples.len() == filters.len() {
            example = Some((run, run_examples));
        }
        if (run + 1) % 20 == 0 || run + 1 == options.ambiguous_runs {
            progress(&format!("ambiguous start: {}/{} runs", run + 1, options.ambiguous_runs));
        }
    }
    for (m, (sq, n)) in metrics.iter_mut().zip(final_sq) {
        let runs = m.runs.max(1) as f64;
        m.mean_true_mass_by_step.iter_mut().for_each(|v| *v /= runs);
        m.final_rmse = (sq / n.max(1) as f64).sqrt();
    }
    let (run, examples) = match (example, first_examples) {
        (Some((run, ex)), _) => (run, ex),
        (None, Some(ex)) => (0, ex),
        (None, None) => (0, Vec::new()),
    };
    Ok((metrics, examples, run))
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> StudyError + '_ {
    move |source| StudyError::Io { path: path.display().to_string(), source }
}

/// The link to a figure from the report: relative to the report's directory if possible.
fn link(markdown: &Path, figure: &Path) -> String {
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
pub fn write_tracking_report(study: &TrackingStudy, markdown: &Path, figures: &Path) -> Result<(), StudyError> {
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
            Series::new("truth", ex.time.iter().copied().zip(ex.truth_y.iter().copied()).collect())
                .with_color(Rgb(20, 20, 20)),
            Series::new("decoy", ex.time.iter().copied().zip(ex.decoy_y.iter().copied()).collect())
                .with_color(palette_color(3)),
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
            &Figure::new(
                format!("Posterior mass near the true trajectory, mean of {} runs", o.ambiguous_runs),
                "step",
                "mass",
            ),
            &series,
            &LinePlotOptions { y_range: Some((0.0, 1.0)), legend: LegendPosition::LowerRight, ..Default::default() },
        )?;
    }
    let text = render_markdown(
        study,
        &fig_links,
        &link(markdown, &rmse_file),
        &link(markdown, &coverage_file),
        &ambiguous_links,
        &link(markdown, &mass_file),
    );
    if let Some(dir) = markdown.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    }
    std::fs::write(markdown, text).map_err(io_error(markdown))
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
        "- Proposals: the generator; the oracle (true parameters, same process noise as the truth); constant velocity with \
         process noise {:.4} (the RMS second difference of simulated true trajectories).",
        study.cv_noise_std
    );
    let _ = writeln!(
        s,
        "- Filter: the mixture filter with default options (systematic resampling when a component's ESS < 0.5 n, \
         re-clustering every 5 steps, at most 4 components).\n"
    );
    let _ = writeln!(s, "## Results over {} systems\n", o.systems);
    let _ = writeln!(
        s,
        "| proposal | RMSE | RMSE x | RMSE y | 90 % coverage | coverage x | coverage y | mean ESS (of {}) | components | ms / step | failed |",
        o.particles
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
    for p in &study.proposals {
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.4} | {:.4} | {} | {} | {} | {:.1} | {:.2} | {:.2} | {} |",
            p.proposal,
            p.rmse,
            p.rmse_per_component[0],
            p.rmse_per_component[1],
            pct(p.coverage),
            pct(p.coverage_per_component[0]),
            pct(p.coverage_per_component[1]),
            p.mean_ess,
            p.mean_components,
            p.ms_per_step,
            p.failures
        );
    }
    let find = |name: &str| study.proposals.iter().find(|p| p.proposal.starts_with(name));
    if let (Some(g), Some(or)) = (find("generator"), find("oracle")) {
        let ratio = g.rmse / or.rmse;
        let _ = writeln!(s, "\nTargets of the issue, as measured:\n");
        let _ = writeln!(
            s,
            "- Oracle 90 % coverage within 85-95 %: {} ({}).",
            pct(or.coverage),
            if (0.85..=0.95).contains(&or.coverage) { "met" } else { "NOT met" }
        );
        let _ = writeln!(
            s,
            "- Generator 90 % coverage (aim: the same band): {} ({}).",
            pct(g.coverage),
            if (0.85..=0.95).contains(&g.coverage) { "in the band" } else { "outside the band" }
        );
        let _ = writeln!(
            s,
            "- Generator RMSE at most 1.5 x the oracle's: {:.4} / {:.4} = {:.2} ({}).",
            g.rmse,
            or.rmse,
            ratio,
            if ratio <= 1.5 { "met" } else { "NOT met" }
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
            "{} runs. Each starts at the prey trough of a random system (the smallest x among its first {} samples), where \
             the prey count says little about the predators. Two equally weighted hypotheses: the true history window and a \
             decoy with the predator count multiplied or divided by {} (same prey, same parameters, integrated backwards), \
             each spread by {} % of its state. Only the prey x is measured, σ = {}. The single filter puts both hypotheses in \
             one component (the cap is 1); the mixture starts with one component per hypothesis. Same particles ({}), \
             seeds and measurements for both.\n",
            o.ambiguous_runs,
            o.horizon,
            o.decoy_factor,
            100.0 * o.ambiguous_spread,
            o.ambiguous_measurement_std,
            o.particles
        );
        let _ = writeln!(
            s,
            "| filter | runs | never lost the true mode | ended on the true mode | RMSE, last quarter | failed |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|");
        for m in &study.ambiguous {
            let r = m.runs.max(1) as f64;
            let _ = writeln!(
                s,
                "| {} | {} | {} ({}) | {} ({}) | {:.4} | {} |",
                m.filter,
                m.runs,
                m.never_lost,
                pct(m.never_lost as f64 / r),
                m.ended_on_truth,
                pct(m.ended_on_truth as f64 / r),
                m.final_rmse,
                m.failures
            );
        }
        let _ = writeln!(
            s,
            "\n\"True mode\" mass: the posterior weight of particles closer (in x, y) to the true state than to the decoy's \
             noise-free trajectory. Lost: that mass fell below 10⁻³ at some step. Ended on: above 1/2 at the last step.\n"
        );
        let _ = writeln!(s, "![true mass]({mass_link})\n");
        let _ = writeln!(
            s,
            "Run {} (the first where the generator's single filter lost the true mode and the mixture kept it, else run 0), \
             40 posterior draws of y per step:\n",
            study.ambiguous_example_run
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
    use crate::rollout::{RolloutError, check_histories};
    use crate::systems::lotka_volterra::LotkaVolterra;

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

    fn tiny_model() -> StudyModel {
        let settings = LvSettings::default();
        StudyModel {
            sampler: Arc::new(TrueIncrement {
                params: LvParams { a: 4.0, b: 4.0, c: 4.0, d: 4.0 },
                settings: LvSettings::stochastic(0.1),
            }),
            system: Arc::new(LotkaVolterra { settings: settings.clone() }),
            settings,
            description: "test sampler".into(),
        }
    }

    fn tiny_options() -> TrackingStudyOptions {
        TrackingStudyOptions { systems: 3, particles: 30, horizon: 8, ambiguous_runs: 2, ..Default::default() }
    }

    #[test]
    fn study_runs_and_writes_the_report_and_figures() {
        let dir = std::env::temp_dir().join(format!("gantrack-tracking-study-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut lines = Vec::new();
        let study = run_tracking_study(&tiny_model(), &tiny_options(), &mut |l| lines.push(l.to_string())).unwrap();
        assert_eq!(study.proposals.len(), 3);
        for p in &study.proposals {
            assert_eq!(p.runs + p.failures, 3);
            assert!(p.rmse.is_finite() && p.rmse > 0.0, "{p:?}");
            assert!((0.0..=1.0).contains(&p.coverage));
            assert!(p.mean_ess >= 1.0 && p.mean_ess <= 30.0 + 1e-9);
            assert_eq!(p.rmse_by_step.len(), 8);
        }
        assert_eq!(study.ambiguous.len(), 4);
        assert!(study.ambiguous.iter().all(|m| m.runs == 2));
        assert!(lines.iter().any(|l| l.contains("3/3 systems")));
        let md = dir.join("tracking.md");
        write_tracking_report(&study, &md, &dir.join("tracking")).unwrap();
        let text = std::fs::read_to_string(&md).unwrap();
        assert!(text.contains("| generator |") && text.contains("tracking/fig2d-generator.svg"), "{text}");
        for f in [
            "fig2d-generator.svg",
            "fig2d-oracle.svg",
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
            a.ambiguous.iter().map(|m| m.never_lost).collect::<Vec<_>>(),
            b.ambiguous.iter().map(|m| m.never_lost).collect::<Vec<_>>()
        );
    }

    /// The correctly specified oracle filter must be calibrated: over many systems its 90 %
    /// intervals cover close to 90 % (a loose band: 40 systems x 30 steps x 2 components).
    #[test]
    fn oracle_filter_is_calibrated() {
        let options =
            TrackingStudyOptions { systems: 40, particles: 100, horizon: 30, ambiguous_runs: 0, ..Default::default() };
        let study = run_tracking_study(&tiny_model(), &options, &mut |_| {}).unwrap();
        let oracle = &study.proposals[1];
        assert!(oracle.proposal.starts_with("oracle"));
        assert!((0.8..=0.97).contains(&oracle.coverage), "oracle coverage {}", oracle.coverage);
        assert!(
            oracle.rmse < study.measurement_rmse,
            "filtering beats raw measurements: {} vs {}",
            oracle.rmse,
            study.measurement_rmse
        );
    }

    #[test]
    fn invalid_options_are_rejected() {
        let model = tiny_model();
        for o in [
            TrackingStudyOptions { systems: 0, ..tiny_options() },
            TrackingStudyOptions { measurement_std: 0.0, ..tiny_options() },
            TrackingStudyOptions { decoy_factor: 1.0, ..tiny_options() },
            TrackingStudyOptions { process_noise: f64::NAN, ..tiny_options() },
        ] {
            assert!(run_tracking_study(&model, &o, &mut |_| {}).is_err());
        }
    }
}
