//! The internal representation of highway vehicle trajectories, shared by the
//! NGSIM and CommonRoad readers, the traffic simulator, the EKF smoother and the
//! scene extractor.
//!
//! Units are metres, seconds, m/s and m/s². Coordinates are road-aligned:
//! `s_m` is the longitudinal position of the vehicle **centre**, increasing in the
//! travel direction, and `d_m` is the lateral position of the centre measured
//! from the **left** road edge, increasing to the right (the NGSIM `Local_X`
//! convention), so lane 1 (leftmost) has the smallest `d_m`.
//!
//! Invariants that [`Recording::validate`] checks and every reader/producer in
//! this crate guarantees:
//! - within a track, `frame` is strictly increasing (gaps are allowed);
//! - vehicle ids are unique within a recording;
//! - every numeric field is finite, lengths and widths are positive.

use std::collections::{BTreeMap, BTreeSet};
use std::ops::RangeInclusive;

use serde::{Deserialize, Serialize};

/// Debounce used by the data README: lane runs shorter than this many frames
/// (0.5 s at 10 Hz) are treated as tracking jitter and dropped.
pub const DEFAULT_MIN_LANE_RUN_FRAMES: usize = 5;

/// Mainline lanes on US-101 (lane 6+ are auxiliary / ramp lanes).
pub const MAINLINE_LANES: RangeInclusive<u8> = 1..=5;

/// Errors found by [`Recording::validate`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackError {
    /// Two tracks share a vehicle id.
    #[error("vehicle id {vehicle_id} appears in more than one track")]
    DuplicateVehicle {
        /// The repeated id.
        vehicle_id: u64,
    },
    /// A frame is not strictly greater than the previous one.
    #[error("vehicle {vehicle_id}: frame {frame} does not follow frame {previous}")]
    NonIncreasingFrame {
        /// Vehicle whose track is out of order.
        vehicle_id: u64,
        /// The previous frame.
        previous: i64,
        /// The offending frame.
        frame: i64,
    },
    /// A value is NaN or infinite, or a dimension is not positive.
    #[error("vehicle {vehicle_id}: invalid {field} = {value}")]
    InvalidValue {
        /// Vehicle concerned.
        vehicle_id: u64,
        /// Which field.
        field: &'static str,
        /// The value found.
        value: f64,
    },
    /// The sample period is not a positive finite number.
    #[error("invalid sample period {0} s")]
    InvalidSamplePeriod(f64),
}

/// A set of vehicle tracks sampled on a common frame clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    /// Free-form name (file name, CommonRoad scenario id, simulator seed ...).
    pub name: String,
    /// Time between consecutive frames, seconds (0.1 for NGSIM).
    pub sample_period_s: f64,
    /// One track per vehicle.
    pub tracks: Vec<VehicleTrack>,
}

/// The trajectory of one vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VehicleTrack {
    /// Vehicle id, unique within its recording.
    pub vehicle_id: u64,
    /// Vehicle length, metres.
    pub length_m: f64,
    /// Vehicle width, metres.
    pub width_m: f64,
    /// Samples in strictly increasing frame order.
    pub points: Vec<TrackPoint>,
}

/// One sample of a vehicle's state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackPoint {
    /// Sample index, strictly increasing within a track (10 Hz in NGSIM).
    pub frame: i64,
    /// Longitudinal position of the vehicle centre along the road, increasing in
    /// the travel direction, metres.
    pub s_m: f64,
    /// Lateral position of the centre, metres from the left road edge,
    /// increasing to the right (NGSIM `Local_X` convention).
    pub d_m: f64,
    /// Lane number, 1 = leftmost (NGSIM `Lane_ID`); `None` when unknown.
    pub lane: Option<u8>,
    /// Longitudinal speed, m/s.
    pub speed_mps: f64,
    /// Longitudinal acceleration, m/s².
    pub accel_mps2: f64,
}

/// A lane change found in a debounced lane sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LaneChange {
    /// First frame of the run in the new lane.
    pub frame: i64,
    /// Lane before the change.
    pub from_lane: u8,
    /// Lane after the change.
    pub to_lane: u8,
}

/// A maximal run of consecutive samples in the same lane.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LaneRun {
    /// Lane of the run (`None` = unknown).
    pub lane: Option<u8>,
    /// Frame of the first sample.
    pub first_frame: i64,
    /// Number of samples in the run.
    pub samples: usize,
}

impl TrackPoint {
    /// Position of the front bumper centre (what NGSIM's `Local_Y` reports).
    pub fn front_s_m(&self, length_m: f64) -> f64 {
        self.s_m + 0.5 * length_m
    }

