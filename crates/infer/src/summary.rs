//! Summaries of a set of sampled future trajectories that a planner can use
//! directly: per-step, per-agent mean, covariance and quantiles, and a few
//! representative trajectories with probabilities found by clustering whole
//! sampled trajectories.
//!
//! Protocol-free: plain slices in, plain structs out. Layout conventions:
//! - a trajectory set holds `samples` trajectories of `horizon` steps of the full
//!   `state_dim` state, row-major `[samples, horizon, state_dim]`;
//! - an agent is a list of state component indices; per-agent outputs are
//!   row-major over `[horizon, d]` (time first, then the agent's components), with
//!   covariances `[horizon, d, d]`;
//! - sample weights are linear, non-negative, and normalised here (equal weights
//!   when none are given).
//!
//! Representatives: weighted k-means (k-means++ seeding from a fixed seed, then
//! Lloyd iterations) on whole trajectories restricted to the chosen components,
//! each component standardised by its spread over all samples and steps so that
//! no unit (metres versus metres per second) dominates the distance. A
//! representative is the member sample closest to its cluster's centroid, so it is
//! a trajectory the model actually produced (dynamically consistent, presence
//! flags stay 0 or 1); its probability is the weight mass of its cluster.
//! Representatives are sorted by decreasing probability and their probabilities
//! sum to 1.

use rand::rngs::StdRng;
use rand::{Rng as _, SeedableRng};

use gantrack_core::stats::weighted_quantiles;

/// Invalid input to a summary.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SummaryError {
    /// The buffer does not match the stated shape, or a shape is zero.
    #[error("shape: {0}")]
    Shape(String),
    /// A value or weight is NaN or infinite.
    #[error("non-finite {what} at index {index}")]
    NonFinite {
        /// Values or weights.
        what: &'static str,
        /// Flat index of the first offending entry.
        index: usize,
    },
    /// An argument is outside its domain (negative weight, quantile level outside (0, 1), ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
}

/// A validated set of sampled trajectories with normalised weights.
#[derive(Debug, Clone)]
pub struct TrajectorySet<'a> {
    values: &'a [f32],
    samples: usize,
    horizon: usize,
    state_dim: usize,
    weights: Vec<f64>,
}

impl<'a> TrajectorySet<'a> {
    /// Checks `values [samples, horizon, state_dim]` and the optional linear
    /// weights (one per sample, non-negative, positive sum).
    pub fn new(
        values: &'a [f32],
        samples: usize,
        horizon: usize,
        state_dim: usize,
        weights: Option<&[f64]>,
    ) -> Result<Self, SummaryError> {
        if samples == 0 || horizon == 0 || state_dim == 0 {
            return Err(SummaryError::Shape(format!(
                "samples {samples}, horizon {horizon} and state_dim {state_dim} must all be positive"
            )));
        }
        let expected = samples.checked_mul(horizon).and_then(|v| v.checked_mul(state_dim));
        if expected != Some(values.len()) {
            return Err(SummaryError::Shape(format!(
                "{} values for {samples} samples x {horizon} steps x {state_dim} components",
                values.len()
            )));
        }
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(SummaryError::NonFinite { what: "values", index });
        }
        let weights = match weights {
            None => vec![1.0 / samples as f64; samples],
            Some(w) => normalised(w, samples)?,
        };
        Ok(Self { values, samples, horizon, state_dim, weights })
    }

    /// Number of trajectories.
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// Steps per trajectory.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Components per state.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Normalised weights, one per sample.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Value of sample `k`, step `t`, component `c`.
    fn at(&self, k: usize, t: usize, c: usize) -> f32 {
        self.values[(k * self.horizon + t) * self.state_dim + c]
    }

    /// Sample `k` restricted to `components`, row-major `[horizon, d]`.
    pub fn agent_block(&self, k: usize, components: &[usize]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.horizon * components.len());
        for t in 0..self.horizon {
            out.extend(components.iter().map(|&c| self.at(k, t, c)));
        }
        out
    }

    fn check_components(&self, components: &[usize]) -> Result<(), SummaryError> {
        if components.is_empty() {
            return Err(SummaryError::Shape("an agent needs at least one component".into()));
        }
        if let Some(c) = components.iter().find(|&&c| c >= self.state_dim) {
            return Err(SummaryError::Shape(format!("component {c} is outside the {}-D state", self.state_dim)));
        }
        Ok(())
    }
}

