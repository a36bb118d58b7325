//! The filter settings of pedestrian detection scenes for a pedestrian card without
//! tracking defaults, chosen on ETH/UCY VALIDATION files only (never a test recording):
//! streams a stretch of each validation file, with Gaussian noise on every position, into
//! an in-process [`PeopleScene`] of the ETH split's benchmark model
//! (`study-models/eth-ucy/eth`) built with candidate settings, and prints per candidate the
//! tracked position RMSE against the annotation, the raw detections' and the persons'
//! constant-velocity tracks'.
//!
//! `cargo run --release --example people_tuning -- [candidates...]` where a candidate is
//! `particles:q_vel:q_rel:chain[:q_track]` (chain `d` = displacement, `t` = track velocity;
//! `q_track` the tracks' white-noise acceleration, m²/s³), or
//! `default`.
//!
//! `cargo run --release --example people_tuning -- --forecast` instead scores the
//! [`ForecastSource`] choice with the default settings: each validation file's first
//! [`FORECAST_STEPS`] steps streamed with a 12-step, 20-sample forecast per tracked person,
//! once with noise [`NOISE_M`] and once without, per source: the 5-95 % band coverage of the
//! annotated future (x, y, their mean, both) and the ego's best-of-20 ADE/FDE over the
//! forecasts with a full 4.8 s annotated future. Decision rule, fixed before the run: the
//! source whose mean per-axis coverage (noise 0.2 m, nominal 0.90) lies in 0.85-0.95 if
//! exactly one does; otherwise the lower best-of-20 ADE on the same noisy stream.
//!
//! The data comes from `GANTRACK_ETH_UCY_DIR` or `shared/data/eth-ucy` in a
//! parent directory.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use gantrack::service::config::{Defaults, Limits};
use gantrack::service::detections::people::{
    ForecastSource, PeopleScene, PersonDetection, PositionChain, fallback_tracking,
};
use gantrack::service::detections::{DetectionFrame, DetectionPrediction, DetectionSceneSpec};
use gantrack::service::models::ServedModel;
use gantrack_core::systems::{DetectionFrameKind, detection_frame};
use gantrack_infer::inference::InferenceBackend;
use gantrack_infer::tracking::ComponentNoise;
use gantrack_pedestrian::eth_ucy::{FRAME_STEP, Recording, find_data_dir};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

/// Validation files of the ETH split (its model was selected on these; none is biwi_eth).
const VALIDATION: [&str; 3] = ["biwi_hotel_val", "crowds_zara01_val", "crowds_zara02_val"];
const NOISE_M: f64 = 0.2;
const STEPS: usize = 150;
/// Steps streamed per validation file when scoring forecasts.
const FORECAST_STEPS: usize = 200;
/// Forecast horizon (steps of 0.4 s) and samples: the benchmark's 12 and 20.
const HORIZON: usize = 12;
const SAMPLES: usize = 20;

/// Forecast scores of one source over the validation streams.
#[derive(Default)]
struct ForecastScore {
    /// (inside x band, inside y band) per forecast step with an annotated future.
    inside: Vec<(bool, bool)>,
    /// Best-of-20 (ADE, FDE) of the ego per forecast with a full annotated future.
    best_of: Vec<(f64, f64)>,
}

impl ForecastScore {
    fn coverage(&self) -> (f64, f64, f64) {
        let n = self.inside.len().max(1) as f64;
        let c = |f: fn(&(bool, bool)) -> bool| self.inside.iter().filter(|x| f(x)).count() as f64 / n;
        (c(|x| x.0), c(|x| x.1), c(|x| x.0 && x.1))
    }

    fn ade_fde(&self) -> (f64, f64) {
        let n = self.best_of.len().max(1) as f64;
        (self.best_of.iter().map(|b| b.0).sum::<f64>() / n, self.best_of.iter().map(|b| b.1).sum::<f64>() / n)
    }
}

