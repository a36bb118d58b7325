//! The set of served models and its hot reload.
//!
//! A models directory holds one sub-directory per model (its name is the model
//! id), or is itself a model directory. [`ModelSet::load`] loads and validates
//! every model completely (card, checksums, tensor shapes, then a two-step
//! rollout that must give finite states) before anything is served; a reload
//! builds a whole new set the same way and swaps it in only if that succeeded,
//! so a failed reload leaves the old set serving. Requests hold an `Arc` of the
//! model they started with, so a swap never changes a model under a running
//! filter: scenes keep the model they were created with until they close.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::{SystemTime, UNIX_EPOCH};

use rand::SeedableRng;
use rand::rngs::StdRng;

use super::agents::AgentLayout;
use super::error::{ErrorKind, ServiceError};
use gantrack_core::model::CARD_FILE;
use gantrack_core::systems::build_system;
use gantrack_infer::model::{LoadedModel, load_model};
use gantrack_infer::rollout::ActionSampler;
use gantrack_infer::tracking::GeneratorProposal;

/// One loaded, validated model.
pub struct ServedModel {
    /// Id used in requests: the directory name.
    pub id: String,
    /// The loaded model (card, predictor, system).
    pub model: LoadedModel,
    /// Its agents.
    pub layout: AgentLayout,
    /// The generator as the filters' proposal, shared by every scene of this
    /// model (a scene adds its own process noise to a copy; copies share the networks).
    pub proposal: GeneratorProposal,
    /// Sample period (the system's time step).
    pub time_step: f64,
    /// When it was loaded, Unix milliseconds.
    pub loaded_at_unix_ms: u64,
}

impl std::fmt::Debug for ServedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServedModel").field("id", &self.id).field("model", &self.model).finish()
    }
}

impl ServedModel {
    /// Loads and validates one model directory under the given id.
    pub fn load(id: &str, dir: &Path) -> Result<Self, String> {
        let model = load_model(dir, None).map_err(|e| e.to_string())?;
        let layout =
            AgentLayout::for_system(model.system.as_ref()).with_positive_states(model.card.normaliser.log_scale);
        let time_step = model.system.sample_period();
        if !(time_step.is_finite() && time_step > 0.0) {
            return Err(format!("{}: system time step {time_step} is not positive", dir.display()));
        }
        smoke_test(&model).map_err(|e| format!("{}: validation rollout failed: {e}", dir.display()))?;
        let system = build_system(&model.card.system).map_err(|e| format!("{}: {e}", dir.display()))?;
        let proposal = GeneratorProposal::new(Arc::new(model.predictor.clone()), Arc::from(system))
            .map_err(|e| format!("{}: {e}", dir.display()))?;
        let loaded_at_unix_ms =
            SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or_default();
        Ok(Self { id: id.to_string(), model, layout, proposal, time_step, loaded_at_unix_ms })
    }

    /// States per history window.
    pub fn history_len(&self) -> usize {
        self.model.predictor.history_len()
    }

    /// State components.
    pub fn state_dim(&self) -> usize {
        self.model.predictor.state_dim()
    }
}

/// Rolls the generator two steps from the normalisation mean and checks the output is finite.
fn smoke_test(model: &LoadedModel) -> Result<(), String> {
    let p = &model.predictor;
    let history: Vec<f32> = (0..p.history_len()).flat_map(|_| p.normaliser().typical_state()).collect::<Vec<f32>>();
    let out =
        p.rollout(model.system.as_ref(), &history, 1, 2, &mut StdRng::seed_from_u64(0)).map_err(|e| e.to_string())?;
    match out.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(format!("state component {} of step {} is not finite", i % p.state_dim(), i / p.state_dim())),
        None => Ok(()),
    }
}

/// Which model answers requests that name none.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DefaultModel {
    /// This id (given with `--default-model`, or pinned by the first load): a
    /// set without it is refused.
    Required(String),
    /// No `--default-model`: [`IMPLICIT_DEFAULT_MODEL`] if the set has it, else
    /// its only model; a set of several models without it is refused.
    Implicit,
}

