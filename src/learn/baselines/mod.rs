//! Direct predictors of V (no PDE solve): the baselines of the paper's Table 1.
//!
//! Takes a training [`Dataset`] and [`BaselineOptions`]; hands on a trained
//! [`BaselineModel`] (safetensors + JSON [`BaselineMetadata`], format
//! [`BASELINE_FORMAT`]) that implements [`ValueModel`], so evaluation treats it exactly
//! like Neural-NF behind [`SolvedValues`]. Four architectures ([`BaselineKind`]):
//!
//! - `intrinsic`: Neural-NF's intrinsic features → V by a pointwise MLP ([`intrinsic`]);
//! - `deeponet`: branch on the goal and a world-frame SDF grid, trunk on `(x, y, sdf)`;
//! - `pointnet`: shared per-point MLP, global max-pool, per-point head;
//! - `gnn`: message passing along the mesh edges with mean aggregation.
//!
//! The Euclidean ones read [`inputs::EUCLIDEAN_INPUTS`] per node. All four are trained
//! with the loss Neural-NF is trained with (`gradient::value_loss`): the squared relative
//! L2 error under the lumped mass with the best additive constant removed, here on every
//! node (there is no solver trust mask without a solve), by Adam on batches drawn as
//! `train` draws them, seeded. Inputs are standardised by statistics of the training set
//! stored in the metadata. With a checkpoint directory a training writes its model, Adam's
//! moments and its losses there as it goes ([`super::checkpoint`]), and continues from them
//! when asked to resume.

mod deeponet;
mod gnn;
pub mod inputs;
mod intrinsic;
mod layers;
mod pointnet;

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use rayon::prelude::*;

use super::checkpoint::{self, Checkpoint, CheckpointState};
use super::dataset::{Dataset, Sample};
use super::eval::ValueModel;
use super::gradient::Anchor;
use super::network::tensor_error;
use super::train::{draw_batch, git_revision, mean_of, Progress, VarAdam};
use super::LearnError;
use crate::mesh::Mesh;
use crate::model::neural::{corrupt_model, hash_weights, open_model_file, safetensors_bytes};
use crate::model::{ModelError, Normalisation, METADATA_KEY};
use crate::targets::lumped_mass;
use inputs::{branch_row, euclidean_rows, SdfGrid, EUCLIDEAN_INPUTS};
use layers::{named_tensors, Params};

/// The value of [`BaselineMetadata::format`] this build reads and writes.
pub const BASELINE_FORMAT: &str = "groundstation-baseline/1";

/// Which direct predictor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BaselineKind {
    /// Intrinsic features → V by a pointwise MLP.
    Intrinsic,
    /// DeepONet on the goal + SDF grid (branch) and `(x, y, sdf)` (trunk).
    DeepOnet,
    /// PointNet-style: per-point MLP, max-pool, per-point head.
    PointNet,
    /// Message passing along mesh edges.
    Gnn,
}

impl crate::Choice for BaselineKind {
    const ALL: &'static [Self] = &BaselineKind::ALL;

    fn name(self) -> &'static str {
        BaselineKind::name(self)
    }

    fn help(self) -> &'static str {
        match self {
            Self::Intrinsic => "intrinsic features to V by a pointwise MLP",
            Self::DeepOnet => "DeepONet on the goal and an SDF grid",
            Self::PointNet => "per-point MLP, max-pool, per-point head",
            Self::Gnn => "message passing along mesh edges",
        }
    }
}

impl BaselineKind {
    /// Every kind, in table order.
    pub const ALL: [Self; 4] = [Self::Intrinsic, Self::DeepOnet, Self::PointNet, Self::Gnn];

    /// The name used in model ids, files and tables.
    pub fn name(self) -> &'static str {
        match self {
            Self::Intrinsic => "intrinsic",
            Self::DeepOnet => "deeponet",
            Self::PointNet => "pointnet",
            Self::Gnn => "gnn",
        }
    }
}

impl std::fmt::Display for BaselineKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Architecture sizes of a direct predictor.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaselineConfig {
    /// Hidden width of every MLP; default 128 (Neural-NF's).
    pub hidden_width: usize,
    /// Hidden layers of the intrinsic MLP and of the DeepONet branch and trunk (PointNet
    /// uses half of them in each of its two MLPs); default 4 (Neural-NF's).
    pub hidden_layers: usize,
    /// DeepONet latent dimension p; default 64.
    pub latent_width: usize,
    /// GNN message-passing rounds; default 4.
    pub message_rounds: usize,
    /// DeepONet SDF grid points per side; default 16.
    pub sdf_grid: usize,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        Self {
            hidden_width: 128,
            hidden_layers: 4,
            latent_width: 64,
            message_rounds: 4,
            sdf_grid: 16,
        }
    }
}

