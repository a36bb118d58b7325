use super::*;
use gantrack_core::systems::lotka_volterra::LotkaVolterra;
use gantrack_infer::rollout::{RolloutError, check_histories};

/// The true one-step action of a fixed system from the newest state (an "ideal generator"
/// that happens to know the parameters), plus small noise; no network, so tests are fast.
struct TrueIncrement {
    params: LvParams,
    settings: LvSettings,
}

impl ActionSampler for TrueIncrement {
    fn history_len(&self) -> usize {
        self.settings.history_len
    }
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        2
    }
    fn sample_actions(
        &self,
        histories: &[f32],
        rows: usize,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError> {
        let h = self.settings.history_len;
        check_histories(histories, rows, h, 2)?;
        for r in 0..rows {
            let s = [histories[(r * h + h - 1) * 2] as f64, histories[(r * h + h - 1) * 2 + 1] as f64];
            let n = self.params.advance_noisy(&self.settings, s, rng);
            out[r * 2] = (n[0] - s[0]) as f32;
            out[r * 2 + 1] = (n[1] - s[1]) as f32;
        }
        Ok(())
    }
}

fn tiny_model() -> TrackedModel {
    let settings = LvSettings::default();
    TrackedModel {
        sampler: Arc::new(TrueIncrement {
            params: LvParams { a: 4.0, b: 4.0, c: 4.0, d: 4.0 },
            settings: LvSettings::stochastic(0.1),
        }),
        system: Arc::new(LotkaVolterra { settings: settings.clone() }),
        settings,
        description: "test sampler".into(),
        tracking: None,
    }
}

fn tiny_options() -> TrackingStudyOptions {
    TrackingStudyOptions {
        systems: 3,
        particles: 30,
        horizon: 8,
        ambiguous_runs: 2,
        ambiguous_steps: 5,
        generator_process_noise: Some(0.02),
        ..Default::default()
    }
}