    /// Position of the rear bumper centre.
    pub fn rear_s_m(&self, length_m: f64) -> f64 {
        self.s_m - 0.5 * length_m
    }
}

impl VehicleTrack {
    /// First frame of the track, `None` if it has no points.
    pub fn first_frame(&self) -> Option<i64> {
        self.points.first().map(|p| p.frame)
    }

    /// Last frame of the track, `None` if it has no points.
    pub fn last_frame(&self) -> Option<i64> {
        self.points.last().map(|p| p.frame)
    }

    /// The sample at `frame`, if present. Binary search: relies on the
    /// strictly-increasing-frame invariant.
    pub fn point_at(&self, frame: i64) -> Option<&TrackPoint> {
        self.points.binary_search_by_key(&frame, |p| p.frame).ok().map(|i| &self.points[i])
    }

    /// Whether the track has a sample at every frame of `frames` (inclusive range).
    pub fn covers(&self, frames: RangeInclusive<i64>) -> bool {
        let (Some(first), Some(last)) = (self.first_frame(), self.last_frame()) else {
            return false;
        };
        if *frames.start() < first || *frames.end() > last {
            return false;
        }
        // With strictly increasing frames, no gap inside means index arithmetic works.
        let Ok(start) = self.points.binary_search_by_key(frames.start(), |p| p.frame) else {
            return false;
        };
        let span = frames.end() - frames.start();
        let end = start + span as usize;
        end < self.points.len() && self.points[end].frame == *frames.end()
    }

    /// The samples whose frame lies in `frames` (inclusive), in order.
    pub fn points_in(&self, frames: RangeInclusive<i64>) -> &[TrackPoint] {
        let start = self.points.partition_point(|p| p.frame < *frames.start());
        let end = self.points.partition_point(|p| p.frame <= *frames.end());
        &self.points[start..end.max(start)]
    }

    /// Duration covered by the track, seconds (0 for fewer than two samples).
    pub fn duration_s(&self, sample_period_s: f64) -> f64 {
        match (self.first_frame(), self.last_frame()) {
            (Some(a), Some(b)) => (b - a) as f64 * sample_period_s,
            _ => 0.0,
        }
    }

    /// Run-length encoding of the lane sequence (consecutive samples, frame gaps
    /// are ignored).
    pub fn lane_runs(&self) -> Vec<LaneRun> {
        let mut runs: Vec<LaneRun> = Vec::new();
        for p in &self.points {
            match runs.last_mut() {
                Some(run) if run.lane == p.lane => run.samples += 1,
                _ => runs.push(LaneRun { lane: p.lane, first_frame: p.frame, samples: 1 }),
            }
        }
        runs
    }

    /// Lane changes under the data README's rule: runs shorter than
    /// `min_run_frames` (and runs of unknown lane) are dropped, then a change is
    /// counted between consecutive remaining runs whose lanes differ and both lie
    /// in `lanes`. `min_run_frames = 1` gives the "raw" count.
    pub fn lane_changes(&self, min_run_frames: usize, lanes: RangeInclusive<u8>) -> Vec<LaneChange> {
        let kept: Vec<(u8, i64)> = self
            .lane_runs()
            .into_iter()
            .filter(|r| r.samples >= min_run_frames)
            .filter_map(|r| r.lane.map(|lane| (lane, r.first_frame)))
            .collect();
        kept.windows(2)
            .filter(|w| w[0].0 != w[1].0 && lanes.contains(&w[0].0) && lanes.contains(&w[1].0))
            .map(|w| LaneChange { frame: w[1].1, from_lane: w[0].0, to_lane: w[1].0 })
            .collect()
    }

    /// Checks the track invariants (see the module docs).
    pub fn validate(&self) -> Result<(), TrackError> {
        let id = self.vehicle_id;
        for (field, value) in [("length_m", self.length_m), ("width_m", self.width_m)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(TrackError::InvalidValue { vehicle_id: id, field, value });
            }
        }
        for (i, p) in self.points.iter().enumerate() {
            if i > 0 && p.frame <= self.points[i - 1].frame {
                return Err(TrackError::NonIncreasingFrame {
                    vehicle_id: id,
                    previous: self.points[i - 1].frame,
                    frame: p.frame,
                });
            }
            for (field, value) in
                [("s_m", p.s_m), ("d_m", p.d_m), ("speed_mps", p.speed_mps), ("accel_mps2", p.accel_mps2)]
            {
                if !value.is_finite() {
                    return Err(TrackError::InvalidValue { vehicle_id: id, field, value });
                }
            }
        }
        Ok(())
    }
}

impl Recording {
    /// An empty recording.
    pub fn new(name: impl Into<String>, sample_period_s: f64) -> Self {
        Self { name: name.into(), sample_period_s, tracks: Vec::new() }
    }

