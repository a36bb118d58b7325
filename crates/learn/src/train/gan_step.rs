//! One simultaneous GAN update direction, plain or with consensus optimisation.
//!
//! Losses (non-saturating, in the stable softplus form):
//! `L_D = mean softplus(-D(real)) + mean softplus(D(fake))`,
//! `L_G = mean softplus(-D(fake))`.
//!
//! Consensus optimisation (Mescheder et al. 2017): with `v = (∇_φ L_D, ∇_θ L_G)`
//! and `R = ½‖v‖²`, each player descends its own loss plus `γ R`; the update
//! direction is `v + γ ∇R` (the paper's `x ← x + α(I − γHᵀ)v` written for
//! minimisation). `∇R` is computed exactly by double backprop; `v` is built with
//! the fake samples *not* detached in `L_D`, so `∇_θ R` sees how the generator
//! moves the discriminator's gradient. With `γ = 0` a single backward of
//! `L_D(φ; fake detached) + L_G(θ; D detached)` gives `v` and no second-order
//! graph is built.

use candle_core::{DType, Tensor, Var};

use crate::nn::gan;
use crate::nn::params::ParamSet;

/// A training batch, already normalised and laid out for the networks.
#[derive(Debug, Clone)]
pub struct GanBatch {
    /// Generator inputs `[T, B, S + Z + 1]` (state, noise, one).
    pub gen_inputs: Tensor,
    /// Discriminator inputs `[T, B, S + 1]` (state, one).
    pub disc_inputs: Tensor,
    /// Real next actions `[B, A]`.
    pub real_actions: Tensor,
}

/// Update directions of both players plus diagnostics.
#[derive(Debug, Clone)]
pub struct Directions {
    /// Discriminator loss at the current point.
    pub loss_d: f64,
    /// Generator loss at the current point.
    pub loss_g: f64,
    /// `‖v‖²`, the squared norm of the simultaneous gradient.
    pub grad_norm_sq: f64,
    /// Discriminator direction, parameter order, detached.
    pub discriminator: Vec<Tensor>,
    /// Generator direction, parameter order, detached.
    pub generator: Vec<Tensor>,
}

/// The pieces of a consensus step, kept apart for tests and diagnostics.
#[derive(Debug, Clone)]
pub struct ConsensusTerms {
    /// Losses `(L_D, L_G)`.
    pub losses: (f64, f64),
    /// `∇_φ L_D`, detached.
    pub v_disc: Vec<Tensor>,
    /// `∇_θ L_G`, detached.
    pub v_gen: Vec<Tensor>,
    /// `∇_φ R`, detached.
    pub h_disc: Vec<Tensor>,
    /// `∇_θ R`, detached.
    pub h_gen: Vec<Tensor>,
}

/// `softplus(x) = max(x, 0) + log(1 + e^{-|x|})`, finite for any finite logit.
pub fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

fn losses(d_real: &Tensor, d_fake_for_d: &Tensor, d_fake_for_g: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
    let loss_d = (softplus(&d_real.neg()?)?.mean_all()? + softplus(d_fake_for_d)?.mean_all()?)?;
    let loss_g = softplus(&d_fake_for_g.neg()?)?.mean_all()?;
    Ok((loss_d, loss_g))
}

fn grads_of(store: &candle_core::backprop::GradStore, vars: &[Var]) -> candle_core::Result<Vec<Tensor>> {
    vars.iter()
        .map(|v| match store.get(v.as_tensor()) {
            Some(g) => Ok(g.clone()),
            // A parameter the loss does not reach has zero gradient.
            None => v.as_tensor().zeros_like(),
        })
        .collect()
}

fn sum_sq(ts: &[Tensor]) -> candle_core::Result<Tensor> {
    let parts = ts.iter().map(|t| t.sqr()?.sum_all()).collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::stack(&parts, 0)?.sum_all()
}

fn scalar(t: &Tensor) -> candle_core::Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

fn detach_all(ts: &[Tensor]) -> Vec<Tensor> {
    ts.iter().map(|t| t.detach()).collect()
}

