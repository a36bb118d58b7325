//! `gantrack-train`: the offline trainer. Parses arguments and calls the
//! command modules in `train_cli/`, one per domain.

use anyhow::Result;
use clap::{Parser, Subcommand};

use gantrack_learn::train::selftest::{self, DOUBLE_BACKPROP_FLAG};

use train_cli::calibration::{CalibrationArgs, CalibrationReportArgs, calibrate, calibration_report};
use train_cli::eth_ucy;
use train_cli::highway::{
    HighwayCrossvalArgs, HighwayStudyArgs, HighwayTrainArgs, TrainBaselineArgs, highway_crossval, highway_study,
    highway_train, train_baseline,
};
use train_cli::lotka_volterra::{ExportArgs, LvReportArgs, TrainArgs, export_cmd, lv_report, train};
use train_cli::tracking::{
    TrackingDefaultsArgs, TrackingDefaultsStudyArgs, TrackingStudyArgs, tracking_defaults, tracking_defaults_study,
    tracking_study,
};

#[path = "train_cli/mod.rs"]
mod train_cli;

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

/// Command names follow `<domain>-<verb>` (domains: lv, highway, tracking,
/// calibration, eth-ucy); a renamed command keeps its old name as an alias.
#[derive(Subcommand)]
enum Command {
    /// Train (or resume) a Lotka-Volterra model and optionally export it as a model directory.
    #[command(name = "lv-train", alias = "train", allow_negative_numbers = true)]
    Train(TrainArgs),
    /// Export a Lotka-Volterra run's checkpoint as a model directory.
    #[command(name = "lv-export", alias = "export")]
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
    #[command(name = "tracking-fit", alias = "tracking-defaults")]
    TrackingDefaults(TrackingDefaultsArgs),
    /// Regenerate docs/results/tracking-defaults.md: the service's default path on long scenes.
    TrackingDefaultsStudy(TrackingDefaultsStudyArgs),
    /// Train highway baselines (CAM, GMR, P-MLP, P-LSTM): simulated pre-training, real fine-tuning, export.
    #[command(name = "highway-train-baseline", alias = "train-baseline")]
    TrainBaseline(TrainBaselineArgs),
    /// Regenerate docs/results/highway.md (Table I on real and simulated test cases, Fig. 4, smoothing, calibration).
    HighwayStudy(HighwayStudyArgs),
    /// Regenerate docs/results/highway-crossval.md: the per-fold fine-tuned models
    /// (highway-train --fold K/N) against CAM, pooled over all real windows.
    HighwayCrossval(HighwayCrossvalArgs),
    /// Fit the split-conformal calibration of the predictive spread on validation
    /// data and store it in each model's card (the weights stay untouched).
    #[command(name = "calibration-fit", alias = "calibrate")]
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
