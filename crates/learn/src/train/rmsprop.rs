//! RMSProp, written here because candle-nn 0.11 has none and candle-optimisers
//! pins candle 0.10.
//!
//! Two semantics: TensorFlow 1's `RMSPropOptimizer` (the default; decay 0.9,
//! epsilon 1e-10 inside the square root, mean-square slot initialised to 1),
//! which TF1-era GAN code such as the consensus-optimisation experiments used,
//! and PyTorch's `torch.optim.RMSprop` defaults (alpha 0.99, epsilon 1e-8 added
//! outside the square root, slot initialised to 0). PyTorch's zero slot makes
//! the first steps about `lr / sqrt(1 - alpha) = 10 lr` per weight whatever the
//! gradient, which killed the discriminator at lr 0.01 in the reference runs.

use serde::{Deserialize, Serialize};

/// Which RMSProp definition to follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RmsPropKind {
    /// TensorFlow 1 semantics (default).
    #[default]
    Tf1,
    /// PyTorch semantics.
    Torch,
}

impl std::str::FromStr for RmsPropKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "tf1" => Ok(Self::Tf1),
            "torch" => Ok(Self::Torch),
            other => Err(format!("unknown optimiser '{other}' (expected tf1 or torch)")),
        }
    }
}

/// RMSProp hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RmsPropConfig {
    /// Semantics.
    pub kind: RmsPropKind,
    /// Learning rate.
    pub learning_rate: f32,
    /// Decay of the mean square (TF `decay`, PyTorch `alpha`).
    pub decay: f32,
    /// Epsilon (inside the square root for TF1, outside for PyTorch).
    pub epsilon: f32,
}

impl RmsPropConfig {
    /// The defaults of the given semantics with learning rate `lr`.
    pub fn new(kind: RmsPropKind, learning_rate: f32) -> Self {
        match kind {
            RmsPropKind::Tf1 => Self { kind, learning_rate, decay: 0.9, epsilon: 1e-10 },
            RmsPropKind::Torch => Self { kind, learning_rate, decay: 0.99, epsilon: 1e-8 },
        }
    }

    fn initial_mean_square(&self) -> f32 {
        match self.kind {
            RmsPropKind::Tf1 => 1.0,
            RmsPropKind::Torch => 0.0,
        }
    }
}

/// RMSProp state for one network: one mean-square slot per parameter tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct RmsProp {
    /// Hyper-parameters.
    pub config: RmsPropConfig,
    /// Mean-square slots, in parameter order.
    pub slots: Vec<Vec<f32>>,
}

impl RmsProp {
    /// Fresh state for parameters of the given sizes.
    pub fn new(config: RmsPropConfig, sizes: &[usize]) -> Self {
        let init = config.initial_mean_square();
        Self { config, slots: sizes.iter().map(|&n| vec![init; n]).collect() }
    }

    /// Descends along `directions` (same layout as `params`), updating `params` in place.
    pub fn step(&mut self, params: &mut [Vec<f32>], directions: &[Vec<f32>]) {
        let RmsPropConfig { kind, learning_rate: lr, decay, epsilon } = self.config;
        for ((p, g), ms) in params.iter_mut().zip(directions).zip(self.slots.iter_mut()) {
            for ((p, &g), ms) in p.iter_mut().zip(g).zip(ms.iter_mut()) {
                *ms = decay * *ms + (1.0 - decay) * g * g;
                let denom = match kind {
                    RmsPropKind::Tf1 => (*ms + epsilon).sqrt(),
                    RmsPropKind::Torch => ms.sqrt() + epsilon,
                };
                *p -= lr * g / denom;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tf1_first_step_matches_hand_computation() {
        let mut opt = RmsProp::new(RmsPropConfig::new(RmsPropKind::Tf1, 0.01), &[2]);
        let mut p = vec![vec![1.0f32, -1.0]];
        opt.step(&mut p, &[vec![2.0, 0.0]]);
        // ms = 0.9 * 1 + 0.1 * 4 = 1.3; p = 1 - 0.01 * 2 / sqrt(1.3)
        assert!((p[0][0] - (1.0 - 0.02 / 1.3f32.sqrt())).abs() < 1e-7);
        assert_eq!(p[0][1], -1.0);
        assert!((opt.slots[0][0] - 1.3).abs() < 1e-6);
        assert!((opt.slots[0][1] - 0.9).abs() < 1e-6);
    }

    #[test]
    fn torch_first_step_is_about_ten_learning_rates() {
        let mut opt = RmsProp::new(RmsPropConfig::new(RmsPropKind::Torch, 0.001), &[1]);
        let mut p = vec![vec![0.0f32]];
        opt.step(&mut p, &[vec![1e-3]]);
        // ms = 0.01 g^2: the step is lr * g / (0.1 |g|) = 10 lr whatever g is.
        assert!((p[0][0] + 0.01).abs() < 1e-5, "{}", p[0][0]);
    }

    #[test]
    fn parses_kind_names() {
        assert_eq!("tf1".parse::<RmsPropKind>(), Ok(RmsPropKind::Tf1));
        assert!("adam".parse::<RmsPropKind>().is_err());
    }
}
