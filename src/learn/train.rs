//! Training Q_θ through the solve: batches, Adam, checkpoints, progress and the loss curve.
//!
//! Takes a dataset directory ([`super::Dataset`]) and [`TrainOptions`]; hands on a model
//! file ([`super::NeuralModel`]), a checkpoint beside it, the loss history as CSV and a
//! loss-curve PNG. One step: draw `batch_size` distinct samples (seeded by the run seed
//! and the step number, so a resumed run draws what the uninterrupted one would have),
//! run the network once on their stacked feature rows, solve each sample's PDE in
//! parallel (rayon; one warm [`Solver`] per sample, built once per run on a
//! [`MeshSystem`] shared by the samples of one geometry, so assembly and symbolic
//! analysis happen once per mesh), take the adjoint gradients ([`super::gradient`]),
//! pull them back through the network with the surrogate `Σ k ḡ_k + c ḡ_c`, and take
//! one Adam step on the batch-mean loss. The network runs on the fused path
//! ([`TrainingNet`], f32): forward, hand-derived backward and Adam on plain buffers that
//! a [`TrainingSet`] keeps from step to step, so a step allocates nothing large.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use faer::Par;
use rand::seq::index::sample as sample_indices;
use rand::SeedableRng;
use rayon::prelude::*;

use super::checkpoint::{self, Checkpoint, CheckpointState};
use super::dataset::{Dataset, Sample};
use super::gradient::{sample_gradient, LossWeights, SampleGradient};
use super::network::{tensor_error, CoefficientNet, TrainingNet};
use super::{write_file, LearnError};
use crate::factor::MeshSystem;
use crate::fem::Variant;
use crate::model::mlp::{Mlp, MlpWorkspace, Real};
use crate::model::neural::corrupt_model;
use crate::model::{ModelMetadata, NamedTensor, NeuralModel, Normalisation};
use crate::solve::{GoalCondition, SolveError, Solver};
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
/// Where [`LrSchedule::Cosine`] ends, as a fraction of the initial learning rate.
pub const COSINE_FLOOR: f64 = 0.01;

/// How the learning rate moves over a run.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// The rate given, at every step: the paper's (appendix E).
    #[default]
    Constant,
    /// Half a cosine from the rate given at the first step down to [`COSINE_FLOOR`] of
    /// it at the last (Loshchilov & Hutter's SGDR without restarts): large steps early,
    /// small ones to settle at the end.
    Cosine,
}

impl LrSchedule {
    /// The rate of step `step` (0-based) of `total` from the initial rate `rate`.
    pub fn rate_at(self, rate: f64, step: usize, total: usize) -> f64 {
        match self {
            Self::Constant => rate,
            Self::Cosine => {
                let f = if total > 1 {
                    step.min(total - 1) as f64 / (total - 1) as f64
                } else {
                    1.0
                };
                let half_cosine = 0.5 * (1.0 + (std::f64::consts::PI * f).cos());
                rate * (COSINE_FLOOR + (1.0 - COSINE_FLOOR) * half_cosine)
            }
        }
    }

    /// How a model file records it (`ModelMetadata::schedule`): empty for the paper's.
    pub fn describe(self) -> String {
        match self {
            Self::Constant => String::new(),
            Self::Cosine => "cosine".into(),
        }
    }
}

impl std::fmt::Display for LrSchedule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::Choice::name(*self))
    }
}

impl crate::Choice for LrSchedule {
    const ALL: &'static [Self] = &[Self::Constant, Self::Cosine];

