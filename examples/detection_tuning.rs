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
fn defaults(
    particles: usize,
    q_lat: f64,
    q_lon: f64,
    q_vel: f64,
    roughening: f64,
    gate: f64,
    guided: bool,
) -> TrackingDefaults {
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

fn run(
    model: &std::sync::Arc<ServedModel>,
    card: Option<&TrackingDefaults>,
    windows: &[&Recording],
    lanes: &LaneSpec,
) -> Stats {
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
                people: Vec::new(),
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

/// CV estimates `(s, d, speed)` of every vehicle at every frame.
/// One coordinate's constant-velocity Kalman state: mean and covariance.
type CvState = ([f64; 2], [[f64; 2]; 2]);

fn cv_estimates(frames: &Frames, q: (f64, f64), period: f64) -> Truth {
    let r = NOISE_M * NOISE_M;
    let mut filters: BTreeMap<String, (CvState, CvState, i64)> = BTreeMap::new();
    let mut out = Truth::new();
    let step = |x: &mut [f64; 2], p: &mut [[f64; 2]; 2], dt: f64, q: f64, z: f64| {
        x[0] += x[1] * dt;
        let p00 = p[0][0] + dt * (p[1][0] + p[0][1]) + dt * dt * p[1][1] + q * dt.powi(3) / 3.0;
        let p01 = p[0][1] + dt * p[1][1] + q * dt * dt / 2.0;
        let p11 = p[1][1] + q * dt;
        *p = [[p00, p01], [p01, p11]];
        let sv = p[0][0] + r;
        let k = [p[0][0] / sv, p[1][0] / sv];
        let y = z - x[0];
        x[0] += k[0] * y;
        x[1] += k[1] * y;
        let q0 = *p;
        *p = [
            [(1.0 - k[0]) * q0[0][0], (1.0 - k[0]) * q0[0][1]],
            [q0[1][0] - k[1] * q0[0][0], q0[1][1] - k[1] * q0[0][1]],
        ];
    };
    for (&f, dets) in frames {
        for (id, s, d) in dets {
            let e = filters.entry(id.clone()).or_insert((
                ([*s, 0.0], [[r, 0.0], [0.0, 100.0]]),
                ([*d, 0.0], [[r, 0.0], [0.0, 100.0]]),
                f,
            ));
            if e.2 != f {
                let dt = (f - e.2) as f64 * period;
                step(&mut e.0.0, &mut e.0.1, dt, q.0, *s);
                step(&mut e.1.0, &mut e.1.1, dt, q.1, *d);
                e.2 = f;
            }
            out.insert((id.clone(), f), (e.0.0[0], e.1.0[0], e.0.0[1]));
        }
    }
    out
}

/// A simulated 5-lane scene (the simulator's defaults, `seed`), `duration_s` long.
fn simulated(seed: u64, duration_s: f64) -> Recording {
    // A vehicle crosses the default 700-m section in under 300 grid steps (at most 248 seen
    // with seed 1): twice that length gives 300-step blocks.
    let config = gantrack_highway::simulator::SimulatorConfig {
        seed,
        duration_s,
        section_length_m: 1400.0,
        ..Default::default()
    };
    gantrack_highway::simulator::simulate(&config).expect("simulate").recording
}

/// Long streams: per vehicle of interest (in view for the whole block), its first
/// `BLOCK` grid steps after a 2-s warm-up form one block.
const BLOCK: usize = 300;

/// One step of a block: (tracked d error, raw d error, CV d error, inside the 90 % band,
/// tracked speed error, CV speed error).
type BlockStep = (f64, f64, f64, bool, f64, f64);

fn long_streams(
    model: &std::sync::Arc<ServedModel>,
    card: Option<&TrackingDefaults>,
    r: &Recording,
    q_cv: (f64, f64),
    interest: usize,
    seed: u64,
) {
    let lanes = LaneSpec { widths_m: vec![3.7; 5], left_edge_d_m: 0.0 };
    let (frames, truth) = noisy_frames(r, seed);
    let cv = cv_estimates(&frames, q_cv, r.sample_period_s);
    let first = *frames.keys().next().unwrap();
    // Vehicles in view for warm-up + block (frames at 10 Hz, grid 0.2 s), entering after the start.
    let need = (2 * (BLOCK + 10) + 2) as i64;
    let mut long: Vec<String> = r
        .tracks
        .iter()
        .filter(|t| {
            t.first_frame().is_some_and(|f| f > first)
                && t.last_frame().zip(t.first_frame()).is_some_and(|(l, f)| l - f >= need)
        })
        .map(|t| t.vehicle_id.to_string())
        .collect();
    long.sort();
    long.truncate(interest);
    // An empty list would track every vehicle (the scene's default): refuse instead.
    assert!(!long.is_empty(), "no vehicle is in view for {need} frames; simulate a longer section");
    let spec = DetectionSceneSpec {
        lanes: lanes.clone(),
        seed: Some(11),
        of_interest: long.clone(),
        max_agents: 256,
        ..Default::default()
    };
    let plan = spec.plan(&Limits::default(), &Defaults::default(), card, || 0).expect("plan");
    let mut scene = DetectionScene::new(model.clone(), plan).expect("scene");
    // per vehicle and step: (tracked d err, raw d err, cv d err, covered, tracked and cv speed err)
    let mut blocks: BTreeMap<String, Vec<BlockStep>> = BTreeMap::new();
    for (&f, dets) in &frames {
        let t = (f - first) as f64 * r.sample_period_s;
        let frame = DetectionFrame {
            timestamp: t,
            detections: dets
                .iter()
                .filter(|(_, _, d)| *d > -1.5 && *d < 3.7 * 5.0 + 1.5)
                .map(|(id, s, d)| Detection { id: id.clone(), s_m: *s, d_m: *d, speed_mps: None })
                .collect(),
            people: Vec::new(),
        };
        let out = scene.push(&frame, &DetectionPrediction::default(), 20, 10).expect("push");
        if out.steps_processed == 0 || out.grid_time.is_none_or(|g| (g - t).abs() > 1e-6) {
            continue;
        }
        let raw_now: BTreeMap<&str, (f64, f64)> = dets.iter().map(|(id, s, d)| (id.as_str(), (*s, *d))).collect();
        for a in out.answers.iter().filter(|a| a.tracking) {
            let key = (a.id.clone(), f);
            let (Some(&(_, d_true, v_true)), Some(&(_, d_raw)), Some(&(_, d_cv, v_cv)), Some(h)) =
                (truth.get(&key), raw_now.get(a.id.as_str()), cv.get(&key), scene.health(&a.id))
            else {
                continue;
            };
            let b = blocks.entry(a.id.clone()).or_default();
            let e = a.state.d_m - d_true;
            let covered = -h.offset_band90.0 <= -e && -e <= h.offset_band90.1;
            b.push((e, d_raw - d_true, d_cv - d_true, covered, a.state.speed_mps - v_true, v_cv - v_true));
        }
    }
    let (mut below_raw, mut within, mut n, mut cov, mut cov_n) = (0, 0, 0, 0, 0);
    let mut pooled = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (id, b) in &blocks {
        if b.len() < BLOCK {
            println!("  {id}: only {} tracked steps", b.len());
            continue;
        }
        let b = &b[..BLOCK];
        let col = |k: usize| -> Vec<f64> { b.iter().map(|x| [x.0, x.1, x.2, x.4, x.5][k]).collect() };
        let (t, raw, c) = (rms(&col(0)), rms(&col(1)), rms(&col(2)));
        n += 1;
        below_raw += usize::from(t < raw);
        within += usize::from(t <= 1.5 * c);
        cov += b.iter().filter(|x| x.3).count();
        cov_n += b.len();
        pooled.0.extend(col(0));
        pooled.1.extend(col(1));
        pooled.2.extend(col(2));
        pooled.3.extend(col(3));
        pooled.4.extend(col(4));
        println!("  {id}: d RMSE tracked {t:.3} raw {raw:.3} cv {c:.3}");
    }
    println!(
        "blocks {n}: tracked below raw {below_raw}, within 1.5x CV {within}; pooled d RMSE tracked {:.3} raw {:.3} cv {:.3}; speed tracked {:.3} cv {:.3}; 90% coverage {:.3}",
        rms(&pooled.0),
        rms(&pooled.1),
        rms(&pooled.2),
        rms(&pooled.3),
        rms(&pooled.4),
        cov as f64 / cov_n.max(1) as f64
    );
}

fn parse_card(model: &ServedModel, arg: &str) -> Option<TrackingDefaults> {
    match arg {
        "none" => None,
        "card" => model.model.card.tracking.clone(),
        a => {
            let v: Vec<f64> = a.split(':').map(|x| x.parse().expect("number")).collect();
            Some(defaults(v[0] as usize, v[1], v[2], v[3], v[4], v[5], v[6] > 0.0))
        }
    }
}

fn main() {
    // `WRITE_CARD=<file with the fit's description>`: writes the first candidate into
    // models/highway/card.json as its tracking defaults.
    if let Ok(note) = std::env::var("WRITE_CARD") {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/highway");
        let mut card = gantrack_core::model::read_card(&dir).expect("card");
        let arg = std::env::args().nth(1).expect("a candidate");
        let model = ServedModel::load("highway", &dir, InferenceBackend::F32).expect("model");
        let mut defaults = parse_card(&model, &arg).expect("a candidate with values");
        let method = std::fs::read_to_string(&note).expect("fit note");
        defaults.fit = Some(gantrack_core::model::tracking::TrackingFit {
            data: "the 5 US-101 validation windows of the highway study (USA_US101-12, -18, -27, -3, -8), streamed as raw detections (positions only, noise 0.3 m, seeds 100-104) into detection scenes; never the test windows".into(),
            method: method.trim().to_string(),
            candidates: Vec::new(),
            crate_version: env!("CARGO_PKG_VERSION").into(),
        });
        defaults.validate(STATE_DIM).expect("valid defaults");
        card.tracking = Some(defaults);
        gantrack_core::model::write_card(&dir, &card).expect("write card");
        println!("wrote {}", dir.join("card.json").display());
        return;
    }
    if let Ok(seed) = std::env::var("SIM") {
        let seed: u64 = seed.parse().expect("SIM seed");
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/highway");
        let model = std::sync::Arc::new(ServedModel::load("highway", &dir, InferenceBackend::F32).expect("model"));
        let r = simulated(seed, 150.0);
        let q_cv: (f64, f64) = (1.0, 0.03);
        let interest: usize = std::env::var("INTEREST").ok().and_then(|v| v.parse().ok()).unwrap_or(8);
        for arg in std::env::args().skip(1) {
            println!("{arg}:");
            let t0 = std::time::Instant::now();
            long_streams(&model, parse_card(&model, &arg).as_ref(), &r, q_cv, interest, seed + 1000);
            println!("  ({:.0} s)", t0.elapsed().as_secs_f64());
        }
        return;
    }
    let csv = find_data().expect("US-101 data (GANTRACK_NGSIM_CSV)");
    let windows: Vec<Recording> = load_commonroad_windows(&csv, &LoadOptions::default())
        .expect("load")
        .into_iter()
        .map(|w| w.recording)
        .collect();
    // The pinned split's validation windows (crates/highway/splits/us101.json), never its test windows.
    let pinned = gantrack_highway::pinned_split::PinnedSplit::us101()
        .and_then(|s| s.sets(None))
        .expect("the pinned US-101 split");
    let validation: Vec<&Recording> = windows.iter().filter(|r| pinned.validation.contains(&r.name)).collect();
    let (widths, left_edge) = lane_widths(&validation);
    let lanes = LaneSpec { widths_m: widths, left_edge_d_m: left_edge };
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/highway");
    let model = std::sync::Arc::new(ServedModel::load("highway", &dir, InferenceBackend::F32).expect("model"));
    let only: Option<usize> = std::env::var("WINDOWS").ok().and_then(|v| v.parse().ok());
    let use_windows: Vec<&Recording> = validation.iter().copied().take(only.unwrap_or(validation.len())).collect();
    let args: Vec<String> = std::env::args().skip(1).collect();
    println!(
        "| candidate | d | raw d | speed | rel_s | raw rel_s | ess frac | comps | rejected | refused | d by age (s) |"
    );
    for arg in args {
        let card = parse_card(&model, &arg);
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
