//! Extended Kalman filter and Rauch-Tung-Striebel smoother for vehicle tracks.
//!
//! The paper smooths the noisy NGSIM tracks with an EKF before they reach the
//! networks (Section V-B). This module implements that step over a kinematic
//! unicycle model in road coordinates:
//!
//! state `x = [s, d, v, a, ψ, ω]` (see the `IDX_*` constants):
//! `s` longitudinal position (m), `d` lateral position (m, increasing to the right),
//! `v` speed along the heading (m/s), `a` its rate (m/s²), `ψ` heading relative to
//! the road axis (rad, positive towards increasing `d`) and `ω` yaw rate (rad/s).
//!
//! One step of length `dt` uses the midpoint heading `ψ_m = ψ + ω dt / 2` and the
//! travelled arc `ℓ = v dt + a dt² / 2`:
//! `s' = s + ℓ cos ψ_m`, `d' = d + ℓ sin ψ_m`, `v' = v + a dt`, `a' = a`,
//! `ψ' = ψ + ω dt`, `ω' = ω`. The transition is nonlinear in `(v, a, ψ, ω)`,
//! so the filter linearises it with its analytic Jacobian ([`kinematic_transition`]).
//! Process noise is a piecewise-constant longitudinal jerk and a lateral jerk
//! (converted to yaw acceleration through the current speed), plus an optional
//! small position random walk for model mismatch.
//!
//! Measurements are positions `(s, d)` and, where present, the speed `v`. They are
//! processed as sequential scalar updates (equivalent to one joint update because
//! the measurement noise is diagonal), which needs no matrix inversion.
//!
//! Invariants: observations are in strictly increasing frame order; gaps of any
//! length are bridged by prediction in sub-steps of at most
//! [`EkfConfig::max_substep_s`]; the output has one estimate per input
//! observation, in the same order. Empty input gives empty output, and a single
//! observation gives its initialised estimate.

use nalgebra::{RowSVector, SMatrix, SVector};
use thiserror::Error;

use super::track::{Recording, VehicleTrack};

/// Number of EKF state components.
pub const EKF_STATE_DIM: usize = 6;
/// Index of the longitudinal position `s` (m) in the EKF state.
pub const IDX_S: usize = 0;
/// Index of the lateral position `d` (m) in the EKF state.
pub const IDX_D: usize = 1;
/// Index of the speed along the heading `v` (m/s) in the EKF state.
pub const IDX_V: usize = 2;
/// Index of the acceleration along the heading `a` (m/s²) in the EKF state.
pub const IDX_A: usize = 3;
/// Index of the heading relative to the road axis `ψ` (rad) in the EKF state.
pub const IDX_HEADING: usize = 4;
/// Index of the yaw rate `ω` (rad/s) in the EKF state.
pub const IDX_YAW_RATE: usize = 5;

/// EKF state vector `[s, d, v, a, ψ, ω]`.
pub type EkfState = SVector<f64, EKF_STATE_DIM>;
/// EKF state covariance (and transition Jacobian) type.
pub type EkfMatrix = SMatrix<f64, EKF_STATE_DIM, EKF_STATE_DIM>;

/// Speed below which the lateral-jerk noise is converted to yaw acceleration as if
/// the vehicle moved at this speed, so a stopped vehicle does not get infinite yaw noise.
const MIN_SPEED_FOR_YAW_NOISE_MPS: f64 = 1.0;

/// Errors of the filter and smoother.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SmoothingError {
    /// A configuration value is not finite and positive (or non-negative where allowed).
    #[error("invalid EKF configuration: {0}")]
    InvalidConfig(&'static str),
    /// The sample period is not finite and positive.
    #[error("invalid sample period {0} s")]
    InvalidSamplePeriod(f64),
    /// Frames must strictly increase along a track.
    #[error("frames not strictly increasing at observation {index} (frame {frame} after {previous})")]
    NonIncreasingFrames {
        /// Index of the offending observation.
        index: usize,
        /// Its frame.
        frame: i64,
        /// The frame before it.
        previous: i64,
    },
    /// A position is NaN or infinite.
    #[error("non-finite position at observation {0}")]
    NonFinitePosition(usize),
    /// A prediction step was asked with a non-finite or negative time step.
    #[error("invalid prediction time step {0} s")]
    InvalidTimeStep(f64),
    /// The filter state became non-finite (diverged).
    #[error("filter diverged (non-finite state) at observation {0}")]
    Diverged(usize),
    /// A predicted covariance could not be inverted in the backward pass.
    #[error("singular predicted covariance in the smoother at observation {0}")]
    SingularCovariance(usize),
    /// Smoothing one track of a recording failed.
    #[error("vehicle {vehicle_id}: {source}")]
    Vehicle {
        /// The track's vehicle id.
        vehicle_id: u64,
        /// What went wrong.
        #[source]
        source: Box<SmoothingError>,
    },
}

/// Noise parameters and limits of the EKF. All standard deviations are one sigma.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfConfig {
    /// Measurement noise of the longitudinal position `s` (m).
    pub longitudinal_position_std_m: f64,
    /// Measurement noise of the lateral position `d` (m).
    pub lateral_position_std_m: f64,
    /// Measurement noise of the speed (m/s).
    pub speed_std_mps: f64,
    /// Whether speed measurements are used when an observation has one.
    pub use_speed_measurements: bool,
    /// Process noise: piecewise-constant longitudinal jerk (m/s³).
    pub jerk_std_mps3: f64,
    /// Process noise: piecewise-constant lateral jerk (m/s³), applied as yaw
    /// acceleration `σ / max(v, 1 m/s)`.
    pub lateral_jerk_std_mps3: f64,
    /// Process noise: position random walk (m per √s), for model mismatch. May be 0.
    pub position_random_walk_std_m: f64,
    /// Prior standard deviation of the speed when the first observation has none (m/s).
    pub initial_speed_std_mps: f64,
    /// Prior standard deviation of the acceleration (m/s²).
    pub initial_accel_std_mps2: f64,
    /// Prior standard deviation of the heading (rad).
    pub initial_heading_std_rad: f64,
    /// Prior standard deviation of the yaw rate (rad/s).
    pub initial_yaw_rate_std_radps: f64,
    /// Longest single prediction step (s); longer gaps are split into sub-steps.
    pub max_substep_s: f64,
}

