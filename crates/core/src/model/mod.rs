//! Trained models on disk: a directory with safetensors weights and a JSON
//! model card.
//!
//! ```text
//! models/lotka-volterra/
//!   model.safetensors   gen.* and disc.* tensors (f32, stable names)
//!   card.json           ModelCard: config, system, normalisation, training, metrics, checksum
//! ```
//!
//! Loading checks the card's format and configuration, the weights' SHA-256
//! against the card, and every tensor's name, shape and dtype against the
//! configuration; any mismatch is a [`ModelError`] naming what is wrong.

pub mod normaliser;
pub mod params;
pub mod tensor_file;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::ModelConfig;
use crate::systems::{DynamicSystem, SystemSpec, build_system};
use normaliser::Normaliser;
use params::{Network, param_specs};
use tensor_file::{NamedTensor, TensorFileError};

/// Format tag of model cards written by this version.
pub const MODEL_FORMAT: &str = "gantrack-model/1";
/// Card file name inside a model directory.
pub const CARD_FILE: &str = "card.json";
/// Weights file name inside a model directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// What a model was trained with and what it reached.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelCard {
    /// Format tag, [`MODEL_FORMAT`].
    pub format: String,
    /// Short name, e.g. `lotka-volterra`.
    pub name: String,
    /// Version of gantrack that wrote the model.
    pub crate_version: String,
    /// The system the model was trained on.
    pub system: SystemSpec,
    /// Network sizes.
    pub config: ModelConfig,
    /// State and action normalisation.
    pub normaliser: Normaliser,
    /// Training settings and what was actually run (free-form JSON of the trainer).
    pub training: serde_json::Value,
    /// Final metrics by name (e.g. `heldout_mae`).
    pub metrics: BTreeMap<String, f64>,
    /// Notes for readers (what fell short, data provenance).
    pub notes: Vec<String>,
    /// Weights file name.
    pub weights_file: String,
    /// SHA-256 of the weights file, hex.
    pub weights_sha256: String,
}

impl ModelCard {
    /// A card for a model of `system` with these sizes and normalisation, with
    /// empty training record, metrics and notes; the format and file fields
    /// are filled in when the model is written ([`write_model`]).
    pub fn new(name: &str, system: SystemSpec, config: ModelConfig, normaliser: Normaliser) -> Self {
        Self {
            format: String::new(),
            name: name.to_string(),
            crate_version: env!("CARGO_PKG_VERSION").to_string(),
            system,
            config,
            normaliser,
            training: serde_json::json!({}),
            metrics: BTreeMap::new(),
            notes: Vec::new(),
            weights_file: String::new(),
            weights_sha256: String::new(),
        }
    }
}

/// Errors loading or saving models.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// The card is not valid JSON of the expected shape.
    #[error("{path}: invalid model card: {reason}")]
    BadCard {
        /// The card file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The weights do not match the card.
    #[error("{path}: {reason}")]
    BadWeights {
        /// The weights file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The model was trained on another system than requested.
    #[error("model in {dir} was trained on '{found}', not '{expected}'")]
    WrongSystem {
        /// The model directory.
        dir: String,
        /// The system the caller wanted.
        expected: String,
        /// The system in the card.
        found: String,
    },
    /// Tensor file errors.
    #[error(transparent)]
    TensorFile(#[from] TensorFileError),
}

/// The validated weights of a model directory: both networks' parameter
/// values in [`param_specs`] order (PyTorch layout, `f32`).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelWeights {
    /// Generator parameters.
    pub generator: Vec<Vec<f32>>,
    /// Discriminator parameters (training only: a server drops them).
    pub discriminator: Vec<Vec<f32>>,
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io { path: path.display().to_string(), source }
}

/// Writes a model directory: the weights of both networks (values in
/// [`param_specs`] order of the card's configuration) and the card (whose
/// checksum and file fields are filled in here).
pub fn write_model(dir: &Path, mut card: ModelCard, weights: &ModelWeights) -> Result<ModelCard, ModelError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut tensors = BTreeMap::new();
    for (network, values) in
        [(Network::Generator, &weights.generator), (Network::Discriminator, &weights.discriminator)]
    {
        let specs = param_specs(&card.config, network);
        if specs.len() != values.len() {
            return Err(ModelError::BadWeights {
                path: dir.display().to_string(),
                reason: format!("{} parameters given, the configuration has {}", values.len(), specs.len()),
            });
        }
        for (spec, v) in specs.into_iter().zip(values) {
            tensors.insert(spec.name, NamedTensor { shape: spec.shape, values: v.clone() });
        }
    }
    let weights_path = dir.join(WEIGHTS_FILE);
    tensor_file::write(&weights_path, &tensors, HashMap::from([("format".to_string(), MODEL_FORMAT.to_string())]))?;
    let bytes = std::fs::read(&weights_path).map_err(io(&weights_path))?;
    card.format = MODEL_FORMAT.to_string();
    card.weights_file = WEIGHTS_FILE.to_string();
    card.weights_sha256 = sha256_hex(&bytes);
    let card_path = dir.join(CARD_FILE);
    let text = serde_json::to_string_pretty(&card)
        .map_err(|e| ModelError::BadCard { path: card_path.display().to_string(), reason: e.to_string() })?;
    tensor_file::write_atomically(&card_path, format!("{text}\n").as_bytes())?;
    Ok(card)
}

