//! The whole LSTM recurrence as one candle op, with a hand-written
//! backpropagation through time.
//!
//! Unrolled in candle, a 10-step LSTM is about 60 graph nodes forward and as
//! many in backward, each with its allocations and gradient bookkeeping; that
//! overhead, not arithmetic, dominated a training step. Here the forward is one
//! op (`gemm` + the fused cell kernel per step) and its backward is one op
//! (recomputed forward, then BPTT). The backward's own backward, needed only by
//! consensus optimisation, rebuilds the unrolled graph and differentiates it
//! with candle's autograd, so second derivatives stay exact without a second
//! hand derivation.
//!
//! The forward keeps its per-step records (`P_t`, `Z_t`) in the op, so the
//! backward of the same application does not recompute the recurrence. This
//! relies on the op's inputs staying unchanged between forward and backward,
//! which holds for candle tensors (immutable) as long as no `Var` passed in
//! directly is `set` in between; the trainer only ever passes freshly built
//! combined weights.
//!
//! Layout: inputs `X [T, B, F + 1]` are data (last column ones, never tracked:
//! the op gives no gradient to them), the combined weight is given in
//! PyTorch's row layout `W' [4H, F + 1 + H]` = `[W_ih | bias | W_hh]` (one cheap
//! concatenation of the parameters, no transposed copy in the graph) and the
//! output is `h_T [B, H]`. The maths below is written for `W = W'ᵀ`
//! `[F + 1 + H, 4H]`; forward and backward read `W'` in place through strides,
//! the second order transposes it.

use std::any::Any;
use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};

use super::cell_op::lstm_cell;
use gantrack_infer::kernels::{Real, cell_backward, cell_backward_vjp, cell_forward, cell_jvp};

/// `c (m×n, row-major) (+)= a·b` with explicit strides (`rs` row stride, `cs`
/// column stride) for `a` (m×k) and `b` (k×n).
#[allow(clippy::too_many_arguments)]
fn gemm_strided<T: Real>(
    (m, k, n): (usize, usize, usize),
    a: &[T],
    (a_rs, a_cs): (usize, usize),
    b: &[T],
    (b_rs, b_cs): (usize, usize),
    c: &mut [T],
    accumulate: bool,
) -> candle_core::Result<()> {
    let reach = |rows: usize, cols: usize, rs: usize, cs: usize| {
        if rows == 0 || cols == 0 { 0 } else { (rows - 1) * rs + (cols - 1) * cs + 1 }
    };
    if reach(m, k, a_rs, a_cs) > a.len() || reach(k, n, b_rs, b_cs) > b.len() || c.len() != m * n {
        return Err(candle_core::Error::Msg("lstm_sequence: matrix buffer too small".into()));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            c.fill(T::ZERO);
        }
        return Ok(());
    }
    // SAFETY: the reach checks above keep every strided access inside the
    // three slices; `c` is exclusively borrowed and does not alias `a` or `b`.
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
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    Ok(())
}

/// Dimensions of one application.
#[derive(Debug, Clone, Copy)]
struct Dims {
    steps: usize,
    batch: usize,
    /// Input width including the ones column.
    input: usize,
    hidden: usize,
}

impl Dims {
    /// Sizes of inputs `x` and a row-layout weight `w` (`[4H, F + 1 + H]`).
    fn of(x: &Layout, w: &Layout, hidden: usize) -> candle_core::Result<Self> {
        let (steps, batch, input) = x.shape().dims3()?;
        let (cols, rows) = w.shape().dims2()?;
        if rows != input + hidden || cols != 4 * hidden || steps == 0 {
            return Err(candle_core::Error::Msg(format!(
                "lstm_sequence: weight {rows}x{cols} does not fit inputs of width {input} and {hidden} units over {steps} steps"
            )));
        }
        Ok(Self { steps, batch, input, hidden })
    }
}

