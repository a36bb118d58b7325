//! The bf16 path's one-step actions against gantrack's f32 inference path on the same weights.
//!
//! Tolerances, fixed before the first measurement (commit "accuracy test: tolerances fixed
//! before measuring"), in normalised action units, for each output component `j`:
//!
//! - bf16 rounds each input and weight with a relative error of at most `u = 2^-8`, uniformly
//!   spread, so about `u/sqrt(3) = 2.3e-3` rms. A product `sum_i x_i w_i` then carries an rms
//!   error of about `sqrt(2) * 2.3e-3 * ||x o w||_2`, i.e. about 0.33 % of its own size when the
//!   terms do not line up. The action passes through about 15 such products in series (the
//!   input projection, the recurrent product at 9 steps, 4 dense layers); with independent
//!   errors and gains near one that is `sqrt(15) * 0.33 % = 1.3 %` rms of the output's size,
//!   and trained layers' gains above one could add a factor 2. Hence
//!   `rms(e_j) <= 3 % of rms(y_j)` and, for the largest of a few thousand errors (about 4
//!   sigma), `max |e_j| <= 15 % of rms(y_j)`.
//! - What the filter and the rollouts need is that the error is small against the spread the
//!   noise gives an action for a fixed history (the proposal's own width): a shift of a tenth
//!   of a standard deviation changes a Gaussian by a KL divergence of 0.005 nats. Hence
//!   `rms(e_j) <= 0.1 * sigma_j`, `sigma_j` the f32 outputs' standard deviation over noise
//!   redraws, averaged over histories.
//! - oneDNN's f32 kernel differs from gantrack's only in the order of f32 additions:
//!   `|e| <= 1e-4 (1 + |y|)`. The native bf16 kernel differs from the emulation likewise, except
//!   that a last-bit difference in a hidden state can flip its rounding to bf16 at the next step
//!   (one bf16 ulp): `rms(e_j) <= 0.1 %` and `max |e_j| <= 1 %` of `rms(y_j)`.

mod common;

use common::{Owned, cell, inputs, load_shipped, real_highway_inputs, redraw_noise};
use dnnl_bf16::generator::{Carry, Generator, Plan, Scratch};
use dnnl_bf16::{Kernel, test_policy};
use gantrack::config::ModelConfig;
use rand::SeedableRng;
use rand::rngs::StdRng;

const ROWS: usize = 100;
const BATCHES: usize = 4;
const REDRAWS: usize = 8;

/// Per output component: rms of the f32 outputs, noise-induced spread, rms and max of the error.
#[derive(Debug, Clone)]
struct Stats {
    rms_y: Vec<f64>,
    sigma: Vec<f64>,
    rms_e: Vec<f64>,
    max_e: Vec<f64>,
}

fn f32_actions(model: &Owned, x: &[f32], rows: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; rows * model.config.action_dim];
    model.gantrack().forward(x, model.config.history_len, rows, &mut out).expect("f32 forward");
    out
}

fn kernel_actions(generator: &Generator, config: &ModelConfig, x: &[f32], rows: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; rows * config.action_dim];
    generator.forward(x, config.history_len, rows, &mut out, &mut Scratch::default()).expect("forward");
    out
}

/// Compares `plan` (against `reference`, or gantrack's f32 path if `None`) on the model, with
/// synthetic windows.
fn measure(model: &Owned, plan: Plan, reference: Option<Plan>) -> Stats {
    measure_on(model, plan, reference, None)
}

/// As [`measure`]; with `windows` (encoded states, noise columns ignored) those windows with
/// fresh noise per batch instead of synthetic ones.
fn measure_on(model: &Owned, plan: Plan, reference: Option<Plan>, windows: Option<&[f32]>) -> Stats {
    let config = &model.config;
    let a = config.action_dim;
    let generator = Generator::new(&model.as_ref(), plan, cell).expect("generator");
    let reference = reference.map(|p| Generator::new(&model.as_ref(), p, cell).expect("reference generator"));
    let (mut sum_y, mut sum_e, mut max_e, mut count) = (vec![0.0f64; a], vec![0.0f64; a], vec![0.0f64; a], 0usize);
    let mut rng = StdRng::seed_from_u64(20);
    let mut first = Vec::new();
    for b in 0..BATCHES {
        let x = match windows {
            Some(w) => redraw_noise(config, w, &mut rng),
            None => inputs(config, ROWS, &mut rng),
        };
        if b == 0 {
            first = x.clone();
        }
        let want = match &reference {
            Some(r) => kernel_actions(r, config, &x, ROWS),
            None => f32_actions(model, &x, ROWS),
        };
        let got = kernel_actions(&generator, config, &x, ROWS);
        for (r, (w, g)) in want.chunks_exact(a).zip(got.chunks_exact(a)).enumerate() {
            for j in 0..a {
                let e = (g[j] - w[j]) as f64;
                assert!(e.is_finite(), "non-finite output at row {r}");
                sum_y[j] += (w[j] as f64).powi(2);
                sum_e[j] += e * e;
                max_e[j] = max_e[j].max(e.abs());
            }
            count += 1;
        }
    }
    // Noise-induced spread of the f32 outputs for the first batch's histories.
    let draws: Vec<Vec<f32>> =
        (0..REDRAWS).map(|_| f32_actions(model, &redraw_noise(config, &first, &mut rng), ROWS)).collect();
    let mut sigma = vec![0.0f64; a];
    for r in 0..ROWS {
        for (j, s) in sigma.iter_mut().enumerate() {
            let v: Vec<f64> = draws.iter().map(|d| d[r * a + j] as f64).collect();
            let mean = v.iter().sum::<f64>() / REDRAWS as f64;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (REDRAWS - 1) as f64;
            *s += var.sqrt() / ROWS as f64;
        }
    }
    let n = count as f64;
    Stats {
        rms_y: sum_y.iter().map(|s| (s / n).sqrt()).collect(),
        sigma,
        rms_e: sum_e.iter().map(|s| (s / n).sqrt()).collect(),
        max_e,
    }
}

