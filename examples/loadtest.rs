//! Load test of `gantrack-serve`: holds N concurrent tracked scenes, each a
//! Track stream sending one measurement every 1/rate seconds, for a fixed time
//! on loopback, and reports the achieved update rate, latency percentiles
//! (send to answer, per message) and the server's peak memory.
//!
//! ```text
//! cargo build --release --bin gantrack-serve --example loadtest
//! target/release/examples/loadtest --scenes 50,100,200 --duration-s 20
//! target/release/examples/loadtest --models-dir /tmp/vehicle-model --scenes 100,200
//! target/release/examples/loadtest --detections --scenes 1,2 --duration-s 20
//! ```
//!
//! With `--detections` each scene is instead a detection scene of the highway model
//! (`PushDetections`, every vehicle of interest) fed the densest US-101 test window of the
//! pinned split (most vehicles in one frame) as raw detections (`s`, `d`, no speed, noise
//! 0.3 m) at the recording's 10 Hz, paced in real time: a late answer delays the next frame
//! (no frame is skipped), so a server that cannot keep up shows as fewer frames per second
//! than 10. It reports frames/s, vehicles per frame, tracked vehicle answers per second,
//! vehicle filter steps per second (tracked answers times the grid steps each frame processed:
//! the model's grid is 0.2 s, so a 10 Hz stream steps every filter on every other frame) and
//! per-frame latency. The window lasts 8 s and vehicles track
//! after 2 s of history, so use e.g. `--warmup-s 2.5 --duration-s 5.5`. The data comes from
//! `GANTRACK_NGSIM_CSV` or `shared/data/ngsim/us101_commonroad_tracks.csv` in a parent
//! directory.
//!
//! For every N it starts a fresh server (the binary next to this example unless
//! `--server-bin` is given) on ports chosen by the OS, opens N scenes with a
//! known initial history (so every message is a full filter update from the
//! first one), staggers their ticks over one period, ignores the first
//! `--warmup-s` seconds, and stops the server with SIGTERM afterwards. A scene
//! whose answer is late skips ticks (it never queues up), so an overloaded
//! server shows as an achieved rate below the target. "Sustained" means: no
//! errors, at least 99 % of the target rate and p99 latency under 100 ms. The
//! server's compute budget (overload policy) is off unless `--admission` is
//! given; with it, scenes the server refuses are reported as `refused` and the
//! target rate counts the admitted scenes only.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use gantrack::service::pb;
use gantrack::service::pb::prediction_service_client::PredictionServiceClient;
use gantrack_core::systems::lotka_volterra::{LvSettings, LvTrajectory};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use tokio_stream::StreamExt;
use tonic::transport::Channel;

#[derive(Parser, Debug)]
#[command(about = "Load test: N streaming scenes at a fixed rate against gantrack-serve")]
struct Args {
    /// The server binary (default: gantrack-serve next to this example's directory).
    #[arg(long)]
    server_bin: Option<PathBuf>,
    /// Models directory for the server.
    #[arg(long, default_value = "models")]
    models_dir: PathBuf,
    /// Model id (empty = the server's default).
    #[arg(long, default_value = "")]
    model: String,
    /// Scene counts to test, comma-separated (one fresh server each).
    #[arg(long, value_delimiter = ',', default_value = "50")]
    scenes: Vec<usize>,
    /// Measurements per second per scene.
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Measured seconds per run.
    #[arg(long, default_value_t = 20.0)]
    duration_s: f64,
    /// Seconds before measuring starts.
    #[arg(long, default_value_t = 3.0)]
    warmup_s: f64,
    /// Particles per scene.
    #[arg(long, default_value_t = 100)]
    particles: u32,
    /// Server worker threads (0 = one per CPU).
    #[arg(long, default_value_t = 0)]
    workers: usize,
    /// gRPC channels (HTTP/2 connections) the scenes are spread over.
    #[arg(long, default_value_t = 4)]
    connections: usize,
    /// Ask for a prediction (K = 20, `--predict-horizon` steps) every this many messages (0 = never).
    #[arg(long, default_value_t = 0)]
    predict_every: usize,
    /// Horizon of those predictions.
    #[arg(long, default_value_t = 25)]
    predict_horizon: u32,
    /// Append one JSON line per run to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Keep the server's default overload policy (compute budget) on: scenes it refuses are
    /// counted as refused, and the rates and latencies are those of the admitted scenes.
    /// Without it the budget is off (`--admission-update-hz 0`): the raw capacity.
    #[arg(long)]
    admission: bool,
    /// Detection scenes of a real US-101 window instead of state-level Track streams.
    #[arg(long)]
    detections: bool,
    /// Lane widths (m, leftmost first; `d` is measured from the left edge) of detection scenes.
    #[arg(long, value_delimiter = ',', default_value = "3.66,3.66,3.66,3.66,3.66")]
    lane_widths_m: Vec<f64>,
    /// Detection mode: also write the rows as an SVG bar chart here.
    #[arg(long)]
    svg: Option<PathBuf>,
}

