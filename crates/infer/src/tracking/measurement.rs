//! Measurement models: the likelihood `f(z_k | x_k)` of the measurement update.
//!
//! A [`Measurement`] names the channels it carries (`components`) and their values, so a
//! partial measurement (some state components or agents missing) is simply a shorter one, and
//! an empty measurement is a pure prediction step. For [`GaussianMeasurement`] the channels are
//! state component indices; a measurement may carry its own covariance for the channels it has.
//! [`StudentTMeasurement`] is the heavy-tailed alternative with the same channels and scale: an
//! outlier costs a particle a polynomial, not an exponential, factor of weight.

use super::TrackingError;

/// One measurement `z_k`: values of some channels, optionally with their own covariance.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Measurement {
    /// Channels measured, in the order of `values` (for the Gaussian model: state indices).
    pub components: Vec<usize>,
    /// Measured values, one per channel.
    pub values: Vec<f64>,
    /// Covariance of this measurement, `[m, m]` row-major over `components` (`m` channels);
    /// `None` takes the model's default covariance for these channels.
    pub covariance: Option<Vec<f64>>,
}

impl Measurement {
    /// A measurement of the given channels.
    pub fn new(components: Vec<usize>, values: Vec<f64>) -> Self {
        Self { components, values, covariance: None }
    }

    /// A measurement of channels `0..values.len()`.
    pub fn full(values: Vec<f64>) -> Self {
        Self { components: (0..values.len()).collect(), values, covariance: None }
    }

    /// A measurement from optional values: `None` entries are missing channels.
    pub fn from_optional(values: &[Option<f64>]) -> Self {
        let (components, values) = values.iter().enumerate().filter_map(|(i, v)| v.map(|v| (i, v))).unzip();
        Self { components, values, covariance: None }
    }

    /// The same measurement with its own covariance `[m, m]`.
    pub fn with_covariance(mut self, covariance: Vec<f64>) -> Self {
        self.covariance = Some(covariance);
        self
    }

    /// The measurement restricted to the channels at `positions` (indices into `components`,
    /// increasing), with the matching sub-block of its own covariance if it has one.
    pub fn select(&self, positions: &[usize]) -> Self {
        let m = self.components.len();
        Self {
            components: positions.iter().map(|&p| self.components[p]).collect(),
            values: positions.iter().map(|&p| self.values[p]).collect(),
            covariance: self
                .covariance
                .as_ref()
                .map(|cov| positions.iter().flat_map(|&r| positions.iter().map(move |&c| cov[r * m + c])).collect()),
        }
    }

    /// True if no channel is measured (the update is then a pure prediction step).
    pub fn is_empty(&self) -> bool {
        self.components.is_empty()
    }

    /// Checks lengths, finiteness and distinct channels below `channels`.
    pub fn check_shape(&self, channels: usize) -> Result<(), TrackingError> {
        let bad = |msg: String| Err(TrackingError::InvalidMeasurement(msg));
        let m = self.components.len();
        if self.values.len() != m {
            return bad(format!("{} values for {m} components", self.values.len()));
        }
        if let Some(i) = self.values.iter().position(|v| !v.is_finite()) {
            return bad(format!("value {i} (component {}) is {}", self.components[i], self.values[i]));
        }
        for (i, &c) in self.components.iter().enumerate() {
            if c >= channels {
                return bad(format!("component {c} is out of range (the model has {channels})"));
            }
            if self.components[..i].contains(&c) {
                return bad(format!("component {c} appears twice"));
            }
        }
        if let Some(cov) = &self.covariance {
            if cov.len() != m * m {
                return bad(format!("covariance has {} values, expected {m} x {m}", cov.len()));
            }
            if let Some(i) = cov.iter().position(|v| !v.is_finite()) {
                return bad(format!("covariance entry {i} is {}", cov[i]));
            }
        }
        Ok(())
    }
}

/// What the gate needs of a measurement: the state component of each channel and the noise
/// covariance `[m, m]`.
pub type GateView = (Vec<usize>, Vec<f64>);

