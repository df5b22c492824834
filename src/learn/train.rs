//! Training Q_θ through the solve: batches, Adam, checkpoints, progress and the loss curve.
//!
//! Takes a dataset directory ([`super::Dataset`]) and [`TrainOptions`]; hands on a model
//! file ([`super::NeuralModel`]), a checkpoint beside it, the loss history as CSV and a
//! loss-curve PNG. One step: draw `batch_size` distinct samples (seeded by the run seed
//! and the step number, so a resumed run draws what the uninterrupted one would have),
//! run the network once on their stacked feature rows, solve each sample's PDE in
//! parallel (rayon; one [`Solver`] per sample, factored symbolically once), take the
//! adjoint gradients ([`super::gradient`]), pull them back through the network with the
//! surrogate `Σ k ḡ_k + c ḡ_c`, and take one Adam step on the batch-mean loss.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use rand::seq::index::sample as sample_indices;
use rand::SeedableRng;
use rayon::prelude::*;

use super::dataset::{Dataset, Sample};
use super::gradient::sample_gradient;
use super::network::{tensor_error, CoefficientNet};
use super::{write_file, LearnError};
use crate::fem::Variant;
use crate::model::neural::{corrupt_model, safetensors_bytes};
use crate::model::{ModelMetadata, NamedTensor, NeuralModel, Normalisation};
use crate::solve::{GoalCondition, Solver};
use crate::targets::Objective;

/// Default optimiser steps (paper, appendix E).
pub const DEFAULT_STEPS: usize = 10_000;
/// Default batch size (paper, appendix E).
pub const DEFAULT_BATCH_SIZE: usize = 8;
/// Default Adam learning rate (paper, appendix E).
pub const DEFAULT_LEARNING_RATE: f64 = 1e-4;
/// Adam's first-moment decay.
const ADAM_BETA1: f64 = 0.9;
/// Adam's second-moment decay.
const ADAM_BETA2: f64 = 0.999;
/// Adam's denominator guard.
const ADAM_EPSILON: f64 = 1e-8;

/// How to train (`groundstation train`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainOptions {
    /// Dataset directory (holding `manifest.json`); default `datasets/flight-train`.
    pub dataset: PathBuf,
    /// Objective the model is trained for; must match the dataset's; default eikonal.
    pub objective: Objective,
    /// Operator variant of the solve; default diagonal.
    pub variant: Variant,
    /// Optimiser steps in total (a resumed run continues to this count); default 10 000.
    pub steps: usize,
    /// Samples per step; default 8.
    pub batch_size: usize,
    /// Adam learning rate; default 1e-4.
    pub learning_rate: f64,
    /// Seed of the initial weights and of the batch draws; default 0.
    pub seed: u64,
    /// Write a checkpoint every this many steps (0: only at the end); default 250.
    pub checkpoint_every: usize,
    /// Continue from the checkpoint beside `out` when there is one; default false.
    pub resume: bool,
    /// Model file to write; default `models/flight.safetensors`.
    pub out: PathBuf,
    /// Model name (the middle of its id); default the dataset's family.
    pub name: Option<String>,
    /// Show a progress bar (on a terminal) or log lines (otherwise); default true.
    pub progress: bool,
    /// Free text stored as the model's reproducing command; default empty.
    pub command: String,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            dataset: PathBuf::from("datasets/flight-train"),
            objective: Objective::Eikonal,
            variant: Variant::Diagonal,
            steps: DEFAULT_STEPS,
            batch_size: DEFAULT_BATCH_SIZE,
            learning_rate: DEFAULT_LEARNING_RATE,
            seed: 0,
            checkpoint_every: 250,
            resume: false,
            out: PathBuf::from("models/flight.safetensors"),
            name: None,
            progress: true,
            command: String::new(),
        }
    }
}

