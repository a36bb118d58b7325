//! The pinned US-101 split against the models trained on it: every shipped and
//! study highway model that saw real windows names them on its card
//! (`data_windows`), those are the pinned split's windows (of its fold, for a
//! cross-validation model), and the real-data pipeline every study, the
//! calibration and the detection tuning read never puts one of a model's
//! training or validation windows into the windows it scores that model on.
//! (With the seeded split of before, USA_US101-22, a training window of
//! models/highway, was a test window: the last test fails on that.)

use std::path::{Path, PathBuf};

use gantrack_core::model::{CrossValidationFold, DataWindows, read_card};
use gantrack_highway::dataset::{RealDataConfig, default_real_csv, real_data_from_recordings};
use gantrack_highway::pinned_split::{PinnedSplit, WindowSets};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Every highway model directory under `models/highway` and `study-models/highway`
/// with its card's fold and data windows.
fn highway_cards() -> Vec<(PathBuf, Option<CrossValidationFold>, Option<DataWindows>, bool)> {
    let mut dirs = Vec::new();
    let mut stack = vec![root().join("models/highway"), root().join("study-models/highway")];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for entry in entries.flatten() {
            if entry.path().is_dir() {
                stack.push(entry.path());
            }
        }
        if dir.join("card.json").is_file() {
            dirs.push(dir);
        }
    }
    dirs.sort();
    dirs.into_iter()
        .map(|dir| {
            let text = std::fs::read_to_string(dir.join("card.json")).unwrap();
            let real = text.contains("real NGSIM US-101");
            if text.contains("\"gantrack-baseline/1\"") {
                let card =
                    gantrack_learn::baselines::load(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())).card;
                (dir, card.fold, card.data_windows, real)
            } else {
                let card = read_card(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
                (dir, card.fold, card.data_windows, real)
            }
        })
        .collect()
}

fn subset(a: &[String], b: &[String]) -> bool {
    a.iter().all(|x| b.contains(x))
}

/// The card's windows lie on the pinned sides, and its held-out sides are the
/// pinned ones (every pinned validation and test window had cases when the
/// models were trained).
fn agrees(card: &DataWindows, pinned: &WindowSets) -> bool {
    subset(&card.train, &pinned.train) && card.validation == pinned.validation && card.test == pinned.test
}

#[test]
fn every_real_trained_highway_card_names_the_pinned_windows_it_was_trained_on() {
    let split = PinnedSplit::us101().unwrap();
    let cards = highway_cards();
    assert!(cards.len() >= 40, "{} highway cards", cards.len());
    let mut checked = 0;
    for (dir, fold, windows, real) in &cards {
        let Some(windows) = windows else {
            assert!(!real, "{} was trained on real windows but its card names none", dir.display());
            continue;
        };
        let pinned = split.sets(*fold).unwrap();
        assert!(agrees(windows, &pinned), "{}: {windows:?} against the pinned {pinned:?}", dir.display());
        windows.check_unseen(&pinned.test).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        checked += 1;
    }
    assert!(checked >= 40, "{checked} cards checked");
    let served = cards.iter().find(|(d, ..)| d.ends_with("models/highway")).unwrap();
    assert!(served.2.as_ref().unwrap().train.contains(&"USA_US101-22_1_T-1".to_string()));
}

#[test]
fn the_real_data_pipeline_scores_every_card_on_windows_it_never_saw() {
    let Some(csv) = gantrack_core::data_dir::require_or_skip(&default_real_csv(), "the real US-101 windows") else {
        return;
    };
    let recordings = gantrack_highway::commonroad::load_commonroad_csv(Path::new(&csv)).unwrap();
    let cards = highway_cards();
    let mut folds: Vec<Option<CrossValidationFold>> = vec![None];
    folds.extend((0..5).map(|index| Some(CrossValidationFold { index, folds: 5 })));
    for fold in folds {
        let data =
            real_data_from_recordings(&recordings, &RealDataConfig { fold, ..RealDataConfig::default() }).unwrap();
        let scored = &data.cases.test_recordings;
        let mut models = 0;
        for (dir, card_fold, windows, _) in &cards {
            let Some(windows) = windows.as_ref().filter(|_| *card_fold == fold) else { continue };
            windows.check_unseen(scored).unwrap_or_else(|e| panic!("{} (fold {fold:?}): {e}", dir.display()));
            models += 1;
        }
        assert!(models >= 3, "fold {fold:?}: {models} models checked");
    }
}
