//! Multi-lane highway traffic simulator producing NGSIM-like trajectories.
//!
//! Real multi-vehicle data is scarce (22 windows of about 8 s), so the networks
//! are trained on simulated scenes and fine-tuned / evaluated on the real ones.
//!
//! Model:
//! - A straight road with `num_lanes` lanes (lane 1 leftmost, `d` from the left
//!   edge). Simulated road = lead-in `[-lead_in_m, 0)` (vehicles enter here,
//!   not recorded) + recorded section `[0, section_length_m]` + an optional
//!   bottleneck zone downstream (not recorded) whose speed limit oscillates in
//!   time; when demand exceeds its capacity, congestion and stop-and-go waves
//!   spill back through the recorded section, as on US-101 in the morning peak.
//! - Per-lane Poisson arrivals at the upstream end; a vehicle enters at its
//!   leader's speed when the IDM equilibrium gap is free, otherwise it waits
//!   (point queue, bounded; overflow is counted and dropped). The waiting
//!   vehicle is drawn once, so entry does not select short-headway drivers.
//! - Heterogeneous drivers: Intelligent Driver Model (IDM, with the IIDM free
//!   term above the desired speed) for car following, MOBIL (incentive +
//!   safety criterion, both directions, optional keep-right bias, off by
//!   default) for lane changes.
//!   Each lane's bottleneck limit has its own random phase, so lanes differ in
//!   speed at any time and lane changes have an incentive.
//! - A lane change lasts a sampled duration; the lateral position follows a
//!   quintic (minimum-jerk) profile between lane centres. During the first half
//!   the vehicle is seen by both lanes and follows the more restrictive leader.
//!   Headway relaxation: the changer and its new follower temporarily accept a
//!   shorter time headway (see [`LaneChangeConfig::relaxation_initial_factor`]).
//! - Output at `sample_period_s` (10 Hz) with optional Gaussian sensor noise on
//!   `s`, `d`, speed and acceleration. The lane written is the lane containing
//!   the true centre.
//!
//! Everything is seeded (`StdRng`) and iteration orders are fixed, so a config
//! gives the same output on every run.

use std::path::Path;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Exp, Normal};
use serde::{Deserialize, Serialize};

use super::ngsim::{self, NgsimError, WriteOptions};
use super::track::{Recording, TrackPoint, VehicleTrack};

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimulatorError {
    /// A configuration value is out of its valid range.
    #[error("invalid simulator config: {0}")]
    InvalidConfig(String),
    /// Writing the NGSIM file failed.
    #[error(transparent)]
    Ngsim(#[from] NgsimError),
}

/// A normal distribution truncated to `[min, max]` (by resampling, then clamping).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruncatedNormal {
    /// Mean before truncation.
    pub mean: f64,
    /// Standard deviation before truncation (0 = constant `mean`).
    pub std: f64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
}

impl TruncatedNormal {
    /// Shorthand constructor.
    pub const fn new(mean: f64, std: f64, min: f64, max: f64) -> Self {
        Self { mean, std, min, max }
    }

    fn validate(&self, name: &str) -> Result<(), SimulatorError> {
        let finite = [self.mean, self.std, self.min, self.max].iter().all(|v| v.is_finite());
        if !finite || self.std < 0.0 || self.min > self.max || self.mean < self.min || self.mean > self.max {
            return Err(SimulatorError::InvalidConfig(format!(
                "{name}: need finite values, std >= 0 and min <= mean <= max, got {self:?}"
            )));
        }
        Ok(())
    }

    fn sample(&self, rng: &mut StdRng) -> f64 {
        if self.std == 0.0 {
            return self.mean;
        }
        // Validated: std > 0 and finite, so Normal::new succeeds.
        let Ok(normal) = Normal::new(self.mean, self.std) else {
            return self.mean;
        };
        for _ in 0..16 {
            let x = normal.sample(rng);
            if (self.min..=self.max).contains(&x) {
                return x;
            }
        }
        normal.sample(rng).clamp(self.min, self.max)
    }
}

/// Distributions of the per-driver behaviour parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriverDistribution {
    /// IDM desired speed v0, m/s. Default N(29, 3) in [20, 38]: US-101 free flow
    /// is around 65 mph; congestion comes from the bottleneck, not from v0.
    pub desired_speed_mps: TruncatedNormal,
    /// IDM desired time headway T, s. Default N(1.2, 0.5) in [0.5, 3.0]
    /// (calibrated: real bumper-to-bumper time headways have median 1.47 s).
    pub time_headway_s: TruncatedNormal,
    /// IDM minimum standstill gap s0, m. Default N(2.0, 0.5) in [1.0, 4.0].
    pub min_gap_m: TruncatedNormal,
    /// IDM maximum acceleration a, m/s². Default N(1.4, 0.3) in [0.7, 2.5].
    pub max_accel_mps2: TruncatedNormal,
    /// IDM comfortable deceleration b, m/s². Default N(2.0, 0.4) in [1.2, 3.5].
    pub comfortable_decel_mps2: TruncatedNormal,
    /// MOBIL politeness p. Default N(0.3, 0.2) in [0, 1].
    pub politeness: TruncatedNormal,
    /// MOBIL switching threshold Δa_th, m/s². Default N(1.2, 0.6) in [0.1, 3.6]:
    /// high because the headway relaxation makes changes cheap; calibrated to
    /// the real lane-change rate (about 30 per vehicle-hour).
    pub lane_change_threshold_mps2: TruncatedNormal,
}

impl Default for DriverDistribution {
    fn default() -> Self {
        Self {
            desired_speed_mps: TruncatedNormal::new(29.0, 3.0, 20.0, 38.0),
            time_headway_s: TruncatedNormal::new(1.2, 0.5, 0.5, 3.0),
            min_gap_m: TruncatedNormal::new(2.0, 0.5, 1.0, 4.0),
            max_accel_mps2: TruncatedNormal::new(1.4, 0.3, 0.7, 2.5),
            comfortable_decel_mps2: TruncatedNormal::new(2.0, 0.4, 1.2, 3.5),
            politeness: TruncatedNormal::new(0.3, 0.2, 0.0, 1.0),
            lane_change_threshold_mps2: TruncatedNormal::new(1.2, 0.6, 0.1, 3.6),
        }
    }
}

