//! Coverage of predictive bands and their calibration: how often the central
//! 50 %, 80 % and 90 % bands of a model's sampled futures hold the truth, per
//! step ahead, on held-out data; the split-conformal fit of
//! [`gantrack_core::model::calibration`] on validation data; and the report
//! `docs/results/calibration.md` (coverage before and after calibration on test
//! data the fit never saw, reliability diagrams).
//!
//! # How coverage is measured
//! An example is a history, `K` sampled futures from it and the true future.
//! At every step `t` and scored state component `c`, the band of level `p` is
//! `[q_{(1-p)/2}, q_{(1+p)/2}]` of the `K` samples (the summary's type 1
//! quantiles, as the service returns them); it covers when the truth lies
//! inside. A step's coverage pools every scored component of every example.
//! Highway: an absent neighbour's components are not scored (presence never
//! changes inside a case), presence flags never.
//!
//! # Held-out data
//! - Lotka-Volterra: systems drawn as in Algorithm 1 (exact histories from
//!   backward integration; for the stochastic model the noisy forward path and a
//!   noisy true continuation), the validation systems from
//!   [`LV_VALIDATION_SEED`], the test systems from [`LV_TEST_SEED`]; neither
//!   seed is used by training (seed 0), model selection (1001) or the other
//!   reports (7, 1002-1006, 2000-2002).
//! - Highway: cases of the real NGSIM windows (validation or test windows of the
//!   model's split) or of the simulated validation or test runs.
//! - Tracked (`PredictionSource::Posterior`): a Lotka-Volterra scene tracked by
//!   the mixture filter from noisy measurements, then sampled futures from the
//!   posterior; see [`TrackedSettings`].

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::plot::{self, Figure, LinePlotOptions, PlotError, Rgb, Series};
use gantrack_core::model::calibration::{
    CalibrationError, CalibrationProvenance, ComponentRule, ConformalScores, LevelCoverage, ModelCalibration,
    PredictionSource, ScaleSpace, SpreadCalibration, band_probabilities,
};
use gantrack_core::stats::weighted_quantiles;
use gantrack_core::systems::highway::{
    CURRENT_STEP, FUTURE_STEPS, HISTORY_STEPS, NUM_SURROUNDING, STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY,
    STATE_DIM as HIGHWAY_STATE_DIM, STATE_PRESENT, STATE_REL_D, STATE_REL_S, STATE_SURROUNDING_VELOCITY,
};
use gantrack_core::systems::lotka_volterra::{LvSettings, LvTrajectory};
use gantrack_highway::dataset::{DatasetError, RealDataConfig, SimulatedDataConfig};
use gantrack_highway::scenes::{Manoeuvre, SceneCase};
use gantrack_infer::model::LoadedModel;
use gantrack_infer::rollout::{ActionSampler, RolloutError};
use gantrack_infer::tracking::{
    ClusteringOptions, GaussianMeasurement, GeneratorProposal, InitialBelief, Measurement, MixtureFilter,
    TrackingError, TrackingSetup,
};
use gantrack_learn::train::trainer::mix_seed;

use super::tracking_defaults::DEFAULT_PARTICLES;

/// Band levels reported in the tables.
pub const LEVELS: [f64; 4] = [0.5, 0.8, 0.9, 0.95];
/// Levels of the reliability diagrams.
pub const RELIABILITY_LEVELS: [f64; 10] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95];
/// Seed of the Lotka-Volterra validation systems (calibration fit).
pub const LV_VALIDATION_SEED: u64 = 3001;
/// Seed of the Lotka-Volterra test systems (calibration report).
pub const LV_TEST_SEED: u64 = 3002;
/// Seed of the tracked Lotka-Volterra validation scenes.
pub const LV_TRACKED_VALIDATION_SEED: u64 = 3003;
/// Seed of the tracked Lotka-Volterra test scenes.
pub const LV_TRACKED_TEST_SEED: u64 = 3004;
/// The acceptable range of a 90 % band's coverage (issue 15's goal).
pub const GOAL_RANGE: (f64, f64) = (0.85, 0.95);
/// Mixture components of a scene that asks for none (`gantrack-serve --default-components`).
pub const SERVICE_COMPONENTS: usize = 4;
/// Histories rolled out together (bounds the memory of rows x horizon).
const EXAMPLES_PER_CHUNK: usize = 16;

