//! Scoring of highway predictions (paper Table I) and the tables that report them.
//!
//! # How a prediction is scored
//! For a test case, the model sees the [`HISTORY_STEPS`] true history states
//! (the last `history_len` of them) and rolls `K` futures of [`FUTURE_STEPS`]
//! states (5 s at 5 Hz) by its sliding-window rollout ([`ActionSampler::rollout`]).
//! Each sampled state trajectory becomes absolute road positions of the six cars
//! with [`absolute_positions`], anchored at the centre car's true position at
//! the last history step. Then, with `K` = [`ScoringSettings::samples`] (100):
//! - **point prediction** = the mean over the `K` samples of each car's `(s, d)`
//!   at each step (a deterministic model gives `K` equal samples);
//! - **centre MAE** at horizon `h` s = Euclidean distance in `(s, d)` between
//!   the point prediction and the truth at step `5h`, averaged over cases; the
//!   longitudinal `|Δs|` and lateral `|Δd|` parts are reported too;
//! - **surrounding MAE** = `|Δs|` of the point prediction, averaged over the
//!   present surrounding cars of a case, then over cases (the paper's "mean
//!   longitudinal position error of surrounding vehicles");
//! - **RMSE** = the square root of the case mean of the squared errors above;
//! - **minADE / minFDE** over the first [`ScoringSettings::min_k`] (20) samples,
//!   on `(s, d)` over all 25 steps: *joint* takes, per scene, the one sample
//!   whose mean over the present cars (centre included) is best; *marginal*
//!   takes the best sample per car and averages over the cars;
//! - **KDE NLL** = negative log-likelihood (nats) of the centre car's true
//!   `(s, d)` under a Gaussian KDE of the `K` sampled positions (Scott's rule,
//!   bandwidth at least [`ScoringSettings::kde_floor_m`], so a deterministic model
//!   gets a finite but large value), at each horizon.
//!
//! Cases are grouped by label ([`CaseGroup`]): lane keeping, lane change (left
//! and right together, the paper's LC rows), and each direction alone.
//! Several evaluation seeds (independent sample draws; for trained baselines
//! optionally one trained model per seed) give the spread shown in the tables.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use gantrack_core::stats::{BandwidthRule, GaussianKde, StatsError, bootstrap_cluster_mean_interval};
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::highway::{
    ACTION_CENTRE_LATERAL_OFFSET, ACTION_CENTRE_VELOCITY, ACTION_DIM, ACTION_SURROUNDING_VELOCITY, CURRENT_STEP,
    FUTURE_STEPS, HISTORY_STEPS, HighwayScene, NUM_SURROUNDING, STATE_DIM, STEP_PERIOD_S,
};
use gantrack_highway::scenes::{Manoeuvre, SceneCase, SceneError, ScenePositions, absolute_positions};
use gantrack_infer::rollout::{ActionSampler, RolloutError};
use gantrack_learn::train::trainer::mix_seed;

/// Prediction horizons of Table I, seconds.
pub const HORIZONS_S: [usize; 5] = [1, 2, 3, 4, 5];
/// Future steps per second at the 5 Hz case rate.
const STEPS_PER_SECOND: usize = 5;
/// Cases rolled out together (bounds the memory of `K` x cases trajectories).
const CASES_PER_CHUNK: usize = 16;

/// Errors of the evaluation.
#[derive(Debug, thiserror::Error)]
pub enum HighwayEvalError {
    /// Settings or inputs that cannot be scored.
    #[error("{0}")]
    Invalid(String),
    /// A model's rollout failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// Positions could not be rebuilt from states.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// A statistic failed.
    #[error(transparent)]
    Stats(#[from] StatsError),
    /// A model produced non-finite positions.
    #[error("model '{model}' predicted non-finite positions for case {case}")]
    NonFinite {
        /// The model.
        model: String,
        /// Index of the case in the scored slice.
        case: usize,
    },
}

/// How predictions are sampled and scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScoringSettings {
    /// Samples `K` per case for the point prediction and the KDE.
    pub samples: usize,
    /// Samples used by minADE / minFDE (the first `min_k` of the `K`).
    pub min_k: usize,
    /// Smallest KDE bandwidth, metres.
    pub kde_floor_m: f64,
}

impl Default for ScoringSettings {
    fn default() -> Self {
        Self { samples: 100, min_k: 20, kde_floor_m: 0.1 }
    }
}

impl ScoringSettings {
    fn validate(&self) -> Result<(), HighwayEvalError> {
        if self.samples == 0 || self.samples > 10_000 {
            return Err(HighwayEvalError::Invalid(format!("samples must be 1..=10000, got {}", self.samples)));
        }
        if self.min_k == 0 || self.min_k > self.samples {
            return Err(HighwayEvalError::Invalid(format!(
                "min_k must be 1..=samples ({}), got {}",
                self.samples, self.min_k
            )));
        }
        if !(self.kde_floor_m.is_finite() && self.kde_floor_m > 0.0) {
            return Err(HighwayEvalError::Invalid(format!("kde_floor_m must be positive, got {}", self.kde_floor_m)));
        }
        Ok(())
    }
}

/// Scores of one case.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CaseScores {
    /// The case's label.
    pub label: Manoeuvre,
    /// Centre car, Euclidean `(s, d)` error of the point prediction per horizon (m).
    pub centre_m: [f64; 5],
    /// Centre car, `|Δs|` per horizon (m).
    pub centre_longitudinal_m: [f64; 5],
    /// Centre car, `|Δd|` per horizon (m).
    pub centre_lateral_m: [f64; 5],
    /// Mean `|Δs|` over the present surrounding cars per horizon (m); the leader is
    /// always present, so every case has a value.
    pub surrounding_m: [f64; 5],
    /// KDE NLL of the centre's true position per horizon (nats).
    pub centre_kde_nll: [f64; 5],
    /// Joint minADE over `min_k` samples (m).
    pub min_ade_joint_m: f64,
    /// Joint minFDE (m).
    pub min_fde_joint_m: f64,
    /// Marginal (per car) minADE (m).
    pub min_ade_marginal_m: f64,
    /// Marginal minFDE (m).
    pub min_fde_marginal_m: f64,
}

impl CaseScores {
    /// All errors zero (the start of a case's accumulation).
    fn zero(label: Manoeuvre) -> Self {
        Self {
            label,
            centre_m: [0.0; 5],
            centre_longitudinal_m: [0.0; 5],
            centre_lateral_m: [0.0; 5],
            surrounding_m: [0.0; 5],
            centre_kde_nll: [0.0; 5],
            min_ade_joint_m: 0.0,
            min_fde_joint_m: 0.0,
            min_ade_marginal_m: 0.0,
            min_fde_marginal_m: 0.0,
        }
    }
}

/// Groups of cases reported separately.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum CaseGroup {
    /// Lane keeping.
    LaneKeeping,
    /// Lane change left or right.
    LaneChange,
    /// Lane change left.
    LaneChangeLeft,
    /// Lane change right.
    LaneChangeRight,
}

