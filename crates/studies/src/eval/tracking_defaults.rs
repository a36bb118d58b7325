//! Tracking defaults: their fit (`gantrack-train tracking-defaults`) and the study of the
//! service's default path on long scenes (`gantrack-train tracking-defaults-study`, which
//! writes `docs/results/tracking-defaults.md`).
//!
//! # The default path
//! A scene that gives only its sensor's `measurement_std` collects `history_len` raw
//! measurements as its first window, starts the filter from it (particles shifted by
//! `N(0, measurement_std²)`) and then runs with the model card's [`TrackingDefaults`] through
//! [`TrackingSetup`], exactly as the service builds it (`service::scene` uses the same
//! [`TrackingSetup::filter_options`] and process noise). Every figure of the study comes from
//! that path.
//!
//! # The fit
//! 1. **Shape**: on 2,000 windows of the model's own system (its card's settings, seed
//!    [`FIT_SEED`]), two generator draws per window give, per state component in its scale
//!    (log for positive states), the squared error of a draw `E[(y - g1)²]` and twice its
//!    spread `E[(g1 - g2)²]`; `q_k² = max(0, E[(y - g1)²] - E[(g1 - g2)²])` is the variance the
//!    generator lacks (as in the tracking study's calibration).
//! 2. **Scale**: the filter runs the default path on validation scenes (drawn from the
//!    model's own system, seed [`FIT_SEED`] + 1, never the study's) with process noise `κ q`
//!    for each `κ` of a grid, without the gate (so that every measurement counts); the `κ`
//!    with the highest mean log evidence per measurement, `ln f(z_k | z^{k-1})` (the
//!    marginal likelihood of the noise level), is written to the card.
//!
//! # The study
//! Per model, 1,800-step scenes in three ranges of orbit size (the Lotka-Volterra
//! conserved quantity above its minimum, `ΔV = V(x, y) - V(d/c, a/b)` with
//! `V = c x - d ln x + b y - a ln y`), measured every step with absolute noise
//! `measurement_std`; per 300-step block and range, pooled over the scenes: RMSE of the
//! posterior mean, of the raw measurements and of the oracle filter, coverage of the 90 %
//! posterior interval, and a 20-sigma outlier (and a 1e6 one) injected into a copy of every
//! filter, checked to be rejected and to leave the filter bit-identical to a prediction step.
//! The oracle is the same mixture filter with the true parameters and the true dynamics: for
//! a stochastic truth with its process noise (the exact model), for a deterministic truth
//! with the smallest relative process noise of [`ORACLE_NOISE_GRID`] that gives the best
//! validation RMSE (a particle filter needs some noise to keep distinct particles).

use std::sync::Arc;
use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::Serialize;

use super::tracking::TrackingStudyError;
use gantrack_core::model::tracking::{ComponentNoiseSpec, FitCandidate, NoiseKind, TrackingDefaults, TrackingFit};
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::lotka_volterra::{LvParams, LvSettings};
use gantrack_infer::model::LoadedModel;
use gantrack_infer::rollout::ActionSampler;
use gantrack_infer::tracking::gating::{DEFAULT_GATE_LEVEL, DEFAULT_REACQUIRE_AFTER};
use gantrack_infer::tracking::{
    ClusteringOptions, FilterOptions, GaussianMeasurement, GeneratorProposal, InitialBelief, LvOracleProposal,
    Measurement, MeasurementModel, MeasurementOutcome, MixtureFilter, Proposal, TrackingError, TrackingSetup,
};

/// Seed of the fit's windows (its validation scenes use `FIT_SEED + 1`); the study draws from
/// its own seed.
pub const FIT_SEED: u64 = 4242;
/// Relative process noise levels tried for the oracle of a deterministic truth.
pub const ORACLE_NOISE_GRID: [f64; 4] = [0.02, 0.05, 0.1, 0.2];
/// Multipliers of the one-step noise shape tried by the fit.
pub const SCALE_GRID: [f64; 8] = [0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0];
/// Default particle count written to the cards (the service's capacity figures assume it).
pub const DEFAULT_PARTICLES: usize = 100;
/// Roughening constant written to the cards.
pub const DEFAULT_ROUGHENING: f64 = 0.2;

/// A Lotka-Volterra model as the fit and the study use it.
pub struct LvModel {
    /// Name for reports (the directory's last component).
    pub name: String,
    /// The generator.
    pub sampler: Arc<dyn ActionSampler>,
    /// Its system.
    pub system: Arc<dyn DynamicSystem>,
    /// The settings it was trained on (process noise included).
    pub settings: LvSettings,
    /// The card's tracking defaults (if any).
    pub tracking: Option<TrackingDefaults>,
}

impl LvModel {
    /// From a loaded Lotka-Volterra model directory.
    pub fn from_loaded(name: &str, model: LoadedModel) -> Result<Self, TrackingStudyError> {
        if model.card.system.kind != gantrack_core::systems::lotka_volterra::KIND {
            return Err(TrackingStudyError::Model(format!(
                "'{}' is not a Lotka-Volterra model",
                model.card.system.kind
            )));
        }
        let settings: LvSettings = serde_json::from_value(model.card.system.settings.clone())
            .map_err(|e| TrackingStudyError::Model(format!("Lotka-Volterra settings: {e}")))?;
        Ok(Self {
            name: name.to_string(),
            sampler: Arc::new(model.predictor),
            system: Arc::from(model.system),
            settings,
            tracking: model.card.tracking,
        })
    }

