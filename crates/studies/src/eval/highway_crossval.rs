//! Cross-validation by window of the highway model on the real windows.
//!
//! The shipped split leaves 5 lane-change cases in its 6 test windows, too few
//! to say whether one model predicts lane changes better than another. Here the
//! windows are cut into `N` folds ([`gantrack_highway::scenes::fold_recordings`]);
//! the proposed model is fine-tuned once per fold (`highway-train --fold K/N`,
//! validation split off the other folds), each fold's model is scored on its own
//! test fold only, and the case scores of all folds are pooled, so every real
//! case is a test case exactly once. Models that never saw real data (CAM, the
//! simulated-only generator) use one sampler for all folds.
//!
//! Beside the pooled Table I, the report gives the paired per-case difference
//! to the reference model (CAM) with a bootstrap interval that resamples whole
//! windows (cases of one window are correlated): the
//! question "does it beat CAM" is answered with the case-to-case noise shown.
//!
//! Invariant: a column's fold-`k` sampler is scored on fold `k`'s test cases
//! only, and the fold assignment is the one `highway-train --fold` trained with
//! (same [`RealDataConfig`], with [`RealDataConfig::fold`] set per fold).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::highway::{
    CaseGroup, CaseScores, FEW_RECORDINGS, GroupScores, HORIZONS_S, INTERVAL_LEVEL, ModelScores, PairedDifference,
    ScoringSettings, case_clusters, horizon_table, paired_case_differences, score_cases, summarize_differences,
    table_one,
};
use super::highway_report::{HighwayStudyError, io};
use crate::plot::{self, BandOptions, BandPanel, Figure, LinePlotOptions, Series};
use gantrack_core::systems::highway::HighwayScene;
use gantrack_highway::dataset::{CrossValidationFold, RealDataConfig, real_data_from_recordings};
use gantrack_highway::scenes::{LabelCounts, SceneCase};
use gantrack_highway::track::Recording;
use gantrack_infer::rollout::ActionSampler;

/// A column of the cross-validation tables.
pub struct FoldColumn {
    /// Column name.
    pub name: String,
    /// Where the column's fold-`k` sampler comes from.
    pub models: FoldModels,
    /// Provenance for the report.
    pub description: String,
}

impl FoldColumn {
    /// A column with given samplers: one per fold (fold order), or one for every fold.
    pub fn given(
        name: impl Into<String>,
        samplers: Vec<Box<dyn ActionSampler>>,
        description: impl Into<String>,
    ) -> Self {
        Self { name: name.into(), models: FoldModels::Given(samplers), description: description.into() }
    }
}

/// How a column gets its sampler for each fold.
pub enum FoldModels {
    /// One sampler per fold (fold order), or one sampler for every fold.
    Given(Vec<Box<dyn ActionSampler>>),
    /// Nested selection: in each fold, the candidate recipe with the lowest
    /// validation score ([`nested_choice`]). The score comes from the fold's
    /// validation windows, so the fold's test windows never choose; every
    /// candidate is also scored on every test fold for the report's recipe table.
    Nested(Vec<RecipeCandidate>),
}

/// A fine-tuning recipe run once per fold, one of the candidates of a nested selection.
pub struct RecipeCandidate {
    /// What the recipe is (e.g. "seed 3, average 0.999").
    pub label: String,
    /// Its model of each fold (fold order).
    pub samplers: Vec<Box<dyn ActionSampler>>,
    /// Its selection score on each fold's validation windows (lower is better),
    /// as its training recorded it.
    pub validation_scores: Vec<f64>,
}

/// The candidate a nested selection takes in `fold`: the lowest validation
/// score, the first candidate on ties. `None` without candidates or when a
/// candidate has no score for the fold.
pub fn nested_choice(candidates: &[RecipeCandidate], fold: usize) -> Option<usize> {
    let scores: Option<Vec<f64>> = candidates.iter().map(|c| c.validation_scores.get(fold).copied()).collect();
    let scores = scores?;
    (0..scores.len()).min_by(|&a, &b| scores[a].total_cmp(&scores[b]).then(a.cmp(&b)))
}

/// Everything the cross-validation report needs.
pub struct CrossValidationInputs {
    /// Columns; the first is the model under study, compared with [`Self::reference`].
    pub columns: Vec<FoldColumn>,
    /// Name of the reference column (CAM).
    pub reference: String,
    /// The real data configuration; its `fold` is set for each fold.
    pub real: RealDataConfig,
    /// Number of folds.
    pub folds: usize,
    /// Sampling and scoring.
    pub scoring: ScoringSettings,
    /// Evaluation seeds.
    pub seeds: Vec<u64>,
    /// Bootstrap resamples of the paired differences.
    pub bootstrap_resamples: usize,
    /// Free-form lines for the "what was run" section.
    pub provenance: Vec<String>,
    /// Output markdown path; figures go to a sibling directory named after its stem.
    pub out: PathBuf,
}

/// Paired differences of one column to the reference for one group of cases.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupDifferences {
    /// The group.
    pub group: CaseGroup,
    /// Centre error per horizon (`None` when the group has no cases).
    pub centre: [Option<PairedDifference>; 5],
    /// Surrounding error per horizon.
    pub surrounding: [Option<PairedDifference>; 5],
}

/// What the report found, for callers and tests.
#[derive(Debug, Clone)]
pub struct CrossValidationSummary {
    /// The markdown written.
    pub markdown: String,
    /// Pooled scores per column.
    pub pooled: Vec<ModelScores>,
    /// Pooled scores of every candidate recipe of the nested column (empty without one).
    pub recipes: Vec<ModelScores>,
    /// The candidate the nested column took in each fold (empty without one).
    pub nested_choices: Vec<usize>,
    /// Test cases per fold.
    pub cases_per_fold: Vec<LabelCounts>,
    /// Centre-error difference of the first column to the reference per group
    /// and horizon.
    pub centre_difference: Vec<(CaseGroup, [Option<PairedDifference>; 5])>,
}

