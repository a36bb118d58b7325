//! The model configuration: every size of the generator and discriminator in one
//! struct, saved with the weights in the model card.

use serde::{Deserialize, Serialize};

/// Distribution of the generator's latent noise `z_k`, drawn independently per step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseKind {
    /// Standard normal `N(0, I)`.
    #[default]
    Normal,
    /// Uniform on `[0, 1]`.
    Uniform,
}

/// Sizes of the conditional GAN (paper Section III-B and IV-B).
///
/// Generator: per step `concat(x_k, z_k)` -> LSTM(`lstm_hidden`) -> last output ->
/// `fc_layers - 1` hidden layers of `fc_width` with ReLU -> linear output of
/// `action_dim`. Discriminator: LSTM(`lstm_hidden`) over the states -> last output
/// concatenated with the action -> the same FC stack -> one logit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Number of state components per time step.
    pub state_dim: usize,
    /// Number of action components.
    pub action_dim: usize,
    /// Dimension of the latent noise per time step (16 toy, 128 vehicles).
    pub noise_dim: usize,
    /// History window length `T_h + 1` (states per condition, the current one included).
    pub history_len: usize,
    /// LSTM units (128 in the paper).
    pub lstm_hidden: usize,
    /// Width of the hidden fully connected layers (64 in the paper).
    pub fc_width: usize,
    /// Number of fully connected layers including the output layer (4 in the paper).
    pub fc_layers: usize,
    /// Noise distribution.
    pub noise: NoiseKind,
    /// Whether each step's input also carries the change of the state since
    /// the previous window position, scaled by `Normaliser::delta_std` (zero
    /// at the window's first position). Not in the paper: it hands the LSTM
    /// the small velocity changes it otherwise has to resolve as differences
    /// of large normalised values. Off for the paper's configuration.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub input_deltas: bool,
    /// Whether states are encoded by their logarithm and actions (increments
    /// of the state component with the same index) by their log-ratio
    /// `ln((s + a) / s)` before the affine normalisation (see
    /// `Normaliser::log_scale`). Not a size: it changes no weight shape, but a
    /// model is only usable with the encoding it was trained with. Not in the
    /// paper: for positive states such as populations it makes the network's
    /// error relative. Off for the paper's configuration.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub log_encoding: bool,
}

/// A configuration value that cannot build a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid model configuration: {0}")]
pub struct ConfigError(pub String);

impl ModelConfig {
    /// The paper's Lotka-Volterra sizes: state 2, action 2, noise 16, window 10.
    pub fn toy() -> Self {
        Self {
            state_dim: 2,
            action_dim: 2,
            noise_dim: 16,
            history_len: 10,
            lstm_hidden: 128,
            fc_width: 64,
            fc_layers: 4,
            noise: NoiseKind::Normal,
            input_deltas: false,
            log_encoding: false,
        }
    }

    /// The paper's vehicle sizes with the given state and action dimensions (noise 128).
    pub fn vehicle(state_dim: usize, action_dim: usize) -> Self {
        Self { state_dim, action_dim, noise_dim: 128, ..Self::toy() }
    }

    /// Checks that every size is usable; the largest accepted sizes keep a model
    /// far below a gigabyte so a hostile card cannot make us allocate without bound.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let checks: [(&str, usize, usize); 7] = [
            ("state_dim", self.state_dim, 4096),
            ("action_dim", self.action_dim, 4096),
            ("noise_dim", self.noise_dim, 4096),
            ("history_len", self.history_len, 1024),
            ("lstm_hidden", self.lstm_hidden, 4096),
            ("fc_width", self.fc_width, 4096),
            ("fc_layers", self.fc_layers, 32),
        ];
        for (name, value, max) in checks {
            if value == 0 {
                return Err(ConfigError(format!("{name} must be at least 1")));
            }
            if value > max {
                return Err(ConfigError(format!("{name} = {value} exceeds the limit {max}")));
            }
        }
        Ok(())
    }

    /// Width of one encoded state: the normalised state, then its change if
    /// `input_deltas` is on.
    pub fn encoded_state_dim(&self) -> usize {
        if self.input_deltas { 2 * self.state_dim } else { self.state_dim }
    }

    /// Input width of the generator's LSTM: encoded state plus noise.
    pub fn generator_input_dim(&self) -> usize {
        self.encoded_state_dim() + self.noise_dim
    }

    /// Input width of the discriminator's head: LSTM output plus action.
    pub fn discriminator_head_input_dim(&self) -> usize {
        self.lstm_hidden + self.action_dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid() {
        assert!(ModelConfig::toy().validate().is_ok());
        assert!(ModelConfig::vehicle(12, 7).validate().is_ok());
    }

    #[test]
    fn zero_and_huge_sizes_are_rejected() {
        let mut c = ModelConfig::toy();
        c.noise_dim = 0;
        assert!(c.validate().unwrap_err().0.contains("noise_dim"));
        let mut c = ModelConfig::toy();
        c.lstm_hidden = 1 << 20;
        assert!(c.validate().unwrap_err().0.contains("lstm_hidden"));
    }

    #[test]
    fn round_trips_through_json() {
        let c = ModelConfig { noise: NoiseKind::Uniform, ..ModelConfig::toy() };
        let text = serde_json::to_string(&c).unwrap();
        assert!(text.contains("\"uniform\""));
        let back: ModelConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back, c);
        // Cards of models without state-change inputs keep their old form.
        assert!(!text.contains("input_deltas"));
        let with = ModelConfig { input_deltas: true, ..c };
        let text = serde_json::to_string(&with).unwrap();
        assert_eq!(serde_json::from_str::<ModelConfig>(&text).unwrap().encoded_state_dim(), 4);
    }
}