fn slice<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [T]> {
    let data = s.as_slice::<T>()?;
    let (a, b) = l.contiguous_offsets().ok_or(candle_core::Error::RequiresContiguous { op: "lstm_sequence" })?;
    Ok(&data[a..b])
}

/// Forward recurrence. With `record`, also returns every step's packed cell
/// input `P_t = [a_t | c_{t-1}]` (`[T, B, 5H]`) and matmul input
/// `Z_t = [x_t | h_{t-1}]` (`[T, B, K]`) for the backward.
fn forward<T: Real>(x: &[T], w_rows: &[T], d: Dims) -> candle_core::Result<(Vec<T>, Vec<T>, Vec<T>)> {
    let (b, f, h) = (d.batch, d.input, d.hidden);
    let k = f + h;
    let steps = d.steps;
    let mut z_all = vec![T::ZERO; steps * b * k];
    let mut p_all = vec![T::ZERO; steps * b * 5 * h];
    let mut y = vec![T::ZERO; b * 2 * h];
    // Every step's input projection in one matmul; only the recurrent part is per step.
    let mut gates_all = vec![T::ZERO; steps * b * 4 * h];
    // W = W'ᵀ is read in place: element (i, j) of W is W'[j K + i], strides (1, K).
    gemm_strided((steps * b, f, 4 * h), x, (f, 1), w_rows, (1, k), &mut gates_all, false)?;
    let w_rec = &w_rows[f..];
    for t in 0..steps {
        let gates = &mut gates_all[t * b * 4 * h..(t + 1) * b * 4 * h];
        let z = &mut z_all[t * b * k..(t + 1) * b * k];
        let p = &mut p_all[t * b * 5 * h..(t + 1) * b * 5 * h];
        let xt = &x[t * b * f..(t + 1) * b * f];
        for r in 0..b {
            z[r * k..r * k + f].copy_from_slice(&xt[r * f..(r + 1) * f]);
        }
        // The initial hidden and cell states are zero (Z_0's and P_0's tails stay zero).
        if t > 0 {
            for r in 0..b {
                z[r * k + f..(r + 1) * k].copy_from_slice(&y[r * 2 * h..r * 2 * h + h]);
                p[r * 5 * h + 4 * h..(r + 1) * 5 * h].copy_from_slice(&y[r * 2 * h + h..(r + 1) * 2 * h]);
            }
            gemm_strided((b, h, 4 * h), &z[f..], (k, 1), w_rec, (1, k), gates, true)?;
        }
        for r in 0..b {
            p[r * 5 * h..r * 5 * h + 4 * h].copy_from_slice(&gates[r * 4 * h..(r + 1) * 4 * h]);
        }
        cell_forward(p, &mut y, h);
    }
    let mut out = vec![T::ZERO; b * h];
    for r in 0..b {
        out[r * h..(r + 1) * h].copy_from_slice(&y[r * 2 * h..r * 2 * h + h]);
    }
    Ok((out, p_all, z_all))
}

/// The per-step records of one forward application, `P_t` `[T, B, 5H]` and
/// `Z_t` `[T, B, K]` (see [`forward`]).
#[derive(Debug)]
struct Record<T> {
    p_all: Vec<T>,
    z_all: Vec<T>,
}

impl<T: Real> Record<T> {
    fn fits(&self, d: Dims) -> bool {
        let k = d.input + d.hidden;
        self.p_all.len() == d.steps * d.batch * 5 * d.hidden && self.z_all.len() == d.steps * d.batch * k
    }

    /// A forward over `x` with the row-layout weight `w_rows`, recorded.
    fn compute(x: &[T], w_rows: &[T], d: Dims) -> candle_core::Result<(Vec<T>, Self)> {
        let (out, p_all, z_all) = forward(x, w_rows, d)?;
        Ok((out, Self { p_all, z_all }))
    }

