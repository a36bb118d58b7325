//! The served pedestrian model (`models/pedestrian`) end to end through the
//! real `gantrack-serve`: state-level `Predict` over gRPC and HTTP, a tracked
//! state-level scene, and physically impossible inputs answered 400 /
//! INVALID_ARGUMENT. The scene is a small crowd of straight walkers encoded by
//! the pedestrian system itself (`PedestrianScene::encode_window`): the ego and
//! its neighbours in the ego's frame, as a client of state-level scenes sends them.

mod common;

use std::path::{Path, PathBuf};

use common::{Server, copy_dir, http, temp_dir};
use gantrack::service::pb;
use gantrack::service::pb::prediction_service_client::PredictionServiceClient;
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::pedestrian::{Crowd, HISTORY_STEPS, PedestrianScene, STEP_PERIOD_S, state_slot};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use tokio_stream::StreamExt;

/// A models directory holding only the shipped pedestrian model.
fn pedestrian_models() -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = temp_dir("shipped-pedestrian");
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models").join("pedestrian");
        assert!(shipped.join("card.json").is_file(), "models/pedestrian is not shipped");
        copy_dir(&shipped, &dir.join("pedestrian"));
        dir
    })
    .clone()
}

/// Five walkers over `steps` steps of 0.4 s: the ego at 1.3 m/s heading 30
/// degrees, a companion 0.8 m to its left at the same velocity, a follower
/// 1.2 m behind and 1 m to its right, a slower walker (1 m/s) ahead-right
/// whom the ego closes in on, and one 20 m away (beyond the neighbour radius).
/// Distances keep their order, so the slots hold the same walkers throughout.
fn crowd(steps: usize) -> Crowd {
    let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
    let world = |along: f64, left: f64| [10.0 + c * along - s * left, 5.0 + s * along + c * left];
    let mut crowd = Crowd::new(5, steps);
    for t in 0..steps {
        let time = STEP_PERIOD_S * t as f64;
        let x = 1.3 * time;
        crowd.set(0, t, Some(world(x, 0.0)));
        crowd.set(1, t, Some(world(x, 0.8)));
        crowd.set(2, t, Some(world(x - 1.2, -1.0)));
        crowd.set(3, t, Some(world(2.5 + 1.0 * time, -2.5)));
        crowd.set(4, t, Some(world(x, 20.0)));
    }
    crowd
}

/// The ego's scene window ending at step `c` (`HISTORY_STEPS` states).
fn window(scene: &PedestrianScene, crowd: &Crowd, c: usize) -> Vec<Vec<f64>> {
    let sd = scene.state_dim();
    let mut w = vec![0.0f32; HISTORY_STEPS * sd];
    scene.encode_window(crowd, 0, c, &crowd.candidates(c), &mut w).expect("the ego has a full window");
    w.chunks(sd).map(|s| s.iter().map(|&v| f64::from(v)).collect()).collect()
}

/// A state as the service's agents: `ego` (vx, vy) and `neighbour_k` (5 values).
fn observations(scene: &PedestrianScene, state: &[f64]) -> Vec<pb::AgentObservation> {
    scene
        .agents()
        .into_iter()
        .map(|a| pb::AgentObservation {
            agent_id: a.id,
            values: a.state_indices.iter().map(|&i| state[i]).collect(),
            covariance: vec![],
        })
        .collect()
}

fn history(scene: &PedestrianScene, states: &[Vec<f64>]) -> Vec<pb::HistoryStep> {
    states.iter().map(|s| pb::HistoryStep { agents: observations(scene, s) }).collect()
}

