//! GMR, Gaussian mixture regression (paper Section V-C, baseline 2).
//!
//! Training fits a full-covariance Gaussian mixture ([`super::gmm`]) to joint
//! vectors `[u, y]` of a history feature vector `u` and an action target `y`;
//! prediction samples the conditional mixture `p(y | u)`: component `k` is drawn
//! with the responsibility `w_k N(u; μ_u,k, Σ_uu,k)` normalised over components
//! (in log space), then `y ~ N(μ_y,k + B_k (u - μ_u,k), Σ_yy,k - B_k Σ_uy,k)` with
//! `B_k = Σ_yu,k Σ_uu,k^{-1}`.
//!
//! # Input choice
//! The paper notes that GMR cannot take long histories: the flattened vectors
//! become sparse in high dimension and the covariances singular. So GMR uses
//! only the last [`GmrConfig::history_steps`] states of the window (3 = 0.4 s
//! of motion by default), and of each only [`GmrConfig::input_components`]
//! (for the highway scene the 17 continuous components: the presence flags are
//! dropped because an absent slot is already marked exactly by its placeholder
//! position). The feature vector is the current state's components followed by
//! the step differences `x_{t-j+1} - x_{t-j}`, `j = 1..history_steps-1`: the
//! differences carry the velocities and accelerations, which a PCA of the raw
//! stacked states would throw away first because consecutive states are nearly
//! equal. No PCA: 51 + 7 dimensions are well within reach of the ~10^5 samples.
//!
//! # Targets
//! An action component with an [`GmrConfig::action_reference`] is modelled as
//! its change from that state component at `t` (the velocity change, the
//! lateral offset change); the action is the state value plus the sampled
//! change. The map `[u, a] -> [u, a - C u]` is affine and invertible, so the
//! maximum-likelihood mixture is the same model; it only makes the fitted
//! covariances well conditioned (the change is small next to the value).
//! Features and targets are standardised with statistics of the training set,
//! stored in the card with the mixture.

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::BaselineError;
use super::gmm::{self, EmConfig, EmReport, GaussianMixture, log_sum_exp};
use gantrack_core::dataset::WindowedDataset;
use gantrack_core::model::tensor_file::NamedTensor;
use gantrack_core::systems::highway::{
    ACTION_CENTRE_LATERAL_OFFSET, ACTION_CENTRE_VELOCITY, ACTION_DIM, ACTION_SURROUNDING_VELOCITY, HISTORY_STEPS,
    NUM_SURROUNDING, STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY, STATE_DIM, STATE_PRESENT,
    STATE_SURROUNDING_VELOCITY,
};
use gantrack_infer::rollout::{ActionSampler, RolloutError, check_actions_out, check_histories};

/// Smallest standard deviation treated as a real spread in the standardisation.
const MIN_STD: f64 = 1e-6;
/// Diagonal jitter tried (relative to the mean diagonal) when a conditional
/// covariance loses positive definiteness through rounding.
const JITTERS: [f64; 4] = [0.0, 1e-10, 1e-8, 1e-6];

/// GMR settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GmrConfig {
    /// State components per step.
    pub state_dim: usize,
    /// Action components.
    pub action_dim: usize,
    /// States per history window it is given (it uses the last `history_steps`).
    pub history_len: usize,
    /// States of the window that enter the features (1 = the current state only).
    pub history_steps: usize,
    /// State components that enter the features.
    pub input_components: Vec<usize>,
    /// Per action component: the state component it is a change of, if any.
    pub action_reference: Vec<Option<usize>>,
    /// EM settings (in standardised units).
    pub em: EmConfig,
}

