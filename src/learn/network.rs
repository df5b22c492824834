//! The coefficient network Q_θ for training: the paper's pointwise MLP (see
//! [`crate::model::neural`] for the architecture and the file format), twice.
//! [`TrainingNet`] is what `train` steps: the fused forward and hand-derived backward of
//! [`crate::model::mlp`] on reused buffers, f32 for training and f64 for gradient checks.
//! [`CoefficientNet`] holds the same network as candle [`Var`]s, so that autograd can
//! differentiate through it: the reference the fused path is tested against, and the
//! public handle of tests and benchmarks.
//!
//! Takes a row-major `N × F` feature matrix; hands on nodal `k, c > 0` and, once
//! trained, a [`NeuralModel`] that the planner evaluates ([`TrainingNet::to_model`],
//! [`CoefficientNet::to_model`]). Both start from the same seeded initialisation.

use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};

use super::LearnError;
use crate::model::mlp::{Layer, Mlp, Real};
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

/// `(weight values [in, out] row-major, weight shape, bias values)` per layer.
type LayerParts = Vec<(Vec<f64>, Vec<usize>, Vec<f64>)>;

/// Fresh weights for `inputs` features: hidden weights uniform in ±√(6/fan_in)·½
/// (He-uniform, halved), output weights 100× smaller and head biases set so that the
/// untrained net gives `k = c = 1` everywhere; seeded.
fn initial_weights(inputs: usize, seed: u64) -> LayerParts {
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
    weights
}

/// The layers of a model file's network, widened to f64.
fn model_parts(model: &NeuralModel) -> LayerParts {
    let widen = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
    model
        .weights()
        .chunks_exact(2)
        .map(|pair| (widen(&pair[0].2), pair[0].1.clone(), widen(&pair[1].2)))
        .collect()
}

/// Weight tensors as `(name, shape, f32 values)`, in file order, from flat f64 values.
fn name_tensors(tensors: impl IntoIterator<Item = (Vec<usize>, Vec<f64>)>) -> Vec<NamedTensor> {
    tensors
        .into_iter()
        .enumerate()
        .map(|(i, (shape, values))| {
            let kind = if i % 2 == 0 { "weight" } else { "bias" };
            (
                format!("layer{}.{kind}", i / 2),
                shape,
                values.iter().map(|&v| v as f32).collect(),
            )
        })
        .collect()
}

/// The model-file form of a trained network's weights with `metadata` (whose
/// normalisation is replaced by `normalisation`).
fn planner_model(
    normalisation: &Normalisation,
    metadata: ModelMetadata,
    weights: Vec<NamedTensor>,
) -> Result<NeuralModel, LearnError> {
    let metadata = ModelMetadata {
        normalisation: normalisation.clone(),
        ..metadata
    };
    Ok(NeuralModel::from_weights(
        metadata,
        weights,
        Path::new("(trained network)"),
    )?)
}

/// The coefficient network on the fused path (module docs): plain parameter buffers in
/// `T`, evaluated and differentiated by [`Mlp`].
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingNet<T> {
    mlp: Mlp<T>,
    normalisation: Normalisation,
}

impl<T: Real> TrainingNet<T> {
    /// A freshly initialised net, the same as [`CoefficientNet::new`] with `seed` gives.
    pub fn new(normalisation: Normalisation, seed: u64) -> Result<Self, LearnError> {
        let weights = initial_weights(normalisation.mean.len(), seed);
        Self::from_parts(normalisation, weights)
    }

    fn from_parts(normalisation: Normalisation, weights: LayerParts) -> Result<Self, LearnError> {
        let layers = weights
            .into_iter()
            .map(|(w, shape, b)| Layer {
                fan_in: shape.first().copied().unwrap_or(0),
                fan_out: shape.get(1).copied().unwrap_or(0),
                weight: w.into_iter().map(T::of).collect(),
                bias: b.into_iter().map(T::of).collect(),
            })
            .collect();
        let mlp = Mlp::new(layers)?;
        if mlp.inputs() != normalisation.mean.len() {
            return Err(LearnError::Tensor(format!(
                "a network of {} inputs with a standardisation of {}",
                mlp.inputs(),
                normalisation.mean.len()
            )));
        }
        Ok(Self { mlp, normalisation })
    }

    /// The weights of a candle net, rounded to `T`.
    pub fn from_net(net: &CoefficientNet) -> Result<Self, LearnError> {
        Self::from_parts(net.normalisation.clone(), net.parts()?)
    }