/// How to train a direct predictor.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaselineOptions {
    /// Architecture; default intrinsic.
    pub kind: BaselineKind,
    /// Sizes; default [`BaselineConfig::default`].
    pub config: BaselineConfig,
    /// Optimiser steps; default 1000.
    pub steps: usize,
    /// Samples per step; default 8.
    pub batch_size: usize,
    /// Adam learning rate; default 1e-3.
    pub learning_rate: f64,
    /// Seed of the initial weights and of the batch draws; default 0.
    pub seed: u64,
    /// Model name (the middle of its id); default the dataset's family.
    pub name: Option<String>,
    /// Show a progress bar (terminal) or log lines; default false.
    pub progress: bool,
    /// Free text stored as the model's reproducing command; default empty.
    pub command: String,
    /// The constant the loss removes from `V` (`gradient::Anchor`); default the best one.
    pub anchor: Anchor,
    /// Checkpoint directory (`super::checkpoint`); default none (no checkpoints).
    pub checkpoint: Option<PathBuf>,
    /// Write a checkpoint every this many steps, and at the end (0: only at the end);
    /// default 250. Only with a [`BaselineOptions::checkpoint`] directory.
    pub checkpoint_every: usize,
    /// Continue from the checkpoint when there is one (refused, naming the setting, when
    /// it was made with other settings); default false.
    pub resume: bool,
}

impl Default for BaselineOptions {
    fn default() -> Self {
        Self {
            kind: BaselineKind::Intrinsic,
            config: BaselineConfig::default(),
            steps: 1000,
            batch_size: 8,
            learning_rate: 1e-3,
            seed: 0,
            name: None,
            progress: false,
            command: String::new(),
            anchor: Anchor::BestConstant,
            checkpoint: None,
            checkpoint_every: 250,
            resume: false,
        }
    }
}

impl BaselineOptions {
    /// Checks every field's range, naming the bad key.
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |key: &'static str, reason: String| Err(LearnError::Config { key, reason });
        let c = &self.config;
        for (key, value) in [
            ("steps", self.steps),
            ("batch_size", self.batch_size),
            ("hidden_width", c.hidden_width),
            ("hidden_layers", c.hidden_layers),
            ("latent_width", c.latent_width),
        ] {
            if value == 0 {
                return bad(key, "must be at least 1".into());
            }
        }
        if c.sdf_grid < 2 {
            return bad("sdf_grid", format!("{} is below 2", c.sdf_grid));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad(
                "learning_rate",
                format!("{} is not > 0", self.learning_rate),
            );
        }
        Ok(())
    }
}

/// What a baseline model file says about itself (the JSON under `METADATA_KEY`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineMetadata {
    /// Always [`BASELINE_FORMAT`].
    pub format: String,
    /// Architecture.
    pub kind: BaselineKind,
    /// Short model name (the middle part of the model id).
    pub name: String,
    /// Sizes.
    pub config: BaselineConfig,
    /// Per-node input columns: the feature names (intrinsic) or [`EUCLIDEAN_INPUTS`].
    pub inputs: Vec<String>,
    /// Standardisation of the per-node inputs.
    pub normalisation: Normalisation,
    /// DeepONet: the SDF grid of the branch input.
    pub grid: Option<SdfGrid>,
    /// DeepONet: standardisation of the branch row `[goal_x, goal_y, sdf…]`.
    pub branch_normalisation: Option<Normalisation>,
    /// GNN: the length edge vectors are divided by (mean training edge), metres.
    pub edge_scale_m: Option<f64>,
    /// Identifier of the training dataset.
    pub training_data: String,
    /// Optimiser steps taken.
    pub steps: usize,
    /// `git describe --always --dirty` of the tree that trained it.
    pub git_revision: String,
    /// The command that reproduces this model (free text).
    pub command: String,
    /// The constant its training loss removed from `V` (files before it: the best one).
    #[serde(default)]
    pub anchor: Anchor,
}

/// A GNN's view of a mesh: directed edges both ways, their geometry, in-degrees.
pub(crate) struct Graph {
    /// Sender node of each directed edge.
    src: Tensor,
    /// Receiver node of each directed edge.
    dst: Tensor,
    /// `[dx, dy, |d|] / ℓ` of each directed edge (sender minus receiver).
    geometry: Tensor,
    /// `1 / in-degree` per node (`N × 1`).
    inv_degree: Tensor,
    /// Per node (`N × 1`): 1 where some edge arrives, 0 for a node no edge reaches
    /// (whose mean message is 0, so its message bias must not count).
    reached: Tensor,
}

