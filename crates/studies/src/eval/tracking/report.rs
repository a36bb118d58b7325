//! The tracking study's page: figures first, then the text, from a computed [`TrackingStudy`].

use std::path::Path;

use super::ambiguous::{DRAWS_PER_STEP, LOST_MASS};
use super::*;

fn band_panels(example: &TrackExample) -> Vec<BandPanel> {
    (0..2)
        .map(|k| BandPanel {
            y_label: if k == 0 { "x (prey)".into() } else { "y (predator)".into() },
            time: example.time.clone(),
            truth: Some(example.truth.iter().map(|v| v[k]).collect()),
            measurements: example.time.iter().zip(&example.measurements).map(|(t, z)| (*t, z[k])).collect(),
            mean: example.mean.iter().map(|v| v[k]).collect(),
            lower: example.lower.iter().map(|v| v[k]).collect(),
            upper: example.upper.iter().map(|v| v[k]).collect(),
        })
        .collect()
}

/// Writes the figures into `figures` and the report to `markdown`.
pub fn write_tracking_report(
    study: &TrackingStudy,
    claim: Option<&TrackingStudy>,
    markdown: &Path,
    figures: &Path,
) -> Result<(), TrackingStudyError> {
    std::fs::create_dir_all(figures).map_err(io_error(figures))?;
    let o = &study.options;
    let mut fig_links = Vec::new();
    for ex in &study.examples {
        let file = figures.join(format!("fig2d-{}.svg", slug(&ex.proposal)));
        let title = format!("Tracking with the {} proposal, {} particles", ex.proposal, o.particles);
        let fig = Figure::new(title, "time", "population").with_size(900, 650);
        let opts = BandOptions { band_name: "90% credible interval".into(), ..Default::default() };
        band_plot(&file, &fig, &band_panels(ex), &opts)?;
        fig_links.push((ex.proposal.clone(), link(markdown, &file)));
    }
    let steps: Vec<f64> = (1..=o.horizon).map(|t| t as f64).collect();
    let rmse_file = figures.join("rmse-by-step.svg");
    let series: Vec<Series> = study
        .proposals
        .iter()
        .map(|p| Series::new(p.proposal.clone(), steps.iter().copied().zip(p.rmse_by_step.iter().copied()).collect()))
        .collect();
    line_plot(
        &rmse_file,
        &Figure::new(format!("RMSE of the posterior mean over {} systems", o.systems), "step", "RMSE"),
        &series,
        &LinePlotOptions { legend: LegendPosition::UpperLeft, ..Default::default() },
    )?;
    let coverage_file = figures.join("coverage-by-step.svg");
    let mut series: Vec<Series> = study
        .proposals
        .iter()
        .map(|p| {
            Series::new(p.proposal.clone(), steps.iter().copied().zip(p.coverage_by_step.iter().copied()).collect())
        })
        .collect();
    series.push(Series::new("nominal 90%", vec![(1.0, 0.9), (o.horizon as f64, 0.9)]).with_color(Rgb(0, 0, 0)));
    line_plot(
        &coverage_file,
        &Figure::new("Coverage of the 90% credible interval", "step", "coverage"),
        &series,
        &LinePlotOptions { y_range: Some((0.0, 1.0)), legend: LegendPosition::LowerLeft, ..Default::default() },
    )?;
    let mut ambiguous_links = Vec::new();
    for ex in &study.ambiguous_examples {
        let file = figures.join(format!("ambiguous-{}.svg", slug(&ex.filter)));
        let series = vec![
            Series::new("posterior draws", ex.draws.clone()).with_color(palette_color(0)),
            Series::new("truth", dense_path(&ex.time, &ex.truth_y)).with_color(Rgb(20, 20, 20)),
            Series::new("decoy", dense_path(&ex.time, &ex.decoy_y)).with_color(palette_color(3)),
        ];
        let fig = Figure::new(
            format!("Ambiguous start, {} (run {})", ex.filter, study.ambiguous_example_run),
            "time",
            "y (predator)",
        );
        scatter_plot(&file, &fig, &series, &ScatterOptions { radius: 2, opacity: 0.35, ..Default::default() })?;
        ambiguous_links.push((ex.filter.clone(), link(markdown, &file)));
    }
    let mass_file = figures.join("ambiguous-true-mass.svg");
    if !study.ambiguous.is_empty() {
        let series: Vec<Series> = study
            .ambiguous
            .iter()
            .map(|m| {
                Series::new(
                    m.filter.clone(),
                    steps.iter().copied().zip(m.mean_true_mass_by_step.iter().copied()).collect(),
                )
            })
            .collect();
        line_plot(
            &mass_file,
            &Figure::new(format!("Posterior mass on the true mode, mean of {} runs", o.ambiguous_runs), "step", "mass"),
            &series,
            &LinePlotOptions { y_range: Some((0.0, 1.0)), legend: LegendPosition::LowerRight, ..Default::default() },
        )?;
    }
    let links = FigureLinks {
        proposals: fig_links,
        rmse: link(markdown, &rmse_file),
        coverage: link(markdown, &coverage_file),
        ambiguous: ambiguous_links,
        mass: link(markdown, &mass_file),
    };
    let mut text = render_markdown(study, &links);
    if let Some(claim) = claim {
        let section = render_claim(claim);
        text = match text.find("## Reproduce") {
            Some(at) => format!("{}{section}\n{}", &text[..at], &text[at..]),
            None => format!("{text}\n{section}"),
        };
    }
    if let Some(dir) = markdown.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    }
    std::fs::write(markdown, text).map_err(io_error(markdown))
}

