//! The learning commands: `dataset build`, `train` and `eval`.
//!
//! Each maps its flags onto the `learn` library's options ([`DatasetOptions`],
//! [`TrainOptions`]) or calls its evaluation ([`crate::learn::evaluate`],
//! [`crate::learn::evaluate_scenes`]), shows progress on stderr where the work is long,
//! and prints a summary on stdout (or JSON with `--json`). Bad input — an option out of
//! range, a missing or damaged dataset directory, a model file that does not load — is
//! one line on stderr and exit 2 before anything is written; a failure while the work
//! runs is exit 1.

use std::path::{Path, PathBuf};

use crate::fem::Variant;
use crate::learn::{
    Anchor, DatasetOptions, EvalReport, Family, LearnError, LrSchedule, Manifest, NeuralModel,
    Split, TrainOptions,
};
use crate::model::ModelChoice;
use crate::model::{CoefficientModel, UnlearnedPde};
use crate::targets::Objective;

use crate::Choice;

use super::{choice, load_scene, write_parent, CliError};

/// `groundstation dataset …`.
#[derive(Debug, clap::Subcommand)]
pub(super) enum DatasetCommand {
    /// Generate a dataset (meshes, features, targets) into a directory, or find it cached.
    Build(DatasetBuildArgs),
    /// Write a training batch (the first samples, the initial network, this project's
    /// loss and gradient norms at it) as NumPy files for `benches/peer/train_step.py`.
    Export(DatasetExportArgs),
    /// Time this project's training step (network, solves, adjoints, backward, Adam) on
    /// the batch `dataset export` writes; medians.
    TimeStep(DatasetTimeStepArgs),
}

/// The batch of `dataset export` and `dataset time-step`.
#[derive(Debug, clap::Args)]
pub(super) struct BatchArgs {
    /// Dataset directory (holding manifest.json), from `dataset build`.
    dataset: PathBuf,
    /// Samples in the batch: the dataset's first this many.
    #[arg(long, default_value_t = crate::learn::DEFAULT_BATCH_SIZE)]
    samples: usize,
    /// Temperature ε of the solve, metres.
    #[arg(long, default_value_t = 1.0)]
    temperature: f64,
    /// Seed of the initial network.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl BatchArgs {
    fn load(&self) -> Result<(crate::learn::Dataset, crate::learn::peer::BatchOptions), CliError> {
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(CliError::input(format!(
                "--temperature {} is not a positive length",
                self.temperature
            )));
        }
        let dataset = crate::learn::Dataset::load(&self.dataset).map_err(learn_error)?;
        let opts = crate::learn::peer::BatchOptions {
            samples: self.samples,
            temperature_m: self.temperature,
            seed: self.seed,
        };
        Ok((dataset, opts))
    }
}

/// `groundstation dataset export`.
#[derive(Debug, clap::Args)]
pub(super) struct DatasetExportArgs {
    #[command(flatten)]
    batch: BatchArgs,
    /// Output directory (created; files in it are overwritten).
    #[arg(long)]
    out: PathBuf,
}

/// `groundstation dataset time-step`.
#[derive(Debug, clap::Args)]
pub(super) struct DatasetTimeStepArgs {
    #[command(flatten)]
    batch: BatchArgs,
    /// Timed steps (after two untimed ones).
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// Print JSON instead of a line.
    #[arg(long)]
    json: bool,
}