fn normalised(weights: &[f64], samples: usize) -> Result<Vec<f64>, SummaryError> {
    if weights.len() != samples {
        return Err(SummaryError::Shape(format!("{} weights for {samples} samples", weights.len())));
    }
    if let Some(index) = weights.iter().position(|w| !w.is_finite()) {
        return Err(SummaryError::NonFinite { what: "weights", index });
    }
    if let Some(w) = weights.iter().find(|w| **w < 0.0) {
        return Err(SummaryError::InvalidArgument(format!("negative weight {w}")));
    }
    let total: f64 = weights.iter().sum();
    if total <= 0.0 {
        return Err(SummaryError::InvalidArgument("weights sum to zero".into()));
    }
    Ok(weights.iter().map(|w| w / total).collect())
}

/// Per-step statistics of one agent.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentStepSummary {
    /// Weighted mean, `[horizon, d]`.
    pub mean: Vec<f64>,
    /// Weighted population covariance, `[horizon, d, d]`.
    pub covariance: Vec<f64>,
    /// `(level, values [horizon, d])` per requested quantile level.
    pub quantiles: Vec<(f64, Vec<f64>)>,
}

/// Checks quantile levels: each strictly inside (0, 1).
pub fn check_quantile_levels(levels: &[f64]) -> Result<(), SummaryError> {
    match levels.iter().position(|p| !(p.is_finite() && *p > 0.0 && *p < 1.0)) {
        Some(i) => {
            Err(SummaryError::InvalidArgument(format!("quantile level {} at index {i} is not in (0, 1)", levels[i])))
        }
        None => Ok(()),
    }
}

/// Mean, covariance and quantiles (weighted inverse CDF, see
/// [`weighted_quantiles`]) of the agent's components at every step.
pub fn summarise_agent(
    set: &TrajectorySet<'_>,
    components: &[usize],
    levels: &[f64],
) -> Result<AgentStepSummary, SummaryError> {
    set.check_components(components)?;
    check_quantile_levels(levels)?;
    let d = components.len();
    let (h, n) = (set.horizon, set.samples);
    let mut mean = vec![0.0; h * d];
    let mut covariance = vec![0.0; h * d * d];
    let mut quantiles: Vec<(f64, Vec<f64>)> = levels.iter().map(|&p| (p, vec![0.0; h * d])).collect();
    let mut column = vec![0.0; n];
    for t in 0..h {
        let m = &mut mean[t * d..(t + 1) * d];
        for k in 0..n {
            for (mi, &c) in m.iter_mut().zip(components) {
                *mi += set.weights[k] * f64::from(set.at(k, t, c));
            }
        }
        let cov = &mut covariance[t * d * d..(t + 1) * d * d];
        for k in 0..n {
            for (i, &ci) in components.iter().enumerate() {
                let di = f64::from(set.at(k, t, ci)) - m[i];
                for (j, &cj) in components.iter().enumerate() {
                    cov[i * d + j] += set.weights[k] * di * (f64::from(set.at(k, t, cj)) - m[j]);
                }
            }
        }
        if !levels.is_empty() {
            for (i, &c) in components.iter().enumerate() {
                for (k, v) in column.iter_mut().enumerate() {
                    *v = f64::from(set.at(k, t, c));
                }
                let q = weighted_quantiles(&column, &set.weights, levels)
                    .map_err(|e| SummaryError::InvalidArgument(e.to_string()))?;
                for ((_, band), value) in quantiles.iter_mut().zip(q) {
                    band[t * d + i] = value;
                }
            }
        }
    }
    Ok(AgentStepSummary { mean, covariance, quantiles })
}

