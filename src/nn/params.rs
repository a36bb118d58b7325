//! Ordered, named parameter sets of the two networks.
//!
//! candle's `VarMap` is a hash map with random iteration order; training needs a
//! fixed order (flattening, optimiser slots, checkpoints), so parameters live in
//! a `Vec` with stable names such as `gen.lstm.weight_ih_l0` (PyTorch's names
//! under a network prefix). Initial values come from the project's own seeded
//! RNG because candle's CPU RNG cannot be seeded.

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, rngs::StdRng};

use crate::config::ModelConfig;

/// Which network a parameter set belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Network {
    /// The generator `G`.
    Generator,
    /// The discriminator `D`.
    Discriminator,
}

impl Network {
    /// Name prefix of this network's parameters.
    pub fn prefix(self) -> &'static str {
        match self {
            Network::Generator => "gen",
            Network::Discriminator => "disc",
        }
    }
}

/// Name and shape of one parameter.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamSpec {
    /// Stable name, e.g. `gen.fc0.weight`.
    pub name: String,
    /// Shape (PyTorch layout: Linear weights are `[out, in]`).
    pub shape: Vec<usize>,
    /// Fan-in used for the default `U(-1/sqrt(fan), 1/sqrt(fan))` initialisation.
    pub fan_in: usize,
}

/// The ordered parameter specification of one network: four LSTM tensors, then
/// weight and bias of each fully connected layer.
pub fn param_specs(config: &ModelConfig, network: Network) -> Vec<ParamSpec> {
    let h = config.lstm_hidden;
    let (lstm_in, head_in, out) = match network {
        Network::Generator => (config.generator_input_dim(), h, config.action_dim),
        Network::Discriminator => (config.encoded_state_dim(), config.discriminator_head_input_dim(), 1),
    };
    let p = network.prefix();
    let mut specs = vec![
        ParamSpec { name: format!("{p}.lstm.weight_ih_l0"), shape: vec![4 * h, lstm_in], fan_in: h },
        ParamSpec { name: format!("{p}.lstm.weight_hh_l0"), shape: vec![4 * h, h], fan_in: h },
        ParamSpec { name: format!("{p}.lstm.bias_ih_l0"), shape: vec![4 * h], fan_in: h },
        ParamSpec { name: format!("{p}.lstm.bias_hh_l0"), shape: vec![4 * h], fan_in: h },
    ];
    let mut d_in = head_in;
    for k in 0..config.fc_layers {
        let d_out = if k + 1 == config.fc_layers { out } else { config.fc_width };
        specs.push(ParamSpec { name: format!("{p}.fc{k}.weight"), shape: vec![d_out, d_in], fan_in: d_in });
        specs.push(ParamSpec { name: format!("{p}.fc{k}.bias"), shape: vec![d_out], fan_in: d_in });
        d_in = d_out;
    }
    specs
}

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
        for spec in &specs {
            let bound = 1.0 / (spec.fan_in as f64).sqrt();
            let n: usize = spec.shape.iter().product();
            let values: Vec<f64> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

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
}
