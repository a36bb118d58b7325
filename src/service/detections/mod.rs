//! Detection scenes: the client streams what its sensors see (its own ids,
//! road-frame positions, optional speeds) and the service builds every tracked
//! vehicle's six-car neighbourhood itself, tracks it with the mixture filter and
//! answers per vehicle in the client's ids and frame. Protocol-free: the gRPC
//! and HTTP adapters translate to and from these types.
//!
//! # Frame
//! Road coordinates along the client's reference line: `s` (m) in the travel
//! direction, `d` (m) across it, **increasing to the right**, as in
//! `gantrack_core::systems::highway::lanes`. The lane geometry is given once per
//! scene ([`LaneSpec`]: lane widths from the left road edge at `d = left_edge_d_m`,
//! leftmost first; constant along `s`). Lane indices are not accepted in
//! detections: the lane of a detection is the lane of the geometry that
//! contains its `(s, d)`, confirmed by the causal debouncer.
//!
//! # Time grid
//! See [`grid`]: detections at any rate are mapped onto the model's 0.2 s grid.
//!
//! # Neighbourhoods
//! The one neighbour rule of `gantrack_core::systems::highway::neighbours` on
//! the vehicles' positions and causally confirmed lanes at each grid step; see
//! [`scene`] for how a change of neighbours re-maps a running filter.

pub mod convert;
pub mod grid;
pub mod people;
pub mod scene;
pub mod table;

use gantrack_core::model::tracking::TrackingDefaults;
use gantrack_core::systems::highway::STATE_DIM;
use gantrack_core::systems::highway::lanes::{LaneGeometry, MAX_LANES};
use gantrack_core::systems::highway::neighbours::DEFAULT_MAX_NEIGHBOUR_DISTANCE_M;
use gantrack_infer::tracking::TrackingSetup;

use super::config::{Defaults, Limits};
use super::error::ServiceError;

pub use scene::DetectionScene;

/// Default time after which an unseen vehicle leaves the scene, s.
pub const DEFAULT_LEAVE_AFTER_S: f64 = 1.0;
/// Default standard deviation of a detection's `s` and `d`, m.
pub const DEFAULT_POSITION_STD_M: f64 = 0.3;
/// Default standard deviation of a given speed, m/s.
pub const DEFAULT_SPEED_STD_MPS: f64 = 0.5;
/// Default most vehicles a scene may hold at once.
pub const DEFAULT_MAX_AGENTS: usize = 64;
/// Hard cap on [`DetectionSceneSpec::max_agents`].
pub const MAX_AGENTS_LIMIT: usize = 256;
/// A detection farther than this off the road (m) is out of frame.
pub const MAX_OFF_ROAD_M: f64 = 2.0;
/// Largest `|s|` accepted, m.
pub const MAX_ABS_S_M: f64 = 1.0e7;
/// Largest speed accepted, m/s.
pub const MAX_SPEED_MPS: f64 = 100.0;
/// Longest client id, bytes.
pub const MAX_ID_BYTES: usize = 128;

/// The road's lanes, given once per scene.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LaneSpec {
    /// Width of every lane, m, leftmost first (lane 1). One value per lane.
    pub widths_m: Vec<f64>,
    /// `d` of the left road edge, m (default 0).
    pub left_edge_d_m: f64,
}

impl LaneSpec {
    /// The checked geometry.
    pub fn geometry(&self) -> Result<LaneGeometry, ServiceError> {
        let field = "lanes.widths_m";
        if self.widths_m.is_empty() || self.widths_m.len() > MAX_LANES {
            return Err(ServiceError::invalid(
                field,
                format!("give 1..={MAX_LANES} lane widths, got {}", self.widths_m.len()),
            ));
        }
        if let Some(i) = self.widths_m.iter().position(|w| !(w.is_finite() && (1.0..=10.0).contains(w))) {
            return Err(ServiceError::invalid(
                format!("{field}[{i}]"),
                format!("{} is not a lane width in 1..=10 m", self.widths_m[i]),
            ));
        }
        if !(self.left_edge_d_m.is_finite() && self.left_edge_d_m.abs() <= 1e4) {
            return Err(ServiceError::invalid("lanes.left_edge_d_m", format!("{} is not finite", self.left_edge_d_m)));
        }
        let mut boundaries = vec![self.left_edge_d_m];
        for w in &self.widths_m {
            let last = boundaries[boundaries.len() - 1];
            boundaries.push(last + w);
        }
        LaneGeometry::new(vec![gantrack_core::systems::highway::lanes::LaneStation {
            s_m: 0.0,
            boundaries_d_m: boundaries,
        }])
        .map_err(|e| ServiceError::invalid(field, e.to_string()))
    }
}

