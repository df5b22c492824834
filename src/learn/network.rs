//! The coefficient network Q_θ: a pointwise MLP from per-node features to the PDE
//! coefficients `(k, c)`, and its safetensors file.
//!
//! Takes a row-major `N × F` feature matrix (one row per mesh node, columns named by the
//! model's metadata); hands on nodal `k, c > 0`. The architecture is the paper's
//! (appendix E): 4 hidden layers of width 128 with SiLU activations, then a linear layer
//! to two outputs passed through softplus heads plus a floor,
//! `k = softplus(o₀) + COEFFICIENT_FLOOR`, `c = softplus(o₁) + COEFFICIENT_FLOOR`, so
//! both are positive by construction and bounded away from 0 (the solver rejects 0 and
//! a conductivity near 0 makes the system nearly singular). Inputs are standardised by a
//! per-feature mean and standard deviation measured on the training set and stored with
//! the weights.
//!
//! File format: safetensors, weights as F32 tensors `layer{i}.weight` (`[in, out]`) and
//! `layer{i}.bias` (`[out]`), and the JSON [`ModelMetadata`] under the header key
//! [`METADATA_KEY`]. Its `format` field must read [`MODEL_FORMAT`].

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use sha2::{Digest, Sha256};

use super::LearnError;
use crate::features::Features;
use crate::fem::Variant;
use crate::model::{CoefficientModel, Coefficients, ModelError};
use crate::targets::Objective;

/// Hidden layer width (paper, appendix E).
pub const HIDDEN_WIDTH: usize = 128;
/// Number of hidden layers (paper, appendix E).
pub const HIDDEN_LAYERS: usize = 4;
/// Lower bound added to both softplus heads, so `k, c ≥ 1e-3` whatever the weights.
pub const COEFFICIENT_FLOOR: f64 = 1e-3;
/// The safetensors header key that holds the JSON metadata.
pub const METADATA_KEY: &str = "groundstation";
/// The value of [`ModelMetadata::format`] this build reads and writes.
pub const MODEL_FORMAT: &str = "groundstation-neural-nf/1";
/// A named F32 tensor as stored in a file: `(name, shape, values)`.
pub(crate) type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Smallest standard deviation used to standardise a feature (a constant feature is
/// centred, not blown up).
const MIN_FEATURE_STD: f64 = 1e-8;

/// Per-feature standardisation `x' = (x − mean) / std`, measured on the training set.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    /// Mean of each feature column.
    pub mean: Vec<f64>,
    /// Standard deviation of each feature column (at least 1e-8).
    pub std: Vec<f64>,
}

impl Normalisation {
    /// The identity standardisation for `inputs` features.
    pub fn identity(inputs: usize) -> Self {
        Self {
            mean: vec![0.0; inputs],
            std: vec![1.0; inputs],
        }
    }

    /// Mean and standard deviation of each column over all rows of the row-major
    /// matrices `blocks` (each `rows × cols`).
    pub fn measure<'a>(cols: usize, blocks: impl IntoIterator<Item = &'a [f64]>) -> Self {
        let mut sum = vec![0.0; cols];
        let mut sum2 = vec![0.0; cols];
        let mut count = 0usize;
        for block in blocks {
            for row in block.chunks_exact(cols) {
                for (j, &x) in row.iter().enumerate() {
                    sum[j] += x;
                    sum2[j] += x * x;
                }
                count += 1;
            }
        }
        let n = count.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sum2
            .iter()
            .zip(&mean)
            .map(|(s2, m)| (s2 / n - m * m).max(0.0).sqrt().max(MIN_FEATURE_STD))
            .collect();
        Self { mean, std }
    }
}

/// What a model file says about itself (the JSON under [`METADATA_KEY`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMetadata {
    /// Always [`MODEL_FORMAT`].
    pub format: String,
    /// Short model name (`flight`, `maze`, …): the middle part of the model id.
    pub name: String,
    /// Feature column names, in input order.
    pub features: Vec<String>,
    /// Operator variant the model was trained with.
    pub variant: Variant,
    /// Objective the model was trained for.
    pub objective: Objective,
    /// Identifier of the training dataset (its manifest's `id`).
    pub training_data: String,
    /// Optimiser steps taken.
    pub steps: usize,
    /// `git describe --always --dirty` of the tree that trained it ("unknown" outside git).
    pub git_revision: String,
    /// Input standardisation.
    pub normalisation: Normalisation,
    /// Hidden layer width.
    pub hidden_width: usize,
    /// Hidden layer count.
    pub hidden_layers: usize,
    /// Floor added to the softplus heads.
    pub coefficient_floor: f64,
    /// The command that reproduces this model (free text).
    pub command: String,
}

