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
//! `default`. The data comes from `GANTRACK_ETH_UCY_DIR` or `shared/data/eth-ucy` in a
//! parent directory.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use gantrack::service::config::{Defaults, Limits};
use gantrack::service::detections::people::{PeopleScene, PersonDetection, PositionChain, fallback_tracking};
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
