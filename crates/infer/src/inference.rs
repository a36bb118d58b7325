//! Graph-free generator inference on plain `f32` buffers.
//!
//! Rollouts and particle-filter updates call the generator thousands of times
//! without needing gradients. Going through candle tensors there costs an
//! allocation and a dispatch per op; this path keeps reusable buffers, calls
//! `gemm` directly (the same kernel candle uses) and runs the fused cell kernel
//! in place. It computes exactly the function of [`super::gan::generator`]
//! (checked in the tests), split into pieces so callers can cache the input
//! projection of a window position across rollout steps.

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
}

fn check(what: &'static str, got: usize, expected: usize) -> Result<(), InferenceError> {
    if got == expected { Ok(()) } else { Err(InferenceError::BadLength { what, got, expected }) }
}

/// `c = a·b` (or `c += a·b` with `accumulate`) for row-major `a [m, k]`, `b [k, n]`, `c [m, n]`.
pub fn matmul(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
) -> Result<(), InferenceError> {
    check("lhs", a.len(), m * k)?;
    check("rhs", b.len(), k * n)?;
    check("dst", c.len(), m * n)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            c.fill(0.0);
        }
        return Ok(());
    }
    // SAFETY: the three slices were checked above to hold exactly the row-major
    // m×k, k×n and m×n matrices the strides describe, and `c` is exclusively borrowed.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    Ok(())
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

/// The generator's weights laid out for [`matmul`].
#[derive(Debug, Clone)]
pub struct GeneratorWeights {
    input_dim: usize,
    hidden: usize,
    action_dim: usize,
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
        Ok(Self { input_dim, hidden: h, action_dim: config.action_dim, w_input, bias, w_recurrent, head })
    }

    /// A generator of `config` with seeded PyTorch-style initial weights, the
    /// same values as a freshly initialised training parameter set drawn from
    /// the same RNG (for tests and benches without a trained model).
    pub fn init(config: &ModelConfig, rng: &mut StdRng) -> Result<Self, InferenceError> {
        Self::from_pytorch(config, &init_values(config, Network::Generator, rng))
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
        for row in out.chunks_exact_mut(g) {
            row.copy_from_slice(&self.bias);
        }
        matmul((rows, self.input_dim, g), x, &self.w_input, out, true)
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
        matmul((rows, state_dim, g), &deltas, &self.w_input[state_dim * g..2 * state_dim * g], out, false)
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
                matmul((rows, n, 4 * n), h, &self.w_recurrent, &mut scratch.gates, true)?;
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
        matmul((rows, n, 4 * n), h, &self.w_recurrent, &mut scratch.gates, true)?;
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
