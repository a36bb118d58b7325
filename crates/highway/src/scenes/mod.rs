//! Six-car highway scenes (paper Section V, Fig. 3) cut out of recordings:
//! cases with labels ([`extract`]), the windowed training data ([`windows`]),
//! and the window-wise splits and cross-validation folds ([`splits`]). The
//! scene's layout, update, lanes, neighbour rule and positions are
//! `gantrack_core::systems::highway`, shared with the service.
//!
//! # The six cars
//! Identities are chosen once, at the last history step `t` (case step
//! [`CURRENT_STEP`]), by the one neighbour rule of
//! `gantrack_core::systems::highway::neighbours` (leader, left/right alongside,
//! left/right ahead within [`SceneConfig::max_neighbour_distance_m`]; side
//! slots from mainline lanes 1..=5 only) on the cars' positions at `t` and
//! their **causally debounced** lanes at `t` (see below), and kept for the
//! whole case. The service's detection scenes use the same rule.
//!
//! A chosen neighbour is **present** when it is recorded at every history step
//! (steps 0..=9); otherwise its slot is absent for the whole case (or the case
//! is dropped, see [`PartialNeighbourPolicy`]). Both are known at `t`. A present
//! neighbour must also be recorded at every future step, or the case has no
//! truth to score it against and is dropped
//! ([`ExtractionStats::rejected_neighbour_leaves`]).
//!
//! # Cases and labels
//! A case is [`CASE_STEPS`] = 35 states at 5 Hz ([`STEP_PERIOD_S`]), i.e. 7 s:
//! [`HISTORY_STEPS`] = 10 history states (steps 0..=9, step 9 is the current time
//! `t`) and [`FUTURE_STEPS`] = 25 future states (steps 10..=34). The recording's
//! frames are downsampled (every second 10 Hz frame). The centre track must have a
//! sample at **every** recording frame of the case span (69 frames at 10 Hz).
//!
//! Lanes are debounced causally, sample by sample
//! (`gantrack_core::systems::highway::lanes::LaneDebouncer`, [`causal_track_lanes`]):
//! a car's lane changes once it has been recorded in the new lane for
//! [`SceneConfig::min_lane_run_frames`] consecutive samples (0.4 s at 10 Hz), so
//! the lane at `t` never depends on later samples. The label is the outcome (it
//! looks at the future by definition); on the centre's debounced lanes over the
//! case span:
//! - every lane must be known and in 1..=5 (lane 6 is auxiliary), else rejected;
//! - all history frames (steps 0..=9) must be in one lane `L0`, else rejected;
//! - future frames all in `L0` → [`Manoeuvre::LaneKeeping`]; exactly one change
//!   to `L0 - 1` → [`Manoeuvre::LaneChangeLeft`] (lane 1 is leftmost); exactly one
//!   change to `L0 + 1` → [`Manoeuvre::LaneChangeRight`]; anything else (two
//!   changes, a jump of two lanes) is rejected;
//! - the raw (not debounced) lane must also be `L0` for
//!   [`SceneConfig::lane_change_margin_s`] (2 s) before step 0 and, for lane
//!   keeping, after the last step, as far as the track reaches; else rejected.
//!   Lane index switches mark the crossing, while the lateral motion of a lane
//!   change spans a few seconds around it.
//!
//! Surrounding cars are assumed to keep their lanes: a present neighbour whose
//! debounced lane is not constant over the case span marks the case
//! [`SceneCase::surrounding_lane_change`]; such cases are dropped unless
//! [`SceneConfig::drop_surrounding_lane_changes`] is off. The leader must be
//! present, otherwise the case is rejected.
//!
//! # State and action layout
//! `gantrack_core::systems::highway`. The centre's lateral offset is `d_c`
//! minus the centre line of lane `L0` at `t`, estimated causally: the median `d`
//! of the recording's samples recorded in that lane up to `t` (the recordings
//! carry no lane geometry in the road frame; the service takes the client's).

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::track::TrackError;
// The scene layout, on which case cutting builds.
pub use gantrack_core::systems::highway::positions::{BadStateLength, CarPosition, ScenePositions};
use gantrack_core::systems::highway::*;

pub mod extract;
pub mod splits;
#[cfg(test)]
mod tests;
pub mod windows;

pub use extract::{causal_track_lanes, extract_cases, extract_recording_cases};
pub use splits::{SceneSplit, fold_recordings, split_by_recording, split_fold};
pub use windows::{lane_change_weights, to_windowed};

/// Absolute road positions of every car along a state trajectory
/// (`gantrack_core::systems::highway::positions::absolute_positions`) with this
/// module's error type.
pub fn absolute_positions(
    states: &[f32],
    centre_start: CarPosition,
    step_period_s: f64,
) -> Result<Vec<ScenePositions>, SceneError> {
    Ok(gantrack_core::systems::highway::positions::absolute_positions(states, centre_start, step_period_s)?)
}

