//! Which recordings (for the highway model: real US-101 windows) a model's
//! training data came from, as a typed value on its card.
//!
//! A study that scores a model on some test windows must not score it on a
//! window it was trained or selected on; [`DataWindows::check_unseen`] is that
//! guard. Cards name the windows themselves, so the guard does not depend on
//! how a split is computed today.

use serde::{Deserialize, Serialize};

/// The recordings of each side of the data a model was trained with; only
/// recordings that held examples are listed.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataWindows {
    /// Recordings the model was trained on.
    pub train: Vec<String>,
    /// Recordings its snapshot (or settings) were selected on.
    pub validation: Vec<String>,
    /// Recordings its training held out as test.
    pub test: Vec<String>,
}

/// A model was trained or selected on windows it is about to be scored on.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("it was trained or selected on test windows: {}", windows.join(", "))]
pub struct WindowLeak {
    /// The test windows it saw in training or selection.
    pub windows: Vec<String>,
}

impl DataWindows {
    /// `Ok` when none of the `test_windows` is a training or validation
    /// recording of the card.
    pub fn check_unseen(&self, test_windows: &[String]) -> Result<(), WindowLeak> {
        let windows: Vec<String> =
            test_windows.iter().filter(|w| self.train.contains(w) || self.validation.contains(w)).cloned().collect();
        if windows.is_empty() { Ok(()) } else { Err(WindowLeak { windows }) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_test_window_seen_in_training_or_selection_is_a_leak() {
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let card = DataWindows { train: s(&["a", "b"]), validation: s(&["c"]), test: s(&["d"]) };
        assert!(card.check_unseen(&s(&["d"])).is_ok());
        assert!(card.check_unseen(&s(&[])).is_ok());
        assert_eq!(card.check_unseen(&s(&["d", "b"])).unwrap_err().windows, s(&["b"]));
        assert_eq!(card.check_unseen(&s(&["c"])).unwrap_err().windows, s(&["c"]));
    }
}