impl GmrConfig {
    /// The six-car highway scene: 10-state windows, features of the last 3
    /// states' continuous components, every action as a change of its state
    /// value, 8 components.
    pub fn highway() -> Self {
        let input_components = (0..STATE_DIM).filter(|i| !STATE_PRESENT.contains(i)).collect();
        let mut action_reference = vec![None; ACTION_DIM];
        action_reference[ACTION_CENTRE_LATERAL_OFFSET] = Some(STATE_CENTRE_LATERAL_OFFSET);
        action_reference[ACTION_CENTRE_VELOCITY] = Some(STATE_CENTRE_VELOCITY);
        for slot in 0..NUM_SURROUNDING {
            action_reference[ACTION_SURROUNDING_VELOCITY[slot]] = Some(STATE_SURROUNDING_VELOCITY[slot]);
        }
        Self {
            state_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            history_len: HISTORY_STEPS,
            history_steps: 3,
            input_components,
            action_reference,
            em: EmConfig { components: 8, max_iterations: 150, reg_covar: 1e-3, ..EmConfig::default() },
        }
    }

    /// Feature dimension `p`.
    pub fn feature_dim(&self) -> usize {
        self.input_components.len() * self.history_steps
    }

    /// Checks sizes and indices.
    pub fn validate(&self) -> Result<(), BaselineError> {
        let bad = |m: String| Err(BaselineError::InvalidConfig(format!("GMR: {m}")));
        if self.state_dim == 0 || self.action_dim == 0 || self.history_len == 0 {
            return bad("state, action and history sizes must be at least 1".into());
        }
        if self.state_dim > 4096 || self.action_dim > 256 || self.history_len > 1024 {
            return bad("sizes exceed the limits 4096/256/1024".into());
        }
        if self.history_steps == 0 || self.history_steps > self.history_len {
            return bad(format!("history_steps must be in 1..={}", self.history_len));
        }
        if self.input_components.is_empty() || self.input_components.iter().any(|&c| c >= self.state_dim) {
            return bad("input_components must be non-empty state indices".into());
        }
        if self.feature_dim() > 512 {
            return bad(format!("{} features are too many for a full-covariance mixture", self.feature_dim()));
        }
        if self.action_reference.len() != self.action_dim {
            return bad(format!(
                "action_reference has {} entries, expected {}",
                self.action_reference.len(),
                self.action_dim
            ));
        }
        if self.action_reference.iter().flatten().any(|&c| c >= self.state_dim) {
            return bad("action_reference names a state index out of range".into());
        }
        self.em.validate()
    }
}

/// Everything of a fitted GMR except the mixture tensors (stored in the card).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GmrDescription {
    /// Settings.
    pub config: GmrConfig,
    /// Mean of each feature.
    pub feature_mean: Vec<f64>,
    /// Standard deviation of each feature.
    pub feature_std: Vec<f64>,
    /// Mean of each target.
    pub target_mean: Vec<f64>,
    /// Standard deviation of each target.
    pub target_std: Vec<f64>,
    /// What the last EM fit did.
    pub em_report: Option<EmReport>,
}

/// Conditional Gaussian of one component, precomputed from the joint.
#[derive(Debug, Clone)]
struct Conditional {
    /// `ln w_k - p/2 ln 2π - ln |L_uu|`.
    log_norm: f64,
    mean_u: DVector<f64>,
    /// `L_uu^{-1}`, `[p, p]`.
    inverse_chol_u: DMatrix<f64>,
    mean_y: DVector<f64>,
    /// `B = Σ_yu Σ_uu^{-1}`, `[q, p]`.
    regression: DMatrix<f64>,
    /// Cholesky factor of the conditional covariance, `[q, q]`.
    chol_y: DMatrix<f64>,
}

/// A fitted GMR.
#[derive(Debug, Clone)]
pub struct Gmr {
    description: GmrDescription,
    mixture: GaussianMixture,
    conditionals: Vec<Conditional>,
}

