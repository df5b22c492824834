//! The paper's result tables on our own splits: Table 1 (every model, ID and OOD relative
//! L2), Table 3 (unlearned PDE / intrinsic / Neural-NF), Table 4 (policy cosine distance
//! and gradient smoothness) and the feature ablation (Neural-NF on depth; depth + HKS;
//! all features).
//!
//! Takes [`TablesOptions`] (train, ID test and OOD dataset directories, steps, seed, which
//! models); trains every learned model on the train split with the same steps, batch
//! size, learning rate and seed (Neural-NF through the solve by [`train_on`], the direct
//! predictors by [`train_baseline`]; a given Neural-NF file is used as it is instead),
//! scores each on the ID test and OOD splits through the one [`ValueModel`] path, and
//! hands on [`Tables`], which render as markdown ([`Tables::to_markdown`]) and write as
//! CSV + markdown + JSON ([`Tables::write`]). The full-feature row of the ablation is the
//! Table 1 Neural-NF row itself.

use std::path::{Path, PathBuf};

use super::baselines::{
    self, train_baseline, BaselineConfig, BaselineKind, BaselineModel, BaselineOptions,
};
use super::dataset::{Dataset, Sample};
use super::eval::{
    evaluate_values, policy_smoothness, EvalReport, SolvedValues, Summary, ValueModel,
};
use super::gradient::{Anchor, LossWeights};
use super::train::{resume_point, train_on, LrSchedule, TrainOptions};
use super::{write_file, LearnError};
use crate::fem::Variant;
use crate::model::UnlearnedPde;
use crate::model::{CoefficientModel, ModelError, NeuralModel};

/// Steps between the checkpoints of every model the tables train.
pub const CHECKPOINT_EVERY: usize = 250;

/// A row of the tables.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TableModel {
    /// Neural-NF: learned coefficients, then the solve.
    NeuralNf,
    /// The PDE with constant coefficients ([`TablesOptions::unlearned`]).
    Unlearned,
    /// Intrinsic features → V directly.
    Intrinsic,
    /// DeepONet on Euclidean inputs.
    #[serde(rename = "deeponet")]
    DeepOnet,
    /// PointNet on Euclidean inputs.
    #[serde(rename = "pointnet")]
    PointNet,
    /// Mesh message-passing GNN on Euclidean inputs.
    Gnn,
}

impl crate::Choice for TableModel {
    const ALL: &'static [Self] = &TableModel::ALL;

    fn name(self) -> &'static str {
        match self {
            Self::NeuralNf => "neural-nf",
            Self::Unlearned => "unlearned",
            Self::Intrinsic => "intrinsic",
            Self::DeepOnet => "deeponet",
            Self::PointNet => "pointnet",
            Self::Gnn => "gnn",
        }
    }

    fn help(self) -> &'static str {
        match self {
            Self::NeuralNf => "learned coefficients, then the solve",
            Self::Unlearned => "the PDE with constant coefficients",
            Self::Intrinsic => "intrinsic features to V directly",
            Self::DeepOnet => "DeepONet on Euclidean inputs",
            Self::PointNet => "PointNet on Euclidean inputs",
            Self::Gnn => "mesh message-passing GNN",
        }
    }
}

impl TableModel {
    /// Every model, in table order.
    pub const ALL: [Self; 6] = [
        Self::NeuralNf,
        Self::Unlearned,
        Self::Intrinsic,
        Self::DeepOnet,
        Self::PointNet,
        Self::Gnn,
    ];

    /// The row label.
    pub fn label(self) -> &'static str {
        match self {
            Self::NeuralNf => "Neural-NF",
            Self::Unlearned => "Unlearned PDE",
            Self::Intrinsic => "Intrinsic",
            Self::DeepOnet => "DeepONet",
            Self::PointNet => "PointNet",
            Self::Gnn => "GNN",
        }
    }

    /// The direct predictor behind the row, if it is one.
    pub fn baseline(self) -> Option<BaselineKind> {
        match self {
            Self::NeuralNf | Self::Unlearned => None,
            Self::Intrinsic => Some(BaselineKind::Intrinsic),
            Self::DeepOnet => Some(BaselineKind::DeepOnet),
            Self::PointNet => Some(BaselineKind::PointNet),
            Self::Gnn => Some(BaselineKind::Gnn),
        }
    }
}

