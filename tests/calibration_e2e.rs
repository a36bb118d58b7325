//! End-to-end: `gantrack-serve` returns calibrated predictions by default. The
//! shipped model's card carries a split-conformal calibration; a one-off
//! prediction and a prediction from a tracked scene must show the card's
//! factors in their bands (against the raw samples of the same seed, asked for
//! with `uncalibrated`), keep the median and keep the populations positive.

mod common;

use std::path::Path;

use common::{Server, http, shipped_models};
use gantrack::service::pb;
use gantrack::service::pb::prediction_service_client::PredictionServiceClient;
use gantrack_core::model::calibration::{LOG_FLOOR, PredictionSource, ScaleSpace, SpreadCalibration};
use gantrack_core::model::read_card;
use gantrack_core::systems::lotka_volterra::{LvSettings, LvTrajectory};
use rand::SeedableRng;
use rand::rngs::StdRng;

const HORIZON: usize = 50;
const SAMPLES: usize = 100;

fn history(states: &[[f64; 2]]) -> Vec<pb::HistoryStep> {
    let obs = |id: &str, v: f64| pb::AgentObservation { agent_id: id.into(), values: vec![v], covariance: vec![] };
    states.iter().map(|s| pb::HistoryStep { agents: vec![obs("prey", s[0]), obs("predator", s[1])] }).collect()
}

fn options(uncalibrated: bool) -> pb::PredictionOptions {
    pb::PredictionOptions {
        horizon: HORIZON as u32,
        num_samples: SAMPLES as u32,
        num_representatives: 3,
        quantiles: vec![0.05, 0.5, 0.95],
        seed: Some(3),
        uncalibrated,
        ..Default::default()
    }
}

