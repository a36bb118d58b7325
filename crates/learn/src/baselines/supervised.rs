//! Supervised training of P-MLP and P-LSTM ([`super::pnet`]): MSE between the
//! network's output (on noisy normalised inputs) and the normalised true action,
//! RMSProp ([`crate::train::rmsprop`], the GAN's optimiser), seeded batches,
//! validation, best-on-validation snapshot, atomic checkpoints and resume.
//!
//! Reproducibility: iteration `k` draws its batch and input noise from an RNG
//! seeded by `(seed, k)` alone ([`mix_seed`]), so a run resumed from the
//! checkpoint at iteration `k` continues with the draws an uninterrupted run
//! makes and reaches the same weights (one thread, same binary). Validation uses
//! a fixed noise stream, so successive evaluations are comparable.
//!
//! Fine-tuning ([`SupervisedTrainer::fine_tune`]) starts from a trained network,
//! keeps its normalisation (the weights only make sense with it) and starts a
//! fresh optimiser; it is otherwise an ordinary run with its own checkpoints.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::BaselineError;
use super::pnet::{Architecture, PNet, PNetConfig, forward, network_inputs, pnet_from_params};
use crate::nn::params::ParamSet;
use crate::train::rmsprop::{RmsProp, RmsPropConfig, RmsPropKind};
use crate::train::trainer::mix_seed;
use gantrack_core::dataset::WindowedDataset;
use gantrack_core::model::normaliser::Normaliser;
use gantrack_core::model::tensor_file;
use gantrack_infer::rollout::ActionSampler;

pub use crate::run_dir::{CHECKPOINT_FILE, EVAL_LOG_FILE};
use crate::run_dir::{Due, Schedule, drive, insert_params, write_checkpoint, write_eval_log};
const CHECKPOINT_META_KEY: &str = "gantrack.baseline-checkpoint";

/// Settings of one supervised run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SupervisedSettings {
    /// Total iterations.
    pub iterations: u64,
    /// Examples per batch.
    pub batch_size: usize,
    /// Optimiser.
    pub optimizer: RmsPropConfig,
    /// Seed of initial weights, batches and noise.
    pub seed: u64,
    /// Validation period in iterations.
    pub eval_every: u64,
    /// Checkpoint period in iterations.
    pub checkpoint_every: u64,
}

impl SupervisedSettings {
    /// The paper's setting: RMSProp (TF1 semantics, as the GAN) at lr 1e-4, batch 64.
    pub fn paper(iterations: u64, seed: u64) -> Self {
        Self {
            iterations,
            batch_size: 64,
            optimizer: RmsPropConfig::new(RmsPropKind::Tf1, 1e-4),
            seed,
            eval_every: 1000,
            checkpoint_every: 5000,
        }
    }

    /// Checks the settings.
    pub fn validate(&self) -> Result<(), BaselineError> {
        let bad = |m: &str| Err(BaselineError::InvalidConfig(m.to_string()));
        if self.batch_size == 0 || self.batch_size > 65_536 {
            return bad("batch size must be between 1 and 65536");
        }
        if !(self.optimizer.learning_rate > 0.0 && self.optimizer.learning_rate.is_finite()) {
            return bad("learning rate must be positive and finite");
        }
        if self.eval_every == 0 || self.checkpoint_every == 0 {
            return bad("eval and checkpoint periods must be at least 1");
        }
        Ok(())
    }
}

/// One validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SupervisedEval {
    /// Iterations completed.
    pub iteration: u64,
    /// Mean training loss (normalised MSE) over the steps since the last evaluation.
    pub train_loss: Option<f64>,
    /// Validation MSE in normalised units (one noisy draw per example).
    pub validation_mse: f64,
    /// Validation MAE in physical units (one noisy draw), averaged over components.
    pub validation_mae: f64,
    /// Wall-clock seconds of training so far (across resumes).
    pub elapsed_s: f64,
}

/// Progress callbacks.
pub trait SupervisedObserver {
    /// After every iteration, with its loss.
    fn on_step(&mut self, _iteration: u64, _loss: f64) {}
    /// After every validation.
    fn on_eval(&mut self, _record: &SupervisedEval) {}
}

