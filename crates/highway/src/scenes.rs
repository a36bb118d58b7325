//! Six-car highway scenes (paper Section V, Fig. 3): case extraction from
//! recordings, labels, the scene state/action layout, the [`DynamicSystem`] that
//! integrates an action into the next state, and the windowed training data.
//!
//! # The six cars
//! Identities are chosen once, at the last history step `t` (case step
//! [`CURRENT_STEP`]), from the debounced lanes (see below) and the centre
//! positions `s` at that frame, and kept for the whole case:
//! - **centre** (red): the car whose behaviour is labelled; it may change lanes;
//! - [`Neighbour::Leader`]: in the centre's lane, the car with the smallest
//!   `s_j - s_c > 0`;
//! - [`Neighbour::LeftAlongside`] / [`Neighbour::RightAlongside`] (green): in the
//!   adjacent lane (`lane - 1` / `lane + 1`, mainline lanes 1..=5 only), the car
//!   with the smallest `|s_j - s_c|` (ties: smaller vehicle id);
//! - [`Neighbour::LeftAhead`] / [`Neighbour::RightAhead`] (yellow): in that
//!   adjacent lane, the car with the smallest `s_j - s_green > 0`.
//!
//! Every neighbour must be within [`SceneConfig::max_neighbour_distance_m`] of the
//! centre (`|s_j - s_c|`) at `t`. A neighbour counts as **present** for the case only
//! if its track has a sample at every one of the [`CASE_STEPS`] case frames;
//! otherwise the slot is absent for the whole case (or the case is dropped, see
//! [`PartialNeighbourPolicy`]), so presence never changes inside a case.
//!
//! # Cases and labels
//! A case is [`CASE_STEPS`] = 35 states at 5 Hz ([`STEP_PERIOD_S`]), i.e. 7 s:
//! [`HISTORY_STEPS`] = 10 history states (steps 0..=9, step 9 is the current time
//! `t`) and [`FUTURE_STEPS`] = 25 future states (steps 10..=34). The recording's
//! frames are downsampled (every second 10 Hz frame). The centre track must have a
//! sample at **every** recording frame of the case span (69 frames at 10 Hz).
//!
//! Lanes are debounced per track (all of the track's samples, before cutting
//! cases): runs of the same lane shorter than [`SceneConfig::min_lane_run_frames`]
//! samples take the lane of the previous long run (or the next one at the start of
//! a track). On the centre's debounced lanes over the case span:
//! - every lane must be known and in 1..=5 (lane 6 is auxiliary), else rejected;
//! - all history frames (steps 0..=9) must be in one lane `L0`, else rejected;
//! - future frames all in `L0` → [`Manoeuvre::LaneKeeping`]; exactly one change
//!   to `L0 - 1` → [`Manoeuvre::LaneChangeLeft`] (lane 1 is leftmost); exactly one
//!   change to `L0 + 1` → [`Manoeuvre::LaneChangeRight`]; anything else (two
//!   changes, a jump of two lanes) is rejected;
//! - the raw (not debounced: a crossing in the last frames of a track is too short
//!   a run to survive debouncing) lane must also be `L0` for
//!   [`SceneConfig::lane_change_margin_s`] (2 s) before step 0 and, for lane
//!   keeping, after the last step, as far as the track reaches; else rejected.
//!   Lane index switches mark the crossing, while the lateral motion of a lane
//!   change spans a few seconds around it.
//!
//! Surrounding cars are assumed to keep their lanes: a present neighbour whose
//! debounced lane is not constant over the case span marks the case
//! [`SceneCase::surrounding_lane_change`]; such cases are dropped unless
//! [`SceneConfig::drop_surrounding_lane_changes`] is off. The leader must be
//! present (every case frame), otherwise the case is rejected.
//!
//! # State and action layout
//! See the `STATE_*` and `ACTION_*` constants. Relative positions are
//! `s_j - s_c`, `d_j - d_c` (metres, `d` increasing to the right). The centre's
//! lateral offset is `d_c` minus the centre line of lane `L0`, the lane centre
//! being the median `d` of every sample of that lane in the recording. Absent
//! neighbours have flag 0, relative position ([`ABSENT_REL_S_M`],
//! [`ABSENT_REL_D_M`]) and the centre's velocity.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::track::{MAINLINE_LANES, Recording, TrackError, TrackPoint, VehicleTrack};
use gantrack_core::dataset::WindowedDataset;
// The scene layout and its update, on which case cutting builds.
use gantrack_core::systems::highway::*;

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

/// What to do with a neighbour that exists at `t` but is not observed at every case step.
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
    #[error("state trajectory of {0} values is not a positive multiple of STATE_DIM")]
    BadStateLength(usize),
}

/// Extraction parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneConfig {
    /// Time between the start frames of consecutive cases of one centre car (s).
    pub stride_s: f64,
    /// Lane runs shorter than this many samples are debounced away (5 = 0.5 s at 10 Hz).
    pub min_lane_run_frames: usize,
    /// Lane-change-free margin (s): the centre's raw lane must also be `L0`
    /// this long before the case and, for lane keeping, this long after it (as
    /// far as its track reaches), so a lane keeping case does not hold the start or
    /// tail of a lane change whose lane index switches just outside the case.
    pub lane_change_margin_s: f64,
    /// Largest `|s_j - s_c|` at `t` for a car to be selected as a neighbour (m).
    pub max_neighbour_distance_m: f64,
    /// Neighbours present at `t` but not at every case step.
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
    fn validate(&self) -> Result<(), SceneError> {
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
    /// Surrounding cars in [`Neighbour`] order; `None` when the slot is absent.
    pub surrounding: [Option<CarPosition>; NUM_SURROUNDING],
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
    /// Estimated centre line of `L0` (m from the left road edge).
    pub lane_centre_d_m: f64,
    /// Vehicles chosen at `t` for each slot (also those marked absent because
    /// they were only partly observed).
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

    fn add(&mut self, label: Manoeuvre) {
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
    /// No leader at `t`, or the leader is not observed at every case step.
    pub rejected_no_leader: usize,
    /// A neighbour only partly observed (with [`PartialNeighbourPolicy::DropCase`]).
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
    /// it is not observed at every step.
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
        self.rejected_partial_neighbour += other.rejected_partial_neighbour;
        self.rejected_surrounding_lane_change += other.rejected_surrounding_lane_change;
        self.rejected_incomplete_scene += other.rejected_incomplete_scene;
        self.accepted += other.accepted;
        self.absent_slots_no_car += other.absent_slots_no_car;
        self.absent_slots_partial += other.absent_slots_partial;
        self.full_scenes += other.full_scenes;
    }
}

/// Debounced lane of every sample of a track: runs shorter than `min_run`
/// samples take the lane of the previous long run, or of the next long run when
/// none precedes. A track without any long run keeps its raw lanes.
pub fn debounced_lanes(points: &[TrackPoint], min_run: usize) -> Vec<Option<u8>> {
    // (lane, first index, length) of every run.
    let mut runs: Vec<(Option<u8>, usize, usize)> = Vec::new();
    for (i, p) in points.iter().enumerate() {
        match runs.last_mut() {
            Some(run) if run.0 == p.lane => run.2 += 1,
            _ => runs.push((p.lane, i, 1)),
        }
    }
    let first_long = runs.iter().find(|r| r.2 >= min_run).map(|r| r.0);
    let Some(first_long) = first_long else {
        return points.iter().map(|p| p.lane).collect();
    };
    let mut out = Vec::with_capacity(points.len());
    let mut current = first_long;
    for &(lane, _, len) in &runs {
        if len >= min_run {
            current = lane;
        }
        out.extend(std::iter::repeat_n(current, len));
    }
    out
}

/// Per-recording lookups shared by all cases of that recording.
struct RecordingIndex<'a> {
    recording: &'a Recording,
    debounced: Vec<Vec<Option<u8>>>,
    /// Recording frame -> (track index, point index) of every vehicle present.
    by_frame: BTreeMap<i64, Vec<(usize, usize)>>,
    /// Median `d` per raw lane number.
    lane_centres: BTreeMap<u8, f64>,
}

