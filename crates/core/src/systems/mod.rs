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

    /// The agents whose components make up the state: who is who in requests
    /// and responses. Their `state_indices` partition `0..state_dim()`. The
    /// default is one agent `agent` owning every component (`s0`, `s1`, ...).
    fn agents(&self) -> Vec<Agent> {
        single_agent(self.state_dim())
    }

    /// Where each state component can physically be (a population is positive,
    /// a presence flag 0 or 1). The service refuses histories outside it and
    /// measurements far outside it. The default is any finite value everywhere.
    fn state_domains(&self) -> Vec<ValueDomain> {
        vec![ValueDomain::Real; self.state_dim()]
    }
}

/// One agent `agent` owning every one of `state_dim` components (`s0`, `s1`, ...):
/// the agents of a system that names none.
pub fn single_agent(state_dim: usize) -> Vec<Agent> {
    vec![Agent {
        id: "agent".into(),
        components: (0..state_dim).map(|i| format!("s{i}")).collect(),
        state_indices: (0..state_dim).collect(),
    }]
}

/// One agent of a system: its id and which state components are its own.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Agent {
    /// Id used in requests (e.g. `prey`, `leader`).
    pub id: String,
    /// Component names, in value order.
    pub components: Vec<String>,
    /// Index of each component in the full state.
    pub state_indices: Vec<usize>,
}

/// The physically possible values of one state component.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ValueDomain {
    /// Any finite value.
    Real,
    /// Greater than zero.
    Positive,
    /// Between `min` and `max`, both included.
    Interval {
        /// Smallest value.
        min: f64,
        /// Largest value.
        max: f64,
    },
    /// Exactly 0 or 1 (a flag).
    Flag,
}

impl ValueDomain {
    /// Whether `v` lies in the domain.
    pub fn contains(self, v: f64) -> bool {
        match self {
            ValueDomain::Real => v.is_finite(),
            ValueDomain::Positive => v.is_finite() && v > 0.0,
            ValueDomain::Interval { min, max } => v >= min && v <= max,
            ValueDomain::Flag => v == 0.0 || v == 1.0,
        }
    }

    /// How far `v` lies outside the domain (0 inside and on an open boundary).
    pub fn distance(self, v: f64) -> f64 {
        match self {
            ValueDomain::Real => 0.0,
            ValueDomain::Positive => (-v).max(0.0),
            ValueDomain::Interval { min, max } => (min - v).max(v - max).max(0.0),
            ValueDomain::Flag => v.abs().min((v - 1.0).abs()),
        }
    }

    /// The possible value nearest to `v` (`v` itself inside the domain): a
    /// non-positive value of a positive component becomes the smallest positive
    /// `f32`, an interval clamps, a flag rounds to 0 or 1; a non-finite `v` stays.
    pub fn nearest(self, v: f64) -> f64 {
        if self.contains(v) || !v.is_finite() {
            return v;
        }
        match self {
            ValueDomain::Real => v,
            ValueDomain::Positive => f64::from(f32::MIN_POSITIVE),
            ValueDomain::Interval { min, max } => v.clamp(min, max),
            ValueDomain::Flag => {
                if v < 0.5 {
                    0.0
                } else {
                    1.0
                }
            }
        }
    }

    /// The domain in words, for error messages ("must be positive").
    pub fn describe(self) -> String {
        match self {
            ValueDomain::Real => "must be finite".into(),
            ValueDomain::Positive => "must be positive".into(),
            ValueDomain::Interval { min, max } => format!("must be in [{min}, {max}]"),
            ValueDomain::Flag => "must be 0 or 1".into(),
        }
    }
}

/// Which system a model was trained on and with what constants: stored in
/// model cards and checkpoints, and turned back into a system by [`build_system`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SystemSpec {
    /// System kind, e.g. `"lotka-volterra"` or `"highway"` (each system's `KIND`).
    pub kind: String,
    /// The system's settings as JSON (its own settings struct).
    pub settings: serde_json::Value,
}

