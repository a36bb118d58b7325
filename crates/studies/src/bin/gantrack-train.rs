//! `gantrack-train`: the offline trainer. Parses arguments and calls the library.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use gantrack_core::config::{ModelConfig, NoiseKind};
use gantrack_core::systems::SystemSpec;
use gantrack_core::systems::lotka_volterra::{self, LvSettings};
use gantrack_infer::model::load_model;
use gantrack_learn::train::job::{JobData, LvAugmentation, LvDataSizes, Snapshot, export, lotka_volterra_data};
use gantrack_learn::train::rmsprop::{RmsPropConfig, RmsPropKind};
use gantrack_learn::train::selftest::{self, DOUBLE_BACKPROP_FLAG};
use gantrack_learn::train::trainer::{EvalRecord, StepStats, TrainObserver, TrainSettings, Trainer};
use gantrack_studies::eval::tracking::{TrackedModel, TrackingStudyOptions, run_tracking_study, write_tracking_report};

#[path = "train_cli/eth_ucy.rs"]
mod eth_ucy;

#[derive(Parser)]
#[command(
    name = "gantrack-train",
    version,
    about = "Train gantrack's conditional GAN and reproduce the paper's studies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train (or resume) a model and optionally export it as a model directory.
    #[command(allow_negative_numbers = true)]
    Train(TrainArgs),
    /// Export a run's checkpoint as a model directory.
    Export(ExportArgs),
    /// Check that candle's second derivatives are exact in this process.
    Selftest,
    /// Train the highway vehicle model: pre-train on simulated scenes or fine-tune on the real windows.
    HighwayTrain(HighwayTrainArgs),
    /// Regenerate docs/results/lotka-volterra.md (Algorithm 1, violins, gamma study).
    #[command(allow_negative_numbers = true)]
    LvReport(LvReportArgs),
    /// Regenerate docs/results/tracking.md (Fig. 2d and the ambiguous-start experiment).
    TrackingStudy(TrackingStudyArgs),
    /// Fit a model's tracking defaults (process noise, particles, gate) on held-out data of its
    /// own system and write them into its card (weights and checksum untouched).
    TrackingDefaults(TrackingDefaultsArgs),
    /// Regenerate docs/results/tracking-defaults.md: the service's default path on long scenes.
    TrackingDefaultsStudy(TrackingDefaultsStudyArgs),
    /// Train highway baselines (CAM, GMR, P-MLP, P-LSTM): simulated pre-training, real fine-tuning, export.
    TrainBaseline(TrainBaselineArgs),
    /// Regenerate docs/results/highway.md (Table I on real and simulated test cases, Fig. 4, smoothing, calibration).
    HighwayStudy(HighwayStudyArgs),
    /// Regenerate docs/results/highway-crossval.md: the per-fold fine-tuned models
    /// (highway-train --fold K/N) against CAM, pooled over all real windows.
    HighwayCrossval(HighwayCrossvalArgs),
    /// Fit the split-conformal calibration of the predictive spread on validation
    /// data and store it in each model's card (the weights stay untouched).
    Calibrate(CalibrationArgs),
    /// Regenerate docs/results/calibration.md: band coverage before and after the
    /// cards' calibration, per step, on validation and test data.
    CalibrationReport(CalibrationReportArgs),
    /// Train a pedestrian model on one ETH/UCY split's training scenes (or on all scenes).
    EthUcyTrain(eth_ucy::EthUcyTrainArgs),
    /// Write every test prediction of a split's shipped benchmark model as JSON Lines.
    EthUcyExport(eth_ucy::EthUcyExportArgs),
    /// Regenerate docs/results/eth-ucy.md: the five scenes against the published table.
    EthUcyStudy(eth_ucy::EthUcyStudyArgs),
    /// Score models and the constant-velocity baselines on a split's validation windows.
    EthUcyValidate(eth_ucy::EthUcyValidateArgs),
}

#[derive(Args)]
struct CalibrationDataArgs {
    /// A model directory (repeat for several); its id is the directory name.
    #[arg(long = "model", required = true)]
    models: Vec<PathBuf>,
    /// Sampled futures per history (the service's default is 100).
    #[arg(long, default_value_t = 100)]
    samples: usize,
    /// Lotka-Volterra steps ahead.
    #[arg(long, default_value_t = 50)]
    lv_horizon: usize,
    /// Lotka-Volterra validation systems (seed 3001).
    #[arg(long, default_value_t = 1000)]
    lv_validation_systems: usize,
    /// Lotka-Volterra test systems (seed 3002).
    #[arg(long, default_value_t = 1000)]
    lv_test_systems: usize,
    /// Tracked predictions for a Lotka-Volterra model: ID[=STD] (measurement noise,
    /// default 0.05), repeatable. The filter is a default scene's: the card's tracking
    /// defaults, as gantrack-serve applies them.
    #[arg(long = "tracked", value_parser = parse_tracked)]
    tracked: Vec<(String, f64)>,
    /// Filter steps before a tracked prediction.
    #[arg(long, default_value_t = 50)]
    tracked_steps: usize,
    /// Tracked validation scenes (seed 3003).
    #[arg(long, default_value_t = 300)]
    tracked_validation_scenes: usize,
    /// Tracked test scenes (seed 3004).
    #[arg(long, default_value_t = 300)]
    tracked_test_scenes: usize,
    /// Highway validation data to fit on: real (the real validation windows) or simulated.
    #[arg(long, default_value = "real")]
    highway_fit: String,
    /// The real US-101 windows (CommonRoad-derived CSV).
    #[arg(long, default_value_os_t = gantrack_highway::dataset::default_real_csv())]
    csv: PathBuf,
}

#[derive(Args)]
struct CalibrationArgs {
    #[command(flatten)]
    data: CalibrationDataArgs,
    /// Central band level to calibrate.
    #[arg(long, default_value_t = 0.9)]
    level: f64,
    /// Fit and print, but leave the cards alone.
    #[arg(long)]
    dry_run: bool,
}

#[derive(Args)]
struct CalibrationReportArgs {
    #[command(flatten)]
    data: CalibrationDataArgs,
    /// Report to write (figures and results.json go to the sibling directory of its stem).
    #[arg(long, default_value = "docs/results/calibration.md")]
    out: PathBuf,
}

fn parse_tracked(s: &str) -> Result<(String, f64), String> {
    let Some((id, std)) = s.split_once('=') else {
        return Ok((s.to_string(), 0.05));
    };
    let std: f64 = std
        .trim()
        .parse()
        .map_err(|e| format!("expected ID[=STD] (the process noise comes from the model card), got '{s}': {e}"))?;
    if !(std.is_finite() && std > 0.0) {
        return Err(format!("measurement noise {std} must be positive"));
    }
    Ok((id.to_string(), std))
}

#[derive(Args)]
struct HighwayCrossvalArgs {
    /// The model fine-tuned with `highway-train --fold K/N`, once per fold in fold
    /// order (repeat N times); N is the number of folds.
    #[arg(long = "fold-model", required_unless_present = "fold_candidates", conflicts_with = "fold_candidates")]
    fold_models: Vec<PathBuf>,
    /// Instead of --fold-model: a candidate fine-tuning recipe as LABEL=DIR, each
    /// label once per fold in fold order. Each fold takes the candidate with the
    /// lowest validation selection score on its card (nested selection).
    #[arg(long = "fold-candidate", value_parser = parse_labelled_dir)]
    fold_candidates: Vec<(String, PathBuf)>,
    /// A baseline fine-tuned with `train-baseline --fold K/N`, as KIND=DIR (gmr,
    /// p-mlp, p-lstm); give each kind once per fold, in fold order.
    #[arg(long = "fold-baseline", value_parser = parse_baseline)]
    fold_baselines: Vec<(gantrack_learn::baselines::BaselineKind, PathBuf)>,
    /// The simulated-only model the folds were fine-tuned from, scored as a column.
    #[arg(long)]
    pretrained_model: Option<PathBuf>,
    /// The CAM baseline (the reference).
    #[arg(long, default_value = "models/highway/baselines/cam")]
    cam: PathBuf,
    /// The real US-101 windows (CommonRoad-derived CSV).
    #[arg(long, default_value_os_t = gantrack_highway::dataset::default_real_csv())]
    csv: PathBuf,
    #[command(flatten)]
    scoring: ScoringArgs,
    /// Bootstrap resamples of the paired differences.
    #[arg(long, default_value_t = gantrack_studies::eval::highway::DEFAULT_BOOTSTRAP_RESAMPLES as u64, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    bootstrap: u64,
    /// A line for the report's "what was run" section (repeatable).
    #[arg(long = "note")]
    notes: Vec<String>,
    /// Output markdown file (figures go to a sibling directory named after it).
    #[arg(long, default_value = "docs/results/highway-crossval.md")]
    out: PathBuf,
}

