//! Which cross-validation fold a model was trained for, as a typed value.
//!
//! A model fine-tuned for fold K of N never saw fold K's test windows; the
//! cross-validation study scores it on those windows only. The fold is
//! recorded on the model card ([`super::ModelCard::fold`]) and compared
//! exactly: fold 1 of 5 is not fold 1 of 50.

use serde::{Deserialize, Serialize};

/// One fold of a cross-validation by window: the test side is fold `index`
/// (0-based) of `folds`. Written `K/N` (1-based) on the command line and in
/// prose; stored as `{"number": K, "count": N}` (1-based) in cards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "StoredFold", into = "StoredFold")]
pub struct CrossValidationFold {
    /// The test fold, 0-based.
    pub index: usize,
    /// Number of folds (at least 2).
    pub folds: usize,
}

impl CrossValidationFold {
    /// Fold `index` (0-based) of `folds`, if `folds >= 2` and `index < folds`.
    pub fn new(index: usize, folds: usize) -> Option<Self> {
        (folds >= 2 && index < folds).then_some(Self { index, folds })
    }

    /// The leakage guard of a cross-validation study: `Ok` only when a card
    /// records exactly this fold (`recorded`, its [`super::ModelCard::fold`]),
    /// so a model that saw this fold's test windows cannot be scored on them.
    /// Prose on the card is not consulted.
    pub fn check_recorded(self, recorded: Option<Self>) -> Result<(), FoldMismatch> {
        match recorded {
            Some(fold) if fold == self => Ok(()),
            Some(fold) => Err(FoldMismatch::OtherFold { expected: self, recorded: fold }),
            None => Err(FoldMismatch::Unrecorded { expected: self }),
        }
    }
}

/// Why a model may not be scored as the model of a fold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FoldMismatch {
    /// The card records another fold (or another fold count).
    #[error("it was trained for cross-validation fold {recorded}, not {expected}")]
    OtherFold {
        /// The fold it is given as.
        expected: CrossValidationFold,
        /// The fold its card records.
        recorded: CrossValidationFold,
    },
    /// The card records no fold (not trained with `--fold`, or written before
    /// cards recorded the fold).
    #[error("its card records no cross-validation fold (expected {expected})")]
    Unrecorded {
        /// The fold it is given as.
        expected: CrossValidationFold,
    },
}

/// The card's form of a fold: 1-based, as people count folds.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoredFold {
    /// The test fold, 1-based.
    number: usize,
    /// Number of folds.
    count: usize,
}

impl TryFrom<StoredFold> for CrossValidationFold {
    type Error = String;

    fn try_from(stored: StoredFold) -> Result<Self, Self::Error> {
        stored.number.checked_sub(1).and_then(|index| Self::new(index, stored.count)).ok_or_else(|| {
            format!("fold {} of {}: expected 1 <= number <= count and count >= 2", stored.number, stored.count)
        })
    }
}

impl From<CrossValidationFold> for StoredFold {
    fn from(fold: CrossValidationFold) -> Self {
        Self { number: fold.index + 1, count: fold.folds }
    }
}

impl std::str::FromStr for CrossValidationFold {
    type Err = String;

    /// Parses the 1-based form `K/N` (fold K of N), as the command line writes it.
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let parse = |part: &str| part.trim().parse::<usize>().ok();
        match text.split_once('/').map(|(k, n)| (parse(k), parse(n))) {
            Some((Some(k), Some(n))) if k >= 1 => Self::new(k - 1, n)
                .ok_or_else(|| format!("expected fold K/N with 1 <= K <= N and N >= 2, got '{text}'")),
            _ => Err(format!("expected fold K/N with 1 <= K <= N and N >= 2, got '{text}'")),
        }
    }
}

impl std::fmt::Display for CrossValidationFold {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index + 1, self.folds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folds_parse_one_based_and_refuse_what_is_not_a_fold() {
        let fold: CrossValidationFold = "2/5".parse().unwrap();
        assert_eq!(fold, CrossValidationFold { index: 1, folds: 5 });
        assert_eq!(fold.to_string(), "2/5");
        for bad in ["0/5", "6/5", "1/1", "5", "a/5", "1/", "-1/5"] {
            assert!(bad.parse::<CrossValidationFold>().is_err(), "{bad}");
        }
    }

    /// The leakage guard's old substring test let a model of fold 1/50 pass
    /// as fold 1/5 ("1/5" is a prefix of "1/50"); typed folds differ.
    #[test]
    fn fold_one_of_fifty_is_not_fold_one_of_five() {
        let five: CrossValidationFold = "1/5".parse().unwrap();
        let fifty: CrossValidationFold = "1/50".parse().unwrap();
        assert!(fifty.to_string().starts_with(&five.to_string()));
        assert_ne!(five, fifty);
        // The guard: a card recording fold 1/50 (whose prose names
        // "cross-validation fold 1/50", which contains "cross-validation fold
        // 1/5") is refused as the model of fold 1/5, and accepted as 1/50.
        assert_eq!(five.check_recorded(Some(fifty)), Err(FoldMismatch::OtherFold { expected: five, recorded: fifty }));
        assert_eq!(fifty.check_recorded(Some(fifty)), Ok(()));
        assert_eq!(five.check_recorded(None), Err(FoldMismatch::Unrecorded { expected: five }));
        let second: CrossValidationFold = "2/5".parse().unwrap();
        assert!(five.check_recorded(Some(second)).is_err());
    }

    #[test]
    fn cards_store_folds_one_based_and_refuse_bad_ones() {
        let fold = CrossValidationFold { index: 0, folds: 5 };
        let json = serde_json::to_string(&fold).unwrap();
        assert_eq!(json, r#"{"number":1,"count":5}"#);
        assert_eq!(serde_json::from_str::<CrossValidationFold>(&json).unwrap(), fold);
        for bad in [
            r#"{"number":0,"count":5}"#,
            r#"{"number":6,"count":5}"#,
            r#"{"number":1,"count":1}"#,
            r#"{"index":0,"folds":5}"#,
        ] {
            assert!(serde_json::from_str::<CrossValidationFold>(bad).is_err(), "{bad}");
        }
    }
}
