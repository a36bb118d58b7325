//! P-MLP and P-LSTM (paper Section V-C, baselines 3 and 4): regression networks
//! made probabilistic by Gaussian noise added to their input, in training and
//! at test time alike.
//!
//! - P-MLP: the normalised window flattened to `H * S` values, plus noise ->
//!   [`PNetConfig::hidden_layers`] fully connected layers of
//!   [`PNetConfig::width`] with ReLU -> a linear output of the action. "Five
//!   fully connected layers with 128 hidden units" is read as five hidden layers
//!   of 128 before the output layer.
//! - P-LSTM: the same with its first hidden layer replaced by an LSTM of
//!   `width` units run over the window (normalised states plus noise, one step
//!   per state); its last output feeds the remaining `hidden_layers - 1` layers.
//!
//! Both predict the normalised action with the model's [`Normaliser`] (fitted on
//! the training set), exactly like the generator. The noise
//! ([`PNetConfig::input_noise_std`]) is added to every normalised input value and
//! is the only source of randomness: the sample spread is how much the network's
//! output moves under that input perturbation.
//!
//! Parameters are ordered and named like [`crate::nn::params`] (`pmlp.fc0.weight`,
//! `plstm.lstm.weight_ih_l0`, ...), PyTorch layouts, PyTorch-style seeded
//! initialisation. Training uses the autograd forward [`forward`] (built on
//! [`crate::nn::gan`]); sampling uses a graph-free `f32` path (the MLP through
//! [`gantrack_infer::inference::DenseStack`], the LSTM through
//! [`gantrack_infer::inference::GeneratorWeights`]), checked against each other in the tests.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::{BaselineError, BaselineKind};
use crate::nn::gan;
use crate::nn::params::ParamSet;
use gantrack_core::config::{ModelConfig, NoiseKind};
use gantrack_core::model::normaliser::Normaliser;
use gantrack_core::model::params::ParamSpec;
use gantrack_core::model::tensor_file::NamedTensor;
use gantrack_core::systems::highway::{ACTION_DIM, HISTORY_STEPS, STATE_DIM};
use gantrack_infer::inference::{DenseStack, GeneratorWeights};
use gantrack_infer::rollout::{ActionSampler, RolloutError, check_actions_out, check_histories};

/// Windows processed together at inference (bounds the buffers).
const CHUNK_ROWS: usize = 512;

/// Which network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    /// Fully connected on the flattened window (P-MLP).
    Mlp,
    /// LSTM first layer over the window (P-LSTM).
    Lstm,
}

/// Sizes and noise of a P-MLP or P-LSTM.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PNetConfig {
    /// Network kind.
    pub architecture: Architecture,
    /// State components per step.
    pub state_dim: usize,
    /// Action components.
    pub action_dim: usize,
    /// States per window.
    pub history_len: usize,
    /// Units of every hidden layer (and of the LSTM).
    pub width: usize,
    /// Hidden layers before the linear output (the LSTM counts as the first for P-LSTM).
    pub hidden_layers: usize,
    /// Standard deviation of the Gaussian noise added to each normalised input value.
    pub input_noise_std: f32,
    /// Whether each step's input also carries the state's change since the
    /// previous window position (as `ModelConfig::input_deltas`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub input_deltas: bool,
}

impl PNetConfig {
    /// The paper's sizes for the highway scene: 10-state windows, five hidden
    /// layers of 128, input noise 0.01 (normalised units; the paper gives no
    /// value). The noise moves an input velocity by about 0.05 m/s, the size of a
    /// typical one-step velocity change: much more would make every sampled
    /// step a random jump larger than the motion it predicts.
    pub fn highway(architecture: Architecture) -> Self {
        Self {
            architecture,
            state_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            history_len: HISTORY_STEPS,
            width: 128,
            hidden_layers: 5,
            input_noise_std: 0.01,
            input_deltas: false,
        }
    }

    /// Width of one encoded state (doubled with `input_deltas`).
    pub fn encoded_state_dim(&self) -> usize {
        if self.input_deltas { 2 * self.state_dim } else { self.state_dim }
    }

