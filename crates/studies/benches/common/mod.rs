//! Pieces shared by the bench binaries.

use gantrack_core::systems::DynamicSystem;

/// Adds the action to the first `action_dim` state components: a system for
/// timing only, as the PyTorch reference does for the vehicle sizes.
pub struct AddToFirst {
    pub state_dim: usize,
    pub action_dim: usize,
}

impl DynamicSystem for AddToFirst {
    fn name(&self) -> &str {
        "bench-additive"
    }
    fn state_dim(&self) -> usize {
        self.state_dim
    }
    fn action_dim(&self) -> usize {
        self.action_dim
    }
    fn sample_period(&self) -> f64 {
        1.0
    }
    fn apply_action(&self, state: &[f32], action: &[f32], next: &mut [f32]) {
        next.copy_from_slice(state);
        for (n, a) in next.iter_mut().zip(action) {
            *n += a;
        }
    }
}
