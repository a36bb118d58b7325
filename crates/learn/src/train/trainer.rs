//! The training loop: batches from a seeded RNG, simultaneous RMSProp updates of
//! both players, held-out MAE every N iterations, atomic checkpoints, resume.
//!
//! Reproducibility: iteration `k` draws its batch and noise from an RNG seeded
//! by `(seed, k)` alone, so a run resumed from a checkpoint at iteration `k`
//! continues with exactly the draws an uninterrupted run would make, and (one
//! thread, same binary) reaches bit-identical weights. A checkpoint holds the
//! weights, both optimisers' slots, the evaluation history and the settings.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::gan_step::{GanBatch, directions, variety_gradient};
use super::rmsprop::{RmsProp, RmsPropConfig};
use super::selftest;
use crate::nn::params::{ParamSet, generator_weights};
use gantrack_core::config::ModelConfig;
use gantrack_core::dataset::WindowedDataset;
use gantrack_core::model::normaliser::Normaliser;
use gantrack_core::model::params::{Network, param_specs};
use gantrack_core::model::tensor_file::{self, TensorFileError};
use gantrack_core::systems::SystemSpec;
use gantrack_infer::rollout::{ActionSampler, Predictor, RolloutError, fill_noise};

pub use crate::run_dir::{CHECKPOINT_FILE, EVAL_LOG_FILE};
use crate::run_dir::{Due, RunFileError, Schedule, drive, insert_params, write_checkpoint, write_eval_log};
const CHECKPOINT_META_KEY: &str = "gantrack.checkpoint";
/// Name prefix of the averaged generator's tensors in a checkpoint.
const AVERAGE_PREFIX: &str = "avg.";
/// Mixed into the seed of the variety loss's noise (its own stream).
const VARIETY_SEED: u64 = 0x5641_5249_4554_5921;

impl From<RunFileError> for TrainError {
    fn from(error: RunFileError) -> Self {
        match error {
            RunFileError::Encode(e) => TrainError::InvalidData(e.to_string()),
            RunFileError::File(e) => TrainError::File(e),
        }
    }
}

/// Settings of one training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSettings {
    /// Total iterations of the run.
    pub iterations: u64,
    /// Examples per batch.
    pub batch_size: usize,
    /// Optimiser of both players.
    pub optimizer: RmsPropConfig,
    /// Consensus coefficient γ (0 = plain simultaneous gradient descent).
    pub gamma: f64,
    /// Seed of every random draw of the run.
    pub seed: u64,
    /// Held-out evaluation period in iterations.
    pub eval_every: u64,
    /// Checkpoint period in iterations.
    pub checkpoint_every: u64,
    /// Noise draws per held-out example for the mean-of-draws MAE and the spread.
    pub eval_draws: usize,
    /// Learning rate of the last iteration, reached from
    /// `optimizer.learning_rate` by a cosine decay over `iterations` (none: a
    /// constant rate, as in the paper). Not in the paper: a constant rate of
    /// 0.01 keeps the weights wandering between evaluations. A resume that
    /// changes `iterations` stretches the rest of the schedule.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_learning_rate: Option<f32>,
    /// Name of the score that picks the best snapshot (none: the held-out
    /// one-step MAE). The score itself is handed to the trainer with
    /// [`Trainer::set_selection`]; a run that names one cannot run without it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select_by: Option<String>,
    /// Decay `β` of an exponential moving average of the generator's weights
    /// (none: no average, as in the paper). When set, evaluations, the best
    /// snapshot and exports use the averaged generator, the discriminator
    /// trains against the current one. Not in the paper: averaging the
    /// generator smooths the wandering of its weights that GAN training
    /// leaves (Yazici et al. 2019). Early steps use `min(β, (1 + t) / (10 + t))`
    /// so the average forgets the initialisation quickly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generator_average: Option<f64>,
    /// A variety loss on the generator besides the adversarial one (none, as
    /// in the paper); see [`VarietyLoss`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variety: Option<VarietyLoss>,
}

/// Social GAN's variety loss (Gupta et al. 2018, the "V" of SGAN-20V-20), not
/// in the paper: of `samples` noise draws per training example, the generated
/// action closest to the true one is pulled towards it, adding `weight` times
/// `∇_θ (1 / (B A)) Σ_i min_k ‖G(h_i, z_ik) − a_i‖²` (normalised units) to the
/// generator's direction after consensus optimisation. The adversarial game and
/// its consensus term are unchanged; the loss rewards covering the truth with
/// one of several samples rather than any single sample's accuracy, so it does
/// not collapse the spread.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VarietyLoss {
    /// Weight of the loss relative to the generator's adversarial loss.
    pub weight: f64,
    /// Noise draws per example.
    pub samples: usize,
}

impl TrainSettings {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: &str| Err(TrainError::InvalidSettings(m.to_string()));
        if self.batch_size == 0 || self.batch_size > 65_536 {
            return bad("batch size must be between 1 and 65536");
        }
        if !(self.optimizer.learning_rate > 0.0 && self.optimizer.learning_rate.is_finite()) {
            return bad("learning rate must be positive and finite");
        }
        if !(self.gamma >= 0.0 && self.gamma.is_finite()) {
            return bad("gamma must be non-negative and finite");
        }
        if self.eval_every == 0 || self.checkpoint_every == 0 {
            return bad("eval and checkpoint periods must be at least 1");
        }
        if self.eval_draws == 0 || self.eval_draws > 1024 {
            return bad("eval draws must be between 1 and 1024");
        }
        if let Some(lr) = self.final_learning_rate
            && !(lr > 0.0 && lr.is_finite())
        {
            return bad("the final learning rate must be positive and finite");
        }
        if let Some(beta) = self.generator_average
            && !(beta > 0.0 && beta < 1.0)
        {
            return bad("the generator average's decay must be in (0, 1)");
        }
        if let Some(v) = self.variety
            && !(v.weight > 0.0 && v.weight.is_finite() && (1..=64).contains(&v.samples))
        {
            return bad("the variety loss needs a positive finite weight and 1 to 64 samples");
        }
        Ok(())
    }

    /// Learning rate of the step that starts after `iteration` completed ones.
    pub fn learning_rate_at(&self, iteration: u64) -> f32 {
        let start = self.optimizer.learning_rate;
        match self.final_learning_rate {
            None => start,
            Some(end) => {
                let progress = (iteration as f64 / self.iterations.max(1) as f64).min(1.0);
                let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
                (end as f64 + (start as f64 - end as f64) * cosine) as f32
            }
        }
    }
}

/// A model-selection score of a generator, lower is better, computed at every
/// evaluation to pick the best snapshot in place of the held-out one-step MAE
/// (for example the rollout error of a system: one-step accuracy need not
/// predict how a model drifts over many steps).
pub trait SelectionScore: Send {
    /// Name recorded in the settings (`TrainSettings::select_by`).
    fn name(&self) -> &str;
    /// The score of `predictor`. Must be deterministic (seeded) so that
    /// evaluations compare and resumed runs pick the same snapshot.
    fn score(&self, predictor: &Predictor) -> Result<f64, String>;
}

