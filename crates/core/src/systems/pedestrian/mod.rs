//! The pedestrian scene: an ego pedestrian and its nearest neighbours in slots
//! with presence flags, in the ego's frame. A crowd of any size fits: each
//! pedestrian is the ego of its own scene, and a joint rollout of a crowd
//! ([`crowd`]) advances every pedestrian by the ego action of its scene.
//!
//! # The neighbour rule (causal)
//! At the scene's current step `c`, the candidates are the other pedestrians
//! seen at `c` and at `c - 1` (so that they have a velocity), within
//! [`PedestrianSceneSettings::neighbour_radius_m`] of the ego; the
//! [`PedestrianSceneSettings::neighbours`] nearest fill the slots, nearest first
//! (ties: lower agent index), unused slots are absent. Only the current and
//! past steps decide; a pedestrian who joins becomes a candidate one step after
//! it is first seen, one who leaves stops being one. Slot identities hold for
//! the window ending at `c` and are chosen again at every step.
//!
//! # The ego frame
//! Everything is expressed in a frame rotated so that its x axis points along
//! the ego's displacement over the window (`p_c - p_{c-H}`, `H` =
//! [`HISTORY_STEPS`]), or the world's axes when the ego moved less than
//! [`HEADING_MIN_DISPLACEMENT_M`] (standing still). The frame is fixed for the
//! window, so [`PedestrianScene::apply_action`] needs no rotation. Positions are
//! relative to the ego at each step; scenes are therefore invariant to where a
//! crowd is and which way it walks.
//!
//! # State and action layout
//! State: the ego's velocity `(vx, vy)` (m/s), then per slot `k` the block
//! `rel_x, rel_y` (neighbour minus ego, m), `vx, vy` (m/s), `present` (1 or 0)
//! at [`state_slot`]`(k)`. Velocities are backward differences
//! `(p_s - p_{s-1}) / dt` (never centred: nothing of the future leaks into a
//! state). A slot is present at window step `s` if its neighbour was seen at
//! `s` and `s - 1`; otherwise it holds the placeholder: relative position 0, the
//! ego's velocity, flag 0.
//!
//! Action: every agent's velocity over the next step, ego first (`vx, vy`), then
//! per slot (`vx, vy`) at [`action_slot`]`(k)`: the joint next action of the
//! scene, as in the paper. An absent slot's action is the ego's; a neighbour not
//! seen at the next step (it leaves) continues its velocity.

use serde::{Deserialize, Serialize};

use crate::systems::{Agent, DynamicSystem, ValueDomain};

pub mod crowd;

/// System kind of pedestrian model cards.
pub const KIND: &str = "pedestrian";

/// States per history window: the 8 observed positions give 7 velocities.
pub const HISTORY_STEPS: usize = 7;
/// Time between steps (s): 2.5 Hz.
pub const STEP_PERIOD_S: f64 = 0.4;
/// Default number of neighbour slots.
pub const DEFAULT_NEIGHBOURS: usize = 4;
/// Default neighbour radius (m).
pub const DEFAULT_NEIGHBOUR_RADIUS_M: f64 = 5.0;
/// Below this displacement over the window (m) the ego frame keeps the world's axes.
pub const HEADING_MIN_DISPLACEMENT_M: f64 = 0.2;
/// State index of the ego's velocity.
pub const STATE_EGO_VELOCITY: [usize; 2] = [0, 1];
/// State components per neighbour slot.
pub const SLOT_STATE_DIM: usize = 5;
/// Offsets inside a slot's state block.
pub const SLOT_REL: [usize; 2] = [0, 1];
/// Offsets of the slot's velocity inside its block.
pub const SLOT_VELOCITY: [usize; 2] = [2, 3];
/// Offset of the slot's presence flag inside its block.
pub const SLOT_PRESENT: usize = 4;
/// Largest speed along either axis of a pedestrian (m/s) that a state may
/// hold: the fastest human sprints reach about 12.4 m/s, so a faster velocity
/// component is a sensor or unit error, not a walker. The ETH/UCY annotations
/// never exceed 6.1 m/s (one ETH annotation jump; walkers stay below 3 m/s).
pub const MAX_SPEED_M_S: f64 = 12.5;

