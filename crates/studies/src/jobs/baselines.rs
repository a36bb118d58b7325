//! Training a baseline end to end with the GAN's protocol: pre-training on the
//! simulated training set, then fine-tuning on the real training windows, model
//! selection on the matching validation sets only (never the test windows), and
//! export as a baseline directory whose card records what was run.
//!
//! - P-MLP / P-LSTM: a supervised run on the simulated set (best-on-validation
//!   snapshot), then a fine-tuning run from that snapshot on the real set (its
//!   own best snapshot is exported). Both stages checkpoint under `run_dir`
//!   (`pretrain/`, `finetune/`) and resume where they stopped.
//! - GMR: EM on the simulated set, then EM warm-started from that mixture on the
//!   real set (a few iterations, keeping the standardisation).
//! - CAM: nothing to fit; the card gets its validation errors.
//!
//! Every card carries the one-step validation MAE (physical units, averaged
//! over action components, one sample per window) of each stage, and its
//! highway parts ([`HighwayOneStep`]), so the four baselines and the GAN can be
//! compared before any rollout. `job_wall_s` is the wall time of the invocation
//! that wrote the card: a job resumed from finished checkpoints reports seconds;
//! the training time of each stage is `training.stages.*.elapsed_s` (and
//! `ms_per_step`), accumulated across resumes.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use gantrack_core::dataset::WindowedDataset;
use gantrack_infer::rollout::ActionSampler;
use gantrack_learn::baselines::cam::{Cam, CamConfig, Extrapolation};
use gantrack_learn::baselines::gmr::{Gmr, GmrConfig};
use gantrack_learn::baselines::pnet::{Architecture, PNetConfig};
use gantrack_learn::baselines::supervised::{
    CHECKPOINT_FILE, SupervisedObserver, SupervisedSettings, SupervisedTrainer,
};
use gantrack_learn::baselines::{Baseline, BaselineCard, BaselineError, BaselineKind, TrainingRecord, save};
use gantrack_learn::train::trainer::mix_seed;

/// One stage's data: training and validation (model selection) windows.
#[derive(Debug, Clone)]
pub struct Stage<'a> {
    /// Training windows.
    pub train: &'a WindowedDataset,
    /// Validation windows.
    pub validation: &'a WindowedDataset,
    /// Where they came from, for the card.
    pub description: &'a str,
    /// The cross-validation fold whose windows were held out of this stage,
    /// if any (recorded on the card; see [`BaselineCard::fold`]).
    pub fold: Option<gantrack_core::model::CrossValidationFold>,
    /// The recordings of the stage's sides, for the card.
    pub data_windows: Option<gantrack_core::model::DataWindows>,
}

impl<'a> Stage<'a> {
    /// The training and validation sets of a data source, with its provenance and fold.
    pub fn of(source: &'a gantrack_highway::dataset::SourceData) -> Self {
        Self {
            train: &source.train,
            validation: &source.validation,
            description: &source.description,
            fold: source.fold,
            data_windows: Some(source.cases.windows()),
        }
    }
}

/// Settings of a baseline job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineTrainOptions {
    /// Seed of weights, batches, noise, EM initialisation and evaluation draws.
    pub seed: u64,
    /// Supervised iterations on the simulated set (P-MLP / P-LSTM).
    pub pretrain_iterations: u64,
    /// Supervised iterations on the real set.
    pub finetune_iterations: u64,
    /// Batch size of both stages.
    pub batch_size: usize,
    /// RMSProp learning rate of both stages (the paper: 1e-4).
    pub learning_rate: f32,
    /// Input noise of P-MLP / P-LSTM (normalised units).
    pub input_noise_std: f32,
    /// P-MLP / P-LSTM also see each step's state change (`PNetConfig::input_deltas`).
    #[serde(default)]
    pub input_deltas: bool,
    /// Validation period (iterations).
    pub eval_every: u64,
    /// Checkpoint period (iterations).
    pub checkpoint_every: u64,
    /// GMR settings of the simulated fit.
    pub gmr: GmrConfig,
    /// EM iterations of the warm-started real fit.
    pub gmr_finetune_iterations: usize,
    /// CAM's lateral model.
    pub cam_lateral: Extrapolation,
}

