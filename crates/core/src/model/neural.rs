//! The learned coefficient model: a trained Neural-NF network read from its safetensors
//! file and evaluated for the planner, with no autograd framework behind it.
//!
//! Takes a model file (or the weights `learn` just trained) and a row-major `N × F`
//! feature matrix whose columns carry the model's feature names; hands on nodal
//! `k, c > 0`. The network is the paper's pointwise MLP (appendix E): 4 hidden layers
//! of width 128 with SiLU, a linear layer to two outputs, softplus heads plus a floor,
//! `k = softplus(o₀) + COEFFICIENT_FLOOR`, `c = softplus(o₁) + COEFFICIENT_FLOOR`.
//! Inputs are standardised by the per-feature mean and deviation stored with the
//! weights. Inference runs in f32, as the weights are stored, with faer's GEMM.
//!
//! File format: safetensors, weights as F32 tensors `layer{i}.weight` (`[in, out]`) and
//! `layer{i}.bias` (`[out]`), and the JSON [`ModelMetadata`] under the header key
//! [`METADATA_KEY`], whose `format` must read [`MODEL_FORMAT`]. `learn` trains the same
//! network with autograd and writes it through [`NeuralModel::from_weights`].

use std::collections::HashMap;
use std::path::Path;

use faer::Par;
use sha2::{Digest, Sha256};

pub use super::mlp::{softplus, Normalisation, COEFFICIENT_FLOOR};
use super::mlp::{Layer, Mlp, MlpWorkspace};
use super::{CoefficientModel, Coefficients, ModelError};
use crate::features::Features;
use crate::fem::Variant;
use crate::targets::Objective;

/// Hidden layer width (paper, appendix E).
pub const HIDDEN_WIDTH: usize = 128;
/// Number of hidden layers (paper, appendix E).
pub const HIDDEN_LAYERS: usize = 4;
/// The safetensors header key that holds the JSON metadata.
pub const METADATA_KEY: &str = "groundstation";
/// The value of [`ModelMetadata::format`] this build reads and writes.
pub const MODEL_FORMAT: &str = "groundstation-neural-nf/1";
/// A named F32 tensor as stored in a file: `(name, shape, values)`.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Feature rows evaluated per GEMM block: large enough for the GEMM to run at speed,
/// small enough that the hidden activations stay in cache.
const ROWS_PER_BLOCK: usize = 2048;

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
    /// Temperature ε it was trained at, metres (`V = −ε ln z`); files written before
    /// it was recorded were all trained at 1 m.
    #[serde(default = "paper_temperature_m")]
    pub temperature_m: f64,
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
    /// The training loss's terms beyond the paper's best-constant L2 (`anchor=goal`,
    /// `h1=0.5`; empty for the paper's loss and in files written before it was recorded).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub loss: String,
    /// The learning-rate schedule beyond the paper's fixed rate (`cosine`; empty for a
    /// fixed rate and in files written before it was recorded).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub schedule: String,
}

/// The paper's temperature, 1 m (`V = −ln z`).
fn paper_temperature_m() -> f64 {
    1.0
}

/// The layer widths of the paper's network for `inputs` features.
pub fn layer_widths(inputs: usize) -> Vec<usize> {
    let mut widths = vec![inputs];
    widths.extend(std::iter::repeat_n(HIDDEN_WIDTH, HIDDEN_LAYERS));
    widths.push(2);
    widths
}

/// A trained coefficient network with its metadata: the `neural-nf` model of `plan`.
#[derive(Debug, Clone)]
pub struct NeuralModel {
    mlp: Mlp<f32>,
    metadata: ModelMetadata,
    weights: Vec<NamedTensor>,
    weights_hash: String,
}

