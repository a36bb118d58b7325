//! The bf16 path against the `f32` path on the same weights (tolerances and their reasoning:
//! `gantrack_infer::accuracy`, fixed before the first measurement), and the run-time choice
//! between them. The emulated bf16 kernel runs everywhere, so its accuracy is checked on every
//! CPU; the native kernel and oneDNN's f32 kernel only where they run, and under
//! `GANTRACK_REQUIRE_TOOLS=1` on a CPU with bf16 their absence fails
//! (`dnnl_bf16::test_policy`).

use std::path::PathBuf;

use dnnl_bf16::{Carry, Kernel, test_policy};
use gantrack_core::config::ModelConfig;
use gantrack_infer::accuracy::{Setup, Tolerance, measure};
use gantrack_infer::inference::{Bf16Plan, GeneratorWeights, InferenceBackend};
use gantrack_infer::model::{LoadedModel, load_model};
use gantrack_infer::rollout::ActionSampler;
use rand::SeedableRng;
use rand::rngs::StdRng;

fn shipped(name: &str) -> LoadedModel {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models").join(name);
    load_model(&dir, None).unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
}

/// The shipped highway and Lotka-Volterra generators and a random one of the vehicle sizes.
fn models() -> Vec<(&'static str, ModelConfig, GeneratorWeights)> {
    let mut out = Vec::new();
    for name in ["highway", "lotka-volterra"] {
        let m = shipped(name);
        out.push((name, m.card.config.clone(), m.predictor.weights().clone()));
    }
    let config = ModelConfig::vehicle(12, 7);
    let random = GeneratorWeights::init(&config, &mut StdRng::seed_from_u64(3)).expect("init");
    out.push(("vehicle sizes (random init)", config, random));
    out
}

fn on(w: &GeneratorWeights, kernel: Kernel, plan: Bf16Plan) -> GeneratorWeights {
    w.clone().with_plan(kernel, plan).unwrap_or_else(|e| panic!("{kernel:?}: {e}"))
}

#[test]
fn emulated_bf16_is_within_the_tolerance_of_f32() {
    let carries = [Carry::Bf16, Carry::Inputs16, Carry::InputsAndWeights16];
    for (name, config, f32_path) in models() {
        // What each way of carrying the state and hidden columns costs in accuracy (reported:
        // rounding everything fails the spread criterion on the highway model, which is why
        // the default plan carries some columns at 16 bits).
        eprintln!("{name}: plans (head f32), worst component: rms(e)/rms(y), max|e|/rms(y), rms(e)/sigma");
        for state in carries {
            for hidden in carries {
                let plan = Bf16Plan { state, hidden };
                let mut rng = StdRng::seed_from_u64(20);
                let s =
                    measure(&f32_path, &on(&f32_path, Kernel::EmulatedBf16, plan), &config, Setup::default(), &mut rng)
                        .expect("measure");
                let worst = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x / y).fold(0.0, f64::max);
                eprintln!(
                    "  {:<20} {:<20} {:.2e}  {:.2e}  {:.2e}  {}",
                    format!("{state:?}"),
                    format!("{hidden:?}"),
                    worst(&s.rms_e, &s.rms_y),
                    worst(&s.max_e, &s.rms_y),
                    s.worst_sigma_ratio(),
                    if s.check(Tolerance::BF16).is_ok() { "within" } else { "outside" }
                );
            }
        }
        // The default plan on three independent sets of windows (one set was not enough: with
        // the hidden state's weights in bf16, Lotka-Volterra's largest error reached 15.7 % of
        // rms(y) on one set and 1.8 % on another).
        let plan = Bf16Plan::default();
        let emulated = on(&f32_path, Kernel::EmulatedBf16, plan);
        for seed in [20, 21, 22] {
            let s = measure(&f32_path, &emulated, &config, Setup::default(), &mut StdRng::seed_from_u64(seed))
                .expect("measure");
            eprintln!("{name}, default plan {plan:?}, seed {seed}:\n{}", s.table());
            s.check(Tolerance::BF16).unwrap_or_else(|e| panic!("{name}, emulated bf16, seed {seed}: {e}"));
        }
    }
}

