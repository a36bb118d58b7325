//! CAM, the constant acceleration model (paper Section V-C, baseline 1).
//!
//! Each action component continues one state component of the window. The
//! last [`CamConfig::fit_steps`] values of that component are fitted by least
//! squares with a polynomial in time and the fit is evaluated one step ahead:
//! - [`Extrapolation::Linear`] for a velocity at constant acceleration (the
//!   fitted slope is the finite-difference acceleration; with two points it is
//!   exactly `2 v_t - v_{t-1}`), or for a position at constant rate;
//! - [`Extrapolation::Quadratic`] for a position at constant acceleration (with
//!   three points exactly `3 y_t - 3 y_{t-1} + y_{t-2}`).
//!
//! For the highway scene ([`CamConfig::highway`]) the six longitudinal
//! velocities are linear and the centre car's lateral offset quadratic by
//! default (a constant lateral acceleration; `Linear` gives a constant lateral
//! rate). The fit is over 5 states (1 s) by default: the tracks are EKF-smoothed
//! but a two-point difference still amplifies what noise is left. On tracks that
//! really move at constant acceleration every choice is exact.
//!
//! The model is deterministic: K samples are K identical futures. An optional
//! Gaussian noise per action component ([`CamConfig::noise_std`], physical
//! units, default 0) turns it into a random walk around the extrapolation.
//! The extrapolation coefficients depend only on `fit_steps` and the degree, so
//! they are computed once at construction.

use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::BaselineError;
use gantrack_core::systems::highway::{
    ACTION_CENTRE_LATERAL_OFFSET, ACTION_CENTRE_VELOCITY, ACTION_DIM, ACTION_SURROUNDING_VELOCITY, HISTORY_STEPS,
    NUM_SURROUNDING, STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY, STATE_DIM, STATE_SURROUNDING_VELOCITY,
};
use gantrack_infer::rollout::{ActionSampler, RolloutError, check_actions_out, check_histories};

/// How one quantity is continued.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Extrapolation {
    /// Straight line: a velocity at constant acceleration, a position at constant rate.
    Linear,
    /// Parabola: a position at constant acceleration.
    Quadratic,
}

impl Extrapolation {
    fn degree(self) -> usize {
        match self {
            Extrapolation::Linear => 1,
            Extrapolation::Quadratic => 2,
        }
    }
}

/// One action component and the state component it continues.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CamComponent {
    /// Index in the action.
    pub action_index: usize,
    /// Index in the state.
    pub state_index: usize,
    /// How it is extrapolated.
    pub extrapolation: Extrapolation,
}

/// Settings of the constant acceleration model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CamConfig {
    /// State components per step.
    pub state_dim: usize,
    /// Action components.
    pub action_dim: usize,
    /// States per history window it is given (it uses the last `fit_steps`).
    pub history_len: usize,
    /// States fitted (at least the degree plus one, at most `history_len`).
    pub fit_steps: usize,
    /// One entry per action component, in any order.
    pub components: Vec<CamComponent>,
    /// Standard deviation of Gaussian noise added to each action component
    /// (physical units; empty or all zero = deterministic).
    #[serde(default)]
    pub noise_std: Vec<f32>,
}

impl CamConfig {
    /// The six-car highway scene: velocities linear, the centre's lateral
    /// offset as given, 10-state windows, a 5-state fit, no noise.
    pub fn highway(lateral: Extrapolation) -> Self {
        let mut components = vec![
            CamComponent {
                action_index: ACTION_CENTRE_LATERAL_OFFSET,
                state_index: STATE_CENTRE_LATERAL_OFFSET,
                extrapolation: lateral,
            },
            CamComponent {
                action_index: ACTION_CENTRE_VELOCITY,
                state_index: STATE_CENTRE_VELOCITY,
                extrapolation: Extrapolation::Linear,
            },
        ];
        for slot in 0..NUM_SURROUNDING {
            components.push(CamComponent {
                action_index: ACTION_SURROUNDING_VELOCITY[slot],
                state_index: STATE_SURROUNDING_VELOCITY[slot],
                extrapolation: Extrapolation::Linear,
            });
        }
        Self {
            state_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            history_len: HISTORY_STEPS,
            fit_steps: 5,
            components,
            noise_std: Vec::new(),
        }
    }