/// The MLP Q_θ with its standardisation: weights are candle [`Var`]s so that autograd
/// can differentiate through them.
#[derive(Debug, Clone)]
pub struct CoefficientNet {
    /// `(weight [in, out], bias [out])` per layer; the last layer has 2 outputs.
    layers: Vec<(Var, Var)>,
    mean: Tensor,
    inv_std: Tensor,
    normalisation: Normalisation,
    dtype: DType,
}

/// `softplus⁻¹(1 − floor)`: the head bias that makes an untrained net output k = c = 1.
fn unit_head_bias() -> f64 {
    let y = 1.0 - COEFFICIENT_FLOOR;
    (y.exp() - 1.0).ln()
}

pub(crate) fn tensor_error(e: candle_core::Error) -> LearnError {
    LearnError::Tensor(e.to_string().replace('\n', " "))
}

impl CoefficientNet {
    /// A freshly initialised net for `normalisation.mean.len()` features: hidden weights
    /// uniform in ±√(6/fan_in)·½ (He-uniform, halved), output weights 100× smaller and head
    /// biases set so that the untrained net gives `k = c = 1` everywhere; seeded.
    pub fn new(normalisation: Normalisation, seed: u64, dtype: DType) -> Result<Self, LearnError> {
        let inputs = normalisation.mean.len();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut widths = vec![inputs];
        widths.extend(std::iter::repeat_n(HIDDEN_WIDTH, HIDDEN_LAYERS));
        widths.push(2);
        let mut weights = Vec::new();
        for (l, pair) in widths.windows(2).enumerate() {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let last = l + 2 == widths.len();
            let bound = if last { 0.01 } else { 0.5 } * (6.0 / fan_in as f64).sqrt();
            let w: Vec<f64> = (0..fan_in * fan_out)
                .map(|_| rng.random_range(-bound..bound))
                .collect();
            let b = if last {
                vec![unit_head_bias(); 2]
            } else {
                vec![0.0; fan_out]
            };
            weights.push((w, vec![fan_in, fan_out], b));
        }
        Self::from_parts(normalisation, weights, dtype)
    }

    fn from_parts(
        normalisation: Normalisation,
        weights: Vec<(Vec<f64>, Vec<usize>, Vec<f64>)>,
        dtype: DType,
    ) -> Result<Self, LearnError> {
        let device = Device::Cpu;
        let mut layers = Vec::with_capacity(weights.len());
        for (w, shape, b) in weights {
            let wt = Tensor::from_vec(w, (shape[0], shape[1]), &device)
                .and_then(|t| t.to_dtype(dtype))
                .map_err(tensor_error)?;
            let n = b.len();
            let bt = Tensor::from_vec(b, n, &device)
                .and_then(|t| t.to_dtype(dtype))
                .map_err(tensor_error)?;
            layers.push((
                Var::from_tensor(&wt).map_err(tensor_error)?,
                Var::from_tensor(&bt).map_err(tensor_error)?,
            ));
        }
        let cols = normalisation.mean.len();
        let mean = Tensor::from_vec(normalisation.mean.clone(), (1, cols), &device)
            .and_then(|t| t.to_dtype(dtype))
            .map_err(tensor_error)?;
        let inv: Vec<f64> = normalisation.std.iter().map(|s| 1.0 / s).collect();
        let inv_std = Tensor::from_vec(inv, (1, cols), &device)
            .and_then(|t| t.to_dtype(dtype))
            .map_err(tensor_error)?;
        Ok(Self {
            layers,
            mean,
            inv_std,
            normalisation,
            dtype,
        })
    }

    /// Number of input features.
    pub fn inputs(&self) -> usize {
        self.normalisation.mean.len()
    }

    /// The input standardisation.
    pub fn normalisation(&self) -> &Normalisation {
        &self.normalisation
    }

    /// The trainable variables, weight then bias of each layer.
    pub fn vars(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }

    /// Number of trainable scalars.
    pub fn parameter_count(&self) -> usize {
        self.vars().iter().map(|v| v.elem_count()).sum()
    }

    /// The raw feature matrix (`rows × inputs`, row-major) as a tensor of the net's dtype.
    pub fn input_tensor(&self, data: &[f64], rows: usize) -> Result<Tensor, LearnError> {
        let cols = self.inputs();
        if data.len() != rows * cols {
            return Err(LearnError::FeatureShape {
                expected_cols: cols,
                rows,
                len: data.len(),
            });
        }
        Tensor::from_slice(data, (rows, cols), &Device::Cpu)
            .and_then(|t| t.to_dtype(self.dtype))
            .map_err(tensor_error)
    }