    fn proposal(&self) -> Result<GeneratorProposal, TrackingError> {
        GeneratorProposal::new(self.sampler.clone(), self.system.clone())
    }
}

/// `ΔV`: the conserved quantity above its minimum (0 at the equilibrium).
pub fn orbit_size(p: &LvParams, s: [f64; 2]) -> f64 {
    p.invariant(s) - p.invariant([p.d / p.c, p.a / p.b])
}

/// One long scene: the truth and its measurements.
#[derive(Debug, Clone)]
pub struct LvScene {
    /// Parameters.
    pub params: LvParams,
    /// Orbit size of the start.
    pub orbit_size: f64,
    /// True states.
    pub truth: Vec<[f64; 2]>,
    /// Measurements (absolute Gaussian noise).
    pub measurements: Vec<[f64; 2]>,
}

/// Draws a scene whose start has `ΔV` in `[lo, hi)`: parameters from the settings' range, the
/// start from `[init_low, 2 init_high]²` by rejection, `steps` states of the settings'
/// (deterministic or stochastic) system.
pub fn draw_scene(
    settings: &LvSettings,
    range: (f64, f64),
    steps: usize,
    measurement_std: f64,
    rng: &mut StdRng,
) -> Result<LvScene, TrackingStudyError> {
    for _ in 0..100_000 {
        let params = LvParams::sample(settings, rng);
        let hi = 2.0 * settings.init_high;
        let s0 = [rng.random_range(0.2..hi), rng.random_range(0.2..hi)];
        let size = orbit_size(&params, s0);
        if !(size >= range.0 && size < range.1) {
            continue;
        }
        return Ok(simulate_scene(params, s0, settings, steps, measurement_std, rng));
    }
    Err(TrackingStudyError::InvalidOptions(format!("no start with orbit size in [{}, {})", range.0, range.1)))
}

/// Draws a scene from the model's own training distribution (start in `[init_low, init_high]²`).
fn draw_training_scene(settings: &LvSettings, steps: usize, measurement_std: f64, rng: &mut StdRng) -> LvScene {
    let params = LvParams::sample(settings, rng);
    let s0 = [
        rng.random_range(settings.init_low..=settings.init_high),
        rng.random_range(settings.init_low..=settings.init_high),
    ];
    simulate_scene(params, s0, settings, steps, measurement_std, rng)
}

/// The scene of `params` from `s0`: `steps` true states (with the system's
/// process noise when it has any), then each measured with absolute Gaussian
/// noise of `measurement_std`, drawn in that order from `rng`.
fn simulate_scene(
    params: LvParams,
    s0: [f64; 2],
    settings: &LvSettings,
    steps: usize,
    measurement_std: f64,
    rng: &mut StdRng,
) -> LvScene {
    let mut truth = Vec::with_capacity(steps);
    let mut s = s0;
    for _ in 0..steps {
        truth.push(s);
        s = if settings.process_noise > 0.0 {
            params.advance_noisy(settings, s, rng)
        } else {
            params.advance(settings, s, false)
        };
    }
    let measurements = truth
        .iter()
        .map(|x| {
            [
                x[0] + measurement_std * rng.sample::<f64, _>(StandardNormal),
                x[1] + measurement_std * rng.sample::<f64, _>(StandardNormal),
            ]
        })
        .collect();
    LvScene { params, orbit_size: orbit_size(&params, s0), truth, measurements }
}

/// Per-step record of one tracked scene (steps from `history_len` on).
#[derive(Debug, Clone, Default)]
pub struct SceneRun {
    /// Squared error of the posterior mean, summed over components, per tracked step.
    pub sq_error: Vec<f64>,
    /// Squared error of the raw measurement, summed over components.
    pub raw_sq_error: Vec<f64>,
    /// Components inside the 90 % interval (0, 1 or 2) per step.
    pub inside: Vec<u8>,
    /// Log evidence of each applied measurement (0 for rejected ones).
    pub log_evidence: Vec<f64>,
    /// Whether the measurement was rejected.
    pub rejected: Vec<bool>,
    /// Whether it re-acquired.
    pub reacquired: Vec<bool>,
    /// ESS after the update.
    pub ess: Vec<f64>,
    /// The outlier checks: (rejected, bit-identical to a prediction step) per injected outlier.
    pub outliers: Vec<(bool, bool)>,
    /// Posterior mean and 90 % interval of x per step (for figures).
    pub x_band: Vec<(f64, f64, f64)>,
    /// Wall time of the filter steps.
    pub seconds: f64,
}

fn window_of(zs: &[[f64; 2]]) -> Vec<f32> {
    zs.iter().flat_map(|z| [z[0] as f32, z[1] as f32]).collect()
}