    /// The records from `cached` when it belongs to these sizes and element
    /// type, else from a recomputed forward.
    fn reuse_or_compute(
        cached: Option<&Arc<dyn Any + Send + Sync>>,
        x: &[T],
        w_rows: &[T],
        d: Dims,
    ) -> candle_core::Result<Arc<Self>> {
        if let Some(r) = cached.and_then(|r| r.clone().downcast::<Self>().ok())
            && r.fits(d)
        {
            return Ok(r);
        }
        Ok(Arc::new(Self::compute(x, w_rows, d)?.1))
    }
}

/// Row-major `[rows, cols]` to row-major `[cols, rows]`, in cache-sized tiles.
fn transpose<T: Real>(a: &[T], rows: usize, cols: usize) -> candle_core::Result<Vec<T>> {
    const TILE: usize = 32;
    if a.len() != rows * cols {
        return Err(candle_core::Error::Msg("lstm_sequence: weight buffer has the wrong size".into()));
    }
    let mut out = vec![T::ZERO; rows * cols];
    for r0 in (0..rows).step_by(TILE) {
        for c0 in (0..cols).step_by(TILE) {
            for r in r0..(r0 + TILE).min(rows) {
                for c in c0..(c0 + TILE).min(cols) {
                    out[c * rows + r] = a[r * cols + c];
                }
            }
        }
    }
    Ok(out)
}

/// A forward application's records, shared between the op and its backward.
type SharedRecord = Arc<Mutex<Option<Arc<dyn Any + Send + Sync>>>>;

/// Gradient of `⟨ḡ, h_T⟩` with respect to the row-layout weight `W'` by
/// backpropagation through time (`[4H, K]`).
fn backward<T: Real>(
    x: &[T],
    w_rows: &[T],
    g: &[T],
    d: Dims,
    cached: Option<&Arc<dyn Any + Send + Sync>>,
) -> candle_core::Result<Vec<T>> {
    let (b, f, h) = (d.batch, d.input, d.hidden);
    let k = f + h;
    let record = Record::<T>::reuse_or_compute(cached, x, w_rows, d)?;
    let Record { p_all, z_all } = &*record;
    let mut dw = vec![T::ZERO; k * 4 * h];
    let mut gy = vec![T::ZERO; b * 2 * h];
    let mut gp = vec![T::ZERO; b * 5 * h];
    let mut da_all = vec![T::ZERO; d.steps * b * 4 * h];
    let mut dh = g.to_vec();
    let mut dc = vec![T::ZERO; b * h];
    let w_rec = &w_rows[f..];
    for t in (0..d.steps).rev() {
        for r in 0..b {
            gy[r * 2 * h..r * 2 * h + h].copy_from_slice(&dh[r * h..(r + 1) * h]);
            gy[r * 2 * h + h..(r + 1) * 2 * h].copy_from_slice(&dc[r * h..(r + 1) * h]);
        }
        cell_backward(&p_all[t * b * 5 * h..(t + 1) * b * 5 * h], &gy, &mut gp, h);
        let da = &mut da_all[t * b * 4 * h..(t + 1) * b * 4 * h];
        for r in 0..b {
            da[r * 4 * h..(r + 1) * 4 * h].copy_from_slice(&gp[r * 5 * h..r * 5 * h + 4 * h]);
            dc[r * h..(r + 1) * h].copy_from_slice(&gp[r * 5 * h + 4 * h..(r + 1) * 5 * h]);
        }
        if t > 0 {
            // δh_{t-1} = δa_t W_hhᵀ, W_hh the last H rows of W: W_hhᵀ is the
            // last H columns of W' read row by row, strides (K, 1).
            gemm_strided((b, 4 * h, h), da, (4 * h, 1), w_rec, (k, 1), &mut dh, false)?;
        }
    }
    // dW' = Σ_t δa_tᵀ Z_t as one matmul over all steps; δa is [T B, 4H]
    // row-major, so δaᵀ has strides (1, 4H).
    gemm_strided((4 * h, d.steps * b, k), &da_all, (1, 4 * h), z_all, (k, 1), &mut dw, false)?;
    Ok(dw)
}

