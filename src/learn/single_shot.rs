//! Single-shot extrapolation (paper appendix "Single-shot extrapolation"): every model
//! is trained on one sample, then scored as the goal moves and as the obstacle moves.
//!
//! Takes [`SingleShotOptions`]; hands on a [`SingleShot`] (one [`SweepPoint`] per sweep
//! value and model), written to `out/` as `sweeps.csv`, `sweeps.md` and `sweeps.png`,
//! with the trained models in `out/models/`. The room is a 3 m flight arena holding one
//! disk of radius [`DISK_RADIUS_M`] at the origin; the training sample has its goal at
//! `(1, 0)`. The **goal sweep** moves the goal along the circle of radius 1 m around the
//! disk, from the training goal (0°) to the far side (180°); the **obstacle sweep**
//! moves the disk along `y` from −0.8 to 0.8 m with the training goal kept. Both sweeps
//! pass through the training sample (0° and `y = 0`). Every sweep sample is meshed,
//! featurised and given its exact-geodesic target like any scene
//! ([`Sample::from_scene`]).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::baselines::{train_baseline, BaselineConfig, BaselineOptions};
use super::dataset::{Dataset, Family, Manifest, Sample, Split, DATASET_FORMAT};
use super::eval::{score_values, SolvedValues, ValueModel};
use super::generate::{generated_scene, square_arena};
use super::gradient::{Anchor, LossWeights};
use super::tables::{validate_training, Stages, TableModel};
use super::train::{train_on, LrSchedule, TrainOptions};
use super::{write_file, LearnError};
use crate::features::{FeatureOptions, FeatureVariant};
use crate::fem::Variant;
use crate::model::NeuralModel;
use crate::model::UnlearnedPde;
use crate::scene::{Obstacle, Scene};
use crate::targets::Objective;

/// Radius of the room's one disk, metres.
pub const DISK_RADIUS_M: f64 = 0.3;
/// Half side of the room's square arena, metres.
const ARENA_HALF_M: f64 = 1.5;
/// The training goal.
const TRAINING_GOAL: [f64; 2] = [1.0, 0.0];
/// The obstacle sweep's range of the disk centre's `y`, metres.
const OBSTACLE_SWEEP_M: f64 = 0.8;

/// How to run the single-shot sweeps (`groundstation eval --single-shot`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SingleShotOptions {
    /// Models, in order; default Neural-NF, the unlearned PDE, intrinsic, DeepONet and
    /// PointNet.
    pub models: Vec<TableModel>,
    /// Optimiser steps of every model trained; default 1000.
    pub steps: usize,
    /// Adam learning rate; default 1e-3.
    pub learning_rate: f64,
    /// Seed of every model trained; default 0.
    pub seed: u64,
    /// Values per sweep (odd, so that the training sample is one of them); default 9.
    pub points: usize,
    /// Mesh edge, metres; default 0.07 (the `flight` family's).
    pub max_edge_m: f64,
    /// Feature columns the models read (names as in a dataset: `hks_0`…`hks_7`,
    /// `poisson_depth`, `goal`, `align`); default empty: all of them.
    pub features: Vec<String>,
    /// The form of the geometry features ([`FeatureVariant`]); default the paper's.
    pub feature_variant: FeatureVariant,
    /// Operator variant of every solve; default diagonal.
    pub variant: Variant,
    /// Temperature ε of Neural-NF's `V = −ε ln z`, metres; default 1 (the paper's). The
    /// unlearned PDE is solved at the same ε.
    pub temperature_m: f64,
    /// The constant every model's training loss removes from `V`; default the best one.
    pub anchor: Anchor,
    /// How Neural-NF's learning rate moves over its steps; default constant (the
    /// paper's). The direct predictors keep a constant rate.
    pub lr_schedule: LrSchedule,
    /// Sizes of the direct predictors; default [`BaselineConfig::default`].
    pub baseline: BaselineConfig,
    /// Coefficients of the unlearned PDE; default k = 1, c = 4.
    pub unlearned: UnlearnedPde,
    /// Directory for the results and the trained models; default `results/single-shot`.
    pub out: PathBuf,
    /// Show a progress bar (terminal) or log lines (otherwise); default true.
    pub progress: bool,
}