/// One held-out evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// Iterations completed.
    pub iteration: u64,
    /// Discriminator loss of the last step (none before the first step).
    pub loss_d: Option<f64>,
    /// Generator loss of the last step.
    pub loss_g: Option<f64>,
    /// `‖v‖²` of the last step.
    pub grad_norm_sq: Option<f64>,
    /// Mean |G(window, z) − a| over held-out examples and components, one draw each.
    pub heldout_mae: f64,
    /// The same for the mean of `eval_draws` draws.
    pub heldout_mae_of_mean: f64,
    /// Mean standard deviation of the draws (0 means G ignores its noise).
    pub sample_std: f64,
    /// Wall-clock seconds of training so far (across resumes).
    pub elapsed_s: f64,
    /// The selection score (`TrainSettings::select_by`), if the run has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection_score: Option<f64>,
}

/// What one iteration measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Iterations completed after this step.
    pub iteration: u64,
    /// Discriminator loss.
    pub loss_d: f64,
    /// Generator loss.
    pub loss_g: f64,
    /// `‖v‖²`.
    pub grad_norm_sq: f64,
}

/// Callbacks for progress reporting.
pub trait TrainObserver {
    /// After every iteration.
    fn on_step(&mut self, _stats: &StepStats) {}
    /// After every evaluation.
    fn on_eval(&mut self, _record: &EvalRecord) {}
}

/// An observer that does nothing.
pub struct Silent;
impl TrainObserver for Silent {}

/// Errors of training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Settings that cannot run.
    #[error("invalid training settings: {0}")]
    InvalidSettings(String),
    /// The data does not fit the model.
    #[error("invalid training data: {0}")]
    InvalidData(String),
    /// The second-derivative self-test failed, so consensus cannot run.
    #[error(transparent)]
    SelfTest(#[from] selftest::SelfTestError),
    /// A loss or gradient became NaN or infinite.
    #[error(
        "non-finite {what} at iteration {iteration}; training stopped, the last good checkpoint is kept (iteration {last_checkpoint})"
    )]
    NonFinite {
        /// What was not finite.
        what: &'static str,
        /// The iteration.
        iteration: u64,
        /// Iteration of the checkpoint on disk (0 if none).
        last_checkpoint: u64,
    },
    /// The checkpoint does not belong to this run.
    #[error("checkpoint {path} does not match this run: {reason}")]
    CheckpointMismatch {
        /// The file.
        path: String,
        /// What differs.
        reason: String,
    },
    /// Reading or writing files.
    #[error(transparent)]
    File(#[from] TensorFileError),
    /// I/O on logs.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// candle failed.
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// Evaluation failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
}

/// Everything of a run that is not tensors, stored in the checkpoint header.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CheckpointMeta {
    config: ModelConfig,
    settings: TrainSettings,
    normaliser: Normaliser,
    system: SystemSpec,
    iteration: u64,
    elapsed_s: f64,
    history: Vec<EvalRecord>,
    crate_version: String,
    /// Iteration and held-out MAE of the best snapshot (its tensors are `best.*`).
    #[serde(default)]
    best: Option<(u64, f64)>,
    /// Selection score of the best snapshot, when the run selects by one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    best_score: Option<f64>,
}

/// The weights with the lowest held-out MAE seen so far (model selection on the
/// validation set; report test numbers on a separate set).
#[derive(Debug, Clone, PartialEq)]
pub struct BestSnapshot {
    /// Iteration of the snapshot.
    pub iteration: u64,
    /// Its held-out MAE.
    pub heldout_mae: f64,
    /// What it was chosen by: the selection score, or the held-out MAE.
    pub score: f64,
    /// Generator values, parameter order (the averaged ones when the run averages).
    pub generator: Vec<Vec<f32>>,
    /// Discriminator values.
    pub discriminator: Vec<Vec<f32>>,
}

/// Mean-square slots of the generator's and the discriminator's optimiser.
type OptimizerSlots = (Vec<Vec<f32>>, Vec<Vec<f32>>);

/// A training run in memory.
pub struct Trainer {
    config: ModelConfig,
    settings: TrainSettings,
    normaliser: Normaliser,
    system: SystemSpec,
    generator: ParamSet,
    discriminator: ParamSet,
    gen_values: Vec<Vec<f32>>,
    disc_values: Vec<Vec<f32>>,
    /// Moving average of `gen_values` (`TrainSettings::generator_average`).
    gen_average: Option<Vec<Vec<f32>>>,
    opt_gen: RmsProp,
    opt_disc: RmsProp,
    iteration: u64,
    elapsed_before: f64,
    history: Vec<EvalRecord>,
    last_stats: Option<StepStats>,
    last_checkpoint: u64,
    best: Option<BestSnapshot>,
    selection: Option<Box<dyn SelectionScore>>,
}

/// A parameter set with `set`'s layout holding `values` (parameter order).
fn param_set_from(set: &ParamSet, values: &[Vec<f32>]) -> Result<ParamSet, TrainError> {
    let ts = set
        .specs
        .iter()
        .zip(values)
        .map(|(s, v)| Tensor::from_slice(v, s.shape.as_slice(), &Device::Cpu))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(ParamSet::from_tensors(set.specs.clone(), &ts)?)
}

/// Mixes a seed and a counter into an independent RNG seed (SplitMix64; one
/// definition, in core).
pub use gantrack_core::seeds::mix_seed;

fn check_data(config: &ModelConfig, data: &WindowedDataset, what: &str) -> Result<(), TrainError> {
    match data.problem_for(config.state_dim, config.action_dim, config.history_len) {
        Some(m) => Err(TrainError::InvalidData(format!("{what}: {m}"))),
        None => Ok(()),
    }
}

/// Held-out error of a predictor: `(MAE of one draw, MAE of the mean of
/// `draws` draws, mean standard deviation of the draws)`, averaged over examples
/// and action components, in physical units. The noise comes from a fixed seed,
/// so successive evaluations of a run are comparable.
pub fn evaluate_predictor(
    predictor: &Predictor,
    held_out: &WindowedDataset,
    draws: usize,
    seed: u64,
) -> Result<(f64, f64, f64), TrainError> {
    let n = held_out.len();
    let a = held_out.action_dim;
    let draws = draws.max(1);
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, u64::MAX - 1));
    let mut samples = vec![0.0f32; draws * n * a];
    for d in 0..draws {
        predictor.sample_actions(&held_out.histories, n, &mut rng, &mut samples[d * n * a..(d + 1) * n * a])?;
    }
    let (mut mae, mut mae_mean, mut spread) = (0.0f64, 0.0f64, 0.0f64);
    let mut vals = vec![0.0f64; draws];
    for i in 0..n * a {
        let truth = held_out.actions[i] as f64;
        for (d, v) in vals.iter_mut().enumerate() {
            *v = samples[d * n * a + i] as f64;
        }
        let mean = vals.iter().sum::<f64>() / draws as f64;
        mae += (vals[0] - truth).abs();
        mae_mean += (mean - truth).abs();
        if draws > 1 {
            spread += (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (draws - 1) as f64).sqrt();
        }
    }
    let m = (n * a).max(1) as f64;
    Ok((mae / m, mae_mean / m, spread / m))
}

