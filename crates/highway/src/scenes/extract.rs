//! Case extraction: every valid six-car case of a recording, with its label
//! (see the parent module's docs for the rules).

use std::collections::BTreeMap;

use gantrack_core::systems::highway::lanes::{LaneDebouncer, causal_lanes};
use gantrack_core::systems::highway::neighbours::{NeighbourCandidate, NeighbourRule, select_neighbours};
use gantrack_core::systems::highway::*;

use super::{
    CarPosition, ExtractionStats, Manoeuvre, PartialNeighbourPolicy, SceneCase, SceneConfig, SceneError, ScenePositions,
};
use crate::track::{MAINLINE_LANES, Recording, TrackPoint, VehicleTrack};

/// Causally debounced lane of every sample of a track: the one lane rule of
/// `gantrack_core::systems::highway::lanes` (a new lane is confirmed once it
/// held for `min_run` consecutive samples, past and present samples only).
pub fn causal_track_lanes(points: &[TrackPoint], min_run: usize, period_s: f64) -> Vec<Option<u8>> {
    let hold = LaneDebouncer::hold_for_samples(min_run, period_s);
    causal_lanes(points.iter().map(|p| (p.frame as f64 * period_s, p.lane)), hold)
}

/// Per-recording lookups shared by all cases of that recording.
struct RecordingIndex<'a> {
    recording: &'a Recording,
    debounced: Vec<Vec<Option<u8>>>,
    /// Recording frame -> (track index, point index) of every vehicle present.
    by_frame: BTreeMap<i64, Vec<(usize, usize)>>,
    /// `d` of every sample per raw lane number, sorted by frame.
    lane_samples: BTreeMap<u8, Vec<(i64, f64)>>,
}

impl<'a> RecordingIndex<'a> {
    fn new(recording: &'a Recording, min_run: usize) -> Self {
        let period = recording.sample_period_s;
        let debounced = recording.tracks.iter().map(|t| causal_track_lanes(&t.points, min_run, period)).collect();
        let mut lane_samples: BTreeMap<u8, Vec<(i64, f64)>> = BTreeMap::new();
        for track in &recording.tracks {
            for p in &track.points {
                if let Some(lane) = p.lane {
                    lane_samples.entry(lane).or_default().push((p.frame, p.d_m));
                }
            }
        }
        for samples in lane_samples.values_mut() {
            samples.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        }
        Self { recording, debounced, by_frame: recording.frame_index(), lane_samples }
    }

    /// Centre line of `lane`, causally: the median `d` of the recording's
    /// samples in that lane up to and including `frame` (`None` if there are none).
    fn lane_centre(&self, lane: u8, frame: i64) -> Option<f64> {
        let samples = self.lane_samples.get(&lane)?;
        let n = samples.partition_point(|s| s.0 <= frame);
        let mut ds: Vec<f64> = samples[..n].iter().map(|s| s.1).collect();
        if ds.is_empty() {
            return None;
        }
        let mid = ds.len() / 2;
        ds.select_nth_unstable_by(mid, f64::total_cmp);
        Some(ds[mid])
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

    /// Neighbour track indices chosen at the current frame, per slot, by the
    /// one neighbour rule (`gantrack_core::systems::highway::neighbours`) on the
    /// debounced lanes at that frame; side slots from the mainline lanes only.
    fn neighbours(
        &self,
        centre_ti: usize,
        centre: &TrackPoint,
        lane: u8,
        max_distance_m: f64,
    ) -> [Option<usize>; NUM_SURROUNDING] {
        let rule = NeighbourRule { max_distance_m, side_lanes: MAINLINE_LANES };
        // Ids are (vehicle id, track index): ties go to the smaller vehicle id.
        let cars: Vec<NeighbourCandidate<(u64, usize)>> = self
            .by_frame
            .get(&centre.frame)
            .map(|vehicles| {
                vehicles
                    .iter()
                    .map(|&(ti, pi)| NeighbourCandidate {
                        id: (self.track(ti).vehicle_id, ti),
                        s_m: self.track(ti).points[pi].s_m,
                        lane: self.debounced[ti][pi],
                    })
                    .collect()
            })
            .unwrap_or_default();
        let me =
            NeighbourCandidate { id: (self.track(centre_ti).vehicle_id, centre_ti), s_m: centre.s_m, lane: Some(lane) };
        select_neighbours(&rule, &me, &cars).map(|slot| slot.map(|(_, ti)| ti))
    }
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
    let chosen = index.neighbours(centre_ti, centre_now, start_lane, config.max_neighbour_distance_m);

    // A chosen neighbour is present when it is recorded at every history step
    // (known at `t`); a present one must also be recorded at every future step,
    // or the case has no truth for it.
    let mut neighbour_points: [Option<Vec<&TrackPoint>>; NUM_SURROUNDING] = Default::default();
    let mut partial = 0;
    for (slot, ti) in chosen.iter().enumerate() {
        let Some(ti) = *ti else { continue };
        let track = index.track(ti);
        let history = step_frames[..=CURRENT_STEP].iter().all(|&f| track.point_at(f).is_some());
        if !history {
            partial += 1;
            if slot == Neighbour::Leader.index() {
                stats.rejected_no_leader += 1;
                return None;
            }
            continue;
        }
        let points: Vec<&TrackPoint> = step_frames.iter().filter_map(|&f| track.point_at(f)).collect();
        if points.len() != CASE_STEPS {
            stats.rejected_neighbour_leaves += 1;
            return None;
        }
        neighbour_points[slot] = Some(points);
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

    let lane_centre_d_m = index.lane_centre(start_lane, current_frame).unwrap_or(centre_now.d_m);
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