/// A measurement likelihood `f(z | x)`, evaluated for many particle states at once.
pub trait MeasurementModel: Send + Sync {
    /// State components the model expects per particle.
    fn state_dim(&self) -> usize;

    /// Checks a measurement before the filter changes anything; errors name what is wrong.
    fn validate(&self, measurement: &Measurement) -> Result<(), TrackingError>;

    /// Writes `ln f(z | x_i)` for the `rows` states `states [rows, S]` into `out [rows]`.
    ///
    /// `-inf` means impossible. The filter treats NaN as `-inf` and rejects `+inf`.
    fn log_likelihood(
        &self,
        measurement: &Measurement,
        states: &[f32],
        rows: usize,
        out: &mut [f64],
    ) -> Result<(), TrackingError>;

    /// For outlier gating: the state component each channel of `measurement` observes and the
    /// covariance `[m, m]` of its noise (for a heavy-tailed model the covariance of the
    /// distribution, or its scale where that is infinite). `None`: the model cannot be gated.
    fn gate_view(&self, measurement: &Measurement) -> Result<Option<GateView>, TrackingError> {
        let _ = measurement;
        Ok(None)
    }

    /// For the guided proposal (see `FilterOptions::guided`): the noise variance of each
    /// channel of `measurement` if the model is Gaussian with independent channels there
    /// (`None` otherwise, e.g. heavy-tailed or correlated noise: the filter then weights
    /// with [`MeasurementModel::log_likelihood`] alone).
    fn gaussian_variances(&self, measurement: &Measurement) -> Result<Option<Vec<f64>>, TrackingError> {
        let _ = measurement;
        Ok(None)
    }
}

/// Lower Cholesky factor (row-major) of a symmetric positive definite `[m, m]` matrix, or
/// `None` if it is not positive definite, not finite, or not symmetric within a relative
/// tolerance.
fn cholesky(a: &[f64], m: usize) -> Option<Vec<f64>> {
    if a.len() != m * m {
        return None;
    }
    for r in 0..m {
        for c in 0..r {
            let (x, y) = (a[r * m + c], a[c * m + r]);
            if (x - y).abs() > 1e-9 * (1.0 + x.abs().max(y.abs())) {
                return None;
            }
        }
    }
    let l = lower_cholesky(a, m)?;
    Some((0..m).flat_map(|r| (0..m).map(move |c| (r, c))).map(|(r, c)| l[(r, c)]).collect())
}

/// Lower Cholesky factor of the `[m, m]` row-major matrix whose lower triangle is `a`'s (the
/// upper triangle is not read), or `None` if that is not positive definite or not finite.
pub(crate) fn lower_cholesky(a: &[f64], m: usize) -> Option<nalgebra::DMatrix<f64>> {
    if a.len() != m * m || !a.iter().all(|v| v.is_finite()) {
        return None;
    }
    let l = nalgebra::DMatrix::from_row_slice(m, m, a).cholesky()?.unpack();
    l.iter().all(|v| v.is_finite()).then_some(l)
}

/// Gaussian measurement of a subset of the state components:
/// `z = x[components] + v`, `v ~ N(0, R)`.
///
/// A measurement may carry any subset of the model's components (in any order); without its
/// own covariance it uses the matching sub-block of `R`.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianMeasurement {
    state_dim: usize,
    components: Vec<usize>,
    covariance: Vec<f64>,
    /// Cholesky factor of `covariance`, for the common case of a full default measurement.
    full_factor: Vec<f64>,
}

impl GaussianMeasurement {
    /// A model measuring `components` (distinct state indices) with covariance `[m, m]`
    /// (symmetric positive definite).
    pub fn new(state_dim: usize, components: Vec<usize>, covariance: Vec<f64>) -> Result<Self, TrackingError> {
        let bad = |msg: String| Err(TrackingError::InvalidConfig(format!("Gaussian measurement: {msg}")));
        let m = components.len();
        if m == 0 {
            return bad("no measured components".into());
        }
        for (i, &c) in components.iter().enumerate() {
            if c >= state_dim {
                return bad(format!("component {c} is out of range for state dimension {state_dim}"));
            }
            if components[..i].contains(&c) {
                return bad(format!("component {c} appears twice"));
            }
        }
        if covariance.len() != m * m {
            return bad(format!("covariance has {} values, expected {m} x {m}", covariance.len()));
        }
        let Some(full_factor) = cholesky(&covariance, m) else {
            return bad("covariance is not symmetric positive definite".into());
        };
        Ok(Self { state_dim, components, covariance, full_factor })
    }

