//! Speed of the generator's kernels at the highway filter's sizes, one thread, thread CPU time
//! (steadier than wall time on a shared machine). Not run by CI or `cargo test`:
//!
//! ```text
//! OMP_NUM_THREADS=1 RAYON_NUM_THREADS=1 cargo bench -p gantrack-infer --bench kernels -- --reps 60 --warmup 5
//! ```
//!
//! Shipped highway model: state 22 (encoded with changes: 44 columns), noise 128, input 172,
//! LSTM 128, FC 64 x 4, action 7. One filter update = 100 particles x a 10-step sliding window
//! with fresh noise at every position: 128,000 normal draws, the input projection of 1,000 rows,
//! 9 recurrent products of 100 rows, 10 cell evaluations, the head on 100 rows.
//!
//! Cases (each kernel that can run here; the others are listed as unavailable):
//! - `noise/*`: 128,000 standard normals (rand_distr with StdRng as the filter draws them, with
//!   SmallRng, and `dnnl_bf16::noise::Normals`);
//! - `cell x10`: the 10 cell evaluations alone;
//! - `matmul/<kernel>/<shape>`: one product of the update with the default plan's splits for
//!   bf16 kernels, and `tiny` (1 x 8 x 8: the per-call overhead);
//! - `update/<kernel> (<plan>)`: the generator's whole share of one update on prepared inputs
//!   (`GeneratorWeights::forward` on the kernel).
//!
//! Cases run round-robin so machine load hits them alike; the table gives the median and the
//! minimum over `--reps` rounds (default 30) after `--warmup` rounds (3). `--only SUBSTRING`
//! filters.

use std::path::PathBuf;

use dnnl_bf16::{Matmul, noise};
use gantrack_infer::accuracy::synthetic_windows;
use gantrack_infer::inference::{Bf16Plan, Carry, Kernel};
use gantrack_infer::kernels::cell_forward_in_place;
use gantrack_infer::model::load_model;
use rand::rngs::{SmallRng, StdRng};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

fn thread_cpu_us() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the valid pointer given.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 * 1e6 + ts.tv_nsec as f64 * 1e-3
}

type Case = (String, Box<dyn FnMut()>);

struct Args {
    reps: usize,
    warmup: usize,
    only: Option<String>,
}

fn args() -> Args {
    let mut a = Args { reps: 30, warmup: 3, only: None };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        match flag.as_str() {
            "--reps" => a.reps = it.next().and_then(|v| v.parse().ok()).unwrap_or(a.reps),
            "--warmup" => a.warmup = it.next().and_then(|v| v.parse().ok()).unwrap_or(a.warmup),
            "--only" => a.only = it.next(),
            _ => {} // cargo bench passes --bench
        }
    }
    a
}