#[derive(Args)]
struct HighwayStudyArgs {
    /// The proposed model (fine-tuned on the real training windows).
    #[arg(long, default_value = "models/highway")]
    model: PathBuf,
    /// The proposed model before fine-tuning (simulated scenes only), scored as an extra column.
    #[arg(long)]
    pretrained_model: Option<PathBuf>,
    /// Another generator model scored as an extra column, as LABEL=DIR (repeatable),
    /// e.g. a variant trained with other inputs.
    #[arg(long = "extra-model", value_parser = parse_labelled_dir)]
    extra_models: Vec<(String, PathBuf)>,
    /// Another trained baseline scored as an extra column, as LABEL=DIR (repeatable),
    /// e.g. a P-LSTM trained with other inputs.
    #[arg(long = "extra-baseline", value_parser = parse_labelled_dir)]
    extra_baselines: Vec<(String, PathBuf)>,
    /// A baseline directory as KIND=DIR (cam, gmr, p-mlp, p-lstm); repeat a kind with one
    /// directory per evaluation seed to score one trained model per seed.
    #[arg(long = "baseline", value_parser = parse_baseline)]
    baselines: Vec<(gantrack_learn::baselines::BaselineKind, PathBuf)>,
    /// The real US-101 windows (CommonRoad-derived CSV).
    #[arg(long, default_value_os_t = gantrack_highway::dataset::default_real_csv())]
    csv: PathBuf,
    #[command(flatten)]
    scoring: ScoringArgs,
    /// Lane-keeping cases of the simulated test split to score (all lane changes are scored).
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    sim_test_lane_keeping: u64,
    /// Sampled trajectories per Fig. 4 panel.
    #[arg(long, default_value_t = 40, value_parser = clap::value_parser!(u64).range(1..=1000))]
    fan_samples: u64,
    /// A training run's validation curve as LABEL=RUN_DIR (repeatable).
    #[arg(long = "curve", value_parser = parse_labelled_dir)]
    curves: Vec<(String, PathBuf)>,
    /// A line for the report's "what was run" section (repeatable).
    #[arg(long = "note")]
    notes: Vec<String>,
    /// Score the validation splits instead of the test splits (for choosing settings).
    #[arg(long)]
    on_validation: bool,
    /// Output markdown file (figures go to a sibling highway/ directory).
    #[arg(long, default_value = "docs/results/highway.md")]
    out: PathBuf,
}

/// How the highway studies sample and score predictions.
#[derive(Args)]
struct ScoringArgs {
    /// Evaluation seeds (comma separated).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    /// Samples per case for the point prediction and the KDE.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    samples: u64,
    /// Samples for minADE / minFDE.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    min_k: u64,
}

impl ScoringArgs {
    fn settings(&self) -> Result<gantrack_studies::eval::highway::ScoringSettings> {
        if self.min_k > self.samples {
            bail!("--min-k ({}) must not exceed --samples ({})", self.min_k, self.samples);
        }
        Ok(gantrack_studies::eval::highway::ScoringSettings {
            samples: self.samples as usize,
            min_k: self.min_k as usize,
            ..gantrack_studies::eval::highway::ScoringSettings::default()
        })
    }
}

fn parse_baseline(s: &str) -> Result<(gantrack_learn::baselines::BaselineKind, PathBuf), String> {
    let (kind, dir) = s.split_once('=').ok_or_else(|| format!("expected KIND=DIR, got '{s}'"))?;
    Ok((kind.parse().map_err(|e: gantrack_learn::baselines::BaselineError| e.to_string())?, PathBuf::from(dir)))
}

fn parse_labelled_dir(s: &str) -> Result<(String, PathBuf), String> {
    let (label, dir) = s.split_once('=').ok_or_else(|| format!("expected LABEL=DIR, got '{s}'"))?;
    Ok((label.to_string(), PathBuf::from(dir)))
}

#[derive(Args)]
struct LvReportArgs {
    /// The shipped deterministic model.
    #[arg(long, default_value = "models/lotka-volterra")]
    model: PathBuf,
    /// A model trained with the paper's settings only, reported beside the shipped one (optional).
    #[arg(long)]
    paper_model: Option<PathBuf>,
    /// A model trained on the stochastic variant (optional).
    #[arg(long)]
    stochastic_model: Option<PathBuf>,
    /// Gamma-study runs as GAMMA=DIR, DIR holding eval.jsonl (repeatable).
    #[arg(long = "gamma-run", value_parser = parse_gamma_run)]
    gamma_runs: Vec<(f64, PathBuf)>,
    /// Drawn systems m.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    systems: u64,
    /// Rollouts per system n.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    rollouts: u64,
    /// Predicted steps T.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    horizon: u64,
    /// Seed of the evaluation.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Also run Algorithm 1 on another draw of systems, SYSTEMSxROLLOUTS@SEED
    /// (repeatable; reported per deterministic model as the spread of the
    /// largest W1 / std over draws).
    #[arg(long = "other-draw", value_parser = parse_draw)]
    other_draws: Vec<(u64, u64, u64)>,
    /// Output markdown file (figures go to a sibling lotka-volterra/ directory).
    #[arg(long, default_value = "docs/results/lotka-volterra.md")]
    out: PathBuf,
}

fn parse_draw(s: &str) -> Result<(u64, u64, u64), String> {
    let bad = || format!("expected SYSTEMSxROLLOUTS@SEED such as 200x50@1002, got '{s}'");
    let (size, seed) = s.split_once('@').ok_or_else(bad)?;
    let (m, n) = size.split_once('x').ok_or_else(bad)?;
    let number = |t: &str| t.trim().parse::<u64>().map_err(|_| bad());
    let (m, n, seed) = (number(m)?, number(n)?, number(seed)?);
    if !(1..=100_000).contains(&m) || !(1..=10_000).contains(&n) {
        return Err(format!("systems must be in 1..=100000 and rollouts in 1..=10000, got '{s}'"));
    }
    Ok((m, n, seed))
}

fn parse_gamma_run(s: &str) -> Result<(f64, PathBuf), String> {
    let (g, dir) = s.split_once('=').ok_or_else(|| format!("expected GAMMA=DIR, got '{s}'"))?;
    let gamma: f64 = g.parse().map_err(|_| format!("'{g}' is not a number"))?;
    if !(gamma >= 0.0 && gamma.is_finite()) {
        return Err(format!("gamma must be non-negative, got {gamma}"));
    }
    Ok((gamma, PathBuf::from(dir)))
}

#[derive(Args)]
struct TrackingStudyArgs {
    /// Lotka-Volterra model directory.
    #[arg(long, default_value = "models/lotka-volterra")]
    model: PathBuf,
    /// Report to write.
    #[arg(long, default_value = "docs/results/tracking.md")]
    out: PathBuf,
    /// Directory of the report's SVG figures.
    #[arg(long, default_value = "docs/results/tracking")]
    figures: PathBuf,
    /// Random systems of the Fig. 2d study.
    #[arg(long, default_value_t = 200)]
    systems: usize,
    /// Particles per filter.
    #[arg(long, default_value_t = 100)]
    particles: usize,
    /// Tracked steps per system.
    #[arg(long, default_value_t = 50)]
    horizon: usize,
    /// Absolute measurement noise (standard deviation) on x and y.
    #[arg(long, default_value_t = 0.05)]
    measurement_std: f64,
    /// Multiplicative process noise of the true system and the oracle.
    #[arg(long, default_value_t = 0.1)]
    process_noise: f64,
    /// Process noise of the oracle proposal (default: the truth's).
    #[arg(long)]
    oracle_process_noise: Option<f64>,
    /// Additive noise of the "generator + process noise" proposal (default: calibrated; 0 = no such row).
    #[arg(long)]
    generator_process_noise: Option<f64>,
    /// Runs of the ambiguous-start experiment (0 skips it).
    #[arg(long, default_value_t = 100)]
    ambiguous_runs: usize,
    /// Steps with prey-only measurements in the ambiguous-start experiment.
    #[arg(long, default_value_t = 30)]
    ambiguous_steps: usize,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The paper's claim: this model tracks the stochastic system it was trained on with no added
    /// noise (a second run of the Fig. 2d study; empty = skip).
    #[arg(long, default_value = "models/lotka-volterra-stochastic")]
    claim_model: String,
    /// Process noise of the truth of the claim's run (the claim model's training noise).
    #[arg(long, default_value_t = 0.2)]
    claim_process_noise: f64,
}

#[derive(Args)]
struct TrackingDefaultsArgs {
    /// Model directories (Lotka-Volterra models).
    #[arg(long = "model", required = true)]
    models: Vec<PathBuf>,
    /// Validation scenes of the fit.
    #[arg(long, default_value_t = 12)]
    scenes: usize,
    /// Steps per validation scene.
    #[arg(long, default_value_t = 600)]
    steps: usize,
    /// Write the fitted defaults into each card (otherwise only print them).
    #[arg(long)]
    write: bool,
}

