//! How a model's flat state vector splits into named agents: the service speaks
//! of agents ("prey", "leader", ...) with a few components each, the networks
//! and the filter of one flat state.
//!
//! Invariant: the agents of a layout partition the state components (every index
//! belongs to exactly one agent), so per-agent values can be scattered into and
//! gathered from a full state without gaps.

pub use gantrack_core::systems::Agent;
use gantrack_core::systems::{DynamicSystem, ValueDomain};

/// The agents of a model, in state order of their first component.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentLayout {
    agents: Vec<Agent>,
    state_components: Vec<String>,
    domains: Vec<ValueDomain>,
}

impl AgentLayout {
    /// The layout of a system: its own agents (`DynamicSystem::agents`) and
    /// the physically possible values of each state component
    /// (`DynamicSystem::state_domains`).
    pub fn for_system(system: &dyn DynamicSystem) -> Self {
        Self::new(system.agents(), system.state_dim()).with_domains(system.state_domains())
    }

    /// The layout of these agents over `state_dim` components, every value
    /// allowed (indices past the state are ignored; the registry's test checks
    /// every system's agents partition its state).
    pub fn new(agents: Vec<Agent>, state_dim: usize) -> Self {
        let mut state_components = vec![String::new(); state_dim];
        for agent in &agents {
            for (name, &i) in agent.components.iter().zip(&agent.state_indices) {
                if let Some(slot) = state_components.get_mut(i) {
                    *slot = format!("{}.{name}", agent.id);
                }
            }
        }
        let domains = vec![ValueDomain::Real; state_dim];
        Self { agents, state_components, domains }
    }

    /// The same layout with the physically possible values of each state
    /// component (the system's `DynamicSystem::state_domains`);
    /// a list of the wrong length is ignored.
    pub fn with_domains(self, domains: Vec<ValueDomain>) -> Self {
        if domains.len() == self.state_components.len() { Self { domains, ..self } } else { self }
    }

    /// The same layout for a model that takes positive states only (its
    /// normalisation is logarithmic): every component that could be anything
    /// must then be positive, so histories with a value at or below zero are
    /// refused instead of being encoded at the log floor.
    pub fn with_positive_states(mut self, positive_states: bool) -> Self {
        if positive_states {
            for d in &mut self.domains {
                if *d == ValueDomain::Real {
                    *d = ValueDomain::Positive;
                }
            }
        }
        self
    }

    /// The physically possible values of state component `i`.
    pub fn domain(&self, i: usize) -> ValueDomain {
        self.domains.get(i).copied().unwrap_or(ValueDomain::Real)
    }

    /// Checks a full state against the domains: the first component outside its
    /// domain as `(index, message)`, e.g. `prey.x is -0.5; it must be positive`.
    pub fn check_state(&self, state: &[f32]) -> Result<(), (usize, String)> {
        match state.iter().enumerate().find(|(i, v)| !self.domain(*i).contains(f64::from(**v))) {
            Some((i, v)) => Err((i, format!("{} is {v}; it {}", self.state_components[i], self.domain(i).describe()))),
            None => Ok(()),
        }
    }

    /// The agents.
    pub fn agents(&self) -> &[Agent] {
        &self.agents
    }

    /// `agent.component` name of every state component.
    pub fn state_components(&self) -> &[String] {
        &self.state_components
    }

    /// Number of state components.
    pub fn state_dim(&self) -> usize {
        self.state_components.len()
    }

    /// Position of the agent with this id.
    pub fn position(&self, id: &str) -> Option<usize> {
        self.agents.iter().position(|a| a.id == id)
    }

    /// Comma-separated agent ids, for error messages.
    pub fn ids(&self) -> String {
        self.agents.iter().map(|a| a.id.as_str()).collect::<Vec<_>>().join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::highway::HighwayScene;
    use gantrack_core::systems::lotka_volterra::{LotkaVolterra, LvSettings};

    fn assert_partition(layout: &AgentLayout, dim: usize) {
        let mut seen = vec![0; dim];
        for a in layout.agents() {
            assert_eq!(a.components.len(), a.state_indices.len());
            for &i in &a.state_indices {
                seen[i] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c == 1), "{seen:?}");
        assert!(layout.state_components().iter().all(|n| !n.is_empty()));
    }

    /// A system that names no agents of its own.
    struct Anonymous;

    impl DynamicSystem for Anonymous {
        fn name(&self) -> &str {
            "anonymous"
        }
        fn state_dim(&self) -> usize {
            5
        }
        fn action_dim(&self) -> usize {
            5
        }
        fn sample_period(&self) -> f64 {
            1.0
        }
        fn apply_action(&self, state: &[f32], _action: &[f32], next: &mut [f32]) {
            next.copy_from_slice(state);
        }
    }

    #[test]
    fn layouts_partition_the_state() {
        let lv = AgentLayout::for_system(&LotkaVolterra { settings: LvSettings::default() });
        assert_eq!(lv.ids(), "prey, predator");
        assert_partition(&lv, 2);
        let hw = AgentLayout::for_system(&HighwayScene::new());
        assert_eq!(hw.agents().len(), 6);
        assert_partition(&hw, 22);
        assert_eq!(hw.state_components()[10], "centre.velocity");
        assert_eq!(hw.state_components()[17], "leader.present");
        let other = AgentLayout::for_system(&Anonymous);
        assert_eq!(other.agents().len(), 1);
        assert_partition(&other, 5);
        assert_eq!(other.position("agent"), Some(0));
        assert_eq!(other.position("prey"), None);
    }
}