/// Reads and validates a model card alone.
pub fn read_card(dir: &Path) -> Result<ModelCard, ModelError> {
    let path = dir.join(CARD_FILE);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let bad = |reason: String| ModelError::BadCard { path: path.display().to_string(), reason };
    let card: ModelCard = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    if card.format != MODEL_FORMAT {
        return Err(bad(format!("format '{}' is not supported (expected '{MODEL_FORMAT}')", card.format)));
    }
    card.config.validate().map_err(|e| bad(e.to_string()))?;
    card.normaliser.validate_for(&card.config).map_err(bad)?;
    if card.weights_file.contains('/') || card.weights_file.contains('\\') || card.weights_file.starts_with('.') {
        return Err(bad(format!("weights file name '{}' must be a plain file name", card.weights_file)));
    }
    Ok(card)
}

fn param_values(
    file: &mut tensor_file::TensorFile,
    config: &ModelConfig,
    network: Network,
    path: &Path,
) -> Result<Vec<Vec<f32>>, ModelError> {
    let bad = |reason: String| ModelError::BadWeights { path: path.display().to_string(), reason };
    let specs = param_specs(config, network);
    let mut values = Vec::with_capacity(specs.len());
    for spec in &specs {
        let t = file.tensors.remove(&spec.name).ok_or_else(|| bad(format!("missing tensor '{}'", spec.name)))?;
        if t.shape != spec.shape {
            return Err(bad(format!(
                "tensor '{}' has shape {:?}, the card's configuration needs {:?}",
                spec.name, t.shape, spec.shape
            )));
        }
        if let Some(i) = t.values.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!("tensor '{}' has a non-finite value at index {i}", spec.name)));
        }
        values.push(t.values);
    }
    Ok(values)
}

