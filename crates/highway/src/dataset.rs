//! The highway data pipeline: simulated and real six-car scenes as training,
//! validation and test sets.
//!
//! Both sources go through the same steps as in the paper (Section V-B):
//! tracks → EKF + RTS smoothing ([`smooth_recording`]) → six-car scene
//! extraction ([`extract_recording_cases`]) → split → [`to_windowed`].
//!
//! - **Simulated** ([`build_simulated_data`]): runs of the calibrated simulator
//!   ([`SimulatorConfig::default`], sensor noise on), one seed per run. Every
//!   split has its own seed range and its own runs, so no simulated vehicle is in
//!   two splits (split *by simulation run*). A split keeps simulating runs until
//!   its [`LabelQuota`] can be filled and at least [`SimulatedSplitSpec::min_runs`]
//!   ran (or [`SimulatedSplitSpec::max_runs`] is reached) and then draws the quota
//!   per label with a seeded shuffle from all of its runs. The
//!   default quotas are the paper's 2,800 lane-keeping and 320 lane-change cases,
//!   train:test 4:1, lane changes half left and half right, plus a validation
//!   split of one tenth of that size.
//! - **Real** ([`build_real_data`]): the 22 CommonRoad US-101 windows, split by
//!   window into train, validation and test by the checked-in split
//!   ([`PinnedSplit::us101`], [`WindowSplit::PinnedUs101`], the default): the
//!   windows the shipped models were trained, selected and tested on, whatever
//!   today's case cutting gives per window. With [`RealDataConfig::fold`] set,
//!   the test and validation windows are those of one pinned cross-validation
//!   fold instead. [`WindowSplit::Seeded`] draws a split from the per-window case
//!   counts instead ([`split_by_recording`], [`split_fold`]; for recordings
//!   without a pinned split: it moves when case cutting changes), the
//!   validation windows split off the *training* windows, so model selection
//!   never sees a test window.
//!
//! Invariants: a recording (simulation run or real window) contributes to one
//! split only; every windowed set has [`HISTORY_STEPS`]-state windows and
//! `FUTURE_STEPS` examples per case; the same configuration gives the same sets
//! on every run (fixed seeds, fixed iteration orders).

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::commonroad::{CommonRoadError, load_commonroad_csv};
use super::pinned_split::{PinnedSplit, PinnedSplitError, Side, WindowSets};
use gantrack_core::systems::highway::HISTORY_STEPS;

use super::scenes::{
    ExtractionStats, LabelCounts, Manoeuvre, SceneCase, SceneConfig, SceneError, extract_recording_cases,
    split_by_recording, split_fold, to_windowed,
};
use super::simulator::{SimulatorConfig, SimulatorError, simulate};
use super::smoothing::{EkfConfig, SmoothingError, smooth_recording};
use super::track::Recording;
use gantrack_core::dataset::WindowedDataset;

/// The real US-101 windows' CSV, relative to the shared data directory.
pub const REAL_CSV: &str = "ngsim/us101_commonroad_tracks.csv";

/// Where the real US-101 windows are: [`REAL_CSV`] in the shared data
/// directory beside the repository, or under `$GANTRACK_DATA_DIR`
/// (see [`gantrack_core::data_dir::shared_data_path`]).
pub fn default_real_csv() -> PathBuf {
    gantrack_core::data_dir::shared_data_path(REAL_CSV)
}

