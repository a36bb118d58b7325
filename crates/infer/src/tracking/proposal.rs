//! Proposals `f_n(x_k | x_{k-1}, e_{k-1})`: how the prior update moves particles.
//!
//! A proposal sees every particle's history window `[rows, H, S]` (oldest first, the newest
//! state last) and writes one next state per particle. The filter calls it once per step for
//! all particles of all components, so an implementation should batch.
//!
//! Adapters:
//! - [`GeneratorProposal`]: the trained generator through [`ActionSampler`] and a
//!   [`DynamicSystem`]; one batched `sample_actions` call per step (the paper's implicit proposal).
//! - [`LvOracleProposal`]: the true Lotka-Volterra dynamics of one system with its
//!   multiplicative process noise (the oracle of the Fig. 2d study).
//! - [`ConstantVelocityProposal`]: `x_k = x_{k-1} + (x_{k-1} - x_{k-2}) + N(0, q²)` (naive).

use std::sync::Arc;

use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;

use super::TrackingError;
use crate::rollout::ActionSampler;
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::lotka_volterra::{LvParams, LvSettings};

/// Exterior information `e_{k-1}`: state components observed but not predicted (e.g. other
/// agents' states). Before the prior update the filter writes these values into the newest
/// state of every particle's window, so the proposal is conditioned on them; proposals also
/// receive it and may use it otherwise.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Exterior {
    /// State components given (distinct indices).
    pub components: Vec<usize>,
    /// Their values at time `k-1`, one per component.
    pub values: Vec<f32>,
}

impl Exterior {
    /// Checks lengths, range, distinctness and finiteness for a state of `state_dim` components.
    pub fn check(&self, state_dim: usize) -> Result<(), TrackingError> {
        let bad = |msg: String| Err(TrackingError::InvalidExterior(msg));
        if self.values.len() != self.components.len() {
            return bad(format!("{} values for {} components", self.values.len(), self.components.len()));
        }
        for (i, &c) in self.components.iter().enumerate() {
            if c >= state_dim {
                return bad(format!("component {c} is out of range for state dimension {state_dim}"));
            }
            if self.components[..i].contains(&c) {
                return bad(format!("component {c} appears twice"));
            }
            if !self.values[i].is_finite() {
                return bad(format!("value of component {c} is {}", self.values[i]));
            }
        }
        Ok(())
    }
}

/// The prior-update sampler of the filter.
pub trait Proposal: Send + Sync {
    /// Short name for reports (e.g. `"generator"`).
    fn name(&self) -> &str;
    /// State components.
    fn state_dim(&self) -> usize;
    /// States per history window.
    fn history_len(&self) -> usize;

    /// Samples one next state per window: `windows [rows, H, S]` -> `next [rows, S]`.
    ///
    /// Non-finite outputs are allowed; the filter gives such particles zero weight.
    fn propagate(
        &self,
        windows: &[f32],
        rows: usize,
        exterior: Option<&Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
    ) -> Result<(), TrackingError>;

    /// As [`Proposal::propagate`], but the additive process noise of every component `c` with
    /// `defer[c]` is not added: its standard normal draw is written to `eps [rows, S]` instead
    /// (drawn in the same order as `propagate` draws it, so that `next[r, c] += q_c * eps[r, c]`
    /// afterwards gives exactly `propagate`'s output) and the per-component `q` is returned
    /// (0 where nothing was deferred). The filter's guided proposal draws those components
    /// from their posterior given the measurement instead. `None`: this proposal defers
    /// nothing (the default: it propagates as [`Proposal::propagate`], `eps` untouched).
    #[allow(clippy::too_many_arguments)]
    fn propagate_deferring(
        &self,
        windows: &[f32],
        rows: usize,
        exterior: Option<&Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
        defer: &[bool],
        eps: &mut [f32],
    ) -> Result<Option<Vec<f32>>, TrackingError> {
        let _ = (defer, eps);
        self.propagate(windows, rows, exterior, rng, next)?;
        Ok(None)
    }