/// The section on the paper's claim that the generator alone is a sufficient implicit proposal:
/// the stochastic system tracked at the process noise the stochastic model was trained on.
pub fn render_claim(claim: &TrackingStudy) -> String {
    use std::fmt::Write as _;
    let o = &claim.options;
    let mut md = String::new();
    let _ = writeln!(md, "## The paper's claim: the generator alone as the proposal\n");
    let _ = writeln!(
        md,
        "The paper uses the generator as a sufficient implicit proposal. Its fair test is a truth the generator was trained on: the stochastic system at the process noise σ = {} that {} was trained on (the card's training process noise: {}), tracked with that model and no added noise, {} systems x {} steps, {} particles, the same measurements (σ_z = {}) and filter as above; beside it the same generator with relative noise calibrated as above, the oracle (the exact model) and constant velocity. Raw measurement RMSE {:.4}.\n",
        o.process_noise,
        claim.model,
        claim.model_process_noise,
        o.systems,
        o.horizon,
        o.particles,
        o.measurement_std,
        claim.measurement_rmse
    );
    let _ =
        writeln!(md, "| proposal | RMSE | per-system RMSE: median / p90 / max | 90 % coverage | mean ESS | failed |");
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for p in &claim.proposals {
        let q = p.system_rmse_quantiles;
        let _ = writeln!(
            md,
            "| {} | {:.4} | {:.4} / {:.4} / {:.4} | {:.1} % | {:.1} | {} |",
            p.proposal,
            p.rmse,
            q[0],
            q[1],
            q[2],
            100.0 * p.coverage,
            p.mean_ess,
            p.failures
        );
    }
    if let Some(g) = claim.generator_target() {
        let c = &claim.calibration;
        let _ = writeln!(
            md,
            "\nThe generator alone: RMSE {:.4} = {:.2} x the oracle's, coverage {:.1} % (target 85-95 %). On 2000 simulated windows of this very system its one-step spread (log scale) is ({:.4}, {:.4}) against an error of its mean prediction of ({:.4}, {:.4}): trained on the truth's own noise, {}.",
            g.rmse,
            g.oracle_ratio,
            100.0 * g.coverage,
            c.spread[0],
            c.spread[1],
            c.mean_error_rms[0],
            c.mean_error_rms[1],
            if g.coverage >= *COVERAGE_BAND.start() && g.meets_ratio {
                "its samples are as wide as its error and the claim holds here"
            } else {
                "its samples are still narrower than its error, so as the filter's only noise they leave the posterior too narrow and the claim does not hold at this particle count"
            }
        );
    }
    md
}

