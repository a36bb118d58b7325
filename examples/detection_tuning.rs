//! Diagnosis and fit of the highway model's tracking defaults for detection scenes, on the
//! US-101 VALIDATION windows only (never the test windows): streams each window's frames,
//! with Gaussian noise on `s` and `d`, into an in-process [`DetectionScene`] built with
//! candidate filter settings, and prints per candidate the tracked errors against the
//! noise-free recording, the raw detections' and a constant-velocity Kalman filter's, and
//! the filters' health (ESS, rejections).
//!
//! `cargo run --release --example detection_tuning -- [candidates...]` where a candidate is
//! `particles:q_pos:q_vel:roughening:gate` (`card` = the card's defaults, `none` = no
//! tracking defaults). The data comes from `GANTRACK_NGSIM_CSV` or
//! `shared/data/ngsim/us101_commonroad_tracks.csv` in a parent directory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gantrack::service::config::{Defaults, Limits};
use gantrack::service::detections::{
    Detection, DetectionFrame, DetectionPrediction, DetectionScene, DetectionSceneSpec, LaneSpec,
};
use gantrack::service::models::ServedModel;
use gantrack_core::model::tracking::{ComponentNoiseSpec, NoiseKind, TrackingDefaults};
use gantrack_core::systems::highway::{
    STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY, STATE_DIM, STATE_PRESENT, STATE_REL_D, STATE_REL_S,
    STATE_SURROUNDING_VELOCITY,
};
use gantrack_highway::commonroad::{LoadOptions, load_commonroad_windows};
use gantrack_highway::track::Recording;
use gantrack_infer::inference::InferenceBackend;
use gantrack_infer::tracking::TrackingSetup;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

const VALIDATION: [&str; 5] =
    ["USA_US101-12_1_T-1", "USA_US101-18_1_T-1", "USA_US101-27_1_T-1", "USA_US101-3_1_T-1", "USA_US101-8_1_T-1"];
const NOISE_M: f64 = 0.3;

fn find_data() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("GANTRACK_NGSIM_CSV") {
        return Some(PathBuf::from(p));
    }
    let rel = Path::new("shared/data/ngsim/us101_commonroad_tracks.csv");
    Path::new(env!("CARGO_MANIFEST_DIR")).ancestors().map(|d| d.join(rel)).find(|p| p.is_file())
}

fn lane_widths(validation: &[&Recording]) -> (Vec<f64>, f64) {
    let mut per_lane: BTreeMap<u8, Vec<f64>> = BTreeMap::new();
    for r in validation {
        for t in &r.tracks {
            for p in &t.points {
                if let Some(l) = p.lane.filter(|l| (1..=5).contains(l)) {
                    per_lane.entry(l).or_default().push(p.d_m);
                }
            }
        }
    }
    let centres: Vec<f64> = per_lane
        .into_values()
        .map(|mut v| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        })
        .collect();
    let mut bounds = vec![centres[0] - 0.5 * (centres[1] - centres[0])];
    for w in centres.windows(2) {
        bounds.push(0.5 * (w[0] + w[1]));
    }
    let n = centres.len();
    bounds.push(centres[n - 1] + 0.5 * (centres[n - 1] - centres[n - 2]));
    (bounds.windows(2).map(|b| b[1] - b[0]).collect(), bounds[0])
}

type Frames = BTreeMap<i64, Vec<(String, f64, f64)>>;
type Truth = BTreeMap<(String, i64), (f64, f64, f64)>;