impl NeuralModel {
    /// A model from its metadata and its weights as named F32 tensors (`layer{i}.weight`
    /// `[in, out]`, `layer{i}.bias` `[out]`, in layer order). The format, architecture
    /// and floor fields of `metadata` are set to this build's. `path` names the source
    /// in errors.
    pub fn from_weights(
        mut metadata: ModelMetadata,
        weights: Vec<NamedTensor>,
        path: &Path,
    ) -> Result<Self, ModelError> {
        let corrupted = |reason: String| corrupt_model(path, reason);
        let inputs = metadata.features.len();
        let norm = &metadata.normalisation;
        if norm.mean.len() != inputs || norm.std.len() != inputs {
            return Err(corrupted(format!(
                "normalisation has {} means and {} deviations for {inputs} features",
                norm.mean.len(),
                norm.std.len()
            )));
        }
        if norm.mean.iter().chain(&norm.std).any(|v| !v.is_finite())
            || norm.std.iter().any(|&s| s <= 0.0)
        {
            return Err(corrupted(
                "normalisation has a non-finite mean or a non-positive deviation".into(),
            ));
        }
        let widths = layer_widths(inputs);
        if weights.len() != 2 * (widths.len() - 1) {
            return Err(corrupted(format!(
                "{} tensors, expected {}",
                weights.len(),
                2 * (widths.len() - 1)
            )));
        }
        let mut layers = Vec::with_capacity(widths.len() - 1);
        for (l, pair) in widths.windows(2).enumerate() {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let expect = |t: &NamedTensor, name: String, shape: &[usize]| {
                if t.0 != name || t.1 != shape || t.2.len() != shape.iter().product::<usize>() {
                    return Err(corrupted(format!(
                        "tensor {} {:?} where {name} {shape:?} was expected",
                        t.0, t.1
                    )));
                }
                match t.2.iter().position(|v| !v.is_finite()) {
                    Some(bad) => Err(corrupted(format!(
                        "tensor {name} entry {bad} is not finite"
                    ))),
                    None => Ok(()),
                }
            };
            let (w, b) = (&weights[2 * l], &weights[2 * l + 1]);
            expect(w, format!("layer{l}.weight"), &[fan_in, fan_out])?;
            expect(b, format!("layer{l}.bias"), &[fan_out])?;
            layers.push(Layer {
                fan_in,
                fan_out,
                weight: w.2.clone(),
                bias: b.2.clone(),
            });
        }
        metadata.format = MODEL_FORMAT.to_string();
        metadata.hidden_width = HIDDEN_WIDTH;
        metadata.hidden_layers = HIDDEN_LAYERS;
        metadata.coefficient_floor = COEFFICIENT_FLOOR;
        let weights_hash = hash_weights(&weights);
        Ok(Self {
            mlp: Mlp::new(layers)?,
            metadata,
            weights,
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

    /// The weights as named F32 tensors, in file order.
    pub fn weights(&self) -> &[NamedTensor] {
        &self.weights
    }

    /// Nodal `(k, c)` for a raw (unstandardised) row-major feature matrix in the model's
    /// column order.
    pub fn forward(&self, data: &[f64], rows: usize) -> Result<(Vec<f64>, Vec<f64>), ModelError> {
        let cols = self.metadata.features.len();
        if data.len() != rows * cols {
            return Err(ModelError::FeatureShape {
                expected_cols: cols,
                rows,
                len: data.len(),
            });
        }
        let norm = &self.metadata.normalisation;
        let mut k = Vec::with_capacity(rows);
        let mut c = Vec::with_capacity(rows);
        let mut ws = MlpWorkspace::new();
        for start in (0..rows).step_by(ROWS_PER_BLOCK) {
            let n = ROWS_PER_BLOCK.min(rows - start);
            let block = &data[start * cols..(start + n) * cols];
            self.mlp.forward(norm, block, n, &mut ws, Par::rayon(0))?;
            k.extend_from_slice(ws.k());
            c.extend_from_slice(ws.c());
        }
        Ok((k, c))
    }

    /// Nodal `(k, c)` for a raw feature matrix whose columns are named `names`; errors
    /// when the names differ from the model's.
    pub fn coefficients_for(
        &self,
        names: &[String],
        data: &[f64],
        rows: usize,
    ) -> Result<(Vec<f64>, Vec<f64>), ModelError> {
        if names != self.metadata.features.as_slice() {
            return Err(ModelError::FeatureNames {
                model: self.metadata.features.join(","),
                given: names.join(","),
            });
        }
        self.forward(data, rows)
    }

    /// The file's bytes: safetensors with F32 weights and the JSON metadata.
    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        let json = serde_json::to_string(&self.metadata).map_err(|e| ModelError::Encode {
            reason: format!("metadata: {e}"),
        })?;
        safetensors_bytes(&self.weights, METADATA_KEY, json)
    }

    /// Writes the model file (creating parent directories) through a temporary file and
    /// a rename, so a reader never sees half a file.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let bytes = self.to_bytes()?;
        write_atomically(path, &bytes).map_err(|e| ModelError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })
    }