    /// Samples `horizon` future states per window without measurements: `[rows, horizon, S]`.
    /// The default repeats [`Proposal::propagate`] and slides the windows.
    fn rollout(
        &self,
        windows: &[f32],
        rows: usize,
        horizon: usize,
        rng: &mut StdRng,
    ) -> Result<Vec<f32>, TrackingError> {
        default_rollout(self, windows, rows, horizon, rng)
    }
}

/// Checks the window buffer of a proposal call.
fn check_windows(windows: &[f32], rows: usize, h: usize, s: usize, next_len: usize) -> Result<(), TrackingError> {
    if windows.len() != rows * h * s || next_len != rows * s {
        return Err(TrackingError::InvalidConfig(format!(
            "proposal buffers: {} window values and {next_len} outputs for {rows} rows of {h} x {s}",
            windows.len()
        )));
    }
    Ok(())
}

/// Appends `next [rows, S]` to the windows `[rows, H, S]`, dropping the oldest state.
pub fn slide_windows(windows: &mut [f32], rows: usize, h: usize, s: usize, next: &[f32]) {
    for r in 0..rows {
        let w = &mut windows[r * h * s..(r + 1) * h * s];
        w.copy_within(s.., 0);
        w[(h - 1) * s..].copy_from_slice(&next[r * s..(r + 1) * s]);
    }
}

/// Rollout by repeated propagation: `[rows, horizon, S]`.
pub fn default_rollout<P: Proposal + ?Sized>(
    proposal: &P,
    windows: &[f32],
    rows: usize,
    horizon: usize,
    rng: &mut StdRng,
) -> Result<Vec<f32>, TrackingError> {
    let (h, s) = (proposal.history_len(), proposal.state_dim());
    check_windows(windows, rows, h, s, rows * s)?;
    let mut w = windows.to_vec();
    let mut next = vec![0.0f32; rows * s];
    let mut out = vec![0.0f32; rows * horizon * s];
    for t in 0..horizon {
        proposal.propagate(&w, rows, None, rng, &mut next)?;
        slide_windows(&mut w, rows, h, s, &next);
        for r in 0..rows {
            out[(r * horizon + t) * s..(r * horizon + t + 1) * s].copy_from_slice(&next[r * s..(r + 1) * s]);
        }
    }
    Ok(out)
}

/// How one state component is perturbed: by process noise, roughening and re-acquisition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StateScale {
    /// Additive perturbations in the component's own unit (positions, offsets, velocities).
    Absolute,
    /// Multiplicative (log-normal) perturbations: for positive quantities (populations).
    Relative,
    /// Never perturbed (discrete flags such as a neighbour's presence).
    Fixed,
}

/// Extra process noise on one state component.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ComponentNoise {
    /// None.
    None,
    /// `x += q ε`, `ε ~ N(0, 1)`.
    Additive(f32),
    /// `x *= exp(q ε - q² / 2)`.
    Relative(f32),
}

impl ComponentNoise {
    /// The standard deviation `q` (0 for none).
    pub fn std(self) -> f32 {
        match self {
            ComponentNoise::None => 0.0,
            ComponentNoise::Additive(q) | ComponentNoise::Relative(q) => q,
        }
    }

    /// The scale this noise acts on.
    pub fn scale(self) -> StateScale {
        match self {
            ComponentNoise::None => StateScale::Fixed,
            ComponentNoise::Additive(_) => StateScale::Absolute,
            ComponentNoise::Relative(_) => StateScale::Relative,
        }
    }

    /// The same kind with standard deviation `q`.
    pub fn with_std(self, q: f32) -> Self {
        match self {
            ComponentNoise::None => ComponentNoise::None,
            ComponentNoise::Additive(_) => ComponentNoise::Additive(q),
            ComponentNoise::Relative(_) => ComponentNoise::Relative(q),
        }
    }

    fn apply(self, v: &mut f32, rng: &mut StdRng) {
        match self {
            ComponentNoise::None => {}
            ComponentNoise::Additive(q) => *v += q * rng.sample::<f32, _>(StandardNormal),
            ComponentNoise::Relative(q) => *v *= (q * rng.sample::<f32, _>(StandardNormal) - 0.5 * q * q).exp(),
        }
    }
}

