//! Joint rollouts of a whole crowd: every pedestrian is the ego of its own
//! scene ([`super`]), and one step of a joint sample advances all of
//! them together, each by the ego action its scene's sampler returns, every
//! scene encoded from the same sampled positions of everyone. A joint sample is
//! one such rollout; samples are independent rollouts, batched.
//!
//! Who moves how: an agent seen at each of the last [`HISTORY_STEPS`] + 1
//! observed steps has a full window and is moved by the sampler; one seen at
//! the last two steps only (it just joined) continues its last velocity; any
//! other agent is gone and stays unseen. The sampler is a closure, so this
//! module knows nothing of networks: `sample(windows, rows, actions)` writes
//! one action per `[HISTORY_STEPS, state_dim]` window.

use thiserror::Error;

use super::{Crowd, HISTORY_STEPS, PedestrianScene};
use crate::systems::DynamicSystem;

/// Errors of a joint rollout.
#[derive(Debug, Error)]
pub enum CrowdError<E: std::error::Error + 'static> {
    /// The observed crowd is too short.
    #[error("the observation has {0} steps, a joint rollout needs at least {min}", min = HISTORY_STEPS + 1)]
    TooShort(usize),
    /// The sampler failed.
    #[error("sampler: {0}")]
    Sampler(#[source] E),
    /// The sampler returned a non-finite action.
    #[error("the sampler returned a non-finite action")]
    NonFinite,
}

/// How an agent of a joint rollout moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mover {
    /// By the sampler (a full history window).
    Sampled,
    /// At its last velocity (seen at the last two observed steps only).
    ConstantVelocity,
    /// Not moved: not seen at the last observed step, or not at the one before.
    Gone,
}

/// Sampled joint futures of a crowd.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSamples {
    /// Number of samples.
    pub samples: usize,
    /// Number of agents (as in the observation).
    pub agents: usize,
    /// Future steps per sample.
    pub horizon: usize,
    /// How each agent moved.
    pub movers: Vec<Mover>,
    /// `[sample][agent][step]` world positions (m); zeros for gone agents.
    pub positions: Vec<[f64; 2]>,
}

impl JointSamples {
    /// Position of `agent` in `sample` at future step `t` (0-based).
    pub fn at(&self, sample: usize, agent: usize, t: usize) -> [f64; 2] {
        self.positions[(sample * self.agents + agent) * self.horizon + t]
    }
}

/// How each agent of `observed` moves in a joint rollout.
pub fn movers(observed: &Crowd) -> Vec<Mover> {
    let last = observed.steps().saturating_sub(1);
    (0..observed.agents())
        .map(|a| {
            if observed.steps() > HISTORY_STEPS && observed.seen_throughout(a, last - HISTORY_STEPS..=last) {
                Mover::Sampled
            } else if last >= 1 && observed.seen_throughout(a, last - 1..=last) {
                Mover::ConstantVelocity
            } else {
                Mover::Gone
            }
        })
        .collect()
}

