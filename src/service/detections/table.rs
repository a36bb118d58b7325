//! The engine's detection scenes: a table keyed by id, each scene behind an
//! async mutex (its frames run one at a time, in order, on the worker pool).
//! A scene reserves `vehicles of interest (or max_agents) x particles` of the
//! server-wide particle budget when it opens and counts against the scene cap;
//! it lives until closed or idle for the server's idle timeout.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tracing::info;

use gantrack_core::systems::{DetectionFrameKind, detection_frame};
use gantrack_infer::tracking::TrackingSetup;

use super::people::{DEFAULT_PERSON_POSITION_STD_M, PeopleScene, fallback_tracking};
use super::{DetectionAnswer, DetectionFrame, DetectionPrediction, DetectionScene, DetectionSceneSpec};
use crate::service::engine::Engine;
use crate::service::error::{ErrorKind, ServiceError};
use crate::service::request::check_scene_id;

/// Model used when a detection scene names none.
pub const DEFAULT_DETECTION_MODEL: &str = "highway";

struct Slot {
    particles: u64,
    last_used_ms: AtomicU64,
    frames: AtomicU64,
    scene: Arc<tokio::sync::Mutex<AnyScene>>,
}

/// A detection scene of either frame: road coordinates (highway models) or world
/// metres (pedestrian models), as the model's system takes them.
pub enum AnyScene {
    /// Road coordinates.
    Road(DetectionScene),
    /// World metres.
    World(PeopleScene),
}

impl AnyScene {
    /// Opens the scene kind the model's system takes (the registry decides, see
    /// `gantrack_core::systems::detection_frame`).
    pub fn open(
        model: Arc<crate::service::models::ServedModel>,
        spec: &DetectionSceneSpec,
        engine: &Engine,
    ) -> Result<Self, ServiceError> {
        let frame = detection_frame(&model.model.card.system)
            .map_err(|e| ServiceError::invalid("options.model", e.to_string()))?;
        let card = model.model.card.tracking.as_ref();
        match frame {
            DetectionFrameKind::Road => {
                let plan = spec.plan(engine.limits(), engine.defaults(), card, || engine.draw_seed())?;
                Ok(Self::Road(DetectionScene::new(model, plan)?))
            }
            DetectionFrameKind::World(system) => {
                if !spec.lanes.widths_m.is_empty() {
                    return Err(ServiceError::invalid(
                        "options.lanes",
                        format!("model '{}' takes world metres; lanes are for road scenes", model.id),
                    ));
                }
                let particles = engine.defaults().particles;
                let tracking = card.map_or_else(|| fallback_tracking(&system, particles), TrackingSetup::from_defaults);
                let plan = spec.plan_with(
                    engine.limits(),
                    engine.defaults(),
                    tracking,
                    DEFAULT_PERSON_POSITION_STD_M,
                    || engine.draw_seed(),
                )?;
                Ok(Self::World(PeopleScene::new(model, system, plan)?))
            }
            DetectionFrameKind::Unsupported => Err(ServiceError::invalid(
                "options.model",
                format!("model '{}' has no detection scenes (a highway or pedestrian model has)", model.id),
            )),
        }
    }

    /// Particles the scene may hold at most.
    pub fn particle_budget(&self) -> usize {
        match self {
            Self::Road(s) => s.plan().particle_budget(),
            Self::World(s) => s.plan().particle_budget(),
        }
    }

    /// One frame (see the scenes' `push`).
    pub fn push(
        &mut self,
        frame: &DetectionFrame,
        predict: &DetectionPrediction,
        default_samples: usize,
        max_gap: usize,
    ) -> Result<DetectionAnswer, ServiceError> {
        match self {
            Self::Road(s) => s.push(frame, predict, default_samples, max_gap),
            Self::World(s) => s.push(frame, predict, default_samples, max_gap),
        }
    }
}

/// What a caller sees of a detection scene.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionSceneView {
    /// Id.
    pub id: String,
    /// Model id.
    pub model: String,
    /// Frames accepted.
    pub frames: u64,
    /// Particles reserved.
    pub particles: u64,
}

/// The table (one per engine).
#[derive(Default)]
pub struct DetectionTable {
    scenes: Mutex<HashMap<String, Arc<Slot>>>,
}

impl DetectionTable {
    fn lookup(&self, id: &str) -> Option<Arc<Slot>> {
        self.scenes.lock().unwrap_or_else(|p| p.into_inner()).get(id).cloned()
    }

