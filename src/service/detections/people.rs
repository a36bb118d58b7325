//! World-frame detection scenes (pedestrian models): the client streams the
//! people its sensor sees (its own ids, world positions in metres, any rate)
//! and the service builds every tracked person's scene itself with the
//! pedestrian system's one layout definition
//! (`gantrack_core::systems::pedestrian::PedestrianScene::encode_window`: ego
//! and its nearest neighbours, presence flags, in the ego's frame), tracks it
//! with the mixture filter and answers per person in world metres and ids.
//!
//! # Per grid step `k` (0.4 s for the pedestrian models; see [`super::grid`])
//! 1. Every person keeps a causal constant-velocity Kalman track of `x` and `y`
//!    ([`TRACK_ACCEL_NOISE`]): predicted through missing frames, updated by its
//!    detection moved to `t_k` with the track's velocity. A person unseen for
//!    longer than `leave_after_s` leaves; a new id joins at its first detection.
//! 2. The crowd of the last `H + 1` grid steps (`H` = the model's window) holds
//!    each person's **tracked history**: its own filter's position estimate
//!    where it is a tracked ego, else its track; a person is "seen" at every
//!    step since it joined (predicted through gaps). Each person of interest
//!    with `H + 1` steps is an ego: its window, frame and neighbours come from
//!    `encode_window` on that crowd (the study's definition, causal).
//! 3. The ego's filter (started from that window) steps to `k` in the layout
//!    it had (its frame and neighbours): a partial Gaussian measurement of the
//!    ego's velocity (its track's, with the track's variance), each present
//!    neighbour's relative position (raw detections, `2 σ²`) and velocity (its
//!    track's). The ego's position estimate is a Kalman filter driven by the
//!    posterior ego velocity: `p_k = p_{k-1} + dt v_k` with `dt² Var v_k` added,
//!    then updated by the detection (`σ²`).
//! 4. The layout at `k` is then built again; if its frame or neighbours
//!    differ, the filter is **re-mapped, not reset**: every particle keeps its
//!    weight and its current values (rotated into the new frame) of the ego
//!    and of every neighbour it already had; the past of the window comes from
//!    the tracked histories (step 2), shifted per particle to end at those
//!    values; a new neighbour enters at its tracked history. The frame turns
//!    with the ego's heading, so most steps re-express the particles; only a
//!    change of neighbours counts as a re-map in the answer.
//!
//! # Forecasts
//! By default ([`DEFAULT_FORECAST_SOURCE`]) `sample_futures_with` the model's own
//! proposal (no process noise) from the filter's posterior: the model's
//! predictive distribution, as the offline study samples it, not widened by the
//! tracking noise. [`ForecastSource::Filter`] rolls the filter's proposal
//! instead. Chosen on validation files (`examples/people_tuning.rs --forecast`):
//! neither source's bands reach 85-95 % coverage there (0.71 and 0.96 per
//! axis), and the model's own has the lower best-of-20 ADE (0.37 against 0.66 m).
//!
//! # One person in several scenes
//! As for vehicles: each ego's filter holds its own, conditional belief about
//! its neighbours; they are not fused. A person's answer is its own filter's;
//! every filter that takes a person in starts from the same tracked past.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;

use rand::SeedableRng;
use rand::rngs::StdRng;

use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::pedestrian::{
    Crowd, EgoFrame, PedestrianScene, SLOT_PRESENT, SLOT_REL, SLOT_STATE_DIM, SLOT_VELOCITY, STATE_EGO_VELOCITY,
    state_slot,
};
use gantrack_infer::tracking::{
    ClusteringOptions, ComponentNoise, GaussianMeasurement, InitialBelief, Measurement, MixtureFilter, TrackingSetup,
};

use super::grid::{CellDetections, Clock};
use super::scene::{Cv, FilterHealth, band};
use super::{DetectionAnswer, DetectionFrame, DetectionPlan, DetectionPrediction, check_agent_id};
use crate::service::error::{ErrorKind, ServiceError};
use crate::service::models::ServedModel;

/// White-noise acceleration of a person's constant-velocity track, m²/s³ per axis
/// (chosen on validation files, see `docs/results/detections.md`).
pub const TRACK_ACCEL_NOISE: f64 = 0.05;
/// Default standard deviation of a detected position, m per axis.
pub const DEFAULT_PERSON_POSITION_STD_M: f64 = 0.2;
/// Largest `|x|` or `|y|` accepted, m (out of frame beyond).
pub const MAX_ABS_POSITION_M: f64 = 1.0e5;
/// Default process noise of a velocity component per step, m/s, for a pedestrian
/// card without tracking defaults (chosen on validation files).
pub const DEFAULT_VELOCITY_NOISE_MPS: f64 = 0.3;
/// Default process noise of a relative position per step, m (same choice).
pub const DEFAULT_REL_NOISE_M: f64 = 1.0;

