//! A full-covariance Gaussian mixture fitted by expectation-maximisation, for
//! the GMR baseline ([`super::gmr`]).
//!
//! Written here rather than taken from linfa-clustering 0.8.1 because that
//! crate's E-step normalises the responsibilities as `ln(Σ exp(log p))`
//! without subtracting the maximum: in 50+ dimensions with tight components the
//! log densities of far points are below -745, `exp` underflows to 0 and the
//! responsibilities become NaN. It also turns a component that loses its points
//! into a hard error and a run that has not converged after the iteration limit
//! into an error instead of a result, and brings ndarray and a second `rand`.
//!
//! Invariants of a fitted mixture: weights are positive and sum to 1; every
//! covariance is symmetric positive definite (the regularisation
//! [`EmConfig::reg_covar`] is added to its diagonal after every M-step);
//! responsibilities are computed in log space with the log-sum-exp shift.
//! Initialisation is k-means++ seeding followed by Lloyd iterations, from a
//! seeded [`StdRng`], so a fit is reproducible. A component whose effective
//! count falls below [`MIN_COMPONENT_COUNT`] is re-seeded at the worst-fitted
//! sample with the data's diagonal covariance (counted in [`EmReport::reseeded`]).

use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::BaselineError;

/// Effective sample count below which a component is re-seeded.
pub const MIN_COMPONENT_COUNT: f64 = 2.0;
/// Most re-seeds per fit before EM gives up (a sign of too many components).
const MAX_RESEEDS_PER_COMPONENT: usize = 10;

/// EM settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmConfig {
    /// Mixture components.
    pub components: usize,
    /// Most EM iterations.
    pub max_iterations: usize,
    /// Stop when the mean log-likelihood per sample changes by less than this.
    pub tolerance: f64,
    /// Added to every covariance diagonal (in the units of the data).
    pub reg_covar: f64,
    /// Seed of the initialisation and of the subsample.
    pub seed: u64,
    /// Lloyd iterations after the k-means++ seeding.
    pub kmeans_iterations: usize,
    /// Largest number of samples used; more are subsampled (seeded) to bound the cost.
    pub max_samples: usize,
}

impl Default for EmConfig {
    fn default() -> Self {
        Self {
            components: 8,
            max_iterations: 200,
            tolerance: 1e-4,
            reg_covar: 1e-4,
            seed: 0,
            kmeans_iterations: 25,
            max_samples: 100_000,
        }
    }
}

impl EmConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), BaselineError> {
        let bad = |m: &str| Err(BaselineError::InvalidConfig(format!("EM: {m}")));
        if self.components == 0 || self.components > 1024 {
            return bad("components must be between 1 and 1024");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations must be at least 1");
        }
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return bad("tolerance must be finite and non-negative");
        }
        if !(self.reg_covar.is_finite() && self.reg_covar > 0.0) {
            return bad("reg_covar must be positive and finite");
        }
        if self.max_samples == 0 {
            return bad("max_samples must be at least 1");
        }
        Ok(())
    }
}

/// What a fit did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmReport {
    /// EM iterations run.
    pub iterations: usize,
    /// Whether the tolerance was reached before the iteration limit.
    pub converged: bool,
    /// Mean log-likelihood per sample of the used samples under the final mixture.
    pub mean_log_likelihood: f64,
    /// Mean log-likelihood after each iteration.
    pub history: Vec<f64>,
    /// Components re-seeded because they lost their samples.
    pub reseeded: usize,
    /// Samples used (after subsampling).
    pub samples_used: usize,
}

/// A mixture of full-covariance Gaussians.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianMixture {
    /// Component weights (positive, sum 1).
    pub weights: Vec<f64>,
    /// Component means, each of the data dimension.
    pub means: Vec<DVector<f64>>,
    /// Component covariances, symmetric positive definite.
    pub covariances: Vec<DMatrix<f64>>,
}

/// Per component: the inverse Cholesky factor `W = L^{-1}` and `Σ ln L_ii`.
struct Factor {
    inverse_chol: DMatrix<f64>,
    half_log_det: f64,
}

fn factor(cov: &DMatrix<f64>, what: usize) -> Result<Factor, BaselineError> {
    let d = cov.nrows();
    let chol = cov
        .clone()
        .cholesky()
        .ok_or_else(|| BaselineError::Fit(format!("covariance of component {what} is not positive definite")))?;
    let l = chol.l();
    let half_log_det = l.diagonal().iter().map(|v| v.ln()).sum();
    let inverse_chol = l
        .solve_lower_triangular(&DMatrix::identity(d, d))
        .ok_or_else(|| BaselineError::Fit(format!("covariance of component {what} is singular")))?;
    Ok(Factor { inverse_chol, half_log_det })
}

