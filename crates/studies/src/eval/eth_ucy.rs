//! Scoring on the ETH/UCY benchmark: joint sampled futures of every test
//! window, the best-of-20 metrics under both published rules, the mean over
//! the samples, Trajectron++'s KDE NLL, the constant-velocity baselines, the
//! validation score that chooses training snapshots, and the export of every
//! test prediction.
//!
//! # Metrics (metres)
//! For a window with pedestrians `i = 1..N` and samples `k = 1..K`, let
//! `ADE_ik` be the mean L2 error over the 12 predicted positions and `FDE_ik`
//! the error at the last one. Sums run over windows, divisions are by the
//! number of pedestrian-windows:
//! - **joint** (Social GAN's `evaluate_helper`): `Σ_windows min_k Σ_i ADE_ik`,
//!   the minimum taken separately for ADE and FDE: the best joint sample;
//! - **per pedestrian** (Trajectron++): `Σ_windows Σ_i min_k ADE_ik`;
//! - **mean over samples**: `Σ_windows Σ_i mean_k ADE_ik`;
//! - **KDE NLL** (Trajectron++'s `compute_kde_nll`): per pedestrian and
//!   predicted step, `-log p(truth)` under scipy's `gaussian_kde` of the
//!   samples' positions (full covariance, Scott's factor `n^(-1/6)`), each log
//!   density clipped below at -20, averaged over steps and pedestrians.

use std::io::Write as _;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::calibration::{HeldOut, HeldOutSet, StateExample};
use gantrack_core::model::ModelCard;
use gantrack_core::systems::pedestrian::crowd::{CrowdError, joint_rollout};
use gantrack_core::systems::pedestrian::{PedestrianScene, PedestrianSceneSettings, STEP_PERIOD_S};
use gantrack_infer::rollout::{ActionSampler, RolloutError};
use gantrack_learn::train::trainer::mix_seed;
use gantrack_pedestrian::dataset::{StateWindow, observed_crowd, state_windows};
use gantrack_pedestrian::eth_ucy::{BEST_OF, OBS_STEPS, PRED_STEPS, Split, TrainingScenes, WINDOW_STEPS, Window};

/// Name of the validation score (`TrainSettings::select_by`).
pub const JOINT_SELECTION: &str = "eth-ucy-joint-best-of-20";
/// Seed of the selection score's samples.
pub const SELECTION_SEED: u64 = 1717;
/// Trajectron++'s lower bound on a log density.
pub const LOG_PDF_LOWER_BOUND: f64 = -20.0;
/// Seed of the study's and the export's samples.
pub const STUDY_SEED: u64 = 2019;

/// The card name of a pedestrian model trained for `scenes` (`pedestrian-eth`, ..., `pedestrian-all`).
pub fn card_name(scenes: TrainingScenes) -> String {
    format!("pedestrian-{}", scenes.name())
}

/// Refuses a model whose card does not name `split` as the scenes it was
/// trained for (a model that saw the test scene, or another split's).
pub fn check_card_split(card: &ModelCard, split: Split) -> Result<(), EthUcyEvalError> {
    check_card_scenes(card, TrainingScenes::Split(split))
}

/// Refuses a model whose card does not name `scenes` as what it was trained for.
pub fn check_card_scenes(card: &ModelCard, scenes: TrainingScenes) -> Result<(), EthUcyEvalError> {
    let split = scenes.name();
    let expected = card_name(scenes);
    if card.name == expected {
        Ok(())
    } else {
        Err(EthUcyEvalError::Invalid(format!(
            "the card is named '{}', not '{expected}': it was not trained for split {split}",
            card.name
        )))
    }
}

/// The pedestrian scene a model card was trained on.
pub fn scene_of(card: &ModelCard) -> Result<PedestrianScene, EthUcyEvalError> {
    let invalid = |m: String| EthUcyEvalError::Invalid(format!("model '{}': {m}", card.name));
    if card.system.kind != "pedestrian" {
        return Err(invalid(format!("trained on '{}', not on pedestrian scenes", card.system.kind)));
    }
    let settings: PedestrianSceneSettings =
        serde_json::from_value(card.system.settings.clone()).map_err(|e| invalid(e.to_string()))?;
    PedestrianScene::from_settings(&settings).map_err(invalid)
}

