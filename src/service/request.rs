//! Protocol-free request types and their validation.
//!
//! The gRPC and HTTP adapters turn their messages into these types; validation
//! here fills in defaults, enforces [`Limits`], and reports the offending field
//! with the same path in both APIs (`measurement.agents[1].values[0]`). Nothing
//! that passes validation can make the filter or the rollout see a NaN, a wrong
//! dimension or an unknown agent.

use super::agents::AgentLayout;
use super::config::{Defaults, Limits};
use super::error::ServiceError;
use gantrack_core::model::tracking::TrackingDefaults;
use gantrack_infer::tracking::TrackingSetup;

/// One agent's observed state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observation {
    /// Agent id.
    pub agent_id: String,
    /// The agent's components.
    pub values: Vec<f64>,
    /// Empty, `d` variances or a `d x d` row-major covariance.
    pub covariance: Vec<f64>,
}

/// A measurement of some agents at one time.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MeasurementInput {
    /// Time in the model's unit; required.
    pub timestamp: Option<f64>,
    /// Observed agents.
    pub agents: Vec<Observation>,
    /// Exterior information: agents observed but not predicted.
    pub exterior: Vec<Observation>,
}

/// What to predict (zeros mean "server default").
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PredictionSpec {
    /// Steps.
    pub horizon: usize,
    /// Samples K.
    pub num_samples: usize,
    /// Representative trajectories.
    pub num_representatives: usize,
    /// Quantile levels.
    pub quantiles: Vec<f64>,
    /// Leave raw samples out.
    pub omit_samples: bool,
    /// Sampling seed.
    pub seed: Option<u64>,
    /// Return the raw samples, without the card's calibration.
    pub uncalibrated: bool,
}

/// Options of a new scene (zeros and empties mean "server default").
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneSpec {
    /// Model id.
    pub model: String,
    /// Total particles.
    pub num_particles: usize,
    /// Mixture components.
    pub max_components: usize,
    /// One value or one per state component.
    pub measurement_std: Vec<f64>,
    /// Filter seed.
    pub seed: Option<u64>,
    /// Known history to start from (empty = collect it from measurements).
    pub initial_history: Vec<Vec<Observation>>,
    /// Time of the last initial history step.
    pub initial_timestamp: f64,
    /// Initial particle spread: one value or one per state component (empty = measurement std).
    pub initial_spread: Vec<f64>,
    /// Process noise added to the proposal: one value or one per state component (empty = the
    /// model card's fitted defaults, or none for a card without them).
    pub process_noise: Vec<f64>,
    /// Level of the outlier gate (`None` = the card's; `Some(0.0)` = no gate).
    pub gate_level: Option<f64>,
    /// Student-t likelihood with this many degrees of freedom (`None` = Gaussian).
    pub student_t_dof: Option<f64>,
    /// Consecutive rejections before re-acquisition (`None` = the card's).
    pub reacquire_after: Option<usize>,
}

/// A one-off prediction request.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OneOffRequest {
    /// Model id.
    pub model: String,
    /// History steps, oldest first, every agent in every step.
    pub history: Vec<Vec<Observation>>,
    /// Time of the last history step.
    pub timestamp: f64,
    /// What to predict.
    pub options: PredictionSpec,
}

/// A prediction request after defaults and limits.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictionPlan {
    /// Steps (at least 1).
    pub horizon: usize,
    /// Samples (at least 1).
    pub num_samples: usize,
    /// Representatives (1..=num_samples).
    pub num_representatives: usize,
    /// Levels in (0, 1).
    pub quantiles: Vec<f64>,
    /// Leave raw samples out.
    pub omit_samples: bool,
    /// Seed.
    pub seed: u64,
    /// Apply the model card's calibration (if it has one).
    pub calibrate: bool,
}

/// The default quantile levels: a 90 % band and the median.
pub const DEFAULT_QUANTILES: [f64; 3] = [0.05, 0.5, 0.95];

