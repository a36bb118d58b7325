//! Traffic statistics for comparing simulated with real recordings: speed and
//! time-headway distributions and the lane-change rate, plus a markdown table
//! "simulated vs real".
//!
//! Only samples in the mainline lanes ([`CalibrationOptions::lanes`], 1-5 by
//! default) count, so the US-101 auxiliary lane (6) does not enter either side.
//! Definitions:
//! - speed: every mainline sample's `speed_mps`;
//! - time headway: for each sample with a same-lane leader at the same frame,
//!   bumper-to-bumper gap / own speed, when 0 < gap ≤ `max_leader_gap_m` and the
//!   speed is at least `min_speed_for_headway_mps`;
//! - lane changes: the data README's debounced rule
//!   ([`VehicleTrack::lane_changes`](super::track::VehicleTrack::lane_changes));
//!   exposure = mainline samples × sample period (vehicle-hours) and the sum of
//!   |Δs| between consecutive mainline samples (vehicle-km).

use std::collections::HashMap;
use std::fmt::Write as _;
use std::ops::RangeInclusive;

use serde::{Deserialize, Serialize};

use super::track::{DEFAULT_MIN_LANE_RUN_FRAMES, MAINLINE_LANES, Recording};

/// What to measure and how.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationOptions {
    /// Lanes whose samples count. Default 1..=5.
    pub lanes: RangeInclusive<u8>,
    /// Leaders farther than this (bumper to bumper) are ignored, m. Default 100.
    pub max_leader_gap_m: f64,
    /// Followers slower than this get no time headway, m/s. Default 1.
    pub min_speed_for_headway_mps: f64,
    /// Lane runs shorter than this are dropped before counting changes. Default 5.
    pub min_lane_run_frames: usize,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            lanes: MAINLINE_LANES,
            max_leader_gap_m: 100.0,
            min_speed_for_headway_mps: 1.0,
            min_lane_run_frames: DEFAULT_MIN_LANE_RUN_FRAMES,
        }
    }
}

/// Summary of a sample of values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Number of values.
    pub count: usize,
    /// Mean (NaN when empty).
    pub mean: f64,
    /// Population standard deviation (NaN when empty).
    pub std: f64,
    /// 10 % quantile (linear interpolation; NaN when empty).
    pub q10: f64,
    /// Median.
    pub q50: f64,
    /// 90 % quantile.
    pub q90: f64,
}

impl Summary {
    /// Summarises `values` (sorted in place).
    pub fn of(values: &mut [f64]) -> Self {
        if values.is_empty() {
            return Self { count: 0, mean: f64::NAN, std: f64::NAN, q10: f64::NAN, q50: f64::NAN, q90: f64::NAN };
        }
        values.sort_by(f64::total_cmp);
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        Self {
            count: values.len(),
            mean,
            std: var.sqrt(),
            q10: quantile_sorted(values, 0.1),
            q50: quantile_sorted(values, 0.5),
            q90: quantile_sorted(values, 0.9),
        }
    }
}

/// Quantile of sorted, non-empty data by linear interpolation between order
/// statistics (the "type 7" definition).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let position = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lower = position.floor() as usize;
    let upper = position.ceil() as usize;
    let weight = position - lower as f64;
    sorted[lower] * (1.0 - weight) + sorted[upper] * weight
}

/// Marginal traffic statistics of a set of recordings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrafficStatistics {
    /// Number of tracks with at least one mainline sample.
    pub vehicles: usize,
    /// Speed of mainline samples, m/s.
    pub speed_mps: Summary,
    /// Longitudinal acceleration of mainline samples, m/s².
    pub accel_mps2: Summary,
    /// Bumper-to-bumper time headway, s.
    pub time_headway_s: Summary,
    /// Bumper-to-bumper space gap to the same-lane leader, m.
    pub space_gap_m: Summary,
    /// Debounced lane changes between mainline lanes.
    pub lane_changes: usize,
    /// Vehicles with at least one such lane change.
    pub lane_changing_vehicles: usize,
    /// Mainline exposure, vehicle-hours.
    pub vehicle_hours: f64,
    /// Mainline exposure, vehicle-km.
    pub vehicle_km: f64,
}

impl TrafficStatistics {
    /// Lane changes per vehicle-hour (NaN without exposure).
    pub fn lane_changes_per_vehicle_hour(&self) -> f64 {
        self.lane_changes as f64 / self.vehicle_hours
    }