    fn name(self) -> &'static str {
        match self {
            Self::Constant => "constant",
            Self::Cosine => "cosine",
        }
    }

    fn help(self) -> &'static str {
        match self {
            Self::Constant => "the rate given at every step (the paper's)",
            Self::Cosine => "half a cosine from the rate given down to 1 % of it at the last step",
        }
    }
}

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
    /// Temperature ε of the solve, metres (`V = −ε ln z`, the system carrying `c / ε²`);
    /// default 1, the paper's `V = −ln z`. The model file records it.
    pub temperature_m: f64,
    /// Weights of the loss's terms (`gradient::LossWeights`); default the paper's L2 alone.
    pub loss: LossWeights,
    /// Optimiser steps in total (a resumed run continues to this count); default 10 000.
    pub steps: usize,
    /// Samples per step; default 8.
    pub batch_size: usize,
    /// Adam learning rate; default 1e-4.
    pub learning_rate: f64,
    /// How the learning rate moves over the `steps`; default constant (the paper's).
    pub lr_schedule: LrSchedule,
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
            temperature_m: 1.0,
            loss: LossWeights::default(),
            steps: DEFAULT_STEPS,
            batch_size: DEFAULT_BATCH_SIZE,
            learning_rate: DEFAULT_LEARNING_RATE,
            lr_schedule: LrSchedule::Constant,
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
        if !(self.loss.h1.is_finite() && self.loss.h1 >= 0.0) {
            return bad("loss.h1", format!("{} is not a weight >= 0", self.loss.h1));
        }
        if !(self.temperature_m.is_finite() && self.temperature_m > 0.0) {
            return bad(
                "temperature_m",
                format!("{} is not a positive length", self.temperature_m),
            );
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

impl Problem<'_> {
    fn goal(&self) -> GoalCondition {
        GoalCondition::Forcing {
            goal: self.sample.goal,
        }
    }
}

/// A solver for each of `samples`, built in parallel; samples of one geometry with the
/// same mesh share one [`MeshSystem`] (operators and symbolic analysis).
pub(crate) fn problems(
    samples: &[Sample],
    variant: Variant,
    temperature_m: f64,
) -> Result<Vec<Problem<'_>>, LearnError> {
    let mut groups: HashMap<usize, Vec<usize>> = HashMap::new();
    for (i, s) in samples.iter().enumerate() {
        groups.entry(s.geometry).or_default().push(i);
    }
    let groups: Vec<Vec<usize>> = groups.into_values().collect();
    let built = groups
        .par_iter()
        .map(|members| {
            let mut shared: Vec<(usize, Arc<MeshSystem>)> = Vec::new();
            let mut solvers = Vec::with_capacity(members.len());
            for &i in members {
                let mesh = &samples[i].mesh;
                let same = |entry: &&(usize, Arc<MeshSystem>)| {
                    let other = &samples[entry.0].mesh;
                    other.nodes == mesh.nodes && other.triangles == mesh.triangles
                };
                let system = match shared.iter().find(same) {
                    Some((_, system)) => Arc::clone(system),
                    None => {
                        let system = MeshSystem::new(mesh).map_err(SolveError::from)?;
                        shared.push((i, Arc::clone(&system)));
                        system
                    }
                };
                let solver =
                    Solver::on_system(mesh, system, variant)?.with_temperature(temperature_m)?;
                solvers.push((i, solver));
            }
            Ok(solvers)
        })
        .collect::<Result<Vec<_>, LearnError>>()?;
    let mut solvers: Vec<(usize, Solver)> = built.into_iter().flatten().collect();
    solvers.sort_by_key(|(i, _)| *i);
    Ok(solvers
        .into_iter()
        .map(|(i, solver)| Problem {
            sample: &samples[i],
            solver: Mutex::new(solver),
        })
        .collect())
}

/// What one training step measured: the batch-mean loss and how many solves failed.
/// The parameter gradient is in [`TrainingSet::gradient`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepLoss {
    /// Mean loss over the samples whose solve succeeded.
    pub loss: f64,
    /// Solves that failed and were left out of the mean.
    pub failed: usize,
}

/// The samples of a training run, each with its warm solver (see [`problems`]), and the
/// buffers of a step (stacked features, the network's workspace, the upstream and
/// parameter gradients), reused from step to step.
pub struct TrainingSet<'a, T> {
    problems: Vec<Problem<'a>>,
    stacked: Vec<f64>,
    workspace: MlpWorkspace<T>,
    bar_k: Vec<f64>,
    bar_c: Vec<f64>,
    gradient: Option<Mlp<T>>,
    weights: LossWeights,
}

impl<'a, T: Real> TrainingSet<'a, T> {
    /// Builds every sample's solver (solved goal-forced with `variant`, at the paper's
    /// temperature of 1 m).
    pub fn new(samples: &'a [Sample], variant: Variant) -> Result<Self, LearnError> {
        Self::at_temperature(samples, variant, 1.0)
    }

