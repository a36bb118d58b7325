//! End-to-end: the overload policy and the inference path of the shipped binary with its
//! default options (2 workers, as on the 2-core target), on the shipped Lotka-Volterra model.

mod common;

use common::{Server, http, shipped_models};
use gantrack::service::pb;
use gantrack::service::pb::prediction_service_client::PredictionServiceClient;
use gantrack_infer::inference::InferenceBackend;

/// The server's log once it contains `needle` (the log is read by a thread: allow it a moment).
fn log_with(server: &Server, needle: &str) -> String {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    loop {
        let log = server.log_text();
        if log.contains(needle) || std::time::Instant::now() > deadline {
            return log;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

fn open(server: &Server, id: &str) -> common::HttpResponse {
    http(server.http, "POST", "/v1/scenes", Some(&format!(r#"{{"scene_id": "{id}"}}"#)), &[]).unwrap()
}

fn measure(server: &Server, id: &str, t: f64) -> common::HttpResponse {
    let body = format!(
        r#"{{"measurement": {{"timestamp": {t}, "agents": [{{"agent_id": "prey", "values": [1.0]}}, {{"agent_id": "predator", "values": [1.0]}}]}}}}"#
    );
    http(server.http, "POST", &format!("/v1/scenes/{id}/measurements"), Some(&body), &[]).unwrap()
}

/// With default options the server admits the scenes its compute budget holds (the shipped
/// Lotka-Volterra model at the default 100 particles: 63 on 2 workers, `admission.rs`) and
/// refuses the next with RESOURCE_EXHAUSTED (HTTP 429, gRPC code 8) saying why, while the
/// admitted scenes keep being served; closing one makes room; `--admission-update-hz 0`
/// turns the budget off.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scenes_beyond_the_compute_budget_are_refused_and_admitted_ones_still_served() {
    let server = Server::start(&shipped_models(), &[]);
    let log = log_with(&server, "fit the compute budget");
    assert!(log.contains("about 63 scenes of 100 particles fit the compute budget"), "{log}");
    for k in 0..63 {
        let r = open(&server, &format!("s{k}"));
        assert_eq!(r.status, 201, "scene {k}: {}", r.body);
    }
    let r = open(&server, "one-too-many");
    assert_eq!((r.status, r.json()["error"]["code"].as_str()), (429, Some("RESOURCE_EXHAUSTED")), "{}", r.body);
    let message = r.json()["error"]["message"].as_str().unwrap_or_default().to_string();
    assert!(message.contains("at capacity") && message.contains("63 scenes"), "{message}");
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let status =
        c.open_scene(pb::OpenSceneRequest { scene_id: "grpc-refused".into(), options: None }).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
    // A four-particle scene still fits in what is left (the budget is compute, not a count).
    let small =
        http(server.http, "POST", "/v1/scenes", Some(r#"{"scene_id": "small", "options": {"num_particles": 4}}"#), &[])
            .unwrap();
    assert_eq!(small.status, 201, "{}", small.body);
    // The admitted scenes are served: a whole warm-up window of measurements on one of them.
    let (dt, h) = (0.05, 10);
    for k in 0..h {
        let r = measure(&server, "s0", k as f64 * dt);
        assert_eq!(r.status, 200, "{}", r.body);
    }
    let r = measure(&server, "s0", h as f64 * dt);
    assert_eq!(r.json()["estimate"]["tracking"], true, "{}", r.body);
    // Closing a scene returns its reservation.
    assert_eq!(http(server.http, "DELETE", "/v1/scenes/s1", None, &[]).unwrap().status, 200);
    assert_eq!(open(&server, "after-close").status, 201);
    assert_eq!(open(&server, "again-too-many").status, 429);
    let metrics = http(server.http, "GET", "/metrics", None, &[]).unwrap().body;
    assert!(metrics.lines().any(|l| l.starts_with("gantrack_scenes_refused_total{reason=\"compute\"} 3")), "{metrics}");
    assert!(metrics.contains("gantrack_admitted_load"), "{metrics}");

    let unbounded = Server::start(&shipped_models(), &["--admission-update-hz", "0"]);
    for k in 0..70 {
        assert_eq!(open(&unbounded, &format!("u{k}")).status, 201, "scene {k}");
    }
}

/// The log says which generator kernel runs and why; `auto` is the f32 path exactly where the
/// native bf16 path is unavailable; forcing `bf16` where it cannot run stops start-up with
/// the reason; the emulation serves anywhere.
#[test]
fn the_inference_path_is_chosen_at_start_up_and_logged() {
    let server = Server::start(&shipped_models(), &[]);
    let log = log_with(&server, "generator ");
    let auto = InferenceBackend::Auto.select().unwrap();
    match &auto.fallback {
        Some(why) => {
            assert!(log.contains("generator runs in f32: the native bf16 path is unavailable here"), "{log}");
            assert!(log.contains(why.as_str()) && log.contains("gemm-f32"), "{log}");
        }
        None => assert!(log.contains("generator kernel onednn-bf16 (auto"), "{log}"),
    }
    drop(server);
    let emulated = Server::start(&shipped_models(), &["--inference", "emulated-bf16"]);
    let log = log_with(&emulated, "generator kernel emulated-bf16");
    assert!(log.contains("generator kernel emulated-bf16 (forced by --inference)"), "{log}");
    drop(emulated);
    if let Some(why) = auto.fallback {
        let mut forced = Server::start_with(&shipped_models(), &["--inference", "bf16"], false);
        let code = forced.wait_exit(std::time::Duration::from_secs(60));
        assert!(matches!(code, Some(c) if c != 0), "exit {code:?}");
        assert!(forced.log_text().contains(&why), "{}", forced.log_text());
    }
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_gantrack-serve"))
        .args(["--inference", "amx"])
        .output()
        .expect("run gantrack-serve");
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && stderr.contains("one of auto, f32, bf16, emulated-bf16"), "{stderr}");
}