#[derive(Args)]
struct TrackingDefaultsStudyArgs {
    /// Model directories (each with its card's tracking defaults).
    #[arg(long = "model", default_values_t = [
        "models/lotka-volterra".to_string(),
        "models/lotka-volterra-rollout".to_string(),
        "models/lotka-volterra-stochastic".to_string(),
    ])]
    models: Vec<String>,
    /// Scenes per orbit-size range.
    #[arg(long, default_value_t = 20)]
    scenes: usize,
    /// Steps per scene.
    #[arg(long, default_value_t = 1800)]
    steps: usize,
    /// Report to write.
    #[arg(long, default_value = "docs/results/tracking-defaults.md")]
    out: PathBuf,
    /// Directory of its figures.
    #[arg(long, default_value = "docs/results/tracking-defaults")]
    figures: PathBuf,
    /// Master seed.
    #[arg(long, default_value_t = 15)]
    seed: u64,
    /// No progress bar (for logs).
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
struct TrainBaselineArgs {
    /// Baselines to train, in order (the data is built once): cam, gmr, p-mlp, p-lstm.
    #[arg(long, required = true, value_delimiter = ',')]
    kind: Vec<gantrack_learn::baselines::BaselineKind>,
    /// The real US-101 windows (CommonRoad-derived CSV).
    #[arg(long, default_value_os_t = gantrack_highway::dataset::default_real_csv())]
    csv: PathBuf,
    /// Run state (checkpoints) goes to <run-dir>/<kind>; an existing checkpoint is resumed.
    #[arg(long)]
    run_dir: PathBuf,
    /// Baseline directories are written to <out>/<kind>.
    #[arg(long)]
    out: PathBuf,
    /// Supervised iterations on the simulated scenes (P-MLP, P-LSTM).
    #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u64).range(1..=100_000_000))]
    pretrain_iterations: u64,
    /// Supervised iterations on the real training windows (0 = no fine-tuning).
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(0..=100_000_000))]
    finetune_iterations: u64,
    /// Standard deviation of the P-MLP / P-LSTM input noise (normalised units).
    #[arg(long, default_value_t = 0.01)]
    input_noise: f32,
    /// P-MLP / P-LSTM also see each step's state change (as highway-train --input-deltas).
    #[arg(long)]
    input_deltas: bool,
    /// GMR mixture components.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=1024))]
    gmr_components: u64,
    /// Seed of weights, batches, noise and the EM initialisation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Validate every N iterations.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
    eval_every: u64,
    /// Checkpoint every N iterations.
    #[arg(long, default_value_t = 5000, value_parser = clap::value_parser!(u64).range(1..))]
    checkpoint_every: u64,
    /// Fine-tune with the real test windows set to cross-validation fold K of N
    /// (e.g. 2/5), as `highway-train --fold`; for `highway-crossval`.
    #[arg(long)]
    fold: Option<gantrack_highway::dataset::CrossValidationFold>,
}

#[derive(Args)]
struct DataArgs {
    /// System to train on.
    #[arg(long, default_value = "lotka-volterra", value_parser = ["lotka-volterra"])]
    system: String,
    /// Multiplicative process noise σ of the Lotka-Volterra system (0 = deterministic).
    #[arg(long, default_value_t = 0.0)]
    process_noise: f64,
    /// Training examples.
    #[arg(long, default_value_t = 50_000, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    train_examples: u64,
    /// Validation examples (model selection).
    #[arg(long, default_value_t = 2_000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    validation_examples: u64,
    /// Test examples (reported metrics).
    #[arg(long, default_value_t = 2_000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    test_examples: u64,
    /// Seed of data, initial weights, batches and noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Perturb each training window by a relative random walk of this σ per
    /// position, the target following from the perturbed state (not in the
    /// paper; 0 = exact windows; pass it again with --resume and export).
    #[arg(long, default_value_t = 0.0)]
    history_noise: f64,
    /// History window of the data and the networks, in samples (the paper
    /// leaves T_h open; 10 is the PyTorch reference's and the benchmarks').
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(2..=200))]
    history_len: u64,
}

/// The Lotka-Volterra constants the data options describe.
fn lv_settings(d: &DataArgs) -> LvSettings {
    LvSettings { process_noise: d.process_noise, history_len: d.history_len as usize, ..LvSettings::default() }
}

#[derive(Args)]
struct TrainArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Run directory (checkpoint and evaluation log).
    #[arg(long)]
    run_dir: PathBuf,
    /// Continue the run in --run-dir from its checkpoint.
    #[arg(long)]
    resume: bool,
    /// Total iterations.
    #[arg(long, default_value_t = 30_000, value_parser = clap::value_parser!(u64).range(1..=100_000_000))]
    iterations: u64,
    /// Consensus coefficient γ (0 = plain simultaneous gradient descent).
    #[arg(long, default_value_t = 0.33)]
    gamma: f64,
    /// RMSProp learning rate.
    #[arg(long, default_value_t = 0.01)]
    lr: f32,
    /// RMSProp semantics: tf1 (default) or torch.
    #[arg(long, default_value = "tf1")]
    optimizer: RmsPropKind,
    /// Batch size.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=65_536))]
    batch_size: u64,
    /// Noise dimension per step.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=4096))]
    noise_dim: u64,
    /// Noise distribution: normal or uniform.
    #[arg(long, default_value = "normal", value_parser = ["normal", "uniform"])]
    noise: String,
    /// Evaluate on the validation set every N iterations.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    eval_every: u64,
    /// Write a checkpoint every N iterations.
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(1..))]
    checkpoint_every: u64,
    /// Start from this model directory's weights and normalisation (fine-tuning)
    /// instead of a fresh initialisation. Its configuration must match.
    #[arg(long, conflicts_with = "resume")]
    init_from: Option<PathBuf>,
    /// Feed each step's state change as extra network inputs (not in the
    /// paper; see ModelConfig::input_deltas).
    #[arg(long)]
    input_deltas: bool,
    /// Decay the learning rate to this value by the last iteration (cosine;
    /// not in the paper, which keeps it constant).
    #[arg(long)]
    final_lr: Option<f32>,
    /// Pick the exported "best" snapshot by Algorithm 1 on validation systems
    /// (largest W1 / true std over 50 steps) instead of one-step MAE.
    #[arg(long)]
    select_by_rollout: bool,
    /// Evaluate and export an exponential moving average of the generator's
    /// weights with this decay, e.g. 0.999 (not in the paper; see
    /// TrainSettings::generator_average).
    #[arg(long)]
    generator_average: Option<f64>,
    /// Encode states by their logarithm and actions by their log-ratio
    /// (positive states with increment actions, such as Lotka-Volterra; not
    /// in the paper; see ModelConfig::log_encoding).
    #[arg(long)]
    log_encoding: bool,
    /// After training, export the model directory here.
    #[arg(long)]
    export: Option<PathBuf>,
    /// Which weights to export.
    #[arg(long, default_value = "best", value_parser = ["best", "last"])]
    snapshot: String,
    /// No progress bar (for logs).
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
struct ExportArgs {
    /// Data options of the run (only the test set is rebuilt, for the card's metrics).
    #[command(flatten)]
    data: DataArgs,
    /// Run directory to export from.
    #[arg(long)]
    run_dir: PathBuf,
    /// Output model directory.
    #[arg(long)]
    out: PathBuf,
    /// Which weights to export.
    #[arg(long, default_value = "best", value_parser = ["best", "last"])]
    snapshot: String,
}

/// Which stage of the highway model's training to run.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum HighwayPhase {
    /// Train from random weights on the simulated training runs.
    Pretrain,
    /// Continue from --init-model on the real training windows.
    Finetune,
}

