//! The lowest eigenpairs of the Neumann Laplacian (`eigen::lowest_eigenpairs`).
//!
//! On a rectangle the spectrum is known in closed form, `π²(m²/a² + n²/b²)`, and P1
//! elements converge to it at second order in the mesh size; the shift-invert Lanczos
//! path must agree with a dense solve of the same matrices; its eigenvectors must be
//! mass-orthonormal, and the first pair of a connected domain is `λ = 0` with a constant
//! vector (`∫φ² = 1` gives `φ = 1/√area`).

use crate::common;

use faer::Mat;
use groundstation::eigen::{
    lowest_eigenpairs, lowest_eigenpairs_dense, ritz_pairs_on, EigenError, EigenOptions, EigenPairs,
};
use groundstation::factor::MeshSystem;
use groundstation::fem::Operators;
use groundstation::mesh::Mesh;
use std::f64::consts::PI;

/// The `width × height` rectangle cut into `nx × ny` cells, interior nodes moved
/// deterministically by up to `jitter` cell sizes so that no two triangles match.
fn rectangle(width: f64, height: f64, nx: usize, ny: usize, jitter: f64) -> Mesh {
    let cell = 1.0 / nx as f64;
    let (sx, sy) = (width, height / (ny as f64 * cell));
    common::grid_mesh(
        nx,
        ny,
        cell,
        true,
        |_| true,
        |[x, y]| {
            let (i, j) = ((x / cell).round(), (y / cell).round());
            let interior = i > 0.0 && i < nx as f64 && j > 0.0 && j < ny as f64;
            let s = i * 31.0 + j * 17.0;
            let (dx, dy) = if interior {
                (jitter * cell * s.sin(), jitter * cell * (1.7 * s).cos())
            } else {
                (0.0, 0.0)
            };
            [(x + dx) * sx, (y + dy) * sy]
        },
    )
}

/// Exact Neumann eigenvalues of the `a × b` rectangle, ascending.
fn rectangle_spectrum(a: f64, b: f64, count: usize) -> Vec<f64> {
    let mut all: Vec<f64> = (0..20)
        .flat_map(|m| (0..20).map(move |n| (m, n)))
        .map(|(m, n)| PI * PI * ((m * m) as f64 / (a * a) + (n * n) as f64 / (b * b)))
        .collect();
    all.sort_by(f64::total_cmp);
    all.truncate(count);
    all
}

fn solve(mesh: &Mesh, count: usize, opts: &EigenOptions) -> EigenPairs {
    let ops = Operators::assemble(mesh);
    lowest_eigenpairs(ops.stiffness.as_ref(), &ops.mass0_lumped, count, opts).expect("eigen solve")
}

/// Options that force the Lanczos path even on small meshes.
fn lanczos_only() -> EigenOptions {
    EigenOptions {
        dense_max_size: 0,
        ..EigenOptions::default()
    }
}

/// Largest entry of `ΦᵀDΦ − I`.
fn orthonormality_defect(pairs: &EigenPairs, mass: &[f64]) -> f64 {
    let v = &pairs.vectors;
    let mut worst = 0.0_f64;
    for a in 0..v.ncols() {
        for b in 0..v.ncols() {
            let dot: f64 = (0..v.nrows())
                .map(|i| v[(i, a)] * mass[i] * v[(i, b)])
                .sum();
            let target = if a == b { 1.0 } else { 0.0 };
            worst = worst.max((dot - target).abs());
        }
    }
    worst
}

#[test]
fn lanczos_matches_dense_generalized_solve() {
    let mesh = rectangle(1.0, 0.7, 24, 17, 0.2);
    let ops = Operators::assemble(&mesh);
    let count = 16;
    let dense =
        lowest_eigenpairs_dense(ops.stiffness.as_ref(), &ops.mass0_lumped, count).expect("dense");
    let lanczos = solve(&mesh, count, &lanczos_only());
    let scale = dense.values[count - 1];
    for k in 0..count {
        let err = (lanczos.values[k] - dense.values[k]).abs();
        assert!(
            err <= 1e-8 * scale,
            "λ_{k}: {} vs {}",
            lanczos.values[k],
            dense.values[k]
        );
    }
    // The aspect ratio keeps the eigenvalues distinct, so vectors agree up to sign.
    for k in 0..count {
        let dot: f64 = (0..mesh.node_count())
            .map(|i| lanczos.vectors[(i, k)] * ops.mass0_lumped[i] * dense.vectors[(i, k)])
            .sum();
        assert!(
            (dot.abs() - 1.0).abs() < 1e-6,
            "vector {k}: |⟨φ, ψ⟩_D| = {}",
            dot.abs()
        );
    }
}

#[test]
fn eigenvectors_are_mass_orthonormal_and_values_ascend() {
    let mesh = rectangle(1.3, 1.0, 30, 22, 0.25);
    let ops = Operators::assemble(&mesh);
    let pairs = solve(&mesh, 24, &lanczos_only());
    assert!(orthonormality_defect(&pairs, &ops.mass0_lumped) < 1e-8);
    assert!(pairs.values.windows(2).all(|w| w[0] <= w[1]), "ascending");
}

#[test]
fn first_pair_is_zero_with_constant_vector() {
    let mesh = rectangle(2.0, 1.0, 36, 18, 0.2);
    let ops = Operators::assemble(&mesh);
    let pairs = solve(&mesh, 8, &lanczos_only());
    assert!(
        pairs.values[0].abs() < 1e-9 * pairs.values[1],
        "λ_0 = {}",
        pairs.values[0]
    );
    let area: f64 = ops.mass0_lumped.iter().sum();
    let expected = area.sqrt().recip();
    for i in 0..mesh.node_count() {
        assert!((pairs.vectors[(i, 0)] - expected).abs() < 1e-7 * expected);
    }
}