/// `groundstation dataset build`.
#[derive(Debug, clap::Args)]
pub(super) struct DatasetBuildArgs {
    /// Geometry family.
    #[arg(long, value_parser = choice::<Family>())]
    family: Family,
    /// Split: `train` and `test` share a distribution (different seeds), `ood` differs.
    #[arg(long, value_parser = choice::<Split>(), default_value_t = Split::Train)]
    split: Split,
    /// Number of geometries.
    #[arg(long, default_value_t = 32)]
    geometries: usize,
    /// Goals (samples) per geometry.
    #[arg(long, default_value_t = 4)]
    goals: usize,
    /// Seed (default: 1 for train, 2 for test, 3 for ood).
    #[arg(long)]
    seed: Option<u64>,
    /// Target mesh edge, metres.
    #[arg(long, default_value_t = 0.07)]
    max_edge: f64,
    /// Objective of the targets.
    #[arg(long, value_parser = choice::<Objective>(), default_value_t = Objective::Eikonal)]
    objective: Objective,
    /// Output directory (default: datasets/<family>-<split>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// `streets` only: directory of the Moving AI street maps
    /// (default: $GROUNDSTATION_STREET_MAPS, else the platform data directory's
    /// groundstation/street-maps, else ../shared/data/street-maps from here).
    #[arg(long)]
    maps: Option<PathBuf>,
    /// Rebuild even when a matching dataset is on disk.
    #[arg(long)]
    force: bool,
    /// The form of the geometry features: `paper` (default) or `local` (the HKS at
    /// fixed physical times, the depth in metres; default out
    /// `datasets/<family>-local-<split>`).
    #[arg(long, value_parser = choice::<crate::features::FeatureVariant>())]
    feature_variant: Option<crate::features::FeatureVariant>,
}

/// `groundstation train`.
#[derive(Debug, clap::Args)]
pub(super) struct TrainArgs {
    /// Dataset directory (holding manifest.json), from `dataset build`.
    #[arg(long)]
    dataset: PathBuf,
    /// Objective to train for (default: the dataset's; must match it).
    #[arg(long, value_parser = choice::<Objective>())]
    objective: Option<Objective>,
    /// Optimiser steps in total (a resumed run continues to this count).
    #[arg(long, default_value_t = crate::learn::DEFAULT_STEPS)]
    steps: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = crate::learn::DEFAULT_LEARNING_RATE)]
    lr: f64,
    /// Samples per step.
    #[arg(long, default_value_t = crate::learn::DEFAULT_BATCH_SIZE)]
    batch: usize,
    /// Seed of the initial weights and of the batch draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Operator variant of the solve.
    #[arg(long, value_parser = choice::<Variant>(), default_value_t = Variant::Diagonal)]
    variant: Variant,
    /// Temperature ε of the solve, metres: V = −ε ln z, the system carrying c / ε²
    /// (1 is the paper's V = −ln z). The model file records it.
    #[arg(long, default_value_t = 1.0)]
    temperature: f64,
    /// Weight of the relative H¹ term (the error of ∇V, so of the policy's direction and
    /// speed) beside the L2 one (0: the paper's loss).
    #[arg(long, default_value_t = 0.0)]
    h1: f64,
    /// The constant the loss removes from V before comparing it with the target:
    /// `best-constant` (the shifted L2) or `goal` (V anchored at 0 on the goal disk, the
    /// paper's raw L2).
    #[arg(long, value_parser = choice::<Anchor>(), default_value_t = Anchor::BestConstant)]
    anchor: Anchor,
    /// How the learning rate moves over the steps: `constant` (the paper's) or `cosine`
    /// (half a cosine down to 1 % of --lr at the last step). The model file records it.
    #[arg(long, value_parser = choice::<LrSchedule>(), default_value_t = LrSchedule::Constant)]
    lr_schedule: LrSchedule,
    /// Write a checkpoint every this many steps (0: only at the end).
    #[arg(long, default_value_t = 250)]
    checkpoint_every: usize,
    /// Model file to write (default: models/<family>-<objective>.safetensors).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue from the checkpoint beside --out when there is one.
    #[arg(long)]
    resume: bool,
}