/// How to build the tables (`groundstation eval --dataset`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TablesOptions {
    /// Training split directory; default `datasets/maze-train`.
    pub train: PathBuf,
    /// In-distribution test split directory; default `datasets/maze-test`.
    pub test: PathBuf,
    /// Out-of-distribution split directory; default `datasets/maze-ood`.
    pub ood: PathBuf,
    /// Rows to produce, in order; default all of [`TableModel::ALL`].
    pub models: Vec<TableModel>,
    /// Optimiser steps of every model trained here; default 2000.
    pub steps: usize,
    /// Samples per step; default 8.
    pub batch_size: usize,
    /// Adam learning rate of every model trained here; default 1e-3.
    pub learning_rate: f64,
    /// Seed of every model trained here; default 0.
    pub seed: u64,
    /// A trained Neural-NF file to evaluate instead of training one; default none.
    pub neural_model: Option<PathBuf>,
    /// Also train Neural-NF on depth only and on depth + HKS; default true.
    pub feature_ablation: bool,
    /// Operator variant of every solve; default diagonal.
    pub variant: Variant,
    /// Temperature ε of Neural-NF's `V = −ε ln z`, metres; default 1 (the paper's
    /// `V = −ln z`). The unlearned row is solved at the same ε.
    pub temperature_m: f64,
    /// The constant every model's training loss removes from `V`; default the best one.
    pub anchor: Anchor,
    /// How every Neural-NF's learning rate moves over its steps; default constant (the
    /// paper's). The direct predictors keep a constant rate.
    pub lr_schedule: LrSchedule,
    /// Sizes of the direct predictors; default [`BaselineConfig::default`].
    pub baseline: BaselineConfig,
    /// Coefficients of the unlearned PDE row; default k = 1, c = 4.
    pub unlearned: UnlearnedPde,
    /// Directory for the tables and the trained models (`models/`); default
    /// `results/tables`.
    pub out: PathBuf,
    /// Show a progress bar (terminal) or log lines (otherwise); default true.
    pub progress: bool,
    /// Load a model already in `out/models/` instead of training it again, when its
    /// metadata says it was trained on this training split for `steps` steps, and
    /// continue a model whose training was cut off from its last checkpoint (every
    /// [`CHECKPOINT_EVERY`] steps, in `out/models/<model>.safetensors.checkpoint/`) when
    /// that was made with these settings; default false.
    pub reuse_models: bool,
}

impl Default for TablesOptions {
    fn default() -> Self {
        Self {
            train: PathBuf::from("datasets/maze-train"),
            test: PathBuf::from("datasets/maze-test"),
            ood: PathBuf::from("datasets/maze-ood"),
            models: TableModel::ALL.to_vec(),
            steps: 2000,
            batch_size: 8,
            learning_rate: 1e-3,
            seed: 0,
            neural_model: None,
            feature_ablation: true,
            variant: Variant::Diagonal,
            temperature_m: 1.0,
            anchor: Anchor::BestConstant,
            lr_schedule: LrSchedule::Constant,
            baseline: BaselineConfig::default(),
            unlearned: UnlearnedPde::default(),
            out: PathBuf::from("results/tables"),
            progress: true,
            reuse_models: false,
        }
    }
}

impl TablesOptions {
    /// Checks every field's range, naming the bad key.
    pub fn validate(&self) -> Result<(), LearnError> {
        validate_training(
            &self.models,
            self.steps,
            self.batch_size,
            self.learning_rate,
            self.temperature_m,
        )
    }

