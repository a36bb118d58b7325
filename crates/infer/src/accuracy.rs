//! How far another kernel's generator actions are from the `f32` path's, in the terms the
//! filter cares about: the measurement behind the bf16 path's accuracy tests
//! (`crates/infer/tests/bf16_accuracy.rs`, and on real highway validation windows
//! `crates/studies/tests/bf16_real_windows.rs`).
//!
//! Per action component `j`, in normalised units, over batches of 10-step windows with fresh
//! noise: the rms of the reference actions `rms(y_j)`, the rms and the largest error
//! `rms(e_j)`, `max |e_j|`, and `sigma_j`, the spread the noise alone gives an action for a
//! fixed history (the reference's standard deviation over noise redraws, averaged over
//! histories): the proposal's own width, against which an error matters.
//!
//! Tolerances, fixed before the first measurement (the reasoning):
//! - bf16 rounds each input and weight with a relative error of at most `u = 2^-8`, about
//!   `u/sqrt(3) = 2.3e-3` rms, so a product `sum_i x_i w_i` carries about `sqrt(2) * 2.3e-3`
//!   = 0.33 % of its own size when the terms do not line up. An action passes through about 15
//!   such products in series (input projection, 9 recurrent products, the head): with
//!   independent errors and gains near one that is `sqrt(15) * 0.33 % = 1.3 %` rms, and trained
//!   layers' gains could add a factor 2. Hence `rms(e_j) <= 3 %` of `rms(y_j)` and, for the
//!   largest of a few thousand errors (about 4 sigma), `max |e_j| <= 15 %` of `rms(y_j)`.
//! - A shift of a tenth of the proposal's standard deviation changes a Gaussian by a KL
//!   divergence of 0.005 nats: `rms(e_j) <= 0.1 sigma_j`.
//! - The native bf16 kernel against the emulation differs only in the order of f32 additions,
//!   except that a last-bit difference in a hidden state can flip its rounding at the next step
//!   (one bf16 ulp): `rms(e_j) <= 0.1 %`, `max |e_j| <= 1 %` of `rms(y_j)`.
//! - oneDNN's f32 kernel against `gemm`'s: `|e| <= 1e-4 (1 + |y|)` elementwise.

use gantrack_core::config::ModelConfig;
use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;

use crate::inference::{GeneratorWeights, InferenceError};

/// Limits on [`ActionErrors`], relative per component.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    /// `rms(e_j) / rms(y_j)`.
    pub rms: f64,
    /// `max |e_j| / rms(y_j)`.
    pub max: f64,
    /// `rms(e_j) / sigma_j`.
    pub sigma: f64,
}

impl Tolerance {
    /// A bf16 kernel (native or emulated) against the `f32` path.
    pub const BF16: Tolerance = Tolerance { rms: 0.03, max: 0.15, sigma: 0.1 };
    /// The native bf16 kernel against its emulation.
    pub const NATIVE_VS_EMULATED: Tolerance = Tolerance { rms: 1e-3, max: 1e-2, sigma: f64::INFINITY };
}

/// Per action component: the reference's rms, its noise-induced spread, the error's rms and max.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionErrors {
    /// `rms(y_j)`.
    pub rms_y: Vec<f64>,
    /// `sigma_j`.
    pub sigma: Vec<f64>,
    /// `rms(e_j)`.
    pub rms_e: Vec<f64>,
    /// `max |e_j|`.
    pub max_e: Vec<f64>,
}

impl ActionErrors {
    /// The largest `rms(e_j) / sigma_j`.
    pub fn worst_sigma_ratio(&self) -> f64 {
        self.rms_e.iter().zip(&self.sigma).map(|(e, s)| e / s).fold(0.0, f64::max)
    }