impl Default for EkfConfig {
    /// Values for raw NGSIM-like tracks at 10 Hz (position noise of tens of
    /// centimetres, speed noise around half a metre per second).
    fn default() -> Self {
        Self {
            longitudinal_position_std_m: 0.5,
            lateral_position_std_m: 0.3,
            speed_std_mps: 0.5,
            use_speed_measurements: true,
            jerk_std_mps3: 1.5,
            lateral_jerk_std_mps3: 1.0,
            position_random_walk_std_m: 0.02,
            initial_speed_std_mps: 5.0,
            initial_accel_std_mps2: 2.0,
            initial_heading_std_rad: 0.05,
            initial_yaw_rate_std_radps: 0.05,
            max_substep_s: 0.1,
        }
    }
}

impl EkfConfig {
    /// Checks that every value is usable.
    pub fn validate(&self) -> Result<(), SmoothingError> {
        let positive = [
            (self.longitudinal_position_std_m, "longitudinal_position_std_m"),
            (self.lateral_position_std_m, "lateral_position_std_m"),
            (self.speed_std_mps, "speed_std_mps"),
            (self.jerk_std_mps3, "jerk_std_mps3"),
            (self.lateral_jerk_std_mps3, "lateral_jerk_std_mps3"),
            (self.initial_speed_std_mps, "initial_speed_std_mps"),
            (self.initial_accel_std_mps2, "initial_accel_std_mps2"),
            (self.initial_heading_std_rad, "initial_heading_std_rad"),
            (self.initial_yaw_rate_std_radps, "initial_yaw_rate_std_radps"),
            (self.max_substep_s, "max_substep_s"),
        ];
        for (value, name) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(SmoothingError::InvalidConfig(name));
            }
        }
        if !(self.position_random_walk_std_m.is_finite() && self.position_random_walk_std_m >= 0.0) {
            return Err(SmoothingError::InvalidConfig("position_random_walk_std_m"));
        }
        Ok(())
    }
}

/// One measurement of a vehicle at one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Frame index (sample period given separately).
    pub frame: i64,
    /// Measured longitudinal position (m).
    pub s_m: f64,
    /// Measured lateral position (m).
    pub d_m: f64,
    /// Measured speed (m/s), if any. A non-finite value counts as absent.
    pub speed_mps: Option<f64>,
}

/// The filter's or smoother's estimate at one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KinematicEstimate {
    /// Frame of the observation.
    pub frame: i64,
    /// Longitudinal position (m).
    pub s_m: f64,
    /// Lateral position (m).
    pub d_m: f64,
    /// Speed along the heading (m/s).
    pub speed_mps: f64,
    /// Acceleration along the heading (m/s²).
    pub accel_mps2: f64,
    /// Heading relative to the road axis (rad).
    pub heading_rad: f64,
    /// Yaw rate (rad/s).
    pub yaw_rate_radps: f64,
    /// Longitudinal velocity `v cos ψ` (m/s).
    pub longitudinal_velocity_mps: f64,
    /// Lateral velocity `v sin ψ` (m/s, positive to the right).
    pub lateral_velocity_mps: f64,
    /// Standard deviation of `s` (m).
    pub s_std_m: f64,
    /// Standard deviation of `d` (m).
    pub d_std_m: f64,
    /// Standard deviation of the speed (m/s).
    pub speed_std_mps: f64,
    /// Standard deviation of the acceleration (m/s²).
    pub accel_std_mps2: f64,
}

impl KinematicEstimate {
    fn from_state(frame: i64, x: &EkfState, p: &EkfMatrix) -> Self {
        let std = |i: usize| p[(i, i)].max(0.0).sqrt();
        let (sin_h, cos_h) = x[IDX_HEADING].sin_cos();
        Self {
            frame,
            s_m: x[IDX_S],
            d_m: x[IDX_D],
            speed_mps: x[IDX_V],
            accel_mps2: x[IDX_A],
            heading_rad: x[IDX_HEADING],
            yaw_rate_radps: x[IDX_YAW_RATE],
            longitudinal_velocity_mps: x[IDX_V] * cos_h,
            lateral_velocity_mps: x[IDX_V] * sin_h,
            s_std_m: std(IDX_S),
            d_std_m: std(IDX_D),
            speed_std_mps: std(IDX_V),
            accel_std_mps2: std(IDX_A),
        }
    }
}

/// One step of the kinematic unicycle model: returns `f(x, dt)` and its Jacobian
/// `∂f/∂x` evaluated at `x`.
pub fn kinematic_transition(x: &EkfState, dt: f64) -> (EkfState, EkfMatrix) {
    let (v, a, heading, yaw_rate) = (x[IDX_V], x[IDX_A], x[IDX_HEADING], x[IDX_YAW_RATE]);
    let mid_heading = heading + 0.5 * yaw_rate * dt;
    let (sin_m, cos_m) = mid_heading.sin_cos();
    let arc = v * dt + 0.5 * a * dt * dt;

    let mut next = *x;
    next[IDX_S] += arc * cos_m;
    next[IDX_D] += arc * sin_m;
    next[IDX_V] += a * dt;
    next[IDX_HEADING] += yaw_rate * dt;

    let mut jac = EkfMatrix::identity();
    jac[(IDX_S, IDX_V)] = dt * cos_m;
    jac[(IDX_S, IDX_A)] = 0.5 * dt * dt * cos_m;
    jac[(IDX_S, IDX_HEADING)] = -arc * sin_m;
    jac[(IDX_S, IDX_YAW_RATE)] = -arc * sin_m * 0.5 * dt;
    jac[(IDX_D, IDX_V)] = dt * sin_m;
    jac[(IDX_D, IDX_A)] = 0.5 * dt * dt * sin_m;
    jac[(IDX_D, IDX_HEADING)] = arc * cos_m;
    jac[(IDX_D, IDX_YAW_RATE)] = arc * cos_m * 0.5 * dt;
    jac[(IDX_V, IDX_A)] = dt;
    jac[(IDX_HEADING, IDX_YAW_RATE)] = dt;
    (next, jac)
}