    /// A trainable copy of `model`'s network (to resume or fine-tune it).
    pub fn from_model(model: &NeuralModel) -> Result<Self, LearnError> {
        Self::from_parts(model.metadata().normalisation.clone(), model_parts(model))
    }

    /// Number of input features.
    pub fn inputs(&self) -> usize {
        self.mlp.inputs()
    }

    /// The input standardisation.
    pub fn normalisation(&self) -> &Normalisation {
        &self.normalisation
    }

    /// The network.
    pub fn mlp(&self) -> &Mlp<T> {
        &self.mlp
    }

    /// The network, mutably (for the optimiser).
    pub(crate) fn mlp_mut(&mut self) -> &mut Mlp<T> {
        &mut self.mlp
    }

    /// The trained network as the planner's model (weights rounded to f32).
    pub fn to_model(&self, metadata: ModelMetadata) -> Result<NeuralModel, LearnError> {
        planner_model(&self.normalisation, metadata, self.named_weights())
    }

    /// Weight tensors as `(name, shape, f32 values)`, in file order.
    pub(crate) fn named_weights(&self) -> Vec<NamedTensor> {
        name_tensors(
            self.mlp.parameter_shapes().into_iter().zip(
                self.mlp
                    .parameters()
                    .map(|p| p.iter().map(|v| v.wide()).collect()),
            ),
        )
    }
}

pub(crate) fn tensor_error(e: candle_core::Error) -> LearnError {
    LearnError::Tensor(e.to_string().replace('\n', " "))
}

impl CoefficientNet {
    /// A freshly initialised net for `normalisation.mean.len()` features (see
    /// [`initial_weights`]); seeded.
    pub fn new(normalisation: Normalisation, seed: u64, dtype: DType) -> Result<Self, LearnError> {
        let weights = initial_weights(normalisation.mean.len(), seed);
        Self::from_parts(normalisation, weights, dtype)
    }

    fn from_parts(
        normalisation: Normalisation,
        weights: LayerParts,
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
        planner_model(&self.normalisation, metadata, self.named_weights()?)
    }

    /// A trainable copy of `model`'s network (to resume or fine-tune it).
    pub fn from_model(model: &NeuralModel, dtype: DType) -> Result<Self, LearnError> {
        Self::from_parts(
            model.metadata().normalisation.clone(),
            model_parts(model),
            dtype,
        )
    }

    /// The element type of the weights.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Each layer's weights, widened to f64.
    fn parts(&self) -> Result<LayerParts, LearnError> {
        let values = |v: &Var| {
            v.as_tensor()
                .flatten_all()
                .and_then(|t| t.to_dtype(DType::F64))
                .and_then(|t| t.to_vec1::<f64>())
                .map_err(tensor_error)
        };
        self.layers
            .iter()
            .map(|(w, b)| Ok((values(w)?, w.as_tensor().dims().to_vec(), values(b)?)))
            .collect()
    }