const GROUPS: [CaseGroup; 4] =
    [CaseGroup::LaneKeeping, CaseGroup::LaneChange, CaseGroup::LaneChangeLeft, CaseGroup::LaneChangeRight];

/// One fold's split of the real windows, as its fine-tuning made it.
#[derive(Debug, Clone)]
pub struct FoldSplit {
    /// Training cases.
    pub train: LabelCounts,
    /// Validation cases.
    pub validation: LabelCounts,
    /// Test cases.
    pub test: LabelCounts,
    /// The fold's test windows.
    pub test_recordings: Vec<String>,
}

/// The nested selection of the fine-tuning recipe, as measured.
#[derive(Debug, Clone)]
pub struct NestedSelection {
    /// Index of the nested column.
    pub column: usize,
    /// Pooled scores of every candidate recipe over all test folds.
    pub recipes: Vec<ModelScores>,
    /// The candidate taken in each fold.
    pub choices: Vec<usize>,
    /// Per candidate, the paired lane-change centre difference to the
    /// reference at each horizon.
    pub lane_change_difference: Vec<[Option<PairedDifference>; 5]>,
}

/// Everything the cross-validation measured; [`render_markdown`] turns it into
/// the page without computing anything.
#[derive(Debug, Clone)]
pub struct CrossValidation {
    /// Each fold's split.
    pub folds: Vec<FoldSplit>,
    /// Index of the reference column.
    pub reference: usize,
    /// Pooled scores per column (column order).
    pub pooled: Vec<ModelScores>,
    /// `per_fold[column][fold]`: lane-change centre MAE per horizon (seed mean).
    pub per_fold: Vec<Vec<Option<[f64; 5]>>>,
    /// `differences[column]`: paired differences to the reference per group
    /// (empty for the reference itself).
    pub differences: Vec<Vec<GroupDifferences>>,
    /// `first_vs_other[column - 1][group][h]`: the first column's paired
    /// centre difference to each other column, for lane keeping (0) and lane
    /// changes (1).
    pub first_vs_other: Vec<[[Option<PairedDifference>; 5]; 2]>,
    /// The nested selection, when a column is one.
    pub nested: Option<NestedSelection>,
}

impl CrossValidation {
    /// Test cases per fold.
    pub fn cases_per_fold(&self) -> Vec<LabelCounts> {
        self.folds.iter().map(|f| f.test).collect()
    }
}

/// Scores every column on every fold, pools the folds, writes the markdown
/// report and its figures, and returns what it found. `recordings` are the real
/// windows as loaded (before smoothing); `progress(done, total)` is called after
/// each column's fold is scored.
pub fn write_crossval_report(
    inputs: &CrossValidationInputs,
    recordings: &[Recording],
    progress: &mut dyn FnMut(usize, usize),
) -> Result<CrossValidationSummary, HighwayStudyError> {
    let cv = cross_validate(inputs, recordings, progress)?;
    let fig_dir = figure_dir(&inputs.out);
    std::fs::create_dir_all(&fig_dir).map_err(io(&fig_dir))?;
    let fig_name = fig_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    draw_difference_figure(
        &fig_dir.join("centre-difference.svg"),
        &inputs.columns[0].name,
        &inputs.reference,
        &cv.differences[0],
    )?;
    draw_mae_figure(&fig_dir.join("centre-mae-lane-change.svg"), &cv.pooled, CaseGroup::LaneChange)?;
    draw_mae_figure(&fig_dir.join("centre-mae-lane-keeping.svg"), &cv.pooled, CaseGroup::LaneKeeping)?;
    let md = render_markdown(inputs, &cv, &fig_name);
    std::fs::write(&inputs.out, &md).map_err(io(&inputs.out))?;
    Ok(CrossValidationSummary {
        markdown: md,
        cases_per_fold: cv.cases_per_fold(),
        centre_difference: cv.differences[0].iter().map(|d| (d.group, d.centre)).collect(),
        recipes: cv.nested.as_ref().map(|n| n.recipes.clone()).unwrap_or_default(),
        nested_choices: cv.nested.as_ref().map(|n| n.choices.clone()).unwrap_or_default(),
        pooled: cv.pooled,
    })
}