/// The system kind could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SystemError {
    /// No such kind.
    #[error("unknown system kind '{0}' (known: {known})", known = KINDS.join(", "))]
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
        Self { kind: lotka_volterra::KIND.into(), settings: serde_json::to_value(settings).unwrap_or_default() }
    }

    /// The spec of the six-car highway scene system.
    pub fn highway(settings: &highway::HighwaySceneSettings) -> Self {
        Self { kind: highway::KIND.into(), settings: serde_json::to_value(settings).unwrap_or_default() }
    }

    /// The spec of the pedestrian scene system (an ego and its nearest neighbours).
    pub fn pedestrian(settings: &pedestrian::PedestrianSceneSettings) -> Self {
        Self { kind: pedestrian::KIND.into(), settings: serde_json::to_value(settings).unwrap_or_default() }
    }
}

/// Every system kind the registry builds.
pub const KINDS: [&str; 3] = [lotka_volterra::KIND, highway::KIND, pedestrian::KIND];

/// Builds the system a spec describes: the registry, the one place that maps a
/// kind to its system.
pub fn build_system(spec: &SystemSpec) -> Result<Box<dyn DynamicSystem>, SystemError> {
    let invalid = |reason: String| SystemError::InvalidSettings { kind: spec.kind.clone(), reason };
    match spec.kind.as_str() {
        lotka_volterra::KIND => {
            let settings: lotka_volterra::LvSettings =
                serde_json::from_value(spec.settings.clone()).map_err(|e| invalid(e.to_string()))?;
            settings.validate().map_err(invalid)?;
            Ok(Box::new(lotka_volterra::LotkaVolterra { settings }))
        }
        highway::KIND => {
            let settings: highway::HighwaySceneSettings =
                serde_json::from_value(spec.settings.clone()).map_err(|e| invalid(e.to_string()))?;
            Ok(Box::new(highway::HighwayScene::from_settings(&settings).map_err(invalid)?))
        }
        pedestrian::KIND => {
            let settings: pedestrian::PedestrianSceneSettings =
                serde_json::from_value(spec.settings.clone()).map_err(|e| invalid(e.to_string()))?;
            Ok(Box::new(pedestrian::PedestrianScene::from_settings(&settings).map_err(invalid)?))
        }
        other => Err(SystemError::UnknownKind(other.to_string())),
    }
}

/// The frame a system's raw-detection scenes take (the service builds the
/// system's layout from detections in it): the registry maps the kind, so the
/// service never matches on kind strings.
#[derive(Debug, Clone, PartialEq)]
pub enum DetectionFrameKind {
    /// Road coordinates along a reference line (the six-car highway scene).
    Road,
    /// World metres in a plane (the pedestrian scene, with its settings).
    World(pedestrian::PedestrianScene),
    /// The system has no detection scenes.
    Unsupported,
}