impl CaseGroup {
    /// All groups, in report order.
    pub const ALL: [CaseGroup; 4] =
        [CaseGroup::LaneKeeping, CaseGroup::LaneChange, CaseGroup::LaneChangeLeft, CaseGroup::LaneChangeRight];

    /// Whether a label belongs to the group.
    pub fn contains(self, label: Manoeuvre) -> bool {
        match self {
            CaseGroup::LaneKeeping => label == Manoeuvre::LaneKeeping,
            CaseGroup::LaneChange => label != Manoeuvre::LaneKeeping,
            CaseGroup::LaneChangeLeft => label == Manoeuvre::LaneChangeLeft,
            CaseGroup::LaneChangeRight => label == Manoeuvre::LaneChangeRight,
        }
    }

    /// Row label in the tables.
    pub fn name(self) -> &'static str {
        match self {
            CaseGroup::LaneKeeping => "Lane keeping (LK)",
            CaseGroup::LaneChange => "Lane change (LC)",
            CaseGroup::LaneChangeLeft => "Lane change left (LCL)",
            CaseGroup::LaneChangeRight => "Lane change right (LCR)",
        }
    }
}

/// Scores of a group of cases (means over its cases).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct GroupScores {
    /// Number of cases.
    pub cases: usize,
    /// Centre MAE per horizon (m).
    pub centre_mae_m: [f64; 5],
    /// Centre RMSE per horizon (m).
    pub centre_rmse_m: [f64; 5],
    /// Centre longitudinal MAE per horizon (m).
    pub centre_longitudinal_mae_m: [f64; 5],
    /// Centre lateral MAE per horizon (m).
    pub centre_lateral_mae_m: [f64; 5],
    /// Surrounding MAE per horizon (m).
    pub surrounding_mae_m: [f64; 5],
    /// Surrounding RMSE per horizon (m).
    pub surrounding_rmse_m: [f64; 5],
    /// Mean centre KDE NLL per horizon (nats).
    pub centre_kde_nll: [f64; 5],
    /// Mean joint minADE (m).
    pub min_ade_joint_m: f64,
    /// Mean joint minFDE (m).
    pub min_fde_joint_m: f64,
    /// Mean marginal minADE (m).
    pub min_ade_marginal_m: f64,
    /// Mean marginal minFDE (m).
    pub min_fde_marginal_m: f64,
}

impl GroupScores {
    /// Aggregates the cases whose label is in `group`; `None` when there are none.
    pub fn of(cases: &[CaseScores], group: CaseGroup) -> Option<Self> {
        let chosen: Vec<&CaseScores> = cases.iter().filter(|c| group.contains(c.label)).collect();
        if chosen.is_empty() {
            return None;
        }
        let n = chosen.len() as f64;
        let mean = |f: &dyn Fn(&CaseScores) -> f64| chosen.iter().map(|c| f(c)).sum::<f64>() / n;
        let per_h = |f: &dyn Fn(&CaseScores, usize) -> f64| std::array::from_fn(|h| mean(&|c| f(c, h)));
        let rms = |f: &dyn Fn(&CaseScores, usize) -> f64| {
            std::array::from_fn(|h| (chosen.iter().map(|c| f(c, h).powi(2)).sum::<f64>() / n).sqrt())
        };
        Some(Self {
            cases: chosen.len(),
            centre_mae_m: per_h(&|c, h| c.centre_m[h]),
            centre_rmse_m: rms(&|c, h| c.centre_m[h]),
            centre_longitudinal_mae_m: per_h(&|c, h| c.centre_longitudinal_m[h]),
            centre_lateral_mae_m: per_h(&|c, h| c.centre_lateral_m[h]),
            surrounding_mae_m: per_h(&|c, h| c.surrounding_m[h]),
            surrounding_rmse_m: rms(&|c, h| c.surrounding_m[h]),
            centre_kde_nll: per_h(&|c, h| c.centre_kde_nll[h]),
            min_ade_joint_m: mean(&|c| c.min_ade_joint_m),
            min_fde_joint_m: mean(&|c| c.min_fde_joint_m),
            min_ade_marginal_m: mean(&|c| c.min_ade_marginal_m),
            min_fde_marginal_m: mean(&|c| c.min_fde_marginal_m),
        })
    }
}

/// Sampled futures of one case: `samples[k][j]` are the six cars' positions
/// `(j + 1)` steps after the last history step, for sample `k`.
#[derive(Debug, Clone, PartialEq)]
pub struct CaseSamples {
    /// `[K][FUTURE_STEPS]` positions.
    pub samples: Vec<Vec<ScenePositions>>,
}

/// The history window a sampler needs from a case: its last `history_len`
/// history states (ending at the current step).
fn case_history(case: &SceneCase, history_len: usize) -> Result<&[f32], HighwayEvalError> {
    if !(1..=HISTORY_STEPS).contains(&history_len) {
        return Err(HighwayEvalError::Invalid(format!(
            "a sampler with a window of {history_len} states cannot be scored on {HISTORY_STEPS}-state histories"
        )));
    }
    if case.states.len() != (HISTORY_STEPS + FUTURE_STEPS) * STATE_DIM {
        return Err(HighwayEvalError::Invalid(format!("case has {} state values", case.states.len())));
    }
    Ok(&case.states[(CURRENT_STEP + 1 - history_len) * STATE_DIM..(CURRENT_STEP + 1) * STATE_DIM])
}

/// Rolls `k` futures of every case and turns them into absolute positions.
pub fn sample_futures(
    sampler: &dyn ActionSampler,
    system: &dyn DynamicSystem,
    cases: &[SceneCase],
    k: usize,
    rng: &mut StdRng,
) -> Result<Vec<CaseSamples>, HighwayEvalError> {
    if sampler.state_dim() != STATE_DIM || system.state_dim() != STATE_DIM {
        return Err(HighwayEvalError::Invalid("the sampler or system is not a six-car scene model".into()));
    }
    let h = sampler.history_len();
    let mut out = Vec::with_capacity(cases.len());
    for chunk in cases.chunks(CASES_PER_CHUNK) {
        let mut histories = Vec::with_capacity(chunk.len() * k * h * STATE_DIM);
        for case in chunk {
            let history = case_history(case, h)?;
            for _ in 0..k {
                histories.extend_from_slice(history);
            }
        }
        let rows = chunk.len() * k;
        let futures = sampler.rollout(system, &histories, rows, FUTURE_STEPS, rng)?;
        for (ci, case) in chunk.iter().enumerate() {
            let current = case.state(CURRENT_STEP);
            let start = case.positions[CURRENT_STEP].centre;
            let mut samples = Vec::with_capacity(k);
            let mut states = Vec::with_capacity((FUTURE_STEPS + 1) * STATE_DIM);
            for r in ci * k..(ci + 1) * k {
                states.clear();
                states.extend_from_slice(current);
                states.extend_from_slice(&futures[r * FUTURE_STEPS * STATE_DIM..(r + 1) * FUTURE_STEPS * STATE_DIM]);
                let mut positions = absolute_positions(&states, start, STEP_PERIOD_S)?;
                positions.remove(0);
                samples.push(positions);
            }
            out.push(CaseSamples { samples });
        }
    }
    Ok(out)
}