    /// The baseline kind of this architecture.
    pub fn kind(&self) -> BaselineKind {
        match self.architecture {
            Architecture::Mlp => BaselineKind::PMlp,
            Architecture::Lstm => BaselineKind::PLstm,
        }
    }

    /// Checks every size; the limits keep a hostile card from allocating without bound.
    pub fn validate(&self) -> Result<(), BaselineError> {
        let checks = [
            ("state_dim", self.state_dim, 4096),
            ("action_dim", self.action_dim, 4096),
            ("history_len", self.history_len, 1024),
            ("width", self.width, 4096),
            ("hidden_layers", self.hidden_layers, 32),
        ];
        for (name, value, max) in checks {
            if value == 0 || value > max {
                return Err(BaselineError::InvalidConfig(format!("{name} = {value} must be in 1..={max}")));
            }
        }
        if self.architecture == Architecture::Mlp && self.history_len * self.encoded_state_dim() > 65_536 {
            return Err(BaselineError::InvalidConfig("the flattened window exceeds 65536 inputs".into()));
        }
        if !(self.input_noise_std.is_finite() && self.input_noise_std >= 0.0) {
            return Err(BaselineError::InvalidConfig("input_noise_std must be finite and non-negative".into()));
        }
        Ok(())
    }

    fn prefix(&self) -> &'static str {
        match self.architecture {
            Architecture::Mlp => "pmlp",
            Architecture::Lstm => "plstm",
        }
    }

    /// Fully connected layers after the input layer (hidden ones plus the output).
    fn fc_layers(&self) -> usize {
        match self.architecture {
            Architecture::Mlp => self.hidden_layers + 1,
            Architecture::Lstm => self.hidden_layers,
        }
    }

    /// The ordered parameter specification.
    pub fn param_specs(&self) -> Vec<ParamSpec> {
        let (p, w) = (self.prefix(), self.width);
        let mut specs = Vec::new();
        let mut d_in = match self.architecture {
            Architecture::Mlp => self.history_len * self.encoded_state_dim(),
            Architecture::Lstm => {
                specs.push(ParamSpec {
                    name: format!("{p}.lstm.weight_ih_l0"),
                    shape: vec![4 * w, self.encoded_state_dim()],
                    fan_in: w,
                });
                specs.push(ParamSpec { name: format!("{p}.lstm.weight_hh_l0"), shape: vec![4 * w, w], fan_in: w });
                specs.push(ParamSpec { name: format!("{p}.lstm.bias_ih_l0"), shape: vec![4 * w], fan_in: w });
                specs.push(ParamSpec { name: format!("{p}.lstm.bias_hh_l0"), shape: vec![4 * w], fan_in: w });
                w
            }
        };
        let layers = self.fc_layers();
        for k in 0..layers {
            let d_out = if k + 1 == layers { self.action_dim } else { w };
            specs.push(ParamSpec { name: format!("{p}.fc{k}.weight"), shape: vec![d_out, d_in], fan_in: d_in });
            specs.push(ParamSpec { name: format!("{p}.fc{k}.bias"), shape: vec![d_out], fan_in: d_in });
            d_in = d_out;
        }
        specs
    }

    /// Seeded PyTorch-style initial values `U(-1/sqrt(fan_in), 1/sqrt(fan_in))`.
    pub fn init_params(&self, rng: &mut StdRng) -> Result<ParamSet, BaselineError> {
        let specs = self.param_specs();
        let mut vars = Vec::with_capacity(specs.len());
        for spec in &specs {
            let bound = 1.0 / (spec.fan_in as f64).sqrt();
            let n: usize = spec.shape.iter().product();
            let values: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect();
            vars.push(Var::from_tensor(&Tensor::from_vec(values, spec.shape.as_slice(), &Device::Cpu)?)?);
        }
        Ok(ParamSet { specs, vars })
    }

    /// The shim configuration under which [`GeneratorWeights`] runs the P-LSTM:
    /// a "generator" without noise inputs whose head is the P-LSTM's FC stack.
    fn lstm_shim(&self) -> ModelConfig {
        ModelConfig {
            state_dim: self.encoded_state_dim(),
            action_dim: self.action_dim,
            noise_dim: 0,
            history_len: self.history_len,
            lstm_hidden: self.width,
            fc_width: self.width,
            fc_layers: self.fc_layers(),
            noise: NoiseKind::Normal,
            input_deltas: false,
            log_encoding: false,
        }
    }
}