/// Vehicle dimensions: a car/truck mixture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VehicleSizeDistribution {
    /// Probability that a vehicle is a truck/bus. Default 0.03.
    pub truck_fraction: f64,
    /// Car length, m. Default N(4.6, 0.5) in [3.5, 6.5] (NGSIM US-101 cars).
    pub car_length_m: TruncatedNormal,
    /// Car width, m. Default N(1.85, 0.15) in [1.5, 2.3].
    pub car_width_m: TruncatedNormal,
    /// Truck length, m. Default N(12, 3) in [8, 18].
    pub truck_length_m: TruncatedNormal,
    /// Truck width, m. Default N(2.5, 0.1) in [2.2, 2.6].
    pub truck_width_m: TruncatedNormal,
}

impl Default for VehicleSizeDistribution {
    fn default() -> Self {
        Self {
            truck_fraction: 0.03,
            car_length_m: TruncatedNormal::new(4.6, 0.5, 3.5, 6.5),
            car_width_m: TruncatedNormal::new(1.85, 0.15, 1.5, 2.3),
            truck_length_m: TruncatedNormal::new(12.0, 3.0, 8.0, 18.0),
            truck_width_m: TruncatedNormal::new(2.5, 0.1, 2.2, 2.6),
        }
    }
}

/// Lane-change execution and MOBIL constants shared by all drivers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaneChangeConfig {
    /// Manoeuvre duration, s. Default N(4.0, 0.6) in [3, 5].
    pub duration_s: TruncatedNormal,
    /// MOBIL safety criterion: the new follower's deceleration must stay below
    /// this, m/s² (positive number). Default 4.0.
    pub safe_decel_mps2: f64,
    /// Keep-right bias added to the incentive of right changes (and subtracted
    /// from left ones), m/s². Default 0 (US-101 has no keep-right rule in practice).
    pub keep_right_bias_mps2: f64,
    /// Minimum time between the end of a lane change and the next decision, s.
    /// Default 3.
    pub min_interval_s: f64,
    /// Minimum bumper-to-bumper gap to both new neighbours at the start, m. Default 1.
    pub min_gap_m: f64,
    /// Headway relaxation (as in Schakel et al.'s LMRS): right after a lane
    /// change, the changer and its new follower accept a time headway of this
    /// fraction of their own, growing linearly back to 1 over
    /// `relaxation_s`. MOBIL judges safety and incentive with the relaxed
    /// headway. Without it IDM forbids nearly every change in dense traffic,
    /// where real drivers merge into short gaps. Default 0.5; 1 disables.
    pub relaxation_initial_factor: f64,
    /// Duration of the headway relaxation, s. Default 10.
    pub relaxation_s: f64,
}

impl Default for LaneChangeConfig {
    fn default() -> Self {
        Self {
            duration_s: TruncatedNormal::new(4.0, 0.6, 3.0, 5.0),
            safe_decel_mps2: 4.0,
            keep_right_bias_mps2: 0.0,
            min_interval_s: 3.0,
            min_gap_m: 1.0,
            relaxation_initial_factor: 0.5,
            relaxation_s: 10.0,
        }
    }
}

/// A zone downstream of the recorded section with an oscillating speed limit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BottleneckConfig {
    /// Length of the zone, m. Default 300.
    pub length_m: f64,
    /// Mean speed limit in the zone, m/s. Default 20 (calibrated: the congested
    /// section upstream then runs at 12-13 m/s on average, as in the real windows).
    pub mean_speed_mps: f64,
    /// Amplitude of the sinusoidal oscillation of the limit, m/s (limit is
    /// floored at 1 m/s). Default 5.
    pub amplitude_mps: f64,
    /// Period of the oscillation, s. Default 90.
    pub period_s: f64,
    /// Give each lane its own random phase of the oscillation (default `true`):
    /// lanes then run at different speeds at a given time, as on US-101 where
    /// merges disturb the right lanes first, which gives lane-change incentives.
    pub independent_lane_phases: bool,
}

impl Default for BottleneckConfig {
    fn default() -> Self {
        Self {
            length_m: 300.0,
            mean_speed_mps: 20.0,
            amplitude_mps: 5.0,
            period_s: 90.0,
            independent_lane_phases: true,
        }
    }
}

/// Gaussian measurement noise added to the written samples (not to the dynamics).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseConfig {
    /// Longitudinal position noise, m. Default 0.15.
    pub s_std_m: f64,
    /// Lateral position noise, m. Default 0.10.
    pub d_std_m: f64,
    /// Speed noise, m/s. Default 0.3.
    pub speed_std_mps: f64,
    /// Acceleration noise, m/s². Default 0.5.
    pub accel_std_mps2: f64,
}

impl NoiseConfig {
    /// No noise at all.
    pub const NONE: Self = Self { s_std_m: 0.0, d_std_m: 0.0, speed_std_mps: 0.0, accel_std_mps2: 0.0 };
}

impl Default for NoiseConfig {
    /// Values of the order of the NGSIM video-extraction noise after its own
    /// smoothing (raw NGSIM speed/acceleration noise is larger).
    fn default() -> Self {
        Self { s_std_m: 0.15, d_std_m: 0.10, speed_std_mps: 0.3, accel_std_mps2: 0.5 }
    }
}

/// Complete simulator configuration. See each field for its default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimulatorConfig {
    /// Seed of the random generator. Default 0.
    pub seed: u64,
    /// Number of lanes. Default 5 (US-101 mainline).
    pub num_lanes: u8,
    /// Lane width, m. Default 3.7.
    pub lane_width_m: f64,
    /// Length of the recorded section, m. Default 700.
    pub section_length_m: f64,
    /// Unrecorded lead-in where vehicles are inserted, m. Default 100.
    pub lead_in_m: f64,
    /// Output sample period, s. Default 0.1 (NGSIM).
    pub sample_period_s: f64,
    /// Integration sub-steps per output sample. Default 1.
    pub substeps: u32,
    /// Total demand over all lanes, vehicles per hour. Default 10000: slightly
    /// above the bottleneck capacity, so the section is congested with waves.
    pub demand_veh_per_hour: f64,
    /// Maximum vehicles waiting to enter per lane; more arrivals are dropped. Default 20.
    pub max_entry_queue: usize,
    /// Simulated time before recording starts, s. Default 240.
    pub warmup_s: f64,
    /// Recorded duration, s. Default 600. The calibration holds for runs of
    /// this length after the default warm-up: demand exceeds the bottleneck
    /// capacity, so the queue keeps growing and a 1-hour run drifts towards
    /// denser, slower traffic (mean speed 10.6 m/s, half the lane-change rate).
    /// For more data, run more seeds rather than longer runs.
    pub duration_s: f64,
    /// Driver parameter distributions.
    pub drivers: DriverDistribution,
    /// Vehicle dimension distributions.
    pub sizes: VehicleSizeDistribution,
    /// Lane-change constants.
    pub lane_change: LaneChangeConfig,
    /// Downstream bottleneck (`None` = free outflow).
    pub bottleneck: Option<BottleneckConfig>,
    /// Sensor noise on the output.
    pub noise: NoiseConfig,
}

