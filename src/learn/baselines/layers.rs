//! Building blocks of the direct predictors: named parameters and MLPs.
//!
//! Takes a parameter source (a seeded initialiser or the tensors read from a model file)
//! and hands on [`Linear`] layers and [`Mlp`]s whose weights are candle [`Var`]s, each
//! registered under a stable name in a [`Params`] list, so that the same construction
//! code both initialises a fresh network and rebuilds a saved one (names and shapes
//! cannot drift between the two).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};

use super::super::network::tensor_error;
use super::super::LearnError;
use crate::model::NamedTensor;

/// Where the values of new parameters come from.
pub(crate) enum Source {
    /// Fresh weights: uniform in ±gain·√(6/fan_in) (He-uniform), zero biases.
    Init(Box<rand_chacha::ChaCha8Rng>),
    /// Tensors read from a file, by name: `(shape, values)`.
    Loaded(HashMap<String, (Vec<usize>, Vec<f32>)>),
}

/// The named trainable variables of one network, in creation (file) order.
pub(crate) struct Params {
    source: Source,
    named: Vec<(String, Var)>,
}

impl Params {
    /// A seeded initialiser.
    pub(crate) fn init(seed: u64) -> Self {
        Self {
            source: Source::Init(Box::new(rand_chacha::ChaCha8Rng::seed_from_u64(seed))),
            named: Vec::new(),
        }
    }

    /// Parameters read back from `tensors`.
    pub(crate) fn loaded(tensors: HashMap<String, (Vec<usize>, Vec<f32>)>) -> Self {
        Self {
            source: Source::Loaded(tensors),
            named: Vec::new(),
        }
    }

    /// A new F32 variable `name` of `shape`; fresh ones are uniform in ±`bound`.
    fn var(&mut self, name: String, shape: &[usize], bound: f64) -> Result<Var, LearnError> {
        let count: usize = shape.iter().product();
        let values: Vec<f32> = match &mut self.source {
            Source::Init(rng) => (0..count)
                .map(|_| {
                    if bound > 0.0 {
                        rng.random_range(-bound..bound) as f32
                    } else {
                        0.0
                    }
                })
                .collect(),
            Source::Loaded(map) => {
                let (got, values) = map.remove(&name).ok_or_else(|| {
                    LearnError::Model(format!("tensor {name} is missing from the model file"))
                })?;
                if got != shape {
                    return Err(LearnError::Model(format!(
                        "tensor {name} has shape {got:?}, expected {shape:?}"
                    )));
                }
                if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
                    return Err(LearnError::Model(format!(
                        "tensor {name} entry {bad} is not finite"
                    )));
                }
                values
            }
        };
        let tensor = Tensor::from_vec(values, shape, &Device::Cpu).map_err(tensor_error)?;
        let var = Var::from_tensor(&tensor).map_err(tensor_error)?;
        self.named.push((name, var.clone()));
        Ok(var)
    }

    /// A new variable `name` of `shape`, zero when fresh.
    pub(crate) fn zeros(&mut self, name: &str, shape: &[usize]) -> Result<Var, LearnError> {
        self.var(name.to_string(), shape, 0.0)
    }

    /// A dense layer `name` from `fan_in` to `fan_out`; `gain` scales the initial weights.
    pub(crate) fn linear(
        &mut self,
        name: &str,
        fan_in: usize,
        fan_out: usize,
        gain: f64,
    ) -> Result<Linear, LearnError> {
        let bound = gain * (6.0 / fan_in.max(1) as f64).sqrt();
        let weight = self.var(format!("{name}.weight"), &[fan_in, fan_out], bound)?;
        let bias = self.var(format!("{name}.bias"), &[fan_out], 0.0)?;
        Ok(Linear { weight, bias })
    }

    /// An MLP `name` through `widths` (input, hidden…, output), SiLU between layers; the
    /// last layer starts 10× smaller so an untrained net outputs near-constant values.
    pub(crate) fn mlp(&mut self, name: &str, widths: &[usize]) -> Result<Mlp, LearnError> {
        self.mlp_with_gain(name, widths, 0.05)
    }

    /// [`Params::mlp`] with the initial gain of the last layer given (hidden layers 0.5).
    pub(crate) fn mlp_with_gain(
        &mut self,
        name: &str,
        widths: &[usize],
        last_gain: f64,
    ) -> Result<Mlp, LearnError> {
        let last = widths.len().saturating_sub(2);
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(l, w)| {
                let gain = if l == last { last_gain } else { 0.5 };
                self.linear(&format!("{name}.{l}"), w[0], w[1], gain)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Mlp { layers })
    }

    /// Fails when a loaded file holds tensors the architecture did not ask for.
    pub(crate) fn finish(self) -> Result<Vec<(String, Var)>, LearnError> {
        if let Source::Loaded(left) = &self.source {
            if let Some(name) = left.keys().min() {
                return Err(LearnError::Model(format!(
                    "the model file has an unexpected tensor {name}"
                )));
            }
        }
        Ok(self.named)
    }
}

