//! The mesh-native message-passing GNN baseline: node states start from an MLP of the
//! Euclidean inputs; each of `message_rounds` rounds sends along every mesh edge (both
//! directions) a message `m_ij = φ([h_i, h_j, (x_j − x_i)/ℓ, |x_j − x_i|/ℓ])`, averages
//! the messages arriving at each node, and updates `h_i ← h_i + ψ([h_i, mean_j m_ij])`;
//! a decoder reads V from the final state. `ℓ` is the mean training edge length. The
//! message's first layer is applied part by part: `h_i` and `h_j` are multiplied once per
//! node and gathered to the edges, which is the same affine map at about a third of the
//! edge work.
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
        let width = h.dim(1)?;
        for (message, update) in &self.rounds {
            // The message's first layer reads [h_i, h_j, edge]: multiplied per node and
            // then gathered to the edges (about six per node), not per edge.
            let to = h.matmul(&message.first_weight_rows(0, width)?)?;
            let from = h.matmul(&message.first_weight_rows(width, width)?)?;
            let edge = graph
                .geometry
                .matmul(&message.first_weight_rows(2 * width, EDGE_INPUTS)?)?;
            let product =
                ((to.index_select(&graph.dst, 0)? + from.index_select(&graph.src, 0)?)? + edge)?;
            let m = message.forward_from_product(&product)?;
            let summed = h.zeros_like()?.index_add(&graph.dst, &m, 0)?;
            let mean = summed.broadcast_mul(&graph.inv_degree)?;
            h = (&h + update.forward(&Tensor::cat(&[&h, &mean], 1)?)?)?;
        }
        self.decoder.forward(&h)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::super::{Graph, Prepared};
    use super::*;
    use crate::mesh::Mesh;

    /// A 4 × 4-node grid of unit squares, each split along a diagonal.
    fn grid() -> Mesh {
        let n = 4;
        let nodes = (0..n * n)
            .map(|i| [(i % n) as f64, (i / n) as f64])
            .collect();
        let mut triangles = Vec::new();
        for y in 0..n - 1 {
            for x in 0..n - 1 {
                let a = (y * n + x) as u32;
                triangles.push([a, a + 1, a + 1 + n as u32]);
                triangles.push([a, a + 1 + n as u32, a + n as u32]);
            }
        }
        Mesh::from_triangles(nodes, triangles).expect("mesh")
    }

    #[test]
    fn the_split_message_layer_is_the_layer_over_the_concatenated_inputs() {
        let mesh = grid();
        let count = mesh.node_count();
        let config = BaselineConfig {
            hidden_width: 12,
            message_rounds: 2,
            ..BaselineConfig::default()
        };
        let mut params = Params::init(7);
        let gnn = MeshGnn::build(&mut params, &config, 5).expect("gnn");
        let cpu = &Device::Cpu;
        let values: Vec<f32> = (0..count * 5).map(|i| (i as f32 * 0.37).sin()).collect();
        let zeros = Tensor::zeros(count, candle_core::DType::F32, cpu).expect("zeros");
        let input = Prepared {
            nodes: Tensor::from_vec(values, (count, 5), cpu).expect("nodes"),
            branch: None,
            graph: Some(Graph::of(&mesh, 0.8).expect("graph")),
            mass: zeros.clone(),
            target: zeros.clone(),
            anchor: zeros,
            anchor_mass: 1.0,
            target_norm: 1.0,
        };
        let got = gnn.forward(&input).expect("split");
        // The message MLP applied to the concatenated [h_i, h_j, edge] rows.
        let graph = input.graph.as_ref().expect("graph");
        let mut h = gnn.encoder.forward(&input.nodes).expect("encode");
        for (message, update) in &gnn.rounds {
            let to = h.index_select(&graph.dst, 0).expect("to");
            let from = h.index_select(&graph.src, 0).expect("from");
            let rows = Tensor::cat(&[&to, &from, &graph.geometry], 1).expect("cat");
            let m = message.forward(&rows).expect("message");
            let mean = h
                .zeros_like()
                .and_then(|z| z.index_add(&graph.dst, &m, 0))
                .and_then(|s| s.broadcast_mul(&graph.inv_degree))
                .expect("mean");
            let cat = Tensor::cat(&[&h, &mean], 1).expect("cat");
            h = (&h + update.forward(&cat).expect("update")).expect("residual");
        }
        let want = gnn.decoder.forward(&h).expect("decode");
        let (got, want) = (
            got.flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .expect("got"),
            want.flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .expect("want"),
        );
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "the reference is all zeros");
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!((g - w).abs() <= 1e-5 * scale, "node {i}: {g} vs {w}");
        }
    }
}
