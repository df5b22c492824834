//! Meshes: triangle meshes of (inflated) free space, and their topology.
//!
//! Takes a free-space polygon set; hands on a [`Mesh`]: nodes, counter-clockwise
//! triangles, unique edges and boundary flags, which `fem` turns into operators.
//! [`generate`] builds one from a `geo` polygon set (the scene's configuration space)
//! with every cotangent weight nonnegative; [`Mesh::quality`] checks that.

mod generate;
pub(crate) mod locate;
mod outline;
mod quality;

pub use generate::{
    generate, generate_with_space, MeshOptions, DEFAULT_MAX_EDGE_M, DEFAULT_MIN_ANGLE_DEG,
};
pub use quality::{MeshQuality, COT_TOLERANCE};

use thiserror::Error;

/// Errors from building or checking a mesh.
#[derive(Debug, Error)]
pub enum MeshError {
    /// A triangle refers to a node that does not exist.
    #[error("triangle {triangle} refers to node {node}, but the mesh has {nodes} nodes")]
    BadIndex {
        triangle: usize,
        node: u32,
        nodes: usize,
    },
    /// A triangle has zero or negative area after orientation.
    #[error("triangle {0} is degenerate (zero area)")]
    Degenerate(usize),
    /// An edge is shared by more than two triangles.
    #[error("edge ({0}, {1}) is shared by more than two triangles")]
    NonManifold(u32, u32),
    /// The triangulation or its refinement failed.
    #[error("triangulation failed: {0}")]
    Triangulation(String),
}

/// A conforming triangle mesh of a planar domain.
///
/// Invariants (established by [`Mesh::from_triangles`]): every triangle is
/// counter-clockwise with positive area; `edges` lists each undirected edge once
/// with `edges[e][0] < edges[e][1]`; `triangle_edges[t][k]` is the edge opposite
/// local vertex `k` of triangle `t`; an edge is on the boundary iff exactly one
/// triangle holds it, and a node is on the boundary iff a boundary edge holds it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Mesh {
    /// Node positions, metres.
    pub nodes: Vec<[f64; 2]>,
    /// Triangles as node indices, counter-clockwise.
    pub triangles: Vec<[u32; 3]>,
    /// Unique undirected edges, lower index first: the orientation used by d0.
    pub edges: Vec<[u32; 2]>,
    /// For each triangle, the edge opposite each of its three local vertices.
    pub triangle_edges: Vec<[u32; 3]>,
    /// True for edges held by exactly one triangle.
    pub boundary_edge: Vec<bool>,
    /// True for nodes on a boundary edge.
    pub boundary_node: Vec<bool>,
}

impl Mesh {
    /// Builds the topology of a mesh from nodes and triangles of either orientation.
    pub fn from_triangles(
        nodes: Vec<[f64; 2]>,
        mut triangles: Vec<[u32; 3]>,
    ) -> Result<Self, MeshError> {
        let n = nodes.len();
        for (t, tri) in triangles.iter_mut().enumerate() {
            for &v in tri.iter() {
                if v as usize >= n {
                    return Err(MeshError::BadIndex {
                        triangle: t,
                        node: v,
                        nodes: n,
                    });
                }
            }
            let area2 = signed_area2(
                nodes[tri[0] as usize],
                nodes[tri[1] as usize],
                nodes[tri[2] as usize],
            );
            if area2 < 0.0 {
                tri.swap(1, 2);
            } else if area2 == 0.0 || !area2.is_finite() {
                return Err(MeshError::Degenerate(t));
            }
        }
        let mut edge_index: std::collections::HashMap<(u32, u32), u32> =
            std::collections::HashMap::with_capacity(triangles.len() * 2);
        let mut edges: Vec<[u32; 2]> = Vec::with_capacity(triangles.len() * 2);
        let mut edge_count: Vec<u8> = Vec::with_capacity(triangles.len() * 2);
        let mut triangle_edges = Vec::with_capacity(triangles.len());
        for tri in &triangles {
            let mut te = [0u32; 3];
            for k in 0..3 {
                let a = tri[(k + 1) % 3];
                let b = tri[(k + 2) % 3];
                let key = (a.min(b), a.max(b));
                let e = *edge_index.entry(key).or_insert_with(|| {
                    edges.push([key.0, key.1]);
                    edge_count.push(0);
                    (edges.len() - 1) as u32
                });
                edge_count[e as usize] += 1;
                if edge_count[e as usize] > 2 {
                    return Err(MeshError::NonManifold(key.0, key.1));
                }
                te[k] = e;
            }
            triangle_edges.push(te);
        }
        let boundary_edge: Vec<bool> = edge_count.iter().map(|&c| c == 1).collect();
        let mut boundary_node = vec![false; n];
        for (e, &b) in edges.iter().zip(&boundary_edge) {
            if b {
                boundary_node[e[0] as usize] = true;
                boundary_node[e[1] as usize] = true;
            }
        }
        Ok(Self {
            nodes,
            triangles,
            edges,
            triangle_edges,
            boundary_edge,
            boundary_node,
        })
    }

    /// Number of nodes.
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// The length of each edge, in the order of `edges`, metres.
    pub fn edge_lengths(&self) -> impl Iterator<Item = f64> + '_ {
        self.edges.iter().map(|&[a, b]| {
            let (p, q) = (self.nodes[a as usize], self.nodes[b as usize]);
            (p[0] - q[0]).hypot(p[1] - q[1])
        })
    }

    /// The three corner positions of triangle `t`.
    pub fn corners(&self, t: usize) -> [[f64; 2]; 3] {
        let tri = self.triangles[t];
        [
            self.nodes[tri[0] as usize],
            self.nodes[tri[1] as usize],
            self.nodes[tri[2] as usize],
        ]
    }

    /// Area of triangle `t`, square metres.
    pub fn area(&self, t: usize) -> f64 {
        let [a, b, c] = self.corners(t);
        0.5 * signed_area2(a, b, c)
    }

    /// A copy of this mesh moved rigidly: p ↦ R(angle) p + translation.
    pub fn transformed(&self, angle_rad: f64, translation: [f64; 2]) -> Self {
        let (s, c) = angle_rad.sin_cos();
        let mut out = self.clone();
        for p in &mut out.nodes {
            *p = [
                c * p[0] - s * p[1] + translation[0],
                s * p[0] + c * p[1] + translation[1],
            ];
        }
        out
    }
}

/// The rectangle `[0, width] × [0, height]` as a structured grid of `nx × ny` cells, two
/// triangles a cell (the diagonal from each cell's lower left corner): the crate's tests'
/// analytic meshes.
#[cfg(test)]
pub(crate) fn structured_grid(width: f64, height: f64, nx: usize, ny: usize) -> Mesh {
    let mut nodes = Vec::with_capacity((nx + 1) * (ny + 1));
    for j in 0..=ny {
        for i in 0..=nx {
            nodes.push([width * i as f64 / nx as f64, height * j as f64 / ny as f64]);
        }
    }
    let id = |i: usize, j: usize| u32::try_from(j * (nx + 1) + i).expect("a test mesh");
    let mut triangles = Vec::with_capacity(2 * nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            triangles.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            triangles.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    Mesh::from_triangles(nodes, triangles).expect("a structured grid is a valid mesh")
}

/// Twice the signed area of triangle (a, b, c): positive when counter-clockwise.
pub fn signed_area2(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}