impl PredictionSpec {
    /// Applies defaults and limits; `default_horizon` is used when the horizon is 0
    /// (the one-off prediction has one, a scene update predicts only when asked).
    pub fn plan(
        &self,
        limits: &Limits,
        defaults: &Defaults,
        default_horizon: usize,
        state_dim: usize,
        seed: impl FnOnce() -> u64,
    ) -> Result<PredictionPlan, ServiceError> {
        let horizon = if self.horizon == 0 { default_horizon } else { self.horizon };
        if horizon == 0 || horizon > limits.max_horizon {
            return Err(ServiceError::invalid("horizon", format!("{horizon} is not in 1..={}", limits.max_horizon)));
        }
        let num_samples = if self.num_samples == 0 { defaults.samples } else { self.num_samples };
        if num_samples > limits.max_samples {
            return Err(ServiceError::invalid(
                "num_samples",
                format!("{num_samples} exceeds the limit {}", limits.max_samples),
            ));
        }
        let values = num_samples.saturating_mul(horizon).saturating_mul(state_dim);
        if values > limits.max_prediction_values {
            return Err(ServiceError::invalid(
                "num_samples",
                format!(
                    "{num_samples} samples x {horizon} steps x {state_dim} components = {values} values exceed the limit {}",
                    limits.max_prediction_values
                ),
            ));
        }
        let num_representatives = if self.num_representatives == 0 {
            defaults.representatives.min(num_samples)
        } else {
            self.num_representatives
        };
        if num_representatives > limits.max_representatives || num_representatives > num_samples {
            return Err(ServiceError::invalid(
                "num_representatives",
                format!(
                    "{num_representatives} is not in 1..={} (at most the limit {} and the number of samples)",
                    limits.max_representatives.min(num_samples),
                    limits.max_representatives
                ),
            ));
        }
        let quantiles = if self.quantiles.is_empty() { DEFAULT_QUANTILES.to_vec() } else { self.quantiles.clone() };
        if quantiles.len() > limits.max_quantiles {
            return Err(ServiceError::invalid(
                "quantiles",
                format!("{} levels exceed the limit {}", quantiles.len(), limits.max_quantiles),
            ));
        }
        if let Some(i) = quantiles.iter().position(|q| !(q.is_finite() && *q > 0.0 && *q < 1.0)) {
            return Err(ServiceError::invalid(format!("quantiles[{i}]"), format!("{} is not in (0, 1)", quantiles[i])));
        }
        let seed = self.seed.unwrap_or_else(seed);
        Ok(PredictionPlan {
            horizon,
            num_samples,
            num_representatives,
            quantiles,
            omit_samples: self.omit_samples,
            seed,
            calibrate: !self.uncalibrated,
        })
    }
}

/// A scene's options after defaults and limits.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenePlan {
    /// Total particles.
    pub num_particles: usize,
    /// Mixture components.
    pub max_components: usize,
    /// One standard deviation per state component.
    pub measurement_std: Vec<f64>,
    /// Filter seed.
    pub seed: u64,
    /// Initial particle spread per state component.
    pub initial_spread: Vec<f64>,
    /// Process noise per state component (all zero = none), of the kind the model card gives
    /// each component (relative without a card).
    pub process_noise: Vec<f64>,
    /// Known initial window `[history_len, S]` and the time of its last step.
    pub initial_history: Option<(Vec<f32>, f64)>,
    /// The filter settings: the card's tracking defaults with this scene's overrides.
    pub tracking: TrackingSetup,
    /// Student-t likelihood with this many degrees of freedom (`None` = Gaussian).
    pub student_t_dof: Option<f64>,
}

/// Most consecutive rejections a scene may ask to tolerate before re-acquisition.
pub const MAX_REACQUIRE_AFTER: usize = 1000;

/// Expands "one value or one per component" with a default, checking positivity
/// (`allow_zero` also accepts 0).
fn per_component(
    field: &str,
    given: &[f64],
    default: &[f64],
    state_dim: usize,
    allow_zero: bool,
) -> Result<Vec<f64>, ServiceError> {
    let values = match given.len() {
        0 => default.to_vec(),
        1 => vec![given[0]; state_dim],
        n if n == state_dim => given.to_vec(),
        n => {
            return Err(ServiceError::invalid(
                field,
                format!("has {n} values; give 1 or one per state component ({state_dim})"),
            ));
        }
    };
    if let Some(i) = values.iter().position(|s| !(s.is_finite() && (*s > 0.0 || (allow_zero && *s == 0.0)))) {
        return Err(ServiceError::invalid(
            format!("{field}[{}]", i.min(given.len().saturating_sub(1))),
            format!(
                "{} is not a {} finite standard deviation",
                values[i],
                if allow_zero { "non-negative" } else { "positive" }
            ),
        ));
    }
    Ok(values)
}

impl SceneSpec {
    /// Applies the server's defaults and limits for a model without tracking defaults.
    pub fn plan(
        &self,
        limits: &Limits,
        defaults: &Defaults,
        layout: &AgentLayout,
        history_len: usize,
        seed: impl FnOnce() -> u64,
    ) -> Result<ScenePlan, ServiceError> {
        self.plan_for_model(limits, defaults, None, layout, history_len, seed)
    }

