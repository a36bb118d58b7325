//! Tracking speed benchmark (a bench binary, `cargo bench --bench tracking`), one thread.
//!
//! Sizes: toy (state 2, action 2, noise 16) and vehicle (state 12, action 7, noise 128), history
//! 10, LSTM 128, FC 64 x 4, untrained random generator weights (speed does not depend on them).
//! Cases, for 100 and 1,000 particles:
//! - `update`: one filter step = prior update (one batched generator call) + Gaussian
//!   measurement update of every state component + resampling of every component (the ESS
//!   threshold is 1, so it resamples every step; no re-clustering);
//! - `update_recluster`: the same with re-clustering at every step (default rules, cap 4);
//! - `futures`: K = 100 sampled 50-step futures from the filter's posterior.
//!
//! The proposal is wrapped in a timer, so for `update` the table also reports the share of the
//! step spent inside the one batched generator call. Cases run round-robin (every case once per
//! round) so machine load hits them alike. Prints a table and, with `--json FILE`, writes the
//! medians. Options: `--reps N` (default 30), `--warmup N` (3), `--only SUBSTRING`.

mod common;
use common::AddToFirst;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use gantrack_core::config::ModelConfig;
use gantrack_core::model::normaliser::Normaliser;
use gantrack_infer::inference::GeneratorWeights;
use gantrack_infer::rollout::Predictor;
use gantrack_infer::tracking::{
    ClusteringOptions, Exterior, FilterOptions, GaussianMeasurement, GeneratorProposal, InitialBelief, Measurement,
    MixtureFilter, Proposal, TrackingError,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Accumulates the wall time spent in the wrapped proposal's `propagate`.
struct Timed {
    inner: GeneratorProposal,
    nanos: Arc<AtomicU64>,
}

impl Proposal for Timed {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }
    fn history_len(&self) -> usize {
        self.inner.history_len()
    }
    fn propagate(
        &self,
        windows: &[f32],
        rows: usize,
        exterior: Option<&Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
    ) -> Result<(), TrackingError> {
        let t0 = Instant::now();
        let result = self.inner.propagate(windows, rows, exterior, rng, next);
        self.nanos.fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        result
    }
    fn rollout(
        &self,
        windows: &[f32],
        rows: usize,
        horizon: usize,
        rng: &mut StdRng,
    ) -> Result<Vec<f32>, TrackingError> {
        self.inner.rollout(windows, rows, horizon, rng)
    }
}

struct Size {
    name: &'static str,
    state: usize,
    action: usize,
    noise: usize,
}

const SIZES: [Size; 2] =
    [Size { name: "toy", state: 2, action: 2, noise: 16 }, Size { name: "vehicle", state: 12, action: 7, noise: 128 }];

/// A case: its name, the closure run per repetition, and (for updates) the proposal timer.
struct Case {
    name: String,
    run: Box<dyn FnMut()>,
    proposal_nanos: Option<Arc<AtomicU64>>,
}

fn generator(size: &Size) -> Predictor {
    let config =
        ModelConfig { state_dim: size.state, action_dim: size.action, noise_dim: size.noise, ..ModelConfig::toy() };
    let mut rng = StdRng::seed_from_u64(0);
    let weights = GeneratorWeights::init(&config, &mut rng).expect("weights");
    Predictor::new(config, weights, Normaliser::identity(size.state, size.action)).expect("predictor")
}

fn filter(size: &Size, particles: usize, every: usize, nanos: Arc<AtomicU64>) -> (MixtureFilter, Measurement) {
    let predictor = Arc::new(generator(size));
    let system = Arc::new(AddToFirst { state_dim: size.state, action_dim: size.action });
    let inner = GeneratorProposal::new(predictor, system).expect("proposal");
    let h = inner.history_len();
    let proposal = Arc::new(Timed { inner, nanos });
    let mut rng = StdRng::seed_from_u64(1);
    let window: Vec<f32> = (0..h * size.state).map(|_| rng.random_range(1.0..3.0)).collect();
    let model = GaussianMeasurement::isotropic(size.state, (0..size.state).collect(), 0.1).expect("measurement");
    let options = FilterOptions {
        ess_threshold: 1.0,
        clustering: ClusteringOptions { every, ..ClusteringOptions::default() },
        ..FilterOptions::new(particles, 2)
    };
    let belief = InitialBelief::history(window.clone(), vec![0.1; size.state]);
    let f = MixtureFilter::new(proposal, Arc::new(model), &belief, options).expect("filter");
    let z = Measurement::full(window[(h - 1) * size.state..].iter().map(|v| *v as f64).collect());
    (f, z)
}

