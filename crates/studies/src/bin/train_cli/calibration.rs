//! The calibration commands of `gantrack-train`: fitting the split-conformal
//! spread calibration into model cards, and the calibration report.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use gantrack_infer::model::load_model;

use super::common::recorded_command;

#[derive(Args)]
pub struct CalibrationDataArgs {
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
    /// The ETH/UCY folder for pedestrian models (default: $GANTRACK_ETH_UCY_DIR or ../shared/data/eth-ucy).
    #[arg(long)]
    eth_ucy_dir: Option<PathBuf>,
}

#[derive(Args)]
pub struct CalibrationArgs {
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
pub struct CalibrationReportArgs {
    #[command(flatten)]
    data: CalibrationDataArgs,
    /// Report to write (figures and results.json go to the sibling directory of its stem).
    #[arg(long, default_value = "docs/results/calibration.md")]
    out: PathBuf,
    /// An earlier run's results.json: a model whose directory, card calibrations
    /// and test sets are unchanged keeps its stored evaluations (the page says
    /// which); every other model is measured.
    #[arg(long)]
    reuse: Option<PathBuf>,
}

pub fn parse_tracked(s: &str) -> Result<(String, f64), String> {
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

/// The calibration inputs of the command line, the models with their ids, and
/// the highway data if a highway model is among them.
pub struct CalibrationSetup {
    inputs: gantrack_studies::eval::calibration::CalibrationInputs,
    models: Vec<(String, PathBuf, gantrack_infer::model::LoadedModel)>,
    highway: Option<gantrack_studies::eval::calibration::HighwaySets>,
}

pub fn calibration_setup(args: &CalibrationDataArgs, level: f64) -> Result<CalibrationSetup> {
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
    let pedestrian = models.iter().find(|(_, _, m)| m.card.system.kind == gantrack_core::systems::pedestrian::KIND);
    let inputs = match pedestrian {
        Some((_, _, model)) => {
            use gantrack_pedestrian::eth_ucy::{SplitData, TrainingScenes, find_data_dir};
            let dir = match &args.eth_ucy_dir {
                Some(d) => d.clone(),
                None => find_data_dir()?,
            };
            let data =
                SplitData::read(&dir, TrainingScenes::All).with_context(|| format!("reading {}", dir.display()))?;
            let scene = gantrack_studies::eval::eth_ucy::scene_of(&model.card)?;
            let sets = gantrack_studies::eval::eth_ucy::calibration_sets(&scene, &data);
            eprintln!(
                "ETH/UCY validation windows: {} fit and {} test pedestrian-windows",
                sets.0.data.len(),
                sets.1.data.len()
            );
            CalibrationInputs { pedestrian: Some(sets), ..inputs }
        }
        None => inputs,
    };
    Ok(CalibrationSetup { inputs, models, highway })
}

pub fn calibrate(args: CalibrationArgs) -> Result<()> {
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

pub fn calibration_report(args: CalibrationReportArgs) -> Result<()> {
    use gantrack_studies::eval::calibration::{
        CalibrationReport, model_sets, report_model, reusable_report, write_report,
    };
    let started = std::time::Instant::now();
    let stored: Option<CalibrationReport> = match &args.reuse {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            Some(serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?)
        }
        None => None,
    };
    let setup = calibration_setup(&args.data, 0.9)?;
    let mut models = Vec::new();
    let mut reused = Vec::new();
    for (id, dir, model) in &setup.models {
        let sets = model_sets(id, model, &setup.inputs, setup.highway.as_ref())?;
        if let Some(old) = stored.as_ref().and_then(|s| reusable_report(s, id, dir, model, &sets, &setup.inputs)) {
            println!("{id:<28} reused from {}", args.reuse.as_deref().unwrap_or(Path::new("-")).display());
            reused.push(id.clone());
            models.push(old);
            continue;
        }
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
    let report =
        CalibrationReport { command: recorded_command(), elapsed_s: started.elapsed().as_secs_f64(), models, reused };
    write_report(&report, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

pub fn example_bar() -> ProgressBar {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} histories  {msg}  [{elapsed} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}