    /// Applies defaults and limits for a model with this layout, history length and (from its
    /// card) tracking defaults: a value the scene leaves unset comes from the card, then from
    /// the server's defaults.
    pub fn plan_for_model(
        &self,
        limits: &Limits,
        defaults: &Defaults,
        card: Option<&TrackingDefaults>,
        layout: &AgentLayout,
        history_len: usize,
        seed: impl FnOnce() -> u64,
    ) -> Result<ScenePlan, ServiceError> {
        let state_dim = layout.state_dim();
        let mut tracking = TrackingSetup::for_card(card, state_dim, defaults.particles);
        let num_particles = if self.num_particles == 0 { tracking.particles } else { self.num_particles };
        if num_particles > limits.max_particles {
            return Err(ServiceError::invalid(
                "options.num_particles",
                format!("{num_particles} exceeds the limit {}", limits.max_particles),
            ));
        }
        let max_components = if self.max_components == 0 { defaults.components } else { self.max_components };
        if max_components > limits.max_components || max_components > num_particles {
            return Err(ServiceError::invalid(
                "options.max_components",
                format!(
                    "{max_components} is not in 1..={} (at most the limit and the particle count)",
                    limits.max_components.min(num_particles)
                ),
            ));
        }
        let measurement_std = per_component(
            "options.measurement_std",
            &self.measurement_std,
            &vec![defaults.measurement_std; state_dim],
            state_dim,
            false,
        )?;
        let initial_spread =
            per_component("options.initial_spread", &self.initial_spread, &measurement_std, state_dim, true)?;
        let card_noise: Vec<f64> = match card {
            Some(c) => c.process_noise.iter().map(|n| n.std).collect(),
            None => vec![0.0; state_dim],
        };
        let mut process_noise =
            per_component("options.process_noise", &self.process_noise, &card_noise, state_dim, true)?;
        tracking = tracking.with_noise_std(&process_noise);
        // A component the card perturbs never (a flag) reports no noise.
        for (q, c) in process_noise.iter_mut().zip(&tracking.noise) {
            if c.scale() == gantrack_infer::tracking::StateScale::Fixed {
                *q = 0.0;
            }
        }
        tracking.particles = num_particles;
        if let Some(level) = self.gate_level {
            if !(level.is_finite() && (0.0..1.0).contains(&level)) {
                return Err(ServiceError::invalid(
                    "options.gate_level",
                    format!("{level} is not in [0, 1) (0 turns the outlier gate off)"),
                ));
            }
            tracking.gate_level = level;
        }
        if let Some(n) = self.reacquire_after {
            if n > MAX_REACQUIRE_AFTER {
                return Err(ServiceError::invalid(
                    "options.reacquire_after",
                    format!("{n} exceeds the limit {MAX_REACQUIRE_AFTER}"),
                ));
            }
            tracking.reacquire_after = n;
        }
        if let Some(dof) = self.student_t_dof
            && !(dof.is_finite() && dof > 0.0 && dof <= 1e6)
        {
            return Err(ServiceError::invalid(
                "options.student_t_dof",
                format!("{dof} is not a number of degrees of freedom in (0, 1e6]"),
            ));
        }
        let initial_history = if self.initial_history.is_empty() {
            None
        } else {
            let request = OneOffRequest {
                history: self.initial_history.clone(),
                timestamp: self.initial_timestamp,
                ..Default::default()
            };
            let window = request.history_window(layout, history_len, limits).map_err(|e| {
                let field = e.field.replacen("history", "options.initial_history", 1).replacen(
                    "timestamp",
                    "options.initial_timestamp",
                    1,
                );
                ServiceError { field, ..e }
            })?;
            Some((window, self.initial_timestamp))
        };
        let seed = self.seed.unwrap_or_else(seed);
        Ok(ScenePlan {
            num_particles,
            max_components,
            measurement_std,
            seed,
            initial_spread,
            process_noise,
            initial_history,
            tracking,
            student_t_dof: self.student_t_dof,
        })
    }
}

/// Validated exterior information: state components and their values.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ExteriorState {
    /// State component indices.
    pub indices: Vec<usize>,
    /// Values.
    pub values: Vec<f32>,
}

/// A validated partial observation of the full state: which components were
/// measured, their values, and the measurement covariance over them (block
/// diagonal across agents, row-major `m x m`).
#[derive(Debug, Clone, PartialEq)]
pub struct ObservedState {
    /// Measured state component indices, in the order of `values`.
    pub indices: Vec<usize>,
    /// Measured values.
    pub values: Vec<f64>,
    /// Covariance over `indices`.
    pub covariance: Vec<f64>,
}

/// Checks an agent's covariance input and expands it to a full `d x d` matrix
/// (`default_std` per component when empty).
fn agent_covariance(obs: &Observation, d: usize, default_std: &[f64]) -> Result<Vec<f64>, ServiceError> {
    let cov = &obs.covariance;
    if let Some(i) = cov.iter().position(|v| !v.is_finite()) {
        return Err(ServiceError::invalid(format!("covariance[{i}]"), format!("{} is not finite", cov[i])));
    }
    let mut full = vec![0.0; d * d];
    if cov.is_empty() {
        for (i, s) in default_std.iter().enumerate() {
            full[i * d + i] = s * s;
        }
    } else if cov.len() == d {
        if let Some(i) = cov.iter().position(|v| *v <= 0.0) {
            return Err(ServiceError::invalid(
                format!("covariance[{i}]"),
                format!("variance {} is not positive", cov[i]),
            ));
        }
        for (i, v) in cov.iter().enumerate() {
            full[i * d + i] = *v;
        }
    } else if cov.len() == d * d {
        for i in 0..d {
            for j in 0..i {
                let (a, b) = (cov[i * d + j], cov[j * d + i]);
                if (a - b).abs() > 1e-9 * (1.0 + a.abs().max(b.abs())) {
                    return Err(ServiceError::invalid(
                        format!("covariance[{}]", i * d + j),
                        format!("matrix is not symmetric ({a} vs {b} at [{j}][{i}])"),
                    ));
                }
            }
        }
        if !positive_definite(cov, d) {
            return Err(ServiceError::invalid("covariance", "matrix is not positive definite"));
        }
        full.copy_from_slice(cov);
    } else {
        return Err(ServiceError::invalid(
            "covariance",
            format!("has {} values; give none, {d} variances or {} (d x d)", cov.len(), d * d),
        ));
    }
    Ok(full)
}

