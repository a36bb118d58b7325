//! Calibrated predictive spread: a per-step, per-component factor that widens
//! (or narrows) every sampled future's deviation from the samples' per-step
//! centre, fitted by split conformal prediction on validation data and stored
//! in the model card ([`super::ModelCard::calibration`]). Protocol-free.
//!
//! # What a factor does
//! For a set of `K` sampled futures `[K, horizon, S]` and one step `t` and
//! component `c`, let `u = T(x)` be each sample's value in the component's
//! scaling space `T` ([`ScaleSpace`]: the identity, or `ln` for positive
//! quantities) and `m` the median of the `u` (the Hyndman-Fan type 1 quantile,
//! the same rule the service's summary quantiles use). Calibration replaces each
//! sample by `T⁻¹(m + f[t][c] (u - m))`. The map is increasing, so every
//! quantile of the calibrated set is the map of the same quantile of the raw set:
//! the median is unchanged and the central band `[q_lo, q_hi]` becomes
//! `T⁻¹(m + f (T(q_lo) - m)) .. T⁻¹(m + f (T(q_hi) - m))`. In log space a positive
//! quantity stays positive whatever the factor.
//!
//! # How a factor is fitted (split conformal)
//! On each validation example (a history, `K` sampled futures, the true future)
//! the score of step `t`, component `c` is the factor the central `level` band
//! would have needed to hold the truth `y`: `(T(y) - m) / (T(q_hi) - m)` above the
//! median, `(m - T(y)) / (m - T(q_lo))` below (0 at the median, infinite for a
//! band of zero width). With `n` scores the factor is the `⌈(n + 1) level⌉`-th
//! smallest, so on exchangeable new examples the calibrated band holds the truth
//! with probability at least `level` (and, the scores being continuous, at most
//! `level + 1 / (n + 1)`). Every step and component gets its own factor; steps
//! beyond the fitted horizon use the last fitted step's factor
//! ([`BeyondHorizon::HoldLast`]), which the calibration report does not verify.
//!
//! Components can be left alone ([`ScaleSpace::Unscaled`], e.g. presence flags)
//! or scaled only in the samples where a presence flag is set
//! ([`ComponentRule::present_flag`]): an absent neighbour keeps the model's
//! placeholder values and is not scored.

use serde::{Deserialize, Serialize};

use crate::stats::weighted_quantiles;

/// Invalid calibration data or a calibration that does not fit the samples.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// Shapes do not match (samples, horizon, components).
    #[error("calibration shape: {0}")]
    Shape(String),
    /// A stored factor or setting is unusable.
    #[error("invalid calibration: {0}")]
    Invalid(String),
    /// A value is not finite.
    #[error("non-finite {what} at index {index}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Flat index of the first offending value.
        index: usize,
    },
    /// Too few scores to fit the requested level.
    #[error("{0}")]
    TooFewExamples(String),
}

/// The space in which a component's deviations are scaled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScaleSpace {
    /// The value itself.
    Linear,
    /// Its natural logarithm (positive quantities such as populations; values at
    /// or below [`LOG_FLOOR`] are taken as `LOG_FLOOR`, so the result is always positive).
    Log,
    /// Not scaled (presence flags, constants).
    Unscaled,
}

/// Smallest value taken in [`ScaleSpace::Log`].
pub const LOG_FLOOR: f64 = 1e-9;

impl ScaleSpace {
    /// A value in this space (`Log`: `ln(max(v, LOG_FLOOR))`).
    pub fn forward(self, v: f64) -> f64 {
        match self {
            Self::Log => v.max(LOG_FLOOR).ln(),
            Self::Linear | Self::Unscaled => v,
        }
    }

    /// Back from this space.
    pub fn inverse(self, u: f64) -> f64 {
        match self {
            Self::Log => u.exp(),
            Self::Linear | Self::Unscaled => u,
        }
    }

    /// Back from this space into a finite `f32` (see [`SpreadCalibration::apply`]):
    /// `Log` gives `[LOG_FLOOR, f32::MAX]`, `Linear` `[-f32::MAX, f32::MAX]`. Monotone,
    /// so quantiles still map to quantiles.
    pub fn inverse_saturating(self, u: f64) -> f32 {
        let max = f64::from(f32::MAX);
        let v = match self {
            Self::Log => self.inverse(u.clamp(LOG_FLOOR.ln(), max.ln())).clamp(LOG_FLOOR, max),
            Self::Linear | Self::Unscaled => u.clamp(-max, max),
        };
        v as f32
    }
}

