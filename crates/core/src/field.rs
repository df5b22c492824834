//! Navigation fields: the planner's product that flight consumes.
//!
//! Owns the [`Field`] artifact: a mesh of the inflated free space with the
//! navigation function V = −log z at its nodes, its gradient and the policy
//! u = −K ∇V, plus the provenance (scene hash, model id, operator variant). It is
//! written to disk by `plan` and read back by `fly`, `field export` and
//! `field query`. Point queries locate the triangle holding the point through a
//! uniform grid of triangle buckets and interpolate barycentrically; a point outside
//! the meshed free space is an explicit [`FieldQuery::Outside`] with its distance
//! to free space, never a panic or a silent zero. [`Field::policy_equilibria`]
//! finds the zeros of the flown policy exactly (it is affine per triangle).

use std::io::Write;
use std::path::Path;

use rstar::primitives::Line;
use rstar::{PointDistance, RTree};
use thiserror::Error;

use crate::mesh::locate::TriangleGrid;
use crate::mesh::Mesh;
use crate::scene::Goal;

mod equilibria;
pub use equilibria::{Equilibrium, EquilibriumKind};

/// The answer to a field query at a point of the plane (serializable: flight records
/// carry it as queried).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum FieldQuery {
    /// The point lies in the meshed free space.
    Inside {
        /// Navigation function V (0 at the goal, grows away from it), dimensionless.
        value: f64,
        /// ∇V, per metre.
        grad_value: [f64; 2],
        /// Policy u = −K ∇V, m/s for unit gain; points towards the goal.
        policy: [f64; 2],
    },
    /// The point lies outside the meshed (inflated) free space.
    Outside {
        /// Euclidean distance to the meshed free space, metres.
        distance_m: f64,
    },
}

/// Anything that answers navigation queries in the plane: a planned [`Field`]
/// in flight, or an analytic field in tests.
pub trait NavigationField: Send + Sync {
    /// Evaluates the field at `point` (metres, world frame).
    fn query(&self, point: [f64; 2]) -> FieldQuery;

    /// The nearest point of the boundary of the free space (the inflated walls) to
    /// `point`, where the field knows it; `None` by default (analytic test fields).
    fn nearest_boundary(&self, _point: [f64; 2]) -> Option<[f64; 2]> {
        None
    }
}

/// Policy magnitudes below this count as a critical point of the field (where the
/// direction of the policy is undefined).
pub const MIN_POLICY_NORM: f64 = 1e-9;

/// How a [`follow_policy`] streamline ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StreamlineEnd {
    /// It came within the goal radius.
    Goal,
    /// The policy vanishes at `at` (a critical point: never away from the goal for a
    /// field that keeps the maximum principle).
    CriticalPoint {
        /// Where, metres.
        at: [f64; 2],
    },
    /// Even the smallest step from `at` leaves the meshed free space, or `at` is outside
    /// it, `distance_m` away.
    LeftField {
        /// Where, metres.
        at: [f64; 2],
        /// Distance to the free space at the failed query, metres (0 when the failed
        /// point was the step's end, not `at`).
        distance_m: f64,
    },
    /// It reached the length limit first.
    MaxLength,
}

/// A path along the policy's direction from a start, and how it ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Streamline {
    /// The points, start first, one step apart (shorter where a step was halved).
    pub points: Vec<[f64; 2]>,
    /// Why it stopped.
    pub end: StreamlineEnd,
}

/// Options of [`follow_policy`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamlineOptions {
    /// Arc-length step, metres.
    pub step_m: f64,
    /// The goal, metres.
    pub goal: [f64; 2],
    /// Distance from the goal at which the streamline stops, metres.
    pub goal_radius_m: f64,
    /// Longest path before giving up, metres.
    pub max_length_m: f64,
}