/// `samples` joint futures of `horizon` steps of the crowd `observed` (its
/// steps are the past, the last one the present). Every future step of every
/// sample makes one batched `sample` call over all sampled agents of all
/// samples, in sample-major order.
pub fn joint_rollout<E, F>(
    scene: &PedestrianScene,
    observed: &Crowd,
    samples: usize,
    horizon: usize,
    mut sample: F,
) -> Result<JointSamples, CrowdError<E>>
where
    E: std::error::Error + 'static,
    F: FnMut(&[f32], usize, &mut [f32]) -> Result<(), E>,
{
    let t_obs = observed.steps();
    if t_obs <= HISTORY_STEPS {
        return Err(CrowdError::TooShort(t_obs));
    }
    let movers = movers(observed);
    let sampled: Vec<usize> = (0..movers.len()).filter(|&a| movers[a] == Mover::Sampled).collect();
    let (sd, ad) = (scene.state_dim(), scene.action_dim());
    let window_len = HISTORY_STEPS * sd;
    let mut crowds = vec![observed.extended(horizon); samples];
    let rows = samples * sampled.len();
    let mut windows = vec![0.0f32; rows * window_len];
    let mut actions = vec![0.0f32; rows * ad];
    let mut views = Vec::with_capacity(rows);
    for t in 0..horizon {
        let c = t_obs - 1 + t;
        views.clear();
        for crowd in &crowds {
            let candidates = crowd.candidates(c);
            for &a in &sampled {
                let r = views.len();
                let out = &mut windows[r * window_len..(r + 1) * window_len];
                // Every sampled agent has a full window: seen at the last
                // observed steps, then moved at every future step.
                views.push(scene.encode_window(crowd, a, c, &candidates, out));
            }
        }
        if rows > 0 {
            sample(&windows, rows, &mut actions).map_err(CrowdError::Sampler)?;
        }
        if actions.iter().any(|v| !v.is_finite()) {
            return Err(CrowdError::NonFinite);
        }
        for (r, view) in views.iter().enumerate() {
            let crowd = &mut crowds[r / sampled.len().max(1)];
            let next = view.as_ref().and_then(|v| scene.ego_next_position(crowd, v, &actions[r * ad..(r + 1) * ad]));
            if let Some(view) = view {
                crowd.set(view.ego, c + 1, next);
            }
        }
        for crowd in &mut crowds {
            for (a, m) in movers.iter().enumerate() {
                if *m == Mover::ConstantVelocity
                    && let (Some(p), Some(q)) = (crowd.get(a, c), crowd.get(a, c - 1))
                {
                    crowd.set(a, c + 1, Some([2.0 * p[0] - q[0], 2.0 * p[1] - q[1]]));
                }
            }
        }
    }
    let agents = observed.agents();
    let mut positions = vec![[0.0; 2]; samples * agents * horizon];
    for (k, crowd) in crowds.iter().enumerate() {
        for a in 0..agents {
            for t in 0..horizon {
                if let Some(p) = crowd.get(a, t_obs + t) {
                    positions[(k * agents + a) * horizon + t] = p;
                }
            }
        }
    }
    Ok(JointSamples { samples, agents, horizon, movers, positions })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::systems::pedestrian::PedestrianSceneSettings;

    #[derive(Debug, Error)]
    #[error("never")]
    struct Never;

    fn observed() -> Crowd {
        // Agent 0 and 1 walk along +x side by side; agent 2 appears at the last
        // two steps walking along -y; agent 3 left before the end.
        let mut c = Crowd::new(4, 8);
        for t in 0..8 {
            let x = 0.5 * t as f64;
            c.set(0, t, Some([x, 0.0]));
            c.set(1, t, Some([x, 1.0]));
            c.set(3, t, (t < 5).then_some([0.0, 5.0]));
        }
        c.set(2, 6, Some([3.0, 3.0]));
        c.set(2, 7, Some([3.0, 2.6]));
        c
    }

    /// A sampler that returns each scene's ego velocity unchanged (constant
    /// velocity through the scene encoding): the joint rollout must then
    /// reproduce straight-line motion in the world, whatever the frame.
    #[test]
    fn an_ego_constant_velocity_sampler_gives_straight_lines() {
        let scene = PedestrianScene::from_settings(&PedestrianSceneSettings::default()).unwrap();
        let (sd, ad) = (scene.state_dim(), scene.action_dim());
        let mut calls = 0;
        let out = joint_rollout(&scene, &observed(), 3, 5, |w: &[f32], rows, a: &mut [f32]| {
            calls += 1;
            assert_eq!(rows, 6);
            for r in 0..rows {
                let last = &w[(r * HISTORY_STEPS + HISTORY_STEPS - 1) * sd..];
                a[r * ad] = last[0];
                a[r * ad + 1] = last[1];
            }
            Ok::<(), Never>(())
        })
        .unwrap();
        assert_eq!(calls, 5);
        assert_eq!(out.movers, vec![Mover::Sampled, Mover::Sampled, Mover::ConstantVelocity, Mover::Gone]);
        for k in 0..3 {
            for t in 0..5 {
                let expect0 = [0.5 * (8 + t) as f64, 0.0];
                let p = out.at(k, 0, t);
                assert!((p[0] - expect0[0]).abs() < 1e-5 && p[1].abs() < 1e-5, "{p:?}");
                let q = out.at(k, 2, t);
                assert!((q[1] - (2.6 - 0.4 * (t + 1) as f64)).abs() < 1e-9, "{q:?}");
            }
        }
        assert_eq!(out.at(0, 3, 0), [0.0, 0.0]);
    }

    #[test]
    fn a_short_observation_is_refused() {
        let scene = PedestrianScene::from_settings(&PedestrianSceneSettings::default()).unwrap();
        let r = joint_rollout(&scene, &Crowd::new(2, HISTORY_STEPS), 1, 1, |_: &[f32], _, _: &mut [f32]| {
            Ok::<(), Never>(())
        });
        assert!(matches!(r, Err(CrowdError::TooShort(_))));
    }
}
