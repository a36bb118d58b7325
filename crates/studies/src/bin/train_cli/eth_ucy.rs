//! The ETH/UCY commands of `gantrack-train`: training a pedestrian model per
//! split (or on every scene), and exporting every test prediction.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use gantrack_learn::train::job::export;
use gantrack_learn::train::trainer::Trainer;
use gantrack_pedestrian::eth_ucy::{Split, SplitData, TrainingScenes, benchmark_windows, find_data_dir};
use gantrack_studies::eval::eth_ucy::{JointSelection, SceneModel, export_predictions, thin_windows};
use gantrack_studies::jobs::pedestrian::{
    PEDESTRIAN_KIND, PedestrianTrainOptions, default_scene, job_data, pedestrian_config, system_spec,
};

use super::common::{
    ExportFlags, RunArgs, check_training_numbers, ensure_writable_dir, recorded_command, time_or_train,
};

/// Where the per-split benchmark models live (outside the served `models/`).
pub const STUDY_MODELS_DIR: &str = "study-models/eth-ucy";

fn parse_scenes(s: &str) -> Result<TrainingScenes, String> {
    s.parse().map_err(|e: gantrack_pedestrian::eth_ucy::EthUcyError| e.to_string())
}

fn parse_split(s: &str) -> Result<Split, String> {
    s.parse().map_err(|e: gantrack_pedestrian::eth_ucy::EthUcyError| e.to_string())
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
    /// Weight of Social GAN's variety loss on the generator (0: none, the paper's losses only).
    #[arg(long, default_value_t = 0.0)]
    variety_weight: f64,
    /// Noise draws per example of the variety loss.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=64))]
    variety_samples: u64,
    /// Pedestrian-windows of the validation files the selection score rolls out.
    #[arg(long, default_value_t = 400, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    selection_ped_windows: u64,
    /// An extra note for the exported model card (repeatable).
    #[arg(long = "card-note")]
    card_notes: Vec<String>,
    /// Only build the data, print its size and the time per training step, then stop.
    #[arg(long)]
    dry_run: bool,
    #[command(flatten)]
    run: RunArgs,
    #[command(flatten)]
    output: ExportFlags,
}

pub fn eth_ucy_train(args: EthUcyTrainArgs) -> Result<()> {
    check_training_numbers(args.gamma, args.lr)?;
    let average = match args.generator_average {
        0.0 => None,
        b if b > 0.0 && b < 1.0 => Some(b),
        b => bail!("--generator-average must be 0 (none) or a decay in (0, 1), got {b}"),
    };
    ensure_writable_dir(&args.run.run_dir)?;
    if let Some(out) = &args.output.export {
        ensure_writable_dir(out)?;
    }
    let dir = data_dir(&args.data_dir)?;
    let started = std::time::Instant::now();
    let split_data = SplitData::read(&dir, args.split).with_context(|| format!("reading {}", dir.display()))?;
    let scene = default_scene();
    let data = job_data(&scene, &split_data);
    let validation_windows = benchmark_windows(&split_data.validation);
    let selection_windows = thin_windows(&validation_windows, args.selection_ped_windows as usize);
    let selection = JointSelection::new(scene.clone(), selection_windows, gantrack_pedestrian::eth_ucy::BEST_OF)?;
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
        variety: (args.variety_weight != 0.0).then_some(gantrack_learn::train::trainer::VarietyLoss {
            weight: args.variety_weight,
            samples: args.variety_samples as usize,
        }),
    };
    let config = pedestrian_config(&scene);
    let spec = system_spec(&scene);
    let mut trainer = if args.run.resume {
        Trainer::resume(&args.run.run_dir, &config, &options.settings(), &spec)
            .with_context(|| format!("cannot resume from {}", args.run.run_dir.display()))?
    } else {
        Trainer::new(config, options.settings(), spec, &data.train)?
    };
    trainer.set_selection(Box::new(selection))?;
    if !time_or_train(&mut trainer, &data.train, &data.validation, &args.run, args.iterations, args.dry_run)? {
        return Ok(());
    }
    if let Some(out) = &args.output.export {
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
        let recipe = match options.variety {
            Some(v) => format!(
                "{recipe}, variety loss weight {} over {} draws (Social GAN's; not in the paper)",
                v.weight, v.samples
            ),
            None => recipe,
        };
        let notes = [what, recipe].into_iter().chain(args.card_notes.iter().cloned()).collect();
        let name = gantrack_studies::eval::eth_ucy::card_name(args.split);
        let card = export(&trainer, args.output.snapshot.into(), &data, &name, notes, out)?;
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
    #[arg(long, default_value_t = gantrack_studies::eval::eth_ucy::STUDY_SEED)]
    seed: u64,
}

