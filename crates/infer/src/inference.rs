//! Graph-free generator inference on plain `f32` buffers.
//!
//! Rollouts and particle-filter updates call the generator thousands of times
//! without needing gradients. Going through candle tensors there costs an
//! allocation and a dispatch per op; this path keeps reusable buffers, calls
//! `gemm` directly (the same kernel candle uses) and runs the fused cell kernel
//! in place. It computes exactly the function of [`super::gan::generator`]
//! (checked in the tests), split into pieces so callers can cache the input
//! projection of a window position across rollout steps.
//!
//! **Backends.** The two large products (the input projection and the
//! recurrent product, about 99 % of an update's FLOPs) and the state-change
//! projection run on `f32` `gemm` by default, or in bf16 with f32 accumulation
//! ([`InferenceBackend`]): weights converted once into [`dnnl_bf16::Matmul`]s,
//! oneDNN's AMX / AVX-512-BF16 kernels where the CPU has them, or the exact
//! emulation of their arithmetic anywhere (for measuring accuracy). The switch
//! is at the matmul level only: the recurrence, the cell and the head stay the
//! code below. The bf16 plan ([`Bf16Plan::default`]) keeps the head in `f32`
//! and carries the encoded state's columns, the hidden state and their weights
//! at 16 bits: rounding them to bf16 moves the highway model's actions by up to
//! 0.17 of the spread its noise gives them (measured in
//! `crates/infer/tests/bf16_accuracy.rs` with [`crate::accuracy`]).

use std::sync::Arc;

use dnnl_bf16::Matmul;
pub use dnnl_bf16::{Carry, Kernel};
use gantrack_core::config::ModelConfig;
use gantrack_core::model::params::{Network, init_values, param_specs};
use rand::rngs::StdRng;

use crate::kernels::cell_forward_in_place;

/// Errors of the inference path (all are caller bugs or corrupt weights).
#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    /// A buffer does not have the length its dimensions need.
    #[error("buffer {what} has {got} values, expected {expected}")]
    BadLength {
        /// Which buffer.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length the dimensions imply.
        expected: usize,
    },
    /// The weights could not be read (e.g. out of a training framework's tensors).
    #[error("reading weights: {0}")]
    Weights(String),
    /// A bf16 kernel failed, or the requested backend cannot run here.
    #[error("inference kernel: {0}")]
    Kernel(#[from] dnnl_bf16::Error),
}

/// Which arithmetic the generator's large products use (chosen by the caller:
/// `gantrack-serve --inference`; the studies and the calibration report use `f32`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InferenceBackend {
    /// bf16 where [`dnnl_bf16::bf16_status`] says the native path runs here, else `f32`.
    Auto,
    /// `f32` on `gemm` (bit-for-bit the same everywhere: studies and reports use it).
    F32,
    /// Native bf16 (oneDNN on AMX or AVX-512-BF16); an error where it cannot run.
    Bf16,
    /// The bf16 path's arithmetic emulated in `f32` (exact up to the order of f32
    /// additions; not faster): the bf16 path's accuracy on any CPU.
    EmulatedBf16,
}

impl InferenceBackend {
    /// Every backend, in the order the flags list them.
    pub const ALL: [InferenceBackend; 4] =
        [InferenceBackend::Auto, InferenceBackend::F32, InferenceBackend::Bf16, InferenceBackend::EmulatedBf16];