/// Process noise covariance of one step of length `dt` at state `x`.
///
/// A jerk `j` and a yaw acceleration `α`, constant over the step, move the state by
/// `G [j, α]ᵀ` with `G` from the same kinematics; `Q = G diag(σ_j², σ_α²) Gᵀ` plus
/// the position random walk.
pub fn process_noise(x: &EkfState, dt: f64, config: &EkfConfig) -> EkfMatrix {
    let (sin_h, cos_h) = x[IDX_HEADING].sin_cos();
    let speed = x[IDX_V].abs().max(MIN_SPEED_FOR_YAW_NOISE_MPS);
    let yaw_accel_std = config.lateral_jerk_std_mps3 / speed;
    let dt2 = dt * dt / 2.0;
    let dt3 = dt * dt * dt / 6.0;

    let mut g = SMatrix::<f64, EKF_STATE_DIM, 2>::zeros();
    g[(IDX_S, 0)] = dt3 * cos_h;
    g[(IDX_D, 0)] = dt3 * sin_h;
    g[(IDX_V, 0)] = dt2;
    g[(IDX_A, 0)] = dt;
    g[(IDX_S, 1)] = -x[IDX_V] * dt3 * sin_h;
    g[(IDX_D, 1)] = x[IDX_V] * dt3 * cos_h;
    g[(IDX_HEADING, 1)] = dt2;
    g[(IDX_YAW_RATE, 1)] = dt;
    let noise = SMatrix::<f64, 2, 2>::from_diagonal(&nalgebra::Vector2::new(
        config.jerk_std_mps3.powi(2),
        yaw_accel_std.powi(2),
    ));
    let mut q = g * noise * g.transpose();
    let walk = config.position_random_walk_std_m.powi(2) * dt;
    q[(IDX_S, IDX_S)] += walk;
    q[(IDX_D, IDX_D)] += walk;
    q
}

fn symmetrize(p: &mut EkfMatrix) {
    *p = (*p + p.transpose()) * 0.5;
}

fn is_finite_state(x: &EkfState, p: &EkfMatrix) -> bool {
    x.iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite())
}

/// A forward extended Kalman filter over the kinematic unicycle model, usable on
/// its own (online) or as the forward pass of [`smooth_track`].
#[derive(Debug, Clone)]
pub struct ExtendedKalmanFilter {
    config: EkfConfig,
    state: EkfState,
    covariance: EkfMatrix,
}

impl ExtendedKalmanFilter {
    /// A filter starting from an explicit prior.
    pub fn new(config: EkfConfig, state: EkfState, covariance: EkfMatrix) -> Result<Self, SmoothingError> {
        config.validate()?;
        Ok(Self { config, state, covariance })
    }

    /// A filter whose prior comes from the first observation (and the second, for
    /// a finite-difference speed when the first has no speed). The prior's position
    /// variance is wide, so the caller should still [`update`](Self::update) with
    /// `first`.
    pub fn from_first_observations(
        config: EkfConfig,
        first: &Observation,
        second: Option<&Observation>,
        sample_period_s: f64,
    ) -> Result<Self, SmoothingError> {
        config.validate()?;
        if !(sample_period_s.is_finite() && sample_period_s > 0.0) {
            return Err(SmoothingError::InvalidSamplePeriod(sample_period_s));
        }
        // Wide enough that the first update sets the position almost to the measurement.
        const WIDE_POSITION_STD_M: f64 = 100.0;
        let measured_speed = first.speed_mps.filter(|v| v.is_finite());
        let finite_difference_speed = second.and_then(|next| {
            let dt = (next.frame - first.frame) as f64 * sample_period_s;
            let speed = (next.s_m - first.s_m) / dt;
            (dt > 0.0 && speed.is_finite()).then_some(speed)
        });
        let speed = measured_speed.or(finite_difference_speed).unwrap_or(0.0);
        let mut state = EkfState::zeros();
        state[IDX_S] = first.s_m;
        state[IDX_D] = first.d_m;
        state[IDX_V] = speed;
        let diag = SVector::<f64, EKF_STATE_DIM>::from([
            WIDE_POSITION_STD_M.powi(2),
            WIDE_POSITION_STD_M.powi(2),
            config.initial_speed_std_mps.powi(2),
            config.initial_accel_std_mps2.powi(2),
            config.initial_heading_std_rad.powi(2),
            config.initial_yaw_rate_std_radps.powi(2),
        ]);
        Ok(Self { config, state, covariance: EkfMatrix::from_diagonal(&diag) })
    }

    /// The current state estimate.
    pub fn state(&self) -> &EkfState {
        &self.state
    }

    /// The current state covariance.
    pub fn covariance(&self) -> &EkfMatrix {
        &self.covariance
    }

    /// The current estimate in physical terms, labelled with `frame`.
    pub fn estimate(&self, frame: i64) -> KinematicEstimate {
        KinematicEstimate::from_state(frame, &self.state, &self.covariance)
    }

    /// Predicts `dt` seconds ahead in sub-steps of at most `max_substep_s`.
    /// Returns the Jacobian of the whole prediction (product of the sub-step
    /// Jacobians), which the smoother's backward pass needs.
    pub fn predict(&mut self, dt: f64) -> Result<EkfMatrix, SmoothingError> {
        if !(dt.is_finite() && dt >= 0.0) {
            return Err(SmoothingError::InvalidTimeStep(dt));
        }
        let substeps = (dt / self.config.max_substep_s - 1e-9).ceil().max(1.0) as usize;
        let step = dt / substeps as f64;
        let mut total_jacobian = EkfMatrix::identity();
        for _ in 0..substeps {
            let q = process_noise(&self.state, step, &self.config);
            let (next, jac) = kinematic_transition(&self.state, step);
            self.state = next;
            self.covariance = jac * self.covariance * jac.transpose() + q;
            symmetrize(&mut self.covariance);
            total_jacobian = jac * total_jacobian;
        }
        Ok(total_jacobian)
    }

