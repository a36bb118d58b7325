//! The fused LSTM cell as candle custom ops, differentiable twice.
//!
//! `lstm_cell(P) -> Y` is one graph node instead of the dozen a composed cell
//! needs (chunk, three sigmoids, two tanh, products, sums). Its backward is
//! another custom op whose own backward is a third one, so a gradient computed
//! through the cell can itself be differentiated (consensus optimisation).
//! Third derivatives are not supported (the last op has no backward).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};

use gantrack_infer::kernels::{Real, cell_backward, cell_backward_vjp, cell_forward};

fn contiguous_slice<'a, T: candle_core::WithDType>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &'static str,
) -> candle_core::Result<&'a [T]> {
    let data = storage.as_slice::<T>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => Err(candle_core::Error::RequiresContiguous { op }),
    }
}

fn rows_cols(layout: &Layout, width: usize, op: &'static str) -> candle_core::Result<usize> {
    let (rows, cols) = layout.shape().dims2()?;
    if cols != width {
        return Err(candle_core::Error::Msg(format!("{op}: expected {width} columns, got {cols}")));
    }
    Ok(rows)
}

/// Forward cell: `P [B, 5H] -> Y = [h | c] [B, 2H]`.
#[derive(Debug, Clone, Copy)]
struct LstmCell {
    hidden: usize,
}

/// Backward cell: `(P [B, 5H], GY [B, 2H]) -> GP [B, 5H]`.
#[derive(Debug, Clone, Copy)]
struct LstmCellBackward {
    hidden: usize,
}

/// Backward of the backward: `(P, GY, W [B, 5H]) -> [dP | dGY] [B, 7H]`.
#[derive(Debug, Clone, Copy)]
struct LstmCellBackwardVjp {
    hidden: usize,
}

fn run1<T: Real + candle_core::WithDType>(
    s: &CpuStorage,
    l: &Layout,
    h: usize,
) -> candle_core::Result<(Vec<T>, usize)> {
    let rows = rows_cols(l, 5 * h, "lstm_cell")?;
    let p = contiguous_slice::<T>(s, l, "lstm_cell")?;
    let mut y = vec![T::ZERO; rows * 2 * h];
    cell_forward(p, &mut y, h);
    Ok((y, rows))
}

impl CustomOp1 for LstmCell {
    fn name(&self) -> &'static str {
        "lstm_cell"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let h = self.hidden;
        match s {
            CpuStorage::F32(_) => {
                let (y, rows) = run1::<f32>(s, l, h)?;
                Ok((CpuStorage::F32(y), Shape::from((rows, 2 * h))))
            }
            CpuStorage::F64(_) => {
                let (y, rows) = run1::<f64>(s, l, h)?;
                Ok((CpuStorage::F64(y), Shape::from((rows, 2 * h))))
            }
            _ => Err(candle_core::Error::Msg("lstm_cell supports f32 and f64 only".into())),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let grad = grad_res.contiguous()?;
        Ok(Some(arg.apply_op2(&grad, LstmCellBackward { hidden: self.hidden })?))
    }
}

fn run2<T: Real + candle_core::WithDType>(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    h: usize,
) -> candle_core::Result<(Vec<T>, usize)> {
    let rows = rows_cols(l1, 5 * h, "lstm_cell_backward")?;
    if rows_cols(l2, 2 * h, "lstm_cell_backward")? != rows {
        return Err(candle_core::Error::Msg("lstm_cell_backward: row mismatch".into()));
    }
    let p = contiguous_slice::<T>(s1, l1, "lstm_cell_backward")?;
    let gy = contiguous_slice::<T>(s2, l2, "lstm_cell_backward")?;
    let mut gp = vec![T::ZERO; rows * 5 * h];
    cell_backward(p, gy, &mut gp, h);
    Ok((gp, rows))
}

impl CustomOp2 for LstmCellBackward {
    fn name(&self) -> &'static str {
        "lstm_cell_backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let h = self.hidden;
        match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                let (gp, rows) = run2::<f32>(s1, l1, s2, l2, h)?;
                Ok((CpuStorage::F32(gp), Shape::from((rows, 5 * h))))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                let (gp, rows) = run2::<f64>(s1, l1, s2, l2, h)?;
                Ok((CpuStorage::F64(gp), Shape::from((rows, 5 * h))))
            }
            _ => Err(candle_core::Error::Msg("lstm_cell_backward: f32 or f64, same dtype".into())),
        }
    }

    fn bwd(
        &self,
        arg1: &Tensor,
        arg2: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let h = self.hidden;
        let grad = grad_res.contiguous()?;
        let out = arg1.apply_op3_no_bwd(arg2, &grad, &LstmCellBackwardVjp { hidden: h })?;
        Ok((Some(out.narrow(1, 0, 5 * h)?), Some(out.narrow(1, 5 * h, 2 * h)?)))
    }
}

type Run3Out<T> = (Vec<T>, usize);

