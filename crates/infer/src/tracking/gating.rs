//! Outlier gating: a chi-square test of each measurement against the filter's predictive
//! distribution, per channel group (an agent's components) and jointly.
//!
//! # The test
//! After the prior update, a component `n` of the mixture predicts the measured channels `C`
//! with mean `m_n[C]` and covariance `P_n[C, C]` (its weighted particle moments); the
//! measurement adds its noise `R`. The innovation `ν = z - m_n[C]` then has covariance
//! `S_n = P_n[C, C] + R`, and for a correct filter `d² = νᵀ S_n⁻¹ ν` follows a chi-square
//! distribution with `|C|` degrees of freedom. A group of channels is rejected when
//! `d²` exceeds the chi-square quantile at [`GatingOptions::level`] for every component that
//! carries at least [`MIN_GATE_WEIGHT`] of the mixture's mass (a measurement consistent with
//! any live mode passes). Groups are tested one by one, then the channels that passed are
//! tested jointly; a failed joint test rejects them all.
//!
//! # Re-acquisition
//! A filter that lost lock rejects every measurement. After
//! [`GatingOptions::reacquire_after`] consecutive measurements were rejected outright, the
//! next measurement that fails the gate is not rejected: the filter re-seeds its particles
//! around it (see [`super::MixtureFilter`]) and then applies it, so a run of rejections never
//! locks the filter out for good.
//!
//! Everything here is deterministic (no random draws), so a rejected measurement leaves the
//! filter exactly as a step without a measurement would.

use serde::{Deserialize, Serialize};

use super::TrackingError;

/// Components lighter than this are not asked whether they explain a measurement.
pub const MIN_GATE_WEIGHT: f64 = 1e-3;
/// Default level of the gate: a correct filter rejects one measurement group in a million.
///
/// Rejecting a good measurement costs more than accepting a moderate outlier: a filter
/// that is briefly overconfident (a generator's bias near a population trough) rejects the
/// measurements that would correct it and drifts off, and a run of rejections can lock
/// it out. At 0.999 a calibrated filter already rejects about one good measurement group
/// in 1,000 tests, several per 1,800-step scene; at this level one in a million, while a
/// 20-sigma measurement (chi-square about 800) is still far beyond the threshold (27.6
/// with two degrees of freedom). Chosen with the process noise of the cards on
/// validation streams through the service (see `models/lotka-volterra/card.json`).
pub const DEFAULT_GATE_LEVEL: f64 = 0.999_999;
/// Default number of consecutive rejections after which the filter re-acquires.
pub const DEFAULT_REACQUIRE_AFTER: usize = 5;

/// Settings of the gate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GatingOptions {
    /// Probability level of the chi-square gate in (0, 1), e.g. 0.999.
    pub level: f64,
    /// Channel groups tested separately (e.g. the state components of each agent); channels of
    /// no group form one more group. Empty: all channels are one group.
    #[serde(default)]
    pub groups: Vec<Vec<usize>>,
    /// Consecutive measurements rejected outright after which the next one that fails the gate
    /// re-acquires instead (0 = re-acquire at once, i.e. never reject a whole measurement).
    pub reacquire_after: usize,
}

impl Default for GatingOptions {
    fn default() -> Self {
        Self { level: DEFAULT_GATE_LEVEL, groups: Vec::new(), reacquire_after: DEFAULT_REACQUIRE_AFTER }
    }
}

impl GatingOptions {
    /// Checks every value for a state of `state_dim` components.
    pub fn validate(&self, state_dim: usize) -> Result<(), TrackingError> {
        if !(self.level > 0.0 && self.level < 1.0) {
            return Err(TrackingError::InvalidOptions(format!("gate level {} is outside (0, 1)", self.level)));
        }
        let mut seen = vec![false; state_dim];
        for (g, group) in self.groups.iter().enumerate() {
            if group.is_empty() {
                return Err(TrackingError::InvalidOptions(format!("gate group {g} is empty")));
            }
            for &c in group {
                if c >= state_dim {
                    return Err(TrackingError::InvalidOptions(format!(
                        "gate group {g}: component {c} is out of range for state dimension {state_dim}"
                    )));
                }
                if std::mem::replace(&mut seen[c], true) {
                    return Err(TrackingError::InvalidOptions(format!(
                        "gate group {g}: component {c} is in two groups"
                    )));
                }
            }
        }
        Ok(())
    }
}