/// How a tracked ego's position follows from its filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PositionChain {
    /// The filter measures the ego's velocity as its track's; the position is a Kalman
    /// filter predicted with the posterior velocity and updated by the detection.
    TrackVelocity,
    /// The filter measures the ego's velocity as `(z_k - p_{k-1}) / dt` with variance
    /// `(σ² + P_{k-1}) / dt²`; the position is `p_{k-1} + dt v_k` with `dt² Var v_k`.
    Displacement,
}

/// The default [`PositionChain`] (chosen on validation files).
pub const DEFAULT_POSITION_CHAIN: PositionChain = PositionChain::TrackVelocity;

/// Which dynamics roll a pedestrian forecast forward from the filter's posterior.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ForecastSource {
    /// The model's own rollouts: the generator without the filter's process noise.
    Model,
    /// The filter's proposal: the generator plus the tracking process noise per step.
    Filter,
}

/// The default [`ForecastSource`] (chosen on validation files by
/// `examples/people_tuning.rs --forecast`, see `docs/results/detections-pedestrians.md`).
pub const DEFAULT_FORECAST_SOURCE: ForecastSource = ForecastSource::Model;

/// One detected person.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PersonDetection {
    /// The client's id.
    pub id: String,
    /// World x, m.
    pub x_m: f64,
    /// World y, m.
    pub y_m: f64,
}

/// A world position and velocity.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WorldState {
    /// x, m.
    pub x_m: f64,
    /// y, m.
    pub y_m: f64,
    /// Velocity along x, m/s.
    pub vx_mps: f64,
    /// Velocity along y, m/s.
    pub vy_mps: f64,
}

/// One neighbour slot of a tracked person's scene.
#[derive(Debug, Clone, PartialEq)]
pub struct PersonNeighbour {
    /// Slot (1 = nearest).
    pub slot: usize,
    /// The client's id.
    pub id: String,
    /// Whether the model's state holds it at the latest step (seen at this step and the one before).
    pub present: bool,
    /// The ego filter's posterior mean (present) or the neighbour's track.
    pub state: WorldState,
}

/// Predicted world positions of one person, per future step.
#[derive(Debug, Clone, PartialEq)]
pub struct PathForecast {
    /// The client's id (the ego first).
    pub id: String,
    /// Mean x per step.
    pub mean_x_m: Vec<f64>,
    /// Mean y per step.
    pub mean_y_m: Vec<f64>,
    /// 5 % and 95 % quantiles of x per step.
    pub band_x_m: Vec<[f64; 2]>,
    /// 5 % and 95 % quantiles of y per step.
    pub band_y_m: Vec<[f64; 2]>,
    /// `[K, horizon, 2]` sampled `(x, y)` when asked for.
    pub samples: Vec<f64>,
}

/// The sampled joint futures of one tracked person's scene.
#[derive(Debug, Clone, PartialEq)]
pub struct PersonForecast {
    /// Time of each step.
    pub times: Vec<f64>,
    /// Samples drawn.
    pub num_samples: usize,
    /// The ego, then each present neighbour.
    pub people: Vec<PathForecast>,
}

/// The answer for one person of interest.
#[derive(Debug, Clone, PartialEq)]
pub struct PersonAnswer {
    /// The client's id.
    pub id: String,
    /// Whether its filter runs (false while its first `H + 1` steps collect).
    pub tracking: bool,
    /// Its estimate (its filter's, else its track).
    pub state: WorldState,
    /// Its neighbours by slot, nearest first.
    pub neighbours: Vec<PersonNeighbour>,
    /// Times its neighbours changed and its filter was re-mapped.
    pub remaps: u64,
    /// Prediction, when asked and tracking.
    pub forecast: Option<PersonForecast>,
}

/// The filter settings of a pedestrian model whose card has no tracking defaults:
/// additive noise on velocities and relative positions, none on presence flags,
/// the guided proposal for the measured components (chosen on validation files).
pub fn fallback_tracking(scene: &PedestrianScene, particles: usize) -> TrackingSetup {
    let mut setup = TrackingSetup::fallback(scene.state_dim(), particles);
    let mut noise = vec![ComponentNoise::Additive(DEFAULT_VELOCITY_NOISE_MPS as f32); scene.state_dim()];
    for k in 0..scene.slots() {
        let b = state_slot(k);
        for i in SLOT_REL {
            noise[b + i] = ComponentNoise::Additive(DEFAULT_REL_NOISE_M as f32);
        }
        noise[b + SLOT_PRESENT] = ComponentNoise::None;
    }
    setup.noise = noise;
    setup.guided = true;
    setup
}

/// One person's value at a grid step.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sample {
    /// Its track's position and velocity (world).
    pos: [f64; 2],
    vel: [f64; 2],
    /// Variance of the track's velocity (per axis, mean of the two).
    vel_var: f64,
    /// Its detection moved to the grid time, when detected at this step.
    raw: Option<[f64; 2]>,
    /// Its own filter's position estimate, when it is a tracked ego.
    tracked: Option<[f64; 2]>,
}

impl Sample {
    fn position(&self) -> [f64; 2] {
        self.tracked.unwrap_or(self.pos)
    }
}

