//! The bf16 path's accuracy on real highway windows: the validation split of the US-101 data
//! (never the test split), encoded as the filter encodes them, with fresh noise, against the
//! `f32` path on the shipped highway model (criteria: `gantrack_infer::accuracy`, fixed before
//! measuring). The data is `GANTRACK_NGSIM_CSV` or the highway crate's default path; missing
//! data fails under `GANTRACK_REQUIRE_TOOLS=1` and is reported as not checked otherwise.

use std::path::PathBuf;

use gantrack_highway::dataset::{RealDataConfig, build_real_data, default_real_csv};
use gantrack_infer::accuracy::{Setup, Tolerance, measure};
use gantrack_infer::inference::Bf16Plan;
use gantrack_infer::inference::Kernel;
use gantrack_infer::model::load_model;
use rand::SeedableRng;
use rand::rngs::StdRng;

const ROWS: usize = 100;

#[test]
fn emulated_bf16_is_within_the_tolerance_of_f32_on_real_highway_windows() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/highway");
    let model = load_model(&dir, None).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let csv = std::env::var("GANTRACK_NGSIM_CSV").unwrap_or_else(|_| default_real_csv().display().to_string());
    let data = match build_real_data(&RealDataConfig::with_csv(&csv)) {
        Ok(d) => d,
        Err(e) if std::env::var("GANTRACK_REQUIRE_TOOLS").is_ok_and(|v| v == "1") => {
            panic!("real highway data required (GANTRACK_REQUIRE_TOOLS=1): {csv}: {e}")
        }
        Err(e) => {
            eprintln!("NOT CHECKED (no real highway data at {csv}): {e}");
            return;
        }
    };
    let config = &model.card.config;
    let (h, s, width) = (config.history_len, config.state_dim, config.generator_input_dim());
    let windows = &data.validation;
    assert!(windows.len() >= ROWS, "{} validation windows", windows.len());
    let stride = windows.len() / ROWS;
    let normaliser = model.predictor.normaliser();
    // Time-major [steps, rows, input_dim], noise columns left zero (the measurement draws them).
    let mut x = vec![0.0f32; h * ROWS * width];
    let mut encoded = Vec::new();
    for r in 0..ROWS {
        let history = windows.history(r * stride);
        let at = |j: usize| &history[j * s..(j + 1) * s];
        for t in 0..h {
            encoded.clear();
            normaliser.encode_state(at(t), t.checked_sub(1).map(at), &mut encoded);
            x[(t * ROWS + r) * width..(t * ROWS + r) * width + encoded.len()].copy_from_slice(&encoded);
        }
    }
    let f32_path = model.predictor.weights();
    let emulated = f32_path.clone().with_plan(Kernel::EmulatedBf16, Bf16Plan::default()).expect("emulated bf16");
    for seed in [30, 31, 32] {
        let setup = Setup { windows: Some(&x), ..Setup::default() };
        let e = measure(f32_path, &emulated, config, setup, &mut StdRng::seed_from_u64(seed)).expect("measure");
        eprintln!("real validation windows, default plan, seed {seed}:\n{}", e.table());
        e.check(Tolerance::BF16).unwrap_or_else(|err| panic!("seed {seed}: {err}"));
    }
}