    /// Checks every invariant listed in the module docs.
    pub fn validate(&self) -> Result<(), TrackError> {
        if !(self.sample_period_s.is_finite() && self.sample_period_s > 0.0) {
            return Err(TrackError::InvalidSamplePeriod(self.sample_period_s));
        }
        let mut seen = BTreeSet::new();
        for track in &self.tracks {
            if !seen.insert(track.vehicle_id) {
                return Err(TrackError::DuplicateVehicle { vehicle_id: track.vehicle_id });
            }
            track.validate()?;
        }
        Ok(())
    }

    /// The track of `vehicle_id` (linear search; build a map for many look-ups).
    pub fn track(&self, vehicle_id: u64) -> Option<&VehicleTrack> {
        self.tracks.iter().find(|t| t.vehicle_id == vehicle_id)
    }

    /// Map from vehicle id to index in `tracks`.
    pub fn index_by_id(&self) -> BTreeMap<u64, usize> {
        self.tracks.iter().enumerate().map(|(i, t)| (t.vehicle_id, i)).collect()
    }

    /// Smallest and largest frame over all tracks, `None` if there is no point.
    pub fn frame_range(&self) -> Option<(i64, i64)> {
        let first = self.tracks.iter().filter_map(|t| t.first_frame()).min()?;
        let last = self.tracks.iter().filter_map(|t| t.last_frame()).max()?;
        Some((first, last))
    }

    /// Total number of samples.
    pub fn num_points(&self) -> usize {
        self.tracks.iter().map(|t| t.points.len()).sum()
    }

    /// Every vehicle present at `frame`, with its sample, in track order.
    pub fn vehicles_at(&self, frame: i64) -> Vec<(&VehicleTrack, &TrackPoint)> {
        self.tracks.iter().filter_map(|t| t.point_at(frame).map(|p| (t, p))).collect()
    }

    /// For each frame, the indices (into `tracks`) of the vehicles present, with
    /// the index of their sample. One pass over all points; use it instead of
    /// calling [`Recording::vehicles_at`] for every frame.
    pub fn frame_index(&self) -> BTreeMap<i64, Vec<(usize, usize)>> {
        let mut index: BTreeMap<i64, Vec<(usize, usize)>> = BTreeMap::new();
        for (ti, track) in self.tracks.iter().enumerate() {
            for (pi, p) in track.points.iter().enumerate() {
                index.entry(p.frame).or_default().push((ti, pi));
            }
        }
        index
    }

    /// Frames (ascending) at which every vehicle of `vehicle_ids` has a sample.
    /// Empty if an id is unknown or `vehicle_ids` is empty.
    pub fn common_frames(&self, vehicle_ids: &[u64]) -> Vec<i64> {
        let mut tracks = Vec::with_capacity(vehicle_ids.len());
        for id in vehicle_ids {
            match self.track(*id) {
                Some(t) => tracks.push(t),
                None => return Vec::new(),
            }
        }
        let Some(shortest) = tracks.iter().min_by_key(|t| t.points.len()) else {
            return Vec::new();
        };
        shortest.points.iter().map(|p| p.frame).filter(|f| tracks.iter().all(|t| t.point_at(*f).is_some())).collect()
    }

    /// Total observed vehicle time, hours.
    pub fn vehicle_hours(&self) -> f64 {
        self.tracks.iter().map(|t| t.duration_s(self.sample_period_s)).sum::<f64>() / 3600.0
    }

    /// Total distance driven, kilometres (sum of |Δs| between consecutive samples).
    pub fn vehicle_km(&self) -> f64 {
        self.tracks.iter().map(|t| t.points.windows(2).map(|w| (w[1].s_m - w[0].s_m).abs()).sum::<f64>()).sum::<f64>()
            / 1000.0
    }