impl Default for SimulatorConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            num_lanes: 5,
            lane_width_m: 3.7,
            section_length_m: 700.0,
            lead_in_m: 100.0,
            sample_period_s: 0.1,
            substeps: 1,
            demand_veh_per_hour: 10000.0,
            max_entry_queue: 20,
            warmup_s: 240.0,
            duration_s: 600.0,
            drivers: DriverDistribution::default(),
            sizes: VehicleSizeDistribution::default(),
            lane_change: LaneChangeConfig::default(),
            bottleneck: Some(BottleneckConfig::default()),
            noise: NoiseConfig::default(),
        }
    }
}

impl SimulatorConfig {
    /// Checks every value; the simulator only runs validated configs.
    pub fn validate(&self) -> Result<(), SimulatorError> {
        let bad = |msg: String| Err(SimulatorError::InvalidConfig(msg));
        let positive = |name: &str, v: f64| -> Result<(), SimulatorError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SimulatorError::InvalidConfig(format!("{name} must be positive and finite, got {v}")))
            }
        };
        let non_negative = |name: &str, v: f64| -> Result<(), SimulatorError> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(SimulatorError::InvalidConfig(format!("{name} must be >= 0 and finite, got {v}")))
            }
        };
        if !(1..=12).contains(&self.num_lanes) {
            return bad(format!("num_lanes must be 1..=12, got {}", self.num_lanes));
        }
        positive("lane_width_m", self.lane_width_m)?;
        positive("section_length_m", self.section_length_m)?;
        positive("lead_in_m", self.lead_in_m)?;
        positive("sample_period_s", self.sample_period_s)?;
        if self.substeps == 0 || self.substeps > 100 {
            return bad(format!("substeps must be 1..=100, got {}", self.substeps));
        }
        non_negative("demand_veh_per_hour", self.demand_veh_per_hour)?;
        non_negative("warmup_s", self.warmup_s)?;
        non_negative("duration_s", self.duration_s)?;
        let d = &self.drivers;
        for (name, dist, floor) in [
            ("desired_speed_mps", d.desired_speed_mps, 1.0),
            ("time_headway_s", d.time_headway_s, 0.1),
            ("min_gap_m", d.min_gap_m, 0.1),
            ("max_accel_mps2", d.max_accel_mps2, 0.1),
            ("comfortable_decel_mps2", d.comfortable_decel_mps2, 0.1),
            ("politeness", d.politeness, 0.0),
            ("lane_change_threshold_mps2", d.lane_change_threshold_mps2, 0.0),
        ] {
            dist.validate(name)?;
            if dist.min < floor {
                return bad(format!("{name}: min must be >= {floor}, got {}", dist.min));
            }
        }
        let z = &self.sizes;
        if !(0.0..=1.0).contains(&z.truck_fraction) {
            return bad(format!("truck_fraction must be in [0, 1], got {}", z.truck_fraction));
        }
        for (name, dist) in [
            ("car_length_m", z.car_length_m),
            ("car_width_m", z.car_width_m),
            ("truck_length_m", z.truck_length_m),
            ("truck_width_m", z.truck_width_m),
        ] {
            dist.validate(name)?;
            if dist.min <= 0.0 {
                return bad(format!("{name}: min must be positive"));
            }
            if name.ends_with("width_m") && dist.max > self.lane_width_m {
                return bad(format!("{name}: max {} exceeds the lane width", dist.max));
            }
        }
        let l = &self.lane_change;
        l.duration_s.validate("lane_change.duration_s")?;
        if l.duration_s.min < self.sample_period_s {
            return bad("lane_change.duration_s.min must be at least one sample period".into());
        }
        positive("lane_change.safe_decel_mps2", l.safe_decel_mps2)?;
        if !l.keep_right_bias_mps2.is_finite() {
            return bad("lane_change.keep_right_bias_mps2 must be finite".into());
        }
        non_negative("lane_change.min_interval_s", l.min_interval_s)?;
        non_negative("lane_change.min_gap_m", l.min_gap_m)?;
        if !(l.relaxation_initial_factor > 0.0 && l.relaxation_initial_factor <= 1.0) {
            return bad(format!(
                "lane_change.relaxation_initial_factor must be in (0, 1], got {}",
                l.relaxation_initial_factor
            ));
        }
        non_negative("lane_change.relaxation_s", l.relaxation_s)?;
        if let Some(b) = &self.bottleneck {
            positive("bottleneck.length_m", b.length_m)?;
            positive("bottleneck.mean_speed_mps", b.mean_speed_mps)?;
            non_negative("bottleneck.amplitude_mps", b.amplitude_mps)?;
            positive("bottleneck.period_s", b.period_s)?;
        }
        let n = &self.noise;
        for (name, v) in [
            ("noise.s_std_m", n.s_std_m),
            ("noise.d_std_m", n.d_std_m),
            ("noise.speed_std_mps", n.speed_std_mps),
            ("noise.accel_std_mps2", n.accel_std_mps2),
        ] {
            non_negative(name, v)?;
        }
        Ok(())
    }

    /// Centre `d` of a lane (1-based), metres from the left edge.
    pub fn lane_centre_m(&self, lane: u8) -> f64 {
        (f64::from(lane) - 0.5) * self.lane_width_m
    }

    /// The lane containing lateral position `d_m` (clamped to the road).
    pub fn lane_of(&self, d_m: f64) -> u8 {
        let index = (d_m / self.lane_width_m).floor() + 1.0;
        index.clamp(1.0, f64::from(self.num_lanes)) as u8
    }
}

/// One driver's behaviour parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriverParams {
    /// IDM desired speed, m/s.
    pub desired_speed_mps: f64,
    /// IDM desired time headway, s.
    pub time_headway_s: f64,
    /// IDM standstill gap, m.
    pub min_gap_m: f64,
    /// IDM maximum acceleration, m/s².
    pub max_accel_mps2: f64,
    /// IDM comfortable deceleration, m/s².
    pub comfortable_decel_mps2: f64,
    /// MOBIL politeness.
    pub politeness: f64,
    /// MOBIL threshold, m/s².
    pub lane_change_threshold_mps2: f64,
}