/// Behaviour label of the centre car in the prediction part of a case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Manoeuvre {
    /// Stays in its lane.
    LaneKeeping,
    /// Changes to the lane on its left (lower lane number).
    LaneChangeLeft,
    /// Changes to the lane on its right (higher lane number).
    LaneChangeRight,
}

/// What to do with a neighbour chosen at `t` that is not recorded at every history step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PartialNeighbourPolicy {
    /// Treat the slot as absent for the whole case (flag 0, placeholders).
    MarkAbsent,
    /// Drop the case.
    DropCase,
}

/// Errors of scene extraction and the dataset helpers.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SceneError {
    /// The recording breaks the track invariants.
    #[error("recording {recording}: {source}")]
    InvalidRecording {
        /// Recording name.
        recording: String,
        /// What is wrong.
        source: TrackError,
    },
    /// The recording's sample period does not divide the 0.2 s case step.
    #[error("recording {recording}: sample period {period_s} s does not divide the {STEP_PERIOD_S} s case step")]
    IncompatibleSamplePeriod {
        /// Recording name.
        recording: String,
        /// Its sample period.
        period_s: f64,
    },
    /// A configuration value is out of range.
    #[error("invalid scene configuration: {0}")]
    InvalidConfig(&'static str),
    /// A state trajectory has a length that is not a positive multiple of [`STATE_DIM`].
    #[error(transparent)]
    BadStateLength(#[from] BadStateLength),
}

/// Extraction parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneConfig {
    /// Time between the start frames of consecutive cases of one centre car (s).
    pub stride_s: f64,
    /// A car's debounced lane changes once it has been recorded in the new lane
    /// for this many consecutive samples (5 = 0.4 s at 10 Hz; causal, see the module docs).
    pub min_lane_run_frames: usize,
    /// Lane-change-free margin (s): the centre's raw lane must also be `L0`
    /// this long before the case and, for lane keeping, this long after it (as
    /// far as its track reaches), so a lane keeping case does not hold the start or
    /// tail of a lane change whose lane index switches just outside the case.
    pub lane_change_margin_s: f64,
    /// Largest `|s_j - s_c|` at `t` for a car to be selected as a neighbour (m).
    pub max_neighbour_distance_m: f64,
    /// Neighbours chosen at `t` but not recorded at every history step.
    pub partial_neighbour: PartialNeighbourPolicy,
    /// Drop cases where a present surrounding car changes lane (else keep and flag them).
    pub drop_surrounding_lane_changes: bool,
    /// Keep only cases where all five neighbours are present (the paper's full scene).
    pub require_all_neighbours: bool,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            stride_s: 1.0,
            min_lane_run_frames: super::track::DEFAULT_MIN_LANE_RUN_FRAMES,
            lane_change_margin_s: 2.0,
            max_neighbour_distance_m: 100.0,
            partial_neighbour: PartialNeighbourPolicy::MarkAbsent,
            drop_surrounding_lane_changes: true,
            require_all_neighbours: false,
        }
    }
}

impl SceneConfig {
    pub(crate) fn validate(&self) -> Result<(), SceneError> {
        if !(self.stride_s.is_finite() && self.stride_s > 0.0) {
            return Err(SceneError::InvalidConfig("stride_s must be positive"));
        }
        if !(self.lane_change_margin_s.is_finite() && self.lane_change_margin_s >= 0.0) {
            return Err(SceneError::InvalidConfig("lane_change_margin_s must be >= 0"));
        }
        if self.min_lane_run_frames == 0 {
            return Err(SceneError::InvalidConfig("min_lane_run_frames must be >= 1"));
        }
        if !(self.max_neighbour_distance_m.is_finite() && self.max_neighbour_distance_m > 0.0) {
            return Err(SceneError::InvalidConfig("max_neighbour_distance_m must be positive"));
        }
        // The placeholder must stay distinguishable from every selectable car.
        if self.max_neighbour_distance_m >= f64::from(ABSENT_REL_S_M) {
            return Err(SceneError::InvalidConfig("max_neighbour_distance_m must be below ABSENT_REL_S_M"));
        }
        Ok(())
    }
}

/// One 7-s six-car case with its metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneCase {
    /// Name of the recording (CommonRoad window) it came from.
    pub recording: String,
    /// Vehicle id of the centre car.
    pub centre_vehicle_id: u64,
    /// Recording frame of case step 0.
    pub start_frame: i64,
    /// Recording frames between case steps (2 at 10 Hz).
    pub frames_per_step: i64,
    /// Behaviour label of the prediction part.
    pub label: Manoeuvre,
    /// First case step in the new lane, for lane changes.
    pub lane_change_step: Option<usize>,
    /// Lane of the centre car during the history (`L0`).
    pub start_lane: u8,
    /// Centre line of `L0` at `t` (m from the left road edge), estimated causally
    /// (see the module docs).
    pub lane_centre_d_m: f64,
    /// Vehicles chosen at `t` for each slot (also those marked absent because
    /// they were not recorded at every history step).
    pub neighbour_ids: [Option<u64>; NUM_SURROUNDING],
    /// Whether each slot is present (flag 1) in the states.
    pub present: [bool; NUM_SURROUNDING],
    /// A present surrounding car changes lane (only kept when not dropped).
    pub surrounding_lane_change: bool,
    /// `[CASE_STEPS, STATE_DIM]` row-major.
    pub states: Vec<f32>,
    /// Absolute positions of every car at every step (`CASE_STEPS` entries).
    pub positions: Vec<ScenePositions>,
}