/// Cholesky test for positive definiteness of a symmetric row-major matrix.
fn positive_definite(m: &[f64], d: usize) -> bool {
    let mut l = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..=i {
            let sum: f64 = (0..j).map(|k| l[i * d + k] * l[j * d + k]).sum();
            if i == j {
                let v = m[i * d + i] - sum;
                if v.is_nan() || v <= 0.0 {
                    return false;
                }
                l[i * d + i] = v.sqrt();
            } else {
                l[i * d + j] = (m[i * d + j] - sum) / l[j * d + j];
            }
        }
    }
    true
}

/// Validates the agents of one observation set against the layout: known ids,
/// no duplicates, the right number of finite values, valid covariances.
/// Returns `(agent position, values, d x d covariance)` per observation.
/// One checked observation: agent position in the layout, values, `d x d` covariance.
type CheckedObservation = (usize, Vec<f64>, Vec<f64>);

fn check_agents(
    list: &str,
    agents: &[Observation],
    layout: &AgentLayout,
    measurement_std: &[f64],
) -> Result<Vec<CheckedObservation>, ServiceError> {
    let mut seen = vec![false; layout.agents().len()];
    let mut out = Vec::with_capacity(agents.len());
    for (n, obs) in agents.iter().enumerate() {
        let at = |e: ServiceError| e.under(&format!("{list}[{n}]"));
        let Some(pos) = layout.position(&obs.agent_id) else {
            let what =
                if obs.agent_id.is_empty() { "is empty".to_string() } else { format!("'{}' is unknown", obs.agent_id) };
            return Err(at(ServiceError::invalid(
                "agent_id",
                format!("{what} (this model's agents: {})", layout.ids()),
            )));
        };
        if std::mem::replace(&mut seen[pos], true) {
            return Err(at(ServiceError::invalid("agent_id", format!("agent '{}' appears twice", obs.agent_id))));
        }
        let agent = &layout.agents()[pos];
        let d = agent.state_indices.len();
        if obs.values.len() != d {
            return Err(at(ServiceError::invalid(
                "values",
                format!(
                    "has {} values; agent '{}' has {d} components ({})",
                    obs.values.len(),
                    agent.id,
                    agent.components.join(", ")
                ),
            )));
        }
        if let Some(i) = obs.values.iter().position(|v| !v.is_finite()) {
            return Err(at(ServiceError::invalid(format!("values[{i}]"), format!("{} is not finite", obs.values[i]))));
        }
        let default_std: Vec<f64> = agent.state_indices.iter().map(|&i| measurement_std[i]).collect();
        let cov = agent_covariance(obs, d, &default_std).map_err(at)?;
        out.push((pos, obs.values.clone(), cov));
    }
    Ok(out)
}

/// A measured value may lie this many of its measurement standard deviations
/// outside its component's physical domain (noise can push a small population
/// below zero); farther out it is refused as impossible.
pub const MEASUREMENT_DOMAIN_SIGMAS: f64 = 6.0;

/// Checks one agent's values against the domains of its components: exactly
/// (`sd` = None: states that are used as they are), or with a tolerance of
/// [`MEASUREMENT_DOMAIN_SIGMAS`] standard deviations per value (measurements).
fn check_domain(layout: &AgentLayout, pos: usize, values: &[f64], sd: Option<&[f64]>) -> Result<(), ServiceError> {
    let agent = &layout.agents()[pos];
    for (j, (&i, &v)) in agent.state_indices.iter().zip(values).enumerate() {
        let domain = layout.domain(i);
        let tolerance = sd.map_or(0.0, |sd| MEASUREMENT_DOMAIN_SIGMAS * sd[j]);
        if !domain.contains(v) && domain.distance(v) > tolerance {
            let name = &layout.state_components()[i];
            let message = match sd {
                None => format!("{name} is {v}; it {}", domain.describe()),
                Some(sd) => format!(
                    "{name} is {v}, more than {MEASUREMENT_DOMAIN_SIGMAS} measurement standard deviations ({}) from a possible value; it {}",
                    sd[j],
                    domain.describe()
                ),
            };
            return Err(ServiceError::invalid(format!("values[{j}]"), message));
        }
    }
    Ok(())
}