    /// Opens a scene; ALREADY_EXISTS if the id is taken.
    pub async fn open(
        &self,
        engine: &Engine,
        id: &str,
        spec: &DetectionSceneSpec,
    ) -> Result<DetectionSceneView, ServiceError> {
        check_scene_id(id)?;
        if self.lookup(id).is_some() {
            return Err(ServiceError {
                kind: ErrorKind::AlreadyExists,
                message: format!("detection scene '{id}' exists already"),
                field: "scene_id".into(),
            });
        }
        if engine.is_shutting_down() {
            return Err(ServiceError::new(ErrorKind::Unavailable, "the server is shutting down"));
        }
        let model_id = if spec.model.is_empty() { DEFAULT_DETECTION_MODEL } else { spec.model.as_str() };
        let model = engine.models()?.get(model_id).map_err(|e| ServiceError { field: "options.model".into(), ..e })?;
        let scene = AnyScene::open(model.clone(), spec, engine)?;
        let particles = scene.particle_budget() as u64;
        let mut table = self.scenes.lock().unwrap_or_else(|p| p.into_inner());
        if table.contains_key(id) {
            return Err(ServiceError {
                kind: ErrorKind::AlreadyExists,
                message: format!("detection scene '{id}' exists already"),
                field: "scene_id".into(),
            });
        }
        if table.len() >= engine.limits().max_scenes {
            return Err(ServiceError::exhausted(format!(
                "{} detection scenes are open (limit {})",
                table.len(),
                engine.limits().max_scenes
            )));
        }
        engine.reserve_particles(particles)?;
        table.insert(
            id.to_string(),
            Arc::new(Slot {
                particles,
                last_used_ms: AtomicU64::new(engine.now_ms()),
                frames: AtomicU64::new(0),
                scene: Arc::new(tokio::sync::Mutex::new(scene)),
            }),
        );
        info!(scene_id = %id, model = %model.id, particles, "detection scene opened");
        Ok(DetectionSceneView { id: id.to_string(), model: model.id.clone(), frames: 0, particles })
    }

    /// One frame of detections; NOT_FOUND if the scene does not exist.
    pub async fn push(
        &self,
        engine: &Engine,
        id: &str,
        frame: DetectionFrame,
        predict: DetectionPrediction,
    ) -> Result<DetectionAnswer, ServiceError> {
        check_scene_id(id)?;
        let slot = self.lookup(id).ok_or_else(|| {
            ServiceError::not_found("scene_id", format!("no detection scene '{id}' (closed, expired or never opened)"))
        })?;
        let limits = engine.limits();
        if predict.horizon > limits.max_horizon {
            return Err(ServiceError::invalid(
                "predict.horizon",
                format!("{} exceeds the limit {}", predict.horizon, limits.max_horizon),
            ));
        }
        if predict.num_samples > limits.max_samples {
            return Err(ServiceError::invalid(
                "predict.num_samples",
                format!("{} exceeds the limit {}", predict.num_samples, limits.max_samples),
            ));
        }
        let default_samples = engine.defaults().samples;
        let max_gap = limits.max_gap_steps;
        let predict = DetectionPrediction { seed: Some(predict.seed.unwrap_or_else(|| engine.draw_seed())), ..predict };
        let mut guard = slot.scene.clone().lock_owned().await;
        let answer = engine
            .pool()
            .run(move || {
                let started = Instant::now();
                let out = guard.push(&frame, &predict, default_samples, max_gap);
                metrics::histogram!("gantrack_detection_frame_duration_seconds")
                    .record(started.elapsed().as_secs_f64());
                out
            })
            .await??;
        slot.frames.fetch_add(1, Ordering::SeqCst);
        slot.last_used_ms.store(engine.now_ms(), Ordering::SeqCst);
        Ok(answer)
    }

    /// Closes a scene; NOT_FOUND if there is none.
    pub fn close(&self, engine: &Engine, id: &str) -> Result<(), ServiceError> {
        check_scene_id(id)?;
        let removed = self.scenes.lock().unwrap_or_else(|p| p.into_inner()).remove(id);
        match removed {
            Some(slot) => {
                engine.release_particles(slot.particles);
                info!(scene_id = %id, frames = slot.frames.load(Ordering::SeqCst), "detection scene closed");
                Ok(())
            }
            None => Err(ServiceError::not_found("scene_id", format!("no detection scene '{id}'"))),
        }
    }

    /// Removes scenes idle for longer than `limit_ms` (not busy); returns how many.
    pub fn expire_idle(&self, engine: &Engine, now_ms: u64, limit_ms: u64) -> usize {
        let mut table = self.scenes.lock().unwrap_or_else(|p| p.into_inner());
        let stale: Vec<String> = table
            .iter()
            .filter(|(_, s)| {
                now_ms.saturating_sub(s.last_used_ms.load(Ordering::SeqCst)) > limit_ms && s.scene.try_lock().is_ok()
            })
            .map(|(id, _)| id.clone())
            .collect();
        for id in &stale {
            if let Some(slot) = table.remove(id) {
                engine.release_particles(slot.particles);
                info!(scene_id = %id, "detection scene expired");
            }
        }
        stale.len()
    }
}