/// Autograd forward for training. Inputs: P-MLP `[B, H * S]`; P-LSTM time-major
/// `[H, B, S + 1]` with a trailing ones column (see [`crate::nn::gan`]).
/// Returns the normalised action `[B, A]`.
pub fn forward(config: &PNetConfig, params: &[Tensor], inputs: &Tensor) -> candle_core::Result<Tensor> {
    match config.architecture {
        Architecture::Mlp => gan::mlp(params, inputs),
        Architecture::Lstm => {
            let h = gan::lstm_last_output(&params[..4], inputs, config.width)?;
            gan::mlp(&params[4..], &h)
        }
    }
}

/// Writes the network input of `windows` (each `[H, S]` physical) with fresh
/// noise: P-MLP row-major `[rows, H * S]`; P-LSTM time-major `[H, rows, S]`,
/// followed by a ones column when `ones_column` (the autograd layout).
pub(crate) fn network_inputs(
    config: &PNetConfig,
    normaliser: &Normaliser,
    windows: &[&[f32]],
    rng: &mut StdRng,
    ones_column: bool,
    out: &mut Vec<f32>,
) {
    let (h, s, sigma) = (config.history_len, config.state_dim, config.input_noise_std);
    out.clear();
    let push_state = |window: &[f32], k: usize, out: &mut Vec<f32>, rng: &mut StdRng| {
        let start = out.len();
        let previous = k.checked_sub(1).map(|p| &window[p * s..(p + 1) * s]);
        normaliser.encode_state(&window[k * s..(k + 1) * s], previous, out);
        if sigma > 0.0 {
            for v in &mut out[start..] {
                let z: f32 = rng.sample(StandardNormal);
                *v += sigma * z;
            }
        }
    };
    match config.architecture {
        Architecture::Mlp => {
            for window in windows {
                for k in 0..h {
                    push_state(window, k, out, rng);
                }
            }
        }
        Architecture::Lstm => {
            for k in 0..h {
                for window in windows {
                    push_state(window, k, out, rng);
                    if ones_column {
                        out.push(1.0);
                    }
                }
            }
        }
    }
}

#[derive(Debug, Clone)]
enum InferenceNet {
    Mlp(DenseStack),
    Lstm(GeneratorWeights),
}

/// The card part of a P-MLP / P-LSTM: its sizes and normalisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PNetDescription {
    /// Sizes and noise.
    pub config: PNetConfig,
    /// State and action normalisation of the training set.
    pub normaliser: Normaliser,
}

/// A trained P-MLP or P-LSTM ready to sample.
#[derive(Debug, Clone)]
pub struct PNet {
    description: PNetDescription,
    /// Parameter values in [`PNetConfig::param_specs`] order.
    values: Vec<Vec<f32>>,
    net: InferenceNet,
}