fn report(name: &str, plan: Plan, s: &Stats) {
    eprintln!("{name} {plan:?}: per action component");
    eprintln!("  j   rms(y)    sigma     rms(e)    max|e|    rms(e)/rms(y)  max|e|/rms(y)  rms(e)/sigma");
    for j in 0..s.rms_y.len() {
        eprintln!(
            "  {j}  {:8.4}  {:8.4}  {:.2e}  {:.2e}  {:12.2e}  {:12.2e}  {:12.2e}",
            s.rms_y[j],
            s.sigma[j],
            s.rms_e[j],
            s.max_e[j],
            s.rms_e[j] / s.rms_y[j],
            s.max_e[j] / s.rms_y[j],
            s.rms_e[j] / s.sigma[j]
        );
    }
}

fn assert_bf16_tolerance(name: &str, s: &Stats) {
    for j in 0..s.rms_y.len() {
        assert!(
            s.rms_e[j] <= 0.03 * s.rms_y[j],
            "{name} component {j}: rms error {} > 3 % of {}",
            s.rms_e[j],
            s.rms_y[j]
        );
        assert!(
            s.max_e[j] <= 0.15 * s.rms_y[j],
            "{name} component {j}: max error {} > 15 % of {}",
            s.max_e[j],
            s.rms_y[j]
        );
        assert!(
            s.rms_e[j] <= 0.1 * s.sigma[j],
            "{name} component {j}: rms error {} > 0.1 sigma {}",
            s.rms_e[j],
            s.sigma[j]
        );
    }
}

fn models() -> Vec<(&'static str, Owned)> {
    vec![
        ("highway (shipped)", Owned::shipped("highway")),
        ("lotka-volterra (shipped)", Owned::shipped("lotka-volterra")),
        ("vehicle sizes (random init)", Owned::random(&ModelConfig::vehicle(12, 7), 3)),
    ]
}

#[test]
fn emulated_bf16_is_within_the_tolerance_of_f32() {
    for (name, model) in models() {
        // What rounding everything would cost (reported, not asserted: it fails the spread
        // criterion on the highway model, which is why the default plan differs).
        let plan = Plan::uniform(Kernel::EmulatedBf16);
        report(name, plan, &measure(&model, plan, None));
        let plan = Plan::for_kernel(Kernel::EmulatedBf16);
        let s = measure(&model, plan, None);
        report(name, plan, &s);
        assert_bf16_tolerance(name, &s);
    }
}

/// The same criteria on real windows: the highway validation split with fresh noise.
#[test]
fn emulated_bf16_is_within_the_tolerance_of_f32_on_real_highway_windows() {
    let loaded = load_shipped("highway");
    let Some(windows) = real_highway_inputs(&loaded, ROWS) else { return };
    let model = Owned::new(&loaded.card.config, loaded.generator.detached());
    let name = "highway (shipped), real validation windows";
    let plan = Plan::uniform(Kernel::EmulatedBf16);
    report(name, plan, &measure_on(&model, plan, None, Some(&windows)));
    // What each way of carrying the state and hidden columns buys (head in f32), and its cost in
    // the K of the two large products.
    let config = &model.config;
    let (f, z, h) = (config.encoded_state_dim(), config.noise_dim, config.lstm_hidden);
    let pad = |k: usize| k.div_ceil(32) * 32;
    let extra = |c: Carry, columns: usize| match c {
        Carry::Bf16 => 0,
        Carry::Inputs16 => columns,
        Carry::InputsAndWeights16 => 2 * columns,
    };
    eprintln!("{name}: plans with the head in f32; worst and mean over components of rms(e)/sigma");
    eprintln!("  state               hidden              K proj (padded)  K rec (padded)  worst    mean");
    for state in [Carry::Bf16, Carry::Inputs16, Carry::InputsAndWeights16] {
        for hidden in [Carry::Bf16, Carry::Inputs16, Carry::InputsAndWeights16] {
            let plan = Plan { body: Kernel::EmulatedBf16, head: Kernel::GemmF32, state, hidden };
            let s = measure_on(&model, plan, None, Some(&windows));
            let ratios: Vec<f64> = s.rms_e.iter().zip(&s.sigma).map(|(e, g)| e / g).collect();
            let worst = ratios.iter().copied().fold(0.0, f64::max);
            let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
            let kp = f + z + extra(state, f);
            let kr = h + extra(hidden, h);
            eprintln!(
                "  {:<18}  {:<18}  {kp:>4} ({:>4})      {kr:>4} ({:>4})     {worst:.3}    {mean:.3}",
                format!("{state:?}"),
                format!("{hidden:?}"),
                pad(kp),
                pad(kr)
            );
        }
    }
    let plan = Plan::for_kernel(Kernel::EmulatedBf16);
    let s = measure_on(&model, plan, None, Some(&windows));
    report(name, plan, &s);
    assert_bf16_tolerance(name, &s);
    if !test_policy::bf16_missing_is_ok() {
        let plan = Plan::for_kernel(Kernel::OnednnBf16);
        let s = measure_on(&model, plan, None, Some(&windows));
        report(name, plan, &s);
        assert_bf16_tolerance(name, &s);
    }
}