    /// [`TrainingSet::new`] at temperature `temperature_m` (ε, metres): the solves carry
    /// `c / ε²` and the loss compares `V = −ε ln z` with the targets.
    pub fn at_temperature(
        samples: &'a [Sample],
        variant: Variant,
        temperature_m: f64,
    ) -> Result<Self, LearnError> {
        Ok(Self {
            problems: problems(samples, variant, temperature_m)?,
            stacked: Vec::new(),
            workspace: MlpWorkspace::new(),
            bar_k: Vec::new(),
            bar_c: Vec::new(),
            gradient: None,
            weights: LossWeights::default(),
        })
    }

    /// The same set with the loss's terms weighted by `weights`.
    pub fn with_loss(mut self, weights: LossWeights) -> Self {
        self.weights = weights;
        self
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.problems.len()
    }

    /// True when there are no samples.
    pub fn is_empty(&self) -> bool {
        self.problems.is_empty()
    }

    /// The parameter gradient of the last [`TrainingSet::step`], shaped as the net.
    pub fn gradient(&self) -> Option<&Mlp<T>> {
        self.gradient.as_ref()
    }
    /// One optimiser step of `train`: [`TrainingSet::step`] on `batch`, then `adam`'s
    /// update of `net` with the gradient.
    pub(crate) fn step_and_update(
        &mut self,
        net: &mut TrainingNet<T>,
        batch: &[usize],
        adam: &mut Adam,
    ) -> Result<StepLoss, LearnError> {
        let loss = self.step(net, batch)?;
        let gradient = self.gradient().ok_or_else(|| {
            LearnError::DegenerateSample("a training step left no gradient".into())
        })?;
        adam.step(
            net.mlp_mut()
                .parameters_mut()
                .zip(gradient.parameters())
                .map(Some),
        )?;
        Ok(loss)
    }

    /// Loss of the mean loss over `batch` (indices into the samples) and its parameter
    /// gradient (into [`TrainingSet::gradient`]): the network once on the stacked rows,
    /// the solves and adjoints in parallel, the network's backward pass once.
    pub fn step(&mut self, net: &TrainingNet<T>, batch: &[usize]) -> Result<StepLoss, LearnError> {
        let cols = net.inputs();
        if let Some(&bad) = batch.iter().find(|&&i| i >= self.problems.len()) {
            return Err(LearnError::Length {
                what: "batch index",
                got: bad,
                expected: self.problems.len(),
            });
        }
        let rows: Vec<usize> = batch
            .iter()
            .map(|&i| self.problems[i].sample.rows())
            .collect();
        let total_rows: usize = rows.iter().sum();
        self.stacked.clear();
        self.stacked.reserve(total_rows * cols);
        for &i in batch {
            self.stacked
                .extend_from_slice(&self.problems[i].sample.features);
        }
        let par = Par::rayon(0);
        let mlp = net.mlp();
        mlp.forward(
            net.normalisation(),
            &self.stacked,
            total_rows,
            &mut self.workspace,
            par,
        )?;
        let mut offsets = Vec::with_capacity(batch.len());
        let mut at = 0;
        for r in &rows {
            offsets.push(at);
            at += r;
        }
        let (k_all, c_all) = (self.workspace.k(), self.workspace.c());
        let problems = &self.problems;
        let weights = self.weights;
        let results: Vec<Option<SampleGradient>> = batch
            .par_iter()
            .zip(offsets.par_iter().zip(rows.par_iter()))
            .map(|(&i, (&start, &n))| {
                let p = &problems[i];
                let (k, c) = (&k_all[start..start + n], &c_all[start..start + n]);
                let mut solver = p.solver.lock().ok()?;
                let solution = solver.solve(k, c, &p.goal()).ok()?;
                sample_gradient(&solver, &solution, &p.sample.target, weights).ok()
            })
            .collect();
        let solved = results.iter().filter(|r| r.is_some()).count();
        if solved == 0 {
            return Err(LearnError::DegenerateSample(
                "every solve of the batch failed".into(),
            ));
        }
        let scale = 1.0 / solved as f64;
        self.bar_k.clear();
        self.bar_k.resize(total_rows, 0.0);
        self.bar_c.clear();
        self.bar_c.resize(total_rows, 0.0);
        let mut loss = 0.0;
        for ((result, &start), &n) in results.iter().zip(&offsets).zip(&rows) {
            if let Some(g) = result {
                loss += g.loss * scale;
                for (bar, d) in [(&mut self.bar_k, &g.dk), (&mut self.bar_c, &g.dc)] {
                    for (b, v) in bar[start..start + n].iter_mut().zip(d) {
                        *b = v * scale;
                    }
                }
            }
        }
        let gradient = self.gradient.get_or_insert_with(|| mlp.zeros_like());
        mlp.backward(&mut self.workspace, &self.bar_k, &self.bar_c, gradient, par)?;
        Ok(StepLoss {
            loss,
            failed: batch.len() - solved,
        })
    }
}

