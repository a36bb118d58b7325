//! Baseline predictors of the paper's Table I (Section V-C) with the same inputs
//! and outputs as the generator: a history window of states `[rows, H, S]` in
//! physical units in, one sampled next action per window `[rows, A]` out, through
//! [`ActionSampler`]. Every baseline therefore samples K futures by the same
//! sliding-window autoregressive rollout as the generator
//! ([`ActionSampler::rollout`]).
//!
//! - [`cam`]: constant acceleration, extrapolated from the last states of the
//!   window (deterministic unless a noise level is set);
//! - [`gmr`]: Gaussian mixture regression, a full-covariance mixture fitted by EM
//!   ([`gmm`]) on flattened (short history, action) vectors, sampling the
//!   conditional mixture of the action given the history;
//! - [`pnet`]: P-MLP and P-LSTM, regression networks with Gaussian noise on their
//!   input in training and at test time, trained on MSE by [`supervised`].
//!
//! On disk a baseline is a directory with `card.json` ([`BaselineCard`]) and, for
//! the trained kinds, `weights.safetensors` whose SHA-256 the card records.
//! [`save`] writes one, [`load`] reads one back into a [`Baseline`] and validates
//! every size, so a loaded model samples exactly as the saved one did.

pub mod cam;
pub mod gmm;
pub mod gmr;
pub mod pnet;
pub mod supervised;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use gantrack_core::model::CrossValidationFold;
use gantrack_core::model::tensor_file::{self, NamedTensor, TensorFileError};
use gantrack_core::systems::DynamicSystem;
use gantrack_infer::rollout::{ActionSampler, RolloutError};

/// Format tag of baseline cards written by this version.
pub const BASELINE_FORMAT: &str = "gantrack-baseline/1";
/// Card file name inside a baseline directory.
pub const CARD_FILE: &str = "card.json";
/// Weights file name inside a baseline directory (absent for CAM).
pub const WEIGHTS_FILE: &str = "weights.safetensors";

/// The four baselines of Table I.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BaselineKind {
    /// Constant acceleration model.
    Cam,
    /// Gaussian mixture regression.
    Gmr,
    /// Probabilistic multi-layer perceptron.
    PMlp,
    /// Probabilistic LSTM.
    PLstm,
}

impl BaselineKind {
    /// All kinds, alphabetical by name (Table I's columns are GMR, P-MLP, P-LSTM, CAM).
    pub const ALL: [BaselineKind; 4] = [BaselineKind::Cam, BaselineKind::Gmr, BaselineKind::PMlp, BaselineKind::PLstm];

    /// Machine name: `cam`, `gmr`, `p-mlp` or `p-lstm`.
    pub fn name(self) -> &'static str {
        match self {
            BaselineKind::Cam => "cam",
            BaselineKind::Gmr => "gmr",
            BaselineKind::PMlp => "p-mlp",
            BaselineKind::PLstm => "p-lstm",
        }
    }

    /// Name as printed in the paper's table (`CAM`, `GMR`, `P-MLP`, `P-LSTM`).
    pub fn display_name(self) -> &'static str {
        match self {
            BaselineKind::Cam => "CAM",
            BaselineKind::Gmr => "GMR",
            BaselineKind::PMlp => "P-MLP",
            BaselineKind::PLstm => "P-LSTM",
        }
    }
}

impl std::fmt::Display for BaselineKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for BaselineKind {
    type Err = BaselineError;
    fn from_str(s: &str) -> Result<Self, BaselineError> {
        Self::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            BaselineError::InvalidConfig(format!("unknown baseline '{s}' (expected cam, gmr, p-mlp or p-lstm)"))
        })
    }
}