/// An observer that does nothing.
pub struct Quiet;
impl SupervisedObserver for Quiet {}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct CheckpointMeta {
    config: PNetConfig,
    settings: SupervisedSettings,
    normaliser: Normaliser,
    iteration: u64,
    elapsed_s: f64,
    history: Vec<SupervisedEval>,
    best: Option<(u64, f64)>,
    origin: String,
    crate_version: String,
}

/// Checks that `data` fits `config`.
fn check_data(config: &PNetConfig, data: &WindowedDataset, what: &str) -> Result<(), BaselineError> {
    match data.problem_for(config.state_dim, config.action_dim, config.history_len) {
        Some(m) => Err(BaselineError::InvalidData(format!("{what}: {m}"))),
        None => Ok(()),
    }
}

/// A supervised run in memory.
pub struct SupervisedTrainer {
    config: PNetConfig,
    settings: SupervisedSettings,
    normaliser: Normaliser,
    params: ParamSet,
    values: Vec<Vec<f32>>,
    optimizer: RmsProp,
    iteration: u64,
    elapsed_before: f64,
    history: Vec<SupervisedEval>,
    best: Option<(u64, f64, Vec<Vec<f32>>)>,
    loss_sum: f64,
    loss_steps: u64,
    origin: String,
}

impl SupervisedTrainer {
    /// A fresh run: weights from the seeded RNG, normalisation from `train`
    /// with every action absolute.
    pub fn new(
        config: PNetConfig,
        settings: SupervisedSettings,
        train: &WindowedDataset,
    ) -> Result<Self, BaselineError> {
        Self::new_relative(config, settings, train, Vec::new())
    }

    /// A fresh run whose actions are normalised relative to the current state's
    /// `action_reference` components (see `DynamicSystem::action_reference`).
    pub fn new_relative(
        config: PNetConfig,
        settings: SupervisedSettings,
        train: &WindowedDataset,
        action_reference: Vec<Option<usize>>,
    ) -> Result<Self, BaselineError> {
        config.validate()?;
        settings.validate()?;
        check_data(&config, train, "training set")?;
        let mut normaliser = Normaliser::fit_with_reference(train, action_reference);
        if config.input_deltas {
            normaliser = normaliser.with_deltas(train);
        }
        let params = config.init_params(&mut StdRng::seed_from_u64(mix_seed(settings.seed, u64::MAX)))?;
        Self::assemble(config, settings, normaliser, params, None, "scratch".into())
    }

    /// A fine-tuning run from `pretrained`: its weights and normalisation, a fresh optimiser.
    pub fn fine_tune(pretrained: &PNet, settings: SupervisedSettings, origin: &str) -> Result<Self, BaselineError> {
        settings.validate()?;
        let config = pretrained.config().clone();
        let tensors = config
            .param_specs()
            .iter()
            .zip(pretrained.values())
            .map(|(s, v)| Tensor::from_slice(v, s.shape.as_slice(), &Device::Cpu))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let params = ParamSet::from_tensors(config.param_specs(), &tensors)?;
        let normaliser = pretrained.description().normaliser.clone();
        Self::assemble(config, settings, normaliser, params, None, format!("fine-tune from {origin}"))
    }

    fn assemble(
        config: PNetConfig,
        settings: SupervisedSettings,
        normaliser: Normaliser,
        params: ParamSet,
        slots: Option<Vec<Vec<f32>>>,
        origin: String,
    ) -> Result<Self, BaselineError> {
        let values = params.to_f32_vecs()?;
        let sizes: Vec<usize> = values.iter().map(Vec::len).collect();
        let mut optimizer = RmsProp::new(settings.optimizer, &sizes);
        if let Some(slots) = slots {
            optimizer.slots = slots;
        }
        Ok(Self {
            config,
            settings,
            normaliser,
            params,
            values,
            optimizer,
            iteration: 0,
            elapsed_before: 0.0,
            history: Vec::new(),
            best: None,
            loss_sum: 0.0,
            loss_steps: 0,
            origin,
        })
    }

