//! The parameter layout of the two networks: names, shapes and the seeded
//! initialisation, in the fixed order model files and checkpoints use.
//!
//! Names are PyTorch's under a network prefix (`gen.lstm.weight_ih_l0`,
//! `disc.fc3.bias`); shapes are PyTorch's (Linear weights `[out, in]`). The
//! training parameter sets (`gantrack_learn::nn::params::ParamSet`) and the
//! inference weights (`gantrack_infer::inference::GeneratorWeights`) are both
//! built in this order.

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

/// PyTorch-style initial values `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` of every
/// parameter of `network`, in [`param_specs`] order, drawn from `rng` in double
/// precision (the training stack's own RNG; candle's cannot be seeded).
pub fn init_values_f64(config: &ModelConfig, network: Network, rng: &mut StdRng) -> Vec<Vec<f64>> {
    param_specs(config, network)
        .iter()
        .map(|spec| {
            let bound = 1.0 / (spec.fan_in as f64).sqrt();
            let n: usize = spec.shape.iter().product();
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        })
        .collect()
}

/// [`init_values_f64`] rounded to `f32` (the same values a single-precision
/// training parameter set starts from).
pub fn init_values(config: &ModelConfig, network: Network, rng: &mut StdRng) -> Vec<Vec<f32>> {
    init_values_f64(config, network, rng).into_iter().map(|v| v.into_iter().map(|x| x as f32).collect()).collect()
}