    fn baseline_options(&self, kind: BaselineKind) -> BaselineOptions {
        BaselineOptions {
            kind,
            config: self.baseline.clone(),
            steps: self.steps,
            batch_size: self.batch_size,
            learning_rate: self.learning_rate,
            seed: self.seed,
            name: None,
            progress: self.progress,
            command: format!("tables: {}", self.command_line()),
            anchor: self.anchor,
            checkpoint: Some(
                self.out
                    .join("models")
                    .join(format!("{kind}.safetensors.checkpoint")),
            ),
            checkpoint_every: CHECKPOINT_EVERY,
            resume: false,
        }
    }

    /// The loss every Neural-NF of the tables trains with.
    fn loss_weights(&self) -> LossWeights {
        LossWeights {
            anchor: self.anchor,
            ..LossWeights::default()
        }
    }

    fn train_options(&self, train: &Dataset, out: PathBuf, name: &str) -> TrainOptions {
        TrainOptions {
            dataset: self.train.clone(),
            objective: train.manifest.objective,
            variant: self.variant,
            temperature_m: self.temperature_m,
            loss: self.loss_weights(),
            steps: self.steps,
            batch_size: self.batch_size,
            learning_rate: self.learning_rate,
            lr_schedule: self.lr_schedule,
            seed: self.seed,
            checkpoint_every: CHECKPOINT_EVERY,
            resume: false,
            out,
            name: Some(name.to_string()),
            progress: self.progress,
            command: format!("tables: {}", self.command_line()),
        }
    }

    /// The options as one line of JSON, stored in each trained model's `command`.
    fn command_line(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

/// Checks the options every run that trains table models shares, naming the bad key.
pub(crate) fn validate_training(
    models: &[TableModel],
    steps: usize,
    batch_size: usize,
    learning_rate: f64,
    temperature_m: f64,
) -> Result<(), LearnError> {
    let bad = |key: &'static str, reason: &str| {
        Err(LearnError::Config {
            key,
            reason: reason.into(),
        })
    };
    if models.is_empty() {
        return bad("models", "names no model");
    }
    if steps == 0 {
        return bad("steps", "must be at least 1");
    }
    if batch_size == 0 {
        return bad("batch_size", "must be at least 1");
    }
    if !(learning_rate.is_finite() && learning_rate > 0.0) {
        return bad("learning_rate", "must be a positive number");
    }
    if !(temperature_m.is_finite() && temperature_m > 0.0) {
        return bad("temperature_m", "must be a positive number of metres");
    }
    Ok(())
}

/// One model's scores on both held-out splits.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TableRow {
    /// The row label ([`TableModel::label`], or the feature set in the ablation).
    pub model: String,
    /// The model's id.
    pub model_id: String,
    /// Scores on the ID test split.
    pub test: EvalReport,
    /// Scores on the OOD split.
    pub ood: EvalReport,
}

/// Every table of one run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Tables {
    /// Training dataset id and sample count.
    pub train_data: (String, usize),
    /// ID test dataset id and sample count.
    pub test_data: (String, usize),
    /// OOD dataset id and sample count.
    pub ood_data: (String, usize),
    /// Optimiser steps of the models trained here.
    pub steps: usize,
    /// Temperature ε of the solved rows, metres.
    pub temperature_m: f64,
    /// The Table 1 rows, in [`TablesOptions::models`] order.
    pub rows: Vec<TableRow>,
    /// The feature-ablation rows (depth; depth + HKS; full), empty when not run.
    pub feature_ablation: Vec<TableRow>,
    /// Smoothness of the target policy itself on the ID test and OOD splits, 1/m.
    pub target_smoothness_per_m: (Summary, Summary),
}