    /// Resumes from `run_dir`'s checkpoint; the configuration and all settings
    /// except the iteration count must equal the checkpoint's.
    pub fn resume(run_dir: &Path, config: &PNetConfig, settings: &SupervisedSettings) -> Result<Self, BaselineError> {
        settings.validate()?;
        let path = run_dir.join(CHECKPOINT_FILE);
        let file = tensor_file::read(&path)?;
        let mismatch = |reason: String| BaselineError::CheckpointMismatch { path: path.display().to_string(), reason };
        let text = file.metadata.get(CHECKPOINT_META_KEY).ok_or_else(|| mismatch("no baseline metadata".into()))?;
        let meta: CheckpointMeta =
            serde_json::from_str(text).map_err(|e| mismatch(format!("unreadable metadata: {e}")))?;
        if &meta.config != config {
            return Err(mismatch("network configuration differs".into()));
        }
        if (SupervisedSettings { iterations: settings.iterations, ..meta.settings.clone() }) != *settings {
            return Err(mismatch("training settings differ (only the iteration count may change on resume)".into()));
        }
        config.validate()?;
        meta.normaliser.validate(config.state_dim, config.action_dim).map_err(&mismatch)?;
        let specs = config.param_specs();
        let take = |prefix: &str| -> Result<Vec<Vec<f32>>, BaselineError> {
            specs
                .iter()
                .map(|spec| {
                    let name = format!("{prefix}{}", spec.name);
                    let t = file.tensors.get(&name).ok_or_else(|| mismatch(format!("missing tensor '{name}'")))?;
                    if t.shape != spec.shape {
                        return Err(mismatch(format!(
                            "tensor '{name}' has shape {:?}, expected {:?}",
                            t.shape, spec.shape
                        )));
                    }
                    Ok(t.values.clone())
                })
                .collect()
        };
        let values = take("")?;
        let slots = take("opt.")?;
        let tensors = specs
            .iter()
            .zip(&values)
            .map(|(s, v)| Tensor::from_slice(v, s.shape.as_slice(), &Device::Cpu))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let params = ParamSet::from_tensors(specs.clone(), &tensors)?;
        let mut trainer =
            Self::assemble(config.clone(), settings.clone(), meta.normaliser, params, Some(slots), meta.origin)?;
        if let Some((iteration, mae)) = meta.best {
            trainer.best = Some((iteration, mae, take("best.")?));
        }
        trainer.iteration = meta.iteration;
        trainer.elapsed_before = meta.elapsed_s;
        trainer.history = meta.history;
        Ok(trainer)
    }

    /// Builds the inputs and normalised targets of iteration `iteration`'s batch.
    fn batch(&self, train: &WindowedDataset, iteration: u64) -> candle_core::Result<(Tensor, Tensor)> {
        let mut rng = StdRng::seed_from_u64(mix_seed(self.settings.seed, iteration));
        let b = self.settings.batch_size;
        let picks: Vec<usize> = (0..b).map(|_| rng.random_range(0..train.len())).collect();
        self.tensors_for(train, &picks, &mut rng)
    }

    fn tensors_for(
        &self,
        data: &WindowedDataset,
        picks: &[usize],
        rng: &mut StdRng,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let c = &self.config;
        let windows: Vec<&[f32]> = picks.iter().map(|&i| data.history(i)).collect();
        let mut inputs = Vec::new();
        network_inputs(c, &self.normaliser, &windows, rng, true, &mut inputs);
        let b = picks.len();
        let x = match c.architecture {
            Architecture::Mlp => Tensor::from_vec(inputs, (b, c.history_len * c.encoded_state_dim()), &Device::Cpu)?,
            Architecture::Lstm => {
                Tensor::from_vec(inputs, (c.history_len, b, c.encoded_state_dim() + 1), &Device::Cpu)?
            }
        };
        let mut targets = Vec::with_capacity(b * c.action_dim);
        for &i in picks {
            let start = targets.len();
            targets.extend_from_slice(data.action(i));
            let current = &data.history(i)[(c.history_len - 1) * c.state_dim..];
            self.normaliser.normalise_action(&mut targets[start..], current);
        }
        Ok((x, Tensor::from_vec(targets, (b, c.action_dim), &Device::Cpu)?))
    }