/// Errors of the evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EthUcyEvalError {
    /// Inputs that cannot be scored.
    #[error("{0}")]
    Invalid(String),
    /// A sampler failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// A joint rollout failed.
    #[error(transparent)]
    Crowd(#[from] CrowdError<RolloutError>),
    /// Writing the export failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

/// Sampled futures of one window's scored pedestrians.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowSamples {
    /// Samples `K`.
    pub samples: usize,
    /// Scored pedestrians `N`.
    pub peds: usize,
    /// `[K][N][PRED_STEPS]` world positions (m).
    pub positions: Vec<[f64; 2]>,
}

impl WindowSamples {
    /// Position of pedestrian `i` in sample `k` at predicted step `t`.
    pub fn at(&self, k: usize, i: usize, t: usize) -> [f64; 2] {
        self.positions[(k * self.peds + i) * PRED_STEPS + t]
    }
}

/// Something that predicts the scored pedestrians of a window.
pub trait WindowPredictor: Sync {
    /// `samples` joint samples of the window's scored pedestrians, from its
    /// observed steps only.
    fn predict(&self, window: &Window, samples: usize, rng: &mut StdRng) -> Result<WindowSamples, EthUcyEvalError>;
}

/// A scene model (the generator, or a baseline with the same inputs) rolled
/// out jointly over the crowd of each window ([`joint_rollout`]).
pub struct SceneModel<'a> {
    /// The scene system the model was trained on.
    pub scene: PedestrianScene,
    /// The model.
    pub sampler: &'a dyn ActionSampler,
}

impl WindowPredictor for SceneModel<'_> {
    fn predict(&self, window: &Window, samples: usize, rng: &mut StdRng) -> Result<WindowSamples, EthUcyEvalError> {
        let observed = observed_crowd(window);
        let out = joint_rollout(&self.scene, &observed, samples, PRED_STEPS, |w: &[f32], rows, a: &mut [f32]| {
            self.sampler.sample_actions(w, rows, rng, a)
        })?;
        let peds = window.scored_count();
        let mut positions = Vec::with_capacity(samples * peds * PRED_STEPS);
        for k in 0..samples {
            for i in 0..peds {
                positions.extend((0..PRED_STEPS).map(|t| out.at(k, i, t)));
            }
        }
        Ok(WindowSamples { samples, peds, positions })
    }
}

/// Noise of the constant-velocity baseline: each sample of each pedestrian
/// walks at a constant velocity `v' = s R(φ) v + e`, `v` its last observed
/// velocity, `ln s ~ N(0, speed_log_std²)`, `φ ~ N(0, heading_std_rad²)`,
/// `e ~ N(0, velocity_std² I)`, drawn once per sample and pedestrian.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CvNoise {
    /// Standard deviation of the heading change (rad).
    pub heading_std_rad: f64,
    /// Standard deviation of the log speed factor.
    pub speed_log_std: f64,
    /// Standard deviation of the additive velocity (m/s, per axis).
    pub velocity_std: f64,
}

impl CvNoise {
    /// No noise.
    pub const NONE: CvNoise = CvNoise { heading_std_rad: 0.0, speed_log_std: 0.0, velocity_std: 0.0 };

    /// The grid the validation search runs over.
    pub fn grid() -> Vec<CvNoise> {
        let mut out = Vec::new();
        for heading_std_rad in [0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6] {
            for speed_log_std in [0.0, 0.1, 0.2, 0.3, 0.45] {
                for velocity_std in [0.0, 0.05, 0.1, 0.2, 0.3] {
                    out.push(CvNoise { heading_std_rad, speed_log_std, velocity_std });
                }
            }
        }
        out
    }
}

/// Constant velocity: the last observed displacement repeated, optionally with
/// [`CvNoise`] (deterministic when `noise` is [`CvNoise::NONE`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantVelocity {
    /// The noise.
    pub noise: CvNoise,
}