/// Second derivatives for consensus optimisation: with `δW(W, ḡ)` the BPTT
/// gradient, returns `(∂/∂W, ∂/∂ḡ)` of `⟨Ŵ, δW⟩`. Since `⟨Ŵ, Jᵀḡ⟩ = ⟨ḡ, JŴ⟩`,
/// this is reverse mode over the primal plus tangent recurrence: the tangent
/// `ḣ_T = JŴ` (forward mode along `Ŵ`) is `∂/∂ḡ`, and backpropagating
/// `⟨ḡ, ḣ_T⟩` through both recurrences gives `∂/∂W`.
fn second_order<T: Real>(
    x: &[T],
    w_rows: &[T],
    g: &[T],
    w_hat_rows: &[T],
    d: Dims,
    cached: Option<&Arc<dyn Any + Send + Sync>>,
) -> candle_core::Result<(Vec<T>, Vec<T>)> {
    let (b, f, h) = (d.batch, d.input, d.hidden);
    let k = f + h;
    let record = Record::<T>::reuse_or_compute(cached, x, w_rows, d)?;
    let Record { p_all, z_all } = &*record;
    let w = &transpose(w_rows, 4 * h, k)?;
    let w_hat = &transpose(w_hat_rows, 4 * h, k)?;
    let w_rec = &w[f * 4 * h..];
    let w_hat_rec = &w_hat[f * 4 * h..];
    // Tangent pass: ṗ_t = [ȧ_t | ċ_{t-1}], ȧ_t = [0 | ḣ_{t-1}] W + z_t Ŵ.
    let mut pdot_all = vec![T::ZERO; d.steps * b * 5 * h];
    let mut hdot_prev_all = vec![T::ZERO; d.steps * b * h];
    let mut adot = vec![T::ZERO; b * 4 * h];
    let mut ydot = vec![T::ZERO; b * 2 * h];
    let mut hdot = vec![T::ZERO; b * h];
    for t in 0..d.steps {
        let z = &z_all[t * b * k..(t + 1) * b * k];
        gemm_strided((b, k, 4 * h), z, (k, 1), w_hat, (4 * h, 1), &mut adot, false)?;
        if t > 0 {
            gemm_strided((b, h, 4 * h), &hdot, (h, 1), w_rec, (4 * h, 1), &mut adot, true)?;
        }
        let pdot = &mut pdot_all[t * b * 5 * h..(t + 1) * b * 5 * h];
        for r in 0..b {
            pdot[r * 5 * h..r * 5 * h + 4 * h].copy_from_slice(&adot[r * 4 * h..(r + 1) * 4 * h]);
            if t == 0 {
                pdot[r * 5 * h + 4 * h..(r + 1) * 5 * h].fill(T::ZERO);
            } else {
                pdot[r * 5 * h + 4 * h..(r + 1) * 5 * h].copy_from_slice(&ydot[r * 2 * h + h..(r + 1) * 2 * h]);
            }
        }
        hdot_prev_all[t * b * h..(t + 1) * b * h].copy_from_slice(&hdot);
        cell_jvp(&p_all[t * b * 5 * h..(t + 1) * b * 5 * h], pdot, &mut ydot, h);
        for r in 0..b {
            hdot[r * h..(r + 1) * h].copy_from_slice(&ydot[r * 2 * h..r * 2 * h + h]);
        }
    }
    let grad_g = hdot.clone();
    // Reverse pass over both recurrences for S = ⟨ḡ, ḣ_T⟩.
    let mut gw = vec![T::ZERO; k * 4 * h];
    let (mut h_bar, mut c_bar) = (vec![T::ZERO; b * h], vec![T::ZERO; b * h]);
    let (mut hdot_bar, mut cdot_bar) = (g.to_vec(), vec![T::ZERO; b * h]);
    let mut u = vec![T::ZERO; b * 2 * h];
    let mut pdot_bar = vec![T::ZERO; b * 5 * h];
    let mut vjp = vec![T::ZERO; b * 7 * h];
    let mut prim = vec![T::ZERO; b * 5 * h];
    let mut a_bar = vec![T::ZERO; b * 4 * h];
    let mut adot_bar = vec![T::ZERO; b * 4 * h];
    for t in (0..d.steps).rev() {
        let p = &p_all[t * b * 5 * h..(t + 1) * b * 5 * h];
        let pdot = &pdot_all[t * b * 5 * h..(t + 1) * b * 5 * h];
        for r in 0..b {
            u[r * 2 * h..r * 2 * h + h].copy_from_slice(&hdot_bar[r * h..(r + 1) * h]);
            u[r * 2 * h + h..(r + 1) * 2 * h].copy_from_slice(&cdot_bar[r * h..(r + 1) * h]);
        }
        // Tangent cell: its cotangent on ṗ, and its second-order term on p.
        cell_backward(p, &u, &mut pdot_bar, h);
        cell_backward_vjp(p, &u, pdot, &mut vjp, h);
        // Primal cell.
        for r in 0..b {
            u[r * 2 * h..r * 2 * h + h].copy_from_slice(&h_bar[r * h..(r + 1) * h]);
            u[r * 2 * h + h..(r + 1) * 2 * h].copy_from_slice(&c_bar[r * h..(r + 1) * h]);
        }
        cell_backward(p, &u, &mut prim, h);
        for r in 0..b {
            for j in 0..4 * h {
                a_bar[r * 4 * h + j] = prim[r * 5 * h + j] + vjp[r * 7 * h + j];
                adot_bar[r * 4 * h + j] = pdot_bar[r * 5 * h + j];
            }
            for j in 0..h {
                c_bar[r * h + j] = prim[r * 5 * h + 4 * h + j] + vjp[r * 7 * h + 4 * h + j];
                cdot_bar[r * h + j] = pdot_bar[r * 5 * h + 4 * h + j];
            }
        }
        let z = &z_all[t * b * k..(t + 1) * b * k];
        gemm_strided((k, b, 4 * h), z, (1, k), &a_bar, (4 * h, 1), &mut gw, true)?;
        if t > 0 {
            // ȧ_t's term [0 | ḣ_{t-1}] W: its weight gradient lands in the recurrent rows.
            let hdot_prev = &hdot_prev_all[t * b * h..(t + 1) * b * h];
            gemm_strided((h, b, 4 * h), hdot_prev, (1, h), &adot_bar, (4 * h, 1), &mut gw[f * 4 * h..], true)?;
            gemm_strided((b, 4 * h, h), &adot_bar, (4 * h, 1), w_rec, (1, 4 * h), &mut hdot_bar, false)?;
            gemm_strided((b, 4 * h, h), &a_bar, (4 * h, 1), w_rec, (1, 4 * h), &mut h_bar, false)?;
            gemm_strided((b, 4 * h, h), &adot_bar, (4 * h, 1), w_hat_rec, (1, 4 * h), &mut h_bar, true)?;
        }
    }
    Ok((transpose(&gw, k, 4 * h)?, grad_g))
}

