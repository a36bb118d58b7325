//! The paper's Lotka-Volterra evaluation (Section IV): Algorithm 1 (predicted
//! against ground-truth distributions of x and y over a rollout), the gamma
//! study of Fig. 2c, and the report `docs/results/lotka-volterra.md`.
//!
//! Algorithm 1 as implemented: for each of `m` drawn systems (parameters and
//! state), the history window comes from backward integration and the ground
//! truth from forward integration; the model rolls `n` samples forward from the
//! same history. At each step the predicted marginal of x (and of y) over all
//! systems and samples is compared with the true marginal over all systems (for
//! the stochastic variant, over `n` true noisy continuations per system): the
//! 1-Wasserstein distance, the Kolmogorov-Smirnov statistic, means and spreads.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use crate::plot::{self, Figure, LinePlotOptions, PlotError, Series, ViolinOptions, ViolinStep};
use gantrack_core::stats::{StatsError, ks_statistic, summarize, wasserstein1};
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::lotka_volterra::{self, LvSettings, LvTrajectory};
use gantrack_infer::model::LoadedModel;
use gantrack_infer::rollout::{Predictor, RolloutError, RolloutMode};
use gantrack_learn::train::trainer::{EvalRecord, mix_seed};

/// Errors of the study.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    /// The model is not a Lotka-Volterra model, or settings are unusable.
    #[error("{0}")]
    Invalid(String),
    /// Rolling out failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// A statistic failed (e.g. a diverged rollout produced non-finite values).
    #[error(transparent)]
    Stats(#[from] StatsError),
    /// A figure failed.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// Reading or writing files.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StudyError + '_ {
    move |source| StudyError::Io { path: path.display().to_string(), source }
}

/// Settings of Algorithm 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DistributionEvalSettings {
    /// Number of drawn systems `m`.
    pub systems: usize,
    /// Model rollouts per system `n` (and true continuations for the stochastic variant).
    pub rollouts: usize,
    /// Steps predicted `T`.
    pub horizon: usize,
    /// Seed of the systems and the noise.
    pub seed: u64,
    /// Rollout mode.
    pub mode: RolloutMode,
}

impl Default for DistributionEvalSettings {
    fn default() -> Self {
        Self { systems: 200, rollouts: 50, horizon: 50, seed: 7, mode: RolloutMode::SlidingWindow }
    }
}

/// Statistics of one predicted step for one state component.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ComponentStats {
    /// 1-Wasserstein distance between predicted and true marginals.
    pub w1: f64,
    /// W1 divided by the true marginal's standard deviation.
    pub w1_relative: f64,
    /// Two-sample Kolmogorov-Smirnov statistic.
    pub ks: f64,
    /// Mean of the predicted marginal.
    pub predicted_mean: f64,
    /// Standard deviation of the predicted marginal.
    pub predicted_std: f64,
    /// Mean of the true marginal.
    pub true_mean: f64,
    /// Standard deviation of the true marginal.
    pub true_std: f64,
}

/// Algorithm 1's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DistributionEval {
    /// The settings used.
    pub settings: DistributionEvalSettings,
    /// Per step (1..=horizon): statistics of x and of y.
    pub steps: Vec<[ComponentStats; 2]>,
    /// Mean absolute error of the per-system mean prediction against the truth,
    /// averaged over systems and components, per step (deterministic system only).
    pub mean_abs_error: Vec<f64>,
    /// Raw samples for plotting: per step, per component, the predicted values.
    #[serde(skip)]
    pub predicted: Vec<[Vec<f64>; 2]>,
    /// Per step, per component, the true values.
    #[serde(skip)]
    pub truth: Vec<[Vec<f64>; 2]>,
}

impl DistributionEval {
    /// Largest `W1 / true std` over steps and components.
    pub fn worst_relative_w1(&self) -> f64 {
        self.steps.iter().flat_map(|s| s.iter().map(|c| c.w1_relative)).fold(0.0, f64::max)
    }
}

