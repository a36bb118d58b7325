//! Dynamic systems: what a state and an action are, and how an action moves a state.
//!
//! A system knows nothing about networks. The rollout engine, the trainer's data
//! generation and the tracking filter all go through [`DynamicSystem`].

pub mod highway;
pub mod lotka_volterra;
pub mod pedestrian;

/// A discrete-time multi-agent system whose next state follows from the current
/// state and an action: `s_{t+1} = update(s_t, a_t)`.
///
/// States and actions are flat `f32` slices in physical units, laid out as the
/// system documents (agents first, then their features).
pub trait DynamicSystem: Send + Sync {
    /// Short machine-readable name, recorded in model cards (e.g. `"lotka-volterra"`).
    fn name(&self) -> &str;
    /// Number of state components.
    fn state_dim(&self) -> usize;
    /// Number of action components.
    fn action_dim(&self) -> usize;
    /// Sample period in seconds (or the system's time unit).
    fn sample_period(&self) -> f64;
    /// Writes `update(state, action)` into `next`. All three slices have the
    /// documented lengths; callers check them.
    fn apply_action(&self, state: &[f32], action: &[f32], next: &mut [f32]);

    /// For each action component, the state component whose current value it
    /// continues (an absolute next velocity continues the current velocity), or
    /// `None`. Models normalise such components relative to that state value, so
    /// a network learns the small change rather than the large absolute value.
    /// The default is all `None` (actions that are already increments).
    fn action_reference(&self) -> Vec<Option<usize>> {
        vec![None; self.action_dim()]
    }
}

/// Which system a model was trained on and with what constants: stored in
/// model cards and checkpoints, and turned back into a system by [`build_system`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SystemSpec {
    /// System kind, e.g. `"lotka-volterra"` or `"highway"`.
    pub kind: String,
    /// The system's settings as JSON (its own settings struct).
    pub settings: serde_json::Value,
}

/// The system kind could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SystemError {
    /// No such kind.
    #[error("unknown system kind '{0}' (known: lotka-volterra, highway, pedestrian)")]
    UnknownKind(String),
    /// The settings do not parse or are invalid.
    #[error("invalid settings for system '{kind}': {reason}")]
    InvalidSettings {
        /// The kind.
        kind: String,
        /// What is wrong.
        reason: String,
    },
}

impl SystemSpec {
    /// The spec of a Lotka-Volterra system.
    pub fn lotka_volterra(settings: &lotka_volterra::LvSettings) -> Self {
        Self { kind: "lotka-volterra".into(), settings: serde_json::to_value(settings).unwrap_or_default() }
    }

    /// The spec of the six-car highway scene system.
    pub fn highway(settings: &highway::scenes::HighwaySceneSettings) -> Self {
        Self { kind: "highway".into(), settings: serde_json::to_value(settings).unwrap_or_default() }
    }

    /// The spec of the pedestrian scene system (an ego and its nearest neighbours).
    pub fn pedestrian(settings: &pedestrian::scene::PedestrianSceneSettings) -> Self {
        Self { kind: "pedestrian".into(), settings: serde_json::to_value(settings).unwrap_or_default() }
    }
}

/// Builds the system a spec describes.
pub fn build_system(spec: &SystemSpec) -> Result<Box<dyn DynamicSystem>, SystemError> {
    let invalid = |reason: String| SystemError::InvalidSettings { kind: spec.kind.clone(), reason };
    match spec.kind.as_str() {
        "lotka-volterra" => {
            let settings: lotka_volterra::LvSettings =
                serde_json::from_value(spec.settings.clone()).map_err(|e| invalid(e.to_string()))?;
            settings.validate().map_err(invalid)?;
            Ok(Box::new(lotka_volterra::LotkaVolterra { settings }))
        }
        "highway" => {
            let settings: highway::scenes::HighwaySceneSettings =
                serde_json::from_value(spec.settings.clone()).map_err(|e| invalid(e.to_string()))?;
            Ok(Box::new(highway::scenes::HighwayScene::from_settings(&settings).map_err(invalid)?))
        }
        "pedestrian" => {
            let settings: pedestrian::scene::PedestrianSceneSettings =
                serde_json::from_value(spec.settings.clone()).map_err(|e| invalid(e.to_string()))?;
            Ok(Box::new(pedestrian::scene::PedestrianScene::from_settings(&settings).map_err(invalid)?))
        }
        other => Err(SystemError::UnknownKind(other.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use highway::scenes::{ACTION_DIM, HighwaySceneSettings, STATE_DIM, STEP_PERIOD_S};

    #[test]
    fn highway_spec_round_trips_through_json_and_builds_the_scene() {
        let spec = SystemSpec::highway(&HighwaySceneSettings::default());
        let text = serde_json::to_string(&spec).unwrap();
        let back: SystemSpec = serde_json::from_str(&text).unwrap();
        assert_eq!(back, spec);
        let system = build_system(&back).unwrap();
        assert_eq!((system.state_dim(), system.action_dim()), (STATE_DIM, ACTION_DIM));
        assert_eq!(system.sample_period(), STEP_PERIOD_S);
    }

    #[test]
    fn pedestrian_spec_builds_the_scene_and_refuses_bad_settings() {
        use pedestrian::scene::PedestrianSceneSettings;
        let system = build_system(&SystemSpec::pedestrian(&PedestrianSceneSettings::default())).unwrap();
        assert_eq!((system.state_dim(), system.action_dim(), system.sample_period()), (22, 10, 0.4));
        let bad = SystemSpec::pedestrian(&PedestrianSceneSettings { neighbours: 0, ..Default::default() });
        assert!(matches!(build_system(&bad), Err(SystemError::InvalidSettings { .. })));
    }

    #[test]
    fn highway_spec_with_bad_settings_is_rejected() {
        let spec = SystemSpec::highway(&HighwaySceneSettings { step_period_s: 0.1 });
        assert!(matches!(build_system(&spec), Err(SystemError::InvalidSettings { .. })));
        let spec = SystemSpec { kind: "highway".into(), settings: serde_json::json!({"step": 1}) };
        assert!(matches!(build_system(&spec), Err(SystemError::InvalidSettings { .. })));
        let spec = SystemSpec { kind: "boat".into(), settings: serde_json::Value::Null };
        assert!(matches!(build_system(&spec), Err(SystemError::UnknownKind(_))));
    }
}