    /// The flag value (`auto`, `f32`, `bf16`, `emulated-bf16`).
    pub fn name(self) -> &'static str {
        match self {
            InferenceBackend::Auto => "auto",
            InferenceBackend::F32 => "f32",
            InferenceBackend::Bf16 => "bf16",
            InferenceBackend::EmulatedBf16 => "emulated-bf16",
        }
    }

    /// The kernel this backend runs on this machine. `Auto` falls back to
    /// `f32` and says why in [`KernelChoice::fallback`]; `Bf16` without the
    /// instructions or the library is an error.
    pub fn select(self) -> Result<KernelChoice, InferenceError> {
        let (kernel, fallback) = match self {
            InferenceBackend::F32 => (Kernel::GemmF32, None),
            InferenceBackend::EmulatedBf16 => (Kernel::EmulatedBf16, None),
            InferenceBackend::Bf16 => {
                dnnl_bf16::bf16_status().map_err(dnnl_bf16::Error::from)?;
                (Kernel::OnednnBf16, None)
            }
            InferenceBackend::Auto => match dnnl_bf16::bf16_status() {
                Ok(()) => (Kernel::OnednnBf16, None),
                Err(why) => (Kernel::GemmF32, Some(why.to_string())),
            },
        };
        Ok(KernelChoice { requested: self, kernel, fallback })
    }
}

impl std::fmt::Display for InferenceBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for InferenceBackend {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|b| b.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Self::ALL.iter().map(|b| b.name()).collect();
            format!("unknown inference backend '{s}' (one of {})", names.join(", "))
        })
    }
}

/// What [`InferenceBackend::select`] chose.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelChoice {
    /// What was asked for.
    pub requested: InferenceBackend,
    /// The kernel of the large products.
    pub kernel: Kernel,
    /// Why `Auto` runs `f32` (the native bf16 path is unavailable here), if it does.
    pub fallback: Option<String>,
}

/// How a bf16 kernel carries the columns its rounding is sensitive to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bf16Plan {
    /// The encoded state's columns of the input projection and of the state-change projection.
    pub state: Carry,
    /// The hidden state's columns of the recurrent product.
    pub hidden: Carry,
}

impl Default for Bf16Plan {
    /// The state columns, the hidden state and the weights of both at 16 bits (head in `f32`):
    /// within the bf16 tolerance of `crate::accuracy` on the shipped models over three sets of
    /// windows, for about 2.1 times the bf16 FLOPs of rounding everything (highway: `K` 288
    /// instead of 192 for the projection, 384 instead of 128 for the recurrence). Rounding
    /// everything moves highway actions by up to 0.17 of the noise-induced spread; carrying
    /// the hidden state's weights in bf16 let one Lotka-Volterra error reach 15.7 % of the
    /// actions' rms (the tolerance is 15 %).
    fn default() -> Self {
        Self { state: Carry::InputsAndWeights16, hidden: Carry::InputsAndWeights16 }
    }
}

/// The large products converted for a bf16 (or oneDNN) kernel.
#[derive(Debug)]
struct Packed {
    /// `[input_dim, 4H]`, no bias (the caller prefills it).
    w_input: Matmul,
    /// `[H, 4H]`.
    w_recurrent: Matmul,
    /// Rows `[S, 2S)` of `w_input` with `ModelConfig::input_deltas`.
    deltas: Option<Matmul>,
}

fn check(what: &'static str, got: usize, expected: usize) -> Result<(), InferenceError> {
    if got == expected { Ok(()) } else { Err(InferenceError::BadLength { what, got, expected }) }
}

/// `c = a·b` (or `c += a·b` with `accumulate`) for row-major `a [m, k]`, `b [k, n]`, `c [m, n]`
/// in `f32` on one thread ([`dnnl_bf16::gemm_f32`]).
pub fn matmul(
    dims: (usize, usize, usize),
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
) -> Result<(), InferenceError> {
    dnnl_bf16::gemm_f32(dims, a, b, c, accumulate).map_err(|e| match e {
        dnnl_bf16::Error::BadLength { what, got, expected } => InferenceError::BadLength { what, got, expected },
        other => InferenceError::Kernel(other),
    })
}

/// One dense layer in inference layout.
#[derive(Debug, Clone)]
struct Dense {
    /// `[in, out]` (transposed PyTorch weight).
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
    outputs: usize,
}

/// Fully connected layers with ReLU between them (none after the last), in
/// inference layout: the generator's head and the P-MLP baseline.
#[derive(Debug, Clone, Default)]
pub struct DenseStack {
    layers: Vec<Dense>,
}