/// Errors of the data pipeline.
#[derive(Debug, Error)]
pub enum DatasetError {
    /// The simulator rejected its configuration.
    #[error("simulation run with seed {seed}: {source}")]
    Simulation {
        /// Seed of the run.
        seed: u64,
        /// What failed.
        source: SimulatorError,
    },
    /// Smoothing failed on a recording.
    #[error("smoothing {recording}: {source}")]
    Smoothing {
        /// Recording name.
        recording: String,
        /// What failed.
        source: SmoothingError,
    },
    /// Scene extraction or windowing failed.
    #[error(transparent)]
    Scenes(#[from] SceneError),
    /// The real data could not be read.
    #[error(transparent)]
    Real(#[from] CommonRoadError),
    /// The pinned split is unusable or does not fit the recordings.
    #[error(transparent)]
    Split(#[from] PinnedSplitError),
    /// A recording that the pinned split does not name.
    #[error("recording {0} is in no side of the pinned split (another data file? use a seeded split)")]
    UnsplitRecording(String),
    /// A configuration value is unusable.
    #[error("invalid data configuration: {0}")]
    InvalidConfig(String),
}

/// How many cases of each label a split should hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LabelQuota {
    /// Lane-keeping cases.
    pub lane_keeping: usize,
    /// Lane-change-left cases.
    pub lane_change_left: usize,
    /// Lane-change-right cases.
    pub lane_change_right: usize,
}

impl LabelQuota {
    fn of(&self, label: Manoeuvre) -> usize {
        match label {
            Manoeuvre::LaneKeeping => self.lane_keeping,
            Manoeuvre::LaneChangeLeft => self.lane_change_left,
            Manoeuvre::LaneChangeRight => self.lane_change_right,
        }
    }

    /// All cases.
    pub fn total(&self) -> usize {
        self.lane_keeping + self.lane_change_left + self.lane_change_right
    }

    fn is_met_by(&self, counts: &LabelCounts) -> bool {
        counts.lane_keeping >= self.lane_keeping
            && counts.lane_change_left >= self.lane_change_left
            && counts.lane_change_right >= self.lane_change_right
    }
}

/// One split of the simulated data: which runs it may use and what it keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SimulatedSplitSpec {
    /// Seed of the first run; run `i` of the split uses `first_seed + i`.
    pub first_seed: u64,
    /// Fewest runs to simulate, even when fewer would fill the quota: the cases
    /// are drawn from all of them, so the split does not rest on one run's traffic.
    pub min_runs: u64,
    /// Most runs to simulate for this split.
    pub max_runs: u64,
    /// Cases to keep per label.
    pub quota: LabelQuota,
}

/// Configuration of the simulated data sets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimulatedDataConfig {
    /// Simulator settings of every run (the seed is replaced per run).
    pub simulator: SimulatorConfig,
    /// Scene extraction settings.
    pub scenes: SceneConfig,
    /// Training split.
    pub train: SimulatedSplitSpec,
    /// Validation split (model selection during pre-training).
    pub validation: SimulatedSplitSpec,
    /// Test split (reported numbers only).
    pub test: SimulatedSplitSpec,
    /// Seed of the per-label case draws.
    pub selection_seed: u64,
}

impl Default for SimulatedDataConfig {
    /// The paper's scale: 2,800 lane-keeping and 320 lane-change cases split
    /// train:test 4:1 (2,240 + 256 / 560 + 64), lane changes half left and half
    /// right, plus a validation split of 280 + 32. Seed ranges 0.., 10,000..,
    /// 20,000.. keep the splits' runs apart; at least 8 / 2 / 4 runs of 600 s
    /// (one run alone would fill a quota).
    fn default() -> Self {
        let quota =
            |lk, lc_each| LabelQuota { lane_keeping: lk, lane_change_left: lc_each, lane_change_right: lc_each };
        Self {
            simulator: SimulatorConfig::default(),
            scenes: SceneConfig::default(),
            train: SimulatedSplitSpec { first_seed: 0, min_runs: 8, max_runs: 64, quota: quota(2240, 128) },
            validation: SimulatedSplitSpec { first_seed: 10_000, min_runs: 2, max_runs: 16, quota: quota(280, 16) },
            test: SimulatedSplitSpec { first_seed: 20_000, min_runs: 4, max_runs: 32, quota: quota(560, 32) },
            selection_seed: 2019,
        }
    }
}

impl SimulatedDataConfig {
    /// A small configuration for tests and quick checks: short runs on a short
    /// section and small quotas.
    pub fn small(quota_lane_keeping: usize, quota_lane_change_each: usize) -> Self {
        let quota = LabelQuota {
            lane_keeping: quota_lane_keeping,
            lane_change_left: quota_lane_change_each,
            lane_change_right: quota_lane_change_each,
        };
        let simulator =
            SimulatorConfig { section_length_m: 300.0, warmup_s: 60.0, duration_s: 60.0, ..SimulatorConfig::default() };
        Self {
            simulator,
            train: SimulatedSplitSpec { first_seed: 0, min_runs: 2, max_runs: 8, quota },
            validation: SimulatedSplitSpec { first_seed: 10_000, min_runs: 1, max_runs: 8, quota },
            test: SimulatedSplitSpec { first_seed: 20_000, min_runs: 1, max_runs: 8, quota },
            ..Self::default()
        }
    }