#[derive(Debug, Clone)]
struct Person {
    /// Samples of consecutive grid steps ending at the scene's latest step.
    history: VecDeque<Sample>,
    last_seen: f64,
    track: [Cv; 2],
}

impl Person {
    fn latest(&self) -> Option<&Sample> {
        self.history.back()
    }

    fn back(&self, back: usize) -> Option<&Sample> {
        self.history.len().checked_sub(back + 1).and_then(|i| self.history.get(i))
    }
}

#[derive(Debug, Clone, PartialEq)]
struct Layout {
    frame: EgoFrame,
    /// Neighbour id per used slot, nearest first.
    slots: Vec<String>,
    /// Presence flag of each used slot at the window's last step.
    present: Vec<bool>,
}

struct Tracked {
    filter: Option<MixtureFilter>,
    layout: Option<Layout>,
    remaps: u64,
    health: Option<FilterHealth>,
    /// Position estimate and its variance (per axis).
    position: Option<([f64; 2], f64)>,
}

/// One world-frame detection scene (blocking: call it on the worker pool).
pub struct PeopleScene {
    model: Arc<ServedModel>,
    system: PedestrianScene,
    plan: DetectionPlan,
    clock: Clock<PersonDetection>,
    people: BTreeMap<String, Person>,
    tracked: BTreeMap<String, Tracked>,
    filters_started: u64,
    measurement_model: Arc<GaussianMeasurement>,
    chain: PositionChain,
    track_accel_noise: f64,
    forecast_source: ForecastSource,
}

fn rotate(from: &EgoFrame, to: &EgoFrame, v: [f64; 2]) -> [f64; 2] {
    to.to_local(from.to_world(v))
}

fn pair(x: &[f32], i: usize) -> [f64; 2] {
    [f64::from(x[i]), f64::from(x[i + 1])]
}

impl PeopleScene {
    /// A new, empty scene of a pedestrian model.
    pub fn new(model: Arc<ServedModel>, system: PedestrianScene, plan: DetectionPlan) -> Result<Self, ServiceError> {
        let dim = system.state_dim();
        if model.state_dim() != dim || model.history_len() < 2 {
            return Err(ServiceError::invalid(
                "options.model",
                format!("model '{}' does not match its pedestrian system ({dim} state components)", model.id),
            ));
        }
        let stds = vec![plan.position_std_m; dim];
        let measurement_model = GaussianMeasurement::diagonal(dim, (0..dim).collect(), &stds)
            .map_err(|e| ServiceError::invalid("options.position_std_m", e.to_string()))?;
        Ok(Self {
            clock: Clock::new(model.time_step),
            model,
            system,
            plan,
            people: BTreeMap::new(),
            tracked: BTreeMap::new(),
            filters_started: 0,
            measurement_model: Arc::new(measurement_model),
            chain: DEFAULT_POSITION_CHAIN,
            track_accel_noise: TRACK_ACCEL_NOISE,
            forecast_source: DEFAULT_FORECAST_SOURCE,
        })
    }

    /// The same scene with another white-noise acceleration of the persons' tracks, m²/s³.
    pub fn with_track_accel_noise(mut self, q: f64) -> Self {
        self.track_accel_noise = q;
        self
    }

    /// The same scene with another [`PositionChain`] (for studies of the default).
    pub fn with_position_chain(mut self, chain: PositionChain) -> Self {
        self.chain = chain;
        self
    }

    /// The same scene with another [`ForecastSource`] (for studies of the default).
    pub fn with_forecast_source(mut self, source: ForecastSource) -> Self {
        self.forecast_source = source;
        self
    }

    /// A person's constant-velocity track at the latest step (None: not in the scene).
    pub fn track(&self, id: &str) -> Option<WorldState> {
        let s = self.people.get(id)?.latest()?;
        Some(WorldState { x_m: s.pos[0], y_m: s.pos[1], vx_mps: s.vel[0], vy_mps: s.vel[1] })
    }

    /// The plan.
    pub fn plan(&self) -> &DetectionPlan {
        &self.plan
    }

    /// People in the scene.
    pub fn person_count(&self) -> usize {
        self.people.len()
    }

    /// How the filter of a tracked person did at its latest step (None: not tracked).
    pub fn health(&self, id: &str) -> Option<FilterHealth> {
        self.tracked.get(id).filter(|t| t.filter.is_some()).and_then(|t| t.health)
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
        if !frame.detections.is_empty() {
            return Err(ServiceError::invalid(
                "detections",
                format!("model '{}' takes people in world metres (field people), not road detections", self.model.id),
            ));
        }
        self.clock.check(frame.timestamp, max_gap)?;
        let mut seen = BTreeSet::new();
        for (i, det) in frame.people.iter().enumerate() {
            let field = |f: &str| format!("people[{i}].{f}");
            check_agent_id(&field("id"), &det.id)?;
            if !seen.insert(det.id.as_str()) {
                return Err(ServiceError::invalid(field("id"), format!("'{}' appears twice in one frame", det.id)));
            }
            for (name, v) in [("x_m", det.x_m), ("y_m", det.y_m)] {
                if !(v.is_finite() && v.abs() <= MAX_ABS_POSITION_M) {
                    return Err(ServiceError::invalid(
                        field(name),
                        format!("{v} is not finite or beyond ±{MAX_ABS_POSITION_M:e} m"),
                    ));
                }
            }
        }
        let new = seen.iter().filter(|id| !self.people.contains_key(**id)).count();
        if self.people.len() + new > self.plan.max_agents {
            return Err(ServiceError {
                kind: ErrorKind::ResourceExhausted,
                message: format!(
                    "{} people are in the scene and this frame adds {new}; the scene's limit is {} (max_agents)",
                    self.people.len(),
                    self.plan.max_agents
                ),
                field: "people".into(),
            });
        }
        Ok(())
    }

