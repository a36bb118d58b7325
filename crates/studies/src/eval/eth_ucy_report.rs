//! `docs/results/eth-ucy.md`: the five-scene ETH/UCY table of the proposed
//! model, the constant-velocity baselines and the published models, each
//! published row under its own best-of-20 rule, with the mean over samples,
//! the KDE NLL, training times and figures of sampled futures.
//!
//! [`run_study`] computes a typed [`StudyResult`]; [`render_markdown`] and
//! [`write_figures`] present it; [`write_study`] does all three.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::eth_ucy::{
    ConstantVelocity, CvNoise, EthUcyEvalError, Metrics, NllScore, SceneModel, WindowPredictor, check_card_split,
    choose_cv_noise, nll_windows, scene_of, score_windows, thin_windows, window_seed,
};
use crate::plot::{CrowdAgent, CrowdPanel, Figure, LinePlotOptions, PlotError, Series, crowd_futures, line_plot};
use gantrack_core::model::ModelError;
use gantrack_infer::model::load_model;
use gantrack_pedestrian::eth_ucy::{
    BEST_OF, EthUcyError, OBS_STEPS, PRED_STEPS, Split, SplitData, TrainingScenes, Window, benchmark_windows,
};

/// Errors of the study.
#[derive(Debug, thiserror::Error)]
pub enum EthUcyStudyError {
    /// Reading the data failed.
    #[error(transparent)]
    Data(#[from] EthUcyError),
    /// Scoring failed.
    #[error(transparent)]
    Eval(#[from] EthUcyEvalError),
    /// A model did not load.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A figure failed.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// Writing the page failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

/// What the study runs.
#[derive(Debug, Clone)]
pub struct StudyInputs {
    /// The benchmark folder.
    pub data_dir: PathBuf,
    /// The proposed model of each split (a split without one gets no column).
    pub models: Vec<(Split, PathBuf)>,
    /// Folder with `<split>/eval.jsonl` training logs, for the curves figure.
    pub runs_dir: Option<PathBuf>,
    /// Validation pedestrian-windows of the training selection score (to
    /// score the constant-velocity baseline on the same windows).
    pub selection_ped_windows: usize,
    /// Samples of the KDE NLL.
    pub nll_samples: usize,
    /// At most this many test pedestrian-windows per split for the NLL
    /// (evenly spread windows).
    pub nll_max_ped_windows: usize,
    /// Seed of every sample.
    pub seed: u64,
    /// Test windows drawn per split figure.
    pub figure_windows: usize,
    /// The command that regenerates the page.
    pub command: String,
    /// Extra lines for the notes.
    pub notes: Vec<String>,
    /// The markdown file; figures go to a sibling directory named after it.
    pub out: PathBuf,
}

/// One row of a table on one split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Column {
    /// Row name.
    pub name: String,
    /// Best-of-20 metrics.
    pub metrics: Metrics,
    /// KDE NLL, if the predictor is not deterministic.
    pub nll: Option<NllScore>,
}

/// How the proposed model of a split was trained (from its card).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingInfo {
    /// Model directory.
    pub dir: String,
    /// Wall-clock training seconds.
    pub wall_time_s: f64,
    /// Iterations run.
    pub iterations: u64,
    /// Iteration of the exported snapshot.
    pub snapshot_iteration: u64,
    /// Its validation selection score (m).
    pub validation_score: f64,
}

/// One split's results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitStudy {
    /// The split.
    pub split: Split,
    /// Test windows.
    pub windows: usize,
    /// Test pedestrian-windows.
    pub ped_windows: usize,
    /// Validation windows (the other scenes' validation files).
    pub validation_windows: usize,
    /// The constant-velocity noise chosen on them.
    pub cv_noise: CvNoise,
    /// Its validation score (mean of joint ADE and FDE).
    pub cv_noise_validation_score: f64,
    /// The noisy baseline's score on the training selection windows.
    pub cv_noise_selection_score: f64,
    /// Deterministic constant velocity's score on the training selection windows.
    pub cv_selection_score: f64,
    /// The proposed model's training, if it has a model.
    pub training: Option<TrainingInfo>,
    /// The rows: the proposed model (if any), constant velocity with noise, constant velocity.
    pub columns: Vec<Column>,
}

/// The whole study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyResult {
    /// Per split.
    pub splits: Vec<SplitStudy>,
    /// Samples of the KDE NLL.
    pub nll_samples: usize,
    /// Cap of NLL pedestrian-windows per split.
    pub nll_max_ped_windows: usize,
    /// Seed.
    pub seed: u64,
    /// Seconds the study took.
    pub elapsed_s: f64,
}