/// `ln Σ exp(v)` without overflow or underflow.
pub fn log_sum_exp(values: &[f64]) -> f64 {
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    max + values.iter().map(|v| (v - max).exp()).sum::<f64>().ln()
}

impl GaussianMixture {
    /// Number of components.
    pub fn components(&self) -> usize {
        self.weights.len()
    }

    /// Data dimension.
    pub fn dim(&self) -> usize {
        self.means.first().map_or(0, |m| m.len())
    }

    /// Checks sizes, finiteness, weights and positive definiteness.
    pub fn validate(&self) -> Result<(), BaselineError> {
        let bad = |m: String| Err(BaselineError::Fit(m));
        let (k, d) = (self.components(), self.dim());
        if k == 0 || d == 0 {
            return bad("the mixture is empty".into());
        }
        if self.means.len() != k || self.covariances.len() != k {
            return bad("weights, means and covariances have different counts".into());
        }
        for (i, (m, c)) in self.means.iter().zip(&self.covariances).enumerate() {
            if m.len() != d || c.nrows() != d || c.ncols() != d {
                return bad(format!("component {i} has the wrong dimension"));
            }
            if m.iter().chain(c.iter()).any(|v| !v.is_finite()) {
                return bad(format!("component {i} has a non-finite value"));
            }
            let asym = (c - c.transpose()).abs().max();
            if asym > 1e-6 * c.abs().max().max(1.0) {
                return bad(format!("covariance of component {i} is not symmetric"));
            }
            factor(c, i)?;
        }
        if self.weights.iter().any(|w| !(w.is_finite() && *w > 0.0)) {
            return bad("weights must be positive and finite".into());
        }
        let total: f64 = self.weights.iter().sum();
        if (total - 1.0).abs() > 1e-4 {
            return bad(format!("weights sum to {total}, not 1"));
        }
        Ok(())
    }

    /// `ln w_k + ln N(x_i; μ_k, Σ_k)` for every sample (rows of `data`) and component: `[N, K]`.
    fn weighted_log_densities(&self, data: &DMatrix<f64>) -> Result<DMatrix<f64>, BaselineError> {
        let (n, d) = data.shape();
        let k = self.components();
        let mut out = DMatrix::zeros(n, k);
        let constant = -0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
        for c in 0..k {
            let f = factor(&self.covariances[c], c)?;
            let mut diff = data.clone();
            for j in 0..d {
                let mu = self.means[c][j];
                diff.column_mut(j).add_scalar_mut(-mu);
            }
            // Rows of diff · W^T are W (x_i - μ); their squared norms are the Mahalanobis distances.
            let z = diff * f.inverse_chol.transpose();
            let base = self.weights[c].ln() + constant - f.half_log_det;
            for i in 0..n {
                out[(i, c)] = base - 0.5 * z.row(i).norm_squared();
            }
        }
        Ok(out)
    }

    /// Log-likelihood of every sample (rows of `data`) under the mixture.
    pub fn log_likelihoods(&self, data: &DMatrix<f64>) -> Result<Vec<f64>, BaselineError> {
        if data.ncols() != self.dim() {
            return Err(BaselineError::InvalidData(format!(
                "samples have {} components, the mixture {}",
                data.ncols(),
                self.dim()
            )));
        }
        let w = self.weighted_log_densities(data)?;
        Ok((0..data.nrows()).map(|i| log_sum_exp(&w.row(i).iter().copied().collect::<Vec<_>>())).collect())
    }
}

/// Responsibilities `[N, K]` (rows sum to 1) and the per-sample log-likelihoods.
fn e_step(mixture: &GaussianMixture, data: &DMatrix<f64>) -> Result<(DMatrix<f64>, Vec<f64>), BaselineError> {
    let mut resp = mixture.weighted_log_densities(data)?;
    let mut log_lik = Vec::with_capacity(data.nrows());
    let mut row = vec![0.0; resp.ncols()];
    for i in 0..resp.nrows() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = resp[(i, c)];
        }
        let lse = log_sum_exp(&row);
        for (c, v) in row.iter().enumerate() {
            resp[(i, c)] = (v - lse).exp();
        }
        log_lik.push(lse);
    }
    Ok((resp, log_lik))
}