/// Errors of the calibration fit and report.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationEvalError {
    /// Inputs that cannot be evaluated.
    #[error("{0}")]
    Invalid(String),
    /// Rolling out failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// The calibration could not be fitted or applied.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// The tracking filter failed.
    #[error(transparent)]
    Tracking(#[from] TrackingError),
    /// Building the highway data failed.
    #[error(transparent)]
    Data(#[from] DatasetError),
    /// A figure failed.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// Writing the report.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}

/// The calibration rule of each state component for a model's system:
/// Lotka-Volterra populations in log space (they stay positive); highway
/// continuous components linearly, a neighbour's only where it is present, the
/// presence flags not at all; any other system linearly.
pub fn component_rules(model: &LoadedModel) -> Vec<ComponentRule> {
    let s = model.card.config.state_dim;
    match model.card.system.kind.as_str() {
        "lotka-volterra" => vec![ComponentRule::new(ScaleSpace::Log); s],
        "highway" if s == HIGHWAY_STATE_DIM => {
            let mut rules = vec![ComponentRule::new(ScaleSpace::Linear); s];
            for slot in 0..NUM_SURROUNDING {
                let gated = ComponentRule { space: ScaleSpace::Linear, present_flag: Some(STATE_PRESENT[slot]) };
                for c in [STATE_REL_S[slot], STATE_REL_D[slot], STATE_SURROUNDING_VELOCITY[slot]] {
                    rules[c] = gated;
                }
                rules[STATE_PRESENT[slot]] = ComponentRule::new(ScaleSpace::Unscaled);
            }
            rules
        }
        _ => system_rules(model.system.as_ref()),
    }
}

/// The calibration rules a system's own declarations imply: a positive
/// component in log space (it stays positive), a flag unscaled, and an
/// agent's other components gated by its flag (scored and scaled only where
/// the agent is present), every other component linearly.
pub fn system_rules(system: &dyn gantrack_core::systems::DynamicSystem) -> Vec<ComponentRule> {
    use gantrack_core::systems::ValueDomain;
    let domains = system.state_domains();
    let mut rules: Vec<ComponentRule> = domains
        .iter()
        .map(|d| match d {
            ValueDomain::Positive => ComponentRule::new(ScaleSpace::Log),
            ValueDomain::Flag => ComponentRule::new(ScaleSpace::Unscaled),
            ValueDomain::Real | ValueDomain::Interval { .. } => ComponentRule::new(ScaleSpace::Linear),
        })
        .collect();
    for agent in system.agents() {
        let flag = agent.state_indices.iter().copied().find(|&i| domains.get(i) == Some(&ValueDomain::Flag));
        if let Some(flag) = flag {
            for &i in &agent.state_indices {
                if i != flag && i < rules.len() {
                    rules[i].present_flag = Some(flag);
                }
            }
        }
    }
    rules
}

/// Names of the state components, for tables (`x`, `y`; highway `leader.rel_s`, ...).
pub fn component_names(model: &LoadedModel) -> Vec<String> {
    let s = model.card.config.state_dim;
    match model.card.system.kind.as_str() {
        "lotka-volterra" if s == 2 => vec!["x (prey)".into(), "y (predator)".into()],
        "highway" if s == HIGHWAY_STATE_DIM => {
            let slots = ["leader", "left_alongside", "left_ahead", "right_alongside", "right_ahead"];
            let mut names = vec![String::new(); s];
            for (i, slot) in slots.iter().enumerate() {
                names[STATE_REL_S[i]] = format!("{slot}.rel_s");
                names[STATE_REL_D[i]] = format!("{slot}.rel_d");
                names[STATE_SURROUNDING_VELOCITY[i]] = format!("{slot}.velocity");
                names[STATE_PRESENT[i]] = format!("{slot}.present");
            }
            names[STATE_CENTRE_VELOCITY] = "centre.velocity".into();
            names[STATE_CENTRE_LATERAL_OFFSET] = "centre.lateral_offset".into();
            names
        }
        _ => {
            let mut names: Vec<String> = (0..s).map(|i| format!("s{i}")).collect();
            for agent in model.system.agents() {
                for (&i, c) in agent.state_indices.iter().zip(&agent.components) {
                    if let Some(n) = names.get_mut(i) {
                        *n = format!("{}.{c}", agent.id);
                    }
                }
            }
            names
        }
    }
}

/// Settings of tracked Lotka-Volterra scenes: each scene is a drawn system whose
/// true path (from the drawn state's backward-integrated history onwards) is
/// measured with Gaussian noise; the filter starts from the first `history_len`
/// measurements, tracks `track_steps` more, then samples futures from its posterior.
///
/// The filter is the one `gantrack-serve` builds for a scene that gives only its
/// `measurement_std`: the card's tracking defaults through [`TrackingSetup`]
/// ([`scene_setup`]: particles, process noise, roughening, the gate per agent and
/// jointly, re-acquisition), the service's default 4 mixture components, the
/// first window moved into the system's value domains, initial spread = the
/// measurement noise. Nothing of the filter is passed by hand.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackedSettings {
    /// Measurement noise standard deviation (every component).
    pub measurement_std: f64,
    /// Filter steps with a measurement before the prediction.
    pub track_steps: usize,
}

/// The filter setup of a default scene of `model` (see [`TrackedSettings`]).
pub fn scene_setup(model: &LoadedModel) -> TrackingSetup {
    TrackingSetup::for_card(model.card.tracking.as_ref(), model.card.config.state_dim, DEFAULT_PARTICLES)
}

/// One line on a setup, for reports and provenance.
pub fn describe_setup(model: &LoadedModel) -> String {
    let setup = scene_setup(model);
    let origin = if model.card.tracking.is_some() {
        "the card's tracking defaults"
    } else {
        "no tracking defaults in the card: the service's fallback"
    };
    format!(
        "{origin}: {} particles, process noise {:?}, roughening {}, gate level {}, re-acquire after {}",
        setup.particles, setup.noise, setup.roughening, setup.gate_level, setup.reacquire_after
    )
}

/// Where held-out examples come from.
#[derive(Debug, Clone)]
pub enum HeldOut {
    /// Lotka-Volterra systems drawn from `seed` (exact histories).
    LvSystems {
        /// Systems.
        systems: usize,
        /// Seed of the draws.
        seed: u64,
    },
    /// Tracked Lotka-Volterra scenes from `seed`; predictions from the posterior.
    LvTracked {
        /// Scenes.
        scenes: usize,
        /// Seed of the draws and the filters.
        seed: u64,
        /// The scenes' settings.
        settings: TrackedSettings,
    },
    /// Highway cases (exact histories, true futures).
    HighwayCases(Vec<SceneCase>),
    /// State-level examples of any system: exact histories and true futures
    /// in its state layout (pedestrian windows, see `eval::eth_ucy`).
    States(Vec<StateExample>),
}

/// One state-level held-out example: the history the model is given, the
/// true future after it and which state components are scored.
#[derive(Debug, Clone, PartialEq)]
pub struct StateExample {
    /// `history_len x S` states, oldest first.
    pub history: Vec<f32>,
    /// `steps x S` true states after the history.
    pub future: Vec<f32>,
    /// Per state component: whether its truth counts (`S` values).
    pub scored: Vec<bool>,
}

impl HeldOut {
    /// Which calibration these predictions take.
    pub fn source(&self) -> PredictionSource {
        match self {
            Self::LvTracked { .. } => PredictionSource::Posterior,
            Self::LvSystems { .. } | Self::HighwayCases(_) | Self::States(_) => PredictionSource::History,
        }
    }

    /// Histories (examples) in the set.
    pub fn len(&self) -> usize {
        match self {
            Self::LvSystems { systems, .. } => *systems,
            Self::LvTracked { scenes, .. } => *scenes,
            Self::HighwayCases(cases) => cases.len(),
            Self::States(examples) => examples.len(),
        }
    }

    /// True for a set without examples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The seed the data is drawn from, if it is drawn.
    pub fn seed(&self) -> Option<u64> {
        match self {
            Self::LvSystems { seed, .. } | Self::LvTracked { seed, .. } => Some(*seed),
            Self::HighwayCases(_) | Self::States(_) => None,
        }
    }
}

/// A named held-out set.
#[derive(Debug, Clone)]
pub struct HeldOutSet {
    /// Short name for tables ("test systems", "real test windows").
    pub name: String,
    /// One line on where it comes from.
    pub description: String,
    /// The examples.
    pub data: HeldOut,
}

/// How examples are sampled.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplingSettings {
    /// Sampled futures per example (the service's default is 100).
    pub samples: usize,
    /// Steps ahead.
    pub horizon: usize,
    /// Seed of the samples.
    pub seed: u64,
}

fn lv_settings(model: &LoadedModel) -> Result<LvSettings, CalibrationEvalError> {
    if model.card.system.kind != "lotka-volterra" {
        return Err(CalibrationEvalError::Invalid(format!(
            "model '{}' is a {} model, not a Lotka-Volterra one",
            model.card.name, model.card.system.kind
        )));
    }
    serde_json::from_value(model.card.system.settings.clone())
        .map_err(|e| CalibrationEvalError::Invalid(format!("the card's Lotka-Volterra settings: {e}")))
}

/// One example handed to a visitor: `samples [k, horizon, S]`, the truth
/// `[horizon, S]` and which components are scored.
struct Example<'a> {
    samples: &'a mut [f32],
    truth: &'a [f32],
    scored: &'a [bool],
}

/// Rolls out `k` futures of `horizon` steps from each of `rows` history windows (each window
/// repeated `k` times, in order), seeded by `seed`, and checks that every value is finite.
fn rollout_repeated<'a>(
    model: &LoadedModel,
    windows: impl Iterator<Item = &'a [f32]>,
    rows: usize,
    k: usize,
    horizon: usize,
    seed: u64,
) -> Result<Vec<f32>, CalibrationEvalError> {
    let mut histories = Vec::new();
    for window in windows {
        for _ in 0..k {
            histories.extend_from_slice(window);
        }
    }
    let mut rng = StdRng::seed_from_u64(seed);
    let out = model.predictor.rollout(model.system.as_ref(), &histories, rows * k, horizon, &mut rng)?;
    check_finite_rows(&out, model)?;
    Ok(out)
}

fn check_finite_rows(samples: &[f32], model: &LoadedModel) -> Result<(), CalibrationEvalError> {
    match samples.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(CalibrationEvalError::Invalid(format!(
            "model '{}' rolled out a non-finite state (value {i})",
            model.card.name
        ))),
        None => Ok(()),
    }
}