fn distance(a: (f64, f64), b: (f64, f64)) -> f64 {
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

/// Scores the sampled futures of one case against its truth (see the module docs).
pub fn score_case(
    case: &SceneCase,
    futures: &CaseSamples,
    settings: &ScoringSettings,
) -> Result<CaseScores, HighwayEvalError> {
    let k = futures.samples.len();
    if k == 0 || futures.samples.iter().any(|s| s.len() != FUTURE_STEPS) {
        return Err(HighwayEvalError::Invalid("sampled futures have the wrong shape".into()));
    }
    let truth = &case.positions[CURRENT_STEP + 1..];
    if truth.len() != FUTURE_STEPS {
        return Err(HighwayEvalError::Invalid("case has the wrong number of positions".into()));
    }
    let present: Vec<usize> = (0..NUM_SURROUNDING).filter(|&i| case.present[i]).collect();
    // Car 0 is the centre, car 1 + i surrounding slot i; None when absent.
    let car = |p: &ScenePositions, c: usize| -> Option<(f64, f64)> {
        if c == 0 { Some((p.centre.s_m, p.centre.d_m)) } else { p.surrounding[c - 1].map(|q| (q.s_m, q.d_m)) }
    };
    let cars: Vec<usize> = std::iter::once(0).chain(present.iter().map(|i| i + 1)).collect();
    let mean_position = |c: usize, j: usize| -> Option<(f64, f64)> {
        let mut sum = (0.0, 0.0);
        for sample in &futures.samples {
            let p = car(&sample[j], c)?;
            sum = (sum.0 + p.0, sum.1 + p.1);
        }
        Some((sum.0 / k as f64, sum.1 / k as f64))
    };
    let missing = || HighwayEvalError::Invalid("a present car has no predicted or true position".into());

    let mut scores = CaseScores::zero(case.label);
    for (hi, &h) in HORIZONS_S.iter().enumerate() {
        let j = h * STEPS_PER_SECOND - 1;
        let predicted = mean_position(0, j).ok_or_else(missing)?;
        let actual = car(&truth[j], 0).ok_or_else(missing)?;
        scores.centre_m[hi] = distance(predicted, actual);
        scores.centre_longitudinal_m[hi] = (predicted.0 - actual.0).abs();
        scores.centre_lateral_m[hi] = (predicted.1 - actual.1).abs();
        let mut surrounding = 0.0;
        for &c in &cars[1..] {
            let p = mean_position(c, j).ok_or_else(missing)?;
            let t = car(&truth[j], c).ok_or_else(missing)?;
            surrounding += (p.0 - t.0).abs();
        }
        scores.surrounding_m[hi] = surrounding / (cars.len() - 1).max(1) as f64;
        let points: Vec<f64> = futures.samples.iter().flat_map(|s| [s[j].centre.s_m, s[j].centre.d_m]).collect();
        let kde = GaussianKde::fit_with_floor(&points, 2, BandwidthRule::Scott, settings.kde_floor_m)?;
        scores.centre_kde_nll[hi] = kde.nll(&[actual.0, actual.1])?;
    }

    // min over the first min_k samples: per car ADE/FDE of each sample.
    let min_k = settings.min_k.min(k);
    let mut ade = vec![vec![0.0; min_k]; cars.len()];
    let mut fde = vec![vec![0.0; min_k]; cars.len()];
    for (ci, &c) in cars.iter().enumerate() {
        for (si, sample) in futures.samples.iter().take(min_k).enumerate() {
            let mut sum = 0.0;
            for j in 0..FUTURE_STEPS {
                let p = car(&sample[j], c).ok_or_else(missing)?;
                let t = car(&truth[j], c).ok_or_else(missing)?;
                let e = distance(p, t);
                sum += e;
                if j == FUTURE_STEPS - 1 {
                    fde[ci][si] = e;
                }
            }
            ade[ci][si] = sum / FUTURE_STEPS as f64;
        }
    }
    let n_cars = cars.len() as f64;
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let joint =
        |m: &[Vec<f64>]| min(&(0..min_k).map(|s| m.iter().map(|c| c[s]).sum::<f64>() / n_cars).collect::<Vec<_>>());
    scores.min_ade_joint_m = joint(&ade);
    scores.min_fde_joint_m = joint(&fde);
    scores.min_ade_marginal_m = ade.iter().map(|c| min(c)).sum::<f64>() / n_cars;
    scores.min_fde_marginal_m = fde.iter().map(|c| min(c)).sum::<f64>() / n_cars;
    Ok(scores)
}

/// Samples and scores every case with one sampler and one seed.
pub fn score_cases(
    model: &str,
    sampler: &dyn ActionSampler,
    system: &dyn DynamicSystem,
    cases: &[SceneCase],
    settings: &ScoringSettings,
    seed: u64,
) -> Result<Vec<CaseScores>, HighwayEvalError> {
    settings.validate()?;
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, 0x4857_4556));
    let futures = sample_futures(sampler, system, cases, settings.samples, &mut rng)?;
    let mut out = Vec::with_capacity(cases.len());
    for (i, (case, f)) in cases.iter().zip(&futures).enumerate() {
        let s = score_case(case, f, settings)?;
        let finite = s.centre_m.iter().chain(&s.surrounding_m).chain(&s.centre_kde_nll).all(|v| v.is_finite())
            && s.min_ade_joint_m.is_finite()
            && s.min_ade_marginal_m.is_finite();
        if !finite {
            return Err(HighwayEvalError::NonFinite { model: model.to_string(), case: i });
        }
        out.push(s);
    }
    Ok(out)
}

/// Errors of the first predicted action (the mean of `k` draws) against the
/// true next action, per action part, averaged over cases: a diagnostic of the
/// one-step accuracy that the rollout errors build on.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct OneStepScores {
    /// Cases scored.
    pub cases: usize,
    /// Centre car's lateral offset (m).
    pub centre_lateral_m: f64,
    /// Centre car's velocity (m/s).
    pub centre_velocity_mps: f64,
    /// Velocities of the present surrounding cars (m/s).
    pub surrounding_velocity_mps: f64,
}

