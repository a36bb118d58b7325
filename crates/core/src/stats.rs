//! Distribution statistics: Wasserstein-1, Kolmogorov-Smirnov, KDE likelihood, quantiles,
//! minADE/minFDE, and the weighted (log-space) helpers a particle filter needs.
//!
//! Everything here is plain `f64` in, `f64` out (no candle), so the same code scores
//! generator samples, baselines and particle sets.
//!
//! Invariants and conventions:
//! - Inputs are validated: empty inputs and non-finite values are errors (`StatsError`), never
//!   panics and never silently propagated NaNs. The one exception is [`log_sum_exp`], which is
//!   a numeric primitive and follows IEEE semantics for NaN (see its docs).
//! - Multi-dimensional data is passed as flat row-major slices: a point set of `n` points in
//!   `d` dimensions is `[n, d]`, i.e. point `i`, component `j` is at `i * d + j`.
//! - Weights of particles are carried in log space and normalised with log-sum-exp, so weights
//!   that underflow `exp` (log-likelihoods of -1000) still work.

use serde::{Deserialize, Serialize};

/// Errors of the statistics functions: all come from invalid input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    /// An input that must hold at least one value was empty.
    #[error("empty input: {0}")]
    Empty(&'static str),
    /// An input held NaN or an infinity where a finite value is required.
    #[error("non-finite value in {what} at index {index}")]
    NonFinite {
        /// Which argument held the value.
        what: &'static str,
        /// Flat index of the first offending value.
        index: usize,
    },
    /// Slice lengths do not match the stated shape.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// An argument is outside its valid domain (probability outside [0, 1], negative weight, ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
}

/// Rejects empty slices and non-finite entries; `what` names the argument in the error.
fn check_finite(values: &[f64], what: &'static str) -> Result<(), StatsError> {
    if values.is_empty() {
        return Err(StatsError::Empty(what));
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(StatsError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Sorted copy of already-validated finite values (total order is safe: no NaN).
fn sorted_copy(values: &[f64]) -> Vec<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted
}

/// Walks the merged sorted support of two sorted samples and calls `visit(x, next_x, gap)`
/// after consuming all copies of each distinct value `x`, where `gap = |F_a(x) - F_b(x)|`
/// (both CDFs right-continuous, so ties in and across samples are consumed together) and
/// `next_x` is the next distinct support value (`None` after the last one).
fn walk_cdf_gap(a: &[f64], b: &[f64], mut visit: impl FnMut(f64, Option<f64>, f64)) {
    let (na, nb) = (a.len(), b.len());
    // Integer arithmetic for the CDF difference: |i * nb - j * na| / (na * nb) is exact until the
    // final division, so identical samples give exactly 0.
    let denom = na as f64 * nb as f64;
    let (mut i, mut j) = (0usize, 0usize);
    while i < na || j < nb {
        let x = match (a.get(i), b.get(j)) {
            (Some(&xa), Some(&xb)) => xa.min(xb),
            (Some(&xa), None) => xa,
            (None, Some(&xb)) => xb,
            (None, None) => break,
        };
        while i < na && a[i] <= x {
            i += 1;
        }
        while j < nb && b[j] <= x {
            j += 1;
        }
        let gap = (i as f64 * nb as f64 - j as f64 * na as f64).abs() / denom;
        let next = match (a.get(i), b.get(j)) {
            (Some(&xa), Some(&xb)) => Some(xa.min(xb)),
            (Some(&xa), None) => Some(xa),
            (None, Some(&xb)) => Some(xb),
            (None, None) => None,
        };
        visit(x, next, gap);
    }
}

/// Exact 1-Wasserstein (earth mover's) distance between two 1-D empirical distributions
/// (each sample has equal mass `1/n`; sizes may differ): `∫ |F_a(x) - F_b(x)| dx`, integrated
/// exactly over the merged sorted support.
///
/// Errors on an empty sample or a non-finite value.
pub fn wasserstein1(a: &[f64], b: &[f64]) -> Result<f64, StatsError> {
    check_finite(a, "a")?;
    check_finite(b, "b")?;
    let (a, b) = (sorted_copy(a), sorted_copy(b));
    let mut distance = 0.0;
    walk_cdf_gap(&a, &b, |x, next, gap| {
        if let Some(next_x) = next {
            distance += gap * (next_x - x);
        }
    });
    Ok(distance)
}

/// Two-sample Kolmogorov-Smirnov statistic `D = sup_x |F_a(x) - F_b(x)|`, in `[0, 1]`.
///
/// Ties (within and across samples) are handled by evaluating both empirical CDFs only after
/// all copies of a value are consumed, so identical samples give exactly 0.
pub fn ks_statistic(a: &[f64], b: &[f64]) -> Result<f64, StatsError> {
    check_finite(a, "a")?;
    check_finite(b, "b")?;
    let (a, b) = (sorted_copy(a), sorted_copy(b));
    let mut sup = 0.0f64;
    walk_cdf_gap(&a, &b, |_, _, gap| sup = sup.max(gap));
    Ok(sup)
}

/// Result of a two-sample Kolmogorov-Smirnov test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KsTest {
    /// The statistic `D = sup |F_a - F_b|`.
    pub statistic: f64,
    /// Asymptotic two-sided p-value `Q_KS(sqrt(n_a n_b / (n_a + n_b)) * D)` from the limiting
    /// Kolmogorov distribution (as `scipy.special.kolmogorov`); only accurate for large samples
    /// (roughly both sizes >= 30), conservative-ish and coarse for small ones.
    pub p_value: f64,
}

/// Two-sample Kolmogorov-Smirnov test: the statistic plus its asymptotic p-value.
pub fn ks_test(a: &[f64], b: &[f64]) -> Result<KsTest, StatsError> {
    let statistic = ks_statistic(a, b)?;
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let effective_n = na * nb / (na + nb);
    let p_value = kolmogorov_survival(effective_n.sqrt() * statistic);
    Ok(KsTest { statistic, p_value })
}

/// Survival function of the Kolmogorov distribution, `Q(λ) = P(K > λ)`.
///
/// Two series are used, each where it converges fast (both are exact identities; the switch
/// point is where both need only a handful of terms):
/// - `λ >= 1`: `Q = 2 Σ_{k>=1} (-1)^{k-1} exp(-2 k² λ²)`,
/// - `λ < 1`: `Q = 1 - sqrt(2π)/λ Σ_{k>=1} exp(-(2k-1)² π² / (8 λ²))`.
pub fn kolmogorov_survival(lambda: f64) -> f64 {
    if lambda.is_nan() {
        return f64::NAN;
    }
    if lambda <= 0.0 {
        return 1.0;
    }
    let q = if lambda >= 1.0 { kolmogorov_survival_alternating(lambda) } else { kolmogorov_survival_theta(lambda) };
    q.clamp(0.0, 1.0)
}

/// Alternating series for `Q(λ)`; fast for `λ >= 1`.
fn kolmogorov_survival_alternating(lambda: f64) -> f64 {
    let mut sum = 0.0;
    for k in 1..=100 {
        let kf = k as f64;
        let term = (-2.0 * kf * kf * lambda * lambda).exp();
        sum += if k % 2 == 1 { term } else { -term };
        if term < 1e-18 {
            break;
        }
    }
    2.0 * sum
}

/// Jacobi-theta form `1 - CDF(λ)`; fast for small `λ`.
fn kolmogorov_survival_theta(lambda: f64) -> f64 {
    let pi2 = std::f64::consts::PI * std::f64::consts::PI;
    let mut sum = 0.0;
    for k in 1..=100 {
        let odd = (2 * k - 1) as f64;
        let term = (-odd * odd * pi2 / (8.0 * lambda * lambda)).exp();
        sum += term;
        if term < 1e-18 {
            break;
        }
    }
    1.0 - (2.0 * std::f64::consts::PI).sqrt() / lambda * sum
}

/// Descriptive statistics of one sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Number of values.
    pub n: usize,
    /// Arithmetic mean.
    pub mean: f64,
    /// Sample standard deviation (divisor `n - 1`); 0 when `n == 1` (no spread observable).
    pub std: f64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// 5% quantile (type 7).
    pub q05: f64,
    /// 25% quantile (type 7).
    pub q25: f64,
    /// Median (type 7).
    pub median: f64,
    /// 75% quantile (type 7).
    pub q75: f64,
    /// 95% quantile (type 7).
    pub q95: f64,
}

