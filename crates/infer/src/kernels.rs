//! Element-wise kernels of the LSTM cell, written once and used by both the
//! autograd ops ([`super::cell_op`]) and the graph-free inference path
//! ([`super::inference`]).
//!
//! The cell works on a packed row `P = [a_i | a_f | a_g | a_o | c_prev]` of width
//! `5H` (the four gate pre-activations in PyTorch order, then the previous cell
//! state) and produces `Y = [h | c]` of width `2H`:
//! `i = σ(a_i), f = σ(a_f), g = tanh(a_g), o = σ(a_o), c = f c_prev + i g, h = o tanh(c)`.
//!
//! Besides the forward map there is its vector-Jacobian product (first-order
//! backward) and the vector-Jacobian product of that backward (needed for the
//! second derivative of consensus optimisation). All three are hand-derived
//! and checked against finite differences in f64 in the tests.
//!
//! f32 uses a branch-free polynomial `exp` that the compiler vectorises: libm's
//! `expf`/`tanhf` cost 5-20 ns per call and dominated the cell. f64 (tests and
//! reference checks) uses the exact `exp`.

/// Scalar types the kernels run on.
pub trait Real:
    Copy
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
    + Send
    + Sync
    + 'static
{
    /// 0.
    const ZERO: Self;
    /// 1.
    const ONE: Self;
    /// 2.
    const TWO: Self;
    /// `e^x`, accurate to the type's needs.
    fn exp_fast(self) -> Self;
    /// Logistic sigmoid.
    #[inline(always)]
    fn sigmoid(self) -> Self {
        Self::ONE / (Self::ONE + (-self).exp_fast())
    }
    /// Hyperbolic tangent as `1 - 2 / (1 + e^{2x})` (saturates cleanly at ±1).
    #[inline(always)]
    fn tanh_fast(self) -> Self {
        Self::ONE - Self::TWO / (Self::ONE + (self + self).exp_fast())
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const TWO: Self = 2.0;
    #[inline(always)]
    fn exp_fast(self) -> Self {
        self.exp()
    }
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const TWO: Self = 2.0;
    #[inline(always)]
    fn exp_fast(self) -> Self {
        exp_f32(self)
    }
}

/// Branch-free `e^x` for f32 (Cody-Waite range reduction and the Cephes
/// polynomial), relative error below 2e-7 on the clamped range `[-87, 88]`.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to the nearest integer and leaves that
    // integer in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    // The integer n sits in the low bits of t's representation.
    let n_int = (t.to_bits() as i32).wrapping_sub(0x4B40_0000);
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    e * scale
}

/// One LSTM unit's activations: `(i, f, g, o, c, tanh(c))` from the four gate
/// pre-activations and the previous cell state.
#[inline(always)]
fn unit<T: Real>(a_i: T, a_f: T, a_g: T, a_o: T, c_prev: T) -> (T, T, T, T, T, T) {
    let i = a_i.sigmoid();
    let f = a_f.sigmoid();
    let g = a_g.tanh_fast();
    let o = a_o.sigmoid();
    let c = f * c_prev + i * g;
    (i, f, g, o, c, c.tanh_fast())
}

/// Forward cell on `rows` packed rows: `p` is `[rows, 5H]`, `y` is `[rows, 2H]`.
#[inline(always)]
fn cell_forward_body<T: Real>(p: &[T], y: &mut [T], hidden: usize) {
    let h = hidden;
    for (pr, yr) in p.chunks_exact(5 * h).zip(y.chunks_exact_mut(2 * h)) {
        let (a_i, rest) = pr.split_at(h);
        let (a_f, rest) = rest.split_at(h);
        let (a_g, rest) = rest.split_at(h);
        let (a_o, c_prev) = rest.split_at(h);
        let (y_h, y_c) = yr.split_at_mut(h);
        let (c_prev, y_c) = (&c_prev[..h], &mut y_c[..h]);
        for j in 0..h {
            let (_, _, _, o, c, tau) = unit(a_i[j], a_f[j], a_g[j], a_o[j], c_prev[j]);
            y_c[j] = c;
            y_h[j] = o * tau;
        }
    }
}

