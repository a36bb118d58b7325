//! Re-clustering of the particle cloud into mixture components (Vermaak et al. 2003, §3.3):
//! merge components that overlap, re-assign particles by k-means, split components that hold
//! two separated groups, and never exceed a cap on the number of components.
//!
//! The tests are geometric and use unweighted particle statistics (the filter re-clusters
//! right after its resampling step, when particles represent their component's distribution;
//! weighted statistics of a degenerate component would have near-zero spread and trigger
//! spurious splits). Distances are measured per state component in units of the particle
//! cloud's spread, so the rules do not depend on the state's units:
//!
//! `separation(A, B) = sqrt(Σ_k (μ_A,k - μ_B,k)² / (σ²_A,k + σ²_B,k))`.
//!
//! Two equal Gaussians form a unimodal mixture while their separation is below √2 ≈ 1.41, and
//! 2-means splits one Gaussian into halves about 1.9 apart, so the defaults merge below 1.5 and
//! split above 3.0 (hysteresis: a split is never undone by the next merge test).

use serde::{Deserialize, Serialize};

use super::TrackingError;

/// Variance floor in standardised units: two point masses at distinct places stay separate,
/// two at the same place merge.
const VAR_FLOOR: f64 = 1e-12;

/// When and how the filter re-clusters its particles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClusteringOptions {
    /// Re-cluster every this many steps (0 = never; components then change only by pruning).
    pub every: usize,
    /// Cap on the number of components (1 makes the filter a plain particle filter).
    pub max_components: usize,
    /// Fewest particles a component may be given; the effective cap is also limited to
    /// `particles / min_particles`, and a split needs this many particles on each side.
    pub min_particles: usize,
    /// Components closer than this separation are merged.
    pub merge_distance: f64,
    /// A component whose two 2-means halves are farther apart than this is split.
    pub split_distance: f64,
    /// Components whose mixture weight falls below this are pruned at re-clustering (their
    /// particles are re-drawn from the others); 0 prunes only components without mass.
    pub prune_weight: f64,
    /// Lloyd iterations of the k-means re-assignment and of the 2-means split test.
    pub kmeans_iterations: usize,
}

impl Default for ClusteringOptions {
    fn default() -> Self {
        Self {
            every: 5,
            max_components: 4,
            min_particles: 10,
            merge_distance: 1.5,
            split_distance: 3.0,
            prune_weight: 1e-3,
            kmeans_iterations: 10,
        }
    }
}

impl ClusteringOptions {
    /// One component and no re-clustering: a plain (single) particle filter.
    pub fn single() -> Self {
        Self { every: 0, max_components: 1, ..Self::default() }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), TrackingError> {
        let bad = |msg: &str| Err(TrackingError::InvalidOptions(format!("clustering: {msg}")));
        if self.max_components == 0 {
            return bad("max_components must be at least 1");
        }
        if self.min_particles == 0 {
            return bad("min_particles must be at least 1");
        }
        if !(self.merge_distance.is_finite() && self.merge_distance >= 0.0) {
            return bad("merge_distance must be finite and >= 0");
        }
        if !(self.split_distance.is_finite() && self.split_distance > self.merge_distance) {
            return bad("split_distance must be finite and larger than merge_distance");
        }
        if !(0.0..1.0).contains(&self.prune_weight) {
            return bad("prune_weight must be in [0, 1)");
        }
        if self.kmeans_iterations > 1000 {
            return bad("kmeans_iterations must be at most 1000");
        }
        Ok(())
    }

    /// The cap that applies to `particles` particles.
    pub fn effective_cap(&self, particles: usize) -> usize {
        self.max_components.min(particles / self.min_particles.max(1)).max(1)
    }
}

/// Result of a re-clustering: a component index per particle and a label per component.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reclustered {
    /// Component of each particle, in `0..labels.len()`.
    pub assignment: Vec<usize>,
    /// Stable label of each component (kept through merges by the larger part, new for splits).
    pub labels: Vec<u64>,
}