/// Runs Algorithm 1 for a Lotka-Volterra predictor.
pub fn distribution_eval(
    predictor: &Predictor,
    system: &dyn DynamicSystem,
    lv: &LvSettings,
    settings: &DistributionEvalSettings,
) -> Result<DistributionEval, StudyError> {
    let (m, n, horizon) = (settings.systems, settings.rollouts, settings.horizon);
    if m == 0 || n == 0 || horizon == 0 {
        return Err(StudyError::Invalid("systems, rollouts and horizon must be positive".into()));
    }
    if predictor.config().history_len != lv.history_len || predictor.config().state_dim != 2 {
        return Err(StudyError::Invalid("the model does not fit the Lotka-Volterra settings".into()));
    }
    let stochastic = lv.process_noise > 0.0;
    let mut rng = StdRng::seed_from_u64(mix_seed(settings.seed, 1));
    let mut histories = Vec::with_capacity(m * n * lv.history_len * 2);
    let mut truth: Vec<[Vec<f64>; 2]> = vec![[Vec::new(), Vec::new()]; horizon];
    let mut true_paths = Vec::with_capacity(m);
    for _ in 0..m {
        let traj = LvTrajectory::sample(lv, horizon, &mut rng);
        let window = traj.history_f32();
        for _ in 0..n {
            histories.extend_from_slice(&window);
        }
        let continuations: Vec<Vec<[f64; 2]>> = if stochastic {
            let last = *traj.history.last().unwrap_or(&[1.0, 1.0]);
            (0..n).map(|_| LvTrajectory::continue_from(lv, &traj.params, last, horizon, &mut rng)).collect()
        } else {
            vec![traj.future.clone()]
        };
        for path in &continuations {
            for (t, s) in path.iter().enumerate() {
                truth[t][0].push(s[0]);
                truth[t][1].push(s[1]);
            }
        }
        true_paths.push(traj.future);
    }
    let mut roll_rng = StdRng::seed_from_u64(mix_seed(settings.seed, 2));
    let out = predictor.rollout_with_mode(system, &histories, m * n, horizon, settings.mode, &mut roll_rng)?;
    let mut predicted: Vec<[Vec<f64>; 2]> = vec![[Vec::with_capacity(m * n), Vec::with_capacity(m * n)]; horizon];
    let mut mean_abs_error = vec![0.0; horizon];
    for (i, true_path) in true_paths.iter().enumerate() {
        for t in 0..horizon {
            let mut mean = [0.0f64; 2];
            for j in 0..n {
                let at = ((i * n + j) * horizon + t) * 2;
                for k in 0..2 {
                    let v = out[at + k] as f64;
                    predicted[t][k].push(v);
                    mean[k] += v / n as f64;
                }
            }
            for k in 0..2 {
                mean_abs_error[t] += (mean[k] - true_path[t][k]).abs() / (2 * m) as f64;
            }
        }
    }
    let mut steps = Vec::with_capacity(horizon);
    for t in 0..horizon {
        let mut comp = [ComponentStats {
            w1: 0.0,
            w1_relative: 0.0,
            ks: 0.0,
            predicted_mean: 0.0,
            predicted_std: 0.0,
            true_mean: 0.0,
            true_std: 0.0,
        }; 2];
        for k in 0..2 {
            let (p, q) = (&predicted[t][k], &truth[t][k]);
            let w1 = wasserstein1(p, q)?;
            let (sp, sq) = (summarize(p)?, summarize(q)?);
            comp[k] = ComponentStats {
                w1,
                w1_relative: w1 / sq.std.max(1e-12),
                ks: ks_statistic(p, q)?,
                predicted_mean: sp.mean,
                predicted_std: sp.std,
                true_mean: sq.mean,
                true_std: sq.std,
            };
        }
        steps.push(comp);
    }
    Ok(DistributionEval { settings: *settings, steps, mean_abs_error, predicted, truth })
}

/// Name of [`RolloutSelection`] in `TrainSettings::select_by`.
pub const ROLLOUT_SELECTION: &str = "lotka-volterra-rollout-w1";

/// Seed of the validation systems [`RolloutSelection`] draws; the report uses
/// `DistributionEvalSettings::default().seed`, so the two never share systems.
pub const SELECTION_SEED: u64 = 1001;

/// Model selection by Algorithm 1 on validation systems: the largest
/// `W1 / true std` over 50 steps and both components, the distribution
/// target, on 100 systems x 20 rollouts (about 0.5 s per evaluation).
pub struct RolloutSelection {
    system: gantrack_core::systems::lotka_volterra::LotkaVolterra,
    settings: DistributionEvalSettings,
}

impl RolloutSelection {
    /// The score for models of the Lotka-Volterra system with these constants.
    pub fn new(lv: LvSettings) -> Self {
        Self {
            system: gantrack_core::systems::lotka_volterra::LotkaVolterra { settings: lv },
            settings: DistributionEvalSettings {
                systems: 100,
                rollouts: 20,
                seed: SELECTION_SEED,
                ..Default::default()
            },
        }
    }
}