/// Diagonal covariance of all samples plus the regularisation (used to re-seed).
fn global_diagonal_covariance(data: &DMatrix<f64>, reg: f64) -> DMatrix<f64> {
    let n = data.nrows() as f64;
    let var = DVector::from_iterator(
        data.ncols(),
        data.column_iter().map(|col| {
            let mean = col.sum() / n;
            col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n + reg
        }),
    );
    DMatrix::from_diagonal(&var)
}

/// Weights, means and covariances from responsibilities. Components whose
/// effective count is below [`MIN_COMPONENT_COUNT`] are re-seeded at the sample
/// with the lowest `log_lik` not yet used for a re-seed.
fn m_step(
    data: &DMatrix<f64>,
    resp: &DMatrix<f64>,
    reg: f64,
    log_lik: &[f64],
    reseeded: &mut usize,
) -> Result<GaussianMixture, BaselineError> {
    let (n, d) = data.shape();
    let k = resp.ncols();
    let mut weights = Vec::with_capacity(k);
    let mut means = Vec::with_capacity(k);
    let mut covariances = Vec::with_capacity(k);
    // Worst-fitted samples first, for re-seeding.
    let mut worst: Vec<usize> = (0..n).collect();
    worst.sort_by(|&a, &b| log_lik[a].total_cmp(&log_lik[b]));
    let mut next_worst = 0;
    for c in 0..k {
        let r = resp.column(c);
        let nk: f64 = r.sum();
        if nk.is_nan() || nk < MIN_COMPONENT_COUNT {
            *reseeded += 1;
            if *reseeded > MAX_RESEEDS_PER_COMPONENT * k {
                return Err(BaselineError::Fit(format!(
                    "components keep losing their samples ({} re-seeds); use fewer components",
                    *reseeded - 1
                )));
            }
            let pick = worst[next_worst.min(n - 1)];
            next_worst += 1;
            weights.push(1.0 / n as f64);
            means.push(data.row(pick).transpose());
            covariances.push(global_diagonal_covariance(data, reg));
            continue;
        }
        let mean = data.tr_mul(&r) / nk;
        let mut diff = data.clone();
        let sqrt_r: Vec<f64> = r.iter().map(|v| v.max(0.0).sqrt()).collect();
        for j in 0..d {
            let mu = mean[j];
            for (v, s) in diff.column_mut(j).iter_mut().zip(&sqrt_r) {
                *v = (*v - mu) * s;
            }
        }
        let mut cov = diff.tr_mul(&diff) / nk;
        // Exact symmetry (the product is symmetric up to rounding), then regularise.
        cov = (&cov + cov.transpose()) * 0.5;
        for j in 0..d {
            cov[(j, j)] += reg;
        }
        weights.push(nk / n as f64);
        means.push(mean);
        covariances.push(cov);
    }
    let total: f64 = weights.iter().sum();
    weights.iter_mut().for_each(|w| *w /= total);
    Ok(GaussianMixture { weights, means, covariances })
}

/// k-means++ seeding and Lloyd iterations; returns hard responsibilities `[N, K]`.
fn kmeans_responsibilities(data: &DMatrix<f64>, k: usize, iterations: usize, rng: &mut StdRng) -> DMatrix<f64> {
    let n = data.nrows();
    let rows: Vec<DVector<f64>> = (0..n).map(|i| data.row(i).transpose()).collect();
    let mut centres: Vec<DVector<f64>> = vec![rows[rng.random_range(0..n)].clone()];
    let mut nearest: Vec<f64> = rows.iter().map(|x| (x - &centres[0]).norm_squared()).collect();
    while centres.len() < k {
        let total: f64 = nearest.iter().sum();
        let pick = if total > 0.0 {
            let mut target = rng.random::<f64>() * total;
            let mut chosen = n - 1;
            for (i, &w) in nearest.iter().enumerate() {
                if target < w {
                    chosen = i;
                    break;
                }
                target -= w;
            }
            chosen
        } else {
            // All samples coincide with a centre: any sample will do.
            rng.random_range(0..n)
        };
        let centre = rows[pick].clone();
        for (d2, x) in nearest.iter_mut().zip(&rows) {
            *d2 = d2.min((x - &centre).norm_squared());
        }
        centres.push(centre);
    }
    let assign = |centres: &[DVector<f64>]| -> Vec<usize> {
        rows.iter()
            .map(|x| {
                (0..centres.len())
                    .min_by(|&a, &b| (x - &centres[a]).norm_squared().total_cmp(&(x - &centres[b]).norm_squared()))
                    .unwrap_or(0)
            })
            .collect()
    };
    let mut labels = assign(&centres);
    for _ in 0..iterations {
        let mut sums = vec![DVector::zeros(data.ncols()); k];
        let mut counts = vec![0usize; k];
        for (x, &l) in rows.iter().zip(&labels) {
            sums[l] += x;
            counts[l] += 1;
        }
        for c in 0..k {
            if counts[c] > 0 {
                centres[c] = &sums[c] / counts[c] as f64;
            }
        }
        let next = assign(&centres);
        if next == labels {
            break;
        }
        labels = next;
    }
    let mut resp = DMatrix::zeros(n, k);
    for (i, &l) in labels.iter().enumerate() {
        resp[(i, l)] = 1.0;
    }
    resp
}