/// Physical limit on braking; IDM can ask for more in emergencies.
const MAX_DECEL_MPS2: f64 = 9.0;
/// Gaps are floored here so the IDM interaction term stays finite.
const MIN_GAP_FLOOR_M: f64 = 0.1;

impl DriverParams {
    /// IDM acceleration at speed `v` with desired speed `v0` (possibly capped by
    /// a zone) and an optional leader `(gap_m, leader_speed_mps)`. Above `v0`
    /// the IIDM free term (a bounded deceleration) replaces `1 - (v/v0)^4`.
    pub fn idm_accel(&self, v: f64, v0: f64, leader: Option<(f64, f64)>) -> f64 {
        self.idm_accel_with_headway_factor(v, v0, leader, 1.0)
    }

    /// [`DriverParams::idm_accel`] with the desired time headway scaled by
    /// `headway_factor` (headway relaxation after lane changes).
    pub fn idm_accel_with_headway_factor(
        &self,
        v: f64,
        v0: f64,
        leader: Option<(f64, f64)>,
        headway_factor: f64,
    ) -> f64 {
        let a = self.max_accel_mps2;
        let b = self.comfortable_decel_mps2;
        let free = if v <= v0 { a * (1.0 - (v / v0).powi(4)) } else { -b * (1.0 - (v0 / v).powf(a * 4.0 / b)) };
        let interaction = match leader {
            Some((gap, leader_speed)) => {
                let dv = v - leader_speed;
                let desired = self.min_gap_m
                    + (v * self.time_headway_s * headway_factor + v * dv / (2.0 * (a * b).sqrt())).max(0.0);
                a * (desired / gap.max(MIN_GAP_FLOOR_M)).powi(2)
            }
            None => 0.0,
        };
        (free - interaction).clamp(-MAX_DECEL_MPS2, a)
    }
}

#[derive(Debug, Clone, Copy)]
struct LaneChange {
    from_lane: u8,
    to_lane: u8,
    start_s: f64,
    duration_s: f64,
}

#[derive(Debug, Clone)]
struct Vehicle {
    id: u64,
    length_m: f64,
    width_m: f64,
    driver: DriverParams,
    s_m: f64,
    v_mps: f64,
    a_mps2: f64,
    /// Logical lane: the target lane while changing.
    lane: u8,
    d_m: f64,
    change: Option<LaneChange>,
    last_change_end_s: f64,
    /// Start of the current headway relaxation, s.
    relax_start_s: f64,
    /// Index into the output tracks once recorded.
    track: Option<usize>,
}

impl Vehicle {
    fn front(&self) -> f64 {
        self.s_m + 0.5 * self.length_m
    }
    fn rear(&self) -> f64 {
        self.s_m - 0.5 * self.length_m
    }
}

/// Counters of one run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SimulationStats {
    /// Vehicles that entered the road.
    pub vehicles_inserted: u64,
    /// Arrivals dropped because the entry queue was full.
    pub arrivals_dropped: u64,
    /// Lane changes started (warm-up included).
    pub lane_changes_started: u64,
    /// Sample instants at which two vehicles sharing a lane overlapped.
    pub overlaps: u64,
    /// Smallest bumper-to-bumper gap seen between lane neighbours, m.
    pub min_gap_m: f64,
    /// Simulated time, warm-up included, s.
    pub simulated_s: f64,
    /// Vehicle-hours on the whole simulated road, warm-up included.
    pub simulated_vehicle_hours: f64,
}

/// Result of [`simulate`].
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationOutput {
    /// Tracks on the recorded section, frames from 0 at the end of the warm-up.
    pub recording: Recording,
    /// Run counters.
    pub stats: SimulationStats,
}

/// A running simulation. Use [`simulate`] for the common case; step manually
/// to stream.
#[derive(Debug)]
pub struct Simulator {
    config: SimulatorConfig,
    rng: StdRng,
    vehicles: Vec<Vehicle>,
    /// Per lane, vehicle indices occupying it, sorted by `s` (rebuilt each step).
    lanes: Vec<Vec<usize>>,
    next_arrival_s: Vec<f64>,
    entry_queue: Vec<usize>,
    time_s: f64,
    next_id: u64,
    stats: SimulationStats,
    recording: Recording,
    recording_enabled: bool,
    frame: i64,
    arrival_gap: Option<Exp<f64>>,
    accel_buffer: Vec<f64>,
    /// Phase of the bottleneck oscillation per lane, radians.
    lane_phases: Vec<f64>,
    /// Per lane, the drawn vehicle at the head of the entry queue.
    entry_candidates: Vec<Option<Vehicle>>,
}

impl Simulator {
    /// A simulator with an empty road at time 0.
    pub fn new(config: SimulatorConfig) -> Result<Self, SimulatorError> {
        config.validate()?;
        let mut rng = StdRng::seed_from_u64(config.seed);
        let lanes = usize::from(config.num_lanes);
        let rate_per_lane_per_s = config.demand_veh_per_hour / 3600.0 / lanes as f64;
        let arrival_gap = if rate_per_lane_per_s > 0.0 { Exp::new(rate_per_lane_per_s).ok() } else { None };
        let next_arrival_s = (0..lanes).map(|_| arrival_gap.map_or(f64::INFINITY, |e| e.sample(&mut rng))).collect();
        let independent = config.bottleneck.as_ref().is_some_and(|b| b.independent_lane_phases);
        let lane_phases =
            (0..lanes).map(|_| if independent { rng.random::<f64>() * std::f64::consts::TAU } else { 0.0 }).collect();
        let recording = Recording::new(format!("sim-seed{}", config.seed), config.sample_period_s);
        Ok(Self {
            rng,
            vehicles: Vec::new(),
            lanes: vec![Vec::new(); lanes],
            next_arrival_s,
            entry_queue: vec![0; lanes],
            time_s: 0.0,
            next_id: 1,
            stats: SimulationStats { min_gap_m: f64::INFINITY, ..SimulationStats::default() },
            recording,
            recording_enabled: false,
            frame: 0,
            arrival_gap,
            accel_buffer: Vec::new(),
            lane_phases,
            entry_candidates: vec![None; lanes],
            config,
        })
    }

    /// Current simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Number of vehicles on the road.
    pub fn num_vehicles(&self) -> usize {
        self.vehicles.len()
    }

    /// Run counters so far.
    pub fn stats(&self) -> &SimulationStats {
        &self.stats
    }