/// One-step errors of a sampler on the first prediction step of each case.
pub fn one_step_scores(
    sampler: &dyn ActionSampler,
    cases: &[SceneCase],
    k: usize,
    seed: u64,
) -> Result<OneStepScores, HighwayEvalError> {
    if k == 0 || cases.is_empty() {
        return Err(HighwayEvalError::Invalid("one-step scores need cases and at least one draw".into()));
    }
    if sampler.state_dim() != STATE_DIM || sampler.action_dim() != ACTION_DIM {
        return Err(HighwayEvalError::Invalid("the sampler is not a six-car scene model".into()));
    }
    let h = sampler.history_len();
    let mut histories = Vec::with_capacity(cases.len() * k * h * STATE_DIM);
    for case in cases {
        let history = case_history(case, h)?;
        for _ in 0..k {
            histories.extend_from_slice(history);
        }
    }
    let rows = cases.len() * k;
    let mut actions = vec![0.0f32; rows * ACTION_DIM];
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, 0x4f4e_4553));
    sampler.sample_actions(&histories, rows, &mut rng, &mut actions)?;
    let mut out = OneStepScores { cases: cases.len(), ..OneStepScores::default() };
    let mut surrounding_count = 0usize;
    for (ci, case) in cases.iter().enumerate() {
        let truth = case.action(CURRENT_STEP);
        let mean = |j: usize| (0..k).map(|r| f64::from(actions[(ci * k + r) * ACTION_DIM + j])).sum::<f64>() / k as f64;
        out.centre_lateral_m +=
            (mean(ACTION_CENTRE_LATERAL_OFFSET) - f64::from(truth[ACTION_CENTRE_LATERAL_OFFSET])).abs();
        out.centre_velocity_mps += (mean(ACTION_CENTRE_VELOCITY) - f64::from(truth[ACTION_CENTRE_VELOCITY])).abs();
        for slot in (0..NUM_SURROUNDING).filter(|&i| case.present[i]) {
            let j = ACTION_SURROUNDING_VELOCITY[slot];
            out.surrounding_velocity_mps += (mean(j) - f64::from(truth[j])).abs();
            surrounding_count += 1;
        }
    }
    let n = cases.len() as f64;
    out.centre_lateral_m /= n;
    out.centre_velocity_mps /= n;
    out.surrounding_velocity_mps /= surrounding_count.max(1) as f64;
    if ![out.centre_lateral_m, out.centre_velocity_mps, out.surrounding_velocity_mps].iter().all(|v| v.is_finite()) {
        return Err(HighwayEvalError::NonFinite { model: "one-step".into(), case: 0 });
    }
    Ok(out)
}

/// Level of the bootstrap intervals.
pub const INTERVAL_LEVEL: f64 = 0.95;

/// Below this many recordings a bootstrap interval that resamples them is
/// flagged as unreliable (a percentile bootstrap over a handful of groups can
/// even collapse to a point).
pub const FEW_RECORDINGS: usize = 10;

/// Bootstrap resamples of the paired differences (enough that the interval
/// ends move by about 0.01 m between resampling seeds).
pub const DEFAULT_BOOTSTRAP_RESAMPLES: usize = 20_000;

/// The paired difference `column − reference` of one error at one horizon,
/// over the cases of a group (each case's error is first averaged over seeds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairedDifference {
    /// Mean difference (m); negative means the column is closer to the truth.
    pub mean: f64,
    /// Lower end of the bootstrap interval (m).
    pub lower: f64,
    /// Upper end of the bootstrap interval (m).
    pub upper: f64,
    /// Cases where the column's error is smaller.
    pub wins: usize,
    /// Cases compared.
    pub cases: usize,
    /// Recordings those cases come from (the bootstrap resamples these).
    pub clusters: usize,
}

/// Per-case differences `a − b` of `error` over the cases of `group`, with each
/// case's error averaged over seeds first; `a` and `b` hold one score list per
/// seed, in the same case order, and `clusters` one group id per case (its
/// recording, see [`case_clusters`]). Returns the differences and their
/// cases' group ids.
pub fn paired_case_differences(
    a: &[Vec<CaseScores>],
    b: &[Vec<CaseScores>],
    clusters: &[usize],
    group: CaseGroup,
    error: impl Fn(&CaseScores) -> f64,
) -> Result<(Vec<f64>, Vec<usize>), HighwayEvalError> {
    let (Some(first), Some(other)) = (a.first(), b.first()) else {
        return Err(HighwayEvalError::Invalid("paired differences need at least one seed".into()));
    };
    if a.iter().chain(b).any(|seed| seed.len() != first.len())
        || other.len() != first.len()
        || clusters.len() != first.len()
    {
        return Err(HighwayEvalError::Invalid("paired differences need the same cases in every list".into()));
    }
    let seed_mean =
        |lists: &[Vec<CaseScores>], i: usize| lists.iter().map(|l| error(&l[i])).sum::<f64>() / lists.len() as f64;
    let (mut out, mut ids) = (Vec::new(), Vec::new());
    for i in 0..first.len() {
        if first[i].label != other[i].label {
            return Err(HighwayEvalError::Invalid(format!("case {i} has different labels in the two lists")));
        }
        if group.contains(first[i].label) {
            out.push(seed_mean(a, i) - seed_mean(b, i));
            ids.push(clusters[i]);
        }
    }
    Ok((out, ids))
}

/// One group id per case: cases of the same recording (real window or
/// simulation run) share one, because their errors are correlated.
pub fn case_clusters(cases: &[SceneCase]) -> Vec<usize> {
    let mut names: Vec<&str> = Vec::new();
    cases
        .iter()
        .map(|c| match names.iter().position(|n| *n == c.recording) {
            Some(i) => i,
            None => {
                names.push(&c.recording);
                names.len() - 1
            }
        })
        .collect()
}

/// Mean, cluster-bootstrap interval (resampling recordings, see
/// [`bootstrap_cluster_mean_interval`]) and win count of per-case
/// differences; `None` for no cases.
pub fn summarize_differences(
    (differences, clusters): &(Vec<f64>, Vec<usize>),
    resamples: usize,
    seed: u64,
) -> Result<Option<PairedDifference>, HighwayEvalError> {
    if differences.is_empty() {
        return Ok(None);
    }
    let (mean, lower, upper) = bootstrap_cluster_mean_interval(differences, clusters, resamples, INTERVAL_LEVEL, seed)
        .map_err(|e| HighwayEvalError::Invalid(format!("bootstrap: {e}")))?;
    let wins = differences.iter().filter(|&&d| d < 0.0).count();
    let mut groups = clusters.clone();
    groups.sort_unstable();
    groups.dedup();
    Ok(Some(PairedDifference { mean, lower, upper, wins, cases: differences.len(), clusters: groups.len() }))
}

/// A model's group scores for each evaluation seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelScores {
    /// Column name (e.g. "Proposed", "CAM").
    pub name: String,
    /// Per seed: the scores of each group that has cases.
    pub per_seed: Vec<BTreeMap<CaseGroup, GroupScores>>,
    /// Per seed: every case's scores, in case order (for paired comparisons;
    /// not stored in `scores.json`).
    #[serde(skip)]
    pub per_seed_cases: Vec<Vec<CaseScores>>,
}