    /// `[k, c]` columns (`rows × 2`) for raw (unstandardised) features `x` (`rows × inputs`).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, LearnError> {
        let mut h = x
            .broadcast_sub(&self.mean)
            .and_then(|t| t.broadcast_mul(&self.inv_std))
            .map_err(tensor_error)?;
        let last = self.layers.len() - 1;
        for (l, (w, b)) in self.layers.iter().enumerate() {
            h = h
                .matmul(w.as_tensor())
                .and_then(|t| t.broadcast_add(b.as_tensor()))
                .map_err(tensor_error)?;
            if l < last {
                h = candle_nn::ops::silu(&h).map_err(tensor_error)?;
            }
        }
        softplus(&h)
            .and_then(|t| t.affine(1.0, COEFFICIENT_FLOOR))
            .map_err(tensor_error)
    }

    /// Nodal `(k, c)` for a raw feature matrix, as f64.
    pub fn coefficients(
        &self,
        data: &[f64],
        rows: usize,
    ) -> Result<(Vec<f64>, Vec<f64>), LearnError> {
        let out = self.forward(&self.input_tensor(data, rows)?)?;
        split_columns(&out)
    }

    /// Weight tensors as `(name, shape, f32 values)`, in file order.
    fn named_weights(&self) -> Result<Vec<NamedTensor>, LearnError> {
        let mut out = Vec::new();
        for (l, (w, b)) in self.layers.iter().enumerate() {
            for (kind, v) in [("weight", w), ("bias", b)] {
                let t = v.as_tensor();
                let values = t
                    .flatten_all()
                    .and_then(|t| t.to_dtype(DType::F32))
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(tensor_error)?;
                out.push((format!("layer{l}.{kind}"), t.dims().to_vec(), values));
            }
        }
        Ok(out)
    }
}

/// `softplus(x) = max(x, 0) + ln(1 + e^{−|x|})`, stable for large |x|.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    let tail = x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?;
    x.relu()? + tail
}

/// The two columns of a `rows × 2` tensor as f64 vectors.
pub(crate) fn split_columns(out: &Tensor) -> Result<(Vec<f64>, Vec<f64>), LearnError> {
    let flat = out
        .to_dtype(DType::F64)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f64>())
        .map_err(tensor_error)?;
    let k = flat.iter().step_by(2).copied().collect();
    let c = flat.iter().skip(1).step_by(2).copied().collect();
    Ok((k, c))
}

/// A trained coefficient network with its metadata: the `neural-nf` model of `plan`.
#[derive(Debug, Clone)]
pub struct NeuralModel {
    net: CoefficientNet,
    metadata: ModelMetadata,
    weights_hash: String,
}

impl NeuralModel {
    /// Wraps a net and its metadata (the normalisation in `metadata` is replaced by the
    /// net's own).
    pub fn new(net: CoefficientNet, mut metadata: ModelMetadata) -> Result<Self, LearnError> {
        metadata.format = MODEL_FORMAT.to_string();
        metadata.normalisation = net.normalisation().clone();
        metadata.hidden_width = HIDDEN_WIDTH;
        metadata.hidden_layers = HIDDEN_LAYERS;
        metadata.coefficient_floor = COEFFICIENT_FLOOR;
        let weights_hash = hash_weights(&net.named_weights()?);
        Ok(Self {
            net,
            metadata,
            weights_hash,
        })
    }

    /// `neural-nf:<name>:<first 12 hex digits of the SHA-256 of the weights>`.
    pub fn model_id(&self) -> String {
        format!("neural-nf:{}:{}", self.metadata.name, self.weights_hash)
    }

    /// The metadata stored in the file.
    pub fn metadata(&self) -> &ModelMetadata {
        &self.metadata
    }

    /// The network.
    pub fn net(&self) -> &CoefficientNet {
        &self.net
    }

    /// Nodal `(k, c)` for a raw feature matrix whose columns are named `names`; errors
    /// when the names differ from the model's.
    pub fn coefficients_for(
        &self,
        names: &[String],
        data: &[f64],
        rows: usize,
    ) -> Result<(Vec<f64>, Vec<f64>), LearnError> {
        if names != self.metadata.features.as_slice() {
            return Err(LearnError::FeatureNames {
                model: self.metadata.features.join(","),
                given: names.join(","),
            });
        }
        self.net.coefficients(data, rows)
    }