    fn validate(&self) -> Result<(), DatasetError> {
        for (name, spec) in [("train", &self.train), ("validation", &self.validation), ("test", &self.test)] {
            if spec.min_runs == 0 || spec.max_runs < spec.min_runs {
                return Err(DatasetError::InvalidConfig(format!("{name}: need 1 <= min_runs <= max_runs")));
            }
            if spec.quota.total() == 0 {
                return Err(DatasetError::InvalidConfig(format!("{name}: the quota is empty")));
            }
        }
        // Runs of different splits must not share a seed.
        let mut ranges = [(0, 0); 3];
        for (range, spec) in ranges.iter_mut().zip([&self.train, &self.validation, &self.test]) {
            let end = spec
                .first_seed
                .checked_add(spec.max_runs)
                .ok_or_else(|| DatasetError::InvalidConfig("first_seed + max_runs overflows".into()))?;
            *range = (spec.first_seed, end);
        }
        for i in 0..ranges.len() {
            for j in i + 1..ranges.len() {
                let (a, b) = (ranges[i], ranges[j]);
                if a.0 < b.1 && b.0 < a.1 {
                    return Err(DatasetError::InvalidConfig("the splits' seed ranges overlap".into()));
                }
            }
        }
        Ok(())
    }
}

/// Configuration of the real data sets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RealDataConfig {
    /// The CommonRoad-derived CSV (the lanelet XML files beside it are used when present).
    pub csv_path: PathBuf,
    /// Scene extraction settings.
    pub scenes: SceneConfig,
    /// Which windows are train, validation and test.
    #[serde(default)]
    pub split: WindowSplit,
    /// When set, the test windows are this cross-validation fold instead (and
    /// the validation windows that fold's).
    #[serde(default)]
    pub fold: Option<CrossValidationFold>,
}

/// How the real windows are split.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WindowSplit {
    /// The checked-in US-101 split and folds ([`PinnedSplit::us101`]): the
    /// windows the shipped and study models were trained on. Every recording
    /// must be named in it.
    #[default]
    PinnedUs101,
    /// Drawn from the per-window case counts with seeded shuffles; moves when
    /// case cutting changes, so never for models already trained.
    Seeded(SeededSplit),
}

/// The seeded split's shares and seeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeededSplit {
    /// Share of cases whose windows go to the test split.
    pub test_fraction: f64,
    /// Seed of the train/test split (and of the folds).
    pub split_seed: u64,
    /// Share of the training cases whose windows become the validation split.
    pub validation_fraction: f64,
    /// Seed of the validation split (drawn from the training windows only).
    pub validation_seed: u64,
}

impl Default for SeededSplit {
    /// The settings the pinned US-101 split was once drawn with.
    fn default() -> Self {
        Self { test_fraction: 0.2, split_seed: 2019, validation_fraction: 0.2, validation_seed: 2020 }
    }
}

impl WindowSplit {
    /// How the split is named in data descriptions and reports.
    pub fn label(&self) -> String {
        match self {
            Self::PinnedUs101 => "pinned split us101 (crates/highway/splits/us101.json)".into(),
            Self::Seeded(s) => format!("split seeds {}/{}", s.split_seed, s.validation_seed),
        }
    }
}

/// One fold of a cross-validation by window over the real data (see
/// [`crate::scenes::fold_recordings`]); defined in core, since model cards
/// record it.
pub use gantrack_core::model::CrossValidationFold;

impl Default for RealDataConfig {
    fn default() -> Self {
        Self { csv_path: default_real_csv(), scenes: SceneConfig::default(), split: WindowSplit::default(), fold: None }
    }
}

impl RealDataConfig {
    /// The default configuration reading `csv_path`.
    pub fn with_csv(csv_path: impl AsRef<Path>) -> Self {
        Self { csv_path: csv_path.as_ref().to_path_buf(), ..Self::default() }
    }
}

/// Cases of the three splits and where they came from.
#[derive(Debug, Clone, Default)]
pub struct CaseSplits {
    /// Training cases.
    pub train: Vec<SceneCase>,
    /// Validation cases (model selection, early stopping).
    pub validation: Vec<SceneCase>,
    /// Test cases (reporting only).
    pub test: Vec<SceneCase>,
    /// Recordings (runs or windows) of the training cases, sorted.
    pub train_recordings: Vec<String>,
    /// Recordings of the validation cases, sorted.
    pub validation_recordings: Vec<String>,
    /// Recordings of the test cases, sorted.
    pub test_recordings: Vec<String>,
}

impl CaseSplits {
    /// The recordings of each side, as a model card records them.
    pub fn windows(&self) -> gantrack_core::model::DataWindows {
        gantrack_core::model::DataWindows {
            train: self.train_recordings.clone(),
            validation: self.validation_recordings.clone(),
            test: self.test_recordings.clone(),
        }
    }