/// Scores every column on every fold and pools the folds: every number of the
/// report, no prose.
pub fn cross_validate(
    inputs: &CrossValidationInputs,
    recordings: &[Recording],
    progress: &mut dyn FnMut(usize, usize),
) -> Result<CrossValidation, HighwayStudyError> {
    let Some(reference) = inputs.columns.iter().position(|c| c.name == inputs.reference) else {
        return Err(HighwayStudyError::Invalid(format!("no column named {}", inputs.reference)));
    };
    if inputs.columns.len() < 2 || reference == 0 {
        return Err(HighwayStudyError::Invalid("need a model column first and the reference column after it".into()));
    }
    for column in &inputs.columns {
        check_column(column, inputs.folds)?;
    }
    let nested: Vec<(usize, &[RecipeCandidate])> = inputs
        .columns
        .iter()
        .enumerate()
        .filter_map(|(i, c)| match &c.models {
            FoldModels::Nested(candidates) => Some((i, candidates.as_slice())),
            FoldModels::Given(_) => None,
        })
        .collect();
    if nested.len() > 1 {
        return Err(HighwayStudyError::Invalid("at most one column can be a nested selection".into()));
    }
    if inputs.seeds.is_empty() || inputs.bootstrap_resamples == 0 {
        return Err(HighwayStudyError::Invalid("need evaluation seeds and bootstrap resamples".into()));
    }
    // The test cases of every fold, exactly as the fold's fine-tuning split them.
    let mut fold_cases: Vec<Vec<SceneCase>> = Vec::with_capacity(inputs.folds);
    let mut folds = Vec::with_capacity(inputs.folds);
    for index in 0..inputs.folds {
        let fold = CrossValidationFold { index, folds: inputs.folds };
        let config = RealDataConfig { fold: Some(fold), ..inputs.real.clone() };
        let data = real_data_from_recordings(recordings, &config)?;
        let (train, validation, test) = data.cases.counts();
        folds.push(FoldSplit { train, validation, test, test_recordings: data.cases.test_recordings.clone() });
        fold_cases.push(data.cases.test);
    }
    // The pooled case order is fold order; the bootstrap resamples whole windows.
    let clusters = case_clusters(&fold_cases.concat());
    let system = HighwayScene::new();
    // scores[column][seed] = the case scores of all folds, in fold order.
    let mut scores: Vec<Vec<Vec<CaseScores>>> = Vec::with_capacity(inputs.columns.len());
    // per_fold[column][fold] = centre MAE per horizon of the fold's lane changes (seed mean).
    let mut per_fold: Vec<Vec<Option<[f64; 5]>>> = Vec::with_capacity(inputs.columns.len());
    // Nested columns score every candidate on every fold.
    let samplers_per_fold = |column: &FoldColumn| match &column.models {
        FoldModels::Given(_) => 1,
        FoldModels::Nested(candidates) => candidates.len(),
    };
    let total_steps: usize = inputs.columns.iter().map(|c| samplers_per_fold(c) * inputs.folds).sum();
    let mut steps_done = 0;
    // The case scores of one sampler on one fold, per seed.
    let score_fold = |name: &str, sampler: &dyn ActionSampler, cases: &[SceneCase]| {
        inputs
            .seeds
            .iter()
            .map(|&seed| score_cases(name, sampler, &system, cases, &inputs.scoring, seed))
            .collect::<Result<Vec<Vec<CaseScores>>, _>>()
    };
    // recipes[candidate] = (label, case scores per seed of all folds, chosen in which folds), of the nested column.
    let mut recipes: Vec<(String, Vec<Vec<CaseScores>>, Vec<bool>)> = Vec::new();
    for column in &inputs.columns {
        let mut by_seed: Vec<Vec<CaseScores>> = vec![Vec::new(); inputs.seeds.len()];
        let mut folds = Vec::with_capacity(inputs.folds);
        if let FoldModels::Nested(candidates) = &column.models {
            recipes = candidates
                .iter()
                .map(|c| (c.label.clone(), vec![Vec::new(); inputs.seeds.len()], vec![false; inputs.folds]))
                .collect();
        }
        for (k, cases) in fold_cases.iter().enumerate() {
            let fold_scores = match &column.models {
                FoldModels::Given(samplers) => {
                    let sampler = samplers[if samplers.len() == 1 { 0 } else { k }].as_ref();
                    let s = score_fold(&column.name, sampler, cases)?;
                    steps_done += 1;
                    progress(steps_done, total_steps);
                    s
                }
                FoldModels::Nested(candidates) => {
                    let chosen = nested_choice(candidates, k)
                        .ok_or_else(|| HighwayStudyError::Invalid(format!("{}: no candidate", column.name)))?;
                    let mut chosen_scores = Vec::new();
                    for (c, candidate) in candidates.iter().enumerate() {
                        let s = score_fold(&candidate.label, candidate.samplers[k].as_ref(), cases)?;
                        steps_done += 1;
                        progress(steps_done, total_steps);
                        for (pooled, fold) in recipes[c].1.iter_mut().zip(&s) {
                            pooled.extend(fold.iter().cloned());
                        }
                        if c == chosen {
                            recipes[c].2[k] = true;
                            chosen_scores = s;
                        }
                    }
                    chosen_scores
                }
            };
            let fold_lc: Vec<[f64; 5]> = fold_scores
                .iter()
                .filter_map(|s| GroupScores::of(s, CaseGroup::LaneChange).map(|g| g.centre_mae_m))
                .collect();
            for (pooled, fold) in by_seed.iter_mut().zip(fold_scores) {
                pooled.extend(fold);
            }
            folds
                .push((!fold_lc.is_empty()).then(|| {
                    std::array::from_fn(|h| fold_lc.iter().map(|m| m[h]).sum::<f64>() / fold_lc.len() as f64)
                }));
        }
        scores.push(by_seed);
        per_fold.push(folds);
    }
    let pooled: Vec<ModelScores> =
        inputs.columns.iter().zip(scores).map(|(column, by_seed)| pool(&column.name, by_seed)).collect();
    // The case scores now live in `pooled`; pair from there.
    let scores: Vec<&Vec<Vec<CaseScores>>> = pooled.iter().map(|m| &m.per_seed_cases).collect();

    // Paired differences of every column to the reference.
    let mut differences: Vec<Vec<GroupDifferences>> = Vec::new();
    for (ci, column_scores) in scores.iter().enumerate() {
        let mut rows = Vec::new();
        if ci != reference {
            for (gi, &group) in GROUPS.iter().enumerate() {
                let mut centre = [None; 5];
                let mut surrounding = [None; 5];
                for h in 0..5 {
                    let seed = reference_interval_seed(ci, gi, h);
                    let dc =
                        paired_case_differences(column_scores, scores[reference], &clusters, group, |c| c.centre_m[h])?;
                    centre[h] = summarize_differences(&dc, inputs.bootstrap_resamples, seed)?;
                    let ds = paired_case_differences(column_scores, scores[reference], &clusters, group, |c| {
                        c.surrounding_m[h]
                    })?;
                    surrounding[h] = summarize_differences(&ds, inputs.bootstrap_resamples, seed ^ 0x5)?;
                }
                rows.push(GroupDifferences { group, centre, surrounding });
            }
        }
        differences.push(rows);
    }

    // The first column against every other one, paired per case; against the
    // reference, the same draw as the differences above.
    let mut first_vs_other = Vec::with_capacity(scores.len().saturating_sub(1));
    for (oi, other) in scores.iter().enumerate().skip(1) {
        let mut by_group = [[None; 5]; 2];
        for (gi, group) in [CaseGroup::LaneKeeping, CaseGroup::LaneChange].into_iter().enumerate() {
            for (h, cell) in by_group[gi].iter_mut().enumerate() {
                let known = differences[0].iter().find(|d| d.group == group).map(|d| d.centre[h]);
                *cell = match known {
                    Some(known) if oi == reference => known,
                    _ => {
                        let d = paired_case_differences(scores[0], other, &clusters, group, |c| c.centre_m[h])?;
                        let seed = 0xF1_u64 ^ ((oi as u64) << 16) ^ ((gi as u64) << 8) ^ h as u64;
                        summarize_differences(&d, inputs.bootstrap_resamples, seed)?
                    }
                };
            }
        }
        first_vs_other.push(by_group);
    }
    let nested = match nested.first() {
        Some(&(column, _)) => {
            let recipe_scores: Vec<ModelScores> =
                recipes.iter().map(|(label, by_seed, _)| pool(label, by_seed.clone())).collect();
            let choices: Vec<usize> =
                (0..inputs.folds).filter_map(|k| recipes.iter().position(|(_, _, chosen)| chosen[k])).collect();
            let lane_change_difference = recipe_scores
                .iter()
                .map(|r| lane_change_difference(column, r, &pooled[reference], &clusters, inputs.bootstrap_resamples))
                .collect::<Result<Vec<_>, _>>()?;
            Some(NestedSelection { column, recipes: recipe_scores, choices, lane_change_difference })
        }
        None => None,
    };
    Ok(CrossValidation { folds, reference, pooled, per_fold, differences, first_vs_other, nested })
}