/// Plain simultaneous gradients `v` (one backward, no second-order graph).
pub fn simultaneous_gradients(
    generator: &ParamSet,
    discriminator: &ParamSet,
    batch: &GanBatch,
    hidden: usize,
) -> candle_core::Result<Directions> {
    let fake = gan::generator(&generator.tensors(), &batch.gen_inputs, hidden)?;
    let disc_params = discriminator.tensors();
    let enc = gan::discriminator_encode(&disc_params, &batch.disc_inputs, hidden)?;
    let b = batch.real_actions.dim(0)?;
    // D's loss on detached fakes, G's loss through a detached copy of D: one
    // backward of their sum yields exactly (∇_φ L_D, ∇_θ L_G).
    let logits_d = gan::discriminator_head(
        &disc_params,
        &Tensor::cat(&[&enc, &enc], 0)?,
        &Tensor::cat(&[&batch.real_actions, &fake.detach()], 0)?,
    )?;
    let logits_g = gan::discriminator_head(&discriminator.detached(), &enc.detach(), &fake)?;
    let (loss_d, loss_g) = losses(&logits_d.narrow(0, 0, b)?, &logits_d.narrow(0, b, b)?, &logits_g)?;
    let store = (&loss_d + &loss_g)?.backward()?;
    let v_disc = detach_all(&grads_of(&store, &discriminator.vars)?);
    let v_gen = detach_all(&grads_of(&store, &generator.vars)?);
    let grad_norm_sq = scalar(&sum_sq(&v_disc)?)? + scalar(&sum_sq(&v_gen)?)?;
    Ok(Directions {
        loss_d: scalar(&loss_d)?,
        loss_g: scalar(&loss_g)?,
        grad_norm_sq,
        discriminator: v_disc,
        generator: v_gen,
    })
}

/// `v` and `∇R` by double backprop. Needs `CANDLE_GRAD_DO_NOT_DETACH=1` in the
/// environment before this thread's first backward (see [`super::selftest`]).
pub fn consensus_terms(
    generator: &ParamSet,
    discriminator: &ParamSet,
    batch: &GanBatch,
    hidden: usize,
) -> candle_core::Result<ConsensusTerms> {
    let fake = gan::generator(&generator.tensors(), &batch.gen_inputs, hidden)?;
    let disc_params = discriminator.tensors();
    let enc = gan::discriminator_encode(&disc_params, &batch.disc_inputs, hidden)?;
    let b = batch.real_actions.dim(0)?;
    let logits = gan::discriminator_head(
        &disc_params,
        &Tensor::cat(&[&enc, &enc], 0)?,
        &Tensor::cat(&[&batch.real_actions, &fake], 0)?,
    )?;
    let d_fake = logits.narrow(0, b, b)?;
    let (loss_d, loss_g) = losses(&logits.narrow(0, 0, b)?, &d_fake, &d_fake)?;
    let v_disc = grads_of(&loss_d.backward()?, &discriminator.vars)?;
    let v_gen = grads_of(&loss_g.backward()?, &generator.vars)?;
    let reg = ((sum_sq(&v_disc)? + sum_sq(&v_gen)?)? * 0.5)?;
    let store = reg.backward()?;
    Ok(ConsensusTerms {
        losses: (scalar(&loss_d)?, scalar(&loss_g)?),
        h_disc: detach_all(&grads_of(&store, &discriminator.vars)?),
        h_gen: detach_all(&grads_of(&store, &generator.vars)?),
        v_disc: detach_all(&v_disc),
        v_gen: detach_all(&v_gen),
    })
}