impl TrainOptions {
    /// Checks every field's range, naming the bad key.
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |key: &'static str, reason: String| Err(LearnError::Config { key, reason });
        if self.steps == 0 {
            return bad("steps", "must be at least 1".into());
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad(
                "learning_rate",
                format!("{} is not > 0", self.learning_rate),
            );
        }
        Ok(())
    }

    /// The checkpoint directory beside the model file: `<out>.checkpoint`.
    pub fn checkpoint_dir(&self) -> PathBuf {
        let mut name = self.out.as_os_str().to_owned();
        name.push(".checkpoint");
        PathBuf::from(name)
    }
}

/// What a training run did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrainReport {
    /// The model file written.
    pub model: PathBuf,
    /// Its id.
    pub model_id: String,
    /// Steps completed in total (including resumed ones).
    pub steps: usize,
    /// Steps taken by this call.
    pub steps_this_run: usize,
    /// Mean batch loss over the first (up to) 50 steps of the history.
    pub initial_loss: f64,
    /// Mean batch loss over the last (up to) 50 steps.
    pub final_loss: f64,
    /// Mean wall time per step in this call, milliseconds.
    pub step_ms: f64,
    /// Sample solves that failed and were left out of their batch.
    pub failed_solves: usize,
    /// Batch loss of every step so far (resumed steps included).
    pub losses: Vec<f64>,
    /// Loss history CSV.
    pub loss_csv: PathBuf,
    /// Loss curve PNG, when it could be drawn.
    pub loss_png: Option<PathBuf>,
}

/// One sample prepared for training: its data and its solver.
pub(crate) struct Problem<'a> {
    pub(crate) sample: &'a Sample,
    pub(crate) solver: Mutex<Solver>,
}

impl<'a> Problem<'a> {
    pub(crate) fn new(sample: &'a Sample, variant: Variant) -> Result<Self, LearnError> {
        Ok(Self {
            sample,
            solver: Mutex::new(Solver::new(&sample.mesh, variant)?),
        })
    }

    fn goal(&self) -> GoalCondition {
        GoalCondition::Forcing {
            goal: self.sample.goal,
        }
    }
}

/// The batch-mean loss, the parameter gradients of it, and how many solves failed.
pub(crate) struct BatchGradient {
    pub(crate) loss: f64,
    pub(crate) grads: GradStore,
    pub(crate) failed: usize,
}