impl<'a> RecordingIndex<'a> {
    fn new(recording: &'a Recording, min_run: usize) -> Self {
        let debounced = recording.tracks.iter().map(|t| debounced_lanes(&t.points, min_run)).collect();
        let mut per_lane: BTreeMap<u8, Vec<f64>> = BTreeMap::new();
        for track in &recording.tracks {
            for p in &track.points {
                if let Some(lane) = p.lane {
                    per_lane.entry(lane).or_default().push(p.d_m);
                }
            }
        }
        let lane_centres = per_lane
            .into_iter()
            .map(|(lane, mut ds)| {
                ds.sort_by(f64::total_cmp);
                (lane, ds[ds.len() / 2])
            })
            .collect();
        Self { recording, debounced, by_frame: recording.frame_index(), lane_centres }
    }

    fn track(&self, ti: usize) -> &VehicleTrack {
        &self.recording.tracks[ti]
    }

    /// Debounced lane of track `ti` at `frame`, if it has a sample there.
    fn lane_at(&self, ti: usize, frame: i64) -> Option<Option<u8>> {
        let track = self.track(ti);
        let pi = track.points.binary_search_by_key(&frame, |p| p.frame).ok()?;
        Some(self.debounced[ti][pi])
    }

    /// (track index, sample) of every vehicle at `frame` in debounced lane `lane`.
    fn in_lane(&self, frame: i64, lane: u8) -> Vec<(usize, &TrackPoint)> {
        self.by_frame
            .get(&frame)
            .map(|vehicles| {
                vehicles
                    .iter()
                    .filter(|&&(ti, pi)| self.debounced[ti][pi] == Some(lane))
                    .map(|&(ti, pi)| (ti, &self.track(ti).points[pi]))
                    .collect()
            })
            .unwrap_or_default()
    }
}

