//! A vectorised, seeded standard-normal generator: eight xoshiro256++ streams side by side and
//! the Box-Muller transform with branch-free polynomial `ln`, `sin` and `cos`, so the compiler
//! turns each block into SIMD code.
//!
//! Every value is a fresh draw (no table of precomputed normals is ever reused); the stream is
//! fixed by the seed and independent of how the caller slices its requests. One 64-bit output
//! gives one pair: 31 bits for the radius (`u1 in (0, 1)`, so `|z| <= sqrt(-2 ln 2^-32)`, i.e.
//! 6.66: the probability of a standard normal beyond is 3e-11), 2 bits for the quadrant and 24
//! for the angle within it.

use std::f32::consts::FRAC_PI_2;

const LANES: usize = 8;
const BLOCK: usize = 2 * LANES;

/// Seeded standard normals, `BLOCK` at a time.
#[derive(Debug, Clone)]
pub struct Normals {
    /// xoshiro256++ state, lane-interleaved: `s[word][lane]`.
    s: [[u64; LANES]; 4],
    block: [f32; BLOCK],
    /// Next unread index of `block` (`BLOCK`: empty).
    next: usize,
}

impl Normals {
    /// Eight independent streams seeded from `rng`.
    pub fn seed_from<R: rand_core::RngCore + ?Sized>(rng: &mut R) -> Self {
        let mut s = [[0u64; LANES]; 4];
        for lane in 0..LANES {
            loop {
                for word in s.iter_mut() {
                    word[lane] = rng.next_u64();
                }
                if s.iter().any(|w| w[lane] != 0) {
                    break;
                }
            }
        }
        Self { s, block: [0.0; BLOCK], next: BLOCK }
    }

    /// Fills `out` with standard normals.
    pub fn fill(&mut self, out: &mut [f32]) {
        let mut i = 0;
        // Leftovers of the previous call first, so the stream does not depend on slicing.
        while i < out.len() && self.next < BLOCK {
            out[i] = self.block[self.next];
            self.next += 1;
            i += 1;
        }
        let mut chunks = out[i..].chunks_exact_mut(BLOCK);
        for chunk in &mut chunks {
            let block: &mut [f32; BLOCK] = chunk.try_into().unwrap_or_else(|_| unreachable!("chunks_exact"));
            self.generate(block);
        }
        let rest = chunks.into_remainder();
        if !rest.is_empty() {
            let mut block = [0.0f32; BLOCK];
            self.generate(&mut block);
            self.block = block;
            rest.copy_from_slice(&self.block[..rest.len()]);
            self.next = rest.len();
        }
    }

    #[inline]
    fn generate(&mut self, out: &mut [f32; BLOCK]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                return unsafe { generate_avx2(&mut self.s, out) };
            }
        }
        generate_body(&mut self.s, out)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn generate_avx2(s: &mut [[u64; LANES]; 4], out: &mut [f32; BLOCK]) {
    generate_body(s, out)
}

#[inline(always)]
fn generate_body(s: &mut [[u64; LANES]; 4], out: &mut [f32; BLOCK]) {
    // xoshiro256++, lane-wise.
    let mut bits = [0u64; LANES];
    for l in 0..LANES {
        bits[l] = (s[0][l].wrapping_add(s[3][l])).rotate_left(23).wrapping_add(s[0][l]);
        let t = s[1][l] << 17;
        s[2][l] ^= s[0][l];
        s[3][l] ^= s[1][l];
        s[1][l] ^= s[2][l];
        s[0][l] ^= s[3][l];
        s[2][l] ^= t;
        s[3][l] = s[3][l].rotate_left(45);
    }
    let mut radius = [0.0f32; LANES];
    let mut angle = [0.0f32; LANES];
    let mut quadrant = [0u32; LANES];
    for l in 0..LANES {
        let hi = (bits[l] >> 33) as i32; // 31 bits
        let u1 = (hi as f32 + 0.5) * (1.0 / 2_147_483_648.0);
        radius[l] = (-2.0 * ln(u1)).sqrt();
        let lo = bits[l] as u32;
        quadrant[l] = lo & 3;
        let v = ((lo >> 8) as i32) as f32 * (1.0 / 16_777_216.0); // 24 bits, [0, 1)
        angle[l] = (v - 0.5) * FRAC_PI_2; // [-pi/4, pi/4)
    }
    for l in 0..LANES {
        let (s_, c_) = sin_cos_quarter(angle[l]);
        // Rotate (cos, sin) of the angle by the quadrant's quarter turns.
        let q = quadrant[l];
        let (c, s) = (if q & 1 == 0 { c_ } else { -s_ }, if q & 1 == 0 { s_ } else { c_ });
        let (c, s) = if q & 2 == 0 { (c, s) } else { (-c, -s) };
        out[l] = radius[l] * c;
        out[LANES + l] = radius[l] * s;
    }
}

/// Natural logarithm for `x` in `(0, 1]` (Cephes `logf`: relative error about 1e-7).
#[inline(always)]
fn ln(x: f32) -> f32 {
    const SQRT_HALF: f32 = std::f32::consts::FRAC_1_SQRT_2;
    let bits = x.to_bits();
    // x = m 2^e with m in [0.5, 1).
    let e = ((bits >> 23) & 0xFF) as i32 - 126;
    let m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F00_0000);
    let small = m < SQRT_HALF;
    let e = (e - small as i32) as f32;
    let f = if small { m + m - 1.0 } else { m - 1.0 };
    let z = f * f;
    let p = ((((((((7.037_683_6e-2 * f - 1.151_461e-1) * f + 1.167_699_9e-1) * f - 1.242_014_1e-1) * f
        + 1.424_932_3e-1)
        * f
        - 1.666_805_8e-1)
        * f
        + 2.000_071_5e-1)
        * f
        - 2.499_999_4e-1)
        * f
        + 3.333_333e-1)
        * f
        * z;
    let y = p - 2.121_944_4e-4 * e - 0.5 * z;
    f + y + 0.693_359_4 * e
}