/// Summary statistics of a sample (any order). Errors on empty or non-finite input.
pub fn summarize(values: &[f64]) -> Result<Summary, StatsError> {
    check_finite(values, "values")?;
    let sorted = sorted_copy(values);
    let n = sorted.len();
    let mean = sorted.iter().sum::<f64>() / n as f64;
    let std = if n > 1 {
        let ss: f64 = sorted.iter().map(|v| (v - mean) * (v - mean)).sum();
        (ss / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    Ok(Summary {
        n,
        mean,
        std,
        min: sorted[0],
        max: sorted[n - 1],
        q05: quantile_unchecked(&sorted, 0.05),
        q25: quantile_unchecked(&sorted, 0.25),
        median: quantile_unchecked(&sorted, 0.5),
        q75: quantile_unchecked(&sorted, 0.75),
        q95: quantile_unchecked(&sorted, 0.95),
    })
}

/// Quantile of an ascending-sorted sample with linear interpolation (Hyndman-Fan type 7,
/// numpy's default): `h = (n - 1) p`, `x[⌊h⌋] + (h - ⌊h⌋)(x[⌊h⌋ + 1] - x[⌊h⌋])`.
///
/// Errors on empty or non-finite input, `p` outside `[0, 1]`, or unsorted input (checked, O(n)).
pub fn quantile(sorted: &[f64], p: f64) -> Result<f64, StatsError> {
    check_finite(sorted, "sorted")?;
    if !(0.0..=1.0).contains(&p) {
        return Err(StatsError::InvalidArgument(format!("quantile probability {p} outside [0, 1]")));
    }
    if let Some(i) = sorted.windows(2).position(|w| w[1] < w[0]) {
        return Err(StatsError::InvalidArgument(format!("quantile input not sorted ascending at index {}", i + 1)));
    }
    Ok(quantile_unchecked(sorted, p))
}

/// Type-7 quantile on a validated, sorted, non-empty slice with `p` in `[0, 1]`.
fn quantile_unchecked(sorted: &[f64], p: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * p;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let frac = h - lo as f64;
    sorted[lo] + frac * (sorted[hi] - sorted[lo])
}

/// Bandwidth selection for [`GaussianKde`]; rules are applied per dimension (diagonal bandwidth).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum BandwidthRule {
    /// Scott's rule: `h_j = σ_j n^(-1/(d+4))` (scipy's `scott_factor` times the per-dimension
    /// sample standard deviation).
    Scott,
    /// Silverman's rule: `h_j = σ_j (n (d+2) / 4)^(-1/(d+4))` (scipy's `silverman_factor`).
    Silverman,
    /// The same fixed bandwidth in every dimension (must be > 0).
    Fixed(f64),
    /// One fixed bandwidth per dimension (length must equal the dimension; each > 0).
    PerDimension(Vec<f64>),
}

/// Default lower bound on rule-based bandwidths: keeps zero-variance dimensions (all samples
/// equal, or a single sample) finite instead of giving a zero bandwidth and -inf/NaN densities.
pub const DEFAULT_BANDWIDTH_FLOOR: f64 = 1e-6;

/// Gaussian kernel density estimate with a diagonal bandwidth, evaluated in log space.
///
/// `log p(x) = log( (1/n) Σ_i Π_j N(x_j; p_ij, h_j²) )`, computed with log-sum-exp over the
/// points, so a query far from every point gives a large negative but finite value rather than
/// `-inf` from underflow. Used to score the negative log-likelihood of a ground-truth point
/// under K predicted samples.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianKde {
    dim: usize,
    /// Flat `[n, dim]` kernel centres.
    points: Vec<f64>,
    bandwidth: Vec<f64>,
    /// `-ln n - Σ_j ln h_j - (d/2) ln 2π`, the constant part of every log density.
    log_normaliser: f64,
}

impl GaussianKde {
    /// Fits a KDE on a flat `[n, dim]` point set with [`DEFAULT_BANDWIDTH_FLOOR`].
    pub fn fit(points: &[f64], dim: usize, rule: BandwidthRule) -> Result<Self, StatsError> {
        Self::fit_with_floor(points, dim, rule, DEFAULT_BANDWIDTH_FLOOR)
    }

    /// Fits a KDE on rows of equal length (each row one point).
    pub fn fit_rows(rows: &[Vec<f64>], rule: BandwidthRule) -> Result<Self, StatsError> {
        let dim = rows.first().map(Vec::len).ok_or(StatsError::Empty("rows"))?;
        if let Some(bad) = rows.iter().position(|r| r.len() != dim) {
            return Err(StatsError::Shape(format!("row {bad} has length {} but row 0 has {dim}", rows[bad].len())));
        }
        let flat: Vec<f64> = rows.iter().flatten().copied().collect();
        Self::fit(&flat, dim, rule)
    }

    /// Fits a KDE on a flat `[n, dim]` point set; rule-based bandwidths are raised to at least
    /// `floor` (which must be > 0). Fixed bandwidths are used as given.
    pub fn fit_with_floor(points: &[f64], dim: usize, rule: BandwidthRule, floor: f64) -> Result<Self, StatsError> {
        if dim == 0 {
            return Err(StatsError::InvalidArgument("KDE dimension must be > 0".into()));
        }
        check_finite(points, "points")?;
        if !points.len().is_multiple_of(dim) {
            return Err(StatsError::Shape(format!("{} values are not a whole number of {dim}-D points", points.len())));
        }
        if !(floor.is_finite() && floor > 0.0) {
            return Err(StatsError::InvalidArgument(format!("bandwidth floor must be finite and > 0, got {floor}")));
        }
        let n = points.len() / dim;
        let bandwidth = match rule {
            BandwidthRule::Scott | BandwidthRule::Silverman => {
                let nf = n as f64;
                let df = dim as f64;
                let factor = if rule == BandwidthRule::Scott {
                    nf.powf(-1.0 / (df + 4.0))
                } else {
                    (nf * (df + 2.0) / 4.0).powf(-1.0 / (df + 4.0))
                };
                per_dimension_std(points, dim).into_iter().map(|s| (s * factor).max(floor)).collect()
            }
            BandwidthRule::Fixed(h) => vec![h; dim],
            BandwidthRule::PerDimension(h) => {
                if h.len() != dim {
                    return Err(StatsError::Shape(format!("{} bandwidths for {dim} dimensions", h.len())));
                }
                h
            }
        };
        if let Some(bad) = bandwidth.iter().find(|h| !(h.is_finite() && **h > 0.0)) {
            return Err(StatsError::InvalidArgument(format!("bandwidth must be finite and > 0, got {bad}")));
        }
        let log_normaliser = -(n as f64).ln()
            - bandwidth.iter().map(|h| h.ln()).sum::<f64>()
            - 0.5 * dim as f64 * (2.0 * std::f64::consts::PI).ln();
        Ok(Self { dim, points: points.to_vec(), bandwidth, log_normaliser })
    }