    /// Measurement update with the observation's position and, if configured and
    /// present, its speed. The observation's frame is not used here.
    pub fn update(&mut self, observation: &Observation) {
        self.scalar_update(IDX_S, observation.s_m, self.config.longitudinal_position_std_m);
        self.scalar_update(IDX_D, observation.d_m, self.config.lateral_position_std_m);
        if self.config.use_speed_measurements
            && let Some(speed) = observation.speed_mps.filter(|v| v.is_finite())
        {
            self.scalar_update(IDX_V, speed, self.config.speed_std_mps);
        }
    }

    /// Update with a direct measurement of one state component (Joseph form, so
    /// the covariance stays symmetric positive semi-definite).
    fn scalar_update(&mut self, index: usize, measured: f64, std: f64) {
        let mut h = RowSVector::<f64, EKF_STATE_DIM>::zeros();
        h[index] = 1.0;
        let r = std * std;
        let innovation_var = self.covariance[(index, index)] + r;
        let gain: EkfState = self.covariance.column(index) / innovation_var;
        self.state += gain * (measured - self.state[index]);
        let i_kh = EkfMatrix::identity() - gain * h;
        self.covariance = i_kh * self.covariance * i_kh.transpose() + gain * gain.transpose() * r;
        symmetrize(&mut self.covariance);
    }
}

/// What the forward pass keeps per observation for the backward pass.
struct ForwardStep {
    frame: i64,
    /// Jacobian of the prediction from the previous observation to this one.
    jacobian_from_previous: EkfMatrix,
    prior_state: EkfState,
    prior_covariance: EkfMatrix,
    posterior_state: EkfState,
    posterior_covariance: EkfMatrix,
}

fn validate_track(observations: &[Observation], sample_period_s: f64) -> Result<(), SmoothingError> {
    if !(sample_period_s.is_finite() && sample_period_s > 0.0) {
        return Err(SmoothingError::InvalidSamplePeriod(sample_period_s));
    }
    for (index, obs) in observations.iter().enumerate() {
        if !(obs.s_m.is_finite() && obs.d_m.is_finite()) {
            return Err(SmoothingError::NonFinitePosition(index));
        }
        if index > 0 && obs.frame <= observations[index - 1].frame {
            return Err(SmoothingError::NonIncreasingFrames {
                index,
                frame: obs.frame,
                previous: observations[index - 1].frame,
            });
        }
    }
    Ok(())
}

fn forward_pass(
    observations: &[Observation],
    sample_period_s: f64,
    config: &EkfConfig,
) -> Result<Vec<ForwardStep>, SmoothingError> {
    config.validate()?;
    validate_track(observations, sample_period_s)?;
    let Some(first) = observations.first() else {
        return Ok(Vec::new());
    };
    let mut filter =
        ExtendedKalmanFilter::from_first_observations(*config, first, observations.get(1), sample_period_s)?;
    let mut steps = Vec::with_capacity(observations.len());
    for (index, obs) in observations.iter().enumerate() {
        let jacobian_from_previous = if index == 0 {
            EkfMatrix::identity()
        } else {
            let dt = (obs.frame - observations[index - 1].frame) as f64 * sample_period_s;
            filter.predict(dt)?
        };
        let prior_state = filter.state;
        let prior_covariance = filter.covariance;
        filter.update(obs);
        if !is_finite_state(&filter.state, &filter.covariance) {
            return Err(SmoothingError::Diverged(index));
        }
        steps.push(ForwardStep {
            frame: obs.frame,
            jacobian_from_previous,
            prior_state,
            prior_covariance,
            posterior_state: filter.state,
            posterior_covariance: filter.covariance,
        });
    }
    Ok(steps)
}

/// Runs the forward EKF over one track; one filtered (causal) estimate per observation.
pub fn filter_track(
    observations: &[Observation],
    sample_period_s: f64,
    config: &EkfConfig,
) -> Result<Vec<KinematicEstimate>, SmoothingError> {
    Ok(forward_pass(observations, sample_period_s, config)?
        .iter()
        .map(|step| KinematicEstimate::from_state(step.frame, &step.posterior_state, &step.posterior_covariance))
        .collect())
}

/// Offline smoothing of one track: forward EKF then Rauch-Tung-Striebel backward
/// pass. One smoothed estimate per observation.
pub fn smooth_track(
    observations: &[Observation],
    sample_period_s: f64,
    config: &EkfConfig,
) -> Result<Vec<KinematicEstimate>, SmoothingError> {
    let steps = forward_pass(observations, sample_period_s, config)?;
    let Some(last) = steps.last() else {
        return Ok(Vec::new());
    };
    let mut smoothed_state = last.posterior_state;
    let mut smoothed_cov = last.posterior_covariance;
    let mut out = vec![KinematicEstimate::from_state(last.frame, &smoothed_state, &smoothed_cov)];
    for k in (0..steps.len() - 1).rev() {
        let here = &steps[k];
        let next = &steps[k + 1];
        let prior_inv = next
            .prior_covariance
            .cholesky()
            .map(|c| c.inverse())
            .or_else(|| next.prior_covariance.try_inverse())
            .ok_or(SmoothingError::SingularCovariance(k))?;
        let gain = here.posterior_covariance * next.jacobian_from_previous.transpose() * prior_inv;
        smoothed_state = here.posterior_state + gain * (smoothed_state - next.prior_state);
        smoothed_cov = here.posterior_covariance + gain * (smoothed_cov - next.prior_covariance) * gain.transpose();
        symmetrize(&mut smoothed_cov);
        if !is_finite_state(&smoothed_state, &smoothed_cov) {
            return Err(SmoothingError::Diverged(k));
        }
        out.push(KinematicEstimate::from_state(here.frame, &smoothed_state, &smoothed_cov));
    }
    out.reverse();
    Ok(out)
}

