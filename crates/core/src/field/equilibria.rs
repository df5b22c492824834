//! The equilibria of the flown policy, found exactly.
//!
//! The policy a drone follows is not the nodal `V` (which has no spurious minima by
//! construction) but its interpolant: `u(p) = −Σ λ_i(p) k_i g_i` over the corners of
//! the triangle holding `p`, with `g_i` the area-averaged nodal gradient after the wall
//! projection. That is affine in each triangle, so its zeros are found by one 2×2 solve
//! per triangle and classified by the constant Jacobian there: a sink (both eigenvalues
//! with negative real part) attracts the drone and must lie in the goal disk; a saddle
//! or a source does not stop a flight that starts off it. Only the flown field carries
//! no guarantee of its own (area averaging and the projection at reflex wall corners
//! can make an equilibrium), hence this check.

use super::Field;
use crate::mesh::locate::TriangleEntry;

/// What an equilibrium of the flown policy does to the flow around it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum EquilibriumKind {
    /// Both eigenvalues with negative real part: the flow ends here.
    Sink,
    /// Eigenvalues of opposite sign: the flow passes by.
    Saddle,
    /// Both with positive real part: the flow leaves.
    Source,
    /// A zero eigenvalue or purely imaginary ones (a centre): decided by more than
    /// the linear part, counted apart.
    Degenerate,
}

/// One zero of the flown policy.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Equilibrium {
    /// Where, metres.
    pub position_m: [f64; 2],
    /// The triangle it lies in.
    pub triangle: usize,
    /// Its kind, from the Jacobian of the policy in that triangle.
    pub kind: EquilibriumKind,
    /// Whether it lies in the goal disk.
    pub in_goal: bool,
}

/// Barycentric tolerance for a zero on a triangle's edge or corner (it is found in
/// each triangle sharing it; duplicates are removed by position).
const ON_EDGE_TOL: f64 = 1e-9;

/// Jacobians whose determinant is below this fraction of the squared norm are
/// degenerate (a line of zeros or none).
const SINGULAR_TOL: f64 = 1e-12;

impl Field {
    /// Every zero of the flown policy (what [`super::NavigationField::query`] returns
    /// as `policy`), triangle by triangle, classified. A triangle whose policy is
    /// constant zero (a flat patch) contributes its centroid as
    /// [`EquilibriumKind::Degenerate`].
    pub fn policy_equilibria(&self) -> Vec<Equilibrium> {
        let mesh = &self.data.mesh;
        let goal = self.data.goal;
        let mut found: Vec<Equilibrium> = Vec::new();
        for (t, entry) in self.triangles.entries.iter().enumerate() {
            let tri = mesh.triangles[t];
            let u = tri.map(|v| {
                let (g, k) = (
                    self.grad_wall[v as usize],
                    self.data.conductivity[v as usize],
                );
                [-k * g[0], -k * g[1]]
            });
            let Some((bary, jacobian)) = zero_in_triangle(entry, u) else {
                continue;
            };
            let corners = mesh.corners(t);
            let position_m: [f64; 2] =
                [0, 1].map(|d| (0..3).map(|i| bary[i] * corners[i][d]).sum());
            if found.iter().any(|e| {
                (e.position_m[0] - position_m[0]).hypot(e.position_m[1] - position_m[1]) < 1e-9
            }) {
                continue;
            }
            let in_goal = (position_m[0] - goal.position[0])
                .hypot(position_m[1] - goal.position[1])
                <= goal.radius_m;
            found.push(Equilibrium {
                position_m,
                triangle: t,
                kind: classify(jacobian),
                in_goal,
            });
        }
        found
    }
}

