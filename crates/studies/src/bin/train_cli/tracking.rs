//! The tracking commands of `gantrack-train`: the tracking study and the
//! tracking defaults written into model cards.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use gantrack_core::systems::lotka_volterra;
use gantrack_infer::model::load_model;
use gantrack_studies::eval::tracking::{TrackedModel, TrackingStudyOptions, run_tracking_study, write_tracking_report};

#[derive(Args)]
pub struct TrackingStudyArgs {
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
pub struct TrackingDefaultsArgs {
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
    /// Pedestrian models: measurement noise of the validation streams (m and m/s).
    #[arg(long, default_value_t = 0.1)]
    pedestrian_measurement_std: f64,
    /// Pedestrian models: the ETH/UCY folder (default: $GANTRACK_ETH_UCY_DIR or ../shared/data/eth-ucy).
    #[arg(long)]
    eth_ucy_dir: Option<PathBuf>,
}

#[derive(Args)]
pub struct TrackingDefaultsStudyArgs {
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

pub fn tracking_study(args: TrackingStudyArgs) -> Result<()> {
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

pub fn tracking_defaults(args: TrackingDefaultsArgs) -> Result<()> {
    use gantrack_studies::eval::tracking_defaults::{FitOptions, LvModel, fit_lv_defaults};
    for dir in &args.models {
        let loaded = load_model(dir, None).with_context(|| format!("cannot load {}", dir.display()))?;
        let defaults = if loaded.card.system.kind == gantrack_core::systems::pedestrian::KIND {
            pedestrian_defaults(&loaded, &args)?
        } else {
            let model = LvModel::from_loaded(&model_name(dir), loaded)?;
            let options = FitOptions { scenes: args.scenes, steps: args.steps, ..FitOptions::default() };
            fit_lv_defaults(&model, &options, &mut |line| eprintln!("{line}"))?
        };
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

/// The tracking defaults of a pedestrian model, fitted on the first half of
/// the ETH/UCY validation windows (the calibration's fit half).
fn pedestrian_defaults(
    model: &gantrack_infer::model::LoadedModel,
    args: &TrackingDefaultsArgs,
) -> Result<gantrack_core::model::tracking::TrackingDefaults> {
    use gantrack_pedestrian::eth_ucy::{SplitData, TrainingScenes, find_data_dir};
    use gantrack_studies::eval::eth_ucy::{calibration_sets, scene_of};
    use gantrack_studies::eval::eth_ucy_tracking::{PedestrianFitOptions, fit_pedestrian_defaults};
    let dir = match &args.eth_ucy_dir {
        Some(d) => d.clone(),
        None => find_data_dir()?,
    };
    let data = SplitData::read(&dir, TrainingScenes::All).with_context(|| format!("reading {}", dir.display()))?;
    let (fit, _) = calibration_sets(&scene_of(&model.card)?, &data);
    let gantrack_studies::eval::calibration::HeldOut::States(examples) = &fit.data else {
        anyhow::bail!("the pedestrian fit set holds no state examples");
    };
    let options =
        PedestrianFitOptions { measurement_std: args.pedestrian_measurement_std, ..PedestrianFitOptions::default() };
    let data = format!("{}: {}", fit.name, fit.description);
    Ok(fit_pedestrian_defaults(model, examples, &data, &options, &mut |line| eprintln!("{line}"))?)
}

pub fn tracking_defaults_study(args: TrackingDefaultsStudyArgs) -> Result<()> {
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

pub fn model_name(dir: &std::path::Path) -> String {
    dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string())
}
