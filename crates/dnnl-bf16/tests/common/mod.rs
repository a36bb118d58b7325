//! Shared by the tests and the bench: the generator's weights in `GeneratorWeights`' layout
//! from gantrack's parameter tensors, the shipped models, and generator inputs.
#![allow(dead_code)]

use std::path::PathBuf;

use candle_core::{DType, Tensor};
use dnnl_bf16::generator::{DenseRef, GeneratorRef};
use gantrack::config::ModelConfig;
use gantrack::nn::params::{Network, ParamSet};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// Owned weights in `GeneratorWeights`' layout (`[in, out]` row-major, summed LSTM bias).
pub struct Owned {
    pub config: ModelConfig,
    pub params: Vec<Tensor>,
    w_input: Vec<f32>,
    bias: Vec<f32>,
    w_recurrent: Vec<f32>,
    head: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
}

fn transposed(t: &Tensor) -> (Vec<f32>, usize, usize) {
    let (rows, cols) = t.dims2().expect("2-D weight");
    let v = t.to_dtype(DType::F32).and_then(|t| t.t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()).expect("weight");
    (v, cols, rows)
}

fn vector(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32).and_then(|t| t.to_vec1::<f32>()).expect("bias")
}

impl Owned {
    /// From the generator's parameters in `param_specs` order.
    pub fn new(config: &ModelConfig, params: Vec<Tensor>) -> Self {
        let (w_input, _, _) = transposed(&params[0]);
        let (w_recurrent, _, _) = transposed(&params[1]);
        let bias = vector(&params[2]).iter().zip(vector(&params[3])).map(|(a, b)| a + b).collect();
        let head = (0..config.fc_layers)
            .map(|k| {
                let (w, i, o) = transposed(&params[4 + 2 * k]);
                (w, vector(&params[5 + 2 * k]), i, o)
            })
            .collect();
        Self { config: config.clone(), params, w_input, bias, w_recurrent, head }
    }

    /// A freshly initialised generator of `config`'s sizes.
    pub fn random(config: &ModelConfig, seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let params = ParamSet::init(config, Network::Generator, DType::F32, &mut rng).expect("init");
        Self::new(config, params.detached())
    }

    /// A shipped model under the repository's `models/`.
    pub fn shipped(name: &str) -> Self {
        let model = load_shipped(name);
        Self::new(&model.card.config, model.generator.detached())
    }

    pub fn as_ref(&self) -> GeneratorRef<'_> {
        GeneratorRef {
            input_dim: self.config.generator_input_dim(),
            hidden: self.config.lstm_hidden,
            w_input: &self.w_input,
            bias: &self.bias,
            w_recurrent: &self.w_recurrent,
            head: self
                .head
                .iter()
                .map(|(w, b, i, o)| DenseRef { weight: w, bias: b, inputs: *i, outputs: *o })
                .collect(),
            state_columns: self.config.encoded_state_dim(),
            delta_state_dim: self.config.input_deltas.then_some(self.config.state_dim),
        }
    }

    pub fn gantrack(&self) -> gantrack::nn::inference::GeneratorWeights {
        gantrack::nn::inference::GeneratorWeights::from_tensors(&self.config, &self.params).expect("weights")
    }
}

/// A shipped model under the repository's `models/`, as gantrack loads it.
pub fn load_shipped(name: &str) -> gantrack::model::LoadedModel {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models").join(name);
    gantrack::model::load_model(&dir, None).unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
}

/// The in-place cell kernel gantrack's inference path uses.
pub fn cell(gates: &[f32], c: &mut [f32], h: &mut [f32], hidden: usize) {
    gantrack::nn::kernels::cell_forward_in_place::<f32>(gates, c, h, hidden);
}