    /// Checks sizes, indices and that every action component is covered once.
    pub fn validate(&self) -> Result<(), BaselineError> {
        let bad = |m: String| Err(BaselineError::InvalidConfig(format!("CAM: {m}")));
        if self.state_dim == 0 || self.action_dim == 0 || self.history_len == 0 {
            return bad("state, action and history sizes must be at least 1".into());
        }
        if self.state_dim > 4096 || self.action_dim > 4096 || self.history_len > 1024 {
            return bad("sizes exceed the limits 4096/4096/1024".into());
        }
        if self.fit_steps > self.history_len {
            return bad(format!("fit_steps {} exceeds history_len {}", self.fit_steps, self.history_len));
        }
        let mut covered = vec![false; self.action_dim];
        for c in &self.components {
            if c.action_index >= self.action_dim || c.state_index >= self.state_dim {
                return bad(format!("component {c:?} is out of range"));
            }
            if covered[c.action_index] {
                return bad(format!("action component {} is mapped twice", c.action_index));
            }
            covered[c.action_index] = true;
            if self.fit_steps < c.extrapolation.degree() + 1 {
                return bad(format!(
                    "a {:?} fit needs at least {} steps, fit_steps is {}",
                    c.extrapolation,
                    c.extrapolation.degree() + 1,
                    self.fit_steps
                ));
            }
        }
        if let Some(missing) = covered.iter().position(|c| !c) {
            return bad(format!("action component {missing} is not mapped to a state component"));
        }
        if !self.noise_std.is_empty() && self.noise_std.len() != self.action_dim {
            return bad(format!("noise_std has {} values, expected {}", self.noise_std.len(), self.action_dim));
        }
        if self.noise_std.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
            return bad("noise_std values must be finite and non-negative".into());
        }
        Ok(())
    }
}

/// Least-squares polynomial extrapolation weights: for values at times
/// `-(n-1), ..., 0`, the fitted polynomial of `degree` at time 1 is `c · y`.
fn extrapolation_weights(n: usize, degree: usize) -> Vec<f64> {
    // The prediction at t = 1 is e^T (V^T V)^{-1} V^T y with V the Vandermonde
    // matrix and e = (1, 1, ..., 1) (powers of 1). Solve the small normal
    // equations once with nalgebra.
    let times: Vec<f64> = (0..n).map(|i| i as f64 - (n - 1) as f64).collect();
    let v = nalgebra::DMatrix::from_fn(n, degree + 1, |r, c| times[r].powi(c as i32));
    let gram = v.transpose() * &v;
    let e = nalgebra::DVector::from_element(degree + 1, 1.0);
    // gram is positive definite for n > degree (distinct times).
    match gram.cholesky() {
        Some(chol) => {
            let w = chol.solve(&e);
            (&v * w).iter().copied().collect()
        }
        None => vec![0.0; n],
    }
}

/// The constant acceleration model.
#[derive(Debug, Clone, PartialEq)]
pub struct Cam {
    config: CamConfig,
    /// Per component of `config.components`: weights over the last `fit_steps` states, oldest first.
    weights: Vec<Vec<f32>>,
}

impl Cam {
    /// Builds the model after validating `config`.
    pub fn new(config: CamConfig) -> Result<Self, BaselineError> {
        config.validate()?;
        let weights = config
            .components
            .iter()
            .map(|c| {
                extrapolation_weights(config.fit_steps, c.extrapolation.degree()).iter().map(|&w| w as f32).collect()
            })
            .collect();
        Ok(Self { config, weights })
    }

    /// Its settings.
    pub fn config(&self) -> &CamConfig {
        &self.config
    }

    /// The deterministic extrapolation of one window `[H, S]` into `out [A]`.
    fn extrapolate(&self, window: &[f32], out: &mut [f32]) {
        let (h, s, n) = (self.config.history_len, self.config.state_dim, self.config.fit_steps);
        for (c, w) in self.config.components.iter().zip(&self.weights) {
            let first = h - n;
            let value: f32 = w.iter().enumerate().map(|(k, wk)| wk * window[(first + k) * s + c.state_index]).sum();
            out[c.action_index] = value;
        }
    }
}

impl ActionSampler for Cam {
    fn history_len(&self) -> usize {
        self.config.history_len
    }

    fn state_dim(&self) -> usize {
        self.config.state_dim
    }

    fn action_dim(&self) -> usize {
        self.config.action_dim
    }

