//! Conversions between the generated protobuf types ([`pb`]) and the
//! protocol-free request and result types. The HTTP API uses the same messages
//! as JSON bodies, so both adapters go through here.

use super::agents::AgentLayout;
use super::engine::{SceneView, UpdateOutput};
use super::error::ServiceError;
use super::models::{ModelSet, ServedModel};
use super::pb;
use super::prediction::{PredictionOutput, WeightedPath};
use super::request::{MeasurementInput, Observation, OneOffRequest, PredictionSpec, SceneSpec};
use super::scene::SceneEstimate;

fn observation(o: pb::AgentObservation) -> Observation {
    Observation { agent_id: o.agent_id, values: o.values, covariance: o.covariance }
}

fn history(steps: Vec<pb::HistoryStep>) -> Vec<Vec<Observation>> {
    steps.into_iter().map(|s| s.agents.into_iter().map(observation).collect()).collect()
}

/// A measurement message.
pub fn measurement(m: pb::Measurement) -> MeasurementInput {
    MeasurementInput {
        timestamp: m.timestamp,
        agents: m.agents.into_iter().map(observation).collect(),
        exterior: m.exterior.into_iter().map(observation).collect(),
    }
}

/// Prediction options.
pub fn prediction_spec(p: pb::PredictionOptions) -> PredictionSpec {
    PredictionSpec {
        horizon: p.horizon as usize,
        num_samples: p.num_samples as usize,
        num_representatives: p.num_representatives as usize,
        quantiles: p.quantiles,
        omit_samples: p.omit_samples,
        seed: p.seed,
    }
}

/// Scene options.
pub fn scene_spec(o: pb::SceneOptions) -> SceneSpec {
    SceneSpec {
        model: o.model,
        num_particles: o.num_particles as usize,
        max_components: o.max_components as usize,
        measurement_std: o.measurement_std,
        seed: o.seed,
        initial_history: history(o.initial_history),
        initial_timestamp: o.initial_timestamp,
        initial_spread: o.initial_spread,
        process_noise: o.process_noise,
    }
}

/// A one-off prediction request.
pub fn one_off(r: pb::PredictRequest) -> OneOffRequest {
    OneOffRequest {
        model: r.model,
        history: history(r.history),
        timestamp: r.timestamp,
        options: prediction_spec(r.options.unwrap_or_default()),
    }
}

/// The parts of a TrackRequest the engine needs: options, measurement, prediction.
pub fn track_parts(r: pb::TrackRequest) -> (Option<SceneSpec>, Option<MeasurementInput>, Option<PredictionSpec>) {
    (r.options.map(scene_spec), r.measurement.map(measurement), r.predict.map(prediction_spec))
}

/// Gathers one agent's block `[rows, d]` out of full-state rows `[rows, S]`.
fn gather<T: Copy>(values: &[T], state_dim: usize, indices: &[usize]) -> Vec<T> {
    values.chunks_exact(state_dim).flat_map(|row| indices.iter().map(move |&i| row[i])).collect()
}

/// The `d x d` sub-block of a row-major `S x S` covariance.
fn sub_covariance(cov: &[f64], state_dim: usize, indices: &[usize]) -> Vec<f64> {
    indices.iter().flat_map(|&r| indices.iter().map(move |&c| cov[r * state_dim + c])).collect()
}

fn joint(layout: &AgentLayout, state_dim: usize, probability: f64, values: &[f32]) -> pb::JointTrajectory {
    pb::JointTrajectory {
        probability,
        agents: layout
            .agents()
            .iter()
            .map(|a| pb::AgentTrajectory {
                agent_id: a.id.clone(),
                values: gather(values, state_dim, &a.state_indices),
            })
            .collect(),
    }
}

/// A prediction.
pub fn prediction(out: &PredictionOutput, layout: &AgentLayout) -> pb::Prediction {
    let s = out.state_dim;
    let per_sample = out.horizon * s;
    let samples = if out.samples.is_empty() {
        Vec::new()
    } else {
        out.samples.chunks_exact(per_sample).zip(&out.sample_weights).map(|(v, w)| joint(layout, s, *w, v)).collect()
    };
    let summary = layout
        .agents()
        .iter()
        .zip(&out.summary)
        .map(|(a, st)| pb::AgentSummary {
            agent_id: a.id.clone(),
            mean: st.mean.clone(),
            covariance: st.covariance.clone(),
            quantiles: st
                .quantiles
                .iter()
                .map(|(level, values)| pb::QuantileBand { level: *level, values: values.clone() })
                .collect(),
        })
        .collect();
    let representatives = out.representatives.iter().map(|r| joint(layout, s, r.probability, &r.values)).collect();
    let weighted = |r: &WeightedPath| pb::WeightedTrajectory { probability: r.probability, values: r.values.clone() };
    let agent_modes = layout
        .agents()
        .iter()
        .zip(&out.agent_modes)
        .map(|(a, modes)| pb::AgentModes { agent_id: a.id.clone(), modes: modes.iter().map(weighted).collect() })
        .collect();
    pb::Prediction {
        model: out.model.clone(),
        times: out.times.clone(),
        samples,
        summary,
        representatives,
        agent_modes,
        num_samples: out.num_samples as u32,
        seed: out.seed,
    }
}

