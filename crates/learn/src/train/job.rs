//! A training job end to end: the data sets of a system, and exporting a run
//! (its best-on-validation or last weights) as a model directory with a card.

use std::collections::BTreeMap;
use std::path::Path;

use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use super::trainer::{TrainError, Trainer, evaluate_predictor, mix_seed};
use crate::model::save_model;
use crate::nn::params::generator_weights;
use gantrack_core::dataset::WindowedDataset;
use gantrack_core::model::{CrossValidationFold, ModelCard, ModelError};
use gantrack_core::systems::lotka_volterra::{LvSettings, held_out_set, training_set_with_history_noise};
use gantrack_infer::rollout::{ActionSampler, Predictor};

/// Training, validation (model selection) and test (reporting) sets.
#[derive(Debug, Clone)]
pub struct JobData {
    /// Training examples.
    pub train: WindowedDataset,
    /// Validation examples: the trainer's held-out MAE and best snapshot use these.
    pub validation: WindowedDataset,
    /// Test examples: only for the numbers reported in the card.
    pub test: WindowedDataset,
    /// Where the data came from, for the card.
    pub description: String,
    /// The cross-validation fold whose windows are `test`, for the card
    /// ([`ModelCard::fold`]); `None` for an ordinary split.
    pub fold: Option<CrossValidationFold>,
    /// The recordings of `train`, `validation` and `test`, for the card
    /// ([`ModelCard::data_windows`]); `None` where examples have no recordings.
    pub data_windows: Option<gantrack_core::model::DataWindows>,
}

/// Sizes of the Lotka-Volterra data sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LvDataSizes {
    /// Training examples (the PyTorch reference uses 50,000).
    pub train: usize,
    /// Validation examples (2,000).
    pub validation: usize,
    /// Test examples (2,000).
    pub test: usize,
}

/// How the Lotka-Volterra training windows are drawn beyond their count.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LvAugmentation {
    /// Relative random-walk perturbation per window position (0 = exact
    /// windows; see [`training_set_with_history_noise`]).
    pub history_noise: f64,
}

impl Default for LvDataSizes {
    fn default() -> Self {
        Self { train: 50_000, validation: 2_000, test: 2_000 }
    }
}

/// Draws the Lotka-Volterra sets; each has its own seed derived from `seed`,
/// so the validation and test sets never overlap the training draws.
pub fn lotka_volterra_data(
    settings: &LvSettings,
    sizes: LvDataSizes,
    augmentation: LvAugmentation,
    seed: u64,
) -> JobData {
    let mut train_rng = StdRng::seed_from_u64(mix_seed(seed, 10_000));
    let train = training_set_with_history_noise(settings, sizes.train, augmentation.history_noise, &mut train_rng);
    let validation =
        held_out_set(settings, sizes.validation, 1, &mut StdRng::seed_from_u64(mix_seed(seed, 20_000))).data;
    let test = held_out_set(settings, sizes.test, 1, &mut StdRng::seed_from_u64(mix_seed(seed, 30_000))).data;
    let augmented = if augmentation.history_noise > 0.0 {
        format!(
            " perturbed by a relative random walk of {} per position with targets from the perturbed state,",
            augmentation.history_noise
        )
    } else {
        String::new()
    };
    JobData {
        train,
        validation,
        test,
        description: format!(
            "Lotka-Volterra, {} training windows (offsets 0..={} after the drawn state),{augmented} {} validation and {} test windows ending at the drawn state; seed {seed}",
            sizes.train, settings.train_offset_span, sizes.validation, sizes.test
        ),
        fold: None,
        data_windows: None,
    }
}

/// Which weights of a run to export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Snapshot {
    /// The snapshot with the lowest validation MAE.
    #[default]
    Best,
    /// The weights after the last iteration.
    Last,
}

/// Errors of exporting.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// Training-side failure.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// Writing the model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Writes the run's chosen weights as a model directory, with test-set metrics
/// measured here on the exported weights.
pub fn export(
    trainer: &Trainer,
    snapshot: Snapshot,
    data: &JobData,
    name: &str,
    notes: Vec<String>,
    out_dir: &Path,
) -> Result<ModelCard, ExportError> {
    let selects = trainer.settings().select_by.is_some();
    let (generator, discriminator, iteration, val_mae, val_score) = match (snapshot, trainer.best()) {
        (Snapshot::Best, Some(best)) => {
            let (g, d) = trainer.param_sets_from(&best.generator, &best.discriminator)?;
            (g, d, best.iteration, Some(best.heldout_mae), Some(best.score).filter(|_| selects))
        }
        _ => (
            trainer.inference_generator()?,
            trainer.discriminator().clone(),
            trainer.iteration(),
            trainer.history().last().map(|r| r.heldout_mae),
            trainer.history().last().and_then(|r| r.selection_score),
        ),
    };
    let weights = generator_weights(trainer.config(), &generator.detached())
        .map_err(|e| TrainError::InvalidData(e.to_string()))?;
    let predictor =
        Predictor::new(trainer.config().clone(), weights, trainer.normaliser().clone()).map_err(TrainError::Rollout)?;
    let s = trainer.settings();
    let (test_mae, test_mae_of_mean, test_std) = evaluate_predictor(&predictor, &data.test, s.eval_draws, s.seed)?;
    let mut metrics = BTreeMap::new();
    metrics.insert("test_mae".to_string(), test_mae);
    metrics.insert("test_mae_of_mean".to_string(), test_mae_of_mean);
    metrics.insert("test_sample_std".to_string(), test_std);
    if let Some(v) = val_mae {
        metrics.insert("validation_mae".to_string(), v);
    }
    if let Some(v) = val_score {
        metrics.insert("validation_selection_score".to_string(), v);
    }
    metrics.insert("snapshot_iteration".to_string(), iteration as f64);
    let training = serde_json::json!({
        "settings": trainer.settings(),
        "iterations_run": trainer.iteration(),
        "snapshot": snapshot,
        "snapshot_iteration": iteration,
        "wall_time_s": trainer.elapsed_s(),
        "data": data.description,
        "train_examples": data.train.len(),
        "validation_examples": data.validation.len(),
        "test_examples": data.test.len(),
        "history_len": predictor.history_len(),
    });
    let card = ModelCard {
        format: String::new(),
        name: name.to_string(),
        crate_version: env!("CARGO_PKG_VERSION").to_string(),
        system: trainer.system().clone(),
        config: trainer.config().clone(),
        normaliser: trainer.normaliser().clone(),
        training,
        metrics,
        notes,
        weights_file: String::new(),
        weights_sha256: String::new(),
        fold: data.fold,
        data_windows: data.data_windows.clone(),
        tracking: None,
        calibration: None,
    };
    Ok(save_model(out_dir, card, &generator, &discriminator)?)
}