/// Name of the proposed model's rows.
pub const PROPOSED: &str = "Proposed (cGAN, joint rollout)";
/// Name of the noisy constant-velocity rows.
pub const CV_NOISE: &str = "Constant velocity + noise";
/// Name of the deterministic constant-velocity rows.
pub const CV: &str = "Constant velocity";

/// A published row: ADE / FDE per scene in [`Split::ALL`] order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Published {
    /// Model name.
    pub name: &'static str,
    /// `(ADE, FDE)` per scene.
    pub scenes: [(f64, f64); 5],
    /// `(ADE, FDE)` average as published.
    pub average: (f64, f64),
}

/// Social GAN's SGAN-20V-20 (its MODEL_ZOO.md; joint best of 20).
pub const SGAN_20V_20: Published = Published {
    name: "Social GAN SGAN-20V-20 (published)",
    scenes: [(0.71, 1.29), (0.48, 1.02), (0.56, 1.18), (0.34, 0.69), (0.31, 0.64)],
    average: (0.48, 0.96),
};
/// Social GAN's SGAN-20VP-20.
pub const SGAN_20VP_20: Published = Published {
    name: "Social GAN SGAN-20VP-20 (published)",
    scenes: [(0.77, 1.39), (0.43, 0.88), (0.75, 1.50), (0.34, 0.68), (0.36, 0.73)],
    average: (0.53, 1.04),
};
/// Trajectron++ after its input-leak fix (per-pedestrian best of 20).
pub const TRAJECTRON_PP: Published = Published {
    name: "Trajectron++ leak-free (published)",
    scenes: [(0.67, 1.18), (0.18, 0.28), (0.30, 0.54), (0.25, 0.41), (0.18, 0.32)],
    average: (0.32, 0.55),
};

/// Progress of the study: `(stage, done, total)`.
pub type StudyProgress<'a> = &'a mut dyn FnMut(&str, usize, usize);

fn card_training(card: &gantrack_core::model::ModelCard, dir: &Path) -> TrainingInfo {
    let t = &card.training;
    let num = |key: &str| t.get(key).and_then(serde_json::Value::as_f64).unwrap_or(f64::NAN);
    TrainingInfo {
        dir: dir.display().to_string(),
        wall_time_s: num("wall_time_s"),
        iterations: t.get("iterations_run").and_then(serde_json::Value::as_u64).unwrap_or(0),
        snapshot_iteration: t.get("snapshot_iteration").and_then(serde_json::Value::as_u64).unwrap_or(0),
        validation_score: card.metrics.get("validation_selection_score").copied().unwrap_or(f64::NAN),
    }
}

fn score_selection(predictor: &dyn WindowPredictor, windows: &[Window]) -> Result<f64, EthUcyEvalError> {
    let m = score_windows(predictor, windows, BEST_OF, super::eth_ucy::SELECTION_SEED, &mut |_| {})?;
    Ok(0.5 * (m.joint_ade + m.joint_fde))
}