impl Trainer {
    /// A fresh run: weights from the seeded RNG, normalisation from `train`.
    pub fn new(
        config: ModelConfig,
        settings: TrainSettings,
        system: SystemSpec,
        train: &WindowedDataset,
    ) -> Result<Self, TrainError> {
        config.validate().map_err(|e| TrainError::InvalidSettings(e.to_string()))?;
        settings.validate()?;
        check_data(&config, train, "training set")?;
        if settings.gamma > 0.0 {
            selftest::check_double_backprop()?;
        }
        // Actions that continue a state component are learnt as changes of it.
        let reference = gantrack_core::systems::build_system(&system).map(|s| s.action_reference()).unwrap_or_default();
        let mut normaliser = if config.log_encoding {
            Normaliser::fit_log(train).map_err(TrainError::InvalidSettings)?
        } else {
            Normaliser::fit_with_reference(train, reference)
        };
        if config.input_deltas {
            normaliser = normaliser.with_deltas(train);
        }
        let mut rng = StdRng::seed_from_u64(mix_seed(settings.seed, u64::MAX));
        let generator = ParamSet::init(&config, Network::Generator, DType::F32, &mut rng)?;
        let discriminator = ParamSet::init(&config, Network::Discriminator, DType::F32, &mut rng)?;
        Self::assemble(config, settings, normaliser, system, generator, discriminator, None)
    }

    /// A fine-tuning run: starts from trained weights and keeps their
    /// normalisation (so the networks see the inputs they were trained on);
    /// the optimiser state starts fresh. `generator` and `discriminator` must
    /// follow `config`'s parameter specification.
    pub fn from_pretrained(
        config: ModelConfig,
        settings: TrainSettings,
        system: SystemSpec,
        normaliser: Normaliser,
        generator: &ParamSet,
        discriminator: &ParamSet,
    ) -> Result<Self, TrainError> {
        config.validate().map_err(|e| TrainError::InvalidSettings(e.to_string()))?;
        settings.validate()?;
        normaliser.validate_for(&config).map_err(TrainError::InvalidData)?;
        if settings.gamma > 0.0 {
            selftest::check_double_backprop()?;
        }
        let copy = |set: &ParamSet, network: Network| -> Result<ParamSet, TrainError> {
            let specs = param_specs(&config, network);
            if specs != set.specs {
                return Err(TrainError::InvalidData(format!(
                    "pretrained {} parameters do not match the model configuration",
                    network.prefix()
                )));
            }
            // Fresh variables: training must not write into the caller's tensors.
            let values = set.to_f32_vecs()?;
            let ts = values
                .into_iter()
                .zip(&specs)
                .map(|(v, s)| Tensor::from_vec(v, s.shape.as_slice(), &Device::Cpu))
                .collect::<candle_core::Result<Vec<_>>>()?;
            Ok(ParamSet::from_tensors(specs, &ts)?)
        };
        let generator = copy(generator, Network::Generator)?;
        let discriminator = copy(discriminator, Network::Discriminator)?;
        Self::assemble(config, settings, normaliser, system, generator, discriminator, None)
    }

    fn assemble(
        config: ModelConfig,
        settings: TrainSettings,
        normaliser: Normaliser,
        system: SystemSpec,
        generator: ParamSet,
        discriminator: ParamSet,
        slots: Option<OptimizerSlots>,
    ) -> Result<Self, TrainError> {
        let gen_values = generator.to_f32_vecs()?;
        let disc_values = discriminator.to_f32_vecs()?;
        let sizes = |v: &[Vec<f32>]| v.iter().map(Vec::len).collect::<Vec<_>>();
        let mut opt_gen = RmsProp::new(settings.optimizer, &sizes(&gen_values));
        let mut opt_disc = RmsProp::new(settings.optimizer, &sizes(&disc_values));
        if let Some((g, d)) = slots {
            opt_gen.slots = g;
            opt_disc.slots = d;
        }
        let gen_average = settings.generator_average.map(|_| gen_values.clone());
        Ok(Self {
            config,
            settings,
            normaliser,
            system,
            generator,
            discriminator,
            gen_values,
            disc_values,
            gen_average,
            opt_gen,
            opt_disc,
            iteration: 0,
            elapsed_before: 0.0,
            history: Vec::new(),
            last_stats: None,
            last_checkpoint: 0,
            best: None,
            selection: None,
        })
    }

    /// Resumes from `run_dir`'s checkpoint. The model configuration, system and
    /// all settings except the iteration count must equal the checkpoint's.
    pub fn resume(
        run_dir: &Path,
        config: &ModelConfig,
        settings: &TrainSettings,
        system: &SystemSpec,
    ) -> Result<Self, TrainError> {
        settings.validate()?;
        let mut trainer = Self::open(run_dir)?;
        let mismatch = |reason: String| TrainError::CheckpointMismatch {
            path: run_dir.join(CHECKPOINT_FILE).display().to_string(),
            reason,
        };
        if &trainer.config != config {
            return Err(mismatch("model configuration differs".into()));
        }
        if &trainer.system != system {
            return Err(mismatch(format!("system differs ({} vs {})", trainer.system.kind, system.kind)));
        }
        let same_except_iterations =
            TrainSettings { iterations: settings.iterations, ..trainer.settings.clone() } == *settings;
        if !same_except_iterations {
            return Err(mismatch("training settings differ (only --iterations may change on resume)".into()));
        }
        if settings.gamma > 0.0 {
            selftest::check_double_backprop()?;
        }
        trainer.settings.iterations = settings.iterations;
        Ok(trainer)
    }

