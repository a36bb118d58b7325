//! Window-wise train/test splits and cross-validation folds of cases.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use super::{LabelCounts, SceneCase, SceneError};

/// Cases split by recording (window): a recording's cases are all in one side.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSplit {
    /// Training cases.
    pub train: Vec<SceneCase>,
    /// Test cases.
    pub test: Vec<SceneCase>,
    /// Names of the recordings in the training split (sorted).
    pub train_recordings: Vec<String>,
    /// Names of the recordings in the test split (sorted).
    pub test_recordings: Vec<String>,
}

impl SceneSplit {
    /// Label counts of the training split.
    pub fn train_counts(&self) -> LabelCounts {
        LabelCounts::of(&self.train)
    }

    /// Label counts of the test split.
    pub fn test_counts(&self) -> LabelCounts {
        LabelCounts::of(&self.test)
    }
}

/// Number of seeded shuffles tried by [`split_by_recording`].
const SPLIT_TRIALS: usize = 64;

/// Splits cases into train and test by recording.
///
/// Recordings are shuffled with `StdRng::seed_from_u64(seed)` and filled greedily
/// into the test side while that brings the test share of cases closer to
/// `test_fraction`. [`SPLIT_TRIALS`] shuffles are drawn from the same generator and
/// the one whose test shares of all cases and of lane-change cases are jointly
/// closest to `test_fraction` is kept, so rare lane changes are not all on one side.
/// With two or more recordings both sides get at least one.
pub fn split_by_recording(cases: Vec<SceneCase>, test_fraction: f64, seed: u64) -> Result<SceneSplit, SceneError> {
    if !(test_fraction.is_finite() && test_fraction > 0.0 && test_fraction < 1.0) {
        return Err(SceneError::InvalidConfig("test_fraction must be in (0, 1)"));
    }
    let mut per_recording: BTreeMap<String, LabelCounts> = BTreeMap::new();
    for case in &cases {
        per_recording.entry(case.recording.clone()).or_default().add(case.label);
    }
    let names: Vec<String> = per_recording.keys().cloned().collect();
    let total = cases.len() as f64;
    let total_lc = per_recording.values().map(|c| c.lane_changes()).sum::<usize>() as f64;
    let mut rng = StdRng::seed_from_u64(seed);
    let mut best: Option<(f64, Vec<String>)> = None;
    for _ in 0..SPLIT_TRIALS {
        let mut order = names.clone();
        order.shuffle(&mut rng);
        let target = test_fraction * total;
        let mut test_names = Vec::new();
        let mut test_cases = 0.0;
        let mut test_lc = 0.0;
        for name in &order {
            let counts = per_recording[name];
            let n = counts.total() as f64;
            if (test_cases + n - target).abs() < (test_cases - target).abs() {
                test_names.push(name.clone());
                test_cases += n;
                test_lc += counts.lane_changes() as f64;
            }
        }
        if test_names.is_empty() && order.len() >= 2 {
            let counts = per_recording[&order[0]];
            test_names.push(order[0].clone());
            test_cases += counts.total() as f64;
            test_lc += counts.lane_changes() as f64;
        }
        if test_names.len() == order.len() && order.len() >= 2 {
            // Everything in test: not a split, skip this shuffle.
            continue;
        }
        let share = |part: f64, whole: f64| {
            if whole > 0.0 { part / whole } else { test_fraction }
        };
        let score = (share(test_cases, total) - test_fraction).abs() + (share(test_lc, total_lc) - test_fraction).abs();
        if best.as_ref().is_none_or(|(b, _)| score < *b) {
            best = Some((score, test_names));
        }
    }
    let mut test_recordings = best.map(|(_, names)| names).unwrap_or_default();
    test_recordings.sort();
    let (test, train): (Vec<_>, Vec<_>) =
        cases.into_iter().partition(|c| test_recordings.binary_search(&c.recording).is_ok());
    let train_recordings = names.into_iter().filter(|n| test_recordings.binary_search(n).is_err()).collect();
    Ok(SceneSplit { train, test, train_recordings, test_recordings })
}

/// Assigns the recordings that hold cases to `folds` cross-validation folds.
///
/// Recordings are shuffled with `StdRng::seed_from_u64(seed)`, then taken in
/// order of decreasing lane-change count (the shuffle breaks ties) and each is
/// given to the fold with the fewest lane changes so far, then the fewest cases,
/// so the rare lane changes spread over the folds as evenly as whole recordings
/// allow. Returns each fold's recording names, sorted; every fold gets at least one.
pub fn fold_recordings(cases: &[SceneCase], folds: usize, seed: u64) -> Result<Vec<Vec<String>>, SceneError> {
    let mut per_recording: BTreeMap<String, LabelCounts> = BTreeMap::new();
    for case in cases {
        per_recording.entry(case.recording.clone()).or_default().add(case.label);
    }
    if folds < 2 || folds > per_recording.len() {
        return Err(SceneError::InvalidConfig("cross-validation needs 2 to (recordings with cases) folds"));
    }
    let mut order: Vec<(String, LabelCounts)> = per_recording.into_iter().collect();
    order.shuffle(&mut StdRng::seed_from_u64(seed));
    order.sort_by_key(|(_, counts)| std::cmp::Reverse(counts.lane_changes()));
    let mut assigned: Vec<(Vec<String>, usize, usize)> = vec![(Vec::new(), 0, 0); folds];
    for (name, counts) in order {
        // An empty fold first, so every fold holds a recording.
        let target = (0..folds)
            .min_by_key(|&f| {
                let (names, lc, n) = &assigned[f];
                (!names.is_empty(), *lc, *n, f)
            })
            .unwrap_or(0);
        let fold = &mut assigned[target];
        fold.0.push(name);
        fold.1 += counts.lane_changes();
        fold.2 += counts.total();
    }
    Ok(assigned
        .into_iter()
        .map(|(mut names, _, _)| {
            names.sort();
            names
        })
        .collect())
}

/// The cross-validation split whose test side is fold `index` (0-based) of
/// [`fold_recordings`]; the other folds are the training side.
pub fn split_fold(cases: Vec<SceneCase>, folds: usize, index: usize, seed: u64) -> Result<SceneSplit, SceneError> {
    let assignment = fold_recordings(&cases, folds, seed)?;
    let Some(test_recordings) = assignment.get(index).cloned() else {
        return Err(SceneError::InvalidConfig("the cross-validation fold index must be below the fold count"));
    };
    let mut train_recordings: Vec<String> =
        assignment.into_iter().enumerate().filter(|&(i, _)| i != index).flat_map(|(_, names)| names).collect();
    train_recordings.sort();
    let (test, train): (Vec<_>, Vec<_>) =
        cases.into_iter().partition(|c| test_recordings.binary_search(&c.recording).is_ok());
    Ok(SceneSplit { train, test, train_recordings, test_recordings })
}
