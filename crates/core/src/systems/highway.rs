//! The six-car highway scene (paper Section V, Fig. 3): the state and action
//! layout, the neighbour slots, and the [`DynamicSystem`] that integrates an
//! action into the next state.
//!
//! This is what a model of the scene and the service need to know about it;
//! cutting cases out of recordings (who the neighbours of a recorded car are,
//! labels, windows, splits) is the highway crate's business (`gantrack_highway::scenes`).
//!
//! # State and action layout
//! See the `STATE_*` and `ACTION_*` constants. Relative positions are
//! `s_j - s_c`, `d_j - d_c` (metres, `d` increasing to the right). The centre's
//! lateral offset is `d_c` minus the centre line of its lane at the current
//! time. Absent neighbours have flag 0, relative position ([`ABSENT_REL_S_M`],
//! [`ABSENT_REL_D_M`]) and the centre's velocity.

use serde::{Deserialize, Serialize};

use super::{Agent, DynamicSystem, ValueDomain};

/// System kind of the six-car scene in model cards.
pub const KIND: &str = "highway";

/// Number of surrounding cars in a scene.
pub const NUM_SURROUNDING: usize = 5;
/// History states per case (the last one is the current time `t`).
pub const HISTORY_STEPS: usize = 10;
/// Future states per case (the states to predict).
pub const FUTURE_STEPS: usize = 25;
/// States per case: 7 s at 5 Hz.
pub const CASE_STEPS: usize = HISTORY_STEPS + FUTURE_STEPS;
/// Case step of the current time `t`, where identities are fixed.
pub const CURRENT_STEP: usize = HISTORY_STEPS - 1;
/// Time between case steps (s): 5 Hz.
pub const STEP_PERIOD_S: f64 = 0.2;

/// State index of `s_j - s_c` (m) for each [`Neighbour`] slot.
pub const STATE_REL_S: [usize; NUM_SURROUNDING] = [0, 1, 2, 3, 4];
/// State index of `d_j - d_c` (m) for each [`Neighbour`] slot.
pub const STATE_REL_D: [usize; NUM_SURROUNDING] = [5, 6, 7, 8, 9];
/// State index of the centre car's longitudinal velocity (m/s).
pub const STATE_CENTRE_VELOCITY: usize = 10;
/// State index of each surrounding car's longitudinal velocity (m/s).
pub const STATE_SURROUNDING_VELOCITY: [usize; NUM_SURROUNDING] = [11, 12, 13, 14, 15];
/// State index of the centre car's lateral offset from the centre line of its
/// start lane (m, positive to the right).
pub const STATE_CENTRE_LATERAL_OFFSET: usize = 16;
/// State index of each surrounding car's presence flag (1 present, 0 absent).
pub const STATE_PRESENT: [usize; NUM_SURROUNDING] = [17, 18, 19, 20, 21];
/// Number of state components.
pub const STATE_DIM: usize = 22;

/// Action index of the centre car's lateral offset at the next step (m).
pub const ACTION_CENTRE_LATERAL_OFFSET: usize = 0;
/// Action index of the centre car's longitudinal velocity at the next step (m/s).
pub const ACTION_CENTRE_VELOCITY: usize = 1;
/// Action index of each surrounding car's longitudinal velocity at the next step (m/s).
pub const ACTION_SURROUNDING_VELOCITY: [usize; NUM_SURROUNDING] = [2, 3, 4, 5, 6];
/// Number of action components.
pub const ACTION_DIM: usize = 7;

/// Placeholder `s_j - s_c` of an absent neighbour (m): farther ahead than any
/// neighbour can be selected with the default range, so it reads as "no car".
pub const ABSENT_REL_S_M: f32 = 150.0;
/// Nominal lane width used for the lateral placeholders (m, 12 ft).
pub const NOMINAL_LANE_WIDTH_M: f32 = 3.66;
/// Placeholder `d_j - d_c` of an absent neighbour per slot (m): the nominal
/// centre of the lane the slot refers to.
pub const ABSENT_REL_D_M: [f32; NUM_SURROUNDING] =
    [0.0, -NOMINAL_LANE_WIDTH_M, -NOMINAL_LANE_WIDTH_M, NOMINAL_LANE_WIDTH_M, NOMINAL_LANE_WIDTH_M];