    /// Takes one frame: validates it (a refused frame changes nothing), processes the
    /// grid steps it closes and answers for every person of interest.
    pub fn push(
        &mut self,
        frame: &DetectionFrame,
        predict: &DetectionPrediction,
        default_samples: usize,
        max_gap: usize,
    ) -> Result<DetectionAnswer, ServiceError> {
        self.validate(frame, max_gap)?;
        let cells = self.clock.advance(frame.timestamp, frame.people.iter().map(|d| (d.id.clone(), d.clone())));
        let steps = cells.len();
        let mut left = Vec::new();
        for (k, detections) in cells {
            self.process_step(k, detections, &mut left);
        }
        self.answer(steps, left, predict, default_samples)
    }

    fn process_step(&mut self, k: i64, detections: CellDetections<PersonDetection>, left: &mut Vec<String>) {
        let Some(grid) = self.clock.grid() else { return };
        let (t_k, dt, keep) = (grid.time(k), self.dt(), self.h() + 2);
        let (r, q) = (self.plan.position_std_m.powi(2), self.track_accel_noise);
        let mut gone = Vec::new();
        for (id, person) in &mut self.people {
            if t_k - person.last_seen > self.plan.leave_after_s + 1e-9 && !detections.contains_key(id) {
                gone.push(id.clone());
                continue;
            }
            for axis in &mut person.track {
                axis.predict(dt, q);
            }
        }
        for id in &gone {
            self.people.remove(id);
            self.tracked.remove(id);
        }
        for (id, (t, det)) in &detections {
            let v = self.people.get(id).map_or([0.0, 0.0], |p| [p.track[0].x[1], p.track[1].x[1]]);
            let z = [det.x_m + v[0] * (t_k - t), det.y_m + v[1] * (t_k - t)];
            let person = self.people.entry(id.clone()).or_insert_with(|| Person {
                history: VecDeque::new(),
                last_seen: *t,
                track: [Cv::new(z[0], r, Some((0.0, 4.0))), Cv::new(z[1], r, Some((0.0, 4.0)))],
            });
            person.track[0].update(0, z[0], r);
            person.track[1].update(0, z[1], r);
            person.last_seen = *t;
        }
        for (id, person) in &mut self.people {
            let raw = detections.get(id).map(|(t, d)| {
                let v = [person.track[0].x[1], person.track[1].x[1]];
                [d.x_m + v[0] * (t_k - t), d.y_m + v[1] * (t_k - t)]
            });
            let tr = &person.track;
            person.history.push_back(Sample {
                pos: [tr[0].x[0], tr[1].x[0]],
                vel: [tr[0].x[1], tr[1].x[1]],
                vel_var: 0.5 * (tr[0].p[1][1] + tr[1].p[1][1]),
                raw,
                tracked: None,
            });
            while person.history.len() > keep {
                person.history.pop_front();
            }
        }
        left.extend(gone);
        // Egos: step in the old layout, then re-map to the new one.
        let egos: Vec<String> = self
            .people
            .iter()
            .filter(|(id, p)| self.of_interest(id) && p.history.len() > self.h())
            .map(|(id, _)| id.clone())
            .collect();
        for id in &egos {
            self.step_ego(id);
        }
        for (id, person) in &self.people {
            if self.of_interest(id) && person.history.len() <= self.h() {
                self.tracked.entry(id.clone()).or_insert(Tracked {
                    filter: None,
                    layout: None,
                    remaps: 0,
                    health: None,
                    position: None,
                });
            }
        }
    }

    /// The crowd of the last `H + 1` steps from the tracked histories (ids in `order`).
    fn crowd(&self) -> (Crowd, Vec<&str>) {
        let steps = self.h() + 1;
        let ids: Vec<&str> = self.people.keys().map(String::as_str).collect();
        let mut crowd = Crowd::new(ids.len(), steps);
        for (a, id) in ids.iter().enumerate() {
            let Some(person) = self.people.get(*id) else { continue };
            for t in 0..steps {
                if let Some(s) = person.back(steps - 1 - t) {
                    crowd.set(a, t, Some(s.position()));
                }
            }
        }
        (crowd, ids)
    }