struct RunResult {
    scenes: usize,
    refused: usize,
    target_rate: f64,
    achieved_rate: f64,
    p50_ms: f64,
    p99_ms: f64,
    max_ms: f64,
    errors: usize,
    peak_rss_mb: f64,
    server_cpu_share: f64,
    load_before: String,
    load_after: String,
}

impl RunResult {
    fn sustained(&self) -> bool {
        self.errors == 0 && self.achieved_rate >= 0.99 * self.target_rate && self.p99_ms < 100.0
    }
}

fn proc_field(pid: u32, key: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status.lines().find(|l| l.starts_with(key))?.split_whitespace().nth(1)?.parse().ok()
}

/// User + system CPU seconds of a process.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// A plausible state per component name (for models other than Lotka-Volterra).
fn plausible(component: &str, slot: usize) -> f64 {
    if component.ends_with("velocity") {
        25.0 + slot as f64 * 0.5
    } else if component.ends_with("rel_s") {
        [20.0, 2.0, 25.0, -3.0, 22.0][slot % 5]
    } else if component.ends_with("rel_d") {
        [0.0, -3.66, -3.66, 3.66, 3.66][slot % 5]
    } else if component.ends_with("present") {
        1.0
    } else {
        0.0
    }
}

/// Each scene's states: a Lotka-Volterra trajectory, or a plausible constant state with a drift.
fn scene_states(info: &pb::ModelInfo, seed: u64, steps: usize) -> Vec<Vec<f64>> {
    let h = info.history_len as usize;
    let mut rng = StdRng::seed_from_u64(seed);
    if info.system == gantrack_core::systems::lotka_volterra::KIND {
        let t = LvTrajectory::sample(&LvSettings::default(), steps, &mut rng);
        t.history.iter().chain(&t.future).map(|s| s.to_vec()).collect()
    } else {
        let base: Vec<f64> = info
            .state_components
            .iter()
            .enumerate()
            .map(|(i, name)| {
                plausible(name, i % 5) + rng.random_range(-0.5..0.5) * f64::from(!name.ends_with("present"))
            })
            .collect();
        (0..h + steps)
            .map(|k| {
                base.iter()
                    .zip(&info.state_components)
                    .map(|(v, n)| if n.ends_with("velocity") { v + 0.01 * k as f64 } else { *v })
                    .collect()
            })
            .collect()
    }
}

fn agents_of(
    info: &pb::ModelInfo,
    state: &[f64],
    noise: Option<(&Normal<f64>, &mut StdRng)>,
) -> Vec<pb::AgentObservation> {
    let mut noise = noise;
    info.agents
        .iter()
        .map(|a| pb::AgentObservation {
            agent_id: a.agent_id.clone(),
            values: a
                .state_indices
                .iter()
                .zip(&a.components)
                .map(|(&i, name)| {
                    let v = state[i as usize];
                    match noise.as_mut() {
                        Some((n, rng)) if name != "present" => v + n.sample(*rng),
                        _ => v,
                    }
                })
                .collect(),
            covariance: vec![],
        })
        .collect()
}

