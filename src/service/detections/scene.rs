//! One detection scene: the vehicles' grid histories, their causally confirmed
//! lanes, and one mixture filter per vehicle of interest over its six-car
//! neighbourhood.
//!
//! # Per grid step `k` (a closed cell, see [`super::grid`])
//! 1. Every vehicle keeps a causal constant-velocity Kalman track of `s` and
//!    `d` ([`TRACK_ACCEL_NOISE_S`], [`TRACK_ACCEL_NOISE_D`]; the sensor's speed
//!    updates it too when given): its **tracked history**, one sample per grid
//!    step, predicted through missing frames. A detection in the cell is moved
//!    to `t_k` with its speed (given, else the track's). Its raw lane is the
//!    lane of the geometry containing it, confirmed by its own
//!    [`LaneDebouncer`] (hold 0.4 s, past samples only). A vehicle unseen for
//!    longer than `leave_after_s` leaves.
//! 2. Each vehicle of interest with a confirmed lane and `history_len` (10)
//!    samples is a **centre**: its five neighbours are chosen by the one rule of
//!    `gantrack_core::systems::highway::neighbours` among every vehicle at `k`;
//!    a chosen neighbour is present when its own samples cover the model's
//!    window (10 steps), else its slot holds the absent placeholder.
//! 3. The centre's filter (started from the tracked window at its first step:
//!    the generator conditions on smooth histories, as in training) steps to
//!    `k` with the detections at `k` in the layout it had, as a partial
//!    Gaussian measurement: lateral offset and relative positions of the raw
//!    detections with the position std (relative ones with `√2` of it),
//!    speeds as given with the speed std, else the track's speed with its
//!    variance. Undetected cars are not measured.
//! 4. If the layout changed (another car in a slot, a slot's presence, or the
//!    centre's confirmed lane), the filter is **re-mapped, not reset**: every
//!    particle keeps its weight and its current values of the cars it already
//!    tracked (a car that moved slot takes its values along, the centre's
//!    offset is re-based on the new lane's centre line); the past of every
//!    window comes from the vehicles' own tracked histories (a centre's history
//!    holds its filter's posterior means, others their tracks), shifted
//!    rigidly per particle to end at the particle's current values; new
//!    present cars enter at their tracked history. The re-mapped particles form
//!    one mixture component; the filter's re-clustering splits it again.
//!
//! # One vehicle in several neighbourhoods
//! Every centre's filter holds its own belief about its neighbours, conditioned
//! on the same detections but on a different context (the model is a joint
//! model of one neighbourhood). They are not fused: the answer about a vehicle
//! is its own filter's (when it is of interest), and its appearance in another
//! vehicle's answer is that neighbourhood's conditional belief. Histories used
//! for re-mapping are the vehicles' own (one per vehicle), so every filter that
//! takes a car in starts from the same past of it.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;

use rand::SeedableRng;
use rand::rngs::StdRng;

use gantrack_core::systems::highway::lanes::{DEFAULT_LANE_HOLD_S, LaneDebouncer, LaneGeometry};
use gantrack_core::systems::highway::neighbours::{NeighbourCandidate, NeighbourRule, select_neighbours};
use gantrack_core::systems::highway::positions::advance_centre_s;
use gantrack_core::systems::highway::{
    MAX_VELOCITY_M_S, MIN_VELOCITY_M_S, NUM_SURROUNDING, Neighbour, STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY,
    STATE_DIM, STATE_PRESENT, STATE_REL_D, STATE_REL_S, STATE_SURROUNDING_VELOCITY, write_absent,
};
use gantrack_infer::tracking::{ClusteringOptions, GaussianMeasurement, InitialBelief, Measurement, MixtureFilter};

use super::grid::{CellDetections, Clock};
use super::{
    CarForecast, Detection, DetectionAnswer, DetectionFrame, DetectionPlan, DetectionPrediction, MAX_ABS_S_M,
    MAX_OFF_ROAD_M, MAX_SPEED_MPS, NeighbourAnswer, RoadState, VehicleAnswer, VehicleForecast, check_agent_id,
};
use crate::service::error::{ErrorKind, ServiceError};
use crate::service::models::ServedModel;

/// Default white-noise acceleration of a vehicle's constant-velocity track
/// along `s`, m²/s³ (chosen on the US-101 validation windows by
/// `tests/service_detections.rs`'s reference fit).
pub const TRACK_ACCEL_NOISE_S: f64 = 1.0;
/// The same across the road, m²/s³.
pub const TRACK_ACCEL_NOISE_D: f64 = 0.03;

/// A constant-velocity Kalman filter on one coordinate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Cv {
    pub(crate) x: [f64; 2],
    pub(crate) p: [[f64; 2]; 2],
}

impl Cv {
    pub(crate) fn new(z: f64, r: f64, v: Option<(f64, f64)>) -> Self {
        let (v, var) = v.unwrap_or((0.0, 100.0));
        Self { x: [z, v], p: [[r, 0.0], [0.0, var]] }
    }

