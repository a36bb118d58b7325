//! Highway benchmarks (a bench binary, `cargo bench --bench highway`), one thread:
//!
//! - `real_load`: reading the 22 real CommonRoad windows (CSV + lanelet XML);
//! - `real_smooth`: EKF + RTS smoothing of every real track;
//! - `real_extract`: six-car scene extraction from the smoothed windows (the
//!   cases the study scores);
//! - `rollout_100x25`: 100 sampled 25-step futures of one real case with the
//!   vehicle model (the shipped `models/highway` when present, else random
//!   weights of the same sizes: the cost does not depend on the values),
//!   sliding window, through the six-car scene system.
//!
//! The training step of the vehicle sizes is in the core bench. Cases run
//! round-robin so machine load hits them alike. Prints a table and, with
//! `--json FILE`, writes the medians. Options: `--reps N` (default 10),
//! `--warmup N` (1), `--only SUBSTRING`, `--csv PATH`, `--model DIR`.

use std::path::Path;
use std::time::Instant;

use gantrack_core::model::normaliser::Normaliser;
use gantrack_core::systems::highway::{ACTION_DIM, CURRENT_STEP, FUTURE_STEPS, HighwayScene, STATE_DIM};
use gantrack_highway::commonroad::load_commonroad_csv;
use gantrack_highway::dataset::DEFAULT_REAL_CSV;
use gantrack_highway::scenes::{SceneConfig, extract_cases};
use gantrack_highway::smoothing::{EkfConfig, smooth_recording};
use gantrack_infer::inference::GeneratorWeights;
use gantrack_infer::model::load_model;
use gantrack_infer::rollout::{Predictor, RolloutMode};
use gantrack_studies::jobs::highway::vehicle_config;
use rand::SeedableRng;
use rand::rngs::StdRng;

type Case = (String, Box<dyn FnMut()>);

fn quantile(sorted: &[f64], p: f64) -> f64 {
    let pos = p * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn predictor(model_dir: &str) -> Predictor {
    if Path::new(model_dir).join("card.json").exists() {
        match load_model(Path::new(model_dir), Some(gantrack_core::systems::highway::KIND)) {
            Ok(m) => return m.predictor,
            Err(e) => eprintln!("cannot load {model_dir} ({e}); using random weights"),
        }
    }
    let config = vehicle_config();
    let weights = GeneratorWeights::init(&config, &mut StdRng::seed_from_u64(0)).expect("weights");
    Predictor::new(config, weights, Normaliser::identity(STATE_DIM, ACTION_DIM)).expect("predictor")
}

fn main() {
    // SAFETY: first thing in main, before any thread exists.
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let reps: usize = arg("--reps").and_then(|v| v.parse().ok()).unwrap_or(10);
    let warmup: usize = arg("--warmup").and_then(|v| v.parse().ok()).unwrap_or(1);
    let csv = arg("--csv").unwrap_or_else(|| DEFAULT_REAL_CSV.to_string());
    let model_dir =
        arg("--model").unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/highway").to_string());
    if !Path::new(&csv).exists() {
        eprintln!("{csv} not found: nothing to benchmark");
        return;
    }
    let raw = load_commonroad_csv(&csv).expect("load");
    let smoothed: Vec<_> = raw.iter().map(|r| smooth_recording(r, &EkfConfig::default()).expect("smooth")).collect();
    let (cases_found, _) = extract_cases(&smoothed, &SceneConfig::default()).expect("extract");
    println!(
        "{} windows, {} tracks, {} cases",
        raw.len(),
        raw.iter().map(|r| r.tracks.len()).sum::<usize>(),
        cases_found.len()
    );

    let mut cases: Vec<Case> = Vec::new();
    let path = csv.clone();
    cases.push((
        "real_load".into(),
        Box::new(move || {
            std::hint::black_box(load_commonroad_csv(&path).expect("load"));
        }),
    ));
    let raw_for_smoothing = raw.clone();
    cases.push((
        "real_smooth".into(),
        Box::new(move || {
            for r in &raw_for_smoothing {
                std::hint::black_box(smooth_recording(r, &EkfConfig::default()).expect("smooth"));
            }
        }),
    ));
    let for_extraction = smoothed.clone();
    cases.push((
        "real_extract".into(),
        Box::new(move || {
            std::hint::black_box(extract_cases(&for_extraction, &SceneConfig::default()).expect("extract"));
        }),
    ));
    let p = predictor(&model_dir);
    let case = cases_found.first().expect("at least one case").clone();
    let h = p.config().history_len;
    let window = case.states[(CURRENT_STEP + 1 - h) * STATE_DIM..(CURRENT_STEP + 1) * STATE_DIM].to_vec();
    let histories: Vec<f32> = (0..100).flat_map(|_| window.clone()).collect();
    let system = HighwayScene::new();
    let mut rng = StdRng::seed_from_u64(1);
    cases.push((
        "rollout_100x25".into(),
        Box::new(move || {
            let out = p
                .rollout_with_mode(&system, &histories, 100, FUTURE_STEPS, RolloutMode::SlidingWindow, &mut rng)
                .expect("rollout");
            std::hint::black_box(out);
        }),
    ));
    if let Some(filter) = arg("--only") {
        cases.retain(|(name, _)| name.contains(filter.as_str()));
    }

    let mut times: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
    for round in 0..warmup + reps {
        for (i, (_, run)) in cases.iter_mut().enumerate() {
            let t0 = Instant::now();
            run();
            if round >= warmup {
                times[i].push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    println!("{:<20} {:>10} {:>10} {:>10} {:>10}", "case", "median ms", "p25", "p75", "min");
    let mut out = serde_json::Map::new();
    for ((name, _), t) in cases.iter().zip(&mut times) {
        t.sort_by(f64::total_cmp);
        let (med, p25, p75, min) = (quantile(t, 0.5), quantile(t, 0.25), quantile(t, 0.75), t[0]);
        println!("{name:<20} {med:>10.2} {p25:>10.2} {p75:>10.2} {min:>10.2}");
        out.insert(
            name.clone(),
            serde_json::json!({"median_ms": med, "p25_ms": p25, "p75_ms": p75, "min_ms": min, "reps": t.len()}),
        );
    }
    if let Some(path) = arg("--json") {
        let text = serde_json::to_string_pretty(&out).unwrap_or_default();
        if let Err(e) = std::fs::write(&path, text) {
            eprintln!("cannot write {path}: {e}");
        }
    }
}