    /// Dimension of the points.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of kernel centres.
    pub fn len(&self) -> usize {
        self.points.len() / self.dim
    }

    /// Always false: a fitted KDE has at least one point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Per-dimension bandwidths (kernel standard deviations).
    pub fn bandwidth(&self) -> &[f64] {
        &self.bandwidth
    }

    /// Log density at `x` (length `dim`, finite). Never `-inf` or NaN for finite input.
    pub fn log_density(&self, x: &[f64]) -> Result<f64, StatsError> {
        if x.len() != self.dim {
            return Err(StatsError::Shape(format!("query has {} components, KDE has {}", x.len(), self.dim)));
        }
        check_finite(x, "x")?;
        let exponents: Vec<f64> = self
            .points
            .chunks_exact(self.dim)
            .map(|p| {
                -0.5 * p
                    .iter()
                    .zip(x)
                    .zip(&self.bandwidth)
                    .map(|((pj, xj), h)| {
                        let z = (xj - pj) / h;
                        z * z
                    })
                    .sum::<f64>()
            })
            .collect();
        Ok(log_sum_exp(&exponents) + self.log_normaliser)
    }

    /// Negative log density at `x`, the per-point NLL score.
    pub fn nll(&self, x: &[f64]) -> Result<f64, StatsError> {
        self.log_density(x).map(|l| -l)
    }
}

/// Per-dimension sample standard deviation (divisor `n - 1`, 0 for `n == 1`) of a validated
/// flat `[n, dim]` point set.
fn per_dimension_std(points: &[f64], dim: usize) -> Vec<f64> {
    let n = points.len() / dim;
    (0..dim)
        .map(|j| {
            if n < 2 {
                return 0.0;
            }
            let mean = points.iter().skip(j).step_by(dim).sum::<f64>() / n as f64;
            let ss: f64 = points.iter().skip(j).step_by(dim).map(|v| (v - mean) * (v - mean)).sum();
            (ss / (n - 1) as f64).sqrt()
        })
        .collect()
}

/// Checks that `samples` is `[k, t, d]` and `truth` is `[t, d]`, all finite and non-empty.
fn check_trajectory_shapes(samples: &[f64], truth: &[f64], k: usize, t: usize, d: usize) -> Result<(), StatsError> {
    if k == 0 || t == 0 || d == 0 {
        return Err(StatsError::InvalidArgument(format!("k, t, d must all be > 0, got k={k} t={t} d={d}")));
    }
    if samples.len() != k * t * d {
        return Err(StatsError::Shape(format!("samples has {} values, expected k*t*d = {k}*{t}*{d}", samples.len())));
    }
    if truth.len() != t * d {
        return Err(StatsError::Shape(format!("truth has {} values, expected t*d = {t}*{d}", truth.len())));
    }
    check_finite(samples, "samples")?;
    check_finite(truth, "truth")
}

/// Minimum average and final displacement errors of `k` sampled trajectories against the truth.
///
/// Layout (flat, row-major): `samples` is `[k, t, d]` (sample `s`, step `i`, component `j` at
/// `(s * t + i) * d + j`), `truth` is `[t, d]`; the `d` components are positions, and the
/// displacement at a step is their Euclidean distance.
/// - minADE = `min_s (1/t) Σ_i ||samples[s, i] - truth[i]||`
/// - minFDE = `min_s ||samples[s, t-1] - truth[t-1]||`
///
/// The two minima are taken independently (they may come from different samples), the usual
/// definition. For several agents, call once per agent with that agent's slices (or put all
/// agents' positions in `d` if a joint score is wanted; then the displacement is the joint
/// Euclidean norm, not a mean over agents).
///
/// Returns `(min_ade, min_fde)`.
pub fn min_ade_fde(samples: &[f64], truth: &[f64], k: usize, t: usize, d: usize) -> Result<(f64, f64), StatsError> {
    check_trajectory_shapes(samples, truth, k, t, d)?;
    let mut min_ade = f64::INFINITY;
    let mut min_fde = f64::INFINITY;
    for sample in samples.chunks_exact(t * d) {
        let displacements: Vec<f64> = sample
            .chunks_exact(d)
            .zip(truth.chunks_exact(d))
            .map(|(p, q)| p.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt())
            .collect();
        let ade = displacements.iter().sum::<f64>() / t as f64;
        min_ade = min_ade.min(ade);
        min_fde = min_fde.min(displacements[t - 1]);
    }
    Ok((min_ade, min_fde))
}

/// Per-step negative log-likelihood of the truth under a KDE of the `k` samples at that step.
///
/// Same layout as [`min_ade_fde`]: `samples` `[k, t, d]`, `truth` `[t, d]`. Returns `t` values;
/// average them for a trajectory score.
pub fn per_step_kde_nll(
    samples: &[f64],
    truth: &[f64],
    k: usize,
    t: usize,
    d: usize,
    rule: BandwidthRule,
) -> Result<Vec<f64>, StatsError> {
    check_trajectory_shapes(samples, truth, k, t, d)?;
    (0..t)
        .map(|step| {
            let at_step: Vec<f64> = (0..k)
                .flat_map(|s| {
                    let start = (s * t + step) * d;
                    samples[start..start + d].iter().copied()
                })
                .collect();
            let kde = GaussianKde::fit(&at_step, d, rule.clone())?;
            kde.nll(&truth[step * d..(step + 1) * d])
        })
        .collect()
}

/// `ln Σ exp(x_i)` without overflow or underflow.
///
/// - Empty input or all entries `-inf` gives `-inf` (the log of zero mass), never NaN.
/// - Any `+inf` entry gives `+inf`.
/// - Any NaN entry gives NaN (IEEE propagation; validate upstream if that matters).
pub fn log_sum_exp(values: &[f64]) -> f64 {
    if values.iter().any(|v| v.is_nan()) {
        return f64::NAN;
    }
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if max.is_infinite() {
        // -inf: nothing has mass (or empty); +inf: infinite mass. Avoids inf - inf = NaN below.
        return max;
    }
    max + values.iter().map(|v| (v - max).exp()).sum::<f64>().ln()
}

/// Normalised linear weights `w_i = exp(l_i - LSE(l))` from log weights, summing to 1.
///
/// Entries may be `-inf` (zero weight); errors on empty input, NaN or `+inf`, or when every
/// entry is `-inf` (no mass to normalise).
pub fn normalize_log_weights(log_weights: &[f64]) -> Result<Vec<f64>, StatsError> {
    if log_weights.is_empty() {
        return Err(StatsError::Empty("log_weights"));
    }
    if let Some(index) = log_weights.iter().position(|l| l.is_nan() || *l == f64::INFINITY) {
        return Err(StatsError::NonFinite { what: "log_weights", index });
    }
    let total = log_sum_exp(log_weights);
    if total == f64::NEG_INFINITY {
        return Err(StatsError::InvalidArgument("all log weights are -inf (no probability mass)".into()));
    }
    Ok(log_weights.iter().map(|l| (l - total).exp()).collect())
}

/// Effective sample size `1 / Σ w_i²` of normalised weights given in log space, in `[1, n]`.
pub fn effective_sample_size(log_weights: &[f64]) -> Result<f64, StatsError> {
    let w = normalize_log_weights(log_weights)?;
    Ok(1.0 / w.iter().map(|x| x * x).sum::<f64>())
}