/// Options of a detection scene as the client gives them (0 / empty = default).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DetectionSceneSpec {
    /// Model id (empty: `highway`).
    pub model: String,
    /// Lane geometry (required).
    pub lanes: LaneSpec,
    /// Vehicles to track (their own filter and answer); empty: every vehicle.
    pub of_interest: Vec<String>,
    /// A vehicle unseen for this long leaves the scene, s.
    pub leave_after_s: f64,
    /// Standard deviation of detected `s` and `d`, m.
    pub position_std_m: f64,
    /// Standard deviation of detected speeds, m/s.
    pub speed_std_mps: f64,
    /// Most vehicles in the scene at once.
    pub max_agents: usize,
    /// Particles per tracked vehicle.
    pub num_particles: usize,
    /// Mixture components per tracked vehicle.
    pub max_components: usize,
    /// Filter seed (None: drawn).
    pub seed: Option<u64>,
}

/// A detection scene's options after defaults and limits.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionPlan {
    /// Lane geometry (road scenes; None for world-frame scenes).
    pub lanes: Option<LaneGeometry>,
    /// Agents of interest (empty: all).
    pub of_interest: Vec<String>,
    /// Unseen-for timeout, s.
    pub leave_after_s: f64,
    /// Position standard deviation, m.
    pub position_std_m: f64,
    /// Speed standard deviation, m/s.
    pub speed_std_mps: f64,
    /// Vehicle cap.
    pub max_agents: usize,
    /// Particles per tracked vehicle.
    pub num_particles: usize,
    /// Components per tracked vehicle.
    pub max_components: usize,
    /// Seed.
    pub seed: u64,
    /// Neighbour range, m.
    pub max_neighbour_distance_m: f64,
    /// The filter settings of every tracked vehicle: the model card's tracking defaults
    /// (process noise per state component, roughening, the outlier gate), with this plan's
    /// particle count; a card without defaults gives the fallback (no extra process noise).
    pub tracking: TrackingSetup,
}

impl DetectionPlan {
    /// Particles the scene may hold at most (each vehicle of interest one filter).
    pub fn particle_budget(&self) -> usize {
        let filters = if self.of_interest.is_empty() { self.max_agents } else { self.of_interest.len() };
        filters.saturating_mul(self.num_particles)
    }
}

fn positive_or(field: &str, value: f64, default: f64, max: f64) -> Result<f64, ServiceError> {
    if value == 0.0 {
        return Ok(default);
    }
    if !(value.is_finite() && value > 0.0 && value <= max) {
        return Err(ServiceError::invalid(field, format!("{value} is not in (0, {max}]")));
    }
    Ok(value)
}

/// Checks a client id.
pub fn check_agent_id(field: &str, id: &str) -> Result<(), ServiceError> {
    if id.is_empty() || id.len() > MAX_ID_BYTES || id.chars().any(char::is_control) {
        return Err(ServiceError::invalid(
            field,
            format!("'{id}' is not a vehicle id (1..={MAX_ID_BYTES} bytes, no control characters)"),
        ));
    }
    Ok(())
}

impl DetectionSceneSpec {
    /// Applies defaults and limits for a road scene (the highway six-car model: lanes required).
    pub fn plan(
        &self,
        limits: &Limits,
        defaults: &Defaults,
        card: Option<&TrackingDefaults>,
        seed: impl FnOnce() -> u64,
    ) -> Result<DetectionPlan, ServiceError> {
        let lanes = self.lanes.geometry()?;
        let fallback = TrackingSetup::for_card(card, STATE_DIM, defaults.particles);
        let mut plan = self.plan_with(limits, defaults, fallback, DEFAULT_POSITION_STD_M, seed)?;
        plan.lanes = Some(lanes);
        Ok(plan)
    }

    /// Applies defaults and limits with `tracking` as the filter settings (its particle
    /// count unless the spec gives one) and `default_position_std_m` for an unset position std.
    pub fn plan_with(
        &self,
        limits: &Limits,
        defaults: &Defaults,
        tracking: TrackingSetup,
        default_position_std_m: f64,
        seed: impl FnOnce() -> u64,
    ) -> Result<DetectionPlan, ServiceError> {
        let max_agents = match self.max_agents {
            0 => DEFAULT_MAX_AGENTS,
            n if n <= MAX_AGENTS_LIMIT => n,
            n => {
                return Err(ServiceError::invalid(
                    "options.max_agents",
                    format!("{n} exceeds the limit {MAX_AGENTS_LIMIT}"),
                ));
            }
        };
        let mut of_interest = self.of_interest.clone();
        for (i, id) in of_interest.iter().enumerate() {
            check_agent_id(&format!("options.of_interest[{i}]"), id)?;
        }
        of_interest.sort();
        of_interest.dedup();
        if of_interest.len() > max_agents {
            return Err(ServiceError::invalid(
                "options.of_interest",
                format!("{} vehicles of interest exceed max_agents {max_agents}", of_interest.len()),
            ));
        }
        let mut tracking = tracking;
        let num_particles = if self.num_particles == 0 { tracking.particles } else { self.num_particles };
        tracking.particles = num_particles;
        if num_particles > limits.max_particles {
            return Err(ServiceError::invalid(
                "options.num_particles",
                format!("{num_particles} exceeds the limit {}", limits.max_particles),
            ));
        }
        let max_components = if self.max_components == 0 { defaults.components } else { self.max_components };
        if max_components > limits.max_components || max_components > num_particles {
            return Err(ServiceError::invalid(
                "options.max_components",
                format!("{max_components} is not in 1..={}", limits.max_components.min(num_particles)),
            ));
        }
        Ok(DetectionPlan {
            lanes: None,
            of_interest,
            leave_after_s: positive_or("options.leave_after_s", self.leave_after_s, DEFAULT_LEAVE_AFTER_S, 60.0)?,
            position_std_m: positive_or("options.position_std_m", self.position_std_m, default_position_std_m, 10.0)?,
            speed_std_mps: positive_or("options.speed_std_mps", self.speed_std_mps, DEFAULT_SPEED_STD_MPS, 10.0)?,
            max_agents,
            num_particles,
            max_components,
            seed: self.seed.unwrap_or_else(seed),
            max_neighbour_distance_m: DEFAULT_MAX_NEIGHBOUR_DISTANCE_M,
            tracking,
        })
    }
}