/// Fits a mixture to the rows of `data` (`[N, d]`). With `init`, EM starts
/// from that mixture (warm start, e.g. fine-tuning on new data) instead of
/// k-means++; its component count overrides `config.components`.
pub fn fit(
    data: &DMatrix<f64>,
    config: &EmConfig,
    init: Option<&GaussianMixture>,
) -> Result<(GaussianMixture, EmReport), BaselineError> {
    config.validate()?;
    let (n, d) = data.shape();
    if d == 0 {
        return Err(BaselineError::InvalidData("samples have no components".into()));
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err(BaselineError::InvalidData("samples contain non-finite values".into()));
    }
    let components = init.map_or(config.components, GaussianMixture::components);
    if n < 2 * components {
        return Err(BaselineError::InvalidData(format!("{n} samples are too few for {components} components")));
    }
    let mut rng = StdRng::seed_from_u64(config.seed);
    let subset;
    let data = if n > config.max_samples {
        let mut picks = rand::seq::index::sample(&mut rng, n, config.max_samples).into_vec();
        picks.sort_unstable();
        subset = data.select_rows(picks.iter());
        &subset
    } else {
        data
    };
    let mut reseeded = 0;
    let mut mixture = match init {
        Some(m) => {
            m.validate()?;
            if m.dim() != d {
                return Err(BaselineError::InvalidData(format!(
                    "samples have {d} components, the initial mixture {}",
                    m.dim()
                )));
            }
            m.clone()
        }
        None => {
            let resp = kmeans_responsibilities(data, components, config.kmeans_iterations, &mut rng);
            let zeros = vec![0.0; data.nrows()];
            m_step(data, &resp, config.reg_covar, &zeros, &mut reseeded)?
        }
    };
    let mut history = Vec::new();
    let mut previous = f64::NEG_INFINITY;
    let mut converged = false;
    let mut iterations = 0;
    for _ in 0..config.max_iterations {
        let (resp, log_lik) = e_step(&mixture, data)?;
        let mean = log_lik.iter().sum::<f64>() / log_lik.len() as f64;
        if !mean.is_finite() {
            return Err(BaselineError::Fit(format!("mean log-likelihood became {mean}")));
        }
        history.push(mean);
        if (mean - previous).abs() < config.tolerance {
            converged = true;
            break;
        }
        previous = mean;
        mixture = m_step(data, &resp, config.reg_covar, &log_lik, &mut reseeded)?;
        iterations += 1;
    }
    let final_ll = mixture.log_likelihoods(data)?;
    let mean_log_likelihood = final_ll.iter().sum::<f64>() / final_ll.len() as f64;
    Ok((
        mixture,
        EmReport { iterations, converged, mean_log_likelihood, history, reseeded, samples_used: data.nrows() },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::StandardNormal;

    /// Samples of a known 2-D mixture: weights (0.3, 0.7), distinct means and correlations.
    fn two_blobs(n: usize, seed: u64) -> DMatrix<f64> {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut data = DMatrix::zeros(n, 2);
        for i in 0..n {
            let (z1, z2): (f64, f64) = (rng.sample(StandardNormal), rng.sample(StandardNormal));
            let (x, y) = if rng.random::<f64>() < 0.3 {
                (-4.0 + 0.5 * z1, 2.0 + 0.5 * z2)
            } else {
                // Correlated: y = 0.8 x + noise around (3, -1).
                (3.0 + z1, -1.0 + 0.8 * z1 + 0.3 * z2)
            };
            data[(i, 0)] = x;
            data[(i, 1)] = y;
        }
        data
    }

    #[test]
    fn recovers_a_known_two_component_mixture() {
        let data = two_blobs(4000, 1);
        let config = EmConfig { components: 2, seed: 3, reg_covar: 1e-6, ..EmConfig::default() };
        let (m, report) = fit(&data, &config, None).unwrap();
        assert!(report.converged, "{report:?}");
        let small = if m.means[0][0] < 0.0 { 0 } else { 1 };
        let big = 1 - small;
        assert!((m.weights[small] - 0.3).abs() < 0.03, "{:?}", m.weights);
        assert!((&m.means[small] - DVector::from_vec(vec![-4.0, 2.0])).norm() < 0.1);
        assert!((&m.means[big] - DVector::from_vec(vec![3.0, -1.0])).norm() < 0.1);
        let c = &m.covariances[big];
        assert!((c[(0, 0)] - 1.0).abs() < 0.1 && (c[(0, 1)] - 0.8).abs() < 0.1 && (c[(1, 1)] - 0.73).abs() < 0.1);
        assert!((m.covariances[small][(0, 0)] - 0.25).abs() < 0.05);
        // The log-likelihood never decreases along EM (up to rounding).
        assert!(report.history.windows(2).all(|w| w[1] >= w[0] - 1e-9), "{:?}", report.history);
        // Same seed, same fit.
        assert_eq!(fit(&data, &config, None).unwrap().0, m);
    }

    /// Far-apart tight clusters in many dimensions: the log densities of most
    /// samples under most components are far below -745 (exp underflows), which
    /// log-space responsibilities must survive.
    #[test]
    fn log_space_responsibilities_survive_underflow() {
        let (n, d) = (600, 40);
        let mut rng = StdRng::seed_from_u64(9);
        let data = DMatrix::from_fn(n, d, |i, _| {
            let centre = (i % 3) as f64 * 1000.0;
            centre + 0.01 * rng.sample::<f64, _>(StandardNormal)
        });
        let config = EmConfig { components: 3, reg_covar: 1e-8, ..EmConfig::default() };
        let (m, report) = fit(&data, &config, None).unwrap();
        assert!(report.mean_log_likelihood.is_finite());
        let mut w = m.weights.clone();
        w.sort_by(f64::total_cmp);
        assert!(w.iter().all(|w| (w - 1.0 / 3.0).abs() < 1e-9), "{w:?}");
        // A point between the clusters has an extremely low but finite likelihood.
        let between = DMatrix::from_element(1, d, 500.0);
        let ll = m.log_likelihoods(&between).unwrap()[0];
        assert!(ll.is_finite() && ll < -1e6, "{ll}");
    }

    #[test]
    fn warm_start_from_a_fit_stays_put_and_validation_catches_bad_mixtures() {
        let data = two_blobs(2000, 4);
        let config = EmConfig { components: 2, ..EmConfig::default() };
        let (m, _) = fit(&data, &config, None).unwrap();
        let (again, report) = fit(&data, &EmConfig { max_iterations: 3, ..config.clone() }, Some(&m)).unwrap();
        assert!(report.iterations <= 3);
        assert!((&again.means[0] - &m.means[0]).norm() < 1e-3);
        let mut broken = m.clone();
        broken.covariances[1][(0, 0)] = -1.0;
        assert!(broken.validate().is_err());
        assert!(fit(&data, &config, Some(&broken)).is_err());
        let mut unnormalised = m;
        unnormalised.weights[0] = 0.9;
        unnormalised.weights[1] = 0.9;
        assert!(unnormalised.validate().is_err());
    }

    #[test]
    fn bad_data_and_settings_are_errors() {
        let mut data = two_blobs(100, 5);
        assert!(fit(&data, &EmConfig { components: 0, ..EmConfig::default() }, None).is_err());
        assert!(fit(&data, &EmConfig { reg_covar: 0.0, ..EmConfig::default() }, None).is_err());
        assert!(fit(&data, &EmConfig { components: 60, ..EmConfig::default() }, None).is_err());
        data[(3, 1)] = f64::NAN;
        assert!(matches!(fit(&data, &EmConfig::default(), None), Err(BaselineError::InvalidData(_))));
    }

    #[test]
    fn duplicate_samples_and_too_many_components_do_not_panic() {
        // 30 copies of 4 points and 6 components: some components must be re-seeded.
        let points = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0]];
        let data = DMatrix::from_fn(120, 2, |i, j| points[i % 4][j]);
        let result = fit(&data, &EmConfig { components: 6, max_iterations: 50, ..EmConfig::default() }, None);
        match result {
            Ok((m, report)) => {
                assert!(m.validate().is_ok());
                assert!(report.mean_log_likelihood.is_finite());
            }
            Err(BaselineError::Fit(msg)) => assert!(msg.contains("fewer components"), "{msg}"),
            Err(other) => panic!("unexpected error {other}"),
        }
        assert!((log_sum_exp(&[-1000.0, -1000.0]) - (-1000.0 + 2f64.ln())).abs() < 1e-12);
    }
}