impl Default for BaselineTrainOptions {
    fn default() -> Self {
        Self {
            seed: 0,
            pretrain_iterations: 100_000,
            finetune_iterations: 10_000,
            batch_size: 64,
            learning_rate: 1e-4,
            input_noise_std: PNetConfig::highway(Architecture::Mlp).input_noise_std,
            input_deltas: false,
            eval_every: 1000,
            checkpoint_every: 5000,
            gmr: GmrConfig::highway(),
            gmr_finetune_iterations: 20,
            cam_lateral: Extrapolation::Quadratic,
        }
    }
}

/// One-step MAE of `model` on `data`: physical units, one sample per window,
/// averaged over windows and action components; the draws come from `seed`.
pub fn one_step_mae(model: &dyn ActionSampler, data: &WindowedDataset, seed: u64) -> Result<f64, BaselineError> {
    let (n, a) = (data.len(), data.action_dim);
    if n == 0 || a != model.action_dim() {
        return Err(BaselineError::InvalidData("empty data or action sizes differ from the model".into()));
    }
    let mut out = vec![0.0f32; n * a];
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, u64::MAX - 2));
    model.sample_actions(&data.histories, n, &mut rng, &mut out)?;
    let total: f64 = out.iter().zip(&data.actions).map(|(p, t)| f64::from(p - t).abs()).sum();
    Ok(total / (n * a) as f64)
}

/// One-step MAE of the highway scene's parts, one sample per window from
/// `seed`'s draws: the centre's lateral offset (m), its velocity (m/s), and the
/// surrounding velocities of present slots only (absent slots' action values
/// are placeholders the scene update ignores).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HighwayOneStep {
    /// Centre lateral offset MAE (m).
    pub centre_lateral: f64,
    /// Centre velocity MAE (m/s).
    pub centre_velocity: f64,
    /// Surrounding velocity MAE over present slots (m/s).
    pub surrounding_velocity: f64,
}

/// [`HighwayOneStep`] of `model` on highway windows.
pub fn highway_one_step(
    model: &dyn ActionSampler,
    data: &WindowedDataset,
    seed: u64,
) -> Result<HighwayOneStep, BaselineError> {
    use gantrack_core::systems::highway::{
        ACTION_CENTRE_LATERAL_OFFSET, ACTION_CENTRE_VELOCITY, ACTION_DIM, ACTION_SURROUNDING_VELOCITY, STATE_DIM,
        STATE_PRESENT,
    };
    let n = data.len();
    if n == 0 || data.state_dim != STATE_DIM || data.action_dim != ACTION_DIM || model.action_dim() != ACTION_DIM {
        return Err(BaselineError::InvalidData("not highway-scene windows, or empty".into()));
    }
    let mut out = vec![0.0f32; n * ACTION_DIM];
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, u64::MAX - 2));
    model.sample_actions(&data.histories, n, &mut rng, &mut out)?;
    let (mut lateral, mut velocity, mut surrounding, mut present) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for i in 0..n {
        let (pred, truth) = (&out[i * ACTION_DIM..(i + 1) * ACTION_DIM], data.action(i));
        let err = |j: usize| f64::from(pred[j] - truth[j]).abs();
        lateral += err(ACTION_CENTRE_LATERAL_OFFSET);
        velocity += err(ACTION_CENTRE_VELOCITY);
        let last = &data.history(i)[(data.history_len - 1) * STATE_DIM..];
        for (slot, &j) in ACTION_SURROUNDING_VELOCITY.iter().enumerate() {
            if last[STATE_PRESENT[slot]] > 0.5 {
                surrounding += err(j);
                present += 1;
            }
        }
    }
    Ok(HighwayOneStep {
        centre_lateral: lateral / n as f64,
        centre_velocity: velocity / n as f64,
        surrounding_velocity: surrounding / present.max(1) as f64,
    })
}

