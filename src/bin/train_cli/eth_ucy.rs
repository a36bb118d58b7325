//! The ETH/UCY commands of `gantrack-train`: training a pedestrian model per
//! split (or on every scene), and exporting every test prediction.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use gantrack::eval::eth_ucy::{JointSelection, SceneModel, export_predictions, thin_windows};
use gantrack::systems::pedestrian::eth_ucy::{Split, SplitData, TrainingScenes, benchmark_windows, find_data_dir};
use gantrack::train::job::export;
use gantrack::train::pedestrian::{
    PEDESTRIAN_KIND, PedestrianTrainOptions, default_scene, job_data, pedestrian_config, system_spec,
};
use gantrack::train::trainer::Trainer;

use super::{Progress, check_training_numbers, ensure_writable_dir, snapshot};

/// Where the per-split benchmark models live (outside the served `models/`).
pub const STUDY_MODELS_DIR: &str = "study-models/eth-ucy";

fn parse_scenes(s: &str) -> Result<TrainingScenes, String> {
    s.parse().map_err(|e: gantrack::systems::pedestrian::eth_ucy::EthUcyError| e.to_string())
}

fn parse_split(s: &str) -> Result<Split, String> {
    s.parse().map_err(|e: gantrack::systems::pedestrian::eth_ucy::EthUcyError| e.to_string())
}

fn data_dir(given: &Option<PathBuf>) -> Result<PathBuf> {
    match given {
        Some(d) => Ok(d.clone()),
        None => Ok(find_data_dir()?),
    }
}

#[derive(Args)]
pub struct EthUcyTrainArgs {
    /// The split whose training scenes to learn from (eth, hotel, univ, zara1,
    /// zara2), or `all` for the served model (training files of every scene).
    #[arg(long, value_parser = parse_scenes)]
    split: TrainingScenes,
    /// The ETH/UCY folder (default: $GANTRACK_ETH_UCY_DIR or ../shared/data/eth-ucy).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Run directory (checkpoint and evaluation log).
    #[arg(long)]
    run_dir: PathBuf,
    /// Continue the run in --run-dir from its checkpoint.
    #[arg(long)]
    resume: bool,
    /// Total iterations.
    #[arg(long, default_value_t = PedestrianTrainOptions::default().iterations, value_parser = clap::value_parser!(u64).range(1..=100_000_000))]
    iterations: u64,
    /// Consensus coefficient γ.
    #[arg(long, default_value_t = PedestrianTrainOptions::default().gamma)]
    gamma: f64,
    /// RMSProp learning rate.
    #[arg(long, default_value_t = PedestrianTrainOptions::default().learning_rate)]
    lr: f32,
    /// Batch size.
    #[arg(long, default_value_t = PedestrianTrainOptions::default().batch_size as u64, value_parser = clap::value_parser!(u64).range(1..=65_536))]
    batch_size: u64,
    /// Seed of initial weights, batches and noise.
    #[arg(long, default_value_t = PedestrianTrainOptions::default().seed)]
    seed: u64,
    /// Evaluate (one-step MAE and the validation selection score) every N iterations.
    #[arg(long, default_value_t = PedestrianTrainOptions::default().eval_every, value_parser = clap::value_parser!(u64).range(1..))]
    eval_every: u64,
    /// Write a checkpoint every N iterations.
    #[arg(long, default_value_t = PedestrianTrainOptions::default().checkpoint_every, value_parser = clap::value_parser!(u64).range(1..))]
    checkpoint_every: u64,
    /// Decay of the moving average of the generator's weights that is
    /// evaluated and exported (0: none).
    #[arg(long, default_value_t = PedestrianTrainOptions::default().generator_average.unwrap_or(0.0))]
    generator_average: f64,
    /// Pedestrian-windows of the validation files the selection score rolls out.
    #[arg(long, default_value_t = 400, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    selection_ped_windows: u64,
    /// After training, export the model directory here.
    #[arg(long)]
    export: Option<PathBuf>,
    /// Which weights to export.
    #[arg(long, default_value = "best", value_parser = ["best", "last"])]
    snapshot: String,
    /// An extra note for the exported model card (repeatable).
    #[arg(long = "card-note")]
    card_notes: Vec<String>,
    /// Only build the data, print its size and the time per training step, then stop.
    #[arg(long)]
    dry_run: bool,
    /// No progress bar (for logs).
    #[arg(long)]
    quiet: bool,
}