    /// The file's bytes: safetensors with F32 weights and the JSON metadata.
    pub fn to_bytes(&self) -> Result<Vec<u8>, LearnError> {
        let json = serde_json::to_string(&self.metadata)
            .map_err(|e| LearnError::Tensor(format!("metadata: {e}")))?;
        safetensors_bytes(&self.net.named_weights()?, METADATA_KEY, json)
    }

    /// Writes the model file (creating parent directories).
    pub fn save(&self, path: &Path) -> Result<(), LearnError> {
        let bytes = self.to_bytes()?;
        super::write_file(path, &bytes)
    }

    /// Reads a model file. Errors are one line naming the file: missing or unreadable,
    /// not a groundstation Neural-NF model (foreign safetensors or another format
    /// version), or corrupted (bad header, missing or misshapen tensors).
    pub fn load(path: &Path) -> Result<Self, LearnError> {
        Self::from_bytes(&super::read_file(path)?, path)
    }

    /// Parses a model file's bytes; `path` only names the file in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, LearnError> {
        let corrupted = |reason: String| corrupt_model(path, reason);
        let foreign = |reason: String| foreign_model(path, reason);
        let (tensors, metadata): (_, ModelMetadata) = open_model_file(bytes, path, MODEL_FORMAT)?;
        let inputs = metadata.features.len();
        if metadata.normalisation.mean.len() != inputs || metadata.normalisation.std.len() != inputs
        {
            return Err(corrupted(format!(
                "normalisation has {} means and {} deviations for {inputs} features",
                metadata.normalisation.mean.len(),
                metadata.normalisation.std.len()
            )));
        }
        if metadata.hidden_width != HIDDEN_WIDTH || metadata.hidden_layers != HIDDEN_LAYERS {
            return Err(foreign(format!(
                "{} hidden layers of width {}, this build has {HIDDEN_LAYERS} of {HIDDEN_WIDTH}",
                metadata.hidden_layers, metadata.hidden_width
            )));
        }
        let mut widths = vec![inputs];
        widths.extend(std::iter::repeat_n(HIDDEN_WIDTH, HIDDEN_LAYERS));
        widths.push(2);
        let mut weights = Vec::new();
        for (l, pair) in widths.windows(2).enumerate() {
            let read = |name: String, shape: Vec<usize>| -> Result<Vec<f64>, LearnError> {
                let view = tensors
                    .tensor(&name)
                    .map_err(|_| corrupted(format!("tensor {name} is missing")))?;
                if view.dtype() != safetensors::Dtype::F32 || view.shape() != shape.as_slice() {
                    return Err(corrupted(format!(
                        "tensor {name} is {:?} {:?}, expected F32 {shape:?}",
                        view.dtype(),
                        view.shape()
                    )));
                }
                let values: Vec<f64> = view
                    .data()
                    .chunks_exact(4)
                    .map(|b| f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])))
                    .collect();
                if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
                    return Err(corrupted(format!(
                        "tensor {name} entry {bad} is not finite"
                    )));
                }
                Ok(values)
            };
            let w = read(format!("layer{l}.weight"), vec![pair[0], pair[1]])?;
            let b = read(format!("layer{l}.bias"), vec![pair[1]])?;
            weights.push((w, vec![pair[0], pair[1]], b));
        }
        let net = CoefficientNet::from_parts(metadata.normalisation.clone(), weights, DType::F32)?;
        Self::new(net, metadata)
    }
}

