//! End-to-end tests of the `gantrack-train` binary: a short real run with
//! resume and export, and every kind of bad option getting a clear message.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gantrack-train"));
    // From the workspace root, as a user runs it (its defaults name `models/...`).
    c.current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    // The binary must set the double-backprop flag itself.
    c.env_remove("CANDLE_GRAD_DO_NOT_DETACH");
    c
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gantrack-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

const SMALL: [&str; 12] = [
    "--train-examples",
    "400",
    "--validation-examples",
    "40",
    "--test-examples",
    "40",
    "--eval-every",
    "5",
    "--checkpoint-every",
    "5",
    "--batch-size",
    "16",
];

fn train(run_dir: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["train", "--quiet", "--run-dir", run_dir.to_str().unwrap()];
    args.extend_from_slice(&SMALL);
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn selftest_passes_without_the_flag_in_the_environment() {
    let o = run(&["selftest"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("exact"));
}

#[test]
fn short_consensus_run_resumes_and_exports_a_loadable_model() {
    let dir = temp("run");
    let model = dir.join("model");
    let o = train(&dir, &["--iterations", "10", "--gamma", "0.33"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(dir.join("checkpoint.safetensors").exists());
    let o = train(&dir, &["--iterations", "15", "--gamma", "0.33", "--resume", "--export", model.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let log = std::fs::read_to_string(dir.join("eval.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 4, "evaluations at 0, 5, 10, 15:\n{log}");
    let loaded = gantrack_infer::model::load_model(&model, Some(gantrack_core::systems::lotka_volterra::KIND)).unwrap();
    assert_eq!(loaded.card.config.noise_dim, 16);
    assert!(loaded.card.metrics.contains_key("test_mae"));
    // Resuming with other settings is refused.
    let o = train(&dir, &["--iterations", "20", "--gamma", "1.0", "--resume"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("settings differ"), "{}", stderr(&o));
}

#[test]
fn bad_options_get_clear_messages() {
    let dir = temp("bad");
    let d = dir.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["train", "--run-dir", d, "--iterations", "0"], "iterations"),
        (vec!["train", "--run-dir", d, "--iterations", "-3"], "iterations"),
        (vec!["train", "--run-dir", d, "--batch-size", "0"], "batch-size"),
        (vec!["train", "--run-dir", d, "--system", "mars"], "mars"),
        (vec!["train", "--run-dir", d, "--lr", "-0.1"], "--lr"),
        (vec!["train", "--run-dir", d, "--gamma", "nan"], "--gamma"),
        (vec!["train", "--run-dir", d, "--optimizer", "adam"], "adam"),
        (vec!["train", "--run-dir", d, "--process-noise", "-1"], "process-noise"),
        (vec!["train", "--run-dir", d, "--history-noise", "-0.01"], "--history-noise"),
        (vec!["train", "--run-dir", d, "--history-noise", "inf"], "--history-noise"),
        (vec!["train", "--run-dir", d, "--generator-average", "1"], "--generator-average"),
        (vec!["train", "--run-dir", d, "--history-len", "1"], "--history-len"),
        (vec!["lv-report", "--other-draw", "200x50"], "SYSTEMSxROLLOUTS@SEED"),
        (vec!["lv-report", "--other-draw", "0x50@3"], "systems must be in"),
        (vec!["train", "--run-dir", "/proc/gantrack/nope"], "cannot create directory"),
        (vec!["train", "--run-dir", d, "--resume"], "cannot resume"),
        (vec!["export", "--run-dir", d, "--out", "/proc/gantrack/out"], "cannot create directory"),
        (vec!["lv-train", "--run-dir", d, "--noise", "cauchy"], "cauchy"),
        (vec!["lv-train", "--run-dir", d, "--snapshot", "middle"], "middle"),
        (vec!["lv-export", "--run-dir", d, "--out", d, "--snapshot", "first"], "first"),
    ];
    for (args, needle) in cases {
        let o = run(&args);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(stderr(&o).contains(needle), "{args:?}: expected '{needle}' in:\n{}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{args:?} panicked:\n{}", stderr(&o));
    }
}

#[test]
fn a_model_of_another_system_is_refused() {
    let dir = temp("other");
    let model = dir.join("model");
    std::fs::create_dir_all(&model).unwrap();
    let shipped = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../..")).join("models/lotka-volterra");
    for f in ["card.json", "model.safetensors"] {
        std::fs::copy(shipped.join(f), model.join(f)).unwrap();
    }
    let card = std::fs::read_to_string(model.join("card.json")).unwrap();
    std::fs::write(model.join("card.json"), card.replace("\"kind\": \"lotka-volterra\"", "\"kind\": \"highway\""))
        .unwrap();
    let run_dir = dir.join("run");
    let o = train(&run_dir, &["--iterations", "5", "--init-from", model.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("trained on 'highway', not 'lotka-volterra'"), "{}", stderr(&o));
}

/// A short fine-tuning run on the real windows that picks its snapshot by the
/// validation rollout errors and exports the averaged generator.
#[test]
fn highway_finetune_selects_by_rollout_and_averages_the_generator() {
    // The trainer finds the same CSV by default (its `--csv` default).
    if gantrack_core::data_dir::require_or_skip(
        &gantrack_highway::dataset::default_real_csv(),
        "the real US-101 windows",
    )
    .is_none()
    {
        return;
    }
    let dir = temp("hw-finetune");
    let model = dir.join("model");
    let init = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../..")).join("models/highway");
    let (run_dir, init, out) = (dir.join("run"), init.to_str().unwrap().to_string(), model.to_str().unwrap());
    let o = run(&[
        "highway-train",
        "--quiet",
        "--phase",
        "finetune",
        "--init-model",
        &init,
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--iterations",
        "2",
        "--eval-every",
        "1",
        "--checkpoint-every",
        "1",
        "--batch-size",
        "4",
        "--select-by-rollout",
        "--selection-lane-keeping",
        "2",
        "--selection-samples",
        "2",
        "--generator-average",
        "0.9",
        "--export",
        out,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("snapshots chosen by the rollout errors on"));
    let log = std::fs::read_to_string(run_dir.join("eval.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 3, "{log}");
    assert!(log.lines().all(|l| l.contains("\"selection_score\":")), "{log}");
    let card = std::fs::read_to_string(model.join("card.json")).unwrap();
    assert!(card.contains("averaged with decay 0.9") && card.contains("rollout MAE"), "{card}");
    assert!(card.contains("\"select_by\": \"highway-rollout-mae\""), "{card}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A one-iteration fine-tune of `init` with fold `fold` as the test windows.
fn fold_finetune(init: &str, run_dir: &Path, model: &Path, fold: &str, extra: &[&str]) -> Output {
    let mut args = vec!["highway-train", "--quiet", "--phase", "finetune", "--init-model", init, "--run-dir"];
    args.extend([run_dir.to_str().unwrap(), "--iterations", "1", "--batch-size", "4", "--fold", fold, "--export"]);
    args.push(model.to_str().unwrap());
    args.extend(extra);
    run(&args)
}

/// Five one-iteration fine-tunes, one per cross-validation fold of the pinned
/// split, then the cross-validation report over them: every real case is
/// scored once, by the model of its own fold; a nested selection between two
/// seeds per fold; and the refusals (folds out of order, one fold, a fold the
/// pinned split does not have, no validation score, a fold on the pretrain
/// phase).
#[test]
fn highway_crossval_scores_each_fold_with_its_own_fine_tune() {
    // The trainer finds the same CSV by default (its `--csv` default).
    if gantrack_core::data_dir::require_or_skip(
        &gantrack_highway::dataset::default_real_csv(),
        "the real US-101 windows",
    )
    .is_none()
    {
        return;
    }
    let dir = temp("hw-crossval");
    let init = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../..")).join("models/highway");
    let init = init.to_str().unwrap().to_string();
    const FOLDS: [&str; 5] = ["1/5", "2/5", "3/5", "4/5", "5/5"];
    let mut models = Vec::new();
    for fold in FOLDS {
        let tag = fold.replace('/', "-of-");
        let model = dir.join(format!("model-{tag}"));
        let o = fold_finetune(&init, &dir.join(format!("run-{tag}")), &model, fold, &[]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(String::from_utf8_lossy(&o.stdout).contains(&format!("cross-validation fold {fold}")));
        let card = std::fs::read_to_string(model.join("card.json")).unwrap();
        assert!(card.contains(&format!("cross-validation fold {fold}")), "{card}");
        // The fold is a typed field of the card (the leakage guard compares it exactly).
        let (number, count) = fold.split_once('/').unwrap();
        let typed = format!("\"fold\": {{\n    \"number\": {number},\n    \"count\": {count}\n  }}");
        assert!(card.contains(&typed), "{card}");
        models.push(model.to_str().unwrap().to_string());
    }
    // A fold the pinned split does not have is refused.
    let o = fold_finetune(&init, &dir.join("run-bad"), &dir.join("model-bad"), "1/2", &[]);
    assert!(!o.status.success() && stderr(&o).contains("5 cross-validation folds, not fold 1/2"), "{}", stderr(&o));
    let out = dir.join("cv.md");
    let cam = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../..")).join("models/highway/baselines/cam");
    let fold_models = |order: &[usize]| -> Vec<String> {
        order.iter().flat_map(|&i| ["--fold-model".to_string(), models[i].clone()]).collect()
    };
    let mut args: Vec<String> = vec!["highway-crossval".into()];
    args.extend(fold_models(&[0, 1, 2, 3, 4]));
    for a in ["--cam", cam.to_str().unwrap(), "--samples", "2", "--min-k", "1", "--seeds", "1", "--bootstrap", "20"] {
        args.push(a.into());
    }
    args.extend(["--out".to_string(), out.to_str().unwrap().to_string()]);
    let o = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(&out).unwrap();
    assert!(md.starts_with("# Highway: 5-fold cross-validation"), "{md}");
    assert!(md.contains("| 1/5 |") && md.contains("| 5/5 |") && md.contains("Proposed (per fold) − CAM"), "{md}");
    // The pinned folds' test windows (docs/results/highway-crossval.md).
    assert!(md.contains("| USA_US101-24_1_T-1 |"), "{md}");
    assert!(dir.join("cv").join("centre-difference.svg").exists());

    // Fold models in the wrong order are refused by their cards.
    let mut args: Vec<String> = vec!["highway-crossval".into()];
    args.extend(fold_models(&[1, 0, 2, 3, 4]));
    args.extend(["--out".to_string(), out.to_str().unwrap().to_string()]);
    let o = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        !o.status.success() && stderr(&o).contains("was not fine-tuned for cross-validation fold 1/5"),
        "{}",
        stderr(&o)
    );
    let o = run(&["highway-crossval", "--fold-model", &models[0], "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("one --fold-model per fold"), "{}", stderr(&o));

    // Nested selection between two candidate recipes (seeds here), each chosen
    // per fold by the validation score its card records.
    let mut candidate_args = Vec::new();
    for seed in ["1", "2"] {
        for fold in FOLDS {
            let tag = format!("seed-{seed}-{}", fold.replace('/', "-of-"));
            let model = dir.join(format!("model-{tag}"));
            let extra = [
                "--eval-every",
                "1",
                "--select-by-rollout",
                "--selection-lane-keeping",
                "2",
                "--selection-samples",
                "2",
                "--seed",
                seed,
            ];
            let o = fold_finetune(&init, &dir.join(format!("run-{tag}")), &model, fold, &extra);
            assert!(o.status.success(), "{}", stderr(&o));
            candidate_args.push("--fold-candidate".to_string());
            candidate_args.push(format!("seed {seed}={}", model.to_str().unwrap()));
        }
    }
    let mut nested: Vec<&str> = vec!["highway-crossval"];
    nested.extend(candidate_args.iter().map(String::as_str));
    let cam = cam.to_str().unwrap();
    let options = ["--cam", cam, "--samples", "2", "--min-k", "1", "--seeds", "1", "--bootstrap", "20", "--out"];
    nested.extend(options);
    nested.push(out.to_str().unwrap());
    let o = run(&nested);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(&out).unwrap();
    assert!(
        md.contains("## Nested selection of the fine-tuning recipe") && md.contains("Proposed (nested) − CAM"),
        "{md}"
    );
    assert!(md.contains("| seed 1 |") && md.contains("| seed 2 |"), "{md}");
    // A candidate whose card records no validation score (no --select-by-rollout) is refused.
    let mut args: Vec<String> = vec!["highway-crossval".into()];
    args.extend(models.iter().flat_map(|m| ["--fold-candidate".to_string(), format!("plain={m}")]));
    args.extend(["--out".to_string(), out.to_str().unwrap().to_string()]);
    let o = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!o.status.success() && stderr(&o).contains("records no validation selection score"), "{}", stderr(&o));
    let o = run(&["highway-train", "--phase", "pretrain", "--run-dir", dir.to_str().unwrap(), "--fold", "1/5"]);
    assert!(!o.status.success() && stderr(&o).contains("needs --phase finetune"), "{}", stderr(&o));
    let o = run(&["highway-train", "--phase", "pretrain", "--run-dir", dir.to_str().unwrap(), "--fold", "3/2"]);
    assert!(!o.status.success() && stderr(&o).contains("expected fold K/N"), "{}", stderr(&o));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Commands renamed to the `<domain>-<verb>` pattern answer to both names.
#[test]
fn renamed_commands_keep_their_old_names() {
    for (new, old) in [
        ("lv-train", "train"),
        ("lv-export", "export"),
        ("highway-train-baseline", "train-baseline"),
        ("calibration-fit", "calibrate"),
        ("tracking-fit", "tracking-defaults"),
    ] {
        let a = run(&[new, "--help"]);
        let b = run(&[old, "--help"]);
        assert!(a.status.success() && b.status.success(), "{new} / {old}: {}{}", stderr(&a), stderr(&b));
        assert_eq!(a.stdout, b.stdout, "{new} and {old} are not the same command");
    }
    let unknown = run(&["lv-trian"]);
    assert!(!unknown.status.success());
}