/// Rolls out `k` futures of every example of `set` and hands each to `visit`.
fn for_each_example(
    model: &LoadedModel,
    set: &HeldOut,
    sampling: &SamplingSettings,
    progress: &mut dyn FnMut(usize, usize),
    visit: &mut dyn FnMut(Example<'_>) -> Result<(), CalibrationEvalError>,
) -> Result<(), CalibrationEvalError> {
    let (k, horizon) = (sampling.samples, sampling.horizon);
    let s = model.card.config.state_dim;
    let h = model.predictor.history_len();
    if k == 0 || horizon == 0 {
        return Err(CalibrationEvalError::Invalid("samples and horizon must be positive".into()));
    }
    let total = set.len();
    match set {
        HeldOut::LvSystems { systems, seed } => {
            let lv = lv_settings(model)?;
            if lv.history_len != h {
                return Err(CalibrationEvalError::Invalid("the card's history_len differs from the model's".into()));
            }
            let mut rng = StdRng::seed_from_u64(mix_seed(*seed, 1));
            let scored = vec![true; s];
            let mut done = 0;
            for (chunk_index, start) in (0..*systems).step_by(EXAMPLES_PER_CHUNK).enumerate() {
                let n = EXAMPLES_PER_CHUNK.min(systems - start);
                let trajectories: Vec<LvTrajectory> =
                    (0..n).map(|_| LvTrajectory::sample(&lv, horizon, &mut rng)).collect();
                let histories: Vec<f32> =
                    trajectories.iter().flat_map(|t| t.history_f32().repeat(k)).collect::<Vec<f32>>();
                let mut roll_rng = StdRng::seed_from_u64(mix_seed(sampling.seed, chunk_index as u64));
                let mut out =
                    model.predictor.rollout(model.system.as_ref(), &histories, n * k, horizon, &mut roll_rng)?;
                check_finite_rows(&out, model)?;
                for (i, traj) in trajectories.iter().enumerate() {
                    let truth: Vec<f32> = traj.future.iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
                    let samples = &mut out[i * k * horizon * s..(i + 1) * k * horizon * s];
                    visit(Example { samples, truth: &truth, scored: &scored })?;
                }
                done += n;
                progress(done, total);
            }
        }
        HeldOut::LvTracked { scenes, seed, settings } => {
            let lv = lv_settings(model)?;
            let proposal = GeneratorProposal::new(
                Arc::new(model.predictor.clone()),
                Arc::from(
                    gantrack_core::systems::build_system(&model.card.system)
                        .map_err(|e| CalibrationEvalError::Invalid(e.to_string()))?,
                ),
            )?;
            let setup = scene_setup(model);
            let proposal = Arc::new(proposal.with_process_noise(setup.process_noise())?);
            // As the service: the gate tests each agent's components, then the accepted agents jointly.
            let groups: Vec<Vec<usize>> = model.system.agents().into_iter().map(|a| a.state_indices).collect();
            let domains = model.system.state_domains();
            let measurement =
                Arc::new(GaussianMeasurement::diagonal(s, (0..s).collect(), &vec![settings.measurement_std; s])?);
            let scored = vec![true; s];
            let noise_dist = Normal::new(0.0, settings.measurement_std)
                .map_err(|e| CalibrationEvalError::Invalid(format!("measurement_std: {e}")))?;
            for scene in 0..*scenes {
                let mut rng = StdRng::seed_from_u64(mix_seed(*seed, scene as u64 + 1));
                // The true path: history_len + track_steps measured states, then the future.
                let steps = settings.track_steps;
                let traj = LvTrajectory::sample(&lv, steps + horizon, &mut rng);
                let path: Vec<[f64; 2]> = traj.history.iter().chain(&traj.future).copied().collect();
                let measure = |p: [f64; 2], rng: &mut StdRng| -> Vec<f64> {
                    p.iter().map(|v| v + noise_dist.sample(rng)).collect()
                };
                // The first window enters at the nearest possible state, as in the service.
                let window: Vec<f32> = path[..h]
                    .iter()
                    .flat_map(|p| measure(*p, &mut rng))
                    .enumerate()
                    .map(|(i, v)| domains.get(i % s).map_or(v, |d| d.nearest(v)) as f32)
                    .collect();
                let spread = vec![settings.measurement_std as f32; s];
                let options = setup.filter_options(
                    mix_seed(*seed, 1_000_000 + scene as u64),
                    ClusteringOptions { max_components: SERVICE_COMPONENTS, ..ClusteringOptions::default() },
                    groups.clone(),
                )?;
                let mut filter = MixtureFilter::new(
                    proposal.clone(),
                    measurement.clone(),
                    &InitialBelief::history(window, spread),
                    options,
                )?;
                for p in &path[h..h + steps] {
                    let z = Measurement::new((0..s).collect(), measure(*p, &mut rng));
                    filter.step(Some(&z), None)?;
                }
                let mut roll_rng = StdRng::seed_from_u64(mix_seed(sampling.seed, scene as u64));
                let mut futures = filter.sample_futures(k, horizon, &mut roll_rng)?.states;
                check_finite_rows(&futures, model)?;
                let truth: Vec<f32> =
                    path[h + steps..h + steps + horizon].iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
                visit(Example { samples: &mut futures, truth: &truth, scored: &scored })?;
                progress(scene + 1, total);
            }
        }
        HeldOut::HighwayCases(cases) => {
            if s != HIGHWAY_STATE_DIM || !(1..=HISTORY_STEPS).contains(&h) {
                return Err(CalibrationEvalError::Invalid(format!(
                    "model '{}' is not a six-car scene model with a window of at most {HISTORY_STEPS}",
                    model.card.name
                )));
            }
            if horizon > FUTURE_STEPS {
                return Err(CalibrationEvalError::Invalid(format!(
                    "highway cases have {FUTURE_STEPS} future steps, not {horizon}"
                )));
            }
            let mut done = 0;
            for (chunk_index, chunk) in cases.chunks(EXAMPLES_PER_CHUNK).enumerate() {
                if let Some(case) = chunk.iter().find(|c| c.states.len() != (HISTORY_STEPS + FUTURE_STEPS) * s) {
                    return Err(CalibrationEvalError::Invalid(format!("case has {} state values", case.states.len())));
                }
                let windows = chunk.iter().map(|c| &c.states[(CURRENT_STEP + 1 - h) * s..(CURRENT_STEP + 1) * s]);
                let mut out = rollout_repeated(
                    model,
                    windows,
                    chunk.len(),
                    k,
                    horizon,
                    mix_seed(sampling.seed, chunk_index as u64),
                )?;
                for (i, case) in chunk.iter().enumerate() {
                    let current = case.state(CURRENT_STEP);
                    let mut scored = vec![true; s];
                    for slot in 0..NUM_SURROUNDING {
                        let present = current[STATE_PRESENT[slot]] > 0.5;
                        for c in [STATE_REL_S[slot], STATE_REL_D[slot], STATE_SURROUNDING_VELOCITY[slot]] {
                            scored[c] = present;
                        }
                        scored[STATE_PRESENT[slot]] = false;
                    }
                    let truth = &case.states[HISTORY_STEPS * s..(HISTORY_STEPS + horizon) * s];
                    let samples = &mut out[i * k * horizon * s..(i + 1) * k * horizon * s];
                    visit(Example { samples, truth, scored: &scored })?;
                }
                done += chunk.len();
                progress(done, total);
            }
        }
        HeldOut::States(examples) => {
            let mut done = 0;
            for (chunk_index, chunk) in examples.chunks(EXAMPLES_PER_CHUNK).enumerate() {
                for e in chunk {
                    if e.history.len() != h * s || e.future.len() < horizon * s || e.scored.len() != s {
                        return Err(CalibrationEvalError::Invalid(format!(
                            "a state example has {} history values, {} future values and {} scored flags; \
                             the model needs {} and at least {} and {s}",
                            e.history.len(),
                            e.future.len(),
                            e.scored.len(),
                            h * s,
                            horizon * s
                        )));
                    }
                }
                let windows = chunk.iter().map(|e| e.history.as_slice());
                let mut out = rollout_repeated(
                    model,
                    windows,
                    chunk.len(),
                    k,
                    horizon,
                    mix_seed(sampling.seed, chunk_index as u64),
                )?;
                for (i, e) in chunk.iter().enumerate() {
                    let samples = &mut out[i * k * horizon * s..(i + 1) * k * horizon * s];
                    visit(Example { samples, truth: &e.future[..horizon * s], scored: &e.scored })?;
                }
                done += chunk.len();
                progress(done, total);
            }
        }
    }
    Ok(())
}

/// Counts of covered truths per band level, step and component.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Coverage {
    /// Central band levels.
    pub levels: Vec<f64>,
    /// Steps.
    pub horizon: usize,
    /// Component names.
    pub components: Vec<String>,
    /// `covered[(l * horizon + t) * S + c]`.
    covered: Vec<u64>,
    /// `total[t * S + c]`: scored truths.
    total: Vec<u64>,
}