impl Graph {
    fn of(mesh: &Mesh, scale_m: f64) -> Result<Self, LearnError> {
        let mut src = Vec::with_capacity(2 * mesh.edges.len());
        let mut dst = Vec::with_capacity(2 * mesh.edges.len());
        let mut geometry = Vec::with_capacity(6 * mesh.edges.len());
        let mut degree = vec![0.0f32; mesh.node_count()];
        for &[a, b] in &mesh.edges {
            for (from, to) in [(a, b), (b, a)] {
                let (p, q) = (mesh.nodes[from as usize], mesh.nodes[to as usize]);
                let d = [(p[0] - q[0]) / scale_m, (p[1] - q[1]) / scale_m];
                geometry.extend([d[0] as f32, d[1] as f32, d[0].hypot(d[1]) as f32]);
                src.push(from);
                dst.push(to);
                degree[to as usize] += 1.0;
            }
        }
        let edges = src.len();
        let inv: Vec<f32> = degree
            .iter()
            .map(|&d| if d > 0.0 { 1.0 / d } else { 0.0 })
            .collect();
        let reached: Vec<f32> = degree
            .iter()
            .map(|&d| if d > 0.0 { 1.0 } else { 0.0 })
            .collect();
        let cpu = Device::Cpu;
        let n = inv.len();
        Ok(Self {
            src: Tensor::from_vec(src, edges, &cpu).map_err(tensor_error)?,
            dst: Tensor::from_vec(dst, edges, &cpu).map_err(tensor_error)?,
            geometry: Tensor::from_vec(geometry, (edges, gnn::EDGE_INPUTS), &cpu)
                .map_err(tensor_error)?,
            inv_degree: Tensor::from_vec(inv, (n, 1), &cpu).map_err(tensor_error)?,
            reached: Tensor::from_vec(reached, (n, 1), &cpu).map_err(tensor_error)?,
        })
    }
}

/// One sample turned into the tensors a net reads, and the pieces of its loss.
pub(crate) struct Prepared {
    /// Standardised per-node inputs, `N × inputs`.
    nodes: Tensor,
    /// DeepONet: the standardised branch row, `1 × (2 + grid²)`.
    branch: Option<Tensor>,
    /// GNN: the mesh graph.
    graph: Option<Graph>,
    /// Lumped mass per node, `N`.
    mass: Tensor,
    /// Target V* per node, `N`.
    target: Tensor,
    /// The anchor's weights `a` (`N`, summing to 1): `m / Σ m` for the best constant,
    /// the mass of the goal disk's nodes over its total for the goal.
    anchor: Tensor,
    /// `Σ a`: 1, or 0 when the anchor has no node with mass.
    anchor_mass: f64,
    /// `Σ m V*²`.
    target_norm: f64,
}

/// The loss of `gradient::sample_gradient` with every node trusted, on tensors:
/// `r = V − V*`, `r̄ = Σ a r` (the anchor's weights), `L = Σ m (r − r̄)² / Σ m V*²`.
fn relative_loss(value: &Tensor, p: &Prepared) -> candle_core::Result<Tensor> {
    let r = (value - &p.target)?;
    let mean = r.mul(&p.anchor)?.sum_all()?;
    let centred = r.broadcast_sub(&mean)?;
    centred.sqr()?.mul(&p.mass)?.sum_all()? / p.target_norm
}

/// `(x − mean) / std` of a row-major `rows × cols` matrix, as an F32 tensor.
fn standardise(data: &[f64], rows: usize, norm: &Normalisation) -> Result<Tensor, LearnError> {
    let cols = norm.mean.len();
    if data.len() != rows * cols {
        return Err(ModelError::FeatureShape {
            expected_cols: cols,
            rows,
            len: data.len(),
        }
        .into());
    }
    let values: Vec<f32> = data
        .iter()
        .enumerate()
        .map(|(i, x)| ((x - norm.mean[i % cols]) / norm.std[i % cols]) as f32)
        .collect();
    Tensor::from_vec(values, (rows, cols), &Device::Cpu).map_err(tensor_error)
}

/// The architecture behind a model.
#[derive(Debug, Clone)]
enum Net {
    Intrinsic(intrinsic::IntrinsicNet),
    DeepOnet(deeponet::DeepOnet),
    PointNet(pointnet::PointNet),
    Gnn(gnn::MeshGnn),
}

