//! Ordered, named parameter sets of the two networks.
//!
//! candle's `VarMap` is a hash map with random iteration order; training needs a
//! fixed order (flattening, optimiser slots, checkpoints), so parameters live in
//! a `Vec` with stable names such as `gen.lstm.weight_ih_l0` (PyTorch's names
//! under a network prefix). Initial values come from the project's own seeded
//! RNG because candle's CPU RNG cannot be seeded.

use candle_core::{DType, Device, Tensor, Var};
use gantrack_core::config::ModelConfig;
use gantrack_core::model::params::init_values_f64;
pub use gantrack_core::model::params::{Network, ParamSpec, param_specs};
use gantrack_infer::inference::{GeneratorWeights, InferenceError};
use rand::rngs::StdRng;

/// The trainable parameters of one network, in [`param_specs`] order.
#[derive(Debug, Clone)]
pub struct ParamSet {
    /// Specification, same order as `vars`.
    pub specs: Vec<ParamSpec>,
    /// The variables.
    pub vars: Vec<Var>,
}

impl ParamSet {
    /// Draws PyTorch-style initial values `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` from `rng`.
    pub fn init(config: &ModelConfig, network: Network, dtype: DType, rng: &mut StdRng) -> candle_core::Result<Self> {
        let specs = param_specs(config, network);
        let mut vars = Vec::with_capacity(specs.len());
        for (spec, values) in specs.iter().zip(init_values_f64(config, network, rng)) {
            let t = Tensor::from_vec(values, spec.shape.as_slice(), &Device::Cpu)?.to_dtype(dtype)?;
            vars.push(Var::from_tensor(&t)?);
        }
        Ok(Self { specs, vars })
    }

    /// Wraps existing tensors (checked against the specification by the caller).
    pub fn from_tensors(specs: Vec<ParamSpec>, tensors: &[Tensor]) -> candle_core::Result<Self> {
        let vars = tensors.iter().map(Var::from_tensor).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { specs, vars })
    }

    /// The variables as tensors (tracked: gradients flow to the variables).
    pub fn tensors(&self) -> Vec<Tensor> {
        self.vars.iter().map(|v| v.as_tensor().clone()).collect()
    }

    /// Detached copies: same values, no gradient tracking (inference, constants).
    pub fn detached(&self) -> Vec<Tensor> {
        self.vars.iter().map(|v| v.as_tensor().detach()).collect()
    }

    /// Total number of scalar parameters.
    pub fn num_scalars(&self) -> usize {
        self.specs.iter().map(|s| s.shape.iter().product::<usize>()).sum()
    }

    /// Copies all values out as f32 vectors, in order.
    pub fn to_f32_vecs(&self) -> candle_core::Result<Vec<Vec<f32>>> {
        self.vars.iter().map(|v| v.as_tensor().flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()).collect()
    }
}

/// The generator's inference weights from its training tensors (in
/// [`param_specs`] order): the bridge from the autograd networks to the
/// graph-free path of `gantrack_infer`.
pub fn generator_weights(config: &ModelConfig, params: &[Tensor]) -> Result<GeneratorWeights, InferenceError> {
    let values = params
        .iter()
        .map(|t| t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>())
        .collect::<candle_core::Result<Vec<_>>>()
        .map_err(|e| InferenceError::Weights(e.to_string()))?;
    GeneratorWeights::from_pytorch(config, &values)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::gan;
    use rand::{Rng, SeedableRng};

    #[test]
    fn toy_parameter_counts_match_pytorch() {
        // The PyTorch reference counts 92,482 (G) and 84,353 (D) for the toy sizes.
        let c = ModelConfig::toy();
        let mut rng = StdRng::seed_from_u64(0);
        let g = ParamSet::init(&c, Network::Generator, DType::F32, &mut rng).unwrap();
        let d = ParamSet::init(&c, Network::Discriminator, DType::F32, &mut rng).unwrap();
        assert_eq!(g.num_scalars(), 92_482);
        assert_eq!(d.num_scalars(), 84_353);
        assert_eq!(g.specs[0].name, "gen.lstm.weight_ih_l0");
        assert_eq!(d.specs.last().unwrap().name, "disc.fc3.bias");
    }

    #[test]
    fn init_is_seeded() {
        let c = ModelConfig::toy();
        let a = ParamSet::init(&c, Network::Generator, DType::F32, &mut StdRng::seed_from_u64(5)).unwrap();
        let b = ParamSet::init(&c, Network::Generator, DType::F32, &mut StdRng::seed_from_u64(5)).unwrap();
        assert_eq!(a.to_f32_vecs().unwrap(), b.to_f32_vecs().unwrap());
        let bound = 1.0 / (128f32).sqrt();
        assert!(a.to_f32_vecs().unwrap()[0].iter().all(|v| v.abs() <= bound));
    }

    #[test]
    fn matches_the_autograd_generator() -> Result<(), Box<dyn std::error::Error>> {
        let config = ModelConfig { state_dim: 3, action_dim: 2, noise_dim: 5, history_len: 4, ..ModelConfig::toy() };
        let mut rng = StdRng::seed_from_u64(3);
        let params = ParamSet::init(&config, Network::Generator, DType::F32, &mut rng)?;
        let (steps, rows, width) = (config.history_len, 7, config.generator_input_dim());
        let x: Vec<f32> = (0..steps * rows * width).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut augmented = Vec::new();
        for row in x.chunks_exact(width) {
            augmented.extend_from_slice(row);
            augmented.push(1.0);
        }
        let input = Tensor::from_vec(augmented, (steps, rows, width + 1), &Device::Cpu)?;
        let reference =
            gan::generator(&params.detached(), &input, config.lstm_hidden)?.flatten_all()?.to_vec1::<f32>()?;
        let weights = generator_weights(&config, &params.detached())?;
        let mut out = vec![0.0f32; rows * config.action_dim];
        weights.forward(&x, steps, rows, &mut out)?;
        for (a, b) in out.iter().zip(&reference) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        Ok(())
    }

    #[test]
    fn inference_init_draws_the_training_init() {
        let c = ModelConfig { noise_dim: 3, lstm_hidden: 8, fc_width: 8, ..ModelConfig::toy() };
        let set = ParamSet::init(&c, Network::Generator, DType::F32, &mut StdRng::seed_from_u64(9)).unwrap();
        let values = gantrack_core::model::params::init_values(&c, Network::Generator, &mut StdRng::seed_from_u64(9));
        assert_eq!(set.to_f32_vecs().unwrap(), values);
    }
}