    /// The ego's window and layout at the latest step (the study's definition).
    fn window(&self, ego: &str) -> Option<(Vec<f32>, Layout)> {
        let (crowd, ids) = self.crowd();
        let a = ids.iter().position(|id| *id == ego)?;
        let (h, s_dim, c) = (self.h(), self.system.state_dim(), self.h());
        let mut window = vec![0.0f32; h * s_dim];
        let view = self.system.encode_window(&crowd, a, c, &crowd.candidates(c), &mut window)?;
        let last = &window[(h - 1) * s_dim..];
        let slots: Vec<String> = view.neighbours.iter().filter_map(|&j| ids.get(j).map(|s| s.to_string())).collect();
        let present = (0..slots.len()).map(|k| last[state_slot(k) + SLOT_PRESENT] > 0.5).collect();
        window.iter().all(|v| v.is_finite()).then_some((window, Layout { frame: view.frame, slots, present }))
    }

    fn step_ego(&mut self, id: &str) {
        let mut tracked = self.tracked.remove(id).unwrap_or(Tracked {
            filter: None,
            layout: None,
            remaps: 0,
            health: None,
            position: None,
        });
        let next = self.window(id);
        match (tracked.filter.take(), tracked.layout.take(), tracked.position) {
            (Some(mut filter), Some(old), Some(position)) => {
                let measurement = self.measurement(id, &old, position);
                let report = filter.step(measurement.as_ref(), None);
                tracked.health = report.as_ref().ok().map(FilterHealth::of);
                let mut ok = report.is_ok();
                if ok {
                    tracked.position = self.advance_position(id, &filter, &old, position);
                    // The ego's own estimate enters its tracked history before the new layout.
                    if let (Some((p, _)), Some(last)) =
                        (tracked.position, self.people.get_mut(id).and_then(|v| v.history.back_mut()))
                    {
                        last.tracked = Some(p);
                    }
                }
                let next = if ok { self.window(id) } else { next };
                match next {
                    Some((base, layout)) if ok => {
                        if layout.slots != old.slots {
                            tracked.remaps += 1;
                        }
                        if layout != old {
                            ok = self.remap(&mut filter, &base, &old, &layout);
                        }
                        tracked.layout = Some(layout);
                    }
                    _ => ok = false,
                }
                tracked.filter = ok.then_some(filter);
            }
            _ => {
                if let Some((window, layout)) = next {
                    tracked.filter = self.start_filter(window);
                    let now = self.people.get(id).and_then(Person::latest);
                    tracked.position = now.map(|s| (s.raw.unwrap_or(s.pos), self.plan.position_std_m.powi(2)));
                    tracked.layout = Some(layout);
                }
            }
        }
        if tracked.filter.is_none() {
            tracked.layout = None;
            tracked.position = None;
        }
        self.tracked.insert(id.to_string(), tracked);
    }

    /// `p_k = p_{k-1} + dt v_k` (posterior ego velocity in the world), then the detection.
    fn advance_position(
        &self,
        id: &str,
        filter: &MixtureFilter,
        layout: &Layout,
        (p, var): ([f64; 2], f64),
    ) -> Option<([f64; 2], f64)> {
        let est = filter.estimate();
        let s = est.mean.len();
        let [ix, iy] = STATE_EGO_VELOCITY;
        let v = layout.frame.to_world([*est.mean.get(ix)?, *est.mean.get(iy)?]);
        let v_var = 0.5 * (est.covariance.get(ix * s + ix)? + est.covariance.get(iy * s + iy)?);
        let dt = self.dt();
        let mut pos = [p[0] + dt * v[0], p[1] + dt * v[1]];
        let detected = self.people.get(id).and_then(Person::latest).and_then(|s| s.raw);
        // The displacement chain measured the detection through the velocity already.
        let mut var = match (self.chain, detected) {
            (PositionChain::Displacement, Some(_)) => dt * dt * v_var.max(0.0),
            _ => var + dt * dt * v_var.max(0.0),
        };
        if let (PositionChain::TrackVelocity, Some(z)) = (self.chain, detected) {
            let r = self.plan.position_std_m.powi(2);
            let gain = var / (var + r);
            pos = [pos[0] + gain * (z[0] - pos[0]), pos[1] + gain * (z[1] - pos[1])];
            var *= 1.0 - gain;
        }
        (pos.iter().all(|x| x.is_finite()) && var.is_finite()).then_some((pos, var))
    }

