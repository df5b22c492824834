//! Mesh quality: angle extremes and the signs of the cotangent weights that the
//! Whitney 1-form mass matrix (the FEM Laplacian) is built from.

use super::Mesh;

/// A cotangent weight counts as negative below minus this.
pub const COT_TOLERANCE: f64 = 1e-12;

/// Summary of a mesh's shape quality.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MeshQuality {
    /// Number of nodes.
    pub nodes: usize,
    /// Number of triangles.
    pub triangles: usize,
    /// Smallest triangle angle, degrees.
    pub min_angle_deg: f64,
    /// Largest triangle angle, degrees.
    pub max_angle_deg: f64,
    /// Edges whose cotangent weight (cot α + cot β)/2, or cot α / 2 on the boundary, is
    /// below -[`COT_TOLERANCE`]: interior edges that are not locally Delaunay, and
    /// boundary edges whose opposite angle exceeds 90°.
    pub negative_cot_edges: usize,
    /// Boundary edges whose one opposite angle exceeds 90° (a node inside the edge's
    /// diametral circle); these are also counted in `negative_cot_edges`.
    pub encroached_boundary_edges: usize,
}

impl Mesh {
    /// Cotangent weight of every edge: half the sum of the cotangents of the angles
    /// opposite it (one angle on the boundary). The P1 stiffness off-diagonal is its
    /// negative, so all weights >= 0 gives an M-matrix Laplacian.
    pub fn cotangent_weights(&self) -> Vec<f64> {
        let mut weight = vec![0.0; self.edges.len()];
        for (t, tri_edges) in self.triangle_edges.iter().enumerate() {
            let c = self.corners(t);
            for k in 0..3 {
                let (o, a, b) = (c[k], c[(k + 1) % 3], c[(k + 2) % 3]);
                let (u, v) = ([a[0] - o[0], a[1] - o[1]], [b[0] - o[0], b[1] - o[1]]);
                let cot = (u[0] * v[0] + u[1] * v[1]) / (u[0] * v[1] - u[1] * v[0]);
                weight[tri_edges[k] as usize] += 0.5 * cot;
            }
        }
        weight
    }

    /// Angle extremes and counts of negative cotangent weights.
    pub fn quality(&self) -> MeshQuality {
        let mut min_angle = f64::INFINITY;
        let mut max_angle: f64 = 0.0;
        for t in 0..self.triangles.len() {
            let c = self.corners(t);
            for k in 0..3 {
                let (o, a, b) = (c[k], c[(k + 1) % 3], c[(k + 2) % 3]);
                let (u, v) = ([a[0] - o[0], a[1] - o[1]], [b[0] - o[0], b[1] - o[1]]);
                let angle = (u[0] * v[1] - u[1] * v[0])
                    .atan2(u[0] * v[0] + u[1] * v[1])
                    .to_degrees();
                min_angle = min_angle.min(angle);
                max_angle = max_angle.max(angle);
            }
        }
        let weights = self.cotangent_weights();
        let negative = |e: &usize| weights[*e] < -COT_TOLERANCE;
        let negative_cot_edges = (0..weights.len()).filter(negative).count();
        let encroached_boundary_edges = (0..weights.len())
            .filter(|e| self.boundary_edge[*e])
            .filter(negative)
            .count();
        MeshQuality {
            nodes: self.nodes.len(),
            triangles: self.triangles.len(),
            min_angle_deg: min_angle,
            max_angle_deg: max_angle,
            negative_cot_edges,
            encroached_boundary_edges,
        }
    }
}