/// A path as closely spaced points (the scatter figure has no lines): 8 per interval.
fn dense_path(time: &[f64], values: &[f64]) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(8 * time.len());
    for i in 0..time.len() {
        out.push((time[i], values[i]));
        if i + 1 < time.len() {
            for j in 1..8 {
                let f = j as f64 / 8.0;
                out.push((time[i] + f * (time[i + 1] - time[i]), values[i] + f * (values[i + 1] - values[i])));
            }
        }
    }
    out
}

/// File-name form of a label: the part before any parenthesis, lower case, words joined by '-'.
fn slug(label: &str) -> String {
    let head = label.split('(').next().unwrap_or(label);
    head.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
        .collect::<Vec<_>>()
        .join("-")
}

fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

/// Where the report's figures are, relative to the report.
struct FigureLinks {
    /// One tracked-system figure per proposal: (proposal, link).
    proposals: Vec<(String, String)>,
    /// RMSE by step.
    rmse: String,
    /// Coverage by step.
    coverage: String,
    /// One ambiguous-start figure per filter: (filter, link).
    ambiguous: Vec<(String, String)>,
    /// Mass on the true mode by step.
    mass: String,
}

fn render_markdown(study: &TrackingStudy, links: &FigureLinks) -> String {
    use std::fmt::Write as _;
    let o = &study.options;
    let mut s = String::new();
    let _ = writeln!(s, "# Tracking: mixture particle filter with the generator as proposal (Fig. 2d)\n");
    let _ = writeln!(
        s,
        "Generated by `gantrack-train tracking-study` (seed {}, {:.0} s). Do not edit by hand; rerun the command.\n",
        o.seed, study.elapsed_s
    );
    let _ = writeln!(s, "Model: {}.\n", study.model);
    render_setup(&mut s, study);
    render_results(&mut s, study);
    render_figures(&mut s, links);
    if !study.ambiguous.is_empty() {
        render_ambiguous(&mut s, study, links);
    }
    render_reproduce(&mut s, o);
    s
}

/// The setup: systems, truth, measurements, belief, proposals and filter.
fn render_setup(s: &mut String, study: &TrackingStudy) {
    use std::fmt::Write as _;
    let o = &study.options;
    let _ = writeln!(s, "## Setup\n");
    let _ = writeln!(
        s,
        "- {} random Lotka-Volterra systems (parameters U[3, 5], state U[1, 3]², as in training), each tracked for {} steps \
         (sample period {} time units, {} time units in all) with {} particles.",
        o.systems,
        o.horizon,
        study.sample_period,
        o.horizon as f64 * study.sample_period,
        o.particles
    );
    let _ = writeln!(
        s,
        "- Truth: the stochastic variant of the system with multiplicative process noise σ = {} (about {:.1} % relative \
         spread per sample period), so that the oracle filter is exactly the Bayesian model of the data.",
        o.process_noise,
        100.0 * o.process_noise * study.sample_period.sqrt()
    );
    let _ = writeln!(
        s,
        "- Measurements: x and y every step with absolute Gaussian noise σ_z = {} (the states' standard deviation in the \
         training data is about 0.9, so about 5 %; measured RMSE of the raw measurements {:.4}).",
        o.measurement_std, study.measurement_rmse
    );
    let _ = writeln!(
        s,
        "- Initial belief: the true history window shifted rigidly per particle by N(0, {}²) per component.",
        o.initial_spread
    );
    let _ = writeln!(
        s,
        "- Proposals: the generator alone (its own sample spread is the only noise); the generator plus relative \
         (log-normal) process noise ({:.4}, {:.4}) on (x, y); the oracle (true parameters, process noise σ = {}); constant \
         velocity with process noise {:.4}. Each noise level is fitted on simulated data of the true system, never on the \
         tracked systems: the generator's so that its one-step spread matches the squared log error of its mean \
         prediction (`Var[ln G] + q² = E[(ln y - E ln G)²]`, 2000 windows), the constant velocity's as the RMS second \
         difference of simulated trajectories.",
        study.generator_noise_std[0],
        study.generator_noise_std[1],
        o.oracle_process_noise.unwrap_or(o.process_noise),
        study.cv_noise_std
    );
    let _ = writeln!(
        s,
        "- Filter: the mixture filter with default options (systematic resampling when a component's ESS < 0.5 n, \
         re-clustering every 5 steps, at most 4 components), except for the row \"{}\": the filter `gantrack-serve` \
         builds for a scene that gives only its `measurement_std`, from the card through `TrackingSetup` ({}).\n",
        Kind::CardDefaults.label(),
        describe_card_setup(study)
    );
}

