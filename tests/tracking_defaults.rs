//! End to end: `gantrack-serve` with its defaults (a scene gives only `measurement_std`)
//! tracks long Lotka-Volterra streams better than the raw sensor, and its outlier gate rejects
//! wild measurements without touching the filter. Streams go over gRPC to the real binary.

mod common;

use common::{Server, shipped_models};
use gantrack::service::pb;
use gantrack::service::pb::prediction_service_client::PredictionServiceClient;
use gantrack_core::systems::lotka_volterra::{LvParams, LvSettings};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use tokio_stream::StreamExt;
use tonic::transport::Channel;

const SIGMA: f64 = 0.05;

fn measurement(t: f64, z: Option<[f64; 2]>) -> pb::Measurement {
    let agents = match z {
        Some(z) => vec![
            pb::AgentObservation { agent_id: "prey".into(), values: vec![z[0]], covariance: vec![] },
            pb::AgentObservation { agent_id: "predator".into(), values: vec![z[1]], covariance: vec![] },
        ],
        None => vec![],
    };
    pb::Measurement { timestamp: Some(t), agents, exterior: vec![] }
}

/// A Track stream of one scene with default options: one response per measurement.
struct Stream {
    tx: tokio::sync::mpsc::Sender<pb::TrackRequest>,
    rx: tonic::Streaming<pb::TrackResponse>,
    id: String,
    sent: usize,
}

impl Stream {
    async fn open(c: &mut PredictionServiceClient<Channel>, id: &str) -> Self {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let rx = c.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
        Self { tx, rx, id: id.into(), sent: 0 }
    }

    async fn send(&mut self, m: pb::Measurement) -> pb::SceneEstimate {
        let first = self.sent == 0;
        let options = pb::SceneOptions { measurement_std: vec![SIGMA], seed: Some(11), ..Default::default() };
        let request = pb::TrackRequest {
            scene_id: if first { self.id.clone() } else { String::new() },
            options: first.then_some(options),
            measurement: Some(m),
            predict: None,
        };
        self.sent += 1;
        self.tx.send(request).await.unwrap();
        let r = self.rx.next().await.unwrap().unwrap();
        assert!(r.error.is_none(), "{:?}", r.error);
        r.estimate.unwrap()
    }
}

/// A deterministic Lotka-Volterra scene and its measurements.
struct LvScene {
    truth: Vec<[f64; 2]>,
    measurements: Vec<[f64; 2]>,
}

/// A scene whose orbit size `ΔV = V(x, y) - V(d/c, a/b)` lies in `range` (as the
/// tracking-defaults study draws them): parameters from the training range, the start by
/// rejection.
fn scene(range: (f64, f64), steps: usize, seed: u64) -> LvScene {
    let settings = LvSettings::default();
    let mut rng = StdRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, SIGMA).unwrap();
    loop {
        let params = LvParams::sample(&settings, &mut rng);
        let s0 = [rng.random_range(0.2..6.0), rng.random_range(0.2..6.0)];
        let size = params.invariant(s0) - params.invariant([params.d / params.c, params.a / params.b]);
        if !(size >= range.0 && size < range.1) {
            continue;
        }
        let mut truth = vec![s0];
        while truth.len() < steps {
            let last = truth[truth.len() - 1];
            truth.push(params.advance(&settings, last, false));
        }
        let measurements =
            truth.iter().map(|x| [x[0] + noise.sample(&mut rng), x[1] + noise.sample(&mut rng)]).collect();
        return LvScene { truth, measurements };
    }
}

/// 1,800 steps in each of three orbit sizes, default options and particle count: every
/// 300-step block's RMSE is below the raw measurements', and the posterior's spread is honest
/// (the truth within 1.645 posterior standard deviations in most steps). With the defaults of
/// the service before the card's tracking defaults (no process noise) the error was several
/// times the sensor's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn long_streams_with_default_options_beat_the_raw_sensor() {
    let server = Server::start(&shipped_models(), &[]);
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let m = c.get_model(pb::GetModelRequest::default()).await.unwrap().into_inner();
    let (dt, h) = (m.time_step, m.history_len as usize);
    for (i, range) in [(0.1, 1.0), (1.0, 3.0), (3.0, 6.0)].into_iter().enumerate() {
        let s = scene(range, 1800, 100 + i as u64);
        let mut stream = Stream::open(&mut c, &format!("long-{i}")).await;
        let (mut sq, mut raw, mut count, mut inside, mut n) = ([0.0; 6], [0.0; 6], [0usize; 6], 0usize, 0usize);
        for (k, z) in s.measurements.iter().enumerate() {
            let e = stream.send(measurement(k as f64 * dt, Some(*z))).await;
            if k < h {
                assert_eq!(e.tracking, k + 1 == h, "step {k}");
                continue;
            }

            assert!(e.tracking);
            if k == h {
                assert_eq!(e.num_particles, 100, "the card's particle count");
            }
            let t = s.truth[k];
            let b = k / 300;
            count[b] += 2;
            for a in 0..2 {
                let err = e.mean[a] - t[a];
                sq[b] += err * err;
                raw[b] += (z[a] - t[a]).powi(2);
                inside += usize::from(err.abs() <= 1.645 * e.covariance[a * 3].sqrt());
                n += 1;
            }
        }
        for b in 0..6 {
            let (rmse, raw_rmse) = ((sq[b] / count[b] as f64).sqrt(), (raw[b] / count[b] as f64).sqrt());
            eprintln!("orbit {range:?} block {b}: RMSE {rmse:.4}, raw {raw_rmse:.4}");
            assert!(rmse < raw_rmse, "orbit size {range:?}, block {b}: RMSE {rmse} not below the raw {raw_rmse}");
        }
        let coverage = inside as f64 / n as f64;
        eprintln!("orbit {range:?}: 90 % coverage (Gaussian) {coverage:.3}");
        assert!(
            coverage > 0.7,
            "orbit size {range:?}: the truth is within the 90 % band in {coverage:.3} of the steps"
        );
    }
}