fn conditional_of(mixture: &GaussianMixture, k: usize, p: usize) -> Result<Conditional, BaselineError> {
    let (mean, cov) = (&mixture.means[k], &mixture.covariances[k]);
    let d = mean.len();
    let q = d - p;
    let s_uu = cov.view((0, 0), (p, p)).into_owned();
    let s_uy = cov.view((0, p), (p, q)).into_owned();
    let s_yy = cov.view((p, p), (q, q)).into_owned();
    let chol_u = s_uu
        .clone()
        .cholesky()
        .ok_or_else(|| BaselineError::Fit(format!("component {k}: feature covariance is not positive definite")))?;
    let l = chol_u.l();
    let inverse_chol_u = l
        .solve_lower_triangular(&DMatrix::identity(p, p))
        .ok_or_else(|| BaselineError::Fit(format!("component {k}: feature covariance is singular")))?;
    // B^T = Σ_uu^{-1} Σ_uy.
    let regression = chol_u.solve(&s_uy).transpose();
    let mut cond = &s_yy - &regression * &s_uy;
    cond = (&cond + cond.transpose()) * 0.5;
    let scale = cond.diagonal().iter().map(|v| v.abs()).sum::<f64>() / q as f64;
    let mut chol_y = None;
    for jitter in JITTERS {
        let mut c = cond.clone();
        for j in 0..q {
            c[(j, j)] += jitter * scale.max(1e-12);
        }
        if let Some(ch) = c.cholesky() {
            chol_y = Some(ch.l());
            break;
        }
    }
    let chol_y = chol_y
        .ok_or_else(|| BaselineError::Fit(format!("component {k}: conditional covariance is not positive definite")))?;
    let half_log_det: f64 = l.diagonal().iter().map(|v| v.ln()).sum();
    let log_norm = mixture.weights[k].ln() - 0.5 * p as f64 * (2.0 * std::f64::consts::PI).ln() - half_log_det;
    Ok(Conditional {
        log_norm,
        mean_u: mean.rows(0, p).into_owned(),
        inverse_chol_u,
        mean_y: mean.rows(p, q).into_owned(),
        regression,
        chol_y,
    })
}

