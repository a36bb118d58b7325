//! The Lotka-Volterra commands of `gantrack-train`: training, export and the
//! Algorithm 1 report.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use gantrack_core::config::{ModelConfig, NoiseKind};
use gantrack_core::systems::SystemSpec;
use gantrack_core::systems::lotka_volterra::LvSettings;
use gantrack_learn::train::job::{JobData, LvAugmentation, LvDataSizes, export, lotka_volterra_data};
use gantrack_learn::train::rmsprop::{RmsPropConfig, RmsPropKind};
use gantrack_learn::train::trainer::{TrainSettings, Trainer};

use super::common::{ExportFlags, RunArgs, SnapshotArg, check_training_numbers, ensure_writable_dir, time_or_train};

#[derive(Args)]
pub struct LvReportArgs {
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

pub fn parse_draw(s: &str) -> Result<(u64, u64, u64), String> {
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

pub fn parse_gamma_run(s: &str) -> Result<(f64, PathBuf), String> {
    let (g, dir) = s.split_once('=').ok_or_else(|| format!("expected GAMMA=DIR, got '{s}'"))?;
    let gamma: f64 = g.parse().map_err(|_| format!("'{g}' is not a number"))?;
    if !(gamma >= 0.0 && gamma.is_finite()) {
        return Err(format!("gamma must be non-negative, got {gamma}"));
    }
    Ok((gamma, PathBuf::from(dir)))
}

#[derive(Args)]
pub struct DataArgs {
    /// System to train on.
    #[arg(long, value_enum, default_value_t = SystemArg::LotkaVolterra)]
    system: SystemArg,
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
pub fn lv_settings(d: &DataArgs) -> LvSettings {
    LvSettings { process_noise: d.process_noise, history_len: d.history_len as usize, ..LvSettings::default() }
}

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    data: DataArgs,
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
    #[arg(long, value_enum, default_value_t = NoiseArg::Normal)]
    noise: NoiseArg,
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
    #[command(flatten)]
    run: RunArgs,
    #[command(flatten)]
    output: ExportFlags,
}

#[derive(Args)]
pub struct ExportArgs {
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
    #[arg(long, value_enum, default_value_t = SnapshotArg::Best)]
    snapshot: SnapshotArg,
}

pub fn train(args: TrainArgs) -> Result<()> {
    check_training_numbers(args.gamma, args.lr)?;
    if let Some(beta) = args.generator_average
        && !(beta > 0.0 && beta < 1.0)
    {
        bail!("--generator-average must be a decay in (0, 1), got {beta}");
    }
    ensure_writable_dir(&args.run.run_dir)?;
    if let Some(out) = &args.output.export {
        ensure_writable_dir(out)?;
    }
    let (data, system) = job_data(&args.data)?;
    let config = ModelConfig {
        input_deltas: args.input_deltas,
        log_encoding: args.log_encoding,
        history_len: args.data.history_len as usize,
        ..model_config(args.noise_dim, args.noise)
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
    let mut trainer = if args.run.resume {
        Trainer::resume(&args.run.run_dir, &config, &settings, &system)
            .with_context(|| format!("cannot resume from {}", args.run.run_dir.display()))?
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
    tracing::info!(iteration = trainer.iteration(), run_dir = %args.run.run_dir.display(), "training");
    time_or_train(&mut trainer, &data.train, &data.validation, &args.run, args.iterations, false)?;
    if let Some(out) = &args.output.export {
        let card = export(&trainer, args.output.snapshot.into(), &data, "lotka-volterra", Vec::new(), out)?;
        println!(
            "exported {} (test MAE {:.4})",
            out.display(),
            card.metrics.get("test_mae").copied().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

pub fn export_cmd(args: ExportArgs) -> Result<()> {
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
    let card = export(&trainer, args.snapshot.into(), &data, "lotka-volterra", Vec::new(), &args.out)?;
    println!(
        "exported {} (test MAE {:.4})",
        args.out.display(),
        card.metrics.get("test_mae").copied().unwrap_or(f64::NAN)
    );
    Ok(())
}

pub fn lv_report(args: LvReportArgs) -> Result<()> {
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

pub fn job_data(d: &DataArgs) -> Result<(JobData, SystemSpec)> {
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

pub fn model_config(noise_dim: u64, noise: NoiseArg) -> ModelConfig {
    let noise = match noise {
        NoiseArg::Normal => NoiseKind::Normal,
        NoiseArg::Uniform => NoiseKind::Uniform,
    };
    ModelConfig { noise_dim: noise_dim as usize, noise, ..ModelConfig::toy() }
}

/// The systems `train` learns (one today; the flag keeps room for more).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SystemArg {
    LotkaVolterra,
}

/// The generator's input noise distribution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum NoiseArg {
    Normal,
    Uniform,
}