impl SceneCase {
    /// Recording frame of the current time `t`.
    pub fn current_frame(&self) -> i64 {
        self.start_frame + CURRENT_STEP as i64 * self.frames_per_step
    }

    /// State at case step `k < CASE_STEPS`.
    pub fn state(&self, k: usize) -> &[f32] {
        &self.states[k * STATE_DIM..(k + 1) * STATE_DIM]
    }

    /// The action taken at step `k < CASE_STEPS - 1`: the values of state `k + 1`.
    pub fn action(&self, k: usize) -> [f32; ACTION_DIM] {
        action_from_next_state(self.state(k + 1))
    }
}

/// Counts of cases per label.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LabelCounts {
    /// Lane keeping.
    pub lane_keeping: usize,
    /// Lane change left.
    pub lane_change_left: usize,
    /// Lane change right.
    pub lane_change_right: usize,
}

impl LabelCounts {
    /// Counts the labels of `cases`.
    pub fn of(cases: &[SceneCase]) -> Self {
        let mut counts = Self::default();
        for case in cases {
            counts.add(case.label);
        }
        counts
    }

    pub(crate) fn add(&mut self, label: Manoeuvre) {
        match label {
            Manoeuvre::LaneKeeping => self.lane_keeping += 1,
            Manoeuvre::LaneChangeLeft => self.lane_change_left += 1,
            Manoeuvre::LaneChangeRight => self.lane_change_right += 1,
        }
    }

    /// Lane changes in either direction.
    pub fn lane_changes(&self) -> usize {
        self.lane_change_left + self.lane_change_right
    }

    /// All cases.
    pub fn total(&self) -> usize {
        self.lane_keeping + self.lane_changes()
    }
}

/// What extraction looked at and why candidates were rejected.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExtractionStats {
    /// (centre vehicle, start frame) pairs on the stride grid whose centre track
    /// has a sample at every recording frame of the 7-s span.
    pub candidates: usize,
    /// Centre lane unknown or outside 1..=5 somewhere in the span.
    pub rejected_lane_outside_mainline: usize,
    /// Centre lane not constant over the history.
    pub rejected_history_lane_change: usize,
    /// Centre lane differs from `L0` within the margin before the case, or (lane
    /// keeping only) within the margin after it.
    pub rejected_near_lane_change: usize,
    /// More than one lane change, or a jump of two lanes, in the prediction part.
    pub rejected_multiple_lane_changes: usize,
    /// No leader at `t`, or the leader is not recorded at every history step.
    pub rejected_no_leader: usize,
    /// A present neighbour (the leader included) is not recorded at every
    /// future step, so the case has no truth for it.
    #[serde(default)]
    pub rejected_neighbour_leaves: usize,
    /// A neighbour not recorded at every history step (with [`PartialNeighbourPolicy::DropCase`]).
    pub rejected_partial_neighbour: usize,
    /// A present surrounding car changes lane (when such cases are dropped).
    pub rejected_surrounding_lane_change: usize,
    /// Not all five neighbours present (with `require_all_neighbours`).
    pub rejected_incomplete_scene: usize,
    /// Cases kept.
    pub accepted: usize,
    /// In kept cases: slots with no selectable car (edge lane, empty lane, out of range).
    pub absent_slots_no_car: usize,
    /// In kept cases: slots whose car exists at `t` but was marked absent because
    /// it is not recorded at every history step.
    pub absent_slots_partial: usize,
    /// Kept cases with all five neighbours present.
    pub full_scenes: usize,
}

impl ExtractionStats {
    /// Adds `other`'s counts to these.
    pub fn merge(&mut self, other: &ExtractionStats) {
        self.candidates += other.candidates;
        self.rejected_lane_outside_mainline += other.rejected_lane_outside_mainline;
        self.rejected_history_lane_change += other.rejected_history_lane_change;
        self.rejected_near_lane_change += other.rejected_near_lane_change;
        self.rejected_multiple_lane_changes += other.rejected_multiple_lane_changes;
        self.rejected_no_leader += other.rejected_no_leader;
        self.rejected_neighbour_leaves += other.rejected_neighbour_leaves;
        self.rejected_partial_neighbour += other.rejected_partial_neighbour;
        self.rejected_surrounding_lane_change += other.rejected_surrounding_lane_change;
        self.rejected_incomplete_scene += other.rejected_incomplete_scene;
        self.accepted += other.accepted;
        self.absent_slots_no_car += other.absent_slots_no_car;
        self.absent_slots_partial += other.absent_slots_partial;
        self.full_scenes += other.full_scenes;
    }
}