fn second_order_tensors<T: Real + candle_core::WithDType>(
    x: &Tensor,
    w: &Tensor,
    g: &Tensor,
    w_hat: &Tensor,
    hidden: usize,
    cached: Option<&Arc<dyn Any + Send + Sync>>,
) -> candle_core::Result<(Tensor, Tensor)> {
    let (steps, batch, input) = x.dims3()?;
    let d = Dims { steps, batch, input, hidden };
    let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<T>();
    let (gw, gg) = second_order(&flat(x)?, &flat(w)?, &flat(g)?, &flat(w_hat)?, d, cached)?;
    let dev = w.device();
    Ok((Tensor::from_vec(gw, (4 * hidden, input + hidden), dev)?, Tensor::from_vec(gg, (batch, hidden), dev)?))
}

/// `(X, W) -> h_T`; keeps its forward's records for the backward.
#[derive(Debug, Clone)]
struct LstmSequence {
    hidden: usize,
    record: SharedRecord,
}

/// `(X, W, ḡ) -> ∂⟨ḡ, h_T⟩/∂W`, with the forward's records if it has them.
#[derive(Debug, Clone)]
struct LstmSequenceBackward {
    hidden: usize,
    record: Option<Arc<dyn Any + Send + Sync>>,
}

macro_rules! for_float {
    ($s:expr, $body:ident, $($args:expr),*) => {
        match $s {
            CpuStorage::F32(_) => $body::<f32>($($args),*).map(|(v, shape)| (CpuStorage::F32(v), shape)),
            CpuStorage::F64(_) => $body::<f64>($($args),*).map(|(v, shape)| (CpuStorage::F64(v), shape)),
            _ => Err(candle_core::Error::Msg("lstm_sequence supports f32 and f64".into())),
        }
    };
}