impl WindowPredictor for ConstantVelocity {
    fn predict(&self, window: &Window, samples: usize, rng: &mut StdRng) -> Result<WindowSamples, EthUcyEvalError> {
        let peds = window.scored_count();
        let mut positions = Vec::with_capacity(samples * peds * PRED_STEPS);
        let n = self.noise;
        for _ in 0..samples {
            for p in &window.scored {
                let last = p.positions[OBS_STEPS - 1];
                let prev = p.positions[OBS_STEPS - 2];
                let d = [last[0] - prev[0], last[1] - prev[1]];
                let mut draw = |std: f64| {
                    if std > 0.0 { std * Distribution::<f64>::sample(&StandardNormal, rng) } else { 0.0 }
                };
                let (scale, phi) = (draw(n.speed_log_std).exp(), draw(n.heading_std_rad));
                let dt = STEP_PERIOD_S;
                let e = [draw(n.velocity_std) * dt, draw(n.velocity_std) * dt];
                let (c, s) = (phi.cos(), phi.sin());
                let step = [scale * (c * d[0] - s * d[1]) + e[0], scale * (s * d[0] + c * d[1]) + e[1]];
                positions
                    .extend((1..=PRED_STEPS).map(|t| [last[0] + t as f64 * step[0], last[1] + t as f64 * step[1]]));
            }
        }
        Ok(WindowSamples { samples, peds, positions })
    }
}

/// Sums of the metrics over windows (divide by `ped_windows`; see the module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ScoreSums {
    /// Windows scored.
    pub windows: usize,
    /// Pedestrian-windows scored.
    pub ped_windows: usize,
    /// `Σ min_k Σ_i ADE_ik`.
    pub joint_ade: f64,
    /// `Σ min_k Σ_i FDE_ik`.
    pub joint_fde: f64,
    /// `Σ Σ_i min_k ADE_ik`.
    pub ped_ade: f64,
    /// `Σ Σ_i min_k FDE_ik`.
    pub ped_fde: f64,
    /// `Σ Σ_i mean_k ADE_ik`.
    pub mean_ade: f64,
    /// `Σ Σ_i mean_k FDE_ik`.
    pub mean_fde: f64,
}

/// The metrics of a set of windows (metres).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Windows scored.
    pub windows: usize,
    /// Pedestrian-windows scored.
    pub ped_windows: usize,
    /// Joint best-of-K ADE (Social GAN's rule).
    pub joint_ade: f64,
    /// Joint best-of-K FDE.
    pub joint_fde: f64,
    /// Per-pedestrian best-of-K ADE (Trajectron++'s rule).
    pub ped_ade: f64,
    /// Per-pedestrian best-of-K FDE.
    pub ped_fde: f64,
    /// ADE averaged over the samples.
    pub mean_ade: f64,
    /// FDE averaged over the samples.
    pub mean_fde: f64,
}

impl ScoreSums {
    /// Adds one window.
    pub fn add(&mut self, samples: &WindowSamples, futures: &[[[f64; 2]; PRED_STEPS]]) {
        let (k_n, n) = (samples.samples, samples.peds);
        let mut joint_ade = vec![0.0; k_n];
        let mut joint_fde = vec![0.0; k_n];
        for (i, truth) in futures.iter().enumerate().take(n) {
            let (mut best_ade, mut best_fde, mut sum_ade, mut sum_fde) = (f64::INFINITY, f64::INFINITY, 0.0, 0.0);
            for k in 0..k_n {
                let mut errors = (0..PRED_STEPS).map(|t| {
                    let p = samples.at(k, i, t);
                    (p[0] - truth[t][0]).hypot(p[1] - truth[t][1])
                });
                let ade = errors.clone().sum::<f64>() / PRED_STEPS as f64;
                let fde = errors.next_back().unwrap_or(0.0);
                joint_ade[k] += ade;
                joint_fde[k] += fde;
                best_ade = best_ade.min(ade);
                best_fde = best_fde.min(fde);
                sum_ade += ade;
                sum_fde += fde;
            }
            self.ped_ade += best_ade;
            self.ped_fde += best_fde;
            self.mean_ade += sum_ade / k_n as f64;
            self.mean_fde += sum_fde / k_n as f64;
        }
        self.joint_ade += joint_ade.iter().copied().fold(f64::INFINITY, f64::min);
        self.joint_fde += joint_fde.iter().copied().fold(f64::INFINITY, f64::min);
        self.windows += 1;
        self.ped_windows += n;
    }