/// First state index of slot `k`'s block.
pub const fn state_slot(k: usize) -> usize {
    2 + SLOT_STATE_DIM * k
}

/// First action index of slot `k`'s velocity.
pub const fn action_slot(k: usize) -> usize {
    2 + 2 * k
}

/// Settings of [`PedestrianScene`] as stored in a model card (system kind [`KIND`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PedestrianSceneSettings {
    /// Time between steps (s).
    pub step_period_s: f64,
    /// Neighbour slots.
    pub neighbours: usize,
    /// Neighbours farther than this from the ego at the current step are not taken (m).
    pub neighbour_radius_m: f64,
}

impl Default for PedestrianSceneSettings {
    fn default() -> Self {
        Self {
            step_period_s: STEP_PERIOD_S,
            neighbours: DEFAULT_NEIGHBOURS,
            neighbour_radius_m: DEFAULT_NEIGHBOUR_RADIUS_M,
        }
    }
}

impl PedestrianSceneSettings {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.step_period_s > 0.0 && self.step_period_s.is_finite()) {
            return Err(format!("step period must be positive, got {}", self.step_period_s));
        }
        if !(1..=32).contains(&self.neighbours) {
            return Err(format!("neighbour slots must be between 1 and 32, got {}", self.neighbours));
        }
        if !(self.neighbour_radius_m > 0.0 && self.neighbour_radius_m.is_finite()) {
            return Err(format!("neighbour radius must be positive, got {}", self.neighbour_radius_m));
        }
        Ok(())
    }
}

/// Positions of a crowd over time steps: `agents x steps` cells, each a world
/// position (m) or nothing where the agent was not seen.
#[derive(Debug, Clone, PartialEq)]
pub struct Crowd {
    agents: usize,
    steps: usize,
    cells: Vec<Option<[f64; 2]>>,
}

impl Crowd {
    /// A crowd with nobody seen anywhere.
    pub fn new(agents: usize, steps: usize) -> Self {
        Self { agents, steps, cells: vec![None; agents * steps] }
    }

    /// Number of agents.
    pub fn agents(&self) -> usize {
        self.agents
    }

    /// Number of steps.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Where `agent` was at step `t`.
    pub fn get(&self, agent: usize, t: usize) -> Option<[f64; 2]> {
        if agent < self.agents && t < self.steps { self.cells[agent * self.steps + t] } else { None }
    }

    /// Sets where `agent` was at step `t` (ignored out of range).
    pub fn set(&mut self, agent: usize, t: usize, pos: Option<[f64; 2]>) {
        if agent < self.agents && t < self.steps {
            self.cells[agent * self.steps + t] = pos;
        }
    }

    /// Whether `agent` was seen at every step of `range`.
    pub fn seen_throughout(&self, agent: usize, range: std::ops::RangeInclusive<usize>) -> bool {
        range.into_iter().all(|t| self.get(agent, t).is_some())
    }

    /// The same crowd with `extra` more steps, nobody seen in them.
    pub fn extended(&self, extra: usize) -> Self {
        let steps = self.steps + extra;
        let mut out = Self::new(self.agents, steps);
        for a in 0..self.agents {
            out.cells[a * steps..a * steps + self.steps]
                .copy_from_slice(&self.cells[a * self.steps..(a + 1) * self.steps]);
        }
        out
    }

    /// The agents that may be neighbours at step `c`: seen at `c` and `c - 1`.
    pub fn candidates(&self, c: usize) -> Vec<usize> {
        if c == 0 {
            return Vec::new();
        }
        (0..self.agents).filter(|&a| self.get(a, c).is_some() && self.get(a, c - 1).is_some()).collect()
    }
}

/// A rotation of the world's axes: the ego frame of one window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoFrame {
    /// Cosine of the frame's heading in the world.
    pub cos: f64,
    /// Sine of the frame's heading in the world.
    pub sin: f64,
}

impl EgoFrame {
    /// The world's own axes.
    pub const WORLD: EgoFrame = EgoFrame { cos: 1.0, sin: 0.0 };