/// In-place forward cell for inference: `gates` `[rows, 4H]` hold the
/// pre-activations, `c` `[rows, H]` the previous cell state (overwritten with the
/// new one) and `h` `[rows, H]` receives the new hidden state.
#[inline(always)]
fn cell_forward_in_place_body<T: Real>(gates: &[T], c: &mut [T], h: &mut [T], hidden: usize) {
    let n = hidden;
    for ((gr, cr), hr) in gates.chunks_exact(4 * n).zip(c.chunks_exact_mut(n)).zip(h.chunks_exact_mut(n)) {
        let (a_i, rest) = gr.split_at(n);
        let (a_f, rest) = rest.split_at(n);
        let (a_g, a_o) = rest.split_at(n);
        let (a_o, cr, hr) = (&a_o[..n], &mut cr[..n], &mut hr[..n]);
        for j in 0..n {
            let (_, _, _, o, c, tau) = unit(a_i[j], a_f[j], a_g[j], a_o[j], cr[j]);
            cr[j] = c;
            hr[j] = o * tau;
        }
    }
}

/// First-order backward: given `p` `[rows, 5H]` and the cotangent `gy = [gh | gc]`
/// `[rows, 2H]` of the output, writes the cotangent of `p` into `gp` `[rows, 5H]`.
#[inline(always)]
fn cell_backward_body<T: Real>(p: &[T], gy: &[T], gp: &mut [T], hidden: usize) {
    let h = hidden;
    let one = T::ONE;
    for ((pr, gyr), gpr) in p.chunks_exact(5 * h).zip(gy.chunks_exact(2 * h)).zip(gp.chunks_exact_mut(5 * h)) {
        let (a_i, rest) = pr.split_at(h);
        let (a_f, rest) = rest.split_at(h);
        let (a_g, rest) = rest.split_at(h);
        let (a_o, c_prev) = rest.split_at(h);
        let (gh, gc) = gyr.split_at(h);
        let (c_prev, gc) = (&c_prev[..h], &gc[..h]);
        let (g_ai, rest) = gpr.split_at_mut(h);
        let (g_af, rest) = rest.split_at_mut(h);
        let (g_ag, rest) = rest.split_at_mut(h);
        let (g_ao, g_cp) = rest.split_at_mut(h);
        let g_cp = &mut g_cp[..h];
        for j in 0..h {
            let (i, f, g, o, _, tau) = unit(a_i[j], a_f[j], a_g[j], a_o[j], c_prev[j]);
            let dc = gc[j] + gh[j] * o * (one - tau * tau);
            g_ai[j] = dc * g * i * (one - i);
            g_af[j] = dc * c_prev[j] * f * (one - f);
            g_ag[j] = dc * i * (one - g * g);
            g_ao[j] = gh[j] * tau * o * (one - o);
            g_cp[j] = dc * f;
        }
    }
}