/// A scene estimate.
pub fn estimate(e: &SceneEstimate, layout: &AgentLayout) -> pb::SceneEstimate {
    let s = layout.state_dim();
    let agents = if e.mean.len() == s && e.covariance.len() == s * s {
        layout
            .agents()
            .iter()
            .map(|a| pb::AgentDistribution {
                agent_id: a.id.clone(),
                mean: a.state_indices.iter().map(|&i| e.mean[i]).collect(),
                covariance: sub_covariance(&e.covariance, s, &a.state_indices),
            })
            .collect()
    } else {
        Vec::new()
    };
    pb::SceneEstimate {
        timestamp: if e.timestamp.is_finite() { e.timestamp } else { 0.0 },
        step: e.step,
        tracking: e.tracking,
        components: e
            .components
            .iter()
            .map(|c| pb::MixtureComponent {
                weight: c.weight,
                mean: c.mean.clone(),
                covariance: c.covariance.clone(),
                effective_sample_size: c.ess,
                num_particles: c.particles as u32,
            })
            .collect(),
        effective_sample_size: e.effective_sample_size,
        agents,
        num_particles: e.num_particles as u32,
        measurements_needed: e.measurements_needed as u32,
        measurement_rejected: e.measurement_rejected,
        log_evidence: e.log_evidence,
        mean: e.mean.clone(),
        covariance: e.covariance.clone(),
    }
}

/// The answer to one scene message.
pub fn update(out: &UpdateOutput, sequence: u64) -> pb::TrackResponse {
    let layout = &out.model.layout;
    pb::TrackResponse {
        scene_id: out.scene_id.clone(),
        sequence,
        created: out.created,
        estimate: Some(estimate(&out.estimate, layout)),
        prediction: out.prediction.as_ref().map(|p| prediction(p, layout)),
        error: None,
    }
}

/// An in-band stream error.
pub fn error_detail(e: &ServiceError) -> pb::ErrorDetail {
    pb::ErrorDetail { code: e.kind.code_name().into(), message: e.message.clone(), field: e.field.clone() }
}

/// A scene view (with or without its estimate).
pub fn scene_info(v: &SceneView, with_estimate: bool) -> pb::SceneInfo {
    let layout = &v.model.layout;
    let (initial_history, initial_timestamp) =
        (Vec::new(), v.plan.initial_history.as_ref().map(|(_, t)| *t).unwrap_or(0.0));
    pb::SceneInfo {
        scene_id: v.id.clone(),
        model: v.model.id.clone(),
        options: Some(pb::SceneOptions {
            model: v.model.id.clone(),
            num_particles: v.plan.num_particles as u32,
            max_components: v.plan.max_components as u32,
            measurement_std: v.plan.measurement_std.clone(),
            seed: Some(v.plan.seed),
            initial_history,
            initial_timestamp,
            initial_spread: v.plan.initial_spread.clone(),
            process_noise: v.plan.process_noise.clone(),
        }),
        measurements: v.measurements,
        idle_seconds: v.idle_seconds,
        expires_in_seconds: v.expires_in_seconds,
        estimate: with_estimate.then(|| estimate(&v.estimate, layout)),
        evictable: v.evictable,
    }
}

/// Model information.
pub fn model_info(m: &ServedModel) -> pb::ModelInfo {
    let card = &m.model.card;
    pb::ModelInfo {
        id: m.id.clone(),
        name: card.name.clone(),
        system: card.system.kind.clone(),
        state_dim: card.config.state_dim as u32,
        action_dim: card.config.action_dim as u32,
        noise_dim: card.config.noise_dim as u32,
        history_len: card.config.history_len as u32,
        time_step: m.time_step,
        agents: m
            .layout
            .agents()
            .iter()
            .map(|a| pb::AgentInfo {
                agent_id: a.id.clone(),
                components: a.components.clone(),
                state_indices: a.state_indices.iter().map(|&i| i as u32).collect(),
            })
            .collect(),
        state_components: m.layout.state_components().to_vec(),
        weights_sha256: card.weights_sha256.clone(),
        metrics: card.metrics.iter().map(|(k, v)| (k.clone(), *v)).collect(),
        notes: card.notes.clone(),
        crate_version: card.crate_version.clone(),
        loaded_at_unix_ms: m.loaded_at_unix_ms,
    }
}

/// The model list.
pub fn model_list(set: &ModelSet) -> pb::ListModelsResponse {
    pb::ListModelsResponse {
        models: set.models.iter().map(|m| model_info(m)).collect(),
        default_model: set.default_id.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::lotka_volterra::{LotkaVolterra, LvSettings};

    #[test]
    fn gathers_agent_blocks_and_sub_covariances() {
        // Two rows of a 3-D state.
        let v = [0.0f32, 1.0, 2.0, 10.0, 11.0, 12.0];
        assert_eq!(gather(&v, 3, &[2, 0]), vec![2.0, 0.0, 12.0, 10.0]);
        let cov: Vec<f64> = (0..9).map(f64::from).collect();
        assert_eq!(sub_covariance(&cov, 3, &[2, 0]), vec![8.0, 6.0, 2.0, 0.0]);
    }

    #[test]
    fn estimates_split_into_agents() {
        let layout = AgentLayout::for_system(&LotkaVolterra { settings: LvSettings::default() });
        let e = SceneEstimate {
            timestamp: f64::NAN,
            step: 3,
            tracking: true,
            components: vec![],
            effective_sample_size: 50.0,
            mean: vec![1.0, 2.0],
            covariance: vec![0.1, 0.01, 0.01, 0.2],
            num_particles: 100,
            measurements_needed: 0,
            measurement_rejected: false,
            log_evidence: -1.0,
        };
        let pb = estimate(&e, &layout);
        assert_eq!(pb.timestamp, 0.0);
        assert_eq!(pb.agents[1].agent_id, "predator");
        assert_eq!(pb.agents[1].mean, vec![2.0]);
        assert_eq!(pb.agents[1].covariance, vec![0.2]);
    }
}
