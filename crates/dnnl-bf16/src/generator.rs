//! The generator's forward pass over [`Matmul`]s, with the same pieces and buffers as
//! `gantrack::nn::inference::GeneratorWeights` (input projection, state-change projection,
//! recurrence from a zero state, carried-state step, head) so the rollout's projection cache and
//! the filter's batched call map one to one. The LSTM cell is the caller's kernel (gantrack's
//! `nn::kernels::cell_forward_in_place::<f32>`), so there is one definition of it.
//!
//! Which kernel runs which product is a [`Plan`]. Measured with the emulation on the shipped
//! highway model and real validation windows (`tests/accuracy.rs`, README), rounding everything
//! to bf16 moves a one-step action by an rms 0.29-0.52 of the spread its noise gives it (the
//! model's actions depend on the history far more than on the noise: the spread is about 1 % of
//! the actions' size). By ablation the sources are the fully connected head (width 64, about
//! 1 % of the FLOPs), the encoded state's input columns and their weights, and the hidden state
//! fed back into the recurrence; the noise columns and the recurrent weights do not matter. The
//! default plan for a bf16 kernel therefore runs the head in f32, carries the state columns and
//! their weights at 16 bits (three bf16 copies of the 44 columns: `K` 172 -> 260, 288 padded)
//! and the hidden state at 16 bits (`K` 128 -> 256): 0.014-0.023 of the spread, for about 1.7
//! times the bf16 FLOPs of rounding everything.

use crate::{Error, Kernel, Matmul, Split, check};

/// The in-place LSTM cell: `gates [rows, 4H]` (i, f, g, o pre-activations), `cell [rows, H]`
/// (previous state in, new state out), `h [rows, H]` (new hidden output), `H`.
pub type CellFn = fn(&[f32], &mut [f32], &mut [f32], usize);

/// One dense layer, `weight [inputs, outputs]` row-major (transposed PyTorch weight).
#[derive(Debug, Clone, Copy)]
pub struct DenseRef<'a> {
    /// `[inputs, outputs]`.
    pub weight: &'a [f32],
    /// `[outputs]`.
    pub bias: &'a [f32],
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
}

/// The generator's weights in `GeneratorWeights`' layout, borrowed.
#[derive(Debug, Clone)]
pub struct GeneratorRef<'a> {
    /// Width of one LSTM input row.
    pub input_dim: usize,
    /// LSTM units `H`.
    pub hidden: usize,
    /// `[input_dim, 4H]`, gates in PyTorch order i, f, g, o.
    pub w_input: &'a [f32],
    /// `b_ih + b_hh`, `[4H]`.
    pub bias: &'a [f32],
    /// `[H, 4H]`.
    pub w_recurrent: &'a [f32],
    /// The fully connected layers, ReLU between them, none after the last.
    pub head: Vec<DenseRef<'a>>,
    /// Width of the encoded state at the start of each input row (the rest is noise).
    pub state_columns: usize,
    /// With `ModelConfig::input_deltas`: the state width `S`, whose change columns
    /// `[S, 2S)` of an input row [`Generator::project_deltas`] projects on their own.
    pub delta_state_dim: Option<usize>,
}

/// How a bf16 body carries a group of input columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Carry {
    /// Rounded to bf16.
    Bf16,
    /// Inputs at 16 bits (two bf16 values), weights in bf16: the group's share of `K` doubles.
    Inputs16,
    /// Inputs and weights at 16 bits: the group's share of `K` triples.
    InputsAndWeights16,
}

impl Carry {
    fn split(self, columns: usize) -> Split {
        match self {
            Carry::Bf16 => Split::NONE,
            Carry::Inputs16 => Split { columns, weights: false },
            Carry::InputsAndWeights16 => Split { columns, weights: true },
        }
    }
}

/// Which kernel computes which product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    /// Input projection and recurrence (about 99 % of the FLOPs).
    pub body: Kernel,
    /// The fully connected head.
    pub head: Kernel,
    /// The encoded state's columns of the input projection (and the state-change projection).
    pub state: Carry,
    /// The hidden state's columns of the recurrent product.
    pub hidden: Carry,
}

