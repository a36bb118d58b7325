//! [`MixtureFilter`]: the mixture particle filter of paper Section III-C (equations 6-8).
//!
//! # One step
//! [`MixtureFilter::step`] with an optional measurement `z_k` and optional exterior `e_{k-1}`:
//! 1. Maintenance of the representation left by the last update: every component whose
//!    effective sample size fell below `ess_threshold · n_c` is resampled (within the component,
//!    so one mode cannot starve another); every `clustering.every` steps the particles are
//!    re-clustered (merge, k-means re-assignment, split, cap; see [`super::clustering`]) and
//!    components lighter than `clustering.prune_weight` are pruned; then each component is
//!    resampled to an equal share of the particle budget if its count differs.
//!    Resampling lazily here, right before propagation, keeps the reported estimate on the
//!    lower-variance weighted particles.
//! 2. Prior update (eq. 7): exterior values are written into the newest state of every window,
//!    then ONE [`Proposal::propagate`] call moves all particles of all components.
//! 3. Measurement update (eq. 8), in log space: `ln w_i += ln f(z | x_i)`; each component's
//!    likelihood mass `L_n = Σ_i w_i f(z | x_i)` updates its mixture weight,
//!    `π_n ∝ π_n L_n` (Vermaak et al. 2003); the weights are renormalised within each component.
//!
//! # Degenerate input (all tested)
//! - Options with zero particles, an empty state (no agents), malformed beliefs, NaN or
//!   malformed measurements and exterior information are errors; a failing call leaves the
//!   filter unchanged (each step works on a copy that is committed at the end).
//! - An empty measurement (no channels) is a pure prediction step.
//! - A particle the proposal moves to a non-finite state gets zero weight and a copy of a
//!   finite particle's window (so the generator never sees NaN); its component loses that
//!   particle's prior mass. If every particle of every component diverges, the step fails with
//!   [`TrackingError::ProposalDiverged`].
//! - A component whose particles all have zero likelihood has collapsed: it is removed and its
//!   particle budget is re-drawn from the surviving components at the next step.
//! - If the measurement has zero likelihood under every particle (all log weights `-inf`), it
//!   is rejected ([`MeasurementOutcome::Rejected`]) and the step is a pure prediction step;
//!   the caller may [`MixtureFilter::reinitialise`] from a new belief.
//!
//! # Staying locked (all optional, see [`FilterOptions`])
//! - **Roughening** ([`Roughening`]): after resampling, the copies are jittered by a fraction of
//!   their component's spread, so a too-sharp proposal does not shrink a component to a few
//!   distinct histories.
//! - **Gating** ([`GatingOptions`], [`super::gating`]): between the prior update and the
//!   measurement update, each channel group and then the accepted channels jointly are tested
//!   against the predictive distribution (particle spread plus measurement noise); rejected
//!   channels are left out of the update. A measurement rejected outright leaves the step a
//!   pure prediction step, bit for bit (the gate draws no random numbers).
//! - **Re-acquisition**: after `reacquire_after` consecutive rejected measurements the next
//!   measurement that fails is not rejected: the particles are re-seeded around it (each window
//!   shifted rigidly so its newest state is the measurement plus a draw of its noise) and it is
//!   applied.
//!
//! # Memory
//! A filter holds, per particle, its history window (`H · S · 4` bytes) and one log weight
//! (8 bytes): 88 bytes for the Lotka-Volterra sizes (H = 10, S = 2), 488 bytes for the vehicle
//! sizes (H = 10, S = 12); plus 32 bytes per component and under 768 bytes fixed (options, the
//! random generator, two `Arc`s). 100 LV particles take under 10 kB, so a server can hold
//! thousands. A step temporarily needs about twice that (the working copy and buffers).

use std::sync::Arc;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::TrackingError;
use super::clustering::{self, ClusteringOptions};
use super::gating::{self, ComponentMoments, GateDecision, GatingOptions};
use super::measurement::{Measurement, MeasurementModel};
use super::proposal::{Exterior, Proposal, StateScale, slide_windows};
use super::resampling::{self, ResamplingScheme};
use gantrack_core::stats::{log_sum_exp, weighted_quantiles};

/// Smallest value of a relative (positive) state component in an initial belief.
pub const POSITIVE_FLOOR: f32 = 1e-3;
/// Most particles one filter may hold (bounds the memory a request can ask for).
pub const MAX_PARTICLES: usize = 1 << 20;
/// Most values `K · horizon · S` one [`MixtureFilter::sample_futures`] call may return.
pub const MAX_FUTURE_VALUES: usize = 1 << 26;

/// Settings of a filter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterOptions {
    /// Total particles over all components (the budget kept after every maintenance).
    pub particles: usize,
    /// Seed of the filter's random generator (propagation and resampling).
    pub seed: u64,
    /// Resampling scheme (systematic by default).
    pub resampling: ResamplingScheme,
    /// A component is resampled when its ESS falls below this fraction of its particles.
    pub ess_threshold: f64,
    /// Re-clustering, merge/split rules and the component cap.
    pub clustering: ClusteringOptions,
    /// Roughening (jitter) of the particles of every component that was resampled; off when
    /// `None`.
    #[serde(default)]
    pub roughening: Option<Roughening>,
    /// Outlier gating of measurements and re-acquisition after a run of rejections; off when
    /// `None` (then only a measurement of zero likelihood everywhere is rejected).
    #[serde(default)]
    pub gating: Option<GatingOptions>,
    /// How roughening and re-acquisition move each state component (empty: all absolute).
    #[serde(default)]
    pub scales: Vec<StateScale>,
    /// The guided proposal: a measured component with additive process noise `q` and
    /// independent Gaussian measurement noise `r` is drawn from its posterior given the
    /// measurement, `N(m + k (z - m), k r)` with `k = q² / (q² + r)` around the generator's
    /// sample `m`, and the particle weighted by the predictive `N(z; m, q² + r)` (the locally
    /// optimal proposal for that noise, Doucet, Godsill, Andrieu 2000) instead of being drawn
    /// blindly and weighted by `N(z; x, r)`. With many precisely measured components (the
    /// six-car scene measures 17) the blind draw leaves almost every particle far from the
    /// measurement in some component and the weights collapse; the guided draw does not.
    /// Components rejected by the gate, unmeasured ones and steps without a measurement are
    /// drawn exactly as without this option (the same random numbers: a rejected measurement
    /// still leaves the filter as a prediction step would).
    #[serde(default)]
    pub guided: bool,
}

impl Default for FilterOptions {
    fn default() -> Self {
        Self {
            particles: 100,
            seed: 0,
            resampling: ResamplingScheme::Systematic,
            ess_threshold: 0.5,
            clustering: ClusteringOptions::default(),
            roughening: None,
            gating: None,
            scales: Vec::new(),
            guided: false,
        }
    }
}

/// Roughening after resampling (Gordon, Salmond and Smith 1993, "Novel approach to
/// nonlinear/non-Gaussian Bayesian state estimation", section 4): every particle of a
/// component that was just resampled is shifted, its whole history window rigidly, by
/// `N(0, σ_k²)` per state component `k` with `σ_k = K · E_k · n^(-1/d)`, where `E_k` is the
/// range of the component's current states in `k` (in log space for a relative component),
/// `n` its particles and `d` the number of perturbed components. Resampling copies particles;
/// roughening gives the copies back a spread of their own, so a component does not shrink to a
/// few distinct histories (sample impoverishment) when its proposal is too sharp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Roughening {
    /// The tuning constant `K` (Gordon et al. use 0.2); 0 turns roughening off.
    pub constant: f64,
}

impl Default for Roughening {
    fn default() -> Self {
        Self { constant: 0.2 }
    }
}

impl FilterOptions {
    /// Default options with `particles` particles and `seed`.
    pub fn new(particles: usize, seed: u64) -> Self {
        Self { particles, seed, ..Self::default() }
    }

    /// A plain particle filter: one component, no re-clustering.
    pub fn single(particles: usize, seed: u64) -> Self {
        Self { clustering: ClusteringOptions::single(), ..Self::new(particles, seed) }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), TrackingError> {
        if self.particles == 0 {
            return Err(TrackingError::InvalidOptions("at least one particle is needed".into()));
        }
        if self.particles > MAX_PARTICLES {
            return Err(TrackingError::InvalidOptions(format!(
                "{} particles exceed the limit {MAX_PARTICLES}",
                self.particles
            )));
        }
        if !(0.0..=1.0).contains(&self.ess_threshold) {
            return Err(TrackingError::InvalidOptions(format!(
                "ess_threshold {} is outside [0, 1]",
                self.ess_threshold
            )));
        }
        if let Some(r) = &self.roughening
            && !(r.constant.is_finite() && r.constant >= 0.0)
        {
            return Err(TrackingError::InvalidOptions(format!(
                "roughening constant {} must be finite and >= 0",
                r.constant
            )));
        }
        self.clustering.validate()
    }

    /// Checks the options that depend on the state size.
    fn validate_for(&self, state_dim: usize) -> Result<(), TrackingError> {
        self.validate()?;
        if !self.scales.is_empty() && self.scales.len() != state_dim {
            return Err(TrackingError::InvalidOptions(format!(
                "{} state scales for state dimension {state_dim}",
                self.scales.len()
            )));
        }
        if let Some(g) = &self.gating {
            g.validate(state_dim)?;
        }
        Ok(())
    }

    /// The scale of component `k`.
    fn scale(&self, k: usize) -> StateScale {
        self.scales.get(k).copied().unwrap_or(StateScale::Absolute)
    }
}

/// One initial hypothesis: a history window shifted per particle by `N(0, diag(spread²))`.
///
/// The whole window moves with the particle's draw (a rigid shift), so each particle's
/// history keeps the shape (the velocities) the generator conditions on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hypothesis {
    /// History window `[H, S]`, oldest first.
    pub window: Vec<f32>,
    /// Standard deviation of the shift per state component `[S]` (0 = exact).
    pub spread: Vec<f32>,
    /// Prior weight (any non-negative scale; normalised over the hypotheses).
    pub weight: f64,
}

/// The belief a filter starts from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum InitialBelief {
    /// One component per hypothesis (merged down to the component cap if there are more).
    Hypotheses(Vec<Hypothesis>),
    /// Explicit particles in one component: windows `[n, H, S]` and log weights `[n]`.
    Particles {
        /// History windows, `[n, H, S]`.
        windows: Vec<f32>,
        /// Log weights (any offset; `-inf` allowed, not all).
        log_weights: Vec<f64>,
    },
}

impl InitialBelief {
    /// One hypothesis: a known history window with a spread.
    pub fn history(window: Vec<f32>, spread: Vec<f32>) -> Self {
        Self::Hypotheses(vec![Hypothesis { window, spread, weight: 1.0 }])
    }

    /// From a single state (e.g. a first measurement): the window repeats it `history_len`
    /// times (zero velocity), with a spread.
    pub fn stationary(state: &[f32], spread: Vec<f32>, history_len: usize) -> Self {
        Self::history(state.repeat(history_len), spread)
    }
}

/// What the measurement update did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum MeasurementOutcome {
    /// No measurement (or an empty one): a pure prediction step.
    NoMeasurement,
    /// Applied (possibly only the channels that passed the gate, see
    /// [`StepReport::gate`]); `log_evidence = ln f(z_k | z^{k-1})` of what was applied, under
    /// the filter's prior.
    Applied {
        /// Log predictive likelihood of the measurement.
        log_evidence: f64,
    },
    /// The measurement was ignored: the step is exactly a pure prediction step.
    Rejected {
        /// Why.
        reason: Rejection,
    },
}

/// Why a measurement was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Rejection {
    /// Every channel group failed the gate (or the joint test failed).
    Gate,
    /// Every particle had zero likelihood.
    ZeroLikelihood,
}