/// Scores one model over several seeds. `samplers` holds one sampler used for
/// every seed, or one per seed (e.g. baselines trained with each seed).
pub fn score_model(
    name: &str,
    samplers: &[&dyn ActionSampler],
    system: &dyn DynamicSystem,
    cases: &[SceneCase],
    settings: &ScoringSettings,
    seeds: &[u64],
) -> Result<ModelScores, HighwayEvalError> {
    if seeds.is_empty() || samplers.is_empty() || (samplers.len() != 1 && samplers.len() != seeds.len()) {
        return Err(HighwayEvalError::Invalid(format!(
            "model '{name}': {} samplers for {} seeds (need 1 or one per seed)",
            samplers.len(),
            seeds.len()
        )));
    }
    let mut per_seed = Vec::with_capacity(seeds.len());
    let mut per_seed_cases = Vec::with_capacity(seeds.len());
    for (i, &seed) in seeds.iter().enumerate() {
        let sampler = samplers[if samplers.len() == 1 { 0 } else { i }];
        let scores = score_cases(name, sampler, system, cases, settings, seed)?;
        per_seed.push(CaseGroup::ALL.iter().filter_map(|&g| GroupScores::of(&scores, g).map(|s| (g, s))).collect());
        per_seed_cases.push(scores);
    }
    Ok(ModelScores { name: name.to_string(), per_seed, per_seed_cases })
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = values.iter().sum::<f64>() / n;
    let std = if values.len() < 2 {
        0.0
    } else {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    };
    (mean, std)
}

impl ModelScores {
    /// Mean and spread over seeds of one statistic of a group; `None` when the
    /// group has no cases.
    pub fn stat(&self, group: CaseGroup, f: impl Fn(&GroupScores) -> f64) -> Option<(f64, f64)> {
        let values: Vec<f64> = self.per_seed.iter().filter_map(|m| m.get(&group)).map(&f).collect();
        (!values.is_empty()).then(|| mean_std(&values))
    }

    /// Cases in a group (0 when absent).
    pub fn cases(&self, group: CaseGroup) -> usize {
        self.per_seed.first().and_then(|m| m.get(&group)).map_or(0, |g| g.cases)
    }
}

fn cell((mean, std): (f64, f64), bold: bool, seeds: usize) -> String {
    let value = if seeds > 1 { format!("{mean:.2} ± {std:.2}") } else { format!("{mean:.2}") };
    if bold { format!("**{value}**") } else { value }
}

