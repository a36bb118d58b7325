//! Model directories with both networks as trainable candle parameters: export
//! of a trained pair, and loading a model to continue training from it
//! (fine-tuning, inspection). Serving loads the generator alone
//! (`gantrack_infer::model::load_model`).

use std::path::Path;

use candle_core::{Device, Tensor};
use gantrack_core::model::params::{Network, param_specs};
use gantrack_core::model::{ModelCard, ModelError, ModelWeights, read_model, write_model};
use gantrack_infer::model::LoadedModel;

use crate::nn::params::ParamSet;

/// A loaded model with both networks' parameters, ready to train on.
#[derive(Debug)]
pub struct TrainableModel {
    /// The model as inference sees it (card, predictor, system).
    pub model: LoadedModel,
    /// Generator parameters.
    pub generator: ParamSet,
    /// Discriminator parameters.
    pub discriminator: ParamSet,
}

/// Writes a model directory: the weights of both networks and the card (whose
/// checksum and file fields are filled in here).
pub fn save_model(
    dir: &Path,
    card: ModelCard,
    generator: &ParamSet,
    discriminator: &ParamSet,
) -> Result<ModelCard, ModelError> {
    let values = |set: &ParamSet| {
        set.to_f32_vecs().map_err(|e| ModelError::BadWeights {
            path: dir.display().to_string(),
            reason: format!("reading parameters: {e}"),
        })
    };
    let weights = ModelWeights { generator: values(generator)?, discriminator: values(discriminator)? };
    write_model(dir, card, &weights)
}

fn param_set(card: &ModelCard, network: Network, values: Vec<Vec<f32>>, dir: &Path) -> Result<ParamSet, ModelError> {
    let bad =
        |reason: String| ModelError::BadWeights { path: dir.join(&card.weights_file).display().to_string(), reason };
    let specs = param_specs(&card.config, network);
    let tensors = specs
        .iter()
        .zip(values)
        .map(|(spec, v)| Tensor::from_vec(v, spec.shape.as_slice(), &Device::Cpu))
        .collect::<candle_core::Result<Vec<_>>>()
        .map_err(|e| bad(e.to_string()))?;
    ParamSet::from_tensors(specs, &tensors).map_err(|e| bad(e.to_string()))
}

/// Loads a model directory with both networks' parameters; with
/// `expected_system`, also checks the card's system kind.
pub fn load_trainable(dir: &Path, expected_system: Option<&str>) -> Result<TrainableModel, ModelError> {
    let (card, weights, system) = read_model(dir, expected_system)?;
    let generator = param_set(&card, Network::Generator, weights.generator.clone(), dir)?;
    let discriminator = param_set(&card, Network::Discriminator, weights.discriminator, dir)?;
    let model = LoadedModel::from_parts(dir, card, &weights.generator, system)?;
    Ok(TrainableModel { model, generator, discriminator })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use gantrack_core::config::ModelConfig;
    use gantrack_core::model::normaliser::Normaliser;
    use gantrack_core::systems::SystemSpec;
    use gantrack_core::systems::lotka_volterra::{self, LvSettings};
    use rand::{SeedableRng, rngs::StdRng};

    #[test]
    fn saves_and_loads_both_networks() {
        let config = ModelConfig { noise_dim: 3, lstm_hidden: 8, fc_width: 8, ..ModelConfig::toy() };
        let mut rng = StdRng::seed_from_u64(1);
        let g = ParamSet::init(&config, Network::Generator, DType::F32, &mut rng).unwrap();
        let d = ParamSet::init(&config, Network::Discriminator, DType::F32, &mut rng).unwrap();
        let card = ModelCard::new(
            "test",
            SystemSpec::lotka_volterra(&LvSettings::default()),
            config,
            Normaliser::identity(2, 2),
        );
        let dir = std::env::temp_dir().join(format!("gantrack-learn-model-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let card = save_model(&dir, card, &g, &d).unwrap();
        let loaded = load_trainable(&dir, Some(lotka_volterra::KIND)).unwrap();
        assert_eq!(loaded.model.card, card);
        assert_eq!(loaded.generator.to_f32_vecs().unwrap(), g.to_f32_vecs().unwrap());
        assert_eq!(loaded.discriminator.to_f32_vecs().unwrap(), d.to_f32_vecs().unwrap());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
