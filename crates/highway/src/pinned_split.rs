//! The checked-in split of the real US-101 windows: which windows are train,
//! validation and test, and the cross-validation folds by window.
//!
//! The split is a fact about the data the shipped and study models were
//! trained on, so it is stored (`crates/highway/splits/us101.json`, compiled
//! in) instead of recomputed: [`crate::scenes::split_by_recording`] and
//! [`crate::scenes::fold_recordings`] derive a split from the per-window case
//! counts, so any change to case cutting would move windows between the sides
//! (the causal neighbour rule put a training window of the shipped models into
//! the seeded test set). Every real-data caller goes through
//! [`crate::dataset::RealDataConfig`], whose default is this split.
//!
//! Invariants (checked on every parse): the train, validation and test windows
//! are disjoint and name each window once; every fold's validation and test
//! windows are disjoint windows of the split; no window is the test window of
//! two folds. A fold's training windows are every other window.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use gantrack_core::model::CrossValidationFold;

/// Format tag of a pinned split file.
pub const PINNED_SPLIT_FORMAT: &str = "gantrack-window-split/1";

/// The US-101 split file, compiled in.
const US101_JSON: &str = include_str!("../splits/us101.json");

/// Errors of a pinned split.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PinnedSplitError {
    /// The file is not a split file.
    #[error("pinned split file: {0}")]
    Parse(String),
    /// The file breaks an invariant of the split.
    #[error("pinned split {name}: {problem}")]
    Invalid {
        /// The split's name.
        name: String,
        /// What is wrong.
        problem: String,
    },
    /// A fold the split does not have.
    #[error("pinned split {name} has {folds} cross-validation folds, not fold {requested}")]
    NoSuchFold {
        /// The split's name.
        name: String,
        /// Its number of folds.
        folds: usize,
        /// The fold asked for.
        requested: CrossValidationFold,
    },
}

/// One pinned cross-validation fold; its training windows are every window of
/// the split in neither list.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PinnedFold {
    /// Validation windows (model selection of the fold's models).
    pub validation: Vec<String>,
    /// Test windows (the fold's scores only).
    pub test: Vec<String>,
}

/// A split of named recordings (windows), as stored.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PinnedSplit {
    /// Format tag, [`PINNED_SPLIT_FORMAT`].
    pub format: String,
    /// Short name (`us101`).
    pub name: String,
    /// Which recordings the names refer to.
    pub recordings: String,
    /// How the split was drawn and which models were trained on it.
    pub provenance: String,
    /// Training windows.
    pub train: Vec<String>,
    /// Validation windows (model selection, calibration and tuning fits).
    pub validation: Vec<String>,
    /// Test windows (reported numbers only).
    pub test: Vec<String>,
    /// The cross-validation folds by window.
    pub folds: Vec<PinnedFold>,
}

/// The windows of each side of one split, each list sorted.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct WindowSets {
    /// Training windows.
    pub train: Vec<String>,
    /// Validation windows.
    pub validation: Vec<String>,
    /// Test windows.
    pub test: Vec<String>,
}

/// Which side of a split a window is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Training.
    Train,
    /// Validation.
    Validation,
    /// Test.
    Test,
}

impl WindowSets {
    /// The side `window` is on, if it is in the split.
    pub fn side_of(&self, window: &str) -> Option<Side> {
        let has = |list: &[String]| list.binary_search_by(|w| w.as_str().cmp(window)).is_ok();
        if has(&self.test) {
            Some(Side::Test)
        } else if has(&self.validation) {
            Some(Side::Validation)
        } else if has(&self.train) {
            Some(Side::Train)
        } else {
            None
        }
    }
}

fn sorted(list: &[String]) -> Vec<String> {
    let mut list = list.to_vec();
    list.sort();
    list
}

impl PinnedSplit {
    /// The split of the 22 real US-101 windows the shipped highway models were
    /// trained on (`crates/highway/splits/us101.json`).
    pub fn us101() -> Result<Self, PinnedSplitError> {
        Self::parse(US101_JSON)
    }

    /// Parses and validates a split file's text.
    pub fn parse(text: &str) -> Result<Self, PinnedSplitError> {
        let split: Self = serde_json::from_str(text).map_err(|e| PinnedSplitError::Parse(e.to_string()))?;
        split.validate()?;
        Ok(split)
    }

    fn invalid(&self, problem: String) -> PinnedSplitError {
        PinnedSplitError::Invalid { name: self.name.clone(), problem }
    }

    fn validate(&self) -> Result<(), PinnedSplitError> {
        if self.format != PINNED_SPLIT_FORMAT {
            return Err(self.invalid(format!("format {:?}, expected {PINNED_SPLIT_FORMAT:?}", self.format)));
        }
        let all = self.windows();
        if all.len() != self.train.len() + self.validation.len() + self.test.len() {
            return Err(self.invalid("a window is named twice in train, validation and test".into()));
        }
        if self.train.is_empty() || self.validation.is_empty() || self.test.is_empty() {
            return Err(self.invalid("train, validation and test each need a window".into()));
        }
        let mut tested: Vec<&String> = Vec::new();
        for (i, fold) in self.folds.iter().enumerate() {
            let mut both: Vec<&String> = fold.validation.iter().chain(&fold.test).collect();
            both.sort();
            both.dedup();
            if both.len() != fold.validation.len() + fold.test.len() {
                return Err(self.invalid(format!("fold {}: a window is named twice", i + 1)));
            }
            if fold.validation.is_empty() || fold.test.is_empty() {
                return Err(self.invalid(format!("fold {}: validation and test each need a window", i + 1)));
            }
            if let Some(unknown) = both.iter().find(|w| all.binary_search(w).is_err()) {
                return Err(self.invalid(format!("fold {}: {unknown} is not a window of the split", i + 1)));
            }
            tested.extend(&fold.test);
        }
        let count = tested.len();
        tested.sort();
        tested.dedup();
        if tested.len() != count {
            return Err(self.invalid("a window is the test window of two folds".into()));
        }
        if self.folds.len() == 1 {
            return Err(self.invalid("a cross-validation needs 2 or more folds".into()));
        }
        Ok(())
    }