impl Default for SingleShotOptions {
    fn default() -> Self {
        Self {
            models: vec![
                TableModel::NeuralNf,
                TableModel::Unlearned,
                TableModel::Intrinsic,
                TableModel::DeepOnet,
                TableModel::PointNet,
            ],
            steps: 1000,
            learning_rate: 1e-3,
            seed: 0,
            points: 9,
            max_edge_m: 0.07,
            features: Vec::new(),
            feature_variant: FeatureVariant::Paper,
            variant: Variant::Diagonal,
            temperature_m: 1.0,
            anchor: Anchor::BestConstant,
            lr_schedule: LrSchedule::Constant,
            baseline: BaselineConfig::default(),
            unlearned: UnlearnedPde::default(),
            out: PathBuf::from("results/single-shot"),
            progress: true,
        }
    }
}

impl SingleShotOptions {
    /// Checks every field's range, naming the bad key.
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |key: &'static str, reason: &str| {
            Err(LearnError::Config {
                key,
                reason: reason.into(),
            })
        };
        validate_training(
            &self.models,
            self.steps,
            1,
            self.learning_rate,
            self.temperature_m,
        )?;
        if self.points < 3 || self.points.is_multiple_of(2) {
            return bad("points", "must be odd and at least 3");
        }
        if !(self.max_edge_m.is_finite() && self.max_edge_m >= 0.02) {
            return bad("max_edge_m", "must be at least 0.02 m");
        }
        Ok(())
    }
}

/// Which sweep a point belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Sweep {
    /// The goal moves around the disk; the parameter is its angle, degrees.
    Goal,
    /// The disk moves along `y`; the parameter is its centre's `y`, metres.
    Obstacle,
}

impl Sweep {
    fn name(self) -> &'static str {
        match self {
            Self::Goal => "goal",
            Self::Obstacle => "obstacle",
        }
    }

    fn parameter(self) -> &'static str {
        match self {
            Self::Goal => "goal angle (deg)",
            Self::Obstacle => "disk centre y (m)",
        }
    }

    /// The sweep's values, from one end to the other; the middle one (obstacle) or the
    /// first (goal) is the training sample.
    fn values(self, points: usize) -> Vec<f64> {
        let t = |j: usize| j as f64 / (points - 1) as f64;
        match self {
            Self::Goal => (0..points).map(|j| 180.0 * t(j)).collect(),
            Self::Obstacle => (0..points)
                .map(|j| OBSTACLE_SWEEP_M * (2.0 * t(j) - 1.0))
                .collect(),
        }
    }

    /// The room and goal at sweep value `value`.
    fn scene(self, value: f64) -> Scene {
        let (disk_y, goal) = match self {
            Self::Goal => {
                let (s, c) = value.to_radians().sin_cos();
                (0.0, [c, s])
            }
            Self::Obstacle => (value, TRAINING_GOAL),
        };
        let disk = Obstacle::Circle {
            center: [0.0, disk_y],
            radius_m: DISK_RADIUS_M,
        };
        let name = format!("single-shot-{}-{value:.3}", self.name());
        let mut scene = generated_scene(
            name.clone(),
            square_arena(ARENA_HALF_M),
            vec![disk],
            crate::scene::DEFAULT_MARGIN_M,
            &format!("generated:{name}"),
        );
        scene.goal.position = goal;
        scene
    }
}

/// One model's score at one sweep value.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SweepPoint {
    /// The sweep.
    pub sweep: Sweep,
    /// The sweep value (degrees or metres, see [`Sweep`]).
    pub value: f64,
    /// The model's table label.
    pub model: String,
    /// Relative L2 error of V, % (best constant removed); NaN where the model failed on
    /// the sample.
    pub relative_l2_pct: f64,
    /// The same with no constant removed (the paper's measure); NaN where it failed.
    pub relative_l2_raw_pct: f64,
    /// Policy cosine distance; NaN where the model failed.
    pub policy_cosine: f64,
}