    pub(crate) fn predict(&mut self, dt: f64, q: f64) {
        let [x, v] = self.x;
        self.x = [x + v * dt, v];
        let p = self.p;
        let p00 = p[0][0] + dt * (p[1][0] + p[0][1]) + dt * dt * p[1][1] + q * dt.powi(3) / 3.0;
        let p01 = p[0][1] + dt * p[1][1] + q * dt * dt / 2.0;
        self.p = [[p00, p01], [p01, p[1][1] + q * dt]];
    }

    /// A scalar update of component `i` (0 position, 1 velocity).
    pub(crate) fn update(&mut self, i: usize, z: f64, r: f64) {
        let s = self.p[i][i] + r;
        let k = [self.p[0][i] / s, self.p[1][i] / s];
        let y = z - self.x[i];
        self.x = [self.x[0] + k[0] * y, self.x[1] + k[1] * y];
        let p = self.p;
        self.p = [
            [p[0][0] - k[0] * p[i][0], p[0][1] - k[0] * p[i][1]],
            [p[1][0] - k[1] * p[i][0], p[1][1] - k[1] * p[i][1]],
        ];
    }
}

/// One vehicle's value at a grid step.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sample {
    /// Its constant-velocity track (causal): `s`, `d`, speed along `s`.
    s: f64,
    d: f64,
    v: f64,
    /// Variance of the track's speed.
    v_var: f64,
    /// The detection moved to the grid time (`s`, `d`), when detected at this step.
    raw: Option<(f64, f64)>,
    /// The sensor's speed, when given.
    speed: Option<f64>,
    /// Posterior means of its own filter (d, v), when it is a tracked centre.
    tracked: Option<(f64, f64)>,
}

impl Sample {
    fn d(&self) -> f64 {
        self.tracked.map_or(self.d, |t| t.0)
    }

    fn v(&self) -> f64 {
        self.tracked.map_or(self.v, |t| t.1)
    }
}

#[derive(Debug, Clone)]
struct Vehicle {
    /// Samples of consecutive grid steps ending at the scene's latest step.
    history: VecDeque<Sample>,
    debouncer: LaneDebouncer,
    lane: Option<u8>,
    last_seen: f64,
    track_s: Cv,
    track_d: Cv,
}

impl Vehicle {
    fn latest(&self) -> Option<&Sample> {
        self.history.back()
    }

    /// The sample `back` steps before the latest.
    fn back(&self, back: usize) -> Option<&Sample> {
        self.history.len().checked_sub(back + 1).and_then(|i| self.history.get(i))
    }

    fn covers(&self, steps: usize) -> bool {
        self.history.len() >= steps
    }