fn data(len: usize, rng: &mut StdRng) -> Vec<f32> {
    (0..len).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

fn main() {
    let args = args();
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/highway");
    let loaded = load_model(&dir, None).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let config = loaded.card.config.clone();
    let weights = loaded.predictor.weights().clone();
    let (rows, steps) = (100usize, config.history_len);
    let (width, hidden, f) = (config.generator_input_dim(), config.lstm_hidden, config.encoded_state_dim());
    let g = 4 * hidden;
    let draws = rows * steps * config.noise_dim;
    let mut rng = StdRng::seed_from_u64(1);
    let x = synthetic_windows(&config, rows, &mut rng);

    let mut unavailable = Vec::new();
    let mut kernels = vec![Kernel::GemmF32, Kernel::EmulatedBf16];
    match dnnl_bf16::runtime() {
        Ok(rt) => {
            let (ma, mi, pa) = rt.version();
            eprintln!("oneDNN {ma}.{mi}.{pa}, effective ISA {:#x}, CPU: {}", rt.effective_isa(), rt.cpu());
            kernels.push(Kernel::OnednnF32);
        }
        Err(e) => unavailable.push(format!("onednn-f32: {e}")),
    }
    match dnnl_bf16::bf16_status() {
        Ok(()) => kernels.push(Kernel::OnednnBf16),
        Err(e) => unavailable.push(format!("onednn-bf16: {e}")),
    }

    let mut cases: Vec<Case> = Vec::new();
    {
        let mut buf = vec![0.0f32; draws];
        let mut r = StdRng::seed_from_u64(2);
        cases.push((
            "noise/rand_distr+StdRng".into(),
            Box::new(move || buf.iter_mut().for_each(|v| *v = r.sample(StandardNormal))),
        ));
        let mut buf = vec![0.0f32; draws];
        let mut r = SmallRng::seed_from_u64(2);
        cases.push((
            "noise/rand_distr+SmallRng".into(),
            Box::new(move || buf.iter_mut().for_each(|v| *v = r.sample(StandardNormal))),
        ));
        let mut buf = vec![0.0f32; draws];
        let mut r = noise::Normals::seed_from(&mut StdRng::seed_from_u64(2));
        cases.push(("noise/vectorised".into(), Box::new(move || r.fill(&mut buf))));
    }
    {
        let gates = data(rows * g, &mut rng);
        let (mut c, mut h) = (vec![0.0f32; rows * hidden], vec![0.0f32; rows * hidden]);
        cases.push((
            "cell x10".into(),
            Box::new(move || {
                for _ in 0..steps {
                    cell_forward_in_place::<f32>(&gates, &mut c, &mut h, hidden);
                }
            }),
        ));
    }
    let plan = Bf16Plan::default();
    for &kernel in &kernels {
        let w_in = data(width * g, &mut rng);
        let bias = data(g, &mut rng);
        let w_rec = data(hidden * g, &mut rng);
        let w_head = data(hidden * 64, &mut rng);
        let shapes: Vec<(String, Matmul, usize, bool)> = vec![
            (
                format!("proj 1000x{width}x{g}"),
                Matmul::with_split(kernel, (width, g), &w_in, Some(&bias), false, plan.state.split(f)).expect("proj"),
                steps * rows,
                false,
            ),
            (
                format!("rec 100x{hidden}x{g} +="),
                Matmul::with_split(kernel, (hidden, g), &w_rec, None, false, plan.hidden.split(hidden)).expect("rec"),
                rows,
                true,
            ),
            (
                format!("head 100x{hidden}x64"),
                Matmul::new(kernel, (hidden, 64), &w_head, Some(&bias[..64]), true).expect("head"),
                rows,
                false,
            ),
            ("tiny 1x8x8".into(), Matmul::new(kernel, (8, 8), &w_head[..64], None, false).expect("tiny"), 1, false),
        ];
        for (label, m, m_rows, acc) in shapes {
            if let Ok(name) = m.implementation(m_rows, acc) {
                eprintln!("{} {label}: {name}", kernel.name());
            }
            let k = m.shape().0;
            let a = data(m_rows * k, &mut rng);
            let mut c = vec![0.0f32; m_rows * m.shape().1];
            cases.push((
                format!("matmul/{}/{label}", kernel.name()),
                Box::new(move || m.apply(&a, m_rows, &mut c, acc).expect("apply")),
            ));
        }
    }
    for &kernel in &kernels {
        let mut plans = vec![("default plan", plan)];
        if kernel.is_bf16() {
            plans.push(("all bf16", Bf16Plan { state: Carry::Bf16, hidden: Carry::Bf16 }));
        }
        for (tag, p) in plans {
            let w = weights.clone().with_plan(kernel, p).expect("weights on the kernel");
            let xs = x.clone();
            let mut out = vec![0.0f32; rows * config.action_dim];
            cases.push((
                format!("update/{} ({tag})", kernel.name()),
                Box::new(move || w.forward(&xs, steps, rows, &mut out).expect("forward")),
            ));
        }
    }

    if let Some(only) = &args.only {
        cases.retain(|(name, _)| name.contains(only.as_str()));
    }
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
    for round in 0..args.warmup + args.reps {
        for (i, (_, run)) in cases.iter_mut().enumerate() {
            let t0 = thread_cpu_us();
            run();
            let dt = thread_cpu_us() - t0;
            if round >= args.warmup {
                times[i].push(dt);
            }
        }
    }
    println!("{:<48} {:>12} {:>12}", "case (one thread, thread CPU time)", "median us", "min us");
    for ((name, _), t) in cases.iter().zip(&mut times) {
        t.sort_by(f64::total_cmp);
        if let (Some(median), Some(min)) = (t.get(t.len() / 2), t.first()) {
            println!("{name:<48} {median:>12.1} {min:>12.1}");
        }
    }
    for u in unavailable {
        println!("unavailable: {u}");
    }
}