    /// Opens `run_dir`'s checkpoint with the configuration, system and settings
    /// stored in it (for export and inspection; use [`Self::resume`] to continue).
    pub fn open(run_dir: &Path) -> Result<Self, TrainError> {
        let path = run_dir.join(CHECKPOINT_FILE);
        let file = tensor_file::read(&path)?;
        let mismatch = |reason: String| TrainError::CheckpointMismatch { path: path.display().to_string(), reason };
        let meta_text =
            file.metadata.get(CHECKPOINT_META_KEY).ok_or_else(|| mismatch("no gantrack metadata".into()))?;
        let meta: CheckpointMeta =
            serde_json::from_str(meta_text).map_err(|e| mismatch(format!("unreadable metadata: {e}")))?;
        meta.config.validate().map_err(|e| mismatch(e.to_string()))?;
        let config = &meta.config;
        let take = |network: Network, prefix: &str| -> Result<(ParamSet, Vec<Vec<f32>>), TrainError> {
            let specs = param_specs(config, network);
            let mut tensors = Vec::new();
            let mut slots = Vec::new();
            for spec in &specs {
                for (name, out) in [(spec.name.clone(), &mut tensors), (format!("{prefix}{}", spec.name), &mut slots)] {
                    let t = file.tensors.get(&name).ok_or_else(|| mismatch(format!("missing tensor '{name}'")))?;
                    if t.shape != spec.shape {
                        return Err(mismatch(format!(
                            "tensor '{name}' has shape {:?}, expected {:?}",
                            t.shape, spec.shape
                        )));
                    }
                    out.push(t.values.clone());
                }
            }
            let ts = tensors
                .into_iter()
                .zip(&specs)
                .map(|(v, s)| Tensor::from_vec(v, s.shape.as_slice(), &Device::Cpu))
                .collect::<candle_core::Result<Vec<_>>>()?;
            Ok((ParamSet::from_tensors(specs, &ts)?, slots))
        };
        let (generator, gen_slots) = take(Network::Generator, "opt.")?;
        let (discriminator, disc_slots) = take(Network::Discriminator, "opt.")?;
        let mut trainer = Self::assemble(
            meta.config.clone(),
            meta.settings.clone(),
            meta.normaliser,
            meta.system.clone(),
            generator,
            discriminator,
            Some((gen_slots, disc_slots)),
        )?;
        let load = |network: Network, prefix: &str| -> Result<Vec<Vec<f32>>, TrainError> {
            param_specs(config, network)
                .iter()
                .map(|spec| {
                    let name = format!("{prefix}{}", spec.name);
                    let t = file.tensors.get(&name).ok_or_else(|| mismatch(format!("missing tensor '{name}'")))?;
                    Ok(t.values.clone())
                })
                .collect()
        };
        if let Some((iteration, heldout_mae)) = meta.best {
            trainer.best = Some(BestSnapshot {
                iteration,
                heldout_mae,
                score: meta.best_score.unwrap_or(heldout_mae),
                generator: load(Network::Generator, "best.")?,
                discriminator: load(Network::Discriminator, "best.")?,
            });
        }
        if trainer.gen_average.is_some() {
            trainer.gen_average = Some(load(Network::Generator, AVERAGE_PREFIX)?);
        }
        trainer.iteration = meta.iteration;
        trainer.elapsed_before = meta.elapsed_s;
        trainer.history = meta.history;
        trainer.last_checkpoint = meta.iteration;
        Ok(trainer)
    }

    /// Iterations completed.
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// The evaluation history.
    pub fn history(&self) -> &[EvalRecord] {
        &self.history
    }

    /// The settings.
    pub fn settings(&self) -> &TrainSettings {
        &self.settings
    }

    /// The normalisation fitted on the training set.
    pub fn normaliser(&self) -> &Normaliser {
        &self.normaliser
    }

    /// The generator's parameters (the current ones; see [`Self::inference_generator`]).
    pub fn generator(&self) -> &ParamSet {
        &self.generator
    }

    /// The generator the run evaluates and exports: its moving average when
    /// the run keeps one, otherwise the current weights.
    pub fn inference_generator(&self) -> Result<ParamSet, TrainError> {
        match &self.gen_average {
            Some(values) => param_set_from(&self.generator, values),
            None => Ok(self.generator.clone()),
        }
    }

    /// The discriminator's parameters.
    pub fn discriminator(&self) -> &ParamSet {
        &self.discriminator
    }

    /// Current generator (its moving average when the run keeps one) as an inference predictor.
    pub fn predictor(&self) -> Result<Predictor, TrainError> {
        let generator = self.inference_generator()?;
        let weights = generator_weights(&self.config, &generator.detached())
            .map_err(|e| TrainError::InvalidData(e.to_string()))?;
        Ok(Predictor::new(self.config.clone(), weights, self.normaliser.clone())?)
    }

    /// Builds the batch of iteration `iteration` from its own RNG.
    fn batch(&self, train: &WindowedDataset, iteration: u64) -> candle_core::Result<GanBatch> {
        let mut rng = StdRng::seed_from_u64(mix_seed(self.settings.seed, iteration));
        let c = &self.config;
        let (b, t, s, z, a) = (self.settings.batch_size, c.history_len, c.state_dim, c.noise_dim, c.action_dim);
        let f = c.encoded_state_dim();
        let picks: Vec<usize> = if train.weights.is_empty() {
            (0..b).map(|_| rng.random_range(0..train.len())).collect()
        } else {
            let weighted = rand::distr::weighted::WeightedIndex::new(&train.weights)
                .map_err(|e| candle_core::Error::Msg(format!("training sampling weights: {e}")))?;
            (0..b).map(|_| rng.sample(&weighted)).collect()
        };
        let mut gen_inputs = Vec::with_capacity(t * b * (f + z + 1));
        let mut disc_inputs = Vec::with_capacity(t * b * (f + 1));
        let mut noise = vec![0.0f32; z];
        // The noise (most of the batch's random numbers) from a fast generator
        // seeded by the batch's own RNG: still a function of (seed, iteration).
        let mut noise_rng = rand::rngs::SmallRng::seed_from_u64(rng.random());
        let mut state = Vec::with_capacity(f);
        for k in 0..t {
            for &i in &picks {
                let window = train.history(i);
                let previous = k.checked_sub(1).map(|p| &window[p * s..(p + 1) * s]);
                state.clear();
                self.normaliser.encode_state(&window[k * s..(k + 1) * s], previous, &mut state);
                fill_noise(c.noise, &mut noise_rng, &mut noise);
                gen_inputs.extend_from_slice(&state);
                gen_inputs.extend_from_slice(&noise);
                gen_inputs.push(1.0);
                disc_inputs.extend_from_slice(&state);
                disc_inputs.push(1.0);
            }
        }
        let mut actions = Vec::with_capacity(b * a);
        for &i in &picks {
            let mut act = train.action(i).to_vec();
            self.normaliser.normalise_action(&mut act, &train.history(i)[(t - 1) * s..t * s]);
            actions.extend_from_slice(&act);
        }
        let dev = Device::Cpu;
        Ok(GanBatch {
            gen_inputs: Tensor::from_vec(gen_inputs, (t, b, f + z + 1), &dev)?,
            disc_inputs: Tensor::from_vec(disc_inputs, (t, b, f + 1), &dev)?,
            real_actions: Tensor::from_vec(actions, (b, a), &dev)?,
        })
    }