/// Extra process noise on top of a proposal's samples, per state component.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum ProcessNoise {
    /// None: the generator's own sample spread is the only noise.
    None,
    /// `x += q ε`, `ε ~ N(0, 1)`: absolute standard deviations `q`.
    Additive(Vec<f32>),
    /// `x *= exp(q ε - q² / 2)`: relative (log-normal, mean-preserving, sign-keeping), as the
    /// Lotka-Volterra system's own process noise.
    Relative(Vec<f32>),
    /// One kind and level per component (e.g. relative on positive states, additive on
    /// positions, none on presence flags).
    PerComponent(Vec<ComponentNoise>),
}

impl ProcessNoise {
    /// The noise of every component as a list (empty for [`ProcessNoise::None`]).
    pub fn components(&self) -> Vec<ComponentNoise> {
        match self {
            ProcessNoise::None => Vec::new(),
            ProcessNoise::Additive(q) => q.iter().map(|q| ComponentNoise::Additive(*q)).collect(),
            ProcessNoise::Relative(q) => q.iter().map(|q| ComponentNoise::Relative(*q)).collect(),
            ProcessNoise::PerComponent(c) => c.clone(),
        }
    }

    fn values(&self) -> Vec<f32> {
        self.components().iter().map(|c| c.std()).collect()
    }

    fn is_active(&self) -> bool {
        self.values().iter().any(|q| *q > 0.0)
    }

    fn apply(&self, state: &mut [f32], rng: &mut StdRng) {
        match self {
            ProcessNoise::None => {}
            ProcessNoise::Additive(q) => {
                for (v, q) in state.iter_mut().zip(q) {
                    ComponentNoise::Additive(*q).apply(v, rng);
                }
            }
            ProcessNoise::Relative(q) => {
                for (v, q) in state.iter_mut().zip(q) {
                    ComponentNoise::Relative(*q).apply(v, rng);
                }
            }
            ProcessNoise::PerComponent(c) => {
                for (v, c) in state.iter_mut().zip(c) {
                    c.apply(v, rng);
                }
            }
        }
    }
}

/// The generator as implicit proposal: `x_k = update(x_{k-1}, a)`, `a ~ G(z | window)`,
/// optionally with extra [`ProcessNoise`].
#[derive(Clone)]
pub struct GeneratorProposal {
    sampler: Arc<dyn ActionSampler>,
    system: Arc<dyn DynamicSystem>,
    process_noise: ProcessNoise,
}

impl std::fmt::Debug for GeneratorProposal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GeneratorProposal")
            .field("system", &self.system.name())
            .field("state_dim", &self.sampler.state_dim())
            .field("history_len", &self.sampler.history_len())
            .finish()
    }
}

impl GeneratorProposal {
    /// Wraps a sampler and the system it was trained on; their sizes must agree.
    pub fn new(sampler: Arc<dyn ActionSampler>, system: Arc<dyn DynamicSystem>) -> Result<Self, TrackingError> {
        if sampler.state_dim() != system.state_dim() || sampler.action_dim() != system.action_dim() {
            return Err(TrackingError::InvalidConfig(format!(
                "sampler has state/action {}/{}, system '{}' {}/{}",
                sampler.state_dim(),
                sampler.action_dim(),
                system.name(),
                system.state_dim(),
                system.action_dim()
            )));
        }
        if sampler.state_dim() == 0 || sampler.history_len() == 0 {
            return Err(TrackingError::InvalidConfig("sampler has an empty state or history".into()));
        }
        Ok(Self { sampler, system, process_noise: ProcessNoise::None })
    }

    /// The same proposal with extra process noise on each proposed state, for a generator whose
    /// own sample spread is smaller than its error (one finite, non-negative value per state
    /// component). The batched prior update stays one `sample_actions` call; futures are then
    /// rolled out step by step (the sampler's cached rollout cannot add the noise).
    pub fn with_process_noise(mut self, noise: ProcessNoise) -> Result<Self, TrackingError> {
        let q = noise.values();
        if !matches!(noise, ProcessNoise::None) && q.len() != self.sampler.state_dim() {
            return Err(TrackingError::InvalidConfig(format!(
                "{} process-noise values for state dimension {}",
                q.len(),
                self.sampler.state_dim()
            )));
        }
        if q.iter().any(|q| !(q.is_finite() && *q >= 0.0)) {
            return Err(TrackingError::InvalidConfig("process noise must be finite and >= 0".into()));
        }
        self.process_noise = noise;
        Ok(self)
    }