/// [`consensus_terms`] computed with two fewer first-order network passes.
///
/// The straightforward version backpropagates `L_D` into the generator and
/// `L_G` into the discriminator's LSTM only to throw those gradients away.
/// Here `L_D` sees the fake actions and `L_G` sees the encoding and D's head
/// through detached leaf copies, so one backward of `L_D + L_G` yields exactly
/// `v`. The double backward then stops at those leaves; the missing chain-rule
/// terms `Jᵀq` through the generator and the discriminator's LSTM are added
/// by one more first-order backward of `Σ fake·q_fake + Σ enc·q_enc`.
pub fn consensus_terms_split(
    generator: &ParamSet,
    discriminator: &ParamSet,
    batch: &GanBatch,
    hidden: usize,
) -> candle_core::Result<ConsensusTerms> {
    const LSTM_TENSORS: usize = 4;
    let fake = gan::generator(&generator.tensors(), &batch.gen_inputs, hidden)?;
    let disc_params = discriminator.tensors();
    let enc = gan::discriminator_encode(&disc_params, &batch.disc_inputs, hidden)?;
    let b = batch.real_actions.dim(0)?;
    let fake_leaf = Var::from_tensor(&fake.detach())?;
    let enc_leaf = Var::from_tensor(&enc.detach())?;
    let head_copies = disc_params[LSTM_TENSORS..]
        .iter()
        .map(|t| Var::from_tensor(&t.detach()))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let logits_d = gan::discriminator_head(
        &disc_params,
        &Tensor::cat(&[&enc, &enc], 0)?,
        &Tensor::cat(&[&batch.real_actions, fake_leaf.as_tensor()], 0)?,
    )?;
    let copied_params: Vec<Tensor> =
        disc_params[..LSTM_TENSORS].iter().cloned().chain(head_copies.iter().map(|v| v.as_tensor().clone())).collect();
    let logits_g = gan::discriminator_head(&copied_params, enc_leaf.as_tensor(), &fake)?;
    let (loss_d, loss_g) = losses(&logits_d.narrow(0, 0, b)?, &logits_d.narrow(0, b, b)?, &logits_g)?;
    let store = (&loss_d + &loss_g)?.backward()?;
    let v_disc = grads_of(&store, &discriminator.vars)?;
    let v_gen = grads_of(&store, &generator.vars)?;
    let reg = ((sum_sq(&v_disc)? + sum_sq(&v_gen)?)? * 0.5)?;
    let store2 = reg.backward()?;
    let mut h_disc = detach_all(&grads_of(&store2, &discriminator.vars)?);
    let mut h_gen = detach_all(&grads_of(&store2, &generator.vars)?);
    let q_fake = grads_of(&store2, std::slice::from_ref(&fake_leaf))?.remove(0).detach();
    let q_enc = grads_of(&store2, std::slice::from_ref(&enc_leaf))?.remove(0).detach();
    for (h, q) in h_disc[LSTM_TENSORS..].iter_mut().zip(grads_of(&store2, &head_copies)?) {
        *h = (&*h + q.detach())?;
    }
    let chain = ((&fake * &q_fake)?.sum_all()? + (&enc * &q_enc)?.sum_all()?)?;
    let store3 = chain.backward()?;
    for (h, extra) in h_gen.iter_mut().zip(grads_of(&store3, &generator.vars)?) {
        *h = (&*h + extra.detach())?;
    }
    for (h, extra) in h_disc.iter_mut().zip(grads_of(&store3, &discriminator.vars)?) {
        *h = (&*h + extra.detach())?;
    }
    Ok(ConsensusTerms {
        losses: (scalar(&loss_d)?, scalar(&loss_g)?),
        h_disc,
        h_gen,
        v_disc: detach_all(&v_disc),
        v_gen: detach_all(&v_gen),
    })
}

/// Update directions for both players: `v` when `gamma == 0`, `v + γ∇R` otherwise.
pub fn directions(
    generator: &ParamSet,
    discriminator: &ParamSet,
    batch: &GanBatch,
    hidden: usize,
    gamma: f64,
) -> candle_core::Result<Directions> {
    if gamma == 0.0 {
        return simultaneous_gradients(generator, discriminator, batch, hidden);
    }
    let t = consensus_terms_split(generator, discriminator, batch, hidden)?;
    let combine = |v: &[Tensor], h: &[Tensor]| -> candle_core::Result<Vec<Tensor>> {
        v.iter().zip(h).map(|(v, h)| v + (h * gamma)?).collect()
    };
    let grad_norm_sq = scalar(&sum_sq(&t.v_disc)?)? + scalar(&sum_sq(&t.v_gen)?)?;
    Ok(Directions {
        loss_d: t.losses.0,
        loss_g: t.losses.1,
        grad_norm_sq,
        discriminator: combine(&t.v_disc, &t.h_disc)?,
        generator: combine(&t.v_gen, &t.h_gen)?,
    })
}