/// Weighted mean and covariance of a flat `[n, dim]` point set with weights in log space.
///
/// Weights are normalised with log-sum-exp; the covariance is the weighted population
/// covariance `Σ_i w_i (x_i - μ)(x_i - μ)ᵀ` (no bias correction: particle weights are not
/// frequency counts). Returns `(mean [dim], cov [dim, dim] row-major)`.
pub fn weighted_mean_cov(points: &[f64], dim: usize, log_weights: &[f64]) -> Result<(Vec<f64>, Vec<f64>), StatsError> {
    if dim == 0 {
        return Err(StatsError::InvalidArgument("dimension must be > 0".into()));
    }
    check_finite(points, "points")?;
    if points.len() != log_weights.len() * dim {
        return Err(StatsError::Shape(format!(
            "{} point values for {} weights of {dim}-D points",
            points.len(),
            log_weights.len()
        )));
    }
    let weights = normalize_log_weights(log_weights)?;
    let mut mean = vec![0.0; dim];
    for (p, w) in points.chunks_exact(dim).zip(&weights) {
        for (m, x) in mean.iter_mut().zip(p) {
            *m += w * x;
        }
    }
    let mut cov = vec![0.0; dim * dim];
    for (p, w) in points.chunks_exact(dim).zip(&weights) {
        for r in 0..dim {
            let dr = p[r] - mean[r];
            for c in 0..dim {
                cov[r * dim + c] += w * dr * (p[c] - mean[c]);
            }
        }
    }
    Ok((mean, cov))
}

/// Weighted circular mean of angles (radians) with log weights: `atan2(Σ w sin θ, Σ w cos θ)`,
/// in `(-π, π]`. Errors if the weighted resultant vector is zero (direction undefined, e.g. two
/// equal-weight opposite angles).
pub fn weighted_circular_mean(angles: &[f64], log_weights: &[f64]) -> Result<f64, StatsError> {
    check_finite(angles, "angles")?;
    if angles.len() != log_weights.len() {
        return Err(StatsError::Shape(format!("{} angles for {} weights", angles.len(), log_weights.len())));
    }
    let weights = normalize_log_weights(log_weights)?;
    let (sin, cos) = angles.iter().zip(&weights).fold((0.0, 0.0), |(s, c), (a, w)| (s + w * a.sin(), c + w * a.cos()));
    if sin.hypot(cos) < 1e-12 {
        return Err(StatsError::InvalidArgument("circular mean undefined: weighted resultant length is zero".into()));
    }
    Ok(sin.atan2(cos))
}

/// Weighted quantile with linear (non-negative) weights: the smallest value `v` among those
/// with positive weight such that the normalised cumulative weight of values `<= v` reaches `p`
/// (inverse of the weighted empirical CDF, no interpolation). With equal weights this is
/// exactly the Hyndman-Fan type 1 quantile, the `⌈n p⌉`-th smallest of the `n` values,
/// whatever the weights' scale (no rounding of a cumulative sum decides the rank).
/// `p = 0` gives the smallest positively weighted value.
///
/// Errors on empty or non-finite input, length mismatch, negative weights, zero total weight,
/// or `p` outside `[0, 1]`.
pub fn weighted_quantile(values: &[f64], weights: &[f64], p: f64) -> Result<f64, StatsError> {
    weighted_quantiles(values, weights, &[p]).map(|q| q[0])
}

/// Several weighted quantiles at once (one sort); see [`weighted_quantile`] for the definition.
pub fn weighted_quantiles(values: &[f64], weights: &[f64], probabilities: &[f64]) -> Result<Vec<f64>, StatsError> {
    check_finite(values, "values")?;
    check_finite(weights, "weights")?;
    if values.len() != weights.len() {
        return Err(StatsError::Shape(format!("{} values for {} weights", values.len(), weights.len())));
    }
    if let Some(w) = weights.iter().find(|w| **w < 0.0) {
        return Err(StatsError::InvalidArgument(format!("negative weight {w}")));
    }
    if let Some(p) = probabilities.iter().find(|p| !(0.0..=1.0).contains(*p)) {
        return Err(StatsError::InvalidArgument(format!("quantile probability {p} outside [0, 1]")));
    }
    // Zero-weight values can never be a quantile, drop them before sorting.
    let mut pairs: Vec<(f64, f64)> =
        values.iter().zip(weights).filter(|(_, w)| **w > 0.0).map(|(v, w)| (*v, *w)).collect();
    if pairs.is_empty() {
        return Err(StatsError::InvalidArgument("total weight is zero".into()));
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = pairs.len();
    if pairs.iter().all(|(_, w)| *w == pairs[0].1) {
        // Equal weights: the exact rank, the `⌈n p⌉`-th smallest. A running sum of
        // `w / total` would put the rank a hair off at `p = i / n`, and differently for
        // weights 1 and 1 / n, so two callers (the calibration's centre and the
        // summary's median) would pick different samples.
        // `n p` within 1e-9 of a whole number is that number: `p = 0.07` means the 7th of 100,
        // not the 8th that the rounding of 0.07 * 100 = 7.000000000000001 would give.
        let rank = |p: f64| {
            let np = p * n as f64;
            let whole = np.round();
            let rank = if (np - whole).abs() <= 1e-9 * whole.max(1.0) { whole } else { np.ceil() };
            (rank as usize).clamp(1, n)
        };
        return Ok(probabilities.iter().map(|&p| pairs[rank(p) - 1].0).collect());
    }
    let total: f64 = pairs.iter().map(|(_, w)| w).sum();
    let mut cumulative = Vec::with_capacity(pairs.len());
    let mut running = 0.0;
    for (_, w) in &pairs {
        running += w / total;
        cumulative.push(running);
    }
    Ok(probabilities
        .iter()
        .map(|&p| {
            // Rounding can leave the last cumulative value a hair under 1; clamp to the end.
            let index = cumulative.partition_point(|&c| c < p).min(pairs.len() - 1);
            pairs[index].0
        })
        .collect())
}

/// A cluster (block) percentile-bootstrap interval of the mean of `values`,
/// where `clusters[i]` names the group of `values[i]`: each resample draws as
/// many groups as there are, with replacement, and takes the mean of all
/// values of the drawn groups. For values that are correlated within a group
/// (cases from the same recording) this is the honest interval; with every
/// value in its own group it is [`bootstrap_mean_interval`]. Returns
/// `(mean, lower, upper)`.
pub fn bootstrap_cluster_mean_interval(
    values: &[f64],
    clusters: &[usize],
    resamples: usize,
    level: f64,
    seed: u64,
) -> Result<(f64, f64, f64), StatsError> {
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    check_finite(values, "values")?;
    if clusters.len() != values.len() {
        return Err(StatsError::Shape(format!("{} cluster ids for {} values", clusters.len(), values.len())));
    }
    if resamples == 0 {
        return Err(StatsError::InvalidArgument("bootstrap needs at least one resample".into()));
    }
    if !(level > 0.0 && level < 1.0) {
        return Err(StatsError::InvalidArgument(format!("interval level must be in (0, 1), got {level}")));
    }
    // (sum, count) per group, in order of first appearance.
    let mut index: std::collections::HashMap<usize, usize> = std::collections::HashMap::new();
    let mut groups: Vec<(f64, usize)> = Vec::new();
    for (&v, &c) in values.iter().zip(clusters) {
        let g = *index.entry(c).or_insert_with(|| {
            groups.push((0.0, 0));
            groups.len() - 1
        });
        groups[g].0 += v;
        groups[g].1 += 1;
    }
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    let mut rng = StdRng::seed_from_u64(seed);
    let g = groups.len();
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| {
            let (sum, count) = (0..g).fold((0.0, 0usize), |(s, n), _| {
                let (gs, gn) = groups[rng.random_range(0..g)];
                (s + gs, n + gn)
            });
            sum / count as f64
        })
        .collect();
    means.sort_by(f64::total_cmp);
    let tail = (1.0 - level) / 2.0;
    Ok((mean, quantile_unchecked(&means, tail), quantile_unchecked(&means, 1.0 - tail)))
}