/// Index of the smallest mean (ties: first), over the models that have a value.
fn best(values: &[Option<(f64, f64)>]) -> Option<usize> {
    values
        .iter()
        .enumerate()
        .filter_map(|(i, v)| v.map(|(m, _)| (i, m)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

/// A per-horizon statistic of a group.
pub type HorizonStat = fn(&GroupScores) -> [f64; 5];

/// Table I layout: one row per group and horizon, one column per model with
/// `centre / surrounding` (mean ± spread over seeds); the best mean of each
/// part in a row is bold.
pub fn table_one(
    models: &[ModelScores],
    groups: &[CaseGroup],
    centre: HorizonStat,
    surrounding: HorizonStat,
) -> String {
    let mut out = String::new();
    let _ = write!(out, "| Cases | Horizon (s) |");
    for m in models {
        let _ = write!(out, " {} (m) |", m.name);
    }
    out.push_str("\n|---|---|");
    out.push_str(&"---|".repeat(models.len()));
    out.push('\n');
    for &group in groups {
        let cases = models.first().map_or(0, |m| m.cases(group));
        if cases == 0 {
            continue;
        }
        for (hi, h) in HORIZONS_S.iter().enumerate() {
            let c: Vec<_> = models.iter().map(|m| m.stat(group, |g| centre(g)[hi])).collect();
            let s: Vec<_> = models.iter().map(|m| m.stat(group, |g| surrounding(g)[hi])).collect();
            let (bc, bs) = (best(&c), best(&s));
            let label = if hi == 0 { format!("{} ({cases} cases)", group.name()) } else { String::new() };
            let _ = write!(out, "| {label} | {h}.0 |");
            for (i, m) in models.iter().enumerate() {
                let seeds = m.per_seed.len();
                match (c[i], s[i]) {
                    (Some(cv), Some(sv)) => {
                        let _ =
                            write!(out, " {} / {} |", cell(cv, bc == Some(i), seeds), cell(sv, bs == Some(i), seeds));
                    }
                    _ => out.push_str(" – |"),
                }
            }
            out.push('\n');
        }
    }
    out
}

/// One row per group and horizon for a single per-horizon statistic.
pub fn horizon_table(models: &[ModelScores], groups: &[CaseGroup], stat: HorizonStat, unit: &str) -> String {
    let mut out = String::from("| Cases | Horizon (s) |");
    for m in models {
        let _ = write!(out, " {} ({unit}) |", m.name);
    }
    out.push_str("\n|---|---|");
    out.push_str(&"---|".repeat(models.len()));
    out.push('\n');
    for &group in groups {
        let cases = models.first().map_or(0, |m| m.cases(group));
        if cases == 0 {
            continue;
        }
        for (hi, h) in HORIZONS_S.iter().enumerate() {
            let v: Vec<_> = models.iter().map(|m| m.stat(group, |g| stat(g)[hi])).collect();
            let b = best(&v);
            let label = if hi == 0 { format!("{} ({cases} cases)", group.name()) } else { String::new() };
            let _ = write!(out, "| {label} | {h}.0 |");
            for (i, m) in models.iter().enumerate() {
                match v[i] {
                    Some(x) => {
                        let _ = write!(out, " {} |", cell(x, b == Some(i), m.per_seed.len()));
                    }
                    None => out.push_str(" – |"),
                }
            }
            out.push('\n');
        }
    }
    out
}

/// minADE / minFDE (joint and marginal) per group, one row per model.
pub fn min_ade_table(models: &[ModelScores], groups: &[CaseGroup]) -> String {
    let mut out = String::from(
        "| Cases | Model | minADE joint (m) | minFDE joint (m) | minADE marginal (m) | minFDE marginal (m) |\n|---|---|---|---|---|---|\n",
    );
    let stats: [fn(&GroupScores) -> f64; 4] =
        [|g| g.min_ade_joint_m, |g| g.min_fde_joint_m, |g| g.min_ade_marginal_m, |g| g.min_fde_marginal_m];
    for &group in groups {
        let cases = models.first().map_or(0, |m| m.cases(group));
        if cases == 0 {
            continue;
        }
        let columns: Vec<Vec<_>> = stats.iter().map(|f| models.iter().map(|m| m.stat(group, f)).collect()).collect();
        let bests: Vec<_> = columns.iter().map(|c| best(c)).collect();
        for (i, m) in models.iter().enumerate() {
            let label = if i == 0 { format!("{} ({cases} cases)", group.name()) } else { String::new() };
            let _ = write!(out, "| {label} | {} |", m.name);
            for (c, b) in columns.iter().zip(&bests) {
                match c[i] {
                    Some(x) => {
                        let _ = write!(out, " {} |", cell(x, *b == Some(i), m.per_seed.len()));
                    }
                    None => out.push_str(" – |"),
                }
            }
            out.push('\n');
        }
    }
    out
}

/// For each group and horizon, whether model `a` has a lower mean than model
/// `b` in both the centre and the surrounding MAE: `(group, horizon, centre
/// holds, surrounding holds)`.
pub fn beats(a: &ModelScores, b: &ModelScores, groups: &[CaseGroup]) -> Vec<(CaseGroup, usize, bool, bool)> {
    let mut out = Vec::new();
    for &group in groups {
        for (hi, &h) in HORIZONS_S.iter().enumerate() {
            let lower = |f: &dyn Fn(&GroupScores) -> f64| match (a.stat(group, f), b.stat(group, f)) {
                (Some((x, _)), Some((y, _))) => Some(x < y),
                _ => None,
            };
            if let (Some(c), Some(s)) = (lower(&|g| g.centre_mae_m[hi]), lower(&|g| g.surrounding_mae_m[hi])) {
                out.push((group, h, c, s));
            }
        }
    }
    out
}

/// Evenly spaced lane-keeping subset plus every lane change, in original order.
pub fn subsample_lane_keeping(cases: &[SceneCase], keep: usize) -> Vec<SceneCase> {
    let lk: Vec<usize> = (0..cases.len()).filter(|&i| cases[i].label == Manoeuvre::LaneKeeping).collect();
    let chosen: Vec<usize> = if lk.len() <= keep { lk } else { (0..keep).map(|j| lk[j * lk.len() / keep]).collect() };
    cases
        .iter()
        .enumerate()
        .filter(|(i, c)| c.label != Manoeuvre::LaneKeeping || chosen.binary_search(i).is_ok())
        .map(|(_, c)| c.clone())
        .collect()
}

/// Name of [`RolloutSelection`] in `TrainSettings::select_by`.
pub const ROLLOUT_SELECTION: &str = "highway-rollout-mae";

/// Seed of the sample draws of [`RolloutSelection`] (fixed, so that evaluations
/// compare and a resumed run picks the same snapshot).
pub const SELECTION_SEED: u64 = 1001;

/// Model selection by the Table I errors on validation cases: every lane-change
/// case and an evenly spaced subset of the lane-keeping ones are rolled out 5 s
/// (the study's rollout and scoring, with fewer samples), and the score is the
/// mean over the two case types (each type counts half, however few lane
/// changes there are) of the mean over horizons 1-5 s of the centre and the
/// surrounding MAE. One-step accuracy, the trainer's default, need not predict
/// how a scene model drifts over 25 steps.
pub struct RolloutSelection {
    system: HighwayScene,
    cases: Vec<SceneCase>,
    settings: ScoringSettings,
}

impl RolloutSelection {
    /// The score on `validation` (all lane changes and at most `lane_keeping`
    /// lane-keeping cases), with `samples` futures per case for the point prediction.
    pub fn new(validation: &[SceneCase], lane_keeping: usize, samples: usize) -> Result<Self, HighwayEvalError> {
        let cases = subsample_lane_keeping(validation, lane_keeping);
        if cases.is_empty() {
            return Err(HighwayEvalError::Invalid("rollout selection needs at least one validation case".into()));
        }
        let settings =
            ScoringSettings { samples, min_k: samples.min(ScoringSettings::default().min_k), ..Default::default() };
        settings.validate()?;
        Ok(Self { system: HighwayScene::new(), cases, settings })
    }

    /// Number of cases scored at each evaluation.
    pub fn cases(&self) -> usize {
        self.cases.len()
    }

    /// The score of a sampler (see the type's docs), lower is better.
    pub fn score_sampler(&self, sampler: &dyn ActionSampler) -> Result<f64, HighwayEvalError> {
        let scores = score_cases("selection", sampler, &self.system, &self.cases, &self.settings, SELECTION_SEED)?;
        let groups: Vec<GroupScores> = [CaseGroup::LaneKeeping, CaseGroup::LaneChange]
            .into_iter()
            .filter_map(|g| GroupScores::of(&scores, g))
            .collect();
        let per_group = |g: &GroupScores| {
            (0..HORIZONS_S.len()).map(|h| 0.5 * (g.centre_mae_m[h] + g.surrounding_mae_m[h])).sum::<f64>()
                / HORIZONS_S.len() as f64
        };
        Ok(groups.iter().map(per_group).sum::<f64>() / groups.len() as f64)
    }
}

impl gantrack_learn::train::trainer::SelectionScore for RolloutSelection {
    fn name(&self) -> &str {
        ROLLOUT_SELECTION
    }

    fn score(&self, predictor: &gantrack_infer::rollout::Predictor) -> Result<f64, String> {
        self.score_sampler(predictor).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::highway::{
        CASE_STEPS, STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY, STATE_PRESENT, STATE_SURROUNDING_VELOCITY,
    };
    use gantrack_highway::scenes::CarPosition;
    use rand::Rng;

    /// Keeps every velocity and the lateral offset of the last state, plus
    /// optional uniform jitter in `[-jitter, jitter]` on the centre velocity.
    struct ConstantVelocity {
        jitter: f32,
    }

    impl ActionSampler for ConstantVelocity {
        fn history_len(&self) -> usize {
            3
        }
        fn state_dim(&self) -> usize {
            STATE_DIM
        }
        fn action_dim(&self) -> usize {
            ACTION_DIM
        }
        fn sample_actions(
            &self,
            histories: &[f32],
            rows: usize,
            rng: &mut StdRng,
            out: &mut [f32],
        ) -> Result<(), RolloutError> {
            for r in 0..rows {
                let last = &histories[(r * 3 + 2) * STATE_DIM..(r * 3 + 3) * STATE_DIM];
                let a = &mut out[r * ACTION_DIM..(r + 1) * ACTION_DIM];
                a[ACTION_CENTRE_LATERAL_OFFSET] = last[STATE_CENTRE_LATERAL_OFFSET];
                a[ACTION_CENTRE_VELOCITY] =
                    last[STATE_CENTRE_VELOCITY] + self.jitter * (rng.random::<f32>() * 2.0 - 1.0);
                for i in 0..NUM_SURROUNDING {
                    a[ACTION_SURROUNDING_VELOCITY[i]] = last[STATE_SURROUNDING_VELOCITY[i]];
                }
            }
            Ok(())
        }
    }

    /// A case where every car drives at a constant speed (the centre at `v_c`,
    /// slot i at `v_c + i`), so the true future is known in closed form.
    fn constant_speed_case(label: Manoeuvre, v_c: f64) -> SceneCase {
        let dt = STEP_PERIOD_S;
        let mut states = Vec::new();
        let mut positions = Vec::new();
        for k in 0..CASE_STEPS {
            let t = k as f64 * dt;
            let centre = CarPosition { s_m: 100.0 + v_c * t, d_m: 5.0 };
            let mut state = [0.0f32; STATE_DIM];
            state[STATE_CENTRE_VELOCITY] = v_c as f32;
            let mut surrounding = [None; NUM_SURROUNDING];
            for i in 0..NUM_SURROUNDING {
                let v = v_c + i as f64;
                let s = 120.0 + 10.0 * i as f64 + v * t;
                state[i] = (s - centre.s_m) as f32;
                state[5 + i] = 0.0;
                state[STATE_SURROUNDING_VELOCITY[i]] = v as f32;
                state[STATE_PRESENT[i]] = 1.0;
                surrounding[i] = Some(CarPosition { s_m: s, d_m: 5.0 });
            }
            states.extend_from_slice(&state);
            positions.push(ScenePositions { centre, surrounding });
        }
        SceneCase {
            recording: "synthetic".into(),
            centre_vehicle_id: 1,
            start_frame: 0,
            frames_per_step: 2,
            label,
            lane_change_step: None,
            start_lane: 2,
            lane_centre_d_m: 5.0,
            neighbour_ids: [Some(2), Some(3), Some(4), Some(5), Some(6)],
            present: [true; NUM_SURROUNDING],
            surrounding_lane_change: false,
            states,
            positions,
        }
    }

    fn case_scores(label: Manoeuvre, centre: f64) -> CaseScores {
        CaseScores { centre_m: [centre; 5], surrounding_m: [1.0; 5], ..CaseScores::zero(label) }
    }

    #[test]
    fn paired_differences_average_seeds_per_case_and_keep_the_group() {
        let lk = Manoeuvre::LaneKeeping;
        let lc = Manoeuvre::LaneChangeLeft;
        let a =
            vec![vec![case_scores(lk, 1.0), case_scores(lc, 2.0)], vec![case_scores(lk, 3.0), case_scores(lc, 4.0)]];
        let b = vec![vec![case_scores(lk, 1.5), case_scores(lc, 1.0)]];
        let clusters = [7, 9];
        let d = paired_case_differences(&a, &b, &clusters, CaseGroup::LaneKeeping, |c| c.centre_m[0]).unwrap();
        assert_eq!(d, (vec![2.0 - 1.5], vec![7]));
        let d = paired_case_differences(&a, &b, &clusters, CaseGroup::LaneChange, |c| c.centre_m[0]).unwrap();
        assert_eq!(d, (vec![3.0 - 1.0], vec![9]));
        let s = summarize_differences(&(vec![-1.0, -2.0, 0.5], vec![0, 0, 1]), 200, 1).unwrap().unwrap();
        assert_eq!((s.wins, s.cases, s.clusters), (2, 3, 2));
        assert!((s.mean + 2.5 / 3.0).abs() < 1e-12 && s.lower <= s.mean && s.mean <= s.upper);
        assert!(summarize_differences(&(vec![], vec![]), 10, 1).unwrap().is_none());
        // Mismatched case lists are an error, not a silent truncation.
        let short = vec![vec![case_scores(lk, 1.0)]];
        assert!(paired_case_differences(&a, &short, &clusters, CaseGroup::LaneKeeping, |c| c.centre_m[0]).is_err());
        assert!(paired_case_differences(&a, &b, &clusters[..1], CaseGroup::LaneKeeping, |c| c.centre_m[0]).is_err());
        let swapped = vec![vec![case_scores(lc, 1.0), case_scores(lk, 1.0)]];
        assert!(paired_case_differences(&a, &swapped, &clusters, CaseGroup::LaneKeeping, |c| c.centre_m[0]).is_err());
    }

    #[test]
    fn cases_of_one_recording_share_a_cluster() {
        let case = |recording: &str| SceneCase {
            recording: recording.into(),
            ..constant_speed_case(Manoeuvre::LaneKeeping, 20.0)
        };
        assert_eq!(case_clusters(&[case("b"), case("a"), case("b"), case("c")]), vec![0, 1, 0, 2]);
    }

    #[test]
    fn an_exact_model_scores_zero_and_a_biased_one_scores_its_bias() {
        let system = HighwayScene::new();
        let case = constant_speed_case(Manoeuvre::LaneKeeping, 20.0);
        let settings = ScoringSettings { samples: 4, min_k: 2, kde_floor_m: 0.1 };
        let exact =
            score_cases("cv", &ConstantVelocity { jitter: 0.0 }, &system, std::slice::from_ref(&case), &settings, 1)
                .unwrap();
        let s = exact[0];
        for h in 0..5 {
            assert!(s.centre_m[h] < 1e-3, "{:?}", s.centre_m);
            assert!(s.surrounding_m[h] < 1e-3);
        }
        assert!(s.min_ade_joint_m < 1e-3 && s.min_fde_marginal_m < 1e-3);
        // A deterministic exact prediction: KDE at the floor, NLL = -ln N(0; 0, 0.1²) in 2-D.
        let expected_nll = (2.0 * std::f64::consts::PI * 0.01).ln();
        assert!((s.centre_kde_nll[0] - expected_nll).abs() < 1e-3, "{} vs {expected_nll}", s.centre_kde_nll[0]);

        // The true centre is 1 m/s faster than the state says from the last history
        // step on: the constant-velocity model lags by 1 m per second of horizon.
        let mut shifted = case.clone();
        for (k, p) in shifted.positions.iter_mut().enumerate().skip(CURRENT_STEP + 1) {
            p.centre.s_m += (k - CURRENT_STEP) as f64 * STEP_PERIOD_S;
        }
        let biased = score_cases("cv", &ConstantVelocity { jitter: 0.0 }, &system, &[shifted], &settings, 1).unwrap();
        for (hi, h) in HORIZONS_S.iter().enumerate() {
            assert!((biased[0].centre_m[hi] - *h as f64).abs() < 1e-3, "{:?}", biased[0].centre_m);
            assert!((biased[0].centre_longitudinal_m[hi] - *h as f64).abs() < 1e-3);
            assert!(biased[0].centre_lateral_m[hi] < 1e-6);
            assert!(biased[0].surrounding_m[hi] < 1e-3, "surrounding positions do not depend on the centre");
        }
        // Final displacement of the centre is 5 m; joint min averages over six cars.
        assert!((biased[0].min_fde_joint_m - 5.0 / 6.0).abs() < 1e-3);
        assert!((biased[0].min_fde_marginal_m - 5.0 / 6.0).abs() < 1e-3);
    }

    /// The rollout selection weights lane keeping and lane change equally, however
    /// many cases each has, and keeps every lane change when it subsamples.
    #[test]
    fn rollout_selection_averages_the_two_case_types_equally() {
        let exact = |v| constant_speed_case(Manoeuvre::LaneKeeping, v);
        // A lane change whose true centre is 1 m/s faster from the last history
        // step on: the constant-velocity sampler lags h metres at horizon h s.
        let mut lagging = constant_speed_case(Manoeuvre::LaneChangeRight, 22.0);
        for (k, p) in lagging.positions.iter_mut().enumerate().skip(CURRENT_STEP + 1) {
            p.centre.s_m += (k - CURRENT_STEP) as f64 * STEP_PERIOD_S;
        }
        let sampler = ConstantVelocity { jitter: 0.0 };
        let cases = [exact(18.0), lagging, exact(20.0), exact(24.0)];
        let all = RolloutSelection::new(&cases, 10, 2).unwrap();
        assert_eq!(all.cases(), 4);
        // Lane keeping 0; lane change mean over h of (h + 0) / 2 = 1.5; half each.
        let score = all.score_sampler(&sampler).unwrap();
        assert!((score - 0.75).abs() < 1e-3, "{score}");
        let one_lane_keeping = RolloutSelection::new(&cases, 1, 2).unwrap();
        assert_eq!(one_lane_keeping.cases(), 2);
        assert!((one_lane_keeping.score_sampler(&sampler).unwrap() - score).abs() < 1e-9);
        let only_lane_keeping = RolloutSelection::new(&[exact(18.0), exact(20.0)], 10, 2).unwrap();
        assert!(only_lane_keeping.score_sampler(&sampler).unwrap() < 1e-3);
        assert!(RolloutSelection::new(&[], 10, 2).is_err());
        assert!(RolloutSelection::new(&cases, 10, 0).is_err());
    }

    #[test]
    fn sampling_noise_spreads_the_samples_and_min_over_samples_is_no_worse_than_the_mean() {
        let system = HighwayScene::new();
        let cases =
            [constant_speed_case(Manoeuvre::LaneKeeping, 15.0), constant_speed_case(Manoeuvre::LaneChangeLeft, 25.0)];
        let settings = ScoringSettings { samples: 50, min_k: 50, kde_floor_m: 0.01 };
        let noisy = ConstantVelocity { jitter: 2.0 };
        let scores = score_cases("noisy", &noisy, &system, &cases, &settings, 3).unwrap();
        let mut rng = StdRng::seed_from_u64(0);
        let futures = sample_futures(&noisy, &system, &cases[..1], 50, &mut rng).unwrap();
        let last: Vec<f64> = futures[0].samples.iter().map(|s| s[FUTURE_STEPS - 1].centre.s_m).collect();
        let (_, spread) = mean_std(&last);
        assert!(spread > 0.5, "spread {spread}");
        for s in &scores {
            // The best of 50 samples is at least as close at the end as their mean (centre).
            assert!(s.min_fde_marginal_m <= s.min_fde_joint_m + 1e-12);
        }
        let model = ModelScores {
            name: "noisy".into(),
            per_seed: vec![
                CaseGroup::ALL.iter().filter_map(|&g| GroupScores::of(&scores, g).map(|x| (g, x))).collect(),
            ],
            per_seed_cases: vec![scores.clone()],
        };
        assert_eq!(model.cases(CaseGroup::LaneKeeping), 1);
        assert_eq!(model.cases(CaseGroup::LaneChange), 1);
        assert_eq!(model.cases(CaseGroup::LaneChangeRight), 0);
    }

    #[test]
    fn one_step_scores_measure_the_first_action_error_per_part() {
        let case = constant_speed_case(Manoeuvre::LaneKeeping, 20.0);
        let exact = one_step_scores(&ConstantVelocity { jitter: 0.0 }, std::slice::from_ref(&case), 3, 1).unwrap();
        assert!(
            exact.centre_velocity_mps < 1e-6 && exact.surrounding_velocity_mps < 1e-6 && exact.centre_lateral_m < 1e-6
        );
        // Truth 0.5 m/s faster for the centre from the first prediction step on.
        let mut faster = case.clone();
        let next = CURRENT_STEP + 1;
        faster.states[next * STATE_DIM + STATE_CENTRE_VELOCITY] += 0.5;
        let biased = one_step_scores(&ConstantVelocity { jitter: 0.0 }, &[faster], 3, 1).unwrap();
        assert!((biased.centre_velocity_mps - 0.5).abs() < 1e-5);
        assert!(biased.surrounding_velocity_mps < 1e-6);
        assert!(one_step_scores(&ConstantVelocity { jitter: 0.0 }, &[], 3, 1).is_err());
    }

    #[test]
    fn group_scores_average_and_rms_over_cases() {
        let base = CaseScores {
            centre_m: [1.0; 5],
            centre_longitudinal_m: [1.0; 5],
            surrounding_m: [2.0; 5],
            min_ade_joint_m: 1.0,
            min_fde_joint_m: 1.0,
            min_ade_marginal_m: 1.0,
            min_fde_marginal_m: 1.0,
            ..CaseScores::zero(Manoeuvre::LaneKeeping)
        };
        let other = CaseScores { centre_m: [3.0; 5], label: Manoeuvre::LaneKeeping, ..base };
        let lc = CaseScores { label: Manoeuvre::LaneChangeRight, ..base };
        let g = GroupScores::of(&[base, other, lc], CaseGroup::LaneKeeping).unwrap();
        assert_eq!(g.cases, 2);
        assert!((g.centre_mae_m[0] - 2.0).abs() < 1e-12);
        assert!((g.centre_rmse_m[0] - 5.0f64.sqrt()).abs() < 1e-12);
        assert!(GroupScores::of(&[base], CaseGroup::LaneChange).is_none());
        assert_eq!(GroupScores::of(&[lc], CaseGroup::LaneChange).unwrap().cases, 1);
    }

    #[test]
    fn tables_bold_the_best_mean_and_show_the_spread() {
        let group = |c: f64, s: f64| GroupScores {
            cases: 3,
            centre_mae_m: [c; 5],
            surrounding_mae_m: [s; 5],
            ..Default::default()
        };
        let model = |name: &str, seeds: &[(f64, f64)]| ModelScores {
            name: name.into(),
            per_seed: seeds.iter().map(|&(c, s)| BTreeMap::from([(CaseGroup::LaneKeeping, group(c, s))])).collect(),
            per_seed_cases: Vec::new(),
        };
        let a = model("A", &[(1.0, 3.0), (1.2, 3.0)]);
        let b = model("B", &[(2.0, 1.0), (2.0, 1.0)]);
        let table = table_one(
            &[a.clone(), b.clone()],
            &[CaseGroup::LaneKeeping, CaseGroup::LaneChange],
            |g| g.centre_mae_m,
            |g| g.surrounding_mae_m,
        );
        assert!(table.contains("**1.10 ± 0.14** / 3.00 ± 0.00"), "{table}");
        assert!(table.contains("2.00 ± 0.00 / **1.00 ± 0.00**"), "{table}");
        assert!(!table.contains("Lane change"), "groups without cases are left out");
        assert_eq!(table.lines().count(), 2 + 5);
        let verdict = beats(&a, &b, &[CaseGroup::LaneKeeping]);
        assert_eq!(verdict.len(), 5);
        assert!(verdict.iter().all(|&(_, _, c, s)| c && !s));
    }

    #[test]
    fn bad_settings_and_shapes_are_rejected() {
        let system = HighwayScene::new();
        let case = constant_speed_case(Manoeuvre::LaneKeeping, 20.0);
        let cv = ConstantVelocity { jitter: 0.0 };
        let bad = ScoringSettings { samples: 4, min_k: 5, kde_floor_m: 0.1 };
        assert!(score_cases("cv", &cv, &system, std::slice::from_ref(&case), &bad, 1).is_err());
        let mut short = case;
        short.states.truncate(STATE_DIM);
        assert!(score_cases("cv", &cv, &system, &[short], &ScoringSettings::default(), 1).is_err());
        assert!(score_model("cv", &[&cv, &cv], &system, &[], &ScoringSettings::default(), &[1, 2, 3]).is_err());
    }
}