    /// The measurement at the latest step in `layout`.
    fn measurement(&self, ego: &str, layout: &Layout, (p, p_var): ([f64; 2], f64)) -> Option<Measurement> {
        let e = self.people.get(ego)?.latest()?;
        let f = &layout.frame;
        let r = self.plan.position_std_m.powi(2);
        let rel_var = 2.0 * r;
        let mut entries: Vec<(usize, f64, f64)> = Vec::new();
        let velocity = match (self.chain, e.raw) {
            (PositionChain::Displacement, Some(z)) => {
                let dt = self.dt();
                Some(([(z[0] - p[0]) / dt, (z[1] - p[1]) / dt], (r + p_var) / (dt * dt)))
            }
            (PositionChain::Displacement, None) => None,
            (PositionChain::TrackVelocity, _) => Some((e.vel, e.vel_var.max(1e-4))),
        };
        if let Some((v, var)) = velocity {
            let v = f.to_local(v);
            entries.push((STATE_EGO_VELOCITY[0], v[0], var));
            entries.push((STATE_EGO_VELOCITY[1], v[1], var));
        }
        for (k, nid) in layout.slots.iter().enumerate() {
            if !layout.present.get(k).copied().unwrap_or(false) {
                continue;
            }
            let Some(n) = self.people.get(nid).and_then(Person::latest) else { continue };
            let b = state_slot(k);
            if let (Some(q), Some(p)) = (n.raw, e.raw) {
                let rel = f.to_local([q[0] - p[0], q[1] - p[1]]);
                entries.push((b + SLOT_REL[0], rel[0], rel_var));
                entries.push((b + SLOT_REL[1], rel[1], rel_var));
            }
            let nv = f.to_local(n.vel);
            entries.push((b + SLOT_VELOCITY[0], nv[0], n.vel_var.max(1e-4)));
            entries.push((b + SLOT_VELOCITY[1], nv[1], n.vel_var.max(1e-4)));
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

    /// Re-maps a running filter from `old` to `new` (see the module docs); `base` is the
    /// window of `new` from the tracked histories.
    fn remap(&self, filter: &mut MixtureFilter, base: &[f32], old: &Layout, new: &Layout) -> bool {
        let (h, s) = (self.h(), self.system.state_dim());
        let snapshot = filter.particles();
        let last = &base[(h - 1) * s..h * s];
        let mut windows = Vec::with_capacity(snapshot.log_weights.len() * h * s);
        let before: Vec<Option<usize>> = new
            .slots
            .iter()
            .map(|id| old.slots.iter().enumerate().find(|(i, o)| *o == id && old.present[*i]).map(|(i, _)| i))
            .collect();
        for x in snapshot.states.chunks_exact(s) {
            let mut shift = vec![0.0f32; s];
            let ego = rotate(&old.frame, &new.frame, pair(x, STATE_EGO_VELOCITY[0]));
            for (d, i) in STATE_EGO_VELOCITY.iter().enumerate() {
                shift[*i] = ego[d] as f32 - last[*i];
            }
            for (k, was) in before.iter().enumerate() {
                let (Some(i), true) = (was, new.present[k]) else { continue };
                let (bo, bn) = (state_slot(*i), state_slot(k));
                let rel = rotate(&old.frame, &new.frame, pair(x, bo + SLOT_REL[0]));
                let vel = rotate(&old.frame, &new.frame, pair(x, bo + SLOT_VELOCITY[0]));
                for d in 0..2 {
                    shift[bn + SLOT_REL[d]] = rel[d] as f32 - last[bn + SLOT_REL[d]];
                    shift[bn + SLOT_VELOCITY[d]] = vel[d] as f32 - last[bn + SLOT_VELOCITY[d]];
                }
            }
            for row in base.chunks_exact(s) {
                let start = windows.len();
                windows.extend(row.iter().zip(&shift).map(|(v, d)| v + d));
                let new_row = &mut windows[start..];
                let ego_v = [new_row[STATE_EGO_VELOCITY[0]], new_row[STATE_EGO_VELOCITY[1]]];
                for k in 0..self.system.slots() {
                    let b = state_slot(k);
                    if row[b + SLOT_PRESENT] < 0.5 {
                        // The placeholder follows the (shifted) ego velocity; so does a present
                        // row's shift only where the slot is present in the base.
                        new_row[b..b + SLOT_STATE_DIM].copy_from_slice(&[0.0, 0.0, ego_v[0], ego_v[1], 0.0]);
                    }
                }
            }
        }
        filter.reinitialise(&InitialBelief::Particles { windows, log_weights: snapshot.log_weights }).is_ok()
    }

    fn start_filter(&mut self, window: Vec<f32>) -> Option<MixtureFilter> {
        let p = &self.plan;
        let s = self.system.state_dim();
        let v_spread = (p.position_std_m * std::f64::consts::SQRT_2 / self.dt()).min(1.0) as f32;
        let mut spread = vec![v_spread; s];
        for k in 0..self.system.slots() {
            let b = state_slot(k);
            for i in SLOT_REL {
                spread[b + i] = (p.position_std_m * std::f64::consts::SQRT_2) as f32;
            }
            spread[b + SLOT_PRESENT] = 0.0;
        }
        let seed = p.seed.wrapping_add(self.filters_started.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        self.filters_started += 1;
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

    fn answer(
        &self,
        steps_processed: usize,
        left: Vec<String>,
        predict: &DetectionPrediction,
        default_samples: usize,
    ) -> Result<DetectionAnswer, ServiceError> {
        let mut answers = Vec::new();
        for (id, tracked) in &self.tracked {
            let Some(now) = self.people.get(id).and_then(Person::latest) else { continue };
            let track_state =
                |s: &Sample| WorldState { x_m: s.pos[0], y_m: s.pos[1], vx_mps: s.vel[0], vy_mps: s.vel[1] };
            let mut answer = PersonAnswer {
                id: id.clone(),
                tracking: tracked.filter.is_some(),
                state: track_state(now),
                neighbours: Vec::new(),
                remaps: tracked.remaps,
                forecast: None,
            };
            if let (Some(filter), Some(layout), Some((p, _))) = (&tracked.filter, &tracked.layout, tracked.position) {
                let mean = filter.estimate().mean;
                let f = &layout.frame;
                let v = f.to_world(pair_f64(&mean, STATE_EGO_VELOCITY[0]));
                answer.state = WorldState { x_m: p[0], y_m: p[1], vx_mps: v[0], vy_mps: v[1] };
                for (k, nid) in layout.slots.iter().enumerate() {
                    let present = layout.present.get(k).copied().unwrap_or(false);
                    let b = state_slot(k);
                    let state = if present {
                        let rel = f.to_world(pair_f64(&mean, b + SLOT_REL[0]));
                        let nv = f.to_world(pair_f64(&mean, b + SLOT_VELOCITY[0]));
                        WorldState { x_m: p[0] + rel[0], y_m: p[1] + rel[1], vx_mps: nv[0], vy_mps: nv[1] }
                    } else {
                        match self.people.get(nid).and_then(Person::latest) {
                            Some(s) => track_state(s),
                            None => continue,
                        }
                    };
                    answer.neighbours.push(PersonNeighbour { slot: k + 1, id: nid.clone(), present, state });
                }
                if predict.horizon > 0 {
                    answer.forecast = Some(self.forecast(filter, layout, &answer, predict, default_samples)?);
                }
            }
            answers.push(answer);
        }
        Ok(DetectionAnswer {
            grid_time: self.clock.grid_time(),
            steps_processed,
            vehicles: self.people.len(),
            left,
            answers: Vec::new(),
            people: answers,
        })
    }

    fn forecast(
        &self,
        filter: &MixtureFilter,
        layout: &Layout,
        answer: &PersonAnswer,
        predict: &DetectionPrediction,
        default_samples: usize,
    ) -> Result<PersonForecast, ServiceError> {
        let k = if predict.num_samples == 0 { default_samples } else { predict.num_samples };
        let horizon = predict.horizon;
        let s = self.system.state_dim();
        let mut rng = StdRng::seed_from_u64(predict.seed.unwrap_or(self.plan.seed));
        let futures = match self.forecast_source {
            ForecastSource::Model => filter.sample_futures_with(&self.model.proposal, k, horizon, &mut rng),
            ForecastSource::Filter => filter.sample_futures(k, horizon, &mut rng),
        }
        .map_err(|e| ServiceError::internal(format!("{e}")))?;
        let dt = self.dt();
        let f = &layout.frame;
        let mut who: Vec<(String, Option<usize>)> = vec![(answer.id.clone(), None)];
        for (j, id) in layout.slots.iter().enumerate() {
            if layout.present.get(j).copied().unwrap_or(false) {
                who.push((id.clone(), Some(j)));
            }
        }
        let mut positions = vec![vec![vec![[f64::NAN; 2]; horizon]; k]; who.len()];
        for (sample, traj) in futures.states.chunks_exact(horizon * s).enumerate() {
            let mut ego = [answer.state.x_m, answer.state.y_m];
            for (step, st) in traj.chunks_exact(s).enumerate() {
                let v = f.to_world(pair(st, STATE_EGO_VELOCITY[0]));
                ego = [ego[0] + dt * v[0], ego[1] + dt * v[1]];
                for (a, (_, slot)) in who.iter().enumerate() {
                    positions[a][sample][step] = match slot {
                        None => ego,
                        Some(j) => {
                            let rel = f.to_world(pair(st, state_slot(*j) + SLOT_REL[0]));
                            [ego[0] + rel[0], ego[1] + rel[1]]
                        }
                    };
                }
            }
        }
        let times = crate::service::time::grid_times(self.clock.grid_time().unwrap_or(0.0), dt, horizon);
        let mut out = Vec::with_capacity(who.len());
        for (a, (id, _)) in who.into_iter().enumerate() {
            let per = &positions[a];
            let mut fc = PathForecast {
                id,
                mean_x_m: Vec::with_capacity(horizon),
                mean_y_m: Vec::with_capacity(horizon),
                band_x_m: Vec::with_capacity(horizon),
                band_y_m: Vec::with_capacity(horizon),
                samples: Vec::new(),
            };
            for step in 0..horizon {
                let mut xs: Vec<f64> = per.iter().map(|p| p[step][0]).collect();
                let mut ys: Vec<f64> = per.iter().map(|p| p[step][1]).collect();
                fc.mean_x_m.push(xs.iter().sum::<f64>() / k as f64);
                fc.mean_y_m.push(ys.iter().sum::<f64>() / k as f64);
                fc.band_x_m.push(band(&mut xs));
                fc.band_y_m.push(band(&mut ys));
            }
            if predict.include_samples {
                fc.samples = per.iter().flat_map(|p| p.iter().flat_map(|q| [q[0], q[1]])).collect();
            }
            out.push(fc);
        }
        Ok(PersonForecast { times, num_samples: k, people: out })
    }
}

fn pair_f64(x: &[f64], i: usize) -> [f64; 2] {
    [x.get(i).copied().unwrap_or(0.0), x.get(i + 1).copied().unwrap_or(0.0)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::config::{Defaults, Limits};
    use crate::service::detections::DetectionSceneSpec;
    use gantrack_core::systems::{DetectionFrameKind, detection_frame};
    use gantrack_infer::inference::InferenceBackend;

    fn scene() -> PeopleScene {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("study-models/eth-ucy/eth");
        let model = Arc::new(ServedModel::load("eth", &dir, InferenceBackend::F32).unwrap());
        let DetectionFrameKind::World(system) = detection_frame(&model.model.card.system).unwrap() else {
            panic!("the ETH model is a pedestrian model");
        };
        let spec = DetectionSceneSpec {
            of_interest: vec!["e".into()],
            num_particles: 40,
            seed: Some(3),
            ..Default::default()
        };
        let tracking = fallback_tracking(&system, 40);
        let plan = spec.plan_with(&Limits::default(), &Defaults::default(), tracking, 0.05, || 0).unwrap();
        PeopleScene::new(model, system, plan).unwrap()
    }

    fn person(id: &str, x: f64, y: f64) -> PersonDetection {
        PersonDetection { id: id.into(), x_m: x, y_m: y }
    }

    /// A walker joining beside the ego becomes its nearest neighbour: the filter is re-mapped
    /// (the same filter, one step on), keeps its belief about the ego's velocity, and the new
    /// neighbour enters at its tracked relative position in the ego's frame.
    #[test]
    fn a_joining_neighbour_re_maps_the_filter_without_resetting_it() {
        let mut scene = scene();
        let predict = DetectionPrediction::default();
        let mut before = None;
        for k in 0..20 {
            let t = 0.4 * k as f64;
            // The ego walks along +y at 1 m/s; "n" joins at 5.2 s, 1 m to its +x side.
            let mut people = vec![person("e", 0.0, t)];
            if t > 5.0 {
                people.push(person("n", 1.0, t));
            }
            let out =
                scene.push(&DetectionFrame { timestamp: t, detections: Vec::new(), people }, &predict, 10, 10).unwrap();
            let e = out.people.iter().find(|a| a.id == "e").unwrap();
            let tracked = &scene.tracked["e"];
            if e.remaps == 0 {
                before = tracked.filter.as_ref().map(|f| (f.step_index(), f.estimate().mean));
                continue;
            }
            let (step, mean) = before.clone().expect("the filter ran before the change");
            let filter = tracked.filter.as_ref().expect("still tracking after the change");
            assert_eq!(filter.step_index(), step + 1, "the same filter, one step on");
            let now = filter.estimate().mean;
            // Walking along world +y: the ego frame's x axis; speed about 1 m/s kept.
            assert!((now[0] - mean[0]).abs() < 0.3 && (now[0] - 1.0).abs() < 0.3, "{} -> {}", mean[0], now[0]);
            let n = &e.neighbours[0];
            assert_eq!((n.slot, n.id.as_str(), n.present), (1, "n", true), "{e:?}");
            // World +x is the ego frame's -y: the state holds rel_y about -1.
            let b = state_slot(0);
            assert!((now[b + SLOT_REL[1]] + 1.0).abs() < 0.3 && now[b + SLOT_REL[0]].abs() < 0.3, "{now:?}");
            assert!((n.state.x_m - e.state.x_m - 1.0).abs() < 0.3, "{n:?} vs {:?}", e.state);
            return;
        }
        panic!("no re-map happened");
    }

    /// The two forecast sources roll the same posterior forward: the filter's proposal adds the
    /// tracking process noise each step, so its 5-95 % bands are wider than the model's own at
    /// the end of the horizon (same scene, same stream, same seed).
    #[test]
    fn filter_sourced_forecasts_are_wider_than_the_models_own() {
        let predict = DetectionPrediction { horizon: 6, num_samples: 40, include_samples: false, seed: Some(9) };
        let width = |source: ForecastSource| {
            let mut scene = scene().with_forecast_source(source);
            let mut last = None;
            for k in 0..12 {
                let t = 0.4 * k as f64;
                let frame = DetectionFrame { timestamp: t, detections: Vec::new(), people: vec![person("e", 0.0, t)] };
                let out = scene.push(&frame, &predict, 10, 10).unwrap();
                last = out.people.into_iter().find(|a| a.id == "e").and_then(|a| a.forecast);
            }
            let fc = last.expect("a forecast at the last step");
            let ego = &fc.people[0];
            let b = ego.band_x_m[5];
            let c = ego.band_y_m[5];
            (b[1] - b[0]).max(c[1] - c[0])
        };
        let (model, filter) = (width(ForecastSource::Model), width(ForecastSource::Filter));
        assert!(filter > model, "filter band {filter} m, model band {model} m");
    }
}
