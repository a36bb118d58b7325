//! Absolute road positions of the six cars along a state trajectory: how the
//! relative scene state maps back to the road frame (see [`super::lanes`]).

use serde::{Deserialize, Serialize};

use super::{NUM_SURROUNDING, STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY, STATE_DIM, STATE_PRESENT};
use super::{STATE_REL_D, STATE_REL_S};

/// A state trajectory whose length is not a positive multiple of [`STATE_DIM`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("state trajectory of {0} values is not a positive multiple of STATE_DIM")]
pub struct BadStateLength(pub usize);

/// A road position (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CarPosition {
    /// Longitudinal position of the vehicle centre.
    pub s_m: f64,
    /// Lateral position of the vehicle centre from the left road edge.
    pub d_m: f64,
}

/// Absolute positions of the six cars at one case step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScenePositions {
    /// The centre car.
    pub centre: CarPosition,
    /// Surrounding cars in [`super::Neighbour`] order; `None` when the slot is absent.
    pub surrounding: [Option<CarPosition>; NUM_SURROUNDING],
}

/// The centre's `s` one step of `step_period_s` later: its velocity integrated
/// with the trapezoidal rule (the rule the scene update applies to relative positions).
pub fn advance_centre_s(s_m: f64, velocity: f32, next_velocity: f32, step_period_s: f64) -> f64 {
    s_m + 0.5 * step_period_s * f64::from(velocity + next_velocity)
}

/// Absolute road positions of every car along a state trajectory
/// (`[T, STATE_DIM]` row-major), given the centre car's absolute position at the
/// first state. The centre's `s` integrates its velocity ([`advance_centre_s`]),
/// its `d` follows the lateral offset; surrounding cars are the centre plus
/// their relative position, `None` when absent.
pub fn absolute_positions(
    states: &[f32],
    centre_start: CarPosition,
    step_period_s: f64,
) -> Result<Vec<ScenePositions>, BadStateLength> {
    if states.is_empty() || !states.len().is_multiple_of(STATE_DIM) {
        return Err(BadStateLength(states.len()));
    }
    let mut out = Vec::with_capacity(states.len() / STATE_DIM);
    let lateral_start = f64::from(states[STATE_CENTRE_LATERAL_OFFSET]);
    let mut centre_s = centre_start.s_m;
    let mut previous: Option<&[f32]> = None;
    for state in states.chunks_exact(STATE_DIM) {
        if let Some(prev) = previous {
            centre_s =
                advance_centre_s(centre_s, prev[STATE_CENTRE_VELOCITY], state[STATE_CENTRE_VELOCITY], step_period_s);
        }
        let centre = CarPosition {
            s_m: centre_s,
            d_m: centre_start.d_m + f64::from(state[STATE_CENTRE_LATERAL_OFFSET]) - lateral_start,
        };
        out.push(ScenePositions { centre, surrounding: surrounding_positions(state, centre) });
        previous = Some(state);
    }
    Ok(out)
}

/// The surrounding cars' absolute positions in one state given the centre's.
pub fn surrounding_positions(state: &[f32], centre: CarPosition) -> [Option<CarPosition>; NUM_SURROUNDING] {
    std::array::from_fn(|slot| {
        (state[STATE_PRESENT[slot]] > 0.5).then(|| CarPosition {
            s_m: centre.s_m + f64::from(state[STATE_REL_S[slot]]),
            d_m: centre.d_m + f64::from(state[STATE_REL_D[slot]]),
        })
    })
}
