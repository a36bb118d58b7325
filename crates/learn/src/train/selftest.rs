//! Start-up self-test of candle's second derivatives.
//!
//! candle 0.11 computes exact double backprop only when the environment
//! variable `CANDLE_GRAD_DO_NOT_DETACH` is set before the calling thread's first
//! backward; without it the second derivative is silently wrong (off by 50-170 %,
//! never an error). The trainer therefore sets the variable at start-up and
//! refuses to run consensus optimisation unless this test passes on the
//! training thread.

use candle_core::{DType, Device, Tensor, Var};

/// The environment variable candle reads.
pub const DOUBLE_BACKPROP_FLAG: &str = "CANDLE_GRAD_DO_NOT_DETACH";

/// Why the self-test failed.
#[derive(Debug, thiserror::Error)]
pub enum SelfTestError {
    /// The second derivative came out wrong.
    #[error(
        "candle's second derivative is wrong (relative error {relative_error:.3e} on {case}); \
         is {DOUBLE_BACKPROP_FLAG}=1 set in the environment before the first backward of this thread?"
    )]
    WrongSecondDerivative {
        /// Which check failed.
        case: &'static str,
        /// Its relative error.
        relative_error: f64,
    },
    /// candle failed while running the check.
    #[error("self-test could not run: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Checks `∇(½‖∇f‖²)` for `f(x) = Σ x·x·x/3` against its closed form `2x³` and
/// for `f = Σ w·y·y`, `y = cell(p)`, against a finite difference. Both losses feed
/// an incoming gradient that depends on the input into a product or the fused
/// LSTM cell, which is exactly what candle gets wrong without the flag (a
/// constant incoming gradient, as in `Σ x³` via `powf`, would pass regardless).
pub fn check_double_backprop() -> Result<(), SelfTestError> {
    let dev = Device::Cpu;
    let values = [0.3f64, -1.2, 0.7, 1.9];
    let x = Var::from_tensor(&Tensor::new(&values, &dev)?)?;
    let xt = x.as_tensor();
    let f = ((xt * xt)?.mul(xt)?.sum_all()? / 3.0)?;
    let g = f.backward()?.get(x.as_tensor()).cloned().ok_or(candle_core::Error::Msg("no gradient".into()))?;
    let reg = (g.sqr()?.sum_all()? * 0.5)?;
    let h = reg.backward()?.get(x.as_tensor()).cloned().ok_or(candle_core::Error::Msg("no gradient".into()))?;
    let h = h.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    let mut worst: f64 = 0.0;
    for (hv, xv) in h.iter().zip(values) {
        let exact = 2.0 * xv * xv * xv;
        worst = worst.max((hv - exact).abs() / exact.abs().max(1e-12));
    }
    if worst > 1e-9 {
        return Err(SelfTestError::WrongSecondDerivative { case: "polynomial", relative_error: worst });
    }
    let cell_error = cell_second_derivative_error()?;
    if cell_error > 1e-6 {
        return Err(SelfTestError::WrongSecondDerivative { case: "fused LSTM cell", relative_error: cell_error });
    }
    Ok(())
}

/// Relative error of the directional derivative of `½‖∇f‖²` for `f = Σ w·y·y`, `y = cell(p)`,
/// against an f64 central difference of first-order gradients.
fn cell_second_derivative_error() -> candle_core::Result<f64> {
    use crate::nn::cell_op::lstm_cell;
    let dev = Device::Cpu;
    let hidden = 2;
    let p0: Vec<f64> = (0..10).map(|i| ((i as f64) * 0.37).sin() * 1.5).collect();
    let w = Tensor::new(&[0.5f64, -1.0, 0.8, 0.3], &dev)?.reshape((1, 4))?;
    let dir: Vec<f64> = (0..10).map(|i| ((i as f64) * 1.3).cos()).collect();
    let reg_and_grad = |p: &[f64], second: bool| -> candle_core::Result<(f64, Vec<f64>)> {
        let var = Var::from_tensor(&Tensor::from_vec(p.to_vec(), (1, 10), &dev)?)?;
        let y = lstm_cell(var.as_tensor(), hidden)?;
        let f = ((&y * &y)? * &w)?.sum_all()?;
        let g = f.backward()?.get(var.as_tensor()).cloned().ok_or(candle_core::Error::Msg("no gradient".into()))?;
        let reg = (g.sqr()?.sum_all()? * 0.5)?;
        let value = reg.to_scalar::<f64>()?;
        if !second {
            return Ok((value, Vec::new()));
        }
        let h = reg.backward()?.get(var.as_tensor()).cloned().ok_or(candle_core::Error::Msg("no gradient".into()))?;
        Ok((value, h.flatten_all()?.to_vec1::<f64>()?))
    };
    let (_, h) = reg_and_grad(&p0, true)?;
    let eps = 1e-6;
    let at = |s: f64| p0.iter().zip(&dir).map(|(p, d)| p + s * d).collect::<Vec<_>>();
    let fd = (reg_and_grad(&at(eps), false)?.0 - reg_and_grad(&at(-eps), false)?.0) / (2.0 * eps);
    let analytic: f64 = h.iter().zip(&dir).map(|(a, b)| a * b).sum();
    Ok(((fd - analytic) / analytic.abs().max(1e-12)).abs())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_with_the_flag() {
        // .cargo/config.toml sets the flag for every test process.
        check_double_backprop().unwrap();
    }

    /// Runs the self-test and the model-level consensus gradient check in a child
    /// process without the flag: both must detect the wrong second derivative.
    #[test]
    fn fails_without_the_flag() {
        const CHILD: &str = "GANTRACK_SELFTEST_CHILD";
        if std::env::var_os(CHILD).is_some() {
            let selftest_failed = check_double_backprop().is_err();
            let consensus_error = crate::train::gan_step::tests::consensus_gradient_relative_error(1);
            println!("child: selftest_failed={selftest_failed} consensus_relative_error={consensus_error:e}");
            let detected = selftest_failed && consensus_error > 1e-3;
            std::process::exit(if detected { 0 } else { 3 });
        }
        let exe = std::env::current_exe().unwrap();
        let out = std::process::Command::new(exe)
            .args(["--exact", "train::selftest::tests::fails_without_the_flag", "--nocapture", "--test-threads=1"])
            .env(CHILD, "1")
            .env_remove(DOUBLE_BACKPROP_FLAG)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "without the flag the wrong derivative went undetected:\n{stdout}");
        assert!(stdout.contains("selftest_failed=true"), "{stdout}");
    }
}