    /// Starts (or stops) appending samples on the recorded section to the output.
    pub fn set_recording(&mut self, enabled: bool) {
        self.recording_enabled = enabled;
    }

    /// Ends the run and returns the recorded tracks.
    pub fn finish(self) -> SimulationOutput {
        let mut recording = self.recording;
        recording.tracks.retain(|t| !t.points.is_empty());
        let mut stats = self.stats;
        if !stats.min_gap_m.is_finite() {
            stats.min_gap_m = 0.0;
        }
        SimulationOutput { recording, stats }
    }

    fn speed_limit(&self, s_m: f64, lane: u8) -> Option<f64> {
        let b = self.config.bottleneck.as_ref()?;
        if s_m < self.config.section_length_m {
            return None;
        }
        let phase = 2.0 * std::f64::consts::PI * self.time_s / b.period_s + self.lane_phases[usize::from(lane - 1)];
        Some((b.mean_speed_mps + b.amplitude_mps * phase.sin()).max(1.0))
    }

    fn road_end(&self) -> f64 {
        self.config.section_length_m + self.config.bottleneck.as_ref().map_or(0.0, |b| b.length_m)
    }

    fn desired_speed(&self, i: usize) -> f64 {
        let v = &self.vehicles[i];
        // Drivers react to the zone limit when their front enters it.
        match self.speed_limit(v.front(), v.lane) {
            Some(limit) => v.driver.desired_speed_mps.min(limit),
            None => v.driver.desired_speed_mps,
        }
    }

    /// Lanes a vehicle occupies for car following and for being seen.
    fn occupied_lanes(&self, i: usize) -> (u8, Option<u8>) {
        let v = &self.vehicles[i];
        match v.change {
            Some(c) if (self.time_s - c.start_s) < 0.5 * c.duration_s => (c.to_lane, Some(c.from_lane)),
            _ => (v.lane, None),
        }
    }

    fn rebuild_lanes(&mut self) {
        for lane in &mut self.lanes {
            lane.clear();
        }
        for i in 0..self.vehicles.len() {
            let (a, b) = self.occupied_lanes(i);
            self.lanes[usize::from(a - 1)].push(i);
            if let Some(b) = b {
                self.lanes[usize::from(b - 1)].push(i);
            }
        }
        let vehicles = &self.vehicles;
        for lane in &mut self.lanes {
            lane.sort_by(|&a, &b| vehicles[a].s_m.total_cmp(&vehicles[b].s_m).then(a.cmp(&b)));
        }
    }

    /// Whether vehicle `j` is behind vehicle `i` in the (s, index) order that
    /// the lane lists use (the index breaks exact ties deterministically).
    fn is_behind(&self, j: usize, i: usize) -> bool {
        let (sj, si) = (self.vehicles[j].s_m, self.vehicles[i].s_m);
        sj < si || (sj == si && j < i)
    }

    /// Leader (index) of vehicle `i` in `lane`: the next vehicle ahead.
    fn leader_in(&self, i: usize, lane: u8) -> Option<usize> {
        let list = &self.lanes[usize::from(lane - 1)];
        let start = list.partition_point(|&j| j == i || self.is_behind(j, i));
        list.get(start).copied()
    }

    /// Follower (index) of vehicle `i` in `lane`: the next vehicle behind.
    fn follower_in(&self, i: usize, lane: u8) -> Option<usize> {
        let list = &self.lanes[usize::from(lane - 1)];
        let end = list.partition_point(|&j| self.is_behind(j, i));
        end.checked_sub(1).map(|k| list[k])
    }

    /// Current headway factor of `i` (1 outside a relaxation).
    fn headway_factor(&self, i: usize) -> f64 {
        let lc = &self.config.lane_change;
        let elapsed = self.time_s - self.vehicles[i].relax_start_s;
        if lc.relaxation_s <= 0.0 || elapsed >= lc.relaxation_s {
            return 1.0;
        }
        let f0 = lc.relaxation_initial_factor;
        f0 + (1.0 - f0) * (elapsed / lc.relaxation_s).max(0.0)
    }

    /// IDM acceleration of `i` behind `leader` (or on a free road), with a
    /// given headway factor.
    fn accel_behind_with(&self, i: usize, leader: Option<usize>, headway_factor: f64) -> f64 {
        let v = &self.vehicles[i];
        let lead = leader.map(|j| {
            let l = &self.vehicles[j];
            (l.rear() - v.front(), l.v_mps)
        });
        v.driver.idm_accel_with_headway_factor(v.v_mps, self.desired_speed(i), lead, headway_factor)
    }

    /// IDM acceleration of `i` behind `leader` with its current headway factor.
    fn accel_behind(&self, i: usize, leader: Option<usize>) -> f64 {
        self.accel_behind_with(i, leader, self.headway_factor(i))
    }

    fn current_accel(&self, i: usize) -> f64 {
        let (a, b) = self.occupied_lanes(i);
        let mut acc = self.accel_behind(i, self.leader_in(i, a));
        if let Some(b) = b {
            acc = acc.min(self.accel_behind(i, self.leader_in(i, b)));
        }
        acc
    }

    /// MOBIL evaluation of moving `i` from its lane to `target`: returns the
    /// incentive (already net of the threshold) if the change is safe.
    fn mobil(&self, i: usize, target: u8, own_accel: f64) -> Option<f64> {
        let me = &self.vehicles[i];
        let lc = &self.config.lane_change;
        let new_leader = self.leader_in(i, target);
        let new_follower = self.follower_in(i, target);
        if let Some(j) = new_leader
            && self.vehicles[j].rear() - me.front() < lc.min_gap_m
        {
            return None;
        }
        if let Some(j) = new_follower
            && me.rear() - self.vehicles[j].front() < lc.min_gap_m
        {
            return None;
        }
        let relaxed = lc.relaxation_initial_factor;
        let my_new = self.accel_behind_with(i, new_leader, relaxed);
        if my_new < -lc.safe_decel_mps2 {
            return None;
        }
        let mut others = 0.0;
        if let Some(f) = new_follower {
            let follower = &self.vehicles[f];
            let with_me = follower.driver.idm_accel_with_headway_factor(
                follower.v_mps,
                self.desired_speed(f),
                Some((me.rear() - follower.front(), me.v_mps)),
                relaxed,
            );
            if with_me < -lc.safe_decel_mps2 {
                return None;
            }
            others += with_me - self.accel_behind(f, new_leader);
        }
        if let Some(o) = self.follower_in(i, me.lane) {
            let old_leader = self.leader_in(i, me.lane);
            others += self.accel_behind(o, old_leader) - self.accel_behind(o, Some(i));
        }
        let bias = if target > me.lane { lc.keep_right_bias_mps2 } else { -lc.keep_right_bias_mps2 };
        let incentive =
            my_new - own_accel + me.driver.politeness * others + bias - me.driver.lane_change_threshold_mps2;
        (incentive > 0.0).then_some(incentive)
    }