/// Checks that `calibrated` is `raw` with the factors of `cal` applied: same
/// medians, 5 % and 95 % quantiles moved away from the median by the step's
/// factor in the calibration's space (log, with raw values at or below
/// `LOG_FLOOR` taken as the floor: the generator's raw samples can be
/// negative; scaled values saturate at the floor), every sample and
/// representative positive.
fn check_bands(raw: &pb::Prediction, calibrated: &pb::Prediction, cal: &SpreadCalibration) {
    assert!(!raw.calibrated, "uncalibrated was asked for");
    assert!(calibrated.calibrated, "the default prediction must be calibrated");
    assert_eq!(calibrated.samples.len(), SAMPLES);
    let mut widened = 0;
    for (c, (r, k)) in raw.summary.iter().zip(&calibrated.summary).enumerate() {
        // Raw values through the calibration's map; calibrated ones are positive (checked
        // below) and may lie under the floor, so plain logs.
        let value =
            |s: &pb::AgentSummary, level_index: usize, t: usize| f64::from(s.quantiles[level_index].values[t] as f32);
        let q_raw = |level_index: usize, t: usize| ScaleSpace::Log.forward(value(r, level_index, t));
        let q_cal = |level_index: usize, t: usize| value(k, level_index, t).ln();
        for t in 0..HORIZON {
            let (m_raw, m_cal) = (q_raw(1, t), q_cal(1, t));
            assert!((m_raw - m_cal).abs() < 1e-5, "agent {c} step {t}: median moved {m_raw} -> {m_cal}");
            let f = cal.factor(t, c);
            for band in [0, 2] {
                // The map saturates at the floor (and at f32::MAX), as `SpreadCalibration::apply` documents.
                let expected = (m_raw + f * (q_raw(band, t) - m_raw)).clamp(LOG_FLOOR.ln(), f64::from(f32::MAX).ln());
                let got = q_cal(band, t);
                assert!(
                    (got - expected).abs() < 1e-4 + 1e-3 * (expected - m_raw).abs(),
                    "agent {c} step {t} quantile {band}: {got} against {expected} (factor {f})"
                );
            }
            // Wider in the calibration's space (in linear units a raw band reaching below 0
            // can lose its impossible part).
            if f > 1.0 && q_cal(2, t) - q_cal(0, t) > q_raw(2, t) - q_raw(0, t) {
                widened += 1;
            }
        }
    }
    let scaled =
        (0..2).flat_map(|c| (0..HORIZON).map(move |t| (t, c))).filter(|&(t, c)| cal.factor(t, c) > 1.0).count();
    assert_eq!(widened, scaled, "every band with a factor above 1 must be wider than the raw one");
    for s in calibrated.samples.iter().chain(&calibrated.representatives) {
        for a in &s.agents {
            assert!(a.values.iter().all(|v| v.is_finite() && *v > 0.0), "{:?}", a.values);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_bands_carry_the_cards_calibration() {
    let models = shipped_models();
    let card = read_card(&models.join("lotka-volterra")).unwrap();
    let calibration = card.calibration.clone().expect("the shipped lotka-volterra card carries a calibration");
    assert!(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/results/calibration.md").is_file(),
        "the calibration report is missing"
    );
    let server = Server::start(&models, &[]);
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let traj = LvTrajectory::sample(&LvSettings::default(), 0, &mut StdRng::seed_from_u64(5));

    // One-off prediction.
    let request = |uncalibrated| pb::PredictRequest {
        model: String::new(),
        history: history(&traj.history),
        timestamp: 1.0,
        options: Some(options(uncalibrated)),
    };
    let raw = c.predict(request(true)).await.unwrap().into_inner().prediction.unwrap();
    let calibrated = c.predict(request(false)).await.unwrap().into_inner().prediction.unwrap();
    check_bands(&raw, &calibrated, calibration.for_source(PredictionSource::History));

    // The HTTP API takes the same option and reports it.
    let mut body = serde_json::to_value(request(true)).unwrap();
    body["options"]["uncalibrated"] = serde_json::Value::Bool(true);
    let r = http(server.http, "POST", "/v1/predict", Some(&body.to_string()), &[]).unwrap();
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.json()["prediction"]["calibrated"], false);
    body["options"].as_object_mut().unwrap().remove("uncalibrated");
    let r = http(server.http, "POST", "/v1/predict", Some(&body.to_string()), &[]).unwrap();
    assert_eq!(r.json()["prediction"]["calibrated"], true, "{}", r.body);

    // A tracked scene: predictions from the posterior take the tracked calibration.
    let open = pb::OpenSceneRequest {
        scene_id: "calibrated".into(),
        options: Some(pb::SceneOptions {
            measurement_std: vec![0.05],
            seed: Some(7),
            initial_history: history(&traj.history),
            initial_timestamp: 1.0,
            ..Default::default()
        }),
    };
    c.open_scene(open).await.unwrap();
    let ask = |uncalibrated| pb::TrackRequest {
        scene_id: "calibrated".into(),
        predict: Some(options(uncalibrated)),
        ..Default::default()
    };
    let raw = c.update_scene(ask(true)).await.unwrap().into_inner().prediction.unwrap();
    let calibrated = c.update_scene(ask(false)).await.unwrap().into_inner().prediction.unwrap();
    check_bands(&raw, &calibrated, calibration.for_source(PredictionSource::Posterior));
}

/// The shipped highway model is calibrated too: a one-off Predict for a highway
/// history (the centre, a leader and a left neighbour present, the other slots
/// absent) says `calibrated: true`, keeps the medians, and widens every
/// continuous component's 5-95 % band of a present agent by the card's factor
/// (linear space) against the raw samples of the same seed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_highway_prediction_carries_the_cards_calibration() {
    let models = common::temp_dir("shipped-highway");
    common::copy_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("models/highway"), &models.join("highway"));
    let card = read_card(&models.join("highway")).unwrap();
    let cal = card.calibration.expect("the shipped highway card carries a calibration").predict;
    let server = Server::start(&models, &[]);
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let obs = |id: &str, values: Vec<f64>| pb::AgentObservation { agent_id: id.into(), values, covariance: vec![] };
    let history: Vec<pb::HistoryStep> = (0..10)
        .map(|t| {
            let t = f64::from(t);
            let absent = |id: &str, d: f64| obs(id, vec![150.0, d, 12.0, 0.0]);
            pb::HistoryStep {
                agents: vec![
                    obs("centre", vec![0.005 * t, 12.0]),
                    obs("leader", vec![25.0 + 0.1 * t, 0.0, 12.5, 1.0]),
                    obs("left_alongside", vec![2.0 - 0.2 * t, -3.6, 11.0, 1.0]),
                    absent("left_ahead", -3.66),
                    absent("right_alongside", 3.66),
                    absent("right_ahead", 3.66),
                ],
            }
        })
        .collect();
    let horizon = cal.horizon();
    let request = |uncalibrated| pb::PredictRequest {
        model: "highway".into(),
        history: history.clone(),
        timestamp: 1.8,
        options: Some(pb::PredictionOptions {
            horizon: horizon as u32,
            num_samples: SAMPLES as u32,
            quantiles: vec![0.05, 0.5, 0.95],
            seed: Some(3),
            uncalibrated,
            ..Default::default()
        }),
    };
    let raw = c.predict(request(true)).await.unwrap().into_inner().prediction.unwrap();
    let served = c.predict(request(false)).await.unwrap().into_inner().prediction.unwrap();
    assert!(!raw.calibrated);
    assert!(served.calibrated, "a default highway prediction must be calibrated");
    let system = gantrack_core::systems::build_system(&card.system).unwrap();
    let agents = system.agents();
    let mut checked = 0;
    for (a, (r, k)) in agents.iter().zip(raw.summary.iter().zip(&served.summary)) {
        if !matches!(a.id.as_str(), "centre" | "leader" | "left_alongside") {
            continue;
        }
        let d = a.state_indices.len();
        for (j, &component) in a.state_indices.iter().enumerate() {
            if a.components[j] == "present" {
                continue;
            }
            for t in 0..horizon {
                let q = |s: &pb::AgentSummary, level: usize| s.quantiles[level].values[t * d + j];
                let (m_raw, m_cal) = (q(r, 1), q(k, 1));
                assert!((m_raw - m_cal).abs() < 1e-4 * (1.0 + m_raw.abs()), "{} {t}: median moved", a.id);
                let f = cal.factor(t, component);
                for level in [0, 2] {
                    let expected = m_raw + f * (q(r, level) - m_raw);
                    let got = q(k, level);
                    assert!(
                        (got - expected).abs() < 1e-3 * (1.0 + (expected - m_raw).abs()),
                        "{}.{} step {t}: {got} against {expected} (factor {f})",
                        a.id,
                        a.components[j]
                    );
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, (2 + 3 + 3) * horizon);
}
