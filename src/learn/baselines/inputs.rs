//! Euclidean inputs of the direct predictors: coordinates, the signed distance to the
//! walls, the goal, and the fixed SDF grid the DeepONet branch reads.
//!
//! Takes a [`Sample`] (its mesh is the meshed configuration space, so the mesh boundary
//! *is* the set of walls and obstacle outlines, inflated by the robot radius); hands on
//! per-node rows `[x_m, y_m, sdf_m, goal_x_m, goal_y_m]` ([`EUCLIDEAN_INPUTS`]), and the
//! signed distance sampled on an [`SdfGrid`] fixed in the world frame (positive inside
//! the free space, negative outside it, by an even–odd crossing test against the
//! boundary loops). Unlike the intrinsic features, these inputs change under rigid
//! motions of the scene: that is the point of the Euclidean-input baselines.

use rstar::{primitives::Line, PointDistance, RTree};

use super::super::dataset::Sample;
use super::super::LearnError;
use crate::mesh::Mesh;

/// Column names of the per-node Euclidean inputs, in order.
pub const EUCLIDEAN_INPUTS: [&str; 5] = ["x_m", "y_m", "sdf_m", "goal_x_m", "goal_y_m"];

/// A square grid of `size × size` points spanning `[min_m, max_m]` (both corners
/// included), world frame, metres.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SdfGrid {
    /// Lower-left corner, metres.
    pub min_m: [f64; 2],
    /// Upper-right corner, metres.
    pub max_m: [f64; 2],
    /// Points per side (at least 2).
    pub size: usize,
}

impl SdfGrid {
    /// The bounding box of every node of `samples`, sampled `size` points per side.
    pub fn covering(samples: &[Sample], size: usize) -> Result<Self, LearnError> {
        let mut min_m = [f64::INFINITY; 2];
        let mut max_m = [f64::NEG_INFINITY; 2];
        for p in samples.iter().flat_map(|s| &s.mesh.nodes) {
            for d in 0..2 {
                min_m[d] = min_m[d].min(p[d]);
                max_m[d] = max_m[d].max(p[d]);
            }
        }
        if !(min_m[0] < max_m[0] && min_m[1] < max_m[1]) || size < 2 {
            return Err(LearnError::Config {
                key: "sdf_grid",
                reason: format!("needs samples with area and at least 2 points a side, got {size}"),
            });
        }
        Ok(Self { min_m, max_m, size })
    }

    /// The grid points, row by row (y outer, x inner).
    pub fn points(&self) -> Vec<[f64; 2]> {
        let step = |d: usize| (self.max_m[d] - self.min_m[d]) / (self.size - 1) as f64;
        (0..self.size)
            .flat_map(|j| {
                (0..self.size).map(move |i| {
                    [
                        self.min_m[0] + i as f64 * step(0),
                        self.min_m[1] + j as f64 * step(1),
                    ]
                })
            })
            .collect()
    }
}

/// The boundary edges of a mesh as segments.
fn boundary_segments(mesh: &Mesh) -> Vec<Line<[f64; 2]>> {
    mesh.edges
        .iter()
        .zip(&mesh.boundary_edge)
        .filter(|(_, &b)| b)
        .map(|(e, _)| Line::new(mesh.nodes[e[0] as usize], mesh.nodes[e[1] as usize]))
        .collect()
}

/// Whether `p` lies inside the closed boundary loops `segments` (even–odd rule: a ray
/// towards +x crosses the boundary an odd number of times).
fn inside(segments: &[Line<[f64; 2]>], p: [f64; 2]) -> bool {
    let mut crossings = 0usize;
    for s in segments {
        let (a, b) = (s.from, s.to);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
            if p[0] < x {
                crossings += 1;
            }
        }
    }
    crossings % 2 == 1
}

/// Signed distance from each point to the boundary of `mesh`, metres: positive inside
/// the meshed region, negative outside.
pub fn signed_distance(mesh: &Mesh, points: &[[f64; 2]]) -> Result<Vec<f64>, LearnError> {
    let segments = boundary_segments(mesh);
    if segments.is_empty() {
        return Err(LearnError::DegenerateSample(
            "the mesh has no boundary edge".into(),
        ));
    }
    let tree = RTree::bulk_load(segments.clone());
    Ok(points
        .iter()
        .map(|p| {
            let d = tree
                .nearest_neighbor(p)
                .map_or(f64::INFINITY, |s| s.distance_2(p).sqrt());
            if inside(&segments, *p) {
                d
            } else {
                -d
            }
        })
        .collect())
}

/// Distance from each node of `mesh` to its boundary, metres (0 on boundary nodes).
pub fn node_wall_distance(mesh: &Mesh) -> Result<Vec<f64>, LearnError> {
    let segments = boundary_segments(mesh);
    if segments.is_empty() {
        return Err(LearnError::DegenerateSample(
            "the mesh has no boundary edge".into(),
        ));
    }
    let tree = RTree::bulk_load(segments);
    Ok(mesh
        .nodes
        .iter()
        .zip(&mesh.boundary_node)
        .map(|(p, &on_boundary)| {
            if on_boundary {
                0.0
            } else {
                tree.nearest_neighbor(p)
                    .map_or(f64::INFINITY, |s| s.distance_2(p).sqrt())
            }
        })
        .collect())
}

/// Per-node rows `[x, y, sdf, goal_x, goal_y]` of `sample`, row-major.
pub fn euclidean_rows(sample: &Sample) -> Result<Vec<f64>, LearnError> {
    let sdf = node_wall_distance(&sample.mesh)?;
    let g = sample.goal.position;
    Ok(sample
        .mesh
        .nodes
        .iter()
        .zip(&sdf)
        .flat_map(|(p, &d)| [p[0], p[1], d, g[0], g[1]])
        .collect())
}

/// The DeepONet branch input of `sample`: `[goal_x, goal_y, sdf at every grid point]`.
pub fn branch_row(sample: &Sample, grid: &SdfGrid) -> Result<Vec<f64>, LearnError> {
    let mut row = sample.goal.position.to_vec();
    row.extend(signed_distance(&sample.mesh, &grid.points())?);
    Ok(row)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The unit square [0, 1]², split into two triangles.
    fn square() -> Mesh {
        Mesh::from_triangles(
            vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .expect("mesh")
    }

    #[test]
    fn signed_distance_is_positive_inside_and_negative_outside() {
        let d = signed_distance(
            &square(),
            &[[0.5, 0.25], [1.5, 0.5], [-0.3, -0.4], [0.9, 0.5]],
        )
        .expect("sdf");
        let expected = [0.25, -0.5, -0.5, 0.1];
        for (got, want) in d.iter().zip(expected) {
            assert!((got - want).abs() < 1e-12, "{d:?}");
        }
    }

    #[test]
    fn boundary_nodes_have_zero_wall_distance() {
        let d = node_wall_distance(&square()).expect("sdf");
        assert_eq!(d, vec![0.0; 4]);
    }

    #[test]
    fn grid_spans_its_corners_row_by_row() {
        let grid = SdfGrid {
            min_m: [0.0, 1.0],
            max_m: [2.0, 3.0],
            size: 3,
        };
        let p = grid.points();
        assert_eq!(p.len(), 9);
        assert_eq!(p[0], [0.0, 1.0]);
        assert_eq!(p[1], [1.0, 1.0]);
        assert_eq!(p[3], [0.0, 2.0]);
        assert_eq!(p[8], [2.0, 3.0]);
    }
}
