//! What the commands of `gantrack-train` share: training with a progress bar,
//! argument checks, run directories and the recorded command line.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use gantrack_learn::train::job::Snapshot;
use gantrack_learn::train::trainer::{EvalRecord, StepStats, TrainObserver, Trainer};

/// A progress bar with iteration, losses, validation MAE and ETA.
/// With `dry_run`, times five training steps and prints the mean (returns
/// false: nothing was trained); otherwise trains to `iterations` with a
/// progress bar, checkpointing into `run.run_dir` (returns true).
pub fn time_or_train(
    trainer: &mut Trainer,
    train: &gantrack_core::dataset::WindowedDataset,
    validation: &gantrack_core::dataset::WindowedDataset,
    run: &RunArgs,
    iterations: u64,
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
    let mut progress = Progress::new(iterations, trainer.iteration(), run.quiet);
    let result = trainer.run(train, validation, &run.run_dir, &mut progress);
    progress.finish();
    result?;
    Ok(true)
}

struct Progress {
    bar: ProgressBar,
    last_mae: Option<f64>,
}

impl Progress {
    /// Stops the bar where it stands (the training ended or failed).
    pub fn finish(&self) {
        self.bar.finish();
    }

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

pub fn ensure_writable_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create directory {}", dir.display()))?;
    let probe = dir.join(".gantrack-write-probe");
    std::fs::write(&probe, b"").with_context(|| format!("directory {} is not writable", dir.display()))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

/// Where a training run lives and how it reports; the same flags for every
/// training command.
#[derive(Args)]
pub struct RunArgs {
    /// Run directory (checkpoint and evaluation log).
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Continue the run in --run-dir from its checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// No progress bar (for logs).
    #[arg(long)]
    pub quiet: bool,
}

/// What a training command exports when it ends; the same flags for every
/// training command.
#[derive(Args)]
pub struct ExportFlags {
    /// After training, export the model directory here.
    #[arg(long)]
    pub export: Option<PathBuf>,
    /// Which weights to export.
    #[arg(long, value_enum, default_value_t = SnapshotArg::Best)]
    pub snapshot: SnapshotArg,
}

/// Which of a run's weights to export: the best by the validation selection,
/// or the last.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SnapshotArg {
    Best,
    Last,
}

impl From<SnapshotArg> for Snapshot {
    fn from(s: SnapshotArg) -> Self {
        match s {
            SnapshotArg::Best => Snapshot::Best,
            SnapshotArg::Last => Snapshot::Last,
        }
    }
}

pub fn check_training_numbers(gamma: f64, lr: f32) -> Result<()> {
    if !(gamma >= 0.0 && gamma.is_finite()) {
        bail!("--gamma must be a non-negative number, got {gamma}");
    }
    if !(lr > 0.0 && lr.is_finite()) {
        bail!("--lr must be a positive number, got {lr}");
    }
    Ok(())
}

pub fn recorded_command() -> String {
    let args: Vec<String> = std::env::args().skip(1).map(|a| shell_quoted(&a)).collect();
    format!("gantrack-train {}", args.join(" "))
}

/// `arg` as a POSIX shell word: unchanged when it needs no quoting, otherwise in
/// single quotes, so a recorded command line can be pasted back into a shell.
fn shell_quoted(arg: &str) -> String {
    let plain = !arg.is_empty() && arg.chars().all(|c| c.is_ascii_alphanumeric() || "_./=,:+-".contains(c));
    if plain { arg.to_string() } else { format!("'{}'", arg.replace('\'', "'\\''")) }
}