impl Coverage {
    /// Empty counts.
    pub fn new(levels: &[f64], horizon: usize, components: Vec<String>) -> Self {
        let s = components.len();
        Self {
            levels: levels.to_vec(),
            horizon,
            components,
            covered: vec![0; levels.len() * horizon * s],
            total: vec![0; horizon * s],
        }
    }

    /// Adds one example (`rules` give the presence gating, as in the calibration).
    fn observe(
        &mut self,
        samples: &[f32],
        k: usize,
        truth: &[f32],
        scored: &[bool],
        rules: &[ComponentRule],
    ) -> Result<(), CalibrationEvalError> {
        let s = self.components.len();
        let horizon = self.horizon;
        if samples.len() != k * horizon * s || truth.len() != horizon * s || scored.len() != s || rules.len() != s {
            return Err(CalibrationEvalError::Invalid("coverage: shapes do not match".into()));
        }
        let probabilities: Vec<f64> =
            self.levels.iter().flat_map(|&l| <[f64; 2]>::from(band_probabilities(l))).collect();
        let mut column = Vec::with_capacity(k);
        for t in 0..horizon {
            for c in 0..s {
                if !scored[c] || rules[c].space == ScaleSpace::Unscaled {
                    continue;
                }
                column.clear();
                for j in 0..k {
                    let at = (j * horizon + t) * s;
                    if rules[c].present_flag.is_none_or(|f| samples[at + f] > 0.5) {
                        column.push(f64::from(samples[at + c]));
                    }
                }
                if column.is_empty() {
                    continue;
                }
                let weights = vec![1.0; column.len()];
                let q = weighted_quantiles(&column, &weights, &probabilities)
                    .map_err(|e| CalibrationEvalError::Invalid(format!("coverage: {e}")))?;
                let y = f64::from(truth[t * s + c]);
                self.total[t * s + c] += 1;
                for l in 0..self.levels.len() {
                    if q[2 * l] <= y && y <= q[2 * l + 1] {
                        self.covered[(l * horizon + t) * s + c] += 1;
                    }
                }
            }
        }
        Ok(())
    }

    fn level_index(&self, level: f64) -> Option<usize> {
        self.levels.iter().position(|l| (l - level).abs() < 1e-12)
    }

    /// Coverage of the `level` band at 0-based step `t`, pooled over the components
    /// (`None` without scored truths or for an unmeasured level).
    pub fn at_step(&self, level: f64, t: usize) -> Option<f64> {
        let l = self.level_index(level)?;
        let s = self.components.len();
        let covered: u64 = self.covered[(l * self.horizon + t) * s..(l * self.horizon + t + 1) * s].iter().sum();
        let total: u64 = self.total[t * s..(t + 1) * s].iter().sum();
        (total > 0).then(|| covered as f64 / total as f64)
    }

    /// Coverage of component `c` at step `t`.
    pub fn at_step_component(&self, level: f64, t: usize, c: usize) -> Option<f64> {
        let l = self.level_index(level)?;
        let s = self.components.len();
        let total = self.total[t * s + c];
        (total > 0).then(|| self.covered[(l * self.horizon + t) * s + c] as f64 / total as f64)
    }

    /// Coverage pooled over every step and component.
    pub fn overall(&self, level: f64) -> Option<f64> {
        let l = self.level_index(level)?;
        let n = self.horizon * self.components.len();
        let covered: u64 = self.covered[l * n..(l + 1) * n].iter().sum();
        let total: u64 = self.total.iter().sum();
        (total > 0).then(|| covered as f64 / total as f64)
    }

    /// Coverage of component `c` pooled over the steps.
    pub fn component_overall(&self, level: f64, c: usize) -> Option<f64> {
        let l = self.level_index(level)?;
        let s = self.components.len();
        let covered: u64 = (0..self.horizon).map(|t| self.covered[(l * self.horizon + t) * s + c]).sum();
        let total: u64 = (0..self.horizon).map(|t| self.total[t * s + c]).sum();
        (total > 0).then(|| covered as f64 / total as f64)
    }

    /// Scored truths of component `c` at step `t`.
    pub fn count(&self, t: usize, c: usize) -> u64 {
        self.total[t * self.components.len() + c]
    }

    /// The step (0-based) whose pooled coverage is farthest from `level`, with that coverage.
    pub fn worst_step(&self, level: f64) -> Option<(usize, f64)> {
        (0..self.horizon)
            .filter_map(|t| self.at_step(level, t).map(|v| (t, v)))
            .max_by(|a, b| (a.1 - level).abs().total_cmp(&(b.1 - level).abs()))
    }

    /// Lowest and highest pooled coverage over the steps.
    pub fn step_range(&self, level: f64) -> Option<(f64, f64)> {
        let values: Vec<f64> = (0..self.horizon).filter_map(|t| self.at_step(level, t)).collect();
        let lo = values.iter().copied().reduce(f64::min)?;
        let hi = values.iter().copied().reduce(f64::max)?;
        Some((lo, hi))
    }

    /// Components that were scored at all.
    pub fn scored_components(&self) -> Vec<usize> {
        let s = self.components.len();
        (0..s).filter(|&c| (0..self.horizon).any(|t| self.total[t * s + c] > 0)).collect()
    }
}

/// Fits the split-conformal calibration of `model` on `set` (validation data).
pub fn fit_calibration(
    model: &LoadedModel,
    set: &HeldOutSet,
    sampling: &SamplingSettings,
    level: f64,
    command: &str,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<SpreadCalibration, CalibrationEvalError> {
    let rules = component_rules(model);
    let mut scores = ConformalScores::new(level, rules, sampling.horizon)?;
    let k = sampling.samples;
    for_each_example(model, &set.data, sampling, progress, &mut |ex| {
        scores.observe(ex.samples, k, ex.truth, ex.scored)?;
        Ok(())
    })?;
    let provenance = CalibrationProvenance {
        data: format!("{}: {}", set.name, set.description),
        data_seed: set.data.seed(),
        sampling_seed: sampling.seed,
        examples: set.data.len(),
        samples_per_example: k,
        command: command.to_string(),
        crate_version: env!("CARGO_PKG_VERSION").to_string(),
    };
    Ok(scores.fit(provenance)?)
}

/// Coverage on one held-out set, before and (with a calibration) after calibration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Evaluation {
    /// The set's name.
    pub set: String,
    /// Where it comes from.
    pub description: String,
    /// One-off predictions or predictions from a tracking posterior.
    pub tracked: bool,
    /// Examples.
    pub examples: usize,
    /// Samples per example and steps.
    pub sampling: SamplingSettings,
    /// Raw model samples.
    pub before: Coverage,
    /// After the card's calibration (absent when the card has none).
    pub after: Option<Coverage>,
}