impl gantrack_learn::train::trainer::SelectionScore for RolloutSelection {
    fn name(&self) -> &str {
        ROLLOUT_SELECTION
    }

    fn score(&self, predictor: &Predictor) -> Result<f64, String> {
        let eval = distribution_eval(predictor, &self.system, &self.system.settings, &self.settings)
            .map_err(|e| e.to_string())?;
        Ok(eval.worst_relative_w1())
    }
}

/// One run of the gamma study: its label and evaluation log.
#[derive(Debug, Clone)]
pub struct GammaRun {
    /// Legend label, e.g. `γ = 0.33`.
    pub label: String,
    /// Consensus coefficient.
    pub gamma: f64,
    /// The run's evaluation history (eval.jsonl).
    pub history: Vec<EvalRecord>,
}

/// Reads a run directory's evaluation log.
pub fn read_eval_log(run_dir: &Path) -> Result<Vec<EvalRecord>, StudyError> {
    let path = run_dir.join(gantrack_learn::train::trainer::EVAL_LOG_FILE);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| StudyError::Invalid(format!("{}:{}: {e}", path.display(), i + 1)))
        })
        .collect()
}

/// Summary numbers of one gamma-study run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GammaSummary {
    /// Iterations logged.
    pub iterations: u64,
    /// Lowest validation MAE.
    pub best: f64,
    /// Iteration of the lowest MAE.
    pub best_iteration: u64,
    /// Median validation MAE over the last fifth of the run.
    pub median_last_fifth: f64,
    /// Final validation MAE.
    pub last: f64,
    /// Wall-clock milliseconds per iteration.
    pub ms_per_iteration: f64,
}

/// Summarises a run's history.
pub fn summarize_run(history: &[EvalRecord]) -> Option<GammaSummary> {
    let last = history.last()?;
    let best = history.iter().min_by(|a, b| a.heldout_mae.total_cmp(&b.heldout_mae))?;
    let cut = last.iteration - last.iteration / 5;
    let mut tail: Vec<f64> = history.iter().filter(|r| r.iteration >= cut).map(|r| r.heldout_mae).collect();
    tail.sort_by(f64::total_cmp);
    let median = tail.get(tail.len() / 2).copied().unwrap_or(last.heldout_mae);
    Some(GammaSummary {
        iterations: last.iteration,
        best: best.heldout_mae,
        best_iteration: best.iteration,
        median_last_fifth: median,
        last: last.heldout_mae,
        ms_per_iteration: if last.iteration > 0 { 1e3 * last.elapsed_s / last.iteration as f64 } else { f64::NAN },
    })
}

/// Inputs of the report.
#[derive(Debug, Clone)]
pub struct ReportInputs {
    /// The shipped deterministic model.
    pub model_dir: PathBuf,
    /// Optionally a model trained with the paper's settings only (no encoding,
    /// schedule or selection beyond the paper), reported beside the shipped one.
    pub paper_model_dir: Option<PathBuf>,
    /// Optionally a model trained on the stochastic variant.
    pub stochastic_model_dir: Option<PathBuf>,
    /// The gamma-study runs (label, gamma, run directory).
    pub gamma_runs: Vec<(String, f64, PathBuf)>,
    /// Algorithm 1 settings.
    pub eval: DistributionEvalSettings,
    /// Further draws of systems Algorithm 1 also runs on for the deterministic
    /// models: one draw of 200 systems moves the largest W1 / std a lot, so the
    /// report shows how much.
    pub other_draws: Vec<DistributionEvalSettings>,
    /// Where the markdown goes; figures go to a sibling directory `lotka-volterra/`.
    pub out: PathBuf,
}

fn violin_figures(eval: &DistributionEval, dir: &Path, prefix: &str, title: &str) -> Result<Vec<String>, StudyError> {
    let every = (eval.steps.len() / 10).max(1);
    let mut files = Vec::new();
    for (k, name) in ["x (prey)", "y (predator)"].iter().enumerate() {
        let steps: Vec<ViolinStep> = (0..eval.steps.len())
            .filter(|t| (t + 1) % every == 0)
            .map(|t| ViolinStep {
                label: format!("{}", t + 1),
                left: eval.predicted[t][k].clone(),
                right: eval.truth[t][k].clone(),
            })
            .collect();
        let file = format!("{prefix}-{}.svg", if k == 0 { "x" } else { "y" });
        let fig =
            Figure::new(format!("{title}: distribution of {name}"), "prediction step", *name).with_size(1000, 480);
        plot::violin_plot(dir.join(&file), &fig, &steps, &ViolinOptions::default())?;
        files.push(file);
    }
    Ok(files)
}