    /// Reads a model file. Errors are one line naming the file: missing or unreadable,
    /// not a groundstation Neural-NF model (foreign safetensors or another format
    /// version), or corrupted (bad header, missing or misshapen tensors).
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path).map_err(|e| ModelError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses a model file's bytes; `path` only names the file in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, ModelError> {
        let (tensors, metadata): (_, ModelMetadata) = open_model_file(bytes, path, MODEL_FORMAT)?;
        if metadata.hidden_width != HIDDEN_WIDTH || metadata.hidden_layers != HIDDEN_LAYERS {
            return Err(foreign_model(
                path,
                format!(
                    "{} hidden layers of width {}, this build has {HIDDEN_LAYERS} of {HIDDEN_WIDTH}",
                    metadata.hidden_layers, metadata.hidden_width
                ),
            ));
        }
        let widths = layer_widths(metadata.features.len());
        let mut weights = Vec::new();
        for (l, pair) in widths.windows(2).enumerate() {
            for (kind, shape) in [("weight", vec![pair[0], pair[1]]), ("bias", vec![pair[1]])] {
                let name = format!("layer{l}.{kind}");
                let values = read_f32_tensor(&tensors, &name, &shape, path)?;
                weights.push((name, shape, values));
            }
        }
        Self::from_weights(metadata, weights, path)
    }
}

impl CoefficientModel for NeuralModel {
    fn id(&self) -> String {
        self.model_id()
    }

    fn coefficients(&self, features: &Features) -> Result<Coefficients, ModelError> {
        let (k, c) = self.coefficients_for(&features.names, &features.data, features.rows)?;
        let out = Coefficients { k, c };
        out.validate(features.rows)?;
        Ok(out)
    }

    fn temperature_m(&self) -> f64 {
        self.metadata.temperature_m
    }

    fn feature_variant(&self) -> crate::features::FeatureVariant {
        crate::features::FeatureVariant::of_names(&self.metadata.features)
    }
}

/// The values of the F32 tensor `name` of shape `shape`; a missing, misshapen or
/// non-finite tensor is a corrupted file.
pub fn read_f32_tensor(
    tensors: &safetensors::SafeTensors<'_>,
    name: &str,
    shape: &[usize],
    path: &Path,
) -> Result<Vec<f32>, ModelError> {
    let view = tensors
        .tensor(name)
        .map_err(|_| corrupt_model(path, format!("tensor {name} is missing")))?;
    if view.dtype() != safetensors::Dtype::F32 || view.shape() != shape {
        return Err(corrupt_model(
            path,
            format!(
                "tensor {name} is {:?} {:?}, expected F32 {shape:?}",
                view.dtype(),
                view.shape()
            ),
        ));
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
        return Err(corrupt_model(
            path,
            format!("tensor {name} entry {bad} is not finite"),
        ));
    }
    Ok(values)
}

/// A safetensors file of F32 tensors `(name, shape, values)` with one metadata entry.
pub fn safetensors_bytes(
    tensors: &[NamedTensor],
    key: &str,
    json: String,
) -> Result<Vec<u8>, ModelError> {
    let encode = |e: safetensors::SafeTensorError| ModelError::Encode {
        reason: e.to_string(),
    };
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
        .map_err(encode)?;
    let info = HashMap::from([(key.to_string(), json)]);
    safetensors::serialize(views, Some(info)).map_err(encode)
}

