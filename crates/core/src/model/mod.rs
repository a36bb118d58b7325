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

pub mod calibration;
pub mod fold;
pub mod normaliser;
pub mod params;
pub mod tensor_file;
pub mod tracking;
pub mod windows;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::ModelConfig;
use crate::systems::{DynamicSystem, SystemSpec, build_system};
use calibration::ModelCalibration;
pub use fold::{CrossValidationFold, FoldMismatch};
use normaliser::Normaliser;
use params::{Network, param_specs};
use tensor_file::{NamedTensor, TensorFileError};
pub use windows::{DataWindows, WindowLeak};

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
    /// The cross-validation fold whose test windows were held out of its
    /// training, for a model trained for one fold (absent otherwise and in
    /// cards written before the field existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fold: Option<CrossValidationFold>,
    /// The recordings (real windows) of its training, validation and test
    /// data, named (absent in cards written before the field existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_windows: Option<DataWindows>,
    /// The proposal settings that make the model's filter work (see [`tracking`]); cards
    /// without them still load, and the service then uses its own defaults.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracking: Option<tracking::TrackingDefaults>,
    /// Calibrated predictive spread (fitted on validation data after training;
    /// absent in cards written before it existed, and then nothing is scaled).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<ModelCalibration>,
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
            fold: None,
            data_windows: None,
            tracking: None,
            calibration: None,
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
    write_card(dir, &card)?;
    Ok(card)
}

/// Writes `card` as the directory's `card.json` (atomically), leaving the weights
/// alone: for fields added after training, such as the calibration.
pub fn write_card(dir: &Path, card: &ModelCard) -> Result<(), ModelError> {
    let card_path = dir.join(CARD_FILE);
    let text = serde_json::to_string_pretty(card)
        .map_err(|e| ModelError::BadCard { path: card_path.display().to_string(), reason: e.to_string() })?;
    tensor_file::write_atomically(&card_path, format!("{text}\n").as_bytes())?;
    Ok(())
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
    if let Some(tracking) = &card.tracking {
        tracking.validate(card.config.state_dim).map_err(bad)?;
    }
    if let Some(calibration) = &card.calibration {
        calibration.validate(card.config.state_dim).map_err(|e| bad(e.to_string()))?;
    }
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

    /// A card records its fold as a typed field; a card without one (every
    /// card written before the field existed, and the shipped served models)
    /// reads as `None`.
    #[test]
    fn cards_record_the_fold_and_older_cards_read_without_one() {
        let (dir, card) = saved("fold");
        assert_eq!(card.fold, None);
        let text = std::fs::read_to_string(dir.join(CARD_FILE)).unwrap();
        assert!(!text.contains("\"fold\""), "{text}");
        let fold = CrossValidationFold::new(0, 50);
        let mut with_fold = card.clone();
        with_fold.fold = fold;
        let json = serde_json::to_string_pretty(&with_fold).unwrap();
        assert!(json.contains("\"fold\": {\n    \"number\": 1,\n    \"count\": 50\n  }"), "{json}");
        assert_eq!(serde_json::from_str::<ModelCard>(&json).unwrap().fold, fold);
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/lotka-volterra");
        assert_eq!(read_card(&shipped).unwrap().fold, None);
    }

    #[test]
    fn calibration_round_trips_old_cards_load_and_bad_factors_are_refused() {
        use calibration::{
            BeyondHorizon, CalibrationProvenance, ComponentRule, METHOD, ModelCalibration, ScaleSpace,
            SpreadCalibration,
        };
        let (dir, card) = saved("calibrated");
        // A card written before the field existed has no "calibration" key and loads with none.
        let text = std::fs::read_to_string(dir.join(CARD_FILE)).unwrap();
        assert!(!text.contains("calibration"), "{text}");
        assert_eq!(read_card(&dir).unwrap().calibration, None);
        let spread = SpreadCalibration {
            method: METHOD.into(),
            level: 0.9,
            components: vec![ComponentRule::new(ScaleSpace::Log); 2],
            factors: vec![vec![1.5, 2.0], vec![2.5, 3.0]],
            beyond_horizon: BeyondHorizon::HoldLast,
            scores_per_factor: 100,
            validation: Vec::new(),
            provenance: CalibrationProvenance {
                data: "test".into(),
                data_seed: Some(3),
                sampling_seed: 4,
                examples: 100,
                samples_per_example: 10,
                command: "test".into(),
                crate_version: "0".into(),
            },
        };
        let calibrated = ModelCard {
            calibration: Some(ModelCalibration { predict: spread.clone(), tracked: Some(spread.clone()) }),
            ..card.clone()
        };
        write_card(&dir, &calibrated).unwrap();
        let (loaded, _, _) = read_model(&dir, None).unwrap();
        assert_eq!(loaded, calibrated, "the calibration must survive the card's round trip");
        // Writing the card leaves the weights (and their checksum) alone.
        assert_eq!(loaded.weights_sha256, card.weights_sha256);
        // A factor row that does not fit the state is a bad card.
        let mut wrong = spread;
        wrong.factors[1].pop();
        let bad = ModelCard { calibration: Some(ModelCalibration { predict: wrong, tracked: None }), ..card };
        write_card(&dir, &bad).unwrap();
        let err = read_card(&dir).unwrap_err().to_string();
        assert!(err.contains("step 2 has 1 factors"), "{err}");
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