/// Vector-Jacobian product of [`cell_backward`]: given `p`, `gy` and a cotangent
/// `w` `[rows, 5H]` of `gp`, writes `[d p | d gy]` `[rows, 7H]` into `out`.
#[inline(always)]
fn cell_backward_vjp_body<T: Real>(p: &[T], gy: &[T], w: &[T], out: &mut [T], hidden: usize) {
    let h = hidden;
    let one = T::ONE;
    let two = T::TWO;
    let rows = p.chunks_exact(5 * h).zip(gy.chunks_exact(2 * h)).zip(w.chunks_exact(5 * h));
    for (((pr, gyr), wr), outr) in rows.zip(out.chunks_exact_mut(7 * h)) {
        let (a_i, rest) = pr.split_at(h);
        let (a_f, rest) = rest.split_at(h);
        let (a_g, rest) = rest.split_at(h);
        let (a_o, c_prev) = rest.split_at(h);
        let (gh, gc) = gyr.split_at(h);
        let (w_i, rest) = wr.split_at(h);
        let (w_f, rest) = rest.split_at(h);
        let (w_g, rest) = rest.split_at(h);
        let (w_o, w_c) = rest.split_at(h);
        let (c_prev, gc, w_c) = (&c_prev[..h], &gc[..h], &w_c[..h]);
        let (d_ai, rest) = outr.split_at_mut(h);
        let (d_af, rest) = rest.split_at_mut(h);
        let (d_ag, rest) = rest.split_at_mut(h);
        let (d_ao, rest) = rest.split_at_mut(h);
        let (d_cp, rest) = rest.split_at_mut(h);
        let (d_gh, d_gc) = rest.split_at_mut(h);
        let d_gc = &mut d_gc[..h];
        for j in 0..h {
            let cp = c_prev[j];
            let (i, f, g, o, _, tau) = unit(a_i[j], a_f[j], a_g[j], a_o[j], cp);
            let di = i * (one - i);
            let df = f * (one - f);
            let dg = one - g * g;
            let d_o = o * (one - o);
            let dtau = one - tau * tau;
            let s = o * dtau;
            let d = gc[j] + gh[j] * s;
            // The backward is L = D*Q + w_o*gh*tau*o', with Q the coefficient of D.
            let q = w_i[j] * g * di + w_f[j] * cp * df + w_g[j] * i * dg + w_c[j] * f;
            d_gc[j] = q;
            d_gh[j] = q * s + w_o[j] * tau * d_o;
            // Total derivative of L with respect to c (through D and through tau).
            let e = gh[j] * o * (-two * tau * dtau) * q + w_o[j] * gh[j] * d_o * dtau;
            let dq_ai = w_i[j] * g * di * (one - two * i) + w_g[j] * dg * di;
            let dq_af = w_f[j] * cp * df * (one - two * f) + w_c[j] * df;
            let dq_ag = w_i[j] * dg * di - w_g[j] * i * two * g * dg;
            let dq_cp = w_f[j] * df;
            d_ai[j] = d * dq_ai + e * g * di;
            d_af[j] = d * dq_af + e * cp * df;
            d_ag[j] = d * dq_ag + e * i * dg;
            d_cp[j] = d * dq_cp + e * f;
            d_ao[j] = q * gh[j] * d_o * dtau + w_o[j] * gh[j] * tau * d_o * (one - two * o);
        }
    }
}

/// Jacobian-vector product of the cell: for packed rows `p` `[rows, 5H]` and a
/// tangent `w` `[rows, 5H]` of `p`, writes the tangent `[ḣ | ċ]` `[rows, 2H]`.
#[inline(always)]
fn cell_jvp_body<T: Real>(p: &[T], w: &[T], out: &mut [T], hidden: usize) {
    let h = hidden;
    let one = T::ONE;
    for ((pr, wr), outr) in p.chunks_exact(5 * h).zip(w.chunks_exact(5 * h)).zip(out.chunks_exact_mut(2 * h)) {
        let (a_i, rest) = pr.split_at(h);
        let (a_f, rest) = rest.split_at(h);
        let (a_g, rest) = rest.split_at(h);
        let (a_o, c_prev) = rest.split_at(h);
        let (w_i, rest) = wr.split_at(h);
        let (w_f, rest) = rest.split_at(h);
        let (w_g, rest) = rest.split_at(h);
        let (w_o, w_c) = rest.split_at(h);
        let (c_prev, w_c) = (&c_prev[..h], &w_c[..h]);
        let (d_h, d_c) = outr.split_at_mut(h);
        let d_c = &mut d_c[..h];
        for j in 0..h {
            let cp = c_prev[j];
            let (i, f, g, o, _, tau) = unit(a_i[j], a_f[j], a_g[j], a_o[j], cp);
            let dc = w_i[j] * g * i * (one - i) + w_f[j] * cp * f * (one - f) + w_g[j] * i * (one - g * g) + w_c[j] * f;
            d_c[j] = dc;
            d_h[j] = w_o[j] * tau * o * (one - o) + o * (one - tau * tau) * dc;
        }
    }
}

/// Which SIMD instruction set the f32 kernels were compiled for at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SimdLevel {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

fn simd_level() -> SimdLevel {
    use std::sync::OnceLock;
    static LEVEL: OnceLock<SimdLevel> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma") {
                return SimdLevel::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                return SimdLevel::Avx2;
            }
        }
        SimdLevel::Baseline
    })
}