/// The default model's id when none is configured.
pub const IMPLICIT_DEFAULT_MODEL: &str = "lotka-volterra";

/// All served models and the default one.
#[derive(Debug)]
pub struct ModelSet {
    /// Models sorted by id.
    pub models: Vec<Arc<ServedModel>>,
    /// Id of the default model.
    pub default_id: String,
}

impl ModelSet {
    /// Loads every model under `dir` (see the module docs) with the default
    /// chosen by `default`; a default that is not in the set is an error.
    pub fn load(dir: &Path, default: &DefaultModel) -> Result<Self, String> {
        let mut entries: Vec<(String, PathBuf)> = Vec::new();
        if dir.join(CARD_FILE).is_file() {
            let id = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
            entries.push((id, dir.to_path_buf()));
        } else {
            let listing = std::fs::read_dir(dir).map_err(|e| format!("models directory {}: {e}", dir.display()))?;
            for entry in listing {
                let entry = entry.map_err(|e| format!("models directory {}: {e}", dir.display()))?;
                let path = entry.path();
                if path.join(CARD_FILE).is_file() {
                    entries.push((entry.file_name().to_string_lossy().into_owned(), path));
                }
            }
        }
        if entries.is_empty() {
            return Err(format!("no model directory (with {CARD_FILE}) in {}", dir.display()));
        }
        entries.sort();
        let ids: Vec<&str> = entries.iter().map(|(id, _)| id.as_str()).collect();
        // Check the default before loading anything: a missing one is the likelier mistake.
        let default_id = match default {
            DefaultModel::Required(id) if ids.contains(&id.as_str()) => id.clone(),
            DefaultModel::Required(id) => {
                return Err(format!(
                    "the default model '{id}' is not in {} (found {ids:?}); pass --default-model with one of them",
                    dir.display()
                ));
            }
            DefaultModel::Implicit if ids.contains(&IMPLICIT_DEFAULT_MODEL) => IMPLICIT_DEFAULT_MODEL.to_string(),
            DefaultModel::Implicit if ids.len() == 1 => ids[0].to_string(),
            DefaultModel::Implicit => {
                return Err(format!(
                    "no --default-model given and {} has no '{IMPLICIT_DEFAULT_MODEL}' model but several others {ids:?}; pass --default-model with one of them",
                    dir.display()
                ));
            }
        };
        let mut models = Vec::with_capacity(entries.len());
        for (id, path) in &entries {
            models.push(Arc::new(ServedModel::load(id, path)?));
        }
        Ok(Self { models, default_id })
    }

    /// The model with this id, or the default for an empty id.
    pub fn get(&self, id: &str) -> Result<Arc<ServedModel>, ServiceError> {
        let id = if id.is_empty() { self.default_id.as_str() } else { id };
        self.models.iter().find(|m| m.id == id).cloned().ok_or_else(|| {
            let ids: Vec<&str> = self.models.iter().map(|m| m.id.as_str()).collect();
            ServiceError::not_found("model", format!("no model '{id}' (loaded: {})", ids.join(", ")))
        })
    }
}

/// The current model set behind a lock, swapped whole on reload. The first
/// successful load pins the default model: every later set must contain it (a
/// reload never switches the default silently).
#[derive(Debug)]
pub struct ModelRegistry {
    dir: PathBuf,
    default: DefaultModel,
    current: RwLock<Option<Arc<ModelSet>>>,
    // Serialises reloads so two concurrent reloads cannot interleave their swaps.
    reloading: std::sync::Mutex<()>,
}

impl ModelRegistry {
    /// A registry for `dir` with nothing loaded yet (not ready); `default_id` is
    /// the configured default model, if any.
    pub fn new(dir: PathBuf, default_id: Option<String>) -> Self {
        let default = default_id.map_or(DefaultModel::Implicit, DefaultModel::Required);
        Self { dir, default, current: RwLock::new(None), reloading: std::sync::Mutex::new(()) }
    }

