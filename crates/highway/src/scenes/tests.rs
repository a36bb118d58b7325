use super::*;
use crate::track::{Recording, TrackPoint, VehicleTrack};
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
    /// Frames without a sample (tracking drop-outs).
    missing: &'static [i64],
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
                .filter(|f| !self.missing.contains(f))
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
    Car { id, lane, s0, v0, a: 0.0, frames: (0, 100), missing: &[], lane_change: None }
}

/// Centre car 1 in lane 2 changes to lane 1 over frames 60..80 (lane index
/// switches at frame 71). Car 7 (right ahead) drops out at frames 14 and 34, so
/// no case's history covers it: its slot is absent.
fn synthetic_cars() -> Vec<Car> {
    vec![
        Car { a: 0.5, lane_change: Some((1, 60, 81)), ..car(1, 2, 0.0, 20.0) },
        Car { a: -0.3, ..car(2, 2, 30.0, 19.0) },
        car(3, 1, -5.0, 21.0),
        Car { a: 0.2, ..car(4, 1, 25.0, 20.5) },
        car(5, 3, 3.0, 18.0),
        car(6, 3, -20.0, 18.0),
        Car { missing: &[14, 34], ..car(7, 3, 40.0, 22.0) },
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
fn track_lanes_are_debounced_causally() {
    let lanes: Vec<Option<u8>> =
        [vec![Some(2); 3], vec![Some(1); 10], vec![Some(2); 3], vec![Some(1); 6], vec![None; 2], vec![Some(2); 5]]
            .concat();
    let points: Vec<TrackPoint> = lanes
        .iter()
        .enumerate()
        .map(|(i, &lane)| TrackPoint { frame: i as i64, s_m: 0.0, d_m: 0.0, lane, speed_mps: 0.0, accel_mps2: 0.0 })
        .collect();
    // Lane 1 is confirmed at its 5th sample, the short runs never, lane 2 at its 5th sample.
    let expected: Vec<Option<u8>> = [vec![Some(2); 7], vec![Some(1); 21], vec![Some(2); 1]].concat();
    assert_eq!(causal_track_lanes(&points, 5, 0.1), expected);
    assert_eq!(causal_track_lanes(&points, 1, 0.1), lanes);
    // A prefix gets the prefix of the answer: later samples never change an earlier lane.
    for n in 1..points.len() {
        assert_eq!(causal_track_lanes(&points[..n], 5, 0.1), expected[..n].to_vec());
    }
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
            // The causal debouncer confirms the new lane at its 5th sample
            // (frame 75, the index switches at 71): first step at or after it.
            (10, Manoeuvre::LaneChangeLeft, Some(33)),
            (20, Manoeuvre::LaneChangeLeft, Some(28)),
            (30, Manoeuvre::LaneChangeLeft, Some(23)),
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

    let drop_partial = SceneConfig { partial_neighbour: PartialNeighbourPolicy::DropCase, ..SceneConfig::default() };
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
    assert!(matches!(extract_recording_cases(&rec, &SceneConfig::default()), Err(SceneError::InvalidRecording { .. })));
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
        .map(|names| cases.iter().filter(|c| names.contains(&c.recording) && c.label != Manoeuvre::LaneKeeping).count())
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
/// not on this machine (a failure with `GANTRACK_REQUIRE_TOOLS` set).
/// `GANTRACK_NGSIM_CSV` overrides the path, else the shared data directory
/// beside the repository (or `GANTRACK_DATA_DIR`).
fn real_recordings() -> Option<Vec<Recording>> {
    let path =
        std::env::var_os("GANTRACK_NGSIM_CSV").map_or_else(crate::dataset::default_real_csv, std::path::PathBuf::from);
    let path = gantrack_core::data_dir::require_or_skip(&path, "the US-101 CommonRoad CSV")?;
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
            out.rollout_centre_s.push(recovered[FUTURE_STEPS].centre.s_m - case.positions[CASE_STEPS - 1].centre.s_m);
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
        let largest = (0..CASE_STEPS).map(|k| case.state(k)[STATE_CENTRE_LATERAL_OFFSET].abs()).fold(0.0f32, f32::max);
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
        .map(|r| super::super::smoothing::smooth_recording(r, &super::super::smoothing::EkfConfig::default()).unwrap())
        .collect();
    let (smoothed_cases, _) = extract_cases(&smoothed_recordings, &config).unwrap();
    eprintln!("EKF-smoothed tracks: {:?}", LabelCounts::of(&smoothed_cases));
    // The case list the studies cut, for comparing extraction rules (one line per case).
    if let Some(path) = std::env::var_os("GANTRACK_DUMP_CASES") {
        let lines: Vec<String> = smoothed_cases
            .iter()
            .map(|c| {
                format!(
                    "{} {} {} {:?} {:?} {:?} {:.2}",
                    c.recording,
                    c.centre_vehicle_id,
                    c.start_frame,
                    c.label,
                    c.neighbour_ids,
                    c.present,
                    c.lane_centre_d_m
                )
            })
            .collect();
        std::fs::write(path, lines.join("\n") + "\n").unwrap();
    }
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