#[derive(Args)]
struct HighwayTrainArgs {
    /// Pre-training on simulated scenes, or fine-tuning on the real windows.
    #[arg(long, value_enum)]
    phase: HighwayPhase,
    /// Model directory to continue from: required for fine-tuning (the exported
    /// pre-trained model); with pretrain, continues on the simulated scenes with
    /// fresh optimiser state (e.g. a second stage at a lower learning rate).
    #[arg(long, required_if_eq("phase", "finetune"))]
    init_model: Option<PathBuf>,
    /// The real US-101 windows (CommonRoad-derived CSV).
    #[arg(long, default_value_os_t = gantrack_highway::dataset::default_real_csv())]
    csv: PathBuf,
    /// Run directory (checkpoint and evaluation log).
    #[arg(long)]
    run_dir: PathBuf,
    /// Continue the run in --run-dir from its checkpoint.
    #[arg(long)]
    resume: bool,
    /// Total iterations of this phase.
    #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u64).range(1..=100_000_000))]
    iterations: u64,
    /// Consensus coefficient γ.
    #[arg(long, default_value_t = 0.1)]
    gamma: f64,
    /// RMSProp learning rate.
    #[arg(long, default_value_t = 1e-4)]
    lr: f32,
    /// Batch size.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=65_536))]
    batch_size: u64,
    /// Seed of initial weights, batches and noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Evaluate on the validation set every N iterations.
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(1..))]
    eval_every: u64,
    /// Write a checkpoint every N iterations.
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(1..))]
    checkpoint_every: u64,
    /// After training, export the model directory here.
    #[arg(long)]
    export: Option<PathBuf>,
    /// Which weights to export.
    #[arg(long, default_value = "best", value_parser = ["best", "last"])]
    snapshot: String,
    /// An extra note for the exported model card (repeatable), e.g. the stages run before.
    #[arg(long = "card-note")]
    card_notes: Vec<String>,
    /// Feed each step's state change as extra network inputs (not in the
    /// paper; see ModelConfig::input_deltas). For fresh pre-training runs;
    /// runs from --init-model keep that model's setting.
    #[arg(long)]
    input_deltas: bool,
    /// Draw training windows of lane-change cases this many times as often as
    /// those of lane-keeping cases (1: uniform).
    #[arg(long, default_value_t = 1.0)]
    lane_change_weight: f32,
    /// Keep the snapshot with the smallest rollout error on validation cases
    /// (Table I's centre and surrounding MAE at 1-5 s, lane keeping and lane
    /// change weighted equally) instead of the smallest one-step MAE.
    #[arg(long)]
    select_by_rollout: bool,
    /// With --select-by-rollout: the lane-keeping validation cases it scores
    /// (every lane-change case is scored).
    #[arg(long, default_value_t = 40, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    selection_lane_keeping: u64,
    /// With --select-by-rollout: sampled futures per case.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    selection_samples: u64,
    /// Evaluate and export an exponential moving average of the generator's
    /// weights with this decay, e.g. 0.99 (not in the paper; see
    /// TrainSettings::generator_average).
    #[arg(long)]
    generator_average: Option<f64>,
    /// Fine-tune with the real test windows set to cross-validation fold K of N
    /// (e.g. 2/5) instead of the shipped split; for `highway-crossval`.
    #[arg(long)]
    fold: Option<gantrack_highway::dataset::CrossValidationFold>,
    /// Only build the data, print its label counts and the time per training step, then stop.
    #[arg(long)]
    dry_run: bool,
    /// No progress bar (for logs).
    #[arg(long)]
    quiet: bool,
}

/// A progress bar with iteration, losses, validation MAE and ETA.
/// With `dry_run`, times five training steps and prints the mean (returns
/// false: nothing was trained); otherwise trains to `iterations` with a
/// progress bar, checkpointing into `run_dir` (returns true).
fn time_or_train(
    trainer: &mut Trainer,
    train: &gantrack_core::dataset::WindowedDataset,
    validation: &gantrack_core::dataset::WindowedDataset,
    run_dir: &std::path::Path,
    iterations: u64,
    quiet: bool,
    dry_run: bool,
) -> Result<bool> {
    if dry_run {
        let steps = 5;
        let t = std::time::Instant::now();
        for _ in 0..steps {
            trainer.step(train)?;
        }
        println!("{:.0} ms per training step (mean of {steps})", t.elapsed().as_secs_f64() * 1000.0 / steps as f64);
        return Ok(false);
    }
    let mut progress = Progress::new(iterations, trainer.iteration(), quiet);
    let result = trainer.run(train, validation, run_dir, &mut progress);
    progress.bar.finish();
    result?;
    Ok(true)
}

struct Progress {
    bar: ProgressBar,
    last_mae: Option<f64>,
}

impl Progress {
    fn new(total: u64, done: u64, quiet: bool) -> Self {
        let bar = if quiet { ProgressBar::hidden() } else { ProgressBar::new(total) };
        let style = ProgressStyle::with_template("{bar:30} {pos}/{len} it  {msg}  [{elapsed} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        bar.set_position(done);
        Self { bar, last_mae: None }
    }
}

impl TrainObserver for Progress {
    fn on_step(&mut self, s: &StepStats) {
        self.bar.set_position(s.iteration);
        if s.iteration.is_multiple_of(10) {
            let mae = self.last_mae.map_or("-".to_string(), |m| format!("{m:.4}"));
            self.bar.set_message(format!(
                "L_D {:.3}  L_G {:.3}  |v|² {:.2e}  val MAE {mae}",
                s.loss_d, s.loss_g, s.grad_norm_sq
            ));
        }
    }