/// Estimate of one mixture component.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ComponentEstimate {
    /// Stable label (kept through merges and re-clustering; new for splits).
    pub label: u64,
    /// Mixture weight `π_n`.
    pub weight: f64,
    /// Particles of the component.
    pub particles: usize,
    /// Weighted mean of the current state `[S]`.
    pub mean: Vec<f64>,
    /// Weighted covariance `[S, S]` row-major (population form).
    pub covariance: Vec<f64>,
    /// Effective sample size `1 / Σ w_i²` of its current weights, in `[1, particles]`.
    pub ess: f64,
}

/// The filter's posterior summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// Steps taken since creation.
    pub step: u64,
    /// Mixture mean `[S]`.
    pub mean: Vec<f64>,
    /// Mixture covariance `[S, S]` (within- plus between-component spread).
    pub covariance: Vec<f64>,
    /// Per component.
    pub components: Vec<ComponentEstimate>,
}

impl Estimate {
    /// Mixture weights in component order.
    pub fn mixture_weights(&self) -> Vec<f64> {
        self.components.iter().map(|c| c.weight).collect()
    }
}

/// What one step did, and the estimate after it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    /// Step index after this step.
    pub step: u64,
    /// The measurement update's outcome.
    pub measurement: MeasurementOutcome,
    /// Components resampled (ESS-triggered or to rebalance) before propagation.
    pub resampled_components: usize,
    /// Whether the particles were re-clustered before propagation.
    pub reclustered: bool,
    /// Labels of components removed (collapsed or pruned as too light).
    pub pruned: Vec<u64>,
    /// Particles whose proposed state was non-finite (given zero weight).
    pub dropped_particles: usize,
    /// Components roughened after resampling.
    #[serde(default)]
    pub roughened_components: usize,
    /// The gate's decision, when gating is on and a measurement was given.
    #[serde(default)]
    pub gate: Option<GateDecision>,
    /// The filter re-seeded its particles around this measurement after a run of rejections.
    #[serde(default)]
    pub reacquired: bool,
    /// Consecutive rejected measurements after this step (0 after an applied one).
    #[serde(default)]
    pub consecutive_rejections: usize,
    /// Estimate after the step.
    pub estimate: Estimate,
}

/// `K` sampled futures from the posterior.
#[derive(Debug, Clone, PartialEq)]
pub struct Futures {
    /// Number of futures `K`.
    pub samples: usize,
    /// Steps per future.
    pub horizon: usize,
    /// State components.
    pub state_dim: usize,
    /// `[K, horizon, S]`, grouped by ancestor particle (components in order).
    pub states: Vec<f32>,
    /// Label of the component each future started from `[K]`.
    pub components: Vec<u64>,
}

/// All particles' current states and weights (for plots and evaluation).
#[derive(Debug, Clone, PartialEq)]
pub struct ParticleSnapshot {
    /// State components.
    pub state_dim: usize,
    /// Current states `[n, S]`.
    pub states: Vec<f32>,
    /// Absolute log weights `ln π_c + ln w_i` (log-sum-exp 0 over all particles).
    pub log_weights: Vec<f64>,
    /// Component index of each particle (index into [`Estimate::components`]).
    pub components: Vec<usize>,
}

#[derive(Debug, Clone, PartialEq)]
struct Component {
    label: u64,
    /// `ln π_n`.
    log_weight: f64,
    start: usize,
    len: usize,
}

/// A component to be assembled: source particle indices with their (unnormalised) log weights.
struct Draft {
    label: u64,
    log_weight: f64,
    particles: Vec<(usize, f64)>,
}

/// Process noise the proposal left out for the guided draw (see [`FilterOptions::guided`]).
struct Deferred {
    /// Standard deviation per state component (0: not deferred).
    q: Vec<f32>,
    /// The standard normal draws `[n, S]`.
    eps: Vec<f32>,
}

/// Everything a step changes; cloned at the start of a step and committed at the end.
#[derive(Debug, Clone)]
struct State {
    h: usize,
    s: usize,
    windows: Vec<f32>,
    /// Within-component log weights (log-sum-exp 0 per component).
    log_weights: Vec<f64>,
    components: Vec<Component>,
    rng: StdRng,
    step: u64,
    next_label: u64,
    since_clustering: usize,
    consecutive_rejections: usize,
}

/// The mixture particle filter (see the module docs). `Send + Sync`; cheap to hold by the
/// thousand (the proposal and measurement model are shared `Arc`s).
#[derive(Clone)]
pub struct MixtureFilter {
    proposal: Arc<dyn Proposal>,
    measurement: Arc<dyn MeasurementModel>,
    options: FilterOptions,
    state: State,
}

impl std::fmt::Debug for MixtureFilter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MixtureFilter")
            .field("proposal", &self.proposal.name())
            .field("particles", &self.state.log_weights.len())
            .field("components", &self.state.components.len())
            .field("step", &self.state.step)
            .finish()
    }
}

fn normalise_in_place(values: &mut [f64]) -> f64 {
    let total = log_sum_exp(values);
    if total.is_finite() {
        values.iter_mut().for_each(|v| *v -= total);
    }
    total
}

/// Equal shares of `total` for `m` parts (the first `total % m` get one more).
fn budgets(total: usize, m: usize) -> Vec<usize> {
    (0..m).map(|i| total / m + usize::from(i < total % m)).collect()
}

impl State {
    fn particle_count(&self) -> usize {
        self.log_weights.len()
    }

    fn newest(&self, i: usize) -> &[f32] {
        let (h, s) = (self.h, self.s);
        &self.windows[(i * h + h - 1) * s..(i * h + h) * s]
    }

    fn newest_states(&self) -> Vec<f32> {
        (0..self.particle_count()).flat_map(|i| self.newest(i).to_vec()).collect()
    }

    fn component_of(&self) -> Vec<usize> {
        let mut of = vec![0; self.particle_count()];
        for (c, comp) in self.components.iter().enumerate() {
            of[comp.start..comp.start + comp.len].iter_mut().for_each(|o| *o = c);
        }
        of
    }

    fn absolute_log_weights(&self) -> Vec<f64> {
        let mut out = self.log_weights.clone();
        for comp in &self.components {
            out[comp.start..comp.start + comp.len].iter_mut().for_each(|l| *l += comp.log_weight);
        }
        out
    }

    /// Rebuilds the buffers from drafts (dropping drafts without particles or mass) and
    /// normalises all weights.
    fn assemble(&mut self, drafts: Vec<Draft>) {
        let hs = self.h * self.s;
        let total: usize = drafts.iter().map(|d| d.particles.len()).sum();
        let mut windows = Vec::with_capacity(total * hs);
        let mut log_weights = Vec::with_capacity(total);
        let mut components = Vec::with_capacity(drafts.len());
        for d in drafts {
            let mut lw: Vec<f64> = d.particles.iter().map(|p| p.1).collect();
            if d.particles.is_empty() || d.log_weight == f64::NEG_INFINITY || !normalise_in_place(&mut lw).is_finite() {
                continue;
            }
            let start = log_weights.len();
            for &(src, _) in &d.particles {
                windows.extend_from_slice(&self.windows[src * hs..(src + 1) * hs]);
            }
            log_weights.extend(lw);
            components.push(Component { label: d.label, log_weight: d.log_weight, start, len: d.particles.len() });
        }
        let mut lp: Vec<f64> = components.iter().map(|c| c.log_weight).collect();
        normalise_in_place(&mut lp);
        components.iter_mut().zip(lp).for_each(|(c, l)| c.log_weight = l);
        self.windows = windows;
        self.log_weights = log_weights;
        self.components = components;
    }

    /// Drafts that keep every component as it is.
    fn drafts(&self) -> Vec<Draft> {
        self.components
            .iter()
            .map(|c| Draft {
                label: c.label,
                log_weight: c.log_weight,
                particles: (c.start..c.start + c.len).map(|i| (i, self.log_weights[i])).collect(),
            })
            .collect()
    }

    fn ess(&self, comp: &Component) -> f64 {
        let lw = &self.log_weights[comp.start..comp.start + comp.len];
        1.0 / lw.iter().map(|l| (2.0 * l).exp()).sum::<f64>()
    }

    /// Resamples the components for which `target(c)` gives a count; returns their labels.
    fn resample_where(
        &mut self,
        scheme: ResamplingScheme,
        target: impl Fn(&State, usize) -> Option<usize>,
    ) -> Result<Vec<u64>, TrackingError> {
        let mut drafts = self.drafts();
        let mut labels = Vec::new();
        for (c, draft) in drafts.iter_mut().enumerate() {
            let Some(n_out) = target(self, c) else { continue };
            let comp = &self.components[c];
            let lw = &self.log_weights[comp.start..comp.start + comp.len];
            let ancestors = resampling::resample_log(scheme, lw, n_out, &mut self.rng)?;
            let uniform = -(n_out as f64).ln();
            draft.particles = ancestors.into_iter().map(|a| (comp.start + a, uniform)).collect();
            labels.push(comp.label);
        }
        if !labels.is_empty() {
            self.assemble(drafts);
        }
        Ok(labels)
    }

    /// Step 1 of the module docs.
    fn maintain(&mut self, options: &FilterOptions, report: &mut StepReport) -> Result<(), TrackingError> {
        let threshold = options.ess_threshold;
        let mut resampled = self.resample_where(options.resampling, |st, c| {
            let comp = &st.components[c];
            (st.ess(comp) < threshold * comp.len as f64).then_some(comp.len)
        })?;
        let every = options.clustering.every;
        self.since_clustering += 1;
        if every > 0 && self.since_clustering >= every {
            self.since_clustering = 0;
            self.recluster(options, report)?;
            report.reclustered = true;
        }
        let shares = budgets(options.particles, self.components.len());
        let rebalanced =
            self.resample_where(options.resampling, |st, c| (st.components[c].len != shares[c]).then_some(shares[c]))?;
        report.resampled_components += resampled.len() + rebalanced.len();
        if let Some(r) = options.roughening.as_ref().filter(|r| r.constant > 0.0) {
            resampled.extend(rebalanced);
            for c in 0..self.components.len() {
                if resampled.contains(&self.components[c].label) {
                    self.roughen(c, r.constant, options);
                    report.roughened_components += 1;
                }
            }
        }
        Ok(())
    }

    /// Shifts every particle window of component `c` by the roughening jitter (see
    /// [`Roughening`]).
    fn roughen(&mut self, c: usize, constant: f64, options: &FilterOptions) {
        let (h, s) = (self.h, self.s);
        let (start, len) = (self.components[c].start, self.components[c].len);
        if len < 2 {
            return;
        }
        // Per component: the scale actually used (relative falls back to absolute if a state
        // is not positive) and the jitter's standard deviation.
        let mut plan: Vec<(StateScale, f64)> = Vec::with_capacity(s);
        for k in 0..s {
            let mut scale = options.scale(k);
            let values: Vec<f64> = (start..start + len).map(|i| self.newest(i)[k] as f64).collect();
            if scale == StateScale::Relative && values.iter().any(|v| v.is_nan() || *v <= 0.0) {
                scale = StateScale::Absolute;
            }
            let mapped: Vec<f64> = match scale {
                StateScale::Relative => values.iter().map(|v| v.ln()).collect(),
                _ => values,
            };
            let (lo, hi) = mapped.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
            plan.push((scale, if hi > lo { hi - lo } else { 0.0 }));
        }
        let d = plan.iter().filter(|(scale, range)| *scale != StateScale::Fixed && *range > 0.0).count();
        if d == 0 {
            return;
        }
        let factor = constant * (len as f64).powf(-1.0 / d as f64);
        for i in start..start + len {
            for (k, &(scale, range)) in plan.iter().enumerate() {
                if scale == StateScale::Fixed || range == 0.0 {
                    continue;
                }
                let delta = factor * range * self.rng.sample::<f64, _>(StandardNormal);
                let window = &mut self.windows[i * h * s..(i + 1) * h * s];
                for t in 0..h {
                    let v = &mut window[t * s + k];
                    let moved = match scale {
                        StateScale::Relative => (*v as f64 * delta.exp()) as f32,
                        _ => (*v as f64 + delta) as f32,
                    };
                    if moved.is_finite() {
                        *v = moved;
                    }
                }
            }
        }
    }