    /// Where the models are loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The current set; UNAVAILABLE before the first successful load.
    pub fn current(&self) -> Result<Arc<ModelSet>, ServiceError> {
        let guard = self.current.read().unwrap_or_else(|p| p.into_inner());
        guard.clone().ok_or_else(|| ServiceError::new(ErrorKind::Unavailable, "models are not loaded yet"))
    }

    /// Whether a model set is loaded.
    pub fn is_ready(&self) -> bool {
        self.current.read().map(|g| g.is_some()).unwrap_or(false)
    }

    /// Loads a complete new set (blocking: run it off the async reactor) and swaps
    /// it in; on failure the old set keeps serving and the error says why.
    pub fn reload(&self) -> Result<Arc<ModelSet>, ServiceError> {
        let _serial = self.reloading.lock().unwrap_or_else(|p| p.into_inner());
        let old = self.current.read().unwrap_or_else(|p| p.into_inner()).clone();
        let default = match &old {
            Some(set) => DefaultModel::Required(set.default_id.clone()),
            None => self.default.clone(),
        };
        let set = ModelSet::load(&self.dir, &default).map_err(|e| {
            let message = if old.is_some() {
                format!("model load failed, keeping the old models: {e}")
            } else {
                format!("model load failed: {e}")
            };
            ServiceError::new(ErrorKind::FailedPrecondition, message)
        })?;
        let set = Arc::new(set);
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = Some(set.clone());
        Ok(set)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use gantrack_core::config::ModelConfig;
    use gantrack_core::model::normaliser::Normaliser;
    use gantrack_core::model::params::{Network, init_values};
    use gantrack_core::model::{ModelCard, ModelWeights, write_model};
    use gantrack_core::systems::SystemSpec;
    use gantrack_core::systems::lotka_volterra::{self, LvSettings};

    /// Writes a small random-weight Lotka-Volterra model to `dir`.
    pub(crate) fn write_toy_model(dir: &Path, seed: u64) {
        let config = ModelConfig { noise_dim: 3, lstm_hidden: 8, fc_width: 8, ..ModelConfig::toy() };
        let mut rng = StdRng::seed_from_u64(seed);
        let generator = init_values(&config, Network::Generator, &mut rng);
        let discriminator = init_values(&config, Network::Discriminator, &mut rng);
        let mut normaliser = Normaliser::identity(2, 2);
        normaliser.state_mean = vec![1.0, 1.0];
        normaliser.action_std = vec![0.01, 0.01];
        let mut card = ModelCard::new(
            lotka_volterra::KIND,
            SystemSpec::lotka_volterra(&LvSettings::default()),
            config,
            normaliser,
        );
        card.training = serde_json::json!({"iterations": 0});
        card.notes.push("random weights for tests".into());
        write_model(dir, card, &ModelWeights { generator, discriminator }).unwrap();
    }

    pub(crate) fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gantrack-service-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn loads_a_directory_of_models_and_picks_the_default() {
        let root = temp("models-root");
        write_toy_model(&root.join("lotka-volterra"), 1);
        write_toy_model(&root.join("other"), 2);
        std::fs::create_dir_all(root.join("not-a-model")).unwrap();
        let required = |id: &str| DefaultModel::Required(id.into());
        let set = ModelSet::load(&root, &required("lotka-volterra")).unwrap();
        assert_eq!(set.models.len(), 2);
        assert_eq!(set.get("").unwrap().id, "lotka-volterra");
        assert_eq!(set.get("other").unwrap().id, "other");
        let err = set.get("nope").unwrap_err();
        assert_eq!(err.kind, ErrorKind::NotFound);
        assert!(err.message.contains("lotka-volterra, other"), "{err}");
        assert_eq!(ModelSet::load(&root, &DefaultModel::Implicit).unwrap().default_id, "lotka-volterra");
        assert_eq!(ModelSet::load(&root, &required("other")).unwrap().default_id, "other");
        // A given default that is missing is an error, never another model.
        assert!(ModelSet::load(&root, &required("missing")).unwrap_err().contains("default model 'missing'"));
        let single = root.join("other");
        let e = ModelSet::load(&single, &required("lotka-volterra")).unwrap_err();
        assert!(e.contains("default model 'lotka-volterra'"), "{e}");
        // Without a configured default, a single model directory serves its model.
        assert_eq!(ModelSet::load(&single, &DefaultModel::Implicit).unwrap().default_id, "other");
        // Several models, none of them the implicit default: refused, with the choices.
        let two = temp("models-two");
        write_toy_model(&two.join("a"), 1);
        write_toy_model(&two.join("b"), 2);
        let e = ModelSet::load(&two, &DefaultModel::Implicit).unwrap_err();
        assert!(e.contains("--default-model") && e.contains("\"a\""), "{e}");
    }

    #[test]
    fn a_failed_reload_keeps_the_old_models() {
        let root = temp("models-reload");
        write_toy_model(&root.join("lotka-volterra"), 1);
        let registry = ModelRegistry::new(root.clone(), Some("lotka-volterra".into()));
        assert_eq!(registry.current().unwrap_err().kind, ErrorKind::Unavailable);
        let first = registry.reload().unwrap();
        let sha = first.models[0].model.card.weights_sha256.clone();
        // Corrupt the weights: the reload fails and the old set stays.
        std::fs::write(root.join("lotka-volterra").join("model.safetensors"), b"garbage").unwrap();
        let err = registry.reload().unwrap_err();
        assert_eq!(err.kind, ErrorKind::FailedPrecondition);
        assert!(err.message.contains("keeping the old models"), "{err}");
        assert_eq!(registry.current().unwrap().models[0].model.card.weights_sha256, sha);
        // A good new model replaces it.
        write_toy_model(&root.join("lotka-volterra"), 7);
        let new = registry.reload().unwrap();
        assert_ne!(new.models[0].model.card.weights_sha256, sha);
        assert!(registry.is_ready());
        // Removing the default model's card: the reload is refused and the old set kept,
        // even though the remaining model alone would make a valid set.
        write_toy_model(&root.join("other"), 3);
        let set = registry.reload().unwrap();
        assert_eq!((set.models.len(), set.default_id.as_str()), (2, "lotka-volterra"));
        std::fs::remove_file(root.join("lotka-volterra").join(CARD_FILE)).unwrap();
        let err = registry.reload().unwrap_err();
        assert_eq!(err.kind, ErrorKind::FailedPrecondition);
        assert!(err.message.contains("default model 'lotka-volterra'"), "{err}");
        assert_eq!(registry.current().unwrap().models.len(), 2);
        assert_eq!(registry.current().unwrap().get("").unwrap().id, "lotka-volterra");
    }

    #[test]
    fn the_first_load_pins_an_implicit_default() {
        let root = temp("models-pin");
        write_toy_model(&root.join("only"), 1);
        let registry = ModelRegistry::new(root.clone(), None);
        assert_eq!(registry.reload().unwrap().default_id, "only");
        // A second model appears and the first goes: the default does not move to it.
        write_toy_model(&root.join("second"), 2);
        std::fs::remove_dir_all(root.join("only")).unwrap();
        let err = registry.reload().unwrap_err();
        assert!(err.message.contains("'only'") && err.message.contains("keeping the old models"), "{err}");
        assert_eq!(registry.current().unwrap().default_id, "only");
        // The first failed start-up load says so without claiming old models.
        let empty = ModelRegistry::new(temp("models-pin-empty"), Some("x".into()));
        let err = empty.reload().unwrap_err();
        assert!(!err.message.contains("keeping"), "{err}");
    }
}