/// The named variables as `(name, shape, f32 values)`, for the file.
pub(crate) fn named_tensors(named: &[(String, Var)]) -> Result<Vec<NamedTensor>, LearnError> {
    named
        .iter()
        .map(|(name, var)| {
            let t = var.as_tensor();
            let values = t
                .flatten_all()
                .and_then(|t| t.to_dtype(DType::F32))
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(tensor_error)?;
            Ok((name.clone(), t.dims().to_vec(), values))
        })
        .collect()
}

/// `x W + b`.
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    weight: Var,
    bias: Var,
}

impl Linear {
    pub(crate) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        add_bias(&x.matmul(self.weight.as_tensor())?, &self.bias, None)
    }

    /// `x W + w b` with a weight `w` per row (`N × 1`): the layer applied to rows that
    /// are weighted sums `x = Σ wₖ yₖ` of inputs, equal to `Σ wₖ (yₖ W + b)`.
    pub(crate) fn forward_weighted_bias(
        &self,
        x: &Tensor,
        weight: &Tensor,
    ) -> candle_core::Result<Tensor> {
        add_bias(
            &x.matmul(self.weight.as_tensor())?,
            &self.bias,
            Some(weight),
        )
    }
}

/// `x + w bᵀ`: the bias `b` (`F`) added to every row of `x` (`N × F`), row `i` scaled by
/// `wᵢ` (`w` is `N × 1`; all ones when `None`). Written as a matrix product rather than a
/// broadcast so that the bias's gradient `wᵀ ∂x` is one matrix product too: candle sums a
/// broadcast's gradient over the rows element by element, through its generic strided
/// reduction, and that took 13 % of a GNN training step (`perf`, maze, 12 steps).
fn add_bias(x: &Tensor, bias: &Var, weight: Option<&Tensor>) -> candle_core::Result<Tensor> {
    let bias = bias.as_tensor();
    let row = bias.reshape((1, bias.elem_count()))?;
    let spread = match weight {
        Some(w) => w.matmul(&row)?,
        None => Tensor::ones((x.dim(0)?, 1), x.dtype(), x.device())?.matmul(&row)?,
    };
    x + spread
}

/// Dense layers with SiLU between them (none after the last).
#[derive(Debug, Clone)]
pub(crate) struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    pub(crate) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self.layers.first() {
            None => Ok(x.clone()),
            Some(first) => self.forward_from_product(&x.matmul(first.weight.as_tensor())?),
        }
    }

    /// Rows `start..start + len` of the first layer's weight: the part of `x W` that reads
    /// columns `start..start + len` of `x`. A layer over concatenated inputs `[a, b]` is
    /// `a W_a + b W_b`, so each part can be multiplied where it is cheapest (per node
    /// rather than per edge, say) and the products summed for
    /// [`Mlp::forward_from_product`].
    pub(crate) fn first_weight_rows(
        &self,
        start: usize,
        len: usize,
    ) -> candle_core::Result<Tensor> {
        self.layers
            .first()
            .ok_or_else(|| candle_core::Error::Msg("an MLP without layers".into()))?
            .weight
            .as_tensor()
            .narrow(0, start, len)
    }

    /// The network from its first layer's product `x W` on (the bias, then the rest).
    pub(crate) fn forward_from_product(&self, product: &Tensor) -> candle_core::Result<Tensor> {
        match self.layers.as_slice() {
            [first] => add_bias(product, &first.bias, None),
            _ => {
                let (hidden, last) = self.hidden_from_product(product)?;
                last.forward(&hidden)
            }
        }
    }

    /// The network from its first layer's product `x W` up to the input of its last
    /// layer, and that last layer (which [`Linear::forward`] then applies). The last
    /// layer is affine, so it can be applied after a mean over rows instead of before
    /// it ([`Linear::forward_weighted_bias`]).
    pub(crate) fn hidden_from_product<'a>(
        &'a self,
        product: &Tensor,
    ) -> candle_core::Result<(Tensor, &'a Linear)> {
        let (first, last) = match self.layers.as_slice() {
            [first, .., last] => (first, last),
            _ => {
                return Err(candle_core::Error::Msg(
                    "an MLP needs at least two layers to split off its last".into(),
                ))
            }
        };
        let mut h = add_bias(product, &first.bias, None)?.silu()?;
        for layer in &self.layers[1..self.layers.len() - 1] {
            h = layer.forward(&h)?.silu()?;
        }
        Ok((h, last))
    }
}