/// Which detection scenes a spec's system takes (see [`DetectionFrameKind`]).
pub fn detection_frame(spec: &SystemSpec) -> Result<DetectionFrameKind, SystemError> {
    let invalid = |reason: String| SystemError::InvalidSettings { kind: spec.kind.clone(), reason };
    match spec.kind.as_str() {
        highway::KIND => Ok(DetectionFrameKind::Road),
        pedestrian::KIND => {
            let settings: pedestrian::PedestrianSceneSettings =
                serde_json::from_value(spec.settings.clone()).map_err(|e| invalid(e.to_string()))?;
            Ok(DetectionFrameKind::World(pedestrian::PedestrianScene::from_settings(&settings).map_err(invalid)?))
        }
        lotka_volterra::KIND => Ok(DetectionFrameKind::Unsupported),
        other => Err(SystemError::UnknownKind(other.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use highway::{ACTION_DIM, HighwaySceneSettings, STATE_DIM, STEP_PERIOD_S};

    #[test]
    fn nearest_moves_a_value_into_its_domain_and_keeps_one_inside() {
        let positive = ValueDomain::Positive;
        assert_eq!(positive.nearest(0.3), 0.3);
        let p = positive.nearest(-0.03);
        assert!(positive.contains(p) && (p as f32) > 0.0 && p < 1e-30, "{p}");
        let interval = ValueDomain::Interval { min: -1.0, max: 100.0 };
        assert_eq!((interval.nearest(-1.5), interval.nearest(101.0), interval.nearest(5.0)), (-1.0, 100.0, 5.0));
        assert_eq!((ValueDomain::Flag.nearest(0.2), ValueDomain::Flag.nearest(0.9)), (0.0, 1.0));
        assert_eq!(ValueDomain::Real.nearest(-7.0), -7.0);
        assert!(positive.nearest(f64::NAN).is_nan());
    }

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
    fn value_domains_contain_and_measure_distances() {
        assert!(ValueDomain::Positive.contains(0.1) && !ValueDomain::Positive.contains(0.0));
        assert_eq!(ValueDomain::Positive.distance(-0.5), 0.5);
        assert_eq!(ValueDomain::Positive.distance(0.0), 0.0);
        let speed = ValueDomain::Interval { min: 0.0, max: 100.0 };
        assert!(speed.contains(0.0) && speed.contains(100.0) && !speed.contains(100.5));
        assert_eq!((speed.distance(-2.0), speed.distance(101.0), speed.distance(50.0)), (2.0, 1.0, 0.0));
        assert!(ValueDomain::Flag.contains(1.0) && !ValueDomain::Flag.contains(0.5));
        assert!((ValueDomain::Flag.distance(0.9) - 0.1).abs() < 1e-12);
        assert!(ValueDomain::Real.contains(-1e30) && !ValueDomain::Real.contains(f64::NAN));
        let lv = build_system(&SystemSpec::lotka_volterra(&lotka_volterra::LvSettings::default())).unwrap();
        assert_eq!(lv.state_domains(), vec![ValueDomain::Positive; 2]);
        let hw = build_system(&SystemSpec::highway(&HighwaySceneSettings::default())).unwrap();
        let domains = hw.state_domains();
        assert_eq!(domains.len(), STATE_DIM);
        assert_eq!(domains[highway::STATE_PRESENT[0]], ValueDomain::Flag);
        assert!(!domains[highway::STATE_CENTRE_VELOCITY].contains(-5.0));
    }

    #[test]
    fn pedestrian_spec_builds_the_scene_and_refuses_bad_settings() {
        use pedestrian::PedestrianSceneSettings;
        let system = build_system(&SystemSpec::pedestrian(&PedestrianSceneSettings::default())).unwrap();
        assert_eq!((system.state_dim(), system.action_dim(), system.sample_period()), (22, 10, 0.4));
        let bad = SystemSpec::pedestrian(&PedestrianSceneSettings { neighbours: 0, ..Default::default() });
        assert!(matches!(build_system(&bad), Err(SystemError::InvalidSettings { .. })));
    }

    #[test]
    fn highway_spec_with_bad_settings_is_rejected() {
        let spec = SystemSpec::highway(&HighwaySceneSettings { step_period_s: 0.1 });
        assert!(matches!(build_system(&spec), Err(SystemError::InvalidSettings { .. })));
        let spec = SystemSpec { kind: highway::KIND.into(), settings: serde_json::json!({"step": 1}) };
        assert!(matches!(build_system(&spec), Err(SystemError::InvalidSettings { .. })));
        let spec = SystemSpec { kind: "boat".into(), settings: serde_json::Value::Null };
        assert!(matches!(build_system(&spec), Err(SystemError::UnknownKind(_))));
        assert!(build_system(&spec).err().unwrap().to_string().contains("lotka-volterra, highway, pedestrian"));
    }

    /// Every registered system's agents partition its state components.
    #[test]
    fn agents_partition_the_state() {
        let specs = [
            SystemSpec::lotka_volterra(&lotka_volterra::LvSettings::default()),
            SystemSpec::highway(&HighwaySceneSettings::default()),
            SystemSpec::pedestrian(&pedestrian::PedestrianSceneSettings::default()),
        ];
        for spec in specs {
            let system = build_system(&spec).unwrap();
            let mut seen = vec![0; system.state_dim()];
            for a in system.agents() {
                assert_eq!(a.components.len(), a.state_indices.len());
                for &i in &a.state_indices {
                    seen[i] += 1;
                }
            }
            assert!(seen.iter().all(|&c| c == 1), "{}: {seen:?}", spec.kind);
        }
    }
}