#[test]
fn study_runs_and_writes_the_report_and_figures() {
    let dir = std::env::temp_dir().join(format!("gantrack-tracking-study-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut lines = Vec::new();
    let study = run_tracking_study(&tiny_model(), &tiny_options(), &mut |l| lines.push(l.to_string())).unwrap();
    let names: Vec<&str> = study.proposals.iter().map(|p| p.proposal.as_str()).collect();
    assert_eq!(
        names,
        [
            "generator",
            "generator + relative process noise",
            "generator with the card's tracking defaults (as served)",
            "oracle (true dynamics + process noise)",
            "constant velocity"
        ]
    );
    assert_eq!(study.generator_noise_std, [0.02, 0.02]);
    for p in &study.proposals {
        assert_eq!(p.runs + p.failures, 3);
        assert!(p.rmse.is_finite() && p.rmse > 0.0, "{p:?}");
        assert!((0.0..=1.0).contains(&p.coverage));
        // The card row runs the card's particle count (the fallback's 100: the tiny model has no defaults).
        let particles = if p.proposal == Kind::CardDefaults.label() { 100.0 } else { 30.0 };
        assert!(p.mean_ess >= 1.0 && p.mean_ess <= particles + 1e-9, "{p:?}");
        assert_eq!(p.rmse_by_step.len(), 8);
    }
    assert_eq!(study.ambiguous.len(), 6);
    assert_eq!(study.ambiguous_examples.len(), 2, "figures of the generator's single filter and mixture");
    assert!(study.ambiguous.iter().all(|m| m.runs == 2));
    assert!(lines.iter().any(|l| l.contains("3/3 systems")));
    let md = dir.join("tracking.md");
    write_tracking_report(&study, Some(&study), &md, &dir.join("tracking")).unwrap();
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(text.contains("| generator |") && text.contains("tracking/fig2d-generator.svg"), "{text}");
    let claim_at = text.find("## The paper's claim").expect("the claim section");
    assert!(claim_at < text.find("## Reproduce").unwrap(), "the claim comes before the reproduce section");
    for f in [
        "fig2d-generator.svg",
        "fig2d-generator-relative-process-noise.svg",
        "fig2d-oracle.svg",
        "ambiguous-single-pf-generator-rel-noise.svg",
        "ambiguous-mixture-generator-rel-noise.svg",
        "rmse-by-step.svg",
        "coverage-by-step.svg",
        "ambiguous-true-mass.svg",
    ] {
        assert!(dir.join("tracking").join(f).exists(), "{f}");
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn study_is_reproducible() {
    let a = run_tracking_study(&tiny_model(), &tiny_options(), &mut |_| {}).unwrap();
    let b = run_tracking_study(&tiny_model(), &tiny_options(), &mut |_| {}).unwrap();
    let strip = |s: &TrackingStudy| s.proposals.iter().map(|p| (p.rmse, p.coverage, p.mean_ess)).collect::<Vec<_>>();
    assert_eq!(strip(&a), strip(&b));
    assert_eq!(
        a.ambiguous.iter().map(|m| m.kept_until_decision).collect::<Vec<_>>(),
        b.ambiguous.iter().map(|m| m.kept_until_decision).collect::<Vec<_>>()
    );
}

/// The correctly specified oracle filter must be calibrated: over many systems its 90 %
/// intervals cover close to 90 % (a loose band: 40 systems x 30 steps x 2 components).
#[test]
fn oracle_filter_is_calibrated() {
    let options =
        TrackingStudyOptions { systems: 40, particles: 100, horizon: 30, ambiguous_runs: 0, ..Default::default() };
    let study = run_tracking_study(&tiny_model(), &options, &mut |_| {}).unwrap();
    let oracle = study.proposals.iter().find(|p| p.proposal.starts_with("oracle")).unwrap();
    assert!((0.8..=0.97).contains(&oracle.coverage), "oracle coverage {}", oracle.coverage);
    assert!(
        oracle.rmse < study.measurement_rmse,
        "filtering beats raw measurements: {} vs {}",
        oracle.rmse,
        study.measurement_rmse
    );
}

/// An action sampler that always proposes "no change", optionally with relative noise.
struct Standstill(f32);
impl ActionSampler for Standstill {
    fn history_len(&self) -> usize {
        LvSettings::default().history_len
    }
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        2
    }
    fn sample_actions(
        &self,
        histories: &[f32],
        rows: usize,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> Result<(), RolloutError> {
        let h = self.history_len();
        for r in 0..rows {
            for k in 0..2 {
                let x = histories[(r * h + h - 1) * 2 + k];
                out[r * 2 + k] = x * ((self.0 * rng.sample::<f32, _>(StandardNormal)).exp() - 1.0);
            }
        }
        Ok(())
    }
}

#[test]
fn generator_noise_calibration_matches_the_missing_spread() {
    let settings = LvSettings::stochastic(0.1);
    let model = |spread: f32| TrackedModel { sampler: Arc::new(Standstill(spread)), ..tiny_model() };
    // A noiseless "no change" model needs all of the log increment's spread.
    let q = calibrate_generator_noise(&model(0.0), &settings, 7).unwrap().noise;
    let mut rng = StdRng::seed_from_u64(8);
    let mut sq = [0.0; 2];
    for _ in 0..4000 {
        let offset = rng.random_range(0..=settings.train_offset_span);
        let t = LvTrajectory::sample(&settings, offset + 1, &mut rng);
        let path: Vec<[f64; 2]> = t.history.iter().chain(&t.future).copied().collect();
        let end = settings.history_len - 1 + offset;
        for k in 0..2 {
            sq[k] += (path[end + 1][k].ln() - path[end][k].ln()).powi(2) / 4000.0;
        }
    }
    // Independent windows; the log increments are heavy-tailed (prey troughs), hence 25 %.
    for k in 0..2 {
        assert!((q[k] / sq[k].sqrt() - 1.0).abs() < 0.25, "component {k}: {} vs {}", q[k], sq[k].sqrt());
    }
    // A model that already spreads by 0.1 (in log) needs correspondingly less (same windows).
    let noisy = calibrate_generator_noise(&model(0.1), &settings, 7).unwrap();
    assert!((noisy.spread[0] - 0.1).abs() < 0.01 && (noisy.spread[1] - 0.1).abs() < 0.01, "{noisy:?}");
    let q_noisy = noisy.noise;
    for k in 0..2 {
        let expected = (q[k] * q[k] - 0.01).max(0.0).sqrt();
        assert!((q_noisy[k] - expected).abs() < 0.03, "component {k}: {} vs {expected}", q_noisy[k]);
    }
}

#[test]
fn invalid_options_are_rejected() {
    let model = tiny_model();
    for o in [
        TrackingStudyOptions { systems: 0, ..tiny_options() },
        TrackingStudyOptions { measurement_std: 0.0, ..tiny_options() },
        TrackingStudyOptions { decoy_min_ratio: 1.0, ..tiny_options() },
        TrackingStudyOptions { process_noise: f64::NAN, ..tiny_options() },
    ] {
        assert!(run_tracking_study(&model, &o, &mut |_| {}).is_err());
    }
}

#[test]
fn targets_compare_every_generator_row_with_the_oracle() {
    let mut study = run_tracking_study(&tiny_model(), &tiny_options(), &mut |_| {}).unwrap();
    let oracle_rmse = study.proposal("oracle").unwrap().rmse;
    // Set the rows so that each verdict is known: the oracle in the band, the plain generator outside
    // it at twice the oracle's RMSE, the noisy generator inside at 1.4 times.
    for p in &mut study.proposals {
        match p.proposal.as_str() {
            "generator" => (p.coverage, p.rmse) = (0.5, 2.0 * oracle_rmse),
            "generator + relative process noise" => (p.coverage, p.rmse) = (0.9, 1.4 * oracle_rmse),
            name if name.starts_with("oracle") => p.coverage = 0.96,
            _ => {}
        }
    }
    let t = study.targets().unwrap();
    assert_eq!(t.oracle_coverage, 0.96);
    assert!(!t.oracle_in_band, "0.96 lies above 85-95 %");
    let names: Vec<&str> = t.generators.iter().map(|g| g.proposal.as_str()).collect();
    assert_eq!(
        names,
        ["generator", "generator + relative process noise", "generator with the card's tracking defaults (as served)"]
    );
    let (plain, noisy) = (&t.generators[0], &t.generators[1]);
    assert!(!plain.coverage_in_band && !plain.meets_ratio && (plain.oracle_ratio - 2.0).abs() < 1e-12);
    assert!(noisy.coverage_in_band && noisy.meets_ratio && (noisy.oracle_ratio - 1.4).abs() < 1e-12);
    assert_eq!(study.generator_target().unwrap(), *plain);
    study.proposals.retain(|p| !p.proposal.starts_with("oracle"));
    assert!(study.targets().is_none(), "no oracle, no targets");
}

#[test]
fn ambiguous_comparisons_are_shares_of_runs() {
    let study = run_tracking_study(&tiny_model(), &tiny_options(), &mut |_| {}).unwrap();
    let comparisons = study.ambiguous_comparisons();
    let names: Vec<&str> = comparisons.iter().map(|c| c.proposal).collect();
    // The tiny options give the generator's noise, so the ambiguous runs use only the noisy generator.
    assert_eq!(names, ["two-system oracle", "generator + rel. noise"]);
    for c in &comparisons {
        let mixture = study.ambiguous.iter().find(|m| m.filter == format!("mixture, {}", c.proposal)).unwrap();
        let single = study.ambiguous.iter().find(|m| m.filter == format!("single PF, {}", c.proposal)).unwrap();
        assert_eq!(
            c.represented,
            [mixture.represented_at_decision as f64 / 2.0, single.represented_at_decision as f64 / 2.0]
        );
        assert_eq!(c.decided_at_once, [mixture.decided_at_once as f64 / 2.0, single.decided_at_once as f64 / 2.0]);
        assert_eq!(c.rmse_after_decision, [mixture.rmse_after_decision, single.rmse_after_decision]);
    }
}