/// Adam (Kingma & Ba) over plain parameter buffers, moments in f64, exposed so that a
/// checkpoint can resume it exactly.
pub(crate) struct Adam {
    shapes: Vec<Vec<usize>>,
    m: Vec<Vec<f64>>,
    v: Vec<Vec<f64>>,
    step: usize,
    learning_rate: f64,
    schedule: LrSchedule,
    total_steps: usize,
}

impl Adam {
    /// Zero moments for parameter tensors of `shapes`, at a fixed `learning_rate`.
    pub(crate) fn new(shapes: Vec<Vec<usize>>, learning_rate: f64) -> Self {
        Self::scheduled(shapes, learning_rate, LrSchedule::Constant, 1)
    }

    /// As [`Adam::new`], the rate following `schedule` over `total_steps` steps.
    pub(crate) fn scheduled(
        shapes: Vec<Vec<usize>>,
        learning_rate: f64,
        schedule: LrSchedule,
        total_steps: usize,
    ) -> Self {
        let zeros = |s: &Vec<usize>| vec![0.0; s.iter().product()];
        Self {
            m: shapes.iter().map(zeros).collect(),
            v: shapes.iter().map(zeros).collect(),
            shapes,
            step: 0,
            learning_rate,
            schedule,
            total_steps,
        }
    }

    /// The rate the next step takes.
    pub(crate) fn next_rate(&self) -> f64 {
        self.schedule
            .rate_at(self.learning_rate, self.step, self.total_steps)
    }

    /// One step over `(parameters, gradient)` of each tensor in order; a `None` (no
    /// gradient) leaves that tensor and its moments as they are.
    pub(crate) fn step<'p, T: Real>(
        &mut self,
        tensors: impl IntoIterator<Item = Option<(&'p mut [T], &'p [T])>>,
    ) -> Result<(), LearnError> {
        let rate = self.next_rate();
        self.step += 1;
        let t = self.step as i32;
        let correction1 = 1.0 - ADAM_BETA1.powi(t);
        let correction2 = 1.0 - ADAM_BETA2.powi(t);
        let mut count = 0;
        for (i, tensor) in tensors.into_iter().enumerate() {
            count += 1;
            let (Some((params, grad)), Some(m), Some(v)) =
                (tensor, self.m.get_mut(i), self.v.get_mut(i))
            else {
                continue;
            };
            if params.len() != m.len() || grad.len() != m.len() {
                return Err(LearnError::Length {
                    what: "optimiser tensor",
                    got: params.len().min(grad.len()),
                    expected: m.len(),
                });
            }
            for (((p, &g), m), v) in params.iter_mut().zip(grad).zip(m).zip(v) {
                let g = g.wide();
                *m = ADAM_BETA1 * *m + (1.0 - ADAM_BETA1) * g;
                *v = ADAM_BETA2 * *v + (1.0 - ADAM_BETA2) * g * g;
                let update = (*m / correction1) / ((*v / correction2).sqrt() + ADAM_EPSILON);
                *p = T::of(p.wide() - rate * update);
            }
        }
        if count != self.m.len() {
            return Err(LearnError::Length {
                what: "optimiser tensors",
                got: count,
                expected: self.m.len(),
            });
        }
        Ok(())
    }

    /// Moments as named F32 tensors, for the checkpoint.
    pub(crate) fn moments(&self) -> Vec<NamedTensor> {
        let mut out = Vec::new();
        for (which, list) in [("m", &self.m), ("v", &self.v)] {
            for (i, (t, shape)) in list.iter().zip(&self.shapes).enumerate() {
                let values = t.iter().map(|&x| x as f32).collect();
                out.push((format!("{which}.{i}"), shape.clone(), values));
            }
        }
        out
    }

    /// The moments of a checkpoint's optimiser file (`bytes`, read from `path`), `step`
    /// steps in.
    pub(crate) fn restore(
        &mut self,
        bytes: &[u8],
        path: &Path,
        step: usize,
    ) -> Result<(), LearnError> {
        let corrupt = |reason: String| LearnError::from(corrupt_model(path, reason));
        let st =
            safetensors::SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
        for (which, list) in [("m", &mut self.m), ("v", &mut self.v)] {
            for (i, (t, shape)) in list.iter_mut().zip(&self.shapes).enumerate() {
                let name = format!("{which}.{i}");
                let view = st
                    .tensor(&name)
                    .map_err(|_| corrupt(format!("tensor {name} is missing")))?;
                if view.shape() != shape.as_slice() || view.dtype() != safetensors::Dtype::F32 {
                    return Err(corrupt(format!(
                        "tensor {name} has the wrong shape or type"
                    )));
                }
                *t = view
                    .data()
                    .chunks_exact(4)
                    .map(|b| f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])))
                    .collect();
            }
        }
        self.step = step;
        Ok(())
    }
}