/// The first 12 hex digits of the SHA-256 of the named tensors (names, shapes, values).
pub fn hash_weights(weights: &[NamedTensor]) -> String {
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

/// [`ModelError::Corrupt`] naming `path`, its reason on one line.
pub fn corrupt_model(path: &Path, reason: String) -> ModelError {
    ModelError::Corrupt {
        path: path.display().to_string(),
        reason: reason.replace('\n', " "),
    }
}

/// [`ModelError::Foreign`] naming `path`.
pub fn foreign_model(path: &Path, reason: String) -> ModelError {
    ModelError::Foreign {
        path: path.display().to_string(),
        reason,
    }
}

/// Writes `bytes` to `path` through `path.tmp` and a rename, creating parent
/// directories, so a reader never sees half a file (model files here, datasets and
/// training outputs in `learn`).
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

/// Opens a groundstation model file: the safetensors it holds and the JSON metadata under
/// [`METADATA_KEY`], which must declare `format`. Errors name the file: a damaged header
/// or metadata is [`ModelError::Corrupt`], readable safetensors of another kind or
/// format version [`ModelError::Foreign`].
pub fn open_model_file<'a, M: serde::de::DeserializeOwned>(
    bytes: &'a [u8],
    path: &Path,
    format: &str,
) -> Result<(safetensors::SafeTensors<'a>, M), ModelError> {
    let corrupted = |reason: String| corrupt_model(path, reason);
    let tensors =
        safetensors::SafeTensors::deserialize(bytes).map_err(|e| corrupted(e.to_string()))?;
    let (_, header) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| corrupted(e.to_string()))?;
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(METADATA_KEY))
        .ok_or_else(|| {
            foreign_model(path, format!("no `{METADATA_KEY}` metadata in its header"))
        })?;
    let value: serde_json::Value =
        serde_json::from_str(json).map_err(|e| corrupted(format!("metadata: {e}")))?;
    match value.get("format").and_then(|f| f.as_str()) {
        Some(f) if f == format => {}
        other => {
            return Err(foreign_model(
                path,
                format!(
                    "format {:?}, this build reads {format:?}",
                    other.unwrap_or("missing")
                ),
            ))
        }
    }
    let metadata =
        serde_json::from_value(value).map_err(|e| corrupted(format!("metadata: {e}")))?;
    Ok((tensors, metadata))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metadata(inputs: usize) -> ModelMetadata {
        ModelMetadata {
            format: MODEL_FORMAT.into(),
            name: "test".into(),
            features: (0..inputs).map(|i| format!("f{i}")).collect(),
            variant: Variant::Diagonal,
            temperature_m: 1.0,
            objective: Objective::Eikonal,
            training_data: "none".into(),
            steps: 0,
            git_revision: "unknown".into(),
            normalisation: Normalisation {
                mean: (0..inputs).map(|i| 0.1 * i as f64).collect(),
                std: (0..inputs).map(|i| 1.0 + 0.5 * i as f64).collect(),
            },
            hidden_width: HIDDEN_WIDTH,
            hidden_layers: HIDDEN_LAYERS,
            coefficient_floor: COEFFICIENT_FLOOR,
            loss: String::new(),
            schedule: String::new(),
            command: String::new(),
        }
    }

    /// Weights whose value is a smooth function of the position, so every layer matters.
    fn weights(inputs: usize) -> Vec<NamedTensor> {
        let widths = layer_widths(inputs);
        let mut out = Vec::new();
        for (l, pair) in widths.windows(2).enumerate() {
            let scale = 1.0 / (pair[0] as f32).sqrt();
            let w = (0..pair[0] * pair[1])
                .map(|i| scale * ((i as f32 * 0.37 + l as f32).sin()))
                .collect();
            let b = (0..pair[1]).map(|i| 0.1 * (i as f32).cos()).collect();
            out.push((format!("layer{l}.weight"), vec![pair[0], pair[1]], w));
            out.push((format!("layer{l}.bias"), vec![pair[1]], b));
        }
        out
    }

    /// The network written out as plain loops in f64, row by row.
    fn reference_forward(meta: &ModelMetadata, w: &[NamedTensor], x: &[f64]) -> (f64, f64) {
        let norm = &meta.normalisation;
        let mut h: Vec<f64> = x
            .iter()
            .enumerate()
            .map(|(j, v)| (v - norm.mean[j]) / norm.std[j])
            .collect();
        let layers = w.len() / 2;
        for l in 0..layers {
            let (wt, b) = (&w[2 * l], &w[2 * l + 1]);
            let (fan_in, fan_out) = (wt.1[0], wt.1[1]);
            let mut next: Vec<f64> = b.2.iter().map(|&v| f64::from(v)).collect();
            for (i, hi) in h.iter().enumerate().take(fan_in) {
                for (o, n) in next.iter_mut().enumerate() {
                    *n += hi * f64::from(wt.2[i * fan_out + o]);
                }
            }
            if l + 1 < layers {
                next.iter_mut().for_each(|v| *v /= 1.0 + (-*v).exp());
            }
            h = next;
        }
        (
            softplus(h[0]) + COEFFICIENT_FLOOR,
            softplus(h[1]) + COEFFICIENT_FLOOR,
        )
    }

    #[test]
    fn forward_matches_the_network_written_as_loops() {
        let inputs = 5;
        let meta = metadata(inputs);
        let w = weights(inputs);
        let model = NeuralModel::from_weights(meta.clone(), w.clone(), Path::new("t")).expect("ok");
        // More rows than one GEMM block, so the block seams are crossed.
        let rows = ROWS_PER_BLOCK + 37;
        let data: Vec<f64> = (0..rows * inputs)
            .map(|i| (i as f64 * 0.013).sin())
            .collect();
        let (k, c) = model.forward(&data, rows).expect("forward");
        for r in [0, 1, ROWS_PER_BLOCK - 1, ROWS_PER_BLOCK, rows - 1] {
            let (k_ref, c_ref) = reference_forward(&meta, &w, &data[r * inputs..(r + 1) * inputs]);
            assert!(
                (k[r] - k_ref).abs() <= 1e-4 * k_ref,
                "row {r}: {} vs {k_ref}",
                k[r]
            );
            assert!(
                (c[r] - c_ref).abs() <= 1e-4 * c_ref,
                "row {r}: {} vs {c_ref}",
                c[r]
            );
        }
    }

    #[test]
    fn bytes_round_trip_to_the_same_model() {
        let model =
            NeuralModel::from_weights(metadata(3), weights(3), Path::new("t")).expect("model");
        let back = NeuralModel::from_bytes(&model.to_bytes().expect("bytes"), Path::new("t"))
            .expect("reads back");
        assert_eq!(back.model_id(), model.model_id());
        assert_eq!(back.metadata(), model.metadata());
        let data = [0.5, -1.0, 2.0, 0.0, 0.1, 0.2];
        assert_eq!(
            back.forward(&data, 2).expect("f"),
            model.forward(&data, 2).expect("f")
        );
    }

    #[test]
    fn misshapen_or_non_finite_weights_are_a_corrupted_file() {
        let mut w = weights(3);
        w[2].1 = vec![128, 127];
        let err = NeuralModel::from_weights(metadata(3), w, Path::new("m.safetensors"))
            .expect_err("misshapen");
        assert!(matches!(err, ModelError::Corrupt { .. }), "{err}");
        let mut w = weights(3);
        w[5].2[3] = f32::NAN;
        let err =
            NeuralModel::from_weights(metadata(3), w, Path::new("m.safetensors")).expect_err("nan");
        assert!(
            err.to_string()
                .contains("layer2.bias entry 3 is not finite"),
            "{err}"
        );
    }

    #[test]
    fn features_named_otherwise_are_refused() {
        let model =
            NeuralModel::from_weights(metadata(2), weights(2), Path::new("t")).expect("model");
        let err = model
            .coefficients_for(&["f0".into(), "g".into()], &[0.0, 0.0], 1)
            .expect_err("names differ");
        assert!(matches!(err, ModelError::FeatureNames { .. }), "{err}");
        let err = model.forward(&[0.0; 3], 2).expect_err("shape");
        assert!(matches!(err, ModelError::FeatureShape { .. }), "{err}");
    }

    #[test]
    fn normalisation_measures_column_moments() {
        let a = [1.0, 10.0, 3.0, 10.0];
        let b = [5.0, 10.0];
        let n = Normalisation::measure(2, [&a[..], &b[..]]);
        assert!((n.mean[0] - 3.0).abs() < 1e-12);
        assert!((n.std[0] - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(n.std[1], super::super::mlp::MIN_FEATURE_STD);
    }

    #[test]
    fn softplus_is_stable_at_both_ends() {
        assert_eq!(softplus(800.0), 800.0);
        assert!(softplus(-800.0) >= 0.0 && softplus(-800.0) < 1e-300);
        assert!((softplus(0.0) - std::f64::consts::LN_2).abs() < 1e-15);
    }
}