    fn sample_actions(
        &self,
        histories: &[f32],
        rows: usize,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError> {
        let (h, s, a) = (self.config.history_len, self.config.state_dim, self.config.action_dim);
        check_histories(histories, rows, h, s)?;
        check_actions_out(out, rows, a)?;
        let noisy = self.config.noise_std.iter().any(|&v| v > 0.0);
        for r in 0..rows {
            let dest = &mut out[r * a..(r + 1) * a];
            self.extrapolate(&histories[r * h * s..(r + 1) * h * s], dest);
            if noisy {
                for (v, &std) in dest.iter_mut().zip(&self.config.noise_std) {
                    let z: f32 = rng.sample(StandardNormal);
                    *v += std * z;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::DynamicSystem;
    use gantrack_core::systems::highway::{
        ABSENT_REL_S_M, FUTURE_STEPS, HighwayScene, STATE_PRESENT, STATE_REL_D, STATE_REL_S, STEP_PERIOD_S,
        action_from_next_state,
    };
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn weights_are_the_finite_difference_formulas() {
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(close(&extrapolation_weights(2, 1), &[-1.0, 2.0]));
        assert!(close(&extrapolation_weights(3, 2), &[1.0, -3.0, 3.0]));
        // Least squares over 3 points of a line: (-2/3, 1/3, 4/3) at t = 1.
        assert!(close(&extrapolation_weights(3, 1), &[-2.0 / 3.0, 1.0 / 3.0, 4.0 / 3.0]));
    }

    /// A six-car scene in which every car moves at its own constant acceleration
    /// and the centre's lateral offset is a parabola in time: states at steps
    /// `0..steps` (`[steps, STATE_DIM]`), slot 4 absent.
    fn constant_acceleration_scene(steps: usize, seed: u64) -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(seed);
        let dt = STEP_PERIOD_S;
        let v0: Vec<f64> = (0..6).map(|_| rng.random_range(15.0..30.0)).collect();
        let acc: Vec<f64> = (0..6).map(|_| rng.random_range(-0.8..0.8)).collect();
        let s0: Vec<f64> = (0..5).map(|_| rng.random_range(-40.0..40.0)).collect();
        let d_rel: [f64; 5] = [0.0, -3.6, -3.7, 3.6, 3.7];
        let (lat0, lat_v, lat_a) = (rng.random_range(-0.5..0.5), rng.random_range(-0.3..0.3), 0.05);
        let mut out = Vec::with_capacity(steps * STATE_DIM);
        for k in 0..steps {
            let t = k as f64 * dt;
            let centre_s = v0[0] * t + 0.5 * acc[0] * t * t;
            let lat = lat0 + lat_v * t + 0.5 * lat_a * t * t;
            let mut x = [0.0f32; STATE_DIM];
            x[STATE_CENTRE_VELOCITY] = (v0[0] + acc[0] * t) as f32;
            x[STATE_CENTRE_LATERAL_OFFSET] = lat as f32;
            for slot in 0..NUM_SURROUNDING {
                if slot == 4 {
                    x[STATE_REL_S[slot]] = ABSENT_REL_S_M;
                    x[STATE_REL_D[slot]] = 3.66;
                    x[STATE_SURROUNDING_VELOCITY[slot]] = x[STATE_CENTRE_VELOCITY];
                    continue;
                }
                let s = s0[slot] + v0[slot + 1] * t + 0.5 * acc[slot + 1] * t * t;
                x[STATE_REL_S[slot]] = (s - centre_s) as f32;
                x[STATE_REL_D[slot]] = (d_rel[slot] - (lat - lat0)) as f32;
                x[STATE_SURROUNDING_VELOCITY[slot]] = (v0[slot + 1] + acc[slot + 1] * t) as f32;
                x[STATE_PRESENT[slot]] = 1.0;
            }
            out.extend_from_slice(&x);
        }
        out
    }

    #[test]
    fn exact_next_action_on_constant_acceleration_tracks() {
        let cam = Cam::new(CamConfig::highway(Extrapolation::Quadratic)).unwrap();
        let states = constant_acceleration_scene(HISTORY_STEPS + 1, 3);
        let mut out = [0.0f32; ACTION_DIM];
        cam.sample_actions(&states[..HISTORY_STEPS * STATE_DIM], 1, &mut StdRng::seed_from_u64(0), &mut out).unwrap();
        let truth = action_from_next_state(&states[HISTORY_STEPS * STATE_DIM..]);
        for j in 0..ACTION_DIM {
            assert!((out[j] - truth[j]).abs() < 2e-3, "component {j}: {} vs {}", out[j], truth[j]);
        }
        // A constant-rate lateral model misses the lateral acceleration (0.05 m/s²).
        let linear = Cam::new(CamConfig::highway(Extrapolation::Linear)).unwrap();
        linear
            .sample_actions(&states[..HISTORY_STEPS * STATE_DIM], 1, &mut StdRng::seed_from_u64(0), &mut out)
            .unwrap();
        assert!((out[ACTION_CENTRE_LATERAL_OFFSET] - truth[ACTION_CENTRE_LATERAL_OFFSET]).abs() > 1e-3);
        assert!((out[ACTION_CENTRE_VELOCITY] - truth[ACTION_CENTRE_VELOCITY]).abs() < 2e-3);
    }

    /// Rolling CAM through the scene's update reproduces the whole 5-s future of
    /// a constant-acceleration scene, and K samples are identical.
    #[test]
    fn rollout_through_the_highway_scene_is_exact_and_deterministic() {
        let cam = Cam::new(CamConfig::highway(Extrapolation::Quadratic)).unwrap();
        let states = constant_acceleration_scene(HISTORY_STEPS + FUTURE_STEPS, 8);
        let history = &states[..HISTORY_STEPS * STATE_DIM];
        let k = 3;
        let histories: Vec<f32> = (0..k).flat_map(|_| history.iter().copied()).collect();
        let system = HighwayScene::new();
        let futures = cam.rollout(&system, &histories, k, FUTURE_STEPS, &mut StdRng::seed_from_u64(1)).unwrap();
        let per = FUTURE_STEPS * STATE_DIM;
        assert_eq!(futures[..per], futures[per..2 * per]);
        let truth = &states[HISTORY_STEPS * STATE_DIM..];
        for (i, (p, t)) in futures[..per].iter().zip(truth).enumerate() {
            // Positions integrate 25 steps of f32 arithmetic: allow a few centimetres.
            assert!((p - t).abs() < 0.03, "step {} component {}: {p} vs {t}", i / STATE_DIM, i % STATE_DIM);
        }
        assert_eq!(system.state_dim(), cam.state_dim());
    }

    #[test]
    fn optional_noise_has_the_configured_spread() {
        let mut config = CamConfig::highway(Extrapolation::Linear);
        config.noise_std = vec![0.1, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0];
        let cam = Cam::new(config).unwrap();
        let states = constant_acceleration_scene(HISTORY_STEPS, 2);
        let rows = 4000;
        let histories: Vec<f32> = (0..rows).flat_map(|_| states.iter().copied()).collect();
        let mut out = vec![0.0f32; rows * ACTION_DIM];
        cam.sample_actions(&histories, rows, &mut StdRng::seed_from_u64(5), &mut out).unwrap();
        let column = |j: usize| out.iter().skip(j).step_by(ACTION_DIM).map(|&v| f64::from(v)).collect::<Vec<_>>();
        let std = |v: &[f64]| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        assert!((std(&column(0)) - 0.1).abs() < 0.01);
        assert!((std(&column(1)) - 0.5).abs() < 0.05);
        assert_eq!(std(&column(3)), 0.0);
    }

    #[test]
    fn bad_configs_and_inputs_are_errors() {
        let base = CamConfig::highway(Extrapolation::Quadratic);
        assert!(Cam::new(CamConfig { fit_steps: 2, ..base.clone() }).is_err());
        assert!(Cam::new(CamConfig { fit_steps: 11, ..base.clone() }).is_err());
        let mut missing = base.clone();
        missing.components.pop();
        assert!(Cam::new(missing).unwrap_err().to_string().contains("not mapped"));
        let mut twice = base.clone();
        twice.components[1].action_index = 0;
        assert!(Cam::new(twice).is_err());
        assert!(Cam::new(CamConfig { noise_std: vec![1.0; 3], ..base.clone() }).is_err());
        assert!(Cam::new(CamConfig { noise_std: vec![-1.0; 7], ..base.clone() }).is_err());

        let cam = Cam::new(base).unwrap();
        let mut rng = StdRng::seed_from_u64(0);
        let mut out = [0.0f32; ACTION_DIM];
        assert!(cam.sample_actions(&[0.0; 5], 1, &mut rng, &mut out).is_err());
        let mut hist = constant_acceleration_scene(HISTORY_STEPS, 1);
        assert!(cam.sample_actions(&hist, 1, &mut rng, &mut [0.0; 3]).is_err());
        hist[7] = f32::INFINITY;
        assert!(cam.sample_actions(&hist, 1, &mut rng, &mut out).is_err());
    }

    proptest! {
        /// Any polynomial of the fitted degree is continued exactly, for every fit length.
        #[test]
        fn polynomials_of_the_fitted_degree_are_exact(
            coefs in proptest::collection::vec(-3.0..3.0f64, 3),
            n in 3usize..=10,
            quadratic in any::<bool>(),
        ) {
            let degree = if quadratic { 2 } else { 1 };
            let w = extrapolation_weights(n, degree);
            let p = |t: f64| coefs[0] + coefs[1] * t + if quadratic { coefs[2] * t * t } else { 0.0 };
            let pred: f64 = w.iter().enumerate().map(|(i, wi)| wi * p(i as f64 - (n - 1) as f64)).sum();
            prop_assert!((pred - p(1.0)).abs() < 1e-9);
        }
    }
}