    /// One RMSProp step on the MSE of a batch; returns the loss.
    pub fn step(&mut self, train: &WindowedDataset) -> Result<f64, BaselineError> {
        let (x, y) = self.batch(train, self.iteration)?;
        let prediction = forward(&self.config, &self.params.tensors(), &x)?;
        let loss = (prediction - y)?.sqr()?.mean_all()?;
        let loss_value = f64::from(loss.to_dtype(DType::F32)?.to_scalar::<f32>()?);
        let non_finite = |what| BaselineError::NonFinite { what, iteration: self.iteration };
        if !loss_value.is_finite() {
            return Err(non_finite("loss"));
        }
        let store = loss.backward()?;
        let mut grads = Vec::with_capacity(self.params.vars.len());
        for var in &self.params.vars {
            let g = match store.get(var.as_tensor()) {
                Some(g) => g.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                None => vec![0.0; var.as_tensor().elem_count()],
            };
            grads.push(g);
        }
        if grads.iter().flatten().any(|v| !v.is_finite()) {
            return Err(non_finite("gradient"));
        }
        self.optimizer.step(&mut self.values, &grads);
        for (var, (v, spec)) in self.params.vars.iter().zip(self.values.iter().zip(&self.params.specs)) {
            var.set(&Tensor::from_slice(v, spec.shape.as_slice(), &Device::Cpu)?)?;
        }
        self.iteration += 1;
        self.loss_sum += loss_value;
        self.loss_steps += 1;
        Ok(loss_value)
    }

    /// Validation `(normalised MSE, physical MAE)` of the current weights, one
    /// noisy draw per example from a fixed noise stream.
    pub fn evaluate(&self, validation: &WindowedDataset) -> Result<(f64, f64), BaselineError> {
        check_data(&self.config, validation, "validation set")?;
        evaluate_net(&self.model()?, validation, self.settings.seed)
    }

    /// The current weights as a sampling model.
    pub fn model(&self) -> Result<PNet, BaselineError> {
        pnet_from_params(&self.config, &self.normaliser, &self.params)
    }

    /// The best-on-validation weights (the current ones before any validation).
    pub fn best_model(&self) -> Result<PNet, BaselineError> {
        match &self.best {
            Some((_, _, values)) => PNet::new(self.config.clone(), self.normaliser.clone(), values.clone()),
            None => self.model(),
        }
    }

    /// Iteration and validation MAE of the best snapshot.
    pub fn best(&self) -> Option<(u64, f64)> {
        self.best.as_ref().map(|(i, m, _)| (*i, *m))
    }

    /// Iterations completed.
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// The validation history.
    pub fn history(&self) -> &[SupervisedEval] {
        &self.history
    }

    /// The settings.
    pub fn settings(&self) -> &SupervisedSettings {
        &self.settings
    }

    /// Where the initial weights came from (`scratch` or `fine-tune from ...`).
    pub fn origin(&self) -> &str {
        &self.origin
    }

    fn record(&mut self, validation: &WindowedDataset, started: &Instant) -> Result<SupervisedEval, BaselineError> {
        let (validation_mse, validation_mae) = self.evaluate(validation)?;
        let train_loss = (self.loss_steps > 0).then(|| self.loss_sum / self.loss_steps as f64);
        self.loss_sum = 0.0;
        self.loss_steps = 0;
        let record = SupervisedEval {
            iteration: self.iteration,
            train_loss,
            validation_mse,
            validation_mae,
            elapsed_s: self.elapsed_before + started.elapsed().as_secs_f64(),
        };
        self.history.push(record.clone());
        if self.best.as_ref().is_none_or(|b| validation_mae < b.1) {
            self.best = Some((self.iteration, validation_mae, self.values.clone()));
        }
        Ok(record)
    }

    /// Writes the checkpoint atomically.
    pub fn save_checkpoint(&self, run_dir: &Path, elapsed_s: f64) -> Result<PathBuf, BaselineError> {
        let mut tensors = BTreeMap::new();
        insert_params(&mut tensors, "", &self.params.specs, &self.values);
        insert_params(&mut tensors, "opt.", &self.params.specs, &self.optimizer.slots);
        if let Some((_, _, best)) = &self.best {
            insert_params(&mut tensors, "best.", &self.params.specs, best);
        }
        let meta = CheckpointMeta {
            config: self.config.clone(),
            settings: self.settings.clone(),
            normaliser: self.normaliser.clone(),
            iteration: self.iteration,
            elapsed_s,
            history: self.history.clone(),
            best: self.best(),
            origin: self.origin.clone(),
            crate_version: env!("CARGO_PKG_VERSION").to_string(),
        };
        Ok(write_checkpoint(run_dir, &tensors, CHECKPOINT_META_KEY, &meta)?)
    }