    /// Independent components with standard deviations `stds` (one per component).
    pub fn diagonal(state_dim: usize, components: Vec<usize>, stds: &[f64]) -> Result<Self, TrackingError> {
        let m = components.len();
        if stds.len() != m {
            return Err(TrackingError::InvalidConfig(format!("{} standard deviations for {m} components", stds.len())));
        }
        let mut cov = vec![0.0; m * m];
        for (i, s) in stds.iter().enumerate() {
            cov[i * m + i] = s * s;
        }
        Self::new(state_dim, components, cov)
    }

    /// Independent components with one standard deviation `std`.
    pub fn isotropic(state_dim: usize, components: Vec<usize>, std: f64) -> Result<Self, TrackingError> {
        let stds = vec![std; components.len()];
        Self::diagonal(state_dim, components, &stds)
    }

    /// The measured state components.
    pub fn components(&self) -> &[usize] {
        &self.components
    }

    /// The default covariance `[m, m]`.
    pub fn covariance(&self) -> &[f64] {
        &self.covariance
    }

    /// Positions of the measurement's components in the model's component list.
    fn positions(&self, measurement: &Measurement) -> Result<Vec<usize>, TrackingError> {
        measurement
            .components
            .iter()
            .map(|c| {
                self.components.iter().position(|k| k == c).ok_or_else(|| {
                    TrackingError::InvalidMeasurement(format!(
                        "component {c} is not measured by this model (it measures {:?})",
                        self.components
                    ))
                })
            })
            .collect()
    }

    /// The covariance `[m, m]` that applies to `measurement` (its own, or the model's sub-block).
    pub fn covariance_for(&self, measurement: &Measurement) -> Result<Vec<f64>, TrackingError> {
        if let Some(cov) = &measurement.covariance {
            return Ok(cov.clone());
        }
        let pos = self.positions(measurement)?;
        let full = self.components.len();
        Ok(pos
            .iter()
            .flat_map(|&r| pos.iter().map(move |&c| (r, c)))
            .map(|(r, c)| self.covariance[r * full + c])
            .collect())
    }

    /// Squared Mahalanobis distance of every state's residual and the log normalising constant
    /// `-½ (m ln 2π + ln |R|)`; `None` for an empty measurement.
    fn distances(
        &self,
        measurement: &Measurement,
        states: &[f32],
        rows: usize,
        out: &mut [f64],
    ) -> Result<Option<f64>, TrackingError> {
        self.validate(measurement)?;
        let s = self.state_dim;
        if states.len() != rows * s || out.len() != rows {
            return Err(TrackingError::InvalidConfig(format!(
                "likelihood buffers: {} state values and {} outputs for {rows} rows of {s}",
                states.len(),
                out.len()
            )));
        }
        let m = measurement.components.len();
        if m == 0 {
            out.iter_mut().for_each(|o| *o = 0.0);
            return Ok(None);
        }
        let l = self.factor(measurement)?;
        let log_det: f64 = (0..m).map(|i| 2.0 * l[i * m + i].ln()).sum();
        let constant = -0.5 * (m as f64 * (2.0 * std::f64::consts::PI).ln() + log_det);
        let mut y = vec![0.0; m];
        for (state, o) in states.chunks_exact(s).zip(out.iter_mut()) {
            // Forward substitution L y = z - h(x); the Mahalanobis distance is |y|².
            let mut dist = 0.0;
            for r in 0..m {
                let mut v = measurement.values[r] - state[measurement.components[r]] as f64;
                for k in 0..r {
                    v -= l[r * m + k] * y[k];
                }
                y[r] = v / l[r * m + r];
                dist += y[r] * y[r];
            }
            *o = dist;
        }
        Ok(Some(constant))
    }