    /// Label counts `(train, validation, test)`.
    pub fn counts(&self) -> (LabelCounts, LabelCounts, LabelCounts) {
        (LabelCounts::of(&self.train), LabelCounts::of(&self.validation), LabelCounts::of(&self.test))
    }
}

/// What one split's construction looked at.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SplitReport {
    /// Recordings used.
    pub recordings: Vec<String>,
    /// Label counts of every accepted case of those recordings (before the quota draw).
    pub available: LabelCounts,
    /// Label counts kept.
    pub kept: LabelCounts,
    /// Extraction statistics summed over the recordings.
    pub extraction: ExtractionStats,
    /// Tracks in those recordings.
    pub tracks: usize,
    /// Mainline exposure of those recordings, vehicle-hours.
    pub vehicle_hours: f64,
    /// False when a quota could not be filled within `max_runs` (simulated data only).
    pub quota_met: bool,
}

/// One data source (simulated or real) as cases and windowed sets.
#[derive(Debug, Clone)]
pub struct SourceData {
    /// The cases (for evaluation and figures).
    pub cases: CaseSplits,
    /// Training examples.
    pub train: WindowedDataset,
    /// Validation examples.
    pub validation: WindowedDataset,
    /// Test examples.
    pub test: WindowedDataset,
    /// How each split was built: `[train, validation, test]`.
    pub reports: [SplitReport; 3],
    /// One-line provenance, for model cards.
    pub description: String,
    /// The cross-validation fold whose windows are the test set, when the
    /// split is one (recorded as a typed field on the cards of its models).
    pub fold: Option<CrossValidationFold>,
}

/// The simulated and the real sets together.
#[derive(Debug, Clone)]
pub struct HighwayData {
    /// Simulated scenes (pre-training, simulated test set).
    pub simulated: SourceData,
    /// Real US-101 scenes (fine-tuning, real test set).
    pub real: SourceData,
}

/// Builds the simulated and the real data sets.
pub fn build_highway_data(simulated: &SimulatedDataConfig, real: &RealDataConfig) -> Result<HighwayData, DatasetError> {
    Ok(HighwayData { simulated: build_simulated_data(simulated)?, real: build_real_data(real)? })
}

/// Smooths every track of a recording with the default EKF.
fn smoothed(recording: &Recording) -> Result<Recording, DatasetError> {
    smooth_recording(recording, &EkfConfig::default())
        .map_err(|source| DatasetError::Smoothing { recording: recording.name.clone(), source })
}

/// Windowed sets of a case split.
fn windowed(cases: &CaseSplits) -> Result<[WindowedDataset; 3], DatasetError> {
    Ok([
        to_windowed(&cases.train, HISTORY_STEPS)?,
        to_windowed(&cases.validation, HISTORY_STEPS)?,
        to_windowed(&cases.test, HISTORY_STEPS)?,
    ])
}

/// Keeps at most `quota` cases per label, drawn by a seeded shuffle; the kept
/// cases are returned in their original order.
fn draw_quota(cases: Vec<SceneCase>, quota: &LabelQuota, seed: u64) -> Vec<SceneCase> {
    let mut order: Vec<usize> = (0..cases.len()).collect();
    order.shuffle(&mut StdRng::seed_from_u64(seed));
    let mut taken = LabelCounts::default();
    let mut keep = vec![false; cases.len()];
    for i in order {
        let label = cases[i].label;
        let count = match label {
            Manoeuvre::LaneKeeping => &mut taken.lane_keeping,
            Manoeuvre::LaneChangeLeft => &mut taken.lane_change_left,
            Manoeuvre::LaneChangeRight => &mut taken.lane_change_right,
        };
        if *count < quota.of(label) {
            *count += 1;
            keep[i] = true;
        }
    }
    cases.into_iter().zip(keep).filter_map(|(c, k)| k.then_some(c)).collect()
}