    /// Every component within `tol`, or the first that is not.
    pub fn check(&self, tol: Tolerance) -> Result<(), String> {
        // NaN is never within a limit.
        let within = |v: f64, limit: f64| v <= limit;
        for j in 0..self.rms_y.len() {
            let (y, e, m, s) = (self.rms_y[j], self.rms_e[j], self.max_e[j], self.sigma[j]);
            if !within(e, tol.rms * y) {
                return Err(format!("component {j}: rms error {e:.3e} > {} of rms(y) {y:.3e}", tol.rms));
            }
            if !within(m, tol.max * y) {
                return Err(format!("component {j}: max error {m:.3e} > {} of rms(y) {y:.3e}", tol.max));
            }
            if !within(e, tol.sigma * s) {
                return Err(format!("component {j}: rms error {e:.3e} > {} sigma ({s:.3e})", tol.sigma));
            }
        }
        Ok(())
    }

    /// A table of the ratios, one line per component.
    pub fn table(&self) -> String {
        let mut out = String::from("  j   rms(y)    sigma     rms(e)/rms(y)  max|e|/rms(y)  rms(e)/sigma\n");
        for j in 0..self.rms_y.len() {
            out.push_str(&format!(
                "  {j}  {:8.4}  {:8.4}  {:12.2e}  {:12.2e}  {:12.2e}\n",
                self.rms_y[j],
                self.sigma[j],
                self.rms_e[j] / self.rms_y[j],
                self.max_e[j] / self.rms_y[j],
                self.rms_e[j] / self.sigma[j]
            ));
        }
        out
    }
}

/// Time-major generator inputs `[steps, rows, input_dim]` resembling encoded windows: normalised
/// states moving smoothly along the window (a start of unit spread plus small steps), their
/// changes scaled to unit spread (zero at the first position) if the model takes them, and
/// standard-normal noise.
pub fn synthetic_windows(config: &ModelConfig, rows: usize, rng: &mut StdRng) -> Vec<f32> {
    let (s, h, width) = (config.state_dim, config.history_len, config.generator_input_dim());
    let mut states: Vec<f32> = (0..rows * s).map(|_| rng.sample(StandardNormal)).collect();
    let steps: Vec<f32> = (0..rows * s).map(|_| 0.1 * rng.sample::<f32, _>(StandardNormal)).collect();
    let mut out = vec![0.0f32; h * rows * width];
    for t in 0..h {
        for r in 0..rows {
            let row = &mut out[(t * rows + r) * width..(t * rows + r + 1) * width];
            for j in 0..s {
                let i = r * s + j;
                let previous = states[i];
                if t > 0 {
                    states[i] += steps[i] + 0.02 * rng.sample::<f32, _>(StandardNormal);
                }
                row[j] = states[i];
                if config.input_deltas {
                    row[s + j] = (states[i] - previous) / 0.1;
                }
            }
            for v in &mut row[config.encoded_state_dim()..] {
                *v = rng.sample(StandardNormal);
            }
        }
    }
    out
}

/// The same windows with the noise columns redrawn.
pub fn redraw_noise(config: &ModelConfig, windows: &[f32], rng: &mut StdRng) -> Vec<f32> {
    let (width, f) = (config.generator_input_dim(), config.encoded_state_dim());
    let mut out = windows.to_vec();
    for row in out.chunks_exact_mut(width) {
        for v in &mut row[f..] {
            *v = rng.sample(StandardNormal);
        }
    }
    out
}

/// One measurement: `batches` batches of `rows` windows (`windows` with fresh noise per batch,
/// or synthetic ones), `redraws` noise redraws of the first batch for `sigma`.
#[derive(Debug, Clone, Copy)]
pub struct Setup<'a> {
    /// Windows per batch.
    pub rows: usize,
    /// Batches.
    pub batches: usize,
    /// Noise redraws for the spread.
    pub redraws: usize,
    /// Real windows `[steps, rows, input_dim]` (noise columns ignored), or `None` for synthetic ones.
    pub windows: Option<&'a [f32]>,
}

