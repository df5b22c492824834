//! The mesh-native message-passing GNN baseline: node states start from an MLP of the
//! Euclidean inputs; each of `message_rounds` rounds sends along every mesh edge (both
//! directions) a message `m_ij = φ([h_i, h_j, (x_j − x_i)/ℓ, |x_j − x_i|/ℓ])`, averages
//! the messages arriving at each node, and updates `h_i ← h_i + ψ([h_i, mean_j m_ij])`;
//! a decoder reads V from the final state. `ℓ` is the mean training edge length.
//!
//! Both affine ends of the message MLP are moved from the edges to the nodes, which leaves
//! the function as it is and the matrix products per node rather than per edge (about
//! six edges per node): the first layer is applied part by part (`h_i` and `h_j`
//! multiplied once per node and gathered to the edges), and the last layer after the mean,
//! since the mean of `s_ij W + b` over incoming edges is `(mean_j s_ij) W + b`. Only the
//! SiLU between them is evaluated per edge.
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
            // The last layer after the mean (it is affine): the bias counts once for a
            // node that any edge reaches, and not at all for one that none does.
            let (hidden, last) = message.hidden_from_product(&product)?;
            let summed =
                Tensor::zeros((h.dim(0)?, hidden.dim(1)?), hidden.dtype(), hidden.device())?
                    .index_add(&graph.dst, &hidden, 0)?;
            let mean = last
                .forward_weighted_bias(&summed.broadcast_mul(&graph.inv_degree)?, &graph.reached)?;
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

    /// `graph` without the edges into `node`, so that no message reaches it.
    fn cut_off(graph: &Graph, node: u32) -> Graph {
        let dst = graph.dst.to_vec1::<u32>().expect("dst");
        let keep: Vec<u32> = (0..dst.len() as u32)
            .filter(|&e| dst[e as usize] != node)
            .collect();
        let keep = Tensor::new(keep.as_slice(), &Device::Cpu).expect("keep");
        let pick = |t: &Tensor| t.index_select(&keep, 0).expect("pick");
        let n = graph.inv_degree.dim(0).expect("n");
        let mut inv = graph
            .inv_degree
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .expect("inv");
        inv[node as usize] = 0.0;
        let reached: Vec<f32> = inv.iter().map(|&d| f32::from(d > 0.0)).collect();
        Graph {
            src: pick(&graph.src),
            dst: pick(&graph.dst),
            geometry: pick(&graph.geometry),
            inv_degree: Tensor::from_vec(inv, (n, 1), &Device::Cpu).expect("inv"),
            reached: Tensor::from_vec(reached, (n, 1), &Device::Cpu).expect("reached"),
        }
    }

    #[test]
    fn the_message_mlp_moved_to_the_nodes_is_the_mlp_over_each_edge_averaged() {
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
        // Fresh biases are zero: give them values, so that a misplaced bias shows.
        for (name, var) in params.finish().expect("params") {
            if name.ends_with(".bias") {
                let len = var.as_tensor().elem_count();
                let bias: Vec<f32> = (0..len).map(|i| 0.3 * (i as f32 * 1.7).cos()).collect();
                var.set(&Tensor::from_vec(bias, len, cpu).expect("bias"))
                    .expect("set");
            }
        }
        let values: Vec<f32> = (0..count * 5).map(|i| (i as f32 * 0.37).sin()).collect();
        let zeros = Tensor::zeros(count, candle_core::DType::F32, cpu).expect("zeros");
        let full = Graph::of(&mesh, 0.8).expect("graph");
        // On the mesh, and with node 5 cut off (its mean message must be 0, not the bias).
        for graph in [cut_off(&full, 5), full] {
            let input = Prepared {
                nodes: Tensor::from_vec(values.clone(), (count, 5), cpu).expect("nodes"),
                branch: None,
                graph: Some(graph),
                mass: zeros.clone(),
                target: zeros.clone(),
                anchor: zeros.clone(),
                anchor_mass: 1.0,
                target_norm: 1.0,
            };
            let got = gnn.forward(&input).expect("moved");
            // The message MLP applied whole to the concatenated [h_i, h_j, edge] rows,
            // then averaged over each node's incoming edges.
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
}