    fn decide_lane_changes(&mut self) {
        let lanes = self.config.num_lanes;
        for i in 0..self.vehicles.len() {
            let v = &self.vehicles[i];
            if v.change.is_some()
                || self.time_s - v.last_change_end_s < self.config.lane_change.min_interval_s
                || v.s_m < -self.config.lead_in_m + 20.0
                || v.front() > self.road_end() - 20.0
            {
                continue;
            }
            let own = self.accel_buffer[i];
            let lane = v.lane;
            let mut best: Option<(f64, u8)> = None;
            for target in [lane.checked_sub(1), lane.checked_add(1)].into_iter().flatten() {
                if !(1..=lanes).contains(&target) {
                    continue;
                }
                if let Some(gain) = self.mobil(i, target, own)
                    && best.is_none_or(|(g, _)| gain > g)
                {
                    best = Some((gain, target));
                }
            }
            if let Some((_, target)) = best {
                let duration_s = self.config.lane_change.duration_s.sample(&mut self.rng);
                if let Some(f) = self.follower_in(i, target) {
                    self.vehicles[f].relax_start_s = self.time_s;
                }
                self.vehicles[i].relax_start_s = self.time_s;
                let vehicle = &mut self.vehicles[i];
                vehicle.change =
                    Some(LaneChange { from_lane: vehicle.lane, to_lane: target, start_s: self.time_s, duration_s });
                vehicle.lane = target;
                self.stats.lane_changes_started += 1;
                // Later deciders must see this vehicle in its target lane.
                let at = self.lanes[usize::from(target - 1)].partition_point(|&j| self.is_behind(j, i));
                self.lanes[usize::from(target - 1)].insert(at, i);
            }
        }
    }

    fn integrate(&mut self, dt: f64) {
        for (i, v) in self.vehicles.iter_mut().enumerate() {
            let a = self.accel_buffer[i];
            let new_v = v.v_mps + a * dt;
            if new_v < 0.0 {
                // Stop within the step instead of rolling backwards.
                v.s_m += if a < 0.0 { -0.5 * v.v_mps * v.v_mps / a } else { 0.0 };
                v.v_mps = 0.0;
            } else {
                v.s_m += v.v_mps * dt + 0.5 * a * dt * dt;
                v.v_mps = new_v;
            }
            v.a_mps2 = a;
        }
        self.time_s += dt;
        let width = self.config.lane_width_m;
        let centre = |lane: u8| (f64::from(lane) - 0.5) * width;
        for v in &mut self.vehicles {
            if let Some(c) = v.change {
                let progress = ((self.time_s - c.start_s) / c.duration_s).clamp(0.0, 1.0);
                let smooth = progress * progress * progress * (10.0 - 15.0 * progress + 6.0 * progress * progress);
                v.d_m = centre(c.from_lane) + (centre(c.to_lane) - centre(c.from_lane)) * smooth;
                if progress >= 1.0 {
                    v.change = None;
                    v.last_change_end_s = self.time_s;
                    v.d_m = centre(c.to_lane);
                }
            }
        }
    }

    fn check_gaps(&mut self) {
        for lane in &self.lanes {
            for pair in lane.windows(2) {
                let gap = self.vehicles[pair[1]].rear() - self.vehicles[pair[0]].front();
                if gap < self.stats.min_gap_m {
                    self.stats.min_gap_m = gap;
                }
                if gap < 0.0 {
                    self.stats.overlaps += 1;
                }
            }
        }
    }

    fn new_vehicle(&mut self, lane: u8, s_m: f64) -> Vehicle {
        let d = &self.config.drivers;
        let rng = &mut self.rng;
        let driver = DriverParams {
            desired_speed_mps: d.desired_speed_mps.sample(rng),
            time_headway_s: d.time_headway_s.sample(rng),
            min_gap_m: d.min_gap_m.sample(rng),
            max_accel_mps2: d.max_accel_mps2.sample(rng),
            comfortable_decel_mps2: d.comfortable_decel_mps2.sample(rng),
            politeness: d.politeness.sample(rng),
            lane_change_threshold_mps2: d.lane_change_threshold_mps2.sample(rng),
        };
        let z = &self.config.sizes;
        let truck = rng.random::<f64>() < z.truck_fraction;
        let (length_m, width_m) = if truck {
            (z.truck_length_m.sample(rng), z.truck_width_m.sample(rng))
        } else {
            (z.car_length_m.sample(rng), z.car_width_m.sample(rng))
        };
        let id = self.next_id;
        self.next_id += 1;
        Vehicle {
            id,
            length_m,
            width_m,
            driver,
            s_m,
            v_mps: 0.0,
            a_mps2: 0.0,
            lane,
            d_m: self.config.lane_centre_m(lane),
            change: None,
            last_change_end_s: f64::NEG_INFINITY,
            relax_start_s: f64::NEG_INFINITY,
            track: None,
        }
    }

    fn insert_arrivals(&mut self) {
        for lane_index in 0..usize::from(self.config.num_lanes) {
            while self.next_arrival_s[lane_index] <= self.time_s {
                if self.entry_queue[lane_index] < self.config.max_entry_queue {
                    self.entry_queue[lane_index] += 1;
                } else {
                    self.stats.arrivals_dropped += 1;
                }
                let gap = self.arrival_gap.map_or(f64::INFINITY, |e| e.sample(&mut self.rng));
                self.next_arrival_s[lane_index] += gap;
            }
            if self.entry_queue[lane_index] == 0 {
                continue;
            }
            let lane = lane_index as u8 + 1;
            // The head of the queue is drawn once and waits for its gap: redrawing
            // at every attempt would favour drivers with short headways.
            let mut candidate = match self.entry_candidates[lane_index].take() {
                Some(c) => c,
                None => {
                    let entry_s = -self.config.lead_in_m;
                    let mut c = self.new_vehicle(lane, entry_s);
                    c.s_m = entry_s + 0.5 * c.length_m;
                    c
                }
            };
            let last = self.lanes[lane_index].first().map(|&j| &self.vehicles[j]);
            let driver = candidate.driver;
            let speed = match last {
                None => driver.desired_speed_mps,
                Some(l) => {
                    // Enter at the leader's speed (as if arriving in the upstream
                    // flow) once the IDM equilibrium gap for that speed is free.
                    // Entering earlier at a lower speed would throttle the inflow.
                    let speed = driver.desired_speed_mps.min(l.v_mps);
                    let gap = l.rear() - candidate.front();
                    if gap < driver.min_gap_m + speed * driver.time_headway_s {
                        self.entry_candidates[lane_index] = Some(candidate);
                        continue;
                    }
                    speed
                }
            };
            candidate.v_mps = speed;
            self.entry_queue[lane_index] -= 1;
            self.stats.vehicles_inserted += 1;
            let index = self.vehicles.len();
            self.vehicles.push(candidate);
            // Keep the lane list valid for the next lane's checks this step.
            self.lanes[lane_index].insert(0, index);
        }
    }