impl Default for Setup<'_> {
    fn default() -> Self {
        Self { rows: 100, batches: 4, redraws: 8, windows: None }
    }
}

fn actions(w: &GeneratorWeights, config: &ModelConfig, x: &[f32], rows: usize) -> Result<Vec<f32>, InferenceError> {
    let mut out = vec![0.0f32; rows * config.action_dim];
    w.forward(x, config.history_len, rows, &mut out)?;
    Ok(out)
}

/// `candidate`'s actions against `reference`'s (the spread from `reference`) on `setup`.
pub fn measure(
    reference: &GeneratorWeights,
    candidate: &GeneratorWeights,
    config: &ModelConfig,
    setup: Setup<'_>,
    rng: &mut StdRng,
) -> Result<ActionErrors, InferenceError> {
    let (a, rows) = (config.action_dim, setup.rows);
    let (mut sum_y, mut sum_e, mut max_e) = (vec![0.0f64; a], vec![0.0f64; a], vec![0.0f64; a]);
    let mut first = Vec::new();
    for b in 0..setup.batches {
        let x = match setup.windows {
            Some(w) => redraw_noise(config, w, rng),
            None => synthetic_windows(config, rows, rng),
        };
        let want = actions(reference, config, &x, rows)?;
        let got = actions(candidate, config, &x, rows)?;
        for (w, g) in want.chunks_exact(a).zip(got.chunks_exact(a)) {
            for j in 0..a {
                // A non-finite output makes the error infinite: every check fails.
                let e = if g[j].is_finite() { (g[j] - w[j]) as f64 } else { f64::INFINITY };
                sum_y[j] += (w[j] as f64).powi(2);
                sum_e[j] += e * e;
                max_e[j] = max_e[j].max(e.abs());
            }
        }
        if b == 0 {
            first = x;
        }
    }
    let draws = (0..setup.redraws)
        .map(|_| actions(reference, config, &redraw_noise(config, &first, rng), rows))
        .collect::<Result<Vec<_>, _>>()?;
    let mut sigma = vec![0.0f64; a];
    let k = setup.redraws.max(2) as f64;
    for r in 0..rows {
        for (j, s) in sigma.iter_mut().enumerate() {
            let v: Vec<f64> = draws.iter().map(|d| d[r * a + j] as f64).collect();
            let mean = v.iter().sum::<f64>() / k;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k - 1.0);
            *s += var.sqrt() / rows as f64;
        }
    }
    let n = (rows * setup.batches).max(1) as f64;
    Ok(ActionErrors {
        rms_y: sum_y.iter().map(|s| (s / n).sqrt()).collect(),
        sigma,
        rms_e: sum_e.iter().map(|s| (s / n).sqrt()).collect(),
        max_e,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The measurement can fail: a perturbed generator is caught, the same one is exact.
    #[test]
    fn identical_weights_have_no_error_and_the_check_catches_a_large_one() {
        let config = ModelConfig { noise_dim: 4, lstm_hidden: 8, fc_width: 8, ..ModelConfig::toy() };
        let w = GeneratorWeights::init(&config, &mut StdRng::seed_from_u64(1)).unwrap();
        let setup = Setup { rows: 20, batches: 2, redraws: 4, windows: None };
        let same = measure(&w, &w, &config, setup, &mut StdRng::seed_from_u64(2)).unwrap();
        assert!(same.rms_e.iter().chain(&same.max_e).all(|&e| e == 0.0), "{same:?}");
        assert!(same.sigma.iter().all(|&s| s > 0.0));
        same.check(Tolerance::BF16).unwrap();
        let other = GeneratorWeights::init(&config, &mut StdRng::seed_from_u64(3)).unwrap();
        let far = measure(&w, &other, &config, setup, &mut StdRng::seed_from_u64(2)).unwrap();
        assert!(far.check(Tolerance::BF16).is_err(), "{}", far.table());
    }
}