/// How one state component is calibrated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ComponentRule {
    /// Scaling space.
    pub space: ScaleSpace,
    /// When set, the component is scaled (and scored) only in samples whose
    /// state component `present_flag` is above 0.5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub present_flag: Option<usize>,
}

impl ComponentRule {
    /// A component scaled in `space` in every sample.
    pub fn new(space: ScaleSpace) -> Self {
        Self { space, present_flag: None }
    }
}

/// What happens after the last fitted step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BeyondHorizon {
    /// Later steps use the factors of the last fitted step.
    #[default]
    HoldLast,
}

/// Where the calibration data came from (for readers of the card).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationProvenance {
    /// The validation data, in words (e.g. "1000 Lotka-Volterra systems drawn from seed 11, exact histories").
    pub data: String,
    /// Seed of the validation data, where it is drawn.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_seed: Option<u64>,
    /// Seed of the sampled futures.
    pub sampling_seed: u64,
    /// Validation examples (histories).
    pub examples: usize,
    /// Sampled futures per example.
    pub samples_per_example: usize,
    /// The command that fitted it.
    pub command: String,
    /// Version of gantrack that fitted it.
    pub crate_version: String,
}

/// Per-step, per-component spread factors for one source of predictions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpreadCalibration {
    /// The method, for readers: always `"split-conformal spread scaling"` today.
    pub method: String,
    /// Central band level the factors were fitted for (e.g. 0.9: the 5-95 % band).
    pub level: f64,
    /// One rule per state component.
    pub components: Vec<ComponentRule>,
    /// `factors[t][c]`: the factor of step `t + 1` after the history, component `c`
    /// (1 for unscaled components).
    pub factors: Vec<Vec<f64>>,
    /// Steps after the last row of `factors`.
    #[serde(default)]
    pub beyond_horizon: BeyondHorizon,
    /// Scores behind each factor (the smallest over the components; absent
    /// neighbours give fewer), for readers.
    pub scores_per_factor: usize,
    /// Coverage of the [`REPORTED_LEVELS`] bands on the validation data itself,
    /// before and after the factors (pooled over steps and components).
    #[serde(default)]
    pub validation: Vec<LevelCoverage>,
    /// Where the data came from.
    pub provenance: CalibrationProvenance,
}

/// Band levels whose validation coverage a fit records.
pub const REPORTED_LEVELS: [f64; 4] = [0.5, 0.8, 0.9, 0.95];

/// Coverage of one band level on the validation data.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LevelCoverage {
    /// Central band level.
    pub level: f64,
    /// Share of truths inside the raw band.
    pub raw: f64,
    /// Share inside the calibrated band.
    pub calibrated: f64,
    /// Lowest calibrated coverage of a step (pooled over components).
    pub calibrated_step_min: f64,
    /// Highest calibrated coverage of a step.
    pub calibrated_step_max: f64,
}

/// Method name stored in [`SpreadCalibration::method`].
pub const METHOD: &str = "split-conformal spread scaling";

/// The calibrations of a model, by where its samples start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelCalibration {
    /// One-off predictions from a given (exact) history.
    pub predict: SpreadCalibration,
    /// Predictions from a tracked scene's posterior (noisy, filtered histories);
    /// when absent, those use `predict`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracked: Option<SpreadCalibration>,
}

/// Which calibration a prediction takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PredictionSource {
    /// From a given history.
    History,
    /// From a tracking posterior.
    Posterior,
}

impl ModelCalibration {
    /// The calibration for predictions of `source`.
    pub fn for_source(&self, source: PredictionSource) -> &SpreadCalibration {
        match source {
            PredictionSource::History => &self.predict,
            PredictionSource::Posterior => self.tracked.as_ref().unwrap_or(&self.predict),
        }
    }

    /// Checks both calibrations against the state size.
    pub fn validate(&self, state_dim: usize) -> Result<(), CalibrationError> {
        self.predict.validate(state_dim)?;
        if let Some(t) = &self.tracked {
            t.validate(state_dim)?;
        }
        Ok(())
    }
}

/// The `(lower, upper)` quantile probabilities of a central band.
pub fn band_probabilities(level: f64) -> (f64, f64) {
    ((1.0 - level) / 2.0, (1.0 + level) / 2.0)
}