    /// Lane changes per vehicle-km (NaN without exposure).
    pub fn lane_changes_per_vehicle_km(&self) -> f64 {
        self.lane_changes as f64 / self.vehicle_km
    }
}

/// Computes [`TrafficStatistics`] over all recordings.
pub fn traffic_statistics(recordings: &[Recording], options: &CalibrationOptions) -> TrafficStatistics {
    let in_lanes = |lane: Option<u8>| lane.is_some_and(|l| options.lanes.contains(&l));
    let mut speeds = Vec::new();
    let mut accels = Vec::new();
    let mut headways = Vec::new();
    let mut gaps = Vec::new();
    let mut stats = TrafficStatistics {
        vehicles: 0,
        speed_mps: Summary::of(&mut []),
        accel_mps2: Summary::of(&mut []),
        time_headway_s: Summary::of(&mut []),
        space_gap_m: Summary::of(&mut []),
        lane_changes: 0,
        lane_changing_vehicles: 0,
        vehicle_hours: 0.0,
        vehicle_km: 0.0,
    };
    let mut by_lane: HashMap<u8, Vec<(f64, usize)>> = HashMap::new();
    for recording in recordings {
        for track in &recording.tracks {
            let mainline = track.points.iter().filter(|p| in_lanes(p.lane)).count();
            if mainline == 0 {
                continue;
            }
            stats.vehicles += 1;
            stats.vehicle_hours += mainline as f64 * recording.sample_period_s / 3600.0;
            stats.vehicle_km += track
                .points
                .windows(2)
                .filter(|w| in_lanes(w[0].lane) && in_lanes(w[1].lane))
                .map(|w| (w[1].s_m - w[0].s_m).abs())
                .sum::<f64>()
                / 1000.0;
            for p in track.points.iter().filter(|p| in_lanes(p.lane)) {
                speeds.push(p.speed_mps);
                accels.push(p.accel_mps2);
            }
            let changes = track.lane_changes(options.min_lane_run_frames, options.lanes.clone()).len();
            stats.lane_changes += changes;
            stats.lane_changing_vehicles += usize::from(changes > 0);
        }
        for members in recording.frame_index().into_values() {
            by_lane.clear();
            for (ti, pi) in members {
                let p = &recording.tracks[ti].points[pi];
                if let Some(lane) = p.lane.filter(|l| options.lanes.contains(l)) {
                    by_lane.entry(lane).or_default().push((p.s_m, ti * 1_000_000_000 + pi));
                }
            }
            for list in by_lane.values_mut() {
                list.sort_by(|a, b| a.0.total_cmp(&b.0));
                for pair in list.windows(2) {
                    let (ft, fp) = (pair[0].1 / 1_000_000_000, pair[0].1 % 1_000_000_000);
                    let (lt, lp) = (pair[1].1 / 1_000_000_000, pair[1].1 % 1_000_000_000);
                    let follower = &recording.tracks[ft];
                    let leader = &recording.tracks[lt];
                    let f = &follower.points[fp];
                    let gap = leader.points[lp].rear_s_m(leader.length_m) - f.front_s_m(follower.length_m);
                    if gap > 0.0 && gap <= options.max_leader_gap_m {
                        gaps.push(gap);
                        if f.speed_mps >= options.min_speed_for_headway_mps {
                            headways.push(gap / f.speed_mps);
                        }
                    }
                }
            }
        }
    }
    stats.speed_mps = Summary::of(&mut speeds);
    stats.accel_mps2 = Summary::of(&mut accels);
    stats.time_headway_s = Summary::of(&mut headways);
    stats.space_gap_m = Summary::of(&mut gaps);
    stats
}