async fn start_server(args: &Args, scenes: usize, particles: usize) -> Result<(std::process::Child, String)> {
    let bin = match &args.server_bin {
        Some(b) => b.clone(),
        None => {
            std::env::current_exe()?.parent().and_then(|p| p.parent()).context("no target dir")?.join("gantrack-serve")
        }
    };
    let mut child = Command::new(&bin)
        .args(["--models-dir", args.models_dir.to_str().context("models dir")?])
        .args(["--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--log-format", "json"])
        .args(["--log-filter", "warn,gantrack::service::server=info"])
        .args(["--workers", &args.workers.to_string(), "--max-scenes", &(scenes + 10).to_string()])
        .args(["--max-total-particles", &particles.to_string()])
        .args(if args.admission { &[][..] } else { &["--admission-update-hz", "0"][..] })
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", bin.display()))?;
    let stderr = child.stderr.take().context("stderr")?;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut tx = Some(tx);
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line)
                && let Some(addr) = v["fields"]["grpc_addr"].as_str()
                && let Some(tx) = tx.take()
            {
                let _ = tx.send(addr.to_string());
            } else if line.contains("\"WARN\"") || line.contains("\"ERROR\"") {
                eprintln!("server: {line}");
            }
        }
    });
    let addr = rx.recv_timeout(Duration::from_secs(60)).context("server did not start")?;
    Ok((child, format!("http://{addr}")))
}