/// Measures coverage of `model` on `set`, raw and with `calibration` applied to
/// the same samples.
pub fn evaluate(
    model: &LoadedModel,
    set: &HeldOutSet,
    calibration: Option<&SpreadCalibration>,
    sampling: &SamplingSettings,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Evaluation, CalibrationEvalError> {
    let rules = component_rules(model);
    let names = component_names(model);
    let (k, horizon, s) = (sampling.samples, sampling.horizon, model.card.config.state_dim);
    let mut before = Coverage::new(&RELIABILITY_LEVELS, horizon, names.clone());
    let mut after = calibration.map(|_| Coverage::new(&RELIABILITY_LEVELS, horizon, names));
    for_each_example(model, &set.data, sampling, progress, &mut |ex| {
        before.observe(ex.samples, k, ex.truth, ex.scored, &rules)?;
        if let (Some(cal), Some(after)) = (calibration, after.as_mut()) {
            cal.apply(ex.samples, k, horizon, s)?;
            after.observe(ex.samples, k, ex.truth, ex.scored, &rules)?;
        }
        Ok(())
    })?;
    Ok(Evaluation {
        set: set.name.clone(),
        description: set.description.clone(),
        tracked: set.data.source() == PredictionSource::Posterior,
        examples: set.data.len(),
        sampling: *sampling,
        before,
        after,
    })
}

/// The default held-out sets of a Lotka-Volterra model for one-off prediction.
pub fn lv_sets(validation_systems: usize, test_systems: usize) -> (HeldOutSet, HeldOutSet) {
    let set = |name: &str, systems: usize, seed: u64| HeldOutSet {
        name: name.to_string(),
        description: format!(
            "{systems} Lotka-Volterra systems drawn from seed {seed} as in Algorithm 1 (exact histories, the true continuation)"
        ),
        data: HeldOut::LvSystems { systems, seed },
    };
    (set("validation systems", validation_systems, LV_VALIDATION_SEED), set("test systems", test_systems, LV_TEST_SEED))
}

/// Tracked Lotka-Volterra sets (validation, test) with the given settings;
/// `setup` describes the filter (see [`describe_setup`]).
pub fn lv_tracked_sets(
    validation: usize,
    test: usize,
    settings: TrackedSettings,
    setup: &str,
) -> (HeldOutSet, HeldOutSet) {
    let set = |name: &str, scenes: usize, seed: u64| HeldOutSet {
        name: name.to_string(),
        description: format!(
            "{scenes} Lotka-Volterra scenes from seed {seed}, measured with noise {} and tracked {} steps by the filter of a default scene ({setup}), then predicted from the posterior",
            settings.measurement_std, settings.track_steps
        ),
        data: HeldOut::LvTracked { scenes, seed, settings },
    };
    (
        set("tracked validation scenes", validation, LV_TRACKED_VALIDATION_SEED),
        set("tracked test scenes", test, LV_TRACKED_TEST_SEED),
    )
}

/// The highway model's held-out sets: the real validation and test windows of
/// `real` and the simulated validation and test runs of `simulated`.
pub struct HighwaySets {
    /// Real validation windows.
    pub real_validation: HeldOutSet,
    /// Real test windows.
    pub real_test: HeldOutSet,
    /// Simulated validation runs.
    pub simulated_validation: HeldOutSet,
    /// Simulated test runs.
    pub simulated_test: HeldOutSet,
}

/// Builds [`HighwaySets`] (loads and smooths the real windows, simulates the runs).
pub fn highway_sets(
    real: &RealDataConfig,
    simulated: &SimulatedDataConfig,
) -> Result<HighwaySets, CalibrationEvalError> {
    let real_data = gantrack_highway::dataset::build_real_data(real)?;
    let sim = gantrack_highway::dataset::build_simulated_data(simulated)?;
    let set = |name: &str, cases: &[SceneCase], windows: &[String], what: &str| HeldOutSet {
        name: name.to_string(),
        description: format!(
            "{} cases ({} lane changes) of the {} {what} ({})",
            cases.len(),
            cases.iter().filter(|c| c.label != Manoeuvre::LaneKeeping).count(),
            windows.len(),
            windows.join(", ")
        ),
        data: HeldOut::HighwayCases(cases.to_vec()),
    };
    let real_seeds = format!("real NGSIM US-101 windows, {}", real.split.label());
    let sim_what = "simulated runs";
    Ok(HighwaySets {
        real_validation: set(
            "real validation windows",
            &real_data.cases.validation,
            &real_data.cases.validation_recordings,
            &format!("validation {real_seeds}"),
        ),
        real_test: set(
            "real test windows",
            &real_data.cases.test,
            &real_data.cases.test_recordings,
            &format!("test {real_seeds}"),
        ),
        simulated_validation: set(
            "simulated validation runs",
            &sim.cases.validation,
            &sim.cases.validation_recordings,
            &format!("validation {sim_what}"),
        ),
        simulated_test: set(
            "simulated test runs",
            &sim.cases.test,
            &sim.cases.test_recordings,
            &format!("test {sim_what}"),
        ),
    })
}

/// One model's part of the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelReport {
    /// Model id (directory name).
    pub name: String,
    /// Model directory.
    pub dir: PathBuf,
    /// The card's calibration of one-off predictions, if any.
    pub predict: Option<SpreadCalibration>,
    /// The card's calibration of tracked predictions, if any.
    pub tracked: Option<SpreadCalibration>,
    /// Evaluations on the test sets (the validation coverage is in the calibrations).
    pub evaluations: Vec<Evaluation>,
}

/// The whole report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CalibrationReport {
    /// The command that produced it.
    pub command: String,
    /// Seconds it took.
    pub elapsed_s: f64,
    /// Per model.
    pub models: Vec<ModelReport>,
    /// Models whose evaluations were taken from an earlier run's results
    /// ([`reusable_report`]) instead of measured again by this one.
    #[serde(default)]
    pub reused: Vec<String>,
}

fn pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:.1}", 100.0 * v)).unwrap_or_else(|| "-".into())
}

fn in_goal(v: f64) -> bool {
    (GOAL_RANGE.0..=GOAL_RANGE.1).contains(&v)
}

/// Steps shown in the per-step tables: 1, 2, 5, then every 5th (and the last).
fn table_steps(horizon: usize) -> Vec<usize> {
    let mut steps: Vec<usize> = [1, 2].into_iter().filter(|&t| t <= horizon).collect();
    steps.extend((5..=horizon).step_by(5));
    if !steps.contains(&horizon) {
        steps.push(horizon);
    }
    steps
}

fn summary_line(coverage: &Coverage) -> String {
    let mut cells = Vec::new();
    for level in LEVELS {
        cells.push(pct(coverage.overall(level)));
    }
    let (lo, hi) = coverage.step_range(0.9).unwrap_or((f64::NAN, f64::NAN));
    let verdict = if in_goal(lo) && in_goal(hi) { "yes" } else { "**no**" };
    let worst = coverage
        .worst_step(0.9)
        .map(|(t, v)| format!("{:.1} (step {})", 100.0 * v, t + 1))
        .unwrap_or_else(|| "-".into());
    format!("{} | {:.1}-{:.1} | {worst} | {verdict}", cells.join(" | "), 100.0 * lo, 100.0 * hi)
}