    /// The means.
    pub fn metrics(&self) -> Metrics {
        let n = self.ped_windows.max(1) as f64;
        Metrics {
            windows: self.windows,
            ped_windows: self.ped_windows,
            joint_ade: self.joint_ade / n,
            joint_fde: self.joint_fde / n,
            ped_ade: self.ped_ade / n,
            ped_fde: self.ped_fde / n,
            mean_ade: self.mean_ade / n,
            mean_fde: self.mean_fde / n,
        }
    }
}

/// The seed of window `index`'s samples under evaluation seed `seed`: each
/// window draws from its own stream, so a subset scores as in the full set.
pub fn window_seed(seed: u64, index: usize) -> u64 {
    mix_seed(seed, index as u64)
}

/// Scores `predictor` on `windows` with `samples` samples each (window `i`
/// drawn from [`window_seed`]`(seed, i)`); `progress` is called after each window.
pub fn score_windows(
    predictor: &dyn WindowPredictor,
    windows: &[Window],
    samples: usize,
    seed: u64,
    progress: &mut dyn FnMut(usize),
) -> Result<Metrics, EthUcyEvalError> {
    if samples == 0 {
        return Err(EthUcyEvalError::Invalid("at least one sample is needed".into()));
    }
    let mut sums = ScoreSums::default();
    for (i, window) in windows.iter().enumerate() {
        let mut rng = StdRng::seed_from_u64(window_seed(seed, i));
        let s = predictor.predict(window, samples, &mut rng)?;
        check_finite(&s, i)?;
        sums.add(&s, &window.futures());
        progress(i + 1);
    }
    Ok(sums.metrics())
}

fn check_finite(s: &WindowSamples, window: usize) -> Result<(), EthUcyEvalError> {
    if s.positions.iter().flatten().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(EthUcyEvalError::Invalid(format!("non-finite prediction in window {window}")))
    }
}

/// Log density at `x` of scipy's `gaussian_kde` of 2-D `points`: Gaussian
/// kernels with the points' covariance (divisor `n - 1`) times Scott's factor
/// squared. `None` when the covariance is singular (scipy raises, and
/// Trajectron++ then reports NaN).
pub fn kde_log_density(points: &[[f64; 2]], x: [f64; 2]) -> Option<f64> {
    let n = points.len();
    if n < 2 {
        return None;
    }
    let nf = n as f64;
    let mean = points.iter().fold([0.0; 2], |m, p| [m[0] + p[0] / nf, m[1] + p[1] / nf]);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let d = [p[0] - mean[0], p[1] - mean[1]];
        sxx += d[0] * d[0];
        sxy += d[0] * d[1];
        syy += d[1] * d[1];
    }
    let f2 = nf.powf(-2.0 / 6.0);
    let (a, b, c) = (sxx / (nf - 1.0) * f2, sxy / (nf - 1.0) * f2, syy / (nf - 1.0) * f2);
    let det = a * c - b * b;
    if !(a > 0.0 && c > 0.0 && det.is_finite() && det > 1e-12 * a * c) {
        return None;
    }
    let (ia, ib, ic) = (c / det, -b / det, a / det);
    let exponents: Vec<f64> = points
        .iter()
        .map(|p| {
            let d = [x[0] - p[0], x[1] - p[1]];
            -0.5 * (ia * d[0] * d[0] + 2.0 * ib * d[0] * d[1] + ic * d[1] * d[1])
        })
        .collect();
    let log_norm = -(nf.ln()) - (2.0 * std::f64::consts::PI).ln() - 0.5 * det.ln();
    Some(gantrack_core::stats::log_sum_exp(&exponents) + log_norm)
}