/// Runs one scene the service's default way: the first `history_len` measurements are the
/// window, then one step per measurement. `outliers` injects, at tracked step index 150, each
/// given offset (in units of `measurement_std`, or absolute when above 1e3) into a copy of the
/// filter and checks it against a prediction step.
pub fn run_default_path(
    proposal: Arc<dyn Proposal>,
    measurement: Arc<dyn MeasurementModel>,
    options: FilterOptions,
    scene: &LvScene,
    measurement_std: f64,
    outliers: &[[f64; 2]],
) -> Result<SceneRun, TrackingError> {
    let h = proposal.history_len();
    let window = window_of(&scene.measurements[..h]);
    let belief = InitialBelief::history(window, vec![measurement_std as f32; 2]);
    let mut filter = MixtureFilter::new(proposal, measurement, &belief, options)?;
    let mut run = SceneRun::default();
    let started = Instant::now();
    for k in h..scene.truth.len() {
        let z = scene.measurements[k];
        let zm = Measurement::full(z.to_vec());
        if k == h + 150 {
            for o in outliers {
                let offset = |v: f64| if v.abs() > 1e3 { v } else { v * measurement_std };
                let bad = Measurement::full(vec![scene.truth[k][0] + offset(o[0]), scene.truth[k][1] + offset(o[1])]);
                let mut hit = filter.clone();
                let mut predicted = filter.clone();
                let report = hit.step(Some(&bad), None)?;
                predicted.step(None, None)?;
                let rejected = matches!(report.measurement, MeasurementOutcome::Rejected { .. });
                run.outliers.push((rejected, hit.particles() == predicted.particles()));
            }
        }
        let report = filter.step(Some(&zm), None)?;
        let ci = filter.credible_intervals(0.9)?;
        let t = scene.truth[k];
        let e = &report.estimate.mean;
        run.sq_error.push((e[0] - t[0]).powi(2) + (e[1] - t[1]).powi(2));
        run.raw_sq_error.push((z[0] - t[0]).powi(2) + (z[1] - t[1]).powi(2));
        run.inside.push(u8::from(ci[0].0 <= t[0] && t[0] <= ci[0].1) + u8::from(ci[1].0 <= t[1] && t[1] <= ci[1].1));
        let (rejected, evidence) = match report.measurement {
            MeasurementOutcome::Applied { log_evidence } => (false, log_evidence),
            _ => (true, 0.0),
        };
        run.log_evidence.push(evidence);
        run.rejected.push(rejected);
        run.reacquired.push(report.reacquired);
        run.ess.push(report.estimate.components.iter().map(|c| c.ess).sum());
        run.x_band.push((e[0], ci[0].0, ci[0].1));
    }
    run.seconds = started.elapsed().as_secs_f64();
    Ok(run)
}

/// The per-component one-step noise shape (log scale) of the generator on its own system.
pub fn noise_shape(model: &LvModel, seed: u64) -> Result<[f64; 2], TrackingStudyError> {
    let calibration = super::tracking::calibrate_generator_noise(
        &super::tracking::TrackedModel {
            sampler: model.sampler.clone(),
            system: model.system.clone(),
            settings: model.settings.clone(),
            description: model.name.clone(),
            tracking: None,
        },
        &model.settings,
        seed,
    )?;
    Ok(calibration.noise)
}

/// The card defaults for a Lotka-Volterra model with relative noise `q` per component.
pub fn lv_defaults(q: [f64; 2], fit: Option<TrackingFit>) -> TrackingDefaults {
    TrackingDefaults {
        particles: DEFAULT_PARTICLES,
        process_noise: q.iter().map(|&std| ComponentNoiseSpec { kind: NoiseKind::Relative, std }).collect(),
        roughening: DEFAULT_ROUGHENING,
        gate_level: DEFAULT_GATE_LEVEL,
        reacquire_after: DEFAULT_REACQUIRE_AFTER,
        guided: false,
        fit,
    }
}

/// Filter options and proposal of the default path for these defaults.
pub fn default_filter(
    model: &LvModel,
    defaults: Option<&TrackingDefaults>,
    seed: u64,
) -> Result<(Arc<dyn Proposal>, FilterOptions), TrackingError> {
    let setup = TrackingSetup::for_card(defaults, 2, DEFAULT_PARTICLES);
    let options = setup.filter_options(seed, ClusteringOptions::default(), vec![vec![0], vec![1]])?;
    let proposal = model.proposal()?.with_process_noise(setup.process_noise())?;
    Ok((Arc::new(proposal), options))
}

/// Settings of the fit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitOptions {
    /// Validation scenes.
    pub scenes: usize,
    /// Steps per validation scene.
    pub steps: usize,
    /// Measurement noise of the validation scenes.
    pub measurement_std: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self { scenes: 12, steps: 600, measurement_std: 0.05 }
    }
}