#[test]
fn unit_square_spectrum_converges_at_second_order() {
    let count = 10;
    let exact = rectangle_spectrum(1.0, 1.0, count);
    let error = |n: usize| {
        let pairs = solve(&common::unit_square(n, 0.0), count, &lanczos_only());
        (1..count)
            .map(|k| (pairs.values[k] - exact[k]).abs() / exact[k])
            .fold(0.0_f64, f64::max)
    };
    let (e1, e2, e3) = (error(12), error(24), error(48));
    assert!(e3 < 5e-3, "relative error on the finest mesh {e3}");
    for (coarse, fine) in [(e1, e2), (e2, e3)] {
        let order = (coarse / fine).log2();
        assert!(order > 1.8, "observed order {order} ({coarse} → {fine})");
    }
}

#[test]
fn dense_fallback_serves_small_meshes() {
    let mesh = rectangle(1.0, 1.0, 6, 6, 0.1);
    let pairs = solve(&mesh, 49, &EigenOptions::default());
    assert_eq!(pairs.values.len(), 49);
    let ops = Operators::assemble(&mesh);
    assert!(orthonormality_defect(&pairs, &ops.mass0_lumped) < 1e-10);
}

#[test]
fn rejects_more_pairs_than_unknowns_and_bad_mass() {
    let mesh = rectangle(1.0, 1.0, 2, 2, 0.0);
    let ops = Operators::assemble(&mesh);
    let opts = EigenOptions::default();
    assert!(matches!(
        lowest_eigenpairs(ops.stiffness.as_ref(), &ops.mass0_lumped, 10, &opts),
        Err(EigenError::TooMany {
            requested: 10,
            size: 9
        })
    ));
    let mut mass = ops.mass0_lumped.clone();
    mass[3] = 0.0;
    assert!(matches!(
        lowest_eigenpairs(ops.stiffness.as_ref(), &mass, 3, &opts),
        Err(EigenError::BadMass { node: 3, .. })
    ));
}

#[test]
fn reports_how_many_converged() {
    let mesh = rectangle(1.0, 1.0, 24, 24, 0.2);
    let opts = EigenOptions {
        dense_max_size: 0,
        krylov_dim: 64,
        tolerance_rel: 1e-9,
        ..EigenOptions::default()
    };
    let ops = Operators::assemble(&mesh);
    match lowest_eigenpairs(ops.stiffness.as_ref(), &ops.mass0_lumped, 40, &opts) {
        Err(EigenError::NotConverged {
            converged,
            requested: 40,
            basis,
        }) => {
            assert!(converged < 40);
            assert!(basis <= 64);
        }
        other => panic!("expected non-convergence, got {other:?}"),
    }
}

#[test]
fn ritz_pairs_on_a_basis_holding_the_eigenvectors_are_the_eigenpairs() {
    let mesh = rectangle(1.3, 1.0, 18, 14, 0.2);
    let system = MeshSystem::new(&mesh).expect("pattern");
    let ops = system.operators();
    let exact =
        lowest_eigenpairs_dense(ops.stiffness.as_ref(), &ops.mass0_lumped, 12).expect("dense");
    // The 12 lowest eigenvectors mixed by a fixed diagonally dominant (so invertible)
    // matrix: the span holds them exactly, but no column is one of them.
    let mix = |k: usize, j: usize| f64::from(u8::from(k == j)) + 0.03 * ((j + 2 * k) % 3) as f64;
    let basis = Mat::from_fn(mesh.node_count(), 12, |i, j| {
        (0..12)
            .map(|k| exact.vectors[(i, k)] * mix(k, j))
            .sum::<f64>()
    });
    for refine_steps in [0, 1] {
        let ritz = ritz_pairs_on(
            &system,
            basis.clone(),
            10,
            refine_steps,
            &EigenOptions::default(),
        )
        .expect("ritz");
        for k in 0..10 {
            let (got, want) = (ritz.values[k], exact.values[k]);
            assert!(
                (got - want).abs() <= 1e-9 * (1.0 + want),
                "pair {k}: {got} against {want}"
            );
        }
        assert!(orthonormality_defect(&ritz, &ops.mass0_lumped) < 1e-10);
    }
}

#[test]
fn ritz_values_bound_the_eigenvalues_from_above_and_refinement_tightens_them() {
    let mesh = rectangle(1.3, 1.0, 18, 14, 0.2);
    let system = MeshSystem::new(&mesh).expect("pattern");
    let ops = system.operators();
    let exact =
        lowest_eigenpairs_dense(ops.stiffness.as_ref(), &ops.mass0_lumped, 8).expect("dense");
    // Smooth but inexact trial functions: low products of cosines.
    let basis = Mat::from_fn(mesh.node_count(), 16, |i, j| {
        let [x, y] = mesh.nodes[i];
        let (m, l) = (j % 4, j / 4);
        (m as f64 * 2.3 * x).cos() * (l as f64 * 2.9 * y).cos()
            + 0.05 * (x * y * (j + 1) as f64).sin()
    });
    let gap = |refine_steps: usize| {
        let ritz = ritz_pairs_on(
            &system,
            basis.clone(),
            8,
            refine_steps,
            &EigenOptions::default(),
        )
        .expect("ritz");
        (1..8)
            .map(|k| {
                let (got, want) = (ritz.values[k], exact.values[k]);
                assert!(got >= want - 1e-9 * want, "pair {k}: {got} below {want}");
                (got - want) / want
            })
            .fold(0.0, f64::max)
    };
    let (rough, refined) = (gap(0), gap(1));
    assert!(
        refined < 0.5 * rough,
        "refined {refined:e} against {rough:e}"
    );
}