    /// The extra process noise.
    pub fn process_noise(&self) -> &ProcessNoise {
        &self.process_noise
    }

    /// The dynamic system actions are applied to.
    pub fn system(&self) -> &dyn DynamicSystem {
        &*self.system
    }
}

impl Proposal for GeneratorProposal {
    fn name(&self) -> &str {
        "generator"
    }
    fn state_dim(&self) -> usize {
        self.sampler.state_dim()
    }
    fn history_len(&self) -> usize {
        self.sampler.history_len()
    }

    fn propagate(
        &self,
        windows: &[f32],
        rows: usize,
        _exterior: Option<&Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
    ) -> Result<(), TrackingError> {
        let (h, s, a) = (self.sampler.history_len(), self.sampler.state_dim(), self.sampler.action_dim());
        check_windows(windows, rows, h, s, next.len())?;
        let mut actions = vec![0.0f32; rows * a];
        // The one batched generator call of the prior update.
        self.sampler.sample_actions(windows, rows, rng, &mut actions)?;
        for r in 0..rows {
            let newest = &windows[(r * h + h - 1) * s..(r * h + h) * s];
            self.system.apply_action(newest, &actions[r * a..(r + 1) * a], &mut next[r * s..(r + 1) * s]);
        }
        if self.process_noise.is_active() {
            next.chunks_exact_mut(s).for_each(|row| self.process_noise.apply(row, rng));
        }
        Ok(())
    }

    fn propagate_deferring(
        &self,
        windows: &[f32],
        rows: usize,
        exterior: Option<&Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
        defer: &[bool],
        eps: &mut [f32],
    ) -> Result<Option<Vec<f32>>, TrackingError> {
        let s = self.sampler.state_dim();
        let noise = self.process_noise.components();
        let q: Vec<f32> = (0..s)
            .map(|c| match noise.get(c) {
                Some(ComponentNoise::Additive(q)) if defer.get(c) == Some(&true) => *q,
                _ => 0.0,
            })
            .collect();
        if !self.process_noise.is_active() || q.iter().all(|q| *q <= 0.0) || eps.len() != next.len() {
            self.propagate(windows, rows, exterior, rng, next)?;
            return Ok(None);
        }
        let (h, a) = (self.sampler.history_len(), self.sampler.action_dim());
        check_windows(windows, rows, h, s, next.len())?;
        let mut actions = vec![0.0f32; rows * a];
        self.sampler.sample_actions(windows, rows, rng, &mut actions)?;
        for r in 0..rows {
            let newest = &windows[(r * h + h - 1) * s..(r * h + h) * s];
            self.system.apply_action(newest, &actions[r * a..(r + 1) * a], &mut next[r * s..(r + 1) * s]);
        }
        // The same draws in the same order as `ProcessNoise::apply`.
        for (row, e) in next.chunks_exact_mut(s).zip(eps.chunks_exact_mut(s)) {
            for (c, (v, kind)) in row.iter_mut().zip(&noise).enumerate() {
                if q[c] > 0.0 {
                    e[c] = rng.sample::<f32, _>(StandardNormal);
                } else {
                    kind.apply(v, rng);
                }
            }
        }
        Ok(Some(q))
    }

    fn rollout(
        &self,
        windows: &[f32],
        rows: usize,
        horizon: usize,
        rng: &mut StdRng,
    ) -> Result<Vec<f32>, TrackingError> {
        if self.process_noise.is_active() {
            return default_rollout(self, windows, rows, horizon, rng);
        }
        // The sampler's own (for the generator: cached sliding-window) rollout.
        Ok(self.sampler.rollout(&*self.system, windows, rows, horizon, rng)?)
    }
}