/// Time-major inputs `[steps, rows, input_dim]` resembling encoded windows: normalised states
/// that move smoothly along the window (a random start of unit spread plus small steps), their
/// changes scaled to unit spread (zero at the first position) if the model takes them, and
/// fresh standard-normal noise.
pub fn inputs(config: &ModelConfig, rows: usize, rng: &mut StdRng) -> Vec<f32> {
    let (s, z, h) = (config.state_dim, config.noise_dim, config.history_len);
    let width = config.generator_input_dim();
    let mut states = vec![0.0f32; rows * s];
    let mut steps = vec![0.0f32; rows * s];
    for (x, d) in states.iter_mut().zip(steps.iter_mut()) {
        *x = rng.sample(StandardNormal);
        *d = 0.1 * rng.sample::<f32, _>(StandardNormal);
    }
    let mut out = vec![0.0f32; h * rows * width];
    for t in 0..h {
        for r in 0..rows {
            let row = &mut out[(t * rows + r) * width..(t * rows + r + 1) * width];
            for j in 0..s {
                let i = r * s + j;
                let previous = states[i];
                if t > 0 {
                    let jitter: f32 = 0.02 * rng.sample::<f32, _>(StandardNormal);
                    states[i] += steps[i] + jitter;
                }
                row[j] = states[i];
                if config.input_deltas {
                    // Zero at the first position, as the encoding has it.
                    row[s + j] = (states[i] - previous) / 0.1;
                }
            }
            for v in &mut row[config.encoded_state_dim()..] {
                *v = rng.sample(StandardNormal);
            }
            debug_assert_eq!(row.len(), config.encoded_state_dim() + z);
        }
    }
    out
}

/// The same windows with fresh noise: the encoded-state columns of `base` kept, the noise redrawn.
pub fn redraw_noise(config: &ModelConfig, base: &[f32], rng: &mut StdRng) -> Vec<f32> {
    let width = config.generator_input_dim();
    let f = config.encoded_state_dim();
    let mut out = base.to_vec();
    for row in out.chunks_exact_mut(width) {
        for v in &mut row[f..] {
            *v = rng.sample(StandardNormal);
        }
    }
    out
}

/// Encoded generator inputs of real highway windows: the validation split of the US-101 data
/// (never the test split), every `stride`-th window, `rows` of them, time-major `[steps, rows,
/// input_dim]` with zero noise columns (callers draw the noise). The CSV is
/// `GANTRACK_NGSIM_CSV` or gantrack's default; under `GANTRACK_REQUIRE_TOOLS=1` missing data
/// fails, otherwise `None` (the caller says what it did not check).
pub fn real_highway_inputs(model: &gantrack::model::LoadedModel, rows: usize) -> Option<Vec<f32>> {
    use gantrack::systems::highway::dataset::{DEFAULT_REAL_CSV, RealDataConfig, build_real_data};
    let csv = std::env::var("GANTRACK_NGSIM_CSV").unwrap_or_else(|_| DEFAULT_REAL_CSV.to_string());
    let data = match build_real_data(&RealDataConfig::with_csv(&csv)) {
        Ok(d) => d,
        Err(e) if std::env::var("GANTRACK_REQUIRE_TOOLS").is_ok_and(|v| v == "1") => {
            panic!("real highway data required (GANTRACK_REQUIRE_TOOLS=1): {csv}: {e}")
        }
        Err(e) => {
            eprintln!("NOT CHECKED (no real highway data at {csv}): {e}");
            return None;
        }
    };
    let config = &model.card.config;
    let (h, s, width) = (config.history_len, config.state_dim, config.generator_input_dim());
    let windows = &data.validation;
    let stride = (windows.len() / rows).max(1);
    let normaliser = model.predictor.normaliser();
    let mut out = vec![0.0f32; h * rows * width];
    let mut encoded = Vec::new();
    for r in 0..rows.min(windows.len()) {
        let history = windows.history((r * stride) % windows.len());
        for t in 0..h {
            let at = |j: usize| &history[j * s..(j + 1) * s];
            encoded.clear();
            normaliser.encode_state(at(t), t.checked_sub(1).map(at), &mut encoded);
            out[(t * rows + r) * width..(t * rows + r) * width + encoded.len()].copy_from_slice(&encoded);
        }
    }
    Some(out)
}