/// A percentile-bootstrap interval of the mean of `values`: `resamples` draws of
/// `values.len()` values with replacement (seeded), and the `(1 - level) / 2`
/// and `(1 + level) / 2` quantiles of their means. Returns `(mean, lower, upper)`.
/// [`bootstrap_cluster_mean_interval`] with every value in its own group.
pub fn bootstrap_mean_interval(
    values: &[f64],
    resamples: usize,
    level: f64,
    seed: u64,
) -> Result<(f64, f64, f64), StatsError> {
    let singletons: Vec<usize> = (0..values.len()).collect();
    bootstrap_cluster_mean_interval(values, &singletons, resamples, level, seed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    const TOL: f64 = 1e-12;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
    }

    /// W1 by the quantile-function formula for equal sizes: mean |a_(i) - b_(i)| of order
    /// statistics. An independent formula from the CDF integral used in the implementation.
    fn w1_equal_size_by_order_statistics(a: &[f64], b: &[f64]) -> f64 {
        let (a, b) = (sorted_copy(a), sorted_copy(b));
        a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>() / a.len() as f64
    }

    #[test]
    fn cluster_bootstrap_widens_for_correlated_groups_and_matches_singletons() {
        let mut rng = StdRng::seed_from_u64(12);
        // 10 groups of 8 identical values: really 10 observations, not 80.
        let group_values: Vec<f64> = (0..10).map(|_| rng.random_range(-1.0..1.0)).collect();
        let values: Vec<f64> = group_values.iter().flat_map(|&v| std::iter::repeat_n(v, 8)).collect();
        let clusters: Vec<usize> = (0..80).map(|i| i / 8).collect();
        let singletons: Vec<usize> = (0..80).collect();
        let (m, lo, hi) = bootstrap_cluster_mean_interval(&values, &clusters, 4000, 0.95, 1).unwrap();
        let (m1, lo1, hi1) = bootstrap_cluster_mean_interval(&values, &singletons, 4000, 0.95, 1).unwrap();
        let (_, lo10, hi10) = bootstrap_mean_interval(&group_values, 4000, 0.95, 1).unwrap();
        assert!((m - m1).abs() < 1e-12 && lo < m && m < hi);
        assert!(hi - lo > 2.0 * (hi1 - lo1), "cluster [{lo}, {hi}] vs naive [{lo1}, {hi1}]");
        // Equal-sized identical groups: the same spread as bootstrapping the 10 group values.
        assert!(((hi - lo) - (hi10 - lo10)).abs() < 0.15 * (hi10 - lo10));
        assert!(bootstrap_cluster_mean_interval(&values, &clusters[..5], 10, 0.9, 0).is_err());
        assert!(bootstrap_cluster_mean_interval(&[], &[], 10, 0.9, 0).is_err());
    }

    #[test]
    fn bootstrap_interval_covers_the_mean_and_narrows_with_more_cases() {
        let mut rng = StdRng::seed_from_u64(11);
        let few: Vec<f64> = (0..10).map(|_| rng.random_range(-1.0..3.0)).collect();
        let many: Vec<f64> = (0..1000).map(|_| rng.random_range(-1.0..3.0)).collect();
        let (m_few, lo_few, hi_few) = bootstrap_mean_interval(&few, 2000, 0.95, 1).unwrap();
        let (m_many, lo_many, hi_many) = bootstrap_mean_interval(&many, 2000, 0.95, 1).unwrap();
        assert!(lo_few < m_few && m_few < hi_few);
        assert!(lo_many < 1.0 && 1.0 < hi_many, "true mean 1 outside [{lo_many}, {hi_many}]");
        assert!((m_many - 1.0).abs() < 0.1);
        assert!(hi_many - lo_many < 0.5 * (hi_few - lo_few));
        // A constant sample has a zero-width interval; the draw is seeded.
        assert_eq!(bootstrap_mean_interval(&[2.0; 5], 100, 0.9, 3).unwrap(), (2.0, 2.0, 2.0));
        assert_eq!(bootstrap_mean_interval(&few, 500, 0.9, 4), bootstrap_mean_interval(&few, 500, 0.9, 4));
        assert!(bootstrap_mean_interval(&[], 10, 0.9, 0).is_err());
        assert!(bootstrap_mean_interval(&few, 0, 0.9, 0).is_err());
        assert!(bootstrap_mean_interval(&few, 10, 1.0, 0).is_err());
        assert!(bootstrap_mean_interval(&[1.0, f64::NAN], 10, 0.9, 0).is_err());
    }

    #[test]
    fn w1_of_point_masses_is_their_distance() {
        assert!(close(wasserstein1(&[1.5], &[-2.0]).unwrap(), 3.5, TOL));
        // Repeated point masses: still a point mass.
        assert!(close(wasserstein1(&[2.0, 2.0, 2.0], &[7.0]).unwrap(), 5.0, TOL));
    }

    #[test]
    fn w1_of_shifted_samples_is_the_shift() {
        let mut rng = StdRng::seed_from_u64(7);
        let a: Vec<f64> = (0..200).map(|_| rng.random_range(-3.0..3.0)).collect();
        let b: Vec<f64> = a.iter().map(|x| x + 0.75).collect();
        assert!(close(wasserstein1(&a, &b).unwrap(), 0.75, 1e-10));
    }

    #[test]
    fn w1_matches_hand_computed_unequal_sizes() {
        // a = {0, 1}, b = {0.5}: F_a - F_b is 0.5 on [0, 0.5) and 0.5 on [0.5, 1) -> W1 = 0.5.
        assert!(close(wasserstein1(&[0.0, 1.0], &[0.5]).unwrap(), 0.5, TOL));
        // a = {0, 0, 3}, b = {1, 2}: |F_a - F_b| = 2/3 on [0,1), 1/6 on [1,2), 1/3 on [2,3).
        let expected = 2.0 / 3.0 + 1.0 / 6.0 + 1.0 / 3.0;
        assert!(close(wasserstein1(&[0.0, 3.0, 0.0], &[2.0, 1.0]).unwrap(), expected, TOL));
    }

    #[test]
    fn w1_matches_order_statistics_formula_with_ties() {
        let mut rng = StdRng::seed_from_u64(11);
        // Integer-valued samples force many ties within and across samples.
        let a: Vec<f64> = (0..50).map(|_| rng.random_range(0..6) as f64).collect();
        let b: Vec<f64> = (0..50).map(|_| rng.random_range(1..8) as f64).collect();
        let expected = w1_equal_size_by_order_statistics(&a, &b);
        assert!(close(wasserstein1(&a, &b).unwrap(), expected, 1e-12));
    }

    #[test]
    fn w1_and_ks_reject_bad_input() {
        assert_eq!(wasserstein1(&[], &[1.0]), Err(StatsError::Empty("a")));
        assert_eq!(wasserstein1(&[1.0], &[0.0, f64::NAN]), Err(StatsError::NonFinite { what: "b", index: 1 }));
        assert!(ks_statistic(&[1.0], &[]).is_err());
        assert!(ks_statistic(&[f64::INFINITY], &[1.0]).is_err());
    }

    #[test]
    fn ks_of_identical_is_zero_and_disjoint_is_one() {
        let a = [3.0, 1.0, 2.0, 2.0, 5.0];
        assert_eq!(ks_statistic(&a, &a).unwrap(), 0.0);
        assert_eq!(ks_statistic(&[0.0, 1.0], &[2.0, 3.0, 4.0]).unwrap(), 1.0);
        // Touching supports: b starts where a ends; after x = 1 F_a = 1, F_b = 1/2.
        assert_eq!(ks_statistic(&[0.0, 1.0], &[1.0, 2.0]).unwrap(), 0.5);
    }

    #[test]
    fn ks_handles_ties_across_samples() {
        // a = {1,1,2}, b = {1,2,2}: after 1: F_a = 2/3, F_b = 1/3 -> 1/3; after 2: both 1.
        // Evaluating mid-tie (a's second 1 before b's 1) would wrongly give 2/3.
        let d = ks_statistic(&[1.0, 1.0, 2.0], &[1.0, 2.0, 2.0]).unwrap();
        assert!(close(d, 1.0 / 3.0, TOL));
    }

    #[test]
    fn kolmogorov_series_agree_and_match_known_values() {
        // The two series are independent identities; they must agree where both converge.
        for &lambda in &[0.6, 0.8, 1.0, 1.2, 1.5] {
            let alt = kolmogorov_survival_alternating(lambda);
            let theta = kolmogorov_survival_theta(lambda);
            assert!(close(alt, theta, 1e-10), "λ={lambda}: {alt} vs {theta}");
        }
        // Published critical value: P(K > 1.3581) ≈ 0.05 (the 5% two-sided KS critical value).
        assert!((kolmogorov_survival(1.3581) - 0.05).abs() < 1e-4);
        // 1% critical value 1.6276.
        assert!((kolmogorov_survival(1.6276) - 0.01).abs() < 1e-4);
        assert_eq!(kolmogorov_survival(0.0), 1.0);
        assert!(kolmogorov_survival(0.05) > 0.999_999);
    }

    #[test]
    fn ks_test_p_value_separates_same_and_shifted() {
        let mut rng = StdRng::seed_from_u64(3);
        let a: Vec<f64> = (0..400).map(|_| rng.random::<f64>()).collect();
        let b: Vec<f64> = (0..300).map(|_| rng.random::<f64>()).collect();
        let c: Vec<f64> = (0..300).map(|_| rng.random::<f64>() + 0.3).collect();
        let same = ks_test(&a, &b).unwrap();
        let shifted = ks_test(&a, &c).unwrap();
        assert!(same.p_value > 0.01, "same-distribution p = {}", same.p_value);
        assert!(shifted.p_value < 1e-6, "shifted p = {}", shifted.p_value);
        assert!(shifted.statistic > 0.2);
    }

    #[test]
    fn summary_matches_hand_values() {
        let s = summarize(&[4.0, 1.0, 3.0, 2.0, 5.0]).unwrap();
        assert_eq!(s.n, 5);
        assert!(close(s.mean, 3.0, TOL));
        // Sample variance of 1..=5 is 2.5.
        assert!(close(s.std, 2.5f64.sqrt(), TOL));
        assert_eq!((s.min, s.max), (1.0, 5.0));
        // Type 7 on 5 points: h = 4p. q05 -> h=0.2 -> 1.2; q25 -> 2; median 3; q75 4; q95 4.8.
        assert!(close(s.q05, 1.2, TOL));
        assert!(close(s.q25, 2.0, TOL));
        assert!(close(s.median, 3.0, TOL));
        assert!(close(s.q75, 4.0, TOL));
        assert!(close(s.q95, 4.8, TOL));
        let one = summarize(&[7.0]).unwrap();
        assert_eq!((one.std, one.median, one.q05), (0.0, 7.0, 7.0));
        assert!(summarize(&[]).is_err());
    }

    #[test]
    fn quantile_type7_interpolates_and_validates() {
        // numpy.quantile([10, 20, 30, 40], 0.1) = 13.0 (h = 0.3).
        assert!(close(quantile(&[10.0, 20.0, 30.0, 40.0], 0.1).unwrap(), 13.0, TOL));
        assert_eq!(quantile(&[10.0, 20.0], 1.0).unwrap(), 20.0);
        assert_eq!(quantile(&[10.0, 20.0], 0.0).unwrap(), 10.0);
        assert!(quantile(&[1.0, 2.0], 1.5).is_err());
        assert!(quantile(&[1.0, 2.0], f64::NAN).is_err());
        assert!(quantile(&[2.0, 1.0], 0.5).is_err());
        assert!(quantile(&[], 0.5).is_err());
    }

    fn normal_log_pdf(x: f64, mean: f64, sd: f64) -> f64 {
        let z = (x - mean) / sd;
        -0.5 * z * z - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }

    #[test]
    fn kde_of_one_point_is_the_normal_log_pdf() {
        let kde = GaussianKde::fit(&[1.5], 1, BandwidthRule::Fixed(0.4)).unwrap();
        for &x in &[1.5, 0.0, 3.0, -40.0] {
            let got = kde.log_density(&[x]).unwrap();
            assert!(close(got, normal_log_pdf(x, 1.5, 0.4), 1e-12), "x={x}");
        }
        // Far away the density underflows exp() but the log stays finite and exact.
        let far = kde.log_density(&[1.5 + 400.0]).unwrap();
        assert!(close(far, normal_log_pdf(401.5, 1.5, 0.4), 1e-12));
    }

    #[test]
    fn kde_matches_direct_mixture_and_scott_rule() {
        let pts = [0.0, 1.0, 2.0, 4.0];
        let kde = GaussianKde::fit(&pts, 1, BandwidthRule::Scott).unwrap();
        // Sample std of {0,1,2,4} = sqrt(35/12); Scott factor n^(-1/5).
        let sd = (35.0f64 / 12.0).sqrt() * 4f64.powf(-0.2);
        assert!(close(kde.bandwidth()[0], sd, 1e-12));
        let x = 1.3;
        let direct: f64 = pts.iter().map(|p| normal_log_pdf(x, *p, sd).exp()).sum::<f64>() / 4.0;
        assert!(close(kde.log_density(&[x]).unwrap(), direct.ln(), 1e-12));
        let silverman = GaussianKde::fit(&pts, 1, BandwidthRule::Silverman).unwrap();
        let sd_s = (35.0f64 / 12.0).sqrt() * (4.0f64 * 3.0 / 4.0).powf(-0.2);
        assert!(close(silverman.bandwidth()[0], sd_s, 1e-12));
    }

    #[test]
    fn kde_2d_is_product_of_1d_kernels() {
        let rows = vec![vec![0.0, 10.0], vec![1.0, 12.0]];
        let kde = GaussianKde::fit_rows(&rows, BandwidthRule::PerDimension(vec![0.5, 2.0])).unwrap();
        let x = [0.3, 11.0];
        let direct = (normal_log_pdf(0.3, 0.0, 0.5) + normal_log_pdf(11.0, 10.0, 2.0)).exp()
            + (normal_log_pdf(0.3, 1.0, 0.5) + normal_log_pdf(11.0, 12.0, 2.0)).exp();
        assert!(close(kde.log_density(&x).unwrap(), (direct / 2.0).ln(), 1e-12));
        assert!(kde.log_density(&[0.0]).is_err());
    }

    #[test]
    fn kde_zero_variance_dimension_uses_floor_not_nan() {
        // Second dimension is constant: Scott gives 0, the floor keeps it finite.
        let pts = [0.0, 5.0, 1.0, 5.0, 2.0, 5.0];
        let kde = GaussianKde::fit_with_floor(&pts, 2, BandwidthRule::Scott, 1e-3).unwrap();
        assert_eq!(kde.bandwidth()[1], 1e-3);
        let on = kde.log_density(&[1.0, 5.0]).unwrap();
        let off = kde.log_density(&[1.0, 6.0]).unwrap();
        assert!(on.is_finite() && off.is_finite() && off < on);
        assert!(GaussianKde::fit(&[1.0], 1, BandwidthRule::Scott).is_ok());
        assert!(GaussianKde::fit(&[1.0, 2.0, 3.0], 2, BandwidthRule::Scott).is_err());
        assert!(GaussianKde::fit(&[1.0], 1, BandwidthRule::Fixed(0.0)).is_err());
        assert!(GaussianKde::fit_rows(&[vec![1.0], vec![1.0, 2.0]], BandwidthRule::Scott).is_err());
    }

    #[test]
    fn min_ade_fde_hand_example() {
        // k=2 samples, t=2 steps, d=2. Truth: (0,0), (0,2).
        let truth = [0.0, 0.0, 0.0, 2.0];
        // Sample 0: offsets 3-4-5 triangle at both steps -> ADE 5, FDE 5.
        // Sample 1: exact at step 0, off by 1 at the end -> ADE 0.5, FDE 1.
        let samples = [3.0, 4.0, 3.0, 6.0, 0.0, 0.0, 1.0, 2.0];
        let (ade, fde) = min_ade_fde(&samples, &truth, 2, 2, 2).unwrap();
        assert!(close(ade, 0.5, TOL));
        assert!(close(fde, 1.0, TOL));
        assert!(min_ade_fde(&samples, &truth, 2, 2, 3).is_err());
        assert!(min_ade_fde(&samples[..7], &truth, 2, 2, 2).is_err());
        assert!(min_ade_fde(&[], &[], 0, 1, 1).is_err());
    }

    #[test]
    fn min_ade_and_fde_can_come_from_different_samples() {
        let truth = [0.0, 0.0, 0.0];
        // d=1, t=3. Sample 0: errors 0,0,3 (ADE 1, FDE 3). Sample 1: errors 2,2,0.5 (ADE 1.5, FDE 0.5).
        let samples = [0.0, 0.0, 3.0, 2.0, -2.0, 0.5];
        let (ade, fde) = min_ade_fde(&samples, &truth, 2, 3, 1).unwrap();
        assert!(close(ade, 1.0, TOL));
        assert!(close(fde, 0.5, TOL));
    }

    #[test]
    fn per_step_nll_matches_direct_kde() {
        // k=3, t=2, d=1.
        let samples = [0.0, 1.0, 0.5, 2.0, 1.0, 4.0];
        let truth = [0.4, 2.5];
        let nll = per_step_kde_nll(&samples, &truth, 3, 2, 1, BandwidthRule::Fixed(0.5)).unwrap();
        let step1 = GaussianKde::fit(&[1.0, 2.0, 4.0], 1, BandwidthRule::Fixed(0.5)).unwrap();
        assert_eq!(nll.len(), 2);
        assert!(close(nll[1], -step1.log_density(&[2.5]).unwrap(), 1e-12));
    }

    #[test]
    fn log_sum_exp_edge_cases() {
        let ninf = f64::NEG_INFINITY;
        assert_eq!(log_sum_exp(&[]), ninf);
        assert_eq!(log_sum_exp(&[ninf, ninf]), ninf);
        assert!(close(log_sum_exp(&[ninf, 0.0]), 0.0, TOL));
        assert!(close(log_sum_exp(&[2f64.ln(), 3f64.ln()]), 5f64.ln(), TOL));
        // Would overflow / underflow naively.
        assert!(close(log_sum_exp(&[1000.0, 1000.0]), 1000.0 + 2f64.ln(), TOL));
        assert!(close(log_sum_exp(&[-1000.0, -1000.0]), -1000.0 + 2f64.ln(), TOL));
        assert_eq!(log_sum_exp(&[f64::INFINITY, 1.0]), f64::INFINITY);
        assert!(log_sum_exp(&[f64::NAN, 1.0]).is_nan());
    }

    #[test]
    fn weighted_mean_cov_equal_weights_is_plain_population_formula() {
        let mut rng = StdRng::seed_from_u64(5);
        let n = 30;
        let pts: Vec<f64> = (0..n * 2).map(|_| rng.random_range(-2.0..2.0)).collect();
        let (mean, cov) = weighted_mean_cov(&pts, 2, &vec![-3.7; n]).unwrap();
        let xs: Vec<f64> = pts.iter().step_by(2).copied().collect();
        let ys: Vec<f64> = pts.iter().skip(1).step_by(2).copied().collect();
        let mx = xs.iter().sum::<f64>() / n as f64;
        let my = ys.iter().sum::<f64>() / n as f64;
        // E[xy] - E[x]E[y] form: a different formula from the centred accumulation.
        let exy = xs.iter().zip(&ys).map(|(x, y)| x * y).sum::<f64>() / n as f64;
        let exx = xs.iter().map(|x| x * x).sum::<f64>() / n as f64;
        let eyy = ys.iter().map(|y| y * y).sum::<f64>() / n as f64;
        assert!(close(mean[0], mx, 1e-12) && close(mean[1], my, 1e-12));
        assert!(close(cov[0], exx - mx * mx, 1e-10));
        assert!(close(cov[1], exy - mx * my, 1e-10));
        assert!(close(cov[2], cov[1], 0.0));
        assert!(close(cov[3], eyy - my * my, 1e-10));
    }

    #[test]
    fn weighted_mean_cov_handles_extreme_and_zero_log_weights() {
        // Weights 1:3 given as log weights around -2000 (exp underflows to 0 naively), plus a
        // -inf (zero weight) particle far away that must not contribute.
        let pts = [0.0, 4.0, 1000.0];
        let lw = [-2000.0, -2000.0 + 3f64.ln(), f64::NEG_INFINITY];
        let (mean, cov) = weighted_mean_cov(&pts, 1, &lw).unwrap();
        assert!(close(mean[0], 3.0, 1e-12));
        // 0.25 * 9 + 0.75 * 1 = 3.
        assert!(close(cov[0], 3.0, 1e-12));
        assert!(weighted_mean_cov(&pts, 1, &[f64::NEG_INFINITY; 3]).is_err());
        assert!(weighted_mean_cov(&pts, 1, &[0.0, f64::NAN, 0.0]).is_err());
        assert!(weighted_mean_cov(&pts, 1, &[0.0, 0.0]).is_err());
    }

    #[test]
    fn effective_sample_size_extremes() {
        assert!(close(effective_sample_size(&[0.5; 8]).unwrap(), 8.0, 1e-12));
        let degenerate = [0.0, f64::NEG_INFINITY, f64::NEG_INFINITY];
        assert!(close(effective_sample_size(&degenerate).unwrap(), 1.0, 1e-12));
    }

    #[test]
    fn circular_mean_wraps_around_pi() {
        let pi = std::f64::consts::PI;
        // 170° and -170° average to 180°, not 0° as the linear mean would say.
        let m = weighted_circular_mean(&[pi - 0.1745, -pi + 0.1745], &[0.0, 0.0]).unwrap();
        assert!(close(m.abs(), pi, 1e-9));
        let m = weighted_circular_mean(&[0.0, pi / 2.0], &[3f64.ln(), 0.0]).unwrap();
        assert!(close(m, (1.0f64).atan2(3.0), 1e-12));
        assert!(weighted_circular_mean(&[0.0, pi], &[0.0, 0.0]).is_err());
    }

    #[test]
    fn weighted_quantile_hand_values() {
        let v = [3.0, 1.0, 2.0, 10.0];
        let w = [1.0, 1.0, 2.0, 0.0];
        // Sorted positive-weight values 1 (0.25), 2 (0.5), 3 (0.25): CDF 0.25, 0.75, 1.0.
        assert_eq!(weighted_quantile(&v, &w, 0.0).unwrap(), 1.0);
        assert_eq!(weighted_quantile(&v, &w, 0.25).unwrap(), 1.0);
        assert_eq!(weighted_quantile(&v, &w, 0.26).unwrap(), 2.0);
        assert_eq!(weighted_quantile(&v, &w, 0.75).unwrap(), 2.0);
        assert_eq!(weighted_quantile(&v, &w, 0.9).unwrap(), 3.0);
        // The zero-weight 10 is never returned, even at p = 1.
        assert_eq!(weighted_quantile(&v, &w, 1.0).unwrap(), 3.0);
        assert_eq!(weighted_quantiles(&v, &w, &[0.1, 0.5, 0.95]).unwrap(), vec![1.0, 2.0, 3.0]);
        assert!(weighted_quantile(&v, &[1.0, -1.0, 1.0, 1.0], 0.5).is_err());
        assert!(weighted_quantile(&v, &[0.0; 4], 0.5).is_err());
        assert!(weighted_quantile(&v, &w[..3], 0.5).is_err());
        assert!(weighted_quantile(&v, &w, -0.1).is_err());
    }

    #[test]
    fn equal_weights_give_the_exact_type_1_rank_whatever_their_scale() {
        // Weights 1 and 1 / n once gave different samples at p = i / n (a running sum of
        // 0.01 reaches 0.5 a hair late); the calibration and the summary use different scales.
        let n = 100;
        let values: Vec<f64> = (0..n).map(|i| ((i * 37) % n) as f64).collect();
        let p: Vec<f64> = (0..=n).map(|i| i as f64 / n as f64).chain([0.05, 0.07, 0.5, 0.95, 0.999]).collect();
        let ones = weighted_quantiles(&values, &vec![1.0; n], &p).unwrap();
        let unit = weighted_quantiles(&values, &vec![1.0 / n as f64; n], &p).unwrap();
        assert_eq!(ones, unit);
        // The ceil(n p)-th smallest (0-based value i is the (i + 1)-th smallest).
        for (i, q) in ones.iter().take(n + 1).enumerate() {
            assert_eq!(*q, i.max(1) as f64 - 1.0, "p = {i} / {n}");
        }
        assert_eq!(&ones[n + 1..], &[4.0, 6.0, 49.0, 94.0, 99.0]);
    }

    #[test]
    fn weighted_quantile_equal_weights_is_type1() {
        // Type 1 (inverse ECDF): smallest x_(k) with k/n >= p.
        let mut rng = StdRng::seed_from_u64(9);
        let v: Vec<f64> = (0..37).map(|_| rng.random_range(0.0..1.0)).collect();
        let sorted = sorted_copy(&v);
        for &p in &[0.01, 0.1, 0.5, 0.9, 0.99] {
            let k = (p * 37.0f64).ceil() as usize;
            let expected = sorted[k.max(1) - 1];
            assert_eq!(weighted_quantile(&v, &[2.5; 37], p).unwrap(), expected, "p={p}");
        }
    }

    fn small_sample() -> impl Strategy<Value = Vec<f64>> {
        prop::collection::vec(-50.0f64..50.0, 1..12)
    }

    proptest! {
        #[test]
        fn prop_w1_symmetric_nonnegative(a in small_sample(), b in small_sample()) {
            let ab = wasserstein1(&a, &b).unwrap();
            let ba = wasserstein1(&b, &a).unwrap();
            prop_assert!(ab >= 0.0);
            prop_assert!(close(ab, ba, 1e-12));
            prop_assert!(wasserstein1(&a, &a).unwrap() == 0.0);
        }

        #[test]
        fn prop_w1_triangle_inequality(a in small_sample(), b in small_sample(), c in small_sample()) {
            let ab = wasserstein1(&a, &b).unwrap();
            let bc = wasserstein1(&b, &c).unwrap();
            let ac = wasserstein1(&a, &c).unwrap();
            prop_assert!(ac <= ab + bc + 1e-9, "{} > {} + {}", ac, ab, bc);
        }

        #[test]
        fn prop_w1_bounded_by_mean_shift_and_range(a in small_sample(), b in small_sample()) {
            // |mean_a - mean_b| <= W1 <= max - min of the union.
            let w = wasserstein1(&a, &b).unwrap();
            let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
            let all: Vec<f64> = a.iter().chain(&b).copied().collect();
            let span = all.iter().copied().fold(f64::MIN, f64::max) - all.iter().copied().fold(f64::MAX, f64::min);
            prop_assert!((mean(&a) - mean(&b)).abs() <= w + 1e-9);
            prop_assert!(w <= span + 1e-9);
        }

        #[test]
        fn prop_ks_in_unit_interval_and_symmetric(a in small_sample(), b in small_sample()) {
            let d = ks_statistic(&a, &b).unwrap();
            prop_assert!((0.0..=1.0).contains(&d));
            prop_assert!(close(d, ks_statistic(&b, &a).unwrap(), 1e-15));
            let p = ks_test(&a, &b).unwrap().p_value;
            prop_assert!((0.0..=1.0).contains(&p));
        }

        #[test]
        fn prop_weighted_mean_invariant_to_log_weight_shift(
            pts in prop::collection::vec(-10.0f64..10.0, 2..20),
            shift in -800.0f64..800.0,
            seed in 0u64..1000,
        ) {
            let n = pts.len() / 2;
            let pts = &pts[..n * 2];
            let mut rng = StdRng::seed_from_u64(seed);
            let lw: Vec<f64> = (0..n).map(|_| rng.random_range(-5.0..5.0)).collect();
            let shifted: Vec<f64> = lw.iter().map(|l| l + shift).collect();
            let (m1, c1) = weighted_mean_cov(pts, 2, &lw).unwrap();
            let (m2, c2) = weighted_mean_cov(pts, 2, &shifted).unwrap();
            for (x, y) in m1.iter().zip(&m2).chain(c1.iter().zip(&c2)) {
                prop_assert!(close(*x, *y, 1e-9), "{} vs {}", x, y);
            }
        }

        #[test]
        fn prop_quantile_monotone_and_within_range(a in small_sample(), p in 0.0f64..1.0, q in 0.0f64..1.0) {
            let s = sorted_copy(&a);
            let (lo, hi) = if p <= q { (p, q) } else { (q, p) };
            let ql = quantile(&s, lo).unwrap();
            let qh = quantile(&s, hi).unwrap();
            prop_assert!(ql <= qh + 1e-12);
            prop_assert!(s[0] <= ql && qh <= s[s.len() - 1]);
        }
    }
}
