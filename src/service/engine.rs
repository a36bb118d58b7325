//! The protocol-free core of the server: models, scenes, the worker pool and the
//! limits. The gRPC and HTTP adapters translate their messages into calls here
//! and the results back; they hold no state of their own.
//!
//! Scenes live in a table keyed by id. Each has an async mutex, taken before its
//! job is queued on the worker pool, so the messages of one scene run one at a
//! time and in order without blocking a worker while waiting, and different
//! scenes run in parallel. The table enforces the scene cap and the server-wide
//! particle budget; idle scenes are removed by [`Engine::expire_idle`], which a
//! background task calls.
//!
//! Scene lifetime: a scene lives until it is closed or idle for the idle
//! timeout. A scene created by a Track stream's message is *bound* to that
//! stream while it runs ([`Engine::bind_stream`]); when its last stream ends it
//! becomes *evictable*: it stays (a client that reconnects finds it), but when
//! the scene cap or the particle budget is reached, a new scene evicts the
//! least recently used evictable scenes first instead of being refused. Scenes
//! opened explicitly (OpenScene, `POST /v1/scenes`) or created by unary
//! messages are never evicted, only closed or expired.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tokio::sync::watch;
use tracing::{Instrument, info, info_span, warn};

use super::config::{Defaults, Limits, ServeConfig};
use super::error::{ErrorKind, ServiceError};
use super::models::{ModelRegistry, ModelSet, ServedModel};
use super::pool::WorkerPool;
use super::prediction::{PredictionOutput, predict_from_history, summarise};
use super::request::{MeasurementInput, OneOffRequest, PredictionSpec, ScenePlan, SceneSpec, check_scene_id};
use super::scene::{SceneEstimate, SceneState};
use super::time::check_timestamp;

/// How a scene came to exist (decides whether it can be evicted, see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneOrigin {
    /// OpenScene or `POST /v1/scenes`.
    Explicit,
    /// The first message of a Track stream.
    Stream,
    /// UpdateScene or `POST /v1/scenes/{id}/measurements`.
    Unary,
}

/// A scene in the table.
pub struct SceneSlot {
    id: String,
    origin: SceneOrigin,
    // Track streams bound to the scene now.
    streams: AtomicU64,
    // Set when the last stream of a stream-created scene ended (cleared when one binds again).
    released: AtomicBool,
    model: Arc<ServedModel>,
    plan: ScenePlan,
    span: tracing::Span,
    last_used_ms: AtomicU64,
    measurements: AtomicU64,
    state: Arc<tokio::sync::Mutex<SceneState>>,
    // Copy of the latest estimate, readable without waiting for a running update.
    latest: Mutex<SceneEstimate>,
}

/// What a caller sees of a scene.
#[derive(Debug, Clone)]
pub struct SceneView {
    /// Id.
    pub id: String,
    /// The scene's model (kept by the scene across reloads).
    pub model: Arc<ServedModel>,
    /// Options after defaults.
    pub plan: ScenePlan,
    /// Measurements accepted.
    pub measurements: u64,
    /// Seconds since the last accepted message.
    pub idle_seconds: f64,
    /// Seconds until expiry if it stays idle.
    pub expires_in_seconds: f64,
    /// Latest estimate.
    pub estimate: SceneEstimate,
    /// Whether a new scene may evict it when the server is full.
    pub evictable: bool,
}

impl SceneSlot {
    fn evictable(&self) -> bool {
        self.released.load(Ordering::SeqCst) && self.streams.load(Ordering::SeqCst) == 0
    }
}

/// A Track stream's hold on its scene ([`Engine::bind_stream`]); dropping it
/// (the stream ended) releases the scene.
pub struct StreamBinding {
    slot: Arc<SceneSlot>,
    epoch: Instant,
}

impl Drop for StreamBinding {
    fn drop(&mut self) {
        let slot = &self.slot;
        slot.last_used_ms.store(self.epoch.elapsed().as_millis() as u64, Ordering::SeqCst);
        if slot.streams.fetch_sub(1, Ordering::SeqCst) == 1 && slot.origin == SceneOrigin::Stream {
            slot.released.store(true, Ordering::SeqCst);
            slot.span.in_scope(|| info!("track stream ended; the scene is evictable"));
        }
    }
}