#[test]
fn native_bf16_is_within_the_tolerance_of_f32_and_matches_the_emulation() {
    if test_policy::bf16_missing_is_ok() {
        return;
    }
    for (name, config, f32_path) in models() {
        let mut rng = StdRng::seed_from_u64(21);
        let native = on(&f32_path, Kernel::OnednnBf16, Bf16Plan::default());
        let s = measure(&f32_path, &native, &config, Setup::default(), &mut rng).expect("measure");
        eprintln!("{name}, native bf16:\n{}", s.table());
        s.check(Tolerance::BF16).unwrap_or_else(|e| panic!("{name}, native bf16: {e}"));
        let emulated = on(&f32_path, Kernel::EmulatedBf16, Bf16Plan::default());
        let d = measure(&emulated, &native, &config, Setup::default(), &mut rng).expect("measure");
        d.check(Tolerance::NATIVE_VS_EMULATED).unwrap_or_else(|e| panic!("{name}, native vs emulated: {e}"));
    }
}

#[test]
fn onednn_f32_computes_the_f32_function() {
    if test_policy::library_missing_is_ok() {
        return;
    }
    for (name, config, f32_path) in models() {
        let onednn = on(&f32_path, Kernel::OnednnF32, Bf16Plan::default());
        let mut rng = StdRng::seed_from_u64(22);
        for rows in [1, 7, 100] {
            let x = gantrack_infer::accuracy::synthetic_windows(&config, rows, &mut rng);
            let (mut want, mut got) = (vec![0.0f32; rows * config.action_dim], vec![0.0f32; rows * config.action_dim]);
            f32_path.forward(&x, config.history_len, rows, &mut want).expect("f32");
            onednn.forward(&x, config.history_len, rows, &mut got).expect("onednn");
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-4 * (1.0 + w.abs()), "{name}, {rows} rows: {g} vs {w}");
            }
        }
    }
}

/// `auto` runs bf16 exactly where `bf16_status` says it can, and otherwise today's `f32` path
/// bit for bit (seeded rollouts identical); `bf16` forced where it cannot run is an error that
/// says why; `f32` forced is the `f32` path everywhere.
#[test]
fn the_backend_is_chosen_at_run_time_and_f32_stays_bit_identical() {
    let model = shipped("highway");
    let status = dnnl_bf16::bf16_status();
    // Four rows of the same typical history.
    let history: Vec<f32> =
        (0..4 * model.predictor.history_len()).flat_map(|_| model.predictor.normaliser().typical_state()).collect();
    let rollout = |m: &LoadedModel| {
        m.predictor.rollout(m.system.as_ref(), &history, 4, 3, &mut StdRng::seed_from_u64(5)).expect("rollout")
    };
    let reference = rollout(&model);
    let (forced_f32, choice) = shipped("highway").with_backend(InferenceBackend::F32).expect("f32");
    assert_eq!((choice.kernel, choice.fallback.as_deref()), (Kernel::GemmF32, None));
    assert_eq!(rollout(&forced_f32), reference);
    let (auto, choice) = shipped("highway").with_backend(InferenceBackend::Auto).expect("auto");
    match &status {
        Ok(()) => assert_eq!((choice.kernel, choice.fallback), (Kernel::OnednnBf16, None)),
        Err(why) => {
            assert_eq!(choice.kernel, Kernel::GemmF32);
            assert_eq!(choice.fallback, Some(why.to_string()));
            assert_eq!(auto.predictor.weights().kernel(), Kernel::GemmF32);
            assert_eq!(rollout(&auto), reference, "auto without bf16 must be the f32 path bit for bit");
        }
    }
    match (shipped("highway").with_backend(InferenceBackend::Bf16), &status) {
        (Ok((m, _)), Ok(())) => assert_eq!(m.predictor.weights().kernel(), Kernel::OnednnBf16),
        (Err(e), Err(why)) => assert!(e.to_string().contains(&why.to_string()), "{e}"),
        (got, status) => panic!("forced bf16 gave {:?} with bf16_status {status:?}", got.map(|(_, c)| c)),
    }
    // The emulation runs everywhere, and it is not the f32 path.
    let (emulated, choice) = shipped("highway").with_backend(InferenceBackend::EmulatedBf16).expect("emulated");
    assert_eq!(choice.kernel, Kernel::EmulatedBf16);
    assert_ne!(rollout(&emulated), reference);
    for b in InferenceBackend::ALL {
        assert_eq!(b.name().parse::<InferenceBackend>(), Ok(b));
    }
    assert!("amx".parse::<InferenceBackend>().unwrap_err().contains("auto, f32, bf16, emulated-bf16"));
}

/// The FLOP count the service's admission uses, against the figure the capacity issue derives.
#[test]
fn a_highway_update_is_about_300_mflop() {
    let model = shipped("highway");
    let per_row = model.predictor.weights().flops_per_row(model.card.config.history_len);
    let update = 100 * per_row;
    assert!((290_000_000..=310_000_000).contains(&update), "{update}");
}
