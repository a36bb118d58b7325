//! Dynamic systems: what a state and an action are, and how an action moves a state.
//!
//! A system knows nothing about networks. The rollout engine, the trainer's data
//! generation and the tracking filter all go through [`DynamicSystem`].

pub mod highway;
pub mod lotka_volterra;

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
}