/// Fits the tracking defaults of a Lotka-Volterra model (see the module docs).
pub fn fit_lv_defaults(
    model: &LvModel,
    options: &FitOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<TrackingDefaults, TrackingStudyError> {
    let shape = noise_shape(model, FIT_SEED)?;
    let mut rng = StdRng::seed_from_u64(FIT_SEED + 1);
    let scenes: Vec<LvScene> = (0..options.scenes)
        .map(|_| draw_training_scene(&model.settings, options.steps, options.measurement_std, &mut rng))
        .collect();
    let measurement: Arc<dyn MeasurementModel> =
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], options.measurement_std)?);
    let mut candidates = Vec::new();
    for &scale in &SCALE_GRID {
        let q = [scale * shape[0], scale * shape[1]];
        let defaults = TrackingDefaults { gate_level: 0.0, ..lv_defaults(q, None) };
        let (mut evidence, mut sq, mut inside, mut n, mut failed) = (0.0, 0.0, 0usize, 0usize, 0usize);
        for (i, scene) in scenes.iter().enumerate() {
            let (proposal, filter_options) = default_filter(model, Some(&defaults), FIT_SEED + 10 + i as u64)?;
            let run = match run_default_path(
                proposal,
                measurement.clone(),
                filter_options,
                scene,
                options.measurement_std,
                &[],
            ) {
                Ok(run) => run,
                Err(e) => {
                    // A failed scene makes the candidate ineligible.
                    progress(&format!("{}: scale {scale}: scene {i} failed: {e}", model.name));
                    failed += 1;
                    continue;
                }
            };
            evidence += run.log_evidence.iter().sum::<f64>();
            sq += run.sq_error.iter().sum::<f64>();
            inside += run.inside.iter().map(|v| *v as usize).sum::<usize>();
            n += run.sq_error.len();
        }
        let c = FitCandidate {
            scale,
            log_evidence: evidence / n.max(1) as f64,
            rmse: (sq / (2 * n.max(1)) as f64).sqrt(),
            coverage90: inside as f64 / (2 * n.max(1)) as f64,
            failed_scenes: failed,
        };
        progress(&format!(
            "{}: scale {scale}: log evidence {:.4}, RMSE {:.4}, coverage {:.3}, failed scenes {failed}",
            model.name, c.log_evidence, c.rmse, c.coverage90
        ));
        candidates.push(c);
    }
    let best = candidates
        .iter()
        .filter(|c| c.log_evidence.is_finite() && c.failed_scenes == 0)
        .max_by(|a, b| a.log_evidence.total_cmp(&b.log_evidence))
        .ok_or_else(|| {
            TrackingStudyError::Model(format!(
                "{}: the default path failed on a validation scene at every noise level of {SCALE_GRID:?}; no defaults",
                model.name
            ))
        })?
        .clone();
    let h = model.settings.history_len;
    let (raw_sq, raw_n) = scenes.iter().fold((0.0, 0usize), |(sq, n), s| {
        let e: f64 = (h..s.truth.len())
            .map(|k| (0..2).map(|a| (s.measurements[k][a] - s.truth[k][a]).powi(2)).sum::<f64>())
            .sum();
        (sq + e, n + 2 * s.truth.len().saturating_sub(h))
    });
    let raw_rmse = (raw_sq / raw_n.max(1) as f64).sqrt();
    if best.rmse >= raw_rmse {
        return Err(TrackingStudyError::Model(format!(
            "{}: the best candidate (scale {}) has validation RMSE {:.4}, not below the raw measurements' {raw_rmse:.4}: the default path does not track this model; no defaults",
            model.name, best.scale, best.rmse
        )));
    }
    let q = [best.scale * shape[0], best.scale * shape[1]];
    let fit = TrackingFit {
        data: format!(
            "noise shape from 2000 one-step windows of the model's own system (seed {FIT_SEED}); scale from {} validation scenes of {} steps drawn from that system (seed {}), measurement noise {}",
            options.scenes,
            options.steps,
            FIT_SEED + 1,
            options.measurement_std
        ),
        method: format!(
            "relative process noise q = scale x one-step shape ({:.4}, {:.4}); scale {} of {:?} maximises the mean log evidence per measurement (filter without the gate, {} particles, roughening {})",
            shape[0], shape[1], best.scale, SCALE_GRID, DEFAULT_PARTICLES, DEFAULT_ROUGHENING
        ),
        candidates,
        crate_version: env!("CARGO_PKG_VERSION").to_string(),
    };
    Ok(lv_defaults(q, Some(fit)))
}

/// Settings of the study.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StudyOptions {
    /// Scenes per orbit-size range.
    pub scenes_per_range: usize,
    /// Steps per scene.
    pub steps: usize,
    /// Block length for the per-block figures.
    pub block: usize,
    /// Orbit-size ranges `[lo, hi)` of `ΔV`.
    pub ranges: Vec<(f64, f64)>,
    /// Measurement noise.
    pub measurement_std: f64,
    /// Master seed.
    pub seed: u64,
}

impl Default for StudyOptions {
    fn default() -> Self {
        Self {
            scenes_per_range: 20,
            steps: 1800,
            block: 300,
            ranges: vec![(0.1, 1.0), (1.0, 3.0), (3.0, 6.0)],
            measurement_std: 0.05,
            seed: 15,
        }
    }
}

/// Pooled metrics of one block of one range.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BlockMetrics {
    /// Block index.
    pub block: usize,
    /// RMSE of the default filter's posterior mean.
    pub rmse: f64,
    /// RMSE of the raw measurements.
    pub raw_rmse: f64,
    /// RMSE of the oracle filter.
    pub oracle_rmse: f64,
    /// 90 % interval coverage of the default filter.
    pub coverage: f64,
    /// 90 % interval coverage of the oracle.
    pub oracle_coverage: f64,
    /// Fraction of measurements rejected by the default filter.
    pub rejected: f64,
    /// Scenes in which this block's RMSE exceeded the raw measurements'.
    pub scenes_worse_than_raw: usize,
}

/// Everything about one model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelStudy {
    /// Model name.
    pub model: String,
    /// The defaults the study ran with.
    pub defaults: Option<TrackingDefaults>,
    /// Process noise σ of the truth.
    pub truth_noise: f64,
    /// Relative process noise of the oracle.
    pub oracle_noise: f64,
    /// Per range, the blocks.
    pub ranges: Vec<Vec<BlockMetrics>>,
    /// Per range, the scenes' orbit sizes.
    pub orbit_sizes: Vec<Vec<f64>>,
    /// Outlier checks: injected, rejected, bit-identical.
    pub outliers: (usize, usize, usize),
    /// Scenes whose default filter failed (left out of the metrics), per range.
    pub failures: Vec<usize>,
    /// Re-acquisitions over all scenes.
    pub reacquisitions: usize,
    /// Mean ESS.
    pub mean_ess: f64,
    /// Milliseconds per filter step.
    pub ms_per_step: f64,
    /// Example track (range index, x mean/lower/upper, truth x, measured x) for the figure.
    pub example: Vec<(f64, f64, f64, f64, f64)>,
}