    /// Predictive moments of every component (for the gate).
    fn component_moments(&self) -> Vec<ComponentMoments> {
        self.components
            .iter()
            .map(|c| {
                let (mean, covariance) = self.moments(c);
                ComponentMoments { weight: c.log_weight.exp(), mean, covariance }
            })
            .collect()
    }

    /// Re-seeds every particle around a measurement after a run of rejections: each window is
    /// shifted rigidly (per measured component, in the component's scale) so that its newest
    /// state equals the measured value plus a draw of the measurement noise; unmeasured and
    /// fixed components keep their values. All particles then form one component with equal
    /// weights.
    fn reacquire(&mut self, channels: &[usize], values: &[f64], noise: &[f64], options: &FilterOptions) {
        let (h, s, n) = (self.h, self.s, self.particle_count());
        let m = channels.len();
        for i in 0..n {
            for (p, &k) in channels.iter().enumerate() {
                let scale = options.scale(k);
                let eps: f64 = self.rng.sample(StandardNormal);
                if scale == StateScale::Fixed {
                    continue;
                }
                let target = values[p] + noise[p * m + p].max(0.0).sqrt() * eps;
                let current = self.newest(i)[k] as f64;
                let window = &mut self.windows[i * h * s..(i + 1) * h * s];
                let relative = scale == StateScale::Relative;
                if relative && !(target > 0.0 && current > 0.0) {
                    continue;
                }
                for t in 0..h {
                    let v = &mut window[t * s + k];
                    let moved = if relative {
                        (*v as f64 * target / current) as f32
                    } else {
                        (*v as f64 + target - current) as f32
                    };
                    if moved.is_finite() {
                        *v = moved;
                    }
                }
            }
        }
        let label = self.next_label;
        self.next_label += 1;
        self.log_weights = vec![-(n as f64).ln(); n];
        self.components = vec![Component { label, log_weight: 0.0, start: 0, len: n }];
    }

    fn recluster(&mut self, options: &FilterOptions, report: &mut StepReport) -> Result<(), TrackingError> {
        let points: Vec<f64> = self.newest_states().into_iter().map(f64::from).collect();
        let labels: Vec<u64> = self.components.iter().map(|c| c.label).collect();
        let cap = options.clustering.effective_cap(options.particles);
        let result = clustering::recluster(
            &points,
            self.s,
            &self.component_of(),
            &labels,
            &mut self.next_label,
            cap,
            &options.clustering,
        )?;
        self.regroup(&result.assignment, &result.labels);
        // Prune components too light to be worth a particle budget (never the heaviest).
        let heaviest = self.components.iter().map(|c| c.log_weight).fold(f64::NEG_INFINITY, f64::max);
        let floor = options.clustering.prune_weight.ln();
        let light: Vec<u64> = self
            .components
            .iter()
            .filter(|c| c.log_weight < floor && c.log_weight < heaviest)
            .map(|c| c.label)
            .collect();
        if !light.is_empty() {
            let drafts = self.drafts().into_iter().filter(|d| !light.contains(&d.label)).collect();
            self.assemble(drafts);
            report.pruned.extend(light);
        }
        Ok(())
    }

    /// Regroups particles by a new assignment, carrying their absolute weights.
    fn regroup(&mut self, assignment: &[usize], labels: &[u64]) {
        let absolute = self.absolute_log_weights();
        let mut drafts: Vec<Draft> =
            labels.iter().map(|&label| Draft { label, log_weight: 0.0, particles: Vec::new() }).collect();
        for (i, &a) in assignment.iter().enumerate() {
            drafts[a].particles.push((i, absolute[i]));
        }
        for d in &mut drafts {
            let lw: Vec<f64> = d.particles.iter().map(|p| p.1).collect();
            d.log_weight = log_sum_exp(&lw);
        }
        self.assemble(drafts);
    }

    /// Removes components without mass; returns their labels.
    fn prune_collapsed(&mut self) -> Vec<u64> {
        let dead: Vec<u64> =
            self.components.iter().filter(|c| c.log_weight == f64::NEG_INFINITY).map(|c| c.label).collect();
        if !dead.is_empty() {
            let drafts = self.drafts();
            self.assemble(drafts);
        }
        dead
    }

    /// Step 2: the one batched prior update (counts dropped particles in the report).
    fn propagate(
        &mut self,
        proposal: &dyn Proposal,
        exterior: Option<&Exterior>,
        report: &mut StepReport,
        defer: Option<&[bool]>,
    ) -> Result<Option<Deferred>, TrackingError> {
        let (h, s, n) = (self.h, self.s, self.particle_count());
        if let Some(e) = exterior {
            for i in 0..n {
                let newest = &mut self.windows[(i * h + h - 1) * s..(i * h + h) * s];
                for (&c, &v) in e.components.iter().zip(&e.values) {
                    newest[c] = v;
                }
            }
        }
        let mut next = vec![0.0f32; n * s];
        let mut deferred = None;
        match defer {
            Some(mask) => {
                let mut eps = vec![0.0f32; n * s];
                let q = proposal.propagate_deferring(
                    &self.windows,
                    n,
                    exterior,
                    &mut self.rng,
                    &mut next,
                    mask,
                    &mut eps,
                )?;
                deferred = q.map(|q| Deferred { q, eps });
            }
            None => proposal.propagate(&self.windows, n, exterior, &mut self.rng, &mut next)?,
        }
        let finite = |i: usize| next[i * s..(i + 1) * s].iter().all(|v| v.is_finite());
        let flags: Vec<bool> = (0..n).map(finite).collect();
        if !flags.iter().any(|f| *f) {
            return Err(TrackingError::ProposalDiverged(n));
        }
        for c in 0..self.components.len() {
            let (start, len) = (self.components[c].start, self.components[c].len);
            let good: Vec<usize> = (start..start + len).filter(|&i| flags[i]).collect();
            if good.is_empty() {
                self.components[c].log_weight = f64::NEG_INFINITY;
                continue;
            }
            if good.len() == len {
                continue;
            }
            for (k, i) in (start..start + len).filter(|&i| !flags[i]).enumerate() {
                // Zero weight, and a finite stand-in so no later call sees a non-finite window.
                let src = good[k % good.len()];
                self.windows.copy_within(src * h * s..(src + 1) * h * s, i * h * s);
                next.copy_within(src * s..(src + 1) * s, i * s);
                if let Some(d) = &mut deferred {
                    d.eps.copy_within(src * s..(src + 1) * s, i * s);
                }
                self.log_weights[i] = f64::NEG_INFINITY;
                report.dropped_particles += 1;
            }
            let remaining = normalise_in_place(&mut self.log_weights[start..start + len]);
            self.components[c].log_weight += remaining;
        }
        let mut lp: Vec<f64> = self.components.iter().map(|c| c.log_weight).collect();
        normalise_in_place(&mut lp);
        self.components.iter_mut().zip(lp).for_each(|(c, l)| c.log_weight = l);
        slide_windows(&mut self.windows, n, h, s, &next);
        report.pruned.extend(self.prune_collapsed());
        if deferred.is_some() && self.particle_count() != n {
            // A pruned component took particles with it: draw the deferred noise blindly.
            if let Some(d) = deferred.take() {
                self.add_deferred(&d, &[]);
            }
        }
        Ok(deferred)
    }

    /// Adds the deferred noise `q ε` to every deferred component not in `guided` (the blind
    /// draw, bit for bit what [`Proposal::propagate`] would have given).
    fn add_deferred(&mut self, d: &Deferred, guided: &[usize]) {
        let (h, s) = (self.h, self.s);
        for i in 0..self.particle_count() {
            let newest = &mut self.windows[(i * h + h - 1) * s..(i * h + h) * s];
            for (c, v) in newest.iter_mut().enumerate() {
                if d.q[c] > 0.0 && !guided.contains(&c) {
                    *v += d.q[c] * d.eps[i * s + c];
                }
            }
        }
    }

    /// The guided draw of the components `guided` (state component, measured value, noise
    /// variance) from their posterior given the measurement; returns each particle's log
    /// predictive likelihood of those values, `Σ ln N(z_c; m_c, q_c² + r_c)`.
    fn draw_guided(&mut self, d: &Deferred, guided: &[(usize, f64, f64)]) -> Vec<f64> {
        let (h, s) = (self.h, self.s);
        let n = self.particle_count();
        let mut ll = vec![0.0f64; n];
        for (i, l) in ll.iter_mut().enumerate() {
            let newest = &mut self.windows[(i * h + h - 1) * s..(i * h + h) * s];
            for &(c, z, r) in guided {
                let q2 = f64::from(d.q[c]).powi(2);
                let var = q2 + r;
                let m = f64::from(newest[c]);
                let k = q2 / var;
                let x = m + k * (z - m) + (k * r).sqrt() * f64::from(d.eps[i * s + c]);
                newest[c] = x as f32;
                *l += -0.5 * ((z - m).powi(2) / var + (2.0 * std::f64::consts::PI * var).ln());
            }
        }
        ll
    }

    /// Step 3: the measurement update.
    fn measure(
        &mut self,
        model: &dyn MeasurementModel,
        z: &Measurement,
        report: &mut StepReport,
    ) -> Result<MeasurementOutcome, TrackingError> {
        self.measure_with(model, z, None, report)
    }

    /// The measurement update; `extra` adds a log likelihood per particle (the guided
    /// components', which `z` then leaves out).
    fn measure_with(
        &mut self,
        model: &dyn MeasurementModel,
        z: &Measurement,
        extra: Option<&[f64]>,
        report: &mut StepReport,
    ) -> Result<MeasurementOutcome, TrackingError> {
        if z.is_empty() && extra.is_none() {
            return Ok(MeasurementOutcome::NoMeasurement);
        }
        let n = self.particle_count();
        let mut ll = vec![0.0f64; n];
        if !z.is_empty() {
            model.log_likelihood(z, &self.newest_states(), n, &mut ll)?;
        }
        if let Some(extra) = extra {
            ll.iter_mut().zip(extra).for_each(|(l, e)| *l += e);
        }
        if ll.contains(&f64::INFINITY) {
            return Err(TrackingError::InvalidMeasurement("the measurement model returned +inf".into()));
        }
        ll.iter_mut().filter(|l| l.is_nan()).for_each(|l| *l = f64::NEG_INFINITY);
        let updated: Vec<f64> = self.log_weights.iter().zip(&ll).map(|(w, l)| w + l).collect();
        let masses: Vec<f64> =
            self.components.iter().map(|c| log_sum_exp(&updated[c.start..c.start + c.len])).collect();
        let joint: Vec<f64> = self.components.iter().zip(&masses).map(|(c, m)| c.log_weight + m).collect();
        let log_evidence = log_sum_exp(&joint);
        if !log_evidence.is_finite() {
            return Ok(MeasurementOutcome::Rejected { reason: Rejection::ZeroLikelihood });
        }
        for (c, comp) in self.components.iter_mut().enumerate() {
            comp.log_weight = joint[c] - log_evidence;
            if masses[c].is_finite() {
                let range = comp.start..comp.start + comp.len;
                for (w, u) in self.log_weights[range.clone()].iter_mut().zip(&updated[range]) {
                    *w = u - masses[c];
                }
            }
        }
        report.pruned.extend(self.prune_collapsed());
        Ok(MeasurementOutcome::Applied { log_evidence })
    }

    /// Weighted moments of one component's current states.
    fn moments(&self, comp: &Component) -> (Vec<f64>, Vec<f64>) {
        let s = self.s;
        let mut mean = vec![0.0; s];
        let weights: Vec<f64> = self.log_weights[comp.start..comp.start + comp.len].iter().map(|l| l.exp()).collect();
        let total: f64 = weights.iter().sum();
        for (k, w) in weights.iter().enumerate() {
            let x = self.newest(comp.start + k);
            mean.iter_mut().zip(x).for_each(|(m, v)| *m += w / total * *v as f64);
        }
        let mut cov = vec![0.0; s * s];
        for (k, w) in weights.iter().enumerate() {
            let x = self.newest(comp.start + k);
            for r in 0..s {
                let dr = x[r] as f64 - mean[r];
                for c in 0..s {
                    cov[r * s + c] += w / total * dr * (x[c] as f64 - mean[c]);
                }
            }
        }
        (mean, cov)
    }
}

