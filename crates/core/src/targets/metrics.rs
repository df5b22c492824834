//! Metrics that compare a predicted value function V with its target V* on a mesh.
//!
//! Fields are P1 (one value per node). Integrals use the lumped mass: each node carries a
//! third of the area of every triangle around it, so Σ m_i f_i² ≈ ∫ f².

use super::TargetError;
use crate::mesh::Mesh;

/// Whether a metric ignores an additive constant between V and V*.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shift {
    /// Compare V and V* as they are.
    None,
    /// Subtract the mass-weighted mean of V − V* first: the constant that minimises the
    /// weighted L2 error, so the metric is invariant to V ↦ V + constant.
    BestConstant,
}

/// Lumped mass of each node: a third of the area of each adjacent triangle, square metres.
pub fn lumped_mass(mesh: &Mesh) -> Vec<f64> {
    let mut mass = vec![0.0; mesh.node_count()];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let third = mesh.area(t) / 3.0;
        for &v in tri {
            mass[v as usize] += third;
        }
    }
    mass
}

/// Relative L2 error ‖V − V* − s‖ / ‖V*‖ under the lumped mass, with s = 0 or the best
/// constant (see [`Shift`]). When V* is zero everywhere the absolute norm ‖V − V* − s‖ is
/// returned.
pub fn relative_l2(
    mesh: &Mesh,
    value: &[f64],
    target: &[f64],
    shift: Shift,
) -> Result<f64, TargetError> {
    check_len(mesh, value)?;
    check_len(mesh, target)?;
    let mass = lumped_mass(mesh);
    let total: f64 = mass.iter().sum();
    let offset = match shift {
        Shift::None => 0.0,
        Shift::BestConstant if total > 0.0 => {
            mass.iter()
                .zip(value.iter().zip(target))
                .map(|(m, (v, t))| m * (v - t))
                .sum::<f64>()
                / total
        }
        Shift::BestConstant => 0.0,
    };
    let mut err = 0.0;
    let mut norm = 0.0;
    for (m, (v, t)) in mass.iter().zip(value.iter().zip(target)) {
        err += m * (v - t - offset).powi(2);
        norm += m * t * t;
    }
    Ok(if norm > 0.0 {
        (err / norm).sqrt()
    } else {
        err.sqrt()
    })
}

/// The constant gradient of the P1 interpolant of `values` on triangle `t`, per metre.
pub fn p1_gradient(mesh: &Mesh, t: usize, values: &[f64]) -> [f64; 2] {
    let [a, b, c] = mesh.corners(t);
    let tri = mesh.triangles[t];
    let (fa, fb, fc) = (
        values[tri[0] as usize],
        values[tri[1] as usize],
        values[tri[2] as usize],
    );
    let area2 = crate::mesh::signed_area2(a, b, c);
    // ∇f = Σ f_i ∇λ_i with ∇λ_i = perp(opposite edge) / 2A.
    let grad_lambda = |p: [f64; 2], q: [f64; 2]| [(p[1] - q[1]) / area2, (q[0] - p[0]) / area2];
    let ga = grad_lambda(b, c);
    let gb = grad_lambda(c, a);
    let gc = grad_lambda(a, b);
    [
        fa * ga[0] + fb * gb[0] + fc * gc[0],
        fa * ga[1] + fb * gb[1] + fc * gc[1],
    ]
}

/// Area-weighted mean over triangles of 1 − cos(∇V, ∇V*), in [0, 2]: the distance between
/// the policies −∇V and −∇V*. Triangles where ∇V* vanishes (inside the goal disk, where
/// V* ≡ 0) carry no policy and are skipped; a triangle where ∇V vanishes but ∇V* does not
/// counts as distance 1. With no triangle left the result is 0.
pub fn policy_cosine_distance(
    mesh: &Mesh,
    value: &[f64],
    target: &[f64],
) -> Result<f64, TargetError> {
    check_len(mesh, value)?;
    check_len(mesh, target)?;
    let grads: Vec<([f64; 2], [f64; 2])> = (0..mesh.triangles.len())
        .map(|t| (p1_gradient(mesh, t, value), p1_gradient(mesh, t, target)))
        .collect();
    let largest = grads
        .iter()
        .map(|(_, g)| g[0].hypot(g[1]))
        .fold(0.0, f64::max);
    let floor = 1e-9 * largest;
    let mut weighted = 0.0;
    let mut area = 0.0;
    for (t, (g, gs)) in grads.iter().enumerate() {
        let ns = gs[0].hypot(gs[1]);
        if ns <= floor || ns == 0.0 {
            continue;
        }
        let n = g[0].hypot(g[1]);
        let cos = if n > 0.0 {
            (g[0] * gs[0] + g[1] * gs[1]) / (n * ns)
        } else {
            0.0
        };
        let a = mesh.area(t);
        weighted += a * (1.0 - cos.clamp(-1.0, 1.0));
        area += a;
    }
    Ok(if area > 0.0 { weighted / area } else { 0.0 })
}

fn check_len(mesh: &Mesh, field: &[f64]) -> Result<(), TargetError> {
    if field.len() == mesh.node_count() {
        Ok(())
    } else {
        Err(TargetError::FieldLength {
            expected: mesh.node_count(),
            got: field.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_triangles() -> Mesh {
        Mesh::from_triangles(
            vec![[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .expect("mesh")
    }

    #[test]
    fn lumped_mass_sums_to_the_area() {
        let total: f64 = lumped_mass(&two_triangles()).iter().sum();
        assert!((total - 2.0).abs() < 1e-12);
    }

    #[test]
    fn p1_gradient_is_exact_for_linear_fields() {
        let mesh = two_triangles();
        let f: Vec<f64> = mesh
            .nodes
            .iter()
            .map(|p| 3.0 * p[0] - 2.0 * p[1] + 1.0)
            .collect();
        for t in 0..2 {
            let g = p1_gradient(&mesh, t, &f);
            assert!(
                (g[0] - 3.0).abs() < 1e-12 && (g[1] + 2.0).abs() < 1e-12,
                "{g:?}"
            );
        }
    }

    #[test]
    fn relative_l2_with_best_constant_ignores_offsets() {
        let mesh = two_triangles();
        let target: Vec<f64> = mesh.nodes.iter().map(|p| p[0] + p[1]).collect();
        let shifted: Vec<f64> = target.iter().map(|v| v + 5.0).collect();
        let e = relative_l2(&mesh, &shifted, &target, Shift::BestConstant).expect("metric");
        assert!(e < 1e-12, "{e}");
        let e = relative_l2(&mesh, &shifted, &target, Shift::None).expect("metric");
        assert!(e > 1.0, "{e}");
    }

    #[test]
    fn policy_distance_is_zero_for_scaled_fields_and_two_for_negated() {
        let mesh = two_triangles();
        let target: Vec<f64> = mesh.nodes.iter().map(|p| p[0] - 0.5 * p[1]).collect();
        let scaled: Vec<f64> = target.iter().map(|v| 3.0 * v + 1.0).collect();
        let negated: Vec<f64> = target.iter().map(|v| -v).collect();
        let d = policy_cosine_distance(&mesh, &scaled, &target).expect("metric");
        assert!(d.abs() < 1e-12);
        let d = policy_cosine_distance(&mesh, &negated, &target).expect("metric");
        assert!((d - 2.0).abs() < 1e-12);
    }
}