/// Generates a public kernel that runs its `#[inline(always)]` body compiled
/// for AVX-512 or AVX2+FMA when the CPU has them: the default x86-64 target is
/// SSE2 only, which left the cell's exp/sigmoid loops 4-wide.
macro_rules! dispatched {
    ($(#[$doc:meta])* $name:ident => $body:ident ( $($arg:ident : $ty:ty),* )) => {
        $(#[$doc])*
        pub fn $name<T: Real>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn avx512<T: Real>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2<T: Real>($($arg: $ty),*) {
                    $body($($arg),*)
                }
                match simd_level() {
                    // SAFETY: the CPU supports the enabled features (checked at run time).
                    SimdLevel::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    SimdLevel::Avx2 => return unsafe { avx2($($arg),*) },
                    SimdLevel::Baseline => {}
                }
            }
            $body($($arg),*)
        }
    };
}

dispatched!(
    /// Forward cell on `rows` packed rows: `p` is `[rows, 5H]`, `y` is `[rows, 2H]`.
    cell_forward => cell_forward_body(p: &[T], y: &mut [T], hidden: usize)
);
dispatched!(
    /// In-place forward cell for inference: `gates` `[rows, 4H]` hold the
    /// pre-activations, `c` `[rows, H]` the previous cell state (overwritten with
    /// the new one) and `h` `[rows, H]` receives the new hidden state.
    cell_forward_in_place => cell_forward_in_place_body(gates: &[T], c: &mut [T], h: &mut [T], hidden: usize)
);
dispatched!(
    /// First-order backward: given `p` `[rows, 5H]` and the cotangent
    /// `gy = [gh | gc]` `[rows, 2H]` of the output, writes the cotangent of `p`
    /// into `gp` `[rows, 5H]`.
    cell_backward => cell_backward_body(p: &[T], gy: &[T], gp: &mut [T], hidden: usize)
);
dispatched!(
    /// Jacobian-vector product: tangent `w` `[rows, 5H]` of `p` to the tangent
    /// `[ḣ | ċ]` `[rows, 2H]` of the output.
    cell_jvp => cell_jvp_body(p: &[T], w: &[T], out: &mut [T], hidden: usize)
);
dispatched!(
    /// Vector-Jacobian product of [`cell_backward`]: given `p`, `gy` and a
    /// cotangent `w` `[rows, 5H]` of `gp`, writes `[d p | d gy]` `[rows, 7H]`.
    cell_backward_vjp => cell_backward_vjp_body(p: &[T], gy: &[T], w: &[T], out: &mut [T], hidden: usize)
);

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    fn random(rng: &mut StdRng, n: usize, scale: f64) -> Vec<f64> {
        (0..n).map(|_| rng.random_range(-scale..scale)).collect()
    }

    fn dot(a: &[f64], b: &[f64]) -> f64 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst: f64 = 0.0;
        let mut x = -80.0f32;
        while x < 80.0 {
            let exact = (x as f64).exp();
            let rel = ((exp_f32(x) as f64 - exact) / exact).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        // Saturation instead of inf/NaN.
        assert!(exp_f32(1e6).is_finite());
        assert!(exp_f32(-1e6) >= 0.0);
        assert!((1.0f32.sigmoid() - 0.731_058_6).abs() < 1e-6);
        assert!((f32::tanh_fast(30.0) - 1.0).abs() < 1e-7);
        assert!((f32::tanh_fast(-30.0) + 1.0).abs() < 1e-7);
    }

    #[test]
    fn forward_matches_textbook_lstm() {
        let mut rng = StdRng::seed_from_u64(1);
        let h = 3;
        let p = random(&mut rng, 2 * 5 * h, 2.0);
        let mut y = vec![0.0; 2 * 2 * h];
        cell_forward(&p, &mut y, h);
        for r in 0..2 {
            for j in 0..h {
                let at = |k: usize| p[r * 5 * h + k * h + j];
                let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
                let c = sig(at(1)) * at(4) + sig(at(0)) * at(2).tanh();
                let hh = sig(at(3)) * c.tanh();
                assert!((y[r * 2 * h + h + j] - c).abs() < 1e-14);
                assert!((y[r * 2 * h + j] - hh).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn backward_is_the_vjp_of_forward() {
        let mut rng = StdRng::seed_from_u64(2);
        let h = 4;
        let rows = 3;
        let p = random(&mut rng, rows * 5 * h, 2.0);
        let gy = random(&mut rng, rows * 2 * h, 1.0);
        let dir = random(&mut rng, rows * 5 * h, 1.0);
        let mut gp = vec![0.0; rows * 5 * h];
        cell_backward(&p, &gy, &mut gp, h);
        let eps = 1e-6;
        let f = |q: &[f64]| {
            let mut y = vec![0.0; rows * 2 * h];
            cell_forward(q, &mut y, h);
            dot(&y, &gy)
        };
        let plus: Vec<f64> = p.iter().zip(&dir).map(|(a, d)| a + eps * d).collect();
        let minus: Vec<f64> = p.iter().zip(&dir).map(|(a, d)| a - eps * d).collect();
        let fd = (f(&plus) - f(&minus)) / (2.0 * eps);
        let analytic = dot(&gp, &dir);
        assert!((fd - analytic).abs() < 1e-8 * (1.0 + analytic.abs()), "fd {fd} vs {analytic}");
    }

    #[test]
    fn backward_vjp_is_the_vjp_of_backward() {
        let mut rng = StdRng::seed_from_u64(3);
        let h = 5;
        let rows = 2;
        let p = random(&mut rng, rows * 5 * h, 2.0);
        let gy = random(&mut rng, rows * 2 * h, 1.0);
        let w = random(&mut rng, rows * 5 * h, 1.0);
        let dp = random(&mut rng, rows * 5 * h, 1.0);
        let dgy = random(&mut rng, rows * 2 * h, 1.0);
        let mut out = vec![0.0; rows * 7 * h];
        cell_backward_vjp(&p, &gy, &w, &mut out, h);
        let f = |q: &[f64], g: &[f64]| {
            let mut gp = vec![0.0; rows * 5 * h];
            cell_backward(q, g, &mut gp, h);
            dot(&gp, &w)
        };
        let eps = 1e-6;
        let shift = |v: &[f64], d: &[f64], s: f64| -> Vec<f64> { v.iter().zip(d).map(|(a, b)| a + s * b).collect() };
        let fd = (f(&shift(&p, &dp, eps), &shift(&gy, &dgy, eps)) - f(&shift(&p, &dp, -eps), &shift(&gy, &dgy, -eps)))
            / (2.0 * eps);
        let mut analytic = 0.0;
        for r in 0..rows {
            let o = &out[r * 7 * h..(r + 1) * 7 * h];
            analytic += dot(&o[..5 * h], &dp[r * 5 * h..(r + 1) * 5 * h]);
            analytic += dot(&o[5 * h..], &dgy[r * 2 * h..(r + 1) * 2 * h]);
        }
        assert!((fd - analytic).abs() < 1e-8 * (1.0 + analytic.abs()), "fd {fd} vs {analytic}");
    }

    #[test]
    fn jvp_is_the_directional_derivative_of_forward() {
        let mut rng = StdRng::seed_from_u64(5);
        let (h, rows) = (4, 3);
        let p = random(&mut rng, rows * 5 * h, 2.0);
        let dir = random(&mut rng, rows * 5 * h, 1.0);
        let mut jvp = vec![0.0; rows * 2 * h];
        cell_jvp(&p, &dir, &mut jvp, h);
        let eps = 1e-6;
        let at = |s: f64| {
            let q: Vec<f64> = p.iter().zip(&dir).map(|(a, d)| a + s * d).collect();
            let mut y = vec![0.0; rows * 2 * h];
            cell_forward(&q, &mut y, h);
            y
        };
        let (plus, minus) = (at(eps), at(-eps));
        for k in 0..rows * 2 * h {
            let fd = (plus[k] - minus[k]) / (2.0 * eps);
            assert!((fd - jvp[k]).abs() < 1e-8, "{k}: fd {fd} vs {}", jvp[k]);
        }
    }

    #[test]
    fn f32_kernels_agree_with_f64() {
        let mut rng = StdRng::seed_from_u64(4);
        let h = 16;
        let p = random(&mut rng, 4 * 5 * h, 4.0);
        let mut y64 = vec![0.0; 4 * 2 * h];
        cell_forward(&p, &mut y64, h);
        let p32: Vec<f32> = p.iter().map(|&v| v as f32).collect();
        let mut y32 = vec![0.0f32; 4 * 2 * h];
        cell_forward(&p32, &mut y32, h);
        for (a, b) in y64.iter().zip(&y32) {
            assert!((a - *b as f64).abs() < 1e-6);
        }
    }
}