pub fn eth_ucy_train(args: EthUcyTrainArgs) -> Result<()> {
    check_training_numbers(args.gamma, args.lr)?;
    let average = match args.generator_average {
        0.0 => None,
        b if b > 0.0 && b < 1.0 => Some(b),
        b => bail!("--generator-average must be 0 (none) or a decay in (0, 1), got {b}"),
    };
    ensure_writable_dir(&args.run_dir)?;
    if let Some(out) = &args.export {
        ensure_writable_dir(out)?;
    }
    let dir = data_dir(&args.data_dir)?;
    let started = std::time::Instant::now();
    let split_data = SplitData::read(&dir, args.split).with_context(|| format!("reading {}", dir.display()))?;
    let scene = default_scene();
    let data = job_data(&scene, &split_data);
    let validation_windows = benchmark_windows(&split_data.validation);
    let selection_windows = thin_windows(&validation_windows, args.selection_ped_windows as usize);
    let selection = JointSelection::new(scene.clone(), selection_windows, gantrack::systems::pedestrian::eth_ucy::BEST_OF)?;
    println!("data built in {:.1} s: {}", started.elapsed().as_secs_f64(), data.description);
    let (w, p) = selection.size();
    println!(
        "snapshots chosen by the joint best-of-20 ADE/FDE on {w} of {} validation windows ({p} pedestrian-windows)",
        validation_windows.len()
    );
    let options = PedestrianTrainOptions {
        iterations: args.iterations,
        batch_size: args.batch_size as usize,
        learning_rate: args.lr,
        gamma: args.gamma,
        seed: args.seed,
        eval_every: args.eval_every,
        checkpoint_every: args.checkpoint_every,
        generator_average: average,
    };
    let config = pedestrian_config(&scene);
    let spec = system_spec(&scene);
    let mut trainer = if args.resume {
        Trainer::resume(&args.run_dir, &config, &options.settings(), &spec)
            .with_context(|| format!("cannot resume from {}", args.run_dir.display()))?
    } else {
        Trainer::new(config, options.settings(), spec, &data.train)?
    };
    trainer.set_selection(Box::new(selection))?;
    if args.dry_run {
        let steps = 5;
        let t = std::time::Instant::now();
        for _ in 0..steps {
            trainer.step(&data.train)?;
        }
        println!("{:.0} ms per training step (mean of {steps})", t.elapsed().as_secs_f64() * 1000.0 / steps as f64);
        return Ok(());
    }
    let mut progress = Progress::new(args.iterations, trainer.iteration(), args.quiet);
    let result = trainer.run(&data.train, &data.validation, &args.run_dir, &mut progress);
    progress.bar.finish();
    result?;
    if let Some(out) = &args.export {
        let what = match args.split {
            TrainingScenes::Split(s) => format!(
                "split {}: ETH/UCY benchmark model for test scene {} (trained on the other scenes' training files, snapshot chosen on their validation files)",
                s.name(),
                s.display_name()
            ),
            TrainingScenes::All => "split all: trained on the training files of all five ETH/UCY scenes and the two training-only recordings (no scene held out: not a benchmark model)".to_string(),
        };
        let recipe = format!(
            "RMSProp TF1 lr {}, gamma {}, batch {}, seed {}, {} iterations, generator average {}, snapshot by the joint best-of-20 ADE/FDE on validation windows",
            args.lr,
            args.gamma,
            args.batch_size,
            args.seed,
            args.iterations,
            average.map_or("none".to_string(), |b| b.to_string())
        );
        let notes = [what, recipe].into_iter().chain(args.card_notes.iter().cloned()).collect();
        let name = gantrack::eval::eth_ucy::card_name(args.split);
        let card = export(&trainer, snapshot(&args.snapshot), &data, &name, notes, out)?;
        println!(
            "exported {} (validation selection score {:.4})",
            out.display(),
            card.metrics.get("validation_selection_score").copied().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct EthUcyExportArgs {
    /// The split whose test windows to predict.
    #[arg(long, value_parser = parse_split)]
    split: Split,
    /// JSON Lines output file.
    #[arg(long)]
    out: PathBuf,
    /// The model (default: the shipped benchmark model of the split, study-models/eth-ucy/<split>).
    #[arg(long)]
    model: Option<PathBuf>,
    /// The ETH/UCY folder (default: $GANTRACK_ETH_UCY_DIR or ../shared/data/eth-ucy).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Seed of the samples (the study's).
    #[arg(long, default_value_t = gantrack::eval::eth_ucy::STUDY_SEED)]
    seed: u64,
}

pub fn eth_ucy_export(args: EthUcyExportArgs) -> Result<()> {
    let model_dir = args.model.clone().unwrap_or_else(|| PathBuf::from(STUDY_MODELS_DIR).join(args.split.name()));
    let model = gantrack::model::load_model(&model_dir, Some(PEDESTRIAN_KIND))
        .with_context(|| format!("cannot load the model in {}", model_dir.display()))?;
    gantrack::eval::eth_ucy::check_card_split(&model.card, args.split)
        .with_context(|| format!("model in {}", model_dir.display()))?;
    let predictor = &model.predictor;
    let scene = gantrack::eval::eth_ucy::scene_of(&model.card)?;
    let dir = data_dir(&args.data_dir)?;
    let split_data = SplitData::read(&dir, TrainingScenes::Split(args.split))?;
    let windows = benchmark_windows(&split_data.test);
    let names: Vec<String> = split_data.test.iter().map(|r| r.name.clone()).collect();
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        ensure_writable_dir(parent)?;
    }
    let bar = indicatif::ProgressBar::new(windows.len() as u64);
    let model = SceneModel { scene, sampler: predictor };
    let lines = export_predictions(&model, args.split, &names, &windows, args.seed, &args.out, &mut |i| {
        bar.set_position(i as u64)
    })?;
    bar.finish_and_clear();
    println!("wrote {} ({lines} pedestrian-windows of {} windows)", args.out.display(), windows.len());
    Ok(())
}