/// A candidate recipe's paired lane-change centre difference to the reference
/// per horizon, drawn with the nested column's seeds (a candidate chosen in
/// every fold gets the column's interval).
fn lane_change_difference(
    column: usize,
    recipe: &ModelScores,
    reference: &ModelScores,
    clusters: &[usize],
    resamples: usize,
) -> Result<[Option<PairedDifference>; 5], HighwayStudyError> {
    let lane_change = GROUPS.iter().position(|&g| g == CaseGroup::LaneChange).unwrap_or(0);
    let mut out = [None; 5];
    for (h, cell) in out.iter_mut().enumerate() {
        let d = paired_case_differences(
            &recipe.per_seed_cases,
            &reference.per_seed_cases,
            clusters,
            CaseGroup::LaneChange,
            |c| c.centre_m[h],
        )?;
        *cell = summarize_differences(&d, resamples, reference_interval_seed(column, lane_change, h))?;
    }
    Ok(out)
}

/// The page: prose and tables around the measured `cv`; `fig_name` is the
/// figure directory's name beside the page.
pub fn render_markdown(inputs: &CrossValidationInputs, cv: &CrossValidation, fig_name: &str) -> String {
    let CrossValidation { folds, reference, pooled, per_fold, differences, first_vs_other, nested } = cv;
    let reference = *reference;
    let cases_per_fold = cv.cases_per_fold();
    let mut md = String::new();
    let total = cases_per_fold.iter().fold(LabelCounts::default(), |mut acc, c| {
        acc.lane_keeping += c.lane_keeping;
        acc.lane_change_left += c.lane_change_left;
        acc.lane_change_right += c.lane_change_right;
        acc
    });
    let _ = writeln!(md, "# Highway: {}-fold cross-validation by window on the real US-101 windows\n", inputs.folds);
    let _ = writeln!(
        md,
        "Regenerate with `gantrack-train highway-crossval` (the command is at the end). Every number was measured by that command.\n\n\
         The real windows are cut into {} folds by window, balancing the lane-change cases. Each fold's models were fine-tuned \
         with that fold's windows as their test windows and their validation windows split off the other folds \
         (`gantrack-train highway-train --fold K/{}`, `train-baseline --fold K/N`; the command refuses a model whose card does \
         not name its fold; how each was trained is in the notes at the end). Each fold's model is scored on its own test windows \
         only and the case scores are pooled, so each of the {} real cases (LK/LCL/LCR {}/{}/{}) is a test case exactly once. \
         Columns that never saw real data use one model for every fold. The shipped model is **not** scored here: it was \
         fine-tuned on windows that are test windows here. Scoring is as in `highway.md` (mean of K = {} samples, evaluation \
         seeds {:?}, the spread `±` is over seeds).\n",
        inputs.folds,
        inputs.folds,
        total.total(),
        total.lane_keeping,
        total.lane_change_left,
        total.lane_change_right,
        inputs.scoring.samples,
        inputs.seeds,
    );
    md.push_str("## Folds\n\n| fold | windows | train LK / LCL / LCR | validation LK / LCL / LCR | test LK / LCL / LCR | test windows |\n|---|---|---|---|---|---|\n");
    for (k, f) in folds.iter().enumerate() {
        let (train, validation, test) = (&f.train, &f.validation, &f.test);
        let _ = writeln!(
            md,
            "| {} | {} | {} / {} / {} | {} / {} / {} | {} / {} / {} | {} |",
            CrossValidationFold { index: k, folds: inputs.folds },
            f.test_recordings.len(),
            train.lane_keeping,
            train.lane_change_left,
            train.lane_change_right,
            validation.lane_keeping,
            validation.lane_change_left,
            validation.lane_change_right,
            test.lane_keeping,
            test.lane_change_left,
            test.lane_change_right,
            f.test_recordings.join(", "),
        );
    }
    md.push_str("\n## Models\n\n");
    for column in &inputs.columns {
        let _ = writeln!(md, "- **{}**: {}", column.name, column.description);
    }
    if let (Some(n), Some(FoldModels::Nested(candidates))) =
        (nested, nested.as_ref().and_then(|n| inputs.columns.get(n.column)).map(|c| &c.models))
    {
        md.push_str(&recipe_section(candidates, n, &pooled[reference]));
    }
    let first = &pooled[0];
    let reference_scores = &pooled[reference];
    md.push_str("\n## Verdict against the reference\n\n");
    let _ = writeln!(
        md,
        "Paired per-case difference of the centre MAE, {} − {} (negative: {} is closer), with a {:.0} % bootstrap interval that resamples whole windows ({} resamples; the cases of one window are correlated, so resampling cases alone would give too narrow an interval; with the lane changes in only a few windows the interval is itself rough); *wins* counts the cases where {} is closer.\n",
        first.name,
        inputs.reference,
        first.name,
        100.0 * INTERVAL_LEVEL,
        inputs.bootstrap_resamples,
        first.name
    );
    for GroupDifferences { group, centre, .. } in &differences[0] {
        if !matches!(group, CaseGroup::LaneKeeping | CaseGroup::LaneChange) {
            continue;
        }
        for (h, d) in centre.iter().enumerate() {
            let Some(d) = d else { continue };
            let a = first.stat(*group, |g| g.centre_mae_m[h]).map_or(f64::NAN, |v| v.0);
            let b = reference_scores.stat(*group, |g| g.centre_mae_m[h]).map_or(f64::NAN, |v| v.0);
            let verdict = if d.upper < 0.0 {
                "better, interval below 0"
            } else if d.lower > 0.0 {
                "worse, interval above 0"
            } else if d.mean < 0.0 {
                "lower mean, interval spans 0"
            } else {
                "higher mean, interval spans 0"
            };
            let _ = writeln!(
                md,
                "- {} {} s: {:.2} vs {:.2} m, difference {:+.2} [{:+.2}, {:+.2}] m, wins {}/{} cases ({} windows{}): {verdict}.",
                group.name(),
                HORIZONS_S[h],
                a,
                b,
                d.mean,
                d.lower,
                d.upper,
                d.wins,
                d.cases,
                d.clusters,
                if d.clusters < FEW_RECORDINGS { ", too few for a reliable interval" } else { "" }
            );
        }
    }
    md.push_str("\nLowest and second-lowest pooled mean of all columns (the paper's claim for lane changes is that the proposed model is best at every horizon):\n\n");
    for group in [CaseGroup::LaneKeeping, CaseGroup::LaneChange] {
        for (h, horizon) in HORIZONS_S.iter().enumerate() {
            let ranked = |f: &dyn Fn(&GroupScores) -> f64| {
                let mut values: Vec<(&str, f64)> =
                    pooled.iter().filter_map(|m| m.stat(group, f).map(|(v, _)| (m.name.as_str(), v))).collect();
                values.sort_by(|a, b| a.1.total_cmp(&b.1));
                match values.as_slice() {
                    [first, second, ..] => {
                        format!("{} ({:.3} m; next {} {:.3} m)", first.0, first.1, second.0, second.1)
                    }
                    [first] => format!("{} ({:.3} m)", first.0, first.1),
                    [] => "–".into(),
                }
            };
            let _ = writeln!(
                md,
                "- {} {horizon} s: centre {}, surrounding {}.",
                group.name(),
                ranked(&|g| g.centre_mae_m[h]),
                ranked(&|g| g.surrounding_mae_m[h])
            );
        }
    }
    // The first column against every other one, paired per case.
    let _ = writeln!(
        md,
        "\nPaired per-case centre-MAE difference {} − each other column (m, [{:.0} % window bootstrap interval]; negative: {} closer):\n",
        first.name,
        100.0 * INTERVAL_LEVEL,
        first.name
    );
    md.push_str("| Cases | Horizon (s) |");
    for column in inputs.columns.iter().skip(1) {
        let _ = write!(md, " − {} |", column.name);
    }
    md.push_str("\n|---|---|");
    md.push_str(&"---|".repeat(inputs.columns.len() - 1));
    md.push('\n');
    for (gi, group) in [CaseGroup::LaneKeeping, CaseGroup::LaneChange].into_iter().enumerate() {
        for (h, horizon) in HORIZONS_S.iter().enumerate() {
            let label = if h == 0 { group.name() } else { "" };
            let _ = write!(md, "| {label} | {horizon}.0 |");
            for other in first_vs_other {
                match other[gi][h] {
                    Some(d) => {
                        let _ = write!(md, " {:+.2} [{:+.2}, {:+.2}] |", d.mean, d.lower, d.upper);
                    }
                    None => md.push_str(" – |"),
                }
            }
            md.push('\n');
        }
    }
    let _ = writeln!(md, "\n![paired centre difference]({fig_name}/centre-difference.svg)\n");
    md.push_str("## Pooled Table I (MAE, centre / surrounding)\n\n");
    md.push_str(&table_one(pooled, &GROUPS, |g| g.centre_mae_m, |g| g.surrounding_mae_m));
    let _ = writeln!(
        md,
        "\n![pooled lane-change centre MAE]({fig_name}/centre-mae-lane-change.svg)\n\n![pooled lane-keeping centre MAE]({fig_name}/centre-mae-lane-keeping.svg)\n"
    );
    md.push_str("## Pooled centre MAE split into longitudinal / lateral\n\n");
    md.push_str(&table_one(pooled, &GROUPS, |g| g.centre_longitudinal_mae_m, |g| g.centre_lateral_mae_m));
    md.push_str("\n## Pooled RMSE (centre / surrounding)\n\n");
    md.push_str(&table_one(pooled, &GROUPS, |g| g.centre_rmse_m, |g| g.surrounding_rmse_m));
    md.push_str("\n## Pooled KDE negative log-likelihood of the centre car's true position\n\n");
    md.push_str(&horizon_table(pooled, &GROUPS, |g| g.centre_kde_nll, "nats"));
    md.push_str("\n## Paired differences to the reference, every column\n\n");
    let _ = writeln!(
        md,
        "Mean per-case difference to {} [{:.0} % window bootstrap interval] and wins, centre / surrounding (m).\n",
        inputs.reference,
        100.0 * INTERVAL_LEVEL
    );
    md.push_str("| Column | Cases | Horizon (s) | centre difference | centre wins | surrounding difference | surrounding wins |\n|---|---|---|---|---|---|---|\n");
    for (column, rows) in inputs.columns.iter().zip(differences.iter()) {
        for GroupDifferences { group, centre, surrounding } in rows {
            if !matches!(group, CaseGroup::LaneKeeping | CaseGroup::LaneChange) {
                continue;
            }
            for h in 0..5 {
                let (Some(c), Some(s)) = (centre[h], surrounding[h]) else { continue };
                let label = if h == 0 { group.name() } else { "" };
                let name = if h == 0 && *group == CaseGroup::LaneKeeping { column.name.as_str() } else { "" };
                let _ = writeln!(
                    md,
                    "| {name} | {label} | {}.0 | {:+.2} [{:+.2}, {:+.2}] | {}/{} | {:+.2} [{:+.2}, {:+.2}] | {}/{} |",
                    HORIZONS_S[h], c.mean, c.lower, c.upper, c.wins, c.cases, s.mean, s.lower, s.upper, s.wins, s.cases
                );
            }
        }
    }
    md.push_str("\n## Lane-change centre MAE per fold (m, mean over seeds; 1 / 2 / 3 / 4 / 5 s)\n\n");
    md.push_str("How much a 5-case test set moves: each fold alone is what a single split would have reported.\n\n| fold | LC cases |");
    for column in &inputs.columns {
        let _ = write!(md, " {} |", column.name);
    }
    md.push_str("\n|---|---|");
    md.push_str(&"---|".repeat(inputs.columns.len()));
    md.push('\n');
    for (k, counts) in cases_per_fold.iter().enumerate() {
        let _ = write!(md, "| {}/{} | {} |", k + 1, inputs.folds, counts.lane_changes());
        for column in per_fold {
            match column[k] {
                Some(m) => {
                    let cells: Vec<String> = m.iter().map(|v| format!("{v:.2}")).collect();
                    let _ = write!(md, " {} |", cells.join(" / "));
                }
                None => md.push_str(" – |"),
            }
        }
        md.push('\n');
    }
    md.push_str("\n## What was run\n\n");
    for line in &inputs.provenance {
        let _ = writeln!(md, "- {line}");
    }
    md
}