/// Picks the vehicle minimising `key` (ties: smaller vehicle id) among those for
/// which `key` returns `Some`.
fn pick_min<'p>(
    index: &RecordingIndex<'_>,
    candidates: &[(usize, &'p TrackPoint)],
    key: impl Fn(&TrackPoint) -> Option<f64>,
) -> Option<(usize, &'p TrackPoint)> {
    candidates
        .iter()
        .filter_map(|&(ti, p)| key(p).map(|k| (k, index.track(ti).vehicle_id, ti, p)))
        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
        .map(|(_, _, ti, p)| (ti, p))
}

/// Neighbour track indices chosen at the current frame, per slot.
fn select_neighbours(
    index: &RecordingIndex<'_>,
    centre_ti: usize,
    centre: &TrackPoint,
    lane: u8,
    max_distance: f64,
) -> [Option<usize>; NUM_SURROUNDING] {
    let frame = centre.frame;
    let in_range = |p: &TrackPoint| (p.s_m - centre.s_m).abs() <= max_distance;
    let mut slots = [None; NUM_SURROUNDING];

    let own: Vec<_> = index.in_lane(frame, lane).into_iter().filter(|&(ti, _)| ti != centre_ti).collect();
    slots[Neighbour::Leader.index()] =
        pick_min(index, &own, |p| (p.s_m > centre.s_m && in_range(p)).then_some(p.s_m - centre.s_m)).map(|(ti, _)| ti);

    let sides = [
        (lane.checked_sub(1), Neighbour::LeftAlongside, Neighbour::LeftAhead),
        (lane.checked_add(1), Neighbour::RightAlongside, Neighbour::RightAhead),
    ];
    for (side_lane, alongside_slot, ahead_slot) in sides {
        let Some(side_lane) = side_lane.filter(|l| MAINLINE_LANES.contains(l)) else {
            continue;
        };
        let cars = index.in_lane(frame, side_lane);
        let alongside = pick_min(index, &cars, |p| in_range(p).then_some((p.s_m - centre.s_m).abs()));
        let Some((alongside_ti, alongside_point)) = alongside else {
            continue;
        };
        slots[alongside_slot.index()] = Some(alongside_ti);
        slots[ahead_slot.index()] = pick_min(index, &cars, |p| {
            (p.s_m > alongside_point.s_m && in_range(p)).then_some(p.s_m - alongside_point.s_m)
        })
        .map(|(ti, _)| ti);
    }
    slots
}

/// Outcome of the centre car's lane checks.
enum CentreLanes {
    Valid { start_lane: u8, label: Manoeuvre, lane_change_step: Option<usize> },
    OutsideMainline,
    HistoryChange,
    MultipleChanges,
}

/// Lane checks and label of the centre car over the span `points` (every
/// recording frame from step 0 to the last step) with their debounced lanes.
fn classify_centre(
    points: &[TrackPoint],
    lanes: &[Option<u8>],
    current_frame: i64,
    start_frame: i64,
    frames_per_step: i64,
) -> CentreLanes {
    let mut mainline = Vec::with_capacity(lanes.len());
    for lane in lanes {
        match lane {
            Some(l) if MAINLINE_LANES.contains(l) => mainline.push(*l),
            _ => return CentreLanes::OutsideMainline,
        }
    }
    let start_lane = mainline[0];
    let history_end = points.partition_point(|p| p.frame <= current_frame);
    if mainline[..history_end].iter().any(|&l| l != start_lane) {
        return CentreLanes::HistoryChange;
    }
    let mut change: Option<(u8, i64)> = None;
    let mut previous = start_lane;
    for (p, &lane) in points[history_end..].iter().zip(&mainline[history_end..]) {
        if lane == previous {
            continue;
        }
        if change.is_some() {
            return CentreLanes::MultipleChanges;
        }
        change = Some((lane, p.frame));
        previous = lane;
    }
    let (label, lane_change_step) = match change {
        None => (Manoeuvre::LaneKeeping, None),
        Some((lane, frame)) => {
            let label = if lane + 1 == start_lane {
                Manoeuvre::LaneChangeLeft
            } else if lane == start_lane + 1 {
                Manoeuvre::LaneChangeRight
            } else {
                return CentreLanes::MultipleChanges;
            };
            // First case step at or after the change frame.
            let offset = frame - start_frame;
            let step = (offset + frames_per_step - 1) / frames_per_step;
            (label, Some(step as usize))
        }
    };
    CentreLanes::Valid { start_lane, label, lane_change_step }
}

/// Downsampling factor from the recording's frames to 5 Hz case steps.
fn frames_per_step(recording: &Recording) -> Result<i64, SceneError> {
    let period = recording.sample_period_s;
    let ratio = STEP_PERIOD_S / period;
    let factor = ratio.round();
    if !(ratio.is_finite() && factor >= 1.0 && (ratio - factor).abs() < 1e-6) {
        return Err(SceneError::IncompatibleSamplePeriod { recording: recording.name.clone(), period_s: period });
    }
    Ok(factor as i64)
}

/// Extracts every valid case of one recording (see the module docs for the rules).
pub fn extract_recording_cases(
    recording: &Recording,
    config: &SceneConfig,
) -> Result<(Vec<SceneCase>, ExtractionStats), SceneError> {
    config.validate()?;
    recording
        .validate()
        .map_err(|source| SceneError::InvalidRecording { recording: recording.name.clone(), source })?;
    let step = frames_per_step(recording)?;
    let stride = ((config.stride_s / recording.sample_period_s).round() as i64).max(1);
    let span = step * (CASE_STEPS as i64 - 1);
    let index = RecordingIndex::new(recording, config.min_lane_run_frames);
    let mut stats = ExtractionStats::default();
    let mut cases = Vec::new();

    for (centre_ti, centre_track) in recording.tracks.iter().enumerate() {
        let (Some(first), Some(last)) = (centre_track.first_frame(), centre_track.last_frame()) else {
            continue;
        };
        let mut start = first;
        while start + span <= last {
            if centre_track.covers(start..=start + span) {
                stats.candidates += 1;
                if let Some(case) = build_case(&index, centre_ti, start, step, config, &mut stats) {
                    cases.push(case);
                }
            }
            start += stride;
        }
    }
    Ok((cases, stats))
}

/// Extracts the cases of several recordings and sums their statistics.
pub fn extract_cases(
    recordings: &[Recording],
    config: &SceneConfig,
) -> Result<(Vec<SceneCase>, ExtractionStats), SceneError> {
    let mut all = Vec::new();
    let mut stats = ExtractionStats::default();
    for recording in recordings {
        let (cases, s) = extract_recording_cases(recording, config)?;
        all.extend(cases);
        stats.merge(&s);
    }
    Ok((all, stats))
}

/// Builds one case, or records why it is rejected.
fn build_case(
    index: &RecordingIndex<'_>,
    centre_ti: usize,
    start_frame: i64,
    step: i64,
    config: &SceneConfig,
    stats: &mut ExtractionStats,
) -> Option<SceneCase> {
    let centre_track = index.track(centre_ti);
    let end_frame = start_frame + step * (CASE_STEPS as i64 - 1);
    let current_frame = start_frame + step * CURRENT_STEP as i64;
    let first_pi = centre_track.points.partition_point(|p| p.frame < start_frame);
    let last_pi = centre_track.points.partition_point(|p| p.frame <= end_frame);
    let span_points = &centre_track.points[first_pi..last_pi];
    let span_lanes = &index.debounced[centre_ti][first_pi..last_pi];

    let (start_lane, label, lane_change_step) =
        match classify_centre(span_points, span_lanes, current_frame, start_frame, step) {
            CentreLanes::Valid { start_lane, label, lane_change_step } => (start_lane, label, lane_change_step),
            CentreLanes::OutsideMainline => {
                stats.rejected_lane_outside_mainline += 1;
                return None;
            }
            CentreLanes::HistoryChange => {
                stats.rejected_history_lane_change += 1;
                return None;
            }
            CentreLanes::MultipleChanges => {
                stats.rejected_multiple_lane_changes += 1;
                return None;
            }
        };
    let margin = (config.lane_change_margin_s / index.recording.sample_period_s).round() as i64;
    let before = centre_track.points.partition_point(|p| p.frame < start_frame - margin);
    let after = if label == Manoeuvre::LaneKeeping {
        centre_track.points.partition_point(|p| p.frame <= end_frame + margin)
    } else {
        last_pi
    };
    // Raw lanes here: a crossing in the last frames of a track is a run too
    // short to survive debouncing, but it is still a crossing.
    let points = &centre_track.points;
    if points[before..first_pi].iter().chain(&points[last_pi..after]).any(|p| p.lane != Some(start_lane)) {
        stats.rejected_near_lane_change += 1;
        return None;
    }

    let step_frames: Vec<i64> = (0..CASE_STEPS as i64).map(|k| start_frame + k * step).collect();
    let centre_points: Vec<&TrackPoint> = step_frames.iter().filter_map(|&f| centre_track.point_at(f)).collect();
    if centre_points.len() != CASE_STEPS {
        // Unreachable after `covers`, kept so a broken invariant cannot index out of bounds.
        return None;
    }
    let centre_now = centre_points[CURRENT_STEP];
    let chosen = select_neighbours(index, centre_ti, centre_now, start_lane, config.max_neighbour_distance_m);

    // Samples of each chosen neighbour at every step, when it has all of them.
    let mut neighbour_points: [Option<Vec<&TrackPoint>>; NUM_SURROUNDING] = Default::default();
    let mut partial = 0;
    for (slot, ti) in chosen.iter().enumerate() {
        let Some(ti) = *ti else { continue };
        let track = index.track(ti);
        let points: Vec<&TrackPoint> = step_frames.iter().filter_map(|&f| track.point_at(f)).collect();
        if points.len() == CASE_STEPS {
            neighbour_points[slot] = Some(points);
        } else {
            partial += 1;
            if slot == Neighbour::Leader.index() {
                stats.rejected_no_leader += 1;
                return None;
            }
        }
    }
    if neighbour_points[Neighbour::Leader.index()].is_none() {
        stats.rejected_no_leader += 1;
        return None;
    }
    if partial > 0 && config.partial_neighbour == PartialNeighbourPolicy::DropCase {
        stats.rejected_partial_neighbour += 1;
        return None;
    }

    // Surrounding cars must keep the lane they had at `t`.
    let mut surrounding_lane_change = false;
    for (slot, ti) in chosen.iter().enumerate() {
        let (Some(ti), Some(_)) = (*ti, &neighbour_points[slot]) else {
            continue;
        };
        let lane_now = index.lane_at(ti, current_frame).flatten();
        let track = index.track(ti);
        let first = track.points.partition_point(|p| p.frame < start_frame);
        let last = track.points.partition_point(|p| p.frame <= end_frame);
        if index.debounced[ti][first..last].iter().any(|&l| l != lane_now) {
            surrounding_lane_change = true;
        }
    }
    if surrounding_lane_change && config.drop_surrounding_lane_changes {
        stats.rejected_surrounding_lane_change += 1;
        return None;
    }
    let present: [bool; NUM_SURROUNDING] = std::array::from_fn(|i| neighbour_points[i].is_some());
    if config.require_all_neighbours && present.iter().any(|p| !p) {
        stats.rejected_incomplete_scene += 1;
        return None;
    }

    let lane_centre_d_m = index.lane_centres.get(&start_lane).copied().unwrap_or(centre_points[0].d_m);
    let mut states = Vec::with_capacity(CASE_STEPS * STATE_DIM);
    let mut positions = Vec::with_capacity(CASE_STEPS);
    for k in 0..CASE_STEPS {
        let c = centre_points[k];
        let mut state = [0.0f32; STATE_DIM];
        state[STATE_CENTRE_VELOCITY] = c.speed_mps as f32;
        state[STATE_CENTRE_LATERAL_OFFSET] = (c.d_m - lane_centre_d_m) as f32;
        let mut surrounding = [None; NUM_SURROUNDING];
        for slot in 0..NUM_SURROUNDING {
            match &neighbour_points[slot] {
                Some(points) => {
                    let p = points[k];
                    state[STATE_REL_S[slot]] = (p.s_m - c.s_m) as f32;
                    state[STATE_REL_D[slot]] = (p.d_m - c.d_m) as f32;
                    state[STATE_SURROUNDING_VELOCITY[slot]] = p.speed_mps as f32;
                    state[STATE_PRESENT[slot]] = 1.0;
                    surrounding[slot] = Some(CarPosition { s_m: p.s_m, d_m: p.d_m });
                }
                None => write_absent(&mut state, slot, c.speed_mps as f32),
            }
        }
        states.extend_from_slice(&state);
        positions.push(ScenePositions { centre: CarPosition { s_m: c.s_m, d_m: c.d_m }, surrounding });
    }

    stats.accepted += 1;
    stats.absent_slots_partial += partial;
    stats.absent_slots_no_car += chosen.iter().filter(|c| c.is_none()).count();
    if present.iter().all(|&p| p) {
        stats.full_scenes += 1;
    }
    Some(SceneCase {
        recording: index.recording.name.clone(),
        centre_vehicle_id: centre_track.vehicle_id,
        start_frame,
        frames_per_step: step,
        label,
        lane_change_step,
        start_lane,
        lane_centre_d_m,
        neighbour_ids: chosen.map(|c| c.map(|ti| index.track(ti).vehicle_id)),
        present,
        surrounding_lane_change,
        states,
        positions,
    })
}

/// Absolute road positions of every car along a state trajectory
/// (`[T, STATE_DIM]` row-major), given the centre car's absolute position at the
/// first state. The centre's `s` integrates its velocity with the trapezoidal
/// rule (the same rule as the update), its `d` follows the lateral offset;
/// surrounding cars are the centre plus their relative position, `None` when absent.
pub fn absolute_positions(
    states: &[f32],
    centre_start: CarPosition,
    step_period_s: f64,
) -> Result<Vec<ScenePositions>, SceneError> {
    if states.is_empty() || !states.len().is_multiple_of(STATE_DIM) {
        return Err(SceneError::BadStateLength(states.len()));
    }
    let mut out = Vec::with_capacity(states.len() / STATE_DIM);
    let lateral_start = f64::from(states[STATE_CENTRE_LATERAL_OFFSET]);
    let mut centre_s = centre_start.s_m;
    let mut previous: Option<&[f32]> = None;
    for state in states.chunks_exact(STATE_DIM) {
        if let Some(prev) = previous {
            centre_s += 0.5 * step_period_s * f64::from(prev[STATE_CENTRE_VELOCITY] + state[STATE_CENTRE_VELOCITY]);
        }
        let centre = CarPosition {
            s_m: centre_s,
            d_m: centre_start.d_m + f64::from(state[STATE_CENTRE_LATERAL_OFFSET]) - lateral_start,
        };
        let surrounding = std::array::from_fn(|slot| {
            (state[STATE_PRESENT[slot]] > 0.5).then(|| CarPosition {
                s_m: centre.s_m + f64::from(state[STATE_REL_S[slot]]),
                d_m: centre.d_m + f64::from(state[STATE_REL_D[slot]]),
            })
        });
        out.push(ScenePositions { centre, surrounding });
        previous = Some(state);
    }
    Ok(out)
}

/// Training examples from cases: one per prediction step. For each case and each
/// `t` in `CURRENT_STEP..CASE_STEPS - 1`, the window is the `history_len` states
/// ending at `t` (true states, also inside the future part) and the action is the
/// one taken at `t`. `history_len` must be in `1..=HISTORY_STEPS`.
pub fn to_windowed(cases: &[SceneCase], history_len: usize) -> Result<WindowedDataset, SceneError> {
    if !(1..=HISTORY_STEPS).contains(&history_len) {
        return Err(SceneError::InvalidConfig("history_len must be in 1..=HISTORY_STEPS"));
    }
    let mut data = WindowedDataset::new(STATE_DIM, ACTION_DIM, history_len);
    for case in cases {
        for t in CURRENT_STEP..CASE_STEPS - 1 {
            let window = &case.states[(t + 1 - history_len) * STATE_DIM..(t + 1) * STATE_DIM];
            data.push(window, &case.action(t));
        }
    }
    Ok(data)
}

/// Sampling weights for the examples [`to_windowed`] makes of `cases`: every
/// window of a lane-change case gets `lane_change_weight`, of a lane-keeping
/// case 1.
pub fn lane_change_weights(cases: &[SceneCase], lane_change_weight: f32) -> Vec<f32> {
    let per_case = CASE_STEPS - 1 - CURRENT_STEP;
    cases
        .iter()
        .flat_map(|case| {
            let w = if case.label == Manoeuvre::LaneKeeping { 1.0 } else { lane_change_weight };
            std::iter::repeat_n(w, per_case)
        })
        .collect()
}

/// Cases split by recording (window): a recording's cases are all in one side.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSplit {
    /// Training cases.
    pub train: Vec<SceneCase>,
    /// Test cases.
    pub test: Vec<SceneCase>,
    /// Names of the recordings in the training split (sorted).
    pub train_recordings: Vec<String>,
    /// Names of the recordings in the test split (sorted).
    pub test_recordings: Vec<String>,
}