/// `(sin x, cos x)` for `x` in `[-pi/4, pi/4]` (Cephes `sinf`/`cosf` polynomials, error ~1e-7).
#[inline(always)]
fn sin_cos_quarter(x: f32) -> (f32, f32) {
    let z = x * x;
    let s = ((-1.951_529_6e-4 * z + 8.332_161e-3) * z - 1.666_665_5e-1) * z * x + x;
    let c = ((2.443_315_7e-5 * z - 1.388_731_6e-3) * z + 4.166_664_6e-2) * z * z - 0.5 * z + 1.0;
    (s, c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    fn normal_cdf(x: f64) -> f64 {
        0.5 * erfc(-x / std::f64::consts::SQRT_2)
    }

    /// erfc by the Numerical Recipes Chebyshev fit (relative error < 1.2e-7).
    fn erfc(x: f64) -> f64 {
        let z = x.abs();
        let t = 1.0 / (1.0 + 0.5 * z);
        let r = t
            * (-z * z - 1.265_512_23
                + t * (1.000_023_68
                    + t * (0.374_091_96
                        + t * (0.096_784_18
                            + t * (-0.186_288_06
                                + t * (0.278_868_07
                                    + t * (-1.135_203_98
                                        + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
                .exp();
        if x >= 0.0 { r } else { 2.0 - r }
    }

    #[test]
    fn polynomials_are_accurate() {
        let mut worst_ln = 0.0f64;
        let mut x = 1e-9f32;
        while x <= 1.0 {
            let e = (ln(x) as f64 - (x as f64).ln()).abs() / (x as f64).ln().abs().max(1e-3);
            worst_ln = worst_ln.max(e);
            x *= 1.0007;
        }
        assert!(worst_ln < 1e-6, "ln: {worst_ln}");
        let mut worst_trig = 0.0f64;
        for i in 0..=10_000 {
            let a = (i as f32 / 10_000.0 - 0.5) * FRAC_PI_2;
            let (s, c) = sin_cos_quarter(a);
            worst_trig = worst_trig.max((s as f64 - (a as f64).sin()).abs()).max((c as f64 - (a as f64).cos()).abs());
        }
        assert!(worst_trig < 2e-7, "sin/cos: {worst_trig}");
    }

    #[test]
    fn draws_are_standard_normal() {
        let n = 1 << 20;
        let mut v = vec![0.0f32; n];
        Normals::seed_from(&mut StdRng::seed_from_u64(7)).fill(&mut v);
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        let kurt = v.iter().map(|&x| (x as f64 - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
        // Standard errors: mean 1e-3, variance 1.4e-3, kurtosis 4.8e-3.
        assert!(mean.abs() < 5e-3, "mean {mean}");
        assert!((var - 1.0).abs() < 7e-3, "variance {var}");
        assert!((kurt - 3.0).abs() < 2.5e-2, "kurtosis {kurt}");
        let mut sorted: Vec<f64> = v.iter().map(|&x| x as f64).collect();
        sorted.sort_by(f64::total_cmp);
        let ks = sorted
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let f = normal_cdf(x);
                (f - i as f64 / n as f64).abs().max((f - (i + 1) as f64 / n as f64).abs())
            })
            .fold(0.0, f64::max);
        // The 0.1 % critical value of the KS statistic is 1.95 / sqrt(n).
        assert!(ks < 1.95 / (n as f64).sqrt(), "KS statistic {ks}");
        // Tails: P(|z| > 3) = 2.700e-3, P(|z| > 4) = 6.334e-5 (counts about 2,831 +- 53 and 66 +- 8).
        let beyond = |t: f32| v.iter().filter(|x| x.abs() > t).count() as f64;
        assert!((beyond(3.0) - 2.700e-3 * n as f64).abs() < 5.0 * 53.0, "beyond 3: {}", beyond(3.0));
        assert!((beyond(4.0) - 6.334e-5 * n as f64).abs() < 5.0 * 8.2, "beyond 4: {}", beyond(4.0));
        // Pairs are uncorrelated (the two outputs of one Box-Muller draw and neighbours).
        let corr =
            |lag: usize| v.iter().zip(&v[lag..]).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>() / (n - lag) as f64;
        for lag in [1, LANES, 2 * LANES] {
            assert!(corr(lag).abs() < 5e-3, "lag {lag}: {}", corr(lag));
        }
    }

    #[test]
    fn seeded_and_independent_of_slicing() {
        let mut whole = vec![0.0f32; 1000];
        Normals::seed_from(&mut StdRng::seed_from_u64(3)).fill(&mut whole);
        let mut again = vec![0.0f32; 1000];
        let mut g = Normals::seed_from(&mut StdRng::seed_from_u64(3));
        let mut at = 0;
        for len in [1, 7, 16, 33, 200, 743] {
            g.fill(&mut again[at..at + len]);
            at += len;
        }
        assert_eq!(whole, again);
        let mut other = vec![0.0f32; 1000];
        Normals::seed_from(&mut StdRng::seed_from_u64(4)).fill(&mut other);
        assert_ne!(whole, other);
    }
}