/// Seed of the bootstrap of column `column`'s difference to the reference for
/// group `GROUPS[group]` at horizon `h`.
fn reference_interval_seed(column: usize, group: usize, h: usize) -> u64 {
    0xC0DE_u64 ^ ((column as u64) << 16) ^ ((group as u64) << 8) ^ h as u64
}

/// The nested selection's section: each fold's validation scores and choice,
/// then each candidate recipe scored on every test fold (not used for the choice).
fn recipe_section(candidates: &[RecipeCandidate], nested: &NestedSelection, reference: &ModelScores) -> String {
    let choices = &nested.choices;
    let mut md = String::from("\n## Nested selection of the fine-tuning recipe\n\n");
    md.push_str(
        "In each fold the proposed column takes the candidate recipe with the lowest selection score on that fold's \
         validation windows (recorded by its training; lower is better). The fold's test windows play no part in the choice.\n\n| fold |",
    );
    for c in candidates {
        let _ = write!(md, " {} |", c.label);
    }
    md.push_str(" chosen |\n|---|");
    md.push_str(&"---|".repeat(candidates.len() + 1));
    md.push('\n');
    for (k, &chosen) in choices.iter().enumerate() {
        let _ = write!(md, "| {}/{} |", k + 1, choices.len());
        for (i, c) in candidates.iter().enumerate() {
            let v = c.validation_scores[k];
            if i == chosen {
                let _ = write!(md, " **{v:.3}** |");
            } else {
                let _ = write!(md, " {v:.3} |");
            }
        }
        let _ = writeln!(md, " {} |", candidates[chosen].label);
    }
    let _ = writeln!(
        md,
        "\nEach candidate recipe on every test fold (what a cross-validation of that recipe alone reports; not used for the choice). \
         Centre MAE (m, mean over seeds) at 1 / 2 / 3 / 4 / 5 s, and the paired lane-change centre difference to {} \
         [{:.0} % window bootstrap interval]:\n",
        reference.name,
        100.0 * INTERVAL_LEVEL
    );
    let _ =
        write!(md, "| recipe | chosen in folds | LK centre MAE | LC centre MAE | LC centre − {} 1 s |", reference.name);
    md.push_str(" 2 s | 3 s | 4 s | 5 s |\n|---|---|---|---|---|---|---|---|---|\n");
    for (i, (candidate, scores)) in candidates.iter().zip(&nested.recipes).enumerate() {
        let chosen: Vec<String> =
            choices.iter().enumerate().filter(|&(_, &c)| c == i).map(|(k, _)| (k + 1).to_string()).collect();
        let maes = |group: CaseGroup| {
            (0..5)
                .map(|h| {
                    scores.stat(group, |g| g.centre_mae_m[h]).map_or("–".to_string(), |(m, _)| format!("{m:.2}"))
                })
                .collect::<Vec<_>>()
                .join(" / ")
        };
        let _ = write!(
            md,
            "| {} | {} | {} | {} |",
            candidate.label,
            if chosen.is_empty() { "–".to_string() } else { chosen.join(", ") },
            maes(CaseGroup::LaneKeeping),
            maes(CaseGroup::LaneChange)
        );
        for d in nested.lane_change_difference.get(i).into_iter().flatten() {
            match d {
                Some(d) => {
                    let _ = write!(md, " {:+.2} [{:+.2}, {:+.2}] |", d.mean, d.lower, d.upper);
                }
                None => md.push_str(" – |"),
            }
        }
        md.push('\n');
    }
    md
}

