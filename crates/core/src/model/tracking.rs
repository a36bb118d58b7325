//! Tracking defaults of a model (`ModelCard.tracking`): the proposal settings that make the
//! model's mixture filter work when a scene gives only its sensor's noise.
//!
//! A generator's own sample spread is narrower than its error (it never saw the posterior
//! uncertainty of a tracked history, nor a process it was not trained on), so a filter that
//! uses it alone loses lock. The card therefore carries extra process noise per state
//! component, fitted on held-out data of the model's own system
//! (`gantrack-train tracking-defaults`), the particle count, the roughening constant and the
//! gate. The service applies them unless a scene's options override them. A storage format:
//! plain serde, no filter types (the tracking module turns it into filter options).

use serde::{Deserialize, Serialize};

/// How a state component is perturbed (mirrors the filter's state scales).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseKind {
    /// Additive, in the component's unit.
    Absolute,
    /// Multiplicative, log-normal (positive quantities).
    Relative,
    /// Never perturbed (flags).
    None,
}

/// Process noise of one state component.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ComponentNoiseSpec {
    /// How it acts.
    pub kind: NoiseKind,
    /// Standard deviation per time step (relative: in log space).
    pub std: f64,
}

/// How the defaults were obtained (for readers of the card).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingFit {
    /// The data the fit saw (never the data a report measures on).
    pub data: String,
    /// The criterion and what was chosen.
    pub method: String,
    /// Candidate scales of the process noise and their validation scores.
    pub candidates: Vec<FitCandidate>,
    /// The gantrack version that fitted them.
    pub crate_version: String,
}

/// One candidate of the fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitCandidate {
    /// Multiplier of the one-step process-noise shape.
    pub scale: f64,
    /// Mean log evidence per measurement on the validation scenes (higher is better).
    pub log_evidence: f64,
    /// Validation RMSE of the posterior mean.
    pub rmse: f64,
    /// Validation coverage of the 90 % posterior interval.
    pub coverage90: f64,
    /// Validation scenes on which the filter failed (the metrics cover the others; a candidate
    /// with failures is never chosen).
    #[serde(default)]
    pub failed_scenes: usize,
}

/// The defaults themselves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingDefaults {
    /// Particles of a scene that asks for none.
    pub particles: usize,
    /// Extra process noise per state component (one entry per component).
    pub process_noise: Vec<ComponentNoiseSpec>,
    /// Roughening constant `K` after resampling (0 = off).
    pub roughening: f64,
    /// Level of the chi-square outlier gate (0 = no gate).
    pub gate_level: f64,
    /// Consecutive rejected measurements after which the filter re-acquires.
    pub reacquire_after: usize,
    /// Draw measured components with additive process noise from their posterior given the
    /// measurement (the filter's guided proposal); off when absent.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub guided: bool,
    /// How they were fitted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<TrackingFit>,
}

impl TrackingDefaults {
    /// Checks the values for a state of `state_dim` components.
    pub fn validate(&self, state_dim: usize) -> Result<(), String> {
        if self.particles == 0 {
            return Err("tracking.particles must be positive".into());
        }
        if self.process_noise.len() != state_dim {
            return Err(format!(
                "tracking.process_noise has {} entries for {state_dim} state components",
                self.process_noise.len()
            ));
        }
        if let Some(i) = self.process_noise.iter().position(|c| !(c.std.is_finite() && c.std >= 0.0)) {
            return Err(format!("tracking.process_noise[{i}].std must be finite and >= 0"));
        }
        if !(self.roughening.is_finite() && self.roughening >= 0.0) {
            return Err("tracking.roughening must be finite and >= 0".into());
        }
        if !(self.gate_level == 0.0 || (self.gate_level > 0.0 && self.gate_level < 1.0)) {
            return Err(format!("tracking.gate_level {} is not 0 or in (0, 1)", self.gate_level));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_validate() {
        let d = TrackingDefaults {
            particles: 100,
            process_noise: vec![
                ComponentNoiseSpec { kind: NoiseKind::Relative, std: 0.03 },
                ComponentNoiseSpec { kind: NoiseKind::None, std: 0.0 },
            ],
            roughening: 0.2,
            gate_level: 0.999,
            reacquire_after: 5,
            guided: false,
            fit: None,
        };
        let text = serde_json::to_string(&d).unwrap();
        assert!(text.contains("\"relative\"") && !text.contains("fit"), "{text}");
        assert_eq!(serde_json::from_str::<TrackingDefaults>(&text).unwrap(), d);
        assert!(d.validate(2).is_ok());
        assert!(d.validate(3).is_err());
        assert!(TrackingDefaults { gate_level: 1.0, ..d.clone() }.validate(2).is_err());
        assert!(TrackingDefaults { particles: 0, ..d.clone() }.validate(2).is_err());
        let mut bad = d;
        bad.process_noise[0].std = f64::NAN;
        assert!(bad.validate(2).is_err());
    }
}