/// Values of component `c` at step `t` of `samples [k, horizon, s]`, in the
/// rule's space, restricted to the samples where its presence flag is set.
/// Returns the sample indices used and their transformed values.
fn column(
    samples: &[f32],
    (k, horizon, s): (usize, usize, usize),
    t: usize,
    c: usize,
    rule: &ComponentRule,
) -> (Vec<usize>, Vec<f64>) {
    let at = |j: usize, comp: usize| samples[(j * horizon + t) * s + comp];
    let used: Vec<usize> = match rule.present_flag {
        Some(flag) => (0..k).filter(|&j| at(j, flag) > 0.5).collect(),
        None => (0..k).collect(),
    };
    let values = used.iter().map(|&j| rule.space.forward(f64::from(at(j, c)))).collect();
    (used, values)
}

/// Type 1 quantiles of equally weighted values (the summary's rule).
fn quantiles(values: &[f64], probabilities: &[f64]) -> Result<Vec<f64>, CalibrationError> {
    let weights = vec![1.0; values.len()];
    weighted_quantiles(values, &weights, probabilities).map_err(|e| CalibrationError::Invalid(e.to_string()))
}

fn check_samples(samples: &[f32], k: usize, horizon: usize, s: usize) -> Result<(), CalibrationError> {
    if k == 0 || horizon == 0 || s == 0 {
        return Err(CalibrationError::Shape(format!("samples {k}, horizon {horizon}, state {s} must be positive")));
    }
    if k.checked_mul(horizon).and_then(|v| v.checked_mul(s)) != Some(samples.len()) {
        return Err(CalibrationError::Shape(format!(
            "{} values for {k} samples x {horizon} steps x {s} components",
            samples.len()
        )));
    }
    if let Some(index) = samples.iter().position(|v| !v.is_finite()) {
        return Err(CalibrationError::NonFinite { what: "samples", index });
    }
    Ok(())
}

impl SpreadCalibration {
    /// The horizon the factors were fitted for.
    pub fn horizon(&self) -> usize {
        self.factors.len()
    }

    /// The factor of 0-based step `t` (step `t + 1` after the history), component `c`.
    pub fn factor(&self, t: usize, c: usize) -> f64 {
        match self.factors.get(t).or(self.factors.last()) {
            Some(row) => row.get(c).copied().unwrap_or(1.0),
            None => 1.0,
        }
    }

    /// Checks shapes and values (positive, finite factors; flags inside the state).
    pub fn validate(&self, state_dim: usize) -> Result<(), CalibrationError> {
        let bad = |m: String| Err(CalibrationError::Invalid(m));
        if !(self.level.is_finite() && self.level > 0.0 && self.level < 1.0) {
            return bad(format!("level {} is not in (0, 1)", self.level));
        }
        if self.components.len() != state_dim {
            return bad(format!("{} component rules for a {state_dim}-component state", self.components.len()));
        }
        if let Some(flag) = self.components.iter().filter_map(|r| r.present_flag).find(|&f| f >= state_dim) {
            return bad(format!("presence flag {flag} is outside the {state_dim}-component state"));
        }
        if self.factors.is_empty() {
            return bad("no factors".into());
        }
        for (t, row) in self.factors.iter().enumerate() {
            if row.len() != state_dim {
                return bad(format!("step {} has {} factors for {state_dim} components", t + 1, row.len()));
            }
            if let Some(c) = row.iter().position(|f| !(f.is_finite() && *f > 0.0)) {
                return bad(format!("factor of step {} component {c} is {} (must be positive)", t + 1, row[c]));
            }
        }
        Ok(())
    }

    /// Scales `samples [k, horizon, s]` in place (see the module docs). A scaled value
    /// saturates at the ends of the `f32` range (log space: at [`LOG_FLOOR`] and
    /// `f32::MAX`), so a large factor never yields an infinite, zero or negative
    /// value: a filter that lost its target can carry factors near 100, and
    /// `exp(100 * deviation)` overflows.
    pub fn apply(&self, samples: &mut [f32], k: usize, horizon: usize, s: usize) -> Result<(), CalibrationError> {
        check_samples(samples, k, horizon, s)?;
        self.validate(s)?;
        for t in 0..horizon {
            for (c, rule) in self.components.iter().enumerate() {
                let f = self.factor(t, c);
                if rule.space == ScaleSpace::Unscaled || f == 1.0 {
                    continue;
                }
                let (used, values) = column(samples, (k, horizon, s), t, c, rule);
                if used.is_empty() {
                    continue;
                }
                let m = quantiles(&values, &[0.5])?[0];
                for (&j, u) in used.iter().zip(&values) {
                    samples[(j * horizon + t) * s + c] = rule.space.inverse_saturating(m + f * (u - m));
                }
            }
        }
        if let Some(index) = samples.iter().position(|v| !v.is_finite()) {
            return Err(CalibrationError::NonFinite { what: "calibrated samples", index });
        }
        Ok(())
    }
}