fn run3<T: Real + candle_core::WithDType>(
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    (s3, l3): (&CpuStorage, &Layout),
    h: usize,
) -> candle_core::Result<Run3Out<T>> {
    let op = "lstm_cell_backward_vjp";
    let rows = rows_cols(l1, 5 * h, op)?;
    if rows_cols(l2, 2 * h, op)? != rows || rows_cols(l3, 5 * h, op)? != rows {
        return Err(candle_core::Error::Msg(format!("{op}: row mismatch")));
    }
    let p = contiguous_slice::<T>(s1, l1, op)?;
    let gy = contiguous_slice::<T>(s2, l2, op)?;
    let w = contiguous_slice::<T>(s3, l3, op)?;
    let mut out = vec![T::ZERO; rows * 7 * h];
    cell_backward_vjp(p, gy, w, &mut out, h);
    Ok((out, rows))
}

impl CustomOp3 for LstmCellBackwardVjp {
    fn name(&self) -> &'static str {
        "lstm_cell_backward_vjp"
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
        let h = self.hidden;
        match (s1, s2, s3) {
            (CpuStorage::F32(_), CpuStorage::F32(_), CpuStorage::F32(_)) => {
                let (out, rows) = run3::<f32>((s1, l1), (s2, l2), (s3, l3), h)?;
                Ok((CpuStorage::F32(out), Shape::from((rows, 7 * h))))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_), CpuStorage::F64(_)) => {
                let (out, rows) = run3::<f64>((s1, l1), (s2, l2), (s3, l3), h)?;
                Ok((CpuStorage::F64(out), Shape::from((rows, 7 * h))))
            }
            _ => Err(candle_core::Error::Msg("lstm_cell_backward_vjp: f32 or f64, same dtype".into())),
        }
    }
}

/// Applies the fused LSTM cell to the packed gates and previous cell state
/// `P = [a_i | a_f | a_g | a_o | c_prev]` (`[B, 5H]`), giving `[h | c]` (`[B, 2H]`).
pub fn lstm_cell(packed: &Tensor, hidden: usize) -> candle_core::Result<Tensor> {
    packed.contiguous()?.apply_op1(LstmCell { hidden })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng, rngs::StdRng};

    fn composed_cell(p: &Tensor, h: usize) -> candle_core::Result<Tensor> {
        let a_i = p.narrow(1, 0, h)?;
        let a_f = p.narrow(1, h, h)?;
        let a_g = p.narrow(1, 2 * h, h)?;
        let a_o = p.narrow(1, 3 * h, h)?;
        let cp = p.narrow(1, 4 * h, h)?;
        let sig = |x: &Tensor| candle_nn::ops::sigmoid(x);
        let c = ((sig(&a_f)? * cp)? + (sig(&a_i)? * a_g.tanh()?)?)?;
        let hh = (sig(&a_o)? * c.tanh()?)?;
        Tensor::cat(&[hh, c], 1)
    }

    /// First and second derivatives of a scalar of the fused cell equal those of
    /// the cell composed from candle's own ops (needs CANDLE_GRAD_DO_NOT_DETACH=1,
    /// which .cargo/config.toml sets).
    #[test]
    fn fused_cell_matches_composed_cell_to_second_order() -> candle_core::Result<()> {
        let mut rng = StdRng::seed_from_u64(7);
        let (rows, h) = (3, 4);
        let data: Vec<f64> = (0..rows * 5 * h).map(|_| rng.random_range(-2.0..2.0)).collect();
        let weights: Vec<f64> = (0..rows * 2 * h).map(|_| rng.random_range(-1.0..1.0)).collect();
        let dev = Device::Cpu;
        let w = Tensor::from_vec(weights, (rows, 2 * h), &dev)?;
        let run = |fused: bool| -> candle_core::Result<(Vec<f64>, Vec<f64>)> {
            let p = Var::from_tensor(&Tensor::from_vec(data.clone(), (rows, 5 * h), &dev)?)?;
            let y = if fused { lstm_cell(p.as_tensor(), h)? } else { composed_cell(p.as_tensor(), h)? };
            let loss = (y * &w)?.sum_all()?;
            let g = loss
                .backward()?
                .get(p.as_tensor())
                .cloned()
                .ok_or_else(|| candle_core::Error::Msg("no grad".into()))?;
            let r = (g.sqr()?.sum_all()? * 0.5)?;
            let gg =
                r.backward()?.get(p.as_tensor()).cloned().ok_or_else(|| candle_core::Error::Msg("no grad".into()))?;
            Ok((g.flatten_all()?.to_vec1()?, gg.flatten_all()?.to_vec1()?))
        };
        let (g_fused, gg_fused) = run(true)?;
        let (g_ref, gg_ref) = run(false)?;
        for (a, b) in g_fused.iter().zip(&g_ref) {
            assert!((a - b).abs() < 1e-12, "first order {a} vs {b}");
        }
        for (a, b) in gg_fused.iter().zip(&gg_ref) {
            assert!((a - b).abs() < 1e-12, "second order {a} vs {b}");
        }
        Ok(())
    }
}