    /// Runs to `settings.iterations`, validating and checkpointing on schedule.
    pub fn run(
        &mut self,
        train: &WindowedDataset,
        validation: &WindowedDataset,
        run_dir: &Path,
        observer: &mut dyn SupervisedObserver,
    ) -> Result<(), BaselineError> {
        check_data(&self.config, train, "training set")?;
        check_data(&self.config, validation, "validation set")?;
        std::fs::create_dir_all(run_dir)
            .map_err(|source| BaselineError::Io { path: run_dir.display().to_string(), source })?;
        let started = Instant::now();
        let s = &self.settings;
        let schedule =
            Schedule { iterations: s.iterations, eval_every: s.eval_every, checkpoint_every: s.checkpoint_every };
        drive(&schedule, self.iteration, self.history.is_empty(), |due| {
            match due {
                Due::Step => {
                    let loss = self.step(train)?;
                    observer.on_step(self.iteration, loss);
                }
                Due::Evaluation => {
                    let r = self.record(validation, &started)?;
                    observer.on_eval(&r);
                    write_eval_log(run_dir, &self.history)?;
                }
                Due::Checkpoint => {
                    self.save_checkpoint(run_dir, self.elapsed_before + started.elapsed().as_secs_f64())?;
                }
            }
            Ok(self.iteration)
        })
    }
}