    /// Cholesky factor of the covariance that applies to `measurement`.
    fn factor(&self, measurement: &Measurement) -> Result<Vec<f64>, TrackingError> {
        let m = measurement.components.len();
        if let Some(cov) = &measurement.covariance {
            return cholesky(cov, m).ok_or_else(|| {
                TrackingError::InvalidMeasurement("measurement covariance is not symmetric positive definite".into())
            });
        }
        if measurement.components == self.components {
            return Ok(self.full_factor.clone());
        }
        let pos = self.positions(measurement)?;
        let full = self.components.len();
        let sub: Vec<f64> = pos
            .iter()
            .flat_map(|&r| pos.iter().map(move |&c| (r, c)))
            .map(|(r, c)| self.covariance[r * full + c])
            .collect();
        cholesky(&sub, m)
            .ok_or_else(|| TrackingError::InvalidMeasurement("covariance sub-block is not positive definite".into()))
    }
}

impl MeasurementModel for GaussianMeasurement {
    fn state_dim(&self) -> usize {
        self.state_dim
    }

    fn validate(&self, measurement: &Measurement) -> Result<(), TrackingError> {
        measurement.check_shape(self.state_dim)?;
        self.positions(measurement)?;
        if !measurement.is_empty() {
            self.factor(measurement)?;
        }
        Ok(())
    }

    fn log_likelihood(
        &self,
        measurement: &Measurement,
        states: &[f32],
        rows: usize,
        out: &mut [f64],
    ) -> Result<(), TrackingError> {
        if let Some(constant) = self.distances(measurement, states, rows, out)? {
            out.iter_mut().for_each(|o| *o = constant - 0.5 * *o);
        }
        Ok(())
    }

    fn gate_view(&self, measurement: &Measurement) -> Result<Option<GateView>, TrackingError> {
        Ok(Some((measurement.components.clone(), self.covariance_for(measurement)?)))
    }

    fn gaussian_variances(&self, measurement: &Measurement) -> Result<Option<Vec<f64>>, TrackingError> {
        let cov = self.covariance_for(measurement)?;
        let m = measurement.components.len();
        let diagonal = (0..m).all(|r| (0..m).all(|c| r == c || cov[r * m + c] == 0.0));
        Ok(diagonal.then(|| (0..m).map(|i| cov[i * m + i]).collect()))
    }
}

/// Multivariate Student-t measurement with `dof` degrees of freedom and the scale matrix of a
/// [`GaussianMeasurement`]:
/// `ln f = ln Γ((ν+m)/2) - ln Γ(ν/2) - (m/2) ln(νπ) - ½ ln|R| - ((ν+m)/2) ln(1 + d²/ν)`,
/// `d²` the residual's Mahalanobis distance under the scale `R`.
/// Tends to the Gaussian as `ν → ∞`; small `ν` (3-5) keeps one wild measurement from
/// wiping out the particles near the truth.
#[derive(Debug, Clone, PartialEq)]
pub struct StudentTMeasurement {
    scale: GaussianMeasurement,
    dof: f64,
}

impl StudentTMeasurement {
    /// Wraps the scale model; `dof` must be finite and positive.
    pub fn new(scale: GaussianMeasurement, dof: f64) -> Result<Self, TrackingError> {
        if !(dof.is_finite() && dof > 0.0) {
            return Err(TrackingError::InvalidConfig(format!("Student-t degrees of freedom {dof} must be positive")));
        }
        Ok(Self { scale, dof })
    }

    /// Degrees of freedom.
    pub fn dof(&self) -> f64 {
        self.dof
    }
}

impl MeasurementModel for StudentTMeasurement {
    fn state_dim(&self) -> usize {
        self.scale.state_dim
    }

    fn validate(&self, measurement: &Measurement) -> Result<(), TrackingError> {
        self.scale.validate(measurement)
    }