/// `groundstation eval`.
#[derive(Debug, clap::Args)]
pub(super) struct EvalArgs {
    /// Dataset directory to score every model on, or a family name (`maze`, `square`, …):
    /// then the paper's tables are made from `datasets/<family>-{train,test,ood}`
    /// (training every baseline on the train split).
    #[arg(
        long,
        conflicts_with_all = ["scene", "single_shot"],
        required_unless_present_any = ["scene", "single_shot"]
    )]
    dataset: Option<PathBuf>,
    /// The single-shot sweeps: every model (`--rows`; default Neural-NF, unlearned,
    /// intrinsic, DeepONet, PointNet) trained on one sample of a one-disk room, scored
    /// as the goal and then the disk move (default `--out results/single-shot`).
    #[arg(long, conflicts_with_all = ["scene", "model"])]
    single_shot: bool,
    /// `--single-shot` only: the feature columns the models read, comma-separated
    /// (`hks_0`…`hks_7`, `poisson_depth`, `goal`, `align`; default all).
    #[arg(long, value_delimiter = ',', requires = "single_shot")]
    features: Vec<String>,
    /// `--single-shot` and the tables: the form of the geometry features: `paper` (the
    /// HKS at times from λ₁ over the heat trace, the depth over its maximum) or `local`
    /// (the HKS at fixed physical times, the depth in metres; columns `hks_local_*`,
    /// `depth_m`; the tables then read `datasets/<family>-local-{train,test,ood}`).
    #[arg(long, value_parser = choice::<crate::features::FeatureVariant>())]
    feature_variant: Option<crate::features::FeatureVariant>,
    /// Tables: rows to produce (default all: neural-nf, unlearned, intrinsic, deeponet,
    /// pointnet, gnn).
    #[arg(long = "rows", value_parser = choice::<crate::learn::tables::TableModel>(), value_delimiter = ',')]
    rows: Vec<crate::learn::tables::TableModel>,
    /// Tables and single shot: optimiser steps of every model trained (default 2000 for
    /// the tables, 1000 single shot).
    #[arg(long)]
    steps: Option<usize>,
    /// Tables and single shot: directory for the results and the models trained
    /// (default `results/<family>`, `results/single-shot`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Tables: skip the feature ablation (two more Neural-NF trainings).
    #[arg(long)]
    no_ablation: bool,
    /// Tables and single shot: temperature ε of Neural-NF's `V = −ε ln z`, metres (the
    /// unlearned row then is k = c = 1 at that ε; default 1, the paper's `V = −ln z`
    /// with its c = 4).
    #[arg(long, conflicts_with = "scene")]
    temperature: Option<f64>,
    /// Tables and single shot: the constant every model's training loss removes from V
    /// (`best-constant`, the default, or `goal`: the paper's raw L2).
    #[arg(long, value_parser = choice::<Anchor>(), conflicts_with = "scene")]
    anchor: Option<Anchor>,
    /// Tables and single shot: Adam's learning rate of every model trained (default 1e-3).
    #[arg(long, conflicts_with = "scene")]
    lr: Option<f64>,
    /// Tables and single shot: how every Neural-NF's learning rate moves over its steps
    /// (`constant`, the paper's and the default, or `cosine`: down to 1 % at the last).
    #[arg(long, value_parser = choice::<LrSchedule>(), conflicts_with = "scene")]
    lr_schedule: Option<LrSchedule>,
    /// Tables: reuse models already trained into `<out>/models` for these splits and
    /// steps, and continue a training that was cut off from its last checkpoint (every
    /// 250 steps) when it was made with the same settings.
    #[arg(long)]
    reuse: bool,
    /// Scene files (or shipped scene names) to score zero-shot against their exact geodesic.
    #[arg(long, num_args = 1..)]
    scene: Vec<String>,
    /// Model: `unlearned`, `unlearned:ε` (k = c = 1 at temperature ε metres) or a
    /// .safetensors file; repeatable (default:
    /// models/rooms.safetensors). The unlearned PDE is always scored beside it.
    #[arg(long)]
    model: Vec<String>,
    /// `--scene` only: mesh edge, metres (default: each scene's own).
    #[arg(long, requires = "scene")]
    max_edge: Option<f64>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

impl EvalArgs {
    /// `--rows` as given, or `default` when none were.
    fn rows_or(
        &self,
        default: &[crate::learn::tables::TableModel],
    ) -> Vec<crate::learn::tables::TableModel> {
        if self.rows.is_empty() {
            default.to_vec()
        } else {
            self.rows.clone()
        }
    }
}

/// Prints `value` as pretty JSON when `json`, else as its markdown.
fn print_json_or<T: serde::Serialize>(
    json: bool,
    value: &T,
    markdown: impl FnOnce(&T) -> String,
) -> Result<(), CliError> {
    if json {
        let text = serde_json::to_string_pretty(value).map_err(CliError::failure)?;
        println!("{text}");
    } else {
        println!("{}", markdown(value));
    }
    Ok(())
}

/// A model to evaluate, with the operator variant it is solved with.
struct LoadedModel {
    model: Box<dyn CoefficientModel>,
    variant: Variant,
}