impl PNet {
    /// Builds the model from parameter values in specification order.
    pub fn new(config: PNetConfig, normaliser: Normaliser, values: Vec<Vec<f32>>) -> Result<Self, BaselineError> {
        config.validate()?;
        normaliser.validate(config.state_dim, config.action_dim).map_err(BaselineError::InvalidConfig)?;
        if config.input_deltas != normaliser.has_deltas() {
            return Err(BaselineError::InvalidConfig(
                "the configuration and the normalisation disagree on state-change inputs".into(),
            ));
        }
        let specs = config.param_specs();
        if values.len() != specs.len() {
            return Err(BaselineError::InvalidData(format!(
                "{} parameter tensors, the configuration needs {}",
                values.len(),
                specs.len()
            )));
        }
        for (spec, v) in specs.iter().zip(&values) {
            let n: usize = spec.shape.iter().product();
            if v.len() != n {
                return Err(BaselineError::InvalidData(format!(
                    "parameter '{}' has {} values, shape {:?} needs {n}",
                    spec.name,
                    v.len(),
                    spec.shape
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(BaselineError::InvalidData(format!("parameter '{}' is not finite at {i}", spec.name)));
            }
        }
        let net = match config.architecture {
            Architecture::Mlp => {
                let mut layers = DenseStack::default();
                for (k, pair) in specs.chunks_exact(2).enumerate() {
                    let (outputs, inputs) = (pair[0].shape[0], pair[0].shape[1]);
                    layers
                        .push_pytorch(&values[2 * k], values[2 * k + 1].clone(), inputs, outputs)
                        .map_err(|e| BaselineError::InvalidData(e.to_string()))?;
                }
                InferenceNet::Mlp(layers)
            }
            Architecture::Lstm => {
                let weights = GeneratorWeights::from_pytorch(&config.lstm_shim(), &values)
                    .map_err(|e| BaselineError::InvalidData(e.to_string()))?;
                InferenceNet::Lstm(weights)
            }
        };
        Ok(Self { description: PNetDescription { config, normaliser }, values, net })
    }

    /// Rebuilds a model from its card description and weights tensors.
    pub fn from_parts(
        description: PNetDescription,
        tensors: &BTreeMap<String, NamedTensor>,
    ) -> Result<Self, BaselineError> {
        description.config.validate()?;
        let specs = description.config.param_specs();
        let mut values = Vec::with_capacity(specs.len());
        for spec in &specs {
            let t = tensors
                .get(&spec.name)
                .ok_or_else(|| BaselineError::InvalidData(format!("missing tensor '{}'", spec.name)))?;
            if t.shape != spec.shape {
                return Err(BaselineError::InvalidData(format!(
                    "tensor '{}' has shape {:?}, the configuration needs {:?}",
                    spec.name, t.shape, spec.shape
                )));
            }
            values.push(t.values.clone());
        }
        if tensors.len() != specs.len() {
            let extra: Vec<&String> = tensors.keys().filter(|n| !specs.iter().any(|s| &s.name == *n)).collect();
            return Err(BaselineError::InvalidData(format!("unexpected tensors {extra:?}")));
        }
        Self::new(description.config, description.normaliser, values)
    }

    /// P-MLP or P-LSTM.
    pub fn kind(&self) -> BaselineKind {
        self.description.config.kind()
    }

    /// Sizes, noise and normalisation.
    pub fn description(&self) -> &PNetDescription {
        &self.description
    }

    /// Sizes and noise.
    pub fn config(&self) -> &PNetConfig {
        &self.description.config
    }

    /// Parameter values in specification order.
    pub fn values(&self) -> &[Vec<f32>] {
        &self.values
    }

    /// Named weights tensors.
    pub fn tensors(&self) -> BTreeMap<String, NamedTensor> {
        self.description
            .config
            .param_specs()
            .into_iter()
            .zip(&self.values)
            .map(|(spec, v)| (spec.name, NamedTensor { shape: spec.shape, values: v.clone() }))
            .collect()
    }

    /// Normalised actions `[rows, A]` for prepared inference inputs.
    fn forward_rows(&self, inputs: &[f32], rows: usize, out: &mut [f32]) -> Result<(), RolloutError> {
        let config = &self.description.config;
        match &self.net {
            InferenceNet::Mlp(layers) => layers.forward(inputs, rows, out, &mut Vec::new(), &mut Vec::new())?,
            InferenceNet::Lstm(weights) => weights.forward(inputs, config.history_len, rows, out)?,
        }
        Ok(())
    }
}

impl ActionSampler for PNet {
    fn history_len(&self) -> usize {
        self.description.config.history_len
    }

    fn state_dim(&self) -> usize {
        self.description.config.state_dim
    }

    fn action_dim(&self) -> usize {
        self.description.config.action_dim
    }

    fn sample_actions(
        &self,
        histories: &[f32],
        rows: usize,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError> {
        let config = &self.description.config;
        let (h, s, a) = (config.history_len, config.state_dim, config.action_dim);
        check_histories(histories, rows, h, s)?;
        check_actions_out(out, rows, a)?;
        let mut inputs = Vec::new();
        let mut first = 0;
        while first < rows {
            let n = CHUNK_ROWS.min(rows - first);
            let windows: Vec<&[f32]> = (first..first + n).map(|r| &histories[r * h * s..(r + 1) * h * s]).collect();
            network_inputs(config, &self.description.normaliser, &windows, rng, false, &mut inputs);
            let dest = &mut out[first * a..(first + n) * a];
            self.forward_rows(&inputs, n, dest)?;
            for (action, window) in dest.chunks_exact_mut(a).zip(&windows) {
                self.description.normaliser.denormalise_action(action, &window[(h - 1) * s..]);
            }
            first += n;
        }
        Ok(())
    }
}

/// Builds a [`PNet`] from a parameter set (e.g. the trainer's).
pub fn pnet_from_params(
    config: &PNetConfig,
    normaliser: &Normaliser,
    params: &ParamSet,
) -> Result<PNet, BaselineError> {
    let values = params
        .vars
        .iter()
        .map(|v| v.as_tensor().flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>())
        .collect::<candle_core::Result<Vec<_>>>()?;
    PNet::new(config.clone(), normaliser.clone(), values)
}

/// A network with random weights (seeded), for tests and smoke runs.
pub fn random_pnet(config: &PNetConfig, normaliser: Normaliser, seed: u64) -> Result<PNet, BaselineError> {
    let params = config.init_params(&mut StdRng::seed_from_u64(seed))?;
    pnet_from_params(config, &normaliser, &params)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::{self, Baseline, TrainingRecord, test_support};

    fn tiny(architecture: Architecture) -> PNetConfig {
        PNetConfig {
            architecture,
            state_dim: 3,
            action_dim: 2,
            history_len: 4,
            width: 8,
            hidden_layers: 3,
            input_noise_std: 0.0,
            input_deltas: false,
        }
    }

    fn normaliser() -> Normaliser {
        Normaliser {
            state_mean: vec![1.0, -2.0, 0.5],
            state_std: vec![2.0, 0.5, 1.0],
            action_mean: vec![0.3, -0.1],
            action_std: vec![1.5, 0.7],
            action_reference: Vec::new(),
            delta_std: Vec::new(),
            log_scale: false,
        }
    }

    fn windows(rows: usize, h: usize, s: usize) -> Vec<f32> {
        (0..rows * h * s).map(|i| ((i as f32) * 0.61).sin() * 2.0).collect()
    }

    #[test]
    fn paper_sizes_have_the_expected_parameter_counts() {
        let mlp = PNetConfig::highway(Architecture::Mlp);
        let count = |c: &PNetConfig| c.param_specs().iter().map(|s| s.shape.iter().product::<usize>()).sum::<usize>();
        // 220*128+128 + 4*(128*128+128) + 128*7+7
        assert_eq!(count(&mlp), 220 * 128 + 128 + 4 * (128 * 128 + 128) + 128 * 7 + 7);
        let lstm = PNetConfig::highway(Architecture::Lstm);
        // LSTM 4*128*(22+128) + 2*512 as the first of five hidden layers, then 4 FC + output.
        assert_eq!(count(&lstm), 4 * 128 * (22 + 128) + 2 * 512 + 4 * (128 * 128 + 128) + 128 * 7 + 7);
        assert_eq!(lstm.param_specs()[0].name, "plstm.lstm.weight_ih_l0");
        assert_eq!(mlp.param_specs().last().unwrap().name, "pmlp.fc5.bias");
    }

    /// The graph-free path computes the autograd forward's function.
    #[test]
    fn inference_matches_the_autograd_forward() {
        for (arch, deltas) in [
            (Architecture::Mlp, false),
            (Architecture::Lstm, false),
            (Architecture::Mlp, true),
            (Architecture::Lstm, true),
        ] {
            let config = PNetConfig { input_deltas: deltas, ..tiny(arch) };
            let norm =
                if deltas { Normaliser { delta_std: vec![0.3, 0.9, 2.0], ..normaliser() } } else { normaliser() };
            let params = config.init_params(&mut StdRng::seed_from_u64(3)).unwrap();
            let net = pnet_from_params(&config, &norm, &params).unwrap();
            // The normalisation must agree with the configuration.
            assert!(pnet_from_params(&PNetConfig { input_deltas: !deltas, ..config.clone() }, &norm, &params).is_err());
            let rows = 5;
            let hist = windows(rows, 4, 3);
            let refs: Vec<&[f32]> = hist.chunks_exact(12).collect();
            let mut inputs = Vec::new();
            network_inputs(&config, &norm, &refs, &mut StdRng::seed_from_u64(0), true, &mut inputs);
            let e = config.encoded_state_dim();
            let tensor = match arch {
                Architecture::Mlp => Tensor::from_vec(inputs, (rows, 4 * e), &Device::Cpu).unwrap(),
                Architecture::Lstm => Tensor::from_vec(inputs, (4, rows, e + 1), &Device::Cpu).unwrap(),
            };
            let mut reference =
                forward(&config, &params.detached(), &tensor).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (a, w) in reference.chunks_exact_mut(2).zip(&refs) {
                norm.denormalise_action(a, &w[9..]);
            }
            let mut out = vec![0.0f32; rows * 2];
            net.sample_actions(&hist, rows, &mut StdRng::seed_from_u64(0), &mut out).unwrap();
            for (a, b) in out.iter().zip(&reference) {
                assert!((a - b).abs() < 1e-5, "{arch:?}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn input_noise_makes_samples_differ_and_zero_noise_is_deterministic() {
        let config = PNetConfig { input_noise_std: 0.3, ..tiny(Architecture::Lstm) };
        let net = random_pnet(&config, normaliser(), 1).unwrap();
        let hist = windows(1, 4, 3);
        let mut rng = StdRng::seed_from_u64(2);
        let (mut a, mut b) = ([0.0f32; 2], [0.0f32; 2]);
        net.sample_actions(&hist, 1, &mut rng, &mut a).unwrap();
        net.sample_actions(&hist, 1, &mut rng, &mut b).unwrap();
        assert_ne!(a, b);
        let quiet = random_pnet(&tiny(Architecture::Lstm), normaliser(), 1).unwrap();
        quiet.sample_actions(&hist, 1, &mut rng, &mut a).unwrap();
        quiet.sample_actions(&hist, 1, &mut rng, &mut b).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn save_load_round_trip_and_bad_weights() {
        for arch in [Architecture::Mlp, Architecture::Lstm] {
            let config = PNetConfig { input_noise_std: 0.1, ..tiny(arch) };
            let net = random_pnet(&config, normaliser(), 4).unwrap();
            let dir = test_support::temp_dir(&format!("pnet-{arch:?}"));
            let card = baselines::save(&dir, &Baseline::Net(net.clone()), TrainingRecord::default()).unwrap();
            assert_eq!(card.kind, config.kind());
            let loaded = baselines::load(&dir).unwrap();
            let hist = windows(3, 4, 3);
            let sample = |m: &dyn ActionSampler| {
                let mut out = vec![0.0f32; 6];
                m.sample_actions(&hist, 3, &mut StdRng::seed_from_u64(8), &mut out).unwrap();
                out
            };
            assert_eq!(sample(&net), sample(&loaded.model));

            let mut tensors = net.tensors();
            let first = tensors.keys().next().unwrap().clone();
            tensors.get_mut(&first).unwrap().shape.push(1);
            assert!(PNet::from_parts(net.description().clone(), &tensors).is_err());
            let mut extra = net.tensors();
            extra.insert("pmlp.fc9.weight".into(), NamedTensor { shape: vec![1], values: vec![0.0] });
            assert!(PNet::from_parts(net.description().clone(), &extra).is_err());
            let mut values = net.values().to_vec();
            values[0][0] = f32::NAN;
            assert!(PNet::new(config.clone(), normaliser(), values).is_err());
        }
        let net = random_pnet(&tiny(Architecture::Mlp), normaliser(), 4).unwrap();
        let mut rng = StdRng::seed_from_u64(0);
        assert!(net.sample_actions(&[0.0; 5], 1, &mut rng, &mut [0.0; 2]).is_err());
        assert!(net.sample_actions(&windows(1, 4, 3), 1, &mut rng, &mut [0.0; 3]).is_err());
        assert!(PNetConfig { width: 0, ..tiny(Architecture::Mlp) }.validate().is_err());
        assert!(PNetConfig { input_noise_std: f32::NAN, ..tiny(Architecture::Mlp) }.validate().is_err());
    }
}