fn mean_std(columns: &DMatrix<f64>) -> (Vec<f64>, Vec<f64>) {
    let n = columns.nrows().max(1) as f64;
    columns
        .column_iter()
        .map(|c| {
            let mean = c.sum() / n;
            let std = (c.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
            (mean, if std < MIN_STD { 1.0 } else { std })
        })
        .unzip()
}

/// Mixture tensor names in the weights file.
const WEIGHTS_TENSOR: &str = "gmr.weights";
const MEANS_TENSOR: &str = "gmr.means";
const COVARIANCES_TENSOR: &str = "gmr.covariances";

impl Gmr {
    /// Fits GMR on `train`. With `init` (fine-tuning), its standardisation is
    /// kept and EM starts from its mixture; otherwise statistics come from
    /// `train` and EM from k-means++.
    pub fn fit(
        config: GmrConfig,
        train: &WindowedDataset,
        init: Option<&Gmr>,
    ) -> Result<(Gmr, EmReport), BaselineError> {
        config.validate()?;
        if (train.state_dim, train.action_dim, train.history_len)
            != (config.state_dim, config.action_dim, config.history_len)
        {
            return Err(BaselineError::InvalidData(format!(
                "data sizes state/action/history {}/{}/{} differ from the model's {}/{}/{}",
                train.state_dim,
                train.action_dim,
                train.history_len,
                config.state_dim,
                config.action_dim,
                config.history_len
            )));
        }
        if train.is_empty() || train.histories.len() != train.len() * train.history_len * train.state_dim {
            return Err(BaselineError::InvalidData("empty or inconsistent training set".into()));
        }
        if train.histories.iter().chain(&train.actions).any(|v| !v.is_finite()) {
            return Err(BaselineError::InvalidData("training set contains non-finite values".into()));
        }
        let n = train.len();
        let (p, q) = (config.feature_dim(), config.action_dim);
        let mut features = DMatrix::zeros(n, p);
        let mut targets = DMatrix::zeros(n, q);
        let mut f = vec![0.0; p];
        let mut y = vec![0.0; q];
        for i in 0..n {
            raw_features(&config, train.history(i), &mut f);
            raw_targets(&config, train.history(i), train.action(i), &mut y);
            features.row_mut(i).copy_from_slice(&f);
            targets.row_mut(i).copy_from_slice(&y);
        }
        let (feature_mean, feature_std, target_mean, target_std) = match init {
            Some(m) => {
                if m.description.config.feature_dim() != p || m.description.config.action_dim != q {
                    return Err(BaselineError::InvalidConfig("the initial GMR has other feature sizes".into()));
                }
                let d = &m.description;
                (d.feature_mean.clone(), d.feature_std.clone(), d.target_mean.clone(), d.target_std.clone())
            }
            None => {
                let (fm, fs) = mean_std(&features);
                let (tm, ts) = mean_std(&targets);
                (fm, fs, tm, ts)
            }
        };
        let mut joint = DMatrix::zeros(n, p + q);
        for j in 0..p {
            for i in 0..n {
                joint[(i, j)] = (features[(i, j)] - feature_mean[j]) / feature_std[j];
            }
        }
        for j in 0..q {
            for i in 0..n {
                joint[(i, p + j)] = (targets[(i, j)] - target_mean[j]) / target_std[j];
            }
        }
        let (mixture, report) = gmm::fit(&joint, &config.em, init.map(|m| &m.mixture))?;
        let description = GmrDescription {
            config,
            feature_mean,
            feature_std,
            target_mean,
            target_std,
            em_report: Some(report.clone()),
        };
        // Round through the stored f32 representation so a saved and reloaded
        // model samples exactly like this one.
        let model = Self::from_parts(description.clone(), &mixture_tensors(&mixture))?;
        Ok((model, report))
    }

    /// Rebuilds a model from its description and mixture tensors (`gmr.weights [K]`,
    /// `gmr.means [K, d]`, `gmr.covariances [K, d, d]`), validating every size.
    pub fn from_parts(
        description: GmrDescription,
        tensors: &BTreeMap<String, NamedTensor>,
    ) -> Result<Gmr, BaselineError> {
        let config = &description.config;
        config.validate()?;
        let (p, q) = (config.feature_dim(), config.action_dim);
        let d = p + q;
        let bad = |m: String| BaselineError::InvalidData(format!("GMR: {m}"));
        for (what, v, len) in [
            ("feature_mean", &description.feature_mean, p),
            ("feature_std", &description.feature_std, p),
            ("target_mean", &description.target_mean, q),
            ("target_std", &description.target_std, q),
        ] {
            if v.len() != len || v.iter().any(|x| !x.is_finite()) {
                return Err(bad(format!("{what} must have {len} finite values")));
            }
        }
        if description.feature_std.iter().chain(&description.target_std).any(|&s| s <= 0.0) {
            return Err(bad("standard deviations must be positive".into()));
        }
        let get = |name: &str| tensors.get(name).ok_or_else(|| bad(format!("missing tensor '{name}'")));
        let (w, m, c) = (get(WEIGHTS_TENSOR)?, get(MEANS_TENSOR)?, get(COVARIANCES_TENSOR)?);
        let k = w.values.len();
        if w.shape != [k] || m.shape != [k, d] || c.shape != [k, d, d] {
            return Err(bad(format!(
                "mixture tensors have shapes {:?}, {:?}, {:?}; expected [K], [K, {d}], [K, {d}, {d}]",
                w.shape, m.shape, c.shape
            )));
        }
        if tensors.len() != 3 {
            return Err(bad(format!(
                "unexpected tensors besides the mixture: {:?}",
                tensors.keys().collect::<Vec<_>>()
            )));
        }
        let mixture = GaussianMixture {
            weights: w.values.iter().map(|&v| f64::from(v)).collect(),
            means: (0..k)
                .map(|i| DVector::from_iterator(d, m.values[i * d..(i + 1) * d].iter().map(|&v| f64::from(v))))
                .collect(),
            covariances: (0..k)
                .map(|i| {
                    let block = &c.values[i * d * d..(i + 1) * d * d];
                    let full = DMatrix::from_row_iterator(d, d, block.iter().map(|&v| f64::from(v)));
                    // f32 storage may break exact symmetry in the last bit.
                    (&full + full.transpose()) * 0.5
                })
                .collect(),
        };
        // f32 rounding of the weights: renormalise before validating.
        let mut mixture = mixture;
        let total: f64 = mixture.weights.iter().sum();
        if total.is_finite() && total > 0.0 {
            mixture.weights.iter_mut().for_each(|v| *v /= total);
        }
        mixture.validate()?;
        let conditionals = (0..k).map(|i| conditional_of(&mixture, i, p)).collect::<Result<Vec<_>, _>>()?;
        Ok(Gmr { description, mixture, conditionals })
    }

    /// Description (settings, standardisation, EM report) for the card.
    pub fn description(&self) -> &GmrDescription {
        &self.description
    }

    /// The fitted mixture (standardised joint space).
    pub fn mixture(&self) -> &GaussianMixture {
        &self.mixture
    }

    /// Mixture tensors for the weights file.
    pub fn tensors(&self) -> BTreeMap<String, NamedTensor> {
        mixture_tensors(&self.mixture)
    }

    /// Mean log-likelihood per example of `data` under the joint mixture
    /// (standardised units), e.g. to compare component counts on validation data.
    pub fn mean_log_likelihood(&self, data: &WindowedDataset) -> Result<f64, BaselineError> {
        let config = &self.description.config;
        let (p, q) = (config.feature_dim(), config.action_dim);
        if (data.state_dim, data.action_dim, data.history_len) != (config.state_dim, q, config.history_len)
            || data.is_empty()
        {
            return Err(BaselineError::InvalidData("data sizes do not match the model".into()));
        }
        let mut joint = DMatrix::zeros(data.len(), p + q);
        let (mut f, mut y) = (vec![0.0; p], vec![0.0; q]);
        for i in 0..data.len() {
            self.standardised_features(data.history(i), &mut f);
            raw_targets(config, data.history(i), data.action(i), &mut y);
            for j in 0..p {
                joint[(i, j)] = f[j];
            }
            for j in 0..q {
                joint[(i, p + j)] = (y[j] - self.description.target_mean[j]) / self.description.target_std[j];
            }
        }
        let ll = self.mixture.log_likelihoods(&joint)?;
        Ok(ll.iter().sum::<f64>() / ll.len() as f64)
    }

    fn standardised_features(&self, window: &[f32], out: &mut [f64]) {
        raw_features(&self.description.config, window, out);
        for ((v, m), s) in out.iter_mut().zip(&self.description.feature_mean).zip(&self.description.feature_std) {
            *v = (*v - m) / s;
        }
    }
}

fn mixture_tensors(m: &GaussianMixture) -> BTreeMap<String, NamedTensor> {
    let (k, d) = (m.components(), m.dim());
    let mut out = BTreeMap::new();
    out.insert(
        WEIGHTS_TENSOR.to_string(),
        NamedTensor { shape: vec![k], values: m.weights.iter().map(|&v| v as f32).collect() },
    );
    out.insert(
        MEANS_TENSOR.to_string(),
        NamedTensor { shape: vec![k, d], values: m.means.iter().flat_map(|v| v.iter().map(|&x| x as f32)).collect() },
    );
    let mut covs = Vec::with_capacity(k * d * d);
    for c in &m.covariances {
        for r in 0..d {
            for col in 0..d {
                covs.push(c[(r, col)] as f32);
            }
        }
    }
    out.insert(COVARIANCES_TENSOR.to_string(), NamedTensor { shape: vec![k, d, d], values: covs });
    out
}

/// Features of one window `[H, S]`: the current state's input components, then
/// the differences of consecutive states, newest first.
fn raw_features(config: &GmrConfig, window: &[f32], out: &mut [f64]) {
    let (h, s) = (config.history_len, config.state_dim);
    let state = |k: usize| &window[k * s..(k + 1) * s];
    let c = config.input_components.len();
    let current = state(h - 1);
    for (j, &i) in config.input_components.iter().enumerate() {
        out[j] = f64::from(current[i]);
    }
    for lag in 1..config.history_steps {
        let (newer, older) = (state(h - lag), state(h - 1 - lag));
        for (j, &i) in config.input_components.iter().enumerate() {
            out[lag * c + j] = f64::from(newer[i]) - f64::from(older[i]);
        }
    }
}

/// Targets of one example: each action component, minus its reference state value at `t`.
fn raw_targets(config: &GmrConfig, window: &[f32], action: &[f32], out: &mut [f64]) {
    let s = config.state_dim;
    let current = &window[(config.history_len - 1) * s..config.history_len * s];
    for (j, reference) in config.action_reference.iter().enumerate() {
        out[j] = f64::from(action[j]) - reference.map_or(0.0, |i| f64::from(current[i]));
    }
}

impl ActionSampler for Gmr {
    fn history_len(&self) -> usize {
        self.description.config.history_len
    }

    fn state_dim(&self) -> usize {
        self.description.config.state_dim
    }

    fn action_dim(&self) -> usize {
        self.description.config.action_dim
    }

    fn sample_actions(
        &self,
        histories: &[f32],
        rows: usize,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError> {
        let config = &self.description.config;
        let (h, s, q, p) = (config.history_len, config.state_dim, config.action_dim, config.feature_dim());
        check_histories(histories, rows, h, s)?;
        check_actions_out(out, rows, q)?;
        if rows == 0 {
            return Ok(());
        }
        let mut features = DMatrix::zeros(rows, p);
        let mut f = vec![0.0; p];
        for r in 0..rows {
            self.standardised_features(&histories[r * h * s..(r + 1) * h * s], &mut f);
            features.row_mut(r).copy_from_slice(&f);
        }
        // Log responsibilities of the feature marginal, [rows, K].
        let k = self.conditionals.len();
        let mut log_resp = DMatrix::zeros(rows, k);
        for (c, cond) in self.conditionals.iter().enumerate() {
            let mut diff = features.clone();
            for j in 0..p {
                diff.column_mut(j).add_scalar_mut(-cond.mean_u[j]);
            }
            let z = diff * cond.inverse_chol_u.transpose();
            for r in 0..rows {
                log_resp[(r, c)] = cond.log_norm - 0.5 * z.row(r).norm_squared();
            }
        }
        let mut row = vec![0.0; k];
        let mut noise = DVector::zeros(q);
        for r in 0..rows {
            for (c, v) in row.iter_mut().enumerate() {
                *v = log_resp[(r, c)];
            }
            let lse = log_sum_exp(&row);
            let mut target = rng.random::<f64>();
            let mut chosen = k - 1;
            for (c, v) in row.iter().enumerate() {
                let w = (v - lse).exp();
                if target < w {
                    chosen = c;
                    break;
                }
                target -= w;
            }
            let cond = &self.conditionals[chosen];
            for v in noise.iter_mut() {
                *v = rng.sample(StandardNormal);
            }
            let u = features.row(r).transpose();
            let y = &cond.mean_y + &cond.regression * (u - &cond.mean_u) + &cond.chol_y * &noise;
            let window = &histories[r * h * s..(r + 1) * h * s];
            let current = &window[(h - 1) * s..];
            for j in 0..q {
                let change = y[j] * self.description.target_std[j] + self.description.target_mean[j];
                let base = config.action_reference[j].map_or(0.0, |i| f64::from(current[i]));
                out[r * q + j] = (base + change) as f32;
            }
        }
        if let Some(bad) = out.iter().position(|v| !v.is_finite()) {
            return Err(RolloutError::InvalidInput(format!(
                "GMR produced a non-finite action for window {} (input far outside the training data?)",
                bad / q
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::{self, Baseline, TrainingRecord, test_support};
    use rand::SeedableRng;

    /// One-dimensional state `x`, window of 2; action `a` (absolute):
    /// `a = 2x + 1` or `a = -x - 1` with equal probability, noise 0.05.
    fn bimodal(n: usize, seed: u64) -> WindowedDataset {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut data = WindowedDataset::new(1, 1, 2);
        for _ in 0..n {
            let x: f32 = rng.random_range(-2.0..2.0);
            let e: f32 = rng.sample::<f32, _>(StandardNormal) * 0.05;
            let a = if rng.random::<bool>() { 2.0 * x + 1.0 } else { -x - 1.0 } + e;
            data.push(&[x - 0.1, x], &[a]);
        }
        data
    }

    fn bimodal_config(components: usize) -> GmrConfig {
        GmrConfig {
            state_dim: 1,
            action_dim: 1,
            history_len: 2,
            history_steps: 1,
            input_components: vec![0],
            action_reference: vec![None],
            em: EmConfig { components, reg_covar: 1e-6, seed: 4, ..EmConfig::default() },
        }
    }

    /// The conditional at x = 0.5 has two modes, 2 and -1.5, of equal weight.
    #[test]
    fn recovers_a_known_bimodal_conditional() {
        let data = bimodal(4000, 1);
        let (gmr, report) = Gmr::fit(bimodal_config(2), &data, None).unwrap();
        assert!(report.converged);
        let rows = 4000;
        let histories: Vec<f32> = (0..rows).flat_map(|_| [0.4f32, 0.5]).collect();
        let mut out = vec![0.0f32; rows];
        gmr.sample_actions(&histories, rows, &mut StdRng::seed_from_u64(2), &mut out).unwrap();
        let upper: Vec<f32> = out.iter().copied().filter(|&v| v > 0.25).collect();
        let lower: Vec<f32> = out.iter().copied().filter(|&v| v <= 0.25).collect();
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        let share = upper.len() as f64 / rows as f64;
        assert!((share - 0.5).abs() < 0.05, "upper share {share}");
        assert!((mean(&upper) - 2.0).abs() < 0.05, "{}", mean(&upper));
        assert!((mean(&lower) + 1.5).abs() < 0.05, "{}", mean(&lower));
        // Nothing in between: the modes are separated by far more than their spread.
        assert!(out.iter().all(|&v| (v - 2.0).abs() < 0.4 || (v + 1.5).abs() < 0.4));
    }

    /// Components separated in the input: the responsibilities from the input
    /// marginal select the right branch.
    #[test]
    fn responsibilities_come_from_the_input_marginal() {
        let mut rng = StdRng::seed_from_u64(3);
        let mut data = WindowedDataset::new(1, 1, 2);
        for _ in 0..3000 {
            let left = rng.random::<bool>();
            let x: f32 = if left { -3.0 } else { 3.0 } + 0.3 * rng.sample::<f32, _>(StandardNormal);
            let a = if left { 5.0 } else { -5.0 } + 0.1 * rng.sample::<f32, _>(StandardNormal);
            data.push(&[x, x], &[a]);
        }
        let (gmr, _) = Gmr::fit(bimodal_config(2), &data, None).unwrap();
        let mut out = [0.0f32; 2];
        gmr.sample_actions(&[-3.1, -3.1, 2.9, 2.9], 2, &mut StdRng::seed_from_u64(0), &mut out).unwrap();
        assert!((out[0] - 5.0).abs() < 0.5 && (out[1] + 5.0).abs() < 0.5, "{out:?}");
    }

    /// Changes relative to a reference and step differences as features: a
    /// velocity at constant acceleration is predicted almost exactly.
    #[test]
    fn differences_and_reference_targets_capture_acceleration() {
        let mut rng = StdRng::seed_from_u64(5);
        let mut data = WindowedDataset::new(1, 1, 3);
        for _ in 0..3000 {
            let v: f32 = rng.random_range(10.0..30.0);
            let acc: f32 = rng.random_range(-0.5..0.5);
            data.push(&[v - 2.0 * acc, v - acc, v], &[v + acc]);
        }
        let config = GmrConfig {
            history_len: 3,
            history_steps: 2,
            action_reference: vec![Some(0)],
            em: EmConfig { components: 1, reg_covar: 1e-6, ..EmConfig::default() },
            ..bimodal_config(1)
        };
        let (gmr, _) = Gmr::fit(config, &data, None).unwrap();
        let mut out = [0.0f32; 1];
        gmr.sample_actions(&[19.4, 19.7, 20.0], 1, &mut StdRng::seed_from_u64(0), &mut out).unwrap();
        assert!((out[0] - 20.3).abs() < 0.01, "{}", out[0]);
    }

    #[test]
    fn save_load_round_trip_samples_identically_and_fine_tuning_warm_starts() {
        let data = bimodal(1500, 7);
        let (gmr, _) = Gmr::fit(bimodal_config(2), &data, None).unwrap();
        let dir = test_support::temp_dir("gmr");
        baselines::save(&dir, &Baseline::Gmr(gmr.clone()), TrainingRecord::default()).unwrap();
        let loaded = baselines::load(&dir).unwrap();
        assert_eq!(loaded.card.kind, baselines::BaselineKind::Gmr);
        let histories: Vec<f32> = (0..50).flat_map(|i| [0.0, i as f32 / 25.0 - 1.0]).collect();
        let sample = |m: &dyn ActionSampler| {
            let mut out = vec![0.0f32; 50];
            m.sample_actions(&histories, 50, &mut StdRng::seed_from_u64(11), &mut out).unwrap();
            out
        };
        assert_eq!(sample(&gmr), sample(&loaded.model));

        // Fine-tuning keeps the standardisation and starts from the mixture.
        let more = bimodal(500, 8);
        let config = GmrConfig { em: EmConfig { max_iterations: 5, ..bimodal_config(2).em }, ..bimodal_config(2) };
        let (tuned, report) = Gmr::fit(config, &more, Some(&gmr)).unwrap();
        assert!(report.iterations <= 5);
        assert_eq!(tuned.description().feature_mean, gmr.description().feature_mean);

        // A corrupted weights file is rejected by the checksum.
        let path = dir.join(baselines::WEIGHTS_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(&path, bytes).unwrap();
        assert!(baselines::load(&dir).unwrap_err().to_string().contains("SHA-256"));
    }

    #[test]
    fn bad_inputs_are_errors() {
        let data = bimodal(500, 9);
        let (gmr, _) = Gmr::fit(bimodal_config(2), &data, None).unwrap();
        let mut rng = StdRng::seed_from_u64(0);
        assert!(gmr.sample_actions(&[0.0; 3], 1, &mut rng, &mut [0.0]).is_err());
        assert!(gmr.sample_actions(&[0.0, f32::NAN], 1, &mut rng, &mut [0.0]).is_err());
        assert!(gmr.sample_actions(&[0.0, 0.0], 1, &mut rng, &mut [0.0; 2]).is_err());
        let wrong = WindowedDataset::new(2, 1, 2);
        assert!(Gmr::fit(bimodal_config(2), &wrong, None).is_err());
        let mut nan = bimodal(100, 1);
        nan.actions[0] = f32::NAN;
        assert!(Gmr::fit(bimodal_config(2), &nan, None).is_err());
        assert!(Gmr::fit(GmrConfig { history_steps: 3, ..bimodal_config(2) }, &data, None).is_err());
        let mut tensors = gmr.tensors();
        tensors.get_mut(MEANS_TENSOR).unwrap().shape = vec![1, 4];
        assert!(Gmr::from_parts(gmr.description().clone(), &tensors).is_err());
        assert!(GmrConfig::highway().validate().is_ok());
        assert_eq!(GmrConfig::highway().feature_dim(), 51);
    }
}