fn run_forward<T: Real + candle_core::WithDType>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    hidden: usize,
    record: &SharedRecord,
) -> candle_core::Result<(Vec<T>, Shape)> {
    let d = Dims::of(l1, l2, hidden)?;
    let (out, recorded) = Record::compute(slice::<T>(s1, l1)?, slice::<T>(s2, l2)?, d)?;
    if let Ok(mut slot) = record.lock() {
        *slot = Some(Arc::new(recorded));
    }
    Ok((out, Shape::from((d.batch, hidden))))
}

fn run_backward<T: Real + candle_core::WithDType>(
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    (s3, l3): (&CpuStorage, &Layout),
    hidden: usize,
    record: Option<&Arc<dyn Any + Send + Sync>>,
) -> candle_core::Result<(Vec<T>, Shape)> {
    let d = Dims::of(l1, l2, hidden)?;
    if l3.shape().dims2()? != (d.batch, hidden) {
        return Err(candle_core::Error::Msg("lstm_sequence backward: gradient shape mismatch".into()));
    }
    let dw = backward(slice::<T>(s1, l1)?, slice::<T>(s2, l2)?, slice::<T>(s3, l3)?, d, record)?;
    Ok((dw, Shape::from((4 * hidden, d.input + hidden))))
}

impl CustomOp2 for LstmSequence {
    fn name(&self) -> &'static str {
        "lstm_sequence"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        for_float!(s1, run_forward, s1, l1, s2, l2, self.hidden, &self.record)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let record = self.record.lock().ok().and_then(|slot| slot.clone());
        Ok((None, Some(x.apply_op3(w, &grad, LstmSequenceBackward { hidden: self.hidden, record })?)))
    }
}

impl CustomOp3 for LstmSequenceBackward {
    fn name(&self) -> &'static str {
        "lstm_sequence_backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        for_float!(s1, run_backward, (s1, l1), (s2, l2), (s3, l3), self.hidden, self.record.as_ref())
    }

    /// Second order (consensus optimisation), by hand: see [`second_order`].
    /// Its result is not differentiable again (no third derivatives).
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        w_hat: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gw, gg) = match w.dtype() {
            candle_core::DType::F32 => second_order_tensors::<f32>(x, w, g, w_hat, self.hidden, self.record.as_ref())?,
            candle_core::DType::F64 => second_order_tensors::<f64>(x, w, g, w_hat, self.hidden, self.record.as_ref())?,
            other => return Err(candle_core::Error::Msg(format!("lstm_sequence: unsupported dtype {other:?}"))),
        };
        Ok((None, Some(gw), Some(gg)))
    }
}