/// The test of one channel group (or of the joint measurement).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupTest {
    /// Index of the group in [`GatingOptions::groups`] (`None` for the joint test and for the
    /// group of channels that belong to no listed group).
    pub group: Option<usize>,
    /// Measured channels tested.
    pub channels: Vec<usize>,
    /// Smallest squared Mahalanobis distance of the innovation over the live components.
    pub distance: f64,
    /// The chi-square quantile it was compared with.
    pub threshold: f64,
    /// Whether the channels were rejected.
    pub rejected: bool,
}

/// What the gate decided for one measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateDecision {
    /// Per group, in the order of [`GatingOptions::groups`] (groups the measurement does not
    /// touch are left out).
    pub groups: Vec<GroupTest>,
    /// The joint test of the channels that passed their group tests (`None` when fewer than two
    /// groups passed: it would repeat a group test).
    pub joint: Option<GroupTest>,
    /// Positions (in the measurement) of the channels that passed.
    pub accepted: Vec<usize>,
    /// The measurement's channels (state components), in its order.
    pub channels: Vec<usize>,
}

impl GateDecision {
    /// The state components that passed.
    pub fn accepted_channels(&self) -> Vec<usize> {
        self.accepted.iter().filter_map(|&p| self.channels.get(p).copied()).collect()
    }

    /// True if no channel passed.
    pub fn rejected_all(&self) -> bool {
        self.accepted.is_empty()
    }

    /// True if some but not all channels were rejected.
    pub fn rejected_some(&self) -> bool {
        !self.accepted.is_empty() && self.groups.iter().any(|g| g.rejected)
            || self.joint.as_ref().is_some_and(|j| j.rejected)
    }

    /// One line saying what was rejected and why (empty if nothing was).
    pub fn reason(&self) -> String {
        let level_of =
            |t: &GroupTest| format!("d² {:.1} > {:.1} ({} channels)", t.distance, t.threshold, t.channels.len());
        let mut parts: Vec<String> = self
            .groups
            .iter()
            .filter(|g| g.rejected)
            .map(|g| match g.group {
                Some(i) => format!("group {i}: {}", level_of(g)),
                None => format!("ungrouped channels: {}", level_of(g)),
            })
            .collect();
        if let Some(j) = self.joint.as_ref().filter(|j| j.rejected) {
            parts.push(format!("joint: {}", level_of(j)));
        }
        parts.join("; ")
    }
}

/// Predictive moments of one mixture component over all state components.
pub(crate) struct ComponentMoments {
    pub weight: f64,
    pub mean: Vec<f64>,
    /// `[S, S]` row-major.
    pub covariance: Vec<f64>,
}

/// Runs the gate for a measurement of `channels` (state indices) with `values` and noise
/// covariance `noise [m, m]` against the components' predictive moments.
pub(crate) fn gate(
    options: &GatingOptions,
    channels: &[usize],
    values: &[f64],
    noise: &[f64],
    components: &[ComponentMoments],
    state_dim: usize,
) -> Result<GateDecision, TrackingError> {
    let m = channels.len();
    if values.len() != m || noise.len() != m * m {
        return Err(TrackingError::InvalidConfig(format!(
            "gate: {} values and {} noise entries for {m} channels",
            values.len(),
            noise.len()
        )));
    }
    let heaviest = components.iter().map(|c| c.weight).fold(0.0, f64::max);
    let live: Vec<&ComponentMoments> =
        components.iter().filter(|c| c.weight >= MIN_GATE_WEIGHT.min(heaviest)).collect();
    // Positions of the measurement's channels in each group, then the leftover channels.
    let mut group_of = vec![None; state_dim];
    for (g, group) in options.groups.iter().enumerate() {
        for &c in group {
            if let Some(slot) = group_of.get_mut(c) {
                *slot = Some(g);
            }
        }
    }
    let mut batches: Vec<(Option<usize>, Vec<usize>)> = Vec::new();
    for g in 0..options.groups.len() {
        let pos: Vec<usize> = (0..m).filter(|&p| group_of.get(channels[p]).copied().flatten() == Some(g)).collect();
        if !pos.is_empty() {
            batches.push((Some(g), pos));
        }
    }
    let loose: Vec<usize> = (0..m).filter(|&p| group_of.get(channels[p]).copied().flatten().is_none()).collect();
    if !loose.is_empty() {
        batches.push((None, loose));
    }
    let test = |group: Option<usize>, pos: &[usize]| -> Result<GroupTest, TrackingError> {
        let k = pos.len();
        let distance = live
            .iter()
            .map(|c| {
                let nu: Vec<f64> = pos.iter().map(|&p| values[p] - c.mean[channels[p]]).collect();
                let mut s = vec![0.0; k * k];
                for (r, &pr) in pos.iter().enumerate() {
                    for (q, &pq) in pos.iter().enumerate() {
                        s[r * k + q] = c.covariance[channels[pr] * state_dim + channels[pq]] + noise[pr * m + pq];
                    }
                }
                mahalanobis(&s, &nu)
            })
            .fold(f64::INFINITY, f64::min);
        let threshold = chi_square_quantile(options.level, k)?;
        Ok(GroupTest {
            group,
            channels: pos.iter().map(|&p| channels[p]).collect(),
            distance,
            threshold,
            rejected: distance.is_nan() || distance > threshold,
        })
    };
    let mut groups = Vec::with_capacity(batches.len());
    let mut accepted = Vec::with_capacity(m);
    let mut passed = 0;
    for (g, pos) in &batches {
        let t = test(*g, pos)?;
        if !t.rejected {
            accepted.extend_from_slice(pos);
            passed += 1;
        }
        groups.push(t);
    }
    accepted.sort_unstable();
    let joint = if passed >= 2 {
        let t = test(None, &accepted)?;
        if t.rejected {
            accepted.clear();
        }
        Some(t)
    } else {
        None
    };
    Ok(GateDecision { groups, joint, accepted, channels: channels.to_vec() })
}