/// The five surrounding-car slots, in state/action order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Neighbour {
    /// Car ahead of the centre car in its lane.
    Leader = 0,
    /// Nearest car in the left adjacent lane (green).
    LeftAlongside = 1,
    /// Car ahead of the left alongside car (yellow).
    LeftAhead = 2,
    /// Nearest car in the right adjacent lane (green).
    RightAlongside = 3,
    /// Car ahead of the right alongside car (yellow).
    RightAhead = 4,
}

impl Neighbour {
    /// All slots in state order.
    pub const ALL: [Neighbour; NUM_SURROUNDING] = [
        Neighbour::Leader,
        Neighbour::LeftAlongside,
        Neighbour::LeftAhead,
        Neighbour::RightAlongside,
        Neighbour::RightAhead,
    ];

    /// Slot index (0..5) in the state and action layouts.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The slot's agent id in requests and responses.
    pub fn agent_id(self) -> &'static str {
        match self {
            Neighbour::Leader => "leader",
            Neighbour::LeftAlongside => "left_alongside",
            Neighbour::LeftAhead => "left_ahead",
            Neighbour::RightAlongside => "right_alongside",
            Neighbour::RightAhead => "right_ahead",
        }
    }
}

/// The action that leads to `next_state`: its centre lateral offset, centre
/// velocity and surrounding velocities.
pub fn action_from_next_state(next_state: &[f32]) -> [f32; ACTION_DIM] {
    let mut action = [0.0; ACTION_DIM];
    action[ACTION_CENTRE_LATERAL_OFFSET] = next_state[STATE_CENTRE_LATERAL_OFFSET];
    action[ACTION_CENTRE_VELOCITY] = next_state[STATE_CENTRE_VELOCITY];
    for i in 0..NUM_SURROUNDING {
        action[ACTION_SURROUNDING_VELOCITY[i]] = next_state[STATE_SURROUNDING_VELOCITY[i]];
    }
    action
}

/// Writes the placeholder of an absent slot.
pub fn write_absent(state: &mut [f32], slot: usize, centre_velocity: f32) {
    state[STATE_REL_S[slot]] = ABSENT_REL_S_M;
    state[STATE_REL_D[slot]] = ABSENT_REL_D_M[slot];
    state[STATE_SURROUNDING_VELOCITY[slot]] = centre_velocity;
    state[STATE_PRESENT[slot]] = 0.0;
}

/// The six-car scene as a [`DynamicSystem`]: `update(state_t, action_t) = state_{t+1}`.
///
/// Velocities and the centre's lateral offset come from the action; each present
/// car's relative longitudinal position integrates `v_i - v_c` with the
/// trapezoidal rule; relative lateral positions shift by minus the centre's
/// lateral change (surrounding cars keep their lanes). Absent slots (flag ≤ 0.5)
/// keep their placeholders, flag 0, and the centre's new velocity; the action's
/// value for them is ignored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HighwayScene {
    step_period_s: f64,
}

impl Default for HighwayScene {
    fn default() -> Self {
        Self { step_period_s: STEP_PERIOD_S }
    }
}

impl HighwayScene {
    /// The scene system at the 5 Hz case rate.
    pub fn new() -> Self {
        Self::default()
    }

    /// The scene system of validated settings.
    pub fn from_settings(settings: &HighwaySceneSettings) -> Result<Self, String> {
        settings.validate()?;
        Ok(Self { step_period_s: settings.step_period_s })
    }

    /// The settings that rebuild this system (stored in model cards).
    pub fn settings(&self) -> HighwaySceneSettings {
        HighwaySceneSettings { step_period_s: self.step_period_s }
    }
}

/// Settings of [`HighwayScene`] as stored in a model card (system kind [`KIND`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HighwaySceneSettings {
    /// Time between consecutive scene states (s); must be [`STEP_PERIOD_S`],
    /// the rate cases are extracted at.
    pub step_period_s: f64,
}

impl Default for HighwaySceneSettings {
    fn default() -> Self {
        Self { step_period_s: STEP_PERIOD_S }
    }
}

impl HighwaySceneSettings {
    /// Checks the settings: the step period is fixed by the case layout, so
    /// only [`STEP_PERIOD_S`] is accepted.
    pub fn validate(&self) -> Result<(), String> {
        if (self.step_period_s - STEP_PERIOD_S).abs() > 1e-9 {
            return Err(format!(
                "step_period_s must be {STEP_PERIOD_S} (the scene case rate), got {}",
                self.step_period_s
            ));
        }
        Ok(())
    }
}

