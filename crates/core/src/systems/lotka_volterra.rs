//! The Lotka-Volterra predator-prey system (paper Section IV).
//!
//! `x' = a x - b x y`, `y' = c x y - d y` with `a, b, c, d ~ U[3, 5]` per system
//! and the drawn state `(x0, y0) ~ U[1, 3]²`. Classical RK4 with step
//! [`LvSettings::rk4_step`]; a state is stored every [`LvSettings::subsample`]
//! RK4 steps, so one sample period is `rk4_step * subsample` time units. The
//! action is the state increment to the next sample, so the rollout update is
//! exactly `s_{t+1} = s_t + a_t`. The history window before the drawn state
//! comes from backward integration (Algorithm 1).
//!
//! The stochastic variant multiplies each component after every RK4 step by
//! `exp(σ √h ε − σ² h / 2)`, `ε ~ N(0, 1)` (multiplicative, positivity-preserving
//! process noise), so the true next action is a distribution, not a point mass.
//! Its history is the noisy forward path from the backward-integrated start.
//!
//! Every constant lives in [`LvSettings::default`] and is recorded in the model card.

use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::{Agent, DynamicSystem};
use crate::dataset::WindowedDataset;

/// System kind of Lotka-Volterra models in model cards.
pub const KIND: &str = "lotka-volterra";

/// All constants of the Lotka-Volterra study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LvSettings {
    /// Lower bound of the parameters `a, b, c, d`.
    pub param_low: f64,
    /// Upper bound of the parameters.
    pub param_high: f64,
    /// Lower bound of the drawn state components.
    pub init_low: f64,
    /// Upper bound of the drawn state components.
    pub init_high: f64,
    /// RK4 step in time units.
    pub rk4_step: f64,
    /// RK4 steps per stored sample.
    pub subsample: usize,
    /// States per history window (the drawn state included).
    pub history_len: usize,
    /// Multiplicative process-noise intensity σ (0 = the deterministic system).
    pub process_noise: f64,
    /// Future samples after the drawn state from which training windows are cut.
    /// 0 reproduces the PyTorch reference (every window ends at the drawn state);
    /// a positive value also trains on windows further along the orbit, which a
    /// 50-step rollout visits.
    pub train_offset_span: usize,
}

impl Default for LvSettings {
    fn default() -> Self {
        Self {
            param_low: 3.0,
            param_high: 5.0,
            init_low: 1.0,
            init_high: 3.0,
            rk4_step: 0.01,
            subsample: 5,
            history_len: 10,
            process_noise: 0.0,
            train_offset_span: 50,
        }
    }
}

impl LvSettings {
    /// The stochastic variant with noise intensity `sigma`.
    pub fn stochastic(sigma: f64) -> Self {
        Self { process_noise: sigma, ..Self::default() }
    }

    /// Time between two stored samples.
    pub fn sample_period(&self) -> f64 {
        self.rk4_step * self.subsample as f64
    }

    /// Checks the settings for values that cannot generate data.
    pub fn validate(&self) -> Result<(), String> {
        let finite =
            [self.param_low, self.param_high, self.init_low, self.init_high, self.rk4_step, self.process_noise];
        if finite.iter().any(|v| !v.is_finite()) {
            return Err("Lotka-Volterra settings must be finite".into());
        }
        if !(self.param_low > 0.0 && self.param_low <= self.param_high) {
            return Err("parameter range must be positive and ordered".into());
        }
        if !(self.init_low > 0.0 && self.init_low <= self.init_high) {
            return Err("initial-state range must be positive and ordered".into());
        }
        if self.rk4_step <= 0.0 || self.subsample == 0 || self.history_len == 0 {
            return Err("rk4_step, subsample and history_len must be positive".into());
        }
        if self.process_noise < 0.0 {
            return Err("process_noise must be non-negative".into());
        }
        Ok(())
    }
}

/// The four parameters of one system.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LvParams {
    /// Prey growth.
    pub a: f64,
    /// Predation.
    pub b: f64,
    /// Predator growth from predation.
    pub c: f64,
    /// Predator death.
    pub d: f64,
}

