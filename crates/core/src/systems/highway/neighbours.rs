//! Who a car's neighbours are: **the one definition**, shared by the studies'
//! case cutting (`gantrack_highway::scenes`) and the service's detection scenes.
//!
//! The rule is causal: it sees the cars' positions `s` at the current time `t`
//! and their lanes as confirmed at `t` by the causal debouncer
//! ([`super::lanes::LaneDebouncer`]), nothing later. For a centre car in lane
//! `L` at `s_c`:
//! - [`Neighbour::Leader`]: in lane `L`, the car with the smallest `s_j - s_c > 0`;
//! - [`Neighbour::LeftAlongside`] / [`Neighbour::RightAlongside`]: in lane
//!   `L - 1` / `L + 1` (only lanes in [`NeighbourRule::side_lanes`]), the car
//!   with the smallest `|s_j - s_c|`;
//! - [`Neighbour::LeftAhead`] / [`Neighbour::RightAhead`]: in that lane, the car
//!   with the smallest `s_j - s_alongside > 0`.
//!
//! Every neighbour lies within [`NeighbourRule::max_distance_m`] of the centre
//! (`|s_j - s_c|`); ties go to the smaller id. Cars with an unknown lane are
//! nobody's neighbour.
//!
//! **Presence.** A selected neighbour is *present* in a history window ending at
//! `t` when its own history covers every step of the window ([`slot_present`]);
//! otherwise its slot holds the absent placeholder (flag 0) for that window, as
//! does a slot with no selected car. So presence, too, is known at `t`.
//!
//! **Lateral reference.** The centre's lateral offset in a window ending at `t`
//! is measured from the centre line of its confirmed lane at `t`, at its
//! position at `t` ([`super::lanes::LaneGeometry::lane_centre`]).

use std::ops::RangeInclusive;

use serde::{Deserialize, Serialize};

use super::{NUM_SURROUNDING, Neighbour};

/// Parameters of the neighbour rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NeighbourRule {
    /// Largest `|s_j - s_c|` of a neighbour, m (below the absent placeholder's
    /// [`super::ABSENT_REL_S_M`], so a placeholder never looks like a car).
    pub max_distance_m: f64,
    /// Lanes whose cars may fill the side slots (the studies leave US-101's
    /// auxiliary lane 6 out; the service takes every lane of the road).
    pub side_lanes: RangeInclusive<u8>,
}

impl Default for NeighbourRule {
    fn default() -> Self {
        Self { max_distance_m: DEFAULT_MAX_NEIGHBOUR_DISTANCE_M, side_lanes: 1..=u8::MAX }
    }
}

/// Default [`NeighbourRule::max_distance_m`], m.
pub const DEFAULT_MAX_NEIGHBOUR_DISTANCE_M: f64 = 100.0;

impl NeighbourRule {
    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.max_distance_m.is_finite() && self.max_distance_m > 0.0) {
            return Err(format!("max_distance_m must be positive, got {}", self.max_distance_m));
        }
        if self.max_distance_m >= f64::from(super::ABSENT_REL_S_M) {
            return Err(format!(
                "max_distance_m {} must be below the absent placeholder's {} m",
                self.max_distance_m,
                super::ABSENT_REL_S_M
            ));
        }
        Ok(())
    }
}

/// A car at the current time as the rule sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeighbourCandidate<K> {
    /// Its id (ties go to the smaller).
    pub id: K,
    /// Longitudinal position, m.
    pub s_m: f64,
    /// Confirmed lane, `None` when unknown.
    pub lane: Option<u8>,
}

/// The id minimising `key` among candidates for which it is `Some` (ties: smaller id).
fn pick_min<K: Ord + Copy>(
    candidates: &[NeighbourCandidate<K>],
    key: impl Fn(&NeighbourCandidate<K>) -> Option<f64>,
) -> Option<&NeighbourCandidate<K>> {
    candidates
        .iter()
        .filter_map(|c| key(c).map(|k| (k, c)))
        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.id.cmp(&b.1.id)))
        .map(|(_, c)| c)
}