/// One detected vehicle.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Detection {
    /// The client's id.
    pub id: String,
    /// Position along the reference line, m.
    pub s_m: f64,
    /// Position across it, m (to the right).
    pub d_m: f64,
    /// Speed along the reference line, m/s, when the sensor gives it.
    pub speed_mps: Option<f64>,
}

/// Everything detected at one time.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DetectionFrame {
    /// Sensor time, s.
    pub timestamp: f64,
    /// The vehicles seen (road scenes).
    pub detections: Vec<Detection>,
    /// The people seen (world-frame scenes).
    pub people: Vec<people::PersonDetection>,
}

/// What to predict with an answer.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DetectionPrediction {
    /// Steps of 0.2 s (0: no prediction).
    pub horizon: usize,
    /// Sampled futures per vehicle (0: the server default).
    pub num_samples: usize,
    /// Return the samples themselves (not only mean and bands).
    pub include_samples: bool,
    /// Seed (None: drawn).
    pub seed: Option<u64>,
}

/// A road position with speed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RoadState {
    /// `s`, m.
    pub s_m: f64,
    /// `d`, m.
    pub d_m: f64,
    /// Speed, m/s.
    pub speed_mps: f64,
}

/// One car of a tracked vehicle's six-car neighbourhood.
#[derive(Debug, Clone, PartialEq)]
pub struct NeighbourAnswer {
    /// Slot name (`leader`, `left_alongside`, ...).
    pub slot: &'static str,
    /// The client's id of the car in the slot.
    pub id: String,
    /// Whether the filter tracks it (its history covers the model's window).
    pub present: bool,
    /// Posterior mean (present) or the latest detection (not present).
    pub state: RoadState,
}

/// Predicted positions of one car, per future step.
#[derive(Debug, Clone, PartialEq)]
pub struct CarForecast {
    /// The client's id (the tracked vehicle itself first).
    pub id: String,
    /// Mean `s` per step.
    pub mean_s_m: Vec<f64>,
    /// Mean `d` per step.
    pub mean_d_m: Vec<f64>,
    /// 5 % and 95 % quantiles of `s` per step.
    pub band_s_m: Vec<[f64; 2]>,
    /// 5 % and 95 % quantiles of `d` per step.
    pub band_d_m: Vec<[f64; 2]>,
    /// `[K, horizon, 2]` sampled `(s, d)` when asked for.
    pub samples: Vec<f64>,
}

/// The futures of one tracked vehicle's neighbourhood.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleForecast {
    /// Time of each step.
    pub times: Vec<f64>,
    /// Samples drawn.
    pub num_samples: usize,
    /// The tracked vehicle, then each present neighbour.
    pub cars: Vec<CarForecast>,
}

/// The answer for one vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleAnswer {
    /// The client's id.
    pub id: String,
    /// Its confirmed lane (1 = leftmost), None off the road.
    pub lane: Option<u8>,
    /// Whether its filter runs (false while its first 2 s of history collect).
    pub tracking: bool,
    /// Its estimate: posterior mean `d` and speed (`s` is the latest detection
    /// mapped to the grid; the model has no absolute `s`), or the detection
    /// while collecting.
    pub state: RoadState,
    /// Its neighbours by slot (empty slots left out).
    pub neighbours: Vec<NeighbourAnswer>,
    /// Times its neighbourhood changed and its filter was re-mapped.
    pub remaps: u64,
    /// Prediction, when asked and tracking.
    pub forecast: Option<VehicleForecast>,
}

/// The answer to one detection frame.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionAnswer {
    /// Grid time of the latest processed step (None before the first).
    pub grid_time: Option<f64>,
    /// Grid steps processed by this frame (0 while its grid cell is open).
    pub steps_processed: usize,
    /// Agents (vehicles or people) in the scene now.
    pub vehicles: usize,
    /// Ids that left (unseen for the timeout) while processing this frame.
    pub left: Vec<String>,
    /// Per vehicle of interest in the scene, by id (road scenes).
    pub answers: Vec<VehicleAnswer>,
    /// Per person of interest in the scene, by id (world-frame scenes).
    pub people: Vec<people::PersonAnswer>,
}