fn cases_for(size: &Size) -> Vec<Case> {
    let mut cases = Vec::new();
    for particles in [100, 1000] {
        for (label, every) in [("update", 0), ("update_recluster", 1)] {
            let nanos = Arc::new(AtomicU64::new(0));
            let (mut f, z) = filter(size, particles, every, nanos.clone());
            cases.push(Case {
                name: format!("{label}/{}/{particles}", size.name),
                run: Box::new(move || {
                    let report = f.step(Some(&z), None).expect("step");
                    std::hint::black_box(report);
                }),
                proposal_nanos: Some(nanos),
            });
        }
        let (mut f, z) = filter(size, particles, 0, Arc::new(AtomicU64::new(0)));
        f.step(Some(&z), None).expect("step");
        let mut rng = StdRng::seed_from_u64(3);
        cases.push(Case {
            name: format!("futures_k100_h50/{}/{particles}", size.name),
            run: Box::new(move || {
                let futures = f.sample_futures(100, 50, &mut rng).expect("futures");
                std::hint::black_box(futures);
            }),
            proposal_nanos: None,
        });
    }
    cases
}

fn quantile(sorted: &[f64], p: f64) -> f64 {
    let pos = p * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn main() {
    // SAFETY: first thing in main, before any thread exists.
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let reps: usize = arg("--reps").and_then(|v| v.parse().ok()).unwrap_or(30);
    let warmup: usize = arg("--warmup").and_then(|v| v.parse().ok()).unwrap_or(3);
    let only = arg("--only");
    let json = arg("--json");
    let mut cases: Vec<Case> = SIZES.iter().flat_map(cases_for).collect();
    if let Some(filter) = &only {
        cases.retain(|c| c.name.contains(filter.as_str()));
    }
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
    let mut shares: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
    for round in 0..warmup + reps {
        for (i, case) in cases.iter_mut().enumerate() {
            let before = case.proposal_nanos.as_ref().map(|n| n.load(Ordering::Relaxed));
            let t0 = Instant::now();
            (case.run)();
            let elapsed = t0.elapsed().as_secs_f64();
            if round >= warmup {
                times[i].push(elapsed * 1e3);
                if let (Some(n), Some(b)) = (&case.proposal_nanos, before) {
                    shares[i].push((n.load(Ordering::Relaxed) - b) as f64 * 1e-9 / elapsed);
                }
            }
        }
    }
    println!("{:<34} {:>10} {:>10} {:>10} {:>10} {:>16}", "case", "median ms", "p25", "p75", "min", "generator share");
    let mut out = serde_json::Map::new();
    for ((case, t), s) in cases.iter().zip(&mut times).zip(&mut shares) {
        t.sort_by(f64::total_cmp);
        s.sort_by(f64::total_cmp);
        let (med, p25, p75, min) = (quantile(t, 0.5), quantile(t, 0.25), quantile(t, 0.75), t[0]);
        let share = (!s.is_empty()).then(|| quantile(s, 0.5));
        let share_text = share.map_or("-".to_string(), |v| format!("{:.1} %", 100.0 * v));
        println!("{:<34} {med:>10.3} {p25:>10.3} {p75:>10.3} {min:>10.3} {share_text:>16}", case.name);
        out.insert(
            case.name.clone(),
            serde_json::json!({
                "median_ms": med, "p25_ms": p25, "p75_ms": p75, "min_ms": min, "reps": t.len(),
                "generator_share_median": share,
            }),
        );
    }
    if let Some(path) = json {
        let text = serde_json::to_string_pretty(&out).unwrap_or_default();
        if let Err(e) = std::fs::write(&path, text) {
            eprintln!("cannot write {path}: {e}");
        }
    }
}