/// A 20-sigma and a 1e6 outlier are rejected (and say why), and the scene's estimate is then
/// exactly that of a twin scene that got no measurement at that time; the next good
/// measurements are applied. A run of wild measurements re-acquires after the documented 5.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn outliers_are_rejected_without_touching_the_filter() {
    let server = Server::start(&shipped_models(), &[]);
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let dt = c.get_model(pb::GetModelRequest::default()).await.unwrap().into_inner().time_step;
    let s = scene((1.0, 3.0), 260, 7);
    let mut a = Stream::open(&mut c, "outlier-a").await;
    let mut b = Stream::open(&mut c, "outlier-b").await;
    for k in 0..200 {
        let z = Some(s.measurements[k]);
        let (ea, eb) = (a.send(measurement(k as f64 * dt, z)).await, b.send(measurement(k as f64 * dt, z)).await);
        assert_eq!(ea, eb, "same seed, same measurements");
    }
    for (k, wild) in [(200, [s.truth[200][0] + 20.0 * SIGMA, s.truth[200][1] - 20.0 * SIGMA]), (201, [1e6, 1e6])] {
        let ea = a.send(measurement(k as f64 * dt, Some(wild))).await;
        let eb = b.send(measurement(k as f64 * dt, None)).await;
        assert!(ea.measurement_rejected, "{wild:?} was accepted: {ea:?}");
        assert!(ea.rejection_reason.contains("outlier gate"), "{}", ea.rejection_reason);
        assert_eq!(ea.rejected_agents, vec!["prey".to_string(), "predator".to_string()]);
        assert!(!eb.measurement_rejected);
        assert_eq!((&ea.mean, &ea.covariance, &ea.components), (&eb.mean, &eb.covariance, &eb.components));
        assert_eq!(ea.effective_sample_size, eb.effective_sample_size);
    }
    for k in 202..210 {
        let z = Some(s.measurements[k]);
        let ea = a.send(measurement(k as f64 * dt, z)).await;
        let eb = b.send(measurement(k as f64 * dt, z)).await;
        assert!(!ea.measurement_rejected && ea.consecutive_rejections == 0);
        assert_eq!(ea.mean, eb.mean, "the filters stay identical after the rejected outliers");
    }
    // One agent off: only that agent's part is left out.
    let z = s.measurements[210];
    let ea = a.send(measurement(210.0 * dt, Some([z[0], z[1] + 30.0 * SIGMA]))).await;
    assert!(!ea.measurement_rejected && ea.rejected_agents == vec!["predator".to_string()], "{ea:?}");
    // A persistent jump: five rejections, then the sixth measurement re-acquires.
    for k in 211..217 {
        let ea = a.send(measurement(k as f64 * dt, Some([5.0, 5.0]))).await;
        if k < 216 {
            assert!(ea.measurement_rejected && ea.consecutive_rejections == (k - 210) as u32, "step {k}: {ea:?}");
        } else {
            assert!(ea.reacquired && !ea.measurement_rejected, "{ea:?}");
            assert!((ea.mean[0] - 5.0).abs() < 0.2 && (ea.mean[1] - 5.0).abs() < 0.2, "{:?}", ea.mean);
        }
    }
}

/// A scene that collects its first window from the measurements starts even when noise pushed
/// a small population's measurement below zero (within the measurement tolerance): the value
/// enters the window at the nearest possible one. Large orbits with the default noise hit
/// this (a long-stream check of 20 scenes of orbit size 3-6 failed on it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_first_window_with_a_slightly_negative_measurement_starts() {
    let server = Server::start(&shipped_models(), &[]);
    let mut c = PredictionServiceClient::connect(server.grpc_url()).await.unwrap();
    let m = c.get_model(pb::GetModelRequest::default()).await.unwrap().into_inner();
    let (dt, h) = (m.time_step, m.history_len as usize);
    let s = scene((1.0, 3.0), h + 20, 3);
    let mut stream = Stream::open(&mut c, "negative-start").await;
    for k in 0..h + 20 {
        let mut z = s.measurements[k];
        if k == 1 {
            z[0] = -2.0 * SIGMA;
        }
        let e = stream.send(measurement(k as f64 * dt, Some(z))).await;
        assert_eq!(e.tracking, k + 1 >= h, "step {k}");
        if e.tracking {
            assert!(e.mean.iter().all(|v| v.is_finite() && *v > 0.0), "step {k}: {:?}", e.mean);
        }
    }
}