/// The results table, the targets as measured and what explains them.
fn render_results(s: &mut String, study: &TrackingStudy) {
    use std::fmt::Write as _;
    let o = &study.options;
    let _ = writeln!(s, "## Results over {} systems\n", o.systems);
    let _ = writeln!(
        s,
        "| proposal | RMSE | RMSE x | RMSE y | per-system RMSE: median / p90 / max | 90 % coverage | coverage x | coverage y | mean ESS (of {}) | components | ms / step | failed |",
        o.particles
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for p in &study.proposals {
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.4} | {:.4} | {:.4} / {:.4} / {:.4} | {} | {} | {} | {:.1} | {:.2} | {:.2} | {} |",
            p.proposal,
            p.rmse,
            p.rmse_per_component[0],
            p.rmse_per_component[1],
            p.system_rmse_quantiles[0],
            p.system_rmse_quantiles[1],
            p.system_rmse_quantiles[2],
            pct(p.coverage),
            pct(p.coverage_per_component[0]),
            pct(p.coverage_per_component[1]),
            p.mean_ess,
            p.mean_components,
            p.ms_per_step,
            p.failures
        );
    }
    if let Some(targets) = study.targets() {
        let _ = writeln!(s, "\nTargets of the issue, as measured:\n");
        let band = |inside: bool| if inside { "in the band" } else { "outside the band" };
        let _ = writeln!(
            s,
            "- Oracle 90 % coverage within 85-95 %: {} ({}).",
            pct(targets.oracle_coverage),
            band(targets.oracle_in_band)
        );
        for g in &targets.generators {
            let _ = writeln!(
                s,
                "- {}: coverage {} ({}); RMSE {:.4} = {:.2} x the oracle's ({} the 1.5 x target).",
                g.proposal,
                pct(g.coverage),
                band(g.coverage_in_band),
                g.rmse,
                g.oracle_ratio,
                if g.meets_ratio { "meets" } else { "misses" }
            );
        }
    }
    let c = &study.calibration;
    let _ = writeln!(
        s,
        "\nWhy the generator alone is not enough here: on 2000 simulated windows of the true system its own one-step \
         spread (log scale) is ({:.4}, {:.4}) on (x, y), while the error of its mean one-step prediction is ({:.4}, {:.4}), \
         which includes the truth's process noise that the model never saw in training (it was trained on the \
         {} system). A filter whose proposal is narrower than its error cannot follow the measurements: its particles stay \
         in a tight cloud that lags the truth, with high ESS and intervals that miss. The relative noise ({:.4}, {:.4}) \
         closes that gap; it is a property of the proposal fitted on simulated data, not of the tracked systems.",
        c.spread[0],
        c.spread[1],
        c.mean_error_rms[0],
        c.mean_error_rms[1],
        if study.model_process_noise > 0.0 { "stochastic" } else { "deterministic" },
        study.generator_noise_std[0],
        study.generator_noise_std[1]
    );
    if let Some(cv) = study.proposal("constant velocity") {
        let _ = writeln!(
            s,
            "\nConstant velocity (RMSE {:.4}, worse than the raw measurements' {:.4}) loses lock near the population peaks, \
             where the true accelerations are several times the RMS value its noise is fitted to; it then follows \
             the measurements again after a few steps (see its figure).",
            cv.rmse, study.measurement_rmse
        );
    }
    let _ = writeln!(
        s,
        "\nRMSE and coverage are over all systems, steps and both components; the 90 % interval is the equal-tailed \
         weighted-quantile interval of each marginal of the whole mixture. ESS is measured after the measurement update \
         (before resampling) and summed over components.\n"
    );
}