/// The zero of the affine field with corner values `u` in `entry`'s triangle, as
/// barycentric coordinates, with the field's Jacobian in the plane; `None` when the
/// zero lies outside the triangle or there is none.
fn zero_in_triangle(entry: &TriangleEntry, u: [[f64; 2]; 3]) -> Option<([f64; 3], [[f64; 2]; 2])> {
    // u(l1, l2) = u0 + l1 (u1 − u0) + l2 (u2 − u0).
    let e1 = [u[1][0] - u[0][0], u[1][1] - u[0][1]];
    let e2 = [u[2][0] - u[0][0], u[2][1] - u[0][1]];
    // Jacobian in the plane: ∂u/∂p = [e1 e2] · ∂(l1, l2)/∂p.
    let [m1, m2] = entry.map;
    let jacobian = [
        [e1[0] * m1[0] + e2[0] * m2[0], e1[0] * m1[1] + e2[0] * m2[1]],
        [e1[1] * m1[0] + e2[1] * m2[0], e1[1] * m1[1] + e2[1] * m2[1]],
    ];
    let det = e1[0] * e2[1] - e1[1] * e2[0];
    let scale = (e1[0].powi(2) + e1[1].powi(2)) * (e2[0].powi(2) + e2[1].powi(2));
    if det.abs() <= SINGULAR_TOL * scale.sqrt().max(f64::MIN_POSITIVE) {
        // Constant or rank-one: an isolated zero only if the field vanishes at a
        // corner-free patch, which a flat triangle (all corners zero) reports.
        let flat = u.iter().all(|v| v[0] == 0.0 && v[1] == 0.0);
        return flat.then_some(([1.0 / 3.0; 3], jacobian));
    }
    // Solve [e1 e2] (l1, l2) = −u0 by Cramer's rule.
    let l1 = (-u[0][0] * e2[1] + u[0][1] * e2[0]) / det;
    let l2 = (-e1[0] * u[0][1] + e1[1] * u[0][0]) / det;
    let bary = [1.0 - l1 - l2, l1, l2];
    bary.iter()
        .all(|&l| l >= -ON_EDGE_TOL)
        .then_some((bary, jacobian))
}

/// The kind of a linear flow `ṗ = J p` at its zero.
fn classify(j: [[f64; 2]; 2]) -> EquilibriumKind {
    let trace = j[0][0] + j[1][1];
    let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
    let size = j.iter().flatten().map(|v| v * v).sum::<f64>();
    if det.abs() <= SINGULAR_TOL * size || (det > 0.0 && trace.abs() <= 1e-12 * size.sqrt()) {
        EquilibriumKind::Degenerate
    } else if det < 0.0 {
        EquilibriumKind::Saddle
    } else if trace < 0.0 {
        EquilibriumKind::Sink
    } else {
        EquilibriumKind::Source
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_triangle() -> TriangleEntry {
        TriangleEntry::new(0, [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    }

    /// Corner values of the linear field `u(p) = J (p − p0)` on the unit triangle.
    fn corners_of(j: [[f64; 2]; 2], p0: [f64; 2]) -> [[f64; 2]; 3] {
        [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]].map(|p| {
            let d = [p[0] - p0[0], p[1] - p0[1]];
            [
                j[0][0] * d[0] + j[0][1] * d[1],
                j[1][0] * d[0] + j[1][1] * d[1],
            ]
        })
    }

    #[test]
    fn a_zero_inside_is_found_where_it_is_with_the_fields_jacobian() {
        let j = [[-2.0, 0.5], [0.3, -1.0]];
        let p0 = [0.2, 0.3];
        let (bary, got) = zero_in_triangle(&unit_triangle(), corners_of(j, p0)).expect("zero");
        assert!(
            (bary[1] - 0.2).abs() < 1e-12 && (bary[2] - 0.3).abs() < 1e-12,
            "{bary:?}"
        );
        for (r, w) in got.iter().zip(&j) {
            for (a, b) in r.iter().zip(w) {
                assert!((a - b).abs() < 1e-12, "{got:?}");
            }
        }
        assert_eq!(classify(got), EquilibriumKind::Sink);
    }

    #[test]
    fn a_zero_outside_the_triangle_is_not_reported() {
        let j = [[-1.0, 0.0], [0.0, -1.0]];
        assert!(zero_in_triangle(&unit_triangle(), corners_of(j, [0.8, 0.8])).is_none());
        assert!(zero_in_triangle(&unit_triangle(), corners_of(j, [-0.1, 0.2])).is_none());
    }

    #[test]
    fn kinds_follow_the_eigenvalues() {
        assert_eq!(classify([[-1.0, 0.0], [0.0, -3.0]]), EquilibriumKind::Sink);
        // A stable focus: complex eigenvalues with negative real part.
        assert_eq!(classify([[-0.1, 1.0], [-1.0, -0.1]]), EquilibriumKind::Sink);
        assert_eq!(classify([[1.0, 0.0], [0.0, -3.0]]), EquilibriumKind::Saddle);
        assert_eq!(classify([[1.0, 0.2], [0.0, 2.0]]), EquilibriumKind::Source);
        assert_eq!(
            classify([[0.0, 1.0], [-1.0, 0.0]]),
            EquilibriumKind::Degenerate
        );
        assert_eq!(
            classify([[1.0, 2.0], [0.5, 1.0]]),
            EquilibriumKind::Degenerate
        );
    }
}