/// The true Lotka-Volterra dynamics of one system with multiplicative process noise
/// (`LvSettings::process_noise`, see [`LvParams::advance_noisy`]); ignores all but the newest
/// state of each window.
#[derive(Debug, Clone, PartialEq)]
pub struct LvOracleProposal {
    params: LvParams,
    settings: LvSettings,
}

impl LvOracleProposal {
    /// The oracle for parameters `params`; `settings` give the integration step, the sample
    /// period, the history length and the process noise σ.
    pub fn new(params: LvParams, settings: LvSettings) -> Result<Self, TrackingError> {
        settings.validate().map_err(|e| TrackingError::InvalidConfig(format!("oracle settings: {e}")))?;
        if [params.a, params.b, params.c, params.d].iter().any(|v| !v.is_finite()) {
            return Err(TrackingError::InvalidConfig("oracle parameters must be finite".into()));
        }
        Ok(Self { params, settings })
    }

    /// The system parameters.
    pub fn params(&self) -> &LvParams {
        &self.params
    }
}

impl Proposal for LvOracleProposal {
    fn name(&self) -> &str {
        "oracle"
    }
    fn state_dim(&self) -> usize {
        2
    }
    fn history_len(&self) -> usize {
        self.settings.history_len
    }

    fn propagate(
        &self,
        windows: &[f32],
        rows: usize,
        _exterior: Option<&Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
    ) -> Result<(), TrackingError> {
        let h = self.settings.history_len;
        check_windows(windows, rows, h, 2, next.len())?;
        for r in 0..rows {
            let newest = &windows[(r * h + h - 1) * 2..(r * h + h) * 2];
            let s = [newest[0] as f64, newest[1] as f64];
            let n = self.params.advance_noisy(&self.settings, s, rng);
            next[r * 2] = n[0] as f32;
            next[r * 2 + 1] = n[1] as f32;
        }
        Ok(())
    }
}

/// Naive constant-velocity proposal: `x_k = 2 x_{k-1} - x_{k-2} + N(0, diag(q²))` (with a
/// one-state window the velocity is zero: a random walk).
#[derive(Debug, Clone, PartialEq)]
pub struct ConstantVelocityProposal {
    history_len: usize,
    noise_std: Vec<f32>,
}

impl ConstantVelocityProposal {
    /// `noise_std` has one finite, non-negative standard deviation per state component.
    pub fn new(history_len: usize, noise_std: Vec<f32>) -> Result<Self, TrackingError> {
        if history_len == 0 || noise_std.is_empty() {
            return Err(TrackingError::InvalidConfig("constant velocity: empty history or state".into()));
        }
        if noise_std.iter().any(|q| !(q.is_finite() && *q >= 0.0)) {
            return Err(TrackingError::InvalidConfig("constant velocity: noise must be finite and >= 0".into()));
        }
        Ok(Self { history_len, noise_std })
    }
}

impl Proposal for ConstantVelocityProposal {
    fn name(&self) -> &str {
        "constant-velocity"
    }
    fn state_dim(&self) -> usize {
        self.noise_std.len()
    }
    fn history_len(&self) -> usize {
        self.history_len
    }

    fn propagate(
        &self,
        windows: &[f32],
        rows: usize,
        _exterior: Option<&Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
    ) -> Result<(), TrackingError> {
        let (h, s) = (self.history_len, self.noise_std.len());
        check_windows(windows, rows, h, s, next.len())?;
        for r in 0..rows {
            let w = &windows[r * h * s..(r + 1) * h * s];
            let newest = &w[(h - 1) * s..];
            for k in 0..s {
                let velocity = if h >= 2 { newest[k] - w[(h - 2) * s + k] } else { 0.0 };
                let eps: f32 = rng.sample(StandardNormal);
                next[r * s + k] = newest[k] + velocity + self.noise_std[k] * eps;
            }
        }
        Ok(())
    }

