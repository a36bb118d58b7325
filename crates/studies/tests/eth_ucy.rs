//! The ETH/UCY benchmark end to end on the real data: the README's counts and
//! constant-velocity figures, predictions that never see the future, and the
//! training and export commands. The data is found beside the repository
//! (`../shared/data/eth-ucy`) or from `GANTRACK_ETH_UCY_DIR`; without it these
//! tests skip with a note, and fail under `GANTRACK_REQUIRE_TOOLS` (as in CI).

use std::path::PathBuf;
use std::process::Command;

use gantrack_core::config::ModelConfig;
use gantrack_core::model::normaliser::Normaliser;
use gantrack_core::model::params::Network;
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::pedestrian::{HISTORY_STEPS, PedestrianScene};
use gantrack_infer::rollout::Predictor;
use gantrack_learn::nn::params::{ParamSet, generator_weights};
use gantrack_pedestrian::eth_ucy::{
    OBS_STEPS, Recording, Split, SplitData, TrainingScenes, Window, benchmark_windows, find_data_dir,
};
use gantrack_studies::eval::eth_ucy::{ConstantVelocity, CvNoise, SceneModel, WindowPredictor, score_windows};
use rand::SeedableRng;
use rand::rngs::StdRng;

/// With `GANTRACK_REQUIRE_TOOLS` set (as CI does), missing data fails the
/// test instead of skipping it, so CI cannot pass by skipping.
fn require(available: bool, what: &str) {
    if !available && std::env::var_os("GANTRACK_REQUIRE_TOOLS").is_some() {
        panic!("{what} is required (GANTRACK_REQUIRE_TOOLS is set) but unavailable");
    }
}

fn data_dir() -> Option<PathBuf> {
    let found = find_data_dir();
    if let Err(e) = &found {
        eprintln!("skipping: {e}");
    }
    require(found.is_ok(), "the ETH/UCY data");
    found.ok()
}

#[test]
fn recordings_and_test_windows_match_the_readme() {
    let Some(dir) = data_dir() else { return };
    let lines_and_peds = [
        ("biwi_eth", 5_492, 360),
        ("biwi_hotel", 6_543, 389),
        ("students001", 21_813, 415),
        ("students003", 17_953, 434),
        ("crowds_zara01", 5_153, 148),
        ("crowds_zara02", 9_722, 204),
        ("crowds_zara03", 5_005, 137),
        ("uni_examples", 2_747, 118),
    ];
    for (name, lines, peds) in lines_and_peds {
        let rec = Recording::read(name, &dir.join("all_data").join(format!("{name}.txt"))).unwrap();
        assert_eq!((rec.detection_count(), rec.pedestrian_count()), (lines, peds), "{name}");
    }
    for split in Split::ALL {
        let data = SplitData::read(&dir, TrainingScenes::Split(split)).unwrap();
        let windows = benchmark_windows(&data.test);
        let peds: usize = windows.iter().map(|w| w.scored_count()).sum();
        assert_eq!((windows.len(), peds), split.expected_counts(), "{split}");
        assert_eq!(data.train.len(), 8 - split.test_recordings().len());
        assert!(data.train.iter().all(|r| !split.test_recordings().contains(&r.name.as_str())));
    }
}

#[test]
fn deterministic_constant_velocity_reproduces_the_readme() {
    let Some(dir) = data_dir() else { return };
    let readme = [
        (Split::Eth, 0.995, 2.234),
        (Split::Hotel, 0.323, 0.617),
        (Split::Univ, 0.524, 1.165),
        (Split::Zara1, 0.431, 0.960),
        (Split::Zara2, 0.326, 0.728),
    ];
    for (split, ade, fde) in readme {
        let data = SplitData::read(&dir, TrainingScenes::Split(split)).unwrap();
        let windows = benchmark_windows(&data.test);
        let cv = ConstantVelocity { noise: CvNoise::NONE };
        let m = score_windows(&cv, &windows, 1, 0, &mut |_| {}).unwrap();
        assert!((m.joint_ade - ade).abs() < 5e-4 && (m.joint_fde - fde).abs() < 5e-4, "{split}: {m:?}");
        // One sample: both rules pick it (equal up to the summation order).
        assert!((m.ped_ade - m.joint_ade).abs() < 1e-12 && (m.ped_fde - m.joint_fde).abs() < 1e-12, "{split}: {m:?}");
    }
}

/// A random generator on the default scene (its predictions depend on every
/// input, which is what the leak test needs).
fn random_predictor(scene: &PedestrianScene) -> Predictor {
    let config = ModelConfig {
        history_len: HISTORY_STEPS,
        noise_dim: 8,
        lstm_hidden: 32,
        fc_width: 16,
        input_deltas: true,
        ..ModelConfig::vehicle(scene.state_dim(), scene.action_dim())
    };
    let mut rng = StdRng::seed_from_u64(5);
    let params = ParamSet::init(&config, Network::Generator, candle_core::DType::F32, &mut rng).unwrap();
    let weights = generator_weights(&config, &params.detached()).unwrap();
    let (s, a) = (scene.state_dim(), scene.action_dim());
    let normaliser = Normaliser {
        action_reference: scene.action_reference(),
        delta_std: vec![0.5; s],
        ..Normaliser::identity(s, a)
    };
    Predictor::new(config, weights, normaliser).unwrap()
}