impl Net {
    fn build(params: &mut Params, meta: &BaselineMetadata) -> Result<Self, LearnError> {
        let inputs = meta.inputs.len();
        let c = &meta.config;
        Ok(match meta.kind {
            BaselineKind::Intrinsic => {
                Self::Intrinsic(intrinsic::IntrinsicNet::build(params, c, inputs)?)
            }
            BaselineKind::DeepOnet => {
                let branch = meta
                    .branch_normalisation
                    .as_ref()
                    .map_or(0, |n| n.mean.len());
                Self::DeepOnet(deeponet::DeepOnet::build(params, c, branch)?)
            }
            BaselineKind::PointNet => Self::PointNet(pointnet::PointNet::build(params, c, inputs)?),
            BaselineKind::Gnn => Self::Gnn(gnn::MeshGnn::build(params, c, inputs)?),
        })
    }

    /// V per node, `N`.
    fn forward(&self, p: &Prepared) -> candle_core::Result<Tensor> {
        let out = match self {
            Self::Intrinsic(n) => n.forward(p),
            Self::DeepOnet(n) => n.forward(p),
            Self::PointNet(n) => n.forward(p),
            Self::Gnn(n) => n.forward(p),
        }?;
        out.squeeze(1)
    }
}

/// A trained (or fresh) direct predictor with its metadata.
#[derive(Debug, Clone)]
pub struct BaselineModel {
    net: Net,
    vars: Vec<(String, Var)>,
    metadata: BaselineMetadata,
}

impl BaselineModel {
    /// A freshly initialised model of `kind`, its input statistics (standardisation, SDF
    /// grid, edge scale) measured on `samples`; seeded.
    pub fn untrained(
        kind: BaselineKind,
        config: &BaselineConfig,
        samples: &[Sample],
        seed: u64,
    ) -> Result<Self, LearnError> {
        let first = samples.first().ok_or_else(|| LearnError::Config {
            key: "dataset",
            reason: "has no samples to train on".into(),
        })?;
        let (inputs, rows) = if kind == BaselineKind::Intrinsic {
            let rows = samples.iter().map(|s| s.features.clone()).collect();
            (first.feature_names.clone(), rows)
        } else {
            let rows = samples
                .par_iter()
                .map(euclidean_rows)
                .collect::<Result<Vec<_>, _>>()?;
            (
                EUCLIDEAN_INPUTS.iter().map(|s| s.to_string()).collect(),
                rows,
            )
        };
        let normalisation = Normalisation::measure(inputs.len(), rows.iter().map(Vec::as_slice));
        let (grid, branch_normalisation) = if kind == BaselineKind::DeepOnet {
            let grid = SdfGrid::covering(samples, config.sdf_grid)?;
            let rows = samples
                .par_iter()
                .map(|s| branch_row(s, &grid))
                .collect::<Result<Vec<_>, _>>()?;
            let cols = rows.first().map_or(0, Vec::len);
            let norm = pooled_sdf(Normalisation::measure(cols, rows.iter().map(Vec::as_slice)));
            (Some(grid), Some(norm))
        } else {
            (None, None)
        };
        let edge_scale_m = (kind == BaselineKind::Gnn).then(|| mean_edge_length(samples));
        let metadata = BaselineMetadata {
            format: BASELINE_FORMAT.to_string(),
            kind,
            name: kind.name().to_string(),
            config: config.clone(),
            inputs,
            normalisation,
            grid,
            branch_normalisation,
            edge_scale_m,
            training_data: String::new(),
            steps: 0,
            git_revision: git_revision(),
            command: String::new(),
            anchor: Anchor::BestConstant,
        };
        let mut params = Params::init(seed);
        let net = Net::build(&mut params, &metadata)?;
        Ok(Self {
            net,
            vars: params.finish()?,
            metadata,
        })
    }

    /// The metadata stored in the file.
    pub fn metadata(&self) -> &BaselineMetadata {
        &self.metadata
    }

    /// `<kind>:<name>:<first 12 hex digits of the SHA-256 of the weights>`.
    pub fn model_id(&self) -> String {
        let hash = named_tensors(&self.vars)
            .map(|t| hash_weights(&t))
            .unwrap_or_else(|_| "unhashable".into());
        format!("{}:{}:{hash}", self.metadata.kind, self.metadata.name)
    }