/// The answer to one scene message.
#[derive(Debug, Clone)]
pub struct UpdateOutput {
    /// Scene id.
    pub scene_id: String,
    /// The scene's model.
    pub model: Arc<ServedModel>,
    /// Whether this message created the scene.
    pub created: bool,
    /// Estimate after the update.
    pub estimate: SceneEstimate,
    /// Prediction, when asked and the scene is tracking.
    pub prediction: Option<PredictionOutput>,
}

/// The server core (share it in an `Arc`).
pub struct Engine {
    registry: Arc<ModelRegistry>,
    pool: WorkerPool,
    limits: Limits,
    defaults: Defaults,
    idle_timeout: Duration,
    scenes: Mutex<HashMap<String, Arc<SceneSlot>>>,
    particles_in_use: AtomicU64,
    seeds: Mutex<StdRng>,
    epoch: Instant,
    shutting_down: AtomicBool,
    shutdown: watch::Sender<bool>,
}

impl Engine {
    /// An engine for the configuration; models are not loaded yet (see [`Engine::load_models`]).
    pub fn new(config: &ServeConfig) -> Self {
        Self {
            registry: Arc::new(ModelRegistry::new(config.models_dir.clone(), config.default_model.clone())),
            pool: WorkerPool::new(config.worker_count(), config.limits.max_queue),
            limits: config.limits.clone(),
            defaults: config.defaults.clone(),
            idle_timeout: config.scene_idle_timeout(),
            scenes: Mutex::new(HashMap::new()),
            particles_in_use: AtomicU64::new(0),
            seeds: Mutex::new(StdRng::from_os_rng()),
            epoch: Instant::now(),
            shutting_down: AtomicBool::new(false),
            shutdown: watch::channel(false).0,
        }
    }

    /// The limits.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The worker pool.
    pub fn pool(&self) -> &WorkerPool {
        &self.pool
    }

    /// The model registry.
    pub fn registry(&self) -> &ModelRegistry {
        &self.registry
    }

    /// Ready: models loaded and not shutting down.
    pub fn is_ready(&self) -> bool {
        self.registry.is_ready() && !self.is_shutting_down()
    }

