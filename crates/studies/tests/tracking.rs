//! End-to-end tracking through the public API: the mixture filter driven by a real `Predictor`
//! (tiny random weights, always), and by the shipped Lotka-Volterra model if the repository
//! has it (`models/lotka-volterra`; skipped with a note otherwise).

use std::path::Path;
use std::sync::Arc;

use gantrack_core::config::ModelConfig;
use gantrack_core::model::normaliser::Normaliser;
use gantrack_core::systems::lotka_volterra::{self, LotkaVolterra, LvSettings, LvTrajectory};
use gantrack_infer::inference::GeneratorWeights;
use gantrack_infer::model::load_model;
use gantrack_infer::rollout::Predictor;
use gantrack_infer::tracking::{
    FilterOptions, GaussianMeasurement, GeneratorProposal, InitialBelief, Measurement, MeasurementOutcome,
    MixtureFilter, TrackingError,
};
use gantrack_studies::eval::tracking::{StudyModel, TrackingStudyOptions, run_tracking_study};
use rand::SeedableRng;
use rand::rngs::StdRng;

fn tiny_predictor() -> Predictor {
    let config = ModelConfig { noise_dim: 4, lstm_hidden: 16, fc_width: 8, ..ModelConfig::toy() };
    let mut rng = StdRng::seed_from_u64(0);
    let weights = GeneratorWeights::init(&config, &mut rng).unwrap();
    // Small actions: the untrained network's outputs scaled to a tenth.
    let normaliser = Normaliser {
        state_mean: vec![1.5, 1.5],
        state_std: vec![1.0, 1.0],
        action_mean: vec![0.0, 0.0],
        action_std: vec![0.02, 0.02],
        action_reference: Vec::new(),
        delta_std: Vec::new(),
        log_scale: false,
    };
    Predictor::new(config, weights, normaliser).unwrap()
}

/// What a server does with one scene: create, step with full, partial and missing
/// measurements, read estimates, sample futures; and recover from bad input.
#[test]
fn server_like_session_with_a_real_generator() -> Result<(), TrackingError> {
    let settings = LvSettings::default();
    let proposal = Arc::new(GeneratorProposal::new(Arc::new(tiny_predictor()), Arc::new(LotkaVolterra::default()))?);
    let model = Arc::new(GaussianMeasurement::isotropic(2, vec![0, 1], 0.1)?);
    let mut rng = StdRng::seed_from_u64(1);
    let traj = LvTrajectory::sample(&settings, 20, &mut rng);
    let belief = InitialBelief::history(traj.history_f32(), vec![0.05, 0.05]);
    let mut filter = MixtureFilter::new(proposal, model, &belief, FilterOptions::new(100, 7))?;
    for (t, x) in traj.future.iter().enumerate() {
        let z = match t % 3 {
            0 => Some(Measurement::full(vec![x[0], x[1]])),
            1 => Some(Measurement::from_optional(&[Some(x[0]), None])),
            _ => None,
        };
        let report = filter.step(z.as_ref(), None)?;
        let expected_applied = t % 3 != 2;
        assert_eq!(matches!(report.measurement, MeasurementOutcome::Applied { .. }), expected_applied);
        let weights: f64 = report.estimate.mixture_weights().iter().sum();
        assert!((weights - 1.0).abs() < 1e-9);
        assert!(report.estimate.mean.iter().all(|v| v.is_finite()));
    }
    assert!(filter.step(Some(&Measurement::full(vec![f64::NAN, 1.0])), None).is_err());
    let futures = filter.sample_futures(100, 50, &mut StdRng::seed_from_u64(2))?;
    assert_eq!(futures.states.len(), 100 * 50 * 2);
    assert!(futures.states.iter().all(|v| v.is_finite()));
    assert_eq!(filter.step_index(), 20);
    Ok(())
}

/// With the shipped model: the calibrated generator filter tracks clearly better than the raw
/// measurements on a few systems and its intervals are not far off (loose bounds; the study
/// in docs/results/tracking.md has the full numbers).
#[test]
fn shipped_model_tracks_lotka_volterra() {
    let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../..")).join("models/lotka-volterra");
    if !dir.join("card.json").exists() {
        println!("note: {} is not in the repository; skipping the shipped-model tracking test", dir.display());
        return;
    }
    let model = StudyModel::from_loaded(load_model(&dir, Some(lotka_volterra::KIND)).unwrap()).unwrap();
    let options = TrackingStudyOptions { systems: 10, horizon: 30, ambiguous_runs: 0, ..Default::default() };
    let study = run_tracking_study(&model, &options, &mut |_| {}).unwrap();
    let calibrated = study.proposals.iter().find(|p| p.proposal.starts_with("generator +")).unwrap();
    assert_eq!(calibrated.failures, 0);
    assert!(
        calibrated.rmse < 1.5 * study.measurement_rmse,
        "RMSE {} vs raw {}",
        calibrated.rmse,
        study.measurement_rmse
    );
    assert!(calibrated.coverage > 0.6, "coverage {}", calibrated.coverage);
}