/// Simulates, smooths and extracts the runs of one split until its quota can be
/// met, then draws the quota.
fn simulated_split(
    config: &SimulatedDataConfig,
    spec: &SimulatedSplitSpec,
    selection_seed: u64,
) -> Result<(Vec<SceneCase>, SplitReport), DatasetError> {
    let mut report = SplitReport::default();
    let mut pool: Vec<SceneCase> = Vec::new();
    for run in 0..spec.max_runs {
        let seed = spec.first_seed + run;
        let sim_config = SimulatorConfig { seed, ..config.simulator.clone() };
        let output = simulate(&sim_config).map_err(|source| DatasetError::Simulation { seed, source })?;
        let recording = smoothed(&output.recording)?;
        let (cases, stats) = extract_recording_cases(&recording, &config.scenes)?;
        report.extraction.merge(&stats);
        report.recordings.push(recording.name.clone());
        report.tracks += recording.tracks.len();
        report.vehicle_hours += recording.vehicle_hours();
        let counts = LabelCounts::of(&cases);
        report.available.lane_keeping += counts.lane_keeping;
        report.available.lane_change_left += counts.lane_change_left;
        report.available.lane_change_right += counts.lane_change_right;
        // A run never needs to contribute more than the whole quota of a label,
        // so thin each run right away (bounds memory on long runs).
        pool.extend(draw_quota(cases, &spec.quota, selection_seed ^ seed));
        if spec.quota.is_met_by(&report.available) {
            report.quota_met = true;
            if run + 1 >= spec.min_runs {
                break;
            }
        }
    }
    let kept = draw_quota(pool, &spec.quota, selection_seed);
    report.kept = LabelCounts::of(&kept);
    report.recordings.sort();
    Ok((kept, report))
}

/// Builds the simulated sets (see the module docs).
pub fn build_simulated_data(config: &SimulatedDataConfig) -> Result<SourceData, DatasetError> {
    config.validate()?;
    let (train, train_report) = simulated_split(config, &config.train, config.selection_seed)?;
    let (validation, validation_report) = simulated_split(config, &config.validation, config.selection_seed ^ 1)?;
    let (test, test_report) = simulated_split(config, &config.test, config.selection_seed ^ 2)?;
    let cases = CaseSplits {
        train_recordings: train_report.recordings.clone(),
        validation_recordings: validation_report.recordings.clone(),
        test_recordings: test_report.recordings.clone(),
        train,
        validation,
        test,
    };
    let [train, validation, test] = windowed(&cases)?;
    let (tr, va, te) = cases.counts();
    let description = format!(
        "simulated US-101-like traffic (IDM + MOBIL, calibrated defaults, sensor noise, EKF-smoothed), {} + {} + {} runs of {:.0} s; cases LK/LCL/LCR train {}/{}/{}, validation {}/{}/{}, test {}/{}/{}",
        cases.train_recordings.len(),
        cases.validation_recordings.len(),
        cases.test_recordings.len(),
        config.simulator.duration_s,
        tr.lane_keeping,
        tr.lane_change_left,
        tr.lane_change_right,
        va.lane_keeping,
        va.lane_change_left,
        va.lane_change_right,
        te.lane_keeping,
        te.lane_change_left,
        te.lane_change_right,
    );
    Ok(SourceData {
        cases,
        train,
        validation,
        test,
        reports: [train_report, validation_report, test_report],
        description,
        fold: None,
    })
}

/// Report of the cases of some recordings.
fn real_report(recordings: &[Recording], names: &[String], cases: &[SceneCase]) -> SplitReport {
    let chosen: Vec<&Recording> = recordings.iter().filter(|r| names.binary_search(&r.name).is_ok()).collect();
    SplitReport {
        recordings: names.to_vec(),
        available: LabelCounts::of(cases),
        kept: LabelCounts::of(cases),
        extraction: ExtractionStats::default(),
        tracks: chosen.iter().map(|r| r.tracks.len()).sum(),
        vehicle_hours: chosen.iter().map(|r| r.vehicle_hours()).sum(),
        quota_met: true,
    }
}