fn highway_breakdown(
    model: &dyn ActionSampler,
    data: &WindowedDataset,
    seed: u64,
    prefix: &str,
    metrics: &mut BTreeMap<String, f64>,
) -> Result<(), BaselineError> {
    let parts = highway_one_step(model, data, seed)?;
    metrics.insert(format!("{prefix}_mae_centre_lateral_m"), parts.centre_lateral);
    metrics.insert(format!("{prefix}_mae_centre_velocity_mps"), parts.centre_velocity);
    metrics.insert(format!("{prefix}_mae_surrounding_velocity_mps"), parts.surrounding_velocity);
    Ok(())
}

/// Trains (or resumes) `kind` on the simulated stage then the real one, and
/// writes the baseline directory `out`. Run state goes under `run_dir`.
pub fn train_baseline(
    kind: BaselineKind,
    options: &BaselineTrainOptions,
    simulated: Stage<'_>,
    real: Option<Stage<'_>>,
    run_dir: &Path,
    out: &Path,
    observer: &mut dyn SupervisedObserver,
) -> Result<BaselineCard, BaselineError> {
    let mut metrics = BTreeMap::new();
    let mut notes = vec![format!("simulated stage: {}", simulated.description)];
    if let Some(r) = &real {
        notes.push(format!("real stage: {}", r.description));
    }
    let started = Instant::now();
    let (model, training) = match kind {
        BaselineKind::Cam => {
            let cam = Cam::new(CamConfig::highway(options.cam_lateral))?;
            (Baseline::Cam(cam), serde_json::json!({"fitted": false}))
        }
        BaselineKind::Gmr => train_gmr(options, simulated.clone(), real.as_ref(), &mut metrics)?,
        BaselineKind::PMlp | BaselineKind::PLstm => {
            let arch = if kind == BaselineKind::PMlp { Architecture::Mlp } else { Architecture::Lstm };
            train_net(arch, options, simulated.clone(), real.as_ref(), run_dir, &mut metrics, observer)?
        }
    };
    metrics.insert("simulated_validation_mae".into(), one_step_mae(&model, simulated.validation, options.seed)?);
    highway_breakdown(&model, simulated.validation, options.seed, "simulated_validation", &mut metrics)?;
    if let Some(r) = &real {
        metrics.insert("real_validation_mae".into(), one_step_mae(&model, r.validation, options.seed)?);
        highway_breakdown(&model, r.validation, options.seed, "real_validation", &mut metrics)?;
    }
    metrics.insert("job_wall_s".into(), started.elapsed().as_secs_f64());
    let training = serde_json::json!({ "options": options, "stages": training });
    // A fold of the real stage (the simulated stage has none) names the held-out windows.
    let fold = real.as_ref().and_then(|r| r.fold).or(simulated.fold);
    let data_windows = real.as_ref().map_or(&simulated.data_windows, |r| &r.data_windows).clone();
    save(
        out,
        &model,
        TrainingRecord {
            system: crate::jobs::highway::HIGHWAY_KIND.into(),
            training,
            metrics,
            notes,
            fold,
            data_windows,
        },
    )
}

fn train_gmr(
    options: &BaselineTrainOptions,
    simulated: Stage<'_>,
    real: Option<&Stage<'_>>,
    metrics: &mut BTreeMap<String, f64>,
) -> Result<(Baseline, serde_json::Value), BaselineError> {
    let mut config = options.gmr.clone();
    config.em.seed = options.seed;
    let t0 = Instant::now();
    let (pre, pre_report) = Gmr::fit(config.clone(), simulated.train, None)?;
    let pre_s = t0.elapsed().as_secs_f64();
    tracing::info!(iterations = pre_report.iterations, seconds = pre_s, "GMR fitted on the simulated set");
    metrics.insert("pretrain_em_s".into(), pre_s);
    metrics.insert("pretrain_em_iterations".into(), pre_report.iterations as f64);
    metrics.insert("pretrain_validation_log_likelihood".into(), pre.mean_log_likelihood(simulated.validation)?);
    let mut stages = serde_json::json!({ "pretrain": pre_report });
    let model = match real {
        Some(r) => {
            metrics
                .insert("real_validation_mae_before_finetune".into(), one_step_mae(&pre, r.validation, options.seed)?);
            config.em.max_iterations = options.gmr_finetune_iterations.max(1);
            let t1 = Instant::now();
            let (tuned, report) = Gmr::fit(config, r.train, Some(&pre))?;
            metrics.insert("finetune_em_s".into(), t1.elapsed().as_secs_f64());
            metrics.insert("finetune_em_iterations".into(), report.iterations as f64);
            metrics.insert("finetune_validation_log_likelihood".into(), tuned.mean_log_likelihood(r.validation)?);
            stages["finetune"] = serde_json::to_value(&report).unwrap_or_default();
            tuned
        }
        None => pre,
    };
    Ok((Baseline::Gmr(model), stages))
}

