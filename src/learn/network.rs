//! The coefficient network Q_θ for training: the paper's pointwise MLP (see
//! [`crate::model::neural`] for the architecture and the file format) with candle
//! [`Var`] weights, so that autograd can differentiate the loss through it.
//!
//! Takes a row-major `N × F` feature matrix; hands on nodal `k, c > 0` as tensors (for
//! the backward pass) and, once trained, a [`NeuralModel`] that the planner evaluates
//! without candle ([`CoefficientNet::to_model`]).

use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};

use super::LearnError;
use crate::model::neural::layer_widths;
use crate::model::{
    ModelError, ModelMetadata, NamedTensor, NeuralModel, Normalisation, COEFFICIENT_FLOOR,
};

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
        let widths = layer_widths(inputs);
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
            return Err(ModelError::FeatureShape {
                expected_cols: cols,
                rows,
                len: data.len(),
            }
            .into());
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
                h = h.silu().map_err(tensor_error)?;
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

    /// The trained network as the planner's model: its weights (rounded to f32, as
    /// files store them) and standardisation with `metadata`.
    pub fn to_model(&self, metadata: ModelMetadata) -> Result<NeuralModel, LearnError> {
        let metadata = ModelMetadata {
            normalisation: self.normalisation.clone(),
            ..metadata
        };
        Ok(NeuralModel::from_weights(
            metadata,
            self.named_weights()?,
            Path::new("(trained network)"),
        )?)
    }

    /// A trainable copy of `model`'s network (to resume or fine-tune it).
    pub fn from_model(model: &NeuralModel, dtype: DType) -> Result<Self, LearnError> {
        let widen = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
        let weights = model
            .weights()
            .chunks_exact(2)
            .map(|pair| (widen(&pair[0].2), pair[0].1.clone(), widen(&pair[1].2)))
            .collect();
        Self::from_parts(model.metadata().normalisation.clone(), weights, dtype)
    }

    /// Weight tensors as `(name, shape, f32 values)`, in file order.
    pub(crate) fn named_weights(&self) -> Result<Vec<NamedTensor>, LearnError> {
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
    fn the_planner_model_computes_what_the_trained_net_computes() {
        let net = net(4, DType::F32);
        let mut weights = net.vars();
        // Move the head off its unit initialisation so the comparison sees every layer.
        let bias = weights.pop().expect("bias");
        bias.set(&Tensor::new(&[0.7f32, -1.3], &Device::Cpu).expect("t"))
            .expect("set");
        let data: Vec<f64> = (0..4 * 300)
            .map(|i| (i as f64 * 0.71).cos() * 2.0)
            .collect();
        let (k_net, c_net) = net.coefficients(&data, 300).expect("net");
        let model = net.to_model(metadata(4)).expect("model");
        let (k, c) = model.forward(&data, 300).expect("model");
        for (a, b) in k.iter().zip(&k_net).chain(c.iter().zip(&c_net)) {
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} vs {b}");
        }
        let back = CoefficientNet::from_model(&model, DType::F32).expect("back");
        assert_eq!(back.coefficients(&data, 300).expect("back"), (k_net, c_net));
    }

    fn metadata(inputs: usize) -> ModelMetadata {
        ModelMetadata {
            format: String::new(),
            name: "t".into(),
            features: (0..inputs).map(|i| format!("f{i}")).collect(),
            variant: crate::fem::Variant::Diagonal,
            objective: crate::targets::Objective::Eikonal,
            training_data: "none".into(),
            steps: 0,
            git_revision: "unknown".into(),
            normalisation: Normalisation::identity(inputs),
            hidden_width: 0,
            hidden_layers: 0,
            coefficient_floor: 0.0,
            command: String::new(),
        }
    }

    #[test]
    fn parameter_count_matches_the_paper_architecture() {
        let net = net(11, DType::F32);
        let expected = (11 * 128 + 128) + 3 * (128 * 128 + 128) + (128 * 2 + 2);
        assert_eq!(net.parameter_count(), expected);
    }
}