/// Follows the unit direction of the policy from `start` with midpoint (second-order)
/// steps until within the goal radius: the one integrator of the policy, used by the
/// flight reference and by the planned path drawn in pictures and records. Near a wall a
/// full step can cut a curved boundary, so a step whose end would leave the field is
/// halved, up to eight times, before the streamline gives up there.
pub fn follow_policy(
    field: &dyn NavigationField,
    start: [f64; 2],
    opts: &StreamlineOptions,
) -> Streamline {
    let direction = |p: [f64; 2]| match field.query(p) {
        FieldQuery::Inside { policy, .. } => {
            let n = policy[0].hypot(policy[1]);
            if n.is_finite() && n > MIN_POLICY_NORM {
                Ok([policy[0] / n, policy[1] / n])
            } else {
                Err(StreamlineEnd::CriticalPoint { at: p })
            }
        }
        FieldQuery::Outside { distance_m } => Err(StreamlineEnd::LeftField { at: p, distance_m }),
    };
    let goal = opts.goal;
    let max_steps = (opts.max_length_m / opts.step_m).ceil() as usize;
    let mut p = start;
    let mut points = vec![p];
    let end = 'walk: {
        for _ in 0..max_steps {
            if (p[0] - goal[0]).hypot(p[1] - goal[1]) <= opts.goal_radius_m {
                break 'walk StreamlineEnd::Goal;
            }
            let d0 = match direction(p) {
                Ok(d) => d,
                Err(end) => break 'walk end,
            };
            let mut h = opts.step_m;
            let next = loop {
                let mid = [p[0] + 0.5 * h * d0[0], p[1] + 0.5 * h * d0[1]];
                let stepped = direction(mid).map(|d1| [p[0] + h * d1[0], p[1] + h * d1[1]]);
                let end = match stepped {
                    Ok(q) if matches!(field.query(q), FieldQuery::Inside { .. }) => break Ok(q),
                    Ok(_) => StreamlineEnd::LeftField {
                        at: p,
                        distance_m: 0.0,
                    },
                    Err(end) => end,
                };
                if h > opts.step_m / 256.0 {
                    h *= 0.5;
                } else {
                    break Err(end);
                }
            };
            match next {
                Ok(q) => {
                    p = q;
                    points.push(p);
                }
                Err(end) => break 'walk end,
            }
        }
        StreamlineEnd::MaxLength
    };
    Streamline { points, end }
}

/// File magic of a field artifact: 8 bytes, then a little-endian u32 format version.
pub const FIELD_MAGIC: &[u8; 8] = b"GSFIELD\0";
/// Current field file format version; bumped on any layout change (2: the provenance
/// records the temperature; a version-1 file is refused with a message to plan again,
/// and `fly` plans again by itself).
pub const FIELD_FORMAT_VERSION: u32 = 2;
/// Largest field file `Field::load` accepts (guards against hostile sizes).
pub const MAX_FIELD_FILE_BYTES: u64 = 1 << 30;

/// Errors from reading, writing or checking a field artifact.
#[derive(Debug, Error)]
pub enum FieldError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The file is not a field artifact or is damaged.
    #[error("{path}: not a groundstation field file: {reason}")]
    Format {
        /// File path.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The file was written by another format version.
    #[error("{path}: field format version {found}, this build reads version {expected}: re-run `groundstation plan`")]
    Version {
        /// File path.
        path: String,
        /// Version in the file.
        found: u32,
        /// Version this build reads.
        expected: u32,
    },
    /// The arrays do not fit together (corrupted or hand-edited file).
    #[error("inconsistent field: {0}")]
    Inconsistent(String),
}

/// Provenance of a field: what it was planned from.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FieldProvenance {
    /// Scene name.
    pub scene_name: String,
    /// SHA-256 (hex) of the scene file the field was planned from.
    pub scene_sha256: String,
    /// Identifier of the coefficient model (e.g. `unlearned-pde(k=1,c=4)`).
    pub model_id: String,
    /// The temperature ε the value was solved at (`V = −ε ln z`), metres (format 2 on;
    /// every version-1 field was solved at 1 m).
    pub temperature_m: f64,
    /// Operator variant (`diagonal` or `whitney`).
    pub variant: String,
    /// Goal condition (`forcing` or `dirichlet`).
    pub goal_condition: String,
    /// Version of groundstation that planned it.
    pub groundstation_version: String,
}

/// The stored part of a field (everything but the search index).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct FieldData {
    provenance: FieldProvenance,
    goal: Goal,
    mesh: Mesh,
    value: Vec<f64>,
    conductivity: Vec<f64>,
    running_cost: Vec<f64>,
    grad_node: Vec<[f64; 2]>,
    goal_node: Vec<bool>,
}

/// A planned navigation field on a mesh, with an index for point queries.
#[derive(Debug, Clone)]
pub struct Field {
    data: FieldData,
    /// Nodal ∇V with, at wall nodes, the component that would make the policy
    /// point out of free space removed (the discrete Neumann condition): queries
    /// interpolate this one.
    grad_wall: Vec<[f64; 2]>,
    triangles: TriangleGrid,
    boundary: RTree<Line<[f64; 2]>>,
}