    /// The frame whose x axis points along `displacement`, or the world's axes
    /// for a displacement shorter than [`HEADING_MIN_DISPLACEMENT_M`].
    pub fn along(displacement: [f64; 2]) -> Self {
        let norm = displacement[0].hypot(displacement[1]);
        if norm < HEADING_MIN_DISPLACEMENT_M {
            Self::WORLD
        } else {
            Self { cos: displacement[0] / norm, sin: displacement[1] / norm }
        }
    }

    /// A world vector in this frame.
    pub fn to_local(&self, v: [f64; 2]) -> [f64; 2] {
        [self.cos * v[0] + self.sin * v[1], -self.sin * v[0] + self.cos * v[1]]
    }

    /// A vector of this frame in the world.
    pub fn to_world(&self, v: [f64; 2]) -> [f64; 2] {
        [self.cos * v[0] - self.sin * v[1], self.sin * v[0] + self.cos * v[1]]
    }
}

/// Who the scene of one ego window is: its frame and its neighbours by slot.
#[derive(Debug, Clone, PartialEq)]
pub struct EgoView {
    /// The ego's agent index.
    pub ego: usize,
    /// The window's current step.
    pub current: usize,
    /// The frame of the window.
    pub frame: EgoFrame,
    /// Agent index of each used slot, nearest first.
    pub neighbours: Vec<usize>,
}

/// The pedestrian scene system.
#[derive(Debug, Clone, PartialEq)]
pub struct PedestrianScene {
    settings: PedestrianSceneSettings,
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

impl Default for PedestrianScene {
    /// The scene with the default settings (valid: tested).
    fn default() -> Self {
        Self { settings: PedestrianSceneSettings::default() }
    }
}

impl PedestrianScene {
    /// The scene with these settings.
    pub fn from_settings(settings: &PedestrianSceneSettings) -> Result<Self, String> {
        settings.validate()?;
        Ok(Self { settings: settings.clone() })
    }

    /// The settings.
    pub fn settings(&self) -> &PedestrianSceneSettings {
        &self.settings
    }

    /// Neighbour slots.
    pub fn slots(&self) -> usize {
        self.settings.neighbours
    }

    fn dt(&self) -> f64 {
        self.settings.step_period_s
    }