/// [`Adam`] over candle variables (the direct-predictor baselines).
pub(crate) struct VarAdam {
    vars: Vec<Var>,
    adam: Adam,
}

impl VarAdam {
    pub(crate) fn new(vars: Vec<Var>, learning_rate: f64) -> Self {
        let shapes = vars.iter().map(|v| v.as_tensor().dims().to_vec()).collect();
        Self {
            vars,
            adam: Adam::new(shapes, learning_rate),
        }
    }

    /// Adam's moments, for a checkpoint.
    pub(crate) fn moments(&self) -> Vec<NamedTensor> {
        self.adam.moments()
    }

    /// Adam's moments from a checkpoint's optimiser file, `step` steps in.
    pub(crate) fn restore(
        &mut self,
        bytes: &[u8],
        path: &Path,
        step: usize,
    ) -> Result<(), LearnError> {
        self.adam.restore(bytes, path, step)
    }

    pub(crate) fn step(&mut self, grads: &GradStore) -> Result<(), LearnError> {
        let flat = |t: &Tensor| {
            t.flatten_all()
                .and_then(|t| t.to_dtype(DType::F64))
                .and_then(|t| t.to_vec1::<f64>())
                .map_err(tensor_error)
        };
        let mut tensors = Vec::with_capacity(self.vars.len());
        for var in &self.vars {
            tensors.push(match grads.get(var.as_tensor()) {
                Some(g) => Some((flat(var.as_tensor())?, flat(g)?)),
                None => None,
            });
        }
        self.adam.step(
            tensors
                .iter_mut()
                .map(|t| t.as_mut().map(|(p, g)| (p.as_mut_slice(), g.as_slice()))),
        )?;
        for (var, t) in self.vars.iter().zip(tensors) {
            if let Some((values, _)) = t {
                let tensor = var.as_tensor();
                let update = Tensor::from_vec(values, tensor.dims(), tensor.device())
                    .and_then(|t| t.to_dtype(tensor.dtype()))
                    .map_err(tensor_error)?;
                var.set(&update).map_err(tensor_error)?;
            }
        }
        Ok(())
    }
}

/// The `batch_size` distinct sample indices of step `step` (with-replacement across
/// steps, without within one), seeded by `(seed, step)`.
pub(crate) fn draw_batch(seed: u64, step: usize, count: usize, batch_size: usize) -> Vec<usize> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    sample_indices(&mut rng, count, batch_size.min(count)).into_vec()
}

