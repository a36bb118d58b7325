//! Differentiable forward passes of the generator and discriminator, written
//! functionally over a parameter slice so the same code serves training (tracked
//! variables), gradient checks (perturbed copies) and reference inference.
//!
//! Inputs are time-major `[T, B, F + 1]` tensors whose last column is 1: the LSTM
//! bias is folded into its weight matrix, so each step is one matmul and no
//! broadcast add. The caller builds these inputs once per batch (they are data,
//! not tracked, so indexing a step costs nothing in backward).

use candle_core::{D, Tensor};

use super::lstm_op::lstm_sequence;

/// Parameters of the four LSTM tensors at the front of a network's slice.
const LSTM_TENSORS: usize = 4;

/// Runs the LSTM over `inputs` (`[T, B, in + 1]`, last column ones) and returns
/// the last hidden output `[B, H]`. `params` starts with
/// `weight_ih [4H, in], weight_hh [4H, H], bias_ih [4H], bias_hh [4H]`.
pub fn lstm_last_output(params: &[Tensor], inputs: &Tensor, hidden: usize) -> candle_core::Result<Tensor> {
    lstm_sequence(inputs, &combined_lstm_weight(params)?, hidden)
}

/// `[W_ih | b_ih + b_hh | W_hh]` (`[4H, in + 1 + H]`, PyTorch's row layout):
/// input columns, the bias column (matched by the inputs' ones column), then
/// the recurrent columns. No transposed copy: the fused op reads it through strides.
pub fn combined_lstm_weight(params: &[Tensor]) -> candle_core::Result<Tensor> {
    let (w_ih, w_hh, b_ih, b_hh) = (&params[0], &params[1], &params[2], &params[3]);
    let bias = (b_ih + b_hh)?.unsqueeze(1)?;
    Tensor::cat(&[w_ih, &bias, w_hh], 1)
}

/// Fully connected stack: `(weight, bias)` pairs, ReLU after all but the last.
pub fn mlp(params: &[Tensor], input: &Tensor) -> candle_core::Result<Tensor> {
    let layers = params.len() / 2;
    let mut x = input.clone();
    for k in 0..layers {
        let (w, b) = (&params[2 * k], &params[2 * k + 1]);
        x = x.matmul(&w.t()?)?.broadcast_add(b)?;
        if k + 1 < layers {
            x = x.relu()?;
        }
    }
    Ok(x)
}

/// Generator: `inputs` are `[T, B, S + Z + 1]` (normalised state, noise, one);
/// returns the normalised action `[B, A]`.
pub fn generator(params: &[Tensor], inputs: &Tensor, hidden: usize) -> candle_core::Result<Tensor> {
    let h = lstm_last_output(&params[..LSTM_TENSORS], inputs, hidden)?;
    mlp(&params[LSTM_TENSORS..], &h)
}

/// Discriminator encoding of the condition: `inputs` are `[T, B, S + 1]`.
pub fn discriminator_encode(params: &[Tensor], inputs: &Tensor, hidden: usize) -> candle_core::Result<Tensor> {
    lstm_last_output(&params[..LSTM_TENSORS], inputs, hidden)
}

/// Discriminator head: logit `[N]` for encodings `[N, H]` and actions `[N, A]`.
pub fn discriminator_head(params: &[Tensor], encoding: &Tensor, actions: &Tensor) -> candle_core::Result<Tensor> {
    let x = Tensor::cat(&[encoding, actions], D::Minus1)?;
    mlp(&params[LSTM_TENSORS..], &x)?.squeeze(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use rand::{Rng, SeedableRng, rngs::StdRng};

    /// The fused LSTM agrees with candle-nn's LSTM on the same weights.
    #[test]
    fn lstm_matches_candle_nn() -> candle_core::Result<()> {
        use candle_nn::rnn::{LSTMConfig, RNN};
        let (t, b, inp, h) = (5, 3, 4, 6);
        let mut rng = StdRng::seed_from_u64(11);
        let mut rand_t = |shape: &[usize]| {
            let n: usize = shape.iter().product();
            let v: Vec<f64> = (0..n).map(|_| rng.random_range(-0.5..0.5)).collect();
            Tensor::from_vec(v, shape, &Device::Cpu)
        };
        let params = vec![rand_t(&[4 * h, inp])?, rand_t(&[4 * h, h])?, rand_t(&[4 * h])?, rand_t(&[4 * h])?];
        let x = rand_t(&[t, b, inp])?;
        let ones = Tensor::ones((t, b, 1), DType::F64, &Device::Cpu)?;
        let ours = lstm_last_output(&params, &Tensor::cat(&[&x, &ones], 2)?, h)?;

        let vm = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
        let lstm = candle_nn::rnn::lstm(inp, h, LSTMConfig::default(), vb.pp("lstm"))?;
        {
            let data = vm.data().lock().map_err(|_| candle_core::Error::Msg("lock".into()))?;
            for (name, p) in ["weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"].iter().zip(&params) {
                data.get(&format!("lstm.{name}")).ok_or_else(|| candle_core::Error::Msg("missing".into()))?.set(p)?;
            }
        }
        let states = lstm.seq(&x.transpose(0, 1)?.contiguous()?)?;
        let theirs = &states.last().ok_or_else(|| candle_core::Error::Msg("empty".into()))?.h;
        let diff = (ours - theirs)?.abs()?.max_all()?.to_scalar::<f64>()?;
        assert!(diff < 1e-12, "max diff {diff}");
        Ok(())
    }
}
