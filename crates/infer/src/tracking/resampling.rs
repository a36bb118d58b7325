//! Resampling: how many copies (offspring) each weighted particle gets.
//!
//! All schemes are unbiased, `E[count_i] = n_out * w_i`, and return counts that sum to `n_out`.
//! - [`ResamplingScheme::Systematic`] (default): one uniform offset, points `(k + u) / n_out`;
//!   lowest variance, and every count is `floor(n_out w_i)` or `ceil(n_out w_i)`.
//! - [`ResamplingScheme::Stratified`]: one uniform per stratum, points `(k + u_k) / n_out`.
//! - [`ResamplingScheme::Residual`]: `floor(n_out w_i)` copies deterministically, the remainder
//!   drawn multinomially from the residual weights.
//! - [`ResamplingScheme::Multinomial`]: `n_out` independent draws (the reference scheme).
//!
//! Weights with value zero (log weight `-inf`) never get offspring.

use rand::Rng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use super::TrackingError;
use gantrack_core::stats::log_sum_exp;

/// Which resampling scheme a filter uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ResamplingScheme {
    /// One uniform offset for all points (default).
    #[default]
    Systematic,
    /// One uniform per stratum.
    Stratified,
    /// Deterministic floor part plus multinomial residuals.
    Residual,
    /// Independent draws.
    Multinomial,
}

/// Validates linear weights and returns them divided by their sum.
fn normalised(weights: &[f64]) -> Result<Vec<f64>, TrackingError> {
    if weights.is_empty() {
        return Err(TrackingError::InvalidWeights("no weights to resample".into()));
    }
    if let Some(i) = weights.iter().position(|w| !w.is_finite() || *w < 0.0) {
        return Err(TrackingError::InvalidWeights(format!("weight {i} is {} (must be finite and >= 0)", weights[i])));
    }
    let total: f64 = weights.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return Err(TrackingError::InvalidWeights(format!("weights sum to {total}, no mass to resample")));
    }
    Ok(weights.iter().map(|w| w / total).collect())
}

/// Linear weights `exp(l_i - LSE(l))` from log weights; `-inf` entries are zero weights.
///
/// Errors on empty input, NaN or `+inf`, or when every entry is `-inf`.
pub fn weights_from_log(log_weights: &[f64]) -> Result<Vec<f64>, TrackingError> {
    if log_weights.is_empty() {
        return Err(TrackingError::InvalidWeights("no weights to resample".into()));
    }
    if let Some(i) = log_weights.iter().position(|l| l.is_nan() || *l == f64::INFINITY) {
        return Err(TrackingError::InvalidWeights(format!("log weight {i} is {}", log_weights[i])));
    }
    let total = log_sum_exp(log_weights);
    if total == f64::NEG_INFINITY {
        return Err(TrackingError::InvalidWeights("all log weights are -inf (no mass to resample)".into()));
    }
    Ok(log_weights.iter().map(|l| (l - total).exp()).collect())
}

/// Counts of sorted points `points` (in `[0, n_out)`) falling into the cells of the cumulative
/// weights scaled to `n_out`. Zero-weight cells are skipped; rounding at the top end goes to
/// the last cell with positive weight.
fn lattice_counts(weights: &[f64], n_out: usize, points: impl Iterator<Item = f64>) -> Vec<usize> {
    let mut counts = vec![0usize; weights.len()];
    let last_positive = weights.iter().rposition(|w| *w > 0.0).unwrap_or(0);
    let scale = n_out as f64;
    let mut i = 0;
    let mut upper = weights[0] * scale;
    for p in points {
        while p >= upper && i < last_positive {
            i += 1;
            upper += weights[i] * scale;
        }
        counts[i] += 1;
    }
    counts
}