impl DenseStack {
    /// Appends a layer given in PyTorch layout: `weight [outputs, inputs]`
    /// row-major and `bias [outputs]`.
    pub fn push_pytorch(
        &mut self,
        weight: &[f32],
        bias: Vec<f32>,
        inputs: usize,
        outputs: usize,
    ) -> Result<(), InferenceError> {
        check("dense weight", weight.len(), inputs * outputs)?;
        check("dense bias", bias.len(), outputs)?;
        let mut transposed = vec![0.0f32; inputs * outputs];
        for o in 0..outputs {
            for i in 0..inputs {
                transposed[i * outputs + o] = weight[o * inputs + i];
            }
        }
        self.layers.push(Dense { weight: transposed, bias, inputs, outputs });
        Ok(())
    }

    /// Applies the layers to `x [rows, in]`, writing `out [rows, out]`;
    /// `layer_in` and `layer_out` are reusable scratch buffers.
    pub fn forward(
        &self,
        x: &[f32],
        rows: usize,
        out: &mut [f32],
        layer_in: &mut Vec<f32>,
        layer_out: &mut Vec<f32>,
    ) -> Result<(), InferenceError> {
        layer_in.clear();
        layer_in.extend_from_slice(x);
        let last = self.layers.len().saturating_sub(1);
        for (k, layer) in self.layers.iter().enumerate() {
            check("dense input", layer_in.len(), rows * layer.inputs)?;
            layer_out.resize(rows * layer.outputs, 0.0);
            for row in layer_out.chunks_exact_mut(layer.outputs) {
                row.copy_from_slice(&layer.bias);
            }
            matmul((rows, layer.inputs, layer.outputs), layer_in, &layer.weight, layer_out, true)?;
            if k < last {
                for v in layer_out.iter_mut() {
                    *v = v.max(0.0);
                }
            }
            std::mem::swap(layer_in, layer_out);
        }
        check("dense output", out.len(), layer_in.len())?;
        out.copy_from_slice(layer_in);
        Ok(())
    }
}

/// The generator's weights laid out for [`matmul`] (and, with a bf16 backend,
/// converted for it: see the module docs).
#[derive(Debug, Clone)]
pub struct GeneratorWeights {
    input_dim: usize,
    hidden: usize,
    action_dim: usize,
    /// Encoded-state columns at the start of each input row (the rest is noise).
    state_columns: usize,
    /// `S` with `ModelConfig::input_deltas` (the change columns are `[S, 2S)`).
    delta_state_dim: Option<usize>,
    /// The large products for a kernel other than `f32` `gemm` (shared by clones).
    packed: Option<Arc<Packed>>,
    /// `[input_dim, 4H]`.
    w_input: Vec<f32>,
    /// `b_ih + b_hh`, `[4H]`.
    bias: Vec<f32>,
    /// `[H, 4H]`.
    w_recurrent: Vec<f32>,
    head: DenseStack,
}

/// `[rows, cols]` row-major values as `[cols, rows]`, with the checked length.
fn transposed(what: &'static str, values: &[f32], shape: &[usize]) -> Result<(Vec<f32>, usize, usize), InferenceError> {
    let [rows, cols] = *shape else {
        return Err(InferenceError::BadLength { what, got: shape.len(), expected: 2 });
    };
    check(what, values.len(), rows * cols)?;
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = values[r * cols + c];
        }
    }
    Ok((out, cols, rows))
}