/// Moving every position after a window's last observed frame changes none of
/// its predictions; moving one observed position does (so the test can fail).
#[test]
fn predictions_do_not_see_the_future() {
    let Some(dir) = data_dir() else { return };
    let data = SplitData::read(&dir, TrainingScenes::Split(Split::Zara1)).unwrap();
    let windows = benchmark_windows(&data.test);
    let scene = PedestrianScene::default();
    let predictor = random_predictor(&scene);
    let model = SceneModel { scene, sampler: &predictor };
    let predict = |w: &Window| model.predict(w, 5, &mut StdRng::seed_from_u64(9)).unwrap().positions;
    // A window with context pedestrians, so their future is perturbed too.
    let target = windows.iter().find(|w| !w.context.is_empty() && w.scored_count() >= 3).unwrap().clone();
    let before = predict(&target);
    let perturb = |rec: &Recording, from_frame: i64, only_first: bool| {
        let mut out = rec.clone();
        let mut done = false;
        for (frame, rows) in out.frames.iter().zip(&mut out.detections) {
            for d in rows.iter_mut() {
                if *frame >= from_frame && !(only_first && done) {
                    d.pos[0] += 0.7 + 0.01 * d.ped as f64;
                    d.pos[1] -= 0.3;
                    done = true;
                }
            }
        }
        out
    };
    let future = perturb(&data.test[target.recording], target.obs_last_frame + 1, false);
    let again = benchmark_windows(std::slice::from_ref(&future));
    let same = again.iter().find(|w| w.first_index == target.first_index).unwrap();
    assert_eq!(
        same.scored.iter().map(|p| p.ped).collect::<Vec<_>>(),
        target.scored.iter().map(|p| p.ped).collect::<Vec<_>>()
    );
    assert_ne!(same.futures(), target.futures(), "the future was perturbed");
    assert_eq!(predict(same), before, "a prediction changed with the future");
    // Moving the observed present (the last observed frame) must change them.
    let present = perturb(&data.test[target.recording], target.obs_last_frame, false);
    let moved = benchmark_windows(std::slice::from_ref(&present));
    let moved = moved.iter().find(|w| w.first_index == target.first_index).unwrap();
    assert_eq!(moved.observation().len(), target.observation().len());
    assert_ne!(moved.observation()[0][OBS_STEPS - 1], target.observation()[0][OBS_STEPS - 1]);
    assert_ne!(predict(moved), before);
}

fn train_bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gantrack-train"))
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gantrack-eth-ucy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A two-iteration training run on the ETH split, exported, then the export
/// command: one line per pedestrian-window with 20 x 12 positions; the same
/// seed gives the same file; a model of another split is refused.
#[test]
fn train_and_export_commands_end_to_end() {
    let Some(dir) = data_dir() else { return };
    let tmp = temp("cli");
    let model = tmp.join("model");
    let dir_arg = dir.to_str().unwrap();
    let out = train_bin()
        .args(["eth-ucy-train", "--split", "eth", "--data-dir", dir_arg, "--iterations", "2", "--eval-every", "2"])
        .args(["--batch-size", "8", "--selection-ped-windows", "10", "--quiet", "--gamma", "0"])
        .arg("--run-dir")
        .arg(tmp.join("run"))
        .arg("--export")
        .arg(&model)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let export = |file: &str, split: &str| {
        train_bin()
            .args(["eth-ucy-export", "--split", split, "--data-dir", dir_arg, "--model"])
            .arg(&model)
            .arg("--out")
            .arg(tmp.join(file))
            .output()
            .unwrap()
    };
    let out = export("a.jsonl", "eth");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(tmp.join("a.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), Split::Eth.expected_counts().1);
    let first = &lines[0];
    for key in ["split", "recording", "ped_id", "obs_last_frame", "samples"] {
        assert!(first.get(key).is_some(), "missing {key}: {first}");
    }
    assert_eq!((first["split"].as_str(), first["recording"].as_str()), (Some("eth"), Some("biwi_eth")));
    let samples = first["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 20);
    assert!(samples.iter().all(|s| s.as_array().unwrap().len() == 12));
    assert_eq!(samples[0][11].as_array().unwrap().len(), 2);
    assert!(export("b.jsonl", "eth").status.success());
    assert_eq!(std::fs::read_to_string(tmp.join("b.jsonl")).unwrap(), text);
    let wrong = export("c.jsonl", "hotel");
    assert!(!wrong.status.success());
    assert!(String::from_utf8_lossy(&wrong.stderr).contains("not trained for split hotel"));
    let _ = std::fs::remove_dir_all(&tmp);
}