/// Unweighted mean and per-component variance of the member points.
fn moments(z: &[f64], dim: usize, members: &[usize]) -> (Vec<f64>, Vec<f64>) {
    let n = members.len().max(1) as f64;
    let mut mean = vec![0.0; dim];
    for &i in members {
        mean.iter_mut().zip(&z[i * dim..(i + 1) * dim]).for_each(|(m, x)| *m += x / n);
    }
    let mut var = vec![0.0; dim];
    for &i in members {
        var.iter_mut().zip(&z[i * dim..(i + 1) * dim]).zip(&mean).for_each(|((v, x), m)| *v += (x - m).powi(2) / n);
    }
    (mean, var)
}

/// Separation of two groups with means and per-component variances (see the module docs).
pub fn separation(mean_a: &[f64], var_a: &[f64], mean_b: &[f64], var_b: &[f64]) -> f64 {
    let mut sum = 0.0;
    for k in 0..mean_a.len() {
        let d = mean_a[k] - mean_b[k];
        if d != 0.0 {
            sum += d * d / (var_a[k] + var_b[k] + VAR_FLOOR);
        }
    }
    sum.sqrt()
}

/// Unweighted k-means (Lloyd) from the given centroids `[k, dim]`; returns the assignment.
/// Centroids of clusters that become empty stay where they were.
pub fn kmeans(points: &[f64], dim: usize, centroids: &mut [f64], iterations: usize) -> Vec<usize> {
    let n = points.len() / dim.max(1);
    let k = centroids.len() / dim.max(1);
    let mut assignment = vec![0usize; n];
    for iteration in 0..=iterations {
        let mut changed = false;
        for (i, p) in points.chunks_exact(dim).enumerate() {
            let mut best = (f64::INFINITY, 0);
            for (c, centre) in centroids.chunks_exact(dim).enumerate() {
                let d: f64 = p.iter().zip(centre).map(|(a, b)| (a - b) * (a - b)).sum();
                if d < best.0 {
                    best = (d, c);
                }
            }
            if assignment[i] != best.1 {
                changed = true;
                assignment[i] = best.1;
            }
        }
        if iteration == iterations || (iteration > 0 && !changed) {
            break;
        }
        let mut sums = vec![0.0; k * dim];
        let mut counts = vec![0usize; k];
        for (i, p) in points.chunks_exact(dim).enumerate() {
            counts[assignment[i]] += 1;
            sums[assignment[i] * dim..(assignment[i] + 1) * dim].iter_mut().zip(p).for_each(|(s, x)| *s += x);
        }
        for c in 0..k {
            if counts[c] > 0 {
                for j in 0..dim {
                    centroids[c * dim + j] = sums[c * dim + j] / counts[c] as f64;
                }
            }
        }
    }
    assignment
}

/// Points scaled per component by the cloud's spread (so distances are unit-free).
fn standardise(points: &[f64], dim: usize) -> Vec<f64> {
    let all: Vec<usize> = (0..points.len() / dim).collect();
    let (mean, var) = moments(points, dim, &all);
    let scale: Vec<f64> =
        var.iter().zip(&mean).map(|(v, m)| if v.sqrt() > 1e-9 * (1.0 + m.abs()) { v.sqrt() } else { 1.0 }).collect();
    points.chunks_exact(dim).flat_map(|p| p.iter().zip(&scale).map(|(x, s)| x / s).collect::<Vec<_>>()).collect()
}

/// A working cluster: members and label.
struct Group {
    label: u64,
    members: Vec<usize>,
}

/// Which stages a re-clustering runs.
#[derive(Debug, Clone, Copy)]
struct Stages {
    merge_close: bool,
    reassign: bool,
    split: bool,
}