impl GeneratorWeights {
    /// The generator of `config` from its parameters' values in PyTorch layout,
    /// in [`param_specs`] order (as a model directory stores them).
    pub fn from_pytorch(config: &ModelConfig, params: &[Vec<f32>]) -> Result<Self, InferenceError> {
        let specs = param_specs(config, Network::Generator);
        check("generator parameter count", params.len(), specs.len())?;
        let h = config.lstm_hidden;
        let (w_input, input_dim, four_h) = transposed("weight_ih", &params[0], &specs[0].shape)?;
        check("weight_ih columns", input_dim, config.generator_input_dim())?;
        check("weight_ih rows", four_h, 4 * h)?;
        let (w_recurrent, rec_in, _) = transposed("weight_hh", &params[1], &specs[1].shape)?;
        check("weight_hh columns", rec_in, h)?;
        let (b_ih, b_hh) = (&params[2], &params[3]);
        check("bias_ih", b_ih.len(), 4 * h)?;
        check("bias_hh", b_hh.len(), 4 * h)?;
        let bias = b_ih.iter().zip(b_hh).map(|(a, b)| a + b).collect();
        let mut head = DenseStack::default();
        for k in 0..config.fc_layers {
            let (weight, inputs, outputs) = transposed("fc weight", &params[4 + 2 * k], &specs[4 + 2 * k].shape)?;
            let bias = params[5 + 2 * k].clone();
            check("fc bias", bias.len(), outputs)?;
            head.layers.push(Dense { weight, bias, inputs, outputs });
        }
        Ok(Self {
            input_dim,
            hidden: h,
            action_dim: config.action_dim,
            state_columns: config.encoded_state_dim(),
            delta_state_dim: config.input_deltas.then_some(config.state_dim),
            packed: None,
            w_input,
            bias,
            w_recurrent,
            head,
        })
    }

    /// The same weights with the large products on `kernel` and the default [`Bf16Plan`]
    /// (`Kernel::GemmF32`: back to plain `f32`).
    pub fn with_kernel(self, kernel: Kernel) -> Result<Self, InferenceError> {
        self.with_plan(kernel, Bf16Plan::default())
    }

    /// As [`GeneratorWeights::with_kernel`] with another way of carrying the sensitive columns
    /// (f32 kernels ignore `plan`): for measuring what the default plan buys.
    pub fn with_plan(mut self, kernel: Kernel, plan: Bf16Plan) -> Result<Self, InferenceError> {
        if kernel == Kernel::GemmF32 {
            self.packed = None;
            return Ok(self);
        }
        let (i, h) = (self.input_dim, self.hidden);
        let g = 4 * h;
        let w_input =
            Matmul::with_split(kernel, (i, g), &self.w_input, None, false, plan.state.split(self.state_columns))?;
        let w_recurrent = Matmul::with_split(kernel, (h, g), &self.w_recurrent, None, false, plan.hidden.split(h))?;
        let deltas = match self.delta_state_dim {
            Some(s) => {
                let rows = &self.w_input[s * g..2 * s * g];
                Some(Matmul::with_split(kernel, (s, g), rows, None, false, plan.state.split(s))?)
            }
            None => None,
        };
        self.packed = Some(Arc::new(Packed { w_input, w_recurrent, deltas }));
        Ok(self)
    }

    /// The kernel of the large products.
    pub fn kernel(&self) -> Kernel {
        self.packed.as_ref().map_or(Kernel::GemmF32, |p| p.w_input.kernel())
    }

    /// `gates += h·W_hh` for `rows` rows.
    fn recurrent_product(&self, h: &[f32], rows: usize, gates: &mut [f32]) -> Result<(), InferenceError> {
        match &self.packed {
            Some(p) => Ok(p.w_recurrent.apply(h, rows, gates, true)?),
            None => matmul((rows, self.hidden, 4 * self.hidden), h, &self.w_recurrent, gates, true),
        }
    }

    /// A generator of `config` with seeded PyTorch-style initial weights, the
    /// same values as a freshly initialised training parameter set drawn from
    /// the same RNG (for tests and benches without a trained model).
    pub fn init(config: &ModelConfig, rng: &mut StdRng) -> Result<Self, InferenceError> {
        Self::from_pytorch(config, &init_values(config, Network::Generator, rng))
    }