/// Errors of the baselines: configuration, data, fitting, training and files.
#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    /// A setting that cannot build or run the model.
    #[error("invalid baseline configuration: {0}")]
    InvalidConfig(String),
    /// Training or fitting data that does not fit the model.
    #[error("invalid data: {0}")]
    InvalidData(String),
    /// EM could not produce a usable mixture.
    #[error("mixture fit failed: {0}")]
    Fit(String),
    /// A loss or gradient became NaN or infinite during training.
    #[error("non-finite {what} at iteration {iteration}; the last checkpoint is kept")]
    NonFinite {
        /// What was not finite.
        what: &'static str,
        /// The iteration.
        iteration: u64,
    },
    /// A checkpoint that does not belong to this run.
    #[error("checkpoint {path} does not match this run: {reason}")]
    CheckpointMismatch {
        /// The file.
        path: String,
        /// What differs.
        reason: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// The card is not valid or does not describe a usable model.
    #[error("{path}: invalid baseline card: {reason}")]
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
    /// Tensor file errors.
    #[error(transparent)]
    TensorFile(#[from] TensorFileError),
    /// candle failed (training).
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// Sampling failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
}

impl From<crate::run_dir::RunFileError> for BaselineError {
    fn from(error: crate::run_dir::RunFileError) -> Self {
        match error {
            crate::run_dir::RunFileError::Encode(e) => BaselineError::InvalidData(e.to_string()),
            crate::run_dir::RunFileError::File(e) => BaselineError::TensorFile(e),
        }
    }
}

/// What is on disk next to a baseline: its kind, sizes, the model's own
/// configuration and how it was trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineCard {
    /// Format tag, [`BASELINE_FORMAT`].
    pub format: String,
    /// Which baseline.
    pub kind: BaselineKind,
    /// Version of gantrack that wrote it.
    pub crate_version: String,
    /// Name of the [`DynamicSystem`] it predicts for (e.g. `highway`, the model cards' system kind).
    pub system: String,
    /// State components per step.
    pub state_dim: usize,
    /// Action components.
    pub action_dim: usize,
    /// States per history window.
    pub history_len: usize,
    /// The model's configuration and fitted statistics (kind-specific JSON).
    pub model: serde_json::Value,
    /// Training settings and what was run (free-form JSON).
    pub training: serde_json::Value,
    /// Metrics by name (e.g. `validation_mae`).
    pub metrics: BTreeMap<String, f64>,
    /// Notes for readers (data provenance, what fell short).
    pub notes: Vec<String>,
    /// Weights file name, when the kind has weights.
    pub weights_file: Option<String>,
    /// SHA-256 of the weights file, hex.
    pub weights_sha256: Option<String>,
    /// The cross-validation fold whose test windows were held out of its
    /// training, for a baseline trained for one fold (absent otherwise and in
    /// cards written before the field existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fold: Option<CrossValidationFold>,
    /// The recordings (real windows) of its last stage's training, validation
    /// and test data (absent in cards written before the field existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_windows: Option<gantrack_core::model::DataWindows>,
}

/// Training provenance written into a card by [`save`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainingRecord {
    /// Name of the system (e.g. `highway`, the model cards' system kind).
    pub system: String,
    /// Training settings and what was run.
    pub training: serde_json::Value,
    /// Metrics by name.
    pub metrics: BTreeMap<String, f64>,
    /// Notes.
    pub notes: Vec<String>,
    /// The cross-validation fold it was trained for, if any.
    pub fold: Option<CrossValidationFold>,
    /// The recordings of its (last stage's) data, if they have names.
    pub data_windows: Option<gantrack_core::model::DataWindows>,
}

/// A baseline model of any kind.
#[derive(Debug, Clone)]
pub enum Baseline {
    /// Constant acceleration.
    Cam(cam::Cam),
    /// Gaussian mixture regression.
    Gmr(gmr::Gmr),
    /// P-MLP or P-LSTM.
    Net(pnet::PNet),
}

impl Baseline {
    /// Which baseline this is.
    pub fn kind(&self) -> BaselineKind {
        match self {
            Baseline::Cam(_) => BaselineKind::Cam,
            Baseline::Gmr(_) => BaselineKind::Gmr,
            Baseline::Net(n) => n.kind(),
        }
    }

    fn sampler(&self) -> &dyn ActionSampler {
        match self {
            Baseline::Cam(m) => m,
            Baseline::Gmr(m) => m,
            Baseline::Net(m) => m,
        }
    }

    fn model_json(&self) -> Result<serde_json::Value, BaselineError> {
        let value = match self {
            Baseline::Cam(m) => serde_json::to_value(m.config()),
            Baseline::Gmr(m) => serde_json::to_value(m.description()),
            Baseline::Net(m) => serde_json::to_value(m.description()),
        };
        value.map_err(|e| BaselineError::InvalidConfig(format!("serialising the model: {e}")))
    }

    fn tensors(&self) -> BTreeMap<String, NamedTensor> {
        match self {
            Baseline::Cam(_) => BTreeMap::new(),
            Baseline::Gmr(m) => m.tensors(),
            Baseline::Net(m) => m.tensors(),
        }
    }
}