/// Builds the real sets from recordings already loaded (see the module docs).
/// Windows without any case are listed in no split.
pub fn real_data_from_recordings(
    recordings: &[Recording],
    config: &RealDataConfig,
) -> Result<SourceData, DatasetError> {
    if let WindowSplit::Seeded(seeded) = &config.split {
        for (name, v) in [("test_fraction", seeded.test_fraction), ("validation_fraction", seeded.validation_fraction)]
        {
            if !(v.is_finite() && v > 0.0 && v < 1.0) {
                return Err(DatasetError::InvalidConfig(format!("{name} must be in (0, 1), got {v}")));
            }
        }
    }
    let mut smoothed_recordings = Vec::with_capacity(recordings.len());
    let mut all = Vec::new();
    let mut extraction = ExtractionStats::default();
    for recording in recordings {
        let recording = smoothed(recording)?;
        let (cases, stats) = extract_recording_cases(&recording, &config.scenes)?;
        extraction.merge(&stats);
        all.extend(cases);
        smoothed_recordings.push(recording);
    }
    let cases = match config.split {
        WindowSplit::PinnedUs101 => {
            let sets = PinnedSplit::us101()?.sets(config.fold)?;
            pinned_case_splits(recordings, all, &sets)?
        }
        WindowSplit::Seeded(seeded) => seeded_case_splits(all, &seeded, config.fold)?,
    };
    let mut reports = [
        real_report(&smoothed_recordings, &cases.train_recordings, &cases.train),
        real_report(&smoothed_recordings, &cases.validation_recordings, &cases.validation),
        real_report(&smoothed_recordings, &cases.test_recordings, &cases.test),
    ];
    // Extraction statistics are per source here: the whole set in the train report.
    reports[0].extraction = extraction;
    let [train, validation, test] = windowed(&cases)?;
    let (tr, va, te) = cases.counts();
    let mut description = format!(
        "real NGSIM US-101 (CommonRoad windows, EKF-smoothed), split by window: train {} windows (LK/LCL/LCR {}/{}/{}), validation {} windows from the training windows ({}/{}/{}), test {} windows ({}/{}/{}); {}",
        cases.train_recordings.len(),
        tr.lane_keeping,
        tr.lane_change_left,
        tr.lane_change_right,
        cases.validation_recordings.len(),
        va.lane_keeping,
        va.lane_change_left,
        va.lane_change_right,
        cases.test_recordings.len(),
        te.lane_keeping,
        te.lane_change_left,
        te.lane_change_right,
        config.split.label(),
    );
    if let Some(fold) = config.fold {
        description.push_str(&format!("; test windows = cross-validation fold {fold}"));
    }
    Ok(SourceData { cases, train, validation, test, reports, description, fold: config.fold })
}

/// The cases on each side of a pinned split. Every recording must be in the
/// split; windows without a case are listed on no side.
fn pinned_case_splits(
    recordings: &[Recording],
    cases: Vec<SceneCase>,
    sets: &WindowSets,
) -> Result<CaseSplits, DatasetError> {
    if let Some(unknown) = recordings.iter().find(|r| sets.side_of(&r.name).is_none()) {
        return Err(DatasetError::UnsplitRecording(unknown.name.clone()));
    }
    let mut out = CaseSplits::default();
    for case in cases {
        let (side, names) = match sets.side_of(&case.recording) {
            Some(Side::Train) => (&mut out.train, &mut out.train_recordings),
            Some(Side::Validation) => (&mut out.validation, &mut out.validation_recordings),
            Some(Side::Test) => (&mut out.test, &mut out.test_recordings),
            None => return Err(DatasetError::UnsplitRecording(case.recording)),
        };
        if names.last() != Some(&case.recording) {
            names.push(case.recording.clone());
        }
        side.push(case);
    }
    for names in [&mut out.train_recordings, &mut out.validation_recordings, &mut out.test_recordings] {
        names.sort();
        names.dedup();
    }
    Ok(out)
}

/// The cases on each side of a split drawn from the case counts.
fn seeded_case_splits(
    all: Vec<SceneCase>,
    seeded: &SeededSplit,
    fold: Option<CrossValidationFold>,
) -> Result<CaseSplits, DatasetError> {
    let outer = match fold {
        Some(fold) => split_fold(all, fold.folds, fold.index, seeded.split_seed)?,
        None => split_by_recording(all, seeded.test_fraction, seeded.split_seed)?,
    };
    let inner = split_by_recording(outer.train, seeded.validation_fraction, seeded.validation_seed)?;
    Ok(CaseSplits {
        train: inner.train,
        validation: inner.test,
        test: outer.test,
        train_recordings: inner.train_recordings,
        validation_recordings: inner.test_recordings,
        test_recordings: outer.test_recordings,
    })
}

/// Loads the real windows from `config.csv_path` and builds the real sets.
pub fn build_real_data(config: &RealDataConfig) -> Result<SourceData, DatasetError> {
    let recordings = load_commonroad_csv(&config.csv_path)?;
    real_data_from_recordings(&recordings, config)
}