fn supervised_settings(options: &BaselineTrainOptions, iterations: u64, stage_seed: u64) -> SupervisedSettings {
    SupervisedSettings {
        iterations,
        batch_size: options.batch_size,
        optimizer: gantrack_learn::train::rmsprop::RmsPropConfig::new(
            gantrack_learn::train::rmsprop::RmsPropKind::Tf1,
            options.learning_rate,
        ),
        seed: stage_seed,
        eval_every: options.eval_every,
        checkpoint_every: options.checkpoint_every,
    }
}

fn stage_summary(trainer: &SupervisedTrainer) -> serde_json::Value {
    let history = trainer.history();
    let (first, last) = (history.first(), history.last());
    let steps = last.map_or(0, |l| l.iteration) - first.map_or(0, |f| f.iteration);
    let seconds = last.map_or(0.0, |l| l.elapsed_s) - first.map_or(0.0, |f| f.elapsed_s);
    serde_json::json!({
        "origin": trainer.origin(),
        "settings": trainer.settings(),
        "iterations": trainer.iteration(),
        "best": trainer.best(),
        "elapsed_s": last.map_or(0.0, |l| l.elapsed_s),
        "ms_per_step": if steps > 0 { 1e3 * seconds / steps as f64 } else { f64::NAN },
        "history": history,
    })
}

fn open_or_start(
    dir: &Path,
    config: &PNetConfig,
    settings: &SupervisedSettings,
    start: impl FnOnce() -> Result<SupervisedTrainer, BaselineError>,
) -> Result<SupervisedTrainer, BaselineError> {
    if dir.join(CHECKPOINT_FILE).exists() { SupervisedTrainer::resume(dir, config, settings) } else { start() }
}