#[derive(Default, Clone)]
struct BlockAcc {
    sq: f64,
    raw: f64,
    oracle_sq: f64,
    inside: usize,
    oracle_inside: usize,
    n: usize,
    rejected: usize,
    worse: usize,
}

fn oracle_filter(
    scene: &LvScene,
    settings: &LvSettings,
    noise: f64,
    particles: usize,
    seed: u64,
) -> Result<(Arc<dyn Proposal>, FilterOptions), TrackingError> {
    let oracle_settings = LvSettings { process_noise: noise, ..settings.clone() };
    let proposal: Arc<dyn Proposal> = Arc::new(LvOracleProposal::new(scene.params, oracle_settings)?);
    Ok((proposal, FilterOptions::new(particles, seed)))
}

/// The oracle's relative process noise: the truth's when it is stochastic, else the level of
/// [`ORACLE_NOISE_GRID`] with the lowest RMSE on validation scenes (seed `FIT_SEED + 2`).
pub fn choose_oracle_noise(model: &LvModel, options: &StudyOptions) -> Result<f64, TrackingStudyError> {
    if model.settings.process_noise > 0.0 {
        return Ok(model.settings.process_noise);
    }
    let measurement: Arc<dyn MeasurementModel> =
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], options.measurement_std)?);
    let mut rng = StdRng::seed_from_u64(FIT_SEED + 2);
    let scenes: Vec<LvScene> =
        (0..8).map(|_| draw_training_scene(&model.settings, 600, options.measurement_std, &mut rng)).collect();
    let mut best = (f64::INFINITY, ORACLE_NOISE_GRID[0]);
    for &noise in &ORACLE_NOISE_GRID {
        let mut sq = 0.0;
        for (i, scene) in scenes.iter().enumerate() {
            let (p, o) = oracle_filter(scene, &model.settings, noise, DEFAULT_PARTICLES, i as u64)?;
            let run = run_default_path(p, measurement.clone(), o, scene, options.measurement_std, &[])?;
            sq += run.sq_error.iter().sum::<f64>();
        }
        if sq < best.0 {
            best = (sq, noise);
        }
    }
    Ok(best.1)
}

/// Runs the study for one model.
pub fn study_model(
    model: &LvModel,
    options: &StudyOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<ModelStudy, TrackingStudyError> {
    let oracle_noise = choose_oracle_noise(model, options)?;
    let measurement: Arc<dyn MeasurementModel> =
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], options.measurement_std)?);
    let h = model.settings.history_len;
    let blocks = options.steps.div_ceil(options.block);
    let particles = model.tracking.as_ref().map_or(DEFAULT_PARTICLES, |t| t.particles);
    let mut ranges = Vec::new();
    let mut orbit_sizes = Vec::new();
    let (mut injected, mut rejected, mut identical, mut reacq) = (0, 0, 0, 0);
    let (mut ess, mut ess_n, mut seconds, mut steps) = (0.0, 0usize, 0.0, 0usize);
    let mut example = Vec::new();
    let mut failures = Vec::new();
    for (r, &range) in options.ranges.iter().enumerate() {
        let mut failed = 0;
        let mut acc = vec![BlockAcc::default(); blocks];
        let mut sizes = Vec::new();
        for i in 0..options.scenes_per_range {
            let seed = options.seed.wrapping_mul(1_000_003).wrapping_add((r * 10_000 + i) as u64);
            let mut rng = StdRng::seed_from_u64(seed);
            let scene = draw_scene(&model.settings, range, options.steps, options.measurement_std, &mut rng)?;
            sizes.push(scene.orbit_size);
            let (proposal, filter_options) = default_filter(model, model.tracking.as_ref(), seed)?;
            let run = match run_default_path(
                proposal,
                measurement.clone(),
                filter_options,
                &scene,
                options.measurement_std,
                &[[20.0, -20.0], [1e6, 1e6]],
            ) {
                Ok(run) => run,
                Err(e) => {
                    failed += 1;
                    progress(&format!("{}: range {} scene {} failed: {e}", model.name, r + 1, i + 1));
                    continue;
                }
            };
            let (op, oo) = oracle_filter(&scene, &model.settings, oracle_noise, particles, seed)?;
            let oracle = run_default_path(op, measurement.clone(), oo, &scene, options.measurement_std, &[])?;
            for (k, sq) in run.sq_error.iter().enumerate() {
                let b = ((k + h) / options.block).min(blocks - 1);
                let a = &mut acc[b];
                a.sq += sq;
                a.raw += run.raw_sq_error[k];
                a.oracle_sq += oracle.sq_error[k];
                a.inside += run.inside[k] as usize;
                a.oracle_inside += oracle.inside[k] as usize;
                a.n += 1;
                a.rejected += usize::from(run.rejected[k]);
            }
            for (b, a) in acc.iter_mut().enumerate() {
                let lo = (b * options.block).saturating_sub(h);
                let hi = ((b + 1) * options.block).saturating_sub(h).min(run.sq_error.len());
                let (s, raw): (f64, f64) = (lo..hi)
                    .map(|k| (run.sq_error[k], run.raw_sq_error[k]))
                    .fold((0.0, 0.0), |x, y| (x.0 + y.0, x.1 + y.1));
                a.worse += usize::from(s > raw);
            }
            injected += run.outliers.len();
            rejected += run.outliers.iter().filter(|o| o.0).count();
            identical += run.outliers.iter().filter(|o| o.0 && o.1).count();
            reacq += run.reacquired.iter().filter(|v| **v).count();
            ess += run.ess.iter().sum::<f64>();
            ess_n += run.ess.len();
            seconds += run.seconds;
            steps += run.sq_error.len();
            if i == 0 && r == options.ranges.len() - 1 {
                example = run
                    .x_band
                    .iter()
                    .enumerate()
                    .map(|(k, b)| (b.0, b.1, b.2, scene.truth[k + h][0], scene.measurements[k + h][0]))
                    .collect();
            }
            progress(&format!("{}: range {} scene {}/{}", model.name, r + 1, i + 1, options.scenes_per_range));
        }
        ranges.push(
            acc.iter()
                .enumerate()
                .map(|(b, a)| {
                    let n = (2 * a.n.max(1)) as f64;
                    BlockMetrics {
                        block: b,
                        rmse: (a.sq / n).sqrt(),
                        raw_rmse: (a.raw / n).sqrt(),
                        oracle_rmse: (a.oracle_sq / n).sqrt(),
                        coverage: a.inside as f64 / n,
                        oracle_coverage: a.oracle_inside as f64 / n,
                        rejected: a.rejected as f64 / a.n.max(1) as f64,
                        scenes_worse_than_raw: a.worse,
                    }
                })
                .collect(),
        );
        orbit_sizes.push(sizes);
        failures.push(failed);
    }
    Ok(ModelStudy {
        model: model.name.clone(),
        defaults: model.tracking.clone(),
        truth_noise: model.settings.process_noise,
        oracle_noise,
        ranges,
        orbit_sizes,
        outliers: (injected, rejected, identical),
        failures,
        reacquisitions: reacq,
        mean_ess: ess / ess_n.max(1) as f64,
        ms_per_step: 1e3 * seconds / steps.max(1) as f64,
        example,
    })
}