fn check_input(points: &[f64], dim: usize, assignment: &[usize], labels: &[u64]) -> Result<(), TrackingError> {
    let bad = |msg: String| Err(TrackingError::InvalidConfig(format!("clustering: {msg}")));
    if dim == 0 || points.len() != assignment.len() * dim || assignment.is_empty() {
        return bad(format!("{} point values for {} particles of dimension {dim}", points.len(), assignment.len()));
    }
    if let Some(i) = points.iter().position(|v| !v.is_finite()) {
        return bad(format!("point value {i} is not finite"));
    }
    if let Some(a) = assignment.iter().find(|a| **a >= labels.len()) {
        return bad(format!("assignment {a} has no label ({} labels)", labels.len()));
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn run(
    points: &[f64],
    dim: usize,
    assignment: &[usize],
    labels: &[u64],
    next_label: &mut u64,
    cap: usize,
    options: &ClusteringOptions,
    stages: Stages,
) -> Result<Reclustered, TrackingError> {
    check_input(points, dim, assignment, labels)?;
    let cap = cap.max(1);
    let z = standardise(points, dim);
    let mut groups: Vec<Group> = labels.iter().map(|&label| Group { label, members: Vec::new() }).collect();
    for (i, &a) in assignment.iter().enumerate() {
        groups[a].members.push(i);
    }
    groups.retain(|g| !g.members.is_empty());

    // Merge: the closest pair while it overlaps, or while there are more groups than the cap.
    while groups.len() > 1 {
        let stats: Vec<(Vec<f64>, Vec<f64>)> = groups.iter().map(|g| moments(&z, dim, &g.members)).collect();
        let mut closest = (f64::INFINITY, 0, 1);
        for i in 0..groups.len() {
            for j in i + 1..groups.len() {
                let d = separation(&stats[i].0, &stats[i].1, &stats[j].0, &stats[j].1);
                if d < closest.0 {
                    closest = (d, i, j);
                }
            }
        }
        let (d, i, j) = closest;
        let must = groups.len() > cap;
        if !(must || (stages.merge_close && d < options.merge_distance)) {
            break;
        }
        let absorbed = groups.remove(j);
        let keeper = &mut groups[i];
        if absorbed.members.len() > keeper.members.len() {
            keeper.label = absorbed.label;
        }
        keeper.members.extend(absorbed.members);
    }

    // Re-assign every particle to the nearest component centre.
    if stages.reassign && groups.len() > 1 && options.kmeans_iterations > 0 {
        let mut centroids: Vec<f64> = groups.iter().flat_map(|g| moments(&z, dim, &g.members).0).collect();
        let new = kmeans(&z, dim, &mut centroids, options.kmeans_iterations);
        groups.iter_mut().for_each(|g| g.members.clear());
        for (i, &c) in new.iter().enumerate() {
            groups[c].members.push(i);
        }
        groups.retain(|g| !g.members.is_empty());
    }

    // Split components holding two separated groups, largest first, up to the cap.
    if stages.split {
        let mut order: Vec<usize> = (0..groups.len()).collect();
        order.sort_by_key(|&g| std::cmp::Reverse(groups[g].members.len()));
        for g in order {
            if groups.len() >= cap {
                break;
            }
            if let Some((a, b)) = try_split(&z, dim, &groups[g].members, options) {
                groups[g].members = a;
                groups.push(Group { label: *next_label, members: b });
                *next_label += 1;
            }
        }
    }

    let mut new_assignment = vec![0usize; assignment.len()];
    for (c, g) in groups.iter().enumerate() {
        for &i in &g.members {
            new_assignment[i] = c;
        }
    }
    Ok(Reclustered { assignment: new_assignment, labels: groups.iter().map(|g| g.label).collect() })
}

/// Within-group sum of squares of a two-way assignment.
fn two_way_sse(points: &[f64], dim: usize, halves: &[usize]) -> f64 {
    let mut sse = 0.0;
    for side in 0..2 {
        let members: Vec<usize> = (0..halves.len()).filter(|&i| halves[i] == side).collect();
        let (_, var) = moments(points, dim, &members);
        sse += members.len() as f64 * var.iter().sum::<f64>();
    }
    sse
}

/// 2-means inside one component; the halves if they are separated and large enough.
///
/// Lloyd's iterations only find a local optimum, so several starts are tried (the two ends of
/// every axis, and the farthest pair of points) and the split with the smallest within-group
/// sum of squares is kept.
fn try_split(
    z: &[f64],
    dim: usize,
    members: &[usize],
    options: &ClusteringOptions,
) -> Option<(Vec<usize>, Vec<usize>)> {
    if members.len() < 2 * options.min_particles {
        return None;
    }
    let local: Vec<f64> = members.iter().flat_map(|&i| z[i * dim..(i + 1) * dim].to_vec()).collect();
    let (mean, var) = moments(&local, dim, &(0..members.len()).collect::<Vec<_>>());
    let mut starts: Vec<Vec<f64>> = Vec::new();
    for axis in (0..dim).filter(|&k| var[k] > 0.0) {
        let mut c = [mean.clone(), mean.clone()].concat();
        c[axis] -= var[axis].sqrt();
        c[dim + axis] += var[axis].sqrt();
        starts.push(c);
    }
    let point = |i: usize| &local[i * dim..(i + 1) * dim];
    let dist = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
    let farthest =
        |from: &[f64]| (0..members.len()).max_by(|&a, &b| dist(point(a), from).total_cmp(&dist(point(b), from)));
    if let Some(first) = farthest(&mean)
        && let Some(second) = farthest(point(first))
    {
        starts.push([point(first), point(second)].concat());
    }
    let halves = starts
        .into_iter()
        .map(|mut c| kmeans(&local, dim, &mut c, options.kmeans_iterations.max(1)))
        .min_by(|a, b| two_way_sse(&local, dim, a).total_cmp(&two_way_sse(&local, dim, b)))?;
    let a: Vec<usize> = members.iter().zip(&halves).filter(|(_, h)| **h == 0).map(|(i, _)| *i).collect();
    let b: Vec<usize> = members.iter().zip(&halves).filter(|(_, h)| **h != 0).map(|(i, _)| *i).collect();
    if a.len() < options.min_particles || b.len() < options.min_particles {
        return None;
    }
    let (ma, va) = moments(z, dim, &a);
    let (mb, vb) = moments(z, dim, &b);
    (separation(&ma, &va, &mb, &vb) > options.split_distance).then_some((a, b))
}

/// Full re-clustering: merge overlapping components, k-means re-assignment, split separated
/// ones, all within `cap` components. `points [n, dim]` are the particles' current states,
/// `assignment [n]` their components and `labels` the components' labels; new components get
/// labels from `next_label` (which is advanced).
pub fn recluster(
    points: &[f64],
    dim: usize,
    assignment: &[usize],
    labels: &[u64],
    next_label: &mut u64,
    cap: usize,
    options: &ClusteringOptions,
) -> Result<Reclustered, TrackingError> {
    let stages = Stages { merge_close: true, reassign: true, split: true };
    run(points, dim, assignment, labels, next_label, cap, options, stages)
}

/// Only enforces the cap, by merging the closest components (used for initial beliefs with
/// more hypotheses than components).
pub fn merge_to_cap(
    points: &[f64],
    dim: usize,
    assignment: &[usize],
    labels: &[u64],
    cap: usize,
) -> Result<Reclustered, TrackingError> {
    let stages = Stages { merge_close: false, reassign: false, split: false };
    let mut unused = 0;
    run(points, dim, assignment, labels, &mut unused, cap, &ClusteringOptions::default(), stages)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    /// `n` 2-D points around `centre` with standard deviation `std`.
    fn blob(rng: &mut StdRng, n: usize, centre: [f64; 2], std: f64) -> Vec<f64> {
        (0..n)
            .flat_map(|_| {
                let (a, b): (f64, f64) = (rng.sample(StandardNormal), rng.sample(StandardNormal));
                [centre[0] + std * a, centre[1] + std * b]
            })
            .collect()
    }

    #[test]
    fn one_component_holding_two_blobs_is_split() {
        let mut rng = StdRng::seed_from_u64(0);
        let points = [blob(&mut rng, 40, [0.0, 0.0], 0.1), blob(&mut rng, 40, [2.0, 1.0], 0.1)].concat();
        let mut next = 7;
        let r = recluster(&points, 2, &[0; 80], &[3], &mut next, 4, &ClusteringOptions::default()).unwrap();
        assert_eq!(r.labels, vec![3, 7]);
        assert_eq!(next, 8);
        // Each blob ends up in one component.
        assert!(r.assignment[..40].iter().all(|&a| a == r.assignment[0]));
        assert!(r.assignment[40..].iter().all(|&a| a == r.assignment[40]));
        assert_ne!(r.assignment[0], r.assignment[40]);
    }

    #[test]
    fn a_single_gaussian_is_not_split() {
        let mut rng = StdRng::seed_from_u64(1);
        let points = blob(&mut rng, 200, [1.0, 2.0], 0.3);
        let mut next = 1;
        let r = recluster(&points, 2, &[0; 200], &[0], &mut next, 4, &ClusteringOptions::default()).unwrap();
        assert_eq!(r.labels, vec![0]);
    }

    #[test]
    fn overlapping_components_are_merged_and_distinct_ones_kept() {
        let mut rng = StdRng::seed_from_u64(2);
        // Components 0 and 1 sample the same blob; component 2 is far away.
        let points = [
            blob(&mut rng, 30, [0.0, 0.0], 0.2),
            blob(&mut rng, 30, [0.0, 0.0], 0.2),
            blob(&mut rng, 30, [5.0, 5.0], 0.2),
        ]
        .concat();
        let assignment: Vec<usize> = (0..90).map(|i| i / 30).collect();
        let mut next = 3;
        let r = recluster(&points, 2, &assignment, &[10, 11, 12], &mut next, 4, &ClusteringOptions::default()).unwrap();
        assert_eq!(r.labels.len(), 2, "{:?}", r.labels);
        assert!(r.labels.contains(&12));
        assert!(r.assignment[..60].iter().all(|&a| a == r.assignment[0]));
    }

    #[test]
    fn the_cap_is_enforced_by_merging_the_closest() {
        let mut rng = StdRng::seed_from_u64(3);
        let points = [
            blob(&mut rng, 20, [0.0, 0.0], 0.1),
            blob(&mut rng, 20, [1.0, 0.0], 0.1),
            blob(&mut rng, 20, [9.0, 0.0], 0.1),
        ]
        .concat();
        let assignment: Vec<usize> = (0..60).map(|i| i / 20).collect();
        let r = merge_to_cap(&points, 2, &assignment, &[0, 1, 2], 2).unwrap();
        assert_eq!(r.labels.len(), 2);
        assert!(r.assignment[..40].iter().all(|&a| a == r.assignment[0]), "the two near blobs merge");
        let r = merge_to_cap(&points, 2, &assignment, &[0, 1, 2], 1).unwrap();
        assert_eq!(r.labels.len(), 1);
        assert!(r.assignment.iter().all(|&a| a == 0));
    }

    #[test]
    fn point_masses_do_not_produce_nan() {
        // All particles identical: nothing to split, the two components merge.
        let points = vec![1.5; 40];
        let assignment: Vec<usize> = (0..20).map(|i| i / 10).collect();
        let mut next = 2;
        let r = recluster(&points, 2, &assignment, &[0, 1], &mut next, 4, &ClusteringOptions::default()).unwrap();
        assert_eq!(r.labels.len(), 1);
        // Two distinct point masses stay apart.
        let points = [vec![1.0; 20], vec![2.0; 20]].concat();
        let r = recluster(&points, 2, &assignment, &[0, 1], &mut next, 4, &ClusteringOptions::default()).unwrap();
        assert_eq!(r.labels.len(), 2);
    }

    #[test]
    fn invalid_input_is_an_error() {
        let mut next = 0;
        let opts = ClusteringOptions::default();
        assert!(recluster(&[], 2, &[], &[0], &mut next, 2, &opts).is_err());
        assert!(recluster(&[1.0, f64::NAN], 2, &[0], &[0], &mut next, 2, &opts).is_err());
        assert!(recluster(&[1.0, 2.0], 2, &[1], &[0], &mut next, 2, &opts).is_err());
        assert!(ClusteringOptions { max_components: 0, ..opts.clone() }.validate().is_err());
        assert!(ClusteringOptions { split_distance: 1.0, ..opts.clone() }.validate().is_err());
        assert!(ClusteringOptions { prune_weight: f64::NAN, ..opts.clone() }.validate().is_err());
        assert_eq!(opts.effective_cap(25), 2);
        assert_eq!(opts.effective_cap(5), 1);
    }
}