/// Runs the study (see the module docs).
pub fn run_study(inputs: &StudyInputs, progress: StudyProgress<'_>) -> Result<StudyResult, EthUcyStudyError> {
    let started = Instant::now();
    let mut splits = Vec::new();
    for split in Split::ALL {
        let data = SplitData::read(&inputs.data_dir, TrainingScenes::Split(split))?;
        let test = benchmark_windows(&data.test);
        let validation = benchmark_windows(&data.validation);
        let selection = thin_windows(&validation, inputs.selection_ped_windows);
        let nll_set = thin_windows(&test, inputs.nll_max_ped_windows);
        let ped_windows = test.iter().map(Window::scored_count).sum();
        let stage = |what: &str| format!("{} {what}", split.display_name());
        let (cv_noise, cv_noise_validation_score) = choose_cv_noise(&validation, BEST_OF, inputs.seed)?;
        let noisy = ConstantVelocity { noise: cv_noise };
        let deterministic = ConstantVelocity { noise: CvNoise::NONE };
        let mut columns = Vec::new();
        let mut training = None;
        if let Some((_, dir)) = inputs.models.iter().find(|(s, _)| *s == split) {
            let model = load_model(dir, Some("pedestrian"))?;
            check_card_split(&model.card, split)?;
            let scene = scene_of(&model.card)?;
            let proposed = SceneModel { scene, sampler: &model.predictor };
            let name = stage("proposed, best of 20");
            let metrics =
                score_windows(&proposed, &test, BEST_OF, inputs.seed, &mut |i| progress(&name, i, test.len()))?;
            let name = stage("proposed, NLL");
            let nll = nll_windows(&proposed, &nll_set, inputs.nll_samples, inputs.seed, &mut |i| {
                progress(&name, i, nll_set.len())
            })?;
            columns.push(Column { name: PROPOSED.into(), metrics, nll: Some(nll) });
            training = Some(card_training(&model.card, dir));
        }
        progress(&stage("constant velocity"), 0, 1);
        let metrics = score_windows(&noisy, &test, BEST_OF, inputs.seed, &mut |_| {})?;
        let nll = nll_windows(&noisy, &nll_set, inputs.nll_samples, inputs.seed, &mut |_| {})?;
        columns.push(Column { name: CV_NOISE.into(), metrics, nll: Some(nll) });
        let metrics = score_windows(&deterministic, &test, 1, inputs.seed, &mut |_| {})?;
        columns.push(Column { name: CV.into(), metrics, nll: None });
        splits.push(SplitStudy {
            split,
            windows: test.len(),
            ped_windows,
            validation_windows: validation.len(),
            cv_noise,
            cv_noise_validation_score,
            cv_noise_selection_score: score_selection(&noisy, &selection)?,
            cv_selection_score: score_selection(&deterministic, &selection)?,
            training,
            columns,
        });
        progress(&stage("done"), 1, 1);
    }
    Ok(StudyResult {
        splits,
        nll_samples: inputs.nll_samples,
        nll_max_ped_windows: inputs.nll_max_ped_windows,
        seed: inputs.seed,
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}

/// `(ADE, FDE)` of a row under a rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    /// Social GAN's joint best of 20.
    Joint,
    /// Trajectron++'s per-pedestrian best of 20.
    PerPedestrian,
    /// The mean over the samples.
    Mean,
}

impl Rule {
    fn of(self, m: &Metrics) -> (f64, f64) {
        match self {
            Rule::Joint => (m.joint_ade, m.joint_fde),
            Rule::PerPedestrian => (m.ped_ade, m.ped_fde),
            Rule::Mean => (m.mean_ade, m.mean_fde),
        }
    }
}

/// A table row: a name and `(ADE, FDE)` per scene (missing where not run) and the average.
#[derive(Debug, Clone, PartialEq)]
pub struct TableRow {
    /// Row name.
    pub name: String,
    /// Per scene.
    pub scenes: Vec<Option<(f64, f64)>>,
    /// Average over the five scenes (only with all five).
    pub average: Option<(f64, f64)>,
}

/// The rows of one rule's table: our rows named in `names`, then `published`.
pub fn table_rows(result: &StudyResult, rule: Rule, names: &[&str], published: &[Published]) -> Vec<TableRow> {
    let mut rows = Vec::new();
    for name in names {
        let scenes: Vec<Option<(f64, f64)>> = result
            .splits
            .iter()
            .map(|s| s.columns.iter().find(|c| c.name == *name).map(|c| rule.of(&c.metrics)))
            .collect();
        if scenes.iter().all(Option::is_none) {
            continue;
        }
        let average = scenes.iter().copied().collect::<Option<Vec<_>>>().map(|v| {
            let n = v.len() as f64;
            (v.iter().map(|x| x.0).sum::<f64>() / n, v.iter().map(|x| x.1).sum::<f64>() / n)
        });
        rows.push(TableRow { name: name.to_string(), scenes, average });
    }
    for p in published {
        rows.push(TableRow {
            name: p.name.to_string(),
            scenes: p.scenes.iter().map(|v| Some(*v)).collect(),
            average: Some(p.average),
        });
    }
    rows
}

/// Markdown table of `rows`, the best ADE and the best FDE of every column in bold.
pub fn render_table(rows: &[TableRow]) -> String {
    let mut out =
        String::from("| model | ETH | HOTEL | UNIV | ZARA1 | ZARA2 | average |\n|---|---|---|---|---|---|---|\n");
    let columns = Split::ALL.len() + 1;
    let value = |row: &TableRow, c: usize| if c < Split::ALL.len() { row.scenes[c] } else { row.average };
    let best = |c: usize, f: fn(&(f64, f64)) -> f64| {
        rows.iter().filter_map(|r| value(r, c)).map(|v| f(&v)).fold(f64::INFINITY, f64::min)
    };
    for row in rows {
        let _ = write!(out, "| {} |", row.name);
        for c in 0..columns {
            match value(row, c) {
                Some(v) => {
                    let fmt =
                        |x: f64, b: f64| if (x - b).abs() < 5e-4 { format!("**{x:.2}**") } else { format!("{x:.2}") };
                    let _ = write!(out, " {} / {} |", fmt(v.0, best(c, |v| v.0)), fmt(v.1, best(c, |v| v.1)));
                }
                None => out.push_str(" — |"),
            }
        }
        out.push('\n');
    }
    out
}

fn fmt_time(seconds: f64) -> String {
    if seconds.is_finite() { format!("{:.0} min", seconds / 60.0) } else { "—".into() }
}

/// Whether the proposed model is below `reference` in joint ADE and FDE on
/// every scene, and the scenes where it is not.
fn beats_everywhere(
    result: &StudyResult,
    reference: impl Fn(usize, &SplitStudy) -> Option<(f64, f64)>,
) -> (bool, Vec<String>) {
    let mut misses = Vec::new();
    let mut all = true;
    for (i, s) in result.splits.iter().enumerate() {
        let ours = s.columns.iter().find(|c| c.name == PROPOSED).map(|c| Rule::Joint.of(&c.metrics));
        match (ours, reference(i, s)) {
            (Some(o), Some(r)) => {
                if !(o.0 < r.0 && o.1 < r.1) {
                    all = false;
                    misses.push(format!(
                        "{} ({:.2} / {:.2} vs {:.2} / {:.2})",
                        s.split.display_name(),
                        o.0,
                        o.1,
                        r.0,
                        r.1
                    ));
                }
            }
            _ => {
                all = false;
                misses.push(format!("{} (no model)", s.split.display_name()));
            }
        }
    }
    (all, misses)
}

/// The page.
pub fn render_markdown(result: &StudyResult, inputs: &StudyInputs) -> String {
    let mut md = String::new();
    let fig_dir = figure_dir_name(&inputs.out);
    let _ = writeln!(md, "# ETH/UCY pedestrians: the benchmark against the published table\n");
    let _ = writeln!(
        md,
        "Regenerated by `{}` ({:.0} s). Data: `../shared/data/eth-ucy` (its README gives the protocol and the published numbers).\n",
        inputs.command, result.elapsed_s
    );
    md.push_str(
        "Protocol: the five leave-one-out splits; test windows as Social GAN's loader cuts them (20 consecutive annotated frames, stride 1; every pedestrian seen in all 20; windows with at least 2 such pedestrians); 8 observed steps (3.2 s), 12 predicted (4.8 s); metres. A joint sample is one rollout of the whole crowd of a window (every pedestrian seen at the last observed steps moves, scored or not), step by step, every pedestrian's action drawn from its own scene (ego and its 4 nearest neighbours, in its frame) encoded from the same sampled positions of all. Inputs come from the 8 observed steps only (backward differences; `tests/eth_ucy.rs` moves every future position of a window and checks the predictions stay bit-identical).\n\n",
    );
    md.push_str("## Joint best of 20 (Social GAN's rule)\n\nPer window the one sample index with the smallest error summed over the window's pedestrians (separately for ADE and FDE), divided by the pedestrian-windows: what a planner consuming joint samples gets. Social GAN's published rows use this rule. ADE / FDE, best per column in bold.\n\n");
    md.push_str(&render_table(&table_rows(
        result,
        Rule::Joint,
        &[PROPOSED, CV_NOISE, CV],
        &[SGAN_20V_20, SGAN_20VP_20],
    )));
    md.push_str("\n## Per-pedestrian best of 20 (Trajectron++'s rule)\n\nThe best of the 20 samples for each pedestrian on its own (a different sample may win for each): easier than the joint rule. Trajectron++'s published row uses this rule (its own evaluation also scores pedestrian-windows that Social GAN's loader leaves out, see the notes).\n\n");
    md.push_str(&render_table(&table_rows(result, Rule::PerPedestrian, &[PROPOSED, CV_NOISE, CV], &[TRAJECTRON_PP])));
    md.push_str("\n## Mean over the 20 samples\n\nADE / FDE averaged over the samples (not the best): how far a typical sample is.\n\n");
    md.push_str(&render_table(&table_rows(result, Rule::Mean, &[PROPOSED, CV_NOISE, CV], &[])));
    let _ = writeln!(
        md,
        "\n## KDE negative log-likelihood (Trajectron++'s rule)\n\nPer pedestrian and predicted step, `-log p(truth)` under a Gaussian KDE of the samples' positions (scipy's `gaussian_kde`: full covariance, Scott's factor), each log density clipped below at -20, averaged over steps and pedestrian-windows; nats, lower is better. {} samples per pedestrian (Trajectron++ uses 2,000; too slow here for UNIV's 24,334 pedestrian-windows), on evenly spread test windows of at most {} pedestrian-windows per split. A deterministic model has no KDE.\n",
        result.nll_samples, result.nll_max_ped_windows
    );
    md.push_str("| model | ETH | HOTEL | UNIV | ZARA1 | ZARA2 | average |\n|---|---|---|---|---|---|---|\n");
    for name in [PROPOSED, CV_NOISE] {
        let values: Vec<Option<NllScore>> =
            result.splits.iter().map(|s| s.columns.iter().find(|c| c.name == name).and_then(|c| c.nll)).collect();
        if values.iter().all(Option::is_none) {
            continue;
        }
        let _ = write!(md, "| {name} |");
        for v in &values {
            match v {
                Some(n) => {
                    let singular =
                        if n.singular > 0 { format!(" ({} singular left out)", n.singular) } else { String::new() };
                    let _ = write!(md, " {:.2}{singular} |", n.nll);
                }
                None => md.push_str(" — |"),
            }
        }
        let all: Option<Vec<f64>> = values.iter().map(|v| v.map(|n| n.nll)).collect();
        match all {
            Some(v) => {
                let _ = writeln!(md, " {:.2} |", v.iter().sum::<f64>() / v.len() as f64);
            }
            None => md.push_str(" — |\n"),
        }
    }
    md.push_str("\n## Goal\n\n");
    let (below_sgan, sgan_misses) = beats_everywhere(result, |i, _| Some(SGAN_20V_20.scenes[i]));
    let (below_cv, cv_misses) = beats_everywhere(result, |_, s| {
        s.columns.iter().find(|c| c.name == CV_NOISE).map(|c| Rule::Joint.of(&c.metrics))
    });
    let verdict = |ok: bool, misses: &[String]| {
        if ok { "yes, on every scene".to_string() } else { format!("no: not on {}", misses.join(", ")) }
    };
    let _ = writeln!(
        md,
        "- Below Social GAN SGAN-20V-20 in joint ADE and FDE on every scene: {}.",
        verdict(below_sgan, &sgan_misses)
    );
    let _ = writeln!(
        md,
        "- Below constant velocity with noise in joint ADE and FDE on every scene: {}.",
        verdict(below_cv, &cv_misses)
    );
    md.push_str("\nPer scene, joint best of 20 (ADE / FDE, m): where the proposed model wins and where it loses.\n\n");
    md.push_str(&render_standing(result));
    let ped = table_rows(result, Rule::PerPedestrian, &[PROPOSED], &[]);
    match ped.first().and_then(|r| r.average) {
        Some((a, f)) => {
            let _ = writeln!(
                md,
                "- Moonshot, per-pedestrian average at or below Trajectron++'s 0.32 / 0.55: {:.2} / {:.2} ({}).",
                a,
                f,
                if a <= 0.32 && f <= 0.55 { "reached" } else { "not reached" }
            );
        }
        None => md.push_str("- Moonshot: no per-pedestrian average (a split has no model).\n"),
    }
    md.push_str("\n## Data, training and selection\n\nTraining on a split uses the training files of the other recordings (`train/*_train.txt`, including `crowds_zara03` and `uni_examples`), the snapshot is chosen on their validation files (`val/*_val.txt`), never on the test scene. The selection score is the mean of the joint best-of-20 ADE and FDE of the generator on evenly spread validation windows; the constant-velocity noise is chosen on all validation windows by the same score.\n\n");
    md.push_str("| split | test windows (README) | pedestrian-windows (README) | counts equal the README | validation windows | training time | iterations (snapshot) | selection score: proposed / CV + noise / CV | CV noise: heading, log-speed, velocity std |\n|---|---|---|---|---|---|---|---|---|\n");
    for s in &result.splits {
        let (ew, ep) = s.split.expected_counts();
        let (time, its, score) = match &s.training {
            Some(t) => (
                fmt_time(t.wall_time_s),
                format!("{} ({})", t.iterations, t.snapshot_iteration),
                format!("{:.3}", t.validation_score),
            ),
            None => ("—".into(), "—".into(), "—".into()),
        };
        let _ = writeln!(
            md,
            "| {} | {} ({ew}) | {} ({ep}) | {} | {} | {time} | {its} | {score} / {:.3} / {:.3} | {:.2} rad, {:.2}, {:.2} m/s |",
            s.split.display_name(),
            s.windows,
            s.ped_windows,
            if (s.windows, s.ped_windows) == (ew, ep) { "yes" } else { "**NO**" },
            s.validation_windows,
            s.cv_noise_selection_score,
            s.cv_selection_score,
            s.cv_noise.heading_std_rad,
            s.cv_noise.speed_log_std,
            s.cv_noise.velocity_std
        );
    }
    md.push_str("\n## Figures\n\n");
    for s in &result.splits {
        if s.training.is_some() {
            let _ = writeln!(
                md,
                "![{} sampled futures]({fig_dir}/{}-samples.svg)\n",
                s.split.display_name(),
                s.split.name()
            );
        }
    }
    if inputs.runs_dir.is_some() {
        let _ = writeln!(md, "![selection score during training]({fig_dir}/selection-curves.svg)\n");
    }
    md.push_str("## Notes\n\n");
    md.push_str("- Trajectron++'s own evaluation scores every pedestrian with 8 observed and 12 future steps at every time step of a scene, including time steps with a single pedestrian, and builds its scenes from the same files with its own preprocessing; its pedestrian-windows are therefore not exactly Social GAN's, which every row of this page scores. Its leak-free numbers come from its repository's issue 53 (velocities by backward instead of centred differences).\n");
    md.push_str("- Social GAN treats consecutive annotated frames as consecutive 0.4 s steps even where frames with nobody in them are missing from the files; the test windows here follow it (the counts equal the README's). Training examples skip such gaps.\n");
    for n in &inputs.notes {
        let _ = writeln!(md, "- {n}");
    }
    md
}

/// Signed difference `ours - reference` of ADE and FDE as text: "wins by"
/// when both are lower, "loses by" when both are higher, "mixed" otherwise.
fn versus(ours: (f64, f64), reference: (f64, f64)) -> String {
    let (da, df) = (ours.0 - reference.0, ours.1 - reference.1);
    let verdict = match (da < 0.0, df < 0.0) {
        (true, true) => "wins",
        (false, false) => "loses",
        _ => "mixed",
    };
    format!("{verdict} ({da:+.2} / {df:+.2})")
}

/// The per-scene standing table: the proposed model's joint ADE / FDE against
/// constant velocity with noise and SGAN-20V-20, and the best of the three.
pub fn render_standing(result: &StudyResult) -> String {
    let mut out = String::from(
        "| scene | proposed | CV + noise | SGAN-20V-20 | lowest ADE / lowest FDE | proposed vs CV + noise | proposed vs SGAN-20V-20 |\n|---|---|---|---|---|---|---|\n",
    );
    for (i, s) in result.splits.iter().enumerate() {
        let joint = |name: &str| s.columns.iter().find(|c| c.name == name).map(|c| Rule::Joint.of(&c.metrics));
        let sgan = SGAN_20V_20.scenes[i];
        let ours = joint(PROPOSED);
        let cv = joint(CV_NOISE);
        let candidates: Vec<(&str, (f64, f64))> = [("proposed", ours), ("CV + noise", cv), ("SGAN-20V-20", Some(sgan))]
            .into_iter()
            .filter_map(|(n, v)| v.map(|v| (n, v)))
            .collect();
        let lowest = |f: fn(&(f64, f64)) -> f64| {
            candidates.iter().min_by(|a, b| f(&a.1).total_cmp(&f(&b.1))).map_or("—", |c| c.0)
        };
        let cell = |v: Option<(f64, f64)>| v.map_or("—".to_string(), |v| format!("{:.2} / {:.2}", v.0, v.1));
        let vs = |r: Option<(f64, f64)>| match (ours, r) {
            (Some(o), Some(r)) => versus(o, r),
            _ => "—".to_string(),
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} / {} | {} | {} |",
            s.split.display_name(),
            cell(ours),
            cell(cv),
            cell(Some(sgan)),
            lowest(|v| v.0),
            lowest(|v| v.1),
            vs(cv),
            vs(Some(sgan))
        );
    }
    out
}