impl Field {
    /// Builds a field from nodal values on a mesh.
    ///
    /// `value` is V at the nodes, `conductivity` and `running_cost` the nodal k and c
    /// the planner used; the nodal gradient is the area-weighted mean of the P1
    /// gradients of the triangles around each node (a continuous interpolant for
    /// control), and the policy is u = −k ∇V.
    pub fn new(
        provenance: FieldProvenance,
        goal: Goal,
        mesh: Mesh,
        value: Vec<f64>,
        conductivity: Vec<f64>,
        running_cost: Vec<f64>,
    ) -> Result<Self, FieldError> {
        let grad_node = nodal_gradients(&mesh, &value);
        let goal_node = mesh
            .nodes
            .iter()
            .map(|p| dist(*p, goal.position) <= goal.radius_m)
            .collect();
        Self::from_data(FieldData {
            provenance,
            goal,
            mesh,
            value,
            conductivity,
            running_cost,
            grad_node,
            goal_node,
        })
    }

    fn from_data(data: FieldData) -> Result<Self, FieldError> {
        check_consistent(&data)?;
        let mesh = &data.mesh;
        let lines = mesh
            .edges
            .iter()
            .zip(&mesh.boundary_edge)
            .filter(|(_, &b)| b)
            .map(|(e, _)| Line::new(mesh.nodes[e[0] as usize], mesh.nodes[e[1] as usize]))
            .collect();
        let grad_wall = wall_projected_gradients(mesh, &data.grad_node);
        Ok(Self {
            triangles: TriangleGrid::new(mesh),
            boundary: RTree::bulk_load(lines),
            grad_wall,
            data,
        })
    }