fn step_table(eval: &DistributionEval, out: &mut String) {
    let _ = writeln!(
        out,
        "| step | W1 x | W1 x / std | KS x | mean x pred / true | std x pred / true | W1 y | W1 y / std | KS y | mean y pred / true | std y pred / true |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|---|");
    for (t, s) in eval.steps.iter().enumerate() {
        if t == 0 || (t + 1) % 5 == 0 {
            let cell = |c: &ComponentStats| {
                format!(
                    "{:.4} | {:.3} | {:.3} | {:.3} / {:.3} | {:.3} / {:.3}",
                    c.w1, c.w1_relative, c.ks, c.predicted_mean, c.true_mean, c.predicted_std, c.true_std
                )
            };
            let _ = writeln!(out, "| {} | {} | {} |", t + 1, cell(&s[0]), cell(&s[1]));
        }
    }
}

/// Regenerates the Lotka-Volterra report with its figures; returns the markdown.
pub fn write_report(inputs: &ReportInputs) -> Result<String, StudyError> {
    let out_dir = inputs.out.parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
    let fig_dir = out_dir.join("lotka-volterra");
    std::fs::create_dir_all(&fig_dir).map_err(io(&fig_dir))?;
    let mut md = String::new();
    let _ = writeln!(md, "# Lotka-Volterra study (paper Section IV, Fig. 2a-c)\n");
    let _ = writeln!(
        md,
        "Regenerate with `cargo run --release --bin gantrack-train -- lv-report` (see README). All numbers below were computed by that command from the files named here.\n"
    );

    // Shipped model.
    let model = gantrack_infer::model::load_model(&inputs.model_dir, Some(lotka_volterra::KIND))
        .map_err(|e| StudyError::Invalid(e.to_string()))?;
    model_section(&model, inputs, &fig_dir, &mut md, "Shipped model", "shipped")?;
    if let Some(dir) = &inputs.paper_model_dir {
        let model = gantrack_infer::model::load_model(dir, Some(lotka_volterra::KIND))
            .map_err(|e| StudyError::Invalid(e.to_string()))?;
        let title = "Shipped model with the paper's settings only";
        model_section(&model, inputs, &fig_dir, &mut md, title, "paper-settings")?;
    }

    // Gamma study.
    let _ = writeln!(md, "## Gamma study (Fig. 2c)\n");
    let mut series = Vec::new();
    let histories = inputs.gamma_runs.iter().map(|(_, _, dir)| read_eval_log(dir)).collect::<Result<Vec<_>, _>>()?;
    // Runs of different lengths are compared over the iterations all of them reached.
    let common = histories.iter().filter_map(|h| h.last().map(|r| r.iteration)).min().unwrap_or(0);
    let _ = writeln!(
        md,
        "| run | iterations | best validation MAE (iteration) | best MAE up to iteration {common} (all runs) | median MAE, last fifth | final MAE | ms / iteration |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|");
    for ((label, gamma, _), history) in inputs.gamma_runs.iter().zip(histories) {
        let capped: Vec<EvalRecord> = history.iter().filter(|r| r.iteration <= common).cloned().collect();
        if let (Some(s), Some(c)) = (summarize_run(&history), summarize_run(&capped)) {
            let _ = writeln!(
                md,
                "| {label} (γ = {gamma}) | {} | {:.4} ({}) | {:.4} ({}) | {:.4} | {:.4} | {:.0} |",
                s.iterations,
                s.best,
                s.best_iteration,
                c.best,
                c.best_iteration,
                s.median_last_fifth,
                s.last,
                s.ms_per_iteration
            );
        }
        series.push(Series {
            name: format!("γ = {gamma}"),
            points: history.iter().map(|r| (r.iteration as f64, r.heldout_mae)).collect(),
            color: None,
        });
    }
    let gamma_fig = "gamma-study.svg";
    if !series.is_empty() {
        let fig = Figure::new("Validation MAE during training (Fig. 2c)", "iteration", "MAE of one generated action")
            .with_size(1000, 500);
        plot::line_plot(
            fig_dir.join(gamma_fig),
            &fig,
            &series,
            &LinePlotOptions { log_y: true, ..Default::default() },
        )?;
        let _ = writeln!(md, "\n![gamma study](lotka-volterra/{gamma_fig})\n");
    }

    if let Some(dir) = &inputs.stochastic_model_dir {
        let model = gantrack_infer::model::load_model(dir, Some(lotka_volterra::KIND))
            .map_err(|e| StudyError::Invalid(e.to_string()))?;
        model_section(&model, inputs, &fig_dir, &mut md, "Stochastic variant", "stochastic")?;
    }
    std::fs::write(&inputs.out, &md).map_err(io(&inputs.out))?;
    Ok(md)
}