    /// One simultaneous update of both players.
    pub fn step(&mut self, train: &WindowedDataset) -> Result<StepStats, TrainError> {
        let batch = self.batch(train, self.iteration)?;
        let mut dirs =
            directions(&self.generator, &self.discriminator, &batch, self.config.lstm_hidden, self.settings.gamma)?;
        if let Some(variety) = self.settings.variety {
            let c = &self.config;
            let (t, b) = (c.history_len, self.settings.batch_size);
            let mut noise = vec![0.0f32; t * variety.samples * b * c.noise_dim];
            let mut rng =
                rand::rngs::SmallRng::seed_from_u64(mix_seed(self.settings.seed ^ VARIETY_SEED, self.iteration));
            fill_noise(c.noise, &mut rng, &mut noise);
            let noise = Tensor::from_vec(noise, (t, variety.samples * b, c.noise_dim), &Device::Cpu)?;
            let (_, grads) = variety_gradient(&self.generator, &batch, c.lstm_hidden, &noise)?;
            for (d, g) in dirs.generator.iter_mut().zip(&grads) {
                *d = (&*d + (g * variety.weight)?)?;
            }
        }
        let non_finite =
            |what| TrainError::NonFinite { what, iteration: self.iteration, last_checkpoint: self.last_checkpoint };
        if !(dirs.loss_d.is_finite() && dirs.loss_g.is_finite()) {
            return Err(non_finite("loss"));
        }
        if !dirs.grad_norm_sq.is_finite() {
            return Err(non_finite("gradient"));
        }
        let to_vecs = |ts: &[Tensor]| -> candle_core::Result<Vec<Vec<f32>>> {
            ts.iter().map(|t| t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()).collect()
        };
        let (dir_gen, dir_disc) = (to_vecs(&dirs.generator)?, to_vecs(&dirs.discriminator)?);
        if dir_gen.iter().chain(&dir_disc).flatten().any(|v| !v.is_finite()) {
            return Err(non_finite("update direction"));
        }
        let lr = self.settings.learning_rate_at(self.iteration);
        self.opt_gen.config.learning_rate = lr;
        self.opt_disc.config.learning_rate = lr;
        self.opt_gen.step(&mut self.gen_values, &dir_gen);
        self.opt_disc.step(&mut self.disc_values, &dir_disc);
        if let (Some(average), Some(beta)) = (&mut self.gen_average, self.settings.generator_average) {
            let t = self.iteration as f64;
            let beta = beta.min((1.0 + t) / (10.0 + t)) as f32;
            for (avg, cur) in average.iter_mut().zip(&self.gen_values) {
                for (a, c) in avg.iter_mut().zip(cur) {
                    *a = beta * *a + (1.0 - beta) * c;
                }
            }
        }
        for (var, (values, spec)) in self.generator.vars.iter().zip(self.gen_values.iter().zip(&self.generator.specs)) {
            var.set(&Tensor::from_slice(values, spec.shape.as_slice(), &Device::Cpu)?)?;
        }
        for (var, (values, spec)) in
            self.discriminator.vars.iter().zip(self.disc_values.iter().zip(&self.discriminator.specs))
        {
            var.set(&Tensor::from_slice(values, spec.shape.as_slice(), &Device::Cpu)?)?;
        }
        self.iteration += 1;
        let stats = StepStats {
            iteration: self.iteration,
            loss_d: dirs.loss_d,
            loss_g: dirs.loss_g,
            grad_norm_sq: dirs.grad_norm_sq,
        };
        self.last_stats = Some(stats);
        Ok(stats)
    }

    /// Held-out MAE of generated actions against the true ones (physical units).
    pub fn evaluate(&self, held_out: &WindowedDataset) -> Result<(f64, f64, f64), TrainError> {
        check_data(&self.config, held_out, "held-out set")?;
        evaluate_predictor(&self.predictor()?, held_out, self.settings.eval_draws, self.settings.seed)
    }

    fn record(&mut self, held_out: &WindowedDataset, started: &Instant) -> Result<EvalRecord, TrainError> {
        check_data(&self.config, held_out, "held-out set")?;
        // One predictor for both the held-out MAE and the selection score.
        let predictor = self.predictor()?;
        let (heldout_mae, heldout_mae_of_mean, sample_std) =
            evaluate_predictor(&predictor, held_out, self.settings.eval_draws, self.settings.seed)?;
        let selection_score = match &self.selection {
            Some(selection) => {
                let score = selection
                    .score(&predictor)
                    .map_err(|e| TrainError::InvalidData(format!("selection score {}: {e}", selection.name())))?;
                // A diverged rollout never makes the best snapshot (and the
                // largest finite value survives JSON, unlike infinity).
                Some(if score.is_finite() { score } else { f64::MAX })
            }
            None => None,
        };
        let s = self.last_stats;
        let r = EvalRecord {
            iteration: self.iteration,
            loss_d: s.map(|s| s.loss_d),
            loss_g: s.map(|s| s.loss_g),
            grad_norm_sq: s.map(|s| s.grad_norm_sq),
            heldout_mae,
            heldout_mae_of_mean,
            sample_std,
            elapsed_s: self.elapsed_before + started.elapsed().as_secs_f64(),
            selection_score,
        };
        self.history.push(r.clone());
        let score = selection_score.unwrap_or(heldout_mae);
        if self.best.as_ref().is_none_or(|b| score < b.score) {
            self.best = Some(BestSnapshot {
                iteration: self.iteration,
                heldout_mae,
                score,
                generator: self.gen_average.as_ref().unwrap_or(&self.gen_values).clone(),
                discriminator: self.disc_values.clone(),
            });
        }
        Ok(r)
    }

    /// Writes the checkpoint atomically.
    pub fn save_checkpoint(&mut self, run_dir: &Path, elapsed_s: f64) -> Result<PathBuf, TrainError> {
        let mut tensors = BTreeMap::new();
        for (set, values, opt) in [
            (&self.generator, &self.gen_values, &self.opt_gen),
            (&self.discriminator, &self.disc_values, &self.opt_disc),
        ] {
            insert_params(&mut tensors, "", &set.specs, values);
            insert_params(&mut tensors, "opt.", &set.specs, &opt.slots);
        }
        if let Some(average) = &self.gen_average {
            insert_params(&mut tensors, AVERAGE_PREFIX, &self.generator.specs, average);
        }
        if let Some(best) = &self.best {
            for (set, values) in [(&self.generator, &best.generator), (&self.discriminator, &best.discriminator)] {
                insert_params(&mut tensors, "best.", &set.specs, values);
            }
        }
        let meta = CheckpointMeta {
            config: self.config.clone(),
            settings: self.settings.clone(),
            normaliser: self.normaliser.clone(),
            system: self.system.clone(),
            iteration: self.iteration,
            elapsed_s,
            history: self.history.clone(),
            crate_version: env!("CARGO_PKG_VERSION").to_string(),
            best: self.best.as_ref().map(|b| (b.iteration, b.heldout_mae)),
            best_score: self.best.as_ref().filter(|_| self.selection.is_some()).map(|b| b.score),
        };
        let path = write_checkpoint(run_dir, &tensors, CHECKPOINT_META_KEY, &meta)?;
        self.last_checkpoint = self.iteration;
        Ok(path)
    }