/// Everything a single-shot run measured.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SingleShot {
    /// Optimiser steps of every trained model.
    pub steps: usize,
    /// Temperature ε of the solved models, metres.
    pub temperature_m: f64,
    /// Nodes of the training sample's mesh.
    pub training_nodes: usize,
    /// Every score, sweep by sweep, value by value, model by model.
    pub points: Vec<SweepPoint>,
}

impl SingleShot {
    /// The largest relative L2 error of `model` over `sweep` (NaN-free values only).
    pub fn worst(&self, sweep: Sweep, model: &str) -> Option<f64> {
        self.points
            .iter()
            .filter(|p| p.sweep == sweep && p.model == model && p.relative_l2_pct.is_finite())
            .map(|p| p.relative_l2_pct)
            .reduce(f64::max)
    }

    /// `sweeps.md`: one table per sweep, a row per value, a column per model.
    pub fn to_markdown(&self) -> String {
        let models = self.models();
        let mut text = format!(
            "Every model trained on one sample ({} nodes) for {} steps at ε = {} m; relative L2 \
             error of V (%) against the exact geodesic, raw (the paper's measure) / with the best \
             constant removed. The training sample is the goal sweep's 0° and the \
             obstacle sweep's y = 0.\n",
            self.training_nodes, self.steps, self.temperature_m
        );
        for sweep in [Sweep::Goal, Sweep::Obstacle] {
            let _ = write!(
                text,
                "\n## {} sweep\n\n| {} | {} |\n|---|{}\n",
                sweep.name(),
                sweep.parameter(),
                models.join(" | "),
                "---|".repeat(models.len())
            );
            for value in self.values(sweep) {
                let cells: Vec<String> = models
                    .iter()
                    .map(|m| {
                        self.points
                            .iter()
                            .find(|p| p.sweep == sweep && p.value == value && &p.model == m)
                            .map_or("—".into(), |p| {
                                format!("{:.2} / {:.2}", p.relative_l2_raw_pct, p.relative_l2_pct)
                            })
                    })
                    .collect();
                let _ = writeln!(text, "| {value:.2} | {} |", cells.join(" | "));
            }
        }
        text
    }

    /// `sweeps.csv`: `sweep,value,model,relative_l2_pct,relative_l2_raw_pct,policy_cosine`.
    pub fn to_csv(&self) -> String {
        let mut text =
            String::from("sweep,value,model,relative_l2_pct,relative_l2_raw_pct,policy_cosine\n");
        for p in &self.points {
            let _ = writeln!(
                text,
                "{},{},{},{},{},{}",
                p.sweep.name(),
                p.value,
                p.model,
                p.relative_l2_pct,
                p.relative_l2_raw_pct,
                p.policy_cosine
            );
        }
        text
    }

    /// Writes `sweeps.csv`, `sweeps.md`, `sweeps.json` and `sweeps.png` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, LearnError> {
        let json = serde_json::to_string_pretty(self).map_err(|e| LearnError::Io {
            path: dir.display().to_string(),
            source: std::io::Error::other(e),
        })?;
        let mut written = Vec::new();
        for (name, text) in [
            ("sweeps.csv", self.to_csv()),
            ("sweeps.md", self.to_markdown()),
            ("sweeps.json", json),
        ] {
            let path = dir.join(name);
            write_file(&path, text.as_bytes())?;
            written.push(path);
        }
        let png = dir.join("sweeps.png");
        let panels: Vec<super::plot::Panel> = [Sweep::Goal, Sweep::Obstacle]
            .into_iter()
            .map(|sweep| super::plot::Panel {
                title: format!("{} sweep", sweep.name()),
                x_label: sweep.parameter().to_string(),
                lines: self
                    .models()
                    .into_iter()
                    .map(|m| {
                        let line = self
                            .points
                            .iter()
                            .filter(|p| p.sweep == sweep && p.model == m)
                            .map(|p| (p.value, p.relative_l2_pct))
                            .collect();
                        (m, line)
                    })
                    .collect(),
            })
            .collect();
        super::plot::error_panels(&png, "relative L2 of V (%)", &panels)?;
        written.push(png);
        Ok(written)
    }

    fn models(&self) -> Vec<String> {
        let mut models: Vec<String> = Vec::new();
        for p in &self.points {
            if !models.contains(&p.model) {
                models.push(p.model.clone());
            }
        }
        models
    }

    fn values(&self, sweep: Sweep) -> Vec<f64> {
        let mut values: Vec<f64> = Vec::new();
        for p in self.points.iter().filter(|p| p.sweep == sweep) {
            if !values.contains(&p.value) {
                values.push(p.value);
            }
        }
        values
    }
}