/// Finite-difference speed and acceleration of a position sequence (central
/// differences inside, one-sided at the ends, over the real frame times). `None`
/// where undefined: speed needs two observations, acceleration three.
pub fn finite_difference_kinematics(
    frames: &[i64],
    positions_m: &[f64],
    sample_period_s: f64,
) -> (Vec<Option<f64>>, Vec<Option<f64>>) {
    let n = frames.len().min(positions_m.len());
    let time = |i: usize| frames[i] as f64 * sample_period_s;
    let derivative = |values: &[Option<f64>], i: usize| -> Option<f64> {
        let (lo, hi) = match (i.checked_sub(1), (i + 1 < n).then_some(i + 1)) {
            (Some(lo), Some(hi)) => (lo, hi),
            (None, Some(hi)) => (i, hi),
            (Some(lo), None) => (lo, i),
            (None, None) => return None,
        };
        let dt = time(hi) - time(lo);
        let value = (values[hi]? - values[lo]?) / dt;
        (dt > 0.0 && value.is_finite()).then_some(value)
    };
    let positions: Vec<Option<f64>> = positions_m[..n].iter().map(|&p| Some(p)).collect();
    let speed: Vec<Option<f64>> = (0..n).map(|i| derivative(&positions, i)).collect();
    let accel = if n >= 3 { (0..n).map(|i| derivative(&speed, i)).collect() } else { vec![None; n] };
    (speed, accel)
}

/// Raw and smoothed signals of one track, for the smoothing figure. All vectors
/// have one entry per observation, in frame order.
#[derive(Debug, Clone, PartialEq)]
pub struct SmoothingFigureData {
    /// Identifier of the vehicle, for the caption.
    pub vehicle_id: String,
    /// Time of each observation (s, frame × sample period).
    pub time_s: Vec<f64>,
    /// Measured longitudinal position (m).
    pub raw_s_m: Vec<f64>,
    /// Measured lateral position (m).
    pub raw_d_m: Vec<f64>,
    /// Measured speed (m/s), where the data has one.
    pub raw_speed_mps: Vec<Option<f64>>,
    /// Measured acceleration (m/s²), where the data has one.
    pub raw_accel_mps2: Vec<Option<f64>>,
    /// Speed from finite differences of the measured `s` (m/s).
    pub finite_difference_speed_mps: Vec<Option<f64>>,
    /// Acceleration from second finite differences of the measured `s` (m/s²).
    pub finite_difference_accel_mps2: Vec<Option<f64>>,
    /// Smoothed longitudinal position (m).
    pub smoothed_s_m: Vec<f64>,
    /// Smoothed lateral position (m).
    pub smoothed_d_m: Vec<f64>,
    /// Smoothed speed (m/s).
    pub smoothed_speed_mps: Vec<f64>,
    /// Smoothed acceleration (m/s²).
    pub smoothed_accel_mps2: Vec<f64>,
    /// Smoothed lateral velocity (m/s).
    pub smoothed_lateral_velocity_mps: Vec<f64>,
}

/// Builds the raw-versus-smoothed signals of one track from its observations and
/// (optional) measured accelerations.
pub fn smoothing_figure_data(
    vehicle_id: impl Into<String>,
    observations: &[Observation],
    measured_accel_mps2: &[Option<f64>],
    sample_period_s: f64,
    config: &EkfConfig,
) -> Result<SmoothingFigureData, SmoothingError> {
    let smoothed = smooth_track(observations, sample_period_s, config)?;
    let frames: Vec<i64> = observations.iter().map(|o| o.frame).collect();
    let raw_s_m: Vec<f64> = observations.iter().map(|o| o.s_m).collect();
    let (fd_speed, fd_accel) = finite_difference_kinematics(&frames, &raw_s_m, sample_period_s);
    Ok(SmoothingFigureData {
        vehicle_id: vehicle_id.into(),
        time_s: frames.iter().map(|&f| f as f64 * sample_period_s).collect(),
        raw_d_m: observations.iter().map(|o| o.d_m).collect(),
        raw_s_m,
        raw_speed_mps: observations.iter().map(|o| o.speed_mps.filter(|v| v.is_finite())).collect(),
        raw_accel_mps2: (0..observations.len()).map(|i| measured_accel_mps2.get(i).copied().flatten()).collect(),
        finite_difference_speed_mps: fd_speed,
        finite_difference_accel_mps2: fd_accel,
        smoothed_s_m: smoothed.iter().map(|e| e.s_m).collect(),
        smoothed_d_m: smoothed.iter().map(|e| e.d_m).collect(),
        smoothed_speed_mps: smoothed.iter().map(|e| e.speed_mps).collect(),
        smoothed_accel_mps2: smoothed.iter().map(|e| e.accel_mps2).collect(),
        smoothed_lateral_velocity_mps: smoothed.iter().map(|e| e.lateral_velocity_mps).collect(),
    })
}

/// Observations of a track: positions and its speed column as speed measurement.
pub fn track_observations(track: &VehicleTrack) -> Vec<Observation> {
    track
        .points
        .iter()
        .map(|p| Observation { frame: p.frame, s_m: p.s_m, d_m: p.d_m, speed_mps: Some(p.speed_mps) })
        .collect()
}

/// A copy of `track` with smoothed positions, longitudinal velocity `v cos ψ` as
/// `speed_mps` and its rate `a cos ψ - v ω sin ψ` as `accel_mps2`. Lanes, frames
/// and sizes are unchanged.
pub fn smooth_vehicle_track(
    track: &VehicleTrack,
    sample_period_s: f64,
    config: &EkfConfig,
) -> Result<VehicleTrack, SmoothingError> {
    let smoothed = smooth_track(&track_observations(track), sample_period_s, config)
        .map_err(|source| SmoothingError::Vehicle { vehicle_id: track.vehicle_id, source: Box::new(source) })?;
    let mut out = track.clone();
    for (point, estimate) in out.points.iter_mut().zip(&smoothed) {
        let (sin_h, cos_h) = estimate.heading_rad.sin_cos();
        point.s_m = estimate.s_m;
        point.d_m = estimate.d_m;
        point.speed_mps = estimate.longitudinal_velocity_mps;
        point.accel_mps2 = estimate.accel_mps2 * cos_h - estimate.speed_mps * estimate.yaw_rate_radps * sin_h;
    }
    Ok(out)
}