    /// Number of trainable scalars.
    pub fn parameter_count(&self) -> usize {
        self.vars.iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// The tensors of `sample` this model reads.
    pub(crate) fn prepare(&self, sample: &Sample) -> Result<Prepared, LearnError> {
        let meta = &self.metadata;
        let rows = sample.rows();
        let raw = if meta.kind == BaselineKind::Intrinsic {
            if sample.feature_names != meta.inputs {
                return Err(ModelError::FeatureNames {
                    model: meta.inputs.join(","),
                    given: sample.feature_names.join(","),
                }
                .into());
            }
            sample.features.clone()
        } else {
            euclidean_rows(sample)?
        };
        let nodes = standardise(&raw, rows, &meta.normalisation)?;
        let branch = match (&meta.grid, &meta.branch_normalisation) {
            (Some(grid), Some(norm)) => Some(standardise(&branch_row(sample, grid)?, 1, norm)?),
            _ => None,
        };
        let graph = meta
            .edge_scale_m
            .map(|scale| Graph::of(&sample.mesh, scale))
            .transpose()?;
        if sample.target.len() != rows {
            return Err(LearnError::Length {
                what: "target",
                got: sample.target.len(),
                expected: rows,
            });
        }
        let mass = lumped_mass(&sample.mesh);
        let anchor = match meta.anchor {
            Anchor::BestConstant => {
                let total: f64 = mass.iter().sum();
                let scale = if total > 0.0 { 1.0 / total } else { 0.0 };
                mass.iter().map(|m| m * scale).collect()
            }
            Anchor::Goal => sample.goal_weights(&mass)?,
        };
        let target_norm = mass
            .iter()
            .zip(&sample.target)
            .map(|(m, t)| m * t * t)
            .sum();
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        Ok(Prepared {
            nodes,
            branch,
            graph,
            mass: Tensor::from_vec(f32s(&mass), rows, &Device::Cpu).map_err(tensor_error)?,
            target: Tensor::from_vec(f32s(&sample.target), rows, &Device::Cpu)
                .map_err(tensor_error)?,
            anchor_mass: anchor.iter().sum(),
            anchor: Tensor::from_vec(f32s(&anchor), rows, &Device::Cpu).map_err(tensor_error)?,
            target_norm,
        })
    }

    /// V per node of a prepared sample, as a tensor (`N`).
    fn forward(&self, p: &Prepared) -> Result<Tensor, LearnError> {
        self.net.forward(p).map_err(tensor_error)
    }

    /// The training loss of this model on `sample` (module docs).
    pub fn loss(&self, sample: &Sample) -> Result<f64, LearnError> {
        let p = self.prepare(sample)?;
        scalar(&self.loss_tensor(&p)?)
    }

    fn loss_tensor(&self, p: &Prepared) -> Result<Tensor, LearnError> {
        if !(p.anchor_mass > 0.0 && p.target_norm > 0.0) {
            return Err(LearnError::DegenerateSample(
                "no mass or a zero target".into(),
            ));
        }
        relative_loss(&self.forward(p)?, p).map_err(tensor_error)
    }

    /// The file's bytes: safetensors with F32 weights and the JSON metadata.
    pub fn to_bytes(&self) -> Result<Vec<u8>, LearnError> {
        let json = serde_json::to_string(&self.metadata)
            .map_err(|e| LearnError::Tensor(format!("metadata: {e}")))?;
        Ok(safetensors_bytes(
            &named_tensors(&self.vars)?,
            METADATA_KEY,
            json,
        )?)
    }

    /// Writes the model file (creating parent directories).
    pub fn save(&self, path: &Path) -> Result<(), LearnError> {
        super::write_file(path, &self.to_bytes()?)
    }

    /// Reads a model file written by [`BaselineModel::save`].
    pub fn load(path: &Path) -> Result<Self, LearnError> {
        Self::from_bytes(&super::read_file(path)?, path)
    }

    /// Parses a model file's bytes; `path` only names the file in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, LearnError> {
        let corrupted = |reason: String| LearnError::from(corrupt_model(path, reason));
        let (tensors, metadata): (_, BaselineMetadata) =
            open_model_file(bytes, path, BASELINE_FORMAT)?;
        let mut map = std::collections::HashMap::new();
        for (name, view) in tensors.tensors() {
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(corrupted(format!("tensor {name} is not F32")));
            }
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            map.insert(name, (view.shape().to_vec(), values));
        }
        let mut params = Params::loaded(map);
        let net = Net::build(&mut params, &metadata).map_err(|e| corrupted(e.to_string()))?;
        let vars = params.finish().map_err(|e| corrupted(e.to_string()))?;
        Ok(Self {
            net,
            vars,
            metadata,
        })
    }
}

impl ValueModel for BaselineModel {
    fn id(&self) -> String {
        self.model_id()
    }

    fn values(&self, sample: &Sample) -> Result<Vec<f64>, LearnError> {
        let p = self.prepare(sample)?;
        self.forward(&p).and_then(|t| {
            t.to_dtype(DType::F64)
                .and_then(|t| t.to_vec1::<f64>())
                .map_err(tensor_error)
        })
    }
}

fn scalar(t: &Tensor) -> Result<f64, LearnError> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.to_scalar::<f64>())
        .map_err(tensor_error)
}

