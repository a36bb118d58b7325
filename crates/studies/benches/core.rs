//! Core speed benchmark (a bench binary, `cargo bench --bench core`): the same
//! cases and sizes as `../shared/peers/torch_ref/bench.py`, one thread.
//!
//! Cases, for the toy sizes (state 2, action 2, noise 16) and the vehicle sizes
//! (state 12, action 7, noise 128), history 10, LSTM 128, FC 64 x 4:
//! one training step at batch 64 (plain and consensus γ = 0.33, both players'
//! gradients and RMSProp steps), and a 100-sample x 50-step rollout from one
//! history (sliding window and carried state; also 1 x 50).
//!
//! Cases run round-robin (every case once per round) so machine load hits them
//! alike. Prints a table and, with `--json FILE`, writes the medians.
//! Options: `--reps N` (default 30), `--warmup N` (3), `--only SUBSTRING`.

mod common;
use common::{
    AddToFirst, BenchArgs, SIZES, Size, Spread, elapsed_ms, quantile, round_robin, set_env_first, write_json,
};

use gantrack_core::config::ModelConfig;
use gantrack_core::dataset::WindowedDataset;
use gantrack_core::systems::SystemSpec;
use gantrack_infer::rollout::{Predictor, RolloutMode};
use gantrack_learn::train::rmsprop::{RmsPropConfig, RmsPropKind};
use gantrack_learn::train::trainer::{TrainSettings, Trainer};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

type Case = (String, Box<dyn FnMut()>);

fn cases_for(size: &Size) -> Vec<Case> {
    let config =
        ModelConfig { state_dim: size.state, action_dim: size.action, noise_dim: size.noise, ..ModelConfig::toy() };
    let mut rng = StdRng::seed_from_u64(0);
    let mut data = WindowedDataset::new(size.state, size.action, config.history_len);
    for _ in 0..256 {
        let h: Vec<f32> = (0..config.history_len * size.state).map(|_| rng.random_range(1.0..3.0)).collect();
        let a: Vec<f32> = (0..size.action).map(|_| rng.random_range(-0.3..0.3)).collect();
        data.push(&h, &a);
    }
    let settings = |gamma| TrainSettings {
        iterations: u64::MAX,
        batch_size: 64,
        // A tiny learning rate keeps the weights near their initial values.
        optimizer: RmsPropConfig::new(RmsPropKind::Tf1, 1e-6),
        gamma,
        seed: 0,
        eval_every: u64::MAX,
        checkpoint_every: u64::MAX,
        eval_draws: 1,
        final_learning_rate: None,
        select_by: None,
        generator_average: None,
        variety: None,
    };
    let spec = SystemSpec { kind: "bench".into(), settings: serde_json::Value::Null };
    let mut cases: Vec<Case> = Vec::new();
    for (label, gamma) in [("train_step_plain", 0.0), ("train_step_consensus", 0.33)] {
        let mut trainer = Trainer::new(config.clone(), settings(gamma), spec.clone(), &data).expect("trainer");
        let d = data.clone();
        cases.push((
            format!("{label}/{}", size.name),
            Box::new(move || {
                trainer.step(&d).expect("step");
            }),
        ));
    }
    let trainer = Trainer::new(config.clone(), settings(0.0), spec, &data).expect("trainer");
    let predictor: Predictor = trainer.predictor().expect("predictor");
    let system = AddToFirst { state_dim: size.state, action_dim: size.action };
    let one: Vec<f32> = data.history(0).to_vec();
    for (label, rows, mode) in [
        ("rollout_window", 100, RolloutMode::SlidingWindow),
        ("rollout_carry", 100, RolloutMode::Carried),
        ("rollout_window_b1", 1, RolloutMode::SlidingWindow),
        ("rollout_carry_b1", 1, RolloutMode::Carried),
    ] {
        let histories: Vec<f32> = (0..rows).flat_map(|_| one.clone()).collect();
        let p = predictor.clone();
        let sys = AddToFirst { state_dim: system.state_dim, action_dim: system.action_dim };
        let mut rng = StdRng::seed_from_u64(1);
        cases.push((
            format!("{label}/{}", size.name),
            Box::new(move || {
                let out = p.rollout_with_mode(&sys, &histories, rows, 50, mode, &mut rng).expect("rollout");
                std::hint::black_box(out);
            }),
        ));
    }
    cases
}

/// CPU time of the calling thread in milliseconds.
fn thread_cpu_ms() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the valid pointer given.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6
}

fn main() {
    // Consensus steps need exact double backprop; one gemm thread is faster here.
    // SAFETY: first thing in main, before any thread exists.
    unsafe { set_env_first(&[("CANDLE_GRAD_DO_NOT_DETACH", "1"), ("RAYON_NUM_THREADS", "1")]) };
    let args = BenchArgs::parse(30, 3);
    let mut cases: Vec<Case> = SIZES.iter().flat_map(cases_for).collect();
    cases.retain(|(name, _)| args.selects(name));
    let measured = round_robin(&mut cases, &args, |(_, run), t0| {
        let c0 = thread_cpu_ms();
        run();
        (elapsed_ms(t0), thread_cpu_ms() - c0)
    });
    println!("{:<32} {:>10} {:>10} {:>10} {:>10} {:>10}", "case", "median ms", "p25", "p75", "min", "cpu med");
    let mut out = serde_json::Map::new();
    for ((name, _), m) in cases.iter().zip(measured) {
        let (mut t, mut c): (Vec<f64>, Vec<f64>) = m.into_iter().unzip();
        let spread = Spread::of(&mut t);
        c.sort_by(f64::total_cmp);
        let cpu_med = quantile(&c, 0.5);
        let Spread { median: med, p25, p75, min, .. } = spread;
        println!("{name:<32} {med:>10.2} {p25:>10.2} {p75:>10.2} {min:>10.2} {cpu_med:>10.2}");
        out.insert(name.clone(), spread.json(&[("cpu_median_ms", serde_json::json!(cpu_med))]));
    }
    write_json(&args, out);
}
