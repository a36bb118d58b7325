//! A model directory loaded for inference: the card, the generator's `f32`
//! weights with their normalisation (a [`Predictor`]) and the system, read
//! straight from the safetensors file (no training framework in between). The
//! discriminator's weights are validated with the rest of the file and then
//! dropped: nothing at run time needs them.

use std::path::{Path, PathBuf};

use gantrack_core::model::{ModelCard, ModelError, read_model};
use gantrack_core::systems::DynamicSystem;

use crate::inference::GeneratorWeights;
use crate::rollout::Predictor;

/// A loaded model, ready to predict.
pub struct LoadedModel {
    /// Where it was loaded from.
    pub dir: PathBuf,
    /// The card.
    pub card: ModelCard,
    /// The generator with its normalisation.
    pub predictor: Predictor,
    /// The system it was trained on.
    pub system: Box<dyn DynamicSystem>,
}

impl std::fmt::Debug for LoadedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoadedModel").field("dir", &self.dir).field("name", &self.card.name).finish()
    }
}

impl LoadedModel {
    /// The model of a card whose generator parameters (in
    /// `gantrack_core::model::params::param_specs` order) were read from `dir`.
    pub fn from_parts(
        dir: &Path,
        card: ModelCard,
        generator: &[Vec<f32>],
        system: Box<dyn DynamicSystem>,
    ) -> Result<Self, ModelError> {
        let bad = |reason: String| ModelError::BadWeights {
            path: dir.join(&card.weights_file).display().to_string(),
            reason,
        };
        let weights = GeneratorWeights::from_pytorch(&card.config, generator).map_err(|e| bad(e.to_string()))?;
        let predictor =
            Predictor::new(card.config.clone(), weights, card.normaliser.clone()).map_err(|e| bad(e.to_string()))?;
        Ok(Self { dir: dir.to_path_buf(), card, predictor, system })
    }
}

/// Loads a model directory; with `expected_system`, also checks the card's
/// system kind. Every check of `gantrack_core::model::read_model` applies.
pub fn load_model(dir: &Path, expected_system: Option<&str>) -> Result<LoadedModel, ModelError> {
    let (card, weights, system) = read_model(dir, expected_system)?;
    LoadedModel::from_parts(dir, card, &weights.generator, system)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::ActionSampler;
    use gantrack_core::config::ModelConfig;
    use gantrack_core::model::normaliser::Normaliser;
    use gantrack_core::model::params::{Network, init_values};
    use gantrack_core::model::{ModelWeights, write_model};
    use gantrack_core::systems::SystemSpec;
    use gantrack_core::systems::lotka_volterra::{self, LvSettings};
    use rand::{SeedableRng, rngs::StdRng};

    #[test]
    fn loads_the_generator_that_was_written() {
        let config = ModelConfig { noise_dim: 3, lstm_hidden: 8, fc_width: 8, ..ModelConfig::toy() };
        let mut rng = StdRng::seed_from_u64(1);
        let weights = ModelWeights {
            generator: init_values(&config, Network::Generator, &mut rng),
            discriminator: init_values(&config, Network::Discriminator, &mut rng),
        };
        let card = ModelCard::new(
            "test",
            SystemSpec::lotka_volterra(&LvSettings::default()),
            config.clone(),
            Normaliser::identity(2, 2),
        );
        let dir = std::env::temp_dir().join(format!("gantrack-infer-model-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let card = write_model(&dir, card, &weights).unwrap();
        let model = load_model(&dir, Some(lotka_volterra::KIND)).unwrap();
        assert_eq!(model.card, card);
        let direct = Predictor::new(
            config.clone(),
            GeneratorWeights::from_pytorch(&config, &weights.generator).unwrap(),
            card.normaliser.clone(),
        )
        .unwrap();
        let history = vec![1.0f32; config.history_len * 2];
        let a = model.predictor.rollout(model.system.as_ref(), &history, 1, 4, &mut StdRng::seed_from_u64(2)).unwrap();
        let b = direct.rollout(model.system.as_ref(), &history, 1, 4, &mut StdRng::seed_from_u64(2)).unwrap();
        assert_eq!(a, b);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