/// Per-seed case scores as a table column.
fn pool(name: &str, by_seed: Vec<Vec<CaseScores>>) -> ModelScores {
    ModelScores {
        name: name.to_string(),
        per_seed: by_seed
            .iter()
            .map(|s| GROUPS.iter().filter_map(|&g| GroupScores::of(s, g).map(|v| (g, v))).collect())
            .collect(),
        per_seed_cases: by_seed,
    }
}

/// A column has one sampler or one per fold; a nested column has candidates
/// with a model and a finite validation score for every fold, and distinct labels.
fn check_column(column: &FoldColumn, folds: usize) -> Result<(), HighwayStudyError> {
    let invalid = |why: String| Err(HighwayStudyError::Invalid(format!("column {}: {why}", column.name)));
    match &column.models {
        FoldModels::Given(samplers) if samplers.len() != 1 && samplers.len() != folds => {
            invalid(format!("{} samplers for {folds} folds (need 1 or one per fold)", samplers.len()))
        }
        FoldModels::Given(_) => Ok(()),
        FoldModels::Nested(candidates) => {
            if candidates.is_empty() {
                return invalid("a nested selection needs candidates".into());
            }
            for (i, c) in candidates.iter().enumerate() {
                if c.samplers.len() != folds || c.validation_scores.len() != folds {
                    return invalid(format!(
                        "candidate {} has {} models and {} validation scores for {folds} folds",
                        c.label,
                        c.samplers.len(),
                        c.validation_scores.len()
                    ));
                }
                if c.validation_scores.iter().any(|v| !v.is_finite()) {
                    return invalid(format!("candidate {} has a validation score that is not finite", c.label));
                }
                if candidates[..i].iter().any(|o| o.label == c.label) {
                    return invalid(format!("two candidates are labelled {}", c.label));
                }
            }
            Ok(())
        }
    }
}