/// Conformal scores collected over validation examples, per step and component.
#[derive(Debug, Clone)]
pub struct ConformalScores {
    level: f64,
    components: Vec<ComponentRule>,
    horizon: usize,
    /// `scores[t * s + c]`: the factor the `level` band needed, one per example.
    scores: Vec<Vec<f64>>,
    /// `reported[t * s + c][example * L + l]`: the factor the [`REPORTED_LEVELS`]`[l]` band needed.
    reported: Vec<Vec<f64>>,
}

impl ConformalScores {
    /// An empty collection for `horizon` steps with one rule per state component.
    pub fn new(level: f64, components: Vec<ComponentRule>, horizon: usize) -> Result<Self, CalibrationError> {
        if !(level.is_finite() && level > 0.0 && level < 1.0) {
            return Err(CalibrationError::Invalid(format!("level {level} is not in (0, 1)")));
        }
        if horizon == 0 || components.is_empty() {
            return Err(CalibrationError::Shape("horizon and components must be positive".into()));
        }
        let cells = horizon * components.len();
        Ok(Self { level, components, horizon, scores: vec![Vec::new(); cells], reported: vec![Vec::new(); cells] })
    }

    /// Adds one example: `samples [k, horizon, s]` and the truth `[horizon, s]`.
    /// Components whose truth `scored[c]` is false (an absent neighbour) or
    /// whose presence flag is unset in every sample are left out.
    pub fn observe(
        &mut self,
        samples: &[f32],
        k: usize,
        truth: &[f32],
        scored: &[bool],
    ) -> Result<(), CalibrationError> {
        let s = self.components.len();
        check_samples(samples, k, self.horizon, s)?;
        if truth.len() != self.horizon * s || scored.len() != s {
            return Err(CalibrationError::Shape(format!(
                "truth has {} values and the mask {} for {} steps x {s} components",
                truth.len(),
                scored.len(),
                self.horizon
            )));
        }
        if let Some(index) = truth.iter().position(|v| !v.is_finite()) {
            return Err(CalibrationError::NonFinite { what: "truth", index });
        }
        let (lo_p, hi_p) = band_probabilities(self.level);
        let mut probabilities = vec![lo_p, 0.5, hi_p];
        for level in REPORTED_LEVELS {
            let (lo, hi) = band_probabilities(level);
            probabilities.extend([lo, hi]);
        }
        for t in 0..self.horizon {
            for (c, rule) in self.components.iter().enumerate() {
                if rule.space == ScaleSpace::Unscaled || !scored[c] {
                    continue;
                }
                let (used, values) = column(samples, (k, self.horizon, s), t, c, rule);
                if used.is_empty() {
                    continue;
                }
                let q = quantiles(&values, &probabilities)?;
                let y = rule.space.forward(f64::from(truth[t * s + c]));
                self.scores[t * s + c].push(needed_factor(y, q[0], q[1], q[2]));
                for l in 0..REPORTED_LEVELS.len() {
                    self.reported[t * s + c].push(needed_factor(y, q[3 + 2 * l], q[1], q[4 + 2 * l]));
                }
            }
        }
        Ok(())
    }

    /// The fewest scores behind a scaled component's factor.
    pub fn min_count(&self) -> usize {
        let s = self.components.len();
        (0..self.scores.len())
            .filter(|i| self.components[i % s].space != ScaleSpace::Unscaled)
            .map(|i| self.scores[i].len())
            .min()
            .unwrap_or(0)
    }