    /// Runs until `settings.iterations`, evaluating and checkpointing on schedule.
    /// The evaluation log is rewritten from the in-memory history at every
    /// evaluation, so after a resume it never holds entries past the checkpoint.
    pub fn run(
        &mut self,
        train: &WindowedDataset,
        held_out: &WindowedDataset,
        run_dir: &Path,
        observer: &mut dyn TrainObserver,
    ) -> Result<(), TrainError> {
        check_data(&self.config, train, "training set")?;
        check_data(&self.config, held_out, "held-out set")?;
        if let Some(name) = &self.settings.select_by
            && self.selection.as_ref().is_none_or(|s| s.name() != name)
        {
            return Err(TrainError::InvalidSettings(format!(
                "the run selects by '{name}' but was not given that score"
            )));
        }
        std::fs::create_dir_all(run_dir)
            .map_err(|source| TrainError::Io { path: run_dir.display().to_string(), source })?;
        let started = Instant::now();
        let s = &self.settings;
        let schedule =
            Schedule { iterations: s.iterations, eval_every: s.eval_every, checkpoint_every: s.checkpoint_every };
        drive(&schedule, self.iteration, self.history.is_empty(), |due| {
            match due {
                Due::Step => observer.on_step(&self.step(train)?),
                Due::Evaluation => {
                    let r = self.record(held_out, &started)?;
                    observer.on_eval(&r);
                    write_eval_log(run_dir, &self.history)?;
                }
                Due::Checkpoint => {
                    let elapsed = self.elapsed_before + started.elapsed().as_secs_f64();
                    self.save_checkpoint(run_dir, elapsed)?;
                }
            }
            Ok(self.iteration)
        })
    }

    /// Total wall-clock seconds of training (across resumes) at the last evaluation.
    pub fn elapsed_s(&self) -> f64 {
        self.history.last().map_or(self.elapsed_before, |r| r.elapsed_s)
    }

    /// The best snapshot by held-out MAE (or the selection score), if any evaluation ran.
    pub fn best(&self) -> Option<&BestSnapshot> {
        self.best.as_ref()
    }

    /// Hands the trainer the score named by `TrainSettings::select_by`.
    pub fn set_selection(&mut self, selection: Box<dyn SelectionScore>) -> Result<(), TrainError> {
        match &self.settings.select_by {
            Some(name) if name == selection.name() => {
                self.selection = Some(selection);
                Ok(())
            }
            other => Err(TrainError::InvalidSettings(format!(
                "the selection score '{}' does not match the run's setting {other:?}",
                selection.name()
            ))),
        }
    }