/// Reads a model directory: the validated card and weights, and the system
/// the card names (checked against the configuration's sizes). With
/// `expected_system`, also checks the card's system kind. Everything is
/// checked: the card's format and configuration, the weights' SHA-256, and
/// every tensor's name, shape, dtype and finiteness.
pub fn read_model(
    dir: &Path,
    expected_system: Option<&str>,
) -> Result<(ModelCard, ModelWeights, Box<dyn DynamicSystem>), ModelError> {
    let card = read_card(dir)?;
    if let Some(expected) = expected_system
        && card.system.kind != expected
    {
        return Err(ModelError::WrongSystem {
            dir: dir.display().to_string(),
            expected: expected.to_string(),
            found: card.system.kind.clone(),
        });
    }
    let weights_path = dir.join(&card.weights_file);
    let bytes = std::fs::read(&weights_path).map_err(io(&weights_path))?;
    let bad = |reason: String| ModelError::BadWeights { path: weights_path.display().to_string(), reason };
    let digest = sha256_hex(&bytes);
    if digest != card.weights_sha256 {
        return Err(bad(format!(
            "SHA-256 {digest} does not match the card's {} (corrupt or replaced file)",
            card.weights_sha256
        )));
    }
    let mut file = tensor_file::parse(&weights_path, &bytes)?;
    let generator = param_values(&mut file, &card.config, Network::Generator, &weights_path)?;
    let discriminator = param_values(&mut file, &card.config, Network::Discriminator, &weights_path)?;
    if !file.tensors.is_empty() {
        let names: Vec<&String> = file.tensors.keys().collect();
        return Err(bad(format!("unexpected tensors {names:?}")));
    }
    let system = build_system(&card.system)
        .map_err(|e| ModelError::BadCard { path: dir.join(CARD_FILE).display().to_string(), reason: e.to_string() })?;
    if system.state_dim() != card.config.state_dim || system.action_dim() != card.config.action_dim {
        return Err(ModelError::BadCard {
            path: dir.join(CARD_FILE).display().to_string(),
            reason: format!(
                "system '{}' has state/action {}/{}, the configuration {}/{}",
                card.system.kind,
                system.state_dim(),
                system.action_dim(),
                card.config.state_dim,
                card.config.action_dim
            ),
        });
    }
    Ok((card, ModelWeights { generator, discriminator }, system))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::systems::lotka_volterra::LvSettings;
    use crate::systems::{highway, lotka_volterra};
    use params::init_values;
    use rand::{SeedableRng, rngs::StdRng};
    use std::path::PathBuf;

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gantrack-model-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn saved(name: &str) -> (PathBuf, ModelCard) {
        let config = ModelConfig { noise_dim: 3, lstm_hidden: 8, fc_width: 8, ..ModelConfig::toy() };
        let mut rng = StdRng::seed_from_u64(1);
        let generator = init_values(&config, Network::Generator, &mut rng);
        let discriminator = init_values(&config, Network::Discriminator, &mut rng);
        let mut card = ModelCard::new(
            "test",
            SystemSpec::lotka_volterra(&LvSettings::default()),
            config.clone(),
            Normaliser::identity(2, 2),
        );
        card.metrics.insert("heldout_mae".to_string(), 0.5);
        let dir = temp(name);
        let card = write_model(&dir, card, &ModelWeights { generator, discriminator }).unwrap();
        (dir, card)
    }

    #[test]
    fn writes_and_reads_the_same_card_and_weights() {
        let (dir, card) = saved("ok");
        let (read, weights, system) = read_model(&dir, Some(lotka_volterra::KIND)).unwrap();
        assert_eq!(read, card);
        assert_eq!(read.weights_sha256.len(), 64);
        let mut rng = StdRng::seed_from_u64(1);
        assert_eq!(weights.generator, init_values(&card.config, Network::Generator, &mut rng));
        assert_eq!(weights.discriminator, init_values(&card.config, Network::Discriminator, &mut rng));
        assert_eq!(system.name(), "lotka-volterra");
    }

    #[test]
    fn wrong_system_truncated_corrupt_and_mismatched_files_are_clear_errors() {
        let (dir, _) = saved("bad");
        let err = read_model(&dir, Some(highway::KIND)).map(|_| ()).unwrap_err().to_string();
        assert!(err.contains("trained on 'lotka-volterra', not 'highway'"), "{err}");

        let weights = dir.join(WEIGHTS_FILE);
        let bytes = std::fs::read(&weights).unwrap();
        std::fs::write(&weights, &bytes[..bytes.len() / 2]).unwrap();
        let err = read_model(&dir, None).map(|_| ()).unwrap_err().to_string();
        assert!(err.contains("SHA-256"), "{err}");

        let mut flipped = bytes.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 0x55;
        std::fs::write(&weights, &flipped).unwrap();
        assert!(read_model(&dir, None).map(|_| ()).unwrap_err().to_string().contains("SHA-256"));

        // A card whose configuration does not fit the weights.
        std::fs::write(&weights, &bytes).unwrap();
        let card_path = dir.join(CARD_FILE);
        let text = std::fs::read_to_string(&card_path).unwrap();
        std::fs::write(&card_path, text.replace("\"lstm_hidden\": 8", "\"lstm_hidden\": 9")).unwrap();
        let err = read_model(&dir, None).map(|_| ()).unwrap_err().to_string();
        assert!(err.contains("shape"), "{err}");

        std::fs::write(&card_path, "{ not json").unwrap();
        assert!(matches!(read_model(&dir, None), Err(ModelError::BadCard { .. })));
        assert!(matches!(read_model(&dir.join("nowhere"), None), Err(ModelError::Io { .. })));
    }
}