/// The batch's loss and gradient from its samples' (each already divided by the batch
/// size): the sum over the samples, taken in batch order, for every variable of `vars`.
fn batch_sum(
    per_sample: Vec<(f64, GradStore)>,
    vars: &[(String, Var)],
) -> Result<(f64, GradStore), LearnError> {
    let mut samples = per_sample.into_iter();
    let (mut loss, mut total) = samples
        .next()
        .ok_or_else(|| LearnError::DegenerateSample("an empty batch".into()))?;
    for (sample_loss, grads) in samples {
        loss += sample_loss;
        for (_, var) in vars {
            let var = var.as_tensor();
            let Some(grad) = grads.get(var) else {
                continue;
            };
            let sum = match total.remove(var) {
                Some(acc) => (acc + grad).map_err(tensor_error)?,
                None => grad.clone(),
            };
            total.insert(var, sum);
        }
    }
    Ok((loss, total))
}

/// The branch standardisation with one mean and one deviation shared by all SDF columns
/// (the goal's two columns keep their own). Per grid point, a point that is (nearly)
/// always at the same wall distance in training would get a deviation near the 1e-8
/// floor and blow up any test geometry that differs there.
fn pooled_sdf(mut norm: Normalisation) -> Normalisation {
    let goal_cols = 2;
    let sdf = norm.mean.len().saturating_sub(goal_cols);
    if sdf == 0 {
        return norm;
    }
    let mean = norm.mean[goal_cols..].iter().sum::<f64>() / sdf as f64;
    // Pooled variance: the mean of the per-column variances plus the spread of the means.
    let var = norm.mean[goal_cols..]
        .iter()
        .zip(&norm.std[goal_cols..])
        .map(|(m, s)| s * s + (m - mean).powi(2))
        .sum::<f64>()
        / sdf as f64;
    let std = var.sqrt().max(1e-3);
    for j in goal_cols..norm.mean.len() {
        norm.mean[j] = mean;
        norm.std[j] = std;
    }
    norm
}

/// Mean mesh edge length over `samples`, metres (1 when there are no edges).
fn mean_edge_length(samples: &[Sample]) -> f64 {
    let (sum, count) = samples
        .iter()
        .flat_map(|s| s.mesh.edge_lengths())
        .fold((0.0, 0usize), |(s, n), l| (s + l, n + 1));
    if count > 0 && sum > 0.0 {
        sum / count as f64
    } else {
        1.0
    }
}

/// What [`train_baseline`] made.
#[derive(Debug, Clone)]
pub struct BaselineTraining {
    /// The trained model.
    pub model: BaselineModel,
    /// Batch-mean loss of every step.
    pub losses: Vec<f64>,
    /// Mean wall time per step taken by this call, milliseconds.
    pub step_ms: f64,
    /// The step the run continued from (0: from the start).
    pub resumed_at: usize,
}

/// Trains a direct predictor of `opts.kind` on `dataset` (module docs), from the
/// checkpoint when `opts.resume` finds one.
pub fn train_baseline(
    opts: &BaselineOptions,
    dataset: &Dataset,
) -> Result<BaselineTraining, LearnError> {
    opts.validate()?;
    let mut model = fresh_model(opts, dataset)?;
    let mut losses = Vec::new();
    let mut optimizer = None;
    if let Some(dir) = opts.checkpoint.as_deref().filter(|_| opts.resume) {
        if checkpoint::exists(dir) {
            let saved = load_checkpoint(dir, opts, dataset, &model.metadata)?;
            // The saved weights under this run's metadata (the same but for the
            // revision and command that made them).
            model = BaselineModel {
                metadata: model.metadata,
                ..saved.model
            };
            losses = saved.state.losses;
            optimizer = Some((saved.optimizer, saved.optimizer_path));
        }
    }
    let vars: Vec<Var> = model.vars.iter().map(|(_, v)| v.clone()).collect();
    let mut adam = VarAdam::new(vars, opts.learning_rate);
    if let Some((bytes, path)) = &optimizer {
        adam.restore(bytes, path, losses.len())?;
    }
    let prepared = dataset
        .samples
        .par_iter()
        .map(|s| model.prepare(s))
        .collect::<Result<Vec<_>, _>>()?;
    let resumed_at = losses.len();
    let started = Instant::now();
    fit(&mut model, &prepared, opts, dataset, &mut adam, &mut losses)?;
    let step_ms = started.elapsed().as_secs_f64() * 1e3 / (losses.len() - resumed_at).max(1) as f64;
    model.metadata.steps = losses.len();
    Ok(BaselineTraining {
        model,
        losses,
        step_ms,
        resumed_at,
    })
}