/// Renders a markdown table comparing two sets of statistics.
pub fn comparison_table(simulated: &TrafficStatistics, real: &TrafficStatistics) -> String {
    let mut out = String::new();
    out.push_str("| statistic | simulated | real |\n|---|---|---|\n");
    let mut row = |name: &str, a: String, b: String| {
        let _ = writeln!(out, "| {name} | {a} | {b} |");
    };
    let f = |v: f64, decimals: usize| format!("{v:.decimals$}");
    row("vehicles", simulated.vehicles.to_string(), real.vehicles.to_string());
    row("vehicle-hours (mainline)", f(simulated.vehicle_hours, 2), f(real.vehicle_hours, 2));
    row("vehicle-km (mainline)", f(simulated.vehicle_km, 1), f(real.vehicle_km, 1));
    for (label, a, b, decimals) in [
        ("speed m/s", simulated.speed_mps, real.speed_mps, 2),
        ("time headway s", simulated.time_headway_s, real.time_headway_s, 2),
        ("space gap m", simulated.space_gap_m, real.space_gap_m, 1),
        ("acceleration m/s²", simulated.accel_mps2, real.accel_mps2, 2),
    ] {
        row(&format!("{label}: mean"), f(a.mean, decimals), f(b.mean, decimals));
        row(&format!("{label}: std"), f(a.std, decimals), f(b.std, decimals));
        row(&format!("{label}: q10 / q50 / q90"), quantiles(&a, decimals), quantiles(&b, decimals));
    }
    row("lane changes (debounced, lanes 1-5)", simulated.lane_changes.to_string(), real.lane_changes.to_string());
    row(
        "lane changes per vehicle-hour",
        f(simulated.lane_changes_per_vehicle_hour(), 1),
        f(real.lane_changes_per_vehicle_hour(), 1),
    );
    row(
        "lane changes per vehicle-km",
        f(simulated.lane_changes_per_vehicle_km(), 3),
        f(real.lane_changes_per_vehicle_km(), 3),
    );
    out
}

fn quantiles(s: &Summary, decimals: usize) -> String {
    format!("{:.d$} / {:.d$} / {:.d$}", s.q10, s.q50, s.q90, d = decimals)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::{TrackPoint, VehicleTrack};

    fn track(id: u64, s0: f64, speed: f64, lanes: &[u8]) -> VehicleTrack {
        VehicleTrack {
            vehicle_id: id,
            length_m: 5.0,
            width_m: 1.8,
            points: lanes
                .iter()
                .enumerate()
                .map(|(k, &lane)| TrackPoint {
                    frame: k as i64,
                    s_m: s0 + speed * 0.1 * k as f64,
                    d_m: (f64::from(lane) - 0.5) * 3.7,
                    lane: Some(lane),
                    speed_mps: speed,
                    accel_mps2: 0.0,
                })
                .collect(),
        }
    }

    #[test]
    fn quantiles_interpolate() {
        let mut v = vec![4.0, 1.0, 3.0, 2.0, 5.0];
        let s = Summary::of(&mut v);
        assert_eq!(s.q50, 3.0);
        assert!((s.q10 - 1.4).abs() < 1e-12);
        assert!((s.q90 - 4.6).abs() < 1e-12);
        assert!((s.std - 2.0f64.sqrt()).abs() < 1e-12);
        assert!(Summary::of(&mut []).mean.is_nan());
    }

    #[test]
    fn statistics_of_a_known_platoon() {
        // Two vehicles in lane 2, 25 m apart centre to centre (20 m bumper gap) at
        // 10 m/s: headway 2 s. A third changes 2 -> 3 once, and an aux-lane vehicle
        // (lane 6) is ignored.
        let lanes = |a: u8, n: usize, b: u8, m: usize| [vec![a; n], vec![b; m]].concat();
        let recording = Recording {
            name: "platoon".into(),
            sample_period_s: 0.1,
            tracks: vec![
                track(1, 100.0, 10.0, &[2; 36]),
                track(2, 75.0, 10.0, &[2; 36]),
                track(3, 0.0, 20.0, &lanes(1, 18, 3, 18)),
                track(4, 0.0, 30.0, &[6; 36]),
            ],
        };
        let stats = traffic_statistics(std::slice::from_ref(&recording), &CalibrationOptions::default());
        assert_eq!(stats.vehicles, 3);
        assert_eq!(stats.time_headway_s.count, 36);
        assert!((stats.time_headway_s.q50 - 2.0).abs() < 1e-9);
        assert!((stats.space_gap_m.mean - 20.0).abs() < 1e-9);
        assert_eq!(stats.lane_changes, 1);
        assert_eq!(stats.lane_changing_vehicles, 1);
        // 3 vehicles x 36 samples x 0.1 s.
        assert!((stats.vehicle_hours - 10.8 / 3600.0).abs() < 1e-12);
        // 35 steps of 1, 1 and 2 m.
        assert!((stats.vehicle_km - 0.035 * 4.0).abs() < 1e-9);
        assert!((stats.speed_mps.mean - 40.0 / 3.0).abs() < 1e-9);
        let table = comparison_table(&stats, &stats);
        assert!(table.starts_with("| statistic | simulated | real |"));
        assert!(table.contains("| lane changes (debounced, lanes 1-5) | 1 | 1 |"));
    }
}
