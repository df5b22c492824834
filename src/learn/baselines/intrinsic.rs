//! The `intrinsic` baseline (the paper's Intrinsic row): the same intrinsic features as
//! Neural-NF, mapped to V directly by a pointwise MLP, with no PDE solve.
//!
//! Takes the standardised feature rows of a [`Prepared`] sample; hands on one value per
//! node. It sees exactly what Q_θ sees, so the gap between this row and Neural-NF is the
//! worth of the solve.

use candle_core::Tensor;

use super::layers::{widths, Mlp, Params};
use super::{BaselineConfig, Prepared};
use crate::learn::LearnError;

/// A pointwise MLP from features to V.
#[derive(Debug, Clone)]
pub(crate) struct IntrinsicNet {
    mlp: Mlp,
}

impl IntrinsicNet {
    pub(crate) fn build(
        params: &mut Params,
        config: &BaselineConfig,
        inputs: usize,
    ) -> Result<Self, LearnError> {
        let w = widths(inputs, config.hidden_width, config.hidden_layers, 1);
        Ok(Self {
            mlp: params.mlp("mlp", &w)?,
        })
    }

    pub(crate) fn forward(&self, input: &Prepared) -> candle_core::Result<Tensor> {
        self.mlp.forward(&input.nodes)
    }
}