impl MeasurementInput {
    /// Validates the observed agents (the timestamp's order is checked by the
    /// scene, which knows the previous one) into a partial observation of the
    /// state and the exterior information; errors carry paths relative to the
    /// measurement.
    pub fn observed_state(
        &self,
        layout: &AgentLayout,
        measurement_std: &[f64],
    ) -> Result<(f64, ObservedState, ExteriorState), ServiceError> {
        let timestamp = match self.timestamp {
            None => return Err(ServiceError::invalid("timestamp", "is required")),
            Some(t) if !t.is_finite() => return Err(ServiceError::invalid("timestamp", format!("{t} is not finite"))),
            Some(t) => t,
        };
        let mut exterior = ExteriorState::default();
        let exterior_agents = check_agents("exterior", &self.exterior, layout, measurement_std)?;
        for (n, (pos, values, _)) in exterior_agents.iter().enumerate() {
            // Exterior values are written into the particles as they are: they must be possible states.
            check_domain(layout, *pos, values, None).map_err(|e| e.under(&format!("exterior[{n}]")))?;
        }
        for (pos, values, _) in exterior_agents {
            if let Some(n) = self.agents.iter().position(|o| o.agent_id == layout.agents()[pos].id) {
                return Err(ServiceError::invalid(
                    format!("agents[{n}].agent_id"),
                    format!("agent '{}' is given as exterior information too", layout.agents()[pos].id),
                ));
            }
            exterior.indices.extend_from_slice(&layout.agents()[pos].state_indices);
            exterior.values.extend(values.iter().map(|v| *v as f32));
        }
        if let Some(i) = exterior.values.iter().position(|v| !v.is_finite()) {
            return Err(ServiceError::invalid("exterior", format!("value {i} overflows f32")));
        }
        let checked = check_agents("agents", &self.agents, layout, measurement_std)?;
        for (n, (pos, values, cov)) in checked.iter().enumerate() {
            let d = values.len();
            let sd: Vec<f64> = (0..d).map(|i| cov[i * d + i].sqrt()).collect();
            check_domain(layout, *pos, values, Some(&sd)).map_err(|e| e.under(&format!("agents[{n}]")))?;
        }
        let m: usize = checked.iter().map(|(_, v, _)| v.len()).sum();
        let mut observed = ObservedState {
            indices: Vec::with_capacity(m),
            values: Vec::with_capacity(m),
            covariance: vec![0.0; m * m],
        };
        for (pos, values, cov) in checked {
            let agent = &layout.agents()[pos];
            let (offset, d) = (observed.indices.len(), values.len());
            observed.indices.extend_from_slice(&agent.state_indices);
            observed.values.extend_from_slice(&values);
            for i in 0..d {
                for j in 0..d {
                    observed.covariance[(offset + i) * m + offset + j] = cov[i * d + j];
                }
            }
        }
        Ok((timestamp, observed, exterior))
    }
}

impl OneOffRequest {
    /// Validates the history into a `[history_len, S]` window (the last
    /// `history_len` steps; every agent must appear in each of them).
    pub fn history_window(
        &self,
        layout: &AgentLayout,
        history_len: usize,
        limits: &Limits,
    ) -> Result<Vec<f32>, ServiceError> {
        if !self.timestamp.is_finite() {
            return Err(ServiceError::invalid("timestamp", format!("{} is not finite", self.timestamp)));
        }
        let steps = self.history.len();
        if steps < history_len || steps > limits.max_history_steps {
            return Err(ServiceError::invalid(
                "history",
                format!(
                    "has {steps} steps; this model needs at least {history_len} (at most {})",
                    limits.max_history_steps
                ),
            ));
        }
        let dim = layout.state_dim();
        let unit = vec![1.0; dim];
        let mut window = Vec::with_capacity(history_len * dim);
        for (k, step) in self.history.iter().enumerate() {
            let checked = check_agents("agents", step, layout, &unit).map_err(|e| e.under(&format!("history[{k}]")))?;
            if checked.len() != layout.agents().len() {
                let missing: Vec<&str> = layout
                    .agents()
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| !checked.iter().any(|(p, _, _)| p == i))
                    .map(|(_, a)| a.id.as_str())
                    .collect();
                return Err(ServiceError::invalid(
                    format!("history[{k}].agents"),
                    format!("agents {missing:?} are missing; every history step needs every agent"),
                ));
            }
            if k + history_len >= steps {
                let mut state = vec![0.0f32; dim];
                for (pos, values, _) in &checked {
                    for (&i, v) in layout.agents()[*pos].state_indices.iter().zip(values) {
                        state[i] = *v as f32;
                    }
                }
                if let Some(i) = state.iter().position(|v| !v.is_finite()) {
                    return Err(ServiceError::invalid(format!("history[{k}]"), format!("component {i} overflows f32")));
                }
                if let Err((_, message)) = layout.check_state(&state) {
                    return Err(ServiceError::invalid(format!("history[{k}]"), message));
                }
                window.extend_from_slice(&state);
            }
        }
        Ok(window)
    }
}