/// `docs/results/highway-crossval.md` → `docs/results/highway-crossval/`.
fn figure_dir(out: &Path) -> PathBuf {
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "crossval".into());
    out.parent().unwrap_or_else(|| Path::new(".")).join(stem)
}

/// The paired centre difference with its interval over horizons, one panel per case type.
fn draw_difference_figure(
    path: &Path,
    model: &str,
    reference: &str,
    rows: &[GroupDifferences],
) -> Result<(), HighwayStudyError> {
    let mut panels = Vec::new();
    for GroupDifferences { group, centre, .. } in rows {
        if !matches!(group, CaseGroup::LaneKeeping | CaseGroup::LaneChange) {
            continue;
        }
        let present: Vec<(f64, PairedDifference)> =
            HORIZONS_S.iter().zip(centre).filter_map(|(&h, d)| d.map(|d| (h as f64, d))).collect();
        if present.is_empty() {
            continue;
        }
        panels.push(BandPanel {
            y_label: format!("{} (m)", group.name()),
            time: present.iter().map(|(h, _)| *h).collect(),
            truth: Some(vec![0.0; present.len()]),
            measurements: Vec::new(),
            mean: present.iter().map(|(_, d)| d.mean).collect(),
            lower: present.iter().map(|(_, d)| d.lower).collect(),
            upper: present.iter().map(|(_, d)| d.upper).collect(),
        });
    }
    if panels.is_empty() {
        return Ok(());
    }
    let figure = Figure::new(
        format!("Centre MAE difference {model} − {reference}, pooled over folds (below 0: {model} closer)"),
        "prediction horizon (s)",
        "difference (m)",
    )
    .with_size(900, 300 * panels.len() as u32 + 100);
    let options = BandOptions {
        truth_name: "no difference".into(),
        estimate_name: "mean per-case difference".into(),
        band_name: format!("{:.0} % bootstrap interval (resampling windows)", 100.0 * INTERVAL_LEVEL),
        ..BandOptions::default()
    };
    plot::band_plot(path, &figure, &panels, &options)?;
    Ok(())
}