/// Trajectron++'s KDE NLL of one pedestrian of `samples` against its truth:
/// `-mean_t max(log p_t(truth_t), -20)`, or `None` if a step's KDE is singular.
pub fn kde_nll(samples: &WindowSamples, ped: usize, truth: &[[f64; 2]; PRED_STEPS]) -> Option<f64> {
    let mut ll = 0.0;
    let mut points = Vec::with_capacity(samples.samples);
    for (t, x) in truth.iter().enumerate() {
        points.clear();
        points.extend((0..samples.samples).map(|k| samples.at(k, ped, t)));
        ll += kde_log_density(&points, *x)?.max(LOG_PDF_LOWER_BOUND);
    }
    Some(-ll / PRED_STEPS as f64)
}

/// KDE NLL over windows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct NllScore {
    /// Samples per pedestrian.
    pub samples: usize,
    /// Windows scored.
    pub windows: usize,
    /// Pedestrian-windows with a finite NLL.
    pub ped_windows: usize,
    /// Pedestrian-windows left out because a KDE was singular.
    pub singular: usize,
    /// Mean NLL (nats) over the finite ones.
    pub nll: f64,
}

/// The KDE NLL of `predictor` on `windows`, `samples` samples per window; window
/// `i` draws from `window_seed(seed, i)`.
pub fn nll_windows(
    predictor: &dyn WindowPredictor,
    windows: &[Window],
    samples: usize,
    seed: u64,
    progress: &mut dyn FnMut(usize),
) -> Result<NllScore, EthUcyEvalError> {
    let mut out = NllScore { samples, ..NllScore::default() };
    let mut sum = 0.0;
    for (i, window) in windows.iter().enumerate() {
        let mut rng = StdRng::seed_from_u64(window_seed(seed, i));
        let s = predictor.predict(window, samples, &mut rng)?;
        check_finite(&s, i)?;
        for (p, truth) in window.futures().iter().enumerate() {
            match kde_nll(&s, p, truth) {
                Some(v) => {
                    sum += v;
                    out.ped_windows += 1;
                }
                None => out.singular += 1,
            }
        }
        out.windows += 1;
        progress(i + 1);
    }
    out.nll = sum / out.ped_windows.max(1) as f64;
    Ok(out)
}

/// Every `k`-th window of `windows` (evenly spread), `k` the smallest stride
/// that leaves at most `max_ped_windows` scored pedestrians.
pub fn thin_windows(windows: &[Window], max_ped_windows: usize) -> Vec<Window> {
    let total: usize = windows.iter().map(Window::scored_count).sum();
    let mut stride = 1;
    while stride < windows.len() && total.div_ceil(stride) > max_ped_windows {
        stride += 1;
    }
    let mut out: Vec<Window> = windows.iter().step_by(stride).cloned().collect();
    while out.iter().map(Window::scored_count).sum::<usize>() > max_ped_windows && out.len() > 1 {
        out.pop();
    }
    out
}

/// The score that picks training snapshots: the mean of the joint best-of-20
/// ADE and FDE of the generator on validation windows (never the test scene's),
/// with fixed seeds.
pub struct JointSelection {
    scene: PedestrianScene,
    windows: Vec<Window>,
    samples: usize,
}

impl JointSelection {
    /// The score on `windows` with `samples` samples each.
    pub fn new(scene: PedestrianScene, windows: Vec<Window>, samples: usize) -> Result<Self, EthUcyEvalError> {
        if windows.is_empty() || samples == 0 {
            return Err(EthUcyEvalError::Invalid("the selection needs validation windows and samples".into()));
        }
        Ok(Self { scene, windows, samples })
    }

    /// Windows and pedestrian-windows scored.
    pub fn size(&self) -> (usize, usize) {
        (self.windows.len(), self.windows.iter().map(Window::scored_count).sum())
    }

    /// The score of a sampler, lower is better.
    pub fn score_sampler(&self, sampler: &dyn ActionSampler) -> Result<f64, EthUcyEvalError> {
        let model = SceneModel { scene: self.scene.clone(), sampler };
        let m = score_windows(&model, &self.windows, self.samples, SELECTION_SEED, &mut |_| {})?;
        Ok(0.5 * (m.joint_ade + m.joint_fde))
    }
}