/// `(normalised MSE, physical MAE)` of one noisy draw per example of `data`,
/// from a noise stream fixed by `seed`.
pub fn evaluate_net(net: &PNet, data: &WindowedDataset, seed: u64) -> Result<(f64, f64), BaselineError> {
    let (n, a) = (data.len(), data.action_dim);
    let mut out = vec![0.0f32; n * a];
    net.sample_actions(&data.histories, n, &mut StdRng::seed_from_u64(mix_seed(seed, u64::MAX - 1)), &mut out)?;
    let normaliser = &net.description().normaliser;
    let (mut mse, mut mae) = (0.0f64, 0.0f64);
    for (pred, truth) in out.chunks_exact(a).zip(data.actions.chunks_exact(a)) {
        for j in 0..a {
            let err = f64::from(pred[j] - truth[j]);
            mae += err.abs();
            mse += (err / f64::from(normaliser.action_std[j])).powi(2);
        }
    }
    let m = (n * a).max(1) as f64;
    Ok((mse / m, mae / m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::test_support::{self, action_variance, mse};
    use rand_distr::StandardNormal;

    /// Windows of 3 steps of a 2-D state; the action is a fixed linear map of
    /// the last two states plus small noise.
    fn linear_data(n: usize, seed: u64) -> WindowedDataset {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut data = WindowedDataset::new(2, 2, 3);
        for _ in 0..n {
            let w: Vec<f32> = (0..6).map(|_| rng.sample(StandardNormal)).collect();
            let noise: [f32; 2] =
                [rng.sample::<f32, _>(StandardNormal) * 0.02, rng.sample::<f32, _>(StandardNormal) * 0.02];
            let a0 = 1.5 * w[4] - 0.5 * w[2] + 0.3 * w[5] + noise[0];
            let a1 = -w[5] + 0.8 * w[3] + 2.0 + noise[1];
            data.push(&w, &[a0, a1]);
        }
        data
    }

    fn tiny(architecture: Architecture) -> PNetConfig {
        PNetConfig {
            architecture,
            state_dim: 2,
            action_dim: 2,
            history_len: 3,
            width: 16,
            hidden_layers: 2,
            input_noise_std: 0.01,
            input_deltas: false,
        }
    }

    fn settings(iterations: u64) -> SupervisedSettings {
        SupervisedSettings {
            iterations,
            batch_size: 32,
            optimizer: RmsPropConfig::new(RmsPropKind::Tf1, 3e-3),
            seed: 7,
            eval_every: 50,
            checkpoint_every: 50,
        }
    }

    /// Both networks fit a linear map far below the best constant predictor.
    #[test]
    fn learns_a_linear_map_well_below_the_constant_predictor() {
        let (train, validation) = (linear_data(2000, 1), linear_data(300, 2));
        for arch in [Architecture::Mlp, Architecture::Lstm] {
            let mut t = SupervisedTrainer::new(tiny(arch), settings(400), &train).unwrap();
            let dir = test_support::temp_dir(&format!("learn-{arch:?}"));
            t.run(&train, &validation, &dir, &mut Quiet).unwrap();
            let net = t.best_model().unwrap();
            let mut pred = vec![0.0f32; validation.actions.len()];
            net.sample_actions(&validation.histories, validation.len(), &mut StdRng::seed_from_u64(0), &mut pred)
                .unwrap();
            let (got, baseline) = (mse(&pred, &validation.actions), action_variance(&validation));
            assert!(got < 0.1 * baseline, "{arch:?}: MSE {got} vs constant predictor {baseline}");
            let first = t.history()[0].validation_mae;
            assert!(t.best().unwrap().1 < 0.5 * first);
        }
    }

    /// A run interrupted after its checkpoint and resumed reaches the weights of
    /// an uninterrupted run; a different run's settings are refused.
    #[test]
    fn resume_is_exact_and_checks_the_run() {
        let (train, validation) = (linear_data(300, 3), linear_data(50, 4));
        let config = tiny(Architecture::Lstm);
        let short = SupervisedSettings { eval_every: 10, checkpoint_every: 10, ..settings(20) };
        let full_dir = test_support::temp_dir("resume-full");
        let mut full = SupervisedTrainer::new(config.clone(), short.clone(), &train).unwrap();
        full.run(&train, &validation, &full_dir, &mut Quiet).unwrap();

        let part_dir = test_support::temp_dir("resume-part");
        let mut first =
            SupervisedTrainer::new(config.clone(), SupervisedSettings { iterations: 10, ..short.clone() }, &train)
                .unwrap();
        first.run(&train, &validation, &part_dir, &mut Quiet).unwrap();
        first.step(&train).unwrap(); // lost work after the checkpoint
        drop(first);
        let mut resumed = SupervisedTrainer::resume(&part_dir, &config, &short).unwrap();
        assert_eq!(resumed.iteration(), 10);
        resumed.run(&train, &validation, &part_dir, &mut Quiet).unwrap();
        assert_eq!(full.values, resumed.values);
        assert_eq!(full.optimizer.slots, resumed.optimizer.slots);
        assert_eq!(full.best().map(|b| b.0), resumed.best().map(|b| b.0));

        let other = SupervisedSettings { seed: 8, ..short.clone() };
        assert!(matches!(
            SupervisedTrainer::resume(&part_dir, &config, &other),
            Err(BaselineError::CheckpointMismatch { .. })
        ));
        let wider = PNetConfig { width: 32, ..config };
        assert!(SupervisedTrainer::resume(&part_dir, &wider, &short).is_err());
    }

    #[test]
    fn fine_tuning_keeps_the_normaliser_and_bad_inputs_are_errors() {
        let train = linear_data(300, 5);
        let mut t = SupervisedTrainer::new(tiny(Architecture::Mlp), settings(5), &train).unwrap();
        for _ in 0..5 {
            t.step(&train).unwrap();
        }
        let net = t.model().unwrap();
        let mut shifted = linear_data(100, 6);
        shifted.actions.iter_mut().for_each(|v| *v += 10.0);
        let mut tuned = SupervisedTrainer::fine_tune(&net, settings(3), "test").unwrap();
        tuned.step(&shifted).unwrap();
        assert_eq!(tuned.model().unwrap().description().normaliser, net.description().normaliser);
        assert_eq!(tuned.origin(), "fine-tune from test");

        let wrong = WindowedDataset::new(3, 2, 3);
        assert!(SupervisedTrainer::new(tiny(Architecture::Mlp), settings(5), &wrong).is_err());
        let mut nan = linear_data(10, 1);
        nan.histories[0] = f32::NAN;
        assert!(matches!(
            SupervisedTrainer::new(tiny(Architecture::Mlp), settings(5), &nan),
            Err(BaselineError::InvalidData(_))
        ));
        assert!(
            SupervisedTrainer::new(
                tiny(Architecture::Mlp),
                SupervisedSettings { batch_size: 0, ..settings(5) },
                &train
            )
            .is_err()
        );
        assert!(
            SupervisedTrainer::resume(&test_support::temp_dir("none"), &tiny(Architecture::Mlp), &settings(5)).is_err()
        );
    }
}