fn noisy_frames(r: &Recording, seed: u64) -> (Frames, Truth) {
    let noise = Normal::new(0.0, NOISE_M).unwrap();
    let mut rng = StdRng::seed_from_u64(seed);
    let (mut frames, mut truth) = (Frames::new(), Truth::new());
    for t in &r.tracks {
        for p in &t.points {
            let id = t.vehicle_id.to_string();
            frames.entry(p.frame).or_default().push((
                id.clone(),
                p.s_m + noise.sample(&mut rng),
                p.d_m + noise.sample(&mut rng),
            ));
            truth.insert((id, p.frame), (p.s_m, p.d_m, p.speed_mps));
        }
    }
    (frames, truth)
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

#[derive(Default)]
struct Stats {
    d: Vec<f64>,
    v: Vec<f64>,
    rel_s: Vec<f64>,
    rel_d: Vec<f64>,
    raw_d: Vec<f64>,
    raw_rel_s: Vec<f64>,
    ess: Vec<f64>,
    components: Vec<f64>,
    rejected: usize,
    refused: usize,
    reacquired: usize,
    steps: usize,
    /// d error by seconds since the vehicle's first tracked answer.
    by_age: BTreeMap<usize, Vec<f64>>,
}

#[allow(clippy::too_many_arguments)]
fn defaults(particles: usize, q_lat: f64, q_lon: f64, q_vel: f64, roughening: f64, gate: f64, guided: bool) -> TrackingDefaults {
    let mut noise = vec![ComponentNoiseSpec { kind: NoiseKind::Absolute, std: q_lat }; STATE_DIM];
    noise[STATE_CENTRE_VELOCITY].std = q_vel;
    noise[STATE_CENTRE_LATERAL_OFFSET].std = q_lat;
    for j in 0..5 {
        noise[STATE_SURROUNDING_VELOCITY[j]].std = q_vel;
        noise[STATE_PRESENT[j]] = ComponentNoiseSpec { kind: NoiseKind::None, std: 0.0 };
        noise[STATE_REL_S[j]].std = q_lon;
        noise[STATE_REL_D[j]].std = q_lat;
    }
    TrackingDefaults {
        particles,
        process_noise: noise,
        roughening,
        gate_level: gate,
        reacquire_after: 5,
        guided,
        fit: None,
    }
}

fn run(model: &std::sync::Arc<ServedModel>, card: Option<&TrackingDefaults>, windows: &[&Recording], lanes: &LaneSpec) -> Stats {
    let mut st = Stats::default();
    for (wi, r) in windows.iter().enumerate() {
        let (frames, truth) = noisy_frames(r, 100 + wi as u64);
        let spec = DetectionSceneSpec { lanes: lanes.clone(), seed: Some(11), ..Default::default() };
        let plan = spec.plan(&Limits::default(), &Defaults::default(), card, || 0).expect("plan");
        let mut scene = DetectionScene::new(model.clone(), plan).expect("scene");
        let first = *frames.keys().next().unwrap();
        let right_edge = lanes.left_edge_d_m + lanes.widths_m.iter().sum::<f64>();
        let mut first_tracked: BTreeMap<String, i64> = BTreeMap::new();
        for (&f, dets) in &frames {
            let t = (f - first) as f64 * r.sample_period_s;
            let frame = DetectionFrame {
                timestamp: t,
                detections: dets
                    .iter()
                    .filter(|(_, _, d)| *d > lanes.left_edge_d_m - 1.5 && *d < right_edge + 1.5)
                    .map(|(id, s, d)| Detection { id: id.clone(), s_m: *s, d_m: *d, speed_mps: None })
                    .collect(),
            };
            let out = scene.push(&frame, &DetectionPrediction::default(), 20, 10).expect("push");
            if out.steps_processed == 0 || out.grid_time.is_none_or(|g| (g - t).abs() > 1e-6) {
                continue;
            }
            let raw_now: BTreeMap<&str, (f64, f64)> = dets.iter().map(|(id, s, d)| (id.as_str(), (*s, *d))).collect();
            for a in &out.answers {
                if !a.tracking {
                    continue;
                }
                let (Some(&(s_true, d_true, v_true)), Some(&(s_raw, d_raw))) =
                    (truth.get(&(a.id.clone(), f)), raw_now.get(a.id.as_str()))
                else {
                    continue;
                };
                let start = *first_tracked.entry(a.id.clone()).or_insert(f);
                st.d.push(a.state.d_m - d_true);
                st.raw_d.push(d_raw - d_true);
                st.v.push(a.state.speed_mps - v_true);
                st.by_age.entry(((f - start) / 10) as usize).or_default().push(a.state.d_m - d_true);
                if let Some(h) = scene.health(&a.id) {
                    st.steps += 1;
                    st.ess.push(h.ess_fraction);
                    st.components.push(h.components as f64);
                    st.rejected += usize::from(h.rejected);
                    st.refused += usize::from(h.refused_channels > 0);
                    st.reacquired += usize::from(h.reacquired);
                }
                for n in &a.neighbours {
                    if !n.present {
                        continue;
                    }
                    let (Some(&(ns, _nd, _)), Some(&(ns_raw, _))) =
                        (truth.get(&(n.id.clone(), f)), raw_now.get(n.id.as_str()))
                    else {
                        continue;
                    };
                    st.rel_s.push(n.state.s_m - a.state.s_m - (ns - s_true));
                    st.raw_rel_s.push(ns_raw - s_raw - (ns - s_true));
                }
            }
        }
    }
    st
}

fn main() {
    let csv = find_data().expect("US-101 data (GANTRACK_NGSIM_CSV)");
    let windows: Vec<Recording> =
        load_commonroad_windows(&csv, &LoadOptions::default()).expect("load").into_iter().map(|w| w.recording).collect();
    let validation: Vec<&Recording> = windows.iter().filter(|r| VALIDATION.contains(&r.name.as_str())).collect();
    let (widths, left_edge) = lane_widths(&validation);
    let lanes = LaneSpec { widths_m: widths, left_edge_d_m: left_edge };
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/highway");
    let model = std::sync::Arc::new(ServedModel::load("highway", &dir, InferenceBackend::F32).expect("model"));
    let only: Option<usize> = std::env::var("WINDOWS").ok().and_then(|v| v.parse().ok());
    let use_windows: Vec<&Recording> = validation.iter().copied().take(only.unwrap_or(validation.len())).collect();
    let args: Vec<String> = std::env::args().skip(1).collect();
    println!("| candidate | d | raw d | speed | rel_s | raw rel_s | ess frac | comps | rejected | refused | d by age (s) |");
    for arg in args {
        let card = match arg.as_str() {
            "none" => None,
            "card" => model.model.card.tracking.clone(),
            a => {
                let v: Vec<f64> = a.split(':').map(|x| x.parse().expect("number")).collect();
                Some(defaults(v[0] as usize, v[1], v[2], v[3], v[4], v[5], v[6] > 0.0))
            }
        };
        let _ = TrackingSetup::for_card(card.as_ref(), STATE_DIM, 100);
        let t0 = std::time::Instant::now();
        let s = run(&model, card.as_ref(), &use_windows, &lanes);
        let ages: Vec<String> = s.by_age.iter().map(|(k, v)| format!("{k}:{:.2}", rms(v))).collect();
        println!(
            "| {arg} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.2} | {:.3} | {:.3} | {} | {:.0}s",
            rms(&s.d),
            rms(&s.raw_d),
            rms(&s.v),
            rms(&s.rel_s),
            rms(&s.raw_rel_s),
            s.ess.iter().sum::<f64>() / s.ess.len().max(1) as f64,
            s.components.iter().sum::<f64>() / s.components.len().max(1) as f64,
            s.rejected as f64 / s.steps.max(1) as f64,
            s.refused as f64 / s.steps.max(1) as f64,
            ages.join(" "),
            t0.elapsed().as_secs_f64()
        );
    }
}