impl gantrack_learn::train::trainer::SelectionScore for JointSelection {
    fn name(&self) -> &str {
        JOINT_SELECTION
    }

    fn score(&self, predictor: &gantrack_infer::rollout::Predictor) -> Result<f64, String> {
        self.score_sampler(predictor).map_err(|e| e.to_string())
    }
}

/// The noise of the constant-velocity baseline with the lowest mean of joint
/// best-of-K ADE and FDE on `windows` over [`CvNoise::grid`], with its score.
pub fn choose_cv_noise(windows: &[Window], samples: usize, seed: u64) -> Result<(CvNoise, f64), EthUcyEvalError> {
    let mut best: Option<(CvNoise, f64)> = None;
    for noise in CvNoise::grid() {
        let m = score_windows(&ConstantVelocity { noise }, windows, samples, seed, &mut |_| {})?;
        let score = 0.5 * (m.joint_ade + m.joint_fde);
        if best.is_none_or(|(_, b)| score < b) {
            best = Some((noise, score));
        }
    }
    best.ok_or_else(|| EthUcyEvalError::Invalid("empty noise grid".into()))
}

/// One line of the export: one pedestrian-window's samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExportLine {
    /// Split name.
    pub split: String,
    /// Recording name.
    pub recording: String,
    /// Pedestrian id in the recording.
    pub ped_id: i64,
    /// Frame number of the last observed step.
    pub obs_last_frame: i64,
    /// `BEST_OF x PRED_STEPS x [x, y]` world positions (m), the same sample
    /// order for every pedestrian of the window.
    pub samples: Vec<Vec<[f64; 2]>>,
}

/// Writes the JSON Lines export of `predictor` on `windows` (cut from
/// `recordings`, in that order) to `out`, window `i` drawn from
/// `window_seed(seed, i)`: the same samples [`score_windows`] scores with that seed.
pub fn export_predictions(
    predictor: &dyn WindowPredictor,
    split: Split,
    recordings: &[String],
    windows: &[Window],
    seed: u64,
    out: &std::path::Path,
    progress: &mut dyn FnMut(usize),
) -> Result<usize, EthUcyEvalError> {
    let io = |source| EthUcyEvalError::Io { path: out.display().to_string(), source };
    let tmp = out.with_extension("jsonl.tmp");
    let file = std::fs::File::create(&tmp).map_err(io)?;
    let mut w = std::io::BufWriter::new(file);
    let mut lines = 0;
    for (i, window) in windows.iter().enumerate() {
        let mut rng = StdRng::seed_from_u64(window_seed(seed, i));
        let s = predictor.predict(window, BEST_OF, &mut rng)?;
        check_finite(&s, i)?;
        let recording = recordings.get(window.recording).cloned().unwrap_or_default();
        for (p, ped) in window.scored.iter().enumerate() {
            let samples = (0..s.samples).map(|k| (0..PRED_STEPS).map(|t| round_mm(s.at(k, p, t))).collect()).collect();
            let line = ExportLine {
                split: split.name().to_string(),
                recording: recording.clone(),
                ped_id: ped.ped,
                obs_last_frame: window.obs_last_frame,
                samples,
            };
            let text = serde_json::to_string(&line).map_err(|e| EthUcyEvalError::Invalid(e.to_string()))?;
            writeln!(w, "{text}").map_err(io)?;
            lines += 1;
        }
        progress(i + 1);
    }
    w.flush().map_err(io)?;
    drop(w);
    std::fs::rename(&tmp, out).map_err(io)?;
    Ok(lines)
}

/// A position rounded to 0.1 mm (keeps the export small; far below the data's 1 cm resolution).
fn round_mm(p: [f64; 2]) -> [f64; 2] {
    [(p[0] * 1e4).round() / 1e4, (p[1] * 1e4).round() / 1e4]
}