    fn propagate_deferring(
        &self,
        windows: &[f32],
        rows: usize,
        exterior: Option<&Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
        defer: &[bool],
        eps: &mut [f32],
    ) -> Result<Option<Vec<f32>>, TrackingError> {
        let s = self.noise_std.len();
        let q: Vec<f32> = (0..s).map(|k| if defer.get(k) == Some(&true) { self.noise_std[k] } else { 0.0 }).collect();
        if q.iter().all(|q| *q <= 0.0) || eps.len() != next.len() {
            self.propagate(windows, rows, exterior, rng, next)?;
            return Ok(None);
        }
        let h = self.history_len;
        check_windows(windows, rows, h, s, next.len())?;
        for r in 0..rows {
            let w = &windows[r * h * s..(r + 1) * h * s];
            let newest = &w[(h - 1) * s..];
            for k in 0..s {
                let velocity = if h >= 2 { newest[k] - w[(h - 2) * s + k] } else { 0.0 };
                let e: f32 = rng.sample(StandardNormal);
                if q[k] > 0.0 {
                    next[r * s + k] = newest[k] + velocity;
                    eps[r * s + k] = e;
                } else {
                    next[r * s + k] = newest[k] + velocity + self.noise_std[k] * e;
                }
            }
        }
        Ok(Some(q))
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    //! A tiny deterministic-plus-noise action sampler (no network) for fast filter tests.
    use super::*;
    use crate::rollout::{RolloutError, check_histories};

    /// `a = velocity of the window + N(0, std²)` per component: a constant-velocity "generator".
    pub struct VelocitySampler {
        pub state_dim: usize,
        pub history_len: usize,
        pub std: f32,
        pub calls: std::sync::atomic::AtomicUsize,
    }

    impl VelocitySampler {
        pub fn new(state_dim: usize, history_len: usize, std: f32) -> Self {
            Self { state_dim, history_len, std, calls: Default::default() }
        }
    }

    impl ActionSampler for VelocitySampler {
        fn history_len(&self) -> usize {
            self.history_len
        }
        fn state_dim(&self) -> usize {
            self.state_dim
        }
        fn action_dim(&self) -> usize {
            self.state_dim
        }
        fn sample_actions(
            &self,
            histories: &[f32],
            rows: usize,
            rng: &mut StdRng,
            out: &mut [f32],
        ) -> Result<(), RolloutError> {
            let (h, s) = (self.history_len, self.state_dim);
            check_histories(histories, rows, h, s)?;
            self.calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            for r in 0..rows {
                let w = &histories[r * h * s..(r + 1) * h * s];
                for k in 0..s {
                    let v = if h >= 2 { w[(h - 1) * s + k] - w[(h - 2) * s + k] } else { 0.0 };
                    let eps: f32 = rng.sample(StandardNormal);
                    out[r * s + k] = v + self.std * eps;
                }
            }
            Ok(())
        }
    }

    pub use crate::rollout::test_support::Additive;
}

#[cfg(test)]
mod tests {
    use super::test_support::*;
    use super::*;
    use rand::SeedableRng;

    fn windows(rows: usize, h: usize) -> Vec<f32> {
        (0..rows)
            .flat_map(|r| (0..h).flat_map(move |t| [1.0 + 0.1 * t as f32, 2.0 - 0.05 * t as f32 + r as f32]))
            .collect()
    }

    #[test]
    fn generator_adapter_makes_one_batched_call_and_applies_the_system() {
        let sampler = Arc::new(VelocitySampler::new(2, 4, 0.0));
        let p = GeneratorProposal::new(sampler.clone(), Arc::new(Additive(2))).unwrap();
        let w = windows(3, 4);
        let mut next = vec![0.0; 6];
        p.propagate(&w, 3, None, &mut StdRng::seed_from_u64(0), &mut next).unwrap();
        assert_eq!(sampler.calls.load(std::sync::atomic::Ordering::Relaxed), 1);
        // Zero-noise velocity sampler + additive system = exact linear extrapolation.
        for r in 0..3 {
            assert!((next[r * 2] - 1.4).abs() < 1e-6);
            assert!((next[r * 2 + 1] - (2.0 - 0.2 + r as f32)).abs() < 1e-5);
        }
        assert!(GeneratorProposal::new(sampler.clone(), Arc::new(Additive(3))).is_err());
    }

