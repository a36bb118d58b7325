//! f32 to bf16 and back.
//!
//! bf16 keeps f32's sign and 8-bit exponent and the top 7 of its 23 stored mantissa bits (8
//! significant bits): a conversion by round to nearest even has a relative error of at most
//! `2^-8` (about 0.39 %), the same rounding oneDNN's reorders and `vcvtneps2bf16` apply.

/// The bf16 bit pattern nearest to `x` (ties to even); NaN stays a (quiet) NaN.
#[inline(always)]
pub fn to_bits(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x0040) as u16;
    }
    // Adding 0x7FFF plus the lowest kept bit rounds the dropped half to nearest, ties to even;
    // a carry into the exponent is the correct result (up to infinity for the largest values).
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// The f32 value of a bf16 bit pattern (exact).
#[inline(always)]
pub fn from_bits(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// `x` rounded to the nearest bf16 value, as f32.
#[inline(always)]
pub fn round(x: f32) -> f32 {
    from_bits(to_bits(x))
}

/// `x` as the sum of two bf16 values `(hi, lo)`: `hi` nearest to `x`, `lo` nearest to the rest.
/// Their sum carries about 16 significant bits (relative error at most `2^-16`).
#[inline(always)]
pub fn split(x: f32) -> (u16, u16) {
    let hi = to_bits(x);
    (hi, to_bits(x - from_bits(hi)))
}

/// Converts `rows` rows of `k` values (row stride `k`) into rows of `k_pad` bf16 values:
/// the first `split` columns as their `hi` parts, the other `k - split` rounded, then the
/// `split` columns' `lo` parts, then (with `repeat_hi`) their `hi` parts again, then zeros. A
/// row so converted times weights `[W; W[..split]; 0]` is the product with the first `split`
/// inputs at 16 bits; times `[W; W[..split]; W[..split] - round(W[..split]); 0]` (with
/// `repeat_hi`) their weights are carried at 16 bits too.
pub fn convert_rows(
    src: &[f32],
    rows: usize,
    k: usize,
    split_columns: usize,
    repeat_hi: bool,
    k_pad: usize,
    dst: &mut [u16],
) {
    let extra = split_columns * (1 + repeat_hi as usize);
    debug_assert!(split_columns <= k && k + extra <= k_pad);
    for (s, d) in src.chunks_exact(k).zip(dst.chunks_exact_mut(k_pad)).take(rows) {
        let (head, tail) = d.split_at_mut(k);
        let (lo, tail) = tail.split_at_mut(split_columns);
        for ((h, l), &v) in head.iter_mut().zip(lo.iter_mut()).zip(&s[..split_columns]) {
            (*h, *l) = split(v);
        }
        for (o, &v) in head[split_columns..].iter_mut().zip(&s[split_columns..]) {
            *o = to_bits(v);
        }
        let pad = if repeat_hi {
            let (again, pad) = tail.split_at_mut(split_columns);
            again.copy_from_slice(&head[..split_columns]);
            pad
        } else {
            tail
        };
        pad.fill(0);
    }
}

/// Rounds every value of `v` to bf16 in place.
pub fn round_in_place(v: &mut [f32]) {
    for x in v {
        *x = round(*x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounds_to_nearest_even() {
        assert_eq!(to_bits(1.0), 0x3F80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even pattern (1.0).
        assert_eq!(to_bits(1.0 + 2f32.powi(-8)), 0x3F80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 (odd) and 1 + 2^-6 (even).
        assert_eq!(from_bits(to_bits(1.0 + 3.0 * 2f32.powi(-8))), 1.0 + 2f32.powi(-6));
        assert_eq!(from_bits(to_bits(-2.5)), -2.5);
        assert!(from_bits(to_bits(f32::NAN)).is_nan());
        assert_eq!(from_bits(to_bits(f32::INFINITY)), f32::INFINITY);
        assert_eq!(from_bits(to_bits(f32::MAX)), f32::INFINITY);
    }

    #[test]
    fn relative_error_is_at_most_two_to_the_minus_eight() {
        let mut worst = 0.0f64;
        let mut x = 1e-30f32;
        while x < 1e30 {
            for s in [1.0f32, -1.0] {
                let v = s * x;
                let e = ((round(v) as f64 - v as f64) / v as f64).abs();
                worst = worst.max(e);
            }
            x *= 1.000_37;
        }
        assert!(worst <= 2f64.powi(-8), "worst relative error {worst}");
        assert!(worst > 2f64.powi(-9), "the bound is tight: {worst}");
    }

    #[test]
    fn pads_rows_with_zeros() {
        let src = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        let mut dst = [7u16; 8];
        convert_rows(&src, 2, 3, 0, false, 4, &mut dst);
        let back: Vec<f32> = dst.iter().map(|&b| from_bits(b)).collect();
        assert_eq!(back, [1.0, 2.0, 3.0, 0.0, 4.0, 5.0, 6.0, 0.0]);
    }

    #[test]
    fn split_columns_carry_sixteen_bits() {
        let x = 1.238_123_4f32;
        let (hi, lo) = split(x);
        let sum = from_bits(hi) + from_bits(lo);
        assert!(((sum - x) / x).abs() <= 2f32.powi(-16), "{sum} vs {x}");
        assert!(((round(x) - x) / x).abs() > 2f32.powi(-12), "the example needs the low part");
        let src = [x, -3.0, 0.5];
        let mut dst = [9u16; 5];
        convert_rows(&src, 1, 3, 1, false, 5, &mut dst);
        assert_eq!(dst, [hi, to_bits(-3.0), to_bits(0.5), lo, 0]);
        let mut dst = [9u16; 6];
        convert_rows(&src, 1, 3, 1, true, 6, &mut dst);
        assert_eq!(dst, [hi, to_bits(-3.0), to_bits(0.5), lo, hi, 0]);
    }
}