    fn remove_exited(&mut self) {
        let end = self.road_end();
        self.vehicles.retain(|v| v.rear() <= end);
    }

    fn record(&mut self) {
        if !self.recording_enabled {
            return;
        }
        let noise = self.config.noise;
        let length = self.config.section_length_m;
        let config = &self.config;
        let frame = self.frame;
        for v in &mut self.vehicles {
            if v.s_m < 0.0 || v.s_m > length {
                continue;
            }
            let track_index = match v.track {
                Some(t) => t,
                None => {
                    self.recording.tracks.push(VehicleTrack {
                        vehicle_id: v.id,
                        length_m: v.length_m,
                        width_m: v.width_m,
                        points: Vec::new(),
                    });
                    let t = self.recording.tracks.len() - 1;
                    v.track = Some(t);
                    t
                }
            };
            let mut jitter = |std: f64| {
                if std > 0.0 {
                    // Box-Muller would do; rand_distr's Normal is exact and fast.
                    Normal::new(0.0, std).map_or(0.0, |n| n.sample(&mut self.rng))
                } else {
                    0.0
                }
            };
            let point = TrackPoint {
                frame,
                s_m: v.s_m + jitter(noise.s_std_m),
                d_m: v.d_m + jitter(noise.d_std_m),
                lane: Some(config.lane_of(v.d_m)),
                speed_mps: (v.v_mps + jitter(noise.speed_std_mps)).max(0.0),
                accel_mps2: v.a_mps2 + jitter(noise.accel_std_mps2),
            };
            self.recording.tracks[track_index].points.push(point);
        }
        self.frame += 1;
    }

    /// Advances by one output sample (`substeps` integration steps), then
    /// records the sample if recording is on.
    pub fn step(&mut self) {
        let dt = self.config.sample_period_s / f64::from(self.config.substeps);
        for _ in 0..self.config.substeps {
            self.rebuild_lanes();
            self.check_gaps();
            self.accel_buffer.clear();
            for i in 0..self.vehicles.len() {
                let a = self.current_accel(i);
                self.accel_buffer.push(a);
            }
            self.decide_lane_changes();
            self.integrate(dt);
            self.stats.simulated_vehicle_hours += self.vehicles.len() as f64 * dt / 3600.0;
            self.stats.simulated_s += dt;
            self.remove_exited();
            self.rebuild_lanes();
            self.insert_arrivals();
        }
        self.record();
    }
}

/// Runs warm-up then the recorded duration of `config`.
pub fn simulate(config: &SimulatorConfig) -> Result<SimulationOutput, SimulatorError> {
    let mut sim = Simulator::new(config.clone())?;
    let warmup_steps = (config.warmup_s / config.sample_period_s).round() as u64;
    let steps = (config.duration_s / config.sample_period_s).round() as u64;
    for _ in 0..warmup_steps {
        sim.step();
    }
    sim.set_recording(true);
    for _ in 0..steps {
        sim.step();
    }
    Ok(sim.finish())
}