/// The served pedestrian model's held-out data for the band calibration:
/// every scored pedestrian of the validation windows of `recordings` (the
/// `val/*_val.txt` files, never a training file) as a state-level example of
/// its scene ([`state_windows`]), split in time: per recording, windows
/// that end before the median start of its windows are the fit's, windows
/// that start at or after it are the test's (no frame in both). Scored: the
/// ego's velocity at every step, a neighbour slot's relative position and
/// velocity where its neighbour is seen throughout, never the presence flags.
pub fn calibration_examples(
    scene: &PedestrianScene,
    recordings: &[gantrack_pedestrian::eth_ucy::Recording],
) -> (Vec<StateExample>, Vec<StateExample>) {
    let windows = gantrack_pedestrian::eth_ucy::benchmark_windows(recordings);
    let (mut fit, mut test) = (Vec::new(), Vec::new());
    for r in 0..recordings.len() {
        let mut starts: Vec<usize> = windows.iter().filter(|w| w.recording == r).map(|w| w.first_index).collect();
        if starts.is_empty() {
            continue;
        }
        starts.sort_unstable();
        let median = starts[starts.len() / 2];
        for w in windows.iter().filter(|w| w.recording == r) {
            let out = if w.first_index + WINDOW_STEPS <= median {
                &mut fit
            } else if w.first_index >= median {
                &mut test
            } else {
                continue;
            };
            out.extend(state_windows(scene, w).into_iter().map(|e| state_example(scene, e)));
        }
    }
    (fit, test)
}

/// A [`StateWindow`] as a calibration example (see [`calibration_examples`]).
fn state_example(scene: &PedestrianScene, e: StateWindow) -> StateExample {
    use gantrack_core::systems::DynamicSystem;
    use gantrack_core::systems::pedestrian::{SLOT_PRESENT, SLOT_STATE_DIM, STATE_EGO_VELOCITY, state_slot};
    let mut scored = vec![false; scene.state_dim()];
    for i in STATE_EGO_VELOCITY {
        scored[i] = true;
    }
    for (k, &seen) in e.slot_seen.iter().enumerate() {
        for o in (0..SLOT_STATE_DIM).filter(|&o| o != SLOT_PRESENT) {
            scored[state_slot(k) + o] = seen;
        }
    }
    StateExample { history: e.history, future: e.future, scored }
}