/// The verdict on the issue's targets for one model and range.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RangeVerdict {
    /// Largest block RMSE over the raw measurements' RMSE.
    pub worst_to_raw: f64,
    /// Largest block RMSE over the oracle's.
    pub worst_to_oracle: f64,
    /// Smallest and largest block coverage.
    pub coverage: (f64, f64),
    /// Every block meets RMSE < raw, <= 1.5x oracle and coverage in [0.85, 0.95].
    pub met: bool,
}

/// The verdict per range.
pub fn verdicts(study: &ModelStudy) -> Vec<RangeVerdict> {
    study
        .ranges
        .iter()
        .map(|blocks| {
            let worst_to_raw = blocks.iter().map(|b| b.rmse / b.raw_rmse).fold(0.0, f64::max);
            let worst_to_oracle = blocks.iter().map(|b| b.rmse / b.oracle_rmse).fold(0.0, f64::max);
            let lo = blocks.iter().map(|b| b.coverage).fold(1.0, f64::min);
            let hi = blocks.iter().map(|b| b.coverage).fold(0.0, f64::max);
            let met = worst_to_raw < 1.0 && worst_to_oracle <= 1.5 && lo >= 0.85 && hi <= 0.95;
            RangeVerdict { worst_to_raw, worst_to_oracle, coverage: (lo, hi), met }
        })
        .collect()
}

fn describe_defaults(d: Option<&TrackingDefaults>) -> String {
    match d {
        None => "none in the card (the service's fallback: no process noise, gate 0.999999, roughening 0.2)".into(),
        Some(d) => {
            let noise: Vec<String> = d
                .process_noise
                .iter()
                .map(|c| match c.kind {
                    NoiseKind::None => "none".into(),
                    NoiseKind::Relative => format!("{:.4} rel.", c.std),
                    NoiseKind::Absolute => format!("{:.4} abs.", c.std),
                })
                .collect();
            let scale = d
                .fit
                .as_ref()
                .and_then(|f| f.candidates.iter().max_by(|a, b| a.log_evidence.total_cmp(&b.log_evidence)))
                .map_or(String::new(), |c| format!(", fitted scale {}", c.scale));
            format!(
                "{} particles, process noise ({}){scale}, roughening {}, gate {}, re-acquire after {}",
                d.particles,
                noise.join(", "),
                d.roughening,
                d.gate_level,
                d.reacquire_after
            )
        }
    }
}