impl SceneSplit {
    /// Label counts of the training split.
    pub fn train_counts(&self) -> LabelCounts {
        LabelCounts::of(&self.train)
    }

    /// Label counts of the test split.
    pub fn test_counts(&self) -> LabelCounts {
        LabelCounts::of(&self.test)
    }
}

/// Number of seeded shuffles tried by [`split_by_recording`].
const SPLIT_TRIALS: usize = 64;

/// Splits cases into train and test by recording.
///
/// Recordings are shuffled with `StdRng::seed_from_u64(seed)` and filled greedily
/// into the test side while that brings the test share of cases closer to
/// `test_fraction`. [`SPLIT_TRIALS`] shuffles are drawn from the same generator and
/// the one whose test shares of all cases and of lane-change cases are jointly
/// closest to `test_fraction` is kept, so rare lane changes are not all on one side.
/// With two or more recordings both sides get at least one.
pub fn split_by_recording(cases: Vec<SceneCase>, test_fraction: f64, seed: u64) -> Result<SceneSplit, SceneError> {
    if !(test_fraction.is_finite() && test_fraction > 0.0 && test_fraction < 1.0) {
        return Err(SceneError::InvalidConfig("test_fraction must be in (0, 1)"));
    }
    let mut per_recording: BTreeMap<String, LabelCounts> = BTreeMap::new();
    for case in &cases {
        per_recording.entry(case.recording.clone()).or_default().add(case.label);
    }
    let names: Vec<String> = per_recording.keys().cloned().collect();
    let total = cases.len() as f64;
    let total_lc = per_recording.values().map(|c| c.lane_changes()).sum::<usize>() as f64;
    let mut rng = StdRng::seed_from_u64(seed);
    let mut best: Option<(f64, Vec<String>)> = None;
    for _ in 0..SPLIT_TRIALS {
        let mut order = names.clone();
        order.shuffle(&mut rng);
        let target = test_fraction * total;
        let mut test_names = Vec::new();
        let mut test_cases = 0.0;
        let mut test_lc = 0.0;
        for name in &order {
            let counts = per_recording[name];
            let n = counts.total() as f64;
            if (test_cases + n - target).abs() < (test_cases - target).abs() {
                test_names.push(name.clone());
                test_cases += n;
                test_lc += counts.lane_changes() as f64;
            }
        }
        if test_names.is_empty() && order.len() >= 2 {
            let counts = per_recording[&order[0]];
            test_names.push(order[0].clone());
            test_cases += counts.total() as f64;
            test_lc += counts.lane_changes() as f64;
        }
        if test_names.len() == order.len() && order.len() >= 2 {
            // Everything in test: not a split, skip this shuffle.
            continue;
        }
        let share = |part: f64, whole: f64| {
            if whole > 0.0 { part / whole } else { test_fraction }
        };
        let score = (share(test_cases, total) - test_fraction).abs() + (share(test_lc, total_lc) - test_fraction).abs();
        if best.as_ref().is_none_or(|(b, _)| score < *b) {
            best = Some((score, test_names));
        }
    }
    let mut test_recordings = best.map(|(_, names)| names).unwrap_or_default();
    test_recordings.sort();
    let (test, train): (Vec<_>, Vec<_>) =
        cases.into_iter().partition(|c| test_recordings.binary_search(&c.recording).is_ok());
    let train_recordings = names.into_iter().filter(|n| test_recordings.binary_search(n).is_err()).collect();
    Ok(SceneSplit { train, test, train_recordings, test_recordings })
}

/// Assigns the recordings that hold cases to `folds` cross-validation folds.
///
/// Recordings are shuffled with `StdRng::seed_from_u64(seed)`, then taken in
/// order of decreasing lane-change count (the shuffle breaks ties) and each is
/// given to the fold with the fewest lane changes so far, then the fewest cases,
/// so the rare lane changes spread over the folds as evenly as whole recordings
/// allow. Returns each fold's recording names, sorted; every fold gets at least one.
pub fn fold_recordings(cases: &[SceneCase], folds: usize, seed: u64) -> Result<Vec<Vec<String>>, SceneError> {
    let mut per_recording: BTreeMap<String, LabelCounts> = BTreeMap::new();
    for case in cases {
        per_recording.entry(case.recording.clone()).or_default().add(case.label);
    }
    if folds < 2 || folds > per_recording.len() {
        return Err(SceneError::InvalidConfig("cross-validation needs 2 to (recordings with cases) folds"));
    }
    let mut order: Vec<(String, LabelCounts)> = per_recording.into_iter().collect();
    order.shuffle(&mut StdRng::seed_from_u64(seed));
    order.sort_by_key(|(_, counts)| std::cmp::Reverse(counts.lane_changes()));
    let mut assigned: Vec<(Vec<String>, usize, usize)> = vec![(Vec::new(), 0, 0); folds];
    for (name, counts) in order {
        // An empty fold first, so every fold holds a recording.
        let target = (0..folds)
            .min_by_key(|&f| {
                let (names, lc, n) = &assigned[f];
                (!names.is_empty(), *lc, *n, f)
            })
            .unwrap_or(0);
        let fold = &mut assigned[target];
        fold.0.push(name);
        fold.1 += counts.lane_changes();
        fold.2 += counts.total();
    }
    Ok(assigned
        .into_iter()
        .map(|(mut names, _, _)| {
            names.sort();
            names
        })
        .collect())
}