/// Renders the report as markdown (figures are referenced from `figures_dir_name`).
pub fn render_markdown(report: &CalibrationReport, figures_dir_name: &str) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# Calibration of the predictive bands\n");
    let _ = writeln!(
        md,
        "Generated by `{}` ({:.0} s). Do not edit by hand; rerun the command.\n",
        report.command, report.elapsed_s
    );
    if !report.reused.is_empty() {
        let _ = writeln!(
            md,
            "Taken unchanged from the previous run's `results.json` (`--reuse`: same model directory, same card \
             calibrations, same test sets, sample counts and seeds, so the measurement would repeat exactly): {}. \
             The command without `--reuse` measures every model again.\n",
            report.reused.join(", ")
        );
    }
    let _ = writeln!(
        md,
        "Coverage of a central band: the share of held-out truths inside the band between the \
         (1-p)/2 and (1+p)/2 quantiles of the model's sampled futures (type 1 quantiles of the samples, \
         as the service's `summary` returns them), per step ahead, pooled over the scored state components \
         (highway: absent neighbours and presence flags are not scored). \"Raw\" is the generator's own samples, \
         \"calibrated\" the same samples after the card's calibration, which the service applies to `samples`, \
         `summary` and `representatives` by default. The calibration is a split-conformal factor per step and \
         component on each sample's deviation from the per-step median (Lotka-Volterra in log space, so populations \
         stay positive), fitted for the 90 % band on the validation set named in each section and never on a test set \
         (`gantrack_core::model::calibration`). The 50 %, 80 % and 95 % bands are scaled by the same factors and are not fitted. \
         Goal (issue 15): the 90 % band covers 85-95 % of held-out truths at every step.\n"
    );
    // Overview.
    let _ = writeln!(md, "## Overview: 90 % band on the test sets\n");
    let _ = writeln!(
        md,
        "| model | set | examples | raw 50 / 80 / 90 / 95 % | calibrated 50 / 80 / 90 / 95 % | calibrated 90 % per step (min-max) | within 85-95 % at every step |"
    );
    let _ = writeln!(md, "|---|---|---:|---|---|---|---|");
    for m in &report.models {
        for e in &m.evaluations {
            let raw: Vec<String> = LEVELS.iter().map(|&l| pct(e.before.overall(l))).collect();
            let (cal, range, ok) = match &e.after {
                Some(a) => {
                    let (lo, hi) = a.step_range(0.9).unwrap_or((f64::NAN, f64::NAN));
                    (
                        LEVELS.iter().map(|&l| pct(a.overall(l))).collect::<Vec<_>>().join(" / "),
                        format!("{:.1}-{:.1}", 100.0 * lo, 100.0 * hi),
                        if in_goal(lo) && in_goal(hi) { "yes".to_string() } else { "**no**".to_string() },
                    )
                }
                None => ("(no calibration)".into(), "-".into(), "-".into()),
            };
            let _ = writeln!(
                md,
                "| {} | {}{} | {} | {} | {cal} | {range} | {ok} |",
                m.name,
                e.set,
                if e.tracked { " (tracked)" } else { "" },
                e.examples,
                raw.join(" / ")
            );
        }
    }
    let _ = writeln!(md);
    for m in &report.models {
        render_model(&mut md, m, figures_dir_name);
    }
    md
}

fn render_calibration(md: &mut String, label: &str, cal: &SpreadCalibration, names: &[String]) {
    let _ = writeln!(
        md,
        "**{label}** ({}, level {}, {} steps, later steps hold the last factor): fitted on {} \
         ({} examples x {} samples, sampling seed {}, at least {} scores per factor) by `{}`.\n",
        cal.method,
        cal.level,
        cal.horizon(),
        cal.provenance.data,
        cal.provenance.examples,
        cal.provenance.samples_per_example,
        cal.provenance.sampling_seed,
        cal.scores_per_factor,
        cal.provenance.command
    );
    let scaled: Vec<usize> =
        (0..cal.components.len()).filter(|&c| cal.components[c].space != ScaleSpace::Unscaled).collect();
    let steps = table_steps(cal.horizon());
    let _ = write!(md, "| factor | ");
    let _ = writeln!(md, "{} |", steps.iter().map(|t| format!("step {t}")).collect::<Vec<_>>().join(" | "));
    let _ = writeln!(md, "|---|{}", "---:|".repeat(steps.len()));
    for c in scaled {
        let name = names.get(c).cloned().unwrap_or_else(|| format!("s{c}"));
        let space = match cal.components[c].space {
            ScaleSpace::Log => " (log)",
            _ => "",
        };
        let cells: Vec<String> = steps.iter().map(|&t| format!("{:.2}", cal.factor(t - 1, c))).collect();
        let _ = writeln!(md, "| {name}{space} | {} |", cells.join(" | "));
    }
    let _ = writeln!(md);
}

fn render_model(md: &mut String, m: &ModelReport, figures: &str) {
    let _ = writeln!(md, "## {}\n", m.name);
    let _ = writeln!(md, "Model directory `{}`.\n", m.dir.display());
    let names = m.evaluations.first().map(|e| e.before.components.clone()).unwrap_or_default();
    match &m.predict {
        Some(cal) => render_calibration(md, "One-off predictions", cal, &names),
        None => {
            let _ = writeln!(md, "The card has no calibration: the service returns the raw samples.\n");
        }
    }
    if let Some(cal) = &m.tracked {
        render_calibration(md, "Predictions from a tracked scene", cal, &names);
    }
    let _ = writeln!(
        md,
        "| set | examples | version | 50 % | 80 % | 90 % | 95 % | 90 % per step (min-max) | worst step | within 85-95 % |"
    );
    let _ = writeln!(md, "|---|---:|---|---:|---:|---:|---:|---|---|---|");
    for (label, cal) in [("", &m.predict), (" (tracked)", &m.tracked)] {
        let Some(cal) = cal else { continue };
        let level = |l: f64| cal.validation.iter().find(|v| (v.level - l).abs() < 1e-12);
        let cells = |f: &dyn Fn(&LevelCoverage) -> f64| -> Vec<String> {
            LEVELS.iter().map(|&l| pct(level(l).map(f))).collect()
        };
        let set = format!("validation{label}: {}", cal.provenance.data.split(':').next().unwrap_or_default());
        let n = cal.provenance.examples;
        let raw = cells(&|v| v.raw);
        let calibrated = cells(&|v| v.calibrated);
        let range = level(0.9)
            .map(|v| format!("{:.1}-{:.1}", 100.0 * v.calibrated_step_min, 100.0 * v.calibrated_step_max))
            .unwrap_or_default();
        let _ = writeln!(md, "| {set} | {n} | raw | {} | - | - | - |", raw.join(" | "));
        let _ = writeln!(md, "| {set} | {n} | calibrated | {} | {range} | - | (fitted here) |", calibrated.join(" | "));
    }
    for e in &m.evaluations {
        let set = format!("{}{}", e.set, if e.tracked { " (tracked)" } else { "" });
        let _ = writeln!(md, "| {set} | {} | raw | {} |", e.examples, summary_line(&e.before));
        if let Some(a) = &e.after {
            let _ = writeln!(md, "| {set} | {} | calibrated | {} |", e.examples, summary_line(a));
        }
    }
    let _ = writeln!(md);
    for e in &m.evaluations {
        let steps = table_steps(e.sampling.horizon);
        let _ = writeln!(
            md,
            "Per step, {}{} (coverage %, raw → calibrated; 50 / 80 / 90 / 95 % bands):\n",
            e.set,
            if e.tracked { " (tracked)" } else { "" }
        );
        let _ = writeln!(md, "| step | 50 % | 80 % | 90 % | 95 % |");
        let _ = writeln!(md, "|---:|---|---|---|---|");
        for t in steps {
            let cells: Vec<String> = LEVELS
                .iter()
                .map(|&l| {
                    let raw = pct(e.before.at_step(l, t - 1));
                    match &e.after {
                        Some(a) => format!("{raw} → {}", pct(a.at_step(l, t - 1))),
                        None => raw,
                    }
                })
                .collect();
            let _ = writeln!(md, "| {t} | {} |", cells.join(" | "));
        }
        let _ = writeln!(md);
        let scored = e.before.scored_components();
        if scored.len() > 1 {
            let _ = writeln!(md, "Per component over all steps (90 % band, raw → calibrated; lowest step):\n");
            let _ = writeln!(md, "| component | truths per step | 90 % | lowest calibrated step |");
            let _ = writeln!(md, "|---|---:|---|---|");
            for c in scored {
                let raw = pct(e.before.component_overall(0.9, c));
                let (cal, low) = match &e.after {
                    Some(a) => {
                        let low = (0..e.sampling.horizon)
                            .filter_map(|t| a.at_step_component(0.9, t, c).map(|v| (t, v)))
                            .min_by(|x, y| x.1.total_cmp(&y.1))
                            .map(|(t, v)| format!("{:.1} (step {})", 100.0 * v, t + 1))
                            .unwrap_or_default();
                        (pct(a.component_overall(0.9, c)), low)
                    }
                    None => ("-".into(), "-".into()),
                };
                let _ =
                    writeln!(md, "| {} | {} | {raw} → {cal} | {low} |", e.before.components[c], e.before.count(0, c));
            }
            let _ = writeln!(md);
        }
        let slug = figure_slug(&m.name, &e.set, e.tracked);
        let _ = writeln!(
            md,
            "![Reliability, {} {}]({figures}/{slug}-reliability.svg)\n![Coverage per step, {} {}]({figures}/{slug}-per-step.svg)\n",
            m.name, e.set, m.name, e.set
        );
    }
}