impl Sample {
    /// The sample with only the feature columns `names`, in that order.
    pub fn select_features(&self, names: &[String]) -> Result<Sample, LearnError> {
        let cols = self.feature_names.len();
        let index = names
            .iter()
            .map(|n| {
                self.feature_names
                    .iter()
                    .position(|m| m == n)
                    .ok_or_else(|| {
                        LearnError::from(ModelError::FeatureNames {
                            model: names.join(","),
                            given: self.feature_names.join(","),
                        })
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let features = self
            .features
            .chunks_exact(cols.max(1))
            .flat_map(|row| index.iter().map(move |&j| row[j]))
            .collect();
        Ok(Sample {
            feature_names: names.to_vec(),
            features,
            ..self.clone()
        })
    }
}

impl Dataset {
    /// The dataset with only the feature columns `names`; its manifest id gains
    /// `+features=<names>` so models trained on it say so.
    pub fn select_features(&self, names: &[String]) -> Result<Dataset, LearnError> {
        let samples = self
            .samples
            .iter()
            .map(|s| s.select_features(names))
            .collect::<Result<Vec<_>, _>>()?;
        let mut manifest = self.manifest.clone();
        manifest.id = format!("{}+features={}", manifest.id, names.join(","));
        manifest.feature_names = names.to_vec();
        Ok(Dataset {
            dir: self.dir.clone(),
            manifest,
            samples,
        })
    }
}

/// The three splits, checked to agree on objective and features.
struct Splits {
    train: Dataset,
    test: Dataset,
    ood: Dataset,
}

impl Splits {
    fn load(opts: &TablesOptions) -> Result<Self, LearnError> {
        let train = Dataset::load(&opts.train)?;
        let test = Dataset::load(&opts.test)?;
        let ood = Dataset::load(&opts.ood)?;
        for other in [&test, &ood] {
            let bad = |reason: String| LearnError::BadDataset {
                path: other.dir.display().to_string(),
                reason,
            };
            if other.manifest.objective != train.manifest.objective {
                return Err(bad(format!(
                    "holds {:?} targets, the training split {:?}",
                    other.manifest.objective, train.manifest.objective
                )));
            }
            if other.feature_names() != train.feature_names() {
                return Err(bad(
                    "has other feature columns than the training split".into()
                ));
            }
        }
        Ok(Self { train, test, ood })
    }

    /// The three splits narrowed to `names`.
    fn select(&self, names: &[String]) -> Result<Self, LearnError> {
        Ok(Self {
            train: self.train.select_features(names)?,
            test: self.test.select_features(names)?,
            ood: self.ood.select_features(names)?,
        })
    }

    fn row(&self, label: &str, model: &dyn ValueModel) -> TableRow {
        TableRow {
            model: label.to_string(),
            model_id: model.id(),
            test: evaluate_values(model, &self.test.manifest.id, &self.test.samples),
            ood: evaluate_values(model, &self.ood.manifest.id, &self.ood.samples),
        }
    }
}

/// Stage progress: a bar on a terminal, log lines otherwise, nothing when disabled.
pub(crate) struct Stages {
    bar: Option<indicatif::ProgressBar>,
    log: bool,
    /// Prefix of the log lines (the run's name).
    run: &'static str,
    /// Stages started, and in all (for the log lines).
    started: std::cell::Cell<usize>,
    total: usize,
}

impl Stages {
    /// Progress over `total` stages of the run called `run`, as log lines only: for
    /// runs whose stages show their own progress bars (a training's steps).
    pub(crate) fn lines(enabled: bool, total: usize, run: &'static str) -> Self {
        Self {
            bar: None,
            log: enabled,
            run,
            started: std::cell::Cell::new(0),
            total,
        }
    }

    /// Progress over `total` stages of the run called `run`.
    pub(crate) fn new(enabled: bool, total: usize, run: &'static str) -> Self {
        use std::io::IsTerminal;
        let terminal = std::io::stderr().is_terminal();
        let bar = (enabled && terminal).then(|| {
            let bar = indicatif::ProgressBar::new(total as u64);
            let style = indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} {msg} ETA {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
            bar.set_style(style);
            bar
        });
        Self {
            bar,
            log: enabled && !terminal,
            ..Self::lines(enabled, total, run)
        }
    }

    /// Announces the stage about to run.
    pub(crate) fn start(&self, what: &str) {
        self.started.set(self.started.get() + 1);
        if let Some(bar) = &self.bar {
            bar.set_message(what.to_string());
        } else if self.log {
            eprintln!(
                "{} [{}/{}]: {what}",
                self.run,
                self.started.get(),
                self.total
            );
        }
    }

    /// Says what becomes of the checkpoint of the model `what` (a resume point from
    /// `resume_point`): whether its training continues from it (the answer), or starts
    /// over because it was made with other settings.
    pub(crate) fn checkpoint(&self, what: &str, point: Result<Option<usize>, LearnError>) -> bool {
        let (line, resume) = match point {
            Ok(None) => return false,
            Ok(Some(step)) => (format!("{what} continues from step {step}"), true),
            Err(why) => (format!("{what} starts over: {why}"), false),
        };
        let line = format!("{}: {line}", self.run);
        if let Some(bar) = &self.bar {
            bar.println(line);
        } else if self.log {
            eprintln!("{line}");
        }
        resume
    }

    /// Counts the stage as done.
    pub(crate) fn done(&self) {
        if let Some(bar) = &self.bar {
            bar.inc(1);
        }
    }

    /// Clears the bar.
    pub(crate) fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// The feature sets of the ablation below the full one: depth; depth + HKS (in the
/// form the datasets' columns are: `poisson_depth` and `hks_*`, or `depth_m` and
/// `hks_local_*`).
fn ablation_sets(names: &[String]) -> Result<Vec<(&'static str, Vec<String>)>, LearnError> {
    let (hks, depth) = crate::features::FeatureVariant::of_names(names).column_stems();
    if !names.iter().any(|n| n == depth) {
        return Err(LearnError::Config {
            key: "feature_ablation",
            reason: format!("the datasets have no `{depth}` feature"),
        });
    }
    let prefix = format!("{hks}_");
    let mut with_hks: Vec<String> = names
        .iter()
        .filter(|n| n.starts_with(&prefix))
        .cloned()
        .collect();
    with_hks.push(depth.to_string());
    Ok(vec![
        ("depth", vec![depth.to_string()]),
        ("depth + HKS", with_hks),
    ])
}

/// The Neural-NF of the tables: the given file, or one trained on `splits.train`.
fn neural_model(
    opts: &TablesOptions,
    splits: &Splits,
    file: &str,
    stages: &Stages,
) -> Result<NeuralModel, LearnError> {
    match &opts.neural_model {
        Some(path) => Ok(NeuralModel::load(path)?),
        None => {
            let out = opts.out.join("models").join(format!("{file}.safetensors"));
            if opts.reuse_models && out.exists() {
                let model = NeuralModel::load(&out)?;
                let m = model.metadata();
                if m.steps == opts.steps
                    && m.training_data == splits.train.manifest.id
                    && CoefficientModel::temperature_m(&model) == opts.temperature_m
                    && m.loss == opts.loss_weights().describe()
                    && m.schedule == opts.lr_schedule.describe()
                {
                    return Ok(model);
                }
            }
            let name = format!("{}-{file}", splits.train.manifest.family);
            let mut train = opts.train_options(&splits.train, out, &name);
            train.resume =
                opts.reuse_models && stages.checkpoint(file, resume_point(&train, &splits.train));
            let report = train_on(&train, &splits.train)?;
            Ok(NeuralModel::load(&report.model)?)
        }
    }
}

/// The direct predictor `kind` of the tables: reused from `out/models/` (see
/// [`TablesOptions::reuse_models`]) or trained on `splits.train` and saved there.
fn baseline_model(
    opts: &TablesOptions,
    splits: &Splits,
    kind: BaselineKind,
    stages: &Stages,
) -> Result<BaselineModel, LearnError> {
    let path = opts.out.join("models").join(format!("{kind}.safetensors"));
    if opts.reuse_models && path.exists() {
        let model = BaselineModel::load(&path)?;
        let m = model.metadata();
        if m.steps == opts.steps
            && m.training_data == splits.train.manifest.id
            && m.config == opts.baseline
            && m.anchor == opts.anchor
        {
            return Ok(model);
        }
    }
    let mut options = opts.baseline_options(kind);
    options.resume = opts.reuse_models
        && stages.checkpoint(
            kind.name(),
            baselines::resume_point(&options, &splits.train),
        );
    let trained = train_baseline(&options, &splits.train)?;
    trained.model.save(&path)?;
    Ok(trained.model)
}

/// Trains and scores every model of `opts` (module docs) and writes the tables to
/// `opts.out`.
pub fn run_tables(opts: &TablesOptions) -> Result<Tables, LearnError> {
    opts.validate()?;
    let splits = Splits::load(opts)?;
    let ablation = opts.feature_ablation && opts.models.contains(&TableModel::NeuralNf);
    // Each training shows its steps (a bar on a terminal, log lines otherwise), so the
    // stages are lines between them.
    let stages = Stages::lines(
        opts.progress,
        opts.models.len() + if ablation { 2 } else { 0 },
        "tables",
    );
    let mut rows = Vec::new();
    for &which in &opts.models {
        stages.start(which.label());
        let row = match which.baseline() {
            Some(kind) => splits.row(
                which.label(),
                &baseline_model(opts, &splits, kind, &stages)?,
            ),
            None if which == TableModel::Unlearned => splits.row(
                which.label(),
                &SolvedValues {
                    model: &UnlearnedPde {
                        temperature_m: opts.temperature_m,
                        ..opts.unlearned
                    },
                    variant: opts.variant,
                },
            ),
            None => {
                let model = neural_model(opts, &splits, "neural-nf", &stages)?;
                // A given file may read a feature subset: score it on that subset.
                let own = splits.select(&model.metadata().features)?;
                own.row(
                    which.label(),
                    &SolvedValues {
                        model: &model,
                        variant: opts.variant,
                    },
                )
            }
        };
        rows.push(row);
        stages.done();
    }
    let mut feature_ablation = Vec::new();
    if ablation {
        for (label, names) in ablation_sets(splits.train.feature_names())? {
            stages.start(&format!("Neural-NF on {label}"));
            let narrowed = splits.select(&names)?;
            let file = format!("neural-nf-{}", label.replace(" + ", "-"));
            let model = neural_model(
                &TablesOptions {
                    neural_model: None,
                    ..opts.clone()
                },
                &narrowed,
                &file,
                &stages,
            )?;
            let solved = SolvedValues {
                model: &model,
                variant: opts.variant,
            };
            feature_ablation.push(narrowed.row(label, &solved));
            stages.done();
        }
        if let Some(full) = rows
            .iter()
            .find(|r| r.model == TableModel::NeuralNf.label())
        {
            feature_ablation.push(TableRow {
                model: "full".into(),
                ..full.clone()
            });
        }
    }
    stages.finish();
    let smoothness = |d: &Dataset| {
        let v: Vec<f64> = d
            .samples
            .iter()
            .filter_map(|s| policy_smoothness(&s.mesh, &s.target).ok())
            .collect();
        Summary::of(&v)
    };
    let tables = Tables {
        train_data: (splits.train.manifest.id.clone(), splits.train.samples.len()),
        test_data: (splits.test.manifest.id.clone(), splits.test.samples.len()),
        ood_data: (splits.ood.manifest.id.clone(), splits.ood.samples.len()),
        steps: opts.steps,
        temperature_m: opts.temperature_m,
        rows,
        feature_ablation,
        target_smoothness_per_m: (smoothness(&splits.test), smoothness(&splits.ood)),
    };
    tables.write(&opts.out)?;
    Ok(tables)
}

/// One cell: a summary, its markdown decimals, and how many samples failed.
#[derive(Debug, Clone, Copy)]
struct Cell {
    value: Summary,
    digits: usize,
    failed: usize,
}

impl Cell {
    fn markdown(&self) -> String {
        let d = self.digits;
        let text = format!("{:.d$} ± {:.d$}", self.value.mean, self.value.std);
        if self.failed == 0 {
            text
        } else {
            format!("{text} ({} failed)", self.failed)
        }
    }
}

/// One metric of a report, as `(summary, markdown decimals)`.
type Metric = fn(&EvalReport) -> (Summary, usize);

fn rel_l2(r: &EvalReport) -> (Summary, usize) {
    (r.relative_l2_pct, 2)
}
fn rel_l2_raw(r: &EvalReport) -> (Summary, usize) {
    (r.relative_l2_raw_pct, 2)
}
fn cosine(r: &EvalReport) -> (Summary, usize) {
    (r.policy_cosine, 4)
}
fn smooth(r: &EvalReport) -> (Summary, usize) {
    (r.smoothness_per_m, 3)
}

/// A table: file name, title, header, and rows of (label, cells).
struct Table {
    name: &'static str,
    title: &'static str,
    header: Vec<&'static str>,
    rows: Vec<(String, Vec<Cell>)>,
}

impl Tables {
    /// The row labelled `model`, if it was run.
    pub fn row(&self, model: &str) -> Option<&TableRow> {
        self.rows.iter().find(|r| r.model == model)
    }

    /// Per row, each metric on ID then OOD.
    fn metric_rows(rows: &[&TableRow], metrics: &[Metric]) -> Vec<(String, Vec<Cell>)> {
        rows.iter()
            .map(|r| {
                let cells = metrics
                    .iter()
                    .flat_map(|m| {
                        [&r.test, &r.ood].map(|report| {
                            let (value, digits) = m(report);
                            Cell {
                                value,
                                digits,
                                failed: report.failed.len(),
                            }
                        })
                    })
                    .collect();
                (r.model.clone(), cells)
            })
            .collect()
    }

    fn tables(&self) -> Vec<Table> {
        let all: Vec<&TableRow> = self.rows.iter().collect();
        let table3: Vec<&TableRow> = [
            TableModel::Unlearned,
            TableModel::Intrinsic,
            TableModel::NeuralNf,
        ]
        .iter()
        .filter_map(|m| self.row(m.label()))
        .collect();
        let mut navigation = Self::metric_rows(&all, &[cosine, smooth]);
        let exact = |value: Summary, digits: usize| Cell {
            value,
            digits,
            failed: 0,
        };
        let zero = Summary {
            mean: 0.0,
            std: 0.0,
        };
        let (t, o) = self.target_smoothness_per_m;
        navigation.push((
            "target V*".into(),
            vec![exact(zero, 4), exact(zero, 4), exact(t, 3), exact(o, 3)],
        ));
        let features: Vec<&TableRow> = self.feature_ablation.iter().collect();
        vec![
            Table {
                name: "table1",
                title: "Table 1: relative L2 error of V (%), mean ± std: raw ‖V − V*‖ / ‖V*‖ \
                        (the paper's measure), and with the best constant removed (shifted)",
                header: vec!["Model", "ID", "OOD", "ID shifted", "OOD shifted"],
                rows: Self::metric_rows(&all, &[rel_l2_raw, rel_l2]),
            },
            Table {
                name: "table3",
                title: "Table 3: ablation, relative L2 error of V (%), raw and shifted",
                header: vec!["Model", "ID", "OOD", "ID shifted", "OOD shifted"],
                rows: Self::metric_rows(&table3, &[rel_l2_raw, rel_l2]),
            },
            Table {
                name: "table4",
                title: "Table 4: navigation metrics (policy cosine distance to the target \
                        policy; gradient smoothness of the policy, 1/m, lower is smoother)",
                header: vec![
                    "Model",
                    "cosine ID",
                    "cosine OOD",
                    "smoothness ID",
                    "smoothness OOD",
                ],
                rows: navigation,
            },
            Table {
                name: "feature_ablation",
                title: "Feature ablation: Neural-NF relative L2 error of V (%), raw and shifted",
                header: vec!["Features", "ID", "OOD", "ID shifted", "OOD shifted"],
                rows: Self::metric_rows(&features, &[rel_l2_raw, rel_l2]),
            },
        ]
    }

    /// Every table as markdown, after a line naming the data.
    pub fn to_markdown(&self) -> String {
        let mut out = format!(
            "Train `{}` ({} samples), ID test `{}` ({}), OOD `{}` ({}); \
             {} steps per model trained here; the solved rows at ε = {} m.\n",
            self.train_data.0,
            self.train_data.1,
            self.test_data.0,
            self.test_data.1,
            self.ood_data.0,
            self.ood_data.1,
            self.steps,
            self.temperature_m
        );
        for table in self.tables().iter().filter(|t| !t.rows.is_empty()) {
            out.push_str(&format!("\n## {}\n\n", table.title));
            out.push_str(&format!("| {} |\n", table.header.join(" | ")));
            out.push_str(&format!("|{}\n", "---|".repeat(table.header.len())));
            for (label, cells) in &table.rows {
                let cells: Vec<String> = cells.iter().map(Cell::markdown).collect();
                out.push_str(&format!("| {label} | {} |\n", cells.join(" | ")));
            }
        }
        out
    }

    /// Writes `tables.md`, `tables.json` (every per-sample score) and one CSV per table
    /// (`table1.csv`, `table3.csv`, `table4.csv`, `feature_ablation.csv`: the label, then
    /// `<column>_mean,<column>_std,<column>_failed` for each markdown column, full
    /// precision) into `dir`; returns the paths written.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, LearnError> {
        let md = dir.join("tables.md");
        write_file(&md, self.to_markdown().as_bytes())?;
        let json = serde_json::to_string_pretty(self)
            .map_err(|e| LearnError::Model(format!("tables as JSON: {e}")))?;
        let json_path = dir.join("tables.json");
        write_file(&json_path, json.as_bytes())?;
        let mut written = vec![md, json_path];
        for table in self.tables() {
            let mut csv = String::from("model");
            for h in table.header.iter().skip(1) {
                let key = h.replace(' ', "_").to_lowercase();
                csv.push_str(&format!(",{key}_mean,{key}_std,{key}_failed"));
            }
            csv.push('\n');
            for (label, cells) in &table.rows {
                csv.push_str(&csv_field(label));
                for c in cells {
                    csv.push_str(&format!(",{},{},{}", c.value.mean, c.value.std, c.failed));
                }
                csv.push('\n');
            }
            let path = dir.join(format!("{}.csv", table.name));
            write_file(&path, csv.as_bytes())?;
            written.push(path);
        }
        Ok(written)
    }
}

/// A CSV field, quoted when it holds a comma or a quote.
fn csv_field(s: &str) -> String {
    if s.contains(',') || s.contains('"') {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::ablation_sets;

    fn names(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| (*s).to_string()).collect()
    }

    #[test]
    fn the_ablation_sets_follow_the_form_of_the_datasets_columns() {
        let paper = ablation_sets(&names(&[
            "hks_0",
            "hks_1",
            "poisson_depth",
            "goal",
            "align",
        ]))
        .unwrap();
        assert_eq!(paper[0].1, names(&["poisson_depth"]));
        assert_eq!(paper[1].1, names(&["hks_0", "hks_1", "poisson_depth"]));
        let local = ablation_sets(&names(&[
            "hks_local_0",
            "hks_local_1",
            "depth_m",
            "goal",
            "align",
        ]))
        .unwrap();
        assert_eq!(local[0].1, names(&["depth_m"]));
        assert_eq!(
            local[1].1,
            names(&["hks_local_0", "hks_local_1", "depth_m"])
        );
        let e = ablation_sets(&names(&["goal", "align"])).unwrap_err();
        assert!(e.to_string().contains("poisson_depth"), "{e}");
    }
}