    /// The neighbours of `ego` at step `c` among `candidates` (from
    /// [`Crowd::candidates`]`(c)`), nearest first.
    pub fn neighbours(&self, crowd: &Crowd, ego: usize, c: usize, candidates: &[usize]) -> Vec<usize> {
        let Some(p) = crowd.get(ego, c) else { return Vec::new() };
        let r2 = self.settings.neighbour_radius_m * self.settings.neighbour_radius_m;
        let mut near: Vec<(f64, usize)> = candidates
            .iter()
            .filter(|&&j| j != ego)
            .filter_map(|&j| {
                let q = crowd.get(j, c)?;
                let d = sub(q, p);
                let d2 = d[0] * d[0] + d[1] * d[1];
                (d2 <= r2).then_some((d2, j))
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        near.truncate(self.slots());
        near.into_iter().map(|(_, j)| j).collect()
    }

    /// Writes the [`HISTORY_STEPS`] x `state_dim` window of `ego` ending at
    /// step `c` into `out` and returns who its scene is, or `None` when the ego
    /// was not seen at every step `c - H ..= c` (`H` = [`HISTORY_STEPS`]).
    pub fn encode_window(
        &self,
        crowd: &Crowd,
        ego: usize,
        c: usize,
        candidates: &[usize],
        out: &mut [f32],
    ) -> Option<EgoView> {
        let h = HISTORY_STEPS;
        let s_dim = self.state_dim();
        if c < h || out.len() != h * s_dim || !crowd.seen_throughout(ego, c - h..=c) {
            return None;
        }
        let frame = EgoFrame::along(sub(crowd.get(ego, c)?, crowd.get(ego, c - h)?));
        let neighbours = self.neighbours(crowd, ego, c, candidates);
        let dt = self.dt();
        let velocity = |a: usize, s: usize| -> Option<[f64; 2]> {
            let d = sub(crowd.get(a, s)?, crowd.get(a, s.checked_sub(1)?)?);
            Some(frame.to_local([d[0] / dt, d[1] / dt]))
        };
        for (k, s) in (c + 1 - h..=c).enumerate() {
            let state = &mut out[k * s_dim..(k + 1) * s_dim];
            let ego_pos = crowd.get(ego, s)?;
            let ego_v = velocity(ego, s)?;
            state[STATE_EGO_VELOCITY[0]] = ego_v[0] as f32;
            state[STATE_EGO_VELOCITY[1]] = ego_v[1] as f32;
            for slot in 0..self.slots() {
                let block = &mut state[state_slot(slot)..state_slot(slot) + SLOT_STATE_DIM];
                let seen = neighbours.get(slot).and_then(|&j| Some((crowd.get(j, s)?, velocity(j, s)?)));
                match seen {
                    Some((q, v)) => {
                        let rel = frame.to_local(sub(q, ego_pos));
                        block.copy_from_slice(&[rel[0] as f32, rel[1] as f32, v[0] as f32, v[1] as f32, 1.0]);
                    }
                    None => block.copy_from_slice(&[0.0, 0.0, ego_v[0] as f32, ego_v[1] as f32, 0.0]),
                }
            }
        }
        Some(EgoView { ego, current: c, frame, neighbours })
    }

    /// Writes the joint next action of the scene `view` (from
    /// [`Self::encode_window`] on the same crowd) into `out`: the velocities
    /// over step `c -> c + 1`. `None` when the ego is not seen at `c + 1`.
    pub fn encode_action(&self, crowd: &Crowd, view: &EgoView, out: &mut [f32]) -> Option<()> {
        let c = view.current;
        if out.len() != self.action_dim() {
            return None;
        }
        let dt = self.dt();
        let next_velocity = |a: usize| -> Option<[f64; 2]> {
            let d = sub(crowd.get(a, c + 1)?, crowd.get(a, c)?);
            Some(view.frame.to_local([d[0] / dt, d[1] / dt]))
        };
        let ego = next_velocity(view.ego)?;
        out[0] = ego[0] as f32;
        out[1] = ego[1] as f32;
        for slot in 0..self.slots() {
            let v = match view.neighbours.get(slot) {
                Some(&j) => match next_velocity(j) {
                    Some(v) => v,
                    None => {
                        let d = sub(crowd.get(j, c)?, crowd.get(j, c - 1)?);
                        view.frame.to_local([d[0] / dt, d[1] / dt])
                    }
                },
                None => ego,
            };
            out[action_slot(slot)] = v[0] as f32;
            out[action_slot(slot) + 1] = v[1] as f32;
        }
        Some(())
    }

    /// The true continuation of the scene `view` (from [`Self::encode_window`]
    /// on the same crowd) over `steps` steps, in the scene's layout with the
    /// window's frame and slots held fixed: what a rollout of the scene
    /// predicts. Writes the states at `c + 1 ..= c + steps` (`steps x
    /// state_dim` values) into `out` and returns, per slot, whether its
    /// neighbour was seen at `c` and at every one of those steps (a slot without
    /// is written as absent from the first step its neighbour is missing).
    /// `None` when the ego is not seen at every step or `out` has the wrong length.
    pub fn encode_continuation(
        &self,
        crowd: &Crowd,
        view: &EgoView,
        steps: usize,
        out: &mut [f32],
    ) -> Option<Vec<bool>> {
        let (c, s_dim, dt) = (view.current, self.state_dim(), self.dt());
        if out.len() != steps * s_dim {
            return None;
        }
        let velocity = |a: usize, s: usize| -> Option<[f64; 2]> {
            let d = sub(crowd.get(a, s)?, crowd.get(a, s - 1)?);
            Some(view.frame.to_local([d[0] / dt, d[1] / dt]))
        };
        let mut seen: Vec<bool> = (0..self.slots()).map(|k| view.neighbours.get(k).is_some()).collect();
        for t in 0..steps {
            let s = c + 1 + t;
            let state = &mut out[t * s_dim..(t + 1) * s_dim];
            let ego_pos = crowd.get(view.ego, s)?;
            let ego_v = velocity(view.ego, s)?;
            state[STATE_EGO_VELOCITY[0]] = ego_v[0] as f32;
            state[STATE_EGO_VELOCITY[1]] = ego_v[1] as f32;
            for (slot, seen) in seen.iter_mut().enumerate() {
                let block = &mut state[state_slot(slot)..state_slot(slot) + SLOT_STATE_DIM];
                let at = view.neighbours.get(slot).and_then(|&j| Some((crowd.get(j, s)?, velocity(j, s)?)));
                match at {
                    Some((q, v)) if *seen => {
                        let rel = view.frame.to_local(sub(q, ego_pos));
                        block.copy_from_slice(&[rel[0] as f32, rel[1] as f32, v[0] as f32, v[1] as f32, 1.0]);
                    }
                    _ => {
                        *seen = false;
                        block.copy_from_slice(&[0.0, 0.0, ego_v[0] as f32, ego_v[1] as f32, 0.0]);
                    }
                }
            }
        }
        Some(seen)
    }

    /// The ego's next world position from the scene's action: `p_c + dt * v`
    /// with the action's ego velocity turned back into the world.
    pub fn ego_next_position(&self, crowd: &Crowd, view: &EgoView, action: &[f32]) -> Option<[f64; 2]> {
        let p = crowd.get(view.ego, view.current)?;
        let v = view.frame.to_world([*action.first()? as f64, *action.get(1)? as f64]);
        Some([p[0] + self.dt() * v[0], p[1] + self.dt() * v[1]])
    }
}

impl DynamicSystem for PedestrianScene {
    fn name(&self) -> &str {
        "pedestrian-scene"
    }

    fn state_dim(&self) -> usize {
        2 + SLOT_STATE_DIM * self.slots()
    }

    fn action_dim(&self) -> usize {
        2 + 2 * self.slots()
    }

    fn sample_period(&self) -> f64 {
        self.settings.step_period_s
    }

    fn action_reference(&self) -> Vec<Option<usize>> {
        let mut reference = vec![None; self.action_dim()];
        reference[0] = Some(STATE_EGO_VELOCITY[0]);
        reference[1] = Some(STATE_EGO_VELOCITY[1]);
        for k in 0..self.slots() {
            reference[action_slot(k)] = Some(state_slot(k) + SLOT_VELOCITY[0]);
            reference[action_slot(k) + 1] = Some(state_slot(k) + SLOT_VELOCITY[1]);
        }
        reference
    }

    /// Velocity components (the ego's and every slot's) lie within
    /// [`MAX_SPEED_M_S`] of zero, presence flags are 0 or 1, relative positions
    /// are any finite value.
    fn state_domains(&self) -> Vec<ValueDomain> {
        let speed = ValueDomain::Interval { min: -MAX_SPEED_M_S, max: MAX_SPEED_M_S };
        let mut domains = vec![ValueDomain::Real; self.state_dim()];
        for i in STATE_EGO_VELOCITY {
            domains[i] = speed;
        }
        for k in 0..self.slots() {
            for o in SLOT_VELOCITY {
                domains[state_slot(k) + o] = speed;
            }
            domains[state_slot(k) + SLOT_PRESENT] = ValueDomain::Flag;
        }
        domains
    }

    /// The ego (its velocity) and one agent per neighbour slot, `neighbour_1`
    /// (nearest) to `neighbour_K` (relative position, velocity, presence flag).
    fn agents(&self) -> Vec<Agent> {
        let mut agents = vec![Agent {
            id: "ego".into(),
            components: vec!["vx".into(), "vy".into()],
            state_indices: STATE_EGO_VELOCITY.to_vec(),
        }];
        for k in 0..self.slots() {
            let b = state_slot(k);
            agents.push(Agent {
                id: format!("neighbour_{}", k + 1),
                components: ["rel_x", "rel_y", "vx", "vy", "present"].map(String::from).to_vec(),
                state_indices: (b..b + SLOT_STATE_DIM).collect(),
            });
        }
        agents
    }

    fn apply_action(&self, state: &[f32], action: &[f32], next: &mut [f32]) {
        let dt = self.dt() as f32;
        let ego = [action[0], action[1]];
        next[STATE_EGO_VELOCITY[0]] = ego[0];
        next[STATE_EGO_VELOCITY[1]] = ego[1];
        for k in 0..self.slots() {
            let b = state_slot(k);
            let a = [action[action_slot(k)], action[action_slot(k) + 1]];
            if state[b + SLOT_PRESENT] > 0.5 {
                next[b] = state[b] + dt * (a[0] - ego[0]);
                next[b + 1] = state[b + 1] + dt * (a[1] - ego[1]);
                next[b + 2] = a[0];
                next[b + 3] = a[1];
                next[b + SLOT_PRESENT] = 1.0;
            } else {
                next[b..b + SLOT_STATE_DIM].copy_from_slice(&[0.0, 0.0, ego[0], ego[1], 0.0]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> PedestrianScene {
        PedestrianScene::from_settings(&PedestrianSceneSettings::default()).unwrap()
    }

    /// Three walkers: the ego along +y at 1 m/s (one 0.4 m step per step), a
    /// neighbour 1 m to its right walking with it, a far one beyond the radius.
    fn crowd(steps: usize) -> Crowd {
        let mut c = Crowd::new(3, steps);
        for t in 0..steps {
            let y = 0.4 * t as f64;
            c.set(0, t, Some([10.0, y]));
            c.set(1, t, Some([11.0, y]));
            c.set(2, t, Some([30.0, y]));
        }
        c
    }

    #[test]
    fn window_is_in_the_ego_frame_with_the_nearest_neighbours() {
        let s = scene();
        let c = crowd(10);
        let (h, sd) = (HISTORY_STEPS, s.state_dim());
        let mut w = vec![0.0f32; h * sd];
        let view = s.encode_window(&c, 0, 8, &c.candidates(8), &mut w).unwrap();
        assert_eq!(view.neighbours, vec![1]);
        let last = &w[(h - 1) * sd..];
        // Walking along world +y: in the ego frame that is +x, and world +x
        // (the neighbour's side) is local -y.
        assert!((last[0] - 1.0).abs() < 1e-6 && last[1].abs() < 1e-6, "{last:?}");
        let b = state_slot(0);
        assert!(last[b].abs() < 1e-6 && (last[b + 1] + 1.0).abs() < 1e-6, "{last:?}");
        assert_eq!(last[b + SLOT_PRESENT], 1.0);
        assert_eq!(last[state_slot(1) + SLOT_PRESENT], 0.0);
        let mut a = vec![0.0f32; s.action_dim()];
        s.encode_action(&c, &view, &mut a).unwrap();
        assert!((a[0] - 1.0).abs() < 1e-6 && (a[action_slot(0)] - 1.0).abs() < 1e-6);
        // The action applied to the last state gives the next window's last state.
        let mut next = vec![0.0f32; sd];
        s.apply_action(last, &a, &mut next);
        let mut w9 = vec![0.0f32; h * sd];
        s.encode_window(&c, 0, 9, &c.candidates(9), &mut w9).unwrap();
        for (x, y) in next.iter().zip(&w9[(h - 1) * sd..]) {
            assert!((x - y).abs() < 1e-5, "{next:?} vs {:?}", &w9[(h - 1) * sd..]);
        }
        let p = s.ego_next_position(&c, &view, &a).unwrap();
        assert!((p[0] - 10.0).abs() < 1e-6 && (p[1] - 0.4 * 9.0).abs() < 1e-6);
    }

    #[test]
    fn the_continuation_holds_the_frame_and_slots_of_the_window() {
        let s = scene();
        let mut c = crowd(12);
        // The neighbour leaves after step 9.
        for t in 10..12 {
            c.set(1, t, None);
        }
        let (h, sd) = (HISTORY_STEPS, s.state_dim());
        let mut w = vec![0.0f32; h * sd];
        let view = s.encode_window(&c, 0, 8, &c.candidates(8), &mut w).unwrap();
        let mut future = vec![0.0f32; 3 * sd];
        let seen = s.encode_continuation(&c, &view, 3, &mut future).unwrap();
        assert_eq!(seen, vec![false, false, false, false]);
        // Step 9 equals the last state of the window ending at 9 (same frame, same slots).
        let mut w9 = vec![0.0f32; h * sd];
        s.encode_window(&c, 0, 9, &c.candidates(9), &mut w9).unwrap();
        assert_eq!(&future[..sd], &w9[(h - 1) * sd..]);
        // Step 10: the neighbour is gone, its slot absent.
        assert_eq!(future[sd + state_slot(0) + SLOT_PRESENT], 0.0);
        assert!((future[2 * sd] - 1.0).abs() < 1e-6);
        let seen = s.encode_continuation(&c, &view, 1, &mut future[..sd]).unwrap();
        assert_eq!(seen, vec![true, false, false, false]);
        // The ego must be seen throughout.
        assert!(s.encode_continuation(&c, &view, 4, &mut vec![0.0; 4 * sd]).is_none());
    }

    #[test]
    fn the_neighbour_rule_uses_the_present_and_past_only() {
        let s = scene();
        let mut c = crowd(10);
        // The neighbour appears at step 8: no velocity yet, not a candidate.
        for t in 0..8 {
            c.set(1, t, None);
        }
        let mut w = vec![0.0f32; HISTORY_STEPS * s.state_dim()];
        assert!(s.encode_window(&c, 0, 8, &c.candidates(8), &mut w).unwrap().neighbours.is_empty());
        let view = s.encode_window(&c, 0, 9, &c.candidates(9), &mut w).unwrap();
        assert_eq!(view.neighbours, vec![1]);
        // Seen at steps 8 and 9 only: present at the window's last step alone.
        let sd = s.state_dim();
        let flags: Vec<f32> = (0..HISTORY_STEPS).map(|k| w[k * sd + state_slot(0) + SLOT_PRESENT]).collect();
        assert_eq!(flags, vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        // The ego needs every step of the window.
        c.set(0, 3, None);
        assert!(s.encode_window(&c, 0, 9, &c.candidates(9), &mut w).is_none());
    }

    #[test]
    fn slots_take_the_nearest_first_up_to_the_slot_count() {
        let s =
            PedestrianScene::from_settings(&PedestrianSceneSettings { neighbours: 2, ..Default::default() }).unwrap();
        let mut c = Crowd::new(5, 2);
        for (a, x) in [(0, 0.0), (1, 3.0), (2, -1.0), (3, 2.0), (4, 1.0)] {
            c.set(a, 0, Some([x, 0.0]));
            c.set(a, 1, Some([x, 0.0]));
        }
        assert_eq!(s.neighbours(&c, 0, 1, &c.candidates(1)), vec![2, 4]);
        assert_eq!(s.state_dim(), 12);
        assert_eq!(s.action_dim(), 6);
        assert!(PedestrianSceneSettings { neighbours: 0, ..Default::default() }.validate().is_err());
    }

    #[test]
    fn agents_name_the_ego_and_the_slots_and_flags_are_flags() {
        let s = scene();
        let ids: Vec<String> = s.agents().into_iter().map(|a| a.id).collect();
        assert_eq!(ids, ["ego", "neighbour_1", "neighbour_2", "neighbour_3", "neighbour_4"]);
        let domains = s.state_domains();
        assert_eq!(domains[state_slot(2) + SLOT_PRESENT], ValueDomain::Flag);
        assert_eq!(domains.iter().filter(|d| **d == ValueDomain::Flag).count(), s.slots());
        // Velocities: the ego's and each slot's, nothing else.
        let speed = ValueDomain::Interval { min: -MAX_SPEED_M_S, max: MAX_SPEED_M_S };
        let speeds: Vec<usize> = (0..s.state_dim()).filter(|&i| domains[i] == speed).collect();
        let mut expected = STATE_EGO_VELOCITY.to_vec();
        for k in 0..s.slots() {
            expected.extend(SLOT_VELOCITY.map(|o| state_slot(k) + o));
        }
        assert_eq!(speeds, expected);
        assert!(domains[STATE_EGO_VELOCITY[0]].contains(-1.3) && !domains[STATE_EGO_VELOCITY[0]].contains(1e6));
        assert_eq!(domains[state_slot(0) + SLOT_REL[0]], ValueDomain::Real);
    }

    #[test]
    fn default_settings_are_valid() {
        assert!(PedestrianSceneSettings::default().validate().is_ok());
        assert_eq!(PedestrianScene::default(), scene());
    }

    #[test]
    fn frames_round_trip_and_standing_egos_keep_the_world_axes() {
        let f = EgoFrame::along([0.0, -2.0]);
        let v = f.to_world(f.to_local([0.3, 0.7]));
        assert!((v[0] - 0.3).abs() < 1e-12 && (v[1] - 0.7).abs() < 1e-12);
        assert_eq!(EgoFrame::along([0.1, 0.0]), EgoFrame::WORLD);
    }
}
