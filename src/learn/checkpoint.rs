//! Checkpoints of a training run, so that a run killed or stopped part-way continues from
//! its last checkpoint instead of from the start.
//!
//! A checkpoint is a directory of two files, each written atomically:
//! [`MODEL_FILE`] (the model at step `n`, in its own format: a Neural-NF or a baseline
//! file) and [`OPTIMIZER_FILE`] (Adam's moments as F32 tensors, and under the
//! `checkpoint` key the [`CheckpointState`] as JSON: the step, the loss history and the
//! settings the run was started with). A run may continue from a checkpoint only when
//! both files are at the same step (a run killed between the two writes leaves them
//! apart) and every setting that shapes its steps is the one the checkpoint was made
//! with ([`CheckpointState::mismatch`]; the model's own settings are checked by its
//! trainer). Used by `train` ([`super::train`]) and by the direct predictors
//! ([`super::baselines`]), so the hours-long trainings of `eval --dataset` resume too.

use std::path::{Path, PathBuf};

use super::{read_file, write_file, LearnError};
use crate::model::neural::{corrupt_model, safetensors_bytes};
use crate::model::NamedTensor;

/// The model at the checkpoint's step.
pub(crate) const MODEL_FILE: &str = "model.safetensors";
/// Adam's moments and the [`CheckpointState`].
pub(crate) const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// The metadata key of the state in [`OPTIMIZER_FILE`].
const STATE_KEY: &str = "checkpoint";

/// Where a run stands and what it was started with.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct CheckpointState {
    /// Steps taken.
    pub(crate) step: usize,
    /// Batch loss of every step taken.
    pub(crate) losses: Vec<f64>,
    /// Seed of the initial weights and of the batch draws.
    pub(crate) seed: u64,
    /// Samples per step.
    pub(crate) batch_size: usize,
    /// Adam's base learning rate.
    pub(crate) learning_rate: f64,
    /// Identifier of the training dataset.
    pub(crate) dataset_id: String,
    /// The steps the run was asked for (absent in checkpoints written before it).
    #[serde(default)]
    pub(crate) total_steps: Option<usize>,
    /// The learning-rate schedule (`LrSchedule::describe`: empty for a constant rate).
    #[serde(default)]
    pub(crate) schedule: String,
}

impl CheckpointState {
    /// The state of a run on `dataset` after `losses`, with its settings: seed, batch
    /// size, learning rate, steps asked for and schedule.
    pub(crate) fn after(
        losses: &[f64],
        dataset: &super::Dataset,
        (seed, batch_size, learning_rate): (u64, usize, f64),
        total_steps: usize,
        schedule: String,
    ) -> Self {
        Self {
            step: losses.len(),
            losses: losses.to_vec(),
            seed,
            batch_size,
            learning_rate,
            dataset_id: dataset.manifest.id.clone(),
            total_steps: Some(total_steps),
            schedule,
        }
    }

    /// Why a run started with `asked`'s settings (its state before the first step)
    /// cannot continue from this one, if it cannot.
    pub(crate) fn mismatch(&self, asked: &CheckpointState) -> Option<String> {
        let differs = |what: &str, was: String, now: String| {
            Some(format!("it was made with {what} {was}, not {now}"))
        };
        if self.dataset_id != asked.dataset_id {
            return differs("dataset", self.dataset_id.clone(), asked.dataset_id.clone());
        }
        if self.seed != asked.seed {
            return differs("seed", self.seed.to_string(), asked.seed.to_string());
        }
        if self.batch_size != asked.batch_size {
            return differs(
                "batch size",
                self.batch_size.to_string(),
                asked.batch_size.to_string(),
            );
        }
        if self.learning_rate != asked.learning_rate {
            return differs(
                "learning rate",
                self.learning_rate.to_string(),
                asked.learning_rate.to_string(),
            );
        }
        if self.schedule != asked.schedule {
            let name = |s: &str| if s.is_empty() { "constant" } else { s }.to_string();
            return differs(
                "learning-rate schedule",
                name(&self.schedule),
                name(&asked.schedule),
            );
        }
        // A decaying rate is a function of the total: another total is another run.
        if !self.schedule.is_empty()
            && self.total_steps.is_some()
            && self.total_steps != asked.total_steps
        {
            let steps = |t: Option<usize>| t.map_or("unknown".into(), |t| t.to_string());
            return differs(
                "a total of steps",
                steps(self.total_steps),
                steps(asked.total_steps),
            );
        }
        if let Some(total) = asked.total_steps {
            if self.step > total {
                return Some(format!(
                    "it is at step {}, past the {total} asked for",
                    self.step
                ));
            }
        }
        None
    }
}

/// Whether `dir` holds a checkpoint (a model file; [`read`] checks the rest).
pub(crate) fn exists(dir: &Path) -> bool {
    dir.join(MODEL_FILE).is_file()
}

/// Writes a checkpoint: the model file's bytes, Adam's moments and the state.
pub(crate) fn write(
    dir: &Path,
    model: &[u8],
    moments: &[NamedTensor],
    state: &CheckpointState,
) -> Result<(), LearnError> {
    let json = serde_json::to_string(state)
        .map_err(|e| LearnError::Tensor(format!("checkpoint state: {e}")))?;
    write_file(&dir.join(MODEL_FILE), model)?;
    write_file(
        &dir.join(OPTIMIZER_FILE),
        &safetensors_bytes(moments, STATE_KEY, json)?,
    )
}