/// A representative trajectory and the probability mass it stands for.
#[derive(Debug, Clone, PartialEq)]
pub struct Representative {
    /// Index of the chosen sample in the set.
    pub sample: usize,
    /// Weight mass of its cluster (representatives sum to 1).
    pub probability: f64,
    /// Samples in its cluster.
    pub members: usize,
}

/// Lloyd iterations at most; k-means on a few hundred samples converges far sooner.
const MAX_ITERATIONS: usize = 100;

/// Up to `k` representative trajectories over `components` (all of them for a
/// joint representative, one agent's for a per-agent one), by seeded weighted
/// k-means; see the module docs. Fewer than `k` come back when fewer distinct
/// trajectories (with positive weight) exist.
pub fn representatives(
    set: &TrajectorySet<'_>,
    components: &[usize],
    k: usize,
    seed: u64,
) -> Result<Vec<Representative>, SummaryError> {
    set.check_components(components)?;
    if k == 0 {
        return Err(SummaryError::InvalidArgument("at least one representative is needed".into()));
    }
    let points = standardised_points(set, components);
    let dim = set.horizon * components.len();
    let live: Vec<usize> = (0..set.samples).filter(|&i| set.weights[i] > 0.0).collect();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut centroids = kmeans_plus_plus(&points, dim, &live, &set.weights, k, &mut rng);
    let mut assignment = vec![usize::MAX; set.samples];
    for _ in 0..MAX_ITERATIONS {
        let mut changed = false;
        for &i in &live {
            let best = nearest(&points[i * dim..(i + 1) * dim], &centroids, dim).0;
            if assignment[i] != best {
                assignment[i] = best;
                changed = true;
            }
        }
        if !changed {
            break;
        }
        let clusters = centroids.len() / dim;
        let mut sums = vec![0.0; clusters * dim];
        let mut mass = vec![0.0; clusters];
        for &i in &live {
            let c = assignment[i];
            mass[c] += set.weights[i];
            for (s, p) in sums[c * dim..(c + 1) * dim].iter_mut().zip(&points[i * dim..(i + 1) * dim]) {
                *s += set.weights[i] * p;
            }
        }
        for c in 0..clusters {
            // An emptied cluster keeps its old centroid; it is dropped at the end if still empty.
            if mass[c] > 0.0 {
                for (dst, s) in centroids[c * dim..(c + 1) * dim].iter_mut().zip(&sums[c * dim..(c + 1) * dim]) {
                    *dst = s / mass[c];
                }
            }
        }
    }
    let clusters = centroids.len() / dim;
    let mut out = Vec::with_capacity(clusters);
    for c in 0..clusters {
        let members: Vec<usize> = live.iter().copied().filter(|&i| assignment[i] == c).collect();
        if members.is_empty() {
            continue;
        }
        let centroid = &centroids[c * dim..(c + 1) * dim];
        let closest = members
            .iter()
            .copied()
            .map(|i| (i, squared_distance(&points[i * dim..(i + 1) * dim], centroid)))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
            .map(|(i, _)| i)
            .unwrap_or(members[0]);
        let probability = members.iter().map(|&i| set.weights[i]).sum();
        out.push(Representative { sample: closest, probability, members: members.len() });
    }
    out.sort_by(|a, b| b.probability.total_cmp(&a.probability).then(a.sample.cmp(&b.sample)));
    Ok(out)
}

