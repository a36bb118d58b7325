//! The ambiguous-start experiment: a single particle filter against the mixture when only the
//! prey is observed and two systems explain it equally well (see the module above).

use std::sync::Arc;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use super::*;

/// One ambiguous scenario: the truth and a decoy system with the same prey counts.
struct Scenario {
    /// Parameters of the truth.
    params: LvParams,
    /// Parameters of the decoy: `b / k` instead of `b`.
    decoy_params: LvParams,
    /// Ratio `k` of the decoy's predator count to the truth's.
    ratio: f64,
    /// The truth's history window and future (stochastic).
    truth_history: Vec<[f64; 2]>,
    truth: Vec<[f64; 2]>,
}

impl Scenario {
    /// The decoy's state at a truth state: the same prey, `k` times the predators.
    fn decoy(&self, s: [f64; 2]) -> [f64; 2] {
        [s[0], self.ratio * s[1]]
    }
}

/// Draws the decoy's predation rate `b'` in the parameter range with `b / b'` at least
/// `min_ratio` away from 1 (either side; the farther end of the range if neither side can).
fn decoy_predation(b: f64, settings: &LvSettings, min_ratio: f64, rng: &mut StdRng) -> f64 {
    let (lo, hi) = (settings.param_low, settings.param_high);
    let below = (lo, (b / min_ratio).min(hi));
    let above = ((b * min_ratio).max(lo), hi);
    let len = |r: (f64, f64)| (r.1 - r.0).max(0.0);
    let total = len(below) + len(above);
    if total <= 0.0 {
        return if b - lo > hi - b { lo } else { hi };
    }
    let u = rng.random::<f64>() * total;
    if u < len(below) { below.0 + u } else { above.0 + (u - len(below)) }
}

/// `x' = x (a - b y)` and `y' = y (c x - d)`: with only `x` observed, the system
/// `(a, b / k, c, d)` from `(x, k y)` produces exactly the same prey path as `(a, b, c, d)` from
/// `(x, y)` for any `k`, also with the multiplicative process noise (scaling `y` commutes with
/// it). So the decoy is a second, equally valid explanation of every prey measurement.
fn scenario(options: &TrackingStudyOptions, settings: &LvSettings, rng: &mut StdRng) -> Scenario {
    let traj = LvTrajectory::sample(settings, options.horizon, rng);
    let b_decoy = decoy_predation(traj.params.b, settings, options.decoy_min_ratio, rng);
    let ratio = traj.params.b / b_decoy;
    Scenario {
        params: traj.params,
        decoy_params: LvParams { b: b_decoy, ..traj.params },
        ratio,
        truth_history: traj.history,
        truth: traj.future,
    }
}

/// The exact model of the ambiguous scenario: it knows the candidate systems but not which
/// one is true. Each particle moves by the true dynamics (with the truth's process noise) of
/// the candidate that best explains its own last transition, so the particles of each
/// hypothesis keep their system, as the generator's particles do through their histories.
struct CandidateOracle {
    candidates: [LvParams; 2],
    settings: LvSettings,
}

impl Proposal for CandidateOracle {
    fn name(&self) -> &str {
        "two-system oracle"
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
        _exterior: Option<&gantrack_infer::tracking::Exterior>,
        rng: &mut StdRng,
        next: &mut [f32],
    ) -> Result<(), TrackingError> {
        let h = self.settings.history_len;
        if h < 2 || windows.len() != rows * h * 2 || next.len() != rows * 2 {
            return Err(TrackingError::InvalidConfig("two-system oracle: bad buffers or a one-state history".into()));
        }
        let deterministic = LvSettings { process_noise: 0.0, ..self.settings.clone() };
        for r in 0..rows {
            let w = &windows[r * h * 2..(r + 1) * h * 2];
            let state = |t: usize| [w[t * 2] as f64, w[t * 2 + 1] as f64];
            let (previous, newest) = (state(h - 2), state(h - 1));
            let miss = |p: &LvParams| {
                let predicted = p.advance(&deterministic, previous, false);
                (predicted[0] - newest[0]).powi(2) + (predicted[1] - newest[1]).powi(2)
            };
            let params = if miss(&self.candidates[0]) <= miss(&self.candidates[1]) {
                &self.candidates[0]
            } else {
                &self.candidates[1]
            };
            let n = params.advance_noisy(&self.settings, newest, rng);
            next[r * 2] = n[0] as f32;
            next[r * 2 + 1] = n[1] as f32;
        }
        Ok(())
    }
}