fn figure_slug(model: &str, set: &str, tracked: bool) -> String {
    let mut slug: String = format!("{model}-{set}{}", if tracked { "-tracked" } else { "" })
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' })
        .collect();
    while slug.contains("--") {
        slug = slug.replace("--", "-");
    }
    slug
}

/// Writes the reliability diagram and the per-step figure of every test evaluation into `dir`.
pub fn write_figures(report: &CalibrationReport, dir: &Path) -> Result<(), CalibrationEvalError> {
    let grey = Rgb(127, 127, 127);
    let (raw_colour, cal_colour) = (plot::palette_color(3), plot::palette_color(0));
    for m in &report.models {
        for e in &m.evaluations {
            let slug = figure_slug(&m.name, &e.set, e.tracked);
            let reliability = |c: &Coverage| -> Vec<(f64, f64)> {
                RELIABILITY_LEVELS.iter().filter_map(|&l| c.overall(l).map(|v| (l, v))).collect()
            };
            let mut series = vec![
                Series::new("ideal", vec![(0.0, 0.0), (1.0, 1.0)]).with_color(grey),
                Series::new("raw", reliability(&e.before)).with_color(raw_colour),
            ];
            if let Some(a) = &e.after {
                series.push(Series::new("calibrated", reliability(a)).with_color(cal_colour));
            }
            let title = format!("{}: {}{}", m.name, e.set, if e.tracked { " (tracked)" } else { "" });
            let options = LinePlotOptions {
                markers: true,
                x_range: Some((0.0, 1.0)),
                y_range: Some((0.0, 1.0)),
                legend: plot::LegendPosition::UpperLeft,
                ..LinePlotOptions::default()
            };
            plot::line_plot(
                dir.join(format!("{slug}-reliability.svg")),
                &Figure::new(
                    format!("Reliability, {title}"),
                    "nominal level of the central band",
                    "share of truths inside (all steps)",
                )
                .with_size(700, 600),
                &series,
                &options,
            )?;
            let per_step = |c: &Coverage, level: f64| -> Vec<(f64, f64)> {
                (0..e.sampling.horizon).filter_map(|t| c.at_step(level, t).map(|v| ((t + 1) as f64, v))).collect()
            };
            let last = e.sampling.horizon as f64;
            let mut series = vec![
                Series::new("85-95 % goal", vec![(1.0, GOAL_RANGE.0), (last, GOAL_RANGE.0)]).with_color(grey),
                Series::new("", vec![(1.0, GOAL_RANGE.1), (last, GOAL_RANGE.1)]).with_color(grey),
                Series::new("90 % band, raw", per_step(&e.before, 0.9)).with_color(raw_colour),
                Series::new("50 % band, raw", per_step(&e.before, 0.5)).with_color(plot::palette_color(1)),
            ];
            if let Some(a) = &e.after {
                series.push(Series::new("90 % band, calibrated", per_step(a, 0.9)).with_color(cal_colour));
                series.push(Series::new("50 % band, calibrated", per_step(a, 0.5)).with_color(plot::palette_color(2)));
            }
            // Head room above 1 keeps the legend off the lines.
            let options = LinePlotOptions {
                y_range: Some((0.0, 1.35)),
                legend: plot::LegendPosition::UpperRight,
                ..LinePlotOptions::default()
            };
            plot::line_plot(
                dir.join(format!("{slug}-per-step.svg")),
                &Figure::new(format!("Coverage per step, {title}"), "steps ahead", "share of truths inside"),
                &series,
                &options,
            )?;
        }
    }
    Ok(())
}

/// Writes `report` as `out` (markdown), its figures into the sibling directory
/// named after `out`'s stem, and the typed result beside them as JSON.
pub fn write_report(report: &CalibrationReport, out: &Path) -> Result<(), CalibrationEvalError> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| CalibrationEvalError::Io { path, source }
    };
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "calibration".into());
    let dir = out.parent().unwrap_or(Path::new(".")).join(&stem);
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    write_figures(report, &dir)?;
    let json = serde_json::to_string_pretty(report)
        .map_err(|e| CalibrationEvalError::Invalid(format!("serialising the report: {e}")))?;
    let json_path = dir.join("results.json");
    std::fs::write(&json_path, format!("{json}\n")).map_err(io(&json_path))?;
    std::fs::write(out, render_markdown(report, &stem)).map_err(io(out))?;
    Ok(())
}

/// Which highway validation data the calibration is fitted on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum HighwayFitData {
    /// The real validation windows.
    #[default]
    Real,
    /// The simulated validation runs.
    Simulated,
}

/// Everything the fit and the report need besides the models.
#[derive(Debug, Clone)]
pub struct CalibrationInputs {
    /// Sampled futures per example.
    pub samples: usize,
    /// Band level the calibration is fitted for.
    pub level: f64,
    /// Lotka-Volterra steps ahead.
    pub lv_horizon: usize,
    /// Lotka-Volterra validation systems.
    pub lv_validation_systems: usize,
    /// Lotka-Volterra test systems.
    pub lv_test_systems: usize,
    /// Tracked Lotka-Volterra scenes (validation, test) and their settings per
    /// model id; models without an entry get no tracked part.
    pub tracked: Vec<(String, TrackedSettings)>,
    /// Tracked scenes for the fit.
    pub tracked_validation_scenes: usize,
    /// Tracked scenes for the report.
    pub tracked_test_scenes: usize,
    /// Highway: which validation data to fit on.
    pub highway_fit: HighwayFitData,
    /// Pedestrian models: the validation set the fit uses and the test set of
    /// the report (`eval::eth_ucy::calibration_sets`); `None` refuses them.
    pub pedestrian: Option<(HeldOutSet, HeldOutSet)>,
    /// Seed of the samples on validation data.
    pub fit_sampling_seed: u64,
    /// Seed of the samples on test data.
    pub test_sampling_seed: u64,
}

impl Default for CalibrationInputs {
    fn default() -> Self {
        Self {
            samples: 100,
            level: 0.9,
            lv_horizon: 50,
            lv_validation_systems: 1000,
            lv_test_systems: 1000,
            tracked: Vec::new(),
            tracked_validation_scenes: 300,
            tracked_test_scenes: 300,
            highway_fit: HighwayFitData::Real,
            pedestrian: None,
            fit_sampling_seed: 11,
            test_sampling_seed: 12,
        }
    }
}

/// The held-out sets of one model.
#[derive(Debug, Clone)]
pub struct ModelSets {
    /// Validation data of the one-off calibration.
    pub predict_fit: HeldOutSet,
    /// Test data of one-off predictions.
    pub predict_tests: Vec<HeldOutSet>,
    /// Validation data of the tracked calibration.
    pub tracked_fit: Option<HeldOutSet>,
    /// Test data of tracked predictions.
    pub tracked_tests: Vec<HeldOutSet>,
    /// Steps ahead.
    pub horizon: usize,
}