async fn run(args: &Args, scenes: usize) -> Result<RunResult> {
    let (mut child, url) = start_server(args, scenes, (scenes + 10) * args.particles as usize).await?;
    let pid = child.id();
    let mut channels = Vec::new();
    let started = Instant::now();
    loop {
        match Channel::from_shared(url.clone())?.connect().await {
            Ok(ch) => {
                let mut c = PredictionServiceClient::new(ch.clone());
                if c.get_model(pb::GetModelRequest { model: args.model.clone() }).await.is_ok() {
                    channels.push(ch);
                    break;
                }
            }
            Err(_) if started.elapsed() < Duration::from_secs(60) => {}
            Err(e) => bail!("cannot connect: {e}"),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for _ in 1..args.connections.max(1) {
        channels.push(Channel::from_shared(url.clone())?.connect().await?);
    }
    let info = PredictionServiceClient::new(channels[0].clone())
        .get_model(pb::GetModelRequest { model: args.model.clone() })
        .await?
        .into_inner();
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let total = args.warmup_s + args.duration_s;
    let steps = (total * args.rate_hz).ceil() as usize + 10;
    let load_before = loadavg();
    let cpu_before = cpu_seconds(pid).unwrap_or(0.0);
    let t0 = Instant::now() + Duration::from_millis(500);
    let measure_from = t0 + Duration::from_secs_f64(args.warmup_s);
    let measure_to = measure_from + Duration::from_secs_f64(args.duration_s);
    let mut tasks = Vec::new();
    for n in 0..scenes {
        let channel = channels[n % channels.len()].clone();
        let info = info.clone();
        let (particles, predict_every, horizon, model) =
            (args.particles, args.predict_every, args.predict_horizon, args.model.clone());
        tasks.push(tokio::spawn(async move {
            let h = info.history_len as usize;
            let states = scene_states(&info, n as u64, steps);
            let mut rng = StdRng::seed_from_u64(1000 + n as u64);
            let noise = Normal::new(0.0, 0.05).expect("normal");
            let (tx, rx) = tokio::sync::mpsc::channel(2);
            let mut client = PredictionServiceClient::new(channel);
            let mut responses = client.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
            let history: Vec<pb::HistoryStep> =
                states[..h].iter().map(|s| pb::HistoryStep { agents: agents_of(&info, s, None) }).collect();
            let offset = period.mul_f64(n as f64 / scenes as f64);
            let mut tick = tokio::time::interval_at((t0 + offset).into(), period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            let (mut latencies, mut errors) = (Vec::new(), 0usize);
            let mut k = 0usize;
            loop {
                let at = tick.tick().await.into_std();
                if at >= measure_to || h + k >= states.len() {
                    break;
                }
                let request = pb::TrackRequest {
                    scene_id: if k == 0 { format!("load-{n}") } else { String::new() },
                    options: (k == 0).then(|| pb::SceneOptions {
                        model: model.clone(),
                        num_particles: particles,
                        initial_history: history.clone(),
                        seed: Some(n as u64),
                        ..Default::default()
                    }),
                    measurement: Some(pb::Measurement {
                        timestamp: Some((k + 1) as f64 * info.time_step),
                        agents: agents_of(&info, &states[h + k], Some((&noise, &mut rng))),
                        exterior: vec![],
                    }),
                    predict: (predict_every > 0 && k % predict_every == predict_every - 1).then(|| {
                        pb::PredictionOptions { horizon, num_samples: 20, omit_samples: true, ..Default::default() }
                    }),
                };
                let sent = Instant::now();
                tx.send(request).await?;
                let response = responses.next().await.context("stream ended")??;
                if k == 0 && response.error.as_ref().is_some_and(|e| e.code == "RESOURCE_EXHAUSTED") {
                    // Refused by the overload policy: not an error of an admitted scene.
                    return anyhow::Ok((latencies, errors, 1usize));
                }
                let latency = sent.elapsed().as_secs_f64() * 1000.0;
                if sent >= measure_from {
                    latencies.push(latency);
                    if response.error.is_some() {
                        errors += 1;
                    }
                } else if let Some(e) = &response.error {
                    eprintln!("scene {n}: {} {}: {}", e.code, e.field, e.message);
                    errors += 1;
                }
                k += 1;
            }
            anyhow::Ok((latencies, errors, 0usize))
        }));
    }
    let (mut latencies, mut errors, mut refused) = (Vec::new(), 0, 0);
    for t in tasks {
        match t.await? {
            Ok((l, e, r)) => {
                latencies.extend(l);
                errors += e;
                refused += r;
            }
            Err(e) => {
                eprintln!("scene task failed: {e}");
                errors += 1;
            }
        }
    }
    let cpu = cpu_seconds(pid).unwrap_or(0.0) - cpu_before;
    let peak_rss_mb = proc_field(pid, "VmHWM:").unwrap_or(f64::NAN) / 1024.0;
    let load_after = loadavg();
    let _ = Command::new("kill").args(["-TERM", &pid.to_string()]).status();
    let _ = child.wait();
    latencies.sort_by(f64::total_cmp);
    let wall = t0.elapsed().as_secs_f64();
    Ok(RunResult {
        scenes,
        refused,
        target_rate: (scenes - refused) as f64 * args.rate_hz,
        achieved_rate: latencies.len() as f64 / args.duration_s,
        p50_ms: percentile(&latencies, 0.5),
        p99_ms: percentile(&latencies, 0.99),
        max_ms: latencies.last().copied().unwrap_or(f64::NAN),
        errors,
        peak_rss_mb,
        server_cpu_share: cpu / wall.max(1e-9),
        load_before,
        load_after,
    })
}

/// Noisy detections `(id, s, d)` per frame of one recording, in frame order.
type DetectionFrames = Vec<Vec<(String, f64, f64)>>;

/// The pinned split's test window with the most vehicles in one frame, as noisy detections.
fn densest_test_window() -> Result<(String, f64, DetectionFrames)> {
    use gantrack_highway::commonroad::{LoadOptions, load_commonroad_windows};
    let rel = std::path::Path::new("shared/data/ngsim/us101_commonroad_tracks.csv");
    let csv = match std::env::var_os("GANTRACK_NGSIM_CSV") {
        Some(p) => PathBuf::from(p),
        None => std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .ancestors()
            .map(|d| d.join(rel))
            .find(|p| p.is_file())
            .context("US-101 data not found (set GANTRACK_NGSIM_CSV)")?,
    };
    let test = gantrack_highway::pinned_split::PinnedSplit::us101()?.sets(None)?.test;
    let windows = load_commonroad_windows(&csv, &LoadOptions::default())?;
    let per_frame = |r: &gantrack_highway::track::Recording| {
        let mut frames: std::collections::BTreeMap<i64, Vec<(String, f64, f64)>> = Default::default();
        let noise = Normal::new(0.0, 0.3).expect("normal");
        let mut rng = StdRng::seed_from_u64(7);
        for t in &r.tracks {
            for p in &t.points {
                let z = (p.s_m + noise.sample(&mut rng), p.d_m + noise.sample(&mut rng));
                frames.entry(p.frame).or_default().push((t.vehicle_id.to_string(), z.0, z.1));
            }
        }
        frames.into_values().collect::<Vec<_>>()
    };
    let best = windows
        .iter()
        .filter(|w| test.contains(&w.recording.name))
        .map(|w| (w, per_frame(&w.recording)))
        .max_by_key(|(_, f)| f.iter().map(Vec::len).max().unwrap_or(0))
        .context("no test window")?;
    Ok((best.0.recording.name.clone(), best.0.recording.sample_period_s, best.1))
}

/// One run of `scenes` detection scenes streaming the same window.
struct DetectionRun {
    scenes: usize,
    frames_per_s: f64,
    vehicles_per_frame: f64,
    tracked_per_s: f64,
    updates_per_s: f64,
    p50_ms: f64,
    p99_ms: f64,
    errors: usize,
    server_cpu_share: f64,
    load_before: String,
    load_after: String,
}

async fn run_detections(
    args: &Args,
    scenes: usize,
    (period_s, frames): (f64, &std::sync::Arc<DetectionFrames>),
) -> Result<DetectionRun> {
    use gantrack::service::pb::detection_service_client::DetectionServiceClient;
    let max_agents = 256u32;
    let (mut child, url) =
        start_server(args, scenes, (scenes + 1) * max_agents as usize * args.particles as usize).await?;
    let pid = child.id();
    let started = Instant::now();
    let channel = loop {
        match Channel::from_shared(url.clone())?.connect().await {
            Ok(ch) => break ch,
            Err(_) if started.elapsed() < Duration::from_secs(60) => {}
            Err(e) => bail!("cannot connect: {e}"),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let lanes = pb::LaneGeometry { widths_m: args.lane_widths_m.clone(), left_edge_d_m: 0.0 };
    for n in 0..scenes {
        let options = pb::DetectionSceneOptions {
            model: args.model.clone(),
            lanes: Some(lanes.clone()),
            max_agents,
            num_particles: args.particles,
            seed: Some(n as u64),
            ..Default::default()
        };
        let request = pb::OpenDetectionSceneRequest { scene_id: format!("det-{n}"), options: Some(options) };
        // The server answers UNAVAILABLE until its models are loaded.
        loop {
            match DetectionServiceClient::new(channel.clone()).open_detection_scene(request.clone()).await {
                Ok(_) => break,
                Err(e) if e.code() == tonic::Code::Unavailable && started.elapsed() < Duration::from_secs(60) => {
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                Err(e) => bail!("opening detection scene {n}: {e}"),
            }
        }
    }
    let period = Duration::from_secs_f64(period_s);
    let load_before = loadavg();
    let cpu_before = cpu_seconds(pid).unwrap_or(0.0);
    let t0 = Instant::now() + Duration::from_millis(500);
    let measure_from = t0 + Duration::from_secs_f64(args.warmup_s);
    // The window is short (8 s): measure at most until its last frame.
    let span = Duration::from_secs_f64(period_s * frames.len() as f64);
    let measure_to = (measure_from + Duration::from_secs_f64(args.duration_s)).min(t0 + span);
    let mut tasks = Vec::new();
    for n in 0..scenes {
        let (frames, channel) = (frames.clone(), channel.clone());
        tasks.push(tokio::spawn(async move {
            let mut client = DetectionServiceClient::new(channel);
            let (mut latencies, mut errors, mut vehicles, mut tracked, mut updates) =
                (Vec::new(), 0usize, 0usize, 0usize, 0usize);
            let mut next = t0 + period.mul_f64(n as f64 / scenes as f64);
            for (k, dets) in frames.iter().enumerate() {
                // A frame counts by its scheduled time; a late answer pushes the schedule back.
                let at = next;
                if at >= measure_to {
                    break;
                }
                tokio::time::sleep_until(at.into()).await;
                let sent = Instant::now();
                let request = pb::PushDetectionsRequest {
                    scene_id: format!("det-{n}"),
                    timestamp: k as f64 * period_s,
                    detections: dets
                        .iter()
                        .map(|(id, s, d)| pb::Detection { id: id.clone(), s_m: *s, d_m: *d, speed_mps: None })
                        .collect(),
                    ..Default::default()
                };
                let answer = client.push_detections(request).await;
                let latency = sent.elapsed().as_secs_f64() * 1000.0;
                next = (next + period).max(Instant::now());
                if at < measure_from {
                    continue;
                }
                latencies.push(latency);
                match answer {
                    Ok(a) => {
                        let a = a.into_inner();
                        vehicles += a.vehicles as usize;
                        let on = a.answers.iter().filter(|v| v.tracking).count();
                        tracked += on;
                        updates += on * a.steps_processed as usize;
                    }
                    Err(e) => {
                        eprintln!("scene {n} frame {k}: {e}");
                        errors += 1;
                    }
                }
            }
            (latencies, errors, vehicles, tracked, updates)
        }));
    }
    let (mut latencies, mut errors, mut vehicles, mut tracked, mut updates) = (Vec::new(), 0, 0, 0, 0);
    for t in tasks {
        let (l, e, v, k, u) = t.await?;
        updates += u;
        latencies.extend(l);
        errors += e;
        vehicles += v;
        tracked += k;
    }
    let cpu = cpu_seconds(pid).unwrap_or(0.0) - cpu_before;
    let load_after = loadavg();
    let _ = Command::new("kill").args(["-TERM", &pid.to_string()]).status();
    let _ = child.wait();
    let wall = t0.elapsed().as_secs_f64();
    // Paced frames end at the window's end; a late server's frames run on past it.
    let measured = measure_to.saturating_duration_since(measure_from).as_secs_f64().max(1e-9);
    let frames_sent = latencies.len();
    latencies.sort_by(f64::total_cmp);
    Ok(DetectionRun {
        scenes,
        frames_per_s: frames_sent as f64 / measured,
        vehicles_per_frame: vehicles as f64 / frames_sent.max(1) as f64,
        tracked_per_s: tracked as f64 / measured,
        updates_per_s: updates as f64 / measured,
        p50_ms: percentile(&latencies, 0.5),
        p99_ms: percentile(&latencies, 0.99),
        errors,
        server_cpu_share: cpu / wall.max(1e-9),
        load_before,
        load_after,
    })
}

async fn detections_main(args: &Args) -> Result<()> {
    let (name, period_s, frames) = densest_test_window()?;
    let most = frames.iter().map(Vec::len).max().unwrap_or(0);
    println!(
        "detection scenes of the densest pinned US-101 test window {name} ({} frames at {:.0} Hz, up to {most} vehicles \
         in one frame, all of interest), {} particles per vehicle, {} s measured after {} s warm-up",
        frames.len(),
        1.0 / period_s,
        args.particles,
        args.duration_s,
        args.warmup_s
    );
    println!(
        "| scenes | frames/s (target {:.0} per scene) | vehicles per frame | tracked vehicle answers/s | vehicle filter steps/s | p50 ms | p99 ms | errors | server CPU (cores) | load 1/5/15 before -> after |",
        1.0 / period_s
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let frames = std::sync::Arc::new(frames);
    let mut rows = Vec::new();
    for &n in &args.scenes {
        let r = run_detections(args, n, (period_s, &frames)).await?;
        println!(
            "| {} | {:.2} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {:.2} | {} -> {} |",
            r.scenes,
            r.frames_per_s,
            r.vehicles_per_frame,
            r.tracked_per_s,
            r.updates_per_s,
            r.p50_ms,
            r.p99_ms,
            r.errors,
            r.server_cpu_share,
            r.load_before,
            r.load_after
        );
        rows.push(r);
    }
    if let Some(path) = &args.svg {
        std::fs::write(path, detections_svg(&rows, 1.0 / period_s))?;
    }
    Ok(())
}

/// Tracked vehicle answers/s per scene count against real time (frames/s x vehicles per frame).
fn detections_svg(rows: &[DetectionRun], rate_hz: f64) -> String {
    let (w, h, pad) = (640.0, 320.0, 50.0);
    let top =
        rows.iter().map(|r| r.tracked_per_s.max(r.scenes as f64 * rate_hz * r.vehicles_per_frame)).fold(1.0, f64::max)
            * 1.1;
    let y = |v: f64| h - pad - v / top * (h - 2.0 * pad);
    let slot = (w - 2.0 * pad) / rows.len().max(1) as f64;
    let mut body = String::new();
    for (i, r) in rows.iter().enumerate() {
        let x = pad + slot * i as f64;
        let real_time = r.scenes as f64 * rate_hz * r.vehicles_per_frame;
        body += &format!(
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"#1f77b4\"/>\n\
             <line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#d62728\" stroke-dasharray=\"4 4\"/>\n\
             <text x=\"{:.1}\" y=\"{:.1}\">{} scene(s): {:.0}/s</text>\n",
            x + 0.2 * slot,
            y(r.tracked_per_s),
            0.6 * slot,
            y(0.0) - y(r.tracked_per_s),
            x + 0.1 * slot,
            y(real_time),
            x + 0.9 * slot,
            y(real_time),
            x + 0.2 * slot,
            h - pad + 16.0,
            r.scenes,
            r.tracked_per_s
        );
    }
    format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{pad}\" y=\"20\">tracked vehicle answers per second (bars) vs real time at {rate_hz:.0} Hz (dashed), 0 to {top:.0}</text>\n\
         <line x1=\"{pad}\" y1=\"{y0:.1}\" x2=\"{x1:.1}\" y2=\"{y0:.1}\" stroke=\"black\"/>\n{body}</svg>\n",
        y0 = y(0.0),
        x1 = w - pad
    )
}

#[tokio::main]
async fn main() -> Result<()> {
    let args = Args::parse();
    if args.detections {
        return detections_main(&args).await;
    }
    println!(
        "model dir {}, {} particles/scene, {} Hz, {} s measured after {} s warm-up, {} connections, predict every {}",
        args.models_dir.display(),
        args.particles,
        args.rate_hz,
        args.duration_s,
        args.warmup_s,
        args.connections,
        args.predict_every
    );
    println!(
        "| scenes | refused | target/s | achieved/s | p50 ms | p99 ms | max ms | errors | server peak RSS MB | server CPU (cores) | load 1/5/15 before -> after | sustained |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for &n in &args.scenes {
        let r = run(&args, n).await?;
        println!(
            "| {} | {} | {:.0} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {:.0} | {:.2} | {} -> {} | {} |",
            r.scenes,
            r.refused,
            r.target_rate,
            r.achieved_rate,
            r.p50_ms,
            r.p99_ms,
            r.max_ms,
            r.errors,
            r.peak_rss_mb,
            r.server_cpu_share,
            r.load_before,
            r.load_after,
            if r.sustained() { "yes" } else { "no" }
        );
        if let Some(path) = &args.json {
            use std::io::Write;
            let line = serde_json::json!({
                "scenes": r.scenes, "refused": r.refused, "admission": args.admission, "target_rate": r.target_rate, "achieved_rate": r.achieved_rate,
                "p50_ms": r.p50_ms, "p99_ms": r.p99_ms, "max_ms": r.max_ms, "errors": r.errors,
                "peak_rss_mb": r.peak_rss_mb, "server_cpu_cores": r.server_cpu_share,
                "load_before": r.load_before, "load_after": r.load_after, "sustained": r.sustained(),
                "particles": args.particles, "rate_hz": args.rate_hz, "duration_s": args.duration_s,
                "models_dir": args.models_dir, "predict_every": args.predict_every,
            });
            let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
            writeln!(f, "{line}")?;
        }
    }
    Ok(())
}