/// The revision that trains: `$GROUNDSTATION_GIT_REVISION` as it was at build time, else
/// `git describe --always --dirty` of the working directory (the checkout the README's
/// commands run in), else "unknown". As a flight record's, it never reads the source
/// tree's path, which a copied binary does not have.
pub(crate) fn git_revision() -> String {
    if let Some(rev) = option_env!("GROUNDSTATION_GIT_REVISION") {
        return rev.to_string();
    }
    std::process::Command::new("git")
        .args(["describe", "--always", "--dirty"])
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
    let mut set =
        TrainingSet::<f32>::at_temperature(&dataset.samples, opts.variant, opts.temperature_m)?
            .with_loss(opts.loss);
    let cols = dataset.feature_names().len();
    let normalisation =
        Normalisation::measure(cols, dataset.samples.iter().map(|s| s.features.as_slice()));
    let mut net = TrainingNet::<f32>::new(normalisation, opts.seed)?;
    let metadata = initial_metadata(opts, dataset);
    let new_adam = |net: &TrainingNet<f32>| {
        Adam::scheduled(
            net.mlp().parameter_shapes(),
            opts.learning_rate,
            opts.lr_schedule,
            opts.steps,
        )
    };
    let mut adam = new_adam(&net);
    let mut losses: Vec<f64> = Vec::new();
    let checkpoint = opts.checkpoint_dir();
    if opts.resume && checkpoint::exists(&checkpoint) {
        let saved = load_checkpoint(opts, dataset, &metadata)?;
        net = saved.model;
        adam = new_adam(&net);
        adam.restore(&saved.optimizer, &saved.optimizer_path, saved.state.step)?;
        losses = saved.state.losses;
    }
    let start_step = losses.len();
    let progress = Progress::new(opts.progress, opts.steps, start_step);
    let started = Instant::now();
    let mut failed = 0;
    for step in start_step..opts.steps {
        let batch = draw_batch(opts.seed, step, set.len(), opts.batch_size);
        let g = set.step_and_update(&mut net, &batch, &mut adam)?;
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
        temperature_m: opts.temperature_m,
        objective: opts.objective,
        training_data: dataset.manifest.id.clone(),
        steps: 0,
        git_revision: git_revision(),
        normalisation: Normalisation::identity(cols),
        hidden_width: 0,
        hidden_layers: 0,
        coefficient_floor: 0.0,
        command: opts.command.clone(),
        loss: opts.loss.describe(),
        schedule: opts.lr_schedule.describe(),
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
    net: &TrainingNet<f32>,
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
    checkpoint::write(
        dir,
        &model.to_bytes()?,
        &adam.moments(),
        &run_state(opts, dataset, losses),
    )
}

/// The checkpoint state of a run of `opts` on `dataset` after `losses`.
fn run_state(opts: &TrainOptions, dataset: &Dataset, losses: &[f64]) -> CheckpointState {
    CheckpointState::after(
        losses,
        dataset,
        (opts.seed, opts.batch_size, opts.learning_rate),
        opts.steps,
        opts.lr_schedule.describe(),
    )
}

/// The checkpoint beside `opts.out` (its network on the training path), when a run of
/// `opts` on `dataset` (whose model would have `metadata`) may continue from it.
fn load_checkpoint(
    opts: &TrainOptions,
    dataset: &Dataset,
    metadata: &ModelMetadata,
) -> Result<Checkpoint<TrainingNet<f32>>, LearnError> {
    let dir = opts.checkpoint_dir();
    let read = checkpoint::read(&dir, &run_state(opts, dataset, &[]), |b, p| {
        let model = NeuralModel::from_bytes(b, p)?;
        let steps = model.metadata().steps;
        Ok((model, steps))
    })?;
    let saved = read.model.metadata();
    let differs = [
        ("features", saved.features != metadata.features),
        ("operator variant", saved.variant != metadata.variant),
        ("temperature", saved.temperature_m != metadata.temperature_m),
        ("objective", saved.objective != metadata.objective),
        ("loss", saved.loss != metadata.loss),
    ];
    checkpoint::same_model_settings(&dir, &differs)?;
    Ok(Checkpoint {
        model: TrainingNet::from_model(&read.model)?,
        state: read.state,
        optimizer: read.optimizer,
        optimizer_path: read.optimizer_path,
    })
}

/// The step a run of `opts` on `dataset` would continue from with `resume`: `None`
/// when there is no checkpoint beside `opts.out`, an error (naming why) when there is
/// one it cannot continue from.
pub(crate) fn resume_point(
    opts: &TrainOptions,
    dataset: &Dataset,
) -> Result<Option<usize>, LearnError> {
    if !checkpoint::exists(&opts.checkpoint_dir()) {
        return Ok(None);
    }
    let saved = load_checkpoint(opts, dataset, &initial_metadata(opts, dataset))?;
    Ok(Some(saved.state.step))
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
        } else if self.log && (done.is_multiple_of(self.log_every()) || done == self.total) {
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

    /// Steps between log lines: every 10, or every 1 % of a longer run.
    fn log_every(&self) -> usize {
        (self.total / 100).max(10)
    }
}

/// The mean loss over `samples` (solved goal-forced with `variant`) and its gradient
/// with respect to each of `net.vars()` (flattened, f64), by the path a training step
/// takes (the fused network in the net's dtype: f64 for an F64 net, else f32), on
/// solvers built for this call. For tests and benchmarks; a loop of steps keeps a
/// [`TrainingSet`] instead.
pub fn batch_loss_and_gradients(
    net: &CoefficientNet,
    samples: &[Sample],
    variant: Variant,
) -> Result<(f64, Vec<Vec<f64>>), LearnError> {
    if net.dtype() == DType::F64 {
        fused_loss_and_gradients(&TrainingNet::<f64>::from_net(net)?, samples, variant)
    } else {
        fused_loss_and_gradients(&TrainingNet::<f32>::from_net(net)?, samples, variant)
    }
}

fn fused_loss_and_gradients<T: Real>(
    net: &TrainingNet<T>,
    samples: &[Sample],
    variant: Variant,
) -> Result<(f64, Vec<Vec<f64>>), LearnError> {
    let mut set = TrainingSet::new(samples, variant)?;
    let batch: Vec<usize> = (0..set.len()).collect();
    let g = set.step(net, &batch)?;
    if g.failed > 0 {
        return Err(LearnError::DegenerateSample(format!(
            "{} of {} solves failed",
            g.failed,
            batch.len()
        )));
    }
    let gradient = set
        .gradient()
        .ok_or_else(|| LearnError::DegenerateSample("the step left no gradient".into()))?;
    let grads = gradient
        .parameters()
        .map(|p| p.iter().map(|v| v.wide()).collect())
        .collect();
    Ok((g.loss, grads))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cosine_schedule_falls_from_the_rate_to_its_floor_and_never_rises() {
        let (rate, total) = (1e-3, 101);
        let rates: Vec<f64> = (0..total)
            .map(|s| LrSchedule::Cosine.rate_at(rate, s, total))
            .collect();
        assert_eq!(rates[0], rate);
        assert!((rates[total - 1] - COSINE_FLOOR * rate).abs() < 1e-18);
        let midway = COSINE_FLOOR * rate + (1.0 - COSINE_FLOOR) * rate / 2.0;
        assert!((rates[50] - midway).abs() < 1e-15);
        assert!(rates.windows(2).all(|w| w[1] <= w[0]));
        // Past the end (a run resumed with fewer steps) it stays at the floor.
        assert_eq!(
            LrSchedule::Cosine.rate_at(rate, 500, total),
            rates[total - 1]
        );
        assert!((0..total).all(|s| LrSchedule::Constant.rate_at(rate, s, total) == rate));
    }

    #[test]
    fn adam_takes_the_scheduled_rate_at_each_step() {
        // Adam's first step moves each parameter by the rate (m̂ / √v̂ = sign of g), and
        // with a constant gradient every later step does too (up to ε).
        let total = 5;
        let mut adam = Adam::scheduled(vec![vec![1]], 0.1, LrSchedule::Cosine, total);
        let mut p = [0.0f64];
        for s in 0..total {
            let before = p[0];
            let expected = LrSchedule::Cosine.rate_at(0.1, s, total);
            assert_eq!(adam.next_rate(), expected);
            adam.step([Some((&mut p[..], &[2.0f64][..]))])
                .expect("one tensor of its shape");
            assert!(((before - p[0]) - expected).abs() < 1e-6, "step {s}");
        }
    }
}