/// Flattened `[samples, horizon * d]` points, each component divided by its
/// weighted standard deviation over all samples and steps (components without
/// spread are left unscaled).
fn standardised_points(set: &TrajectorySet<'_>, components: &[usize]) -> Vec<f64> {
    let d = components.len();
    let mut scale = vec![1.0; d];
    for (i, &c) in components.iter().enumerate() {
        let (mut mean, mut second) = (0.0, 0.0);
        for k in 0..set.samples {
            for t in 0..set.horizon {
                let v = f64::from(set.at(k, t, c));
                mean += set.weights[k] * v;
                second += set.weights[k] * v * v;
            }
        }
        let steps = set.horizon as f64;
        let (mean, second) = (mean / steps, second / steps);
        let std = (second - mean * mean).max(0.0).sqrt();
        if std > 1e-12 {
            scale[i] = std;
        }
    }
    let mut points = Vec::with_capacity(set.samples * set.horizon * d);
    for k in 0..set.samples {
        for t in 0..set.horizon {
            points.extend(components.iter().zip(&scale).map(|(&c, s)| f64::from(set.at(k, t, c)) / s));
        }
    }
    points
}

fn squared_distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Index of and squared distance to the nearest centroid (ties: lower index).
fn nearest(point: &[f64], centroids: &[f64], dim: usize) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (c, centroid) in centroids.chunks_exact(dim).enumerate() {
        let dist = squared_distance(point, centroid);
        if dist < best.1 {
            best = (c, dist);
        }
    }
    best
}