    fn on_eval(&mut self, r: &EvalRecord) {
        self.last_mae = Some(r.heldout_mae);
        if self.bar.is_hidden() {
            println!(
                "it {:>7}  val MAE {:.4}  mean-of-draws {:.4}  spread {:.4}{}  L_D {}  L_G {}  {:.0}s",
                r.iteration,
                r.heldout_mae,
                r.heldout_mae_of_mean,
                r.sample_std,
                r.selection_score.map_or(String::new(), |v| format!("  selection {v:.3}")),
                r.loss_d.map_or("-".into(), |v| format!("{v:.3}")),
                r.loss_g.map_or("-".into(), |v| format!("{v:.3}")),
                r.elapsed_s
            );
        }
    }
}

fn job_data(d: &DataArgs) -> Result<(JobData, SystemSpec)> {
    if !(d.process_noise >= 0.0 && d.process_noise.is_finite()) {
        bail!("--process-noise must be a non-negative number, got {}", d.process_noise);
    }
    let lv = lv_settings(d);
    lv.validate().map_err(anyhow::Error::msg)?;
    let sizes = LvDataSizes {
        train: d.train_examples as usize,
        validation: d.validation_examples as usize,
        test: d.test_examples as usize,
    };
    if !(d.history_noise.is_finite() && (0.0..=1.0).contains(&d.history_noise)) {
        bail!("--history-noise must be a number in [0, 1], got {}", d.history_noise);
    }
    let augmentation = LvAugmentation { history_noise: d.history_noise };
    Ok((lotka_volterra_data(&lv, sizes, augmentation, d.seed), SystemSpec::lotka_volterra(&lv)))
}

fn model_config(noise_dim: u64, noise: &str) -> ModelConfig {
    let kind = if noise == "uniform" { NoiseKind::Uniform } else { NoiseKind::Normal };
    ModelConfig { noise_dim: noise_dim as usize, noise: kind, ..ModelConfig::toy() }
}

fn ensure_writable_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create directory {}", dir.display()))?;
    let probe = dir.join(".gantrack-write-probe");
    std::fs::write(&probe, b"").with_context(|| format!("directory {} is not writable", dir.display()))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

fn snapshot(s: &str) -> Snapshot {
    if s == "last" { Snapshot::Last } else { Snapshot::Best }
}

fn check_training_numbers(gamma: f64, lr: f32) -> Result<()> {
    if !(gamma >= 0.0 && gamma.is_finite()) {
        bail!("--gamma must be a non-negative number, got {gamma}");
    }
    if !(lr > 0.0 && lr.is_finite()) {
        bail!("--lr must be a positive number, got {lr}");
    }
    Ok(())
}

fn train(args: TrainArgs) -> Result<()> {
    check_training_numbers(args.gamma, args.lr)?;
    if let Some(beta) = args.generator_average
        && !(beta > 0.0 && beta < 1.0)
    {
        bail!("--generator-average must be a decay in (0, 1), got {beta}");
    }
    ensure_writable_dir(&args.run_dir)?;
    if let Some(out) = &args.export {
        ensure_writable_dir(out)?;
    }
    let (data, system) = job_data(&args.data)?;
    let config = ModelConfig {
        input_deltas: args.input_deltas,
        log_encoding: args.log_encoding,
        history_len: args.data.history_len as usize,
        ..model_config(args.noise_dim, &args.noise)
    };
    let settings = TrainSettings {
        iterations: args.iterations,
        batch_size: args.batch_size as usize,
        optimizer: RmsPropConfig::new(args.optimizer, args.lr),
        gamma: args.gamma,
        seed: args.data.seed,
        eval_every: args.eval_every,
        checkpoint_every: args.checkpoint_every,
        eval_draws: 8,
        final_learning_rate: args.final_lr,
        select_by: args
            .select_by_rollout
            .then(|| gantrack_studies::eval::lotka_volterra::ROLLOUT_SELECTION.to_string()),
        generator_average: args.generator_average,
        variety: None,
    };
    let mut trainer = if args.resume {
        Trainer::resume(&args.run_dir, &config, &settings, &system)
            .with_context(|| format!("cannot resume from {}", args.run_dir.display()))?
    } else if let Some(dir) = &args.init_from {
        let trainable = gantrack_learn::model::load_trainable(dir, Some(&system.kind))
            .with_context(|| format!("cannot load the model to fine-tune from {}", dir.display()))?;
        let model = &trainable.model;
        if model.card.config != config {
            bail!("the model in {} has another configuration than the one requested", dir.display());
        }
        Trainer::from_pretrained(
            config,
            settings,
            system,
            model.card.normaliser.clone(),
            &trainable.generator,
            &trainable.discriminator,
        )?
    } else {
        Trainer::new(config, settings, system, &data.train)?
    };
    if trainer.settings().select_by.is_some() {
        let lv = lv_settings(&args.data);
        trainer.set_selection(Box::new(gantrack_studies::eval::lotka_volterra::LvRolloutSelection::new(lv)))?;
    }
    tracing::info!(iteration = trainer.iteration(), run_dir = %args.run_dir.display(), "training");
    let mut progress = Progress::new(args.iterations, trainer.iteration(), args.quiet);
    let result = trainer.run(&data.train, &data.validation, &args.run_dir, &mut progress);
    progress.bar.finish();
    result?;
    if let Some(out) = &args.export {
        let card = export(&trainer, snapshot(&args.snapshot), &data, "lotka-volterra", Vec::new(), out)?;
        println!(
            "exported {} (test MAE {:.4})",
            out.display(),
            card.metrics.get("test_mae").copied().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

fn export_cmd(args: ExportArgs) -> Result<()> {
    ensure_writable_dir(&args.out)?;
    let (data, system) = job_data(&args.data)?;
    let trainer =
        Trainer::open(&args.run_dir).with_context(|| format!("cannot read the run in {}", args.run_dir.display()))?;
    if trainer.system() != &system {
        bail!(
            "the run in {} was trained on {} with other settings than the data options given here",
            args.run_dir.display(),
            trainer.system().kind
        );
    }
    let card = export(&trainer, snapshot(&args.snapshot), &data, "lotka-volterra", Vec::new(), &args.out)?;
    println!(
        "exported {} (test MAE {:.4})",
        args.out.display(),
        card.metrics.get("test_mae").copied().unwrap_or(f64::NAN)
    );
    Ok(())
}

fn highway_train(args: HighwayTrainArgs) -> Result<()> {
    use gantrack_highway::dataset::{
        RealDataConfig, SimulatedDataConfig, build_real_data, build_simulated_data, label_table,
    };
    use gantrack_studies::jobs::highway::{
        HIGHWAY_KIND, HighwayTrainOptions, finetune_trainer, job_data, pretrain_trainer, system_spec,
    };
    check_training_numbers(args.gamma, args.lr)?;
    if !(args.lane_change_weight.is_finite() && args.lane_change_weight > 0.0) {
        bail!("--lane-change-weight must be a positive number, got {}", args.lane_change_weight);
    }
    ensure_writable_dir(&args.run_dir)?;
    if let Some(out) = &args.export {
        ensure_writable_dir(out)?;
    }
    let options = HighwayTrainOptions {
        iterations: args.iterations,
        batch_size: args.batch_size as usize,
        learning_rate: args.lr,
        gamma: args.gamma,
        seed: args.seed,
        eval_every: args.eval_every,
        checkpoint_every: args.checkpoint_every,
        input_deltas: args.input_deltas,
        select_by_rollout: args.select_by_rollout,
        generator_average: args.generator_average,
        ..HighwayTrainOptions::default()
    };
    let init_model = match &args.init_model {
        Some(dir) => Some(
            gantrack_learn::model::load_trainable(dir, Some(HIGHWAY_KIND))
                .with_context(|| format!("cannot load the model to continue from {}", dir.display()))?,
        ),
        None => None,
    };
    if args.fold.is_some() && args.phase == HighwayPhase::Pretrain {
        bail!("--fold splits the real windows: it needs --phase finetune");
    }
    let started = std::time::Instant::now();
    let source = match args.phase {
        HighwayPhase::Pretrain => build_simulated_data(&SimulatedDataConfig::default())?,
        HighwayPhase::Finetune => {
            build_real_data(&RealDataConfig { fold: args.fold, ..RealDataConfig::with_csv(&args.csv) })?
        }
    };
    println!("data built in {:.1} s: {}", started.elapsed().as_secs_f64(), source.description);
    println!("{}", label_table(&source));
    let mut data = job_data(&source);
    if args.lane_change_weight != 1.0 {
        use gantrack_highway::scenes::lane_change_weights;
        data.train.weights = lane_change_weights(&source.cases.train, args.lane_change_weight);
        let total: f32 = data.train.weights.iter().sum();
        let lane_change: f32 = data.train.weights.iter().filter(|&&w| w != 1.0).sum();
        println!(
            "lane-change windows drawn with weight {}: {:.1} % of draws",
            args.lane_change_weight,
            100.0 * lane_change / total
        );
    }
    let mut trainer = if args.resume {
        let config = init_model.as_ref().map_or_else(|| options.model_config(), |m| m.model.card.config.clone());
        Trainer::resume(&args.run_dir, &config, &options.settings(), &system_spec())
            .with_context(|| format!("cannot resume from {}", args.run_dir.display()))?
    } else {
        match (args.phase, &init_model) {
            (_, Some(model)) => finetune_trainer(model, &options)?,
            (HighwayPhase::Finetune, None) => bail!("--phase finetune needs --init-model"),
            (HighwayPhase::Pretrain, None) => pretrain_trainer(&options, &data)?,
        }
    };
    if trainer.settings().select_by.is_some() {
        let selection = gantrack_studies::eval::highway::HighwayRolloutSelection::new(
            &source.cases.validation,
            args.selection_lane_keeping as usize,
            args.selection_samples as usize,
        )?;
        println!("snapshots chosen by the rollout errors on {} validation cases", selection.cases());
        trainer.set_selection(Box::new(selection))?;
    }
    if !time_or_train(
        &mut trainer,
        &data.train,
        &data.validation,
        &args.run_dir,
        args.iterations,
        args.quiet,
        args.dry_run,
    )? {
        return Ok(());
    }
    if let Some(out) = &args.export {
        let from = args.init_model.as_deref().map(|p| format!(" from {}", p.display())).unwrap_or_default();
        let phase = match args.phase {
            HighwayPhase::Pretrain => format!("trained on simulated scenes{from}"),
            HighwayPhase::Finetune => format!("fine-tuned on the real training windows{from}"),
        };
        let mut phase = format!("{phase}; lr {}, gamma {}, batch {}", args.lr, args.gamma, args.batch_size);
        if args.lane_change_weight != 1.0 {
            phase.push_str(&format!(", lane-change windows drawn with weight {}", args.lane_change_weight));
        }
        if let Some(beta) = args.generator_average {
            phase.push_str(&format!(", generator weights averaged with decay {beta}"));
        }
        if args.select_by_rollout {
            phase.push_str(&format!(
                ", snapshot chosen by the rollout MAE on the validation lane changes and {} lane-keeping cases ({} samples)",
                args.selection_lane_keeping, args.selection_samples
            ));
        }
        let notes = std::iter::once(phase).chain(args.card_notes.iter().cloned()).collect();
        let card = export(&trainer, snapshot(&args.snapshot), &data, HIGHWAY_KIND, notes, out)?;
        println!(
            "exported {} (test one-step action MAE {:.4})",
            out.display(),
            card.metrics.get("test_mae").copied().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

fn lv_report(args: LvReportArgs) -> Result<()> {
    use gantrack_studies::eval::lotka_volterra::{DistributionEvalSettings, ReportInputs, write_report};
    let inputs = ReportInputs {
        model_dir: args.model,
        paper_model_dir: args.paper_model,
        stochastic_model_dir: args.stochastic_model,
        gamma_runs: args.gamma_runs.into_iter().map(|(g, d)| (format!("{}", d.display()), g, d)).collect(),
        eval: DistributionEvalSettings {
            systems: args.systems as usize,
            rollouts: args.rollouts as usize,
            horizon: args.horizon as usize,
            seed: args.seed,
            ..DistributionEvalSettings::default()
        },
        other_draws: args
            .other_draws
            .iter()
            .map(|&(m, n, seed)| DistributionEvalSettings {
                systems: m as usize,
                rollouts: n as usize,
                horizon: args.horizon as usize,
                seed,
                ..DistributionEvalSettings::default()
            })
            .collect(),
        out: args.out,
    };
    write_report(&inputs)?;
    println!("wrote {}", inputs.out.display());
    Ok(())
}

fn tracking_study(args: TrackingStudyArgs) -> Result<()> {
    let model = load_model(&args.model, Some(lotka_volterra::KIND))
        .with_context(|| format!("cannot load the model in {}", args.model.display()))?;
    let model = TrackedModel::from_loaded(model)?;
    let options = TrackingStudyOptions {
        systems: args.systems,
        particles: args.particles,
        horizon: args.horizon,
        measurement_std: args.measurement_std,
        process_noise: args.process_noise,
        oracle_process_noise: args.oracle_process_noise,
        generator_process_noise: args.generator_process_noise,
        ambiguous_runs: args.ambiguous_runs,
        ambiguous_steps: args.ambiguous_steps,
        seed: args.seed,
        ..TrackingStudyOptions::default()
    };
    let study = run_tracking_study(&model, &options, &mut |line| eprintln!("{line}"))?;
    let claim = if args.claim_model.is_empty() {
        None
    } else {
        let dir = PathBuf::from(&args.claim_model);
        let loaded =
            load_model(&dir, Some(lotka_volterra::KIND)).with_context(|| format!("cannot load {}", dir.display()))?;
        let claim_model = TrackedModel::from_loaded(loaded)?;
        let claim_options =
            TrackingStudyOptions { process_noise: args.claim_process_noise, ambiguous_runs: 0, ..options.clone() };
        Some(run_tracking_study(&claim_model, &claim_options, &mut |line| eprintln!("claim: {line}"))?)
    };
    write_tracking_report(&study, claim.as_ref(), &args.out, &args.figures)?;
    for p in &study.proposals {
        println!("{:<40} RMSE {:.4}  coverage {:.3}  ESS {:.1}", p.proposal, p.rmse, p.coverage, p.mean_ess);
    }
    println!("wrote {} and figures in {}", args.out.display(), args.figures.display());
    Ok(())
}

fn model_name(dir: &std::path::Path) -> String {
    dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string())
}

fn tracking_defaults(args: TrackingDefaultsArgs) -> Result<()> {
    use gantrack_studies::eval::tracking_defaults::{FitOptions, LvModel, fit_lv_defaults};
    for dir in &args.models {
        let loaded =
            load_model(dir, Some(lotka_volterra::KIND)).with_context(|| format!("cannot load {}", dir.display()))?;
        let model = LvModel::from_loaded(&model_name(dir), loaded)?;
        let options = FitOptions { scenes: args.scenes, steps: args.steps, ..FitOptions::default() };
        let defaults = fit_lv_defaults(&model, &options, &mut |line| eprintln!("{line}"))?;
        println!("{}: {}", dir.display(), serde_json::to_string(&defaults)?);
        if args.write {
            let mut card = gantrack_core::model::read_card(dir)?;
            card.tracking = Some(defaults);
            let text = serde_json::to_string_pretty(&card)?;
            gantrack_core::model::tensor_file::write_atomically(
                &dir.join(gantrack_core::model::CARD_FILE),
                format!("{text}\n").as_bytes(),
            )?;
            // The weights and their checksum are untouched: the card must still load.
            load_model(dir, None).with_context(|| format!("{} does not load after the update", dir.display()))?;
            println!("wrote the tracking defaults into {}", dir.join(gantrack_core::model::CARD_FILE).display());
        }
    }
    Ok(())
}

fn tracking_defaults_study(args: TrackingDefaultsStudyArgs) -> Result<()> {
    use gantrack_studies::eval::tracking_defaults::{LvModel, StudyOptions, study_model, write_defaults_report};
    let options =
        StudyOptions { scenes_per_range: args.scenes, steps: args.steps, seed: args.seed, ..StudyOptions::default() };
    let total = (args.models.len() * options.ranges.len() * options.scenes_per_range) as u64;
    let bar = if args.quiet { ProgressBar::hidden() } else { ProgressBar::new(total) };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} scenes, {elapsed} elapsed, ETA {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = std::time::Instant::now();
    let mut studies = Vec::new();
    for dir in &args.models {
        let dir = PathBuf::from(dir);
        let loaded =
            load_model(&dir, Some(lotka_volterra::KIND)).with_context(|| format!("cannot load {}", dir.display()))?;
        let model = LvModel::from_loaded(&model_name(&dir), loaded)?;
        let study = study_model(&model, &options, &mut |line| {
            bar.inc(1);
            bar.set_message(line.to_string());
            if args.quiet {
                eprintln!("{line}");
            }
        })?;
        studies.push(study);
    }
    bar.finish();
    let command = format!(
        "gantrack-train tracking-defaults-study {} --scenes {} --steps {} --seed {}",
        args.models.iter().map(|m| format!("--model {m}")).collect::<Vec<_>>().join(" "),
        args.scenes,
        args.steps,
        args.seed
    );
    write_defaults_report(&studies, &options, &command, started.elapsed().as_secs_f64(), &args.out, &args.figures)?;
    println!("wrote {} and figures in {}", args.out.display(), args.figures.display());
    Ok(())
}

/// Prints each validation of a baseline run.
struct BaselineProgress(String);

impl gantrack_learn::baselines::supervised::SupervisedObserver for BaselineProgress {
    fn on_eval(&mut self, r: &gantrack_learn::baselines::supervised::SupervisedEval) {
        println!(
            "{} it {:>7}  train MSE {}  val MSE {:.5}  val MAE {:.4}  {:.0}s",
            self.0,
            r.iteration,
            r.train_loss.map_or("-".into(), |v| format!("{v:.5}")),
            r.validation_mse,
            r.validation_mae,
            r.elapsed_s
        );
    }
}

fn train_baseline(args: TrainBaselineArgs) -> Result<()> {
    use gantrack_highway::dataset::{
        RealDataConfig, SimulatedDataConfig, build_real_data, build_simulated_data, label_table,
    };
    use gantrack_studies::jobs::baselines::{BaselineTrainOptions, Stage, train_baseline as run_job};
    if !(args.input_noise >= 0.0 && args.input_noise.is_finite()) {
        bail!("--input-noise must be a non-negative number, got {}", args.input_noise);
    }
    let mut options = BaselineTrainOptions {
        seed: args.seed,
        pretrain_iterations: args.pretrain_iterations,
        finetune_iterations: args.finetune_iterations,
        input_noise_std: args.input_noise,
        input_deltas: args.input_deltas,
        eval_every: args.eval_every,
        checkpoint_every: args.checkpoint_every,
        ..BaselineTrainOptions::default()
    };
    options.gmr.em.components = args.gmr_components as usize;
    let started = std::time::Instant::now();
    let simulated = build_simulated_data(&SimulatedDataConfig::default())?;
    let real = build_real_data(&RealDataConfig { fold: args.fold, ..RealDataConfig::with_csv(&args.csv) })?;
    println!("data built in {:.1} s", started.elapsed().as_secs_f64());
    for source in [&simulated, &real] {
        println!("{}\n{}", source.description, label_table(source));
    }
    let (sim_stage, real_stage) = (Stage::of(&simulated), Stage::of(&real));
    for kind in args.kind {
        let (run_dir, out) = (args.run_dir.join(kind.name()), args.out.join(kind.name()));
        ensure_writable_dir(&run_dir)?;
        ensure_writable_dir(&out)?;
        let mut progress = BaselineProgress(kind.name().to_string());
        let card = run_job(kind, &options, sim_stage, Some(real_stage), &run_dir, &out, &mut progress)
            .with_context(|| format!("training {kind}"))?;
        println!("{kind}: exported {} with metrics {:?}", out.display(), card.metrics);
    }
    Ok(())
}

/// A model column's provenance line from its card.
fn describe_model(card: &gantrack_core::model::ModelCard, dir: &Path) -> String {
    format!(
        "{} ({}; {} iterations, snapshot {}, {:.0} s of training; {})",
        dir.display(),
        card.notes.join("; "),
        card.training.get("iterations_run").and_then(|v| v.as_u64()).unwrap_or(0),
        card.training.get("snapshot_iteration").and_then(|v| v.as_u64()).unwrap_or(0),
        card.training.get("wall_time_s").and_then(|v| v.as_f64()).unwrap_or(f64::NAN),
        card.training.get("data").and_then(|v| v.as_str()).unwrap_or("?"),
    )
}

/// Refuses a model whose card does not record that it was fine-tuned with the
/// real test windows set to fold `index` of `folds` (a model that saw its
/// fold's test windows, or one given in the wrong order, would make the page a
/// lie). The card's typed fold is compared exactly, never its prose.
fn ensure_trained_for_fold(
    recorded: Option<gantrack_core::model::CrossValidationFold>,
    index: usize,
    folds: usize,
    dir: &Path,
) -> Result<()> {
    let Some(fold) = gantrack_core::model::CrossValidationFold::new(index, folds) else {
        bail!("fold {} of {folds} is not a cross-validation fold", index + 1);
    };
    fold.check_recorded(recorded).map_err(|why| {
        anyhow::anyhow!(
            "{} was not fine-tuned for cross-validation fold {fold} ({why}): train it with --fold {fold} and give the fold models in fold order",
            dir.display()
        )
    })
}

/// The proposed column of a nested selection from `--fold-candidate LABEL=DIR`
/// options, and the number of folds. Every candidate of a fold must have been
/// fine-tuned for that fold on the same split, chosen by the same score, and
/// record its validation score.
fn nested_fold_column(
    candidates: &[(String, PathBuf)],
) -> Result<(gantrack_studies::eval::highway_crossval::FoldColumn, usize)> {
    use gantrack_studies::eval::highway_crossval::{FoldColumn, FoldModels, RecipeCandidate};
    use gantrack_studies::jobs::highway::HIGHWAY_KIND;
    let mut labels: Vec<&str> = Vec::new();
    for (label, _) in candidates {
        if !labels.contains(&label.as_str()) {
            labels.push(label);
        }
    }
    let dirs_of = |label: &str| candidates.iter().filter(|(l, _)| l == label).map(|(_, d)| d).collect::<Vec<_>>();
    let folds = labels.first().map_or(0, |first| dirs_of(first).len());
    if folds < 2 {
        bail!("give each --fold-candidate label once per fold (at least 2 folds)");
    }
    let mut recipes = Vec::new();
    let mut lines = Vec::new();
    // Per fold, the (data, select_by) of the first candidate: the others must match.
    let mut fold_setup: Vec<Option<(String, String)>> = vec![None; folds];
    for label in &labels {
        let dirs = dirs_of(label);
        if dirs.len() != folds {
            bail!("candidate {label}: {} directories for {folds} folds", dirs.len());
        }
        let mut samplers: Vec<Box<dyn gantrack_infer::rollout::ActionSampler>> = Vec::new();
        let mut scores = Vec::new();
        for (k, dir) in dirs.iter().enumerate() {
            let model = gantrack_infer::model::load_model(dir, Some(HIGHWAY_KIND))
                .with_context(|| format!("loading {}", dir.display()))?;
            let description = describe_model(&model.card, dir);
            ensure_trained_for_fold(model.card.fold, k, folds, dir)?;
            let Some(&score) = model.card.metrics.get("validation_selection_score") else {
                bail!("{} records no validation selection score (train it with --select-by-rollout)", dir.display());
            };
            let setup = (
                model.card.training["data"].as_str().unwrap_or_default().to_string(),
                model.card.training["settings"]["select_by"].as_str().unwrap_or_default().to_string(),
            );
            match &fold_setup[k] {
                None => fold_setup[k] = Some(setup),
                Some(first) if *first != setup => bail!(
                    "{} was trained on another split or chosen by another score than the other candidates of fold {}",
                    dir.display(),
                    k + 1
                ),
                Some(_) => {}
            }
            lines.push(format!("fold {} {label} (validation score {score:.3}): {description}", k + 1));
            samplers.push(Box::new(model.predictor));
            scores.push(score);
        }
        recipes.push(RecipeCandidate { label: label.to_string(), samplers, validation_scores: scores });
    }
    let column = FoldColumn {
        name: "Proposed (nested)".into(),
        models: FoldModels::Nested(recipes),
        description: format!(
            "per fold, the candidate recipe with the lowest validation score (see the nested selection below)\n  - {}",
            lines.join("\n  - ")
        ),
    };
    Ok((column, folds))
}

fn highway_crossval(args: HighwayCrossvalArgs) -> Result<()> {
    use gantrack_highway::commonroad::load_commonroad_csv;
    use gantrack_highway::dataset::RealDataConfig;
    use gantrack_infer::rollout::ActionSampler;
    use gantrack_learn::baselines::BaselineKind;
    use gantrack_studies::eval::highway_crossval::{CrossValidationInputs, FoldColumn, write_crossval_report};
    use gantrack_studies::jobs::highway::HIGHWAY_KIND;
    let scoring = args.scoring.settings()?;
    let load = |dir: &Path| {
        gantrack_infer::model::load_model(dir, Some(HIGHWAY_KIND)).with_context(|| format!("loading {}", dir.display()))
    };
    let (proposed, folds) = if args.fold_candidates.is_empty() {
        let folds = args.fold_models.len();
        if folds < 2 {
            bail!("give one --fold-model per fold (at least 2)");
        }
        let mut samplers: Vec<Box<dyn ActionSampler>> = Vec::new();
        let mut descriptions = Vec::new();
        for (k, dir) in args.fold_models.iter().enumerate() {
            let model = load(dir)?;
            let description = describe_model(&model.card, dir);
            ensure_trained_for_fold(model.card.fold, k, folds, dir)?;
            descriptions.push(format!("fold {}: {description}", k + 1));
            samplers.push(Box::new(model.predictor));
        }
        let description = format!("\n  - {}", descriptions.join("\n  - "));
        (FoldColumn::given("Proposed (per fold)", samplers, description), folds)
    } else {
        nested_fold_column(&args.fold_candidates)?
    };
    let mut columns = vec![proposed];
    // The paper's column order: Proposed, GMR, P-MLP, P-LSTM, CAM.
    for kind in [BaselineKind::Gmr, BaselineKind::PMlp, BaselineKind::PLstm] {
        let dirs: Vec<&PathBuf> = args.fold_baselines.iter().filter(|(k, _)| *k == kind).map(|(_, d)| d).collect();
        if dirs.is_empty() {
            continue;
        }
        if dirs.len() != folds {
            bail!("{kind}: {} --fold-baseline directories for {folds} folds", dirs.len());
        }
        let mut samplers: Vec<Box<dyn ActionSampler>> = Vec::new();
        let mut notes = Vec::new();
        for (k, dir) in dirs.iter().enumerate() {
            let loaded = gantrack_learn::baselines::load(dir).with_context(|| format!("loading {}", dir.display()))?;
            if loaded.model.kind() != kind {
                bail!("{} holds a {} baseline, not {kind}", dir.display(), loaded.model.kind());
            }
            let description = loaded.card.notes.join("; ");
            ensure_trained_for_fold(loaded.card.fold, k, folds, dir)?;
            notes.push(format!("fold {}: {} ({description})", k + 1, dir.display()));
            samplers.push(Box::new(loaded.model));
        }
        columns.push(FoldColumn::given(
            format!("{} (per fold)", kind.display_name()),
            samplers,
            format!("\n  - {}", notes.join("\n  - ")),
        ));
    }
    let cam = gantrack_learn::baselines::load(&args.cam).with_context(|| format!("loading {}", args.cam.display()))?;
    if cam.model.kind() != BaselineKind::Cam {
        bail!("{} holds a {} baseline, not CAM", args.cam.display(), cam.model.kind());
    }
    columns.push(FoldColumn::given(
        BaselineKind::Cam.display_name(),
        vec![Box::new(cam.model)],
        format!(
            "{} ({}; it has no trained weights: one model for every fold)",
            args.cam.display(),
            cam.card.notes.join("; ")
        ),
    ));
    if let Some(dir) = &args.pretrained_model {
        let pre = load(dir)?;
        columns.push(FoldColumn::given(
            "Proposed (sim only)",
            vec![Box::new(pre.predictor)],
            format!("{} (never saw real data: one model for every fold)", describe_model(&pre.card, dir)),
        ));
    }
    let mut provenance = args.notes.clone();
    provenance.push(format!(
        "command: `gantrack-train highway-crossval {}`",
        std::env::args().skip(2).map(|a| shell_quoted(&a)).collect::<Vec<_>>().join(" ")
    ));
    let started = std::time::Instant::now();
    let recordings = load_commonroad_csv(&args.csv).with_context(|| format!("reading {}", args.csv.display()))?;
    let inputs = CrossValidationInputs {
        columns,
        reference: BaselineKind::Cam.display_name().into(),
        real: RealDataConfig::with_csv(&args.csv),
        folds,
        scoring,
        seeds: args.scoring.seeds,
        bootstrap_resamples: args.bootstrap as usize,
        provenance,
        out: args.out,
    };
    let bar = ProgressBar::new((inputs.columns.len() * inputs.folds) as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} column folds scored  [{elapsed} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let summary = write_crossval_report(&inputs, &recordings, &mut |done, _| bar.set_position(done as u64));
    bar.finish_and_clear();
    let summary = summary?;
    println!(
        "wrote {} ({} folds, {} cases) in {:.0} s",
        inputs.out.display(),
        inputs.folds,
        summary.cases_per_fold.iter().map(|c| c.total()).sum::<usize>(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn highway_study(args: HighwayStudyArgs) -> Result<()> {
    use gantrack_highway::dataset::{RealDataConfig, SimulatedDataConfig};
    use gantrack_infer::rollout::ActionSampler;
    use gantrack_learn::baselines::BaselineKind;
    use gantrack_studies::eval::highway_report::{ModelColumn, StudyInputs, TrainingCurve, write_highway_report};
    use gantrack_studies::jobs::highway::HIGHWAY_KIND;
    let scoring = args.scoring.settings()?;
    let load = |dir: &Path| {
        gantrack_infer::model::load_model(dir, Some(HIGHWAY_KIND)).with_context(|| format!("loading {}", dir.display()))
    };
    let proposed = load(&args.model)?;
    let mut models = vec![ModelColumn {
        name: "Proposed".into(),
        description: describe_model(&proposed.card, &args.model),
        samplers: vec![Box::new(proposed.predictor) as Box<dyn ActionSampler>],
    }];
    // The paper's column order: Proposed, GMR, P-MLP, P-LSTM, CAM.
    for kind in [BaselineKind::Gmr, BaselineKind::PMlp, BaselineKind::PLstm, BaselineKind::Cam] {
        let dirs: Vec<&PathBuf> = args.baselines.iter().filter(|(k, _)| *k == kind).map(|(_, d)| d).collect();
        if dirs.is_empty() {
            continue;
        }
        let mut samplers: Vec<Box<dyn ActionSampler>> = Vec::new();
        let mut notes = Vec::new();
        for dir in &dirs {
            let loaded = gantrack_learn::baselines::load(dir).with_context(|| format!("loading {}", dir.display()))?;
            if loaded.model.kind() != kind {
                bail!("{} holds a {} baseline, not {kind}", dir.display(), loaded.model.kind());
            }
            notes.push(format!("{} ({})", dir.display(), loaded.card.notes.join("; ")));
            samplers.push(Box::new(loaded.model));
        }
        models.push(ModelColumn { name: kind.display_name().into(), description: notes.join(", "), samplers });
    }
    if let Some(dir) = &args.pretrained_model {
        let pre = load(dir)?;
        models.push(ModelColumn {
            name: "Proposed (sim only)".into(),
            description: describe_model(&pre.card, dir),
            samplers: vec![Box::new(pre.predictor)],
        });
    }
    for (label, dir) in &args.extra_baselines {
        let loaded = gantrack_learn::baselines::load(dir).with_context(|| format!("loading {}", dir.display()))?;
        models.push(ModelColumn {
            name: label.clone(),
            description: format!("{} ({})", dir.display(), loaded.card.notes.join("; ")),
            samplers: vec![Box::new(loaded.model)],
        });
    }
    for (label, dir) in &args.extra_models {
        let extra = load(dir)?;
        models.push(ModelColumn {
            name: label.clone(),
            description: describe_model(&extra.card, dir),
            samplers: vec![Box::new(extra.predictor)],
        });
    }
    let mut provenance = args.notes.clone();
    provenance.push(format!(
        "command: `gantrack-train highway-study {}`",
        std::env::args().skip(2).map(|a| shell_quoted(&a)).collect::<Vec<_>>().join(" ")
    ));
    let inputs = StudyInputs {
        models,
        reference: BaselineKind::Cam.display_name().into(),
        real: RealDataConfig::with_csv(&args.csv),
        simulated: SimulatedDataConfig::default(),
        simulated_test_lane_keeping: args.sim_test_lane_keeping as usize,
        scoring,
        seeds: args.scoring.seeds,
        fan_samples: args.fan_samples as usize,
        curves: args.curves.into_iter().map(|(label, run_dir)| TrainingCurve { label, run_dir }).collect(),
        provenance,
        on_validation: args.on_validation,
        out: args.out,
    };
    write_highway_report(&inputs)?;
    println!("wrote {}", inputs.out.display());
    Ok(())
}

/// The calibration inputs of the command line, the models with their ids, and
/// the highway data if a highway model is among them.
struct CalibrationSetup {
    inputs: gantrack_studies::eval::calibration::CalibrationInputs,
    models: Vec<(String, PathBuf, gantrack_infer::model::LoadedModel)>,
    highway: Option<gantrack_studies::eval::calibration::HighwaySets>,
}

fn calibration_setup(args: &CalibrationDataArgs, level: f64) -> Result<CalibrationSetup> {
    use gantrack_highway::dataset::{RealDataConfig, SimulatedDataConfig};
    use gantrack_studies::eval::calibration::{CalibrationInputs, HighwayFitData, TrackedSettings, highway_sets};
    let highway_fit = match args.highway_fit.as_str() {
        "real" => HighwayFitData::Real,
        "simulated" => HighwayFitData::Simulated,
        other => bail!("--highway-fit must be real or simulated, not '{other}'"),
    };
    let tracked = args
        .tracked
        .iter()
        .map(|(id, std)| (id.clone(), TrackedSettings { measurement_std: *std, track_steps: args.tracked_steps }))
        .collect();
    let inputs = CalibrationInputs {
        samples: args.samples,
        level,
        lv_horizon: args.lv_horizon,
        lv_validation_systems: args.lv_validation_systems,
        lv_test_systems: args.lv_test_systems,
        tracked,
        tracked_validation_scenes: args.tracked_validation_scenes,
        tracked_test_scenes: args.tracked_test_scenes,
        highway_fit,
        ..CalibrationInputs::default()
    };
    let mut models = Vec::new();
    for dir in &args.models {
        let id = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
        let model = load_model(dir, None).with_context(|| format!("loading {}", dir.display()))?;
        models.push((id, dir.clone(), model));
    }
    let highway = if models.iter().any(|(_, _, m)| m.card.system.kind == "highway") {
        eprintln!("building the highway data (real windows and simulated runs)...");
        Some(highway_sets(&RealDataConfig::with_csv(&args.csv), &SimulatedDataConfig::default())?)
    } else {
        None
    };
    Ok(CalibrationSetup { inputs, models, highway })
}

fn example_bar() -> ProgressBar {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} histories  {msg}  [{elapsed} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

fn recorded_command() -> String {
    let args: Vec<String> = std::env::args().skip(1).map(|a| shell_quoted(&a)).collect();
    format!("gantrack-train {}", args.join(" "))
}

fn calibrate(args: CalibrationArgs) -> Result<()> {
    use gantrack_studies::eval::calibration::{fit_model, model_sets};
    let setup = calibration_setup(&args.data, args.level)?;
    let command = recorded_command();
    for (id, dir, model) in &setup.models {
        let sets = model_sets(id, model, &setup.inputs, setup.highway.as_ref())?;
        let bar = example_bar();
        let calibration = fit_model(model, &sets, &setup.inputs, &command, &mut |set, done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
            bar.set_message(format!("{id}: {set}"));
        });
        bar.finish_and_clear();
        let calibration = calibration?;
        let f = &calibration.predict;
        let row = |t: usize| -> String {
            (0..f.components.len()).map(|c| format!("{:.2}", f.factor(t, c))).collect::<Vec<_>>().join(" ")
        };
        println!("{id}: step 1 factors [{}], step {} [{}]", row(0), f.horizon(), row(f.horizon() - 1));
        if let Some(t) = &calibration.tracked {
            println!("{id}: tracked, step 1 factors {:?}", t.factors[0]);
        }
        if !args.dry_run {
            let mut card = model.card.clone();
            card.calibration = Some(calibration);
            gantrack_core::model::write_card(dir, &card)?;
            // The card must load back with its weights.
            load_model(dir, None).with_context(|| format!("reloading {}", dir.display()))?;
            println!("wrote the calibration into {}", dir.join(gantrack_core::model::CARD_FILE).display());
        }
    }
    Ok(())
}

fn calibration_report(args: CalibrationReportArgs) -> Result<()> {
    use gantrack_studies::eval::calibration::{CalibrationReport, model_sets, report_model, write_report};
    let started = std::time::Instant::now();
    let setup = calibration_setup(&args.data, 0.9)?;
    let mut models = Vec::new();
    for (id, dir, model) in &setup.models {
        let sets = model_sets(id, model, &setup.inputs, setup.highway.as_ref())?;
        let bar = example_bar();
        let report = report_model(id, dir, model, &sets, &setup.inputs, &mut |set, done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
            bar.set_message(format!("{id}: {set}"));
        });
        bar.finish_and_clear();
        let report = report?;
        for e in &report.evaluations {
            let after = e.after.as_ref().and_then(|a| a.overall(0.9));
            println!(
                "{id:<28} {:<32} 90 % band raw {:.3} calibrated {}",
                e.set,
                e.before.overall(0.9).unwrap_or(f64::NAN),
                after.map_or("-".into(), |v| format!("{v:.3}"))
            );
        }
        models.push(report);
    }
    let report = CalibrationReport { command: recorded_command(), elapsed_s: started.elapsed().as_secs_f64(), models };
    write_report(&report, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn main() -> Result<()> {
    // SAFETY: called first thing in main, before any other thread exists, so no
    // concurrent reader of the environment can observe the change.
    unsafe {
        std::env::set_var(DOUBLE_BACKPROP_FLAG, "1");
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            std::env::set_var("RAYON_NUM_THREADS", "1");
        }
    }
    tracing_subscriber::fmt().with_env_filter(tracing_subscriber::EnvFilter::from_default_env()).init();
    match Cli::parse().command {
        Command::Train(args) => train(args),
        Command::Export(args) => export_cmd(args),
        Command::HighwayTrain(args) => highway_train(args),
        Command::HighwayCrossval(args) => highway_crossval(args),
        Command::LvReport(args) => lv_report(args),
        Command::TrackingStudy(args) => tracking_study(args),
        Command::TrackingDefaults(args) => tracking_defaults(args),
        Command::TrackingDefaultsStudy(args) => tracking_defaults_study(args),
        Command::TrainBaseline(args) => train_baseline(args),
        Command::HighwayStudy(args) => highway_study(args),
        Command::Calibrate(args) => calibrate(args),
        Command::CalibrationReport(args) => calibration_report(args),
        Command::EthUcyTrain(args) => eth_ucy::eth_ucy_train(args),
        Command::EthUcyExport(args) => eth_ucy::eth_ucy_export(args),
        Command::EthUcyStudy(args) => eth_ucy::eth_ucy_study(args),
        Command::EthUcyValidate(args) => eth_ucy::eth_ucy_validate(args),
        Command::Selftest => {
            selftest::check_double_backprop()?;
            println!("second derivatives are exact ({DOUBLE_BACKPROP_FLAG} is effective)");
            Ok(())
        }
    }
}

/// `arg` as a POSIX shell word: unchanged when it needs no quoting, otherwise in
/// single quotes, so a recorded command line can be pasted back into a shell.
fn shell_quoted(arg: &str) -> String {
    let plain = !arg.is_empty() && arg.chars().all(|c| c.is_ascii_alphanumeric() || "_./=,:+-".contains(c));
    if plain { arg.to_string() } else { format!("'{}'", arg.replace('\'', "'\\''")) }
}