/// The neighbours of `centre` (in lane `centre.lane`) among `cars`, per slot in
/// [`Neighbour`] order (see the module docs). `cars` may contain the centre
/// itself (it is skipped by id); a centre with an unknown lane has none.
pub fn select_neighbours<K: Ord + Copy>(
    rule: &NeighbourRule,
    centre: &NeighbourCandidate<K>,
    cars: &[NeighbourCandidate<K>],
) -> [Option<K>; NUM_SURROUNDING] {
    let mut slots = [None; NUM_SURROUNDING];
    let Some(lane) = centre.lane else {
        return slots;
    };
    let in_range = |c: &NeighbourCandidate<K>| (c.s_m - centre.s_m).abs() <= rule.max_distance_m;
    let in_lane = |l: u8| -> Vec<NeighbourCandidate<K>> {
        cars.iter().filter(|c| c.id != centre.id && c.lane == Some(l)).copied().collect()
    };
    let own = in_lane(lane);
    slots[Neighbour::Leader.index()] =
        pick_min(&own, |c| (c.s_m > centre.s_m && in_range(c)).then_some(c.s_m - centre.s_m)).map(|c| c.id);
    let sides = [
        (lane.checked_sub(1), Neighbour::LeftAlongside, Neighbour::LeftAhead),
        (lane.checked_add(1), Neighbour::RightAlongside, Neighbour::RightAhead),
    ];
    for (side_lane, alongside_slot, ahead_slot) in sides {
        let Some(side_lane) = side_lane.filter(|l| *l >= 1 && rule.side_lanes.contains(l)) else {
            continue;
        };
        let side = in_lane(side_lane);
        let Some(alongside) = pick_min(&side, |c| in_range(c).then_some((c.s_m - centre.s_m).abs())) else {
            continue;
        };
        slots[alongside_slot.index()] = Some(alongside.id);
        slots[ahead_slot.index()] =
            pick_min(&side, |c| (c.s_m > alongside.s_m && in_range(c)).then_some(c.s_m - alongside.s_m)).map(|c| c.id);
    }
    slots
}

/// Whether a selected neighbour is present in a window of `window_steps`
/// steps: its own history covers `covered_steps` consecutive steps up to `t`.
pub fn slot_present(covered_steps: usize, window_steps: usize) -> bool {
    covered_steps >= window_steps
}

#[cfg(test)]
mod tests {
    use super::*;

    fn car(id: u32, s: f64, lane: u8) -> NeighbourCandidate<u32> {
        NeighbourCandidate { id, s_m: s, lane: Some(lane) }
    }

    #[test]
    fn the_six_cars_are_chosen_by_lane_and_distance() {
        let cars = [
            car(1, 0.0, 2),
            car(2, 30.0, 2),
            car(8, -15.0, 2),
            car(9, 60.0, 2),
            car(3, -5.0, 1),
            car(4, 25.0, 1),
            car(5, 3.0, 3),
            car(6, -20.0, 3),
            car(7, 40.0, 3),
            car(10, 500.0, 3),
            NeighbourCandidate { id: 11, s_m: 1.0, lane: None },
        ];
        let rule = NeighbourRule::default();
        let slots = select_neighbours(&rule, &cars[0], &cars);
        assert_eq!(slots, [Some(2), Some(3), Some(4), Some(5), Some(7)]);
        // Lane 1 has no left lane; lane 3 is out of the side lanes.
        let slots = select_neighbours(&NeighbourRule { side_lanes: 1..=2, ..rule.clone() }, &cars[4], &cars);
        assert_eq!(slots, [Some(4), None, None, Some(1), Some(2)]);
        // Range: a car 500 m ahead is nobody's leader.
        let far = [car(1, 0.0, 3), car(10, 500.0, 3)];
        assert_eq!(select_neighbours(&rule, &far[0], &far)[0], None);
        // Ties go to the smaller id; an unknown-lane centre has no neighbours.
        let tie = [car(5, 0.0, 1), car(9, 10.0, 1), car(7, 10.0, 1)];
        assert_eq!(select_neighbours(&rule, &tie[0], &tie)[0], Some(7));
        assert_eq!(select_neighbours(&rule, &cars[10], &cars), [None; NUM_SURROUNDING]);
        assert!(NeighbourRule { max_distance_m: 200.0, ..rule.clone() }.validate().is_err());
        assert!(rule.validate().is_ok());
        assert!(slot_present(10, 10) && !slot_present(9, 10));
    }
}