/// The tracked-system figures and the by-step curves.
fn render_figures(s: &mut String, links: &FigureLinks) {
    use std::fmt::Write as _;
    let _ = writeln!(s, "## Figures\n");
    for (name, l) in &links.proposals {
        let _ = writeln!(s, "System 0 tracked with the {name} proposal (truth, measurements, mean, 90 % interval):\n");
        let _ = writeln!(s, "![{name}]({l})\n");
    }
    let _ = writeln!(s, "RMSE and coverage by step:\n\n![rmse]({})\n\n![coverage]({})\n", links.rmse, links.coverage);
}

/// The ambiguous-start experiment: setup, table, comparison and figures.
fn render_ambiguous(s: &mut String, study: &TrackingStudy, links: &FigureLinks) {
    use std::fmt::Write as _;
    let o = &study.options;
    let _ = writeln!(s, "## Ambiguous start: single particle filter vs mixture\n");
    let _ = writeln!(
        s,
        "{runs} runs on random systems. With only the prey x observed, `x\' = x (a - b y)`, `y\' = y (c x - d)` cannot \
         tell the system (a, b, c, d) at (x, y) from the system (a, b/k, c, d) at (x, k y): both give exactly the same \
         prey path, also under the multiplicative process noise. Each run starts from two equally weighted hypotheses, the \
         true history window and the decoy window (the same prey, k times the predators; k = b / b\' with the decoy\'s \
         b\' drawn from the training range so that k or 1/k is at least {ratio}), each spread by {spread} % of its state. \
         For the first {amb} steps only the prey is measured (σ = {noise}); the exact posterior then gives each hypothesis \
         1/2. From step {dec} on the predators are measured too, which decides. Two proposals: the generator (with \
         its calibrated noise), for which each particle\'s own history says which system it is in; and a two-system \
         oracle, the exact model of the scenario, which knows both candidate systems and moves each particle by the \
         true dynamics of the one that fits its own last transition. Filters: a single filter (one component, both \
         hypotheses resampled together), the default mixture (one component per hypothesis to start, re-clustered \
         every 5 steps) and a mixture without re-clustering. Same {n} particles, seeds and measurements for all.\n",
        runs = o.ambiguous_runs,
        ratio = o.decoy_min_ratio,
        spread = 100.0 * o.ambiguous_spread,
        amb = o.ambiguous_steps,
        noise = o.ambiguous_measurement_std,
        dec = o.ambiguous_steps + 1,
        n = o.particles
    );
    let _ = writeln!(
        s,
        "| filter | runs | mass on the true mode >= 1 % to step {a} | >= 5 % of the particles on it at step {a} | \
         particles on it at step {a} | abs(mass - 1/2) at step {a} | right at step {d} | RMSE steps {d}-{e} | ended on it | failed |",
        a = o.ambiguous_steps,
        d = o.ambiguous_steps + 1,
        e = o.ambiguous_steps + 5
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for m in &study.ambiguous {
        let r = m.runs.max(1) as f64;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.1} | {:.3} | {} | {:.4} | {} | {} |",
            m.filter,
            m.runs,
            pct(m.kept_until_decision as f64 / r),
            pct(m.represented_at_decision as f64 / r),
            m.mean_true_particles_at_decision,
            m.mean_imbalance_at_decision,
            pct(m.decided_at_once as f64 / r),
            m.rmse_after_decision,
            pct(m.ended_on_truth as f64 / r),
            m.failures
        );
    }
    let _ = writeln!(
        s,
        "\nMass on the true mode: the posterior weight of the particles whose predator count is closer to the truth\'s \
         than to the decoy\'s. Kept: that mass never fell below {} (one particle in 100) during the prey-only steps. \
         Right at step {}: above 1/2 right after the first predator measurement. Ended on it: above 1/2 at the last \
         step. Means over runs.\n",
        LOST_MASS,
        o.ambiguous_steps + 1
    );
    for c in study.ambiguous_comparisons() {
        let _ = writeln!(
            s,
            "- {}: the true hypothesis is still represented (>= 5 % of the particles) when the predators are \
             first measured in {} of the runs with the mixture and {} with the single filter; the first predator \
             measurement puts the mass on it in {} vs {}; RMSE over the next five steps {:.4} vs {:.4}.",
            c.proposal,
            pct(c.represented[0]),
            pct(c.represented[1]),
            pct(c.decided_at_once[0]),
            pct(c.decided_at_once[1]),
            c.rmse_after_decision[0],
            c.rmse_after_decision[1]
        );
    }
    let _ = writeln!(
        s,
        "\nBoth kinds of filter carry the same evidence; the mixture differs in keeping a full particle budget on each \
         hypothesis whatever its weight, where the single filter\'s particles follow the weights (systematic \
         resampling adds little drift of its own). So the difference shows in the runs where the true hypothesis\'s \
         weight dips to a few percent before the decision: the single filter then has few or no particles left there. \
         The weights themselves are Monte Carlo estimates and wander away from the exact 1/2 (column abs(mass - 1/2)) \
         in all filters, and re-clustering can merge the two components where the two predator paths come close \
         (the prey trough), after which the mixture behaves like a single filter. With the generator the two \
         hypotheses are not exactly equivalent under the model (it only approximates each system\'s dynamics), so \
         the evidence can drift to one of them, not always the true one, in every filter.\n"
    );
    let _ = writeln!(s, "![true mass]({})\n", links.mass);
    let _ = writeln!(
        s,
        "Run {} (the first where the generator's single filter lost the true mode and its mixture kept it, else run \
         0), {} posterior draws of y per step:\n",
        study.ambiguous_example_run, DRAWS_PER_STEP
    );
    for (name, l) in &links.ambiguous {
        let _ = writeln!(s, "![{name}]({l})\n");
    }
}

/// The command that regenerates the page.
fn render_reproduce(s: &mut String, o: &TrackingStudyOptions) {
    use std::fmt::Write as _;
    let _ = writeln!(s, "## Reproduce\n");
    let _ = writeln!(
        s,
        "```\ncargo run --release --bin gantrack-train -- tracking-study --model <model dir> --systems {} --particles {} \
         --horizon {} --measurement-std {} --process-noise {} --ambiguous-runs {} --seed {}\n```",
        o.systems, o.particles, o.horizon, o.measurement_std, o.process_noise, o.ambiguous_runs, o.seed
    );
}

pub(crate) fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> TrackingStudyError + '_ {
    move |source| TrackingStudyError::Io { path: path.display().to_string(), source }
}

/// The link to a figure from the report: relative to the report's directory if possible.
pub(crate) fn link(markdown: &Path, figure: &Path) -> String {
    let dir = markdown.parent().unwrap_or_else(|| Path::new(""));
    figure.strip_prefix(dir).unwrap_or(figure).display().to_string()
}
