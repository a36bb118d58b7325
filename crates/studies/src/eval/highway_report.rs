//! The highway study (paper Section V): builds the data, scores every model on
//! the real and the simulated test cases ([`super::highway`]), draws Fig. 4,
//! the smoothing figure and the training curves, tabulates the simulator's
//! calibration, and writes `docs/results/highway.md` with figures in a sibling
//! `highway/` directory.
//!
//! Only test cases are scored; models were selected on validation sets that
//! never include a test window or a test simulation run.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::SeedableRng;
use rand::rngs::StdRng;

use super::highway::{
    CaseGroup, DEFAULT_BOOTSTRAP_RESAMPLES, FEW_RECORDINGS, HORIZONS_S, HighwayEvalError, INTERVAL_LEVEL, ModelScores,
    ScoringSettings, beats, case_clusters, horizon_table, min_ade_table, one_step_scores, paired_case_differences,
    sample_futures, score_model, subsample_lane_keeping, summarize_differences, table_one,
};
use super::lotka_volterra::read_eval_log;
use crate::plot::{self, CarMarker, FanOptions, FanPanel, Figure, LinePlotOptions, PlotError, Series};
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::highway::{CURRENT_STEP, HighwayScene, NOMINAL_LANE_WIDTH_M};
use gantrack_highway::calibration::{CalibrationOptions, comparison_table, traffic_statistics};
use gantrack_highway::commonroad::load_commonroad_csv;
use gantrack_highway::dataset::{
    DatasetError, RealDataConfig, SimulatedDataConfig, SourceData, build_simulated_data, label_table,
    real_data_from_recordings,
};
use gantrack_highway::scenes::{Manoeuvre, SceneCase, ScenePositions};
use gantrack_highway::simulator::{SimulatorConfig, simulate};
use gantrack_highway::smoothing::{EkfConfig, SmoothingError, track_figure_data};
use gantrack_highway::track::Recording;
use gantrack_infer::rollout::ActionSampler;
use gantrack_learn::train::trainer::mix_seed;