/// The sets of `model` (`id` its directory name); highway models need `highway`.
pub fn model_sets(
    id: &str,
    model: &LoadedModel,
    inputs: &CalibrationInputs,
    highway: Option<&HighwaySets>,
) -> Result<ModelSets, CalibrationEvalError> {
    match model.card.system.kind.as_str() {
        "lotka-volterra" => {
            let (fit, test) = lv_sets(inputs.lv_validation_systems, inputs.lv_test_systems);
            let (tracked_fit, tracked_tests) = match inputs.tracked.iter().find(|(m, _)| m == id) {
                Some((_, settings)) => {
                    let (f, t) = lv_tracked_sets(
                        inputs.tracked_validation_scenes,
                        inputs.tracked_test_scenes,
                        *settings,
                        &describe_setup(model),
                    );
                    (Some(f), vec![t])
                }
                None => (None, Vec::new()),
            };
            Ok(ModelSets {
                predict_fit: fit,
                predict_tests: vec![test],
                tracked_fit,
                tracked_tests,
                horizon: inputs.lv_horizon,
            })
        }
        "highway" => {
            let hw =
                highway.ok_or_else(|| CalibrationEvalError::Invalid("highway models need the highway data".into()))?;
            let fit = match inputs.highway_fit {
                HighwayFitData::Real => hw.real_validation.clone(),
                HighwayFitData::Simulated => hw.simulated_validation.clone(),
            };
            Ok(ModelSets {
                predict_fit: fit,
                predict_tests: vec![hw.real_test.clone(), hw.simulated_test.clone()],
                tracked_fit: None,
                tracked_tests: Vec::new(),
                horizon: FUTURE_STEPS,
            })
        }
        gantrack_core::systems::pedestrian::KIND => {
            let (fit, test) = inputs.pedestrian.clone().ok_or_else(|| {
                CalibrationEvalError::Invalid("pedestrian models need the ETH/UCY validation windows".into())
            })?;
            Ok(ModelSets {
                predict_fit: fit,
                predict_tests: vec![test],
                tracked_fit: None,
                tracked_tests: Vec::new(),
                horizon: gantrack_pedestrian::eth_ucy::PRED_STEPS,
            })
        }
        other => Err(CalibrationEvalError::Invalid(format!("no calibration data for '{other}' models"))),
    }
}

/// Fits the calibration of one model on its validation sets.
pub fn fit_model(
    model: &LoadedModel,
    sets: &ModelSets,
    inputs: &CalibrationInputs,
    command: &str,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<ModelCalibration, CalibrationEvalError> {
    let sampling = SamplingSettings { samples: inputs.samples, horizon: sets.horizon, seed: inputs.fit_sampling_seed };
    let name = sets.predict_fit.name.clone();
    let predict =
        fit_calibration(model, &sets.predict_fit, &sampling, inputs.level, command, &mut |d, t| progress(&name, d, t))?;
    let tracked = match &sets.tracked_fit {
        Some(set) => {
            let name = set.name.clone();
            Some(fit_calibration(model, set, &sampling, inputs.level, command, &mut |d, t| progress(&name, d, t))?)
        }
        None => None,
    };
    Ok(ModelCalibration { predict, tracked })
}

/// The evaluations `report_model` would measure, without measuring them:
/// `(set, description, tracked, examples, sampling)` in order.
fn planned_evaluations(
    sets: &ModelSets,
    inputs: &CalibrationInputs,
) -> Vec<(String, String, bool, usize, SamplingSettings)> {
    let sampling = SamplingSettings { samples: inputs.samples, horizon: sets.horizon, seed: inputs.test_sampling_seed };
    let plan = |set: &HeldOutSet, tracked: bool| {
        (set.name.clone(), set.description.clone(), tracked, set.data.len(), sampling)
    };
    sets.predict_tests.iter().map(|s| plan(s, false)).chain(sets.tracked_tests.iter().map(|s| plan(s, true))).collect()
}

/// A model's part of an earlier report (`stored`) that this run would measure
/// again unchanged: the same id and directory, the card's calibrations equal
/// to the stored ones, and the same test sets (names, descriptions, examples,
/// samples, steps and sampling seed; the evaluation is deterministic in
/// these). `None` when anything differs.
pub fn reusable_report(
    stored: &CalibrationReport,
    id: &str,
    dir: &Path,
    model: &LoadedModel,
    sets: &ModelSets,
    inputs: &CalibrationInputs,
) -> Option<ModelReport> {
    let old = stored.models.iter().find(|m| m.name == id && m.dir == dir)?;
    let calibration = model.card.calibration.as_ref();
    let predict = calibration.map(|c| c.for_source(PredictionSource::History).clone());
    let tracked = calibration.and_then(|c| c.tracked.clone());
    if old.predict != predict || old.tracked != tracked {
        return None;
    }
    let stored_plan: Vec<_> = old
        .evaluations
        .iter()
        .map(|e| (e.set.clone(), e.description.clone(), e.tracked, e.examples, e.sampling))
        .collect();
    (stored_plan == planned_evaluations(sets, inputs)).then(|| old.clone())
}

/// Evaluates one model's card calibration on its validation and test sets.
pub fn report_model(
    id: &str,
    dir: &Path,
    model: &LoadedModel,
    sets: &ModelSets,
    inputs: &CalibrationInputs,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<ModelReport, CalibrationEvalError> {
    let calibration = model.card.calibration.as_ref();
    let predict = calibration.map(|c| c.for_source(PredictionSource::History).clone());
    let tracked = calibration.and_then(|c| c.tracked.clone());
    let sampling = SamplingSettings { samples: inputs.samples, horizon: sets.horizon, seed: inputs.test_sampling_seed };
    let mut evaluations = Vec::new();
    let mut run = |set: &HeldOutSet, cal: Option<&SpreadCalibration>| {
        let name = set.name.clone();
        evaluate(model, set, cal, &sampling, &mut |d, t| progress(&name, d, t))
    };
    for set in &sets.predict_tests {
        evaluations.push(run(set, predict.as_ref())?);
    }
    // Tracked predictions take the tracked calibration, or the one-off one when the card has none.
    let tracked_cal = calibration.map(|c| c.for_source(PredictionSource::Posterior).clone());
    for set in &sets.tracked_tests {
        evaluations.push(run(set, tracked_cal.as_ref())?);
    }
    Ok(ModelReport { name: id.to_string(), dir: dir.to_path_buf(), predict, tracked, evaluations })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coverage_counts_pool_components_and_respect_presence() {
        // Two components; the second is gated by a flag that is off in every sample.
        let rules = vec![
            ComponentRule::new(ScaleSpace::Linear),
            ComponentRule { space: ScaleSpace::Linear, present_flag: Some(2) },
            ComponentRule::new(ScaleSpace::Unscaled),
        ];
        let mut cov = Coverage::new(&[0.5, 0.9], 1, vec!["a".into(), "b".into(), "flag".into()]);
        // 10 samples 0..9 of component a; truth 4.5 (inside both bands), then 9.5 (outside).
        let samples: Vec<f32> = (0..10).flat_map(|j| [j as f32, 0.0, 0.0]).collect();
        cov.observe(&samples, 10, &[4.5, 0.0, 0.0], &[true, true, false], &rules).unwrap();
        cov.observe(&samples, 10, &[9.5, 0.0, 0.0], &[true, true, false], &rules).unwrap();
        assert_eq!(cov.count(0, 0), 2);
        assert_eq!(cov.count(0, 1), 0, "an absent component was scored");
        assert_eq!(cov.at_step(0.9, 0), Some(0.5));
        assert_eq!(cov.at_step(0.5, 0), Some(0.5));
        assert_eq!(cov.scored_components(), vec![0]);
        assert_eq!(cov.worst_step(0.9), Some((0, 0.5)));
        assert!(cov.at_step(0.8, 0).is_none());
    }

    #[test]
    fn table_steps_and_slugs() {
        assert_eq!(table_steps(25), vec![1, 2, 5, 10, 15, 20, 25]);
        assert_eq!(table_steps(7), vec![1, 2, 5, 7]);
        assert_eq!(figure_slug("lotka-volterra", "test systems", true), "lotka-volterra-test-systems-tracked");
    }
}