impl ActionSampler for Baseline {
    fn history_len(&self) -> usize {
        self.sampler().history_len()
    }

    fn state_dim(&self) -> usize {
        self.sampler().state_dim()
    }

    fn action_dim(&self) -> usize {
        self.sampler().action_dim()
    }

    fn sample_actions(
        &self,
        histories: &[f32],
        rows: usize,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError> {
        self.sampler().sample_actions(histories, rows, rng, out)
    }

    fn rollout(
        &self,
        system: &dyn DynamicSystem,
        histories: &[f32],
        rows: usize,
        horizon: usize,
        rng: &mut StdRng,
    ) -> Result<Vec<f32>, RolloutError> {
        self.sampler().rollout(system, histories, rows, horizon, rng)
    }
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BaselineError + '_ {
    move |source| BaselineError::Io { path: path.display().to_string(), source }
}

/// Writes a baseline directory (weights first, then the card that names their checksum).
pub fn save(dir: &Path, model: &Baseline, record: TrainingRecord) -> Result<BaselineCard, BaselineError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let tensors = model.tensors();
    let (weights_file, weights_sha256) = if tensors.is_empty() {
        (None, None)
    } else {
        let path = dir.join(WEIGHTS_FILE);
        let meta = HashMap::from([("format".to_string(), BASELINE_FORMAT.to_string())]);
        tensor_file::write(&path, &tensors, meta)?;
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        (Some(WEIGHTS_FILE.to_string()), Some(sha256_hex(&bytes)))
    };
    let card = BaselineCard {
        format: BASELINE_FORMAT.to_string(),
        kind: model.kind(),
        crate_version: env!("CARGO_PKG_VERSION").to_string(),
        system: record.system,
        state_dim: model.state_dim(),
        action_dim: model.action_dim(),
        history_len: model.history_len(),
        model: model.model_json()?,
        training: record.training,
        metrics: record.metrics,
        notes: record.notes,
        weights_file,
        weights_sha256,
        fold: record.fold,
        data_windows: record.data_windows,
    };
    let card_path = dir.join(CARD_FILE);
    let text = serde_json::to_string_pretty(&card)
        .map_err(|e| BaselineError::BadCard { path: card_path.display().to_string(), reason: e.to_string() })?;
    tensor_file::write_atomically(&card_path, format!("{text}\n").as_bytes())?;
    Ok(card)
}

/// A baseline read back from disk.
#[derive(Debug, Clone)]
pub struct LoadedBaseline {
    /// Where it was loaded from.
    pub dir: PathBuf,
    /// Its card.
    pub card: BaselineCard,
    /// The model.
    pub model: Baseline,
}

/// Reads and checks a baseline card alone.
pub fn read_card(dir: &Path) -> Result<BaselineCard, BaselineError> {
    let path = dir.join(CARD_FILE);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let bad = |reason: String| BaselineError::BadCard { path: path.display().to_string(), reason };
    let card: BaselineCard = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    if card.format != BASELINE_FORMAT {
        return Err(bad(format!("format '{}' is not supported (expected '{BASELINE_FORMAT}')", card.format)));
    }
    if let Some(name) = &card.weights_file
        && (name.contains('/') || name.contains('\\') || name.starts_with('.'))
    {
        return Err(bad(format!("weights file name '{name}' must be a plain file name")));
    }
    Ok(card)
}