/// Errors of the study.
#[derive(Debug, thiserror::Error)]
pub enum HighwayStudyError {
    /// Inputs that cannot make a report.
    #[error("{0}")]
    Invalid(String),
    /// Building the data failed.
    #[error(transparent)]
    Data(#[from] DatasetError),
    /// Scoring failed.
    #[error(transparent)]
    Eval(#[from] HighwayEvalError),
    /// A figure failed.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// Smoothing (for the figure) failed.
    #[error(transparent)]
    Smoothing(#[from] SmoothingError),
    /// Reading a run log failed.
    #[error(transparent)]
    Log(#[from] super::lotka_volterra::StudyError),
    /// Writing the report failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> HighwayStudyError + '_ {
    move |source| HighwayStudyError::Io { path: path.display().to_string(), source }
}

/// A model column of the tables: a name, one sampler for all seeds or one per
/// seed, and a line describing where it came from.
pub struct StudyModel {
    /// Column name.
    pub name: String,
    /// Samplers (1, or one per evaluation seed).
    pub samplers: Vec<Box<dyn ActionSampler>>,
    /// Provenance for the report.
    pub description: String,
}

/// A training run whose validation curve goes into the report.
#[derive(Debug, Clone)]
pub struct TrainingCurve {
    /// Legend label.
    pub label: String,
    /// Run directory holding `eval.jsonl`.
    pub run_dir: PathBuf,
}

/// Everything the study needs.
pub struct StudyInputs {
    /// Models in column order; the first is the proposed model, compared with
    /// the one named [`StudyInputs::reference`] in the verdict lines.
    pub models: Vec<StudyModel>,
    /// Name of the CAM column (the "must beat" reference).
    pub reference: String,
    /// Real data configuration.
    pub real: RealDataConfig,
    /// Simulated data configuration.
    pub simulated: SimulatedDataConfig,
    /// Lane-keeping cases of the simulated test set to score (evenly spaced
    /// subset; lane changes are all scored), bounding the run time.
    pub simulated_test_lane_keeping: usize,
    /// Sampling and scoring.
    pub scoring: ScoringSettings,
    /// Evaluation seeds.
    pub seeds: Vec<u64>,
    /// Sampled trajectories drawn per Fig. 4 panel.
    pub fan_samples: usize,
    /// Training runs whose validation curves are drawn.
    pub curves: Vec<TrainingCurve>,
    /// Free-form lines for the "what was run" section (training commands, times).
    pub provenance: Vec<String>,
    /// Score the validation splits instead of the test splits (for choosing
    /// training settings without looking at test data); the report says so.
    pub on_validation: bool,
    /// Output markdown path; figures go to a sibling directory `highway/`.
    pub out: PathBuf,
}

/// Scores all models on some cases.
fn score_all(
    inputs: &StudyInputs,
    system: &dyn DynamicSystem,
    cases: &[SceneCase],
    what: &str,
    timings: &mut Vec<String>,
) -> Result<Vec<ModelScores>, HighwayStudyError> {
    let mut out = Vec::with_capacity(inputs.models.len());
    for model in &inputs.models {
        let started = Instant::now();
        let samplers: Vec<&dyn ActionSampler> = model.samplers.iter().map(|b| b.as_ref()).collect();
        out.push(score_model(&model.name, &samplers, system, cases, &inputs.scoring, &inputs.seeds)?);
        timings.push(format!(
            "{} on {what}: {} cases x {} seeds in {:.1} s",
            model.name,
            cases.len(),
            inputs.seeds.len(),
            started.elapsed().as_secs_f64()
        ));
    }
    Ok(out)
}

fn centre_trajectory(positions: &[ScenePositions]) -> Vec<(f64, f64)> {
    positions.iter().map(|p| (p.centre.s_m, p.centre.d_m)).collect()
}

/// Fig. 4 panels of the given cases with the proposed model's sampled fans.
fn fan_panels(
    sampler: &dyn ActionSampler,
    system: &dyn DynamicSystem,
    cases: &[&SceneCase],
    samples: usize,
    seed: u64,
) -> Result<Vec<FanPanel>, HighwayStudyError> {
    let owned: Vec<SceneCase> = cases.iter().map(|c| (*c).clone()).collect();
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, 0x4649_4734));
    let futures = sample_futures(sampler, system, &owned, samples, &mut rng)?;
    let mut panels = Vec::with_capacity(cases.len());
    for (case, f) in owned.iter().zip(&futures) {
        let now = case.positions[CURRENT_STEP];
        let start = (now.centre.s_m, now.centre.d_m);
        let samples = f.samples.iter().map(|s| std::iter::once(start).chain(centre_trajectory(s)).collect()).collect();
        let w = f64::from(NOMINAL_LANE_WIDTH_M);
        let c = case.lane_centre_d_m;
        let direction = match case.label {
            Manoeuvre::LaneKeeping => "lane keeping",
            Manoeuvre::LaneChangeLeft => "lane change left",
            Manoeuvre::LaneChangeRight => "lane change right",
        };
        panels.push(FanPanel {
            title: format!("{direction}: {} car {}", case.recording, case.centre_vehicle_id),
            history: centre_trajectory(&case.positions[..=CURRENT_STEP]),
            truth: centre_trajectory(&case.positions[CURRENT_STEP..]),
            samples,
            lane_boundaries: vec![c - 1.5 * w, c - 0.5 * w, c + 0.5 * w, c + 1.5 * w],
            other_cars: now
                .surrounding
                .iter()
                .flatten()
                .map(|p| CarMarker { s: p.s_m, d: p.d_m, length: 4.6, width: 1.85 })
                .collect(),
        });
    }
    Ok(panels)
}

fn fan_figure(path: &Path, title: &str, panels: &[FanPanel]) -> Result<(), HighwayStudyError> {
    let rows = panels.len().div_ceil(3).max(1) as u32;
    let figure =
        Figure::new(title, "s (m, along the road)", "d (m, from the left edge)").with_size(1300, 120 + 300 * rows);
    let options = FanOptions { columns: 3, flip_lateral: true, ..FanOptions::default() };
    plot::trajectory_fan(path, &figure, panels, &options)?;
    Ok(())
}

/// The smoothing figures of one track: speed and lateral position, raw against smoothed.
fn smoothing_figures(
    dir: &Path,
    prefix: &str,
    source: &str,
    recording: &Recording,
    vehicle: usize,
) -> Result<Vec<String>, HighwayStudyError> {
    let track = &recording.tracks[vehicle];
    let data = track_figure_data(track, recording.sample_period_s, &EkfConfig::default())?;
    let t0 = data.time_s.first().copied().unwrap_or(0.0);
    let time: Vec<f64> = data.time_s.iter().map(|t| t - t0).collect();
    let pairs = |v: &[f64]| time.iter().copied().zip(v.iter().copied()).collect::<Vec<_>>();
    let optional = |v: &[Option<f64>]| time.iter().zip(v).filter_map(|(t, x)| x.map(|x| (*t, x))).collect::<Vec<_>>();
    let raw_speed: Vec<Option<f64>> = data.raw_speed_mps.clone();
    let speed = [
        Series::new("measured speed", optional(&raw_speed)),
        Series::new("finite difference of measured s", optional(&data.finite_difference_speed_mps)),
        Series::new("EKF + RTS smoothed", pairs(&data.smoothed_speed_mps)),
    ];
    let lateral =
        [Series::new("measured d", pairs(&data.raw_d_m)), Series::new("EKF + RTS smoothed", pairs(&data.smoothed_d_m))];
    let accel = [
        Series::new("measured acceleration", optional(&data.raw_accel_mps2)),
        Series::new("second difference of measured s", optional(&data.finite_difference_accel_mps2)),
        Series::new("EKF + RTS smoothed", pairs(&data.smoothed_accel_mps2)),
    ];
    let mut files = Vec::new();
    for (name, series, y) in [
        ("speed", &speed[..], "speed (m/s)"),
        ("lateral", &lateral[..], "d (m)"),
        ("accel", &accel[..], "acceleration (m/s²)"),
    ] {
        let file = format!("{prefix}-{name}.svg");
        let title = format!("{source}, vehicle {}: {name}, raw vs smoothed", data.vehicle_id);
        plot::line_plot(dir.join(&file), &Figure::new(title, "time (s)", y), series, &LinePlotOptions::default())?;
        files.push(file);
    }
    Ok(files)
}

/// Up to `n` cases of `label` for Fig. 4, one per centre vehicle (in order of
/// first appearance): of a vehicle's cases, the one whose lane crossing is
/// closest to 2.4 s into the prediction, so the fan shows the manoeuvre.
fn figure_cases(cases: &[SceneCase], label: Manoeuvre, n: usize) -> Vec<SceneCase> {
    let target = CURRENT_STEP + 12;
    let distance = |c: &SceneCase| c.lane_change_step.map_or(usize::MAX, |k| k.abs_diff(target));
    let mut chosen: Vec<&SceneCase> = Vec::new();
    for case in cases.iter().filter(|c| c.label == label) {
        let same = |c: &&SceneCase| c.recording == case.recording && c.centre_vehicle_id == case.centre_vehicle_id;
        match chosen.iter().position(same) {
            Some(i) if distance(case) < distance(chosen[i]) => chosen[i] = case,
            Some(_) => {}
            None if chosen.len() < n => chosen.push(case),
            None => {}
        }
    }
    chosen.into_iter().cloned().collect()
}

/// Index of the longest track of a recording with a debounced lane change
/// (or the longest track when none changes lane).
fn figure_track(recording: &Recording) -> Option<usize> {
    let changes = |i: usize| !recording.tracks[i].lane_changes(5, 1..=5).is_empty();
    let by_length = |i: &usize| recording.tracks[*i].points.len();
    (0..recording.tracks.len())
        .filter(|&i| changes(i))
        .max_by_key(by_length)
        .or_else(|| (0..recording.tracks.len()).max_by_key(by_length))
}

/// One-step errors of every model on some cases (first sampler, first seed).
fn one_step_table(inputs: &StudyInputs, cases: &[SceneCase]) -> Result<String, HighwayStudyError> {
    let mut out = String::from(
        "| Model | centre lateral offset (m) | centre velocity (m/s) | surrounding velocities (m/s) |\n|---|---|---|---|\n",
    );
    for m in &inputs.models {
        let s = one_step_scores(m.samplers[0].as_ref(), cases, inputs.scoring.samples, inputs.seeds[0])?;
        let _ = writeln!(
            out,
            "| {} | {:.3} | {:.3} | {:.3} |",
            m.name, s.centre_lateral_m, s.centre_velocity_mps, s.surrounding_velocity_mps
        );
    }
    Ok(out)
}

fn write_tables(md: &mut String, title: &str, scores: &[ModelScores]) {
    let main_groups = [CaseGroup::LaneKeeping, CaseGroup::LaneChange];
    let split_groups = [CaseGroup::LaneChangeLeft, CaseGroup::LaneChangeRight];
    let _ = writeln!(md, "### {title}: Table I (MAE, centre / surrounding)\n");
    md.push_str(&table_one(scores, &main_groups, |g| g.centre_mae_m, |g| g.surrounding_mae_m));
    let _ = writeln!(md, "\nLane changes by direction:\n");
    md.push_str(&table_one(scores, &split_groups, |g| g.centre_mae_m, |g| g.surrounding_mae_m));
    let _ = writeln!(md, "\n### {title}: RMSE (centre / surrounding)\n");
    md.push_str(&table_one(scores, &main_groups, |g| g.centre_rmse_m, |g| g.surrounding_rmse_m));
    let _ = writeln!(md, "\n### {title}: centre MAE split into longitudinal / lateral\n");
    md.push_str(&table_one(scores, &main_groups, |g| g.centre_longitudinal_mae_m, |g| g.centre_lateral_mae_m));
    let _ = writeln!(md, "\n### {title}: minADE / minFDE over K = 20 samples (5 s)\n");
    md.push_str(&min_ade_table(scores, &main_groups));
    let _ = writeln!(md, "\n### {title}: KDE negative log-likelihood of the centre car's true position\n");
    md.push_str(&horizon_table(scores, &main_groups, |g| g.centre_kde_nll, "nats"));
    md.push('\n');
}

/// The centre error of `proposed` minus `reference`, paired per case, with a
/// bootstrap interval that resamples whole recordings: whether a verdict is
/// more than the luck of which recordings were drawn.
fn paired_verdict(md: &mut String, proposed: &ModelScores, reference: &ModelScores, clusters: &[usize]) {
    for (gi, group) in [CaseGroup::LaneKeeping, CaseGroup::LaneChange].into_iter().enumerate() {
        let mut cells = Vec::new();
        for (h, horizon) in HORIZONS_S.iter().enumerate() {
            let summary =
                paired_case_differences(&proposed.per_seed_cases, &reference.per_seed_cases, clusters, group, |c| {
                    c.centre_m[h]
                })
                .and_then(|d| {
                    summarize_differences(&d, DEFAULT_BOOTSTRAP_RESAMPLES, 0xD1FF ^ ((gi as u64) << 8) ^ h as u64)
                });
            if let Ok(Some(d)) = summary {
                cells.push(format!(
                    "{horizon} s {:+.2} [{:+.2}, {:+.2}] ({}/{} cases closer, {} recordings{})",
                    d.mean,
                    d.lower,
                    d.upper,
                    d.wins,
                    d.cases,
                    d.clusters,
                    if d.clusters < FEW_RECORDINGS { ": too few for a reliable interval" } else { "" }
                ));
            }
        }
        if !cells.is_empty() {
            let _ = writeln!(
                md,
                "- {}: centre error {} − {}, paired per case, mean [{:.0} % bootstrap interval resampling whole recordings] (m): {}.",
                group.name(),
                proposed.name,
                reference.name,
                100.0 * INTERVAL_LEVEL,
                cells.join("; ")
            );
        }
    }
}

fn verdict(md: &mut String, scores: &[ModelScores], reference: &str, clusters: &[usize]) {
    let Some(proposed) = scores.first() else { return };
    let groups = [CaseGroup::LaneKeeping, CaseGroup::LaneChange];
    if let Some(cam) = scores.iter().find(|m| m.name == reference) {
        let rows = beats(proposed, cam, &groups);
        let failing: Vec<String> = rows
            .iter()
            .filter(|r| !(r.2 && r.3))
            .map(|r| {
                format!(
                    "{} {} s ({})",
                    r.0.name(),
                    r.1,
                    if r.2 {
                        "surrounding"
                    } else if r.3 {
                        "centre"
                    } else {
                        "both"
                    }
                )
            })
            .collect();
        if failing.is_empty() {
            let _ = writeln!(
                md,
                "- {} beats {reference} at every horizon for both case types, centre and surrounding (means over seeds).",
                proposed.name
            );
        } else {
            let _ = writeln!(md, "- {} does **not** beat {reference} at: {}.", proposed.name, failing.join(", "));
        }
        paired_verdict(md, proposed, cam, clusters);
    }
    for (hi, h) in HORIZONS_S.iter().enumerate() {
        for (part, f) in [
            ("centre", (|g: &super::highway::GroupScores, i: usize| g.centre_mae_m[i]) as fn(&_, usize) -> f64),
            ("surrounding", |g, i| g.surrounding_mae_m[i]),
        ] {
            let values: Vec<(String, f64)> = scores
                .iter()
                .filter_map(|m| m.stat(CaseGroup::LaneChange, |g| f(g, hi)).map(|(v, _)| (m.name.clone(), v)))
                .collect();
            if let Some((best, _)) = values.iter().min_by(|a, b| a.1.total_cmp(&b.1))
                && best != &proposed.name
            {
                let _ = writeln!(md, "- Lane change, {h} s, {part}: best is {best}, not {}.", proposed.name);
            }
        }
    }
}

/// Runs the study and writes the report; returns the markdown.
pub fn write_highway_report(inputs: &StudyInputs) -> Result<String, HighwayStudyError> {
    if inputs.models.is_empty() || inputs.seeds.is_empty() {
        return Err(HighwayStudyError::Invalid("the study needs at least one model and one seed".into()));
    }
    let started = Instant::now();
    let out_dir = inputs.out.parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
    let fig_dir = out_dir.join("highway");
    std::fs::create_dir_all(&fig_dir).map_err(io(&fig_dir))?;
    let system = HighwayScene::new();
    let mut timings = Vec::new();

    let raw_real = load_commonroad_csv(&inputs.real.csv_path).map_err(DatasetError::from)?;
    let real = real_data_from_recordings(&raw_real, &inputs.real)?;
    let t = Instant::now();
    let simulated = build_simulated_data(&inputs.simulated)?;
    timings.push(format!("simulated data built in {:.1} s", t.elapsed().as_secs_f64()));
    let (split, real_cases, real_windows, sim_cases) = if inputs.on_validation {
        ("validation", &real.cases.validation, &real.cases.validation_recordings, &simulated.cases.validation)
    } else {
        ("test", &real.cases.test, &real.cases.test_recordings, &simulated.cases.test)
    };
    let sim_test = subsample_lane_keeping(sim_cases, inputs.simulated_test_lane_keeping);

    let real_scores = score_all(inputs, &system, real_cases, &format!("real {split}"), &mut timings)?;
    let sim_scores = score_all(inputs, &system, &sim_test, &format!("simulated {split}"), &mut timings)?;

    let mut md = String::new();
    let _ = writeln!(md, "# Highway study: real NGSIM US-101 windows and simulated traffic (paper Section V)\n");
    let _ = writeln!(
        md,
        "Regenerate with `gantrack-train highway-study` (see the command at the end). Every number below was measured by that command; nothing is copied from the paper.\n"
    );
    md.push_str(SCORING_TEXT);
    let _ = writeln!(
        md,
        "\nSamples per case K = {}, minADE/minFDE over the first {}, KDE bandwidth floor {} m; evaluation seeds {:?} (the spread `±` is the standard deviation over seeds).\n",
        inputs.scoring.samples, inputs.scoring.min_k, inputs.scoring.kde_floor_m, inputs.seeds
    );
    let _ = writeln!(md, "## Models\n");
    for m in &inputs.models {
        let _ = writeln!(md, "- **{}**: {}", m.name, m.description);
    }
    let _ = writeln!(md, "\n## Data\n");
    data_section(&mut md, &real, &simulated, split, sim_test.len(), inputs.simulated_test_lane_keeping);

    if inputs.on_validation {
        let _ = writeln!(md, "**This report scores the VALIDATION splits, not the test splits.**\n");
    }
    let _ = writeln!(md, "## Results on the REAL {split} windows ({} windows)\n", real_windows.len());
    let lane_changes: Vec<&SceneCase> = real_cases.iter().filter(|c| c.label != Manoeuvre::LaneKeeping).collect();
    let mut lc_windows: Vec<&str> = lane_changes.iter().map(|c| c.recording.as_str()).collect();
    lc_windows.sort_unstable();
    lc_windows.dedup();
    let _ = writeln!(
        md,
        "With only {} real lane-change {split} cases (from {} of the {} windows), the lane-change rows are very noisy: one case moves a mean by a fifth, and the seed spread shows only the sampling noise, not the case-selection noise.\n",
        lane_changes.len(),
        lc_windows.len(),
        real_windows.len()
    );
    verdict(&mut md, &real_scores, &inputs.reference, &case_clusters(real_cases));
    md.push('\n');
    write_tables(&mut md, &format!("Real {split}"), &real_scores);
    let _ = writeln!(md, "### Real {split}: error of the first predicted action (mean of K draws; all cases)\n");
    md.push_str(&one_step_table(inputs, real_cases)?);
    md.push('\n');

    let _ = writeln!(md, "## Results on the SIMULATED {split} runs\n");
    verdict(&mut md, &sim_scores, &inputs.reference, &case_clusters(&sim_test));
    md.push('\n');
    write_tables(&mut md, &format!("Simulated {split}"), &sim_scores);
    let _ = writeln!(md, "### Simulated {split}: error of the first predicted action (mean of K draws; all cases)\n");
    md.push_str(&one_step_table(inputs, &sim_test)?);
    md.push('\n');

    // Fig. 4.
    let _ = writeln!(md, "## Fig. 4: predicted fans of lane-change {split} cases\n");
    let proposed = inputs.models[0].samplers[0].as_ref();
    for (source, cases, file) in [
        (format!("real {split} windows"), real_cases, "fig4-real.svg"),
        (format!("simulated {split} runs"), &sim_test, "fig4-simulated.svg"),
    ] {
        let mut chosen = figure_cases(cases, Manoeuvre::LaneChangeLeft, 3);
        chosen.extend(figure_cases(cases, Manoeuvre::LaneChangeRight, 3));
        if chosen.is_empty() {
            continue;
        }
        let refs: Vec<&SceneCase> = chosen.iter().collect();
        let panels = fan_panels(proposed, &system, &refs, inputs.fan_samples, inputs.seeds[0])?;
        fan_figure(&fig_dir.join(file), &format!("{}: lane changes, {}", inputs.models[0].name, source), &panels)?;
        let _ = writeln!(
            md,
            "![Fig. 4, {source}](highway/{file})\n\n{} sampled centre-car futures (blue) of {}, ground truth dashed, history solid, surrounding cars at the prediction time as boxes (nominal 4.6 x 1.85 m), lane lines at the nominal {NOMINAL_LANE_WIDTH_M} m width around the start lane; road coordinates, d grows to the right (drawn downwards). Lane change left first, then right.\n",
            inputs.fan_samples, source
        );
    }

    // Smoothing figure.
    let _ = writeln!(md, "## EKF smoothing (raw against smoothed signals of one track)\n");
    let sim_config = &inputs.simulated.simulator;
    let sim_raw =
        simulate(&SimulatorConfig { seed: 0, duration_s: sim_config.duration_s.min(120.0), ..sim_config.clone() })
            .map_err(|source| DatasetError::Simulation { seed: 0, source })?
            .recording;
    // The real window whose longest lane-changing track is longest.
    let real_pick = raw_real
        .iter()
        .filter_map(|r| figure_track(r).map(|v| (r, v)))
        .filter(|(r, v)| !r.tracks[*v].lane_changes(5, 1..=5).is_empty())
        .max_by_key(|(r, v)| r.tracks[*v].points.len());
    let sim_pick = figure_track(&sim_raw).map(|v| (&sim_raw, v));
    for (source, pick, prefix) in [
        ("simulated (sensor noise on)", sim_pick, "smoothing-sim"),
        ("real CommonRoad window", real_pick, "smoothing-real"),
    ] {
        if let Some((recording, v)) = pick {
            let files = smoothing_figures(&fig_dir, prefix, source, recording, v)?;
            let _ = writeln!(md, "{source}, {}:\n", recording.name);
            for f in files {
                let _ = writeln!(md, "![{f}](highway/{f})");
            }
            md.push('\n');
        }
    }
    let _ = writeln!(
        md,
        "The simulated track carries the simulator's sensor noise (0.15 m in s, 0.10 m in d, 0.3 m/s speed, 0.5 m/s² acceleration); the CommonRoad values are already processed upstream, so the EKF changes them little.\n"
    );

    // Calibration.
    let _ = writeln!(md, "## Simulator calibration (simulated training runs against the 22 real windows)\n");
    let calibration_runs: Vec<Recording> = (0..3)
        .map(|seed| {
            simulate(&SimulatorConfig { seed, ..inputs.simulated.simulator.clone() })
                .map(|o| o.recording)
                .map_err(|source| DatasetError::Simulation { seed, source })
        })
        .collect::<Result<_, _>>()?;
    let options = CalibrationOptions::default();
    md.push_str(&comparison_table(
        &traffic_statistics(&calibration_runs, &options),
        &traffic_statistics(&raw_real, &options),
    ));
    let _ = writeln!(
        md,
        "\nSimulated: seeds 0-2 of the training configuration, {:.0} s recorded each, raw (noisy) tracks; real: all {} windows as loaded.\n",
        inputs.simulated.simulator.duration_s,
        raw_real.len()
    );

    // Training curves.
    if !inputs.curves.is_empty() {
        let _ = writeln!(md, "## Training curves\n");
        let mut series = Vec::new();
        let mut rollout_series = Vec::new();
        for c in &inputs.curves {
            let history = read_eval_log(&c.run_dir)?;
            series.push(Series::new(
                c.label.clone(),
                history.iter().map(|r| (r.iteration as f64, r.heldout_mae)).collect(),
            ));
            let scores: Vec<(f64, f64)> =
                history.iter().filter_map(|r| r.selection_score.map(|s| (r.iteration as f64, s))).collect();
            if !scores.is_empty() {
                rollout_series.push(Series::new(c.label.clone(), scores));
            }
        }
        let file = "training-curves.svg";
        plot::line_plot(
            fig_dir.join(file),
            &Figure::new("Validation MAE of the next action (one draw)", "iteration", "MAE (m, m/s)"),
            &series,
            &LinePlotOptions::default(),
        )?;
        let _ = writeln!(md, "![training curves](highway/{file})\n");
        if !rollout_series.is_empty() {
            let file = "rollout-selection-curves.svg";
            plot::line_plot(
                fig_dir.join(file),
                &Figure::new(
                    "Rollout selection score on the run's validation cases (lower is better)",
                    "iteration",
                    "mean Table I MAE (m)",
                ),
                &rollout_series,
                &LinePlotOptions::default(),
            )?;
            let _ = writeln!(
                md,
                "Runs that chose their snapshot by the rollout errors (`highway-train --select-by-rollout`): the score at each evaluation, the mean over lane keeping and lane change of the centre and surrounding MAE at 1-5 s on the run's own validation cases (simulated for pre-training, real for fine-tuning; 20 samples).\n\n![rollout selection curves](highway/{file})\n"
            );
        }
    }

    let _ = writeln!(md, "## What was run\n");
    for line in &inputs.provenance {
        let _ = writeln!(md, "- {line}");
    }
    for line in &timings {
        let _ = writeln!(md, "- {line}");
    }
    let _ = writeln!(md, "- whole study: {:.0} s", started.elapsed().as_secs_f64());

    let json = serde_json::json!({ "split": split, "real": real_scores, "simulated": sim_scores });
    let json_path = fig_dir.join("scores.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&json).unwrap_or_default()).map_err(io(&json_path))?;
    std::fs::write(&inputs.out, &md).map_err(io(&inputs.out))?;
    Ok(md)
}

fn data_section(
    md: &mut String,
    real: &SourceData,
    simulated: &SourceData,
    split: &str,
    sim_scored: usize,
    sim_lk: usize,
) {
    let _ = writeln!(md, "Real: {}.\n", real.description);
    md.push_str(&label_table(real));
    let _ = writeln!(md, "\nTest windows: {}.\n", real.cases.test_recordings.join(", "));
    let _ = writeln!(md, "Validation windows: {}.\n", real.cases.validation_recordings.join(", "));
    let _ = writeln!(md, "Simulated: {}.\n", simulated.description);
    md.push_str(&label_table(simulated));
    let _ = writeln!(
        md,
        "\nThe simulated {split} rows below score {sim_scored} cases: every lane change of the simulated {split} split and (at most) {sim_lk} evenly spaced lane-keeping cases (to bound the run time).\n"
    );
}

/// How the numbers are defined (copied into the report).
const SCORING_TEXT: &str = "\
**How predictions are scored.** Each model sees the true 2-s history (10 states at 5 Hz, the last `history_len` of them) and samples K futures of 25 steps (5 s) by the same sliding-window autoregressive rollout. The six cars' absolute road positions `(s, d)` follow from the sampled states, anchored at the centre car's true position at the prediction time. The point prediction is the **mean of the K samples** of each car's position. *Centre MAE*: Euclidean `(s, d)` distance between that mean and the truth, at 1-5 s, averaged over cases. *Surrounding MAE*: `|Δs|` of the mean, averaged over the present surrounding cars of a case (the leader is always present; absent slots are skipped), then over cases. *RMSE*: square root of the case mean of the squared errors. *minADE/minFDE* over the first 20 samples, on `(s, d)` of all present cars over 5 s: joint = the best single sample per scene (mean over its cars), marginal = the best sample per car, averaged over cars. *KDE NLL*: negative log-likelihood (nats) of the centre car's true `(s, d)` under a Gaussian KDE (Scott's rule, bandwidth floor) of the K sampled positions. Best means are bold.
";

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_highway::scenes::CarPosition;

    fn case(label: Manoeuvre, id: u64) -> SceneCase {
        let p = ScenePositions { centre: CarPosition { s_m: 0.0, d_m: 0.0 }, surrounding: [None; 5] };
        SceneCase {
            recording: "r".into(),
            centre_vehicle_id: id,
            start_frame: 0,
            frames_per_step: 2,
            label,
            lane_change_step: None,
            start_lane: 2,
            lane_centre_d_m: 0.0,
            neighbour_ids: [None; 5],
            present: [false; 5],
            surrounding_lane_change: false,
            states: Vec::new(),
            positions: vec![p],
        }
    }

    /// The whole report on small simulated data with an untrained tiny network
    /// and CAM-like extrapolation: every section and figure is written.
    #[test]
    fn the_report_is_written_with_every_section() {
        use gantrack_core::config::ModelConfig;
        use gantrack_core::model::normaliser::Normaliser;
        use gantrack_core::systems::highway::{ACTION_DIM, HISTORY_STEPS, STATE_DIM};
        use gantrack_highway::dataset::DEFAULT_REAL_CSV;
        use gantrack_infer::inference::GeneratorWeights;
        use gantrack_infer::rollout::Predictor;
        if !Path::new(DEFAULT_REAL_CSV).exists() {
            eprintln!("skipping: {DEFAULT_REAL_CSV} not present");
            return;
        }
        let config = ModelConfig {
            state_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            noise_dim: 2,
            history_len: HISTORY_STEPS,
            lstm_hidden: 4,
            fc_width: 4,
            fc_layers: 2,
            noise: gantrack_core::config::NoiseKind::Normal,
            input_deltas: false,
            log_encoding: false,
        };
        let mut rng = StdRng::seed_from_u64(5);
        let weights = GeneratorWeights::init(&config, &mut rng).unwrap();
        let predictor = Predictor::new(config, weights, Normaliser::identity(STATE_DIM, ACTION_DIM)).unwrap();
        let dir = std::env::temp_dir().join(format!("gantrack-hw-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // Two training runs, one of which chose its snapshot by rollout.
        let mut curves = Vec::new();
        for (name, score) in [("plain", None), ("by-rollout", Some(1.5))] {
            let run_dir = dir.join("runs").join(name);
            std::fs::create_dir_all(&run_dir).unwrap();
            let lines: Vec<String> = (0..3u64)
                .map(|i| {
                    let r = gantrack_learn::train::trainer::EvalRecord {
                        iteration: 10 * i,
                        loss_d: None,
                        loss_g: None,
                        grad_norm_sq: None,
                        heldout_mae: 0.1 / (1.0 + i as f64),
                        heldout_mae_of_mean: 0.1,
                        sample_std: 0.01,
                        elapsed_s: i as f64,
                        selection_score: score.map(|s: f64| s - 0.1 * i as f64),
                    };
                    serde_json::to_string(&r).unwrap()
                })
                .collect();
            std::fs::write(run_dir.join(gantrack_learn::train::trainer::EVAL_LOG_FILE), lines.join("\n")).unwrap();
            curves.push(TrainingCurve { label: name.into(), run_dir });
        }
        let inputs = StudyInputs {
            models: vec![
                StudyModel {
                    name: "Tiny".into(),
                    samplers: vec![Box::new(predictor)],
                    description: "untrained".into(),
                },
                StudyModel {
                    name: "CAM".into(),
                    samplers: vec![Box::new(
                        gantrack_learn::baselines::cam::Cam::new(gantrack_learn::baselines::cam::CamConfig::highway(
                            gantrack_learn::baselines::cam::Extrapolation::Quadratic,
                        ))
                        .unwrap(),
                    )],
                    description: "constant acceleration".into(),
                },
            ],
            reference: "CAM".into(),
            real: RealDataConfig::default(),
            simulated: SimulatedDataConfig::small(20, 2),
            simulated_test_lane_keeping: 5,
            scoring: ScoringSettings { samples: 3, min_k: 2, kde_floor_m: 0.1 },
            seeds: vec![1, 2],
            fan_samples: 3,
            curves,
            provenance: vec!["test".into()],
            on_validation: false,
            out: dir.join("highway.md"),
        };
        let md = write_highway_report(&inputs).unwrap();
        for needle in [
            "REAL test windows",
            "SIMULATED test runs",
            "Table I",
            "minADE",
            "KDE",
            "calibration",
            "fig4-real.svg",
            "first predicted action",
            "training-curves.svg",
            "rollout-selection-curves.svg",
            "Tiny − CAM, paired per case",
        ] {
            assert!(md.contains(needle), "missing {needle}");
        }
        for file in [
            "fig4-real.svg",
            "smoothing-sim-speed.svg",
            "smoothing-real-lateral.svg",
            "scores.json",
            "training-curves.svg",
            "rollout-selection-curves.svg",
        ] {
            assert!(dir.join("highway").join(file).exists(), "missing {file}");
        }
        assert_eq!(std::fs::read_to_string(dir.join("highway.md")).unwrap(), md);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn figure_cases_take_one_case_per_vehicle_closest_to_a_mid_prediction_crossing() {
        let with_step =
            |id: u64, step: usize| SceneCase { lane_change_step: Some(step), ..case(Manoeuvre::LaneChangeLeft, id) };
        let cases = vec![
            with_step(1, 12),
            with_step(1, 21),
            with_step(1, 30),
            case(Manoeuvre::LaneKeeping, 2),
            with_step(3, 15),
            with_step(4, 20),
        ];
        let chosen = figure_cases(&cases, Manoeuvre::LaneChangeLeft, 2);
        let picked: Vec<(u64, Option<usize>)> =
            chosen.iter().map(|c| (c.centre_vehicle_id, c.lane_change_step)).collect();
        assert_eq!(picked, vec![(1, Some(21)), (3, Some(15))]);
        assert!(figure_cases(&cases, Manoeuvre::LaneChangeRight, 3).is_empty());
    }

    #[test]
    fn lane_keeping_subsample_is_even_and_keeps_every_lane_change() {
        let mut cases: Vec<SceneCase> = (0..10).map(|i| case(Manoeuvre::LaneKeeping, i)).collect();
        cases.insert(3, case(Manoeuvre::LaneChangeLeft, 100));
        cases.push(case(Manoeuvre::LaneChangeRight, 101));
        let kept = subsample_lane_keeping(&cases, 5);
        let ids: Vec<u64> = kept.iter().map(|c| c.centre_vehicle_id).collect();
        assert_eq!(ids, vec![0, 2, 100, 4, 6, 8, 101]);
        assert_eq!(subsample_lane_keeping(&cases, 50).len(), cases.len());
    }
}