/// The cross-validation split whose test side is fold `index` (0-based) of
/// [`fold_recordings`]; the other folds are the training side.
pub fn split_fold(cases: Vec<SceneCase>, folds: usize, index: usize, seed: u64) -> Result<SceneSplit, SceneError> {
    let assignment = fold_recordings(&cases, folds, seed)?;
    let Some(test_recordings) = assignment.get(index).cloned() else {
        return Err(SceneError::InvalidConfig("the cross-validation fold index must be below the fold count"));
    };
    let mut train_recordings: Vec<String> =
        assignment.into_iter().enumerate().filter(|&(i, _)| i != index).flat_map(|(_, names)| names).collect();
    train_recordings.sort();
    let (test, train): (Vec<_>, Vec<_>) =
        cases.into_iter().partition(|c| test_recordings.binary_search(&c.recording).is_ok());
    Ok(SceneSplit { train, test, train_recordings, test_recordings })
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::DynamicSystem;
    use proptest::prelude::*;

    const PERIOD_S: f64 = 0.1;
    const LANE_W: f64 = 3.7;

    fn lane_centre(lane: u8) -> f64 {
        (f64::from(lane) - 0.5) * LANE_W
    }

    fn lane_of(d: f64) -> u8 {
        (d / LANE_W).floor() as u8 + 1
    }

    /// A synthetic car: constant acceleration from `s0`/`v0`, optional cosine lane
    /// change between two frames.
    #[derive(Clone, Copy)]
    struct Car {
        id: u64,
        lane: u8,
        s0: f64,
        v0: f64,
        a: f64,
        frames: (i64, i64),
        lane_change: Option<(u8, i64, i64)>,
    }

    impl Car {
        fn s(&self, frame: i64) -> f64 {
            let t = frame as f64 * PERIOD_S;
            self.s0 + self.v0 * t + 0.5 * self.a * t * t
        }

        fn v(&self, frame: i64) -> f64 {
            self.v0 + self.a * frame as f64 * PERIOD_S
        }

        fn d(&self, frame: i64) -> f64 {
            let from = lane_centre(self.lane);
            match self.lane_change {
                Some((to, f0, f1)) if frame >= f0 => {
                    let u = ((frame - f0) as f64 / (f1 - f0) as f64).min(1.0);
                    from + (lane_centre(to) - from) * 0.5 * (1.0 - (std::f64::consts::PI * u).cos())
                }
                _ => from,
            }
        }

        fn track(&self) -> VehicleTrack {
            VehicleTrack {
                vehicle_id: self.id,
                length_m: 4.5,
                width_m: 1.8,
                points: (self.frames.0..=self.frames.1)
                    .map(|f| TrackPoint {
                        frame: f,
                        s_m: self.s(f),
                        d_m: self.d(f),
                        lane: Some(lane_of(self.d(f))),
                        speed_mps: self.v(f),
                        accel_mps2: self.a,
                    })
                    .collect(),
            }
        }
    }

    fn car(id: u64, lane: u8, s0: f64, v0: f64) -> Car {
        Car { id, lane, s0, v0, a: 0.0, frames: (0, 100), lane_change: None }
    }

    /// Centre car 1 in lane 2 changes to lane 1 over frames 60..80 (lane index
    /// switches at frame 71). Car 7 (right ahead) is only seen until frame 50.
    fn synthetic_cars() -> Vec<Car> {
        vec![
            Car { a: 0.5, lane_change: Some((1, 60, 81)), ..car(1, 2, 0.0, 20.0) },
            Car { a: -0.3, ..car(2, 2, 30.0, 19.0) },
            car(3, 1, -5.0, 21.0),
            Car { a: 0.2, ..car(4, 1, 25.0, 20.5) },
            car(5, 3, 3.0, 18.0),
            car(6, 3, -20.0, 18.0),
            Car { frames: (0, 50), ..car(7, 3, 40.0, 22.0) },
            car(8, 2, -15.0, 20.0),
        ]
    }

    fn recording(cars: &[Car]) -> Recording {
        Recording { name: "synthetic".into(), sample_period_s: PERIOD_S, tracks: cars.iter().map(Car::track).collect() }
    }

    fn cases_of(cars: &[Car], config: &SceneConfig) -> (Vec<SceneCase>, ExtractionStats) {
        extract_recording_cases(&recording(cars), config).unwrap()
    }

    fn centre_cases(cases: &[SceneCase]) -> Vec<&SceneCase> {
        cases.iter().filter(|c| c.centre_vehicle_id == 1).collect()
    }

    #[test]
    fn debouncing_absorbs_short_runs() {
        let lanes: Vec<Option<u8>> =
            [vec![Some(2); 3], vec![Some(1); 10], vec![Some(2); 3], vec![Some(1); 6], vec![None; 2], vec![Some(2); 5]]
                .concat();
        let points: Vec<TrackPoint> = lanes
            .iter()
            .enumerate()
            .map(|(i, &lane)| TrackPoint { frame: i as i64, s_m: 0.0, d_m: 0.0, lane, speed_mps: 0.0, accel_mps2: 0.0 })
            .collect();
        let expected: Vec<Option<u8>> = [vec![Some(1); 24], vec![Some(2); 5]].concat();
        assert_eq!(debounced_lanes(&points, 5), expected);
        assert_eq!(debounced_lanes(&points, 1), lanes);
        assert_eq!(debounced_lanes(&points[..3], 5), lanes[..3].to_vec());
    }

    #[test]
    fn synthetic_scene_has_the_right_cars_flags_and_labels() {
        // The lane keeping case at frame 0 ends 3 frames before the lane index
        // switches: the default 2-s margin rejects it.
        let (cases, stats) = cases_of(&synthetic_cars(), &SceneConfig::default());
        let starts: Vec<i64> = centre_cases(&cases).iter().map(|c| c.start_frame).collect();
        assert_eq!(starts, vec![10, 20, 30]);
        assert_eq!(stats.rejected_near_lane_change, 1);
        let no_margin = SceneConfig { lane_change_margin_s: 0.0, ..SceneConfig::default() };
        let (cases, stats) = cases_of(&synthetic_cars(), &no_margin);
        let centre = centre_cases(&cases);
        let starts: Vec<(i64, Manoeuvre, Option<usize>)> =
            centre.iter().map(|c| (c.start_frame, c.label, c.lane_change_step)).collect();
        assert_eq!(
            starts,
            vec![
                (0, Manoeuvre::LaneKeeping, None),
                (10, Manoeuvre::LaneChangeLeft, Some(31)),
                (20, Manoeuvre::LaneChangeLeft, Some(26)),
                (30, Manoeuvre::LaneChangeLeft, Some(21)),
            ]
        );
        for case in &centre {
            assert_eq!(case.start_lane, 2);
            assert_eq!(case.neighbour_ids, [Some(2), Some(3), Some(4), Some(5), Some(7)], "start {}", case.start_frame);
            assert_eq!(case.present, [true, true, true, true, false]);
            assert!(!case.surrounding_lane_change);
            assert!((case.lane_centre_d_m - lane_centre(2)).abs() < 1e-9);
        }
        assert!(stats.absent_slots_partial >= 4);

        // States against the analytic truth, at every step of the second case.
        let cars = synthetic_cars();
        let case = centre[1];
        for k in 0..CASE_STEPS {
            let frame = case.start_frame + 2 * k as i64;
            let x = case.state(k);
            let c = &cars[0];
            for (slot, other) in [(0, &cars[1]), (1, &cars[2]), (2, &cars[3]), (3, &cars[4])] {
                assert!((f64::from(x[STATE_REL_S[slot]]) - (other.s(frame) - c.s(frame))).abs() < 1e-4);
                assert!((f64::from(x[STATE_REL_D[slot]]) - (other.d(frame) - c.d(frame))).abs() < 1e-4);
                assert!((f64::from(x[STATE_SURROUNDING_VELOCITY[slot]]) - other.v(frame)).abs() < 1e-4);
                assert_eq!(x[STATE_PRESENT[slot]], 1.0);
            }
            assert_eq!(x[STATE_PRESENT[4]], 0.0);
            assert_eq!(x[STATE_REL_S[4]], ABSENT_REL_S_M);
            assert_eq!(x[STATE_REL_D[4]], NOMINAL_LANE_WIDTH_M);
            assert_eq!(x[STATE_SURROUNDING_VELOCITY[4]], x[STATE_CENTRE_VELOCITY]);
            assert!((f64::from(x[STATE_CENTRE_VELOCITY]) - c.v(frame)).abs() < 1e-4);
            let pos = case.positions[k];
            assert!((pos.centre.s_m - c.s(frame)).abs() < 1e-9);
            assert!(pos.surrounding[4].is_none());
        }
        // The lane change (complete by frame 81) shows as the lateral offset
        // growing by one lane to the left.
        let case = centre[3];
        let last = case.state(CASE_STEPS - 1)[STATE_CENTRE_LATERAL_OFFSET];
        assert!(case.state(0)[STATE_CENTRE_LATERAL_OFFSET].abs() < 1e-4);
        assert!((f64::from(last) + LANE_W).abs() < 1e-3, "offset {last}");
    }

    #[test]
    fn update_reproduces_true_next_states() {
        let (cases, _) = cases_of(&synthetic_cars(), &SceneConfig::default());
        let system = HighwayScene::new();
        // Only the centre car 1 cases: elsewhere car 1 is a neighbour that drifts
        // laterally before its lane index switches, which the update ignores by design.
        let cases = centre_cases(&cases);
        assert_eq!(cases.len(), 3);
        for case in cases {
            // One step at a time and a full open-loop rollout with true actions.
            let mut rolled = case.state(0).to_vec();
            for k in 0..CASE_STEPS - 1 {
                let mut next = vec![0.0; STATE_DIM];
                system.apply_action(case.state(k), &case.action(k), &mut next);
                let mut next_rolled = vec![0.0; STATE_DIM];
                system.apply_action(&rolled, &case.action(k), &mut next_rolled);
                for i in 0..STATE_DIM {
                    let truth = case.state(k + 1)[i];
                    assert!((next[i] - truth).abs() < 1e-3, "step {k} comp {i}: {} vs {truth}", next[i]);
                    assert!((next_rolled[i] - truth).abs() < 5e-3, "rollout step {k} comp {i}");
                }
                rolled = next_rolled;
            }
        }
    }

    #[test]
    fn absolute_positions_recover_road_coordinates() {
        let (cases, _) = cases_of(&synthetic_cars(), &SceneConfig::default());
        let case = centre_cases(&cases)[1];
        let recovered = absolute_positions(&case.states, case.positions[0].centre, STEP_PERIOD_S).unwrap();
        assert_eq!(recovered.len(), CASE_STEPS);
        for (got, truth) in recovered.iter().zip(&case.positions) {
            assert!((got.centre.s_m - truth.centre.s_m).abs() < 1e-3);
            assert!((got.centre.d_m - truth.centre.d_m).abs() < 1e-4);
            for slot in 0..NUM_SURROUNDING {
                match (got.surrounding[slot], truth.surrounding[slot]) {
                    (Some(g), Some(t)) => {
                        assert!((g.s_m - t.s_m).abs() < 1e-3 && (g.d_m - t.d_m).abs() < 1e-3)
                    }
                    (None, None) => {}
                    other => panic!("presence mismatch in slot {slot}: {other:?}"),
                }
            }
        }
        assert!(absolute_positions(&case.states[..5], case.positions[0].centre, 0.2).is_err());
    }

    #[test]
    fn surrounding_lane_changes_and_partial_neighbours_follow_the_policy() {
        let mut cars = synthetic_cars();
        cars[2].lane_change = Some((2, 20, 40)); // left alongside moves into the centre's lane
        let (cases, stats) = cases_of(&cars, &SceneConfig::default());
        // Cases starting at 0 and 10 choose car 3 at t and are dropped; later it is
        // behind the centre in its lane and car 4 becomes the left alongside car.
        let starts: Vec<i64> = centre_cases(&cases).iter().map(|c| c.start_frame).collect();
        assert_eq!(starts, vec![20, 30]);
        assert!(centre_cases(&cases).iter().all(|c| c.neighbour_ids[1] == Some(4)));
        assert!(stats.rejected_surrounding_lane_change > 0);
        let keep = SceneConfig { drop_surrounding_lane_changes: false, ..SceneConfig::default() };
        let (kept, _) = cases_of(&cars, &keep);
        assert!(kept.iter().any(|c| c.surrounding_lane_change));

        let drop_partial =
            SceneConfig { partial_neighbour: PartialNeighbourPolicy::DropCase, ..SceneConfig::default() };
        let (cases, stats) = cases_of(&synthetic_cars(), &drop_partial);
        assert!(centre_cases(&cases).iter().all(|c| c.present.iter().all(|&p| p)));
        assert!(stats.rejected_partial_neighbour > 0);
    }

    #[test]
    fn missing_leader_and_edge_lanes() {
        // Without car 2 the centre's leader is gone: no case for the centre car.
        let cars: Vec<Car> = synthetic_cars().into_iter().filter(|c| c.id != 2).collect();
        let (cases, stats) = cases_of(&cars, &SceneConfig::default());
        assert!(centre_cases(&cases).is_empty());
        assert!(stats.rejected_no_leader > 0);
        // Car 3 in lane 1 with car 4 ahead: no left lane, so left slots are absent placeholders.
        let (cases, _) = cases_of(&synthetic_cars(), &SceneConfig::default());
        let edge = cases.iter().find(|c| c.centre_vehicle_id == 3).unwrap();
        assert_eq!(edge.neighbour_ids[0], Some(4));
        assert_eq!(edge.neighbour_ids[1], None);
        assert!(!edge.present[1] && !edge.present[2]);
        assert_eq!(edge.state(0)[STATE_REL_D[1]], -NOMINAL_LANE_WIDTH_M);
    }

    #[test]
    fn bad_sample_period_is_an_error() {
        let mut rec = recording(&synthetic_cars());
        rec.sample_period_s = 0.15;
        assert!(matches!(
            extract_recording_cases(&rec, &SceneConfig::default()),
            Err(SceneError::IncompatibleSamplePeriod { .. })
        ));
        rec.sample_period_s = 0.1;
        rec.tracks[0].points[3].frame = 2;
        assert!(matches!(
            extract_recording_cases(&rec, &SceneConfig::default()),
            Err(SceneError::InvalidRecording { .. })
        ));
    }

    #[test]
    fn windowed_dataset_has_one_example_per_prediction_step() {
        let (cases, _) = cases_of(&synthetic_cars(), &SceneConfig::default());
        let data = to_windowed(&cases, HISTORY_STEPS).unwrap();
        assert_eq!(data.len(), cases.len() * FUTURE_STEPS);
        assert_eq!((data.state_dim, data.action_dim), (STATE_DIM, ACTION_DIM));
        // Example 3 of case 1: window of states 3..=12, action = values of state 13.
        let ex = FUTURE_STEPS + 3;
        assert_eq!(data.history(ex), &cases[1].states[3 * STATE_DIM..13 * STATE_DIM]);
        let next = cases[1].state(13);
        assert_eq!(data.action(ex)[ACTION_CENTRE_VELOCITY], next[STATE_CENTRE_VELOCITY]);
        assert_eq!(data.action(ex)[ACTION_SURROUNDING_VELOCITY[2]], next[STATE_SURROUNDING_VELOCITY[2]]);
        let short = to_windowed(&cases, 3).unwrap();
        assert_eq!(short.len(), data.len());
        assert!(to_windowed(&cases, 0).is_err());
        assert!(to_windowed(&cases, HISTORY_STEPS + 1).is_err());
    }

    #[test]
    fn lane_change_weights_follow_each_windows_case() {
        let (mut cases, _) = cases_of(&synthetic_cars(), &SceneConfig::default());
        assert!(cases.len() >= 2);
        cases[0].label = Manoeuvre::LaneKeeping;
        cases[1].label = Manoeuvre::LaneChangeRight;
        let data = to_windowed(&cases, HISTORY_STEPS).unwrap();
        let weights = lane_change_weights(&cases, 4.0);
        assert_eq!(weights.len(), data.len());
        assert!(weights[..FUTURE_STEPS].iter().all(|&w| w == 1.0));
        assert!(weights[FUTURE_STEPS..2 * FUTURE_STEPS].iter().all(|&w| w == 4.0));
    }

    fn fake_case(recording: &str, label: Manoeuvre) -> SceneCase {
        SceneCase {
            recording: recording.into(),
            centre_vehicle_id: 1,
            start_frame: 0,
            frames_per_step: 2,
            label,
            lane_change_step: None,
            start_lane: 2,
            lane_centre_d_m: 0.0,
            neighbour_ids: [None; NUM_SURROUNDING],
            present: [false; NUM_SURROUNDING],
            surrounding_lane_change: false,
            states: vec![0.0; CASE_STEPS * STATE_DIM],
            positions: Vec::new(),
        }
    }

    #[test]
    fn split_keeps_recordings_whole_and_is_seeded() {
        let mut cases = Vec::new();
        for r in 0..22 {
            for i in 0..(5 + (r * 7) % 13) {
                let label = match (r + i) % 9 {
                    0 => Manoeuvre::LaneChangeLeft,
                    1 => Manoeuvre::LaneChangeRight,
                    _ => Manoeuvre::LaneKeeping,
                };
                cases.push(fake_case(&format!("rec-{r}"), label));
            }
        }
        let total = cases.len();
        let split = split_by_recording(cases.clone(), 0.2, 42).unwrap();
        assert_eq!(split.train.len() + split.test.len(), total);
        for case in &split.test {
            assert!(split.test_recordings.contains(&case.recording));
            assert!(!split.train_recordings.contains(&case.recording));
        }
        for case in &split.train {
            assert!(split.train_recordings.contains(&case.recording));
        }
        let share = split.test.len() as f64 / total as f64;
        assert!((0.15..0.25).contains(&share), "test share {share}");
        let lc_share = split.test_counts().lane_changes() as f64
            / (split.test_counts().lane_changes() + split.train_counts().lane_changes()) as f64;
        assert!((0.1..0.3).contains(&lc_share), "lane-change test share {lc_share}");
        assert_eq!(split, split_by_recording(cases.clone(), 0.2, 42).unwrap());
        assert_ne!(split.test_recordings, split_by_recording(cases.clone(), 0.2, 7).unwrap().test_recordings);
        assert!(split_by_recording(cases, 1.0, 1).is_err());
    }

    #[test]
    fn folds_partition_the_recordings_and_spread_the_lane_changes() {
        let mut cases = Vec::new();
        for r in 0..18 {
            for i in 0..(5 + (r * 7) % 13) {
                let label = match (r * 3 + i) % 11 {
                    0 if r % 3 != 0 => Manoeuvre::LaneChangeLeft,
                    1 if r % 2 == 0 => Manoeuvre::LaneChangeRight,
                    _ => Manoeuvre::LaneKeeping,
                };
                cases.push(fake_case(&format!("rec-{r}"), label));
            }
        }
        let folds = fold_recordings(&cases, 5, 2019).unwrap();
        assert_eq!(folds.len(), 5);
        let mut all: Vec<String> = folds.iter().flatten().cloned().collect();
        all.sort();
        let before = all.len();
        all.dedup();
        assert_eq!(all.len(), before, "a recording in two folds");
        assert_eq!(all.len(), 18);
        let lane_changes: Vec<usize> = folds
            .iter()
            .map(|names| {
                cases.iter().filter(|c| names.contains(&c.recording) && c.label != Manoeuvre::LaneKeeping).count()
            })
            .collect();
        let (lo, hi) = (lane_changes.iter().min().unwrap(), lane_changes.iter().max().unwrap());
        let largest = cases
            .iter()
            .map(|c| &c.recording)
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .map(|r| cases.iter().filter(|c| &c.recording == r && c.label != Manoeuvre::LaneKeeping).count())
            .max()
            .unwrap();
        assert!(hi - lo <= largest, "lane changes per fold {lane_changes:?}");
        assert_eq!(folds, fold_recordings(&cases, 5, 2019).unwrap());

        let mut tested = 0;
        for (index, fold) in folds.iter().enumerate() {
            let split = split_fold(cases.clone(), 5, index, 2019).unwrap();
            assert_eq!(&split.test_recordings, fold);
            assert_eq!(split.train.len() + split.test.len(), cases.len());
            assert!(split.train.iter().all(|c| !split.test_recordings.contains(&c.recording)));
            tested += split.test.len();
        }
        assert_eq!(tested, cases.len(), "every case is tested exactly once");
        assert!(split_fold(cases.clone(), 5, 5, 2019).is_err());
        assert!(fold_recordings(&cases, 1, 2019).is_err());
        assert!(fold_recordings(&cases, 19, 2019).is_err());
    }

    /// The real CommonRoad US-101 windows, or `None` (with a note) when the CSV is
    /// not on this machine. `GANTRACK_NGSIM_CSV` overrides the path.
    fn real_recordings() -> Option<Vec<Recording>> {
        let path = std::env::var("GANTRACK_NGSIM_CSV")
            .unwrap_or_else(|_| "/work/shared/data/ngsim/us101_commonroad_tracks.csv".into());
        if !std::path::Path::new(&path).exists() {
            eprintln!("skipping real-data scene test: {path} not found");
            return None;
        }
        Some(super::super::commonroad::load_commonroad_csv(&path).unwrap())
    }

    /// One-step and open-loop errors of the update function against the true states.
    #[derive(Default)]
    struct Consistency {
        one_step_rel_s: Vec<f64>,
        one_step_rel_d: Vec<f64>,
        rollout_rel_s: Vec<f64>,
        rollout_centre_s: Vec<f64>,
    }

    impl Consistency {
        fn measure(cases: &[SceneCase]) -> Self {
            let system = HighwayScene::new();
            let mut out = Self::default();
            let mut next = [0.0f32; STATE_DIM];
            for case in cases {
                for k in 0..CASE_STEPS - 1 {
                    system.apply_action(case.state(k), &case.action(k), &mut next);
                    let truth = case.state(k + 1);
                    for slot in 0..NUM_SURROUNDING {
                        if case.present[slot] {
                            out.one_step_rel_s.push(f64::from(next[STATE_REL_S[slot]] - truth[STATE_REL_S[slot]]));
                            out.one_step_rel_d.push(f64::from(next[STATE_REL_D[slot]] - truth[STATE_REL_D[slot]]));
                        }
                    }
                }
                // Open loop over the 25 prediction steps with the true actions.
                let mut rolled = case.states[..(CURRENT_STEP + 1) * STATE_DIM].to_vec();
                for k in CURRENT_STEP..CASE_STEPS - 1 {
                    system.apply_action(&rolled[k * STATE_DIM..(k + 1) * STATE_DIM], &case.action(k), &mut next);
                    rolled.extend_from_slice(&next);
                }
                let last = &rolled[(CASE_STEPS - 1) * STATE_DIM..];
                let truth = case.state(CASE_STEPS - 1);
                for slot in 0..NUM_SURROUNDING {
                    if case.present[slot] {
                        out.rollout_rel_s.push(f64::from(last[STATE_REL_S[slot]] - truth[STATE_REL_S[slot]]));
                    }
                }
                let recovered = absolute_positions(
                    &rolled[CURRENT_STEP * STATE_DIM..],
                    case.positions[CURRENT_STEP].centre,
                    STEP_PERIOD_S,
                )
                .unwrap();
                out.rollout_centre_s
                    .push(recovered[FUTURE_STEPS].centre.s_m - case.positions[CASE_STEPS - 1].centre.s_m);
            }
            out
        }

        fn rms(v: &[f64]) -> f64 {
            (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt()
        }

        fn max_abs(v: &[f64]) -> f64 {
            v.iter().fold(0.0f64, |m, e| m.max(e.abs()))
        }

        fn report(&self, what: &str) {
            eprintln!(
                "{what}: one-step rel_s rms {:.4} max {:.3} m, rel_d rms {:.4} max {:.3} m; \
                 5-s open loop rel_s rms {:.3} max {:.3} m, centre s rms {:.3} max {:.3} m",
                Self::rms(&self.one_step_rel_s),
                Self::max_abs(&self.one_step_rel_s),
                Self::rms(&self.one_step_rel_d),
                Self::max_abs(&self.one_step_rel_d),
                Self::rms(&self.rollout_rel_s),
                Self::max_abs(&self.rollout_rel_s),
                Self::rms(&self.rollout_centre_s),
                Self::max_abs(&self.rollout_centre_s),
            );
        }
    }

    #[test]
    fn real_us101_cases_counts_and_update_consistency() {
        let Some(recordings) = real_recordings() else {
            return;
        };
        assert_eq!(recordings.len(), 22);
        let config = SceneConfig::default();
        // Wall time of extracting all 22 windows (CSV already loaded), 10 runs.
        let mut times_ms = Vec::new();
        let mut extracted = None;
        for _ in 0..10 {
            let started = std::time::Instant::now();
            extracted = Some(extract_cases(&recordings, &config).unwrap());
            times_ms.push(started.elapsed().as_secs_f64() * 1e3);
        }
        let (cases, stats) = extracted.unwrap();
        times_ms.sort_by(f64::total_cmp);
        eprintln!(
            "extraction of 22 windows: min {:.2} ms, median {:.2} ms, max {:.2} ms over 10 runs",
            times_ms[0], times_ms[5], times_ms[9]
        );
        let counts = LabelCounts::of(&cases);
        eprintln!("1-s stride: {counts:?}\n{stats:?}");
        assert!(counts.lane_keeping > 0 && counts.lane_changes() > 0);
        assert_eq!(stats.accepted, cases.len());

        // Labels agree with the geometry: a lane change has crossed towards its
        // side (beyond 1 m from the start lane's centre line) by the last step; in
        // lane keeping the offset stays well inside the lane.
        let mut worst_keeping = 0.0f32;
        for case in &cases {
            let last = case.state(CASE_STEPS - 1)[STATE_CENTRE_LATERAL_OFFSET];
            let largest =
                (0..CASE_STEPS).map(|k| case.state(k)[STATE_CENTRE_LATERAL_OFFSET].abs()).fold(0.0f32, f32::max);
            let what = format!("{} vehicle {} start {}", case.recording, case.centre_vehicle_id, case.start_frame);
            match case.label {
                Manoeuvre::LaneChangeLeft => assert!(last < -1.0, "{what}: {last}"),
                Manoeuvre::LaneChangeRight => assert!(last > 1.0, "{what}: {last}"),
                Manoeuvre::LaneKeeping => {
                    worst_keeping = worst_keeping.max(largest);
                    assert!(largest < 1.6, "{what}: {largest}");
                }
            }
            for slot in 0..NUM_SURROUNDING {
                let flag = case.state(0)[STATE_PRESENT[slot]];
                assert_eq!(flag == 1.0, case.present[slot]);
                if !case.present[slot] {
                    assert_eq!(case.state(0)[STATE_REL_S[slot]], ABSENT_REL_S_M);
                } else {
                    assert!(
                        f64::from(case.state(CURRENT_STEP)[STATE_REL_S[slot]]).abs()
                            <= config.max_neighbour_distance_m + 1e-3
                    );
                }
            }
        }

        eprintln!("largest |lateral offset| in a lane keeping case: {worst_keeping:.2} m");
        let raw = Consistency::measure(&cases);
        raw.report("raw tracks");
        // The one-step update must reproduce the recorded next state closely.
        assert!(Consistency::rms(&raw.one_step_rel_s) < 0.1);

        let smoothed_recordings: Vec<Recording> = recordings
            .iter()
            .map(|r| {
                super::super::smoothing::smooth_recording(r, &super::super::smoothing::EkfConfig::default()).unwrap()
            })
            .collect();
        let (smoothed_cases, _) = extract_cases(&smoothed_recordings, &config).unwrap();
        eprintln!("EKF-smoothed tracks: {:?}", LabelCounts::of(&smoothed_cases));
        Consistency::measure(&smoothed_cases).report("EKF-smoothed tracks");

        let non_overlapping = SceneConfig { stride_s: 7.0, ..config };
        let (cases_7s, _) = extract_cases(&recordings, &non_overlapping).unwrap();
        eprintln!("7-s stride (non-overlapping): {:?}", LabelCounts::of(&cases_7s));
        let full = SceneConfig { require_all_neighbours: true, ..config };
        let (full_cases, _) = extract_cases(&recordings, &full).unwrap();
        eprintln!("1-s stride, all five neighbours present: {:?}", LabelCounts::of(&full_cases));
        let strict = SceneConfig { partial_neighbour: PartialNeighbourPolicy::DropCase, ..config };
        let (strict_cases, _) = extract_cases(&recordings, &strict).unwrap();
        eprintln!("1-s stride, partly observed neighbours drop the case: {:?}", LabelCounts::of(&strict_cases));

        let flagged = SceneConfig { drop_surrounding_lane_changes: false, ..config };
        let (flagged_cases, _) = extract_cases(&recordings, &flagged).unwrap();
        eprintln!(
            "1-s stride, surrounding lane changes kept and flagged: {:?} ({} flagged)",
            LabelCounts::of(&flagged_cases),
            flagged_cases.iter().filter(|c| c.surrounding_lane_change).count()
        );
        let split = split_by_recording(cases.clone(), 0.2, 2019).unwrap();
        eprintln!(
            "split seed 2019: train {:?} ({} windows), test {:?} ({} windows: {:?})",
            split.train_counts(),
            split.train_recordings.len(),
            split.test_counts(),
            split.test_recordings.len(),
            split.test_recordings
        );
        let train = to_windowed(&split.train, HISTORY_STEPS).unwrap();
        let test = to_windowed(&split.test, HISTORY_STEPS).unwrap();
        eprintln!("windowed examples: train {} test {}", train.len(), test.len());
        assert_eq!(train.len() + test.len(), cases.len() * FUTURE_STEPS);
    }

    proptest! {
        /// Cars with linear velocity profiles: the trapezoidal update is exact, so
        /// update(state_k, action_k) must equal the analytic state_{k+1}.
        #[test]
        fn update_is_exact_for_linear_velocity_profiles(
            s0 in proptest::collection::vec(-80.0..80.0f64, NUM_SURROUNDING),
            v0 in proptest::collection::vec(0.0..35.0f64, NUM_SURROUNDING + 1),
            acc in proptest::collection::vec(-3.0..3.0f64, NUM_SURROUNDING + 1),
            d_rel in proptest::collection::vec(-5.0..5.0f64, NUM_SURROUNDING),
            lat in (-2.0..2.0f64, -0.5..0.5f64),
            present in proptest::collection::vec(any::<bool>(), NUM_SURROUNDING),
            k in 0usize..30,
        ) {
            let dt = STEP_PERIOD_S;
            let state_at = |step: usize| {
                let t = step as f64 * dt;
                let centre_s = v0[0] * t + 0.5 * acc[0] * t * t;
                let centre_lat = lat.0 + lat.1 * t;
                let mut x = [0.0f32; STATE_DIM];
                x[STATE_CENTRE_VELOCITY] = (v0[0] + acc[0] * t) as f32;
                x[STATE_CENTRE_LATERAL_OFFSET] = centre_lat as f32;
                for i in 0..NUM_SURROUNDING {
                    if present[i] {
                        let s = s0[i] + v0[i + 1] * t + 0.5 * acc[i + 1] * t * t;
                        x[STATE_REL_S[i]] = (s - centre_s) as f32;
                        x[STATE_REL_D[i]] = (d_rel[i] - (centre_lat - lat.0)) as f32;
                        x[STATE_SURROUNDING_VELOCITY[i]] = (v0[i + 1] + acc[i + 1] * t) as f32;
                        x[STATE_PRESENT[i]] = 1.0;
                    } else {
                        let centre_v = x[STATE_CENTRE_VELOCITY];
                        write_absent(&mut x, i, centre_v);
                    }
                }
                x
            };
            let (now, next) = (state_at(k), state_at(k + 1));
            let mut action = action_from_next_state(&next);
            // Whatever the action says about absent cars is ignored.
            for i in 0..NUM_SURROUNDING {
                if !present[i] {
                    action[ACTION_SURROUNDING_VELOCITY[i]] = 99.0;
                }
            }
            let mut out = [0.0f32; STATE_DIM];
            HighwayScene::new().apply_action(&now, &action, &mut out);
            for i in 0..STATE_DIM {
                prop_assert!((out[i] - next[i]).abs() < 2e-3, "component {}: {} vs {}", i, out[i], next[i]);
            }
        }
    }
}
