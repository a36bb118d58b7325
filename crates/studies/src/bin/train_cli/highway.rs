//! The highway commands of `gantrack-train`: training the vehicle model and
//! the baselines, the cross-validation and the Table I study.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use gantrack_learn::train::job::export;
use gantrack_learn::train::trainer::Trainer;

use super::common::{
    ExportFlags, RunArgs, check_training_numbers, ensure_writable_dir, recorded_command, time_or_train,
};

#[derive(Args)]
pub struct HighwayCrossvalArgs {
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
pub struct HighwayStudyArgs {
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
pub struct ScoringArgs {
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

pub fn parse_baseline(s: &str) -> Result<(gantrack_learn::baselines::BaselineKind, PathBuf), String> {
    let (kind, dir) = s.split_once('=').ok_or_else(|| format!("expected KIND=DIR, got '{s}'"))?;
    Ok((kind.parse().map_err(|e: gantrack_learn::baselines::BaselineError| e.to_string())?, PathBuf::from(dir)))
}

pub fn parse_labelled_dir(s: &str) -> Result<(String, PathBuf), String> {
    let (label, dir) = s.split_once('=').ok_or_else(|| format!("expected LABEL=DIR, got '{s}'"))?;
    Ok((label.to_string(), PathBuf::from(dir)))
}

#[derive(Args)]
pub struct TrainBaselineArgs {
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

/// Which stage of the highway model's training to run.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HighwayPhase {
    /// Train from random weights on the simulated training runs.
    Pretrain,
    /// Continue from --init-model on the real training windows.
    Finetune,
}

#[derive(Args)]
pub struct HighwayTrainArgs {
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
    #[command(flatten)]
    run: RunArgs,
    #[command(flatten)]
    output: ExportFlags,
}

pub fn highway_train(args: HighwayTrainArgs) -> Result<()> {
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
    ensure_writable_dir(&args.run.run_dir)?;
    if let Some(out) = &args.output.export {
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
    let mut trainer = if args.run.resume {
        let config = init_model.as_ref().map_or_else(|| options.model_config(), |m| m.model.card.config.clone());
        Trainer::resume(&args.run.run_dir, &config, &options.settings(), &system_spec())
            .with_context(|| format!("cannot resume from {}", args.run.run_dir.display()))?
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
    if !time_or_train(&mut trainer, &data.train, &data.validation, &args.run, args.iterations, args.dry_run)? {
        return Ok(());
    }
    if let Some(out) = &args.output.export {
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
        let card = export(&trainer, args.output.snapshot.into(), &data, HIGHWAY_KIND, notes, out)?;
        println!(
            "exported {} (test one-step action MAE {:.4})",
            out.display(),
            card.metrics.get("test_mae").copied().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

/// Prints each validation of a baseline run.
pub struct BaselineProgress(String);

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

pub fn train_baseline(args: TrainBaselineArgs) -> Result<()> {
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
        let card = run_job(kind, &options, sim_stage.clone(), Some(real_stage.clone()), &run_dir, &out, &mut progress)
            .with_context(|| format!("training {kind}"))?;
        println!("{kind}: exported {} with metrics {:?}", out.display(), card.metrics);
    }
    Ok(())
}

/// The leakage guard of the real-data studies: a model whose card names the
/// windows it was trained or selected on (`windows`, its `data_windows`) is
/// refused when one of them is a test window of the pinned split (of `fold`,
/// when given), the windows the study scores it on. Cards without the field
/// (simulated-only models) pass.
pub fn ensure_unseen(
    windows: Option<&gantrack_core::model::DataWindows>,
    fold: Option<gantrack_core::model::CrossValidationFold>,
    dir: &Path,
) -> Result<()> {
    let Some(windows) = windows else {
        return Ok(());
    };
    let test = gantrack_highway::pinned_split::PinnedSplit::us101()?.sets(fold)?.test;
    windows.check_unseen(&test).map_err(|why| {
        let of = fold.map(|f| format!(" of cross-validation fold {f}")).unwrap_or_default();
        anyhow::anyhow!("{} may not be scored on the test windows{of}: {why}", dir.display())
    })
}

/// Refuses a model whose card does not record that it was fine-tuned with the
/// real test windows set to fold `index` of `folds` (a model that saw its
/// fold's test windows, or one given in the wrong order, would make the page a
/// lie). The card's typed fold is compared exactly, never its prose.
pub fn ensure_trained_for_fold(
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
pub fn nested_fold_column(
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
            ensure_unseen(model.card.data_windows.as_ref(), model.card.fold, dir)?;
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

pub fn highway_crossval(args: HighwayCrossvalArgs) -> Result<()> {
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
            ensure_unseen(model.card.data_windows.as_ref(), model.card.fold, dir)?;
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
            ensure_unseen(loaded.card.data_windows.as_ref(), loaded.card.fold, dir)?;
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
    provenance.push(format!("command: `{}`", recorded_command()));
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

pub fn highway_study(args: HighwayStudyArgs) -> Result<()> {
    use gantrack_highway::dataset::{RealDataConfig, SimulatedDataConfig};
    use gantrack_infer::rollout::ActionSampler;
    use gantrack_learn::baselines::BaselineKind;
    use gantrack_studies::eval::highway_report::{ModelColumn, StudyInputs, TrainingCurve, write_highway_report};
    use gantrack_studies::jobs::highway::HIGHWAY_KIND;
    let scoring = args.scoring.settings()?;
    let load = |dir: &Path| {
        gantrack_infer::model::load_model(dir, Some(HIGHWAY_KIND)).with_context(|| format!("loading {}", dir.display()))
    };
    // Scoring on the test windows: no model may have been trained or selected on one.
    let guard = |windows: Option<&gantrack_core::model::DataWindows>, dir: &Path| {
        if args.on_validation { Ok(()) } else { ensure_unseen(windows, None, dir) }
    };
    let proposed = load(&args.model)?;
    guard(proposed.card.data_windows.as_ref(), &args.model)?;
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
            guard(loaded.card.data_windows.as_ref(), dir)?;
            notes.push(format!("{} ({})", dir.display(), loaded.card.notes.join("; ")));
            samplers.push(Box::new(loaded.model));
        }
        models.push(ModelColumn { name: kind.display_name().into(), description: notes.join(", "), samplers });
    }
    if let Some(dir) = &args.pretrained_model {
        let pre = load(dir)?;
        guard(pre.card.data_windows.as_ref(), dir)?;
        models.push(ModelColumn {
            name: "Proposed (sim only)".into(),
            description: describe_model(&pre.card, dir),
            samplers: vec![Box::new(pre.predictor)],
        });
    }
    for (label, dir) in &args.extra_baselines {
        let loaded = gantrack_learn::baselines::load(dir).with_context(|| format!("loading {}", dir.display()))?;
        guard(loaded.card.data_windows.as_ref(), dir)?;
        models.push(ModelColumn {
            name: label.clone(),
            description: format!("{} ({})", dir.display(), loaded.card.notes.join("; ")),
            samplers: vec![Box::new(loaded.model)],
        });
    }
    for (label, dir) in &args.extra_models {
        let extra = load(dir)?;
        guard(extra.card.data_windows.as_ref(), dir)?;
        models.push(ModelColumn {
            name: label.clone(),
            description: describe_model(&extra.card, dir),
            samplers: vec![Box::new(extra.predictor)],
        });
    }
    let mut provenance = args.notes.clone();
    provenance.push(format!("command: `{}`", recorded_command()));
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

/// A model column's provenance line from its card.
pub fn describe_model(card: &gantrack_core::model::ModelCard, dir: &Path) -> String {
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