/// A checkpoint read back by [`read`].
#[derive(Debug)]
pub(crate) struct Checkpoint<M> {
    /// The model, as its trainer parsed it.
    pub(crate) model: M,
    /// Where the run stood.
    pub(crate) state: CheckpointState,
    /// The bytes of [`OPTIMIZER_FILE`], for Adam's `restore`.
    pub(crate) optimizer: Vec<u8>,
    /// Its path, for the errors of `restore`.
    pub(crate) optimizer_path: PathBuf,
}

/// Reads the checkpoint in `dir`, each file once: the model as `parse` makes it from the
/// model file's bytes (with the step count its metadata records), the state and the
/// optimiser file, after checking that a run with `asked`'s settings may continue from
/// it and that the model is at the state's step.
pub(crate) fn read<M>(
    dir: &Path,
    asked: &CheckpointState,
    parse: impl FnOnce(&[u8], &Path) -> Result<(M, usize), LearnError>,
) -> Result<Checkpoint<M>, LearnError> {
    let path = dir.join(OPTIMIZER_FILE);
    let bytes = read_file(&path)?;
    let corrupt = |reason: String| LearnError::from(corrupt_model(&path, reason));
    let (_, header) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| corrupt(e.to_string()))?;
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(STATE_KEY))
        .ok_or_else(|| corrupt("no checkpoint state".into()))?;
    let state: CheckpointState =
        serde_json::from_str(json).map_err(|e| corrupt(format!("checkpoint state: {e}")))?;
    if state.losses.len() != state.step {
        return Err(corrupt(format!(
            "{} losses for {} steps",
            state.losses.len(),
            state.step
        )));
    }
    let refuse = |reason: String| refused(dir, reason);
    if let Some(reason) = state.mismatch(asked) {
        return Err(refuse(reason));
    }
    let model_path = dir.join(MODEL_FILE);
    let (model, at) = parse(&read_file(&model_path)?, &model_path)?;
    if at != state.step {
        return Err(refuse(format!(
            "its model is at step {at} and its optimiser at step {} (a run stopped \
             between the two writes)",
            state.step
        )));
    }
    Ok(Checkpoint {
        model,
        state,
        optimizer: bytes,
        optimizer_path: path,
    })
}

/// Refuses to continue from the checkpoint in `dir` when one of the model's `settings`
/// (a name, and whether the checkpoint's model has another) differs, naming the first.
pub(crate) fn same_model_settings(dir: &Path, settings: &[(&str, bool)]) -> Result<(), LearnError> {
    match settings.iter().find(|(_, differs)| *differs) {
        Some((what, _)) => Err(refused(dir, format!("it was made with another {what}"))),
        None => Ok(()),
    }
}

/// The error of a run that cannot continue from the checkpoint in `dir`.
fn refused(dir: &Path, reason: String) -> LearnError {
    LearnError::Config {
        key: "resume",
        reason: format!(
            "cannot continue from the checkpoint in {}: {reason}",
            dir.display()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(step: usize) -> CheckpointState {
        CheckpointState {
            step,
            losses: vec![1.0; step],
            seed: 3,
            batch_size: 8,
            learning_rate: 1e-3,
            dataset_id: "disk-train-0123".into(),
            total_steps: Some(100),
            schedule: String::new(),
        }
    }

    #[test]
    fn a_run_with_the_same_settings_continues_and_any_other_is_refused_by_name() {
        let saved = state(40);
        assert_eq!(saved.mismatch(&state(0)), None);
        // A constant rate does not depend on the total: a longer run continues.
        let longer = CheckpointState {
            total_steps: Some(200),
            ..state(0)
        };
        assert_eq!(saved.mismatch(&longer), None);
        let cases: [(CheckpointState, &str); 6] = [
            (
                CheckpointState {
                    dataset_id: "maze-train-9".into(),
                    ..state(0)
                },
                "dataset",
            ),
            (
                CheckpointState {
                    seed: 4,
                    ..state(0)
                },
                "seed",
            ),
            (
                CheckpointState {
                    batch_size: 4,
                    ..state(0)
                },
                "batch size",
            ),
            (
                CheckpointState {
                    learning_rate: 1e-4,
                    ..state(0)
                },
                "learning rate",
            ),
            (
                CheckpointState {
                    schedule: "cosine".into(),
                    ..state(0)
                },
                "schedule",
            ),
            (
                CheckpointState {
                    total_steps: Some(30),
                    ..state(0)
                },
                "past the 30",
            ),
        ];
        for (asked, word) in cases {
            let why = saved.mismatch(&asked).expect("refused");
            assert!(why.contains(word), "{why} should name {word}");
        }
        // Along a cosine the rate at a step depends on the total.
        let cosine = |total| CheckpointState {
            schedule: "cosine".into(),
            total_steps: Some(total),
            ..state(0)
        };
        let saved = CheckpointState {
            step: 40,
            ..cosine(100)
        };
        assert_eq!(saved.mismatch(&cosine(100)), None);
        assert!(saved.mismatch(&cosine(200)).is_some());
    }

    #[test]
    fn a_checkpoint_torn_between_its_two_writes_is_refused() {
        let dir = tempfile::tempdir().expect("tmp");
        write(dir.path(), b"model", &[], &state(40)).expect("write");
        let read_back =
            read(dir.path(), &state(0), |bytes, _| Ok((bytes.to_vec(), 40))).expect("read");
        assert_eq!(read_back.model, b"model");
        assert_eq!(read_back.state, state(40));
        let err = read(dir.path(), &state(0), |_, _| Ok(((), 60))).expect_err("torn");
        assert!(err.to_string().contains("step 60"), "{err}");
    }
}