/// Offspring counts of `n_out` draws from normalised-or-not linear `weights` (must be finite,
/// non-negative and have a positive sum). The counts sum to `n_out`; `n_out = 0` gives zeros.
pub fn offspring_counts(
    scheme: ResamplingScheme,
    weights: &[f64],
    n_out: usize,
    rng: &mut StdRng,
) -> Result<Vec<usize>, TrackingError> {
    let w = normalised(weights)?;
    if n_out == 0 {
        return Ok(vec![0; w.len()]);
    }
    let counts = match scheme {
        ResamplingScheme::Systematic => {
            let u: f64 = rng.random();
            lattice_counts(&w, n_out, (0..n_out).map(|k| k as f64 + u))
        }
        ResamplingScheme::Stratified => {
            let points: Vec<f64> = (0..n_out).map(|k| k as f64 + rng.random::<f64>()).collect();
            lattice_counts(&w, n_out, points.into_iter())
        }
        ResamplingScheme::Multinomial => multinomial(&w, n_out, rng),
        ResamplingScheme::Residual => {
            let scale = n_out as f64;
            let mut counts: Vec<usize> = w.iter().map(|wi| (wi * scale).floor() as usize).collect();
            let assigned: usize = counts.iter().sum();
            // Rounding can make the floors sum past n_out only by float error; trim from the largest.
            let remaining = n_out.saturating_sub(assigned);
            let residual: Vec<f64> = w.iter().zip(&counts).map(|(wi, c)| (wi * scale - *c as f64).max(0.0)).collect();
            if remaining > 0 {
                let extra = if residual.iter().sum::<f64>() > 0.0 {
                    multinomial(&normalised(&residual).unwrap_or_else(|_| w.clone()), remaining, rng)
                } else {
                    multinomial(&w, remaining, rng)
                };
                counts.iter_mut().zip(extra).for_each(|(c, e)| *c += e);
            }
            trim_to(&mut counts, n_out);
            counts
        }
    };
    Ok(counts)
}

/// Removes surplus counts (float rounding in the residual floors) from the largest entries.
fn trim_to(counts: &mut [usize], n_out: usize) {
    let mut total: usize = counts.iter().sum();
    while total > n_out {
        if let Some((i, _)) = counts.iter().enumerate().max_by_key(|(_, c)| **c) {
            counts[i] -= 1;
        }
        total -= 1;
    }
}

/// `n_out` independent categorical draws from normalised weights, as counts.
fn multinomial(w: &[f64], n_out: usize, rng: &mut StdRng) -> Vec<usize> {
    let mut points: Vec<f64> = (0..n_out).map(|_| rng.random::<f64>() * n_out as f64).collect();
    points.sort_by(f64::total_cmp);
    lattice_counts(w, n_out, points.into_iter())
}

/// Expands counts into ancestor indices in increasing order: index `i` appears `counts[i]` times.
pub fn ancestors(counts: &[usize]) -> Vec<usize> {
    counts.iter().enumerate().flat_map(|(i, &c)| std::iter::repeat_n(i, c)).collect()
}