/// Runs [`simulate`] and writes the recording as an NGSIM-format file.
pub fn simulate_to_ngsim(
    config: &SimulatorConfig,
    path: impl AsRef<Path>,
    options: &WriteOptions,
) -> Result<SimulationOutput, SimulatorError> {
    let output = simulate(config)?;
    ngsim::write_ngsim(&output.recording, path, options)?;
    Ok(output)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::{DEFAULT_MIN_LANE_RUN_FRAMES, MAINLINE_LANES};

    fn short_config(seed: u64) -> SimulatorConfig {
        SimulatorConfig {
            seed,
            section_length_m: 400.0,
            warmup_s: 60.0,
            duration_s: 60.0,
            ..SimulatorConfig::default()
        }
    }

    #[test]
    fn idm_behaves() {
        let d = DriverParams {
            desired_speed_mps: 30.0,
            time_headway_s: 1.2,
            min_gap_m: 2.0,
            max_accel_mps2: 1.5,
            comfortable_decel_mps2: 2.0,
            politeness: 0.3,
            lane_change_threshold_mps2: 0.2,
        };
        assert!((d.idm_accel(0.0, 30.0, None) - 1.5).abs() < 1e-12);
        assert!(d.idm_accel(30.0, 30.0, None).abs() < 1e-12);
        // Equilibrium gap s0 + vT at equal speeds gives a = a (1 - (v/v0)^4 - 1) ≈ -a (v/v0)^4.
        let v: f64 = 15.0;
        let a = d.idm_accel(v, 30.0, Some((2.0 + v * 1.2, v)));
        assert!((a + 1.5 * (v / 30.0).powi(4)).abs() < 1e-9);
        // Closing fast on a stopped car brakes hard but within the physical limit.
        assert_eq!(d.idm_accel(20.0, 30.0, Some((5.0, 0.0))), -MAX_DECEL_MPS2);
        // Above the zone limit the IIDM term decelerates, boundedly.
        let above = d.idm_accel(30.0, 10.0, None);
        assert!(above < 0.0 && above > -2.0, "{above}");
    }

    #[test]
    fn config_validation_rejects_bad_values() {
        assert!(SimulatorConfig::default().validate().is_ok());
        let c = SimulatorConfig { num_lanes: 0, ..SimulatorConfig::default() };
        assert!(c.validate().is_err());
        let mut c = SimulatorConfig::default();
        c.drivers.time_headway_s = TruncatedNormal::new(1.0, 0.2, 1.5, 2.0);
        assert!(c.validate().is_err());
        let mut c = SimulatorConfig::default();
        c.sizes.car_width_m.max = 5.0;
        assert!(c.validate().is_err());
        let c = SimulatorConfig { sample_period_s: f64::NAN, ..SimulatorConfig::default() };
        assert!(Simulator::new(c).is_err());
        let mut c = SimulatorConfig::default();
        c.noise.d_std_m = -1.0;
        assert!(c.validate().is_err());
    }

    #[test]
    fn entry_does_not_select_short_headway_drivers() {
        // Dense demand: many entry attempts fail. The drivers on the road must
        // still follow the configured headway distribution.
        let config = SimulatorConfig { demand_veh_per_hour: 14_000.0, ..short_config(8) };
        let mut reference_rng = StdRng::seed_from_u64(99);
        let dist = config.drivers.time_headway_s;
        let expected = (0..20_000).map(|_| dist.sample(&mut reference_rng)).sum::<f64>() / 20_000.0;
        let mut sim = Simulator::new(config).expect("valid");
        let mut headways = Vec::new();
        for step in 0..1200 {
            sim.step();
            if step % 100 == 99 {
                headways.extend(sim.vehicles.iter().map(|v| v.driver.time_headway_s));
            }
        }
        let mean = headways.iter().sum::<f64>() / headways.len() as f64;
        assert!(sim.stats().arrivals_dropped > 0, "demand was meant to exceed entry capacity");
        assert!((mean - expected).abs() < 0.1, "mean T on road {mean:.3}, distribution {expected:.3}");
    }

    #[test]
    fn lane_geometry() {
        let c = SimulatorConfig::default();
        assert!((c.lane_centre_m(1) - 1.85).abs() < 1e-12);
        assert_eq!(c.lane_of(1.85), 1);
        assert_eq!(c.lane_of(3.71), 2);
        assert_eq!(c.lane_of(-1.0), 1);
        assert_eq!(c.lane_of(100.0), 5);
    }

    #[test]
    fn runs_are_deterministic_and_differ_by_seed() {
        let a = simulate(&short_config(3)).expect("runs");
        let b = simulate(&short_config(3)).expect("runs");
        assert_eq!(a, b);
        let c = simulate(&short_config(4)).expect("runs");
        assert_ne!(a.recording, c.recording);
    }

    #[test]
    fn output_is_physically_plausible() {
        let config = SimulatorConfig { noise: NoiseConfig::NONE, ..short_config(11) };
        let out = simulate(&config).expect("runs");
        let rec = &out.recording;
        rec.validate().expect("valid recording");
        assert!(rec.tracks.len() > 50, "only {} tracks", rec.tracks.len());
        assert_eq!(out.stats.overlaps, 0, "min gap {}", out.stats.min_gap_m);
        let mut lane_changes = 0;
        for t in &rec.tracks {
            for w in t.points.windows(2) {
                assert_eq!(w[1].frame, w[0].frame + 1, "tracks are contiguous");
                let ds = w[1].s_m - w[0].s_m;
                assert!(ds >= -1e-9, "vehicles never reverse");
                // Position advances by the mean of the speeds (ballistic update).
                assert!((ds - 0.05 * (w[0].speed_mps + w[1].speed_mps)).abs() < 0.05);
                // Lateral motion is continuous: at most ~ 3.7 m * 1.875 / 3 s * 0.1 s.
                assert!((w[1].d_m - w[0].d_m).abs() < 0.25, "lateral jump {}", w[1].d_m - w[0].d_m);
                assert!(w[1].accel_mps2 >= -MAX_DECEL_MPS2 && w[1].accel_mps2 <= 2.5);
            }
            for p in &t.points {
                assert!(p.s_m >= 0.0 && p.s_m <= config.section_length_m);
                let lane = p.lane.expect("lane always known");
                assert_eq!(lane, config.lane_of(p.d_m));
            }
            lane_changes += t.lane_changes(DEFAULT_MIN_LANE_RUN_FRAMES, MAINLINE_LANES).len();
        }
        assert!(lane_changes > 0, "MOBIL produced no lane change");
    }

    #[test]
    fn lane_change_profile_is_smooth_between_centres() {
        let out = simulate(&SimulatorConfig { noise: NoiseConfig::NONE, ..short_config(5) }).expect("runs");
        let c = SimulatorConfig::default();
        let changer = out
            .recording
            .tracks
            .iter()
            .find(|t| {
                t.lane_changes(1, MAINLINE_LANES).len() == 1 && {
                    let first = t.points[0].d_m;
                    let last = t.points[t.points.len() - 1].d_m;
                    (first - c.lane_centre_m(c.lane_of(first))).abs() < 1e-9
                        && (last - c.lane_centre_m(c.lane_of(last))).abs() < 1e-9
                }
            })
            .expect("a vehicle with one complete lane change");
        let moving: Vec<&TrackPoint> =
            changer.points.windows(2).filter(|w| (w[1].d_m - w[0].d_m).abs() > 1e-9).map(|w| &w[1]).collect();
        let duration = moving.len() as f64 * 0.1;
        assert!((2.9..=5.1).contains(&duration), "lateral motion lasted {duration} s");
    }

    #[test]
    fn ngsim_round_trip_of_simulated_traffic() {
        let out = simulate(&SimulatorConfig { duration_s: 20.0, ..short_config(2) }).expect("runs");
        let mut bytes = Vec::new();
        ngsim::write_ngsim_to(&out.recording, &mut bytes, &WriteOptions::default()).expect("writes");
        let (back, warnings) =
            ngsim::read_ngsim_from(bytes.as_slice(), "sim", &ngsim::ReadOptions::default()).expect("reads");
        assert!(warnings.is_empty());
        let mut original = out.recording.clone();
        original.sort();
        assert_eq!(back.tracks.len(), original.tracks.len());
        for (a, b) in original.tracks.iter().zip(&back.tracks) {
            assert_eq!(a.vehicle_id, b.vehicle_id);
            assert_eq!(a.points.len(), b.points.len());
            for (p, q) in a.points.iter().zip(&b.points) {
                assert_eq!((p.frame, p.lane), (q.frame, q.lane));
                // 3 decimals in feet: 0.0005 ft = 0.00015 m per field, two fields for s.
                assert!((p.s_m - q.s_m).abs() < 4e-4);
                assert!((p.d_m - q.d_m).abs() < 2e-4);
                assert!((p.speed_mps - q.speed_mps).abs() < 2e-4);
                assert!((p.accel_mps2 - q.accel_mps2).abs() < 2e-4);
            }
        }
    }
}