    /// Floating-point operations (a multiply-add counts 2) of the generator's matrix products
    /// for one row of `steps` window positions: the input projection at every position, the
    /// recurrent product at all but the first, the head once. One highway filter update (100
    /// particles, the 10-step window re-run) is 100 x 2.97 MFLOP.
    pub fn flops_per_row(&self, steps: usize) -> u64 {
        let g = 4 * self.hidden as u64;
        let projection = 2 * self.input_dim as u64 * g * steps as u64;
        let recurrent = 2 * self.hidden as u64 * g * steps.saturating_sub(1) as u64;
        let head: u64 = self.head.layers.iter().map(|l| 2 * (l.inputs * l.outputs) as u64).sum();
        projection + recurrent + head
    }

    /// Width of one LSTM input row (normalised state plus noise).
    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    /// LSTM units.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Action width.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Input projection `x·W_ih^T + b` of `rows` input rows `[rows, input_dim]`
    /// into `out` `[rows, 4H]`.
    pub fn project_inputs(&self, x: &[f32], rows: usize, out: &mut [f32]) -> Result<(), InferenceError> {
        let g = 4 * self.hidden;
        check("projection output", out.len(), rows * g)?;
        check("projection input", x.len(), rows * self.input_dim)?;
        for row in out.chunks_exact_mut(g) {
            row.copy_from_slice(&self.bias);
        }
        match &self.packed {
            Some(p) => Ok(p.w_input.apply(x, rows, out, true)?),
            None => matmul((rows, self.input_dim, g), x, &self.w_input, out, true),
        }
    }

    /// The part of the input projection that comes from the state-change
    /// columns `[state_dim, 2 state_dim)` of `rows` input rows `x [rows,
    /// input_dim]`, without bias, into `out [rows, 4H]` (models with
    /// `ModelConfig::input_deltas`).
    pub fn project_deltas(
        &self,
        x: &[f32],
        rows: usize,
        state_dim: usize,
        out: &mut [f32],
    ) -> Result<(), InferenceError> {
        let g = 4 * self.hidden;
        check("input rows", x.len(), rows * self.input_dim)?;
        if 2 * state_dim > self.input_dim {
            return Err(InferenceError::BadLength {
                what: "state-change columns",
                got: 2 * state_dim,
                expected: self.input_dim,
            });
        }
        let deltas: Vec<f32> =
            x.chunks_exact(self.input_dim).flat_map(|row| row[state_dim..2 * state_dim].iter().copied()).collect();
        match (&self.packed, self.delta_state_dim) {
            (Some(p), Some(s)) if s == state_dim => match &p.deltas {
                Some(m) => Ok(m.apply(&deltas, rows, out, false)?),
                None => Err(InferenceError::Weights("no state-change projection was converted".into())),
            },
            (Some(_), _) => Err(InferenceError::BadLength {
                what: "state-change columns (the converted weights have another state width)",
                got: state_dim,
                expected: self.delta_state_dim.unwrap_or(0),
            }),
            (None, _) => {
                matmul((rows, state_dim, g), &deltas, &self.w_input[state_dim * g..2 * state_dim * g], out, false)
            }
        }
    }