/// The sample of `sweep` at `value`, meshed at `opts.max_edge_m`, with `opts.features`.
fn sweep_sample(sweep: Sweep, value: f64, opts: &SingleShotOptions) -> Result<Sample, LearnError> {
    let sample = Sample::from_scene(
        &sweep.scene(value),
        Some(opts.max_edge_m),
        Objective::Eikonal,
        &feature_options(opts),
    )?;
    if opts.features.is_empty() {
        Ok(sample)
    } else {
        sample.select_features(&opts.features)
    }
}

/// The feature options of every sample: the pairs on the sample's own mesh, in the
/// options' variant.
fn feature_options(opts: &SingleShotOptions) -> FeatureOptions {
    FeatureOptions {
        variant: opts.feature_variant,
        ..FeatureOptions::default().with_exact_spectrum()
    }
}

/// The one-sample training set.
fn training_set(opts: &SingleShotOptions) -> Result<Dataset, LearnError> {
    let sample = sweep_sample(Sweep::Goal, 0.0, opts)?;
    let nodes = sample.rows();
    let features = serde_json::to_value(feature_options(opts)).unwrap_or_default();
    let manifest = Manifest {
        format: DATASET_FORMAT.to_string(),
        id: format!(
            "single-shot-disk-edge{}{}{}",
            opts.max_edge_m,
            if opts.features.is_empty() {
                String::new()
            } else {
                format!("+features={}", opts.features.join(","))
            },
            if opts.feature_variant.is_paper() {
                ""
            } else {
                "+local"
            }
        ),
        family: Family::Flight,
        split: Split::Train,
        seed: 0,
        geometries: 1,
        goals_per_geometry: 1,
        samples: 1,
        max_edge_m: opts.max_edge_m,
        objective: Objective::Eikonal,
        features,
        feature_names: sample.feature_names.clone(),
        files: Vec::new(),
        nodes_min: nodes,
        nodes_mean: nodes as f64,
        nodes_max: nodes,
        build_seconds: 0.0,
        crops: Vec::new(),
    };
    Ok(Dataset {
        dir: opts.out.clone(),
        manifest,
        samples: vec![sample],
    })
}

/// A model trained for the sweeps: coefficients to solve with, or a direct predictor.
enum Trained {
    /// Neural-NF or the unlearned PDE: scored through [`SolvedValues`].
    Coefficients(Box<dyn crate::model::CoefficientModel>),
    /// A direct predictor of V.
    Direct(Box<super::baselines::BaselineModel>),
}

/// Trains `which` on `train` (a one-sample set), saving it under `out/models/`.
fn trained_model(
    opts: &SingleShotOptions,
    train: &Dataset,
    which: TableModel,
) -> Result<Trained, LearnError> {
    let command = format!(
        "single-shot: {}",
        serde_json::to_string(opts).unwrap_or_default()
    );
    let models = opts.out.join("models");
    match which.baseline() {
        Some(kind) => {
            let trained = train_baseline(
                &BaselineOptions {
                    kind,
                    config: opts.baseline.clone(),
                    steps: opts.steps,
                    batch_size: 1,
                    learning_rate: opts.learning_rate,
                    seed: opts.seed,
                    name: Some("single-shot".into()),
                    progress: false,
                    command,
                    anchor: opts.anchor,
                    ..BaselineOptions::default()
                },
                train,
            )?;
            trained
                .model
                .save(&models.join(format!("{kind}.safetensors")))?;
            Ok(Trained::Direct(Box::new(trained.model)))
        }
        None if which == TableModel::Unlearned => {
            Ok(Trained::Coefficients(Box::new(UnlearnedPde {
                temperature_m: opts.temperature_m,
                ..opts.unlearned
            })))
        }
        None => {
            let report = train_on(
                &TrainOptions {
                    dataset: opts.out.clone(),
                    objective: Objective::Eikonal,
                    variant: opts.variant,
                    temperature_m: opts.temperature_m,
                    loss: LossWeights {
                        anchor: opts.anchor,
                        ..LossWeights::default()
                    },
                    steps: opts.steps,
                    batch_size: 1,
                    learning_rate: opts.learning_rate,
                    lr_schedule: opts.lr_schedule,
                    seed: opts.seed,
                    checkpoint_every: 0,
                    resume: false,
                    out: models.join("neural-nf.safetensors"),
                    name: Some("single-shot".into()),
                    progress: false,
                    command,
                },
                train,
            )?;
            Ok(Trained::Coefficients(Box::new(NeuralModel::load(
                &report.model,
            )?)))
        }
    }
}