    fn log_likelihood(
        &self,
        measurement: &Measurement,
        states: &[f32],
        rows: usize,
        out: &mut [f64],
    ) -> Result<(), TrackingError> {
        let Some(gaussian_constant) = self.scale.distances(measurement, states, rows, out)? else {
            return Ok(());
        };
        let (m, nu) = (measurement.components.len() as f64, self.dof);
        // The Gaussian constant holds -½ (m ln 2π + ln|R|); swap its 2π part for the t's.
        let half_log_det = -gaussian_constant - 0.5 * m * (2.0 * std::f64::consts::PI).ln();
        let constant = super::gating::ln_gamma(0.5 * (nu + m))
            - super::gating::ln_gamma(0.5 * nu)
            - 0.5 * m * (nu * std::f64::consts::PI).ln()
            - half_log_det;
        out.iter_mut().for_each(|o| *o = constant - 0.5 * (nu + m) * (*o / nu).ln_1p());
        Ok(())
    }

    fn gate_view(&self, measurement: &Measurement) -> Result<Option<GateView>, TrackingError> {
        let mut cov = self.scale.covariance_for(measurement)?;
        if self.dof > 2.0 {
            let inflate = self.dof / (self.dof - 2.0);
            cov.iter_mut().for_each(|c| *c *= inflate);
        }
        Ok(Some((measurement.components.clone(), cov)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_matches_the_closed_form_density() {
        // 2-D with correlation: compare against the explicit inverse and determinant.
        let cov = vec![0.04, 0.01, 0.01, 0.09];
        let model = GaussianMeasurement::new(3, vec![0, 2], cov.clone()).unwrap();
        let z = Measurement::new(vec![0, 2], vec![1.0, 2.0]);
        let states = [1.1f32, 7.0, 1.7];
        let mut out = [0.0];
        model.log_likelihood(&z, &states, 1, &mut out).unwrap();
        let det = cov[0] * cov[3] - cov[1] * cov[2];
        let inv = [cov[3] / det, -cov[1] / det, -cov[2] / det, cov[0] / det];
        let r = [1.0 - 1.1f32 as f64, 2.0 - 1.7f32 as f64];
        let maha = r[0] * (inv[0] * r[0] + inv[1] * r[1]) + r[1] * (inv[2] * r[0] + inv[3] * r[1]);
        let expected = -0.5 * (maha + 2.0 * (2.0 * std::f64::consts::PI).ln() + det.ln());
        assert!((out[0] - expected).abs() < 1e-10, "{} vs {expected}", out[0]);
    }

    #[test]
    fn partial_measurement_uses_the_sub_block_and_ignores_missing_components() {
        let model = GaussianMeasurement::diagonal(2, vec![0, 1], &[0.1, 0.2]).unwrap();
        let z = Measurement::from_optional(&[None, Some(1.0)]);
        assert_eq!(z.components, vec![1]);
        let mut out = [0.0; 2];
        // Only component 1 matters: both states have y = 1.2, x differs wildly.
        model.log_likelihood(&z, &[0.0, 1.2, 100.0, 1.2], 2, &mut out).unwrap();
        assert!((out[0] - out[1]).abs() < 1e-12);
        let expected = -0.5 * ((0.2f32 as f64 / 0.2).powi(2) + (2.0 * std::f64::consts::PI).ln() + (0.04f64).ln());
        assert!((out[0] - expected).abs() < 1e-6, "{} vs {expected}", out[0]);
        // Its own covariance overrides the model's.
        let z2 = z.clone().with_covariance(vec![0.01]);
        model.log_likelihood(&z2, &[0.0, 1.2, 100.0, 1.2], 2, &mut out).unwrap();
        assert!(out[0] < expected, "a tighter covariance penalises the same residual more");
    }

    #[test]
    fn bad_measurements_are_clear_errors() {
        let model = GaussianMeasurement::isotropic(2, vec![0, 1], 0.1).unwrap();
        let cases = [
            (Measurement::full(vec![1.0, f64::NAN]), "NaN"),
            (Measurement::new(vec![0, 1], vec![1.0]), "1 values for 2"),
            (Measurement::new(vec![0, 0], vec![1.0, 1.0]), "twice"),
            (Measurement::new(vec![5], vec![1.0]), "out of range"),
            (Measurement::full(vec![1.0, 2.0]).with_covariance(vec![1.0, 0.0, 0.0, -1.0]), "positive definite"),
            (Measurement::full(vec![1.0, 2.0]).with_covariance(vec![1.0]), "covariance has 1"),
        ];
        for (z, needle) in cases {
            let err = model.validate(&z).unwrap_err().to_string();
            assert!(err.contains(needle), "{err} should mention {needle}");
        }
        let only_x = GaussianMeasurement::isotropic(2, vec![0], 0.1).unwrap();
        assert!(only_x.validate(&Measurement::full(vec![1.0, 2.0])).unwrap_err().to_string().contains("not measured"));
        assert!(model.validate(&Measurement::new(vec![], vec![])).is_ok());
    }

    #[test]
    fn student_t_matches_its_closed_form_and_has_heavy_tails() {
        let scale = GaussianMeasurement::diagonal(2, vec![0, 1], &[0.1, 0.2]).unwrap();
        let t = StudentTMeasurement::new(scale.clone(), 4.0).unwrap();
        let z = Measurement::full(vec![1.0, 2.0]);
        let states = [1.05f32, 2.3, 1.0, 2.0, 3.0, 9.0];
        let mut out = [0.0; 3];
        t.log_likelihood(&z, &states, 3, &mut out).unwrap();
        // Closed form for m = 2, ν = 4: Γ(3)/Γ(2) = 2, so f = 2 / (4π |R|^½) (1 + d²/4)^-3.
        for (i, o) in out.iter().enumerate() {
            let dx = (1.0 - states[2 * i] as f64) / 0.1;
            let dy = (2.0 - states[2 * i + 1] as f64) / 0.2;
            let d2 = dx * dx + dy * dy;
            let expected = (2.0 / (4.0 * std::f64::consts::PI * 0.1 * 0.2)).ln() - 3.0 * (1.0 + d2 / 4.0).ln();
            assert!((o - expected).abs() < 1e-9, "{o} vs {expected}");
        }
        // A far-off state loses far less weight than under the Gaussian.
        let mut g = [0.0; 3];
        scale.log_likelihood(&z, &states, 3, &mut g).unwrap();
        assert!(out[1] - out[2] < g[1] - g[2]);
        // Gating sees the t's covariance ν / (ν - 2) R.
        let (channels, cov) = t.gate_view(&z).unwrap().unwrap();
        assert_eq!(channels, vec![0, 1]);
        assert!((cov[0] - 2.0 * 0.01).abs() < 1e-12 && (cov[3] - 2.0 * 0.04).abs() < 1e-12);
        assert!(StudentTMeasurement::new(scale, 0.0).is_err());
    }

    #[test]
    fn select_keeps_the_chosen_channels_and_their_covariance() {
        let z = Measurement::new(vec![3, 1, 0], vec![1.0, 2.0, 3.0])
            .with_covariance(vec![1.0, 0.1, 0.2, 0.1, 2.0, 0.3, 0.2, 0.3, 3.0]);
        let s = z.select(&[0, 2]);
        assert_eq!((s.components, s.values), (vec![3, 0], vec![1.0, 3.0]));
        assert_eq!(s.covariance, Some(vec![1.0, 0.2, 0.2, 3.0]));
        assert_eq!(Measurement::full(vec![1.0, 2.0]).select(&[1]).covariance, None);
    }

    #[test]
    fn bad_models_are_rejected() {
        assert!(GaussianMeasurement::isotropic(2, vec![], 0.1).is_err());
        assert!(GaussianMeasurement::isotropic(2, vec![2], 0.1).is_err());
        assert!(GaussianMeasurement::isotropic(2, vec![0], 0.0).is_err());
        assert!(GaussianMeasurement::isotropic(2, vec![0], f64::NAN).is_err());
        assert!(GaussianMeasurement::new(2, vec![0, 1], vec![1.0, 0.5, 0.4, 1.0]).is_err(), "asymmetric");
    }
}