pub fn eth_ucy_export(args: EthUcyExportArgs) -> Result<()> {
    let model_dir = args.model.clone().unwrap_or_else(|| PathBuf::from(STUDY_MODELS_DIR).join(args.split.name()));
    let model = gantrack_infer::model::load_model(&model_dir, Some(PEDESTRIAN_KIND))
        .with_context(|| format!("cannot load the model in {}", model_dir.display()))?;
    gantrack_studies::eval::eth_ucy::check_card_split(&model.card, args.split)
        .with_context(|| format!("model in {}", model_dir.display()))?;
    let predictor = &model.predictor;
    let scene = gantrack_studies::eval::eth_ucy::scene_of(&model.card)?;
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

#[derive(Args)]
pub struct EthUcyStudyArgs {
    /// The ETH/UCY folder (default: $GANTRACK_ETH_UCY_DIR or ../shared/data/eth-ucy).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Folder of the per-split benchmark models (<dir>/<split>; a split without one gets no proposed row).
    #[arg(long, default_value = STUDY_MODELS_DIR)]
    models_dir: PathBuf,
    /// Folder of the training logs (<dir>/<split>/eval.jsonl) for the curves figure.
    #[arg(long, default_value = "docs/results/eth-ucy/runs")]
    runs_dir: PathBuf,
    /// Validation pedestrian-windows of the training selection score (eth-ucy-train's --selection-ped-windows).
    #[arg(long, default_value_t = 400)]
    selection_ped_windows: usize,
    /// Samples per pedestrian of the KDE NLL (Trajectron++ uses 2,000; 100 fits a shared 2-core machine).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(2..=100_000))]
    nll_samples: u64,
    /// At most this many test pedestrian-windows per split for the NLL (evenly spread windows).
    #[arg(long, default_value_t = 500)]
    nll_max_ped_windows: usize,
    /// Seed of every sample.
    #[arg(long, default_value_t = gantrack_studies::eval::eth_ucy::STUDY_SEED)]
    seed: u64,
    /// A line for the page's notes (repeatable).
    #[arg(long = "note")]
    notes: Vec<String>,
    /// Output markdown file (figures go to a sibling directory named after it).
    #[arg(long, default_value = "docs/results/eth-ucy.md")]
    out: PathBuf,
}

pub fn eth_ucy_study(args: EthUcyStudyArgs) -> Result<()> {
    use gantrack_studies::eval::eth_ucy_report::{StudyInputs, write_study};
    let models = Split::ALL
        .into_iter()
        .map(|s| (s, args.models_dir.join(s.name())))
        .filter(|(_, d)| d.join("card.json").is_file())
        .collect();
    let command = recorded_command();
    let inputs = StudyInputs {
        data_dir: data_dir(&args.data_dir)?,
        models,
        runs_dir: Some(args.runs_dir.clone()).filter(|d| d.is_dir()),
        selection_ped_windows: args.selection_ped_windows,
        nll_samples: args.nll_samples as usize,
        nll_max_ped_windows: args.nll_max_ped_windows,
        seed: args.seed,
        figure_windows: 3,
        command,
        notes: args.notes,
        out: args.out,
    };
    let bar = indicatif::ProgressBar::new(1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:30} {bar:30} {pos}/{len} [{elapsed} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let result = write_study(&inputs, &mut |stage, done, total| {
        bar.set_message(stage.to_string());
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    println!("wrote {} in {:.0} s", inputs.out.display(), result.elapsed_s);
    Ok(())
}

#[derive(Args)]
pub struct EthUcyValidateArgs {
    /// The split whose validation files to score on (the other scenes' val/*_val.txt),
    /// or `all` (every scene's: the served model's).
    #[arg(long, value_parser = parse_scenes)]
    split: TrainingScenes,
    /// A model directory to score (repeatable; its card must name the split).
    #[arg(long = "model")]
    models: Vec<PathBuf>,
    /// The ETH/UCY folder (default: $GANTRACK_ETH_UCY_DIR or ../shared/data/eth-ucy).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Pedestrian-windows scored (evenly spread; eth-ucy-train's selection uses 400).
    #[arg(long, default_value_t = 400, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    ped_windows: u64,
    /// Seed of the samples (default: the training selection's).
    #[arg(long, default_value_t = gantrack_studies::eval::eth_ucy::SELECTION_SEED)]
    seed: u64,
}

/// Scores models and both constant-velocity baselines on a split's
/// validation windows (never its test scene): the check that a trained model
/// beats the references before its test numbers are looked at.
pub fn eth_ucy_validate(args: EthUcyValidateArgs) -> Result<()> {
    use gantrack_pedestrian::eth_ucy::BEST_OF;
    use gantrack_studies::eval::eth_ucy::{ConstantVelocity, CvNoise, Metrics, choose_cv_noise, score_windows};
    let dir = data_dir(&args.data_dir)?;
    let split_data = SplitData::read(&dir, args.split)?;
    let validation = benchmark_windows(&split_data.validation);
    let windows = thin_windows(&validation, args.ped_windows as usize);
    let mut rows: Vec<(String, Metrics)> = Vec::new();
    for model_dir in &args.models {
        let model = gantrack_infer::model::load_model(model_dir, Some(PEDESTRIAN_KIND))
            .with_context(|| format!("cannot load the model in {}", model_dir.display()))?;
        gantrack_studies::eval::eth_ucy::check_card_scenes(&model.card, args.split)?;
        let scene = gantrack_studies::eval::eth_ucy::scene_of(&model.card)?;
        let m =
            score_windows(&SceneModel { scene, sampler: &model.predictor }, &windows, BEST_OF, args.seed, &mut |_| {})?;
        rows.push((model_dir.display().to_string(), m));
    }
    let (noise, _) = choose_cv_noise(&validation, BEST_OF, args.seed)?;
    let m = score_windows(&ConstantVelocity { noise }, &windows, BEST_OF, args.seed, &mut |_| {})?;
    rows.push((format!("constant velocity + noise {noise:?} (chosen on all validation windows)"), m));
    let m = score_windows(&ConstantVelocity { noise: CvNoise::NONE }, &windows, 1, args.seed, &mut |_| {})?;
    rows.push(("constant velocity".to_string(), m));
    let (w, p) = (windows.len(), windows.iter().map(|w| w.scored_count()).sum::<usize>());
    println!(
        "split {}: {w} of {} validation windows ({p} pedestrian-windows), {BEST_OF} samples",
        args.split.name(),
        validation.len()
    );
    println!("score = (joint ADE + joint FDE) / 2 | joint ADE/FDE | per-ped ADE/FDE | mean-of-20 ADE/FDE");
    for (name, m) in rows {
        println!(
            "{:.3} | {:.3} / {:.3} | {:.3} / {:.3} | {:.3} / {:.3} | {name}",
            0.5 * (m.joint_ade + m.joint_fde),
            m.joint_ade,
            m.joint_fde,
            m.ped_ade,
            m.ped_fde,
            m.mean_ade,
            m.mean_fde
        );
    }
    Ok(())
}