#[test]
fn native_bf16_is_within_the_tolerance_of_f32_and_matches_the_emulation() {
    if test_policy::bf16_missing_is_ok() {
        return;
    }
    for (name, model) in models() {
        let plan = Plan::for_kernel(Kernel::OnednnBf16);
        let s = measure(&model, plan, None);
        report(name, plan, &s);
        assert_bf16_tolerance(name, &s);
        let d = measure(&model, plan, Some(Plan::for_kernel(Kernel::EmulatedBf16)));
        for j in 0..d.rms_y.len() {
            assert!(d.rms_e[j] <= 1e-3 * d.rms_y[j], "{name} {j}: native vs emulated rms {}", d.rms_e[j]);
            assert!(d.max_e[j] <= 1e-2 * d.rms_y[j], "{name} {j}: native vs emulated max {}", d.max_e[j]);
        }
    }
}

#[test]
fn onednn_f32_computes_gantracks_function() {
    if test_policy::library_missing_is_ok() {
        return;
    }
    for (name, model) in models() {
        let config = &model.config;
        let generator = Generator::new(&model.as_ref(), Plan::for_kernel(Kernel::OnednnF32), cell).expect("generator");
        let mut rng = StdRng::seed_from_u64(21);
        for rows in [1, 7, ROWS] {
            let x = inputs(config, rows, &mut rng);
            let want = f32_actions(&model, &x, rows);
            let got = kernel_actions(&generator, config, &x, rows);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-4 * (1.0 + w.abs()), "{name}, {rows} rows: {g} vs {w}");
            }
        }
    }
}

/// The pieces the rollout's projection cache uses (state-change projection, carried step)
/// agree with gantrack's.
#[test]
fn onednn_f32_pieces_match_gantracks() {
    if test_policy::library_missing_is_ok() {
        return;
    }
    let model = Owned::shipped("highway");
    let config = &model.config;
    let (rows, s, g) = (13, config.state_dim, 4 * config.lstm_hidden);
    let reference = model.gantrack();
    let generator = Generator::new(&model.as_ref(), Plan::for_kernel(Kernel::OnednnF32), cell).expect("generator");
    let mut rng = StdRng::seed_from_u64(22);
    let x = inputs(config, rows, &mut rng);
    let one = &x[rows * config.generator_input_dim()..2 * rows * config.generator_input_dim()];
    let (mut want, mut got) = (vec![0.0f32; rows * g], vec![0.0f32; rows * g]);
    reference.project_deltas(one, rows, s, &mut want).expect("f32 deltas");
    generator.project_deltas(one, rows, &mut Scratch::default(), &mut got).expect("deltas");
    for (a, b) in got.iter().zip(&want) {
        assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "deltas: {a} vs {b}");
    }
    // Two carried steps from a zero state.
    let mut proj = vec![0.0f32; rows * g];
    generator.project_inputs(one, rows, &mut proj).expect("projection");
    let h0 = config.lstm_hidden;
    let (mut hw, mut hg) = (vec![0.0f32; rows * h0], vec![0.0f32; rows * h0]);
    let mut sw = gantrack::nn::inference::RecurScratch::default();
    sw.reset_cell(rows, h0);
    let mut sg = Scratch::default();
    sg.reset_cell(rows, h0);
    for _ in 0..2 {
        reference.step(&proj, rows, &mut hw, &mut sw).expect("f32 step");
        generator.step(&proj, rows, &mut hg, &mut sg).expect("step");
    }
    for (a, b) in hg.iter().zip(&hw) {
        assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "step: {a} vs {b}");
    }
}