impl LvParams {
    /// Draws `a, b, c, d` uniformly from the settings' range.
    pub fn sample(settings: &LvSettings, rng: &mut StdRng) -> Self {
        let mut u = || rng.random_range(settings.param_low..=settings.param_high);
        Self { a: u(), b: u(), c: u(), d: u() }
    }

    /// Right-hand side of the ODE.
    pub fn rhs(&self, [x, y]: [f64; 2]) -> [f64; 2] {
        [self.a * x - self.b * x * y, self.c * x * y - self.d * y]
    }

    /// The conserved quantity `V = c x - d ln x + b y - a ln y`.
    pub fn invariant(&self, [x, y]: [f64; 2]) -> f64 {
        self.c * x - self.d * x.ln() + self.b * y - self.a * y.ln()
    }

    /// One classical RK4 step of size `h` (negative integrates backwards).
    pub fn rk4_step(&self, s: [f64; 2], h: f64) -> [f64; 2] {
        let add = |s: [f64; 2], k: [f64; 2], w: f64| [s[0] + w * k[0], s[1] + w * k[1]];
        let k1 = self.rhs(s);
        let k2 = self.rhs(add(s, k1, 0.5 * h));
        let k3 = self.rhs(add(s, k2, 0.5 * h));
        let k4 = self.rhs(add(s, k3, h));
        [
            s[0] + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            s[1] + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
        ]
    }

    /// Advances one stored sample (forward or backward) without noise.
    pub fn advance(&self, settings: &LvSettings, s: [f64; 2], backward: bool) -> [f64; 2] {
        let h = if backward { -settings.rk4_step } else { settings.rk4_step };
        (0..settings.subsample).fold(s, |s, _| self.rk4_step(s, h))
    }

    /// Advances one stored sample forward with the settings' process noise.
    pub fn advance_noisy(&self, settings: &LvSettings, mut s: [f64; 2], rng: &mut StdRng) -> [f64; 2] {
        let h = settings.rk4_step;
        let sigma = settings.process_noise;
        for _ in 0..settings.subsample {
            s = self.rk4_step(s, h);
            if sigma > 0.0 {
                for v in s.iter_mut() {
                    let eps: f64 = rng.sample(StandardNormal);
                    *v *= (sigma * h.sqrt() * eps - 0.5 * sigma * sigma * h).exp();
                }
            }
        }
        s
    }
}

/// One drawn system: parameters, its history window and a future.
#[derive(Debug, Clone, PartialEq)]
pub struct LvTrajectory {
    /// Parameters.
    pub params: LvParams,
    /// `history_len` states, oldest first, ending at the current state.
    pub history: Vec<[f64; 2]>,
    /// The states after the current one.
    pub future: Vec<[f64; 2]>,
}

impl LvTrajectory {
    /// Draws parameters and a state, integrates the history backwards and
    /// `horizon` samples forwards (with process noise for the stochastic variant).
    pub fn sample(settings: &LvSettings, horizon: usize, rng: &mut StdRng) -> Self {
        let params = LvParams::sample(settings, rng);
        let s0 = [
            rng.random_range(settings.init_low..=settings.init_high),
            rng.random_range(settings.init_low..=settings.init_high),
        ];
        Self::from_state(settings, params, s0, horizon, rng)
    }

    /// As [`Self::sample`] for given parameters and drawn state.
    pub fn from_state(settings: &LvSettings, params: LvParams, s0: [f64; 2], horizon: usize, rng: &mut StdRng) -> Self {
        let h = settings.history_len;
        let mut back = vec![s0];
        for _ in 1..h {
            let prev = *back.last().unwrap_or(&s0);
            back.push(params.advance(settings, prev, true));
        }
        back.reverse();
        let history = if settings.process_noise > 0.0 {
            // Noisy forward path from the backward-integrated start.
            let mut hist = vec![back[0]];
            for _ in 1..h {
                let prev = *hist.last().unwrap_or(&back[0]);
                hist.push(params.advance_noisy(settings, prev, rng));
            }
            hist
        } else {
            back
        };
        let future = Self::continue_from(settings, &params, *history.last().unwrap_or(&s0), horizon, rng);
        Self { params, history, future }
    }