fn model_section(
    model: &LoadedModel,
    inputs: &ReportInputs,
    fig_dir: &Path,
    md: &mut String,
    title: &str,
    prefix: &str,
) -> Result<(), StudyError> {
    let lv: LvSettings = serde_json::from_value(model.card.system.settings.clone())
        .map_err(|e| StudyError::Invalid(format!("model card system settings: {e}")))?;
    let _ = writeln!(md, "## {title}: `{}`\n", model.dir.display());
    let _ = writeln!(md, "Card metrics:\n");
    for (k, v) in &model.card.metrics {
        let _ = writeln!(md, "- {k}: {v:.4}");
    }
    let _ = writeln!(md, "\nTraining: `{}`\n", model.card.training);
    if !model.card.notes.is_empty() {
        let _ = writeln!(md, "Notes of the card:\n");
        for note in &model.card.notes {
            let _ = writeln!(md, "- {note}");
        }
        let _ = writeln!(md);
    }
    let sliding = distribution_eval(&model.predictor, model.system.as_ref(), &lv, &inputs.eval)?;
    let carried = distribution_eval(
        &model.predictor,
        model.system.as_ref(),
        &lv,
        &DistributionEvalSettings { mode: RolloutMode::Carried, ..inputs.eval },
    )?;
    let e = &inputs.eval;
    let _ = writeln!(
        md,
        "### Algorithm 1: {} systems x {} rollouts, {} steps, sliding window, σ = {}\n",
        e.systems, e.rollouts, e.horizon, lv.process_noise
    );
    let worst = sliding.worst_relative_w1();
    let _ = writeln!(
        md,
        "Largest W1 / true std over all {} steps and both components: **{worst:.3}** (target at most 0.10: {}).\n",
        e.horizon,
        if worst <= 0.10 { "met" } else { "NOT met" }
    );
    step_table(&sliding, md);
    let files = violin_figures(&sliding, fig_dir, prefix, title)?;
    for f in files {
        let _ = writeln!(md, "\n![violins](lotka-volterra/{f})");
    }
    let _ = writeln!(md, "\n### Carried LSTM state versus sliding window\n");
    let _ = writeln!(
        md,
        "| step | W1 x sliding / carried | W1 y sliding / carried | mean-prediction MAE sliding / carried |"
    );
    let _ = writeln!(md, "|---|---|---|---|");
    for t in (0..e.horizon).filter(|t| *t == 0 || (t + 1) % 10 == 0) {
        let _ = writeln!(
            md,
            "| {} | {:.4} / {:.4} | {:.4} / {:.4} | {:.4} / {:.4} |",
            t + 1,
            sliding.steps[t][0].w1,
            carried.steps[t][0].w1,
            sliding.steps[t][1].w1,
            carried.steps[t][1].w1,
            sliding.mean_abs_error[t],
            carried.mean_abs_error[t]
        );
    }
    let _ = writeln!(
        md,
        "\nLargest W1 / std: sliding {:.3}, carried {:.3}.\n",
        sliding.worst_relative_w1(),
        carried.worst_relative_w1()
    );
    if lv.process_noise == 0.0 && !inputs.other_draws.is_empty() {
        other_draws_table(model, &lv, &inputs.other_draws, worst, e, md)?;
    }
    let json = serde_json::to_string_pretty(&(&sliding, &carried)).unwrap_or_default();
    let path = fig_dir.join(format!("{prefix}-algorithm1.json"));
    std::fs::write(&path, json).map_err(io(&path))?;
    Ok(())
}