impl LoadedModel {
    /// The unlearned PDE (k = 1, c = 4), solved with the diagonal variant.
    fn unlearned() -> Self {
        Self {
            model: Box::new(UnlearnedPde::default()),
            variant: Variant::Diagonal,
        }
    }

    /// Loads `choice`; a network is solved with the variant it was trained with.
    fn load(choice: &ModelChoice) -> Result<Self, CliError> {
        match choice {
            ModelChoice::Unlearned => Ok(Self::unlearned()),
            ModelChoice::UnlearnedAt(_) => Ok(Self {
                model: choice.load().map_err(CliError::input)?,
                variant: Variant::Diagonal,
            }),
            ModelChoice::Shipped => Self::network(crate::plan::shipped_model()),
            ModelChoice::File(path) => Self::network(NeuralModel::load(path)),
        }
    }

    /// A loaded network, solved with the variant it was trained with.
    fn network(net: Result<NeuralModel, crate::model::ModelError>) -> Result<Self, CliError> {
        let net = net.map_err(CliError::input)?;
        let variant = net.metadata().variant;
        Ok(Self {
            model: Box::new(net),
            variant,
        })
    }
}

/// Bad input for errors about what the user gave (options, datasets, model files),
/// a failure otherwise.
fn learn_error(e: LearnError) -> CliError {
    match e {
        LearnError::Config { .. } | LearnError::BadDataset { .. } => CliError::input(e),
        LearnError::ModelFile(ref m) if m.is_bad_input() => CliError::input(e),
        other => CliError::failure(other),
    }
}

/// A bar over `len` items on a terminal (hidden otherwise).
fn progress_bar(len: usize, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len as u64);
    let style = indicatif::ProgressStyle::with_template(&format!(
        "{{elapsed_precise}} [{{bar:40}}] {{pos}}/{{len}} {what} ETA {{eta}}"
    ))
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    bar.set_style(style);
    bar
}

/// A spinner with a message on a terminal (hidden otherwise).
fn spinner(message: String) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message(message);
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    bar
}

/// Runs `dataset export`.
pub(super) fn dataset_export(args: DatasetExportArgs) -> Result<(), CliError> {
    let (dataset, opts) = args.batch.load()?;
    let manifest =
        crate::learn::peer::export_batch(&dataset, &opts, &args.out).map_err(learn_error)?;
    let nodes: Vec<usize> = manifest.samples.iter().map(|s| s.nodes).collect();
    println!(
        "wrote {} samples ({} nodes in all) and the seed-{} network to {}; loss {:.6}",
        nodes.len(),
        nodes.iter().sum::<usize>(),
        manifest.seed,
        args.out.display(),
        manifest.reference.loss
    );
    Ok(())
}

/// Runs `dataset time-step`.
pub(super) fn dataset_time_step(args: DatasetTimeStepArgs) -> Result<(), CliError> {
    let (dataset, opts) = args.batch.load()?;
    let timing =
        crate::learn::peer::time_steps(&dataset, &opts, args.repeats).map_err(learn_error)?;
    print_json_or(args.json, &timing, |t| {
        format!(
            "{} samples, {} rows: step median {:.1} ms (min {:.1}, max {:.1}) over {}, \
             {} threads; solver setup {:.1} ms",
            t.nodes.len(),
            t.rows,
            t.step_ms,
            t.step_min_ms,
            t.step_max_ms,
            t.repeats,
            t.threads,
            t.setup_ms
        )
    })
}