    /// Integrates `horizon` samples forward from `s`.
    pub fn continue_from(
        settings: &LvSettings,
        params: &LvParams,
        mut s: [f64; 2],
        horizon: usize,
        rng: &mut StdRng,
    ) -> Vec<[f64; 2]> {
        let mut out = Vec::with_capacity(horizon);
        for _ in 0..horizon {
            s = if settings.process_noise > 0.0 {
                params.advance_noisy(settings, s, rng)
            } else {
                params.advance(settings, s, false)
            };
            out.push(s);
        }
        out
    }

    /// The history as a flat `f32` window `[H, 2]`.
    pub fn history_f32(&self) -> Vec<f32> {
        self.history.iter().flat_map(|s| [s[0] as f32, s[1] as f32]).collect()
    }
}

/// Held-out examples with their futures (for MAE and Algorithm 1).
#[derive(Debug, Clone)]
pub struct LvHeldOut {
    /// Window ending at the drawn state and the first action `a_0 = s_1 - s_0`.
    pub data: WindowedDataset,
    /// The trajectories, futures included.
    pub trajectories: Vec<LvTrajectory>,
}

fn push_window(data: &mut WindowedDataset, states: &[[f64; 2]], end: usize, h: usize) {
    let window: Vec<f32> = states[end + 1 - h..=end].iter().flat_map(|s| [s[0] as f32, s[1] as f32]).collect();
    let (cur, next) = (states[end], states[end + 1]);
    data.push(&window, &[(next[0] - cur[0]) as f32, (next[1] - cur[1]) as f32]);
}

/// Training set: `n` drawn systems, one window each, cut at a uniformly drawn
/// offset in `0..=train_offset_span` samples after the drawn state.
pub fn training_set(settings: &LvSettings, n: usize, rng: &mut StdRng) -> WindowedDataset {
    training_set_with_history_noise(settings, n, 0.0, rng)
}

/// As [`training_set`], with each window perturbed by a relative random walk
/// (not in the paper): the state at window position `k` is multiplied by
/// `exp(e_k)` per component, `e_k = e_{k-1} + σ ε_k`, `e_{-1} = 0`,
/// `ε ~ N(0, 1)`, and the target is the system's own next step from the
/// perturbed current state with the window's true parameters.
///
/// Why: an autoregressive rollout feeds the generator its own slightly wrong
/// past, a history no true orbit produced; trained only on exact windows the
/// networks read parameters from such a history badly and the error compounds
/// (the same remedy as input noise in learned simulators, Sanchez-Gonzalez et
/// al. 2020). `σ = 0` draws nothing extra, so the set equals [`training_set`]'s.
pub fn training_set_with_history_noise(
    settings: &LvSettings,
    n: usize,
    history_noise: f64,
    rng: &mut StdRng,
) -> WindowedDataset {
    let h = settings.history_len;
    let mut data = WindowedDataset::new(2, 2, h);
    for _ in 0..n {
        let offset = rng.random_range(0..=settings.train_offset_span);
        let traj = LvTrajectory::sample(settings, offset + 1, rng);
        let mut states: Vec<[f64; 2]> = traj.history.iter().chain(&traj.future).copied().collect();
        let end = h - 1 + offset;
        if history_noise > 0.0 {
            let mut walk = [0.0f64; 2];
            for s in &mut states[end + 1 - h..=end] {
                for (v, e) in s.iter_mut().zip(walk.iter_mut()) {
                    let eps: f64 = rng.sample(StandardNormal);
                    *e += history_noise * eps;
                    *v *= e.exp();
                }
            }
            // Draws nothing and equals `advance` when the system has no process noise.
            states[end + 1] = traj.params.advance_noisy(settings, states[end], rng);
        }
        push_window(&mut data, &states, end, h);
    }
    data
}