    /// Every window of the split, sorted.
    pub fn windows(&self) -> Vec<String> {
        let mut all: Vec<String> = self.train.iter().chain(&self.validation).chain(&self.test).cloned().collect();
        all.sort();
        all.dedup();
        all
    }

    /// The windows of each side: the split itself, or with `fold` the fold's
    /// test and validation windows and every other window for training.
    pub fn sets(&self, fold: Option<CrossValidationFold>) -> Result<WindowSets, PinnedSplitError> {
        let Some(fold) = fold else {
            return Ok(WindowSets {
                train: sorted(&self.train),
                validation: sorted(&self.validation),
                test: sorted(&self.test),
            });
        };
        let pinned = self.folds.get(fold.index).filter(|_| fold.folds == self.folds.len()).ok_or_else(|| {
            PinnedSplitError::NoSuchFold { name: self.name.clone(), folds: self.folds.len(), requested: fold }
        })?;
        let (validation, test) = (sorted(&pinned.validation), sorted(&pinned.test));
        let train = self
            .windows()
            .into_iter()
            .filter(|w| validation.binary_search(w).is_err() && test.binary_search(w).is_err())
            .collect();
        Ok(WindowSets { train, validation, test })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disjoint(a: &[String], b: &[String]) -> bool {
        a.iter().all(|x| !b.contains(x))
    }

    #[test]
    fn the_us101_split_is_disjoint_and_names_22_windows() {
        let split = PinnedSplit::us101().unwrap();
        assert_eq!(split.windows().len(), 22);
        let sets = split.sets(None).unwrap();
        assert!(disjoint(&sets.train, &sets.test));
        assert!(disjoint(&sets.validation, &sets.test));
        assert!(disjoint(&sets.train, &sets.validation));
        assert_eq!(sets.train.len() + sets.validation.len() + sets.test.len(), 22);
        // The windows the shipped models were tested and selected on
        // (docs/results/highway.md), and the one the seeded split moved into test.
        let names = |ids: &[u32]| -> Vec<String> {
            let mut v: Vec<String> = ids.iter().map(|i| format!("USA_US101-{i}_1_T-1")).collect();
            v.sort();
            v
        };
        assert_eq!(sets.test, names(&[10, 11, 17, 21, 2, 5]));
        assert_eq!(sets.validation, names(&[12, 18, 27, 3, 8]));
        assert_eq!(sets.side_of("USA_US101-22_1_T-1"), Some(Side::Train));
        assert_eq!(sets.side_of("USA_US101-99_1_T-1"), None);
    }

    #[test]
    fn the_us101_folds_partition_their_windows() {
        let split = PinnedSplit::us101().unwrap();
        assert_eq!(split.folds.len(), 5);
        let mut tested = Vec::new();
        for index in 0..5 {
            let sets = split.sets(Some(CrossValidationFold { index, folds: 5 })).unwrap();
            assert!(disjoint(&sets.train, &sets.test) && disjoint(&sets.validation, &sets.test));
            assert!(disjoint(&sets.train, &sets.validation));
            assert_eq!(sets.train.len() + sets.validation.len() + sets.test.len(), 22);
            tested.extend(sets.test);
        }
        // The fold test windows of docs/results/highway-crossval.md: every
        // window that had a case when the fold models were trained, once.
        assert_eq!(tested.len(), 18);
        tested.sort();
        tested.dedup();
        assert_eq!(tested.len(), 18);
        assert_eq!(split.sets(Some(CrossValidationFold { index: 0, folds: 5 })).unwrap().test, ["USA_US101-24_1_T-1"]);
        let other = CrossValidationFold { index: 0, folds: 50 };
        assert!(matches!(split.sets(Some(other)), Err(PinnedSplitError::NoSuchFold { .. })));
    }

    #[test]
    fn broken_split_files_are_refused() {
        let good: serde_json::Value = serde_json::from_str(US101_JSON).unwrap();
        let with = |edit: &dyn Fn(&mut serde_json::Value)| {
            let mut v = good.clone();
            edit(&mut v);
            PinnedSplit::parse(&v.to_string())
        };
        assert!(with(&|_| {}).is_ok());
        // A test window also in train.
        assert!(with(&|v| v["train"].as_array_mut().unwrap().push("USA_US101-2_1_T-1".into())).is_err());
        // A window tested by two folds.
        assert!(with(&|v| v["folds"][1]["test"].as_array_mut().unwrap().push("USA_US101-24_1_T-1".into())).is_err());
        // A fold window the split does not know.
        assert!(with(&|v| v["folds"][0]["test"].as_array_mut().unwrap().push("elsewhere".into())).is_err());
        assert!(with(&|v| v["format"] = "other/1".into()).is_err());
        assert!(with(&|v| v["extra"] = 1.into()).is_err());
        assert!(PinnedSplit::parse("{").is_err());
    }
}