fn relative_spread(states: &[[f64; 2]], fraction: f64) -> Vec<f32> {
    let last = states.last().copied().unwrap_or([1.0, 1.0]);
    vec![(fraction * last[0].abs()) as f32, (fraction * last[1].abs()) as f32]
}

/// Posterior mass and number of the particles closer to the true predator count than to the
/// decoy's.
fn true_mode(filter: &MixtureFilter, truth_y: f64, decoy_y: f64) -> (f64, usize) {
    let p = filter.particles();
    p.states
        .chunks_exact(2)
        .zip(&p.log_weights)
        .filter(|(x, _)| (x[1] as f64 - truth_y).abs() < (x[1] as f64 - decoy_y).abs())
        .fold((0.0, 0), |(m, n), (_, l)| (m + l.exp(), n + 1))
}

/// Per step of one ambiguous run.
struct AmbiguousTrack {
    /// Mass on the true mode.
    masses: Vec<f64>,
    /// Particles on the true mode.
    particles: Vec<usize>,
    /// Squared error of the posterior mean, summed over both components.
    squared_errors: Vec<f64>,
    /// Posterior draws `(time, y)`.
    draws: Vec<(f64, f64)>,
}

fn ambiguous_track(
    mut filter: MixtureFilter,
    sc: &Scenario,
    zs: &[Measurement],
    time: &[f64],
    draw_seed: u64,
) -> Result<AmbiguousTrack, TrackingError> {
    let mut draw_rng = StdRng::seed_from_u64(draw_seed);
    let mut track =
        AmbiguousTrack { masses: Vec::new(), particles: Vec::new(), squared_errors: Vec::new(), draws: Vec::new() };
    for (t, z) in zs.iter().enumerate() {
        let report = filter.step(Some(z), None)?;
        let (mass, particles) = true_mode(&filter, sc.truth[t][1], sc.decoy(sc.truth[t])[1]);
        track.masses.push(mass);
        track.particles.push(particles);
        let m = &report.estimate.mean;
        track.squared_errors.push((m[0] - sc.truth[t][0]).powi(2) + (m[1] - sc.truth[t][1]).powi(2));
        for y in filter.sample_states(DRAWS_PER_STEP, &mut draw_rng)?.chunks_exact(2) {
            track.draws.push((time[t], y[1] as f64));
        }
    }
    Ok(track)
}

type AmbiguousOutput = (Vec<AmbiguousMetrics>, Vec<AmbiguousExample>, usize);

/// How the filters of the ambiguous experiment are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// One component: a plain particle filter.
    Single,
    /// The default mixture (re-clustering every 5 steps, merge, split, cap 4).
    Mixture,
    /// A mixture whose components stay the initial hypotheses (no re-clustering).
    FixedMixture,
}

impl Layout {
    fn label(self) -> &'static str {
        match self {
            Layout::Single => "single PF",
            Layout::Mixture => "mixture",
            Layout::FixedMixture => "mixture, no re-clustering",
        }
    }

    fn options(self, particles: usize, seed: u64) -> FilterOptions {
        match self {
            Layout::Single => FilterOptions::single(particles, seed),
            Layout::Mixture => FilterOptions::new(particles, seed),
            Layout::FixedMixture => {
                let mut o = FilterOptions::new(particles, seed);
                o.clustering.every = 0;
                o
            }
        }
    }
}