    /// Whether shutdown has begun.
    pub fn is_shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::SeqCst)
    }

    /// Starts the shutdown: streams stop reading after their current message.
    pub fn begin_shutdown(&self) {
        self.shutting_down.store(true, Ordering::SeqCst);
        self.shutdown.send_replace(true);
    }

    /// Watches the shutdown flag.
    pub fn shutdown_signal(&self) -> watch::Receiver<bool> {
        self.shutdown.subscribe()
    }

    fn draw_seed(&self) -> u64 {
        self.seeds.lock().unwrap_or_else(|p| p.into_inner()).random()
    }

    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    /// (Re)loads the models off the reactor; a failure keeps the old set.
    pub async fn load_models(&self) -> Result<Arc<ModelSet>, ServiceError> {
        let started = Instant::now();
        // Loading reads files and hashes weights: blocking work, but not the pool's
        // (a reload must not wait behind a queue of filter updates).
        let registry_dir = self.registry.dir().display().to_string();
        let registry = self.registry.clone();
        let result = tokio::task::spawn_blocking(move || registry.reload())
            .await
            .map_err(|e| ServiceError::internal(format!("model load task failed: {e}")))
            .and_then(|r| r);
        let outcome = if result.is_ok() { "ok" } else { "error" };
        metrics::counter!("gantrack_model_reloads_total", "outcome" => outcome).increment(1);
        match &result {
            Ok(set) => {
                metrics::gauge!("gantrack_models_loaded").set(set.models.len() as f64);
                for m in &set.models {
                    info!(
                        model = %m.id, system = %m.model.card.system.kind, state_dim = m.state_dim(),
                        history_len = m.history_len(), sha256 = %m.model.card.weights_sha256,
                        "model loaded"
                    );
                }
                info!(dir = %registry_dir, default = %set.default_id, elapsed_ms = started.elapsed().as_millis() as u64, "models ready");
            }
            Err(e) => warn!(dir = %registry_dir, error = %e, "model load failed"),
        }
        result
    }

    /// The current model set.
    pub fn models(&self) -> Result<Arc<ModelSet>, ServiceError> {
        self.registry.current()
    }

    /// One-off prediction from a given history; also returns the model used.
    pub async fn predict(&self, request: OneOffRequest) -> Result<(Arc<ServedModel>, PredictionOutput), ServiceError> {
        let model = self.models()?.get(&request.model)?;
        check_timestamp("timestamp", request.timestamp, model.time_step)?;
        let window = request.history_window(&model.layout, model.history_len(), &self.limits)?;
        let plan = request
            .options
            .plan(&self.limits, &self.defaults, self.defaults.horizon, model.state_dim(), || self.draw_seed())
            .map_err(|e| e.under("options"))?;
        let timestamp = request.timestamp;
        let job_model = model.clone();
        let out = self
            .pool
            .run(move || {
                let started = Instant::now();
                let out = predict_from_history(&job_model, &window, &plan, timestamp);
                metrics::histogram!("gantrack_prediction_duration_seconds").record(started.elapsed().as_secs_f64());
                out
            })
            .await??;
        Ok((model, out))
    }

    fn lookup(&self, id: &str) -> Option<Arc<SceneSlot>> {
        self.scenes.lock().unwrap_or_else(|p| p.into_inner()).get(id).cloned()
    }

    /// Creates a scene; ALREADY_EXISTS if the id is taken.
    pub async fn open_scene(&self, id: &str, spec: &SceneSpec) -> Result<SceneView, ServiceError> {
        let (slot, created) = self.get_or_create(id, Some(spec), true, SceneOrigin::Explicit).await?;
        debug_assert!(created);
        Ok(self.view(&slot))
    }

    /// The scene, or a new one with `spec` if it does not exist.
    async fn get_or_create(
        &self,
        id: &str,
        spec: Option<&SceneSpec>,
        must_create: bool,
        origin: SceneOrigin,
    ) -> Result<(Arc<SceneSlot>, bool), ServiceError> {
        check_scene_id(id)?;
        if let Some(slot) = self.lookup(id) {
            if must_create {
                return Err(ServiceError {
                    kind: ErrorKind::AlreadyExists,
                    message: format!("scene '{id}' exists already"),
                    field: "scene_id".into(),
                });
            }
            return Ok((slot, false));
        }
        if self.is_shutting_down() {
            return Err(ServiceError::new(ErrorKind::Unavailable, "the server is shutting down"));
        }
        let default_spec = SceneSpec::default();
        let spec = spec.unwrap_or(&default_spec);
        let model = self.models()?.get(&spec.model).map_err(|e| ServiceError { field: "options.model".into(), ..e })?;
        let plan = spec.plan(&self.limits, &self.defaults, &model.layout, model.history_len(), || self.draw_seed())?;
        if plan.initial_history.is_some() {
            check_timestamp("options.initial_timestamp", spec.initial_timestamp, model.time_step)?;
        }
        // Building the filter draws the initial particles: CPU work for large scenes.
        let (model_for_job, plan_for_job) = (model.clone(), plan.clone());
        let state = self.pool.run(move || SceneState::new(model_for_job, plan_for_job)).await??;
        let slot = Arc::new(SceneSlot {
            id: id.to_string(),
            origin,
            streams: AtomicU64::new(0),
            released: AtomicBool::new(false),
            span: info_span!("scene", scene_id = %id, model = %model.id),
            latest: Mutex::new(state.estimate().clone()),
            model,
            plan,
            last_used_ms: AtomicU64::new(self.now_ms()),
            measurements: AtomicU64::new(0),
            state: Arc::new(tokio::sync::Mutex::new(state)),
        });
        let mut table = self.scenes.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(existing) = table.get(id) {
            // Another request created it while we built ours.
            if must_create {
                return Err(ServiceError {
                    kind: ErrorKind::AlreadyExists,
                    message: format!("scene '{id}' exists already"),
                    field: "scene_id".into(),
                });
            }
            return Ok((existing.clone(), false));
        }
        let particles = slot.plan.num_particles as u64;
        self.evict_for(&mut table, particles);
        if table.len() >= self.limits.max_scenes {
            return Err(ServiceError::exhausted(format!(
                "{} scenes are open (limit {}); close one or wait for idle scenes to expire",
                table.len(),
                self.limits.max_scenes
            )));
        }
        let in_use = self.particles_in_use.load(Ordering::SeqCst);
        if in_use + particles > self.limits.max_total_particles as u64 {
            return Err(ServiceError::exhausted(format!(
                "{in_use} particles are in use and this scene needs {particles} (server limit {})",
                self.limits.max_total_particles
            )));
        }
        self.particles_in_use.fetch_add(particles, Ordering::SeqCst);
        table.insert(id.to_string(), slot.clone());
        metrics::gauge!("gantrack_active_scenes").set(table.len() as f64);
        metrics::counter!("gantrack_scenes_created_total").increment(1);
        slot.span.in_scope(|| info!(particles, components = slot.plan.max_components, "scene created"));
        Ok((slot, true))
    }

    /// One scene message: an optional measurement, then an optional prediction.
    /// The scene is created (with `spec`) if it does not exist.
    pub async fn update_scene(
        &self,
        id: &str,
        spec: Option<&SceneSpec>,
        measurement: Option<MeasurementInput>,
        predict: Option<PredictionSpec>,
        origin: SceneOrigin,
    ) -> Result<UpdateOutput, ServiceError> {
        let (slot, created) = self.get_or_create(id, spec, false, origin).await?;
        let span = slot.span.clone();
        let result = self.run_update(slot, created, measurement, predict).instrument(span).await;
        if created && result.is_err() {
            // A rejected creating message leaves nothing behind.
            self.remove(id, "its creating message was rejected");
        }
        result
    }

    async fn run_update(
        &self,
        slot: Arc<SceneSlot>,
        created: bool,
        measurement: Option<MeasurementInput>,
        predict: Option<PredictionSpec>,
    ) -> Result<UpdateOutput, ServiceError> {
        let model = slot.model.clone();
        let validated = match &measurement {
            Some(m) => {
                let checked =
                    m.observed_state(&model.layout, &slot.plan.measurement_std).map_err(|e| e.under("measurement"))?;
                check_timestamp("measurement.timestamp", checked.0, model.time_step)?;
                Some(checked)
            }
            None => None,
        };
        let plan = match &predict {
            Some(p) if p.horizon > 0 => Some(
                p.plan(&self.limits, &self.defaults, 0, model.state_dim(), || self.draw_seed())
                    .map_err(|e| e.under("predict"))?,
            ),
            Some(p) if *p != PredictionSpec::default() => {
                return Err(ServiceError::invalid("predict.horizon", "is required (1 or more) to predict"));
            }
            _ => None,
        };
        let max_gap = self.limits.max_gap_steps;
        let mut guard = slot.state.clone().lock_owned().await;
        let job_slot = slot.clone();
        let (estimate, prediction) = self
            .pool
            .run(move || -> Result<(SceneEstimate, Option<PredictionOutput>), ServiceError> {
                let state = &mut *guard;
                if let Some((timestamp, observed, exterior)) = &validated {
                    let started = Instant::now();
                    state.apply(*timestamp, observed, exterior, max_gap)?;
                    metrics::histogram!("gantrack_filter_update_duration_seconds")
                        .record(started.elapsed().as_secs_f64());
                    if state.estimate().tracking {
                        metrics::histogram!("gantrack_effective_sample_size")
                            .record(state.estimate().effective_sample_size);
                    }
                    job_slot.measurements.fetch_add(1, Ordering::SeqCst);
                }
                let estimate = state.estimate().clone();
                *job_slot.latest.lock().unwrap_or_else(|p| p.into_inner()) = estimate.clone();
                let prediction = match &plan {
                    Some(plan) => {
                        let started = Instant::now();
                        let out = match state.sample_futures(plan)? {
                            Some(samples) => {
                                let start = state.last_timestamp().unwrap_or(0.0);
                                Some(summarise(state.model(), samples, None, plan, start)?)
                            }
                            None => None,
                        };
                        metrics::histogram!("gantrack_prediction_duration_seconds")
                            .record(started.elapsed().as_secs_f64());
                        out
                    }
                    None => None,
                };
                Ok((estimate, prediction))
            })
            .await??;
        slot.last_used_ms.store(self.now_ms(), Ordering::SeqCst);
        Ok(UpdateOutput { scene_id: slot.id.clone(), model: slot.model.clone(), created, estimate, prediction })
    }

    fn view(&self, slot: &SceneSlot) -> SceneView {
        let idle = self.now_ms().saturating_sub(slot.last_used_ms.load(Ordering::SeqCst)) as f64 / 1000.0;
        SceneView {
            id: slot.id.clone(),
            model: slot.model.clone(),
            plan: slot.plan.clone(),
            measurements: slot.measurements.load(Ordering::SeqCst),
            idle_seconds: idle,
            expires_in_seconds: (self.idle_timeout.as_secs_f64() - idle).max(0.0),
            estimate: slot.latest.lock().unwrap_or_else(|p| p.into_inner()).clone(),
            evictable: slot.evictable(),
        }
    }

    /// Binds a Track stream to the scene `id` (if it exists): while the binding
    /// lives the scene is not evictable; when the last binding of a scene a
    /// stream created is dropped, the scene becomes evictable.
    pub fn bind_stream(&self, id: &str) -> Option<StreamBinding> {
        let slot = self.lookup(id)?;
        slot.streams.fetch_add(1, Ordering::SeqCst);
        slot.released.store(false, Ordering::SeqCst);
        Some(StreamBinding { slot, epoch: self.epoch })
    }

    /// Evicts the least recently used evictable scenes (not busy) until a new
    /// scene of `particles` fits under the scene cap and the particle budget,
    /// or none is left (the caller then refuses the new scene).
    fn evict_for(&self, table: &mut HashMap<String, Arc<SceneSlot>>, particles: u64) {
        let full = |table: &HashMap<String, Arc<SceneSlot>>| {
            table.len() >= self.limits.max_scenes
                || self.particles_in_use.load(Ordering::SeqCst) + particles > self.limits.max_total_particles as u64
        };
        if !full(table) {
            return;
        }
        let mut candidates: Vec<(u64, String)> = table
            .values()
            .filter(|s| s.evictable() && s.state.try_lock().is_ok())
            .map(|s| (s.last_used_ms.load(Ordering::SeqCst), s.id.clone()))
            .collect();
        candidates.sort();
        for (_, id) in candidates {
            if !full(table) {
                break;
            }
            if let Some(slot) = table.remove(&id) {
                self.particles_in_use.fetch_sub(slot.plan.num_particles as u64, Ordering::SeqCst);
                metrics::counter!("gantrack_scenes_evicted_total").increment(1);
                slot.span.in_scope(|| {
                    info!(
                        measurements = slot.measurements.load(Ordering::SeqCst),
                        "scene evicted: its track stream had ended and the server was full"
                    )
                });
            }
        }
        metrics::gauge!("gantrack_active_scenes").set(table.len() as f64);
    }

    /// One scene.
    pub fn scene(&self, id: &str) -> Result<SceneView, ServiceError> {
        check_scene_id(id)?;
        self.lookup(id).map(|slot| self.view(&slot)).ok_or_else(|| {
            ServiceError::not_found("scene_id", format!("no scene '{id}' (closed, expired or never opened)"))
        })
    }

    /// All scenes, sorted by id.
    pub fn scenes(&self) -> Vec<SceneView> {
        let slots: Vec<Arc<SceneSlot>> =
            self.scenes.lock().unwrap_or_else(|p| p.into_inner()).values().cloned().collect();
        let mut views: Vec<SceneView> = slots.iter().map(|s| self.view(s)).collect();
        views.sort_by(|a, b| a.id.cmp(&b.id));
        views
    }

    fn remove(&self, id: &str, reason: &str) -> bool {
        let mut table = self.scenes.lock().unwrap_or_else(|p| p.into_inner());
        let Some(slot) = table.remove(id) else {
            return false;
        };
        self.particles_in_use.fetch_sub(slot.plan.num_particles as u64, Ordering::SeqCst);
        metrics::gauge!("gantrack_active_scenes").set(table.len() as f64);
        slot.span.in_scope(|| info!(reason, measurements = slot.measurements.load(Ordering::SeqCst), "scene removed"));
        true
    }

    /// Closes a scene; NOT_FOUND if there is none.
    pub fn close_scene(&self, id: &str) -> Result<(), ServiceError> {
        check_scene_id(id)?;
        if self.remove(id, "closed") {
            Ok(())
        } else {
            Err(ServiceError::not_found("scene_id", format!("no scene '{id}'")))
        }
    }

    /// Removes scenes idle for longer than the timeout (a scene whose update is
    /// running is not idle); returns how many.
    pub fn expire_idle(&self) -> usize {
        let now = self.now_ms();
        let limit = self.idle_timeout.as_millis() as u64;
        let stale: Vec<String> = self
            .scenes
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .filter(|s| now.saturating_sub(s.last_used_ms.load(Ordering::SeqCst)) > limit && s.state.try_lock().is_ok())
            .map(|s| s.id.clone())
            .collect();
        let removed = stale.iter().filter(|id| self.remove(id, "idle timeout")).count();
        if removed > 0 {
            metrics::counter!("gantrack_scenes_expired_total").increment(removed as u64);
        }
        removed
    }

    /// How often the expiry task should run.
    pub fn expiry_interval(&self) -> Duration {
        (self.idle_timeout / 4).clamp(Duration::from_millis(100), Duration::from_secs(10))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::models::tests::{temp, write_toy_model};
    use crate::service::request::Observation;

    async fn engine(name: &str, tweak: impl FnOnce(&mut ServeConfig)) -> Engine {
        let dir = temp(name);
        write_toy_model(&dir.join("lotka-volterra"), 1);
        let mut config = ServeConfig::for_models(&dir);
        config.workers = 2;
        tweak(&mut config);
        let engine = Engine::new(&config);
        engine.load_models().await.unwrap();
        engine
    }

    fn lv(t: f64, x: f64, y: f64) -> MeasurementInput {
        MeasurementInput {
            timestamp: Some(t),
            agents: vec![
                Observation { agent_id: "prey".into(), values: vec![x], covariance: vec![] },
                Observation { agent_id: "predator".into(), values: vec![y], covariance: vec![] },
            ],
            exterior: vec![],
        }
    }

    /// A one-off request from an `h`-step history of slowly rising prey.
    fn one_off(h: usize, horizon: usize, num_samples: usize) -> OneOffRequest {
        OneOffRequest {
            history: (0..h).map(|k| lv(0.0, 1.0 + 0.01 * k as f64, 1.0).agents).collect(),
            options: PredictionSpec { horizon, num_samples, ..Default::default() },
            ..Default::default()
        }
    }

    fn spec(particles: usize) -> SceneSpec {
        SceneSpec { num_particles: particles, seed: Some(1), ..Default::default() }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn scenes_warm_up_then_track_and_reject_bad_times_without_changing() {
        let e = engine("warmup", |_| {}).await;
        let dt = e.models().unwrap().get("").unwrap().time_step;
        let h = e.models().unwrap().get("").unwrap().history_len();
        // The first measurement must observe every agent.
        let mut partial = lv(0.0, 1.0, 1.0);
        partial.agents.pop();
        let err = e.update_scene("s", Some(&spec(50)), Some(partial), None, SceneOrigin::Unary).await.unwrap_err();
        assert_eq!(err.field, "measurement.agents", "{err}");
        // A rejected creating message leaves no scene behind.
        assert_eq!(e.scene("s").unwrap_err().kind, ErrorKind::NotFound);
        e.open_scene("s", &spec(50)).await.unwrap();
        for k in 0..h {
            let out = e
                .update_scene("s", None, Some(lv(k as f64 * dt, 1.0, 1.0 + 0.01 * k as f64)), None, SceneOrigin::Unary)
                .await
                .unwrap();
            assert_eq!(out.estimate.tracking, k + 1 == h, "step {k}");
            assert_eq!(out.estimate.measurements_needed, h - k - 1);
        }
        let last = (h - 1) as f64 * dt;
        for (t, what) in [(last, "repeats"), (last - dt, "before"), (last + 0.5 * dt, "whole number")] {
            let err = e.update_scene("s", None, Some(lv(t, 1.0, 1.0)), None, SceneOrigin::Unary).await.unwrap_err();
            assert_eq!(err.field, "measurement.timestamp");
            assert!(err.message.contains(what), "{err}");
        }
        assert_eq!(e.scene("s").unwrap().measurements, h as u64);
        // A gap of three steps predicts through it.
        let out =
            e.update_scene("s", None, Some(lv(last + 3.0 * dt, 1.0, 1.1)), None, SceneOrigin::Unary).await.unwrap();
        assert_eq!(out.estimate.step, 3);
        assert_eq!(out.estimate.num_particles, 50);
        let total: f64 = out.estimate.components.iter().map(|c| c.weight).sum();
        assert!((total - 1.0).abs() < 1e-9);
        // Too long a gap is refused.
        let far = last + 3.0 * dt + 1000.0 * dt;
        assert!(
            e.update_scene("s", None, Some(lv(far, 1.0, 1.0)), None, SceneOrigin::Unary)
                .await
                .unwrap_err()
                .message
                .contains("at most")
        );
        // A prediction from the posterior.
        let predict = PredictionSpec { horizon: 5, num_samples: 12, ..Default::default() };
        let out = e.update_scene("s", None, None, Some(predict), SceneOrigin::Unary).await.unwrap();
        let p = out.prediction.unwrap();
        assert_eq!((p.samples.len(), p.times.len()), (12 * 5 * 2, 5));
        assert!((p.times[0] - (last + 4.0 * dt)).abs() < 1e-9);
        // A horizon of 0 with other prediction options is an error, not a silent no-op.
        let err = e
            .update_scene(
                "s",
                None,
                None,
                Some(PredictionSpec { num_samples: 3, ..Default::default() }),
                SceneOrigin::Unary,
            )
            .await
            .unwrap_err();
        assert_eq!(err.field, "predict.horizon");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn caps_are_enforced_with_the_right_kind() {
        let e = engine("caps", |c| {
            c.limits.max_scenes = 2;
            c.limits.max_total_particles = 300;
        })
        .await;
        e.open_scene("a", &spec(100)).await.unwrap();
        assert_eq!(e.open_scene("a", &spec(100)).await.unwrap_err().kind, ErrorKind::AlreadyExists);
        let err = e.open_scene("b", &spec(250)).await.unwrap_err();
        assert_eq!(err.kind, ErrorKind::ResourceExhausted, "{err}");
        e.open_scene("b", &spec(100)).await.unwrap();
        let err = e.open_scene("c", &spec(10)).await.unwrap_err();
        assert_eq!(err.kind, ErrorKind::ResourceExhausted);
        assert!(err.message.contains("limit 2"), "{err}");
        let err = e.open_scene("d", &spec(100_000)).await.unwrap_err();
        assert_eq!((err.kind, err.field.as_str()), (ErrorKind::InvalidArgument, "options.num_particles"));
        let err = e.open_scene("x", &SceneSpec { model: "nope".into(), ..spec(10) }).await.unwrap_err();
        assert_eq!((err.kind, err.field.as_str()), (ErrorKind::NotFound, "options.model"));
        e.close_scene("a").unwrap();
        assert_eq!(e.close_scene("a").unwrap_err().kind, ErrorKind::NotFound);
        e.open_scene("c", &spec(10)).await.unwrap();
        assert_eq!(e.scenes().iter().map(|v| v.id.as_str()).collect::<Vec<_>>(), vec!["b", "c"]);
        assert_eq!(e.scene("zzz").unwrap_err().kind, ErrorKind::NotFound);
        assert_eq!(e.scene("a/b").unwrap_err().kind, ErrorKind::InvalidArgument);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn idle_scenes_expire() {
        let e = engine("expiry", |c| c.scene_idle_timeout_s = 0.05).await;
        e.open_scene("a", &spec(10)).await.unwrap();
        assert_eq!(e.expire_idle(), 0);
        tokio::time::sleep(Duration::from_millis(120)).await;
        assert_eq!(e.expire_idle(), 1);
        assert!(e.scenes().is_empty());
        // The budget was returned: the same scene fits again.
        e.open_scene("a", &spec(10)).await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn scenes_of_ended_track_streams_make_room_for_new_ones() {
        let e = engine("evict", |c| {
            c.limits.max_scenes = 2;
            c.limits.max_total_particles = 300;
        })
        .await;
        let first = |id: &'static str, origin| {
            let e = &e;
            async move { e.update_scene(id, Some(&spec(100)), Some(lv(0.0, 1.0, 1.0)), None, origin).await.unwrap() }
        };
        // A scene created by a stream, bound while the stream runs.
        assert!(first("streamed", SceneOrigin::Stream).await.created);
        let binding = e.bind_stream("streamed").unwrap();
        e.open_scene("explicit", &spec(100)).await.unwrap();
        assert!(!e.scene("streamed").unwrap().evictable);
        // Full while the stream runs: refused.
        let err = e.open_scene("new", &spec(10)).await.unwrap_err();
        assert_eq!(err.kind, ErrorKind::ResourceExhausted, "{err}");
        // The stream ends: the scene stays (a reconnecting client finds it) but is evictable.
        drop(binding);
        let view = e.scene("streamed").unwrap();
        assert!(view.evictable && view.measurements == 1);
        // A new scene evicts it instead of being refused; the explicit one stays.
        e.open_scene("new", &spec(10)).await.unwrap();
        assert_eq!(e.scene("streamed").unwrap_err().kind, ErrorKind::NotFound);
        let ids: Vec<String> = e.scenes().iter().map(|v| v.id.clone()).collect();
        assert_eq!(ids, vec!["explicit", "new"]);
        // Particles count too: a stream scene released, then a scene that needs its particles.
        e.close_scene("new").unwrap();
        first("streamed-2", SceneOrigin::Stream).await;
        drop(e.bind_stream("streamed-2"));
        e.open_scene("big", &spec(150)).await.unwrap();
        assert_eq!(e.scene("streamed-2").unwrap_err().kind, ErrorKind::NotFound);
        // Scenes of unary messages are never evicted, and a stream that binds again holds its scene.
        e.close_scene("big").unwrap();
        first("unary", SceneOrigin::Unary).await;
        assert!(!e.scene("unary").unwrap().evictable);
        assert_eq!(e.open_scene("refused", &spec(10)).await.unwrap_err().kind, ErrorKind::ResourceExhausted);
        e.close_scene("unary").unwrap();
        first("again", SceneOrigin::Stream).await;
        drop(e.bind_stream("again"));
        let _held = e.bind_stream("again").unwrap();
        assert!(!e.scene("again").unwrap().evictable);
        assert_eq!(e.open_scene("refused", &spec(10)).await.unwrap_err().kind, ErrorKind::ResourceExhausted);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn absurd_timestamps_and_impossible_states_are_refused() {
        let e = engine("domains", |_| {}).await;
        let h = e.models().unwrap().get("").unwrap().history_len();
        let mut request = OneOffRequest { timestamp: 0.45, ..one_off(h, 3, 2) };
        let (_, out) = e.predict(request.clone()).await.unwrap();
        assert_eq!(out.times, vec![0.5, 0.55, 0.6]);
        request.timestamp = 1e308;
        assert_eq!(e.predict(request.clone()).await.unwrap_err().field, "timestamp");
        request.timestamp = 0.0;
        request.history[h - 1][0].values = vec![-0.2];
        let err = e.predict(request).await.unwrap_err();
        assert_eq!(
            (err.kind, err.field.as_str()),
            (ErrorKind::InvalidArgument, format!("history[{}]", h - 1).as_str())
        );
        assert!(err.message.contains("prey.x is -0.2; it must be positive"), "{err}");
        // Measurements: far outside is refused, within the noise accepted.
        e.open_scene("s", &spec(20)).await.unwrap();
        let err = e.update_scene("s", None, Some(lv(1e308, 1.0, 1.0)), None, SceneOrigin::Unary).await.unwrap_err();
        assert_eq!(err.field, "measurement.timestamp");
        let err = e.update_scene("s", None, Some(lv(0.0, -1.0, 1.0)), None, SceneOrigin::Unary).await.unwrap_err();
        assert_eq!(err.field, "measurement.agents[0].values[0]", "{err}");
        // While collecting, measurements become the history: they must be possible states.
        let err = e.update_scene("s", None, Some(lv(0.0, -0.05, 1.0)), None, SceneOrigin::Unary).await.unwrap_err();
        assert_eq!(err.field, "measurement.agents", "{err}");
        for k in 0..h {
            let t = k as f64 * 0.05;
            e.update_scene("s", None, Some(lv(t, 1.0, 1.0)), None, SceneOrigin::Unary).await.unwrap();
        }
        // Tracking: a measurement 1 standard deviation below zero is noise, not impossible.
        let t = h as f64 * 0.05;
        let out = e.update_scene("s", None, Some(lv(t, -0.05, 1.0)), None, SceneOrigin::Unary).await.unwrap();
        assert!(out.estimate.tracking);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn one_off_predictions_validate_their_history() {
        let e = engine("oneoff", |_| {}).await;
        let h = e.models().unwrap().get("").unwrap().history_len();
        let mut request = one_off(h, 4, 6);
        let (model, out) = e.predict(request.clone()).await.unwrap();
        assert_eq!(model.id, "lotka-volterra");
        assert_eq!(out.samples.len(), 6 * 4 * 2);
        request.options.num_samples = 100_000;
        assert_eq!(e.predict(request.clone()).await.unwrap_err().field, "options.num_samples");
        request.options.num_samples = 6;
        request.history.truncate(h - 1);
        assert_eq!(e.predict(request.clone()).await.unwrap_err().field, "history");
        request.model = "missing".into();
        assert_eq!(e.predict(request).await.unwrap_err().kind, ErrorKind::NotFound);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn shutdown_refuses_new_scenes() {
        let e = engine("shutdown", |_| {}).await;
        assert!(e.is_ready());
        let mut signal = e.shutdown_signal();
        e.begin_shutdown();
        assert!(!e.is_ready());
        assert!(signal.wait_for(|s| *s).await.is_ok());
        assert_eq!(e.open_scene("a", &spec(10)).await.unwrap_err().kind, ErrorKind::Unavailable);
    }
}