    /// Parameter sets holding the given values (e.g. of [`Self::best`]).
    pub fn param_sets_from(
        &self,
        generator: &[Vec<f32>],
        discriminator: &[Vec<f32>],
    ) -> Result<(ParamSet, ParamSet), TrainError> {
        Ok((param_set_from(&self.generator, generator)?, param_set_from(&self.discriminator, discriminator)?))
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The system the run trains on.
    pub fn system(&self) -> &SystemSpec {
        &self.system
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::rmsprop::RmsPropKind;
    use gantrack_core::systems::lotka_volterra::{LvSettings, held_out_set, training_set};

    fn tiny_config() -> ModelConfig {
        ModelConfig { noise_dim: 4, lstm_hidden: 16, fc_width: 16, ..ModelConfig::toy() }
    }

    fn settings(iterations: u64, gamma: f64) -> TrainSettings {
        TrainSettings {
            iterations,
            batch_size: 16,
            optimizer: RmsPropConfig::new(RmsPropKind::Tf1, 0.005),
            gamma,
            seed: 42,
            eval_every: 5,
            checkpoint_every: 5,
            eval_draws: 2,
            final_learning_rate: None,
            select_by: None,
            generator_average: None,
            variety: None,
        }
    }

    fn data() -> (WindowedDataset, WindowedDataset, SystemSpec) {
        let lv = LvSettings::default();
        let train = training_set(&lv, 300, &mut StdRng::seed_from_u64(1));
        let held = held_out_set(&lv, 50, 1, &mut StdRng::seed_from_u64(2)).data;
        (train, held, SystemSpec::lotka_volterra(&lv))
    }

    fn temp_run(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gantrack-train-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn weights(t: &Trainer) -> Vec<Vec<f32>> {
        t.gen_values.iter().chain(&t.disc_values).cloned().collect()
    }

    /// A run killed after its checkpoint at iteration 10 and resumed reaches the
    /// same weights, optimiser slots and log as an uninterrupted run.
    #[test]
    fn resume_reaches_the_same_weights_as_an_uninterrupted_run() {
        for gamma in [0.0, 0.5] {
            let (train, held, system) = data();
            let full_dir = temp_run(&format!("full{gamma}"));
            let mut full = Trainer::new(tiny_config(), settings(20, gamma), system.clone(), &train).unwrap();
            full.run(&train, &held, &full_dir, &mut Silent).unwrap();

            let part_dir = temp_run(&format!("part{gamma}"));
            let mut first = Trainer::new(tiny_config(), settings(10, gamma), system.clone(), &train).unwrap();
            first.run(&train, &held, &part_dir, &mut Silent).unwrap();
            // Simulate a crash after more steps than the checkpoint holds.
            first.step(&train).unwrap();
            drop(first);
            let mut resumed = Trainer::resume(&part_dir, &tiny_config(), &settings(20, gamma), &system).unwrap();
            assert_eq!(resumed.iteration(), 10);
            resumed.run(&train, &held, &part_dir, &mut Silent).unwrap();

            assert_eq!(weights(&full), weights(&resumed), "gamma {gamma}: weights differ");
            assert_eq!(full.opt_gen.slots, resumed.opt_gen.slots);
            let best = |t: &Trainer| t.best().map(|b| (b.iteration, b.generator.clone(), b.discriminator.clone()));
            assert!(best(&full) == best(&resumed), "best snapshots differ");
            // The history before the checkpoint went through JSON, whose float
            // parsing may differ in the last bit; the weights above are exact.
            assert_eq!(full.history().len(), resumed.history().len());
            for (a, b) in full.history().iter().zip(resumed.history()) {
                assert_eq!(a.iteration, b.iteration);
                assert!((a.heldout_mae - b.heldout_mae).abs() <= 1e-12 * a.heldout_mae.abs());
            }
            let log = std::fs::read_to_string(part_dir.join(EVAL_LOG_FILE)).unwrap();
            assert_eq!(log.lines().count(), full.history().len());
        }
    }

    /// The moving average of the generator: kept beside the current weights,
    /// evaluated and snapshotted in their place, and resumed exactly.
    #[test]
    fn generator_average_is_evaluated_snapshotted_and_resumed() {
        let (train, held, system) = data();
        let averaged = |n| TrainSettings { generator_average: Some(0.9), ..settings(n, 0.0) };
        let full_dir = temp_run("avg-full");
        let mut full = Trainer::new(tiny_config(), averaged(20), system.clone(), &train).unwrap();
        full.run(&train, &held, &full_dir, &mut Silent).unwrap();
        let average = full.gen_average.clone().unwrap();
        assert_ne!(average, full.gen_values, "the average must lag the current weights");
        let init = Trainer::new(tiny_config(), averaged(20), system.clone(), &train).unwrap();
        assert_eq!(init.gen_average.as_ref(), Some(&init.gen_values));
        // Evaluations use the average, not the current weights.
        let (avg_set, _) = full.param_sets_from(&average, &full.disc_values).unwrap();
        let avg_weights = generator_weights(full.config(), &avg_set.detached()).unwrap();
        let avg_predictor = Predictor::new(full.config().clone(), avg_weights, full.normaliser().clone()).unwrap();
        let expected = evaluate_predictor(&avg_predictor, &held, 2, 42).unwrap();
        assert_eq!(full.evaluate(&held).unwrap(), expected);
        let plain = TrainSettings { generator_average: None, ..averaged(20) };
        let mut current = Trainer::new(tiny_config(), plain, system.clone(), &train).unwrap();
        current.run(&train, &held, &temp_run("avg-plain"), &mut Silent).unwrap();
        // Same steps (the average never feeds back into training) ...
        assert_eq!(current.gen_values, full.gen_values);
        // ... but another evaluation.
        assert_ne!(current.evaluate(&held).unwrap(), expected);
        // The best snapshot holds the averaged generator: force the last evaluation to win.
        let mut last_wins = Trainer::new(
            tiny_config(),
            TrainSettings { select_by: Some("preset".into()), ..averaged(20) },
            system.clone(),
            &train,
        )
        .unwrap();
        last_wins.set_selection(preset(&[5.0, 4.0, 3.0, 2.0, 1.0])).unwrap();
        last_wins.run(&train, &held, &temp_run("avg-best"), &mut Silent).unwrap();
        let best = last_wins.best().unwrap();
        assert_eq!(best.iteration, 20);
        assert_eq!(Some(&best.generator), last_wins.gen_average.as_ref());
        assert_ne!(best.generator, last_wins.gen_values);
        // Resume: the checkpoint at 10 carries the average.
        let part_dir = temp_run("avg-part");
        let mut first = Trainer::new(tiny_config(), averaged(10), system.clone(), &train).unwrap();
        first.run(&train, &held, &part_dir, &mut Silent).unwrap();
        drop(first);
        let mut resumed = Trainer::resume(&part_dir, &tiny_config(), &averaged(20), &system).unwrap();
        resumed.run(&train, &held, &part_dir, &mut Silent).unwrap();
        assert_eq!(resumed.gen_average, full.gen_average);
        assert!(TrainSettings { generator_average: Some(1.0), ..settings(5, 0.0) }.validate().is_err());
        assert!(TrainSettings { generator_average: Some(f64::NAN), ..settings(5, 0.0) }.validate().is_err());
    }

    #[test]
    fn fine_tuning_starts_from_the_given_weights_and_normalisation() {
        let (train, held, system) = data();
        let dir = temp_run("pre");
        let mut t = Trainer::new(tiny_config(), settings(10, 0.0), system.clone(), &train).unwrap();
        t.run(&train, &held, &dir, &mut Silent).unwrap();
        let mut odd = t.normaliser().clone();
        odd.state_mean[0] += 0.5;
        let mut f = Trainer::from_pretrained(
            tiny_config(),
            settings(3, 0.0),
            system.clone(),
            odd.clone(),
            t.generator(),
            t.discriminator(),
        )
        .unwrap();
        assert_eq!(f.gen_values, t.gen_values);
        assert_eq!(f.normaliser(), &odd);
        f.step(&train).unwrap();
        // The source trainer's weights are untouched by fine-tuning.
        assert_ne!(f.gen_values, t.gen_values);
        assert_eq!(t.generator.to_f32_vecs().unwrap(), t.gen_values);
        let other = ModelConfig { lstm_hidden: 8, ..tiny_config() };
        assert!(
            Trainer::from_pretrained(other, settings(3, 0.0), system, odd, t.generator(), t.discriminator()).is_err()
        );
    }

    /// A selection score that hands out preset values, one per evaluation.
    struct Preset(std::sync::Mutex<Vec<f64>>);

    impl SelectionScore for Preset {
        fn name(&self) -> &str {
            "preset"
        }
        fn score(&self, _: &Predictor) -> Result<f64, String> {
            self.0.lock().map_err(|e| e.to_string())?.pop().ok_or_else(|| "out of scores".to_string())
        }
    }

    fn preset(scores: &[f64]) -> Box<dyn SelectionScore> {
        // Stored reversed: `pop` hands them out in order.
        Box::new(Preset(std::sync::Mutex::new(scores.iter().rev().copied().collect())))
    }

    /// Evaluations at 0, 5, 10, 15, 20: the best snapshot is the one with the
    /// lowest score, not the lowest MAE, NaN never wins, and a resumed run
    /// keeps the score of the snapshot it restored.
    #[test]
    fn a_selection_score_picks_the_best_snapshot() {
        let (train, held, system) = data();
        let selecting = |n| TrainSettings { select_by: Some("preset".into()), ..settings(n, 0.0) };
        let dir = temp_run("select");
        let mut t = Trainer::new(tiny_config(), selecting(10), system.clone(), &train).unwrap();
        // Without its score the run refuses to start; a score of another name is refused.
        assert!(matches!(t.run(&train, &held, &dir, &mut Silent), Err(TrainError::InvalidSettings(_))));
        struct Other;
        impl SelectionScore for Other {
            fn name(&self) -> &str {
                "other"
            }
            fn score(&self, _: &Predictor) -> Result<f64, String> {
                Ok(0.0)
            }
        }
        assert!(t.set_selection(Box::new(Other)).is_err());
        t.set_selection(preset(&[9.0, 1.0, f64::NAN])).unwrap();
        t.run(&train, &held, &dir, &mut Silent).unwrap();
        let best = t.best().unwrap();
        assert_eq!((best.iteration, best.score), (5, 1.0));
        assert_eq!(t.history()[2].selection_score, Some(f64::MAX));
        let mut resumed = Trainer::resume(&dir, &tiny_config(), &selecting(20), &system).unwrap();
        assert_eq!(resumed.best().map(|b| (b.iteration, b.score)), Some((5, 1.0)));
        resumed.set_selection(preset(&[0.5, 2.0])).unwrap();
        resumed.run(&train, &held, &dir, &mut Silent).unwrap();
        assert_eq!(resumed.best().map(|b| b.iteration), Some(15));
        // A run without a score keeps selecting by MAE.
        assert!(
            Trainer::new(tiny_config(), settings(5, 0.0), system, &train).unwrap().set_selection(preset(&[])).is_err()
        );
    }

    /// A run with the logarithmic encoding fits its normalisation in log space,
    /// learns, and its rollouts keep the populations positive.
    #[test]
    fn log_encoding_trains_and_keeps_rollouts_positive() {
        let (train, held, system) = data();
        let config = ModelConfig { log_encoding: true, lstm_hidden: 32, fc_width: 32, ..tiny_config() };
        let s = TrainSettings {
            eval_every: 50,
            optimizer: RmsPropConfig::new(RmsPropKind::Torch, 2e-3),
            ..settings(600, 0.0)
        };
        let mut t = Trainer::new(config, s, system, &train).unwrap();
        assert!(t.normaliser().log_scale);
        t.run(&train, &held, &temp_run("log"), &mut Silent).unwrap();
        let first = t.history()[0].heldout_mae;
        let best = t.history().iter().map(|r| r.heldout_mae).fold(f64::INFINITY, f64::min);
        assert!(best < 0.6 * first, "held-out MAE {first} -> best {best}");
        let lv = gantrack_core::systems::lotka_volterra::LotkaVolterra::default();
        let out = t.predictor().unwrap().rollout(&lv, &held.histories[..8 * 20], 8, 30, &mut StdRng::seed_from_u64(3));
        let out = out.unwrap();
        assert!(out.iter().all(|v| v.is_finite() && *v > 0.0));
        // The paper configuration cannot resume or fine-tune this run's encoding.
        assert!(t.normaliser().validate_for(&ModelConfig { log_encoding: false, ..t.config().clone() }).is_err());
    }

    #[test]
    fn the_learning_rate_decays_by_a_cosine_to_its_final_value() {
        let s = TrainSettings { final_learning_rate: Some(1e-4), ..settings(100, 0.0) };
        assert_eq!(s.learning_rate_at(0), 0.005);
        assert!((s.learning_rate_at(50) - 0.5 * (0.005 + 1e-4)).abs() < 1e-9);
        assert!((s.learning_rate_at(100) - 1e-4).abs() < 1e-9);
        assert!(s.learning_rate_at(25) > s.learning_rate_at(26));
        assert_eq!(settings(100, 0.0).learning_rate_at(70), 0.005);
        assert!(TrainSettings { final_learning_rate: Some(0.0), ..s.clone() }.validate().is_err());
        assert!(TrainSettings { final_learning_rate: Some(f32::NAN), ..s.clone() }.validate().is_err());
        // The steps use it: both players' optimisers follow the schedule.
        let (train, _, system) = data();
        let mut t = Trainer::new(tiny_config(), s.clone(), system, &train).unwrap();
        for k in 0..3 {
            t.step(&train).unwrap();
            assert_eq!(t.opt_gen.config.learning_rate, s.learning_rate_at(k));
            assert_eq!(t.opt_disc.config.learning_rate, s.learning_rate_at(k));
        }
    }

    #[test]
    fn resume_rejects_a_different_run() {
        let (train, held, system) = data();
        let dir = temp_run("mismatch");
        let mut t = Trainer::new(tiny_config(), settings(5, 0.0), system.clone(), &train).unwrap();
        t.run(&train, &held, &dir, &mut Silent).unwrap();
        let other = TrainSettings { gamma: 1.0, ..settings(10, 0.0) };
        assert!(matches!(
            Trainer::resume(&dir, &tiny_config(), &other, &system),
            Err(TrainError::CheckpointMismatch { .. })
        ));
        let bigger = ModelConfig { lstm_hidden: 32, ..tiny_config() };
        assert!(Trainer::resume(&dir, &bigger, &settings(10, 0.0), &system).is_err());
    }

    #[test]
    fn training_reduces_the_held_out_error() {
        let (train, held, system) = data();
        let s = TrainSettings {
            iterations: 600,
            eval_every: 50,
            optimizer: RmsPropConfig::new(RmsPropKind::Torch, 2e-3),
            ..settings(600, 0.0)
        };
        let mut t =
            Trainer::new(ModelConfig { lstm_hidden: 32, fc_width: 32, ..tiny_config() }, s, system, &train).unwrap();
        let dir = temp_run("learn");
        t.run(&train, &held, &dir, &mut Silent).unwrap();
        let first = t.history().first().unwrap().heldout_mae;
        let best = t.history().iter().map(|r| r.heldout_mae).fold(f64::INFINITY, f64::min);
        assert!(best < 0.6 * first, "held-out MAE {first} -> best {best}");
        let p = t.predictor().unwrap();
        assert_eq!(p.action_dim(), 2);
    }

    /// Batches draw only examples of positive weight when weights are given.
    #[test]
    fn batches_follow_the_sampling_weights() {
        let (mut train, _, system) = data();
        let trainer = Trainer::new(tiny_config(), settings(5, 0.0), system, &train).unwrap();
        let only = 7;
        train.weights = (0..train.len()).map(|i| if i == only { 1.0 } else { 0.0 }).collect();
        let batch = trainer.batch(&train, 3).unwrap();
        let mut expected = train.action(only).to_vec();
        let s = train.state_dim;
        trainer.normaliser.normalise_action(&mut expected, &train.history(only)[(train.history_len - 1) * s..]);
        let got = batch.real_actions.to_vec2::<f32>().unwrap();
        assert!(got.iter().all(|row| row == &expected), "{got:?} vs {expected:?}");
        // Uniform draws pick other examples too.
        train.weights.clear();
        let uniform = trainer.batch(&train, 3).unwrap().real_actions.to_vec2::<f32>().unwrap();
        assert!(uniform.iter().any(|row| row != &expected));
        train.weights = vec![0.0; train.len()];
        assert!(train.weights_problem().is_some());
    }

    #[test]
    fn non_finite_data_and_bad_settings_are_rejected() {
        let (mut train, _, system) = data();
        assert!(
            Trainer::new(tiny_config(), TrainSettings { batch_size: 0, ..settings(5, 0.0) }, system.clone(), &train)
                .is_err()
        );
        assert!(
            Trainer::new(tiny_config(), TrainSettings { gamma: -1.0, ..settings(5, 0.0) }, system.clone(), &train)
                .is_err()
        );
        train.actions[3] = f32::NAN;
        assert!(matches!(
            Trainer::new(tiny_config(), settings(5, 0.0), system, &train),
            Err(TrainError::InvalidData(_))
        ));
    }

    #[test]
    fn a_diverging_run_stops_with_the_iteration_and_keeps_the_checkpoint() {
        let (train, held, system) = data();
        let dir = temp_run("nan");
        let mut t = Trainer::new(tiny_config(), settings(5, 0.0), system.clone(), &train).unwrap();
        t.run(&train, &held, &dir, &mut Silent).unwrap();
        let before = std::fs::read(dir.join(CHECKPOINT_FILE)).unwrap();
        // Poison the generator: the next losses are NaN.
        for (v, spec) in t.generator.vars.iter().zip(&t.generator.specs) {
            let n: usize = spec.shape.iter().product();
            v.set(&Tensor::from_vec(vec![f32::NAN; n], spec.shape.as_slice(), &Device::Cpu).unwrap()).unwrap();
        }
        t.settings.iterations = 10;
        let err = t.run(&train, &held, &dir, &mut Silent).unwrap_err();
        match err {
            TrainError::NonFinite { iteration, last_checkpoint, .. } => {
                assert_eq!(iteration, 5);
                assert_eq!(last_checkpoint, 5);
            }
            other => panic!("unexpected error {other}"),
        }
        assert_eq!(std::fs::read(dir.join(CHECKPOINT_FILE)).unwrap(), before);
    }
}