/// A markdown table of the label counts of a source's splits: kept cases, and
/// the accepted cases of the split's recordings they were drawn from.
pub fn label_table(data: &SourceData) -> String {
    let mut out = String::from(
        "| split | recordings | tracks | lane keeping | lane change left | lane change right | windowed examples | available LK / LCL / LCR |\n|---|---|---|---|---|---|---|---|\n",
    );
    let sets = [("train", &data.train), ("validation", &data.validation), ("test", &data.test)];
    for ((name, set), report) in sets.iter().zip(&data.reports) {
        let (k, a) = (report.kept, report.available);
        out.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} / {} / {} |\n",
            report.recordings.len(),
            report.tracks,
            k.lane_keeping,
            k.lane_change_left,
            k.lane_change_right,
            set.len(),
            a.lane_keeping,
            a.lane_change_left,
            a.lane_change_right,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::highway::{CASE_STEPS, FUTURE_STEPS, STATE_DIM};

    fn disjoint(a: &[String], b: &[String]) -> bool {
        a.iter().all(|x| !b.contains(x))
    }

    #[test]
    fn simulated_splits_use_disjoint_runs_and_respect_quotas() {
        let config = SimulatedDataConfig::small(40, 2);
        let data = build_simulated_data(&config).unwrap();
        let c = &data.cases;
        assert!(disjoint(&c.train_recordings, &c.validation_recordings));
        assert!(disjoint(&c.train_recordings, &c.test_recordings));
        assert!(disjoint(&c.validation_recordings, &c.test_recordings));
        assert!(c.train_recordings.len() >= 2, "min_runs is respected");
        for (cases, names) in
            [(&c.train, &c.train_recordings), (&c.validation, &c.validation_recordings), (&c.test, &c.test_recordings)]
        {
            assert!(cases.iter().all(|case| names.contains(&case.recording)));
            let counts = LabelCounts::of(cases);
            assert!(counts.lane_keeping <= 40 && counts.lane_change_left <= 2 && counts.lane_change_right <= 2);
            assert!(counts.lane_keeping > 0);
        }
        assert_eq!(data.train.len(), c.train.len() * FUTURE_STEPS);
        assert_eq!(data.train.history_len, HISTORY_STEPS);
        assert_eq!(data.train.state_dim, STATE_DIM);
        // Deterministic: the same configuration gives the same cases.
        let again = build_simulated_data(&config).unwrap();
        assert_eq!(again.train.histories, data.train.histories);
        assert_eq!(again.test.actions, data.test.actions);
    }

    #[test]
    fn quota_draw_keeps_at_most_the_quota_in_order() {
        let config = SimulatedDataConfig::small(1000, 1000);
        let recording = simulate(&SimulatorConfig { seed: 3, ..config.simulator.clone() }).unwrap().recording;
        let (cases, _) = extract_recording_cases(&smoothed(&recording).unwrap(), &config.scenes).unwrap();
        let all = LabelCounts::of(&cases);
        assert!(all.lane_keeping > 10, "{all:?}");
        let quota = LabelQuota { lane_keeping: 10, lane_change_left: 0, lane_change_right: 1 };
        let kept = draw_quota(cases.clone(), &quota, 7);
        let k = LabelCounts::of(&kept);
        assert_eq!(k.lane_keeping, 10);
        assert_eq!(k.lane_change_left, 0);
        assert_eq!(k.lane_change_right, all.lane_change_right.min(1));
        // Original order is preserved: kept cases appear in `cases` in the same sequence.
        let key = |c: &SceneCase| (c.centre_vehicle_id, c.start_frame);
        let positions: Vec<usize> = kept.iter().map(|k| cases.iter().position(|c| key(c) == key(k)).unwrap()).collect();
        assert!(positions.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn overlapping_seed_ranges_are_rejected() {
        let mut config = SimulatedDataConfig::small(1, 1);
        config.validation.first_seed = 5;
        assert!(matches!(build_simulated_data(&config), Err(DatasetError::InvalidConfig(_))));
        let mut config = SimulatedDataConfig::small(1, 1);
        config.test.min_runs = 0;
        assert!(matches!(build_simulated_data(&config), Err(DatasetError::InvalidConfig(_))));
    }

    #[test]
    fn real_data_is_split_by_window_and_validation_comes_from_training_windows() {
        if gantrack_core::data_dir::require_or_skip(&default_real_csv(), "the real US-101 windows").is_none() {
            return;
        }
        let data = build_real_data(&RealDataConfig::default()).unwrap();
        let c = &data.cases;
        assert!(disjoint(&c.train_recordings, &c.test_recordings));
        assert!(disjoint(&c.validation_recordings, &c.test_recordings));
        assert!(disjoint(&c.validation_recordings, &c.train_recordings));
        assert!(!c.validation.is_empty() && !c.test.is_empty());
        // Every test case's window is a test window, and no other split has one.
        assert!(c.test.iter().all(|case| c.test_recordings.contains(&case.recording)));
        assert!(c.train.iter().chain(&c.validation).all(|case| !c.test_recordings.contains(&case.recording)));
        let (tr, va, te) = c.counts();
        let total = tr.total() + va.total() + te.total();
        let test_share = te.total() as f64 / total as f64;
        assert!((0.1..0.3).contains(&test_share), "test share {test_share}");
        assert!(tr.lane_changes() > 0 && te.lane_changes() > 0);
        assert_eq!(data.test.len(), c.test.len() * FUTURE_STEPS);
        assert!(c.test.iter().all(|case| case.states.len() == CASE_STEPS * STATE_DIM));
        assert!(label_table(&data).contains("| test |"));
    }

    #[test]
    fn the_pinned_split_names_every_real_window_and_is_what_the_pipeline_uses() {
        let Some(path) = gantrack_core::data_dir::require_or_skip(&default_real_csv(), "the real US-101 windows")
        else {
            return;
        };
        let recordings = load_commonroad_csv(&path).unwrap();
        let mut names: Vec<String> = recordings.iter().map(|r| r.name.clone()).collect();
        names.sort();
        let pinned = PinnedSplit::us101().unwrap();
        assert_eq!(names, pinned.windows(), "the pinned split names exactly the 22 windows of the data");
        let sets = pinned.sets(None).unwrap();
        let data = real_data_from_recordings(&recordings, &RealDataConfig::default()).unwrap();
        let c = &data.cases;
        // Each side's windows (those with a case) are the pinned side's windows:
        // USA_US101-22, a training window of the shipped models, is never tested.
        assert!(c.test_recordings.iter().all(|w| sets.test.contains(w)), "{:?}", c.test_recordings);
        assert!(c.validation_recordings.iter().all(|w| sets.validation.contains(w)));
        assert!(c.train_recordings.iter().all(|w| sets.train.contains(w)));
        assert!(!c.test_recordings.contains(&"USA_US101-22_1_T-1".to_string()));
        assert_eq!(c.test_recordings.len(), 6, "every pinned test window still has cases");
        // A recording the split does not name is refused, not silently put on a side.
        let mut extra = recordings[0].clone();
        extra.name = "elsewhere".into();
        let err = real_data_from_recordings(&[extra], &RealDataConfig::default()).unwrap_err();
        assert!(matches!(err, DatasetError::UnsplitRecording(ref n) if n == "elsewhere"), "{err}");
    }

    #[test]
    fn cross_validation_folds_parse_one_based_and_test_every_real_window_once() {
        let fold: CrossValidationFold = "2/5".parse().unwrap();
        assert_eq!(fold, CrossValidationFold { index: 1, folds: 5 });
        assert_eq!(fold.to_string(), "2/5");
        for bad in ["0/5", "6/5", "1/1", "5", "a/5", "1/"] {
            assert!(bad.parse::<CrossValidationFold>().is_err(), "{bad}");
        }
        let Some(path) = gantrack_core::data_dir::require_or_skip(&default_real_csv(), "the real US-101 windows")
        else {
            return;
        };
        let recordings = load_commonroad_csv(&path).unwrap();
        let mut tested: Vec<String> = Vec::new();
        let mut test_cases = 0;
        let mut all_cases = None;
        for index in 0..5 {
            let config = RealDataConfig { fold: Some(CrossValidationFold { index, folds: 5 }), ..Default::default() };
            let data = real_data_from_recordings(&recordings, &config).unwrap();
            let c = &data.cases;
            assert!(disjoint(&c.train_recordings, &c.test_recordings));
            assert!(disjoint(&c.validation_recordings, &c.test_recordings));
            assert!(!c.validation.is_empty() && !c.test.is_empty() && !c.train.is_empty());
            assert!(data.description.contains(&format!("fold {}/5", index + 1)));
            let (tr, va, te) = c.counts();
            let total = tr.total() + va.total() + te.total();
            assert_eq!(*all_cases.get_or_insert(total), total, "every fold sees the same cases");
            test_cases += te.total();
            tested.extend(c.test_recordings.iter().cloned());
        }
        assert_eq!(Some(test_cases), all_cases, "every case is tested exactly once");
        let before = tested.len();
        tested.sort();
        tested.dedup();
        assert_eq!(tested.len(), before, "a window tested twice");
    }

    #[test]
    fn invalid_real_fractions_are_rejected() {
        let seeded = SeededSplit { validation_fraction: 1.0, ..SeededSplit::default() };
        let config = RealDataConfig { split: WindowSplit::Seeded(seeded), ..RealDataConfig::default() };
        assert!(matches!(real_data_from_recordings(&[], &config), Err(DatasetError::InvalidConfig(_))));
    }
}