fn score_forecasts(
    model: &Arc<ServedModel>,
    source: ForecastSource,
    rec: &Recording,
    (noise, seed): (f64, u64),
    out: &mut ForecastScore,
) -> Result<(), String> {
    let DetectionFrameKind::World(system) = detection_frame(&model.model.card.system).map_err(|e| e.to_string())?
    else {
        return Err("not a pedestrian model".into());
    };
    let tracking = fallback_tracking(&system, Defaults::default().particles);
    let spec = DetectionSceneSpec { seed: Some(11), ..Default::default() };
    let plan =
        spec.plan_with(&Limits::default(), &Defaults::default(), tracking, NOISE_M, || 0).map_err(|e| e.to_string())?;
    let mut scene =
        PeopleScene::new(model.clone(), system, plan).map_err(|e| e.to_string())?.with_forecast_source(source);
    let mut rng = StdRng::seed_from_u64(seed);
    let normal = Normal::new(0.0, 1.0).map_err(|e| e.to_string())?;
    let predict = DetectionPrediction { horizon: HORIZON, num_samples: SAMPLES, include_samples: true, seed: Some(5) };
    let f0 = rec.frames[0];
    for i in 0..rec.frames.len().min(FORECAST_STEPS) {
        let t = ((rec.frames[i] - f0) / FRAME_STEP) as f64 * 0.4;
        let people = rec.detections[i]
            .iter()
            .map(|d| PersonDetection {
                id: d.ped.to_string(),
                x_m: d.pos[0] + noise * normal.sample(&mut rng),
                y_m: d.pos[1] + noise * normal.sample(&mut rng),
            })
            .collect();
        let frame = DetectionFrame { timestamp: t, detections: Vec::new(), people };
        let answer = scene.push(&frame, &predict, SAMPLES, 1_000_000).map_err(|e| e.to_string())?;
        for a in answer.people.iter().filter(|a| a.tracking) {
            let Some(fc) = a.forecast.as_ref().and_then(|f| f.people.first()) else { continue };
            let Ok(ped) = a.id.parse::<i64>() else { continue };
            let mut future = Vec::with_capacity(HORIZON);
            for h in 0..HORIZON {
                let j = rec.frames.iter().position(|&f| f == rec.frames[i] + FRAME_STEP * (h as i64 + 1));
                let Some(q) = j.and_then(|j| rec.position(j, ped)) else { continue };
                let inside = |b: [f64; 2], v: f64| (b[0]..=b[1]).contains(&v);
                out.inside.push((inside(fc.band_x_m[h], q[0]), inside(fc.band_y_m[h], q[1])));
                future.push(q);
            }
            if future.len() == HORIZON && fc.samples.len() == SAMPLES * HORIZON * 2 {
                let (mut ade, mut fde) = (f64::INFINITY, f64::INFINITY);
                for s in fc.samples.chunks_exact(HORIZON * 2) {
                    let e: Vec<f64> =
                        (0..HORIZON).map(|h| (s[2 * h] - future[h][0]).hypot(s[2 * h + 1] - future[h][1])).collect();
                    ade = ade.min(e.iter().sum::<f64>() / HORIZON as f64);
                    fde = fde.min(e[HORIZON - 1]);
                }
                out.best_of.push((ade, fde));
            }
        }
    }
    Ok(())
}

/// Scores both forecast sources on the validation files and applies the stated rule.
fn forecast_choice(model: &Arc<ServedModel>, recordings: &[Recording]) -> Result<(), String> {
    println!("validation {VALIDATION:?}, first {FORECAST_STEPS} steps, {HORIZON}-step {SAMPLES}-sample forecasts");
    println!(
        "| source | noise (m) | coverage x | y | mean | both | forecast steps | best-of-{SAMPLES} ADE | FDE | forecasts |"
    );
    let mut noisy = Vec::new();
    for source in [ForecastSource::Model, ForecastSource::Filter] {
        for noise in [NOISE_M, 0.0] {
            let mut score = ForecastScore::default();
            for (i, r) in recordings.iter().enumerate() {
                score_forecasts(model, source, r, (noise, 200 + i as u64), &mut score)?;
            }
            let (cx, cy, both) = score.coverage();
            let (ade, fde) = score.ade_fde();
            let mean = (cx + cy) / 2.0;
            println!(
                "| {source:?} | {noise} | {cx:.3} | {cy:.3} | {mean:.3} | {both:.3} | {} | {ade:.3} | {fde:.3} | {} |",
                score.inside.len(),
                score.best_of.len()
            );
            if noise > 0.0 {
                noisy.push((source, mean, ade));
            }
        }
    }
    let in_band: Vec<_> = noisy.iter().filter(|n| (0.85..=0.95).contains(&n.1)).collect();
    let chosen = match in_band.as_slice() {
        [one] => (one.0, "the only one with coverage in 0.85-0.95"),
        _ => {
            let best = noisy.iter().min_by(|a, b| a.2.total_cmp(&b.2)).ok_or("no source scored")?;
            (best.0, "coverage does not decide; the lower best-of-20 ADE")
        }
    };
    println!("chosen: {:?} ({})", chosen.0, chosen.1);
    Ok(())
}