fn train_net(
    arch: Architecture,
    options: &BaselineTrainOptions,
    simulated: Stage<'_>,
    real: Option<&Stage<'_>>,
    run_dir: &Path,
    metrics: &mut BTreeMap<String, f64>,
    observer: &mut dyn SupervisedObserver,
) -> Result<(Baseline, serde_json::Value), BaselineError> {
    let config = PNetConfig {
        input_noise_std: options.input_noise_std,
        input_deltas: options.input_deltas,
        ..PNetConfig::highway(arch)
    };
    let pre_settings = supervised_settings(options, options.pretrain_iterations, mix_seed(options.seed, 1));
    let pre_dir = run_dir.join("pretrain");
    let mut pre = open_or_start(&pre_dir, &config, &pre_settings, || {
        // Next speeds and the lateral offset are learnt as changes of the current ones.
        let reference = gantrack_core::systems::DynamicSystem::action_reference(
            &gantrack_core::systems::highway::HighwayScene::new(),
        );
        SupervisedTrainer::new_relative(config.clone(), pre_settings.clone(), simulated.train, reference)
    })?;
    pre.run(simulated.train, simulated.validation, &pre_dir, observer)?;
    let pretrained = pre.best_model()?;
    if let Some((it, mae)) = pre.best() {
        metrics.insert("pretrain_best_iteration".into(), it as f64);
        metrics.insert("pretrain_best_validation_mae".into(), mae);
    }
    let mut stages = serde_json::json!({ "pretrain": stage_summary(&pre) });
    let model = match real {
        Some(r) if options.finetune_iterations > 0 => {
            metrics.insert(
                "real_validation_mae_before_finetune".into(),
                one_step_mae(&pretrained, r.validation, options.seed)?,
            );
            let tune_settings = supervised_settings(options, options.finetune_iterations, mix_seed(options.seed, 2));
            let tune_dir = run_dir.join("finetune");
            let mut tune = open_or_start(&tune_dir, &config, &tune_settings, || {
                SupervisedTrainer::fine_tune(&pretrained, tune_settings.clone(), "the simulated pre-training snapshot")
            })?;
            tune.run(r.train, r.validation, &tune_dir, observer)?;
            if let Some((it, mae)) = tune.best() {
                metrics.insert("finetune_best_iteration".into(), it as f64);
                metrics.insert("finetune_best_validation_mae".into(), mae);
            }
            stages["finetune"] = stage_summary(&tune);
            tune.best_model()?
        }
        _ => pretrained,
    };
    Ok((Baseline::Net(model), stages))
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::highway::{ACTION_DIM, HISTORY_STEPS, STATE_DIM};
    use gantrack_learn::baselines::{load, supervised::Quiet};
    use rand::Rng;

    /// A temporary directory unique to this process and test name.
    fn temp_dir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("gantrack-baselines-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Synthetic highway-shaped windows: each action is its state value plus a
    /// small change linear in the state (only the shapes matter here).
    fn windows(n: usize, seed: u64) -> WindowedDataset {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut data = WindowedDataset::new(STATE_DIM, ACTION_DIM, HISTORY_STEPS);
        for _ in 0..n {
            let base: Vec<f32> = (0..STATE_DIM).map(|_| rng.random_range(0.0..20.0)).collect();
            let acc: f32 = rng.random_range(-0.5..0.5);
            let mut h = Vec::with_capacity(HISTORY_STEPS * STATE_DIM);
            for k in 0..HISTORY_STEPS {
                h.extend(base.iter().map(|v| v + acc * k as f32));
            }
            let last = &h[(HISTORY_STEPS - 1) * STATE_DIM..];
            let action: Vec<f32> = (0..ACTION_DIM).map(|j| last[10 + j.min(6)] + acc).collect();
            data.push(&h, &action);
        }
        data
    }

    /// The whole protocol on tiny data: two stages, export, reload, resume of a
    /// finished job does not train again.
    #[test]
    fn two_stage_job_exports_a_loadable_model_with_metrics() {
        let (sim_train, sim_val, real_train, real_val) =
            (windows(400, 1), windows(60, 2), windows(100, 3), windows(40, 4));
        let options = BaselineTrainOptions {
            pretrain_iterations: 30,
            finetune_iterations: 10,
            eval_every: 10,
            checkpoint_every: 10,
            gmr: GmrConfig {
                em: gantrack_learn::baselines::gmm::EmConfig {
                    components: 2,
                    max_iterations: 10,
                    ..GmrConfig::highway().em
                },
                ..GmrConfig::highway()
            },
            gmr_finetune_iterations: 2,
            ..BaselineTrainOptions::default()
        };
        let sim = Stage {
            train: &sim_train,
            validation: &sim_val,
            description: "synthetic sim",
            fold: None,
            data_windows: None,
        };
        let real = Stage {
            train: &real_train,
            validation: &real_val,
            description: "synthetic real",
            fold: None,
            data_windows: None,
        };
        for kind in BaselineKind::ALL {
            let run = temp_dir(&format!("job-run-{kind}"));
            let out = temp_dir(&format!("job-out-{kind}"));
            let card = train_baseline(kind, &options, sim.clone(), Some(real.clone()), &run, &out, &mut Quiet).unwrap();
            assert!(card.metrics["real_validation_mae"].is_finite(), "{kind}");
            assert!(card.metrics["real_validation_mae_centre_velocity_mps"].is_finite(), "{kind}");
            let loaded = load(&out).unwrap();
            assert_eq!(loaded.model.kind(), kind);
            if matches!(kind, BaselineKind::PMlp | BaselineKind::PLstm) {
                assert!(card.metrics["finetune_best_iteration"] <= 10.0);
                // Re-running the finished job resumes both stages without training.
                let again =
                    train_baseline(kind, &options, sim.clone(), Some(real.clone()), &run, &out, &mut Quiet).unwrap();
                assert_eq!(again.weights_sha256, card.weights_sha256);
            }
        }
    }
}