    /// Writes the field to `path` (magic, version, then a postcard payload).
    pub fn save(&self, path: &Path) -> Result<(), FieldError> {
        let io = |source| FieldError::Io {
            path: path.display().to_string(),
            source,
        };
        let payload = postcard::to_stdvec(&self.data).map_err(|e| FieldError::Format {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        // Write to a sibling temp file, then rename: a crash never leaves half a field.
        let tmp = path.with_extension("field.partial");
        {
            let mut f = std::fs::File::create(&tmp).map_err(io)?;
            f.write_all(FIELD_MAGIC).map_err(io)?;
            f.write_all(&FIELD_FORMAT_VERSION.to_le_bytes())
                .map_err(io)?;
            f.write_all(&payload).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Reads a field written by [`Field::save`], checking its format and consistency.
    pub fn load(path: &Path) -> Result<Self, FieldError> {
        let label = path.display().to_string();
        let io = |source| FieldError::Io {
            path: label.clone(),
            source,
        };
        let len = std::fs::metadata(path).map_err(io)?.len();
        if len > MAX_FIELD_FILE_BYTES {
            return Err(FieldError::Format {
                path: label,
                reason: format!("{len} bytes is larger than any field this build writes"),
            });
        }
        let bytes = std::fs::read(path).map_err(io)?;
        Self::from_bytes(&bytes, &label)
    }

    /// Decodes a field from the bytes of a field file; `label` names it in errors.
    pub fn from_bytes(bytes: &[u8], label: &str) -> Result<Self, FieldError> {
        let format = |reason: &str| FieldError::Format {
            path: label.to_string(),
            reason: reason.to_string(),
        };
        if bytes.is_empty() {
            return Err(format("the file is empty"));
        }
        if bytes.len() < 12 || &bytes[..8] != FIELD_MAGIC {
            return Err(format("missing the GSFIELD header"));
        }
        let version = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
        if version != FIELD_FORMAT_VERSION {
            return Err(FieldError::Version {
                path: label.to_string(),
                found: version,
                expected: FIELD_FORMAT_VERSION,
            });
        }
        let data: FieldData = postcard::from_bytes(&bytes[12..])
            .map_err(|e| format(&format!("damaged payload ({e})")))?;
        Self::from_data(data).map_err(|e| format(&e.to_string()))
    }

    /// Where the field came from.
    pub fn provenance(&self) -> &FieldProvenance {
        &self.data.provenance
    }

    /// The goal disk the field leads to.
    pub fn goal(&self) -> Goal {
        self.data.goal
    }

    /// The mesh the field lives on.
    pub fn mesh(&self) -> &Mesh {
        &self.data.mesh
    }

    /// Nodal navigation function V.
    pub fn value(&self) -> &[f64] {
        &self.data.value
    }

    /// Nodal conductivity k.
    pub fn conductivity(&self) -> &[f64] {
        &self.data.conductivity
    }

    /// Nodal running cost c.
    pub fn running_cost(&self) -> &[f64] {
        &self.data.running_cost
    }

    /// Nodal gradient ∇V (area-weighted mean of the adjacent triangles' P1
    /// gradients), before any wall projection: the discretisation's own gradient.
    pub fn grad_node(&self) -> &[[f64; 2]] {
        &self.data.grad_node
    }

    /// Nodal policy u = −k ∇V as flown: at wall nodes, any component pointing out
    /// of free space is removed.
    pub fn policy_node(&self, i: usize) -> [f64; 2] {
        let k = self.data.conductivity[i];
        let g = self.grad_wall[i];
        [-k * g[0], -k * g[1]]
    }

    /// True for nodes inside the goal disk.
    pub fn goal_node(&self) -> &[bool] {
        &self.data.goal_node
    }

    /// The triangle holding `point` and its barycentric coordinates, if any.
    pub fn locate(&self, point: [f64; 2]) -> Option<(usize, [f64; 3])> {
        self.triangles
            .locate(point)
            .map(|(t, bary)| (t.index as usize, bary))
    }

    /// V at `point` (P1 interpolation), or `None` outside the mesh: the value alone,
    /// without the distance to free space that [`NavigationField::query`] measures for
    /// points outside (a picture asks this once per pixel).
    pub fn value_at(&self, point: [f64; 2]) -> Option<f64> {
        let (t, bary) = self.locate(point)?;
        let tri = self.data.mesh.triangles[t];
        Some(
            bary.iter()
                .zip(&tri)
                .map(|(w, &v)| w * self.data.value[v as usize])
                .sum(),
        )
    }

    /// Distance from `point` to the nearest boundary edge of the mesh, metres.
    pub fn distance_to_boundary_m(&self, point: [f64; 2]) -> f64 {
        self.boundary
            .nearest_neighbor(&point)
            .map_or(f64::INFINITY, |l| l.distance_2(&point).sqrt())
    }
}

impl NavigationField for Field {
    fn nearest_boundary(&self, point: [f64; 2]) -> Option<[f64; 2]> {
        if !(point[0].is_finite() && point[1].is_finite()) {
            return None;
        }
        self.boundary
            .nearest_neighbor(&point)
            .map(|l| l.nearest_point(&point))
    }

    fn query(&self, point: [f64; 2]) -> FieldQuery {
        if !(point[0].is_finite() && point[1].is_finite()) {
            return FieldQuery::Outside {
                distance_m: f64::INFINITY,
            };
        }
        let Some((t, bary)) = self.locate(point) else {
            return FieldQuery::Outside {
                distance_m: self.distance_to_boundary_m(point),
            };
        };
        let tri = self.data.mesh.triangles[t];
        let mut value = 0.0;
        let mut grad = [0.0; 2];
        let mut policy = [0.0; 2];
        for (w, &v) in bary.iter().zip(&tri) {
            let v = v as usize;
            let g = self.grad_wall[v];
            let k = self.data.conductivity[v];
            value += w * self.data.value[v];
            grad[0] += w * g[0];
            grad[1] += w * g[1];
            policy[0] -= w * k * g[0];
            policy[1] -= w * k * g[1];
        }
        FieldQuery::Inside {
            value,
            grad_value: grad,
            policy,
        }
    }
}

/// P1 gradient of nodal values `f` on triangle `t`.
pub fn triangle_gradient(mesh: &Mesh, t: usize, f: &[f64]) -> [f64; 2] {
    let [a, b, c] = mesh.corners(t);
    let tri = mesh.triangles[t];
    let (fa, fb, fc) = (f[tri[0] as usize], f[tri[1] as usize], f[tri[2] as usize]);
    let area2 = crate::mesh::signed_area2(a, b, c);
    // ∇f = Σ f_i ∇λ_i, with ∇λ_i = perp(opposite edge) / 2A.
    let gx = fa * (b[1] - c[1]) + fb * (c[1] - a[1]) + fc * (a[1] - b[1]);
    let gy = fa * (c[0] - b[0]) + fb * (a[0] - c[0]) + fc * (b[0] - a[0]);
    [gx / area2, gy / area2]
}

/// Area-weighted mean of the P1 gradients of the triangles around each node.
pub fn nodal_gradients(mesh: &Mesh, f: &[f64]) -> Vec<[f64; 2]> {
    let mut acc = vec![[0.0; 2]; mesh.nodes.len()];
    let mut weight = vec![0.0; mesh.nodes.len()];
    for t in 0..mesh.triangles.len() {
        let g = triangle_gradient(mesh, t, f);
        let a = mesh.area(t);
        for &v in &mesh.triangles[t] {
            let v = v as usize;
            acc[v][0] += a * g[0];
            acc[v][1] += a * g[1];
            weight[v] += a;
        }
    }
    acc.iter()
        .zip(&weight)
        .map(|(g, &w)| {
            if w > 0.0 {
                [g[0] / w, g[1] / w]
            } else {
                [0.0, 0.0]
            }
        })
        .collect()
}

/// Removes, at each wall node, the part of ∇V whose policy −∇V would point out of
/// free space across one of the node's boundary edges.
///
/// The continuous field satisfies the Neumann condition K∇z·n = 0, so the policy
/// is tangent to walls; the P1 gradient averaged to nodes only approximates that
/// (to O(h), tested in `tests/plan_pipeline.rs` on the unprojected gradient).
/// Projecting the outward part away makes the interpolant that flight follows
/// never push into a wall, without touching interior nodes.
fn wall_projected_gradients(mesh: &Mesh, grad: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut normals: Vec<Vec<[f64; 2]>> = vec![Vec::new(); mesh.nodes.len()];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let e = mesh.triangle_edges[t][k] as usize;
            if !mesh.boundary_edge[e] {
                continue;
            }
            // Triangles are counter-clockwise, so the edge opposite vertex k runs
            // a → b with the interior on its left: the outward normal is its right.
            let (a, b) = (
                mesh.nodes[tri[(k + 1) % 3] as usize],
                mesh.nodes[tri[(k + 2) % 3] as usize],
            );
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = dx.hypot(dy);
            let n = [dy / len, -dx / len];
            normals[tri[(k + 1) % 3] as usize].push(n);
            normals[tri[(k + 2) % 3] as usize].push(n);
        }
    }
    grad.iter()
        .zip(&normals)
        .map(|(g, ns)| {
            let mut g = *g;
            // Two passes: removing one outward part can expose the other at corners.
            for _ in 0..2 {
                for n in ns {
                    // The policy −g points outward where −g·n > 0.
                    let out = -(g[0] * n[0] + g[1] * n[1]);
                    if out > 0.0 {
                        g = [g[0] + out * n[0], g[1] + out * n[1]];
                    }
                }
            }
            g
        })
        .collect()
}

fn check_consistent(d: &FieldData) -> Result<(), FieldError> {
    let n = d.mesh.nodes.len();
    let bad = |what: &str| Err(FieldError::Inconsistent(what.to_string()));
    if n == 0 || d.mesh.triangles.is_empty() {
        return bad("the mesh is empty");
    }
    for (name, len) in [
        ("value", d.value.len()),
        ("conductivity", d.conductivity.len()),
        ("running_cost", d.running_cost.len()),
        ("grad_node", d.grad_node.len()),
        ("goal_node", d.goal_node.len()),
        ("boundary_node", d.mesh.boundary_node.len()),
    ] {
        if len != n {
            return Err(FieldError::Inconsistent(format!(
                "{name} has {len} entries for {n} nodes"
            )));
        }
    }
    let ne = d.mesh.edges.len();
    if d.mesh.boundary_edge.len() != ne || d.mesh.triangle_edges.len() != d.mesh.triangles.len() {
        return bad("edge tables do not match the mesh");
    }
    if d.mesh.triangles.iter().flatten().any(|&v| v as usize >= n)
        || d.mesh.edges.iter().flatten().any(|&v| v as usize >= n)
        || d.mesh
            .triangle_edges
            .iter()
            .flatten()
            .any(|&e| e as usize >= ne)
    {
        return bad("an index points past the end of the mesh");
    }
    let finite = |x: &f64| x.is_finite();
    if !d.mesh.nodes.iter().flatten().all(finite)
        || !d.value.iter().all(finite)
        || !d.grad_node.iter().flatten().all(finite)
    {
        return bad("a node position, value or gradient is not finite");
    }
    if !d
        .conductivity
        .iter()
        .chain(&d.running_cost)
        .all(|&x| x.is_finite() && x > 0.0)
    {
        return bad("a coefficient is not a positive finite number");
    }
    if (0..d.mesh.triangles.len()).any(|t| d.mesh.area(t).is_nan() || d.mesh.area(t) <= 0.0) {
        return bad("a triangle is degenerate or clockwise");
    }
    Ok(())
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square_mesh(n: usize) -> Mesh {
        crate::mesh::structured_grid(1.0, 1.0, n, n)
    }

    fn linear_field(n: usize) -> Field {
        let mesh = square_mesh(n);
        // V = 2x + 3y is reproduced exactly by P1 interpolation.
        let value: Vec<f64> = mesh.nodes.iter().map(|p| 2.0 * p[0] + 3.0 * p[1]).collect();
        let nn = mesh.nodes.len();
        let prov = FieldProvenance {
            scene_name: "unit".into(),
            scene_sha256: String::new(),
            model_id: "test".into(),
            temperature_m: 1.0,
            variant: "diagonal".into(),
            goal_condition: "forcing".into(),
            groundstation_version: "test".into(),
        };
        let goal = Goal {
            position: [0.0, 0.0],
            radius_m: 0.1,
        };
        Field::new(prov, goal, mesh, value, vec![2.0; nn], vec![1.0; nn]).expect("consistent")
    }

    #[test]
    fn query_reproduces_linear_fields_and_their_policy_away_from_walls() {
        let f = linear_field(8);
        for p in [
            [0.0, 0.0],
            [1.0, 1.0],
            [0.125, 0.9],
            [0.3, 0.7],
            [0.5, 0.5],
            [0.8, 0.2],
        ] {
            let FieldQuery::Inside { value, .. } = f.query(p) else {
                panic!("{p:?} is inside the unit square");
            };
            assert!((value - (2.0 * p[0] + 3.0 * p[1])).abs() < 1e-12);
        }
        // Points whose triangle touches no wall node see the unprojected gradient.
        for p in [[0.3, 0.7], [0.5, 0.5], [0.8, 0.2]] {
            let FieldQuery::Inside {
                grad_value, policy, ..
            } = f.query(p)
            else {
                panic!("{p:?} is inside the unit square");
            };
            assert!((grad_value[0] - 2.0).abs() < 1e-9 && (grad_value[1] - 3.0).abs() < 1e-9);
            assert!((policy[0] + 4.0).abs() < 1e-9 && (policy[1] + 6.0).abs() < 1e-9);
        }
    }

    #[test]
    fn policy_never_points_out_through_a_wall() {
        // u = −2(2, 3) points out through the walls x = 0 and y = 0.
        let f = linear_field(8);
        let mesh = f.mesh();
        for i in 0..mesh.node_count() {
            let p = mesh.nodes[i];
            let u = f.policy_node(i);
            if p[0] == 0.0 {
                assert!(u[0] >= -1e-12, "node {i} at {p:?}: u = {u:?}");
            }
            if p[1] == 0.0 {
                assert!(u[1] >= -1e-12, "node {i} at {p:?}: u = {u:?}");
            }
            if !mesh.boundary_node[i] {
                assert!((u[0] + 4.0).abs() < 1e-9 && (u[1] + 6.0).abs() < 1e-9);
            }
        }
        // Along x = 0 the tangential part survives.
        let on_wall = (0..mesh.node_count())
            .find(|&i| mesh.nodes[i] == [0.0, 0.5])
            .expect("node");
        assert!((f.policy_node(on_wall)[1] + 6.0).abs() < 1e-9);
    }

    #[test]
    fn query_outside_reports_distance_to_free_space() {
        let f = linear_field(4);
        match f.query([1.5, 0.5]) {
            FieldQuery::Outside { distance_m } => assert!((distance_m - 0.5).abs() < 1e-12),
            other => panic!("expected outside, got {other:?}"),
        }
        assert!(matches!(
            f.query([f64::NAN, 0.0]),
            FieldQuery::Outside { .. }
        ));
    }

    #[test]
    fn save_load_round_trips_and_rejects_damage() {
        let f = linear_field(4);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a.field");
        f.save(&path).expect("save");
        let g = Field::load(&path).expect("load");
        assert_eq!(g.data, f.data);
        let bytes = std::fs::read(&path).expect("read");
        assert!(Field::from_bytes(&bytes[..bytes.len() / 2], "x").is_err());
        assert!(Field::from_bytes(b"", "x").is_err());
        assert!(Field::from_bytes(b"{\"json\": true}", "x").is_err());
        let mut wrong_version = bytes.clone();
        wrong_version[8] = 99;
        assert!(matches!(
            Field::from_bytes(&wrong_version, "x"),
            Err(FieldError::Version { found: 99, .. })
        ));
    }
}
