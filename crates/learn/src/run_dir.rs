//! The files of a training run directory and the schedule a run follows,
//! shared by the GAN trainer ([`crate::train::trainer`]) and the supervised
//! baselines ([`crate::baselines::supervised`]): one evaluation log (a JSON
//! record a line, rewritten whole from the in-memory history, so after a
//! resume it never holds entries past the checkpoint) and one checkpoint
//! (named tensors plus JSON metadata under a key of the run's kind).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::Serialize;

use gantrack_core::model::params::ParamSpec;
use gantrack_core::model::tensor_file::{self, NamedTensor, TensorFileError};

/// File name of the checkpoint inside a run directory.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// File name of the evaluation log (JSON lines) inside a run directory.
pub const EVAL_LOG_FILE: &str = "eval.jsonl";

/// Why a run's files could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RunFileError {
    /// A record or the metadata could not be encoded.
    #[error("cannot encode run state: {0}")]
    Encode(#[from] serde_json::Error),
    /// Writing the file failed.
    #[error(transparent)]
    File(#[from] TensorFileError),
}

/// Rewrites `run_dir`'s evaluation log from `history`, atomically.
pub fn write_eval_log<R: Serialize>(run_dir: &Path, history: &[R]) -> Result<(), RunFileError> {
    let mut text = String::new();
    for record in history {
        text.push_str(&serde_json::to_string(record)?);
        text.push('\n');
    }
    tensor_file::write_atomically(&run_dir.join(EVAL_LOG_FILE), text.as_bytes())?;
    Ok(())
}

/// Adds one parameter set's `values` (in `specs` order) to a checkpoint's
/// tensors, each named `prefix` + its parameter name.
pub fn insert_params(
    tensors: &mut BTreeMap<String, NamedTensor>,
    prefix: &str,
    specs: &[ParamSpec],
    values: &[Vec<f32>],
) {
    for (spec, v) in specs.iter().zip(values) {
        tensors.insert(format!("{prefix}{}", spec.name), NamedTensor { shape: spec.shape.clone(), values: v.clone() });
    }
}

/// Writes `run_dir`'s checkpoint: the tensors, and `meta` as JSON under `meta_key`.
pub fn write_checkpoint<M: Serialize>(
    run_dir: &Path,
    tensors: &BTreeMap<String, NamedTensor>,
    meta_key: &str,
    meta: &M,
) -> Result<PathBuf, RunFileError> {
    let text = serde_json::to_string(meta)?;
    let path = run_dir.join(CHECKPOINT_FILE);
    tensor_file::write(&path, tensors, HashMap::from([(meta_key.to_string(), text)]))?;
    Ok(path)
}

/// When a run evaluates and checkpoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    /// The iteration the run stops at.
    pub iterations: u64,
    /// Evaluate every this many iterations (and at the last).
    pub eval_every: u64,
    /// Checkpoint every this many iterations (and at the last).
    pub checkpoint_every: u64,
}

/// What a run is asked to do next by [`drive`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Due {
    /// One training step.
    Step,
    /// Evaluate, report and rewrite the evaluation log.
    Evaluation,
    /// Write the checkpoint.
    Checkpoint,
}

/// Runs from `iteration` to `schedule.iterations`: an evaluation first when the
/// run is `fresh` (no history yet), then steps, each followed by an evaluation
/// and a checkpoint when due (every `eval_every` / `checkpoint_every`
/// iterations, and both at the last). `on` does what is due and returns the
/// run's iteration afterwards.
pub fn drive<E>(
    schedule: &Schedule,
    mut iteration: u64,
    fresh: bool,
    mut on: impl FnMut(Due) -> Result<u64, E>,
) -> Result<(), E> {
    if fresh {
        on(Due::Evaluation)?;
    }
    while iteration < schedule.iterations {
        iteration = on(Due::Step)?;
        let last = iteration >= schedule.iterations;
        if iteration.is_multiple_of(schedule.eval_every) || last {
            on(Due::Evaluation)?;
        }
        if iteration.is_multiple_of(schedule.checkpoint_every) || last {
            on(Due::Checkpoint)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_evaluates_and_checkpoints_on_schedule_and_at_the_end() {
        let schedule = Schedule { iterations: 5, eval_every: 2, checkpoint_every: 3 };
        let mut iteration = 0;
        let mut seen = Vec::new();
        drive::<()>(&schedule, 0, true, |due| {
            if due == Due::Step {
                iteration += 1;
            } else {
                seen.push((iteration, due));
            }
            Ok(iteration)
        })
        .unwrap();
        let expected = [
            (0, Due::Evaluation),
            (2, Due::Evaluation),
            (3, Due::Checkpoint),
            (4, Due::Evaluation),
            (5, Due::Evaluation),
            (5, Due::Checkpoint),
        ];
        assert_eq!(seen, expected);
        // A resumed run (history present) does not evaluate before its first step.
        let mut calls = 0;
        drive::<()>(&schedule, 5, false, |_| {
            calls += 1;
            Ok(5)
        })
        .unwrap();
        assert_eq!(calls, 0);
    }

    #[test]
    fn the_log_is_rewritten_whole_and_the_checkpoint_holds_the_metadata() {
        let dir = std::env::temp_dir().join(format!("gantrack-run-dir-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        write_eval_log(&dir, &[1, 2, 3]).unwrap();
        write_eval_log(&dir, &[1, 2]).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join(EVAL_LOG_FILE)).unwrap(), "1\n2\n");
        let spec = ParamSpec { name: "w".into(), shape: vec![2], fan_in: 1 };
        let mut tensors = BTreeMap::new();
        insert_params(&mut tensors, "opt.", std::slice::from_ref(&spec), &[vec![1.0, 2.0]]);
        let path = write_checkpoint(&dir, &tensors, "test.meta", &serde_json::json!({"iteration": 7})).unwrap();
        let file = tensor_file::read(&path).unwrap();
        assert_eq!(file.tensors["opt.w"].values, vec![1.0, 2.0]);
        assert_eq!(file.metadata["test.meta"], r#"{"iteration":7}"#);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
