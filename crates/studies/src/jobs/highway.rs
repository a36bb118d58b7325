//! Highway training jobs (paper Section V-C): the vehicle model's sizes and
//! training settings, a data source's windowed sets as [`JobData`], and the
//! fine-tuning entry that continues from a saved model.
//!
//! The proposed model is pre-trained on simulated scenes and then fine-tuned on
//! the real training windows: [`pretrain_trainer`] starts from random weights,
//! [`finetune_trainer`] from a model directory written by
//! `gantrack_learn::train::job::export` (same sizes, same normalisation, fresh optimiser).

use serde::{Deserialize, Serialize};

use gantrack_core::config::ModelConfig;
use gantrack_core::systems::SystemSpec;
use gantrack_core::systems::highway::{ACTION_DIM, HISTORY_STEPS, HighwaySceneSettings, STATE_DIM};
use gantrack_highway::dataset::SourceData;
use gantrack_learn::model::TrainableModel;
use gantrack_learn::train::job::JobData;
use gantrack_learn::train::rmsprop::{RmsPropConfig, RmsPropKind};
use gantrack_learn::train::trainer::{TrainError, TrainSettings, Trainer};

/// System kind of highway model cards (the scene's own [`KIND`](gantrack_core::systems::highway::KIND)).
pub use gantrack_core::systems::highway::KIND as HIGHWAY_KIND;

/// The vehicle model's sizes: the core G and D with noise dimension 128 and a
/// window of [`HISTORY_STEPS`] scene states (2 s at 5 Hz).
pub fn vehicle_config() -> ModelConfig {
    ModelConfig { history_len: HISTORY_STEPS, ..ModelConfig::vehicle(STATE_DIM, ACTION_DIM) }
}

/// The spec of the six-car scene system stored in highway model cards.
pub fn system_spec() -> SystemSpec {
    SystemSpec::highway(&HighwaySceneSettings::default())
}

/// Training options of a highway run; the defaults are the paper's (RMSProp,
/// learning rate 1e-4, consensus γ = 0.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HighwayTrainOptions {
    /// Total iterations (the paper ran 100,000).
    pub iterations: u64,
    /// Examples per batch.
    pub batch_size: usize,
    /// RMSProp learning rate.
    pub learning_rate: f32,
    /// RMSProp semantics.
    pub optimizer: RmsPropKind,
    /// Consensus coefficient γ.
    pub gamma: f64,
    /// Seed of initial weights, batches and noise.
    pub seed: u64,
    /// Validation period in iterations.
    pub eval_every: u64,
    /// Checkpoint period in iterations.
    pub checkpoint_every: u64,
    /// Noise draws per validation example.
    pub eval_draws: usize,
    /// Feed the state changes as extra inputs (`ModelConfig::input_deltas`;
    /// not in the paper). Used by fresh runs; continued runs keep their model's.
    #[serde(default)]
    pub input_deltas: bool,
    /// Pick the best snapshot by the rollout errors on validation cases
    /// (`eval::highway::HighwayRolloutSelection`, attached by the caller with
    /// `Trainer::set_selection`) instead of the one-step MAE.
    #[serde(default)]
    pub select_by_rollout: bool,
    /// Evaluate and export a moving average of the generator's weights with
    /// this decay (`TrainSettings::generator_average`; not in the paper).
    #[serde(default)]
    pub generator_average: Option<f64>,
}

impl Default for HighwayTrainOptions {
    fn default() -> Self {
        Self {
            iterations: 100_000,
            batch_size: 64,
            learning_rate: 1e-4,
            optimizer: RmsPropKind::Tf1,
            gamma: 0.1,
            seed: 0,
            eval_every: 500,
            checkpoint_every: 500,
            eval_draws: 4,
            input_deltas: false,
            select_by_rollout: false,
            generator_average: None,
        }
    }
}

impl HighwayTrainOptions {
    /// The model configuration of a fresh run with these options.
    pub fn model_config(&self) -> ModelConfig {
        ModelConfig { input_deltas: self.input_deltas, ..vehicle_config() }
    }

    /// The trainer settings of these options.
    pub fn settings(&self) -> TrainSettings {
        TrainSettings {
            iterations: self.iterations,
            batch_size: self.batch_size,
            optimizer: RmsPropConfig::new(self.optimizer, self.learning_rate),
            gamma: self.gamma,
            seed: self.seed,
            eval_every: self.eval_every,
            checkpoint_every: self.checkpoint_every,
            eval_draws: self.eval_draws,
            final_learning_rate: None,
            select_by: self.select_by_rollout.then(|| crate::eval::highway::ROLLOUT_SELECTION.to_string()),
            generator_average: self.generator_average,
            variety: None,
        }
    }
}