/// The page as markdown (figures are linked by file name under `figures_link`).
pub fn render_defaults_report(
    studies: &[ModelStudy],
    options: &StudyOptions,
    command: &str,
    elapsed_s: f64,
    figures_link: &str,
) -> String {
    use std::fmt::Write as _;
    let mut md = String::new();
    let _ = writeln!(md, "# Tracking with the service's defaults on long scenes\n");
    let _ = writeln!(md, "Generated by `{command}` ({:.0} s). Do not edit by hand; rerun the command.\n", elapsed_s);
    let _ = writeln!(md, "## Setup\n");
    let ranges: Vec<String> = options.ranges.iter().map(|(a, b)| format!("[{a}, {b})")).collect();
    let _ = writeln!(
        md,
        "- Scenes: {} per range of orbit size, {} steps each (sample period 0.05, so {} time units), in three ranges of the conserved quantity above its minimum, ΔV = V(x, y) - V(d/c, a/b) with V = c x - d ln x + b y - a ln y: {} (the training draws have ΔV quartiles 1.5 / 2.7 / 4.2). Parameters from the training range U[3, 5]; the start by rejection from [0.2, 6]².",
        options.scenes_per_range,
        options.steps,
        options.steps as f64 * 0.05,
        ranges.join(", ")
    );
    let _ = writeln!(
        md,
        "- Truth: the model's own system (deterministic Lotka-Volterra for `lotka-volterra` and `lotka-volterra-rollout`, the stochastic variant with σ = 0.2 for `lotka-volterra-stochastic`); both components measured every step with absolute Gaussian noise σ_z = {}.",
        options.measurement_std
    );
    let _ = writeln!(
        md,
        "- The default path: only `measurement_std` given. The first `history_len` measurements are the first window (raw), the filter starts from it (particles shifted by N(0, σ_z²)) and runs with the card's tracking defaults through `TrackingSetup`, as `gantrack-serve` builds a scene: the card's particle count and process noise, roughening after resampling, the outlier gate per agent and jointly, re-acquisition. Metrics cover the tracked steps (from step `history_len` on), pooled over the scenes of a range per {}-step block.",
        options.block
    );
    let _ = writeln!(
        md,
        "- Oracle: the same mixture filter with the true parameters and dynamics and the same particle count. For the stochastic truth its process noise is the truth's (the exact model); for a deterministic truth a particle filter needs some noise to keep distinct particles, so it uses the relative process noise of {:?} with the lowest RMSE on validation scenes (seed {}, not the study's).",
        ORACLE_NOISE_GRID,
        FIT_SEED + 2
    );
    let _ = writeln!(
        md,
        "- Outliers: at tracked step 150 of every scene a copy of the filter gets a measurement 20 σ_z off in both components (+20 σ on x, -20 σ on y), another copy one at (1e6, 1e6); each must be rejected and leave the copy bit-identical (particles, weights) to a prediction step.\n"
    );
    let _ = writeln!(md, "## Verdict against the issue's targets\n");
    let _ = writeln!(
        md,
        "Per range: the worst 300-step block's RMSE over the raw measurements' (target < 1) and over the oracle's (target ≤ 1.5), the lowest and highest block coverage of the 90 % interval (target 85-95 %).\n"
    );
    let _ = writeln!(
        md,
        "| model | range of ΔV | worst RMSE / raw | worst RMSE / oracle | coverage (min-max) | all targets |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for s in studies {
        for (r, v) in verdicts(s).iter().enumerate() {
            let _ = writeln!(
                md,
                "| {} | {} | {:.2} | {:.2} | {:.1}-{:.1} % | {} |",
                s.model,
                ranges[r],
                v.worst_to_raw,
                v.worst_to_oracle,
                100.0 * v.coverage.0,
                100.0 * v.coverage.1,
                if v.met { "met" } else { "**missed**" }
            );
        }
    }
    let _ = writeln!(md);
    let _ = writeln!(
        md,
        "| model | outliers rejected | left the filter bit-identical | re-acquisitions | failed scenes per range | mean ESS | ms / step |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|");
    for s in studies {
        let _ = writeln!(
            md,
            "| {} | {} of {} | {} of {} | {} | {:?} | {:.1} | {:.2} |",
            s.model,
            s.outliers.1,
            s.outliers.0,
            s.outliers.2,
            s.outliers.0,
            s.reacquisitions,
            s.failures,
            s.mean_ess,
            s.ms_per_step
        );
    }
    let _ = writeln!(md);
    for s in studies {
        let _ = writeln!(md, "## `{}`\n", s.model);
        let _ = writeln!(md, "Defaults from the card: {}.\n", describe_defaults(s.defaults.as_ref()));
        if let Some(fit) = s.defaults.as_ref().and_then(|d| d.fit.as_ref()) {
            let _ = writeln!(md, "Fit: {}; {}.\n", fit.method, fit.data);
            let _ = writeln!(md, "| scale | validation log evidence / step | RMSE | 90 % coverage |");
            let _ = writeln!(md, "|---|---|---|---|");
            for c in &fit.candidates {
                let _ = writeln!(
                    md,
                    "| {} | {:.4} | {:.4} | {:.1} % |",
                    c.scale,
                    c.log_evidence,
                    c.rmse,
                    100.0 * c.coverage90
                );
            }
            let _ = writeln!(md);
        }
        let _ = writeln!(
            md,
            "Truth process noise σ = {}; oracle relative process noise {}.\n",
            s.truth_noise, s.oracle_noise
        );
        let _ = writeln!(
            md,
            "| range of ΔV | block (steps) | RMSE | raw RMSE | oracle RMSE | RMSE / raw | RMSE / oracle | coverage | oracle coverage | rejected | scenes worse than raw |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|");
        for (r, blocks) in s.ranges.iter().enumerate() {
            for b in blocks {
                let _ = writeln!(
                    md,
                    "| {} | {}-{} | {:.4} | {:.4} | {:.4} | {:.2} | {:.2} | {:.1} % | {:.1} % | {:.2} % | {} of {} |",
                    ranges[r],
                    b.block * options.block,
                    (b.block + 1) * options.block,
                    b.rmse,
                    b.raw_rmse,
                    b.oracle_rmse,
                    b.rmse / b.raw_rmse,
                    b.rmse / b.oracle_rmse,
                    100.0 * b.coverage,
                    100.0 * b.oracle_coverage,
                    100.0 * b.rejected,
                    b.scenes_worse_than_raw,
                    options.scenes_per_range
                );
            }
        }
        let _ = writeln!(md);
        let _ = writeln!(md, "![RMSE by block]({figures_link}/{}-rmse.svg)\n", s.model);
        let _ = writeln!(md, "![coverage by block]({figures_link}/{}-coverage.svg)\n", s.model);
        let _ = writeln!(md, "![example]({figures_link}/{}-example.svg)\n", s.model);
    }
    let _ = writeln!(md, "## Reproduce\n\n```\ncargo run --release --bin {command}\n```");
    md
}