/// A copy of `recording` with every track smoothed by [`smooth_vehicle_track`]
/// (the data pipeline's EKF step before scene extraction).
pub fn smooth_recording(recording: &Recording, config: &EkfConfig) -> Result<Recording, SmoothingError> {
    let tracks = recording
        .tracks
        .iter()
        .map(|t| smooth_vehicle_track(t, recording.sample_period_s, config))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Recording { name: recording.name.clone(), sample_period_s: recording.sample_period_s, tracks })
}

/// [`smoothing_figure_data`] for one track of a recording (its speed column is
/// the speed measurement, its acceleration column the raw acceleration).
pub fn track_figure_data(
    track: &VehicleTrack,
    sample_period_s: f64,
    config: &EkfConfig,
) -> Result<SmoothingFigureData, SmoothingError> {
    let accel: Vec<Option<f64>> = track.points.iter().map(|p| Some(p.accel_mps2)).collect();
    smoothing_figure_data(track.vehicle_id.to_string(), &track_observations(track), &accel, sample_period_s, config)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;
    use rand_distr::{Distribution, Normal};

    const PERIOD_S: f64 = 0.1;

    /// Ground truth of a synthetic vehicle: sinusoidal speed changes plus one
    /// cosine-shaped lane change of 3.7 m between 10 s and 14 s.
    struct Truth {
        s: f64,
        d: f64,
        speed: f64,
        accel: f64,
        lateral_velocity: f64,
    }

    fn truth(t: f64) -> Truth {
        let omega = 2.0 * std::f64::consts::PI / 12.0;
        let s = 22.0 * t - 3.0 / omega * (omega * t).cos();
        let s_dot = 22.0 + 3.0 * (omega * t).sin();
        let s_ddot = 3.0 * omega * (omega * t).cos();
        let (lc_start, lc_len, width) = (10.0, 4.0, 3.7);
        let (d, d_dot, d_ddot) = if (lc_start..lc_start + lc_len).contains(&t) {
            let k = std::f64::consts::PI / lc_len;
            let u = k * (t - lc_start);
            (5.5 + width / 2.0 * (1.0 - u.cos()), width / 2.0 * k * u.sin(), width / 2.0 * k * k * u.cos())
        } else if t < lc_start {
            (5.5, 0.0, 0.0)
        } else {
            (5.5 + width, 0.0, 0.0)
        };
        let speed = s_dot.hypot(d_dot);
        Truth { s, d, speed, accel: (s_dot * s_ddot + d_dot * d_ddot) / speed, lateral_velocity: d_dot }
    }

    /// Noisy observations of the truth at the given frames.
    fn noisy_track(frames: &[i64], with_speed: bool, seed: u64) -> Vec<Observation> {
        let mut rng = StdRng::seed_from_u64(seed);
        let ns = Normal::new(0.0, 0.5).unwrap();
        let nd = Normal::new(0.0, 0.3).unwrap();
        let nv = Normal::new(0.0, 0.5).unwrap();
        frames
            .iter()
            .map(|&frame| {
                let tr = truth(frame as f64 * PERIOD_S);
                Observation {
                    frame,
                    s_m: tr.s + ns.sample(&mut rng),
                    d_m: tr.d + nd.sample(&mut rng),
                    speed_mps: with_speed.then(|| tr.speed + nv.sample(&mut rng)),
                }
            })
            .collect()
    }

    fn rmse(errors: impl Iterator<Item = f64>) -> f64 {
        let (sum, n) = errors.fold((0.0, 0usize), |(s, n), e| (s + e * e, n + 1));
        (sum / n as f64).sqrt()
    }

    struct Errors {
        raw_position: f64,
        smoothed_position: f64,
        filtered_position: f64,
        raw_speed: f64,
        fd_speed: f64,
        smoothed_speed: f64,
        fd_accel: f64,
        smoothed_accel: f64,
        fd_lateral_velocity: f64,
        smoothed_lateral_velocity: f64,
    }

    fn evaluate(obs: &[Observation], config: &EkfConfig) -> Errors {
        let smoothed = smooth_track(obs, PERIOD_S, config).unwrap();
        let filtered = filter_track(obs, PERIOD_S, config).unwrap();
        let frames: Vec<i64> = obs.iter().map(|o| o.frame).collect();
        let s: Vec<f64> = obs.iter().map(|o| o.s_m).collect();
        let d: Vec<f64> = obs.iter().map(|o| o.d_m).collect();
        let (fd_speed, fd_accel) = finite_difference_kinematics(&frames, &s, PERIOD_S);
        let (fd_lat, _) = finite_difference_kinematics(&frames, &d, PERIOD_S);
        let tr: Vec<Truth> = frames.iter().map(|&f| truth(f as f64 * PERIOD_S)).collect();
        let n = obs.len();
        let pos = |es: &[f64], ed: &[f64]| rmse((0..n).map(|i| (es[i] - tr[i].s).hypot(ed[i] - tr[i].d)));
        let sm_s: Vec<f64> = smoothed.iter().map(|e| e.s_m).collect();
        let sm_d: Vec<f64> = smoothed.iter().map(|e| e.d_m).collect();
        let fi_s: Vec<f64> = filtered.iter().map(|e| e.s_m).collect();
        let fi_d: Vec<f64> = filtered.iter().map(|e| e.d_m).collect();
        Errors {
            raw_position: pos(&s, &d),
            smoothed_position: pos(&sm_s, &sm_d),
            filtered_position: pos(&fi_s, &fi_d),
            raw_speed: rmse((0..n).filter_map(|i| obs[i].speed_mps.map(|v| v - tr[i].speed))),
            fd_speed: rmse((0..n).map(|i| fd_speed[i].unwrap() - tr[i].speed)),
            smoothed_speed: rmse((0..n).map(|i| smoothed[i].speed_mps - tr[i].speed)),
            fd_accel: rmse((0..n).map(|i| fd_accel[i].unwrap() - tr[i].accel)),
            smoothed_accel: rmse((0..n).map(|i| smoothed[i].accel_mps2 - tr[i].accel)),
            fd_lateral_velocity: rmse((0..n).map(|i| fd_lat[i].unwrap() - tr[i].lateral_velocity)),
            smoothed_lateral_velocity: rmse((0..n).map(|i| smoothed[i].lateral_velocity_mps - tr[i].lateral_velocity)),
        }
    }

    fn print_errors(what: &str, e: &Errors) {
        eprintln!(
            "{what}: position raw {:.3} filtered {:.3} smoothed {:.3} m | speed raw {:.3} fd {:.3} \
             smoothed {:.3} m/s | accel fd {:.3} smoothed {:.3} m/s² | lateral vel fd {:.3} smoothed {:.3} m/s",
            e.raw_position,
            e.filtered_position,
            e.smoothed_position,
            e.raw_speed,
            e.fd_speed,
            e.smoothed_speed,
            e.fd_accel,
            e.smoothed_accel,
            e.fd_lateral_velocity,
            e.smoothed_lateral_velocity
        );
    }

    #[test]
    fn smoother_beats_raw_and_finite_differences_with_speed_measurements() {
        let frames: Vec<i64> = (0..300).collect();
        let obs = noisy_track(&frames, true, 7);
        let e = evaluate(&obs, &EkfConfig::default());
        print_errors("with speed", &e);
        // Measured (seed 7): position 0.58 -> 0.12 m, speed 0.50 (raw) / 3.56 (fd)
        // -> 0.06 m/s, accel 31 (fd) -> 0.09 m/s², lateral velocity 2.1 -> 0.09 m/s.
        assert!(e.smoothed_position < 0.3 * e.raw_position);
        assert!(e.smoothed_position < 0.8 * e.filtered_position);
        assert!(e.smoothed_speed < 0.25 * e.raw_speed);
        assert!(e.smoothed_speed < 0.05 * e.fd_speed);
        assert!(e.smoothed_accel < 0.01 * e.fd_accel);
        assert!(e.smoothed_accel < 0.3, "accel rmse {}", e.smoothed_accel);
        assert!(e.smoothed_lateral_velocity < 0.1 * e.fd_lateral_velocity);
        assert!(e.smoothed_lateral_velocity < 0.25, "lateral rmse {}", e.smoothed_lateral_velocity);
    }

    #[test]
    fn smoother_handles_position_only_tracks_with_gaps() {
        // Every fourth frame missing plus a 1.5 s hole in the middle of the lane change.
        let frames: Vec<i64> = (0..300).filter(|f| f % 4 != 3 && !(110..125).contains(f)).collect();
        let obs = noisy_track(&frames, false, 11);
        let config = EkfConfig { use_speed_measurements: false, ..EkfConfig::default() };
        let e = evaluate(&obs, &config);
        print_errors("position only, gaps", &e);
        assert_eq!(smooth_track(&obs, PERIOD_S, &config).unwrap().len(), obs.len());
        // Measured (seed 11): position 0.57 -> 0.15 m, speed (fd) 2.8 -> 0.09 m/s,
        // accel (fd) 18.6 -> 0.12 m/s².
        assert!(e.smoothed_position < 0.4 * e.raw_position);
        assert!(e.smoothed_speed < 0.06 * e.fd_speed);
        assert!(e.smoothed_accel < 0.02 * e.fd_accel);
        assert!(e.smoothed_lateral_velocity < 0.15 * e.fd_lateral_velocity);
    }

    #[test]
    fn short_and_empty_tracks_do_not_panic() {
        let config = EkfConfig::default();
        assert!(smooth_track(&[], PERIOD_S, &config).unwrap().is_empty());
        let obs = noisy_track(&[5], true, 1);
        let one = smooth_track(&obs, PERIOD_S, &config).unwrap();
        assert_eq!(one.len(), 1);
        assert!((one[0].s_m - obs[0].s_m).abs() < 0.01);
        let obs = noisy_track(&[5, 9], false, 1);
        let two = smooth_track(&obs, PERIOD_S, &config).unwrap();
        assert_eq!(two.len(), 2);
        assert!(two.iter().all(|e| e.speed_mps.is_finite()));
    }

    #[test]
    fn bad_input_is_an_error() {
        let config = EkfConfig::default();
        let mut obs = noisy_track(&[0, 1, 2], true, 1);
        obs[2].frame = 1;
        assert!(matches!(
            smooth_track(&obs, PERIOD_S, &config),
            Err(SmoothingError::NonIncreasingFrames { index: 2, .. })
        ));
        let mut obs = noisy_track(&[0, 1, 2], true, 1);
        obs[1].d_m = f64::NAN;
        assert_eq!(smooth_track(&obs, PERIOD_S, &config), Err(SmoothingError::NonFinitePosition(1)));
        assert!(smooth_track(&obs, 0.0, &config).is_err());
        let bad = EkfConfig { speed_std_mps: -1.0, ..config };
        assert!(smooth_track(&noisy_track(&[0], true, 1), PERIOD_S, &bad).is_err());
    }

    #[test]
    fn figure_data_has_one_entry_per_observation() {
        let frames: Vec<i64> = (0..50).collect();
        let obs = noisy_track(&frames, true, 3);
        let accel = vec![Some(0.1); obs.len()];
        let fig = smoothing_figure_data("v1", &obs, &accel, PERIOD_S, &EkfConfig::default()).unwrap();
        for len in [
            fig.time_s.len(),
            fig.raw_s_m.len(),
            fig.raw_accel_mps2.len(),
            fig.finite_difference_accel_mps2.len(),
            fig.smoothed_s_m.len(),
            fig.smoothed_lateral_velocity_mps.len(),
        ] {
            assert_eq!(len, obs.len());
        }
        assert!((fig.time_s[10] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn smooth_recording_keeps_structure_and_reduces_noise() {
        use crate::track::TrackPoint;
        let frames: Vec<i64> = (0..200).collect();
        let obs = noisy_track(&frames, true, 5);
        let track = VehicleTrack {
            vehicle_id: 42,
            length_m: 4.5,
            width_m: 1.8,
            points: obs
                .iter()
                .map(|o| TrackPoint {
                    frame: o.frame,
                    s_m: o.s_m,
                    d_m: o.d_m,
                    lane: Some(if o.frame < 120 { 2 } else { 3 }),
                    speed_mps: o.speed_mps.unwrap_or(0.0),
                    accel_mps2: 0.0,
                })
                .collect(),
        };
        let recording = Recording { name: "synthetic".into(), sample_period_s: PERIOD_S, tracks: vec![track.clone()] };
        let smoothed = smooth_recording(&recording, &EkfConfig::default()).unwrap();
        assert_eq!(smoothed.name, "synthetic");
        let out = &smoothed.tracks[0];
        assert_eq!(out.points.len(), track.points.len());
        let raw_speed_err = rmse(track.points.iter().map(|p| p.speed_mps - truth(p.frame as f64 * PERIOD_S).speed));
        let speed_err = rmse(out.points.iter().map(|p| {
            let tr = truth(p.frame as f64 * PERIOD_S);
            // Longitudinal velocity is the truth's s rate.
            p.speed_mps - (tr.speed * tr.speed - tr.lateral_velocity * tr.lateral_velocity).sqrt()
        }));
        assert!(speed_err < 0.3 * raw_speed_err, "{speed_err} vs {raw_speed_err}");
        for (a, b) in out.points.iter().zip(&track.points) {
            assert_eq!((a.frame, a.lane), (b.frame, b.lane));
        }
        let fig = track_figure_data(&track, PERIOD_S, &EkfConfig::default()).unwrap();
        assert_eq!(fig.vehicle_id, "42");
        assert_eq!(fig.smoothed_s_m.len(), track.points.len());
    }

    /// On the real CommonRoad windows (already processed upstream) the smoother
    /// must not distort the tracks: report how far it moves them and how long it takes.
    #[test]
    fn real_commonroad_tracks_are_smoothed_without_distortion() {
        let path = "/work/shared/data/ngsim/us101_commonroad_tracks.csv";
        if !std::path::Path::new(path).exists() {
            eprintln!("skipping real-data smoothing test: {path} not found");
            return;
        }
        let recordings = crate::commonroad::load_commonroad_csv(path).unwrap();
        let config = EkfConfig::default();
        let started = std::time::Instant::now();
        let smoothed: Vec<Recording> = recordings.iter().map(|r| smooth_recording(r, &config).unwrap()).collect();
        let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
        let mut diffs = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
        for (raw, sm) in recordings.iter().zip(&smoothed) {
            for (rt, st) in raw.tracks.iter().zip(&sm.tracks) {
                for (rp, sp) in rt.points.iter().zip(&st.points) {
                    diffs[0].push(sp.s_m - rp.s_m);
                    diffs[1].push(sp.d_m - rp.d_m);
                    diffs[2].push(sp.speed_mps - rp.speed_mps);
                    diffs[3].push(sp.accel_mps2 - rp.accel_mps2);
                }
            }
        }
        let [ds, dd, dv, da] = diffs.map(|v| rmse(v.into_iter()));
        eprintln!(
            "real tracks: smoothed - raw rms: s {ds:.3} m, d {dd:.3} m, speed {dv:.3} m/s, \
             accel {da:.3} m/s²; {elapsed_ms:.1} ms for 22 windows"
        );
        assert!(ds < 0.3 && dd < 0.2 && dv < 0.5, "{ds} {dd} {dv}");
    }

    fn state_strategy() -> impl Strategy<Value = EkfState> {
        (-100.0..100.0f64, 0.0..20.0f64, -5.0..35.0f64, -4.0..4.0f64, -0.5..0.5f64, -0.3..0.3f64)
            .prop_map(|(s, d, v, a, h, w)| EkfState::from([s, d, v, a, h, w]))
    }

    proptest! {
        #[test]
        fn jacobian_matches_central_differences(x in state_strategy(), dt in 0.01..0.5f64) {
            let (_, jac) = kinematic_transition(&x, dt);
            let h = 1e-6;
            for j in 0..EKF_STATE_DIM {
                let mut plus = x;
                let mut minus = x;
                plus[j] += h;
                minus[j] -= h;
                let column = (kinematic_transition(&plus, dt).0 - kinematic_transition(&minus, dt).0) / (2.0 * h);
                for i in 0..EKF_STATE_DIM {
                    prop_assert!((column[i] - jac[(i, j)]).abs() < 1e-6, "d f{i} / d x{j}: fd {} analytic {}", column[i], jac[(i, j)]);
                }
            }
        }

        #[test]
        fn arbitrary_gappy_tracks_give_finite_estimates(
            gaps in proptest::collection::vec(1i64..30, 0..40),
            with_speed in any::<bool>(),
            seed in 0u64..1000,
        ) {
            let mut frames = vec![0i64];
            for g in gaps {
                let next = frames[frames.len() - 1] + g;
                frames.push(next);
            }
            let obs = noisy_track(&frames, with_speed, seed);
            let out = smooth_track(&obs, PERIOD_S, &EkfConfig::default()).unwrap();
            prop_assert_eq!(out.len(), obs.len());
            for (e, o) in out.iter().zip(&obs) {
                prop_assert_eq!(e.frame, o.frame);
                prop_assert!(e.s_m.is_finite() && e.d_m.is_finite() && e.speed_mps.is_finite() && e.accel_mps2.is_finite());
            }
        }
    }
}
