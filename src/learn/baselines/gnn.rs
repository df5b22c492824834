//! The mesh-native message-passing GNN baseline: node states start from an MLP of the
//! Euclidean inputs; each of `message_rounds` rounds sends along every mesh edge (both
//! directions) a message `m_ij = φ([h_i, h_j, (x_j − x_i)/ℓ, |x_j − x_i|/ℓ])`, averages
//! the messages arriving at each node, and updates `h_i ← h_i + ψ([h_i, mean_j m_ij])`;
//! a decoder reads V from the final state. `ℓ` is the mean training edge length.
//!
//! Takes a [`Prepared`] sample with its [`Graph`](super::Graph); hands on one value per
//! node. Every operation is per node or per edge with a mean over incoming edges, so the
//! network is equivariant to a renumbering of the nodes.

use candle_core::Tensor;

use super::layers::{widths, Mlp, Params};
use super::{BaselineConfig, Prepared};
use crate::learn::LearnError;

/// Edge geometry columns: `dx/ℓ, dy/ℓ, |d|/ℓ`.
pub(crate) const EDGE_INPUTS: usize = 3;

/// Encoder, per-round message and update MLPs, decoder.
#[derive(Debug, Clone)]
pub(crate) struct MeshGnn {
    encoder: Mlp,
    rounds: Vec<(Mlp, Mlp)>,
    decoder: Mlp,
}

impl MeshGnn {
    pub(crate) fn build(
        params: &mut Params,
        config: &BaselineConfig,
        inputs: usize,
    ) -> Result<Self, LearnError> {
        let h = config.hidden_width;
        let encoder = params.mlp("encoder", &widths(inputs, h, 1, h))?;
        let rounds = (0..config.message_rounds)
            .map(|r| {
                Ok((
                    params.mlp(
                        &format!("message{r}"),
                        &widths(2 * h + EDGE_INPUTS, h, 1, h),
                    )?,
                    params.mlp(&format!("update{r}"), &widths(2 * h, h, 1, h))?,
                ))
            })
            .collect::<Result<Vec<_>, LearnError>>()?;
        let decoder = params.mlp("decoder", &widths(h, h, 1, 1))?;
        Ok(Self {
            encoder,
            rounds,
            decoder,
        })
    }

    pub(crate) fn forward(&self, input: &Prepared) -> candle_core::Result<Tensor> {
        let graph = input
            .graph
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("the GNN needs the mesh graph".into()))?;
        let mut h = self.encoder.forward(&input.nodes)?;
        for (message, update) in &self.rounds {
            let to = h.index_select(&graph.dst, 0)?;
            let from = h.index_select(&graph.src, 0)?;
            let m = message.forward(&Tensor::cat(&[&to, &from, &graph.geometry], 1)?)?;
            let summed = h.zeros_like()?.index_add(&graph.dst, &m, 0)?;
            let mean = summed.broadcast_mul(&graph.inv_degree)?;
            h = (&h + update.forward(&Tensor::cat(&[&h, &mean], 1)?)?)?;
        }
        self.decoder.forward(&h)
    }
}