/// A freshly initialised model of `opts` measured on `dataset`, with its metadata.
fn fresh_model(opts: &BaselineOptions, dataset: &Dataset) -> Result<BaselineModel, LearnError> {
    let mut model = BaselineModel::untrained(opts.kind, &opts.config, &dataset.samples, opts.seed)?;
    model.metadata.training_data = dataset.manifest.id.clone();
    model.metadata.command = opts.command.clone();
    model.metadata.anchor = opts.anchor;
    model.metadata.name = opts
        .name
        .clone()
        .unwrap_or_else(|| dataset.manifest.family.to_string());
    Ok(model)
}

/// The checkpoint state of a run of `opts` on `dataset` after `losses`.
fn run_state(opts: &BaselineOptions, dataset: &Dataset, losses: &[f64]) -> CheckpointState {
    CheckpointState::after(
        losses,
        dataset,
        (opts.seed, opts.batch_size, opts.learning_rate),
        opts.steps,
        String::new(),
    )
}

/// The checkpoint in `dir`, when a run of `opts` on `dataset` (whose fresh model has
/// `metadata`) may continue from it.
fn load_checkpoint(
    dir: &Path,
    opts: &BaselineOptions,
    dataset: &Dataset,
    metadata: &BaselineMetadata,
) -> Result<Checkpoint<BaselineModel>, LearnError> {
    let read = checkpoint::read(dir, &run_state(opts, dataset, &[]), |b, p| {
        let model = BaselineModel::from_bytes(b, p)?;
        let steps = model.metadata.steps;
        Ok((model, steps))
    })?;
    let saved = &read.model.metadata;
    let differs = [
        ("architecture", saved.kind != metadata.kind),
        ("network size", saved.config != metadata.config),
        ("inputs", saved.inputs != metadata.inputs),
        (
            "input standardisation",
            saved.normalisation != metadata.normalisation,
        ),
        ("loss anchor", saved.anchor != metadata.anchor),
    ];
    checkpoint::same_model_settings(dir, &differs)?;
    Ok(read)
}

/// The step a run of `opts` on `dataset` would continue from with `resume`: `None`
/// when there is no checkpoint, an error (naming why) when there is one it cannot
/// continue from.
pub(crate) fn resume_point(
    opts: &BaselineOptions,
    dataset: &Dataset,
) -> Result<Option<usize>, LearnError> {
    let Some(dir) = opts.checkpoint.as_deref().filter(|d| checkpoint::exists(d)) else {
        return Ok(None);
    };
    let fresh = fresh_model(opts, dataset)?;
    let saved = load_checkpoint(dir, opts, dataset, &fresh.metadata)?;
    Ok(Some(saved.state.step))
}