/// A safetensors file of F32 tensors `(name, shape, values)` with one metadata entry.
pub(crate) fn safetensors_bytes(
    tensors: &[NamedTensor],
    key: &str,
    json: String,
) -> Result<Vec<u8>, LearnError> {
    let bytes: Vec<(&str, &[usize], Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, v)| {
            let b = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            (n.as_str(), s.as_slice(), b)
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(n, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.to_vec(), b)
                .map(|v| (n.to_string(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| LearnError::Tensor(e.to_string()))?;
    let info = HashMap::from([(key.to_string(), json)]);
    safetensors::serialize(views, Some(info)).map_err(|e| LearnError::Tensor(e.to_string()))
}

impl CoefficientModel for NeuralModel {
    fn id(&self) -> String {
        self.model_id()
    }

    fn coefficients(&self, features: &Features) -> Result<Coefficients, ModelError> {
        let (k, c) = self
            .coefficients_for(&features.names, &features.data, features.rows)
            .map_err(|e| ModelError::InvalidParameter {
                key: "features",
                reason: e.to_string(),
            })?;
        let out = Coefficients { k, c };
        out.validate(features.rows)?;
        Ok(out)
    }
}

pub(crate) fn hash_weights(weights: &[NamedTensor]) -> String {
    let mut hasher = Sha256::new();
    for (name, shape, values) in weights {
        hasher.update(name.as_bytes());
        for s in shape {
            hasher.update((*s as u64).to_le_bytes());
        }
        for v in values {
            hasher.update(v.to_le_bytes());
        }
    }
    let digest = hasher.finalize();
    digest.iter().take(6).map(|b| format!("{b:02x}")).collect()
}

/// [`LearnError::CorruptModel`] naming `path`, its reason on one line.
pub(crate) fn corrupt_model(path: &Path, reason: String) -> LearnError {
    LearnError::CorruptModel {
        path: path.display().to_string(),
        reason: reason.replace('\n', " "),
    }
}

/// [`LearnError::ForeignModel`] naming `path`.
pub(crate) fn foreign_model(path: &Path, reason: String) -> LearnError {
    LearnError::ForeignModel {
        path: path.display().to_string(),
        reason,
    }
}

/// Opens a groundstation model file: the safetensors it holds and the JSON metadata under
/// [`METADATA_KEY`], which must declare `format`. Errors name the file: a damaged header
/// or metadata is [`LearnError::CorruptModel`], readable safetensors of another kind or
/// format version [`LearnError::ForeignModel`].
pub(crate) fn open_model_file<'a, M: serde::de::DeserializeOwned>(
    bytes: &'a [u8],
    path: &Path,
    format: &str,
) -> Result<(safetensors::SafeTensors<'a>, M), LearnError> {
    let corrupted = |reason: String| corrupt_model(path, reason);
    let foreign = |reason: String| foreign_model(path, reason);
    let tensors =
        safetensors::SafeTensors::deserialize(bytes).map_err(|e| corrupted(e.to_string()))?;
    let (_, header) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| corrupted(e.to_string()))?;
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(METADATA_KEY))
        .ok_or_else(|| foreign(format!("no `{METADATA_KEY}` metadata in its header")))?;
    let value: serde_json::Value =
        serde_json::from_str(json).map_err(|e| corrupted(format!("metadata: {e}")))?;
    match value.get("format").and_then(|f| f.as_str()) {
        Some(f) if f == format => {}
        other => {
            return Err(foreign(format!(
                "format {:?}, this build reads {format:?}",
                other.unwrap_or("missing")
            )))
        }
    }
    let metadata =
        serde_json::from_value(value).map_err(|e| corrupted(format!("metadata: {e}")))?;
    Ok((tensors, metadata))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net(inputs: usize, dtype: DType) -> CoefficientNet {
        let norm = Normalisation {
            mean: (0..inputs).map(|i| 0.1 * i as f64).collect(),
            std: (0..inputs).map(|i| 1.0 + 0.5 * i as f64).collect(),
        };
        CoefficientNet::new(norm, 7, dtype).expect("net")
    }

    #[test]
    fn untrained_net_gives_unit_coefficients() {
        let net = net(5, DType::F64);
        let data: Vec<f64> = (0..50).map(|i| (i as f64 * 0.37).sin()).collect();
        let (k, c) = net.coefficients(&data, 10).expect("forward");
        for v in k.iter().chain(&c) {
            assert!((v - 1.0).abs() < 0.05, "{v}");
        }
    }

    #[test]
    fn heads_stay_above_the_floor_for_extreme_inputs() {
        let net = net(3, DType::F64);
        let mut weights = net.vars();
        let last = weights.pop().expect("bias");
        last.set(&Tensor::new(&[-500.0f64, 800.0], &Device::Cpu).expect("t"))
            .expect("set");
        let data = vec![1e6, -1e6, 3.0, 0.0, 0.0, 0.0];
        let (k, c) = net.coefficients(&data, 2).expect("forward");
        assert!(k.iter().all(|&v| v >= COEFFICIENT_FLOOR && v.is_finite()));
        assert!(c.iter().all(|&v| v > 700.0 && v.is_finite()));
    }

    #[test]
    fn normalisation_measures_column_moments() {
        let a = [1.0, 10.0, 3.0, 10.0];
        let b = [5.0, 10.0];
        let n = Normalisation::measure(2, [&a[..], &b[..]]);
        assert!((n.mean[0] - 3.0).abs() < 1e-12);
        assert!((n.std[0] - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(n.std[1], MIN_FEATURE_STD);
    }

    #[test]
    fn parameter_count_matches_the_paper_architecture() {
        let net = net(11, DType::F32);
        let expected = (11 * 128 + 128) + 3 * (128 * 128 + 128) + (128 * 2 + 2);
        assert_eq!(net.parameter_count(), expected);
    }
}