/// Lowest longitudinal velocity a scene state may have, m/s: cars do not reverse
/// on a highway; the small negative margin takes estimation noise at standstill.
pub const MIN_VELOCITY_M_S: f64 = -1.0;
/// Highest longitudinal velocity a scene state may have, m/s (360 km/h).
pub const MAX_VELOCITY_M_S: f64 = 100.0;

impl DynamicSystem for HighwayScene {
    fn name(&self) -> &str {
        "highway-scene"
    }

    fn state_dim(&self) -> usize {
        STATE_DIM
    }

    fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    fn sample_period(&self) -> f64 {
        self.step_period_s
    }

    fn action_reference(&self) -> Vec<Option<usize>> {
        let mut reference = vec![None; ACTION_DIM];
        reference[ACTION_CENTRE_LATERAL_OFFSET] = Some(STATE_CENTRE_LATERAL_OFFSET);
        reference[ACTION_CENTRE_VELOCITY] = Some(STATE_CENTRE_VELOCITY);
        for i in 0..NUM_SURROUNDING {
            reference[ACTION_SURROUNDING_VELOCITY[i]] = Some(STATE_SURROUNDING_VELOCITY[i]);
        }
        reference
    }

    /// Velocities (m/s) between [`MIN_VELOCITY_M_S`] and [`MAX_VELOCITY_M_S`],
    /// presence flags 0 or 1; offsets and relative positions anything finite.
    fn state_domains(&self) -> Vec<ValueDomain> {
        let mut domains = vec![ValueDomain::Real; STATE_DIM];
        let speed = ValueDomain::Interval { min: MIN_VELOCITY_M_S, max: MAX_VELOCITY_M_S };
        domains[STATE_CENTRE_VELOCITY] = speed;
        for slot in 0..NUM_SURROUNDING {
            domains[STATE_SURROUNDING_VELOCITY[slot]] = speed;
            domains[STATE_PRESENT[slot]] = ValueDomain::Flag;
        }
        domains
    }

    /// The centre car (lateral offset, velocity) and its five neighbours
    /// (relative position, velocity, presence flag), named by slot.
    fn agents(&self) -> Vec<Agent> {
        let mut agents = vec![Agent {
            id: "centre".into(),
            components: vec!["lateral_offset".into(), "velocity".into()],
            state_indices: vec![STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY],
        }];
        for slot in Neighbour::ALL {
            let i = slot.index();
            agents.push(Agent {
                id: slot.agent_id().into(),
                components: vec!["rel_s".into(), "rel_d".into(), "velocity".into(), "present".into()],
                state_indices: vec![STATE_REL_S[i], STATE_REL_D[i], STATE_SURROUNDING_VELOCITY[i], STATE_PRESENT[i]],
            });
        }
        agents
    }

    fn apply_action(&self, state: &[f32], action: &[f32], next: &mut [f32]) {
        let dt = self.step_period_s as f32;
        let centre_v = state[STATE_CENTRE_VELOCITY];
        let centre_v_next = action[ACTION_CENTRE_VELOCITY];
        let lateral_next = action[ACTION_CENTRE_LATERAL_OFFSET];
        let lateral_change = lateral_next - state[STATE_CENTRE_LATERAL_OFFSET];
        next[STATE_CENTRE_VELOCITY] = centre_v_next;
        next[STATE_CENTRE_LATERAL_OFFSET] = lateral_next;
        for slot in 0..NUM_SURROUNDING {
            if state[STATE_PRESENT[slot]] > 0.5 {
                let v = state[STATE_SURROUNDING_VELOCITY[slot]];
                let v_next = action[ACTION_SURROUNDING_VELOCITY[slot]];
                next[STATE_REL_S[slot]] =
                    state[STATE_REL_S[slot]] + 0.5 * dt * ((v - centre_v) + (v_next - centre_v_next));
                next[STATE_REL_D[slot]] = state[STATE_REL_D[slot]] - lateral_change;
                next[STATE_SURROUNDING_VELOCITY[slot]] = v_next;
                next[STATE_PRESENT[slot]] = 1.0;
            } else {
                write_absent(next, slot, centre_v_next);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agents_name_the_centre_and_the_five_slots() {
        let agents = HighwayScene::new().agents();
        let ids: Vec<&str> = agents.iter().map(|a| a.id.as_str()).collect();
        assert_eq!(ids, ["centre", "leader", "left_alongside", "left_ahead", "right_alongside", "right_ahead"]);
        assert_eq!(agents[0].state_indices, [STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY]);
        assert_eq!(agents[1].state_indices[3], STATE_PRESENT[0]);
    }
}