/// Posterior draws of y per step in the ambiguous figures.
pub(super) const DRAWS_PER_STEP: usize = 25;

/// True-mode mass below which a filter has lost the true mode (one particle of 100).
pub(super) const LOST_MASS: f64 = 0.01;

pub(super) fn run_ambiguous(
    model: &TrackedModel,
    options: &TrackingStudyOptions,
    truth_settings: &LvSettings,
    generator_noise: [f64; 2],
    progress: &mut dyn FnMut(&str),
) -> Result<AmbiguousOutput, TrackingStudyError> {
    if options.ambiguous_runs == 0 {
        return Ok((Vec::new(), Vec::new(), 0));
    }
    // The exact model of the scenario, and the generator (with its noise if it has one).
    let generator = if generator_noise.iter().any(|q| *q > 0.0) { Kind::GeneratorWithNoise } else { Kind::Generator };
    let filters: Vec<(Kind, Layout)> = [Kind::Oracle, generator]
        .into_iter()
        .flat_map(|k| [Layout::Single, Layout::Mixture, Layout::FixedMixture].map(|l| (k, l)))
        .collect();
    let name = |(kind, layout): (Kind, Layout)| {
        let proposal = match kind {
            Kind::Oracle => "two-system oracle",
            Kind::GeneratorWithNoise => "generator + rel. noise",
            _ => "generator",
        };
        format!("{}, {proposal}", layout.label())
    };
    let measurement_model: Arc<dyn MeasurementModel> =
        Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], options.ambiguous_measurement_std)?);
    let horizon = options.horizon;
    let decision = options.ambiguous_steps.min(horizon);
    let mut metrics: Vec<AmbiguousMetrics> = filters
        .iter()
        .map(|&f| AmbiguousMetrics {
            filter: name(f),
            runs: 0,
            failures: 0,
            kept_until_decision: 0,
            mean_true_particles_at_decision: 0.0,
            represented_at_decision: 0,
            mean_imbalance_at_decision: 0.0,
            decided_at_once: 0,
            rmse_after_decision: 0.0,
            ended_on_truth: 0,
            mean_true_mass_by_step: vec![0.0; horizon],
        })
        .collect();
    let mut after_sq = vec![(0.0f64, 0usize); filters.len()];
    let mut example: Option<(usize, Vec<AmbiguousExample>)> = None;
    let mut first_examples: Option<Vec<AmbiguousExample>> = None;
    let sample_period = truth_settings.sample_period();
    let time: Vec<f64> = (1..=horizon).map(|t| t as f64 * sample_period).collect();
    for run in 0..options.ambiguous_runs {
        let mut rng = StdRng::seed_from_u64(sub_seed(options.seed, 4, run as u64));
        let sc = scenario(options, truth_settings, &mut rng);
        let noise = options.ambiguous_measurement_std;
        let zs: Vec<Measurement> = sc
            .truth
            .iter()
            .enumerate()
            .map(|(t, x)| {
                let zx = x[0] + noise * rng.sample::<f64, _>(StandardNormal);
                let zy = x[1] + noise * rng.sample::<f64, _>(StandardNormal);
                // Prey only while ambiguous; from the decision step on, the predators too.
                if t < decision { Measurement::new(vec![0], vec![zx]) } else { Measurement::full(vec![zx, zy]) }
            })
            .collect();
        let decoy_history: Vec<[f64; 2]> = sc.truth_history.iter().map(|s| sc.decoy(*s)).collect();
        let mut hyps = vec![
            Hypothesis {
                window: window_f32(&sc.truth_history),
                spread: relative_spread(&sc.truth_history, options.ambiguous_spread),
                weight: 1.0,
            },
            Hypothesis {
                window: window_f32(&decoy_history),
                spread: relative_spread(&decoy_history, options.ambiguous_spread),
                weight: 1.0,
            },
        ];
        if rng.random::<bool>() {
            hyps.swap(0, 1);
        }
        let belief = InitialBelief::Hypotheses(hyps);
        let mut run_examples = Vec::new();
        let (mut single_lost, mut mixture_kept) = (false, false);
        for (f, &(kind, layout)) in filters.iter().enumerate() {
            let seed = sub_seed(options.seed, 5, run as u64);
            let filter_options = layout.options(options.particles, seed);
            let proposal: Arc<dyn Proposal> = if kind == Kind::Oracle {
                Arc::new(CandidateOracle { candidates: [sc.params, sc.decoy_params], settings: truth_settings.clone() })
            } else {
                build_proposal(kind, model, sc.params, truth_settings, 0.0, generator_noise)?
            };
            let filter = MixtureFilter::new(proposal, measurement_model.clone(), &belief, filter_options);
            match filter.and_then(|f| ambiguous_track(f, &sc, &zs, &time, seed ^ 0xA5A5)) {
                Ok(track) => {
                    let m = &mut metrics[f];
                    m.runs += 1;
                    let last_ambiguous = decision.max(1) - 1;
                    let kept = track.masses[..=last_ambiguous].iter().all(|&x| x >= LOST_MASS);
                    m.kept_until_decision += usize::from(kept);
                    m.mean_true_particles_at_decision += track.particles[last_ambiguous] as f64;
                    let represented = 20 * track.particles[last_ambiguous] >= options.particles;
                    m.represented_at_decision += usize::from(represented);
                    m.mean_imbalance_at_decision += (track.masses[last_ambiguous] - 0.5).abs();
                    m.decided_at_once += usize::from(track.masses.get(decision).is_some_and(|&x| x > 0.5));
                    for e in track.squared_errors.iter().skip(decision).take(5) {
                        after_sq[f].0 += e;
                        after_sq[f].1 += 2;
                    }
                    m.ended_on_truth += usize::from(track.masses.last().is_some_and(|&x| x > 0.5));
                    m.mean_true_mass_by_step.iter_mut().zip(&track.masses).for_each(|(a, b)| *a += b);
                    // The figures show the generator's single filter and mixture.
                    if kind != Kind::Oracle && layout != Layout::FixedMixture {
                        match layout {
                            Layout::Single => single_lost = !represented,
                            Layout::Mixture => mixture_kept = represented,
                            Layout::FixedMixture => {}
                        }
                        run_examples.push(AmbiguousExample {
                            filter: name((kind, layout)),
                            time: time.clone(),
                            truth_y: sc.truth.iter().map(|s| s[1]).collect(),
                            decoy_y: sc.truth.iter().map(|s| sc.decoy(*s)[1]).collect(),
                            draws: track.draws,
                        });
                    }
                }
                Err(e) => {
                    metrics[f].failures += 1;
                    tracing::warn!(run, filter = %name((kind, layout)), error = %e, "ambiguous run failed");
                }
            }
        }
        let complete = run_examples.len() == 2;
        if first_examples.is_none() && complete {
            first_examples = Some(run_examples.clone());
        }
        // Show the first run where the single filter loses the true mode and the mixture keeps it.
        if example.is_none() && single_lost && mixture_kept && complete {
            example = Some((run, run_examples));
        }
        if (run + 1) % 20 == 0 || run + 1 == options.ambiguous_runs {
            progress(&format!("ambiguous start: {}/{} runs", run + 1, options.ambiguous_runs));
        }
    }
    for (m, (sq, n)) in metrics.iter_mut().zip(after_sq) {
        let runs = m.runs.max(1) as f64;
        m.mean_true_mass_by_step.iter_mut().for_each(|v| *v /= runs);
        m.mean_true_particles_at_decision /= runs;
        m.mean_imbalance_at_decision /= runs;
        m.rmse_after_decision = (sq / n.max(1) as f64).sqrt();
    }
    let (run, examples) = match (example, first_examples) {
        (Some((run, ex)), _) => (run, ex),
        (None, Some(ex)) => (0, ex),
        (None, None) => (0, Vec::new()),
    };
    Ok((metrics, examples, run))
}