    /// Sorts tracks by vehicle id and each track's points by frame. Does not
    /// remove duplicates; run [`Recording::validate`] afterwards.
    pub fn sort(&mut self) {
        self.tracks.sort_by_key(|t| t.vehicle_id);
        for t in &mut self.tracks {
            t.points.sort_by_key(|p| p.frame);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(frame: i64, s: f64, lane: Option<u8>) -> TrackPoint {
        TrackPoint { frame, s_m: s, d_m: 1.8, lane, speed_mps: 10.0, accel_mps2: 0.0 }
    }

    fn track(id: u64, frames: &[i64]) -> VehicleTrack {
        VehicleTrack {
            vehicle_id: id,
            length_m: 4.5,
            width_m: 1.8,
            points: frames.iter().map(|&f| point(f, f as f64, Some(1))).collect(),
        }
    }

    fn lanes_track(lanes: &[Option<u8>]) -> VehicleTrack {
        VehicleTrack {
            vehicle_id: 1,
            length_m: 4.5,
            width_m: 1.8,
            points: lanes.iter().enumerate().map(|(i, &l)| point(i as i64, i as f64, l)).collect(),
        }
    }

    #[test]
    fn point_at_finds_present_frames_only() {
        let t = track(1, &[3, 4, 7, 8]);
        assert_eq!(t.point_at(7).map(|p| p.frame), Some(7));
        assert!(t.point_at(5).is_none());
        assert!(t.point_at(2).is_none());
        assert!(t.covers(3..=4));
        assert!(!t.covers(3..=7), "gap at 5-6 must break coverage");
        assert!(t.covers(7..=8));
        assert_eq!(t.points_in(4..=7).len(), 2);
        assert!(t.points_in(10..=12).is_empty());
    }

    #[test]
    fn common_frames_is_the_intersection() {
        let rec = Recording {
            name: "t".into(),
            sample_period_s: 0.1,
            tracks: vec![track(1, &[1, 2, 3, 4, 5]), track(2, &[3, 4, 5, 6]), track(3, &[0, 4, 5])],
        };
        assert_eq!(rec.common_frames(&[1, 2, 3]), vec![4, 5]);
        assert_eq!(rec.common_frames(&[1, 2]), vec![3, 4, 5]);
        assert!(rec.common_frames(&[1, 99]).is_empty());
        assert!(rec.common_frames(&[]).is_empty());
        assert_eq!(rec.frame_range(), Some((0, 6)));
        assert_eq!(rec.vehicles_at(4).len(), 3);
        assert_eq!(rec.frame_index()[&3].len(), 2);
    }

    #[test]
    fn validate_rejects_broken_invariants() {
        let mut rec = Recording::new("v", 0.1);
        rec.tracks.push(track(1, &[1, 2, 3]));
        assert!(rec.validate().is_ok());
        rec.tracks.push(track(1, &[1]));
        assert!(matches!(rec.validate(), Err(TrackError::DuplicateVehicle { vehicle_id: 1 })));
        rec.tracks[1] = track(2, &[1, 3, 3]);
        assert!(matches!(rec.validate(), Err(TrackError::NonIncreasingFrame { frame: 3, .. })));
        rec.tracks[1] = track(2, &[1]);
        rec.tracks[1].points[0].d_m = f64::NAN;
        assert!(matches!(rec.validate(), Err(TrackError::InvalidValue { field: "d_m", .. })));
        rec.tracks[1].points[0].d_m = 1.0;
        rec.tracks[1].length_m = 0.0;
        assert!(rec.validate().is_err());
        rec.tracks[1].length_m = 4.0;
        rec.sample_period_s = 0.0;
        assert!(matches!(rec.validate(), Err(TrackError::InvalidSamplePeriod(_))));
    }

    #[test]
    fn lane_changes_follow_the_debounce_rule() {
        let l = |n: usize, lane: u8| vec![Some(lane); n];
        // 1 (10) -> 2 (3, jitter) -> 1 (10) -> 2 (10) -> 6 (10) -> 5 (10)
        let seq: Vec<Option<u8>> = [l(10, 1), l(3, 2), l(10, 1), l(10, 2), l(10, 6), l(10, 5)].concat();
        let t = lanes_track(&seq);
        let debounced = t.lane_changes(DEFAULT_MIN_LANE_RUN_FRAMES, MAINLINE_LANES);
        assert_eq!(debounced, vec![LaneChange { frame: 23, from_lane: 1, to_lane: 2 }]);
        let raw = t.lane_changes(1, MAINLINE_LANES);
        assert_eq!(raw.len(), 3, "raw counts the jitter both ways: {raw:?}");
        // Unknown-lane runs are dropped, not counted as a lane.
        let seq: Vec<Option<u8>> = [l(10, 3), vec![None; 10], l(10, 4)].concat();
        assert_eq!(lanes_track(&seq).lane_changes(5, MAINLINE_LANES).len(), 1);
    }

    #[test]
    fn exposure_totals() {
        let mut rec = Recording::new("e", 0.1);
        rec.tracks.push(track(1, &(0..=36000).collect::<Vec<_>>()));
        // 36000 frames at 0.1 s = 1 h; s advances 1 m per frame = 36 km.
        assert!((rec.vehicle_hours() - 1.0).abs() < 1e-9);
        assert!((rec.vehicle_km() - 36.0).abs() < 1e-9);
        assert_eq!(rec.num_points(), 36001);
    }

    #[test]
    fn front_and_rear() {
        let p = point(0, 10.0, None);
        assert_eq!(p.front_s_m(4.0), 12.0);
        assert_eq!(p.rear_s_m(4.0), 8.0);
    }
}