/// `νᵀ S⁻¹ ν` by Cholesky (the lower triangle of `S` is read); `+inf` when `S` is not
/// positive definite (or not finite).
fn mahalanobis(s: &[f64], nu: &[f64]) -> f64 {
    let Some(l) = super::measurement::lower_cholesky(s, nu.len()) else {
        return f64::INFINITY;
    };
    // L y = ν; the distance is |y|².
    match l.solve_lower_triangular(&nalgebra::DVector::from_column_slice(nu)) {
        Some(y) if y.iter().all(|v| v.is_finite()) => y.norm_squared(),
        _ => f64::INFINITY,
    }
}

/// `ln Γ(x)` for `x > 0` (Lanczos, g = 7, 9 terms; relative error below 1e-13).
pub fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x) Γ(1 - x) = π / sin(π x).
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + G + 0.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Regularised lower incomplete gamma function `P(a, x)` (series below `a + 1`, Lentz's
/// continued fraction above; Numerical Recipes 6.2).
pub fn regularized_gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let front = (a * x.ln() - x - ln_gamma(a)).exp();
    if x < a + 1.0 {
        let (mut sum, mut term, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..1000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-15 {
                break;
            }
        }
        (sum * front).min(1.0)
    } else {
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..1000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let delta = d * c;
            h *= delta;
            if (delta - 1.0).abs() < 1e-15 {
                break;
            }
        }
        (1.0 - front * h).max(0.0)
    }
}

/// Chi-square CDF with `dof` degrees of freedom.
pub fn chi_square_cdf(x: f64, dof: usize) -> f64 {
    regularized_gamma_p(dof as f64 / 2.0, x / 2.0)
}