fn request(scene: &PedestrianScene, states: &[Vec<f64>]) -> pb::PredictRequest {
    pb::PredictRequest {
        model: "pedestrian".into(),
        history: history(scene, states),
        timestamp: 2.8,
        options: Some(pb::PredictionOptions {
            horizon: 12,
            num_samples: 100,
            num_representatives: 3,
            quantiles: vec![0.05, 0.5, 0.95],
            seed: Some(5),
            ..Default::default()
        }),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predict_serves_the_pedestrian_model_over_grpc_and_http() {
    let server = Server::start(&pedestrian_models(), &[]);
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let scene = PedestrianScene::default();
    let m = c.get_model(pb::GetModelRequest { model: "pedestrian".into() }).await.unwrap().into_inner();
    assert_eq!((m.system.as_str(), m.history_len as usize, m.time_step), ("pedestrian", HISTORY_STEPS, 0.4));
    let ids: Vec<&str> = m.agents.iter().map(|a| a.agent_id.as_str()).collect();
    assert_eq!(ids, ["ego", "neighbour_1", "neighbour_2", "neighbour_3", "neighbour_4"]);
    // The card says what it was trained on.
    let r = http(server.http, "GET", "/v1/models/pedestrian", None, &[]).unwrap();
    assert_eq!(r.status, 200, "{}", r.body);
    assert!(r.body.contains("all five ETH/UCY scenes"), "{}", r.body);

    let crowd = crowd(8 + 12);
    let states = window(&scene, &crowd, 7);
    // Companion, follower and the slower walker in slots 1-3 (nearest first); slot 4 is empty.
    let present: Vec<f64> = (0..4).map(|k| states[HISTORY_STEPS - 1][state_slot(k) + 4]).collect();
    assert_eq!(present, [1.0, 1.0, 1.0, 0.0]);
    let req = request(&scene, &states);
    let p = c.predict(req.clone()).await.unwrap().into_inner().prediction.unwrap();
    // Times on the 0.4-s grid after 2.8, exact decimals.
    let expected: Vec<f64> = (1..=12).map(|k| ((28 + 4 * k) as f64) / 10.0).collect();
    assert_eq!(p.times, expected);
    assert_eq!(p.samples.len(), 100);
    assert_eq!(p.summary.len(), 5);
    // The card's band calibration is applied by default.
    assert!(p.calibrated);
    for a in &p.summary {
        assert!(a.mean.iter().all(|v| v.is_finite()), "{a:?}");
    }
    // The ego walks straight at 1.3 m/s along its frame's x axis: the median of
    // its predicted velocity stays near that (a wrong frame, unit or layout
    // would not), and its 4.8-s displacement within 1.5 m of the straight line's 6.24 m.
    let ego = &p.summary[0];
    let median = &ego.quantiles.iter().find(|q| (q.level - 0.5).abs() < 1e-12).unwrap().values;
    let (vx, vy): (Vec<f64>, Vec<f64>) = median.chunks(2).map(|v| (v[0], v[1])).unzip();
    assert!((vx[0] - 1.3).abs() < 0.3 && vy[0].abs() < 0.3, "first step {} {}", vx[0], vy[0]);
    let along: f64 = vx.iter().sum::<f64>() * 0.4;
    let across: f64 = vy.iter().sum::<f64>() * 0.4;
    assert!((along - 6.24).abs() < 1.5 && across.abs() < 1.5, "displacement {along:.2}, {across:.2}");
    // Presence flags are carried, not sampled: present slots stay present, the empty one empty.
    for s in &p.samples {
        assert!(s.agents[1].values.chunks(5).all(|v| v[4] == 1.0));
        assert!(s.agents[4].values.chunks(5).all(|v| v[4] == 0.0));
    }
    // Seeded: the same request gives the same samples, and HTTP gives the gRPC answer.
    let again = c.predict(req.clone()).await.unwrap().into_inner().prediction.unwrap();
    assert_eq!(again.samples, p.samples);
    let body = serde_json::to_string(&req).unwrap();
    let r = http(server.http, "POST", "/v1/predict", Some(&body), &[]).unwrap();
    assert_eq!(r.status, 200, "{}", r.body);
    let json = r.json();
    let v: Vec<f64> =
        json["prediction"]["summary"][0]["mean"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(v.len(), 24);
    for (a, b) in v.iter().zip(&ego.mean) {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_state_level_pedestrian_scene_tracks_and_predicts() {
    let server = Server::start(&pedestrian_models(), &[]);
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let scene = PedestrianScene::default();
    let steps = 12;
    let crowd = crowd(8 + steps);
    let sd = scene.state_dim();
    // The true states of the stream: the last state of the window ending at each step.
    let all: Vec<Vec<f64>> =
        (7..=7 + steps).map(|c_end| window(&scene, &crowd, c_end)[HISTORY_STEPS - 1].clone()).collect();
    // Straight walkers keep one frame and one set of neighbours, so the last
    // states of successive windows continue each other.
    let initial = window(&scene, &crowd, 7);
    assert_eq!(initial[HISTORY_STEPS - 1], all[0]);
    let noise = Normal::new(0.0, 0.1).unwrap();
    let mut rng = StdRng::seed_from_u64(8);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut responses = c.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let options = pb::SceneOptions {
        model: "pedestrian".into(),
        measurement_std: vec![0.1],
        initial_history: history(&scene, &initial),
        initial_timestamp: 2.8,
        seed: Some(3),
        ..Default::default()
    };
    let (mut raw_error, mut filter_error) = (0.0, 0.0);
    for (k, truth) in all[1..].iter().enumerate() {
        // Continuous components measured with noise 0.1 (m, m/s); flags exactly.
        let measured: Vec<f64> = truth
            .iter()
            .enumerate()
            .map(|(i, v)| if i >= 2 && (i - 2) % 5 == 4 { *v } else { v + noise.sample(&mut rng) })
            .collect();
        let mut agents = observations(&scene, &measured);
        agents.retain(|a| a.agent_id != "neighbour_4");
        let message = pb::TrackRequest {
            scene_id: if k == 0 { "walkers".into() } else { String::new() },
            options: (k == 0).then(|| options.clone()),
            measurement: Some(pb::Measurement {
                timestamp: Some(((28 + 4 * (k + 1)) as f64) / 10.0),
                agents,
                exterior: vec![],
            }),
            predict: (k + 1 == steps).then(|| pb::PredictionOptions {
                horizon: 12,
                num_samples: 50,
                ..Default::default()
            }),
        };
        tx.send(message).await.unwrap();
        let r = responses.next().await.unwrap().unwrap();
        assert!(r.error.is_none(), "{:?}", r.error);
        let e = r.estimate.unwrap();
        assert!(e.tracking && e.mean.len() == sd && e.mean.iter().all(|v| v.is_finite()), "{e:?}");
        if k >= steps / 2 {
            let err = |m: &[f64]| ((m[0] - truth[0]).powi(2) + (m[1] - truth[1]).powi(2)).sqrt();
            raw_error += err(&measured);
            filter_error += err(&e.mean);
        }
        if k + 1 == steps {
            let p = r.prediction.unwrap();
            assert_eq!(p.times[0], 8.0);
            assert_eq!(p.samples.len(), 50);
            assert!(p.summary[0].mean.iter().all(|v| v.is_finite()));
        }
    }
    drop(tx);
    // The scene runs on the card's tracking defaults (absolute process noise, none on flags).
    let info = c.get_scene(pb::GetSceneRequest { scene_id: "walkers".into() }).await.unwrap().into_inner();
    let noise = info.options.unwrap().process_noise;
    assert!(noise[0] > 0.0 && noise[state_slot(0) + 4] == 0.0, "{noise:?}");
    // The ego's velocity estimate over the second half: no worse than 1.5 x the raw sensor.
    let late = (steps - steps / 2) as f64;
    let (raw_error, filter_error) = (raw_error / late, filter_error / late);
    assert!(filter_error < 1.5 * raw_error, "filter {filter_error:.3} vs raw {raw_error:.3}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn impossible_pedestrian_states_are_refused_with_400() {
    let server = Server::start(&pedestrian_models(), &[]);
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let scene = PedestrianScene::default();
    let states = window(&scene, &crowd(8), 7);
    let body = |req: &pb::PredictRequest| serde_json::to_string(req).unwrap();
    // (state index, value, what the message must say); the field is the history step.
    let slot = state_slot(1);
    for (i, v, says) in [
        (0, 1e6, "ego.vx is 1000000; it must be in [-12.5, 12.5]"),
        (slot + 2, -40.0, "neighbour_2.vx is -40; it must be in [-12.5, 12.5]"),
        (slot + 4, 0.5, "neighbour_2.present is 0.5; it must be 0 or 1"),
    ] {
        let mut bad = states.clone();
        bad[3][i] = v;
        let req = request(&scene, &bad);
        let r = http(server.http, "POST", "/v1/predict", Some(&body(&req)), &[]).unwrap();
        assert_eq!(r.status, 400, "{v}: {}", r.body);
        let e = &r.json()["error"];
        assert_eq!(e["code"], "INVALID_ARGUMENT");
        assert_eq!(e["field"], "history[3]", "{}", r.body);
        assert!(e["message"].as_str().unwrap().contains(says), "{}", r.body);
        let status = c.predict(req).await.unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    }
    // Non-finite values, as the protobuf JSON mapping writes them ("NaN", "Infinity").
    for v in ["NaN", "Infinity", "-Infinity"] {
        let mut json = serde_json::to_value(request(&scene, &states)).unwrap();
        json["history"][2]["agents"][1]["values"][0] = serde_json::json!(v);
        let r = http(server.http, "POST", "/v1/predict", Some(&json.to_string()), &[]).unwrap();
        assert_eq!(r.status, 400, "{v}: {}", r.body);
        assert_eq!(r.json()["error"]["field"], "history[2].agents[1].values[0]", "{}", r.body);
        assert!(r.body.contains("not finite"), "{}", r.body);
    }
    // A measurement of an absurd speed in a tracked scene: 400, the scene unchanged.
    let open = serde_json::json!({
        "scene_id": "walkers",
        "options": {"model": "pedestrian", "measurement_std": [0.1], "initial_timestamp": 2.8,
            "initial_history": serde_json::to_value(history(&scene, &states)).unwrap()}
    });
    let r = http(server.http, "POST", "/v1/scenes", Some(&open.to_string()), &[]).unwrap();
    assert_eq!(r.status, 201, "{}", r.body);
    // Presence flags are never perturbed, not even by the initial spread.
    let flags: Vec<f64> = (0..4).map(|k| r.json()["estimate"]["mean"][state_slot(k) + 4].as_f64().unwrap()).collect();
    // (The mean of identical flags over the particle weights: 1 up to rounding.)
    assert!(flags.iter().zip([1.0, 1.0, 1.0, 0.0]).all(|(f, e)| (f - e).abs() < 1e-9), "{flags:?}");
    // The slots' relative positions keep their sign (the card's noise is absolute, not log-scale).
    let follower_rel_x = r.json()["estimate"]["mean"][state_slot(1)].as_f64().unwrap();
    assert!((follower_rel_x + 1.2).abs() < 0.2, "{follower_rel_x}");
    let m =
        serde_json::json!({"measurement": {"timestamp": 3.2, "agents": [{"agent_id": "ego", "values": [80.0, 0.0]}]}});
    let r = http(server.http, "POST", "/v1/scenes/walkers/measurements", Some(&m.to_string()), &[]).unwrap();
    assert_eq!(r.status, 400, "{}", r.body);
    assert!(r.body.contains("ego.vx is 80") && r.body.contains("12.5"), "{}", r.body);
    let r = http(server.http, "GET", "/v1/scenes/walkers", None, &[]).unwrap();
    assert_eq!(r.json()["measurements"], "0", "{}", r.body);
    // The server is still healthy.
    assert_eq!(http(server.http, "GET", "/healthz", None, &[]).unwrap().status, 200);
}