/// Loads a baseline directory: checks the card, the weights' checksum and that
/// the model's sizes agree with the card.
pub fn load(dir: &Path) -> Result<LoadedBaseline, BaselineError> {
    let card = read_card(dir)?;
    let card_path = dir.join(CARD_FILE);
    let bad_card = |reason: String| BaselineError::BadCard { path: card_path.display().to_string(), reason };
    let tensors = match (&card.weights_file, &card.weights_sha256) {
        (Some(name), Some(expected)) => {
            let path = dir.join(name);
            let bytes = std::fs::read(&path).map_err(io(&path))?;
            let digest = sha256_hex(&bytes);
            if &digest != expected {
                return Err(BaselineError::BadWeights {
                    path: path.display().to_string(),
                    reason: format!("SHA-256 {digest} does not match the card's {expected} (corrupt or replaced file)"),
                });
            }
            tensor_file::parse(&path, &bytes)?.tensors
        }
        (None, None) => BTreeMap::new(),
        _ => return Err(bad_card("weights_file and weights_sha256 must be given together".into())),
    };
    let weights_path = dir.join(card.weights_file.as_deref().unwrap_or(WEIGHTS_FILE)).display().to_string();
    let model = match card.kind {
        BaselineKind::Cam => {
            let config: cam::CamConfig =
                serde_json::from_value(card.model.clone()).map_err(|e| bad_card(e.to_string()))?;
            Baseline::Cam(cam::Cam::new(config).map_err(|e| bad_card(e.to_string()))?)
        }
        BaselineKind::Gmr => {
            let description: gmr::GmrDescription =
                serde_json::from_value(card.model.clone()).map_err(|e| bad_card(e.to_string()))?;
            Baseline::Gmr(
                gmr::Gmr::from_parts(description, &tensors)
                    .map_err(|e| BaselineError::BadWeights { path: weights_path.clone(), reason: e.to_string() })?,
            )
        }
        BaselineKind::PMlp | BaselineKind::PLstm => {
            let description: pnet::PNetDescription =
                serde_json::from_value(card.model.clone()).map_err(|e| bad_card(e.to_string()))?;
            let net = pnet::PNet::from_parts(description, &tensors)
                .map_err(|e| BaselineError::BadWeights { path: weights_path.clone(), reason: e.to_string() })?;
            Baseline::Net(net)
        }
    };
    if model.kind() != card.kind {
        return Err(bad_card(format!("card says '{}' but the model is '{}'", card.kind, model.kind())));
    }
    if (model.state_dim(), model.action_dim(), model.history_len())
        != (card.state_dim, card.action_dim, card.history_len)
    {
        return Err(bad_card(format!(
            "card sizes state/action/history {}/{}/{} differ from the model's {}/{}/{}",
            card.state_dim,
            card.action_dim,
            card.history_len,
            model.state_dim(),
            model.action_dim(),
            model.history_len()
        )));
    }
    Ok(LoadedBaseline { dir: dir.to_path_buf(), card, model })
}

/// [`load`] as a boxed sampler, for callers that only sample.
pub fn load_sampler(dir: &Path) -> Result<Box<dyn ActionSampler>, BaselineError> {
    Ok(Box::new(load(dir)?.model))
}

/// Shared helpers of the unit tests: small synthetic and simulated data.
#[cfg(test)]
pub(crate) mod test_support {
    use gantrack_core::dataset::WindowedDataset;