    /// The split-conformal factors (see the module docs). Errors when a scaled
    /// component has fewer scores than the level needs (`⌈(n + 1) level⌉ <= n`)
    /// or its factor is not finite (a band of zero width that missed the truth
    /// often enough).
    pub fn fit(&self, provenance: CalibrationProvenance) -> Result<SpreadCalibration, CalibrationError> {
        let s = self.components.len();
        let mut factors = vec![vec![1.0; s]; self.horizon];
        for (t, row) in factors.iter_mut().enumerate() {
            for (c, rule) in self.components.iter().enumerate() {
                if rule.space == ScaleSpace::Unscaled {
                    continue;
                }
                let scores = &self.scores[t * s + c];
                let f = conformal_quantile(scores, self.level).ok_or_else(|| {
                    CalibrationError::TooFewExamples(format!(
                        "step {} component {c}: {} scores cannot give a {} conformal factor",
                        t + 1,
                        scores.len(),
                        self.level
                    ))
                })?;
                if !(f.is_finite() && f > 0.0) {
                    return Err(CalibrationError::Invalid(format!(
                        "step {} component {c}: the conformal factor is {f} (the samples have no spread there)",
                        t + 1
                    )));
                }
                // Rounded up to 4 decimals: a readable card, never a narrower band.
                row[c] = (f * 1e4).ceil() / 1e4;
            }
        }
        let validation = self.validation_coverage(&factors);
        Ok(SpreadCalibration {
            method: METHOD.to_string(),
            level: self.level,
            components: self.components.clone(),
            factors,
            beyond_horizon: BeyondHorizon::HoldLast,
            scores_per_factor: self.min_count(),
            validation,
            provenance,
        })
    }

    /// Coverage of the reported bands on the collected examples, raw and scaled
    /// by `factors` (a band scaled by `f` holds a truth exactly when the factor it
    /// needed is at most `f`).
    fn validation_coverage(&self, factors: &[Vec<f64>]) -> Vec<LevelCoverage> {
        let s = self.components.len();
        let levels = REPORTED_LEVELS.len();
        REPORTED_LEVELS
            .iter()
            .enumerate()
            .map(|(l, &level)| {
                let (mut raw, mut calibrated, mut total) = (0usize, 0usize, 0usize);
                let (mut step_min, mut step_max) = (f64::INFINITY, f64::NEG_INFINITY);
                for (t, row) in factors.iter().enumerate() {
                    let (mut step_covered, mut step_total) = (0usize, 0usize);
                    for (c, f) in row.iter().enumerate() {
                        for needed in self.reported[t * s + c].iter().skip(l).step_by(levels) {
                            raw += usize::from(*needed <= 1.0);
                            step_covered += usize::from(needed <= f);
                            step_total += 1;
                        }
                    }
                    if step_total > 0 {
                        let v = step_covered as f64 / step_total as f64;
                        step_min = step_min.min(v);
                        step_max = step_max.max(v);
                    }
                    calibrated += step_covered;
                    total += step_total;
                }
                let share = |n: usize| if total > 0 { n as f64 / total as f64 } else { f64::NAN };
                LevelCoverage {
                    level,
                    raw: share(raw),
                    calibrated: share(calibrated),
                    calibrated_step_min: step_min,
                    calibrated_step_max: step_max,
                }
            })
            .collect()
    }
}

/// The factor the band `[lo, hi]` around the median `m` needed to hold `y`
/// (all in the scaling space).
pub fn needed_factor(y: f64, lo: f64, m: f64, hi: f64) -> f64 {
    let (distance, half_width) = if y >= m { (y - m, hi - m) } else { (m - y, m - lo) };
    if distance == 0.0 {
        0.0
    } else if half_width > 0.0 {
        distance / half_width
    } else {
        f64::INFINITY
    }
}