/// The largest W1 / std of Algorithm 1 on each further draw of systems, beside the main one.
fn other_draws_table(
    model: &LoadedModel,
    lv: &LvSettings,
    draws: &[DistributionEvalSettings],
    main_worst: f64,
    main: &DistributionEvalSettings,
    md: &mut String,
) -> Result<(), StudyError> {
    let _ = writeln!(md, "### Algorithm 1 on other draws of systems (sliding window)\n");
    let _ = writeln!(
        md,
        "| systems x rollouts | seed | largest W1 / std | steps with W1 / std above 0.10 (of {}) |",
        main.horizon
    );
    let _ = writeln!(md, "|---|---|---|---|");
    let above = |eval: &DistributionEval| eval.steps.iter().filter(|s| s.iter().any(|c| c.w1_relative > 0.10)).count();
    let _ = writeln!(md, "| {} x {} (above) | {} | {main_worst:.3} | - |", main.systems, main.rollouts, main.seed);
    for draw in draws {
        let eval = distribution_eval(&model.predictor, model.system.as_ref(), lv, draw)?;
        let _ = writeln!(
            md,
            "| {} x {} | {} | {:.3} | {} |",
            draw.systems,
            draw.rollouts,
            draw.seed,
            eval.worst_relative_w1(),
            above(&eval)
        );
    }
    let _ = writeln!(md);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::config::ModelConfig;
    use gantrack_core::model::normaliser::Normaliser;
    use gantrack_core::systems::lotka_volterra::LotkaVolterra;
    use gantrack_infer::inference::GeneratorWeights;

    fn untrained_predictor() -> Predictor {
        let config = ModelConfig { noise_dim: 4, lstm_hidden: 8, fc_width: 8, ..ModelConfig::toy() };
        let weights = GeneratorWeights::init(&config, &mut StdRng::seed_from_u64(0)).unwrap();
        // Tiny action scale: the untrained model stays near the current state.
        let mut n = Normaliser::identity(2, 2);
        n.action_std = vec![1e-3, 1e-3];
        Predictor::new(config, weights, n).unwrap()
    }

    /// The selection score is Algorithm 1's worst W1/std on its own systems:
    /// repeatable, and not the report's systems.
    #[test]
    fn rollout_selection_scores_on_its_own_systems_repeatably() {
        use gantrack_learn::train::trainer::SelectionScore;
        let lv = LvSettings::default();
        let selection = RolloutSelection::new(lv.clone());
        let predictor = untrained_predictor();
        let score = selection.score(&predictor).unwrap();
        assert!(score.is_finite() && score > 0.0, "{score}");
        assert_eq!(selection.score(&predictor).unwrap(), score);
        let sys = LotkaVolterra { settings: lv.clone() };
        let own = DistributionEvalSettings { systems: 100, rollouts: 20, seed: SELECTION_SEED, ..Default::default() };
        assert_eq!(distribution_eval(&predictor, &sys, &lv, &own).unwrap().worst_relative_w1(), score);
        assert_ne!(SELECTION_SEED, DistributionEvalSettings::default().seed);
        let report_systems = DistributionEvalSettings { seed: DistributionEvalSettings::default().seed, ..own };
        assert_ne!(distribution_eval(&predictor, &sys, &lv, &report_systems).unwrap().worst_relative_w1(), score);
    }

    #[test]
    fn algorithm1_compares_distributions_and_detects_a_bad_model() {
        let lv = LvSettings::default();
        let sys = LotkaVolterra { settings: lv.clone() };
        let settings = DistributionEvalSettings { systems: 30, rollouts: 4, horizon: 20, ..Default::default() };
        let eval = distribution_eval(&untrained_predictor(), &sys, &lv, &settings).unwrap();
        assert_eq!(eval.steps.len(), 20);
        assert_eq!(eval.predicted[0][0].len(), 120);
        assert_eq!(eval.truth[0][0].len(), 30);
        // A model that holds the state still is close at step 1 and far later.
        assert!(eval.steps[0][0].w1_relative < eval.steps[19][0].w1_relative);
        assert!(eval.worst_relative_w1() > 0.1);
    }

    #[test]
    fn run_summary_reads_the_last_fifth() {
        let rec = |iteration, mae| EvalRecord {
            iteration,
            loss_d: None,
            loss_g: None,
            grad_norm_sq: None,
            heldout_mae: mae,
            heldout_mae_of_mean: mae,
            sample_std: 0.0,
            elapsed_s: iteration as f64 * 0.01,
            selection_score: None,
        };
        let h: Vec<EvalRecord> = (0..=10).map(|i| rec(i * 100, 1.0 / (i as f64 + 1.0))).collect();
        let s = summarize_run(&h).unwrap();
        assert_eq!(s.best_iteration, 1000);
        assert!((s.ms_per_iteration - 10.0).abs() < 1e-9);
        assert!(s.median_last_fifth <= 1.0 / 9.0 + 1e-12);
    }
}
