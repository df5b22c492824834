//! Second-order convergence of the discrete desirability operator.
//!
//! `A(k, c) = d0ᵀ M1(k) d0 + M0(c)` discretises `−∇·(k∇u) + c u = f` with the natural
//! (homogeneous Neumann) boundary condition. On the unit square `u = cos πx cos πy` has
//! `∂u/∂n = 0` on every side, so for any smooth `k`, `c` it is the exact solution for
//! `f = −k Δu − ∇k·∇u + c u`. Lowest-order elements must converge at second order in
//! L2 under uniform refinement of a (smoothly warped, hence irregular) mesh, for both
//! Hodge variants; a wrong sign, a wrong edge average or a wrong mass breaks the rate.

use crate::common;

use std::f64::consts::PI;

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::Llt;
use faer::sparse::SparseColMat;
use faer::{Mat, Side};
use groundstation::fem::{sparse_matvec, Operators, Variant};
use groundstation::mesh::Mesh;

fn exact(p: [f64; 2]) -> f64 {
    (PI * p[0]).cos() * (PI * p[1]).cos()
}

fn conductivity(p: [f64; 2]) -> f64 {
    1.0 + 0.5 * p[0] * p[1] + 0.3 * (2.0 * p[0]).sin()
}

fn cost(p: [f64; 2]) -> f64 {
    2.0 + p[0] - 0.5 * p[1] * p[1]
}

/// `f = −k Δu − ∇k·∇u + c u` for the fields above.
fn source(p: [f64; 2]) -> f64 {
    let [x, y] = p;
    let u = exact(p);
    let ux = -PI * (PI * x).sin() * (PI * y).cos();
    let uy = -PI * (PI * x).cos() * (PI * y).sin();
    let lap = -2.0 * PI * PI * u;
    let kx = 0.5 * y + 0.6 * (2.0 * x).cos();
    let ky = 0.5 * x;
    -conductivity(p) * lap - (kx * ux + ky * uy) + cost(p) * u
}

fn mass_apply(m: &SparseColMat<usize, f64>, x: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    sparse_matvec(m.symbolic(), m.val(), x, &mut y);
    y
}

fn mass_norm(m: &SparseColMat<usize, f64>, x: &[f64]) -> f64 {
    let mx = mass_apply(m, x);
    x.iter().zip(&mx).map(|(a, b)| a * b).sum::<f64>().sqrt()
}

/// Relative L2 error (in the consistent mass norm) of the discrete solution on `mesh`.
fn relative_l2_error(mesh: &Mesh, variant: Variant) -> f64 {
    let ops = Operators::assemble(mesh);
    let n = mesh.node_count();
    let at_nodes =
        |f: fn([f64; 2]) -> f64| -> Vec<f64> { mesh.nodes.iter().map(|&p| f(p)).collect() };
    let (k, c, f, u) = (
        at_nodes(conductivity),
        at_nodes(cost),
        at_nodes(source),
        at_nodes(exact),
    );
    let a = ops
        .system_matrix(variant, &k, &c)
        .expect("coefficients fit the mesh");
    let b = match variant {
        Variant::Whitney => mass_apply(&ops.mass0, &f),
        Variant::Diagonal => f
            .iter()
            .zip(&ops.mass0_lumped)
            .map(|(f, m)| f * m)
            .collect(),
    };
    let llt: Llt<usize, f64> = a.as_ref().sp_cholesky(Side::Lower).expect("A is SPD");
    let z = llt.solve(Mat::<f64>::from_fn(n, 1, |i, _| b[i]));
    let err: Vec<f64> = (0..n).map(|i| z[(i, 0)] - u[i]).collect();
    mass_norm(&ops.mass0, &err) / mass_norm(&ops.mass0, &u)
}

fn observed_orders(variant: Variant) -> Vec<f64> {
    let errors: Vec<f64> = [8, 16, 32, 64]
        .iter()
        .map(|&n| relative_l2_error(&common::unit_square(n, 0.08), variant))
        .collect();
    println!("{variant:?}: relative L2 errors {errors:?}");
    errors.windows(2).map(|w| (w[0] / w[1]).log2()).collect()
}

#[test]
fn whitney_neumann_problem_converges_at_second_order() {
    let orders = observed_orders(Variant::Whitney);
    println!("Whitney orders {orders:?}");
    assert!(orders.iter().all(|&p| p >= 1.8), "orders {orders:?}");
}

#[test]
fn diagonal_neumann_problem_converges_at_second_order() {
    let orders = observed_orders(Variant::Diagonal);
    println!("Diagonal orders {orders:?}");
    assert!(orders.iter().all(|&p| p >= 1.8), "orders {orders:?}");
}