impl Plan {
    /// The plan to use with `kernel`: for a bf16 kernel the head in f32 (`gemm`), the state
    /// columns and their weights at 16 bits, the hidden state at 16 bits; an f32 kernel runs
    /// everything.
    pub fn for_kernel(kernel: Kernel) -> Self {
        if kernel.is_bf16() {
            Self { body: kernel, head: Kernel::GemmF32, state: Carry::InputsAndWeights16, hidden: Carry::Inputs16 }
        } else {
            Self::uniform(kernel)
        }
    }

    /// Everything in `kernel`, nothing split (for measuring what the default plan buys).
    pub fn uniform(kernel: Kernel) -> Self {
        Self { body: kernel, head: kernel, state: Carry::Bf16, hidden: Carry::Bf16 }
    }
}

/// The generator ready to run with one [`Kernel`].
#[derive(Debug)]
pub struct Generator {
    input_dim: usize,
    hidden: usize,
    action_dim: usize,
    w_input: Matmul,
    w_recurrent: Matmul,
    deltas: Option<(usize, Matmul)>,
    head: Vec<Matmul>,
    cell: CellFn,
}

/// Reusable work buffers of [`Generator`].
#[derive(Debug, Default, Clone)]
pub struct Scratch {
    gates: Vec<f32>,
    cell: Vec<f32>,
    layer_in: Vec<f32>,
    layer_out: Vec<f32>,
    columns: Vec<f32>,
    /// [`Generator::forward`]'s projections and hidden output.
    proj: Vec<f32>,
    hidden: Vec<f32>,
}

impl Scratch {
    /// Sets the carried cell state to zeros for `rows` rows of `hidden` units.
    pub fn reset_cell(&mut self, rows: usize, hidden: usize) {
        self.cell.clear();
        self.cell.resize(rows * hidden, 0.0);
    }
}

impl Generator {
    /// Converts the weights for `plan`.
    pub fn new(weights: &GeneratorRef<'_>, plan: Plan, cell: CellFn) -> Result<Self, Error> {
        let (i, h) = (weights.input_dim, weights.hidden);
        let g = 4 * h;
        check("w_input", weights.w_input.len(), i * g)?;
        check("bias", weights.bias.len(), g)?;
        check("w_recurrent", weights.w_recurrent.len(), h * g)?;
        if weights.state_columns > i {
            return Err(Error::BadShape(format!("{} state columns of {i}", weights.state_columns)));
        }
        let w_input = Matmul::with_split(
            plan.body,
            (i, g),
            weights.w_input,
            Some(weights.bias),
            false,
            plan.state.split(weights.state_columns),
        )?;
        let w_recurrent =
            Matmul::with_split(plan.body, (h, g), weights.w_recurrent, None, false, plan.hidden.split(h))?;
        let deltas = match weights.delta_state_dim {
            Some(s) if s == 0 || 2 * s > i => {
                return Err(Error::BadShape(format!("state-change columns [{s}, {}) of {i}", 2 * s)));
            }
            Some(s) => {
                let rows = &weights.w_input[s * g..2 * s * g];
                Some((s, Matmul::with_split(plan.body, (s, g), rows, None, false, plan.state.split(s))?))
            }
            None => None,
        };
        let mut head = Vec::new();
        let mut width = h;
        for (k, layer) in weights.head.iter().enumerate() {
            if layer.inputs != width {
                return Err(Error::BadShape(format!("head layer {k} takes {} inputs, gets {width}", layer.inputs)));
            }
            let relu = k + 1 < weights.head.len();
            head.push(Matmul::new(plan.head, (layer.inputs, layer.outputs), layer.weight, Some(layer.bias), relu)?);
            width = layer.outputs;
        }
        if head.is_empty() {
            return Err(Error::BadShape("the head has no layer".into()));
        }
        Ok(Self { input_dim: i, hidden: h, action_dim: width, w_input, w_recurrent, deltas, head, cell })
    }

    /// Width of one input row.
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

    /// The body's kernel.
    pub fn kernel(&self) -> Kernel {
        self.w_input.kernel()
    }

    /// Input projection `x·W_ih^T + b` of `rows` rows `[rows, input_dim]` into `out [rows, 4H]`.
    pub fn project_inputs(&self, x: &[f32], rows: usize, out: &mut [f32]) -> Result<(), Error> {
        self.w_input.apply(x, rows, out, false)
    }