/// Loss and parameter gradient of the mean loss over `batch` (indices into `problems`).
pub(crate) fn batch_gradient(
    net: &CoefficientNet,
    problems: &[Problem<'_>],
    batch: &[usize],
) -> Result<BatchGradient, LearnError> {
    let cols = net.inputs();
    let rows: Vec<usize> = batch.iter().map(|&i| problems[i].sample.rows()).collect();
    let total_rows: usize = rows.iter().sum();
    let mut stacked = Vec::with_capacity(total_rows * cols);
    for &i in batch {
        stacked.extend_from_slice(&problems[i].sample.features);
    }
    let out = net.forward(&net.input_tensor(&stacked, total_rows)?)?;
    let (k_all, c_all) = super::network::split_columns(&out)?;
    let mut offsets = Vec::with_capacity(batch.len());
    let mut at = 0;
    for r in &rows {
        offsets.push(at);
        at += r;
    }
    let results: Vec<Option<super::gradient::SampleGradient>> = batch
        .par_iter()
        .zip(offsets.par_iter().zip(rows.par_iter()))
        .map(|(&i, (&start, &n))| {
            let p = &problems[i];
            let (k, c) = (&k_all[start..start + n], &c_all[start..start + n]);
            let mut solver = p.solver.lock().ok()?;
            let solution = solver.solve(k, c, &p.goal()).ok()?;
            sample_gradient(&solver, &solution, &p.sample.target).ok()
        })
        .collect();
    let solved = results.iter().filter(|r| r.is_some()).count();
    if solved == 0 {
        return Err(LearnError::DegenerateSample(
            "every solve of the batch failed".into(),
        ));
    }
    let scale = 1.0 / solved as f64;
    let mut bar = vec![0.0; 2 * total_rows];
    let mut loss = 0.0;
    for ((result, &start), &n) in results.iter().zip(&offsets).zip(&rows) {
        if let Some(g) = result {
            loss += g.loss * scale;
            for j in 0..n {
                bar[2 * (start + j)] = g.dk[j] * scale;
                bar[2 * (start + j) + 1] = g.dc[j] * scale;
            }
        }
    }
    let bar = Tensor::from_vec(bar, (total_rows, 2), out.device())
        .and_then(|t| t.to_dtype(out.dtype()))
        .map_err(tensor_error)?;
    let grads = out
        .mul(&bar)
        .and_then(|t| t.sum_all())
        .and_then(|s| s.backward())
        .map_err(tensor_error)?;
    Ok(BatchGradient {
        loss,
        grads,
        failed: batch.len() - solved,
    })
}

/// Adam (Kingma & Ba) over candle variables, with its moments exposed so that a
/// checkpoint can resume it exactly (candle-nn's `AdamW` keeps them private).
pub(crate) struct Adam {
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: usize,
    learning_rate: f64,
}

impl Adam {
    pub(crate) fn new(vars: Vec<Var>, learning_rate: f64) -> Result<Self, LearnError> {
        let zeros = |v: &Var| v.as_tensor().zeros_like().map_err(tensor_error);
        let m = vars.iter().map(zeros).collect::<Result<Vec<_>, _>>()?;
        let v = vars.iter().map(zeros).collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            vars,
            m,
            v,
            step: 0,
            learning_rate,
        })
    }

    pub(crate) fn step(&mut self, grads: &GradStore) -> Result<(), LearnError> {
        self.step += 1;
        let t = self.step as i32;
        let correction1 = 1.0 - ADAM_BETA1.powi(t);
        let correction2 = 1.0 - ADAM_BETA2.powi(t);
        for ((var, m), v) in self.vars.iter().zip(&mut self.m).zip(&mut self.v) {
            // Detached: a gradient (and so a moment built from it) would otherwise keep
            // the whole step's autograd graph, activations included, alive.
            let Some(g) = grads.get(var.as_tensor()).map(Tensor::detach) else {
                continue;
            };
            let update = (|| -> candle_core::Result<Tensor> {
                *m = ((m.affine(ADAM_BETA1, 0.0))? + g.affine(1.0 - ADAM_BETA1, 0.0)?)?.detach();
                *v = ((v.affine(ADAM_BETA2, 0.0))? + g.sqr()?.affine(1.0 - ADAM_BETA2, 0.0)?)?
                    .detach();
                let m_hat = m.affine(1.0 / correction1, 0.0)?;
                let v_hat = v.affine(1.0 / correction2, 0.0)?;
                let denom = v_hat.sqrt()?.affine(1.0, ADAM_EPSILON)?;
                Ok(var
                    .as_tensor()
                    .sub(&(m_hat.div(&denom)?.affine(self.learning_rate, 0.0))?)?
                    .detach())
            })()
            .map_err(tensor_error)?;
            var.set(&update).map_err(tensor_error)?;
        }
        Ok(())
    }

    /// Moments as named F32 tensors, for the checkpoint.
    fn moments(&self) -> Result<Vec<NamedTensor>, LearnError> {
        let mut out = Vec::new();
        for (which, list) in [("m", &self.m), ("v", &self.v)] {
            for (i, t) in list.iter().enumerate() {
                let values = t
                    .flatten_all()
                    .and_then(|t| t.to_dtype(DType::F32))
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(tensor_error)?;
                out.push((format!("{which}.{i}"), t.dims().to_vec(), values));
            }
        }
        Ok(out)
    }

    fn restore(&mut self, path: &Path, step: usize) -> Result<(), LearnError> {
        let bytes = super::read_file(path)?;
        let corrupt = |reason: String| LearnError::from(corrupt_model(path, reason));
        let st =
            safetensors::SafeTensors::deserialize(&bytes).map_err(|e| corrupt(e.to_string()))?;
        for (which, list) in [("m", &mut self.m), ("v", &mut self.v)] {
            for (i, t) in list.iter_mut().enumerate() {
                let name = format!("{which}.{i}");
                let view = st
                    .tensor(&name)
                    .map_err(|_| corrupt(format!("tensor {name} is missing")))?;
                if view.shape() != t.dims() || view.dtype() != safetensors::Dtype::F32 {
                    return Err(corrupt(format!(
                        "tensor {name} has the wrong shape or type"
                    )));
                }
                let values: Vec<f32> = view
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                *t = Tensor::from_vec(values, t.dims(), t.device())
                    .and_then(|x| x.to_dtype(t.dtype()))
                    .map_err(tensor_error)?;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// The checkpoint's own metadata.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CheckpointState {
    step: usize,
    losses: Vec<f64>,
    seed: u64,
    batch_size: usize,
    learning_rate: f64,
    dataset_id: String,
}

/// The `batch_size` distinct sample indices of step `step` (with-replacement across
/// steps, without within one), seeded by `(seed, step)`.
pub(crate) fn draw_batch(seed: u64, step: usize, count: usize, batch_size: usize) -> Vec<usize> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    sample_indices(&mut rng, count, batch_size.min(count)).into_vec()
}

/// `git describe --always --dirty`, or "unknown".
pub(crate) fn git_revision() -> String {
    std::process::Command::new("git")
        .args(["describe", "--always", "--dirty"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

pub(crate) fn mean_of(values: &[f64]) -> f64 {
    if values.is_empty() {
        f64::NAN
    } else {
        values.iter().sum::<f64>() / values.len() as f64
    }
}

/// Trains a coefficient network on a dataset (module docs) and writes the model file.
pub fn train(opts: &TrainOptions) -> Result<TrainReport, LearnError> {
    opts.validate()?;
    let dataset = Dataset::load(&opts.dataset)?;
    train_on(opts, &dataset)
}

/// [`train`] on a dataset already in memory (`opts.dataset` only names it in errors),
/// e.g. one narrowed to a feature subset by [`Dataset::select_features`].
pub fn train_on(opts: &TrainOptions, dataset: &Dataset) -> Result<TrainReport, LearnError> {
    opts.validate()?;
    if dataset.manifest.objective != opts.objective {
        return Err(LearnError::Config {
            key: "objective",
            reason: format!(
                "the dataset {} holds {:?} targets, not {:?}",
                opts.dataset.display(),
                dataset.manifest.objective,
                opts.objective
            ),
        });
    }
    let problems = dataset
        .samples
        .par_iter()
        .map(|s| Problem::new(s, opts.variant))
        .collect::<Result<Vec<_>, _>>()?;
    let cols = dataset.feature_names().len();
    let normalisation =
        Normalisation::measure(cols, dataset.samples.iter().map(|s| s.features.as_slice()));
    let mut net = CoefficientNet::new(normalisation, opts.seed, DType::F32)?;
    let metadata = initial_metadata(opts, dataset);
    let mut adam = Adam::new(net.vars(), opts.learning_rate)?;
    let mut losses: Vec<f64> = Vec::new();
    let checkpoint = opts.checkpoint_dir();
    if opts.resume && checkpoint.join("model.safetensors").exists() {
        let (restored, state) = load_checkpoint(&checkpoint, &dataset.manifest.id)?;
        net = restored;
        adam = Adam::new(net.vars(), opts.learning_rate)?;
        adam.restore(&checkpoint.join("optimizer.safetensors"), state.step)?;
        losses = state.losses;
    }
    let start_step = losses.len();
    let progress = Progress::new(opts.progress, opts.steps, start_step);
    let started = Instant::now();
    let mut failed = 0;
    for step in start_step..opts.steps {
        let batch = draw_batch(opts.seed, step, problems.len(), opts.batch_size);
        let g = batch_gradient(&net, &problems, &batch)?;
        adam.step(&g.grads)?;
        failed += g.failed;
        losses.push(g.loss);
        let recent = mean_of(&losses[losses.len().saturating_sub(50)..]);
        progress.tick(step + 1, recent);
        let done = step + 1;
        if opts.checkpoint_every > 0
            && done.is_multiple_of(opts.checkpoint_every)
            && done < opts.steps
        {
            save_checkpoint(&checkpoint, &net, &metadata, &adam, &losses, opts, dataset)?;
        }
    }
    progress.finish();
    let steps_this_run = opts.steps.saturating_sub(start_step);
    let step_ms = if steps_this_run > 0 {
        started.elapsed().as_secs_f64() * 1e3 / steps_this_run as f64
    } else {
        0.0
    };
    save_checkpoint(&checkpoint, &net, &metadata, &adam, &losses, opts, dataset)?;
    let model = net.to_model(ModelMetadata {
        steps: losses.len(),
        ..metadata
    })?;
    model.save(&opts.out)?;
    let (loss_csv, loss_png) = write_loss_history(&opts.out, &losses)?;
    Ok(TrainReport {
        model: opts.out.clone(),
        model_id: model.model_id(),
        steps: losses.len(),
        steps_this_run,
        initial_loss: mean_of(&losses[..losses.len().min(50)]),
        final_loss: mean_of(&losses[losses.len().saturating_sub(50)..]),
        step_ms,
        failed_solves: failed,
        losses,
        loss_csv,
        loss_png,
    })
}

/// The metadata of a model trained by `opts` on `dataset`, before any step.
fn initial_metadata(opts: &TrainOptions, dataset: &Dataset) -> ModelMetadata {
    let cols = dataset.feature_names().len();
    ModelMetadata {
        format: String::new(),
        name: opts
            .name
            .clone()
            .unwrap_or_else(|| dataset.manifest.family.to_string()),
        features: dataset.feature_names().to_vec(),
        variant: opts.variant,
        objective: opts.objective,
        training_data: dataset.manifest.id.clone(),
        steps: 0,
        git_revision: git_revision(),
        normalisation: Normalisation::identity(cols),
        hidden_width: 0,
        hidden_layers: 0,
        coefficient_floor: 0.0,
        command: opts.command.clone(),
    }
}

/// `<out>.loss.csv` (always) and `<out>.loss.png` (when it can be drawn).
fn write_loss_history(
    out: &Path,
    losses: &[f64],
) -> Result<(PathBuf, Option<PathBuf>), LearnError> {
    let loss_csv = out.with_extension("loss.csv");
    let csv: String = std::iter::once("step,loss\n".to_string())
        .chain(
            losses
                .iter()
                .enumerate()
                .map(|(i, l)| format!("{},{l}\n", i + 1)),
        )
        .collect();
    write_file(&loss_csv, csv.as_bytes())?;
    let png = out.with_extension("loss.png");
    let loss_png = super::plot::loss_curve(&png, losses).ok().map(|_| png);
    Ok((loss_csv, loss_png))
}

fn save_checkpoint(
    dir: &Path,
    net: &CoefficientNet,
    metadata: &ModelMetadata,
    adam: &Adam,
    losses: &[f64],
    opts: &TrainOptions,
    dataset: &Dataset,
) -> Result<(), LearnError> {
    let model = net.to_model(ModelMetadata {
        steps: losses.len(),
        ..metadata.clone()
    })?;
    model.save(&dir.join("model.safetensors"))?;
    let state = CheckpointState {
        step: losses.len(),
        losses: losses.to_vec(),
        seed: opts.seed,
        batch_size: opts.batch_size,
        learning_rate: opts.learning_rate,
        dataset_id: dataset.manifest.id.clone(),
    };
    let json = serde_json::to_string(&state)
        .map_err(|e| LearnError::Tensor(format!("checkpoint state: {e}")))?;
    let bytes = safetensors_bytes(&adam.moments()?, "checkpoint", json)?;
    write_file(&dir.join("optimizer.safetensors"), &bytes)
}

fn load_checkpoint(
    dir: &Path,
    dataset_id: &str,
) -> Result<(CoefficientNet, CheckpointState), LearnError> {
    let model = NeuralModel::load(&dir.join("model.safetensors"))?;
    let path = dir.join("optimizer.safetensors");
    let bytes = std::fs::read(&path).map_err(|source| LearnError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let corrupt = |reason: String| LearnError::from(corrupt_model(&path, reason));
    let (_, header) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| corrupt(e.to_string()))?;
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get("checkpoint"))
        .ok_or_else(|| corrupt("no checkpoint state".into()))?;
    let state: CheckpointState =
        serde_json::from_str(json).map_err(|e| corrupt(format!("checkpoint state: {e}")))?;
    if state.dataset_id != dataset_id {
        return Err(LearnError::Config {
            key: "resume",
            reason: format!(
                "the checkpoint in {} was trained on dataset {}, not {dataset_id}",
                dir.display(),
                state.dataset_id
            ),
        });
    }
    Ok((CoefficientNet::from_model(&model, DType::F32)?, state))
}

/// A progress bar on a terminal, log lines on stderr otherwise, nothing when disabled.
pub(crate) struct Progress {
    bar: Option<indicatif::ProgressBar>,
    log: bool,
    total: usize,
    started: Instant,
    first: usize,
}

impl Progress {
    pub(crate) fn new(enabled: bool, total: usize, done: usize) -> Self {
        use std::io::IsTerminal;
        let terminal = std::io::stderr().is_terminal();
        let bar = (enabled && terminal).then(|| {
            let bar = indicatif::ProgressBar::new(total as u64);
            let style = indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:40}] {pos}/{len} loss {msg} ETA {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
            bar.set_style(style);
            bar.set_position(done as u64);
            bar
        });
        Self {
            bar,
            log: enabled && !terminal,
            total,
            started: Instant::now(),
            first: done,
        }
    }

    pub(crate) fn tick(&self, done: usize, loss: f64) {
        if let Some(bar) = &self.bar {
            bar.set_position(done as u64);
            bar.set_message(format!("{loss:.5}"));
        } else if self.log && (done.is_multiple_of(10) || done == self.total) {
            let elapsed = self.started.elapsed().as_secs_f64();
            let rate = elapsed / (done - self.first).max(1) as f64;
            let eta = rate * (self.total - done) as f64;
            eprintln!(
                "step {done}/{} loss {loss:.5} ({:.0} ms/step, ETA {:.0} s)",
                self.total,
                rate * 1e3,
                eta
            );
        }
    }

    pub(crate) fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish();
        }
    }
}

/// The mean loss over `samples` (solved goal-forced with `variant`) and its gradient
/// with respect to each of `net.vars()` (flattened, f64), by the same path a training
/// step takes. For tests and benchmarks.
pub fn batch_loss_and_gradients(
    net: &CoefficientNet,
    samples: &[Sample],
    variant: Variant,
) -> Result<(f64, Vec<Vec<f64>>), LearnError> {
    let problems = samples
        .iter()
        .map(|s| Problem::new(s, variant))
        .collect::<Result<Vec<_>, _>>()?;
    let batch: Vec<usize> = (0..problems.len()).collect();
    let g = batch_gradient(net, &problems, &batch)?;
    if g.failed > 0 {
        return Err(LearnError::DegenerateSample(format!(
            "{} of {} solves failed",
            g.failed,
            batch.len()
        )));
    }
    let grads = net
        .vars()
        .iter()
        .map(|v| match g.grads.get(v.as_tensor()) {
            Some(t) => t
                .flatten_all()
                .and_then(|t| t.to_dtype(DType::F64))
                .and_then(|t| t.to_vec1::<f64>())
                .map_err(tensor_error),
            None => Ok(vec![0.0; v.elem_count()]),
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((g.loss, grads))
}