/// Runs `dataset build`.
pub(super) fn dataset_build(args: DatasetBuildArgs) -> Result<(), CliError> {
    let opts = DatasetOptions {
        family: args.family,
        split: args.split,
        out: args.out,
        geometries: args.geometries,
        goals_per_geometry: args.goals,
        seed: args.seed,
        max_edge_m: args.max_edge,
        objective: args.objective,
        force: args.force,
        street_maps: args.maps,
        features: crate::features::FeatureOptions {
            variant: args.feature_variant.unwrap_or_default(),
            ..DatasetOptions::default().features
        },
    };
    opts.validate().map_err(CliError::input)?;
    let bar = progress_bar(opts.geometries, "geometries");
    let summary = crate::learn::build_dataset_with(&opts, &|| bar.inc(1)).map_err(learn_error)?;
    bar.finish_and_clear();
    let m = &summary.manifest;
    println!(
        "{} {}: {} samples ({} geometries × {} goals, seed {}, {} targets), nodes {}–{} \
         (mean {:.0}), mesh edge {} m; {}: {}",
        if summary.cached { "found" } else { "built" },
        m.id,
        m.samples,
        m.geometries,
        m.goals_per_geometry,
        m.seed,
        format!("{:?}", m.objective).to_lowercase(),
        m.nodes_min,
        m.nodes_max,
        m.nodes_mean,
        m.max_edge_m,
        if summary.cached {
            "cached".to_string()
        } else {
            format!("{:.1} s", m.build_seconds)
        },
        summary.dir.display()
    );
    Ok(())
}

/// The training report written beside the model: `<out>.train.json`.
fn train_report_path(out: &Path) -> PathBuf {
    out.with_extension("train.json")
}