/// Ancestor indices of `n_out` draws from log weights (see [`weights_from_log`] for the errors).
pub fn resample_log(
    scheme: ResamplingScheme,
    log_weights: &[f64],
    n_out: usize,
    rng: &mut StdRng,
) -> Result<Vec<usize>, TrackingError> {
    let w = weights_from_log(log_weights)?;
    Ok(ancestors(&offspring_counts(scheme, &w, n_out, rng)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;

    const SCHEMES: [ResamplingScheme; 4] = [
        ResamplingScheme::Systematic,
        ResamplingScheme::Stratified,
        ResamplingScheme::Residual,
        ResamplingScheme::Multinomial,
    ];

    /// Weights with some exact zeros and a wide dynamic range.
    fn weights_strategy() -> impl Strategy<Value = Vec<f64>> {
        prop::collection::vec(prop_oneof![1 => Just(0.0), 6 => 1e-3f64..1.0, 1 => 1.0f64..50.0], 1..12)
            .prop_filter("some mass", |w| w.iter().sum::<f64>() > 0.0)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Mean offspring count over many draws is n_out * w_i, within a few standard errors.
        #[test]
        fn offspring_counts_are_unbiased(weights in weights_strategy(), n_out in 1usize..24, seed in 0u64..1000) {
            let w = normalised(&weights).unwrap();
            let draws = 3000;
            for scheme in SCHEMES {
                let mut rng = StdRng::seed_from_u64(seed);
                let mut sums = vec![0f64; w.len()];
                for _ in 0..draws {
                    let c = offspring_counts(scheme, &weights, n_out, &mut rng).unwrap();
                    prop_assert_eq!(c.iter().sum::<usize>(), n_out);
                    sums.iter_mut().zip(&c).for_each(|(s, ci)| *s += *ci as f64);
                }
                for (i, wi) in w.iter().enumerate() {
                    let expected = n_out as f64 * wi;
                    let mean = sums[i] / draws as f64;
                    // Multinomial variance bounds all four schemes' variances.
                    let se = (n_out as f64 * wi * (1.0 - wi) / draws as f64).sqrt();
                    prop_assert!((mean - expected).abs() <= 6.0 * se + 1e-3,
                        "{:?}: particle {} mean {} expected {} (se {})", scheme, i, mean, expected, se);
                    if *wi == 0.0 {
                        prop_assert_eq!(sums[i], 0.0, "{:?}: zero weight got offspring", scheme);
                    }
                }
            }
        }

        /// Systematic counts are floor or ceil of n_out * w_i (with float slack on the product).
        #[test]
        fn systematic_counts_stay_within_floor_and_ceil(weights in weights_strategy(), n_out in 1usize..200, seed in 0u64..u64::MAX) {
            let w = normalised(&weights).unwrap();
            let mut rng = StdRng::seed_from_u64(seed);
            let c = offspring_counts(ResamplingScheme::Systematic, &weights, n_out, &mut rng).unwrap();
            prop_assert_eq!(c.iter().sum::<usize>(), n_out);
            for (ci, wi) in c.iter().zip(&w) {
                let x = n_out as f64 * wi;
                prop_assert!((*ci as f64) >= (x - 1e-9).floor() && (*ci as f64) <= (x + 1e-9).ceil(),
                    "count {} for n w = {}", ci, x);
            }
        }

        /// Residual counts never fall below the deterministic floor part.
        #[test]
        fn residual_counts_keep_the_floor(weights in weights_strategy(), n_out in 1usize..200, seed in 0u64..u64::MAX) {
            let w = normalised(&weights).unwrap();
            let mut rng = StdRng::seed_from_u64(seed);
            let c = offspring_counts(ResamplingScheme::Residual, &weights, n_out, &mut rng).unwrap();
            prop_assert_eq!(c.iter().sum::<usize>(), n_out);
            for (ci, wi) in c.iter().zip(&w) {
                prop_assert!(*ci as f64 >= (n_out as f64 * wi - 1e-9).floor());
            }
        }

        /// Log weights far below exp's range (-1e4) resample like their shifted linear version.
        #[test]
        fn log_weights_underflowing_exp_still_resample(offsets in prop::collection::vec(0.0f64..5.0, 1..10), seed in 0u64..1000) {
            let logs: Vec<f64> = offsets.iter().map(|o| o - 1e4).collect();
            let w = weights_from_log(&logs).unwrap();
            prop_assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            let a = resample_log(ResamplingScheme::Systematic, &logs, 50, &mut StdRng::seed_from_u64(seed)).unwrap();
            prop_assert_eq!(a.len(), 50);
            prop_assert!(a.windows(2).all(|p| p[0] <= p[1]));
        }
    }

    #[test]
    fn degenerate_weights_are_errors_not_panics() {
        let mut rng = StdRng::seed_from_u64(0);
        for scheme in SCHEMES {
            assert!(offspring_counts(scheme, &[], 5, &mut rng).is_err());
            assert!(offspring_counts(scheme, &[0.0, 0.0], 5, &mut rng).is_err());
            assert!(offspring_counts(scheme, &[1.0, f64::NAN], 5, &mut rng).is_err());
            assert!(offspring_counts(scheme, &[1.0, -0.5], 5, &mut rng).is_err());
            assert!(offspring_counts(scheme, &[1.0, f64::INFINITY], 5, &mut rng).is_err());
            assert_eq!(offspring_counts(scheme, &[1.0, 2.0], 0, &mut rng).unwrap(), vec![0, 0]);
        }
        let err = resample_log(ResamplingScheme::Systematic, &[f64::NEG_INFINITY; 3], 3, &mut rng).unwrap_err();
        assert!(err.to_string().contains("-inf"), "{err}");
        assert!(resample_log(ResamplingScheme::Systematic, &[0.0, f64::NAN], 3, &mut rng).is_err());
    }

    #[test]
    fn one_dominant_weight_takes_all_offspring() {
        let mut rng = StdRng::seed_from_u64(1);
        let logs = [0.0, -800.0, f64::NEG_INFINITY, -900.0];
        for scheme in SCHEMES {
            let c = offspring_counts(scheme, &weights_from_log(&logs).unwrap(), 10, &mut rng).unwrap();
            assert_eq!(c, vec![10, 0, 0, 0], "{scheme:?}");
        }
    }

    #[test]
    fn ancestors_expand_counts_in_order() {
        assert_eq!(ancestors(&[2, 0, 1, 3]), vec![0, 0, 2, 3, 3, 3]);
        assert!(ancestors(&[0, 0]).is_empty());
    }
}