impl MixtureFilter {
    /// Creates a filter from an initial belief.
    ///
    /// Errors: invalid options (e.g. zero particles), an empty state (a proposal with no
    /// state components, i.e. an empty scene), a measurement model for another state size, or
    /// a malformed belief (wrong window length, non-finite values, no positive weight).
    pub fn new(
        proposal: Arc<dyn Proposal>,
        measurement: Arc<dyn MeasurementModel>,
        belief: &InitialBelief,
        options: FilterOptions,
    ) -> Result<Self, TrackingError> {
        let (h, s) = (proposal.history_len(), proposal.state_dim());
        options.validate_for(s)?;
        if s == 0 || h == 0 {
            return Err(TrackingError::InvalidConfig(format!(
                "proposal '{}' has state dimension {s} and history {h}: nothing to track",
                proposal.name()
            )));
        }
        if measurement.state_dim() != s {
            return Err(TrackingError::InvalidConfig(format!(
                "measurement model expects state dimension {}, the proposal has {s}",
                measurement.state_dim()
            )));
        }
        let state = Self::initial_state(belief, h, s, &options, StdRng::seed_from_u64(options.seed))?;
        Ok(Self { proposal, measurement, options, state })
    }

    fn initial_state(
        belief: &InitialBelief,
        h: usize,
        s: usize,
        options: &FilterOptions,
        mut rng: StdRng,
    ) -> Result<State, TrackingError> {
        let bad = |msg: String| Err(TrackingError::InvalidBelief(msg));
        let mut state = State {
            h,
            s,
            windows: Vec::new(),
            log_weights: Vec::new(),
            components: Vec::new(),
            rng: StdRng::seed_from_u64(0),
            step: 0,
            next_label: 0,
            since_clustering: 0,
            consecutive_rejections: 0,
        };
        match belief {
            InitialBelief::Particles { windows, log_weights } => {
                let n = log_weights.len();
                if n == 0 || n > MAX_PARTICLES {
                    return bad(format!("{n} particles (need 1..={MAX_PARTICLES})"));
                }
                if windows.len() != n * h * s {
                    return bad(format!("{} window values for {n} particles of {h} x {s}", windows.len()));
                }
                if windows.iter().any(|v| !v.is_finite()) {
                    return bad("a particle window is not finite".into());
                }
                let mut lw = log_weights.clone();
                if lw.iter().any(|l| l.is_nan() || *l == f64::INFINITY) {
                    return bad("log weights must not be NaN or +inf".into());
                }
                if !normalise_in_place(&mut lw).is_finite() {
                    return bad("all log weights are -inf (no probability mass)".into());
                }
                state.windows = windows.clone();
                state.log_weights = lw;
                state.components = vec![Component { label: 0, log_weight: 0.0, start: 0, len: n }];
                state.next_label = 1;
            }
            InitialBelief::Hypotheses(hypotheses) => {
                for (i, hyp) in hypotheses.iter().enumerate() {
                    if hyp.window.len() != h * s || hyp.spread.len() != s {
                        return bad(format!(
                            "hypothesis {i}: window has {} values (need {h} x {s}), spread {} (need {s})",
                            hyp.window.len(),
                            hyp.spread.len()
                        ));
                    }
                    if hyp.window.iter().any(|v| !v.is_finite()) {
                        return bad(format!("hypothesis {i}: window is not finite"));
                    }
                    if hyp.spread.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
                        return bad(format!("hypothesis {i}: spread must be finite and >= 0"));
                    }
                    if !(hyp.weight.is_finite() && hyp.weight >= 0.0) {
                        return bad(format!("hypothesis {i}: weight {} must be finite and >= 0", hyp.weight));
                    }
                }
                let live: Vec<(usize, &Hypothesis)> =
                    hypotheses.iter().enumerate().filter(|(_, hyp)| hyp.weight > 0.0).collect();
                if live.is_empty() {
                    return bad("no hypothesis with positive weight".into());
                }
                if live.len() > options.particles {
                    return bad(format!("{} hypotheses for {} particles", live.len(), options.particles));
                }
                state.windows.reserve_exact(options.particles * h * s);
                state.log_weights.reserve_exact(options.particles);
                state.components.reserve_exact(live.len());
                let total: f64 = live.iter().map(|(_, hyp)| hyp.weight).sum();
                // A fixed component (a presence flag) is never perturbed, not even by the spread.
                let fixed: Vec<bool> = (0..s).map(|k| options.scale(k) == StateScale::Fixed).collect();
                for ((label, hyp), n) in live.iter().zip(budgets(options.particles, live.len())) {
                    let start = state.log_weights.len();
                    for _ in 0..n {
                        let shift: Vec<f32> = hyp
                            .spread
                            .iter()
                            .zip(&fixed)
                            .map(|(sd, &fixed)| if fixed { 0.0 } else { sd * rng.sample::<f32, _>(StandardNormal) })
                            .collect();
                        state.windows.extend(
                            hyp.window
                                .chunks_exact(s)
                                .flat_map(|row| row.iter().zip(&shift).map(|(v, d)| v + d).collect::<Vec<f32>>()),
                        );
                        state.log_weights.push(-(n as f64).ln());
                    }
                    let log_weight = (hyp.weight / total).ln();
                    state.components.push(Component { label: *label as u64, log_weight, start, len: n });
                }
                if state.windows.iter().any(|v| !v.is_finite()) {
                    return bad("a spread overflows the state (non-finite particle windows)".into());
                }
                state.next_label = hypotheses.len() as u64;
                let cap = options.clustering.effective_cap(options.particles);
                if state.components.len() > cap {
                    let points: Vec<f64> = state.newest_states().into_iter().map(f64::from).collect();
                    let labels: Vec<u64> = state.components.iter().map(|c| c.label).collect();
                    let merged = clustering::merge_to_cap(&points, s, &state.component_of(), &labels, cap)?;
                    state.regroup(&merged.assignment, &merged.labels);
                }
            }
        }
        // A relative (positive) component stays positive: a raw measured window near zero, or
        // the initial spread, may have pushed it to or below zero, where the proposal (a
        // log-encoded generator) cannot go.
        for k in (0..s).filter(|&k| options.scale(k) == StateScale::Relative) {
            state.windows.iter_mut().skip(k).step_by(s).for_each(|v| *v = v.max(POSITIVE_FLOOR));
        }
        state.rng = rng;
        Ok(state)
    }

    /// Starts over from a new belief, keeping the options, the step count and the random stream.
    pub fn reinitialise(&mut self, belief: &InitialBelief) -> Result<(), TrackingError> {
        let rng = self.state.rng.clone();
        let mut state = Self::initial_state(belief, self.state.h, self.state.s, &self.options, rng)?;
        state.step = self.state.step;
        state.next_label = state.next_label.max(self.state.next_label);
        self.state = state;
        Ok(())
    }

    /// One filter step: maintenance, prior update to the next time step and, if given, the
    /// measurement update (see the module docs). `None` or an empty measurement is a pure
    /// prediction step. On error the filter is unchanged.
    pub fn step(
        &mut self,
        measurement: Option<&Measurement>,
        exterior: Option<&Exterior>,
    ) -> Result<StepReport, TrackingError> {
        if let Some(z) = measurement {
            self.measurement.validate(z)?;
        }
        if let Some(e) = exterior {
            e.check(self.state.s)?;
        }
        let mut st = self.state.clone();
        let mut report = self.empty_report();
        st.maintain(&self.options, &mut report)?;
        let defer = self.defer_mask(measurement)?;
        let deferred = st.propagate(&*self.proposal, exterior, &mut report, defer.as_deref())?;
        if let Some(z) = measurement {
            self.apply_measurement(&mut st, z, deferred, &mut report)?;
        } else if let Some(d) = deferred {
            st.add_deferred(&d, &[]);
        }
        st.step += 1;
        self.state = st;
        report.step = self.state.step;
        report.consecutive_rejections = self.state.consecutive_rejections;
        report.estimate = self.estimate();
        Ok(report)
    }

    /// Which components the proposal leaves to the guided draw: the measured ones, when the
    /// option is on and the measurement model is Gaussian with independent channels.
    fn defer_mask(&self, measurement: Option<&Measurement>) -> Result<Option<Vec<bool>>, TrackingError> {
        let Some(z) = measurement.filter(|z| self.options.guided && !z.is_empty()) else { return Ok(None) };
        if self.measurement.gaussian_variances(z)?.is_none() {
            return Ok(None);
        }
        let mut mask = vec![false; self.state.s];
        z.components.iter().for_each(|&c| mask[c] = true);
        Ok(Some(mask))
    }

    /// The update of the channels at `accepted` (positions in `z`): with deferred noise, the
    /// deferred ones by the guided draw, the others (and every deferred component not
    /// accepted) as usual.
    fn measure_accepted(
        &self,
        st: &mut State,
        z: &Measurement,
        accepted: &[usize],
        deferred: Option<&Deferred>,
        report: &mut StepReport,
    ) -> Result<MeasurementOutcome, TrackingError> {
        let Some(d) = deferred else {
            return if accepted.len() < z.components.len() {
                st.measure(&*self.measurement, &z.select(accepted), report)
            } else {
                st.measure(&*self.measurement, z, report)
            };
        };
        let variances = self.measurement.gaussian_variances(z)?.unwrap_or_default();
        let (mut guided, mut rest) = (Vec::new(), Vec::new());
        for &p in accepted {
            let c = z.components[p];
            match variances.get(p) {
                Some(&r) if d.q[c] > 0.0 => guided.push((c, z.values[p], r)),
                _ => rest.push(p),
            }
        }
        let channels: Vec<usize> = guided.iter().map(|g| g.0).collect();
        st.add_deferred(d, &channels);
        let ll = st.draw_guided(d, &guided);
        st.measure_with(&*self.measurement, &z.select(&rest), Some(&ll), report)
    }

    /// The measurement update with gating and re-acquisition (see [`super::gating`]).
    fn apply_measurement(
        &self,
        st: &mut State,
        z: &Measurement,
        deferred: Option<Deferred>,
        report: &mut StepReport,
    ) -> Result<(), TrackingError> {
        if z.is_empty() {
            if let Some(d) = &deferred {
                st.add_deferred(d, &[]);
            }
            return Ok(());
        }
        let gating = self.options.gating.as_ref();
        let view = match gating {
            Some(_) => self.measurement.gate_view(z)?,
            None => None,
        };
        let all: Vec<usize> = (0..z.components.len()).collect();
        let mut outcome = match (gating, &view) {
            (Some(g), Some((channels, noise))) => {
                let mut moments = st.component_moments();
                if let Some(d) = &deferred {
                    // The prior the gate tests includes the deferred noise.
                    let s = st.s;
                    for m in &mut moments {
                        for (c, q) in d.q.iter().enumerate() {
                            m.covariance[c * s + c] += f64::from(*q).powi(2);
                        }
                    }
                }
                let decision = gating::gate(g, channels, &z.values, noise, &moments, st.s)?;
                let outcome = if decision.rejected_all() {
                    if let Some(d) = &deferred {
                        st.add_deferred(d, &[]);
                    }
                    MeasurementOutcome::Rejected { reason: Rejection::Gate }
                } else {
                    self.measure_accepted(st, z, &decision.accepted, deferred.as_ref(), report)?
                };
                report.gate = Some(decision);
                outcome
            }
            _ => self.measure_accepted(st, z, &all, deferred.as_ref(), report)?,
        };
        if let (Some(g), Some((channels, noise)), MeasurementOutcome::Rejected { .. }) = (gating, &view, outcome)
            && st.consecutive_rejections >= g.reacquire_after
        {
            st.reacquire(channels, &z.values, noise, &self.options);
            report.reacquired = true;
            outcome = st.measure(&*self.measurement, z, report)?;
        }
        match outcome {
            MeasurementOutcome::Rejected { .. } => st.consecutive_rejections += 1,
            MeasurementOutcome::Applied { .. } => st.consecutive_rejections = 0,
            MeasurementOutcome::NoMeasurement => {}
        }
        report.measurement = outcome;
        Ok(())
    }

    /// A measurement update at the current time, without prediction (e.g. a measurement taken
    /// at the time of the initial belief), gated like a step's. On error the filter is unchanged.
    pub fn update(&mut self, measurement: &Measurement) -> Result<StepReport, TrackingError> {
        self.measurement.validate(measurement)?;
        let mut st = self.state.clone();
        let mut report = self.empty_report();
        self.apply_measurement(&mut st, measurement, None, &mut report)?;
        self.state = st;
        report.consecutive_rejections = self.state.consecutive_rejections;
        report.estimate = self.estimate();
        Ok(report)
    }

    fn empty_report(&self) -> StepReport {
        StepReport {
            step: self.state.step,
            measurement: MeasurementOutcome::NoMeasurement,
            resampled_components: 0,
            reclustered: false,
            pruned: Vec::new(),
            dropped_particles: 0,
            roughened_components: 0,
            gate: None,
            reacquired: false,
            consecutive_rejections: 0,
            estimate: Estimate { step: 0, mean: Vec::new(), covariance: Vec::new(), components: Vec::new() },
        }
    }

    /// The current posterior summary: mixture weights, per-component weighted mean,
    /// covariance and ESS, and the mixture's mean and covariance.
    pub fn estimate(&self) -> Estimate {
        let st = &self.state;
        let s = st.s;
        let components: Vec<ComponentEstimate> = st
            .components
            .iter()
            .map(|c| {
                let (mean, covariance) = st.moments(c);
                ComponentEstimate {
                    label: c.label,
                    weight: c.log_weight.exp(),
                    particles: c.len,
                    mean,
                    covariance,
                    ess: st.ess(c),
                }
            })
            .collect();
        let mut mean = vec![0.0; s];
        for c in &components {
            mean.iter_mut().zip(&c.mean).for_each(|(m, v)| *m += c.weight * v);
        }
        let mut covariance = vec![0.0; s * s];
        for c in &components {
            for r in 0..s {
                for k in 0..s {
                    covariance[r * s + k] +=
                        c.weight * (c.covariance[r * s + k] + (c.mean[r] - mean[r]) * (c.mean[k] - mean[k]));
                }
            }
        }
        Estimate { step: st.step, mean, covariance, components }
    }

    /// Mixture weights `π_n` in component order.
    pub fn mixture_weights(&self) -> Vec<f64> {
        self.state.components.iter().map(|c| c.log_weight.exp()).collect()
    }

    /// Equal-tailed credible interval of each state component's marginal posterior (over the
    /// whole mixture) at `level` (e.g. 0.9): `(lower, upper)` per component.
    pub fn credible_intervals(&self, level: f64) -> Result<Vec<(f64, f64)>, TrackingError> {
        if !(level > 0.0 && level < 1.0) {
            return Err(TrackingError::InvalidOptions(format!("credible level {level} is outside (0, 1)")));
        }
        let st = &self.state;
        let weights: Vec<f64> = st.absolute_log_weights().iter().map(|l| l.exp()).collect();
        let tail = (1.0 - level) / 2.0;
        (0..st.s)
            .map(|k| {
                let values: Vec<f64> = (0..st.particle_count()).map(|i| st.newest(i)[k] as f64).collect();
                let q = weighted_quantiles(&values, &weights, &[tail, 1.0 - tail])
                    .map_err(|e| TrackingError::InvalidWeights(e.to_string()))?;
                Ok((q[0], q[1]))
            })
            .collect()
    }

    /// All particles' current states, absolute log weights and components.
    pub fn particles(&self) -> ParticleSnapshot {
        ParticleSnapshot {
            state_dim: self.state.s,
            states: self.state.newest_states(),
            log_weights: self.state.absolute_log_weights(),
            components: self.state.component_of(),
        }
    }

    /// Ancestor particles of `k` posterior draws (systematic over all particles).
    fn draw(&self, k: usize, rng: &mut StdRng) -> Result<Vec<usize>, TrackingError> {
        resampling::resample_log(ResamplingScheme::Systematic, &self.state.absolute_log_weights(), k, rng)
    }

    /// `k` equally weighted draws of the current state from the posterior, `[k, S]`.
    pub fn sample_states(&self, k: usize, rng: &mut StdRng) -> Result<Vec<f32>, TrackingError> {
        self.check_draws(k, 1)?;
        Ok(self.draw(k, rng)?.into_iter().flat_map(|i| self.state.newest(i).to_vec()).collect())
    }

    fn check_draws(&self, k: usize, horizon: usize) -> Result<(), TrackingError> {
        let values = k.saturating_mul(horizon).saturating_mul(self.state.s);
        if values > MAX_FUTURE_VALUES {
            return Err(TrackingError::InvalidOptions(format!(
                "{k} samples x {horizon} steps x {} components exceed the limit of {MAX_FUTURE_VALUES} values",
                self.state.s
            )));
        }
        Ok(())
    }

    /// `k` sampled futures of `horizon` steps from the current posterior, rolled forward by the
    /// proposal without measurement updates (the framework as a pure predictor): ancestors are
    /// drawn systematically by posterior weight, then [`Proposal::rollout`] runs once for all.
    /// Uses `rng`, not the filter's generator, so predicting does not change the filter.
    pub fn sample_futures(&self, k: usize, horizon: usize, rng: &mut StdRng) -> Result<Futures, TrackingError> {
        self.sample_futures_with(&*self.proposal, k, horizon, rng)
    }

    /// [`Self::sample_futures`] rolled forward by another proposal over the same state (e.g. the
    /// model without the filter's process noise: its own predictive distribution).
    pub fn sample_futures_with(
        &self,
        proposal: &dyn Proposal,
        k: usize,
        horizon: usize,
        rng: &mut StdRng,
    ) -> Result<Futures, TrackingError> {
        if proposal.state_dim() != self.state.s || proposal.history_len() != self.state.h {
            return Err(TrackingError::InvalidConfig(format!(
                "the proposal's window [{}, {}] differs from the filter's [{}, {}]",
                proposal.history_len(),
                proposal.state_dim(),
                self.state.h,
                self.state.s
            )));
        }
        self.check_draws(k, horizon)?;
        let (h, s) = (self.state.h, self.state.s);
        let ancestors = self.draw(k, rng)?;
        let windows: Vec<f32> =
            ancestors.iter().flat_map(|&i| self.state.windows[i * h * s..(i + 1) * h * s].to_vec()).collect();
        let of = self.state.component_of();
        let components = ancestors.iter().map(|&i| self.state.components[of[i]].label).collect();
        let states = proposal.rollout(&windows, k, horizon, rng)?;
        if states.len() != k * horizon * s {
            return Err(TrackingError::InvalidConfig(format!(
                "proposal rollout returned {} values, expected {k} x {horizon} x {s}",
                states.len()
            )));
        }
        Ok(Futures { samples: k, horizon, state_dim: s, states, components })
    }

    /// Steps taken since creation.
    pub fn step_index(&self) -> u64 {
        self.state.step
    }

    /// Current number of particles (equals the budget after each step's maintenance, less any
    /// removed with a collapsed component in that step).
    pub fn particle_count(&self) -> usize {
        self.state.particle_count()
    }

    /// Current number of mixture components.
    pub fn component_count(&self) -> usize {
        self.state.components.len()
    }

    /// State components.
    pub fn state_dim(&self) -> usize {
        self.state.s
    }

    /// States per particle history window.
    pub fn history_len(&self) -> usize {
        self.state.h
    }

    /// The options.
    pub fn options(&self) -> &FilterOptions {
        &self.options
    }

    /// Name of the proposal.
    pub fn proposal_name(&self) -> &str {
        self.proposal.name()
    }

    /// Bytes held by this filter (its buffers and fixed part; the shared proposal and
    /// measurement model are not counted).
    pub fn memory_bytes(&self) -> usize {
        let st = &self.state;
        std::mem::size_of::<Self>()
            + st.windows.capacity() * std::mem::size_of::<f32>()
            + st.log_weights.capacity() * std::mem::size_of::<f64>()
            + st.components.capacity() * std::mem::size_of::<Component>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracking::measurement::GaussianMeasurement;
    use crate::tracking::proposal::test_support::{Additive, VelocitySampler};
    use crate::tracking::proposal::{ConstantVelocityProposal, GeneratorProposal};
    use proptest::prelude::*;
    use rand::Rng;
    use std::sync::atomic::Ordering;

    const H: usize = 4;

    fn line_window(start: [f32; 2], velocity: [f32; 2]) -> Vec<f32> {
        (0..H).flat_map(|t| [start[0] + velocity[0] * t as f32, start[1] + velocity[1] * t as f32]).collect()
    }

    fn gaussian(std: f64) -> Arc<dyn MeasurementModel> {
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], std).unwrap())
    }

    fn cv(noise: f32) -> Arc<dyn Proposal> {
        Arc::new(ConstantVelocityProposal::new(H, vec![noise, noise]).unwrap())
    }

    /// A proposal wrapper that turns chosen rows non-finite.
    struct Poison<F: Fn(usize) -> bool + Send + Sync>(Arc<dyn Proposal>, F);
    impl<F: Fn(usize) -> bool + Send + Sync> Proposal for Poison<F> {
        fn name(&self) -> &str {
            "poison"
        }
        fn state_dim(&self) -> usize {
            self.0.state_dim()
        }
        fn history_len(&self) -> usize {
            self.0.history_len()
        }
        fn propagate(
            &self,
            windows: &[f32],
            rows: usize,
            exterior: Option<&Exterior>,
            rng: &mut StdRng,
            next: &mut [f32],
        ) -> Result<(), TrackingError> {
            self.0.propagate(windows, rows, exterior, rng, next)?;
            let s = self.state_dim();
            for r in (0..rows).filter(|r| (self.1)(*r)) {
                next[r * s] = f32::NAN;
            }
            Ok(())
        }
    }

    /// Likelihood 1 inside a box around the measurement, 0 outside (to produce -inf weights).
    struct Gate(f64);
    impl MeasurementModel for Gate {
        fn state_dim(&self) -> usize {
            2
        }
        fn validate(&self, z: &Measurement) -> Result<(), TrackingError> {
            z.check_shape(2)
        }
        fn log_likelihood(
            &self,
            z: &Measurement,
            states: &[f32],
            _: usize,
            out: &mut [f64],
        ) -> Result<(), TrackingError> {
            for (x, o) in states.chunks_exact(2).zip(out.iter_mut()) {
                let inside = z.components.iter().zip(&z.values).all(|(&c, v)| (x[c] as f64 - v).abs() < self.0);
                *o = if inside { 0.0 } else { f64::NEG_INFINITY };
            }
            Ok(())
        }
    }

    fn check_normalised(f: &MixtureFilter) {
        let st = &f.state;
        let pi: f64 = f.mixture_weights().iter().sum();
        assert!((pi - 1.0).abs() < 1e-9, "mixture weights sum to {pi}");
        for c in &st.components {
            let lse = log_sum_exp(&st.log_weights[c.start..c.start + c.len]);
            assert!(lse.abs() < 1e-9, "component {} weights have log-sum-exp {lse}", c.label);
        }
        let total = log_sum_exp(&st.absolute_log_weights());
        assert!(total.abs() < 1e-9);
    }

    #[test]
    fn filter_is_send_sync_and_small() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<MixtureFilter>();
        let h10 = Arc::new(ConstantVelocityProposal::new(10, vec![0.1, 0.1]).unwrap());
        let window10: Vec<f32> = (0..20).map(|i| i as f32 * 0.1).collect();
        let f = MixtureFilter::new(
            h10,
            gaussian(0.1),
            &InitialBelief::history(window10, vec![0.1; 2]),
            FilterOptions::default(),
        )
        .unwrap();
        // Documented: 88 bytes per LV particle plus a fixed part well under 1 kB.
        let bytes = f.memory_bytes();
        let fixed = std::mem::size_of::<MixtureFilter>();
        assert!((100 * 88..100 * 88 + 1024).contains(&bytes), "{bytes} bytes ({fixed} fixed)");
        assert!(fixed < 768, "{fixed} bytes fixed");
    }

    #[test]
    fn tracks_a_linear_truth_with_one_batched_generator_call_per_step() {
        let sampler = Arc::new(VelocitySampler::new(2, H, 0.02));
        let proposal = Arc::new(GeneratorProposal::new(sampler.clone(), Arc::new(Additive(2))).unwrap());
        let velocity = [0.1f32, -0.05];
        let belief = InitialBelief::history(line_window([0.0, 3.0], velocity), vec![0.2, 0.2]);
        let mut f = MixtureFilter::new(proposal, gaussian(0.1), &belief, FilterOptions::new(200, 1)).unwrap();
        let mut rng = StdRng::seed_from_u64(9);
        let (mut sq, mut sq_meas, steps) = (0.0, 0.0, 40);
        for k in 1..=steps {
            let truth = [velocity[0] as f64 * (H - 1 + k) as f64, 3.0 + velocity[1] as f64 * (H - 1 + k) as f64];
            let z: Vec<f64> = truth.iter().map(|t| t + 0.1 * rng.sample::<f64, _>(StandardNormal)).collect();
            let report = f.step(Some(&Measurement::full(z.clone())), None).unwrap();
            assert!(matches!(report.measurement, MeasurementOutcome::Applied { .. }));
            check_normalised(&f);
            if k > 10 {
                sq += (0..2).map(|i| (report.estimate.mean[i] - truth[i]).powi(2)).sum::<f64>();
                sq_meas += (0..2).map(|i| (z[i] - truth[i]).powi(2)).sum::<f64>();
            }
        }
        assert_eq!(sampler.calls.load(Ordering::Relaxed), steps, "one sample_actions call per step");
        assert!(sq < 0.5 * sq_meas, "filter error {sq} should be well below the measurement error {sq_meas}");
    }

    #[test]
    fn mixture_weights_follow_the_component_likelihood_mass() {
        // Two single-particle components, deterministic proposal: π' ∝ π f(z | x) exactly.
        let belief = InitialBelief::Hypotheses(vec![
            Hypothesis { window: line_window([0.0, 0.0], [0.0, 0.0]), spread: vec![0.0; 2], weight: 0.3 },
            Hypothesis { window: line_window([1.0, 0.0], [0.0, 0.0]), spread: vec![0.0; 2], weight: 0.7 },
        ]);
        let options = FilterOptions {
            clustering: ClusteringOptions { min_particles: 1, ..Default::default() },
            ..FilterOptions::new(2, 0)
        };
        let mut f = MixtureFilter::new(cv(0.0), gaussian(0.5), &belief, options).unwrap();
        let report = f.step(Some(&Measurement::full(vec![0.2, 0.0])), None).unwrap();
        let lik = |x: f64| (-0.5 * ((0.2 - x) / 0.5f64).powi(2)).exp();
        let expected = 0.3 * lik(0.0) / (0.3 * lik(0.0) + 0.7 * lik(1.0));
        let w = report.estimate.mixture_weights();
        assert!((w[0] - expected).abs() < 1e-9, "{} vs {expected}", w[0]);
        let MeasurementOutcome::Applied { log_evidence } = report.measurement else { panic!("not applied") };
        let norm = 1.0 / (2.0 * std::f64::consts::PI * 0.25);
        let evidence = norm * (0.3 * lik(0.0) + 0.7 * lik(1.0));
        assert!((log_evidence - evidence.ln()).abs() < 1e-9);
    }

    #[test]
    fn mixture_keeps_both_modes_where_the_measurement_cannot_tell_them_apart() {
        // Two hypotheses differ only in component 1; only component 0 is measured.
        let belief = InitialBelief::Hypotheses(vec![
            Hypothesis { window: line_window([0.0, 0.0], [0.1, 0.0]), spread: vec![0.05, 0.05], weight: 1.0 },
            Hypothesis { window: line_window([0.0, 5.0], [0.1, 0.0]), spread: vec![0.05, 0.05], weight: 1.0 },
        ]);
        let model: Arc<dyn MeasurementModel> = Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], 0.05).unwrap());
        let mut mixture = MixtureFilter::new(cv(0.005), model, &belief, FilterOptions::new(100, 3)).unwrap();
        assert_eq!(mixture.component_count(), 2);
        let mut rng = StdRng::seed_from_u64(4);
        for k in 1..=20 {
            let x = 0.1 * (H - 1 + k) as f64 + 0.05 * rng.sample::<f64, _>(StandardNormal);
            let z = Measurement::new(vec![0], vec![x]);
            mixture.step(Some(&z), None).unwrap();
            check_normalised(&mixture);
        }
        let w = mixture.mixture_weights();
        assert_eq!(w.len(), 2, "both modes survive");
        assert!(w.iter().all(|w| (w - 0.5).abs() < 0.2), "weights stay near 1/2: {w:?}");
        // The measurement of component 1 decides.
        let report = mixture.step(Some(&Measurement::full(vec![0.1 * (H + 20) as f64, 5.0])), None).unwrap();
        let picked = report.estimate.components.iter().find(|c| c.label == 1).map_or(0.0, |c| c.weight);
        assert!(picked > 0.999, "the mode at y = 5 takes the weight: {:?}", report.estimate.mixture_weights());
        assert!(report.estimate.mean[1] > 4.0, "{:?}", report.estimate.mean);
    }

    #[test]
    fn single_filter_merges_hypotheses_into_one_component() {
        let belief = InitialBelief::Hypotheses(vec![
            Hypothesis { window: line_window([0.0, 0.0], [0.0, 0.0]), spread: vec![0.0; 2], weight: 1.0 },
            Hypothesis { window: line_window([3.0, 0.0], [0.0, 0.0]), spread: vec![0.0; 2], weight: 3.0 },
        ]);
        let f = MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, FilterOptions::single(10, 0)).unwrap();
        assert_eq!(f.component_count(), 1);
        let e = f.estimate();
        assert!((e.mean[0] - 2.25).abs() < 1e-6, "the merged component keeps the hypothesis weights: {:?}", e.mean);
        check_normalised(&f);
    }

    #[test]
    fn reclustering_splits_a_two_blob_component() {
        let mut rng = StdRng::seed_from_u64(5);
        let windows: Vec<f32> = (0..60)
            .flat_map(|i| {
                let centre = if i < 30 { 0.0 } else { 4.0 };
                let (a, b): (f32, f32) = (rng.sample(StandardNormal), rng.sample(StandardNormal));
                line_window([centre + 0.1 * a, 0.1 * b], [0.0, 0.0])
            })
            .collect();
        let belief = InitialBelief::Particles { windows, log_weights: vec![0.0; 60] };
        let options = FilterOptions {
            clustering: ClusteringOptions { every: 1, ..Default::default() },
            ..FilterOptions::new(60, 0)
        };
        let mut f = MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, options).unwrap();
        let report = f.step(None, None).unwrap();
        assert!(report.reclustered);
        assert_eq!(f.component_count(), 2);
        let w = f.mixture_weights();
        assert!((w[0] - 0.5).abs() < 1e-9);
        assert_eq!(f.particle_count(), 60);
        check_normalised(&f);
    }

    #[test]
    fn degenerate_options_and_beliefs_are_errors() {
        let good = InitialBelief::history(line_window([0.0, 0.0], [0.0, 0.0]), vec![0.1; 2]);
        let err = |r: Result<MixtureFilter, TrackingError>| r.unwrap_err().to_string();
        assert!(err(MixtureFilter::new(cv(0.1), gaussian(0.1), &good, FilterOptions::new(0, 0))).contains("particle"));
        let opts = FilterOptions { ess_threshold: 1.5, ..Default::default() };
        assert!(MixtureFilter::new(cv(0.1), gaussian(0.1), &good, opts).is_err());
        // Empty scene: no state components.
        let empty: Arc<dyn Proposal> = Arc::new(VelocityZero);
        assert!(
            err(MixtureFilter::new(empty, gaussian(0.1), &good, FilterOptions::default())).contains("nothing to track")
        );
        let wrong_len = InitialBelief::history(vec![0.0; 3], vec![0.1; 2]);
        assert!(MixtureFilter::new(cv(0.1), gaussian(0.1), &wrong_len, FilterOptions::default()).is_err());
        let nan = InitialBelief::history(vec![f32::NAN; 2 * H], vec![0.1; 2]);
        assert!(MixtureFilter::new(cv(0.1), gaussian(0.1), &nan, FilterOptions::default()).is_err());
        let no_mass =
            InitialBelief::Particles { windows: vec![0.0; 3 * 2 * H], log_weights: vec![f64::NEG_INFINITY; 3] };
        assert!(err(MixtureFilter::new(cv(0.1), gaussian(0.1), &no_mass, FilterOptions::default())).contains("-inf"));
        let none = InitialBelief::Hypotheses(vec![]);
        assert!(MixtureFilter::new(cv(0.1), gaussian(0.1), &none, FilterOptions::default()).is_err());
        let overflow = InitialBelief::history(vec![1.0; 2 * H], vec![f32::MAX; 2]);
        assert!(
            err(MixtureFilter::new(cv(0.1), gaussian(0.1), &overflow, FilterOptions::default())).contains("overflow")
        );
        let zero_weight =
            InitialBelief::Hypotheses(vec![Hypothesis { window: vec![0.0; 2 * H], spread: vec![0.0; 2], weight: 0.0 }]);
        assert!(MixtureFilter::new(cv(0.1), gaussian(0.1), &zero_weight, FilterOptions::default()).is_err());
        let other_dim: Arc<dyn MeasurementModel> = Arc::new(GaussianMeasurement::isotropic(3, vec![0], 0.1).unwrap());
        assert!(MixtureFilter::new(cv(0.1), other_dim, &good, FilterOptions::default()).is_err());
    }

    /// A proposal with no state components (an empty scene).
    struct VelocityZero;
    impl Proposal for VelocityZero {
        fn name(&self) -> &str {
            "empty"
        }
        fn state_dim(&self) -> usize {
            0
        }
        fn history_len(&self) -> usize {
            H
        }
        fn propagate(
            &self,
            _: &[f32],
            _: usize,
            _: Option<&Exterior>,
            _: &mut StdRng,
            _: &mut [f32],
        ) -> Result<(), TrackingError> {
            Ok(())
        }
    }

    fn fresh(seed: u64) -> MixtureFilter {
        let belief = InitialBelief::history(line_window([0.0, 1.0], [0.1, 0.1]), vec![0.1; 2]);
        MixtureFilter::new(cv(0.05), gaussian(0.1), &belief, FilterOptions::new(50, seed)).unwrap()
    }

    #[test]
    fn bad_measurements_fail_and_leave_the_filter_unchanged() {
        let mut f = fresh(1);
        let mut twin = fresh(1);
        f.step(Some(&Measurement::full(vec![0.4, 1.4])), None).unwrap();
        twin.step(Some(&Measurement::full(vec![0.4, 1.4])), None).unwrap();
        let before = f.estimate();
        for z in [
            Measurement::full(vec![f64::NAN, 1.0]),
            Measurement::full(vec![1.0]).with_covariance(vec![-1.0]),
            Measurement::new(vec![7], vec![1.0]),
        ] {
            assert!(matches!(f.step(Some(&z), None), Err(TrackingError::InvalidMeasurement(_))), "{z:?}");
            assert!(f.update(&z).is_err());
        }
        let bad_ext = Exterior { components: vec![0], values: vec![f32::INFINITY] };
        assert!(matches!(f.step(None, Some(&bad_ext)), Err(TrackingError::InvalidExterior(_))));
        assert_eq!(f.estimate(), before);
        // The random stream was not consumed either: the next step matches a twin that never saw the bad input.
        let a = f.step(Some(&Measurement::full(vec![0.5, 1.5])), None).unwrap();
        let b = twin.step(Some(&Measurement::full(vec![0.5, 1.5])), None).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn empty_measurement_is_a_prediction_step() {
        let mut f = fresh(2);
        let report = f.step(Some(&Measurement::new(vec![], vec![])), None).unwrap();
        assert_eq!(report.measurement, MeasurementOutcome::NoMeasurement);
        assert!(report.estimate.components.iter().all(|c| (c.ess - c.particles as f64).abs() < 1e-6));
        let report = f.step(None, None).unwrap();
        assert_eq!(report.measurement, MeasurementOutcome::NoMeasurement);
        assert_eq!(f.step_index(), 2);
    }

    #[test]
    fn partial_measurement_updates_only_the_measured_component() {
        // Particles that differ only in component 1: measuring component 0 leaves weights uniform.
        let windows: Vec<f32> = (0..20).flat_map(|i| line_window([1.0, i as f32 * 0.1], [0.0, 0.0])).collect();
        let belief = InitialBelief::Particles { windows, log_weights: vec![0.0; 20] };
        let mut f = MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, FilterOptions::single(20, 0)).unwrap();
        let report = f.update(&Measurement::from_optional(&[Some(1.3), None])).unwrap();
        assert!((report.estimate.components[0].ess - 20.0).abs() < 1e-9);
        let report = f.update(&Measurement::from_optional(&[None, Some(1.0)])).unwrap();
        assert!(report.estimate.components[0].ess < 10.0);
    }

    #[test]
    fn zero_likelihood_everywhere_rejects_the_measurement() {
        let belief = InitialBelief::history(line_window([0.0, 0.0], [0.0, 0.0]), vec![0.01; 2]);
        let mut f = MixtureFilter::new(cv(0.0), Arc::new(Gate(0.5)), &belief, FilterOptions::new(20, 0)).unwrap();
        let before = f.estimate();
        let report = f.step(Some(&Measurement::full(vec![10.0, 10.0])), None).unwrap();
        assert_eq!(report.measurement, MeasurementOutcome::Rejected { reason: Rejection::ZeroLikelihood });
        assert_eq!(f.component_count(), 1);
        assert_eq!(f.mixture_weights(), before.mixture_weights());
        assert!((report.estimate.mean[0] - before.mean[0]).abs() < 1e-6, "a prediction step (zero velocity)");
        check_normalised(&f);
        // Recovery by the caller: start over from the measurement.
        f.reinitialise(&InitialBelief::stationary(&[10.0, 10.0], vec![0.01; 2], H)).unwrap();
        let report = f.step(Some(&Measurement::full(vec![10.0, 10.0])), None).unwrap();
        assert!(matches!(report.measurement, MeasurementOutcome::Applied { .. }));
    }

    #[test]
    fn a_collapsed_component_is_pruned_and_its_budget_redrawn() {
        let belief = InitialBelief::Hypotheses(vec![
            Hypothesis { window: line_window([0.0, 0.0], [0.0, 0.0]), spread: vec![0.01; 2], weight: 1.0 },
            Hypothesis { window: line_window([5.0, 0.0], [0.0, 0.0]), spread: vec![0.01; 2], weight: 1.0 },
        ]);
        let mut f = MixtureFilter::new(cv(0.0), Arc::new(Gate(1.0)), &belief, FilterOptions::new(40, 0)).unwrap();
        let report = f.step(Some(&Measurement::full(vec![5.0, 0.0])), None).unwrap();
        assert_eq!(report.pruned, vec![0]);
        assert_eq!((f.component_count(), f.particle_count()), (1, 20));
        check_normalised(&f);
        let report = f.step(None, None).unwrap();
        assert_eq!(f.particle_count(), 40, "the budget is restored from the surviving component");
        assert!(report.resampled_components >= 1);
        assert!((report.estimate.mean[0] - 5.0).abs() < 0.05);
    }

    #[test]
    fn non_finite_proposals_get_zero_weight_or_fail_cleanly() {
        let belief = InitialBelief::history(line_window([0.0, 0.0], [0.1, 0.0]), vec![0.1; 2]);
        let some = Arc::new(Poison(cv(0.01), |r| r % 3 == 0));
        let mut f = MixtureFilter::new(some, gaussian(0.1), &belief, FilterOptions::new(30, 0)).unwrap();
        let report = f.step(Some(&Measurement::full(vec![0.4, 0.0])), None).unwrap();
        assert_eq!(report.dropped_particles, 10);
        assert!(report.estimate.mean.iter().all(|v| v.is_finite()));
        assert!(f.particles().states.iter().all(|v| v.is_finite()));
        check_normalised(&f);
        f.step(None, None).unwrap();
        let all = Arc::new(Poison(cv(0.01), |_| true));
        let mut g = MixtureFilter::new(all, gaussian(0.1), &belief, FilterOptions::new(30, 0)).unwrap();
        let before = g.estimate();
        assert!(matches!(g.step(None, None), Err(TrackingError::ProposalDiverged(30))));
        assert_eq!(g.estimate(), before);
    }

    #[test]
    fn exterior_information_conditions_the_proposal() {
        // Zero-noise velocity model: component 1 is observed (exterior) at 2.0, so the
        // prediction continues from 2.0 with the window's velocity in component 1.
        let belief = InitialBelief::history(line_window([0.0, 0.0], [0.1, 0.1]), vec![0.0; 2]);
        let mut f = MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, FilterOptions::new(5, 0)).unwrap();
        let ext = Exterior { components: vec![1], values: vec![2.0] };
        let report = f.step(None, Some(&ext)).unwrap();
        // Velocity in component 1 = 2.0 - 0.2 (the overwritten newest minus the previous state).
        assert!((report.estimate.mean[1] - (2.0 + 1.8)).abs() < 1e-5, "{:?}", report.estimate.mean);
        assert!((report.estimate.mean[0] - 0.4).abs() < 1e-5);
    }

    #[test]
    fn seeded_runs_reproduce_and_seeds_matter() {
        let run = |seed| {
            let mut f = fresh(seed);
            (1..=10).map(|k| f.step(Some(&Measurement::full(vec![0.1 * k as f64, 1.0])), None).unwrap()).last().unwrap()
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3).estimate, run(4).estimate);
    }

    #[test]
    fn futures_come_from_the_posterior_through_the_proposal() {
        let belief = InitialBelief::history(line_window([0.0, 1.0], [0.1, -0.1]), vec![0.0; 2]);
        let f = MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, FilterOptions::new(10, 0)).unwrap();
        let mut rng = StdRng::seed_from_u64(0);
        let futures = f.sample_futures(7, 5, &mut rng).unwrap();
        assert_eq!((futures.states.len(), futures.components.len()), (7 * 5 * 2, 7));
        // Zero noise, zero spread: each future continues the line.
        for k in 0..7 {
            for t in 0..5 {
                let i = (k * 5 + t) * 2;
                assert!((futures.states[i] - 0.1 * (H + t) as f32).abs() < 1e-5);
                assert!((futures.states[i + 1] - (1.0 - 0.1 * (H + t) as f32)).abs() < 1e-5);
            }
        }
        let before = f.estimate();
        assert_eq!(f.sample_futures(0, 5, &mut rng).unwrap().states.len(), 0);
        assert!(f.sample_futures(usize::MAX, 50, &mut rng).is_err());
        assert_eq!(f.estimate(), before, "predicting does not change the filter");
        assert_eq!(f.sample_states(4, &mut rng).unwrap().len(), 8);
    }

    #[test]
    fn credible_intervals_cover_the_particles() {
        let f = fresh(5);
        let ci = f.credible_intervals(0.9).unwrap();
        let p = f.particles();
        for (k, (lo, hi)) in ci.iter().enumerate() {
            let inside = p.states.chunks_exact(2).filter(|x| (x[k] as f64) >= *lo && (x[k] as f64) <= *hi).count();
            assert!((40..=50).contains(&inside), "component {k}: {inside} of 50 inside [{lo}, {hi}]");
        }
        assert!(f.credible_intervals(1.0).is_err());
        assert!(f.credible_intervals(f64::NAN).is_err());
    }

    fn gated(particles: usize, seed: u64, reacquire_after: usize) -> MixtureFilter {
        let belief = InitialBelief::history(line_window([1.0, 1.0], [0.05, 0.0]), vec![0.05; 2]);
        let options = FilterOptions {
            gating: Some(GatingOptions { groups: vec![vec![0], vec![1]], reacquire_after, ..Default::default() }),
            roughening: Some(Roughening::default()),
            ..FilterOptions::new(particles, seed)
        };
        MixtureFilter::new(cv(0.02), gaussian(0.05), &belief, options).unwrap()
    }

    #[test]
    fn a_gated_outlier_leaves_the_filter_exactly_as_a_prediction_step() {
        for outlier in [vec![1.45 + 20.0 * 0.05, 1.0 - 20.0 * 0.05], vec![1e6, 1e6], vec![-1e6, 1e3]] {
            let mut f = gated(50, 3, 5);
            let mut twin = gated(50, 3, 5);
            for k in 1..=5 {
                let z = Measurement::full(vec![1.0 + 0.05 * (k + 3) as f64, 1.0]);
                f.step(Some(&z), None).unwrap();
                twin.step(Some(&z), None).unwrap();
            }
            let report = f.step(Some(&Measurement::full(outlier.clone())), None).unwrap();
            let predicted = twin.step(None, None).unwrap();
            assert_eq!(report.measurement, MeasurementOutcome::Rejected { reason: Rejection::Gate }, "{outlier:?}");
            assert!(report.gate.as_ref().unwrap().rejected_all());
            assert!(!report.gate.as_ref().unwrap().reason().is_empty());
            assert_eq!(report.consecutive_rejections, 1);
            // Bit-identical: particles, weights, estimate, and the random stream (next steps agree).
            assert_eq!(f.particles(), twin.particles());
            assert_eq!(report.estimate, predicted.estimate);
            let z = Measurement::full(vec![1.55, 1.0]);
            let a = f.step(Some(&z), None).unwrap();
            let b = twin.step(Some(&z), None).unwrap();
            assert_eq!(a.estimate, b.estimate);
            assert_eq!(a.consecutive_rejections, 0);
        }
    }

    #[test]
    fn a_gated_outlier_with_the_guided_proposal_is_a_prediction_step() {
        let guided = |seed| {
            let belief = InitialBelief::history(line_window([1.0, 1.0], [0.05, 0.0]), vec![0.05; 2]);
            let options = FilterOptions {
                gating: Some(GatingOptions { groups: vec![vec![0], vec![1]], ..Default::default() }),
                roughening: Some(Roughening::default()),
                guided: true,
                ..FilterOptions::new(50, seed)
            };
            MixtureFilter::new(cv(0.02), gaussian(0.05), &belief, options).unwrap()
        };
        let (mut f, mut twin) = (guided(3), guided(3));
        for k in 1..=5 {
            let z = Measurement::full(vec![1.0 + 0.05 * (k + 3) as f64, 1.0]);
            f.step(Some(&z), None).unwrap();
            twin.step(Some(&z), None).unwrap();
        }
        let report = f.step(Some(&Measurement::full(vec![1e6, -1e6])), None).unwrap();
        let predicted = twin.step(None, None).unwrap();
        assert_eq!(report.measurement, MeasurementOutcome::Rejected { reason: Rejection::Gate });
        assert_eq!(f.particles(), twin.particles());
        assert_eq!(report.estimate, predicted.estimate);
        let z = Measurement::full(vec![1.55, 1.0]);
        assert_eq!(f.step(Some(&z), None).unwrap().estimate, twin.step(Some(&z), None).unwrap().estimate);
    }

    /// Twenty components measured precisely, a proposal four times as wide as the noise: the
    /// blind draw's weights collapse, the guided draw's do not, and its estimate beats the
    /// measurements.
    #[test]
    fn the_guided_proposal_tracks_many_precisely_measured_components() {
        const S: usize = 20;
        let run = |guided: bool| {
            let mut rng = StdRng::seed_from_u64(9);
            let window: Vec<f32> = (0..H).flat_map(|t| (0..S).map(move |k| k as f32 + 0.1 * t as f32)).collect();
            let proposal: Arc<dyn Proposal> = Arc::new(ConstantVelocityProposal::new(H, vec![0.2; S]).unwrap());
            let model: Arc<dyn MeasurementModel> =
                Arc::new(GaussianMeasurement::isotropic(S, (0..S).collect(), 0.05).unwrap());
            let options = FilterOptions { guided, ..FilterOptions::single(100, 4) };
            let belief = InitialBelief::history(window.clone(), vec![0.05; S]);
            let mut f = MixtureFilter::new(proposal, model, &belief, options).unwrap();
            let mut truth: Vec<f64> = window[(H - 1) * S..].iter().map(|v| f64::from(*v)).collect();
            let (mut err, mut raw, mut ess) = (Vec::new(), Vec::new(), Vec::new());
            for _ in 0..40 {
                truth.iter_mut().for_each(|x| *x += 0.1 + 0.02 * rng.sample::<f64, _>(StandardNormal));
                let z: Vec<f64> = truth.iter().map(|x| x + 0.05 * rng.sample::<f64, _>(StandardNormal)).collect();
                raw.extend(z.iter().zip(&truth).map(|(a, b)| a - b));
                let r = f.step(Some(&Measurement::full(z)), None).unwrap();
                err.extend(r.estimate.mean.iter().zip(&truth).map(|(a, b)| a - b));
                ess.push(r.estimate.components[0].ess / 100.0);
            }
            let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
            (rms(&err), rms(&raw), ess.iter().sum::<f64>() / ess.len() as f64)
        };
        let (blind, raw, blind_ess) = run(false);
        let (guided, _, guided_ess) = run(true);
        assert!(guided < raw && guided < 0.8 * blind, "guided {guided}, blind {blind}, raw {raw}");
        assert!(guided_ess > 2.0 * blind_ess, "ESS fraction guided {guided_ess}, blind {blind_ess}");
    }

    #[test]
    fn a_rejected_agent_is_left_out_and_the_other_applied() {
        let mut f = gated(50, 4, 5);
        let mut twin = gated(50, 4, 5);
        f.step(Some(&Measurement::full(vec![1.2, 1.0])), None).unwrap();
        twin.step(Some(&Measurement::full(vec![1.2, 1.0])), None).unwrap();
        let a = f.step(Some(&Measurement::full(vec![1.25, 40.0])), None).unwrap();
        twin.step(Some(&Measurement::new(vec![0], vec![1.25])), None).unwrap();
        let gate = a.gate.as_ref().unwrap();
        assert!(gate.rejected_some() && gate.accepted == vec![0]);
        assert!(gate.reason().contains("group 1"), "{}", gate.reason());
        assert!(matches!(a.measurement, MeasurementOutcome::Applied { .. }));
        assert_eq!(f.particles(), twin.particles(), "the same as measuring the accepted agent alone");
    }

    #[test]
    fn a_run_of_rejections_reacquires_around_the_measurements() {
        let n = 3;
        let mut f = gated(60, 5, n);
        f.step(Some(&Measurement::full(vec![1.2, 1.0])), None).unwrap();
        // The truth jumps by 40 sigma and stays there.
        let mut last = None;
        for k in 0..n + 1 {
            let report = f.step(Some(&Measurement::full(vec![3.0, 3.0])), None).unwrap();
            if k < n {
                assert!(matches!(report.measurement, MeasurementOutcome::Rejected { .. }), "step {k}");
                assert_eq!(report.consecutive_rejections, k + 1);
                assert!(!report.reacquired);
            }
            last = Some(report);
        }
        let report = last.unwrap();
        assert!(report.reacquired, "the measurement after {n} rejections re-acquires");
        assert!(matches!(report.measurement, MeasurementOutcome::Applied { .. }));
        assert_eq!(report.consecutive_rejections, 0);
        assert_eq!(f.component_count(), 1);
        assert_eq!(f.particle_count(), 60);
        check_normalised(&f);
        assert!((report.estimate.mean[0] - 3.0).abs() < 0.1 && (report.estimate.mean[1] - 3.0).abs() < 0.1);
        // And it tracks from there.
        let report = f.step(Some(&Measurement::full(vec![3.0, 3.0])), None).unwrap();
        assert!(matches!(report.measurement, MeasurementOutcome::Applied { .. }));
    }

    #[test]
    fn relative_components_start_positive() {
        let belief = InitialBelief::history(line_window([-0.02, 0.01], [0.0, 0.0]), vec![0.05; 2]);
        let options =
            FilterOptions { scales: vec![StateScale::Relative, StateScale::Absolute], ..FilterOptions::new(50, 0) };
        let f = MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, options).unwrap();
        let p = f.particles();
        assert!(p.states.chunks_exact(2).all(|x| x[0] >= POSITIVE_FLOOR));
        assert!(p.states.chunks_exact(2).any(|x| x[1] < 0.0), "absolute components are left alone");
    }

    #[test]
    fn the_initial_spread_leaves_fixed_components_alone() {
        // A presence flag (fixed) at 1 with a spread given for every component.
        let belief = InitialBelief::history(line_window([0.5, 1.0], [0.0, 0.0]), vec![0.1; 2]);
        let options =
            FilterOptions { scales: vec![StateScale::Absolute, StateScale::Fixed], ..FilterOptions::new(50, 0) };
        let p = MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, options).unwrap().particles();
        assert!(p.states.chunks_exact(2).all(|x| x[1] == 1.0), "a flag was perturbed");
        assert!(p.states.chunks_exact(2).any(|x| x[0] != 0.5), "the spread still moves the other component");
    }

    #[test]
    fn roughening_spreads_resampled_copies_and_respects_scales() {
        // Two distinct particles, one of them nearly weightless: resampling copies the other.
        let windows: Vec<f32> = [line_window([1.0, 2.0], [0.0, 0.0]), line_window([1.5, 2.5], [0.0, 0.0])].concat();
        let belief = InitialBelief::Particles { windows: windows.clone(), log_weights: vec![0.0, 0.0] };
        let run = |roughening: Option<Roughening>, scales: Vec<StateScale>| {
            let options = FilterOptions { roughening, scales, ..FilterOptions::single(40, 1) };
            let mut f = MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, options).unwrap();
            let report = f.step(None, None).unwrap();
            (report, f.particles())
        };
        let (report, plain) = run(None, vec![]);
        assert_eq!(report.roughened_components, 0);
        let distinct = |p: &ParticleSnapshot, k: usize| {
            let mut v: Vec<f32> = p.states.chunks_exact(2).map(|x| x[k]).collect();
            v.sort_by(f32::total_cmp);
            v.dedup();
            v.len()
        };
        assert!(distinct(&plain, 0) <= 2);
        let (report, rough) = run(Some(Roughening::default()), vec![StateScale::Relative, StateScale::Fixed]);
        assert_eq!(report.roughened_components, 1);
        assert!(distinct(&rough, 0) > 30, "relative component jittered");
        assert!(distinct(&rough, 1) <= 2, "fixed component untouched");
        assert!(rough.states.chunks_exact(2).all(|x| x[0] > 0.0));
        // The jitter is a fraction of the spread (GSS: K E n^(-1/d), E = range 0.405 in log space).
        let xs: Vec<f64> = rough.states.chunks_exact(2).map(|x| x[0] as f64).collect();
        let sd = {
            let m = xs.iter().sum::<f64>() / xs.len() as f64;
            (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64).sqrt()
        };
        assert!(sd < 0.4, "{sd}");
        let bad = FilterOptions { scales: vec![StateScale::Absolute], ..FilterOptions::single(40, 1) };
        assert!(MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, bad).is_err());
        let bad = FilterOptions { roughening: Some(Roughening { constant: -1.0 }), ..FilterOptions::single(40, 1) };
        assert!(MixtureFilter::new(cv(0.0), gaussian(0.1), &belief, bad).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// Whatever the measurements (full, partial, missing, far off), the weights stay
        /// normalised within each component and across the mixture, and the budget holds.
        #[test]
        fn weights_stay_normalised(
            seed in 0u64..1000,
            particles in 10usize..80,
            hypotheses in 1usize..4,
            zs in prop::collection::vec((prop::option::of(-5.0f64..5.0), prop::option::of(-5.0f64..5.0)), 1..25),
            scheme in prop_oneof![Just(ResamplingScheme::Systematic), Just(ResamplingScheme::Stratified), Just(ResamplingScheme::Residual), Just(ResamplingScheme::Multinomial)],
        ) {
            let belief = InitialBelief::Hypotheses((0..hypotheses).map(|i| Hypothesis {
                window: line_window([i as f32 * 2.0 - 2.0, 0.0], [0.05, 0.0]),
                spread: vec![0.3, 0.3],
                weight: 1.0 + i as f64,
            }).collect());
            let options = FilterOptions {
                resampling: scheme,
                clustering: ClusteringOptions { every: 2, ..Default::default() },
                ..FilterOptions::new(particles, seed)
            };
            let mut f = MixtureFilter::new(cv(0.1), gaussian(0.3), &belief, options).unwrap();
            for (x, y) in zs {
                let report = f.step(Some(&Measurement::from_optional(&[x, y])), None).unwrap();
                check_normalised(&f);
                let counted: usize = report.estimate.components.iter().map(|c| c.particles).sum();
                prop_assert!(counted <= particles);
                if report.pruned.is_empty() {
                    prop_assert_eq!(counted, particles);
                }
                for c in &report.estimate.components {
                    prop_assert!(c.ess >= 1.0 - 1e-9 && c.ess <= c.particles as f64 + 1e-9);
                }
            }
        }

        /// With roughening, gating and re-acquisition on: weights stay normalised, the budget
        /// holds, a rejected step equals a prediction step bit for bit, seeds reproduce.
        #[test]
        fn production_options_keep_the_invariants(
            seed in 0u64..1000,
            particles in 10usize..60,
            zs in prop::collection::vec((prop::option::of(-3.0f64..3.0), prop::option::of(-3.0f64..3.0), prop::bool::weighted(0.15)), 1..20),
        ) {
            let make = || {
                let belief = InitialBelief::history(line_window([0.0, 0.0], [0.02, 0.0]), vec![0.1, 0.1]);
                let options = FilterOptions {
                    roughening: Some(Roughening::default()),
                    gating: Some(GatingOptions { groups: vec![vec![0], vec![1]], reacquire_after: 2, ..Default::default() }),
                    clustering: ClusteringOptions { every: 3, ..Default::default() },
                    ..FilterOptions::new(particles, seed)
                };
                MixtureFilter::new(cv(0.05), gaussian(0.1), &belief, options).unwrap()
            };
            let (mut f, mut g) = (make(), make());
            for (x, y, wild) in zs {
                let z = if wild { Measurement::full(vec![1e3, -1e3]) } else { Measurement::from_optional(&[x, y]) };
                let before = f.clone();
                let report = f.step(Some(&z), None).unwrap();
                let again = g.step(Some(&z), None).unwrap();
                prop_assert_eq!(&report, &again, "same seed, same steps");
                check_normalised(&f);
                let counted: usize = report.estimate.components.iter().map(|c| c.particles).sum();
                prop_assert!(counted <= particles);
                if report.pruned.is_empty() {
                    prop_assert_eq!(counted, particles);
                }
                if matches!(report.measurement, MeasurementOutcome::Rejected { .. }) {
                    let mut predicted = before;
                    predicted.step(None, None).unwrap();
                    prop_assert_eq!(f.particles(), predicted.particles());
                }
            }
        }
    }
}