/// The fit and test sets of [`calibration_examples`] over the validation
/// files of `data`, named for the report.
pub fn calibration_sets(
    scene: &PedestrianScene,
    data: &gantrack_pedestrian::eth_ucy::SplitData,
) -> (HeldOutSet, HeldOutSet) {
    let (fit, test) = calibration_examples(scene, &data.validation);
    let files: Vec<String> = data.validation.iter().map(|r| format!("{}_val", r.name)).collect();
    let set = |name: &str, half: &str, examples: Vec<StateExample>| HeldOutSet {
        name: name.to_string(),
        description: format!(
            "{} pedestrian-windows (each scored pedestrian as the ego of its scene, exact 7-state histories, the true 12 steps in the same frame and slots) of the benchmark windows in the {half} of each validation file ({}); the model never trained on these files",
            examples.len(),
            files.join(", ")
        ),
        data: HeldOut::States(examples),
    };
    (
        set("validation windows, first half", "first half (windows ending before the median window start)", fit),
        set(
            "validation windows, second half",
            "second half (windows starting at or after the median window start)",
            test,
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_pedestrian::eth_ucy::{ScoredPedestrian, WINDOW_STEPS};

    fn walker(ped: i64, y: f64, speed: f64, turn_at_end: f64) -> ScoredPedestrian {
        let mut positions = [[0.0; 2]; WINDOW_STEPS];
        for (t, p) in positions.iter_mut().enumerate() {
            let extra = if t >= OBS_STEPS { turn_at_end * (t - OBS_STEPS + 1) as f64 } else { 0.0 };
            *p = [speed * t as f64, y + extra];
        }
        ScoredPedestrian { ped, positions }
    }

    fn window(peds: Vec<ScoredPedestrian>) -> Window {
        Window { recording: 0, first_index: 0, obs_last_frame: 70, scored: peds, context: Vec::new() }
    }

    /// Two pedestrians, two samples: sample 0 is exact for pedestrian 0 and 1 m
    /// off for pedestrian 1, sample 1 the reverse, so the per-pedestrian best is
    /// 0 and the joint best is 0.5 m per pedestrian.
    #[test]
    fn joint_and_per_pedestrian_rules_differ_as_documented() {
        let w = window(vec![walker(1, 0.0, 0.4, 0.0), walker(2, 3.0, 0.4, 0.0)]);
        let truth = w.futures();
        let mut positions = Vec::new();
        for k in 0..2 {
            for (i, f) in truth.iter().enumerate() {
                let off = if k == i { 0.0 } else { 1.0 };
                positions.extend(f.iter().map(|p| [p[0], p[1] + off]));
            }
        }
        let s = WindowSamples { samples: 2, peds: 2, positions };
        let mut sums = ScoreSums::default();
        sums.add(&s, &truth);
        let m = sums.metrics();
        assert_eq!((m.windows, m.ped_windows), (1, 2));
        assert!((m.ped_ade - 0.0).abs() < 1e-12 && (m.ped_fde - 0.0).abs() < 1e-12);
        assert!((m.joint_ade - 0.5).abs() < 1e-12 && (m.joint_fde - 0.5).abs() < 1e-12);
        assert!((m.mean_ade - 0.5).abs() < 1e-12);
    }

    #[test]
    fn deterministic_constant_velocity_is_exact_on_straight_lines() {
        let w = window(vec![walker(1, 0.0, 0.4, 0.0), walker(2, 3.0, 0.5, 0.1)]);
        let cv = ConstantVelocity { noise: CvNoise::NONE };
        let m = score_windows(&cv, std::slice::from_ref(&w), 3, 0, &mut |_| {}).unwrap();
        // Pedestrian 2 drifts 0.1 m per step sideways: errors 0.1 .. 1.2 m.
        let expect_ade = (1..=12).map(|t| 0.1 * t as f64).sum::<f64>() / 12.0 / 2.0;
        assert!((m.joint_ade - expect_ade).abs() < 1e-9, "{m:?}");
        assert!((m.joint_fde - 0.6).abs() < 1e-9 && (m.ped_ade - m.joint_ade).abs() < 1e-12);
    }

    #[test]
    fn kde_matches_a_gaussian_in_the_many_sample_limit_and_refuses_a_point_mass() {
        let mut rng = StdRng::seed_from_u64(3);
        let points: Vec<[f64; 2]> = (0..4000)
            .map(|_| {
                let (a, b): (f64, f64) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
                [2.0 * a, 0.5 * b + 0.3 * a]
            })
            .collect();
        // The KDE's covariance is the data's inflated by (1 + n^(-1/3)); at the centre
        // ln p = -ln(2π) - 0.5 ln det.
        let f2 = 1.0 + 4000f64.powf(-1.0 / 3.0);
        let det = (4.0 * 0.34 - 0.6 * 0.6) * f2 * f2;
        let expect = -(2.0 * std::f64::consts::PI).ln() - 0.5 * f64::ln(det);
        let got = kde_log_density(&points, [0.0, 0.0]).unwrap();
        assert!((got - expect).abs() < 0.06, "{got} vs {expect}");
        assert!(kde_log_density(&[[1.0, 1.0]; 5], [0.0, 0.0]).is_none());
        let on_a_line: Vec<[f64; 2]> = (0..5).map(|i| [i as f64, 2.0 * i as f64]).collect();
        assert!(kde_log_density(&on_a_line, [0.0, 0.0]).is_none());
    }

    #[test]
    fn thinning_spreads_windows_and_respects_the_cap() {
        let windows: Vec<Window> =
            (0..10).map(|i| window(vec![walker(i, 0.0, 0.4, 0.0), walker(i + 100, 1.0, 0.4, 0.0)])).collect();
        let thin = thin_windows(&windows, 7);
        assert!(thin.iter().map(Window::scored_count).sum::<usize>() <= 7);
        assert_eq!(thin.iter().map(|w| w.scored[0].ped).collect::<Vec<_>>(), vec![0, 3, 6]);
        assert_eq!(thin_windows(&windows, 100).len(), 10);
    }
}
