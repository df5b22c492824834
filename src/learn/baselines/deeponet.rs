//! The DeepONet baseline: a branch net encodes the problem (the goal and the signed
//! distance to the walls on a fixed world-frame grid), a trunk net encodes the query
//! point (its coordinates and wall distance), and V is their dot product plus a bias,
//! `V(x) = Σ_j b_j(goal, SDF grid) τ_j(x, y, sdf) / √p + β`.
//!
//! Takes a [`Prepared`] sample with its branch row; hands on one value per node.

use candle_core::{Tensor, Var};

use super::layers::{widths, Mlp, Params};
use super::{BaselineConfig, Prepared};
use crate::learn::LearnError;

/// Trunk inputs: the first three Euclidean columns, `x_m, y_m, sdf_m`.
const TRUNK_INPUTS: usize = 3;

/// Branch and trunk MLPs and the output bias.
#[derive(Debug, Clone)]
pub(crate) struct DeepOnet {
    branch: Mlp,
    trunk: Mlp,
    bias: Var,
    latent: usize,
}

impl DeepOnet {
    pub(crate) fn build(
        params: &mut Params,
        config: &BaselineConfig,
        branch_inputs: usize,
    ) -> Result<Self, LearnError> {
        let p = config.latent_width;
        // Both factors start at full scale: a product of two small outputs would have a
        // small gradient in each, and the 1/√p keeps the product O(1).
        let branch = params.mlp_with_gain(
            "branch",
            &widths(branch_inputs, config.hidden_width, config.hidden_layers, p),
            0.5,
        )?;
        let trunk = params.mlp_with_gain(
            "trunk",
            &widths(TRUNK_INPUTS, config.hidden_width, config.hidden_layers, p),
            0.5,
        )?;
        let bias = params.zeros("bias", &[1])?;
        Ok(Self {
            branch,
            trunk,
            bias,
            latent: p,
        })
    }

    pub(crate) fn forward(&self, input: &Prepared) -> candle_core::Result<Tensor> {
        let branch_row = input
            .branch
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("the DeepONet needs the branch input".into()))?;
        let b = self.branch.forward(branch_row)?; // 1 × p
        let t = self
            .trunk
            .forward(&input.nodes.narrow(1, 0, TRUNK_INPUTS)?)?; // N × p
        t.matmul(&b.t()?)?
            .affine(1.0 / (self.latent as f64).sqrt(), 0.0)?
            .broadcast_add(self.bias.as_tensor())
    }
}
