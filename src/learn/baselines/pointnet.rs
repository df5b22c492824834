//! The PointNet-style baseline: a shared per-point MLP lifts every node's Euclidean
//! inputs to a feature vector, a max-pool over all nodes gives one global descriptor of
//! the geometry and goal, and a per-point head reads `[point feature, global feature]`
//! to V. The mesh connectivity is not used: the nodes are an unordered point set.
//!
//! Takes a [`Prepared`] sample (Euclidean rows); hands on one value per node.

use candle_core::Tensor;

use super::layers::{widths, Mlp, Params};
use super::{BaselineConfig, Prepared};
use crate::learn::LearnError;

/// The shared point MLP and the head.
#[derive(Debug, Clone)]
pub(crate) struct PointNet {
    point: Mlp,
    head: Mlp,
}

impl PointNet {
    pub(crate) fn build(
        params: &mut Params,
        config: &BaselineConfig,
        inputs: usize,
    ) -> Result<Self, LearnError> {
        let h = config.hidden_width;
        let layers = config.hidden_layers.div_ceil(2).max(1);
        let point = params.mlp("point", &widths(inputs, h, layers, h))?;
        let head = params.mlp("head", &widths(2 * h, h, layers, 1))?;
        Ok(Self { point, head })
    }

    pub(crate) fn forward(&self, input: &Prepared) -> candle_core::Result<Tensor> {
        let h = self.point.forward(&input.nodes)?.silu()?; // N × H
        let global = h.max_keepdim(0)?.broadcast_as(h.shape())?; // N × H
        self.head.forward(&Tensor::cat(&[&h, &global], 1)?)
    }
}