    /// A temporary directory unique to this process and test name.
    pub fn temp_dir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("gantrack-baselines-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Mean squared difference between `pred` and `truth`.
    pub fn mse(pred: &[f32], truth: &[f32]) -> f64 {
        pred.iter().zip(truth).map(|(p, t)| f64::from(p - t).powi(2)).sum::<f64>() / truth.len().max(1) as f64
    }

    /// Variance of `data`'s actions around their per-component mean (the
    /// MSE of the best constant predictor), averaged over components.
    pub fn action_variance(data: &WindowedDataset) -> f64 {
        let a = data.action_dim;
        let n = data.len() as f64;
        (0..a)
            .map(|j| {
                let vals: Vec<f64> = data.actions.iter().skip(j).step_by(a).map(|&v| f64::from(v)).collect();
                let mean = vals.iter().sum::<f64>() / n;
                vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n
            })
            .sum::<f64>()
            / a as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kind_names_round_trip() {
        for kind in BaselineKind::ALL {
            assert_eq!(kind.name().parse::<BaselineKind>().unwrap(), kind);
            let json = serde_json::to_string(&kind).unwrap();
            assert_eq!(json, format!("\"{}\"", kind.name()));
        }
        assert!("lstm".parse::<BaselineKind>().is_err());
    }

    /// End to end on a short simulated highway recording (EKF-smoothed, six-car
    /// cases): every baseline samples finite actions and 25-step futures through
    /// the scene's update, and the fitted ones beat holding the velocity at the
    /// one-step velocity error where the data has structure.
    #[test]
    fn every_baseline_rolls_out_simulated_highway_cases() {
        use gantrack_core::systems::highway::{
            ACTION_CENTRE_VELOCITY, FUTURE_STEPS, HISTORY_STEPS, HighwayScene, STATE_CENTRE_VELOCITY, STATE_DIM,
        };
        use gantrack_highway::scenes::{SceneConfig, extract_cases, to_windowed};
        use gantrack_highway::simulator::{SimulatorConfig, simulate};
        use gantrack_highway::smoothing::{EkfConfig, smooth_recording};
        use rand::SeedableRng;

        let sim = SimulatorConfig {
            seed: 5,
            section_length_m: 400.0,
            warmup_s: 60.0,
            duration_s: 45.0,
            ..SimulatorConfig::default()
        };
        let recording = smooth_recording(&simulate(&sim).unwrap().recording, &EkfConfig::default()).unwrap();
        let (cases, _) = extract_cases(&[recording], &SceneConfig::default()).unwrap();
        assert!(cases.len() >= 20, "only {} cases", cases.len());
        let data = to_windowed(&cases, HISTORY_STEPS).unwrap();

        let cam = Baseline::Cam(cam::Cam::new(cam::CamConfig::highway(cam::Extrapolation::Quadratic)).unwrap());
        let mut gmr_config = gmr::GmrConfig::highway();
        gmr_config.em.components = 3;
        gmr_config.em.max_iterations = 30;
        let gmr = Baseline::Gmr(gmr::Gmr::fit(gmr_config, &data, None).unwrap().0);
        let net = |arch| {
            let config = pnet::PNetConfig { width: 16, hidden_layers: 2, ..pnet::PNetConfig::highway(arch) };
            let normaliser = gantrack_core::model::normaliser::Normaliser::fit(&data);
            Baseline::Net(pnet::random_pnet(&config, normaliser, 1).unwrap())
        };
        let models = [cam, gmr, net(pnet::Architecture::Mlp), net(pnet::Architecture::Lstm)];

        let n = data.len();
        let hold_mae: f64 = (0..n)
            .map(|i| {
                let current = &data.history(i)[(HISTORY_STEPS - 1) * STATE_DIM..];
                f64::from((data.action(i)[ACTION_CENTRE_VELOCITY] - current[STATE_CENTRE_VELOCITY]).abs())
            })
            .sum::<f64>()
            / n as f64;
        let system = HighwayScene::new();
        let rows = 8;
        let starts: Vec<f32> = (0..rows).flat_map(|i| data.history(i * FUTURE_STEPS).to_vec()).collect();
        for model in &models {
            let mut rng = StdRng::seed_from_u64(3);
            let futures = model.rollout(&system, &starts, rows, FUTURE_STEPS, &mut rng).unwrap();
            assert_eq!(futures.len(), rows * FUTURE_STEPS * STATE_DIM);
            assert!(futures.iter().all(|v| v.is_finite()), "{}", model.kind());
            let mut out = vec![0.0f32; n * model.action_dim()];
            model.sample_actions(&data.histories, n, &mut rng, &mut out).unwrap();
            let mae: f64 = (0..n)
                .map(|i| {
                    f64::from((out[i * 7 + ACTION_CENTRE_VELOCITY] - data.action(i)[ACTION_CENTRE_VELOCITY]).abs())
                })
                .sum::<f64>()
                / n as f64;
            eprintln!("{}: one-step centre velocity MAE {mae:.4} m/s (hold: {hold_mae:.4})", model.kind());
            if matches!(model.kind(), BaselineKind::Cam | BaselineKind::Gmr) {
                assert!(mae < hold_mae, "{}: {mae} vs hold {hold_mae}", model.kind());
            }
        }
    }

    #[test]
    fn missing_or_corrupt_cards_are_errors() {
        let dir = test_support::temp_dir("card");
        assert!(matches!(load(&dir), Err(BaselineError::Io { .. })));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(CARD_FILE), "{ nope").unwrap();
        assert!(matches!(load(&dir), Err(BaselineError::BadCard { .. })));
        let model = Baseline::Cam(cam::Cam::new(cam::CamConfig::highway(cam::Extrapolation::Quadratic)).unwrap());
        save(&dir, &model, TrainingRecord::default()).unwrap();
        let path = dir.join(CARD_FILE);
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replace(BASELINE_FORMAT, "gantrack-baseline/0")).unwrap();
        assert!(load(&dir).unwrap_err().to_string().contains("not supported"));
        std::fs::write(&path, text.replace("\"fit_steps\": 5", "\"fit_steps\": 50")).unwrap();
        assert!(matches!(load(&dir), Err(BaselineError::BadCard { .. })));
        std::fs::write(&path, text).unwrap();
        assert!(load(&dir).is_ok());
    }
}