    fn sample(&self, raw: Option<(f64, f64)>, speed: Option<f64>) -> Sample {
        Sample {
            s: self.track_s.x[0],
            d: self.track_d.x[0],
            v: clamp_speed(self.track_s.x[1]),
            v_var: self.track_s.p[1][1],
            raw,
            speed,
            tracked: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
struct Layout {
    lane: u8,
    slots: [Option<String>; NUM_SURROUNDING],
    present: [bool; NUM_SURROUNDING],
}

struct Tracked {
    filter: Option<MixtureFilter>,
    layout: Option<Layout>,
    remaps: u64,
    health: Option<FilterHealth>,
}

/// How a tracked vehicle's filter did at its latest step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterHealth {
    /// Effective sample size summed over the mixture's components, over the particles.
    pub ess_fraction: f64,
    /// Mixture components.
    pub components: usize,
    /// The latest measurement was rejected by the outlier gate.
    pub rejected: bool,
    /// The filter re-acquired at its latest step (after a run of rejections).
    pub reacquired: bool,
    /// Measured channels the gate refused at the latest step (some cars' detections).
    pub refused_channels: usize,
    /// The 90 % posterior interval of the centre's lateral offset, as distances below and
    /// above the posterior mean, m.
    pub offset_band90: (f64, f64),
}

impl FilterHealth {
    pub(crate) fn of(report: &gantrack_infer::tracking::StepReport) -> Self {
        let comps = &report.estimate.components;
        let particles: usize = comps.iter().map(|c| c.particles).sum();
        let ess: f64 = comps.iter().map(|c| c.ess).sum();
        Self {
            ess_fraction: ess / particles.max(1) as f64,
            components: comps.len(),
            rejected: matches!(report.measurement, gantrack_infer::tracking::MeasurementOutcome::Rejected { .. }),
            reacquired: report.reacquired,
            refused_channels: report.gate.as_ref().map_or(0, |g| g.channels.len() - g.accepted.len()),
            offset_band90: (f64::NAN, f64::NAN),
        }
    }
}

/// One detection scene (blocking: call it on the worker pool).
pub struct DetectionScene {
    model: Arc<ServedModel>,
    plan: DetectionPlan,
    lanes: LaneGeometry,
    clock: Clock<Detection>,
    vehicles: BTreeMap<String, Vehicle>,
    tracked: BTreeMap<String, Tracked>,
    filters_started: u64,
    measurement_model: Arc<GaussianMeasurement>,
}

fn clamp_speed(v: f64) -> f64 {
    v.clamp(MIN_VELOCITY_M_S, MAX_VELOCITY_M_S)
}

impl DetectionScene {
    /// A new, empty scene of a highway-scene model.
    pub fn new(model: Arc<ServedModel>, plan: DetectionPlan) -> Result<Self, ServiceError> {
        if model.model.card.system.kind != gantrack_core::systems::highway::KIND || model.state_dim() != STATE_DIM {
            return Err(ServiceError::invalid(
                "options.model",
                format!("model '{}' is not a highway six-car model; detection scenes need one", model.id),
            ));
        }
        let lanes = plan
            .lanes
            .clone()
            .ok_or_else(|| ServiceError::invalid("options.lanes", "a road scene needs the lane geometry"))?;
        let stds = vec![plan.position_std_m; STATE_DIM];
        let measurement_model = GaussianMeasurement::diagonal(STATE_DIM, (0..STATE_DIM).collect(), &stds)
            .map_err(|e| ServiceError::invalid("options.position_std_m", e.to_string()))?;
        Ok(Self {
            clock: Clock::new(model.time_step),
            model,
            plan,
            lanes,
            vehicles: BTreeMap::new(),
            tracked: BTreeMap::new(),
            filters_started: 0,
            measurement_model: Arc::new(measurement_model),
        })
    }

    /// The plan.
    pub fn plan(&self) -> &DetectionPlan {
        &self.plan
    }

    /// The model.
    pub fn model(&self) -> &Arc<ServedModel> {
        &self.model
    }

    /// Vehicles in the scene.
    pub fn vehicle_count(&self) -> usize {
        self.vehicles.len()
    }

    /// How the filter of a tracked vehicle did at its latest step (None: not tracked).
    pub fn health(&self, id: &str) -> Option<FilterHealth> {
        self.tracked.get(id).filter(|t| t.filter.is_some()).and_then(|t| t.health)
    }

    /// Bytes of filter state.
    pub fn memory_bytes(&self) -> usize {
        self.tracked.values().filter_map(|t| t.filter.as_ref()).map(MixtureFilter::memory_bytes).sum()
    }

    fn h(&self) -> usize {
        self.model.history_len()
    }

    fn dt(&self) -> f64 {
        self.model.time_step
    }

    fn of_interest(&self, id: &str) -> bool {
        self.plan.of_interest.is_empty() || self.plan.of_interest.binary_search_by(|x| x.as_str().cmp(id)).is_ok()
    }

    /// Checks a frame without changing anything.
    fn validate(&self, frame: &DetectionFrame, max_gap: usize) -> Result<(), ServiceError> {
        if !frame.people.is_empty() {
            return Err(ServiceError::invalid(
                "people",
                format!(
                    "model '{}' takes road detections (field detections), not people in world metres",
                    self.model.id
                ),
            ));
        }
        self.clock.check(frame.timestamp, max_gap)?;
        let mut seen = BTreeSet::new();
        let lanes = &self.lanes;
        for (i, det) in frame.detections.iter().enumerate() {
            let field = |f: &str| format!("detections[{i}].{f}");
            check_agent_id(&field("id"), &det.id)?;
            if !seen.insert(det.id.as_str()) {
                return Err(ServiceError::invalid(field("id"), format!("'{}' appears twice in one frame", det.id)));
            }
            if !(det.s_m.is_finite() && det.s_m.abs() <= MAX_ABS_S_M) {
                return Err(ServiceError::invalid(
                    field("s_m"),
                    format!("{} is not finite or beyond ±{MAX_ABS_S_M:e} m", det.s_m),
                ));
            }
            if !det.d_m.is_finite() {
                return Err(ServiceError::invalid(field("d_m"), format!("{} is not finite", det.d_m)));
            }
            let off = lanes.distance_off_road(det.s_m, det.d_m);
            if off > MAX_OFF_ROAD_M {
                return Err(ServiceError::invalid(
                    field("d_m"),
                    format!(
                        "{} is {off:.2} m off the road given by the scene's lanes (at most {MAX_OFF_ROAD_M} m)",
                        det.d_m
                    ),
                ));
            }
            if let Some(v) = det.speed_mps
                && !(v.is_finite() && (MIN_VELOCITY_M_S..=MAX_SPEED_MPS).contains(&v))
            {
                return Err(ServiceError::invalid(
                    field("speed_mps"),
                    format!("{v} is not a speed in {MIN_VELOCITY_M_S}..={MAX_SPEED_MPS} m/s"),
                ));
            }
        }
        let new = seen.iter().filter(|id| !self.vehicles.contains_key(**id)).count();
        if self.vehicles.len() + new > self.plan.max_agents {
            return Err(ServiceError {
                kind: ErrorKind::ResourceExhausted,
                message: format!(
                    "{} vehicles are in the scene and this frame adds {new}; the scene's limit is {} (max_agents)",
                    self.vehicles.len(),
                    self.plan.max_agents
                ),
                field: "detections".into(),
            });
        }
        Ok(())
    }

    /// Takes one frame: validates it (a refused frame changes nothing), closes
    /// the grid cells it completes and answers for every vehicle of interest.
    pub fn push(
        &mut self,
        frame: &DetectionFrame,
        predict: &DetectionPrediction,
        default_samples: usize,
        max_gap: usize,
    ) -> Result<DetectionAnswer, ServiceError> {
        self.validate(frame, max_gap)?;
        let cells = self.clock.advance(frame.timestamp, frame.detections.iter().map(|d| (d.id.clone(), d.clone())));
        let steps = cells.len();
        let mut left = Vec::new();
        for (k, detections) in cells {
            self.process_step(k, detections, &mut left);
        }
        self.answer(steps, left, predict, default_samples)
    }

    /// Grid step `k` with the latest detection of each vehicle in its cell.
    fn process_step(&mut self, k: i64, detections: CellDetections<Detection>, left: &mut Vec<String>) {
        let Some(grid) = self.clock.grid() else { return };
        let (t_k, dt, keep) = (grid.time(k), self.dt(), self.h() + 1);
        // 1. Samples: each vehicle's constant-velocity track, causal.
        let p = &self.plan;
        let r = p.position_std_m.powi(2);
        let speed_r = p.speed_std_mps.powi(2);
        let mut gone = Vec::new();
        for (id, vehicle) in &mut self.vehicles {
            if t_k - vehicle.last_seen > p.leave_after_s + 1e-9 && !detections.contains_key(id) {
                gone.push(id.clone());
                continue;
            }
            vehicle.track_s.predict(dt, TRACK_ACCEL_NOISE_S);
            vehicle.track_d.predict(dt, TRACK_ACCEL_NOISE_D);
        }
        for id in &gone {
            self.vehicles.remove(id);
        }
        for (id, (t, det)) in &detections {
            let known = self.vehicles.get(id).map(|v| v.track_s.x[1]);
            let v_move = det.speed_mps.or(known).unwrap_or(0.0);
            let (s, d) = (det.s_m + v_move * (t_k - t), det.d_m);
            let vehicle = self.vehicles.entry(id.clone()).or_insert_with(|| Vehicle {
                history: VecDeque::new(),
                debouncer: LaneDebouncer::new(DEFAULT_LANE_HOLD_S),
                lane: None,
                last_seen: *t,
                track_s: Cv::new(s, r, det.speed_mps.map(|v| (v, speed_r))),
                track_d: Cv::new(d, r, Some((0.0, 1.0))),
            });
            vehicle.track_s.update(0, s, r);
            vehicle.track_d.update(0, d, r);
            if let Some(v) = det.speed_mps {
                vehicle.track_s.update(1, v, speed_r);
            }
            vehicle.lane = vehicle.debouncer.push(t_k, self.lanes.lane_at(s, d));
            vehicle.last_seen = *t;
        }
        for (id, vehicle) in &mut self.vehicles {
            let det = detections.get(id);
            let raw = det.map(|(t, det)| {
                let v_move = det.speed_mps.unwrap_or(vehicle.track_s.x[1]);
                (det.s_m + v_move * (t_k - t), det.d_m)
            });
            let sample = vehicle.sample(raw, det.and_then(|(_, d)| d.speed_mps));
            vehicle.history.push_back(sample);
            while vehicle.history.len() > keep {
                vehicle.history.pop_front();
            }
        }
        for id in gone {
            self.vehicles.remove(&id);
            self.tracked.remove(&id);
            left.push(id);
        }
        // 2.-4. Centres.
        let candidates: Vec<NeighbourCandidate<&str>> = self
            .vehicles
            .iter()
            .filter_map(|(id, v)| v.latest().map(|s| NeighbourCandidate { id: id.as_str(), s_m: s.s, lane: v.lane }))
            .collect();
        let rule = NeighbourRule { max_distance_m: self.plan.max_neighbour_distance_m, side_lanes: 1..=u8::MAX };
        let mut layouts = Vec::new();
        for c in candidates.iter().filter(|c| self.of_interest(c.id)) {
            let Some(lane) = c.lane else {
                layouts.push((c.id.to_string(), None));
                continue;
            };
            let chosen = select_neighbours(&rule, c, &candidates);
            let slots = chosen.map(|x| x.map(str::to_string));
            let present = std::array::from_fn(|j| {
                slots[j].as_ref().and_then(|id| self.vehicles.get(id)).is_some_and(|v| v.covers(self.h()))
            });
            layouts.push((c.id.to_string(), Some(Layout { lane, slots, present })));
        }
        for (id, layout) in layouts {
            self.step_centre(&id, layout);
        }
    }

    fn lane_centre(&self, lane: u8, s: f64) -> f64 {
        self.lanes.lane_centre(lane, s).unwrap_or(0.0)
    }

    /// The window `[H, S]` of a layout ending at the latest step, from the
    /// vehicles' own (tracked) histories.
    fn window(&self, centre: &Vehicle, layout: &Layout) -> Option<Vec<f32>> {
        let h = self.h();
        let now = centre.latest()?;
        let lane_d = self.lane_centre(layout.lane, now.s);
        let mut window = vec![0.0f32; h * STATE_DIM];
        for (row_index, row) in window.chunks_exact_mut(STATE_DIM).enumerate() {
            let back = h - 1 - row_index;
            let c = centre.back(back)?;
            let vc = clamp_speed(c.v());
            row[STATE_CENTRE_LATERAL_OFFSET] = (c.d() - lane_d) as f32;
            row[STATE_CENTRE_VELOCITY] = vc as f32;
            for j in 0..NUM_SURROUNDING {
                let car = layout.slots[j].as_ref().filter(|_| layout.present[j]).and_then(|id| self.vehicles.get(id));
                match car.and_then(|v| v.back(back)) {
                    Some(a) => {
                        row[STATE_REL_S[j]] = (a.s - c.s) as f32;
                        row[STATE_REL_D[j]] = (a.d() - c.d()) as f32;
                        row[STATE_SURROUNDING_VELOCITY[j]] = clamp_speed(a.v()) as f32;
                        row[STATE_PRESENT[j]] = 1.0;
                    }
                    None => write_absent(row, j, vc as f32),
                }
            }
        }
        window.iter().all(|v| v.is_finite()).then_some(window)
    }

    fn start_filter(&mut self, window: Vec<f32>) -> Option<MixtureFilter> {
        let p = &self.plan;
        let mut spread = vec![0.0f32; STATE_DIM];
        spread[STATE_CENTRE_LATERAL_OFFSET] = p.position_std_m as f32;
        spread[STATE_CENTRE_VELOCITY] = p.speed_std_mps as f32;
        for j in 0..NUM_SURROUNDING {
            spread[STATE_REL_S[j]] = (p.position_std_m * std::f64::consts::SQRT_2) as f32;
            spread[STATE_REL_D[j]] = (p.position_std_m * std::f64::consts::SQRT_2) as f32;
            spread[STATE_SURROUNDING_VELOCITY[j]] = p.speed_std_mps as f32;
        }
        let seed = p.seed.wrapping_add(self.filters_started.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        self.filters_started += 1;
        // The gate tests each car's components, then the accepted cars jointly.
        let groups: Vec<Vec<usize>> = self.model.layout.agents().iter().map(|a| a.state_indices.clone()).collect();
        let clustering = ClusteringOptions { max_components: p.max_components, ..ClusteringOptions::default() };
        let options = p.tracking.filter_options(seed, clustering, groups).ok()?;
        let proposal = self.model.proposal.clone().with_process_noise(p.tracking.process_noise()).ok()?;
        MixtureFilter::new(
            Arc::new(proposal),
            self.measurement_model.clone(),
            &InitialBelief::history(window, spread),
            options,
        )
        .ok()
    }

    /// The measurement at the latest step in `layout`.
    fn measurement(&self, centre: &Vehicle, layout: &Layout) -> Option<Measurement> {
        let c = centre.latest()?;
        let (cs, cd) = c.raw?;
        let p = &self.plan;
        let (pos_var, rel_var) = (p.position_std_m.powi(2), 2.0 * p.position_std_m.powi(2));
        // The sensor's speed, else the vehicle's track speed with its variance.
        let speed = |s: &Sample| match s.speed {
            Some(v) => (v, p.speed_std_mps.powi(2)),
            None => (s.v, s.v_var.max(0.01)),
        };
        let mut entries: Vec<(usize, f64, f64)> =
            vec![(STATE_CENTRE_LATERAL_OFFSET, cd - self.lane_centre(layout.lane, cs), pos_var)];
        let (v, var) = speed(c);
        entries.push((STATE_CENTRE_VELOCITY, v, var));
        for j in 0..NUM_SURROUNDING {
            if !layout.present[j] {
                continue;
            }
            let Some(a) = layout.slots[j].as_ref().and_then(|id| self.vehicles.get(id)).and_then(Vehicle::latest)
            else {
                continue;
            };
            let Some((s_a, d_a)) = a.raw else { continue };
            entries.push((STATE_REL_S[j], s_a - cs, rel_var));
            entries.push((STATE_REL_D[j], d_a - cd, rel_var));
            let (v, var) = speed(a);
            entries.push((STATE_SURROUNDING_VELOCITY[j], v, var));
        }
        let m = entries.len();
        let mut covariance = vec![0.0; m * m];
        for (i, e) in entries.iter().enumerate() {
            covariance[i * m + i] = e.2;
        }
        Some(
            Measurement::new(entries.iter().map(|e| e.0).collect(), entries.iter().map(|e| e.1).collect())
                .with_covariance(covariance),
        )
    }

    /// Re-maps a running filter from `old` to `new` (see the module docs).
    fn remap(&self, filter: &mut MixtureFilter, centre: &Vehicle, old: &Layout, new: &Layout) -> bool {
        let Some(base) = self.window(centre, new) else { return false };
        let (h, s) = (self.h(), STATE_DIM);
        let snapshot = filter.particles();
        let n = snapshot.log_weights.len();
        let Some(now) = centre.latest() else { return false };
        let rebase = (self.lane_centre(old.lane, now.s) - self.lane_centre(new.lane, now.s)) as f32;
        let last = &base[(h - 1) * s..h * s];
        let mut windows = Vec::with_capacity(n * h * s);
        for x in snapshot.states.chunks_exact(s) {
            // Shift per state component, applied to the whole window.
            let mut shift = vec![0.0f32; s];
            shift[STATE_CENTRE_LATERAL_OFFSET] =
                x[STATE_CENTRE_LATERAL_OFFSET] + rebase - last[STATE_CENTRE_LATERAL_OFFSET];
            shift[STATE_CENTRE_VELOCITY] = x[STATE_CENTRE_VELOCITY] - last[STATE_CENTRE_VELOCITY];
            for j in 0..NUM_SURROUNDING {
                if !new.present[j] {
                    continue;
                }
                let before = (0..NUM_SURROUNDING).find(|&i| old.present[i] && old.slots[i] == new.slots[j]);
                if let Some(i) = before {
                    shift[STATE_REL_S[j]] = x[STATE_REL_S[i]] - last[STATE_REL_S[j]];
                    shift[STATE_REL_D[j]] = x[STATE_REL_D[i]] - last[STATE_REL_D[j]];
                    shift[STATE_SURROUNDING_VELOCITY[j]] =
                        x[STATE_SURROUNDING_VELOCITY[i]] - last[STATE_SURROUNDING_VELOCITY[j]];
                }
            }
            for row in base.chunks_exact(s) {
                let start = windows.len();
                windows.extend(row.iter().zip(&shift).map(|(v, d)| v + d));
                let new_row = &mut windows[start..];
                for j in 0..NUM_SURROUNDING {
                    if !new.present[j] {
                        let vc = new_row[STATE_CENTRE_VELOCITY];
                        write_absent(new_row, j, vc);
                    }
                }
            }
        }
        for v in windows.iter_mut().skip(STATE_CENTRE_VELOCITY).step_by(s) {
            *v = clamp_speed(f64::from(*v)) as f32;
        }
        filter.reinitialise(&InitialBelief::Particles { windows, log_weights: snapshot.log_weights }).is_ok()
    }

    fn step_centre(&mut self, id: &str, layout: Option<Layout>) {
        let mut tracked =
            self.tracked.remove(id).unwrap_or(Tracked { filter: None, layout: None, remaps: 0, health: None });
        let (Some(layout), Some(centre)) = (layout, self.vehicles.get(id).cloned()) else {
            // Off every lane: not tracked until it is on one again.
            tracked.filter = None;
            tracked.layout = None;
            self.tracked.insert(id.to_string(), tracked);
            return;
        };
        if !centre.covers(self.h()) {
            tracked.filter = None;
            tracked.layout = Some(layout);
            self.tracked.insert(id.to_string(), tracked);
            return;
        }
        match (tracked.filter.take(), tracked.layout.take()) {
            (Some(mut filter), Some(old)) => {
                let measurement = self.measurement(&centre, &old);
                let report = filter.step(measurement.as_ref(), None);
                tracked.health = report.as_ref().ok().map(|r| {
                    let mut h = FilterHealth::of(r);
                    let mean = r.estimate.mean[STATE_CENTRE_LATERAL_OFFSET];
                    if let Some(&(lo, hi)) =
                        filter.credible_intervals(0.9).ok().as_ref().and_then(|ci| ci.get(STATE_CENTRE_LATERAL_OFFSET))
                    {
                        h.offset_band90 = (mean - lo, hi - mean);
                    }
                    h
                });
                let ok = report.is_ok();
                let ok = ok && (old == layout || self.remap(&mut filter, &centre, &old, &layout));
                if old != layout {
                    tracked.remaps += 1;
                }
                tracked.filter = ok.then_some(filter);
            }
            _ => {
                tracked.filter = self.window(&centre, &layout).and_then(|w| self.start_filter(w));
            }
        }
        if let Some(filter) = &tracked.filter {
            let mean = filter.estimate().mean;
            if let Some(last) = self.vehicles.get_mut(id).and_then(|v| v.history.back_mut()) {
                let lane_d = self.lanes.lane_centre(layout.lane, last.s).unwrap_or(0.0);
                last.tracked = Some((lane_d + mean[STATE_CENTRE_LATERAL_OFFSET], mean[STATE_CENTRE_VELOCITY]));
            }
        }
        tracked.layout = Some(layout);
        self.tracked.insert(id.to_string(), tracked);
    }

    fn answer(
        &self,
        steps_processed: usize,
        left: Vec<String>,
        predict: &DetectionPrediction,
        default_samples: usize,
    ) -> Result<DetectionAnswer, ServiceError> {
        let mut answers = Vec::new();
        for (id, tracked) in &self.tracked {
            let Some(vehicle) = self.vehicles.get(id) else { continue };
            let Some(now) = vehicle.latest() else { continue };
            let mut answer = VehicleAnswer {
                id: id.clone(),
                lane: vehicle.lane,
                tracking: tracked.filter.is_some(),
                state: RoadState { s_m: now.s, d_m: now.d(), speed_mps: now.v() },
                neighbours: Vec::new(),
                remaps: tracked.remaps,
                forecast: None,
            };
            let mean = tracked.filter.as_ref().map(|f| f.estimate().mean);
            if let Some(layout) = &tracked.layout {
                for slot in Neighbour::ALL {
                    let j = slot.index();
                    let Some(nid) = &layout.slots[j] else { continue };
                    let Some(other) = self.vehicles.get(nid).and_then(Vehicle::latest) else { continue };
                    let state = match (&mean, layout.present[j]) {
                        (Some(m), true) => RoadState {
                            s_m: now.s + m[STATE_REL_S[j]],
                            d_m: answer.state.d_m + m[STATE_REL_D[j]],
                            speed_mps: m[STATE_SURROUNDING_VELOCITY[j]],
                        },
                        _ => RoadState { s_m: other.s, d_m: other.d(), speed_mps: other.v() },
                    };
                    answer.neighbours.push(NeighbourAnswer {
                        slot: slot.agent_id(),
                        id: nid.clone(),
                        present: layout.present[j],
                        state,
                    });
                }
                if predict.horizon > 0
                    && let Some(filter) = &tracked.filter
                {
                    answer.forecast = Some(self.forecast(filter, layout, &answer, predict, default_samples)?);
                }
            }
            answers.push(answer);
        }
        Ok(DetectionAnswer {
            grid_time: self.clock.grid_time(),
            steps_processed,
            vehicles: self.vehicles.len(),
            left,
            answers,
            people: Vec::new(),
        })
    }

    fn forecast(
        &self,
        filter: &MixtureFilter,
        layout: &Layout,
        answer: &VehicleAnswer,
        predict: &DetectionPrediction,
        default_samples: usize,
    ) -> Result<VehicleForecast, ServiceError> {
        let k = if predict.num_samples == 0 { default_samples } else { predict.num_samples };
        let horizon = predict.horizon;
        let mut rng = StdRng::seed_from_u64(predict.seed.unwrap_or(self.plan.seed));
        let futures =
            filter.sample_futures(k, horizon, &mut rng).map_err(|e| ServiceError::internal(format!("{e}")))?;
        let dt = self.dt();
        let lane_d = self.lane_centre(layout.lane, answer.state.s_m);
        // cars[0] is the centre, then present slots: (id, slot index)
        let mut cars: Vec<(String, Option<usize>)> = vec![(answer.id.clone(), None)];
        for j in 0..NUM_SURROUNDING {
            if let (true, Some(id)) = (layout.present[j], &layout.slots[j]) {
                cars.push((id.clone(), Some(j)));
            }
        }
        // positions[car][sample][step] = (s, d)
        let mut positions = vec![vec![vec![(f64::NAN, f64::NAN); horizon]; k]; cars.len()];
        for (sample, traj) in futures.states.chunks_exact(horizon * STATE_DIM).enumerate() {
            let (mut s_c, mut v_prev) = (answer.state.s_m, answer.state.speed_mps as f32);
            for (step, st) in traj.chunks_exact(STATE_DIM).enumerate() {
                s_c = advance_centre_s(s_c, v_prev, st[STATE_CENTRE_VELOCITY], dt);
                v_prev = st[STATE_CENTRE_VELOCITY];
                let d_c = lane_d + f64::from(st[STATE_CENTRE_LATERAL_OFFSET]);
                for (car, (_, slot)) in cars.iter().enumerate() {
                    positions[car][sample][step] = match slot {
                        None => (s_c, d_c),
                        Some(j) => (s_c + f64::from(st[STATE_REL_S[*j]]), d_c + f64::from(st[STATE_REL_D[*j]])),
                    };
                }
            }
        }
        let times = crate::service::time::grid_times(answer_time(self), dt, horizon);
        let mut out = Vec::with_capacity(cars.len());
        for (car, (id, _)) in cars.into_iter().enumerate() {
            let per_car = &positions[car];
            let mut fc = CarForecast {
                id,
                mean_s_m: Vec::with_capacity(horizon),
                mean_d_m: Vec::with_capacity(horizon),
                band_s_m: Vec::with_capacity(horizon),
                band_d_m: Vec::with_capacity(horizon),
                samples: Vec::new(),
            };
            for step in 0..horizon {
                let mut ss: Vec<f64> = per_car.iter().map(|p| p[step].0).collect();
                let mut ds: Vec<f64> = per_car.iter().map(|p| p[step].1).collect();
                fc.mean_s_m.push(ss.iter().sum::<f64>() / k as f64);
                fc.mean_d_m.push(ds.iter().sum::<f64>() / k as f64);
                fc.band_s_m.push(band(&mut ss));
                fc.band_d_m.push(band(&mut ds));
            }
            if predict.include_samples {
                fc.samples = per_car.iter().flat_map(|p| p.iter().flat_map(|(s, d)| [*s, *d])).collect();
            }
            out.push(fc);
        }
        Ok(VehicleForecast { times, num_samples: k, cars: out })
    }
}

fn answer_time(scene: &DetectionScene) -> f64 {
    scene.clock.grid_time().unwrap_or(0.0)
}

/// 5 % and 95 % quantiles (nearest rank) of finite values.
pub(crate) fn band(values: &mut [f64]) -> [f64; 2] {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n == 0 {
        return [f64::NAN, f64::NAN];
    }
    let at = |p: f64| values[((p * (n - 1) as f64).round() as usize).min(n - 1)];
    [at(0.05), at(0.95)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::config::{Defaults, Limits};
    use crate::service::detections::{DetectionSceneSpec, LaneSpec};
    use gantrack_infer::inference::InferenceBackend;

    fn scene() -> DetectionScene {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/highway");
        let model = Arc::new(ServedModel::load("highway", &dir, InferenceBackend::F32).unwrap());
        let spec = DetectionSceneSpec {
            lanes: LaneSpec { widths_m: vec![3.7; 3], left_edge_d_m: 0.0 },
            of_interest: vec!["c".into()],
            num_particles: 40,
            seed: Some(3),
            ..Default::default()
        };
        let plan = spec.plan(&Limits::default(), &Defaults::default(), model.model.card.tracking.as_ref(), || 0);
        DetectionScene::new(model, plan.unwrap()).unwrap()
    }

    fn det(id: &str, s: f64, d: f64) -> Detection {
        Detection { id: id.into(), s_m: s, d_m: d, speed_mps: None }
    }

    /// A car cutting in between the centre and its leader changes the layout: the filter is
    /// re-mapped (the same filter, one step on, not restarted) and keeps its belief about
    /// the centre; the cutting-in car, tracked before in a side slot, is the new leader.
    #[test]
    fn a_cut_in_re_maps_the_filter_without_resetting_it() {
        let mut scene = scene();
        let predict = DetectionPrediction::default();
        let mut before = None;
        for k in 0..40 {
            let t = 0.2 * k as f64;
            let mut dets = vec![det("c", 20.0 * t, 5.55), det("a", 40.0 + 20.0 * t, 5.55)];
            // "b" drives in the left lane, then is in the centre's lane from 4 s on.
            let b_d = if t < 4.0 { 1.85 } else { 5.55 };
            dets.push(det("b", 20.0 + 20.0 * t, b_d));
            let frame = DetectionFrame { timestamp: t, detections: dets, people: Vec::new() };
            let out = scene.push(&frame, &predict, 10, 10).unwrap();
            let c = out.answers.iter().find(|a| a.id == "c").unwrap();
            let tracked = &scene.tracked["c"];
            if c.remaps == 0 {
                before =
                    tracked.filter.as_ref().map(|f| (f.step_index(), f.estimate().mean, f.particles().log_weights));
                continue;
            }
            let (step, mean, _) = before.clone().expect("the filter ran before the change");
            let filter = tracked.filter.as_ref().expect("still tracking after the change");
            assert_eq!(filter.step_index(), step + 1, "the same filter, one step on (not a new one)");
            let now = filter.estimate().mean;
            let offset = STATE_CENTRE_LATERAL_OFFSET;
            assert!(
                (now[offset] - mean[offset]).abs() < 0.5,
                "the centre's belief kept: {} -> {}",
                mean[offset],
                now[offset]
            );
            let leader = c.neighbours.iter().find(|n| n.slot == "leader").unwrap();
            assert_eq!(leader.id, "b", "{c:?}");
            assert!(leader.present);
            assert!((leader.state.s_m - c.state.s_m - 20.0).abs() < 2.0, "b enters at its own track: {leader:?}");
            return;
        }
        panic!("no re-map happened");
    }
}
