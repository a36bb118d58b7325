//! Sampled futures and their planner-ready summary, protocol-free: the one-off
//! prediction from a given history and the prediction from a scene's posterior
//! both end here.

use rand::SeedableRng;
use rand::rngs::StdRng;

use super::error::ServiceError;
use super::models::ServedModel;
use super::request::PredictionPlan;
use super::time::grid_times;
use gantrack_infer::rollout::ActionSampler;
use gantrack_infer::summary::{AgentStepSummary, TrajectorySet, representatives, summarise_agent};

/// A representative trajectory with its probability.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightedPath {
    /// Probability mass of its cluster.
    pub probability: f64,
    /// Row-major `[horizon, d]` (d = full state for joint representatives, the agent's components otherwise).
    pub values: Vec<f32>,
}

/// Sampled futures with summaries.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictionOutput {
    /// Model id.
    pub model: String,
    /// Time of each predicted step.
    pub times: Vec<f64>,
    /// Steps.
    pub horizon: usize,
    /// State components.
    pub state_dim: usize,
    /// Samples K.
    pub num_samples: usize,
    /// Seed used.
    pub seed: u64,
    /// `[K, horizon, S]`, empty when the request omitted samples.
    pub samples: Vec<f32>,
    /// Normalised weight of each sample (empty when samples are omitted).
    pub sample_weights: Vec<f64>,
    /// Per agent (layout order).
    pub summary: Vec<AgentStepSummary>,
    /// Joint representatives over the full state.
    pub representatives: Vec<WeightedPath>,
    /// Per agent (layout order): that agent's own representatives.
    pub agent_modes: Vec<Vec<WeightedPath>>,
}

/// Summarises `samples [K, horizon, S]` (with optional linear weights) for the plan.
pub fn summarise(
    model: &ServedModel,
    samples: Vec<f32>,
    weights: Option<&[f64]>,
    plan: &PredictionPlan,
    start_time: f64,
) -> Result<PredictionOutput, ServiceError> {
    let s = model.state_dim();
    let internal =
        |e: gantrack_infer::summary::SummaryError| ServiceError::internal(format!("summarising the samples: {e}"));
    let set = TrajectorySet::new(&samples, plan.num_samples, plan.horizon, s, weights).map_err(internal)?;
    let mut summary = Vec::with_capacity(model.layout.agents().len());
    let mut agent_modes = Vec::with_capacity(model.layout.agents().len());
    // Distinct seeds per clustering so they do not share random draws, all derived from the plan's seed.
    for (n, agent) in model.layout.agents().iter().enumerate() {
        summary.push(summarise_agent(&set, &agent.state_indices, &plan.quantiles).map_err(internal)?);
        let reps = representatives(&set, &agent.state_indices, plan.num_representatives, plan.seed ^ (n as u64 + 1))
            .map_err(internal)?;
        agent_modes.push(
            reps.iter()
                .map(|r| WeightedPath {
                    probability: r.probability,
                    values: set.agent_block(r.sample, &agent.state_indices),
                })
                .collect(),
        );
    }
    let all: Vec<usize> = (0..s).collect();
    let joint = representatives(&set, &all, plan.num_representatives, plan.seed).map_err(internal)?;
    let representatives = joint
        .iter()
        .map(|r| WeightedPath { probability: r.probability, values: set.agent_block(r.sample, &all) })
        .collect();
    let sample_weights = if plan.omit_samples { Vec::new() } else { set.weights().to_vec() };
    let times = grid_times(start_time, model.time_step, plan.horizon);
    let samples = if plan.omit_samples { Vec::new() } else { samples };
    Ok(PredictionOutput {
        model: model.id.clone(),
        times,
        horizon: plan.horizon,
        state_dim: s,
        num_samples: plan.num_samples,
        seed: plan.seed,
        samples,
        sample_weights,
        summary,
        representatives,
        agent_modes,
    })
}

/// K futures from one history window `[history_len, S]` by the generator's
/// sliding-window rollout, summarised (blocking: run it on the worker pool).
pub fn predict_from_history(
    model: &ServedModel,
    window: &[f32],
    plan: &PredictionPlan,
    start_time: f64,
) -> Result<PredictionOutput, ServiceError> {
    let histories: Vec<f32> = window.iter().copied().cycle().take(window.len() * plan.num_samples).collect();
    let mut rng = StdRng::seed_from_u64(plan.seed);
    let samples = model
        .model
        .predictor
        .rollout(model.model.system.as_ref(), &histories, plan.num_samples, plan.horizon, &mut rng)
        .map_err(|e| ServiceError::invalid("history", format!("the model cannot roll out from it: {e}")))?;
    if let Some(i) = samples.iter().position(|v| !v.is_finite()) {
        let s = model.state_dim();
        return Err(ServiceError::invalid(
            "history",
            format!(
                "the rollout left the model's range (sample {} step {} is not finite); is the history in the model's units?",
                i / (s * plan.horizon),
                (i / s) % plan.horizon
            ),
        ));
    }
    summarise(model, samples, None, plan, start_time)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::models::tests::{temp, write_toy_model};

    #[test]
    fn one_off_prediction_has_the_requested_shape_and_is_reproducible() {
        let dir = temp("prediction");
        write_toy_model(&dir, 3);
        let model = ServedModel::load("lotka-volterra", &dir).unwrap();
        let h = model.history_len();
        let window: Vec<f32> = (0..h).flat_map(|k| [1.0 + 0.01 * k as f32, 2.0]).collect();
        let plan = PredictionPlan {
            horizon: 7,
            num_samples: 20,
            num_representatives: 3,
            quantiles: vec![0.1, 0.9],
            omit_samples: false,
            seed: 5,
        };
        let out = predict_from_history(&model, &window, &plan, 10.0).unwrap();
        assert_eq!(out.samples.len(), 20 * 7 * 2);
        assert_eq!(out.times.len(), 7);
        assert!((out.times[0] - (10.0 + model.time_step)).abs() < 1e-12);
        assert_eq!(out.summary.len(), 2);
        assert_eq!(out.summary[0].mean.len(), 7);
        assert_eq!(out.summary[1].quantiles.len(), 2);
        assert!(!out.representatives.is_empty() && out.representatives.len() <= 3);
        assert_eq!(out.representatives[0].values.len(), 7 * 2);
        assert_eq!(out.agent_modes[0][0].values.len(), 7);
        let p: f64 = out.representatives.iter().map(|r| r.probability).sum();
        assert!((p - 1.0).abs() < 1e-9);
        // Every representative is one of the samples.
        for r in &out.representatives {
            assert!(out.samples.chunks_exact(14).any(|s| s == r.values.as_slice()));
        }
        assert_eq!(predict_from_history(&model, &window, &plan, 10.0).unwrap(), out);
        let omitted =
            predict_from_history(&model, &window, &PredictionPlan { omit_samples: true, ..plan }, 10.0).unwrap();
        assert!(omitted.samples.is_empty() && omitted.summary == out.summary);
    }
}