/// The variety loss of `batch` and its gradient w.r.t. the generator (see
/// `trainer::VarietyLoss`): `noise` is `[T, K B, Z]`, row `k B + i` the `k`-th
/// draw of example `i`; `L_V = (1 / (B A)) Σ_i min_k ‖G(h_i, z_ik) − a_i‖²`
/// in normalised units. The minimising draw is found on the values and held
/// fixed (a constant mask), so the gradient is that of the chosen draws'
/// squared errors.
pub fn variety_gradient(
    generator: &ParamSet,
    batch: &GanBatch,
    hidden: usize,
    noise: &Tensor,
) -> candle_core::Result<(f64, Vec<Tensor>)> {
    let (t, b, width) = batch.gen_inputs.dims3()?;
    let (_, kb, z) = noise.dims3()?;
    let a = batch.real_actions.dim(1)?;
    if b == 0 || kb % b != 0 || width < z + 1 {
        return Err(candle_core::Error::Msg(format!("variety noise {kb} x {z} does not fit a batch of {b}")));
    }
    let k = kb / b;
    let states = batch.gen_inputs.narrow(2, 0, width - z - 1)?;
    let states = Tensor::cat(&vec![&states; k], 1)?;
    let ones = Tensor::ones((t, kb, 1), batch.gen_inputs.dtype(), batch.gen_inputs.device())?;
    let inputs = Tensor::cat(&[&states, &noise.to_dtype(batch.gen_inputs.dtype())?, &ones], 2)?;
    let fake = gan::generator(&generator.tensors(), &inputs, hidden)?;
    let real = Tensor::cat(&vec![&batch.real_actions; k], 0)?;
    let errors = (fake - real)?.sqr()?.sum_keepdim(1)?;
    let values = errors.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
    let mut mask = vec![0.0f32; kb];
    for i in 0..b {
        let best = (0..k).min_by(|&x, &y| values[x * b + i].total_cmp(&values[y * b + i])).unwrap_or(0);
        mask[best * b + i] = 1.0;
    }
    let mask = Tensor::from_vec(mask, (kb, 1), errors.device())?.to_dtype(errors.dtype())?;
    let loss = ((errors * mask)?.sum_all()? / (b * a) as f64)?;
    let grads = detach_all(&grads_of(&loss.backward()?, &generator.vars)?);
    Ok((scalar(&loss)?, grads))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::Device;
    use gantrack_core::config::ModelConfig;
    use gantrack_core::model::params::Network;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    /// A small random G/D pair and batch in the given dtype.
    pub(crate) fn tiny_problem(dtype: DType, seed: u64) -> (ModelConfig, ParamSet, ParamSet, GanBatch) {
        let config = ModelConfig {
            state_dim: 2,
            action_dim: 2,
            noise_dim: 3,
            history_len: 4,
            lstm_hidden: 6,
            fc_width: 5,
            fc_layers: 3,
            ..ModelConfig::toy()
        };
        let mut rng = StdRng::seed_from_u64(seed);
        let generator = ParamSet::init(&config, Network::Generator, dtype, &mut rng).unwrap();
        let discriminator = ParamSet::init(&config, Network::Discriminator, dtype, &mut rng).unwrap();
        let (t, b) = (config.history_len, 5);
        let mut data = |width: usize| {
            let v: Vec<f64> = (0..t * b * width)
                .map(|i| if i % width == width - 1 { 1.0 } else { rng.random_range(-1.5..1.5) })
                .collect();
            Tensor::from_vec(v, (t, b, width), &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
        };
        let gen_inputs = data(config.generator_input_dim() + 1);
        let disc_inputs = data(config.state_dim + 1);
        let real: Vec<f64> = (0..b * config.action_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let real_actions =
            Tensor::from_vec(real, (b, config.action_dim), &Device::Cpu).unwrap().to_dtype(dtype).unwrap();
        (config, generator, discriminator, GanBatch { gen_inputs, disc_inputs, real_actions })
    }

    /// `R(x) = ½‖v(x)‖²` from first-order gradients only.
    fn reg_value(generator: &ParamSet, discriminator: &ParamSet, batch: &GanBatch, hidden: usize) -> f64 {
        simultaneous_gradients(generator, discriminator, batch, hidden).unwrap().grad_norm_sq * 0.5
    }

    fn shifted(set: &ParamSet, dir: &[Tensor], eps: f64) -> ParamSet {
        let ts: Vec<Tensor> = set.tensors().iter().zip(dir).map(|(p, d)| (p + (d * eps).unwrap()).unwrap()).collect();
        ParamSet::from_tensors(set.specs.clone(), &ts).unwrap()
    }

    fn dot(a: &[Tensor], b: &[Tensor]) -> f64 {
        a.iter().zip(b).map(|(x, y)| (x * y).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()).sum()
    }

    /// Relative error of the double-backprop `∇R` against an f64 central finite
    /// difference of `R` along a random direction (ε = 1e-7: larger steps cross
    /// ReLU kinks).
    pub(crate) fn consensus_gradient_relative_error(seed: u64) -> f64 {
        let (config, generator, discriminator, batch) = tiny_problem(DType::F64, seed);
        let h = config.lstm_hidden;
        let terms = consensus_terms(&generator, &discriminator, &batch, h).unwrap();
        let split = consensus_terms_split(&generator, &discriminator, &batch, h).unwrap();
        let mut rng = StdRng::seed_from_u64(seed + 100);
        let mut random_like = |ts: &[Tensor]| -> Vec<Tensor> {
            ts.iter()
                .map(|t| {
                    let n = t.elem_count();
                    let v: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
                    Tensor::from_vec(v, t.shape(), &Device::Cpu).unwrap()
                })
                .collect()
        };
        let u_gen = random_like(&generator.tensors());
        let u_disc = random_like(&discriminator.tensors());
        let eps = 1e-7;
        let plus = reg_value(&shifted(&generator, &u_gen, eps), &shifted(&discriminator, &u_disc, eps), &batch, h);
        let minus = reg_value(&shifted(&generator, &u_gen, -eps), &shifted(&discriminator, &u_disc, -eps), &batch, h);
        let fd = (plus - minus) / (2.0 * eps);
        // Both the straightforward and the split computation (which training uses).
        let analytic = dot(&terms.h_gen, &u_gen) + dot(&terms.h_disc, &u_disc);
        let analytic_split = dot(&split.h_gen, &u_gen) + dot(&split.h_disc, &u_disc);
        ((fd - analytic) / analytic).abs().max(((fd - analytic_split) / analytic_split).abs())
    }

    #[test]
    fn consensus_gradient_matches_f64_finite_differences() {
        for seed in [1, 2, 3] {
            let err = consensus_gradient_relative_error(seed);
            println!("seed {seed}: relative error of the double-backprop gradient of R vs f64 FD: {err:.2e}");
            assert!(err <= 1e-6, "seed {seed}: relative error {err:e}");
        }
    }

    #[test]
    fn split_consensus_equals_the_straightforward_one() {
        for seed in [5, 6] {
            let (config, generator, discriminator, batch) = tiny_problem(DType::F64, seed);
            let a = consensus_terms(&generator, &discriminator, &batch, config.lstm_hidden).unwrap();
            let b = consensus_terms_split(&generator, &discriminator, &batch, config.lstm_hidden).unwrap();
            let pairs = a
                .h_gen
                .iter()
                .chain(&a.h_disc)
                .chain(&a.v_gen)
                .chain(&a.v_disc)
                .zip(b.h_gen.iter().chain(&b.h_disc).chain(&b.v_gen).chain(&b.v_disc));
            for (x, y) in pairs {
                let diff = (x - y).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
                let scale = x.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap().max(1e-12);
                assert!(diff <= 1e-10 * scale, "seed {seed}: differ by {diff} (scale {scale})");
            }
        }
    }

    #[test]
    fn plain_and_consensus_agree_on_first_order_terms() {
        let (config, generator, discriminator, batch) = tiny_problem(DType::F64, 9);
        let plain = simultaneous_gradients(&generator, &discriminator, &batch, config.lstm_hidden).unwrap();
        let terms = consensus_terms(&generator, &discriminator, &batch, config.lstm_hidden).unwrap();
        assert!((plain.loss_d - terms.losses.0).abs() < 1e-12);
        for (a, b) in plain.generator.iter().chain(&plain.discriminator).zip(terms.v_gen.iter().chain(&terms.v_disc)) {
            let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
            assert!(diff < 1e-12, "first-order gradients differ by {diff}");
        }
    }

    #[test]
    fn f32_double_backprop_is_close_to_f64() {
        let (config, gen64, disc64, batch64) = tiny_problem(DType::F64, 4);
        let (_, gen32, disc32, batch32) = tiny_problem(DType::F32, 4);
        let t64 = consensus_terms(&gen64, &disc64, &batch64, config.lstm_hidden).unwrap();
        let t32 = consensus_terms(&gen32, &disc32, &batch32, config.lstm_hidden).unwrap();
        let flat = |ts: &[Tensor]| -> Vec<f64> {
            ts.iter()
                .flat_map(|t| t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap())
                .collect()
        };
        let (a, b) = (flat(&t64.h_gen), flat(&t32.h_gen));
        let num: f64 = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        let den: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!(num / den < 1e-4, "f32 vs f64 relative difference {}", num / den);
    }

    #[test]
    fn softplus_is_finite_for_saturated_logits() {
        let x = Tensor::new(&[-1e4f32, -30.0, 0.0, 30.0, 1e4], &Device::Cpu).unwrap();
        let y = softplus(&x).unwrap().to_vec1::<f32>().unwrap();
        assert!(y.iter().all(|v| v.is_finite()));
        assert!((y[2] - std::f32::consts::LN_2).abs() < 1e-6);
        assert!((y[4] - 1e4).abs() < 1e-2);
    }

    /// The variety gradient is the gradient of the chosen draws' squared
    /// error: compared with a finite difference of that loss along a random
    /// direction (the minimising draws do not change for a tiny step).
    #[test]
    fn variety_gradient_matches_a_finite_difference() {
        let (config, generator, _, batch) = tiny_problem(DType::F64, 11);
        let (t, b, _) = batch.gen_inputs.dims3().unwrap();
        let k = 3;
        let mut rng = StdRng::seed_from_u64(4);
        let noise: Vec<f64> = (0..t * k * b * config.noise_dim).map(|_| rng.random::<f64>() - 0.5).collect();
        let noise = Tensor::from_vec(noise, (t, k * b, config.noise_dim), &Device::Cpu).unwrap();
        let (loss, grads) = variety_gradient(&generator, &batch, config.lstm_hidden, &noise).unwrap();
        assert!(loss > 0.0);
        let dirs: Vec<Tensor> = generator.vars.iter().map(|v| v.as_tensor().randn_like(0.0, 1.0).unwrap()).collect();
        let eps = 1e-6;
        let shifted = |sign: f64| {
            let moved: Vec<Tensor> = generator
                .vars
                .iter()
                .zip(&dirs)
                .map(|(v, d)| (v.as_tensor() + (d * (sign * eps)).unwrap()).unwrap())
                .collect();
            let g = ParamSet::from_tensors(generator.specs.clone(), &moved).unwrap();
            variety_gradient(&g, &batch, config.lstm_hidden, &noise).unwrap().0
        };
        let numeric = (shifted(1.0) - shifted(-1.0)) / (2.0 * eps);
        let analytic: f64 =
            grads.iter().zip(&dirs).map(|(g, d)| scalar(&(g * d).unwrap().sum_all().unwrap()).unwrap()).sum();
        assert!((numeric - analytic).abs() < 1e-6 * (1.0 + analytic.abs()), "{numeric} vs {analytic}");
    }
}
