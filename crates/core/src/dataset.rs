//! Windowed training data: a history window of states and the action that follows it.

use serde::{Deserialize, Serialize};

/// Training or evaluation examples for a next-action model.
///
/// Example `i` is the history window `histories[i*H*S .. (i+1)*H*S]` (oldest state
/// first, `H = history_len`, `S = state_dim`) and the action taken at the last
/// state of the window, `actions[i*A .. (i+1)*A]`. All values are physical units;
/// normalisation is the model's business.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct WindowedDataset {
    /// Number of state components `S`.
    pub state_dim: usize,
    /// Number of action components `A`.
    pub action_dim: usize,
    /// Window length `H` (states per example, the current one included).
    pub history_len: usize,
    /// `[N, H, S]` row-major.
    pub histories: Vec<f32>,
    /// `[N, A]` row-major.
    pub actions: Vec<f32>,
    /// Relative probability of drawing each example into a training batch
    /// (empty: uniform), e.g. to show rare manoeuvres more often.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub weights: Vec<f32>,
}

impl WindowedDataset {
    /// An empty dataset with the given sizes.
    pub fn new(state_dim: usize, action_dim: usize, history_len: usize) -> Self {
        Self { state_dim, action_dim, history_len, histories: Vec::new(), actions: Vec::new(), weights: Vec::new() }
    }

    /// Number of examples.
    pub fn len(&self) -> usize {
        self.actions.len().checked_div(self.action_dim).unwrap_or(0)
    }

    /// True when there are no examples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends one example. `history` has `H*S` values, `action` has `A`.
    pub fn push(&mut self, history: &[f32], action: &[f32]) {
        debug_assert_eq!(history.len(), self.history_len * self.state_dim);
        debug_assert_eq!(action.len(), self.action_dim);
        self.histories.extend_from_slice(history);
        self.actions.extend_from_slice(action);
    }

    /// The history window of example `i`.
    pub fn history(&self, i: usize) -> &[f32] {
        let n = self.history_len * self.state_dim;
        &self.histories[i * n..(i + 1) * n]
    }

    /// Why this data set cannot train a model of sizes `(state_dim,
    /// action_dim, history_len)`, if it cannot: other sizes, no examples, a
    /// history buffer of the wrong length, non-finite values or unusable
    /// sampling weights. `None`: it can.
    pub fn problem_for(&self, state_dim: usize, action_dim: usize, history_len: usize) -> Option<String> {
        if (self.state_dim, self.action_dim, self.history_len) != (state_dim, action_dim, history_len) {
            return Some(format!(
                "sizes state/action/history {}/{}/{} do not match the model's {state_dim}/{action_dim}/{history_len}",
                self.state_dim, self.action_dim, self.history_len
            ));
        }
        if self.is_empty() {
            return Some("no examples".into());
        }
        if self.histories.len() != self.len() * self.history_len * self.state_dim {
            return Some("history buffer length does not match the action count".into());
        }
        if self.histories.iter().chain(&self.actions).any(|v| !v.is_finite()) {
            return Some("contains non-finite values".into());
        }
        self.weights_problem()
    }

    /// Why the sampling weights cannot be used, if they cannot (`None` when
    /// they are empty or valid: one finite non-negative weight per example,
    /// not all zero).
    pub fn weights_problem(&self) -> Option<String> {
        if self.weights.is_empty() {
            return None;
        }
        if self.weights.len() != self.len() {
            return Some(format!("{} sampling weights for {} examples", self.weights.len(), self.len()));
        }
        if self.weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Some("sampling weights must be finite and non-negative".into());
        }
        if !self.weights.iter().any(|w| *w > 0.0) {
            return Some("sampling weights are all zero".into());
        }
        None
    }

    /// The action of example `i`.
    pub fn action(&self, i: usize) -> &[f32] {
        &self.actions[i * self.action_dim..(i + 1) * self.action_dim]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_weights_are_checked() {
        let mut data = WindowedDataset::new(1, 1, 1);
        data.push(&[1.0], &[2.0]);
        data.push(&[3.0], &[4.0]);
        assert_eq!(data.weights_problem(), None);
        data.weights = vec![1.0, 3.0];
        assert_eq!(data.weights_problem(), None);
        for bad in [vec![1.0], vec![0.0, 0.0], vec![1.0, -1.0], vec![1.0, f32::NAN]] {
            data.weights = bad;
            assert!(data.weights_problem().is_some(), "{:?}", data.weights);
        }
    }

    #[test]
    fn a_data_set_that_cannot_train_the_model_says_why() {
        let mut data = WindowedDataset::new(1, 1, 1);
        assert_eq!(data.problem_for(1, 1, 1).as_deref(), Some("no examples"));
        data.push(&[1.0], &[2.0]);
        assert_eq!(data.problem_for(1, 1, 1), None);
        assert!(data.problem_for(2, 1, 1).is_some_and(|m| m.contains("2/1/1")));
        data.actions[0] = f32::INFINITY;
        assert_eq!(data.problem_for(1, 1, 1).as_deref(), Some("contains non-finite values"));
        data.actions[0] = 2.0;
        data.histories.push(0.0);
        assert!(data.problem_for(1, 1, 1).is_some_and(|m| m.contains("history buffer")));
        data.histories.pop();
        data.weights = vec![0.0];
        assert!(data.problem_for(1, 1, 1).is_some_and(|m| m.contains("all zero")));
    }
}