/// The `⌈(n + 1) level⌉`-th smallest score, or `None` when that rank exceeds `n`.
pub fn conformal_quantile(scores: &[f64], level: f64) -> Option<f64> {
    let n = scores.len();
    let rank = ((n as f64 + 1.0) * level).ceil() as usize;
    if rank == 0 || rank > n {
        return None;
    }
    let mut sorted = scores.to_vec();
    sorted.sort_by(f64::total_cmp);
    Some(sorted[rank - 1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    fn provenance() -> CalibrationProvenance {
        CalibrationProvenance {
            data: "test".into(),
            data_seed: Some(1),
            sampling_seed: 2,
            examples: 0,
            samples_per_example: 0,
            command: "test".into(),
            crate_version: env!("CARGO_PKG_VERSION").into(),
        }
    }

    /// Samples N(0, σ_model²) around the true centre, truth N(0, σ_true²): the
    /// 90 % band needs a factor σ_true / σ_model.
    fn gaussian_scores(level: f64, model_sd: f64, true_sd: f64, n: usize, seed: u64) -> ConformalScores {
        let mut rng = StdRng::seed_from_u64(seed);
        let (k, horizon) = (400, 2);
        let mut scores = ConformalScores::new(level, vec![ComponentRule::new(ScaleSpace::Linear)], horizon).unwrap();
        for _ in 0..n {
            let samples: Vec<f32> =
                (0..k * horizon).map(|_| (model_sd * rng.sample::<f64, _>(StandardNormal)) as f32).collect();
            let truth: Vec<f32> =
                (0..horizon).map(|_| (true_sd * rng.sample::<f64, _>(StandardNormal)) as f32).collect();
            scores.observe(&samples, k, &truth, &[true]).unwrap();
        }
        scores
    }

    #[test]
    fn the_fitted_factor_is_the_ratio_of_true_to_model_spread() {
        // Known answer: 3x too narrow at step 1, 2x too wide at step 2 would need
        // separate spreads; here both steps share the ratio 3 (model 0.5, truth 1.5).
        let cal = gaussian_scores(0.9, 0.5, 1.5, 2000, 1).fit(provenance()).unwrap();
        // On its own validation data the 90 % band holds 90 % after the fit (the
        // conformal rank: at least 90 %, at most 90 % + 1 / (n + 1) per step).
        let v90 = cal.validation.iter().find(|v| v.level == 0.9).unwrap();
        assert!(v90.calibrated_step_min >= 0.9 && v90.calibrated_step_max <= 0.9 + 1.0 / 2001.0 + 1e-3, "{v90:?}");
        // The raw 90 % band of samples 3x too narrow holds about P(|z| < 1.645 / 3) = 42 %.
        assert!((v90.raw - 0.42).abs() < 0.03, "{v90:?}");
        for t in 0..2 {
            let f = cal.factor(t, 0);
            assert!((f - 3.0).abs() < 0.25, "step {t}: factor {f}, expected about 3");
        }
        // Too wide samples are narrowed.
        let cal = gaussian_scores(0.9, 2.0, 1.0, 2000, 2).fit(provenance()).unwrap();
        assert!((cal.factor(0, 0) - 0.5).abs() < 0.05, "{}", cal.factor(0, 0));
        // And the calibrated band holds 90 % of fresh truths.
        let mut rng = StdRng::seed_from_u64(3);
        let (k, mut covered, n) = (400, 0, 2000);
        for _ in 0..n {
            let mut samples: Vec<f32> =
                (0..k * 2).map(|_| (2.0 * rng.sample::<f64, _>(StandardNormal)) as f32).collect();
            cal.apply(&mut samples, k, 2, 1).unwrap();
            let column: Vec<f64> = samples.iter().step_by(2).map(|v| f64::from(*v)).collect();
            let q = quantiles(&column, &[0.05, 0.95]).unwrap();
            let y: f64 = rng.sample(StandardNormal);
            covered += usize::from(q[0] <= y && y <= q[1]);
        }
        let coverage = covered as f64 / n as f64;
        assert!((0.88..=0.92).contains(&coverage), "coverage {coverage}");
    }

    #[test]
    fn conformal_rank_is_the_finite_sample_one() {
        let scores: Vec<f64> = (1..=9).map(f64::from).collect();
        // ceil(10 * 0.9) = 9: the largest of 9.
        assert_eq!(conformal_quantile(&scores, 0.9), Some(9.0));
        // 8 scores cannot give a 90 % factor: ceil(9 * 0.9) = 9 > 8.
        assert_eq!(conformal_quantile(&scores[..8], 0.9), None);
        assert_eq!(conformal_quantile(&scores, 0.5), Some(5.0));
        assert_eq!(needed_factor(3.0, -1.0, 1.0, 2.0), 2.0);
        assert_eq!(needed_factor(-3.0, -1.0, 1.0, 2.0), 2.0);
        assert_eq!(needed_factor(1.0, 1.0, 1.0, 1.0), 0.0);
        assert_eq!(needed_factor(1.5, 1.0, 1.0, 1.0), f64::INFINITY);
    }

    fn calibration(factors: Vec<Vec<f64>>, components: Vec<ComponentRule>) -> SpreadCalibration {
        SpreadCalibration {
            method: METHOD.into(),
            level: 0.9,
            components,
            factors,
            beyond_horizon: BeyondHorizon::HoldLast,
            scores_per_factor: 10,
            validation: Vec::new(),
            provenance: provenance(),
        }
    }

    #[test]
    fn application_keeps_shapes_medians_positivity_and_presence_flags() {
        // Two components: a log-scaled population and a presence-gated value, plus the flag.
        let rules = vec![
            ComponentRule::new(ScaleSpace::Log),
            ComponentRule { space: ScaleSpace::Linear, present_flag: Some(2) },
            ComponentRule::new(ScaleSpace::Unscaled),
        ];
        let cal = calibration(vec![vec![50.0, 3.0, 1.0]], rules);
        let (k, horizon, s) = (5, 3, 3);
        let mut samples = Vec::new();
        for j in 0..k {
            for t in 0..horizon {
                let flag = if t == 2 { 0.0 } else { 1.0 };
                samples.extend([0.1 + 0.2 * j as f32, 10.0 + j as f32, flag]);
            }
        }
        let raw = samples.clone();
        cal.apply(&mut samples, k, horizon, s).unwrap();
        assert_eq!(samples.len(), raw.len());
        for j in 0..k {
            for t in 0..horizon {
                let at = (j * horizon + t) * s;
                assert!(samples[at] > 0.0, "population {} not positive", samples[at]);
                assert_eq!(samples[at + 2], raw[at + 2], "a presence flag changed");
                if t == 2 {
                    assert_eq!(samples[at + 1], raw[at + 1], "an absent slot was scaled");
                } else {
                    // Linear: 3x the deviation from the median 12.
                    assert!((samples[at + 1] - (12.0 + 3.0 * (raw[at + 1] - 12.0))).abs() < 1e-4);
                }
            }
        }
        // The median sample (j = 2) is unchanged; factor 50 held beyond the first step.
        let median_at = 2 * horizon * s;
        assert!((samples[median_at] - raw[median_at]).abs() < 1e-6);
        let widest = (4 * horizon + 2) * s;
        let expected =
            (f64::from(raw[median_at]).ln() + 50.0 * (f64::from(raw[widest]) / f64::from(raw[median_at])).ln()).exp();
        assert!((f64::from(samples[widest]) / expected - 1.0).abs() < 1e-4);
        // Shape errors, non-finite input and bad factors are errors, not panics.
        assert!(cal.apply(&mut samples[..10], k, horizon, s).is_err());
        let mut bad = raw.clone();
        bad[0] = f32::NAN;
        assert!(matches!(cal.apply(&mut bad, k, horizon, s), Err(CalibrationError::NonFinite { .. })));
        let zero = calibration(vec![vec![0.0, 1.0, 1.0]], cal.components.clone());
        assert!(zero.apply(&mut raw.clone(), k, horizon, s).is_err());
        assert!(cal.validate(2).is_err());
    }

    #[test]
    fn huge_factors_saturate_instead_of_overflowing() {
        // Log-space deviations of +-1 scaled by 150 would be exp(+-150): inf and 0 in f32.
        let cal = calibration(
            vec![vec![150.0, 1e10]],
            vec![ComponentRule::new(ScaleSpace::Log), ComponentRule::new(ScaleSpace::Linear)],
        );
        let (k, horizon, s) = (3, 1, 2);
        let mut samples = vec![1.0 / std::f32::consts::E, -1e30, 1.0, 0.0, std::f32::consts::E, 1e30];
        cal.apply(&mut samples, k, horizon, s).unwrap();
        assert!(samples.iter().all(|v| v.is_finite()), "{samples:?}");
        assert_eq!(samples[0], LOG_FLOOR as f32);
        assert_eq!(samples[2], 1.0, "the median moved");
        assert_eq!(samples[4], f32::MAX);
        assert_eq!((samples[1], samples[3], samples[5]), (-f32::MAX, 0.0, f32::MAX));
    }

    #[test]
    fn the_card_form_round_trips() {
        let rules = vec![
            ComponentRule::new(ScaleSpace::Log),
            ComponentRule { space: ScaleSpace::Linear, present_flag: Some(0) },
        ];
        let cal = ModelCalibration { predict: calibration(vec![vec![1.5, 2.0]], rules), tracked: None };
        let text = serde_json::to_string_pretty(&cal).unwrap();
        assert!(!text.contains("tracked"), "{text}");
        let back: ModelCalibration = serde_json::from_str(&text).unwrap();
        assert_eq!(back, cal);
        assert_eq!(back.for_source(PredictionSource::Posterior), &cal.predict);
    }
}