fn figure_dir_name(out: &Path) -> String {
    out.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "figures".into())
}

/// The figure directory beside the page.
pub fn figure_dir(out: &Path) -> PathBuf {
    out.with_file_name(figure_dir_name(out))
}

/// Windows with 3 to 6 scored pedestrians, `count` of them spread evenly.
fn figure_windows(windows: &[Window], count: usize) -> Vec<&Window> {
    let candidates: Vec<&Window> = windows.iter().filter(|w| (3..=6).contains(&w.scored_count())).collect();
    let pool = if candidates.is_empty() { windows.iter().collect() } else { candidates };
    let step = (pool.len() / count.max(1)).max(1);
    pool.into_iter().step_by(step).take(count).collect()
}

/// Draws the sampled-futures figure of every split with a model, and the
/// selection curves of the training logs.
pub fn write_figures(result: &StudyResult, inputs: &StudyInputs) -> Result<Vec<PathBuf>, EthUcyStudyError> {
    let dir = figure_dir(&inputs.out);
    let mut written = Vec::new();
    for s in result.splits.iter().filter(|s| s.training.is_some()) {
        let Some((_, model_dir)) = inputs.models.iter().find(|(sp, _)| *sp == s.split) else { continue };
        let model = load_model(model_dir, Some("pedestrian"))?;
        let proposed = SceneModel { scene: scene_of(&model.card)?, sampler: &model.predictor };
        let data = SplitData::read(&inputs.data_dir, TrainingScenes::Split(s.split))?;
        let test = benchmark_windows(&data.test);
        let mut panels = Vec::new();
        for w in figure_windows(&test, inputs.figure_windows) {
            let index = test.iter().position(|x| std::ptr::eq(x, w)).unwrap_or(0);
            let mut rng = rand::SeedableRng::seed_from_u64(window_seed(inputs.seed, index));
            let samples = proposed.predict(w, BEST_OF, &mut rng)?;
            let pt = |p: [f64; 2]| (p[0], p[1]);
            let agents = w
                .scored
                .iter()
                .enumerate()
                .map(|(i, p)| CrowdAgent {
                    history: p.positions[..OBS_STEPS].iter().copied().map(pt).collect(),
                    truth: p.positions[OBS_STEPS..].iter().copied().map(pt).collect(),
                    samples: (0..samples.samples)
                        .map(|k| (0..PRED_STEPS).map(|t| pt(samples.at(k, i, t))).collect())
                        .collect(),
                })
                .collect();
            let context = w.context.iter().map(|c| c.observed.iter().flatten().copied().map(pt).collect()).collect();
            let recording = data.test.get(w.recording).map_or("", |r| r.name.as_str());
            panels.push(CrowdPanel { title: format!("{recording}, frame {}", w.obs_last_frame), agents, context });
        }
        let figure = Figure::new(
            format!("{}: 20 joint samples of the proposed model (test windows)", s.split.display_name()),
            "x (m)",
            "y (m)",
        )
        .with_size(1350, 520);
        let path = dir.join(format!("{}-samples.svg", s.split.name()));
        crowd_futures(&path, &figure, &panels, panels.len().max(1))?;
        written.push(path);
    }
    if let Some(runs) = &inputs.runs_dir {
        let mut series = Vec::new();
        for split in Split::ALL {
            let Ok(text) = std::fs::read_to_string(runs.join(split.name()).join("eval.jsonl")) else { continue };
            let points: Vec<(f64, f64)> = text
                .lines()
                .filter_map(|l| serde_json::from_str::<gantrack_learn::train::trainer::EvalRecord>(l).ok())
                .filter_map(|r| Some((r.iteration as f64, r.selection_score?)))
                .collect();
            if !points.is_empty() {
                series.push(Series::new(split.display_name(), points));
            }
        }
        if !series.is_empty() {
            let figure =
                Figure::new("Validation selection score during training", "iteration", "mean of joint ADE and FDE (m)");
            let path = dir.join("selection-curves.svg");
            line_plot(&path, &figure, &series, &LinePlotOptions { markers: true, ..Default::default() })?;
            written.push(path);
        }
    }
    Ok(written)
}