/// Runs `train`.
pub(super) fn train(args: TrainArgs) -> Result<(), CliError> {
    let manifest = Manifest::read(&args.dataset).map_err(CliError::input)?;
    let objective = args.objective.unwrap_or(manifest.objective);
    if objective != manifest.objective {
        return Err(CliError::input(format!(
            "--objective: the dataset {} holds {:?} targets, not {objective:?}",
            args.dataset.display(),
            manifest.objective
        )));
    }
    let out = args.out.unwrap_or_else(|| {
        PathBuf::from(format!(
            "models/{}-{}.safetensors",
            manifest.family,
            format!("{objective:?}").to_lowercase()
        ))
    });
    let opts = TrainOptions {
        dataset: args.dataset,
        objective,
        variant: args.variant,
        temperature_m: args.temperature,
        loss: crate::learn::LossWeights {
            h1: args.h1,
            anchor: args.anchor,
        },
        steps: args.steps,
        batch_size: args.batch,
        learning_rate: args.lr,
        lr_schedule: args.lr_schedule,
        seed: args.seed,
        checkpoint_every: args.checkpoint_every,
        resume: args.resume,
        out,
        name: None,
        progress: true,
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    opts.validate().map_err(CliError::input)?;
    let report = crate::learn::train(&opts).map_err(learn_error)?;
    let mut json = serde_json::to_value(&report).map_err(CliError::failure)?;
    if let Some(map) = json.as_object_mut() {
        map.remove("losses");
    }
    let report_path = train_report_path(&opts.out);
    write_parent(&report_path)?;
    let text = serde_json::to_string_pretty(&json).map_err(CliError::failure)?;
    std::fs::write(&report_path, text)
        .map_err(|e| CliError::failure(format!("{}: {e}", report_path.display())))?;
    println!(
        "trained {}: {} steps ({} this run, {:.0} ms/step, {} failed solves), loss {:.5} → {:.5} \
         (mean of the first / last 50 steps); model {}, loss {} and {}, report {}",
        report.model_id,
        report.steps,
        report.steps_this_run,
        report.step_ms,
        report.failed_solves,
        report.initial_loss,
        report.final_loss,
        report.model.display(),
        report.loss_csv.display(),
        report
            .loss_png
            .as_ref()
            .map_or("no picture".to_string(), |p| p.display().to_string()),
        report_path.display()
    );
    Ok(())
}

/// The models `eval` scores: the `--model`s given (default the shipped rooms model),
/// then the unlearned PDE unless it was among them.
fn eval_models(args: &[String]) -> Result<Vec<LoadedModel>, CliError> {
    let mut choices: Vec<ModelChoice> = if args.is_empty() {
        vec![ModelChoice::default()]
    } else {
        args.iter()
            .map(|a| {
                let Ok(choice) = a.parse::<ModelChoice>();
                choice
            })
            .collect()
    };
    if !choices.contains(&ModelChoice::Unlearned) {
        choices.push(ModelChoice::Unlearned);
    }
    choices.iter().map(LoadedModel::load).collect()
}

/// Runs `eval`.
pub(super) fn eval(args: EvalArgs) -> Result<(), CliError> {
    if let Some(e) = args.max_edge {
        if !(e.is_finite() && e > 0.0) {
            return Err(CliError::input(format!(
                "--max-edge: {e} is not a positive length"
            )));
        }
    }
    if args.steps == Some(0) {
        return Err(CliError::input("--steps: must be at least 1"));
    }
    if args.single_shot {
        return eval_single_shot(&args);
    }
    if let Some(family) = args.dataset.as_deref().and_then(table_family) {
        return eval_tables(family, &args);
    }
    if args.feature_variant.is_some() {
        return Err(CliError::input(
            "--feature-variant: for --single-shot and the tables (--dataset FAMILY) only: a dataset directory and a model carry their own",
        ));
    }
    let models = eval_models(&args.model)?;
    let (data, reports) = match &args.dataset {
        Some(dir) => eval_dataset(dir, &models)?,
        None => eval_scenes(&args.scene, args.max_edge, &models)?,
    };
    if args.json {
        let json = serde_json::json!({ "data": data, "models": reports });
        let text = serde_json::to_string_pretty(&json).map_err(CliError::failure)?;
        println!("{text}");
    } else {
        print_reports(&data, &reports, args.dataset.is_none());
    }
    Ok(())
}

/// `--dataset NAME` names a family (and not a directory): the tables mode.
fn table_family(arg: &Path) -> Option<Family> {
    if arg.is_dir() {
        return None;
    }
    Family::from_name(&arg.to_str()?.to_ascii_lowercase())
}

/// The paper's tables (1, 3, 4 and the feature ablation) on one family's splits.
fn eval_tables(family: Family, args: &EvalArgs) -> Result<(), CliError> {
    use crate::learn::tables::{run_tables, Tables, TablesOptions};
    let local = args.feature_variant == Some(crate::features::FeatureVariant::Local);
    let form = if local { "-local" } else { "" };
    let split_dir = |split: &str| PathBuf::from(format!("datasets/{family}{form}-{split}"));
    let (train, test, ood) = (split_dir("train"), split_dir("test"), split_dir("ood"));
    for (dir, split) in [(&train, "train"), (&test, "test"), (&ood, "ood")] {
        if !dir.is_dir() {
            return Err(CliError::input(format!(
                "{}: no such dataset: build it with `groundstation dataset build --family {family} --split {split}{}`",
                dir.display(),
                if local { " --feature-variant local" } else { "" }
            )));
        }
    }
    let neural_model = match args.model.as_slice() {
        [] => None,
        [one] => match one.parse::<ModelChoice>() {
            Ok(ModelChoice::File(path)) => Some(path),
            _ => {
                return Err(CliError::input(
                    "--model: the tables take one Neural-NF model file (the unlearned row is always there)",
                ))
            }
        },
        _ => return Err(CliError::input("--model: the tables take one Neural-NF model file")),
    };
    let defaults = TablesOptions::default();
    let opts = TablesOptions {
        train,
        test,
        ood,
        models: args.rows_or(&defaults.models),
        steps: args.steps.unwrap_or(defaults.steps),
        neural_model,
        feature_ablation: !args.no_ablation,
        out: args
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("results/{family}"))),
        reuse_models: args.reuse,
        temperature_m: args.temperature.unwrap_or(defaults.temperature_m),
        unlearned: args
            .temperature
            .map_or(defaults.unlearned, UnlearnedPde::at_temperature),
        anchor: args.anchor.unwrap_or(defaults.anchor),
        lr_schedule: args.lr_schedule.unwrap_or(defaults.lr_schedule),
        learning_rate: args.lr.unwrap_or(defaults.learning_rate),
        ..defaults
    };
    let tables = run_tables(&opts).map_err(learn_error)?;
    print_json_or(args.json, &tables, Tables::to_markdown)?;
    eprintln!("tables written to {}", opts.out.display());
    Ok(())
}