    /// Runs the recurrence over already projected steps (oldest first, each
    /// `[rows, 4H]`) from a zero state and writes the last hidden output into
    /// `h` `[rows, H]`. `scratch` is resized as needed and can be reused.
    pub fn recur<'a>(
        &self,
        projections: impl IntoIterator<Item = &'a [f32]>,
        rows: usize,
        h: &mut [f32],
        scratch: &mut RecurScratch,
    ) -> Result<(), InferenceError> {
        let n = self.hidden;
        check("hidden output", h.len(), rows * n)?;
        scratch.gates.resize(rows * 4 * n, 0.0);
        scratch.cell.clear();
        scratch.cell.resize(rows * n, 0.0);
        h.fill(0.0);
        for (t, proj) in projections.into_iter().enumerate() {
            check("projected step", proj.len(), rows * 4 * n)?;
            scratch.gates.copy_from_slice(proj);
            if t > 0 {
                self.recurrent_product(h, rows, &mut scratch.gates)?;
            }
            cell_forward_in_place(&scratch.gates, &mut scratch.cell, h, n);
        }
        Ok(())
    }

    /// One carried-state LSTM step: `state.cell`/`h` hold the previous state
    /// and are advanced by one projected input `[rows, 4H]`.
    pub fn step(
        &self,
        proj: &[f32],
        rows: usize,
        h: &mut [f32],
        scratch: &mut RecurScratch,
    ) -> Result<(), InferenceError> {
        let n = self.hidden;
        check("projected step", proj.len(), rows * 4 * n)?;
        check("hidden state", h.len(), rows * n)?;
        check("cell state", scratch.cell.len(), rows * n)?;
        scratch.gates.resize(rows * 4 * n, 0.0);
        scratch.gates.copy_from_slice(proj);
        self.recurrent_product(h, rows, &mut scratch.gates)?;
        cell_forward_in_place(&scratch.gates, &mut scratch.cell, h, n);
        Ok(())
    }

    /// The fully connected head: hidden outputs `[rows, H]` to normalised actions `[rows, A]`.
    pub fn head(
        &self,
        h: &[f32],
        rows: usize,
        out: &mut [f32],
        scratch: &mut RecurScratch,
    ) -> Result<(), InferenceError> {
        check("head output", out.len(), rows * self.action_dim)?;
        self.head.forward(h, rows, out, &mut scratch.layer_in, &mut scratch.layer_out)
    }

    /// Full generator on `rows` windows of `steps` input rows each, time-major
    /// `inputs [steps, rows, input_dim]`, writing normalised actions `[rows, A]`.
    pub fn forward(&self, inputs: &[f32], steps: usize, rows: usize, out: &mut [f32]) -> Result<(), InferenceError> {
        let g = 4 * self.hidden;
        check("inputs", inputs.len(), steps * rows * self.input_dim)?;
        let mut proj = vec![0.0f32; steps * rows * g];
        self.project_inputs(inputs, steps * rows, &mut proj)?;
        let mut h = vec![0.0f32; rows * self.hidden];
        let mut scratch = RecurScratch::default();
        self.recur(proj.chunks_exact(rows * g), rows, &mut h, &mut scratch)?;
        self.head(&h, rows, out, &mut scratch)
    }
}

/// Reusable work buffers of [`GeneratorWeights`].
#[derive(Debug, Default, Clone)]
pub struct RecurScratch {
    gates: Vec<f32>,
    /// The LSTM cell state (public to callers of [`GeneratorWeights::step`] through
    /// [`RecurScratch::reset_cell`]).
    cell: Vec<f32>,
    layer_in: Vec<f32>,
    layer_out: Vec<f32>,
}

impl RecurScratch {
    /// Sets the carried cell state to zeros for `rows` rows of `hidden` units.
    pub fn reset_cell(&mut self, rows: usize, hidden: usize) {
        self.cell.clear();
        self.cell.resize(rows * hidden, 0.0);
    }
}

#[cfg(test)]
mod tests {
    // That this path computes the autograd generator's function is tested
    // beside the autograd networks (`gantrack_learn::nn::params`).
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn wrong_lengths_are_errors_not_panics() {
        let mut c = vec![0.0f32; 4];
        assert!(matmul((2, 2, 2), &[0.0; 3], &[0.0; 4], &mut c, false).is_err());
        let config = ModelConfig { noise_dim: 3, lstm_hidden: 8, fc_width: 8, ..ModelConfig::toy() };
        let mut params = init_values(&config, Network::Generator, &mut StdRng::seed_from_u64(0));
        assert!(GeneratorWeights::from_pytorch(&config, &params).is_ok());
        params[4].pop();
        assert!(GeneratorWeights::from_pytorch(&config, &params).is_err());
        assert!(GeneratorWeights::from_pytorch(&config, &params[..3]).is_err());
    }
}