/// Runs the study, writes the page, its figures and `<page>.json` (the typed result).
pub fn write_study(inputs: &StudyInputs, progress: StudyProgress<'_>) -> Result<StudyResult, EthUcyStudyError> {
    let result = run_study(inputs, progress)?;
    write_figures(&result, inputs)?;
    let md = render_markdown(&result, inputs);
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| EthUcyStudyError::Io { path, source }
    };
    if let Some(parent) = inputs.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io(parent))?;
    }
    gantrack_core::model::tensor_file::write_atomically(&inputs.out, md.as_bytes()).map_err(|e| {
        EthUcyStudyError::Io { path: inputs.out.display().to_string(), source: std::io::Error::other(e.to_string()) }
    })?;
    let json_path = figure_dir(&inputs.out).join("results.json");
    let json = serde_json::to_string_pretty(&result).map_err(|e| EthUcyStudyError::Io {
        path: json_path.display().to_string(),
        source: std::io::Error::other(e),
    })?;
    std::fs::create_dir_all(figure_dir(&inputs.out)).map_err(io(&figure_dir(&inputs.out)))?;
    gantrack_core::model::tensor_file::write_atomically(&json_path, json.as_bytes()).map_err(|e| {
        EthUcyStudyError::Io { path: json_path.display().to_string(), source: std::io::Error::other(e.to_string()) }
    })?;
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics(v: f64) -> Metrics {
        Metrics {
            windows: 1,
            ped_windows: 2,
            joint_ade: v,
            joint_fde: 2.0 * v,
            ped_ade: 0.5 * v,
            ped_fde: v,
            mean_ade: 2.0 * v,
            mean_fde: 4.0 * v,
        }
    }

    fn result(proposed: [f64; 5]) -> StudyResult {
        let splits = Split::ALL
            .iter()
            .zip(proposed)
            .map(|(&split, v)| SplitStudy {
                split,
                windows: 1,
                ped_windows: 2,
                validation_windows: 3,
                cv_noise: CvNoise::NONE,
                cv_noise_validation_score: 0.5,
                cv_noise_selection_score: 0.5,
                cv_selection_score: 0.6,
                training: Some(TrainingInfo {
                    dir: "m".into(),
                    wall_time_s: 3600.0,
                    iterations: 10,
                    snapshot_iteration: 5,
                    validation_score: 0.4,
                }),
                columns: vec![
                    Column { name: PROPOSED.into(), metrics: metrics(v), nll: None },
                    Column { name: CV_NOISE.into(), metrics: metrics(0.5), nll: None },
                ],
            })
            .collect();
        StudyResult { splits, nll_samples: 100, nll_max_ped_windows: 10, seed: 1, elapsed_s: 1.0 }
    }

    fn inputs() -> StudyInputs {
        StudyInputs {
            data_dir: PathBuf::new(),
            models: Vec::new(),
            runs_dir: None,
            selection_ped_windows: 400,
            nll_samples: 100,
            nll_max_ped_windows: 10,
            seed: 1,
            figure_windows: 3,
            command: "cmd".into(),
            notes: vec!["a note".into()],
            out: PathBuf::from("docs/results/eth-ucy.md"),
        }
    }

    #[test]
    fn tables_mark_the_best_and_average_over_scenes() {
        let r = result([0.2, 0.3, 0.4, 0.2, 0.2]);
        let rows = table_rows(&r, Rule::Joint, &[PROPOSED, CV_NOISE, CV], &[SGAN_20V_20]);
        assert_eq!(rows.len(), 3, "CV has no column and is left out");
        let avg = rows[0].average.unwrap();
        assert!((avg.0 - 0.26).abs() < 1e-12 && (avg.1 - 0.52).abs() < 1e-12);
        let table = render_table(&rows);
        assert!(table.contains("| Proposed (cGAN, joint rollout) | **0.20** / **0.40** |"), "{table}");
        assert!(table.contains("0.71 / 1.29"));
    }

    #[test]
    fn the_goal_lines_say_where_it_is_missed() {
        let md = render_markdown(&result([0.2, 0.3, 0.6, 0.2, 0.2]), &inputs());
        assert!(
            md.contains(
                "SGAN-20V-20 in joint ADE and FDE on every scene: no: not on UNIV (0.60 / 1.20 vs 0.56 / 1.18)"
            ),
            "{md}"
        );
        assert!(md.contains("with noise in joint ADE and FDE on every scene: no: not on UNIV"));
        let md = render_markdown(&result([0.2, 0.3, 0.3, 0.2, 0.2]), &inputs());
        assert!(md.contains("SGAN-20V-20 in joint ADE and FDE on every scene: yes, on every scene"));
        assert!(
            md.contains("per-pedestrian average at or below Trajectron++'s 0.32 / 0.55: 0.12 / 0.24 (reached)"),
            "{md}"
        );
        assert!(md.contains("- a note"));
    }

    #[test]
    fn the_standing_table_says_who_is_lowest_and_by_how_much() {
        // Proposed joint 0.60 / 1.20 on UNIV: above CV + noise (0.50 / 1.00) and SGAN (0.56 / 1.18).
        let table = render_standing(&result([0.2, 0.3, 0.6, 0.2, 0.2]));
        assert!(
            table.contains(
                "| UNIV | 0.60 / 1.20 | 0.50 / 1.00 | 0.56 / 1.18 | CV + noise / CV + noise | loses (+0.10 / +0.20) | loses (+0.04 / +0.02) |"
            ),
            "{table}"
        );
        assert!(table.contains(
            "| ETH | 0.20 / 0.40 | 0.50 / 1.00 | 0.71 / 1.29 | proposed / proposed | wins (-0.30 / -0.60) |"
        ));
        assert_eq!(versus((0.3, 0.9), (0.4, 0.8)), "mixed (-0.10 / +0.10)");
    }
}