/// The training loop every direct predictor shares: per step, the batch-mean loss of
/// `opts.batch_size` samples drawn as `train` draws them, one Adam step; from
/// `losses.len()` steps on, checkpointed as `opts` asks. Each sample's loss and gradient
/// are taken on its own (a backward pass per sample, in parallel over the batch on the
/// rayon pool, as Neural-NF's training takes its solves) and summed in batch order, so
/// a step does not depend on the number of threads.
fn fit(
    model: &mut BaselineModel,
    prepared: &[Prepared],
    opts: &BaselineOptions,
    dataset: &Dataset,
    adam: &mut VarAdam,
    losses: &mut Vec<f64>,
) -> Result<(), LearnError> {
    let progress = Progress::new(opts.progress, opts.steps, losses.len());
    let save = |model: &mut BaselineModel, adam: &VarAdam, losses: &[f64]| match &opts.checkpoint {
        Some(dir) => {
            model.metadata.steps = losses.len();
            checkpoint::write(
                dir,
                &model.to_bytes()?,
                &adam.moments(),
                &run_state(opts, dataset, losses),
            )
        }
        None => Ok(()),
    };
    for step in losses.len()..opts.steps {
        let batch = draw_batch(opts.seed, step, prepared.len(), opts.batch_size);
        let scale = 1.0 / batch.len() as f64;
        let net: &BaselineModel = model;
        let per_sample = batch
            .par_iter()
            .map(|&i| {
                let loss = net
                    .loss_tensor(&prepared[i])?
                    .affine(scale, 0.0)
                    .map_err(tensor_error)?;
                let grads = loss.backward().map_err(tensor_error)?;
                Ok((scalar(&loss)?, grads))
            })
            .collect::<Result<Vec<_>, LearnError>>()?;
        let (mean, grads) = batch_sum(per_sample, &model.vars)?;
        adam.step(&grads)?;
        losses.push(mean);
        progress.tick(
            step + 1,
            mean_of(&losses[losses.len().saturating_sub(50)..]),
        );
        // The last step's checkpoint is the one written after the loop.
        let done = step + 1;
        if opts.checkpoint_every > 0
            && done.is_multiple_of(opts.checkpoint_every)
            && done < opts.steps
        {
            save(model, adam, losses)?;
        }
    }
    progress.finish();
    save(model, adam, losses)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::value_loss;

    #[test]
    fn tensor_loss_equals_the_neural_nf_loss_with_every_node_trusted() {
        let mass = [1.0, 2.0, 0.5, 1.5, 0.7];
        let target = [0.0, 1.0, 2.0, 3.0, 1.5];
        let value = [0.3, 1.4, 1.7, 3.9, 1.1];
        let z: Vec<f64> = value.iter().map(|v: &f64| (-v).exp()).collect();
        let (want, _) = value_loss(&mass, &z, &[true; 5], &target, 1.0).expect("loss");
        let t = |v: &[f64]| {
            Tensor::from_vec(
                v.iter().map(|&x| x as f32).collect::<Vec<_>>(),
                5,
                &Device::Cpu,
            )
            .expect("t")
        };
        let p = Prepared {
            nodes: t(&value),
            branch: None,
            graph: None,
            mass: t(&mass),
            target: t(&target),
            anchor: t(&mass.map(|m| m / mass.iter().sum::<f64>())),
            anchor_mass: mass.iter().sum(),
            target_norm: mass.iter().zip(&target).map(|(m, t)| m * t * t).sum(),
        };
        let got = scalar(&relative_loss(&t(&value), &p).expect("loss")).expect("scalar");
        assert!((got - want).abs() < 1e-6 * want, "{got} vs {want}");
        // And it ignores an additive constant on V.
        let shifted: Vec<f64> = value.iter().map(|v| v + 2.5).collect();
        let again = scalar(&relative_loss(&t(&shifted), &p).expect("loss")).expect("scalar");
        assert!((again - want).abs() < 1e-5 * want, "{again} vs {want}");
    }

    #[test]
    fn the_samples_gradients_summed_are_the_gradient_of_the_summed_loss() {
        let var = |v: &[f32]| Var::from_vec(v.to_vec(), v.len(), &Device::Cpu).expect("var");
        let vars = vec![
            ("a".to_string(), var(&[0.5, -1.0, 2.0])),
            ("b".to_string(), var(&[1.5, 0.25, -0.75])),
        ];
        let (a, b) = (vars[0].1.as_tensor(), vars[1].1.as_tensor());
        // Three samples' losses; the second does not read `b`, so its store lacks it.
        let losses = [
            (a * b).and_then(|t| t.sum_all()).expect("l0"),
            a.sqr().and_then(|t| t.sum_all()).expect("l1"),
            (a.exp().expect("exp") + b.sqr().expect("sqr"))
                .and_then(|t| t.sum_all())
                .expect("l2"),
        ];
        let per_sample = losses
            .iter()
            .map(|l| (scalar(l).expect("scalar"), l.backward().expect("backward")))
            .collect();
        let (loss, grads) = batch_sum(per_sample, &vars).expect("sum");
        let whole = (&losses[0] + &losses[1])
            .and_then(|t| t + &losses[2])
            .expect("whole");
        assert!((loss - scalar(&whole).expect("scalar")).abs() < 1e-5);
        let want = whole.backward().expect("backward");
        for (name, v) in &vars {
            let got = grads.get(v.as_tensor()).expect("summed").to_vec1::<f32>();
            let expected = want.get(v.as_tensor()).expect("whole").to_vec1::<f32>();
            for (g, e) in got.expect("got").iter().zip(expected.expect("want")) {
                assert!(
                    (g - e).abs() <= 1e-5 * e.abs().max(1.0),
                    "{name}: {g} vs {e}"
                );
            }
        }
    }

    #[test]
    fn graph_has_both_directions_of_every_edge_and_mean_weights() {
        let mesh = Mesh::from_triangles(
            vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .expect("mesh");
        let g = Graph::of(&mesh, 0.5).expect("graph");
        assert_eq!(g.src.dims(), &[10]);
        let inv = g
            .inv_degree
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .expect("inv");
        // Nodes 0 and 2 touch the diagonal: 3 neighbours; 1 and 3 have 2.
        assert_eq!(inv, vec![1.0 / 3.0, 0.5, 1.0 / 3.0, 0.5]);
        let geo = g.geometry.to_vec2::<f32>().expect("geometry");
        for row in geo {
            assert!((row[0].hypot(row[1]) - row[2]).abs() < 1e-6);
            assert!(
                row[2] >= 2.0 - 1e-6,
                "edges are at least 1 m long, ℓ = 0.5 m"
            );
        }
    }
}
