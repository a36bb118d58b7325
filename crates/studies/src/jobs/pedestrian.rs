//! Pedestrian training jobs on ETH/UCY: the model's sizes, its training
//! settings, and a split's recordings as [`JobData`] of pedestrian scenes.

use serde::{Deserialize, Serialize};

use gantrack_core::config::ModelConfig;
use gantrack_core::dataset::WindowedDataset;
use gantrack_core::systems::pedestrian::{HISTORY_STEPS, PedestrianScene};
use gantrack_core::systems::{DynamicSystem, SystemSpec};
use gantrack_learn::train::job::JobData;
use gantrack_learn::train::rmsprop::{RmsPropConfig, RmsPropKind};
use gantrack_learn::train::trainer::{TrainSettings, VarietyLoss};
use gantrack_pedestrian::dataset::scene_dataset;
use gantrack_pedestrian::eth_ucy::{Recording, SplitData, TrainingScenes};

/// System kind of pedestrian model cards (the scene's own [`KIND`](gantrack_core::systems::pedestrian::KIND)).
pub use gantrack_core::systems::pedestrian::KIND as PEDESTRIAN_KIND;
/// At most this many held-out examples for the one-step MAE of each evaluation.
pub const MAX_HELD_OUT_EXAMPLES: usize = 4_000;

/// The pedestrian model's sizes: the paper's LSTM 128 and FC 64 (4 layers)
/// generator and discriminator with noise dimension 128 (the vehicle model's),
/// a window of [`HISTORY_STEPS`] scene states, and the state changes as extra
/// inputs (as the shipped highway model).
pub fn pedestrian_config(scene: &PedestrianScene) -> ModelConfig {
    ModelConfig {
        history_len: HISTORY_STEPS,
        input_deltas: true,
        ..ModelConfig::vehicle(scene.state_dim(), scene.action_dim())
    }
}

/// Training options of a pedestrian run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PedestrianTrainOptions {
    /// Total iterations.
    pub iterations: u64,
    /// Examples per batch.
    pub batch_size: usize,
    /// RMSProp learning rate.
    pub learning_rate: f32,
    /// Consensus coefficient γ.
    pub gamma: f64,
    /// Seed of initial weights, batches and noise.
    pub seed: u64,
    /// Validation period in iterations.
    pub eval_every: u64,
    /// Checkpoint period in iterations.
    pub checkpoint_every: u64,
    /// Decay of the generator's moving average (none: no average).
    pub generator_average: Option<f64>,
    /// Social GAN's variety loss besides the adversarial one (none: the paper's losses only).
    pub variety: Option<VarietyLoss>,
}

impl Default for PedestrianTrainOptions {
    fn default() -> Self {
        Self {
            iterations: 20_000,
            batch_size: 64,
            learning_rate: 1e-4,
            gamma: 0.1,
            seed: 17,
            eval_every: 1_000,
            checkpoint_every: 500,
            generator_average: Some(0.999),
            variety: None,
        }
    }
}

impl PedestrianTrainOptions {
    /// The trainer settings: RMSProp (TF1), snapshots chosen by
    /// `eval::eth_ucy::JointSelection` on validation windows.
    pub fn settings(&self) -> TrainSettings {
        TrainSettings {
            iterations: self.iterations,
            batch_size: self.batch_size,
            optimizer: RmsPropConfig::new(RmsPropKind::Tf1, self.learning_rate),
            gamma: self.gamma,
            seed: self.seed,
            eval_every: self.eval_every,
            checkpoint_every: self.checkpoint_every,
            eval_draws: 4,
            final_learning_rate: None,
            select_by: Some(crate::eval::eth_ucy::JOINT_SELECTION.to_string()),
            generator_average: self.generator_average,
            variety: self.variety,
        }
    }
}

/// The scene system of the shipped pedestrian models.
pub fn default_scene() -> PedestrianScene {
    PedestrianScene::default()
}

/// The spec of `scene` for model cards.
pub fn system_spec(scene: &PedestrianScene) -> SystemSpec {
    SystemSpec::pedestrian(scene.settings())
}

/// Every `k`-th example, `k` the smallest stride leaving at most `max`.
fn thin(data: &WindowedDataset, max: usize) -> WindowedDataset {
    let stride = data.len().div_ceil(max.max(1)).max(1);
    let mut out = WindowedDataset::new(data.state_dim, data.action_dim, data.history_len);
    for i in (0..data.len()).step_by(stride) {
        out.push(data.history(i), data.action(i));
    }
    out
}

/// A split's recordings as a training job: every scene example of the
/// training files, a thinned set of the validation files' (the one-step MAE),
/// and of the test scene's (the card's number; the validation set again for
/// [`TrainingScenes::All`], which has no test scene).
pub fn job_data(scene: &PedestrianScene, data: &SplitData) -> JobData {
    let train = scene_dataset(scene, &data.train);
    let validation = thin(&scene_dataset(scene, &data.validation), MAX_HELD_OUT_EXAMPLES);
    let test = match data.scenes {
        TrainingScenes::All => validation.clone(),
        TrainingScenes::Split(_) => thin(&scene_dataset(scene, &data.test), MAX_HELD_OUT_EXAMPLES),
    };
    let names = |recs: &[Recording]| recs.iter().map(|r| r.name.as_str()).collect::<Vec<_>>().join(", ");
    let test_text = match data.scenes {
        TrainingScenes::All => "no test scene (the card's test numbers are on the validation examples)".to_string(),
        TrainingScenes::Split(s) => format!("test scene {} ({})", s.display_name(), names(&data.test)),
    };
    JobData {
        description: format!(
            "ETH/UCY, training scenes '{}': train/*_train.txt and val/*_val.txt of {}; {test_text}; {} training, {} validation (thinned) scene examples",
            data.scenes.name(),
            names(&data.train),
            train.len(),
            validation.len()
        ),
        train,
        validation,
        test,
        // Leave-one-out splits are not cross-validation folds of the highway data.
        fold: None,
        data_windows: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_the_papers_networks_on_the_default_scene() {
        let scene = default_scene();
        let c = pedestrian_config(&scene);
        assert_eq!((c.state_dim, c.action_dim, c.noise_dim, c.history_len), (22, 10, 128, HISTORY_STEPS));
        assert_eq!((c.lstm_hidden, c.fc_width, c.fc_layers), (128, 64, 4));
        assert!(c.validate().is_ok());
        let s = PedestrianTrainOptions::default().settings();
        assert!(s.validate().is_ok());
        assert_eq!(s.select_by.as_deref(), Some(crate::eval::eth_ucy::JOINT_SELECTION));
        let spec = system_spec(&scene);
        assert_eq!(gantrack_core::systems::build_system(&spec).unwrap().state_dim(), 22);
    }

    #[test]
    fn thinning_keeps_at_most_the_cap() {
        let mut d = WindowedDataset::new(1, 1, 1);
        for i in 0..10 {
            d.push(&[i as f32], &[0.0]);
        }
        let t = thin(&d, 4);
        assert_eq!(t.len(), 4);
        assert_eq!(t.history(1), &[3.0]);
    }
}