/// The `p`-quantile of the chi-square distribution with `dof` degrees of freedom (bisection on
/// the CDF to 1e-10 relative).
pub fn chi_square_quantile(p: f64, dof: usize) -> Result<f64, TrackingError> {
    if !(p > 0.0 && p < 1.0) || dof == 0 {
        return Err(TrackingError::InvalidOptions(format!("chi-square quantile {p} with {dof} degrees of freedom")));
    }
    let (mut lo, mut hi) = (0.0, dof as f64 + 10.0 * (dof as f64).sqrt() + 50.0);
    while chi_square_cdf(hi, dof) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if chi_square_cdf(mid, dof) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-10 * hi {
            break;
        }
    }
    Ok(0.5 * (lo + hi))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chi_square_quantiles_match_tables() {
        // Reference values (e.g. scipy.stats.chi2.ppf).
        for (p, k, expected) in [
            (0.95, 1, 3.841_458_820_694_124),
            (0.999, 1, 10.827_566_170_662_733),
            (0.999, 2, 13.815_510_557_964_274),
            (0.9, 2, 4.605_170_185_988_091),
            (0.999, 22, 48.267_901_659_559_97),
            // Two degrees of freedom: -2 ln(1 - p) exactly.
            (0.999_999, 2, 27.631_021_115_928_547),
            (0.5, 10, 9.341_817_765_591_964),
        ] {
            let q = chi_square_quantile(p, k).unwrap();
            assert!((q - expected).abs() < 1e-6 * expected, "p {p} k {k}: {q} vs {expected}");
        }
        assert!(chi_square_quantile(1.0, 2).is_err());
        assert!(chi_square_quantile(0.5, 0).is_err());
        assert!((ln_gamma(5.0) - 24f64.ln()).abs() < 1e-12);
        assert!((ln_gamma(0.5) - std::f64::consts::PI.sqrt().ln()).abs() < 1e-12);
    }

    fn moments(mean: Vec<f64>, var: f64) -> ComponentMoments {
        let s = mean.len();
        let mut covariance = vec![0.0; s * s];
        (0..s).for_each(|i| covariance[i * s + i] = var);
        ComponentMoments { weight: 1.0, mean, covariance }
    }

    #[test]
    fn groups_and_the_joint_test_reject_what_is_far() {
        // At level 0.999 (thresholds 10.8 per channel, 13.8 jointly), not the default.
        let options = GatingOptions { level: 0.999, groups: vec![vec![0], vec![1]], ..Default::default() };
        let noise = [1.0, 0.0, 0.0, 1.0];
        let comps = [moments(vec![0.0, 0.0], 0.0)];
        // Both within the gate.
        let d = gate(&options, &[0, 1], &[1.0, -1.0], &noise, &comps, 2).unwrap();
        assert!(!d.rejected_all() && !d.rejected_some() && d.accepted == vec![0, 1] && d.reason().is_empty());
        // 20 sigma off in channel 1 only: that group goes, channel 0 stays.
        let d = gate(&options, &[0, 1], &[0.5, 20.0], &noise, &comps, 2).unwrap();
        assert_eq!(d.accepted, vec![0]);
        assert!(d.rejected_some() && d.reason().contains("group 1"), "{}", d.reason());
        assert!((d.groups[1].distance - 400.0).abs() < 1e-9);
        // Each channel 3.2 sigma off (inside its 1-dof gate of 10.8) but jointly 20.5 > 13.8.
        let d = gate(&options, &[0, 1], &[3.2, 3.2], &noise, &comps, 2).unwrap();
        assert!(d.rejected_all() && d.joint.as_ref().unwrap().rejected, "{d:?}");
        assert!(d.reason().starts_with("joint"));
        // A second mode explains the measurement: accepted.
        let two = [moments(vec![0.0, 0.0], 0.0), ComponentMoments { weight: 0.01, ..moments(vec![20.0, 20.0], 0.0) }];
        assert!(gate(&options, &[0, 1], &[20.0, 20.0], &noise, &two, 2).unwrap().accepted.len() == 2);
        // ... unless it is too light to count.
        let two = [moments(vec![0.0, 0.0], 0.0), ComponentMoments { weight: 1e-4, ..moments(vec![20.0, 20.0], 0.0) }];
        assert!(gate(&options, &[0, 1], &[20.0, 20.0], &noise, &two, 2).unwrap().rejected_all());
        // The particle spread widens the gate.
        let wide = [moments(vec![0.0, 0.0], 99.0)];
        assert!(gate(&options, &[0, 1], &[0.5, 20.0], &noise, &wide, 2).unwrap().accepted.len() == 2);
        // Channels in no group form their own group.
        let partial = GatingOptions { groups: vec![vec![0]], ..Default::default() };
        let d = gate(&partial, &[1], &[20.0], &[1.0], &comps, 2).unwrap();
        assert!(d.rejected_all() && d.groups[0].group.is_none());
    }

    #[test]
    fn bad_gate_options_are_errors() {
        assert!(GatingOptions { level: 1.0, ..Default::default() }.validate(2).is_err());
        assert!(GatingOptions { groups: vec![vec![0], vec![0]], ..Default::default() }.validate(2).is_err());
        assert!(GatingOptions { groups: vec![vec![2]], ..Default::default() }.validate(2).is_err());
        assert!(GatingOptions { groups: vec![vec![]], ..Default::default() }.validate(2).is_err());
        assert!(GatingOptions::default().validate(2).is_ok());
    }
}