/// Trains every model of `opts` on the one training sample, scores them over both
/// sweeps and writes the results to `opts.out` (module docs).
pub fn run_single_shot(opts: &SingleShotOptions) -> Result<SingleShot, LearnError> {
    opts.validate()?;
    let stages = Stages::new(opts.progress, opts.models.len() + 1, "single-shot");
    stages.start("sweep samples");
    let train = training_set(opts)?;
    let sweeps: Vec<(Sweep, f64, Sample)> = [Sweep::Goal, Sweep::Obstacle]
        .into_iter()
        .flat_map(|sweep| {
            sweep
                .values(opts.points)
                .into_iter()
                .map(move |v| (sweep, v))
        })
        .collect::<Vec<_>>()
        .into_par_iter()
        .map(|(sweep, v)| sweep_sample(sweep, v, opts).map(|s| (sweep, v, s)))
        .collect::<Result<_, _>>()?;
    stages.done();
    let mut points = Vec::new();
    for &which in &opts.models {
        stages.start(which.label());
        let trained = trained_model(opts, &train, which)?;
        let solved;
        let model: &dyn ValueModel = match &trained {
            Trained::Coefficients(m) => {
                solved = SolvedValues {
                    model: m.as_ref(),
                    variant: opts.variant,
                };
                &solved
            }
            Trained::Direct(m) => m.as_ref(),
        };
        let scored: Vec<SweepPoint> = sweeps
            .par_iter()
            .map(|(sweep, value, sample)| {
                let score = model
                    .values_and_trust(sample)
                    .and_then(|(v, trust)| score_values(sample, &v, trust));
                let (l2, raw, cos) = score.map_or((f64::NAN, f64::NAN, f64::NAN), |s| {
                    (s.relative_l2_pct, s.relative_l2_raw_pct, s.policy_cosine)
                });
                SweepPoint {
                    sweep: *sweep,
                    value: *value,
                    model: which.label().to_string(),
                    relative_l2_pct: l2,
                    relative_l2_raw_pct: raw,
                    policy_cosine: cos,
                }
            })
            .collect();
        points.extend(scored);
        stages.done();
    }
    stages.finish();
    let result = SingleShot {
        steps: opts.steps,
        temperature_m: opts.temperature_m,
        training_nodes: train.samples[0].rows(),
        points,
    };
    result.write(&opts.out)?;
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_sweeps_pass_through_the_training_sample() {
        let goal = Sweep::Goal.values(9);
        assert_eq!(goal[0], 0.0);
        assert_eq!(goal[8], 180.0);
        let obstacle = Sweep::Obstacle.values(9);
        assert!(obstacle[4].abs() < 1e-12 && (obstacle[0] + 0.8).abs() < 1e-12);
        let train = Sweep::Goal.scene(0.0);
        for scene in [Sweep::Obstacle.scene(obstacle[4]), train.clone()] {
            assert_eq!(scene.goal.position, TRAINING_GOAL);
            assert_eq!(scene.obstacles, train.obstacles);
        }
        let far = Sweep::Goal.scene(180.0);
        assert!((far.goal.position[0] + 1.0).abs() < 1e-12 && far.goal.position[1].abs() < 1e-12);
    }

    #[test]
    fn even_or_tiny_sweeps_are_refused() {
        for points in [0, 2, 8] {
            let opts = SingleShotOptions {
                points,
                ..SingleShotOptions::default()
            };
            assert!(opts.validate().is_err(), "{points}");
        }
    }
}
