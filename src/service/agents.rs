//! How a model's flat state vector splits into named agents: the service speaks
//! of agents ("prey", "leader", ...) with a few components each, the networks
//! and the filter of one flat state.
//!
//! Invariant: the agents of a layout partition the state components (every index
//! belongs to exactly one agent), so per-agent values can be scattered into and
//! gathered from a full state without gaps.

use crate::systems::ValueDomain;
use crate::systems::highway::scenes::{
    NUM_SURROUNDING, Neighbour, STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY, STATE_DIM as HIGHWAY_STATE_DIM,
    STATE_PRESENT, STATE_REL_D, STATE_REL_S, STATE_SURROUNDING_VELOCITY,
};

/// One agent: its id and which state components are its own.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Agent {
    /// Id used in requests.
    pub id: String,
    /// Component names, in value order.
    pub components: Vec<String>,
    /// Index of each component in the full state.
    pub state_indices: Vec<usize>,
}

/// The agents of a model, in state order of their first component.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentLayout {
    agents: Vec<Agent>,
    state_components: Vec<String>,
    domains: Vec<ValueDomain>,
}

impl AgentLayout {
    /// The layout for a system kind and state size: named agents for the systems
    /// gantrack knows (Lotka-Volterra: prey and predator; the six-car highway
    /// scene: the centre car and its five neighbours), else one agent `agent`
    /// owning every component.
    pub fn for_system(kind: &str, state_dim: usize) -> Self {
        let agents = match kind {
            "lotka-volterra" if state_dim == 2 => vec![
                Agent { id: "prey".into(), components: vec!["x".into()], state_indices: vec![0] },
                Agent { id: "predator".into(), components: vec!["y".into()], state_indices: vec![1] },
            ],
            k if k.starts_with("highway") && state_dim == HIGHWAY_STATE_DIM => highway_agents(),
            _ => vec![Agent {
                id: "agent".into(),
                components: (0..state_dim).map(|i| format!("s{i}")).collect(),
                state_indices: (0..state_dim).collect(),
            }],
        };
        let mut state_components = vec![String::new(); state_dim];
        for agent in &agents {
            for (name, &i) in agent.components.iter().zip(&agent.state_indices) {
                state_components[i] = format!("{}.{name}", agent.id);
            }
        }
        let domains = vec![ValueDomain::Real; state_dim];
        Self { agents, state_components, domains }
    }

    /// The same layout with the physically possible values of each state
    /// component (the system's [`crate::systems::DynamicSystem::state_domains`]);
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

fn highway_agents() -> Vec<Agent> {
    let names = ["leader", "left_alongside", "left_ahead", "right_alongside", "right_ahead"];
    let mut agents = vec![Agent {
        id: "centre".into(),
        components: vec!["lateral_offset".into(), "velocity".into()],
        state_indices: vec![STATE_CENTRE_LATERAL_OFFSET, STATE_CENTRE_VELOCITY],
    }];
    for (slot, name) in Neighbour::ALL.iter().zip(names) {
        let i = slot.index();
        debug_assert!(i < NUM_SURROUNDING);
        agents.push(Agent {
            id: name.into(),
            components: vec!["rel_s".into(), "rel_d".into(), "velocity".into(), "present".into()],
            state_indices: vec![STATE_REL_S[i], STATE_REL_D[i], STATE_SURROUNDING_VELOCITY[i], STATE_PRESENT[i]],
        });
    }
    agents
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn layouts_partition_the_state() {
        let lv = AgentLayout::for_system("lotka-volterra", 2);
        assert_eq!(lv.ids(), "prey, predator");
        assert_partition(&lv, 2);
        let hw = AgentLayout::for_system("highway-scene", 22);
        assert_eq!(hw.agents().len(), 6);
        assert_partition(&hw, 22);
        assert_eq!(hw.state_components()[10], "centre.velocity");
        assert_eq!(hw.state_components()[17], "leader.present");
        let other = AgentLayout::for_system("highway-scene", 5);
        assert_eq!(other.agents().len(), 1);
        assert_partition(&other, 5);
        assert_eq!(other.position("agent"), Some(0));
        assert_eq!(other.position("prey"), None);
    }
}