    /// The state-change columns' part of the input projection, without bias, into `out [rows, 4H]`.
    pub fn project_deltas(&self, x: &[f32], rows: usize, scratch: &mut Scratch, out: &mut [f32]) -> Result<(), Error> {
        let (s, m) =
            self.deltas.as_ref().ok_or_else(|| Error::BadShape("no state-change columns configured".into()))?;
        check("input rows", x.len(), rows * self.input_dim)?;
        scratch.columns.clear();
        scratch.columns.extend(x.chunks_exact(self.input_dim).flat_map(|row| row[*s..2 * *s].iter().copied()));
        m.apply(&scratch.columns, rows, out, false)
    }

    /// Runs the recurrence over projected steps (oldest first, each `[rows, 4H]`) from a zero
    /// state; writes the last hidden output into `h [rows, H]`.
    pub fn recur<'a>(
        &self,
        projections: impl IntoIterator<Item = &'a [f32]>,
        rows: usize,
        h: &mut [f32],
        scratch: &mut Scratch,
    ) -> Result<(), Error> {
        let n = self.hidden;
        check("hidden output", h.len(), rows * n)?;
        scratch.gates.resize(rows * 4 * n, 0.0);
        scratch.reset_cell(rows, n);
        h.fill(0.0);
        for (t, proj) in projections.into_iter().enumerate() {
            check("projected step", proj.len(), rows * 4 * n)?;
            scratch.gates.copy_from_slice(proj);
            if t > 0 {
                self.w_recurrent.apply(h, rows, &mut scratch.gates, true)?;
            }
            (self.cell)(&scratch.gates, &mut scratch.cell, h, n);
        }
        Ok(())
    }

    /// One carried-state step: `scratch`'s cell state and `h` advance by one projected input.
    pub fn step(&self, proj: &[f32], rows: usize, h: &mut [f32], scratch: &mut Scratch) -> Result<(), Error> {
        let n = self.hidden;
        check("projected step", proj.len(), rows * 4 * n)?;
        check("hidden state", h.len(), rows * n)?;
        check("cell state", scratch.cell.len(), rows * n)?;
        scratch.gates.resize(rows * 4 * n, 0.0);
        scratch.gates.copy_from_slice(proj);
        self.w_recurrent.apply(h, rows, &mut scratch.gates, true)?;
        (self.cell)(&scratch.gates, &mut scratch.cell, h, n);
        Ok(())
    }

    /// The head: hidden outputs `[rows, H]` to normalised actions `[rows, A]`.
    pub fn head(&self, h: &[f32], rows: usize, out: &mut [f32], scratch: &mut Scratch) -> Result<(), Error> {
        check("head output", out.len(), rows * self.action_dim)?;
        let last = self.head.len() - 1;
        scratch.layer_in.clear();
        scratch.layer_in.extend_from_slice(h);
        for (k, layer) in self.head.iter().enumerate() {
            let width = layer.shape().1;
            if k == last {
                return layer.apply(&scratch.layer_in, rows, out, false);
            }
            scratch.layer_out.resize(rows * width, 0.0);
            layer.apply(&scratch.layer_in, rows, &mut scratch.layer_out, false)?;
            std::mem::swap(&mut scratch.layer_in, &mut scratch.layer_out);
        }
        Ok(())
    }

    /// The whole generator on `rows` windows of `steps` rows each, time-major
    /// `inputs [steps, rows, input_dim]`, into `out [rows, A]`.
    pub fn forward(
        &self,
        inputs: &[f32],
        steps: usize,
        rows: usize,
        out: &mut [f32],
        scratch: &mut Scratch,
    ) -> Result<(), Error> {
        let g = 4 * self.hidden;
        check("inputs", inputs.len(), steps * rows * self.input_dim)?;
        check("actions", out.len(), rows * self.action_dim)?;
        if rows == 0 {
            return Ok(());
        }
        let mut proj = std::mem::take(&mut scratch.proj);
        let mut h = std::mem::take(&mut scratch.hidden);
        proj.resize(steps * rows * g, 0.0);
        h.resize(rows * self.hidden, 0.0);
        let result = self
            .project_inputs(inputs, steps * rows, &mut proj)
            .and_then(|()| self.recur(proj.chunks_exact(rows * g), rows, &mut h, scratch))
            .and_then(|()| self.head(&h, rows, out, scratch));
        scratch.proj = proj;
        scratch.hidden = h;
        result
    }
}