/// `[input, width × layers…, output]`.
pub(crate) fn widths(input: usize, width: usize, layers: usize, output: usize) -> Vec<usize> {
    let mut w = vec![input];
    w.extend(std::iter::repeat_n(width, layers));
    w.push(output);
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loaded_parameters_rebuild_the_same_mlp() {
        let mut fresh = Params::init(4);
        let mlp = fresh.mlp("m", &[3, 5, 2]).expect("mlp");
        let named = fresh.finish().expect("named");
        let map = named_tensors(&named)
            .expect("tensors")
            .into_iter()
            .map(|(n, s, v)| (n, (s, v)))
            .collect();
        let mut again = Params::loaded(map);
        let rebuilt = again.mlp("m", &[3, 5, 2]).expect("mlp");
        again.finish().expect("nothing left over");
        let x = Tensor::new(&[[0.3f32, -1.0, 2.0], [1.0, 0.5, -0.2]], &Device::Cpu).expect("x");
        let a = mlp.forward(&x).and_then(|t| t.to_vec2::<f32>()).expect("a");
        let b = rebuilt
            .forward(&x)
            .and_then(|t| t.to_vec2::<f32>())
            .expect("b");
        assert_eq!(a, b);
    }

    #[test]
    fn the_bias_as_a_product_has_the_broadcasts_value_and_gradient() {
        let cpu = &Device::Cpu;
        let x = Tensor::new(&[[0.3f32, -1.0], [1.0, 0.5], [-0.2, 2.0]], cpu).expect("x");
        let w = Tensor::new(&[[1.0f32], [0.0], [0.25]], cpu).expect("w");
        let b = Var::new(&[0.7f32, -1.3], cpu).expect("b");
        // Loss Σ (x + w bᵀ)², against the same through broadcasts.
        let ours = add_bias(&x, &b, Some(&w)).expect("ours");
        let broadcast = x
            .broadcast_add(&w.broadcast_mul(b.as_tensor()).expect("wb"))
            .expect("broadcast");
        assert_eq!(
            ours.to_vec2::<f32>().expect("ours"),
            broadcast.to_vec2::<f32>().expect("broadcast")
        );
        let grad = |t: &Tensor| {
            let grads = t.sqr().and_then(|s| s.sum_all()).and_then(|l| l.backward());
            grads
                .expect("backward")
                .get(&b)
                .expect("grad")
                .to_vec1::<f32>()
        };
        let (got, want) = (grad(&ours).expect("got"), grad(&broadcast).expect("want"));
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g - w).abs() <= 1e-6 * w.abs().max(1.0),
                "{got:?} vs {want:?}"
            );
        }
        // Without weights every row gets the bias once.
        let plain = add_bias(&x, &b, None).expect("plain");
        let want = x.broadcast_add(b.as_tensor()).expect("want");
        assert_eq!(
            plain.to_vec2::<f32>().expect("plain"),
            want.to_vec2::<f32>().expect("want")
        );
    }

    #[test]
    fn a_misshapen_tensor_is_rejected_by_name() {
        let map = HashMap::from([
            ("m.0.weight".to_string(), (vec![3, 4], vec![0.0; 12])),
            ("m.0.bias".to_string(), (vec![5], vec![0.0; 5])),
        ]);
        let err = Params::loaded(map)
            .mlp("m", &[3, 5])
            .expect_err("shape mismatch");
        assert!(err.to_string().contains("m.0.weight"), "{err}");
    }
}