/// The recurrence unrolled into per-step candle ops (reference and second order).
pub fn unrolled(inputs: &Tensor, w_rows: &Tensor, hidden: usize) -> candle_core::Result<Tensor> {
    let (steps, batch, width) = inputs.dims3()?;
    let w = &w_rows.t()?;
    let w_input = w.narrow(0, 0, width)?;
    let mut h: Option<Tensor> = None;
    let mut c = Tensor::zeros((batch, hidden), inputs.dtype(), inputs.device())?;
    for t in 0..steps {
        let x = inputs.get(t)?;
        let gates = match &h {
            None => x.matmul(&w_input)?,
            Some(h) => Tensor::cat(&[&x, h], 1)?.matmul(w)?,
        };
        let y = lstm_cell(&Tensor::cat(&[&gates, &c], 1)?, hidden)?;
        h = Some(y.narrow(1, 0, hidden)?);
        c = y.narrow(1, hidden, hidden)?;
    }
    h.ok_or_else(|| candle_core::Error::Msg("LSTM over an empty window".into()))
}

/// The last hidden output of the LSTM over `inputs` (`[T, B, F + 1]`, data)
/// with combined weight `w` (`[F + 1 + H, 4H]`), as one graph node.
pub fn lstm_sequence(inputs: &Tensor, w: &Tensor, hidden: usize) -> candle_core::Result<Tensor> {
    inputs.contiguous()?.apply_op2(&w.contiguous()?, LstmSequence { hidden, record: SharedRecord::default() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use rand::{Rng, SeedableRng, rngs::StdRng};

    fn random(rng: &mut StdRng, shape: &[usize], scale: f64) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(-scale..scale)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn inputs(rng: &mut StdRng, t: usize, b: usize, f: usize) -> Tensor {
        let x = random(rng, &[t, b, f], 1.5);
        let ones = Tensor::ones((t, b, 1), DType::F64, &Device::Cpu).unwrap();
        Tensor::cat(&[&x, &ones], 2).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap()
    }

    /// Forward, first and second derivatives of the fused op equal those of the
    /// unrolled graph (which is itself checked against finite differences).
    #[test]
    fn fused_sequence_matches_the_unrolled_graph_to_second_order() {
        let mut rng = StdRng::seed_from_u64(21);
        let (t, b, f, h) = (4, 3, 2, 5);
        let x = inputs(&mut rng, t, b, f);
        let w0 = random(&mut rng, &[4 * h, f + 1 + h], 0.6);
        let cot = random(&mut rng, &[b, h], 1.0);
        let run = |fused: bool| {
            let w = Var::from_tensor(&w0).unwrap();
            let out = if fused { lstm_sequence(&x, w.as_tensor(), h) } else { unrolled(&x, w.as_tensor(), h) }.unwrap();
            // A loss whose incoming gradient depends on the output (second order matters).
            let loss = ((&out * &out).unwrap() * &cot).unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap().get(w.as_tensor()).cloned().unwrap();
            let reg = (g.sqr().unwrap().sum_all().unwrap() * 0.5).unwrap();
            let gg = reg.backward().unwrap().get(w.as_tensor()).cloned().unwrap();
            (out.detach(), g.detach(), gg.detach())
        };
        let (o1, g1, gg1) = run(true);
        let (o2, g2, gg2) = run(false);
        assert!(max_diff(&o1, &o2) < 1e-12, "forward");
        assert!(max_diff(&g1, &g2) < 1e-12, "first order");
        assert!(max_diff(&gg1, &gg2) < 1e-10, "second order");
    }

    #[test]
    fn f32_matches_f64() {
        let mut rng = StdRng::seed_from_u64(22);
        let (t, b, f, h) = (6, 4, 3, 8);
        let x = inputs(&mut rng, t, b, f);
        let w = random(&mut rng, &[4 * h, f + 1 + h], 0.5);
        let a = lstm_sequence(&x, &w, h).unwrap();
        let c = lstm_sequence(&x.to_dtype(DType::F32).unwrap(), &w.to_dtype(DType::F32).unwrap(), h).unwrap();
        assert!(max_diff(&a, &c.to_dtype(DType::F64).unwrap()) < 1e-5);
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let mut rng = StdRng::seed_from_u64(23);
        let x = inputs(&mut rng, 2, 2, 2);
        let w = random(&mut rng, &[8, 7], 0.5);
        assert!(lstm_sequence(&x, &w, 3).is_err());
    }
}
