//! Evaluation: how close a coefficient model's value function comes to the target.
//!
//! Takes a model (anything that turns a sample's features into `(k, c)`) and samples
//! with targets; solves each sample's PDE (goal-forced, the variant given) and hands on
//! an [`EvalReport`]: per sample the relative L2 error of `V = −ln z` against V* in %
//! (lumped mass, best additive constant removed, as the training loss) and the policy
//! cosine distance between −∇V and −∇V* (`targets::policy_cosine_distance`), with their
//! mean ± standard deviation over the samples.

use rayon::prelude::*;

use super::dataset::{Dataset, Sample};
use super::LearnError;
use crate::features::{FeatureOptions, Features};
use crate::fem::Variant;
use crate::model::CoefficientModel;
use crate::scene::Scene;
use crate::solve::{GoalCondition, Solver};
use crate::targets::Objective;
use crate::targets::{policy_cosine_distance, relative_l2, Shift};

/// Scores of one sample.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SampleScore {
    /// The sample's label.
    pub label: String,
    /// Mesh nodes.
    pub nodes: usize,
    /// Relative L2 error of V against V*, percent (best constant removed).
    pub relative_l2_pct: f64,
    /// Policy cosine distance, in [0, 2].
    pub policy_cosine: f64,
    /// Fraction of nodes whose `z` the solver trusted (the rest are scored with
    /// `V = −ln z` as computed).
    pub trusted_fraction: f64,
}

/// Mean and (population) standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Mean.
    pub mean: f64,
    /// Standard deviation.
    pub std: f64,
}

impl Summary {
    /// Of `values` (NaN for none).
    pub fn of(values: &[f64]) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.3} ± {:.3}", self.mean, self.std)
    }
}

/// A model's scores over a set of samples.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalReport {
    /// The model's id.
    pub model: String,
    /// What was evaluated (a dataset id or "scenes").
    pub data: String,
    /// Per-sample scores.
    pub samples: Vec<SampleScore>,
    /// Samples whose model or solve failed: `(label, error)`.
    pub failed: Vec<(String, String)>,
    /// Relative L2 error, percent.
    pub relative_l2_pct: Summary,
    /// Policy cosine distance.
    pub policy_cosine: Summary,
}

/// Solves `sample` with coefficients `(k, c)` and scores `V = −ln z` against its target.
pub fn score_coefficients(
    sample: &Sample,
    variant: Variant,
    k: &[f64],
    c: &[f64],
) -> Result<SampleScore, LearnError> {
    let mut solver = Solver::new(&sample.mesh, variant)?;
    let solution = solver.solve(k, c, &GoalCondition::Forcing { goal: sample.goal })?;
    let value: Vec<f64> = solution
        .z
        .iter()
        .map(|&z| if z > 0.0 { -z.ln() } else { f64::INFINITY })
        .collect();
    if let Some(node) = value.iter().position(|v| !v.is_finite()) {
        return Err(LearnError::DegenerateSample(format!(
            "z at node {node} is {:e}, so V is undefined there",
            solution.z[node]
        )));
    }
    let trusted = solution.trusted.iter().filter(|&&t| t).count();
    Ok(SampleScore {
        label: sample.label.clone(),
        nodes: sample.rows(),
        relative_l2_pct: 100.0
            * relative_l2(&sample.mesh, &value, &sample.target, Shift::BestConstant)?,
        policy_cosine: policy_cosine_distance(&sample.mesh, &value, &sample.target)?,
        trusted_fraction: trusted as f64 / sample.rows().max(1) as f64,
    })
}

/// Scores a model given as `coefficients(sample) -> (k, c)` on `samples` (in parallel).
pub fn evaluate_with<F>(
    model_id: &str,
    data: &str,
    samples: &[Sample],
    variant: Variant,
    coefficients: F,
) -> EvalReport
where
    F: Fn(&Sample) -> Result<(Vec<f64>, Vec<f64>), LearnError> + Sync,
{
    let results: Vec<Result<SampleScore, (String, String)>> = samples
        .par_iter()
        .map(|s| {
            coefficients(s)
                .and_then(|(k, c)| score_coefficients(s, variant, &k, &c))
                .map_err(|e| (s.label.clone(), e.to_string()))
        })
        .collect();
    let mut scores = Vec::new();
    let mut failed = Vec::new();
    for r in results {
        match r {
            Ok(s) => scores.push(s),
            Err(f) => failed.push(f),
        }
    }
    let l2: Vec<f64> = scores.iter().map(|s| s.relative_l2_pct).collect();
    let cos: Vec<f64> = scores.iter().map(|s| s.policy_cosine).collect();
    EvalReport {
        model: model_id.to_string(),
        data: data.to_string(),
        relative_l2_pct: Summary::of(&l2),
        policy_cosine: Summary::of(&cos),
        samples: scores,
        failed,
    }
}

/// The coefficients `model` gives `sample`'s features.
fn model_coefficients(
    model: &dyn CoefficientModel,
    sample: &Sample,
) -> Result<(Vec<f64>, Vec<f64>), LearnError> {
    let features = Features {
        names: sample.feature_names.clone(),
        rows: sample.rows(),
        data: sample.features.clone(),
    };
    let c = model
        .coefficients(&features)
        .map_err(|e| LearnError::Model(e.to_string()))?;
    Ok((c.k, c.c))
}

/// Scores `model` on every sample of `dataset`, solved with `variant`.
pub fn evaluate(model: &dyn CoefficientModel, dataset: &Dataset, variant: Variant) -> EvalReport {
    evaluate_with(
        &model.id(),
        &dataset.manifest.id,
        &dataset.samples,
        variant,
        |s| model_coefficients(model, s),
    )
}

/// Scores `model` zero-shot on scene files against their eikonal target (the exact
/// geodesic to the goal disk), each meshed at `max_edge_m` (or the scene's default).
pub fn evaluate_scenes(
    model: &dyn CoefficientModel,
    scenes: &[Scene],
    max_edge_m: Option<f64>,
    variant: Variant,
    features: &FeatureOptions,
) -> Result<EvalReport, LearnError> {
    let samples = scenes
        .par_iter()
        .map(|s| Sample::from_scene(s, max_edge_m, Objective::Eikonal, features))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(evaluate_with(
        &model.id(),
        "scenes",
        &samples,
        variant,
        |s| model_coefficients(model, s),
    ))
}