#[derive(Default)]
struct Errors {
    tracked: Vec<f64>,
    raw: Vec<f64>,
    track: Vec<f64>,
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

fn run(model: &Arc<ServedModel>, candidate: &str, rec: &Recording, seed: u64, e: &mut Errors) -> Result<(), String> {
    let DetectionFrameKind::World(system) = detection_frame(&model.model.card.system).map_err(|e| e.to_string())?
    else {
        return Err("not a pedestrian model".into());
    };
    let parts: Vec<&str> = candidate.split(':').collect();
    let (particles, chain) = match parts.as_slice() {
        [p, _, _, c, ..] => (
            p.parse().map_err(|_| "particles")?,
            if *c == "t" { PositionChain::TrackVelocity } else { PositionChain::Displacement },
        ),
        _ => (Defaults::default().particles, gantrack::service::detections::people::DEFAULT_POSITION_CHAIN),
    };
    let mut tracking = fallback_tracking(&system, particles);
    if let [_, qv, qr, _, ..] = parts.as_slice() {
        let (qv, qr): (f32, f32) = (qv.parse().map_err(|_| "q_vel")?, qr.parse().map_err(|_| "q_rel")?);
        tracking.noise = tracking
            .noise
            .iter()
            .enumerate()
            .map(|(i, c)| match c {
                ComponentNoise::None => ComponentNoise::None,
                _ if i >= 2 && (i - 2) % 5 < 2 => ComponentNoise::Additive(qr),
                _ => ComponentNoise::Additive(qv),
            })
            .collect();
    }
    let spec = DetectionSceneSpec { seed: Some(11), ..Default::default() };
    let plan =
        spec.plan_with(&Limits::default(), &Defaults::default(), tracking, NOISE_M, || 0).map_err(|e| e.to_string())?;
    let mut scene =
        PeopleScene::new(model.clone(), system, plan).map_err(|e| e.to_string())?.with_position_chain(chain);
    if let Some(q) = parts.get(4) {
        scene = scene.with_track_accel_noise(q.parse().map_err(|_| "q_track")?);
    }
    let mut rng = StdRng::seed_from_u64(seed);
    let normal = Normal::new(0.0, NOISE_M).map_err(|e| e.to_string())?;
    let f0 = rec.frames[0];
    for i in 0..rec.frames.len().min(STEPS) {
        let t = ((rec.frames[i] - f0) / FRAME_STEP) as f64 * 0.4;
        let mut raw = BTreeMap::new();
        for d in &rec.detections[i] {
            raw.insert(
                d.ped.to_string(),
                ([d.pos[0] + normal.sample(&mut rng), d.pos[1] + normal.sample(&mut rng)], d.pos),
            );
        }
        let people = raw.iter().map(|(id, (z, _))| PersonDetection { id: id.clone(), x_m: z[0], y_m: z[1] }).collect();
        let frame = DetectionFrame { timestamp: t, detections: Vec::new(), people };
        let out = scene.push(&frame, &DetectionPrediction::default(), 20, 1_000_000).map_err(|e| e.to_string())?;
        for a in out.people.iter().filter(|a| a.tracking) {
            let Some((z, truth)) = raw.get(&a.id) else { continue };
            let d = |p: [f64; 2]| (p[0] - truth[0]).hypot(p[1] - truth[1]);
            e.tracked.push(d([a.state.x_m, a.state.y_m]));
            e.raw.push(d(*z));
            if let Some(tr) = scene.track(&a.id) {
                e.track.push(d([tr.x_m, tr.y_m]));
            }
        }
    }
    Ok(())
}

fn main() -> Result<(), String> {
    let dir = find_data_dir().map_err(|e| e.to_string())?;
    let recordings: Vec<Recording> = VALIDATION
        .iter()
        .map(|n| Recording::read(n, &dir.join("val").join(format!("{n}.txt"))).map_err(|e| e.to_string()))
        .collect::<Result<_, _>>()?;
    let model_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("study-models/eth-ucy/eth");
    let model = Arc::new(ServedModel::load("eth", &model_dir, InferenceBackend::F32)?);
    let mut candidates: Vec<String> = std::env::args().skip(1).collect();
    if candidates.first().map(String::as_str) == Some("--forecast") {
        return forecast_choice(&model, &recordings);
    }
    if candidates.is_empty() {
        candidates.push("default".into());
    }
    println!("validation {VALIDATION:?}, noise {NOISE_M} m per axis, first {STEPS} steps of each");
    println!("| candidate | tracked | raw | CV track | n |");
    for c in &candidates {
        let mut e = Errors::default();
        for (i, r) in recordings.iter().enumerate() {
            run(&model, c, r, 100 + i as u64, &mut e)?;
        }
        println!("| {c} | {:.3} | {:.3} | {:.3} | {} |", rms(&e.tracked), rms(&e.raw), rms(&e.track), e.tracked.len());
    }
    Ok(())
}