/// Pooled centre MAE of one case type over horizons, a line per column.
fn draw_mae_figure(path: &Path, pooled: &[ModelScores], group: CaseGroup) -> Result<(), HighwayStudyError> {
    let series: Vec<Series> = pooled
        .iter()
        .enumerate()
        .filter_map(|(i, model)| {
            let points: Vec<(f64, f64)> = HORIZONS_S
                .iter()
                .enumerate()
                .filter_map(|(h, &t)| model.stat(group, |g| g.centre_mae_m[h]).map(|(m, _)| (t as f64, m)))
                .collect();
            (!points.is_empty()).then(|| Series::new(model.name.clone(), points).with_color(plot::palette_color(i)))
        })
        .collect();
    if series.is_empty() {
        return Ok(());
    }
    let figure = Figure::new(
        format!("{}: centre MAE pooled over the folds", group.name()),
        "prediction horizon (s)",
        "centre MAE (m)",
    );
    let options =
        LinePlotOptions { markers: true, legend: plot::LegendPosition::UpperLeft, ..LinePlotOptions::default() };
    plot::line_plot(path, &figure, &series, &options)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_highway::simulator::{SimulatorConfig, simulate};
    use gantrack_learn::baselines::cam::{Cam, CamConfig, Extrapolation};

    /// Four short simulated runs stand in for real windows: two folds, CAM
    /// against itself and against a CAM per fold, so the report's pooling and
    /// pairing can be checked exactly (identical samplers differ by exactly 0).
    #[test]
    fn report_pools_the_folds_and_pairs_each_case_with_the_reference() {
        let recordings: Vec<Recording> = (0..4u64)
            .map(|seed| {
                let config = SimulatorConfig {
                    seed: 300 + seed,
                    section_length_m: 300.0,
                    warmup_s: 60.0,
                    duration_s: 40.0,
                    ..SimulatorConfig::default()
                };
                simulate(&config).unwrap().recording
            })
            .collect();
        let dir = std::env::temp_dir().join(format!("gantrack-crossval-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let cam =
            || Box::new(Cam::new(CamConfig::highway(Extrapolation::Quadratic)).unwrap()) as Box<dyn ActionSampler>;
        let with_columns = |columns: Vec<FoldColumn>| CrossValidationInputs {
            columns,
            reference: "CAM".into(),
            // Simulated runs have no pinned split: the seeded folds by recording.
            real: RealDataConfig {
                split: gantrack_highway::dataset::WindowSplit::Seeded(Default::default()),
                ..RealDataConfig::default()
            },
            folds: 2,
            scoring: ScoringSettings { samples: 2, min_k: 1, kde_floor_m: 0.1 },
            seeds: vec![1, 2],
            bootstrap_resamples: 50,
            provenance: vec!["test".into()],
            out: dir.join("cv.md"),
        };
        let inputs = with_columns(vec![
            FoldColumn::given("CAM per fold", vec![cam(), cam()], "test"),
            FoldColumn::given("CAM", vec![cam()], "test"),
        ]);
        let summary = write_crossval_report(&inputs, &recordings, &mut |_, _| {}).unwrap();
        assert_eq!(summary.cases_per_fold.len(), 2);
        let total: usize = summary.cases_per_fold.iter().map(|c| c.total()).sum();
        assert!(total > 0);
        assert_eq!(
            summary.pooled[0].cases(CaseGroup::LaneKeeping) + summary.pooled[0].cases(CaseGroup::LaneChange),
            total
        );
        for (_, row) in &summary.centre_difference {
            for d in row.iter().flatten() {
                assert_eq!((d.mean, d.lower, d.upper, d.wins), (0.0, 0.0, 0.0, 0));
            }
        }
        for needle in ["## Folds", "Pooled Table I", "bootstrap interval", "centre-difference.svg", "| 2/2 |"] {
            assert!(summary.markdown.contains(needle), "missing {needle}");
        }
        assert!(dir.join("cv").join("centre-mae-lane-keeping.svg").exists());
        assert_eq!(std::fs::read_to_string(dir.join("cv.md")).unwrap(), summary.markdown);
        // The numbers are there without the prose: identical samplers give
        // identical per-fold errors and a zero difference to each other, and
        // the page is a pure rendering of them.
        let cv = cross_validate(&inputs, &recordings, &mut |_, _| {}).unwrap();
        assert_eq!(cv.per_fold[0], cv.per_fold[1]);
        assert!(cv.per_fold[0].iter().any(Option::is_some));
        for group in &cv.first_vs_other[0] {
            for d in group.iter().flatten() {
                assert_eq!((d.mean, d.wins), (0.0, 0));
            }
        }
        assert_eq!(render_markdown(&inputs, &cv, "cv"), summary.markdown);
        // A column with a sampler count that is neither 1 nor the fold count is refused.
        let bad = with_columns(vec![
            FoldColumn::given("three", vec![cam(), cam(), cam()], ""),
            FoldColumn::given("CAM", vec![cam()], ""),
        ]);
        assert!(write_crossval_report(&bad, &recordings, &mut |_, _| {}).is_err());

        // Nested selection: each fold takes the candidate with the lower validation
        // score, and the column's case scores are that candidate's, fold by fold.
        let linear =
            || Box::new(Cam::new(CamConfig::highway(Extrapolation::Linear)).unwrap()) as Box<dyn ActionSampler>;
        let candidates = || {
            vec![
                RecipeCandidate {
                    label: "linear".into(),
                    samplers: vec![linear(), linear()],
                    validation_scores: vec![2.0, 1.0],
                },
                RecipeCandidate {
                    label: "quadratic".into(),
                    samplers: vec![cam(), cam()],
                    validation_scores: vec![1.0, 3.0],
                },
            ]
        };
        let nested_column = |candidates| FoldColumn {
            name: "nested".into(),
            models: FoldModels::Nested(candidates),
            description: "test".into(),
        };
        let nested = with_columns(vec![nested_column(candidates()), FoldColumn::given("CAM", vec![cam()], "test")]);
        let summary = write_crossval_report(&nested, &recordings, &mut |_, _| {}).unwrap();
        assert_eq!(summary.nested_choices, vec![1, 0]);
        assert_eq!(summary.recipes.len(), 2);
        let first_fold = summary.cases_per_fold[0].total();
        for s in 0..2 {
            let column = &summary.pooled[0].per_seed_cases[s];
            assert_eq!(column.len(), total);
            assert_eq!(column[..first_fold], summary.recipes[1].per_seed_cases[s][..first_fold]);
            assert_eq!(column[first_fold..], summary.recipes[0].per_seed_cases[s][first_fold..]);
        }
        // Linear and quadratic extrapolation differ, so the test above can fail.
        assert_ne!(summary.recipes[0].per_seed_cases, summary.recipes[1].per_seed_cases);
        for needle in ["## Nested selection of the fine-tuning recipe", "| 1/2 | 2.000 | **1.000** | quadratic |"] {
            assert!(summary.markdown.contains(needle), "missing {needle}");
        }
        // Candidates must cover every fold with a finite score and distinct labels.
        let mut short = candidates();
        short[0].validation_scores.pop();
        let mut infinite = candidates();
        infinite[1].validation_scores[0] = f64::NAN;
        let mut twins = candidates();
        twins[1].label = "linear".into();
        for broken in [short, infinite, twins, Vec::new()] {
            let inputs = with_columns(vec![nested_column(broken), FoldColumn::given("CAM", vec![cam()], "")]);
            assert!(write_crossval_report(&inputs, &recordings, &mut |_, _| {}).is_err());
        }
        let two_nested = with_columns(vec![
            nested_column(candidates()),
            nested_column(candidates()),
            FoldColumn::given("CAM", vec![cam()], ""),
        ]);
        assert!(write_crossval_report(&two_nested, &recordings, &mut |_, _| {}).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn nested_choice_takes_the_lowest_validation_score_and_the_first_on_ties() {
        let candidate = |label: &str, scores: Vec<f64>| RecipeCandidate {
            label: label.into(),
            samplers: Vec::new(),
            validation_scores: scores,
        };
        let candidates = vec![candidate("a", vec![1.0, 2.0, 0.5]), candidate("b", vec![0.5, 2.0, 0.7])];
        assert_eq!(nested_choice(&candidates, 0), Some(1));
        assert_eq!(nested_choice(&candidates, 1), Some(0));
        assert_eq!(nested_choice(&candidates, 2), Some(0));
        assert_eq!(nested_choice(&candidates, 3), None);
        assert_eq!(nested_choice(&[], 0), None);
    }
}