/// Writes the figures and the page.
pub fn write_defaults_report(
    studies: &[ModelStudy],
    options: &StudyOptions,
    command: &str,
    elapsed_s: f64,
    markdown: &std::path::Path,
    figures: &std::path::Path,
) -> Result<(), TrackingStudyError> {
    use crate::plot::{BandOptions, BandPanel, Figure, LegendPosition, LinePlotOptions, Series, band_plot, line_plot};
    std::fs::create_dir_all(figures).map_err(super::tracking::io_error(figures))?;
    for s in studies {
        let mid = |b: &BlockMetrics| (b.block as f64 + 0.5) * options.block as f64;
        let mut series = Vec::new();
        for (r, blocks) in s.ranges.iter().enumerate() {
            let (a, b) = options.ranges[r];
            series.push(Series::new(
                format!("ΔV [{a}, {b}): RMSE / raw"),
                blocks.iter().map(|x| (mid(x), x.rmse / x.raw_rmse)).collect(),
            ));
            series.push(Series::new(
                format!("ΔV [{a}, {b}): RMSE / oracle"),
                blocks.iter().map(|x| (mid(x), x.rmse / x.oracle_rmse)).collect(),
            ));
        }
        series.push(Series::new("target: raw (1.0)", vec![(0.0, 1.0), (options.steps as f64, 1.0)]));
        series.push(Series::new("target: oracle (1.5)", vec![(0.0, 1.5), (options.steps as f64, 1.5)]));
        line_plot(
            figures.join(format!("{}-rmse.svg", s.model)),
            &Figure::new(format!("{}: block RMSE against the raw sensor and the oracle", s.model), "step", "ratio"),
            &series,
            &LinePlotOptions { legend: LegendPosition::UpperRight, markers: true, ..Default::default() },
        )?;
        let mut series: Vec<Series> = s
            .ranges
            .iter()
            .enumerate()
            .map(|(r, blocks)| {
                let (a, b) = options.ranges[r];
                Series::new(format!("ΔV [{a}, {b})"), blocks.iter().map(|x| (mid(x), x.coverage)).collect())
            })
            .collect();
        series.push(Series::new("85 %", vec![(0.0, 0.85), (options.steps as f64, 0.85)]));
        series.push(Series::new("95 %", vec![(0.0, 0.95), (options.steps as f64, 0.95)]));
        line_plot(
            figures.join(format!("{}-coverage.svg", s.model)),
            &Figure::new(format!("{}: coverage of the 90 % posterior interval", s.model), "step", "coverage"),
            &series,
            &LinePlotOptions {
                legend: LegendPosition::LowerRight,
                markers: true,
                y_range: Some((0.0, 1.0)),
                ..Default::default()
            },
        )?;
        if !s.example.is_empty() {
            let shown = s.example.len().min(400);
            let time: Vec<f64> = (0..shown).map(|k| k as f64).collect();
            let panel = BandPanel {
                y_label: "x (prey)".into(),
                time: time.clone(),
                truth: Some(s.example[..shown].iter().map(|e| e.3).collect()),
                measurements: time.iter().zip(&s.example[..shown]).map(|(t, e)| (*t, e.4)).collect(),
                mean: s.example[..shown].iter().map(|e| e.0).collect(),
                lower: s.example[..shown].iter().map(|e| e.1).collect(),
                upper: s.example[..shown].iter().map(|e| e.2).collect(),
            };
            band_plot(
                figures.join(format!("{}-example.svg", s.model)),
                &Figure::new(
                    format!("{}: first {shown} tracked steps of a large-orbit scene", s.model),
                    "tracked step",
                    "population",
                ),
                &[panel],
                &BandOptions { band_name: "90% interval".into(), ..Default::default() },
            )?;
        }
    }
    let link = super::tracking::link(markdown, figures);
    let md = render_defaults_report(studies, options, command, elapsed_s, &link);
    std::fs::write(markdown, md).map_err(super::tracking::io_error(markdown))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawn_scenes_are_seeded_in_range_and_measured_with_the_stated_noise() {
        let settings = LvSettings::default();
        let draw = |seed| draw_scene(&settings, (1.0, 3.0), 2000, 0.05, &mut StdRng::seed_from_u64(seed)).unwrap();
        let a = draw(5);
        let again = draw(5);
        assert_eq!((&a.truth, &a.measurements), (&again.truth, &again.measurements));
        assert_ne!(a.truth, draw(6).truth);
        assert!(a.orbit_size >= 1.0 && a.orbit_size < 3.0, "{}", a.orbit_size);
        assert_eq!((a.truth.len(), a.measurements.len()), (2000, 2000));
        let squares: f64 =
            a.truth.iter().zip(&a.measurements).flat_map(|(t, m)| [m[0] - t[0], m[1] - t[1]]).map(|e| e * e).sum();
        let std = (squares / 4000.0).sqrt();
        assert!((std - 0.05).abs() < 0.005, "measurement noise {std}");
        let training = draw_training_scene(&settings, 300, 0.05, &mut StdRng::seed_from_u64(7));
        assert_eq!(training.truth.len(), 300);
        assert!(training.truth[0].iter().all(|v| (settings.init_low..=settings.init_high).contains(v)));
    }
}