/// k-means++ seeding weighted by sample weight: the first centre is drawn by
/// weight, each next one with probability proportional to weight times the
/// squared distance to the nearest chosen centre. Stops early when every live
/// sample coincides with a chosen centre.
fn kmeans_plus_plus(
    points: &[f64],
    dim: usize,
    live: &[usize],
    weights: &[f64],
    k: usize,
    rng: &mut StdRng,
) -> Vec<f64> {
    let mut centroids = Vec::with_capacity(k * dim);
    let draw = |scores: &[f64], rng: &mut StdRng| -> Option<usize> {
        let total: f64 = scores.iter().sum();
        if total <= 0.0 || !total.is_finite() {
            return None;
        }
        let mut target = rng.random::<f64>() * total;
        for (j, s) in scores.iter().enumerate() {
            if *s > 0.0 {
                if target < *s {
                    return Some(j);
                }
                target -= s;
            }
        }
        // Rounding left a sliver of mass: take the last candidate with positive score.
        scores.iter().rposition(|s| *s > 0.0)
    };
    let first: Vec<f64> = live.iter().map(|&i| weights[i]).collect();
    let Some(j) = draw(&first, rng) else {
        return centroids;
    };
    centroids.extend_from_slice(&points[live[j] * dim..(live[j] + 1) * dim]);
    while centroids.len() < k * dim {
        let scores: Vec<f64> =
            live.iter().map(|&i| weights[i] * nearest(&points[i * dim..(i + 1) * dim], &centroids, dim).1).collect();
        match draw(&scores, rng) {
            Some(j) => centroids.extend_from_slice(&points[live[j] * dim..(live[j] + 1) * dim]),
            None => break,
        }
    }
    centroids
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::Rng;
    use rand_distr::{Distribution, Normal};

    /// Two well-separated bundles of 2-D trajectories: `n_up` going up with slope +1 and
    /// `n_down` going down, plus small noise.
    fn two_modes(n_up: usize, n_down: usize, horizon: usize, seed: u64) -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(seed);
        let noise = Normal::new(0.0f32, 0.05).unwrap();
        let mut v = Vec::new();
        for k in 0..n_up + n_down {
            let slope = if k < n_up { 1.0 } else { -1.0 };
            for t in 0..horizon {
                v.push(t as f32 + noise.sample(&mut rng));
                v.push(slope * t as f32 + noise.sample(&mut rng));
            }
        }
        v
    }

    #[test]
    fn shape_and_value_errors_are_reported() {
        let v = vec![0.0f32; 12];
        assert!(TrajectorySet::new(&v, 2, 3, 2, None).is_ok());
        assert!(matches!(TrajectorySet::new(&v, 2, 3, 3, None), Err(SummaryError::Shape(_))));
        assert!(matches!(TrajectorySet::new(&v, 0, 3, 2, None), Err(SummaryError::Shape(_))));
        let mut bad = v.clone();
        bad[7] = f32::NAN;
        assert_eq!(
            TrajectorySet::new(&bad, 2, 3, 2, None).unwrap_err(),
            SummaryError::NonFinite { what: "values", index: 7 }
        );
        assert!(TrajectorySet::new(&v, 2, 3, 2, Some(&[1.0, -1.0])).is_err());
        assert!(TrajectorySet::new(&v, 2, 3, 2, Some(&[0.0, 0.0])).is_err());
        assert!(TrajectorySet::new(&v, 2, 3, 2, Some(&[1.0])).is_err());
        let set = TrajectorySet::new(&v, 2, 3, 2, None).unwrap();
        assert!(summarise_agent(&set, &[2], &[]).is_err());
        assert!(summarise_agent(&set, &[], &[]).is_err());
        assert!(summarise_agent(&set, &[0], &[1.0]).is_err());
        assert!(summarise_agent(&set, &[0], &[f64::NAN]).is_err());
        assert!(representatives(&set, &[0], 0, 1).is_err());
    }

    #[test]
    fn summary_of_a_known_set() {
        // Three samples, one step, one component: values 1, 2, 6 with weights 1, 1, 2.
        let v = [1.0f32, 2.0, 6.0];
        let set = TrajectorySet::new(&v, 3, 1, 1, Some(&[1.0, 1.0, 2.0])).unwrap();
        let s = summarise_agent(&set, &[0], &[0.25, 0.5, 0.75]).unwrap();
        assert!((s.mean[0] - 3.75).abs() < 1e-12);
        // E[x^2] = (1 + 4 + 72) / 4 = 19.25; var = 19.25 - 3.75^2 = 5.1875.
        assert!((s.covariance[0] - 5.1875).abs() < 1e-12);
        // Inverse weighted CDF: 0.25 -> 1, 0.5 -> 2, 0.75 -> 6.
        let q: Vec<f64> = s.quantiles.iter().map(|(_, b)| b[0]).collect();
        assert_eq!(q, vec![1.0, 2.0, 6.0]);
    }

    #[test]
    fn covariance_of_correlated_components_and_agent_selection() {
        // Component 1 = 2 * component 0; component 2 is unrelated noise.
        let mut rng = StdRng::seed_from_u64(3);
        let normal = Normal::new(0.0f32, 1.0).unwrap();
        let mut v = Vec::new();
        for _ in 0..400 {
            let x = normal.sample(&mut rng);
            v.extend([x, 2.0 * x, normal.sample(&mut rng)]);
        }
        let set = TrajectorySet::new(&v, 400, 1, 3, None).unwrap();
        let s = summarise_agent(&set, &[1, 0], &[]).unwrap();
        let (var1, cov10, var0) = (s.covariance[0], s.covariance[1], s.covariance[3]);
        assert!((var1 - 4.0 * var0).abs() < 1e-3 * var1, "{var1} {var0}");
        assert!((cov10 - 2.0 * var0).abs() < 1e-3 * var1);
        assert_eq!(s.covariance[1], s.covariance[2]);
        assert_eq!(set.agent_block(2, &[2, 0]), vec![v[8], v[6]]);
    }

    #[test]
    fn representatives_find_both_modes_with_their_mass() {
        let (up, down, h) = (70, 30, 8);
        let v = two_modes(up, down, h, 5);
        let set = TrajectorySet::new(&v, up + down, h, 2, None).unwrap();
        let reps = representatives(&set, &[0, 1], 2, 11).unwrap();
        assert_eq!(reps.len(), 2);
        assert!((reps[0].probability - 0.7).abs() < 1e-9, "{reps:?}");
        assert!((reps[1].probability - 0.3).abs() < 1e-9);
        assert!(reps[0].sample < up && reps[1].sample >= up);
        assert_eq!(reps[0].members + reps[1].members, up + down);
        // Weights move the mass: make every "down" sample 10 times heavier.
        let w: Vec<f64> = (0..up + down).map(|k| if k < up { 1.0 } else { 10.0 }).collect();
        let set = TrajectorySet::new(&v, up + down, h, 2, Some(&w)).unwrap();
        let reps = representatives(&set, &[0, 1], 2, 11).unwrap();
        assert!((reps[0].probability - 300.0 / 370.0).abs() < 1e-9, "{reps:?}");
        assert!(reps[0].sample >= up);
    }

    #[test]
    fn identical_samples_give_a_single_representative() {
        let v = vec![1.5f32; 5 * 4 * 2];
        let set = TrajectorySet::new(&v, 5, 4, 2, None).unwrap();
        let reps = representatives(&set, &[0, 1], 3, 0).unwrap();
        assert_eq!(reps.len(), 1);
        assert!((reps[0].probability - 1.0).abs() < 1e-12);
        assert_eq!(reps[0].members, 5);
        // Zero-weight samples are never chosen.
        let mut v = vec![0.0f32; 3 * 2];
        v[4] = 100.0;
        let set = TrajectorySet::new(&v, 3, 1, 2, Some(&[1.0, 1.0, 0.0])).unwrap();
        let reps = representatives(&set, &[0], 3, 0).unwrap();
        assert!(reps.iter().all(|r| r.sample != 2));
    }

    proptest! {
        #[test]
        fn representatives_partition_the_mass(
            seed in 0u64..1000, n in 1usize..40, h in 1usize..5, k in 1usize..6,
        ) {
            let mut rng = StdRng::seed_from_u64(seed);
            let v: Vec<f32> = (0..n * h * 2).map(|_| rng.random_range(-3.0f32..3.0)).collect();
            let w: Vec<f64> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
            prop_assume!(w.iter().sum::<f64>() > 0.0);
            let set = TrajectorySet::new(&v, n, h, 2, Some(&w)).unwrap();
            let reps = representatives(&set, &[0, 1], k, seed).unwrap();
            prop_assert!(!reps.is_empty() && reps.len() <= k.min(n));
            let total: f64 = reps.iter().map(|r| r.probability).sum();
            prop_assert!((total - 1.0).abs() < 1e-9);
            prop_assert!(reps.windows(2).all(|p| p[0].probability >= p[1].probability));
            // Same seed, same answer.
            prop_assert_eq!(reps, representatives(&set, &[0, 1], k, seed).unwrap());
        }

        #[test]
        fn quantiles_are_ordered_and_within_the_sample_range(seed in 0u64..1000, n in 1usize..30) {
            let mut rng = StdRng::seed_from_u64(seed);
            let v: Vec<f32> = (0..n * 3).map(|_| rng.random_range(-5.0f32..5.0)).collect();
            let set = TrajectorySet::new(&v, n, 3, 1, None).unwrap();
            let s = summarise_agent(&set, &[0], &[0.05, 0.5, 0.95]).unwrap();
            for t in 0..3 {
                let col: Vec<f64> = (0..n).map(|k| f64::from(v[k * 3 + t])).collect();
                let lo = col.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = col.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let q: Vec<f64> = s.quantiles.iter().map(|(_, b)| b[t]).collect();
                prop_assert!(q[0] <= q[1] && q[1] <= q[2]);
                prop_assert!(q[0] >= lo && q[2] <= hi);
                prop_assert!(s.mean[t] >= lo - 1e-9 && s.mean[t] <= hi + 1e-9);
                prop_assert!(s.covariance[t] >= -1e-12);
            }
        }
    }
}