/// A data source's windowed sets as a training job (validation for model
/// selection, test only for the card's numbers).
pub fn job_data(source: &SourceData) -> JobData {
    JobData {
        train: source.train.clone(),
        validation: source.validation.clone(),
        test: source.test.clone(),
        description: source.description.clone(),
        fold: source.fold,
        data_windows: Some(source.cases.windows()),
    }
}

/// A fresh pre-training run on `data.train` (normalisation fitted there).
pub fn pretrain_trainer(options: &HighwayTrainOptions, data: &JobData) -> Result<Trainer, TrainError> {
    Trainer::new(options.model_config(), options.settings(), system_spec(), &data.train)
}

/// A run continuing from a loaded highway model: its weights and
/// normalisation, fresh optimiser slots, iterations from 0. Used for
/// fine-tuning on the real windows and for a further stage on the simulated
/// scenes (e.g. at a lower learning rate).
pub fn finetune_trainer(trainable: &TrainableModel, options: &HighwayTrainOptions) -> Result<Trainer, TrainError> {
    let model = &trainable.model;
    if model.card.system.kind != HIGHWAY_KIND {
        return Err(TrainError::InvalidSettings(format!(
            "model in {} was trained on '{}', not '{HIGHWAY_KIND}'",
            model.dir.display(),
            model.card.system.kind
        )));
    }
    if (ModelConfig { input_deltas: false, ..model.card.config.clone() }) != vehicle_config() {
        return Err(TrainError::InvalidSettings(format!(
            "model in {} has other sizes than the vehicle model",
            model.dir.display()
        )));
    }
    Trainer::from_pretrained(
        model.card.config.clone(),
        options.settings(),
        model.card.system.clone(),
        model.card.normaliser.clone(),
        &trainable.generator,
        &trainable.discriminator,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::build_system;
    use gantrack_highway::dataset::{SimulatedDataConfig, build_simulated_data};
    use gantrack_learn::model::load_trainable;
    use gantrack_learn::train::job::{Snapshot, export};
    use gantrack_learn::train::trainer::Silent;

    #[test]
    fn defaults_are_the_papers_settings() {
        let c = vehicle_config();
        assert_eq!((c.state_dim, c.action_dim, c.noise_dim, c.history_len), (22, 7, 128, 10));
        let s = HighwayTrainOptions::default().settings();
        assert_eq!(s.optimizer.learning_rate, 1e-4);
        assert_eq!(s.gamma, 0.1);
        assert_eq!((s.select_by.as_deref(), s.generator_average), (None, None));
        let chosen = HighwayTrainOptions {
            select_by_rollout: true,
            generator_average: Some(0.99),
            ..HighwayTrainOptions::default()
        }
        .settings();
        assert_eq!(chosen.select_by.as_deref(), Some(crate::eval::highway::ROLLOUT_SELECTION));
        assert_eq!(chosen.generator_average, Some(0.99));
        let system = build_system(&system_spec()).unwrap();
        assert_eq!(system.state_dim(), c.state_dim);
    }

    /// Pre-train a few steps on tiny simulated data, export, load, fine-tune:
    /// the fine-tune starts from the exported weights and keeps the normaliser.
    #[test]
    fn pretrain_export_and_finetune_round_trip() {
        let source = build_simulated_data(&SimulatedDataConfig::small(6, 1)).unwrap();
        let data = job_data(&source);
        let options = HighwayTrainOptions {
            iterations: 2,
            batch_size: 4,
            gamma: 0.0,
            eval_every: 2,
            checkpoint_every: 2,
            eval_draws: 1,
            ..HighwayTrainOptions::default()
        };
        let dir = std::env::temp_dir().join(format!("gantrack-hw-train-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut trainer = pretrain_trainer(&options, &data).unwrap();
        trainer.run(&data.train, &data.validation, &dir.join("run"), &mut Silent).unwrap();
        let card = export(&trainer, Snapshot::Last, &data, "highway-test", Vec::new(), &dir.join("model")).unwrap();
        assert_eq!(card.system.kind, HIGHWAY_KIND);
        let model = load_trainable(&dir.join("model"), Some(HIGHWAY_KIND)).unwrap();
        let tuned = finetune_trainer(&model, &options).unwrap();
        assert_eq!(tuned.iteration(), 0);
        assert_eq!(tuned.normaliser(), trainer.normaliser());
        assert_eq!(tuned.generator().to_f32_vecs().unwrap(), trainer.generator().to_f32_vecs().unwrap());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