/// The single-shot sweeps (`--single-shot`).
fn eval_single_shot(args: &EvalArgs) -> Result<(), CliError> {
    use crate::learn::single_shot::{run_single_shot, SingleShot, SingleShotOptions};
    let defaults = SingleShotOptions::default();
    let opts = SingleShotOptions {
        models: args.rows_or(&defaults.models),
        steps: args.steps.unwrap_or(defaults.steps),
        out: args.out.clone().unwrap_or_else(|| defaults.out.clone()),
        features: args.features.clone(),
        feature_variant: args.feature_variant.unwrap_or(defaults.feature_variant),
        temperature_m: args.temperature.unwrap_or(defaults.temperature_m),
        unlearned: args
            .temperature
            .map_or(defaults.unlearned, UnlearnedPde::at_temperature),
        anchor: args.anchor.unwrap_or(defaults.anchor),
        lr_schedule: args.lr_schedule.unwrap_or(defaults.lr_schedule),
        learning_rate: args.lr.unwrap_or(defaults.learning_rate),
        ..defaults
    };
    let result = run_single_shot(&opts).map_err(learn_error)?;
    print_json_or(args.json, &result, SingleShot::to_markdown)?;
    eprintln!("single-shot sweeps written to {}", opts.out.display());
    Ok(())
}

fn eval_dataset(dir: &Path, models: &[LoadedModel]) -> Result<(String, Vec<EvalReport>), CliError> {
    Manifest::read(dir).map_err(CliError::input)?;
    let dataset = crate::learn::Dataset::load(dir).map_err(learn_error)?;
    let bar = progress_bar(models.len(), "models");
    let reports = models
        .iter()
        .map(|m| {
            bar.set_message(m.model.id());
            let r = crate::learn::evaluate(m.model.as_ref(), &dataset, m.variant);
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    Ok((dataset.manifest.id, reports))
}

fn eval_scenes(
    names: &[String],
    max_edge_m: Option<f64>,
    models: &[LoadedModel],
) -> Result<(String, Vec<EvalReport>), CliError> {
    let scenes = names
        .iter()
        .map(|n| load_scene(n))
        .collect::<Result<Vec<_>, _>>()?;
    // Each model is scored on its own form of the geometry features (`evaluate_scenes`).
    let features = crate::features::FeatureOptions::default();
    let mut reports = Vec::with_capacity(models.len());
    for m in models {
        let bar = spinner(format!(
            "{}: meshing, targets and solves of {} scenes",
            m.model.id(),
            scenes.len()
        ));
        let r = crate::learn::evaluate_scenes(
            m.model.as_ref(),
            &scenes,
            max_edge_m,
            m.variant,
            &features,
        )
        .map_err(learn_error)?;
        bar.finish_and_clear();
        reports.push(r);
    }
    let data = scenes
        .iter()
        .map(|s| s.name.as_str())
        .collect::<Vec<_>>()
        .join(",");
    Ok((data, reports))
}

/// The human-readable table: one line per model (mean ± std), and for scenes one
/// line per scene and model.
fn print_reports(data: &str, reports: &[EvalReport], per_sample: bool) {
    println!("data {data}");
    println!(
        "{:<34} {:>8} {:>18} {:>18} {:>16} {:>16} {:>16} {:>7}",
        "model",
        "samples",
        "relative L2 %",
        "raw L2 %",
        "cosine",
        "cosine bulk",
        "cosine wall",
        "failed"
    );
    for r in reports {
        println!(
            "{:<34} {:>8} {:>18} {:>18} {:>16} {:>16} {:>16} {:>7}",
            r.model,
            r.samples.len(),
            r.relative_l2_pct.to_string(),
            r.relative_l2_raw_pct.to_string(),
            r.policy_cosine.to_string(),
            r.policy_cosine_bulk.to_string(),
            r.policy_cosine_wall_tangent.to_string(),
            r.failed.len()
        );
    }
    if per_sample {
        for r in reports {
            for s in &r.samples {
                println!(
                    "  {:<32} {:<24} {:>6} nodes  L2 {:>7.2} %  raw {:>7.2} %  cosine {:.4}  bulk {:.4}  wall {:.4}",
                    r.model,
                    s.label,
                    s.nodes,
                    s.relative_l2_pct,
                    s.relative_l2_raw_pct,
                    s.policy_cosine,
                    s.policy_cosine_bulk,
                    s.policy_cosine_wall_tangent
                );
            }
        }
    }
    for r in reports {
        for (label, error) in &r.failed {
            println!("  {} failed on {label}: {error}", r.model);
        }
    }
}