    /// Weight tensors as `(name, shape, f32 values)`, in file order.
    pub(crate) fn named_weights(&self) -> Result<Vec<NamedTensor>, LearnError> {
        Ok(name_tensors(self.parts()?.into_iter().flat_map(
            |(w, shape, b)| {
                let bias_shape = vec![b.len()];
                [(shape, w), (bias_shape, b)]
            },
        )))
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
            temperature_m: 1.0,
            objective: crate::targets::Objective::Eikonal,
            training_data: "none".into(),
            steps: 0,
            git_revision: "unknown".into(),
            normalisation: Normalisation::identity(inputs),
            hidden_width: 0,
            hidden_layers: 0,
            coefficient_floor: 0.0,
            loss: String::new(),
            schedule: String::new(),
            command: String::new(),
        }
    }

    /// A net with every layer moved off its initialisation (head biases, scaled output
    /// weights), so that comparisons see every layer and both heads vary.
    fn varied_net(inputs: usize, dtype: DType) -> CoefficientNet {
        let net = net(inputs, dtype);
        let vars = net.vars();
        let w = &vars[vars.len() - 2];
        w.set(&w.as_tensor().affine(1000.0, 0.0).expect("scale"))
            .expect("set");
        let b = &vars[vars.len() - 1];
        let head = Tensor::new(&[0.7f64, -1.3], &Device::Cpu)
            .and_then(|t| t.to_dtype(dtype))
            .expect("t");
        b.set(&head).expect("set");
        net
    }

    fn random_features(inputs: usize, rows: usize) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
        (0..inputs * rows)
            .map(|_| rng.random_range(-3.0..3.0))
            .collect()
    }

    fn fused_forward<T: Real>(
        net: &TrainingNet<T>,
        data: &[f64],
        rows: usize,
    ) -> (Vec<f64>, Vec<f64>) {
        let mut ws = crate::model::mlp::MlpWorkspace::new();
        net.mlp()
            .forward(
                net.normalisation(),
                data,
                rows,
                &mut ws,
                faer::Par::rayon(0),
            )
            .expect("forward");
        (ws.k().to_vec(), ws.c().to_vec())
    }

    #[test]
    fn fused_forward_equals_the_candle_forward_to_rounding() {
        let rows = 700;
        let data = random_features(11, rows);
        for (dtype, tol) in [(DType::F32, 2e-5), (DType::F64, 1e-12)] {
            let candle = varied_net(11, dtype);
            let (k_ref, c_ref) = candle.coefficients(&data, rows).expect("candle");
            let spread = k_ref.iter().cloned().fold(0.0, f64::max)
                / k_ref.iter().cloned().fold(f64::MAX, f64::min);
            assert!(spread > 1.5, "k too uniform to compare: {spread}");
            let (k, c) = if dtype == DType::F32 {
                fused_forward(
                    &TrainingNet::<f32>::from_net(&candle).expect("net"),
                    &data,
                    rows,
                )
            } else {
                fused_forward(
                    &TrainingNet::<f64>::from_net(&candle).expect("net"),
                    &data,
                    rows,
                )
            };
            for (a, b) in k.iter().zip(&k_ref).chain(c.iter().zip(&c_ref)) {
                assert!(
                    (a - b).abs() <= tol * b.abs().max(1.0),
                    "{dtype:?}: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn fused_net_and_its_planner_model_compute_the_same() {
        let rows = 300;
        let data = random_features(11, rows);
        let fused = TrainingNet::<f32>::from_net(&varied_net(11, DType::F32)).expect("net");
        let model = fused.to_model(metadata(11)).expect("model");
        assert_eq!(
            model.forward(&data, rows).expect("model"),
            fused_forward(&fused, &data, rows)
        );
        assert_eq!(TrainingNet::<f32>::from_model(&model).expect("back"), fused);
    }

    #[test]
    fn fused_backward_equals_candle_autograd() {
        let rows = 257;
        let data = random_features(11, rows);
        let candle = varied_net(11, DType::F64);
        let bar: Vec<f64> = (0..2 * rows).map(|i| ((i as f64) * 0.31).sin()).collect();
        let out = candle
            .forward(&candle.input_tensor(&data, rows).expect("x"))
            .expect("forward");
        let bar_t = Tensor::from_vec(bar.clone(), (rows, 2), &Device::Cpu).expect("bar");
        let grads = out
            .mul(&bar_t)
            .and_then(|t| t.sum_all())
            .and_then(|t| t.backward())
            .expect("backward");
        let fused = TrainingNet::<f64>::from_net(&candle).expect("net");
        let mut ws = crate::model::mlp::MlpWorkspace::new();
        let par = faer::Par::rayon(0);
        fused
            .mlp()
            .forward(fused.normalisation(), &data, rows, &mut ws, par)
            .expect("forward");
        let bar_k: Vec<f64> = bar.iter().step_by(2).copied().collect();
        let bar_c: Vec<f64> = bar.iter().skip(1).step_by(2).copied().collect();
        let mut g = fused.mlp().zeros_like();
        fused
            .mlp()
            .backward(&mut ws, &bar_k, &bar_c, &mut g, par)
            .expect("backward");
        for (i, (var, ours)) in candle.vars().iter().zip(g.parameters()).enumerate() {
            let theirs = grads
                .get(var.as_tensor())
                .expect("grad")
                .flatten_all()
                .and_then(|t| t.to_vec1::<f64>())
                .expect("values");
            let scale = theirs.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 0.0, "tensor {i}: zero gradient");
            for (a, b) in ours.iter().zip(&theirs) {
                assert!((a - b).abs() <= 1e-10 * scale, "tensor {i}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn parameter_count_matches_the_paper_architecture() {
        let net = net(11, DType::F32);
        let expected = (11 * 128 + 128) + 3 * (128 * 128 + 128) + (128 * 2 + 2);
        assert_eq!(net.parameter_count(), expected);
    }
}