    #[test]
    fn process_noise_spreads_the_generator_and_is_validated() {
        let sampler = Arc::new(VelocitySampler::new(2, 4, 0.0));
        let base = GeneratorProposal::new(sampler, Arc::new(Additive(2))).unwrap();
        let w: Vec<f32> = windows(1, 4).repeat(2000);
        let spread = |noise: ProcessNoise| {
            let p = base.clone().with_process_noise(noise).unwrap();
            let mut next = vec![0.0; 4000];
            p.propagate(&w, 2000, None, &mut StdRng::seed_from_u64(1), &mut next).unwrap();
            let x: Vec<f64> = next.chunks_exact(2).map(|s| s[0] as f64).collect();
            let mean = x.iter().sum::<f64>() / x.len() as f64;
            (mean, (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / x.len() as f64).sqrt())
        };
        // Deterministic next x is 1.4; additive 0.1 gives std 0.1, relative 0.1 gives ~0.14.
        let (m, sd) = spread(ProcessNoise::Additive(vec![0.1, 0.0]));
        assert!((m - 1.4).abs() < 0.01 && (sd - 0.1).abs() < 0.01, "{m} {sd}");
        let (m, sd) = spread(ProcessNoise::Relative(vec![0.1, 0.0]));
        assert!((m - 1.4).abs() < 0.01 && (sd - 0.14).abs() < 0.015, "{m} {sd}");
        assert_eq!(spread(ProcessNoise::None).1, 0.0);
        assert!(base.clone().with_process_noise(ProcessNoise::Additive(vec![0.1])).is_err());
        assert!(base.clone().with_process_noise(ProcessNoise::Relative(vec![0.1, f32::NAN])).is_err());
        assert!(base.with_process_noise(ProcessNoise::Additive(vec![-0.1, 0.0])).is_err());
    }

    #[test]
    fn oracle_follows_the_true_dynamics_without_noise() {
        let settings = LvSettings::default();
        let params = LvParams { a: 4.0, b: 3.5, c: 4.5, d: 3.2 };
        let p = LvOracleProposal::new(params, settings.clone()).unwrap();
        let w = windows(2, settings.history_len);
        let mut next = vec![0.0; 4];
        p.propagate(&w, 2, None, &mut StdRng::seed_from_u64(0), &mut next).unwrap();
        let h = settings.history_len;
        let newest = [w[(h - 1) * 2] as f64, w[(h - 1) * 2 + 1] as f64];
        let expected = params.advance(&settings, newest, false);
        assert!((next[0] as f64 - expected[0]).abs() < 1e-5 && (next[1] as f64 - expected[1]).abs() < 1e-5);
        assert!(LvOracleProposal::new(params, LvSettings { rk4_step: 0.0, ..settings }).is_err());
    }

    #[test]
    fn constant_velocity_extrapolates_and_rollout_slides() {
        let p = ConstantVelocityProposal::new(3, vec![0.0, 0.0]).unwrap();
        let w = vec![0.0, 0.0, 1.0, 2.0, 2.0, 4.0];
        let out = p.rollout(&w, 1, 3, &mut StdRng::seed_from_u64(0)).unwrap();
        assert_eq!(out, vec![3.0, 6.0, 4.0, 8.0, 5.0, 10.0]);
        assert!(ConstantVelocityProposal::new(3, vec![f32::NAN]).is_err());
        assert!(p.rollout(&w[..4], 1, 3, &mut StdRng::seed_from_u64(0)).is_err());
    }

    #[test]
    fn exterior_checks() {
        assert!(Exterior { components: vec![0], values: vec![1.0] }.check(2).is_ok());
        assert!(Exterior { components: vec![2], values: vec![1.0] }.check(2).is_err());
        assert!(Exterior { components: vec![0, 0], values: vec![1.0, 1.0] }.check(2).is_err());
        assert!(Exterior { components: vec![0], values: vec![f32::NAN] }.check(2).is_err());
        assert!(Exterior { components: vec![0], values: vec![] }.check(2).is_err());
    }
}