/// Held-out set: `n` drawn systems with windows ending at the drawn state and
/// `horizon` future samples (as the PyTorch reference's held-out set).
pub fn held_out_set(settings: &LvSettings, n: usize, horizon: usize, rng: &mut StdRng) -> LvHeldOut {
    let h = settings.history_len;
    let mut data = WindowedDataset::new(2, 2, h);
    let mut trajectories = Vec::with_capacity(n);
    for _ in 0..n {
        let traj = LvTrajectory::sample(settings, horizon.max(1), rng);
        let states: Vec<[f64; 2]> = traj.history.iter().chain(&traj.future).copied().collect();
        push_window(&mut data, &states, h - 1, h);
        trajectories.push(traj);
    }
    LvHeldOut { data, trajectories }
}

/// The Lotka-Volterra system as seen by the rollout: `s_{t+1} = s_t + a_t`.
#[derive(Debug, Clone, Default)]
pub struct LotkaVolterra {
    /// The constants it was generated with.
    pub settings: LvSettings,
}

impl DynamicSystem for LotkaVolterra {
    fn name(&self) -> &str {
        KIND
    }
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        2
    }
    fn sample_period(&self) -> f64 {
        self.settings.sample_period()
    }
    /// Populations are positive.
    fn state_domains(&self) -> Vec<super::ValueDomain> {
        vec![super::ValueDomain::Positive; 2]
    }
    fn apply_action(&self, state: &[f32], action: &[f32], next: &mut [f32]) {
        for ((n, s), a) in next.iter_mut().zip(state).zip(action) {
            *n = s + a;
        }
    }
    /// Prey `x` and predator `y`.
    fn agents(&self) -> Vec<Agent> {
        vec![
            Agent { id: "prey".into(), components: vec!["x".into()], state_indices: vec![0] },
            Agent { id: "predator".into(), components: vec!["y".into()], state_indices: vec![1] },
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn rk4_conserves_the_invariant_over_1000_steps() {
        let mut rng = StdRng::seed_from_u64(0);
        let settings = LvSettings::default();
        let mut worst: f64 = 0.0;
        for _ in 0..20 {
            let p = LvParams::sample(&settings, &mut rng);
            let mut s = [rng.random_range(1.0..3.0), rng.random_range(1.0..3.0)];
            let v0 = p.invariant(s);
            for _ in 0..1000 {
                s = p.rk4_step(s, settings.rk4_step);
            }
            worst = worst.max(((p.invariant(s) - v0) / v0).abs());
        }
        println!("largest relative drift of V over 1000 RK4 steps (20 systems): {worst:.2e}");
        assert!(worst < 1e-6, "relative drift of V: {worst:e}");
    }

    #[test]
    fn backward_then_forward_returns_to_the_start() {
        let mut rng = StdRng::seed_from_u64(1);
        let settings = LvSettings::default();
        let p = LvParams::sample(&settings, &mut rng);
        let start = [2.1, 1.4];
        let mut s = start;
        for _ in 0..200 {
            s = p.rk4_step(s, -settings.rk4_step);
        }
        for _ in 0..200 {
            s = p.rk4_step(s, settings.rk4_step);
        }
        // RK4 is not exactly time-reversible; its local error O(h^5) leaves ~2e-8 here.
        let err = ((s[0] - start[0]).abs() / start[0]).max((s[1] - start[1]).abs() / start[1]);
        println!("backward-then-forward relative error after 200 + 200 RK4 steps: {err:.2e}");
        assert!(err < 1e-6, "relative error {err:e} at {s:?}");
    }

    #[test]
    fn held_out_reference_points_match_the_pytorch_reference() {
        // The reference reports zero-action MAE ~0.38 and repeat-last-increment ~0.11.
        let settings = LvSettings::default();
        let held = held_out_set(&settings, 2000, 1, &mut StdRng::seed_from_u64(2));
        let d = &held.data;
        let (mut zero, mut repeat) = (0.0f64, 0.0f64);
        for i in 0..d.len() {
            let (w, a) = (d.history(i), d.action(i));
            for k in 0..2 {
                zero += a[k].abs() as f64;
                let last = w[18 + k] - w[16 + k];
                repeat += (a[k] - last).abs() as f64;
            }
        }
        let n = (2 * d.len()) as f64;
        assert!((zero / n - 0.38).abs() < 0.03, "zero-action MAE {}", zero / n);
        assert!((repeat / n - 0.11).abs() < 0.02, "repeat MAE {}", repeat / n);
    }

    #[test]
    fn windows_are_consistent_with_the_update() {
        let settings = LvSettings::default();
        let data = training_set(&settings, 50, &mut StdRng::seed_from_u64(3));
        assert_eq!(data.len(), 50);
        let sys = LotkaVolterra { settings };
        let mut next = [0.0f32; 2];
        let d = &data;
        sys.apply_action(&d.history(0)[18..20], d.action(0), &mut next);
        assert!(next.iter().all(|v| v.is_finite() && *v > 0.0));
    }

    #[test]
    fn history_noise_perturbs_windows_and_keeps_targets_on_the_true_system() {
        let settings = LvSettings::default();
        let clean = training_set(&settings, 200, &mut StdRng::seed_from_u64(3));
        let zero = training_set_with_history_noise(&settings, 200, 0.0, &mut StdRng::seed_from_u64(3));
        assert_eq!(clean.history(17), zero.history(17));
        assert_eq!(clean.action(17), zero.action(17));
        let sigma = 0.01;
        let noisy = training_set_with_history_noise(&settings, 200, sigma, &mut StdRng::seed_from_u64(3));
        // Replay the draws to know each window's parameters and clean states.
        let mut rng = StdRng::seed_from_u64(3);
        let h = settings.history_len;
        let mut last_log_ratio = Vec::new();
        for i in 0..200 {
            let offset = rng.random_range(0..=settings.train_offset_span);
            let traj = LvTrajectory::sample(&settings, offset + 1, &mut rng);
            for _ in 0..2 * h {
                let _: f64 = rng.sample(StandardNormal);
            }
            let states: Vec<[f64; 2]> = traj.history.iter().chain(&traj.future).copied().collect();
            let (w, a) = (noisy.history(i), noisy.action(i));
            let current = [w[2 * h - 2] as f64, w[2 * h - 1] as f64];
            let target = traj.params.advance(&settings, current, false);
            for k in 0..2 {
                assert!(((current[k] + a[k] as f64) - target[k]).abs() < 1e-4 * target[k].max(1.0), "window {i}");
                last_log_ratio.push((current[k] / states[h - 1 + offset][k]).ln());
            }
        }
        // The walk's last position has spread σ √h.
        let n = last_log_ratio.len() as f64;
        let std = (last_log_ratio.iter().map(|v| v * v).sum::<f64>() / n).sqrt();
        let expected = sigma * (h as f64).sqrt();
        assert!((std / expected - 1.0).abs() < 0.15, "spread {std} against {expected}");
    }

    #[test]
    fn stochastic_variant_spreads_the_next_state() {
        let settings = LvSettings::stochastic(0.2);
        let mut rng = StdRng::seed_from_u64(4);
        let p = LvParams { a: 4.0, b: 4.0, c: 4.0, d: 4.0 };
        let next: Vec<f64> = (0..500).map(|_| p.advance_noisy(&settings, [2.0, 1.0], &mut rng)[0]).collect();
        let mean = next.iter().sum::<f64>() / 500.0;
        let std = (next.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 499.0).sqrt();
        let det = p.advance(&settings, [2.0, 1.0], false)[0];
        // Relative spread about sigma * sqrt(period) = 0.2 * sqrt(0.05) ~ 4.5 %.
        assert!(std / det > 0.03 && std / det < 0.06, "relative std {}", std / det);
        assert!((mean - det).abs() / det < 0.01, "mean {mean} vs deterministic {det}");
    }

    #[test]
    fn settings_validation() {
        assert!(LvSettings::default().validate().is_ok());
        assert!(LvSettings { rk4_step: -0.1, ..LvSettings::default() }.validate().is_err());
        assert!(LvSettings { param_low: 6.0, ..LvSettings::default() }.validate().is_err());
    }
}