/// Checks a scene id: 1 to 128 characters of `A-Z a-z 0-9 . _ : -` (it appears in URLs and logs).
pub fn check_scene_id(id: &str) -> Result<(), ServiceError> {
    if id.is_empty() {
        return Err(ServiceError::invalid("scene_id", "is required"));
    }
    if id.len() > 128 {
        return Err(ServiceError::invalid("scene_id", format!("has {} characters (at most 128)", id.len())));
    }
    if let Some(c) = id.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | ':' | '-'))) {
        return Err(ServiceError::invalid("scene_id", format!("character {c:?} is not allowed (A-Z a-z 0-9 . _ : -)")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::DynamicSystem;
    use gantrack_core::systems::lotka_volterra::{LotkaVolterra, LvSettings};

    fn lv() -> AgentLayout {
        // The agents alone: every value allowed (the tests add domains where they test them).
        AgentLayout::new(LotkaVolterra { settings: LvSettings::default() }.agents(), 2)
    }

    fn obs(id: &str, values: &[f64]) -> Observation {
        Observation { agent_id: id.into(), values: values.to_vec(), covariance: vec![] }
    }

    fn field_of(r: Result<(f64, ObservedState, ExteriorState), ServiceError>) -> String {
        r.unwrap_err().field
    }

    #[test]
    fn measurement_validation_names_the_field() {
        let std = [0.1, 0.2];
        let m = |agents: Vec<Observation>| MeasurementInput { timestamp: Some(1.0), agents, exterior: vec![] };
        let (t, ok, ext) = m(vec![obs("predator", &[2.0]), obs("prey", &[1.0])]).observed_state(&lv(), &std).unwrap();
        assert!(ext.indices.is_empty());
        assert_eq!(t, 1.0);
        assert_eq!(ok.indices, vec![1, 0]);
        assert_eq!(ok.values, vec![2.0, 1.0]);
        assert!((ok.covariance[0] - 0.04).abs() < 1e-12 && (ok.covariance[3] - 0.01).abs() < 1e-12);
        assert_eq!(ok.covariance[1], 0.0);

        assert_eq!(field_of(m(vec![obs("wolf", &[1.0])]).observed_state(&lv(), &std)), "agents[0].agent_id");
        assert_eq!(
            field_of(m(vec![obs("prey", &[1.0]), obs("prey", &[1.0])]).observed_state(&lv(), &std)),
            "agents[1].agent_id"
        );
        assert_eq!(field_of(m(vec![obs("prey", &[1.0, 2.0])]).observed_state(&lv(), &std)), "agents[0].values");
        assert_eq!(field_of(m(vec![obs("prey", &[f64::NAN])]).observed_state(&lv(), &std)), "agents[0].values[0]");
        assert_eq!(field_of(m(vec![obs("prey", &[f64::INFINITY])]).observed_state(&lv(), &std)), "agents[0].values[0]");
        let mut bad_cov = obs("prey", &[1.0]);
        bad_cov.covariance = vec![-1.0];
        assert_eq!(field_of(m(vec![bad_cov]).observed_state(&lv(), &std)), "agents[0].covariance[0]");
        let missing_time = MeasurementInput { timestamp: None, ..m(vec![]) };
        assert_eq!(field_of(missing_time.observed_state(&lv(), &std)), "timestamp");
        let nan_time = MeasurementInput { timestamp: Some(f64::NAN), ..m(vec![]) };
        assert_eq!(field_of(nan_time.observed_state(&lv(), &std)), "timestamp");
        let ext = MeasurementInput { exterior: vec![obs("prey", &[1.0, 2.0])], ..m(vec![]) };
        assert_eq!(field_of(ext.observed_state(&lv(), &std)), "exterior[0].values");
        let both = MeasurementInput { exterior: vec![obs("prey", &[1.0])], ..m(vec![obs("prey", &[1.0])]) };
        assert_eq!(field_of(both.observed_state(&lv(), &std)), "agents[0].agent_id");
        let ext = MeasurementInput { exterior: vec![obs("prey", &[1.5])], ..m(vec![obs("predator", &[2.0])]) };
        let (_, observed, exterior) = ext.observed_state(&lv(), &std).unwrap();
        assert_eq!((observed.indices, exterior.indices, exterior.values), (vec![1], vec![0], vec![1.5]));
        // No agents: a pure prediction step.
        assert!(m(vec![]).observed_state(&lv(), &std).unwrap().1.indices.is_empty());
    }

    #[test]
    fn full_covariances_must_be_symmetric_positive_definite() {
        let layout = AgentLayout::new(gantrack_core::systems::single_agent(2), 2);
        let with = |cov: Vec<f64>| Observation { agent_id: "agent".into(), values: vec![0.0, 0.0], covariance: cov };
        let run = |o: Observation| {
            MeasurementInput { timestamp: Some(0.0), agents: vec![o], exterior: vec![] }
                .observed_state(&layout, &[1.0, 1.0])
        };
        assert!(run(with(vec![2.0, 0.5, 0.5, 1.0])).is_ok());
        assert_eq!(run(with(vec![2.0, 0.5, 0.4, 1.0])).unwrap_err().field, "agents[0].covariance[2]");
        assert!(run(with(vec![1.0, 2.0, 2.0, 1.0])).unwrap_err().message.contains("positive definite"));
        assert!(run(with(vec![1.0, 2.0, 3.0])).unwrap_err().message.contains("give none, 2 variances or 4"));
    }

    #[test]
    fn plans_apply_defaults_and_limits() {
        let (l, d) = (Limits::default(), Defaults::default());
        let p = PredictionSpec::default().plan(&l, &d, 25, 2, || 7).unwrap();
        assert_eq!((p.horizon, p.num_samples, p.num_representatives, p.seed), (25, 100, 3, 7));
        assert_eq!(p.quantiles, DEFAULT_QUANTILES.to_vec());
        let too = |s: PredictionSpec| s.plan(&l, &d, 25, 2, || 0).unwrap_err().field;
        assert_eq!(too(PredictionSpec { horizon: 201, ..Default::default() }), "horizon");
        assert_eq!(too(PredictionSpec { num_samples: 1001, ..Default::default() }), "num_samples");
        assert_eq!(
            too(PredictionSpec { num_samples: 2, num_representatives: 3, ..Default::default() }),
            "num_representatives"
        );
        assert_eq!(too(PredictionSpec { quantiles: vec![0.5, 1.0], ..Default::default() }), "quantiles[1]");
        let huge = PredictionSpec { num_samples: 1000, horizon: 200, ..Default::default() };
        assert!(huge.plan(&l, &d, 25, 22, || 0).unwrap_err().message.contains("exceed the limit"));
        assert_eq!(PredictionSpec::default().plan(&l, &d, 0, 2, || 0).unwrap_err().field, "horizon");

        let s = SceneSpec::default().plan(&l, &d, &lv(), 3, || 3).unwrap();
        assert_eq!((s.num_particles, s.max_components, s.seed), (100, 4, 3));
        assert_eq!(s.measurement_std, vec![0.05, 0.05]);
        assert_eq!(s.initial_spread, vec![0.05, 0.05]);
        assert!(s.initial_history.is_none());
        let bad = |s: SceneSpec| s.plan(&l, &d, &lv(), 3, || 0).unwrap_err().field;
        assert_eq!(bad(SceneSpec { initial_spread: vec![-1.0], ..Default::default() }), "options.initial_spread[0]");
        assert_eq!(bad(SceneSpec { process_noise: vec![0.1, -0.1], ..Default::default() }), "options.process_noise[1]");
        let noisy = SceneSpec { process_noise: vec![0.05], ..Default::default() }.plan(&l, &d, &lv(), 3, || 0).unwrap();
        assert_eq!(noisy.process_noise, vec![0.05, 0.05]);
        let quiet = SceneSpec::default().plan(&l, &d, &lv(), 3, || 0).unwrap();
        assert_eq!(quiet.process_noise, vec![0.0, 0.0]);
        let step = |x: f64| vec![obs("prey", &[x]), obs("predator", &[x])];
        let short = SceneSpec { initial_history: vec![step(1.0), step(2.0)], ..Default::default() };
        assert_eq!(bad(short), "options.initial_history");
        let mut gap = SceneSpec {
            initial_history: vec![step(1.0), step(2.0), step(3.0)],
            initial_timestamp: 4.0,
            ..Default::default()
        };
        let ok = gap.plan(&l, &d, &lv(), 3, || 0).unwrap();
        assert_eq!(ok.initial_history, Some((vec![1.0, 1.0, 2.0, 2.0, 3.0, 3.0], 4.0)));
        gap.initial_history[2][1].values = vec![f64::NAN];
        assert_eq!(bad(gap), "options.initial_history[2].agents[1].values[0]");
        assert_eq!(bad(SceneSpec { num_particles: 5001, ..Default::default() }), "options.num_particles");
        assert_eq!(
            bad(SceneSpec { measurement_std: vec![1.0, 2.0, 3.0], ..Default::default() }),
            "options.measurement_std"
        );
        assert_eq!(bad(SceneSpec { measurement_std: vec![0.0], ..Default::default() }), "options.measurement_std[0]");
        assert_eq!(
            bad(SceneSpec { num_particles: 2, max_components: 3, ..Default::default() }),
            "options.max_components"
        );
    }

    #[test]
    fn scene_plans_take_the_cards_tracking_defaults_unless_overridden() {
        use gantrack_core::model::tracking::{ComponentNoiseSpec, NoiseKind};
        use gantrack_infer::tracking::ComponentNoise;
        let (l, d) = (Limits::default(), Defaults::default());
        let card = TrackingDefaults {
            particles: 250,
            process_noise: vec![ComponentNoiseSpec { kind: NoiseKind::Relative, std: 0.03 }; 2],
            roughening: 0.1,
            gate_level: 0.99,
            reacquire_after: 7,
            guided: false,
            fit: None,
        };
        let plan = |s: SceneSpec| s.plan_for_model(&l, &d, Some(&card), &lv(), 3, || 0);
        let p = plan(SceneSpec::default()).unwrap();
        assert_eq!((p.num_particles, p.tracking.particles), (250, 250));
        assert_eq!(p.process_noise, vec![0.03; 2]);
        assert_eq!((p.tracking.gate_level, p.tracking.reacquire_after, p.tracking.roughening), (0.99, 7, 0.1));
        let o = plan(SceneSpec {
            num_particles: 50,
            process_noise: vec![0.1],
            gate_level: Some(0.0),
            reacquire_after: Some(2),
            student_t_dof: Some(4.0),
            ..Default::default()
        })
        .unwrap();
        assert_eq!((o.num_particles, o.tracking.particles, o.tracking.gate_level), (50, 50, 0.0));
        assert_eq!(o.tracking.noise, vec![ComponentNoise::Relative(0.1); 2]);
        assert_eq!((o.tracking.reacquire_after, o.student_t_dof), (2, Some(4.0)));
        let bad = |s: SceneSpec| plan(s).unwrap_err().field;
        assert_eq!(bad(SceneSpec { gate_level: Some(1.0), ..Default::default() }), "options.gate_level");
        assert_eq!(bad(SceneSpec { student_t_dof: Some(0.0), ..Default::default() }), "options.student_t_dof");
        assert_eq!(bad(SceneSpec { reacquire_after: Some(5000), ..Default::default() }), "options.reacquire_after");
        // Without a card: the server's particle default, no process noise, the standard gate.
        let p = SceneSpec::default().plan(&l, &d, &lv(), 3, || 0).unwrap();
        assert_eq!((p.num_particles, p.tracking.gate_level), (100, 0.999_999));
    }

    #[test]
    fn history_windows_take_the_last_steps_and_need_every_agent() {
        let l = Limits::default();
        let step = |x: f64| vec![obs("prey", &[x]), obs("predator", &[x + 10.0])];
        let req = OneOffRequest { history: (0..5).map(|k| step(k as f64)).collect(), ..Default::default() };
        assert_eq!(req.history_window(&lv(), 3, &l).unwrap(), vec![2.0, 12.0, 3.0, 13.0, 4.0, 14.0]);
        assert_eq!(req.history_window(&lv(), 6, &l).unwrap_err().field, "history");
        let mut gap = req.clone();
        gap.history[1].pop();
        assert_eq!(gap.history_window(&lv(), 3, &l).unwrap_err().field, "history[1].agents");
        let mut nan = req.clone();
        nan.history[4][1].values[0] = f64::NAN;
        assert_eq!(nan.history_window(&lv(), 3, &l).unwrap_err().field, "history[4].agents[1].values[0]");
        let mut big = req.clone();
        big.history[4][0].values[0] = 1e300;
        assert_eq!(big.history_window(&lv(), 3, &l).unwrap_err().field, "history[4]");
        // A model with the logarithmic encoding refuses non-positive histories.
        let positive = lv().with_positive_states(true);
        assert_eq!(req.history_window(&positive, 3, &l).unwrap(), req.history_window(&lv(), 3, &l).unwrap());
        let mut zero = req.clone();
        zero.history[4][0].values[0] = 0.0;
        assert!(zero.history_window(&lv(), 3, &l).is_ok());
        let e = zero.history_window(&positive, 3, &l).unwrap_err();
        assert_eq!(e.field, "history[4]");
        assert!(e.message.contains("prey.x is 0"), "{}", e.message);
    }

    #[test]
    fn impossible_values_are_refused_and_measurements_get_their_noise() {
        let layout = lv().with_domains(vec![gantrack_core::systems::ValueDomain::Positive; 2]);
        let std = [0.05, 0.05];
        let m = |agents: Vec<Observation>, exterior: Vec<Observation>| MeasurementInput {
            timestamp: Some(1.0),
            agents,
            exterior,
        };
        // Up to 6 standard deviations below zero is noise; farther is impossible.
        assert!(m(vec![obs("prey", &[-0.29])], vec![]).observed_state(&layout, &std).is_ok());
        let e = m(vec![obs("predator", &[1.0]), obs("prey", &[-0.31])], vec![]).observed_state(&layout, &std);
        let e = e.unwrap_err();
        assert_eq!(e.field, "agents[1].values[0]");
        assert!(e.message.contains("prey.x is -0.31") && e.message.contains("must be positive"), "{}", e.message);
        // A wider measurement covariance widens the tolerance.
        let mut wide = obs("prey", &[-0.5]);
        wide.covariance = vec![0.01];
        assert!(m(vec![wide], vec![]).observed_state(&layout, &std).is_ok());
        // Exterior values go into the particles as they are: no tolerance.
        let e = m(vec![], vec![obs("prey", &[-0.01])]).observed_state(&layout, &std).unwrap_err();
        assert_eq!(e.field, "exterior[0].values[0]");
    }

    #[test]
    fn scene_ids_are_checked() {
        assert!(check_scene_id("scene-1.a_b:c").is_ok());
        assert!(check_scene_id("").is_err());
        assert!(check_scene_id("a/b").unwrap_err().message.contains("'/'"));
        assert!(check_scene_id(&"x".repeat(129)).is_err());
    }
}
