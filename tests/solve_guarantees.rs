//! The planner guarantees of the elliptic solve, checked on random coefficient fields.
//!
//! With the `Diagonal` variant `A = d0ᵀ ⋆1(k) d0 + M0_lumped(c)` is a Stieltjes
//! M-matrix for all `k, c > 0` (non-negative cotangent weights on these right-triangle
//! meshes). At a node `i` outside the goal, `(A z)_i = 0` reads
//! `z_i = Σ_j w_ij z_j / (Σ_j w_ij + c_i m_i)`, so `z_i` is strictly below its largest
//! neighbour: `z > 0`, `max z` is attained on the goal (maximum principle), and
//! `V = −log z` has no local minimum outside the goal, whatever the learned fields are.
//! The paper's consistent `Whitney` variant has positive off-diagonals in `M0` and `M1`,
//! so the same properties can fail; that rate is measured and printed, not asserted.
//!
//! The dynamic-range test checks the other half of the contract: where the solver
//! trusts `z`, `V` must be right, and where `z` is beyond resolution it must say so.

use crate::common;

use groundstation::fem::{Operators, Variant};
use groundstation::mesh::Mesh;
use groundstation::scene::Goal;
use groundstation::solve::{GoalCondition, Solution, SolveError, Solver};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, LogNormal};

/// Log-normal nodal fields, independent per node, median 1, log-standard deviation 2.5.
fn random_fields(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    random_fields_with_sigma(n, seed, 2.5)
}

fn random_fields_with_sigma(n: usize, seed: u64, sigma: f64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dist = LogNormal::new(0.0, sigma).expect("valid log-normal");
    let k = (0..n).map(|_| dist.sample(&mut rng)).collect();
    let c = (0..n).map(|_| dist.sample(&mut rng)).collect();
    (k, c)
}

fn room_goal() -> Goal {
    Goal {
        position: [0.5, 2.5],
        radius_m: 0.15,
    }
}

fn neighbours(mesh: &Mesh) -> Vec<Vec<usize>> {
    let mut out = vec![Vec::new(); mesh.node_count()];
    for &[i, j] in &mesh.edges {
        out[i as usize].push(j as usize);
        out[j as usize].push(i as usize);
    }
    out
}

/// Trusted non-goal nodes with no neighbour of strictly lower `V`.
fn spurious_minima(sol: &Solution, adjacency: &[Vec<usize>]) -> Vec<usize> {
    let mut is_goal = vec![false; sol.z.len()];
    for &g in &sol.goal_nodes {
        is_goal[g as usize] = true;
    }
    (0..sol.z.len())
        .filter(|&i| sol.trusted[i] && !is_goal[i])
        .filter(|&i| adjacency[i].iter().all(|&j| sol.value[j] >= sol.value[i]))
        .collect()
}

fn goal_conditions() -> [GoalCondition; 2] {
    [
        GoalCondition::Forcing { goal: room_goal() },
        GoalCondition::Dirichlet { goal: room_goal() },
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn diagonal_variant_is_positive_with_maximum_on_goal_and_no_spurious_minima(
        seed in any::<u64>()
    ) {
        let mesh = common::u_room(0.1);
        let adjacency = neighbours(&mesh);
        let mut solver = Solver::new(&mesh, Variant::Diagonal).expect("solver");
        let (k, c) = random_fields(mesh.node_count(), seed);
        for goal in goal_conditions() {
            let sol = solver.solve(&k, &c, &goal).expect("Diagonal solve succeeds");
            let z_goal = sol.goal_nodes.iter().map(|&g| sol.z[g as usize]).fold(0.0, f64::max);
            for (i, &z) in sol.z.iter().enumerate() {
                prop_assert!(z > 0.0, "z[{}] = {:e} on {:?}", i, z, goal);
                prop_assert!(z <= z_goal, "z[{}] = {:e} above goal max {:e}", i, z, z_goal);
            }
            let minima = spurious_minima(&sol, &adjacency);
            prop_assert!(minima.is_empty(), "local minima of V at {:?} on {:?}", minima, goal);
            prop_assert!(sol.value.iter().zip(&sol.trusted).all(|(v, &t)| !t || *v >= 0.0));
        }
    }

    #[test]
    fn system_matrix_is_symmetric_positive_definite(seed in any::<u64>()) {
        let mesh = common::u_room(0.25);
        let ops = Operators::assemble(&mesh);
        let (k, c) = random_fields(mesh.node_count(), seed);
        for variant in [Variant::Diagonal, Variant::Whitney] {
            let a = ops.system_matrix(variant, &k, &c).expect("A").as_ref().to_dense();
            let n = a.nrows();
            for i in 0..n {
                for j in 0..n {
                    prop_assert_eq!(a[(i, j)], a[(j, i)]);
                }
            }
            let eig = a.self_adjoint_eigenvalues(faer::Side::Lower).expect("eigenvalues");
            let (lo, hi) = eig.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| (lo.min(e), hi.max(e)));
            prop_assert!(lo > 1e-14 * hi, "{:?}: eigenvalues in [{:e}, {:e}]", variant, lo, hi);
        }
    }
}

/// Fields (of `fields` seeds) for which some solve breaks positivity or has a spurious
/// minimum, solves with `z ≤ 0` or a `NonPositive` error, solves with spurious minima.
fn whitney_failures(mesh: &Mesh, sigma: f64, fields: u64) -> (usize, usize, usize) {
    let adjacency = neighbours(mesh);
    let mut solver = Solver::new(mesh, Variant::Whitney).expect("solver");
    let (mut failed, mut nonpositive, mut with_minima) = (0, 0, 0);
    for seed in 0..fields {
        let (k, c) = random_fields_with_sigma(mesh.node_count(), seed, sigma);
        let mut bad = false;
        for goal in goal_conditions() {
            match solver.solve(&k, &c, &goal) {
                Ok(sol) => {
                    if sol.z.iter().any(|&z| z <= 0.0) {
                        nonpositive += 1;
                        bad = true;
                    }
                    if !spurious_minima(&sol, &adjacency).is_empty() {
                        with_minima += 1;
                        bad = true;
                    }
                }
                Err(SolveError::NonPositive { .. }) => {
                    nonpositive += 1;
                    bad = true;
                }
                Err(e) => panic!("unexpected Whitney failure: {e}"),
            }
        }
        failed += usize::from(bad);
    }
    (failed, nonpositive, with_minima)
}

#[test]
fn whitney_variant_guarantee_failure_rate_is_measured() {
    let mesh = common::u_room(0.1);
    let fields = 40;
    for sigma in [1.0, 2.5] {
        let (failed, nonpositive, with_minima) = whitney_failures(&mesh, sigma, fields);
        println!(
            "Whitney on U room, log-normal sigma {sigma}: {failed}/{fields} fields break a \
             guarantee ({nonpositive} solves with z <= 0, {with_minima} with spurious minima, \
             of {} solves)",
            2 * fields
        );
    }
}

/// `V` of the discrete three-point scheme on `[0, L]`, `z_0 = 1`, Neumann at `L`:
/// `z_i = cosh(θ(n − i)) / cosh(θ n)`, `cosh θ = 1 + μ²h²/2`, in overflow-free form.
fn discrete_1d_value(i: f64, n: f64, theta: f64) -> f64 {
    theta * i - ((-2.0 * theta * (n - i)).exp().ln_1p() - (-2.0 * theta * n).exp().ln_1p())
}

/// `V = −ln(cosh(μ(L − x)) / cosh(μ L))` of `k z'' = c z`, `z(0) = 1`, `z'(L) = 0`.
fn analytic_1d_value(x: f64, length: f64, mu: f64) -> f64 {
    discrete_1d_value(x, length, mu)
}

#[test]
fn long_corridor_far_end_is_untrusted_and_trusted_value_matches_1d_solution() {
    let (length, width, h) = (80.0, 0.05, 0.025);
    let (k0, c0): (f64, f64) = (0.01, 1.0);
    let mu = (c0 / k0).sqrt();
    let theta = (1.0 + 0.5 * mu * mu * h * h).acosh();
    let cells = length / h;
    let mesh = common::corridor(length, width, h);
    let n = mesh.node_count();
    // Centre just outside the x = 0 end: the disk holds exactly that column of nodes.
    let goal = Goal {
        position: [-0.5 * h, 0.5 * width],
        radius_m: 1.2 * h,
    };
    let mut solver = Solver::new(&mesh, Variant::Diagonal).expect("solver");
    for condition in [
        GoalCondition::Dirichlet { goal },
        GoalCondition::Forcing { goal },
    ] {
        let sol = solver
            .solve(&vec![k0; n], &vec![c0; n], &condition)
            .expect("solve");
        assert_eq!(sol.goal_nodes.len(), 3);
        // The forcing is spread over the goal column by the lumped masses, which differ
        // across it, so a transverse mode (decaying like exp(−πx/width)) shifts z_ref:
        // V then matches the 1-D solution up to a constant, taken at x = 1 m, and is
        // compared from x = 0.5 m on. The Dirichlet goal has neither.
        let (offset, compare_from_m) = match condition {
            GoalCondition::Dirichlet { .. } => (0.0, 0.0),
            GoalCondition::Forcing { .. } => {
                let at = mesh
                    .nodes
                    .iter()
                    .position(|p| (p[0] - 1.0).abs() < 0.5 * h && p[1] == 0.0)
                    .expect("corridor has a node at (1, 0)");
                (
                    sol.value[at] - discrete_1d_value(1.0 / h, cells, theta),
                    0.5,
                )
            }
        };
        let (mut trusted_max_x, mut untrusted_min_x) = (0.0f64, f64::INFINITY);
        for (i, p) in mesh.nodes.iter().enumerate() {
            let x = p[0];
            let exact_discrete = discrete_1d_value(x / h, cells, theta);
            let exact = analytic_1d_value(x, length, mu);
            if sol.trusted[i] {
                trusted_max_x = trusted_max_x.max(x);
                if x < compare_from_m {
                    continue;
                }
                let v = sol.value[i] - offset;
                assert!(
                    (v - exact_discrete).abs() <= 1e-6 * (1.0 + exact_discrete),
                    "{condition:?}: V({x}) = {v}, discrete solution {exact_discrete}"
                );
                assert!(
                    (v - exact).abs() <= 5e-3 * exact + 1e-9,
                    "{condition:?}: V({x}) = {v}, analytic {exact}"
                );
            } else {
                untrusted_min_x = untrusted_min_x.min(x);
                assert!(sol.value[i].is_infinite());
            }
        }
        println!(
            "{condition:?}: trusted up to x = {trusted_max_x} m (V = {:.0}), untrusted from \
             x = {untrusted_min_x} m",
            analytic_1d_value(trusted_max_x, length, mu)
        );
        assert!(
            untrusted_min_x > trusted_max_x,
            "trust is not a prefix of the corridor"
        );
        assert!(
            untrusted_min_x < length,
            "far end of the corridor is trusted"
        );
        // Everything down to z ≈ 1e-250 (V ≈ 575) is resolved.
        assert!(analytic_1d_value(trusted_max_x, length, mu) > 575.0);
    }
}

#[test]
fn coefficient_gradients_match_central_differences() {
    let mesh = common::u_room(0.25);
    let n = mesh.node_count();
    let (k, c) = random_fields(n, 7);
    let (k, c): (Vec<f64>, Vec<f64>) = (
        k.iter().map(|v| v.powf(0.2)).collect(),
        c.iter().map(|v| v.powf(0.2)).collect(),
    );
    let weights: Vec<f64> = (0..n).map(|i| ((i * 37 % 11) as f64 - 5.0) / 5.0).collect();
    let goal = Goal {
        position: [0.5, 2.5],
        radius_m: 0.3,
    };
    // At the paper's temperature and at ε = 0.4 m (the system carries c / ε²).
    for (variant, temperature_m) in [
        (Variant::Diagonal, 1.0),
        (Variant::Whitney, 1.0),
        (Variant::Diagonal, 0.4),
    ] {
        for condition in [
            GoalCondition::Forcing { goal },
            GoalCondition::Dirichlet { goal },
        ] {
            let new_solver = || {
                Solver::new(&mesh, variant)
                    .and_then(|s| s.with_temperature(temperature_m))
                    .expect("solver")
            };
            let mut solver = new_solver();
            let sol = solver.solve(&k, &c, &condition).expect("solve");
            let dl_dz: Vec<f64> = sol.z.iter().zip(&weights).map(|(z, w)| w / z).collect();
            let lambda = solver.adjoint(&dl_dz).expect("adjoint");
            let (dk, dc) = solver
                .coefficient_gradients(&sol.z, &lambda)
                .expect("gradients");
            // L(z) = Σ w_i ln z_i, re-solved on a second solver for the differences.
            let mut fd_solver = new_solver();
            let mut loss = |k: &[f64], c: &[f64]| -> f64 {
                let sol = fd_solver.solve(k, c, &condition).expect("solve");
                sol.z.iter().zip(&weights).map(|(z, w)| w * z.ln()).sum()
            };
            for i in [0, n / 3, n / 2, n - 1] {
                let h = 1e-6 * k[i];
                let (mut kp, mut km) = (k.clone(), k.clone());
                kp[i] += h;
                km[i] -= h;
                let fd = (loss(&kp, &c) - loss(&km, &c)) / (2.0 * h);
                assert!(
                    (fd - dk[i]).abs()
                        <= 1e-5 * (fd.abs() + dk.iter().map(|v| v.abs()).fold(0.0, f64::max)),
                    "{variant:?} ε {temperature_m} {condition:?}: dL/dk[{i}] = {}, finite difference {fd}",
                    dk[i]
                );
                let h = 1e-6 * c[i];
                let (mut cp, mut cm) = (c.clone(), c.clone());
                cp[i] += h;
                cm[i] -= h;
                let fd = (loss(&k, &cp) - loss(&k, &cm)) / (2.0 * h);
                assert!(
                    (fd - dc[i]).abs()
                        <= 1e-5 * (fd.abs() + dc.iter().map(|v| v.abs()).fold(0.0, f64::max)),
                    "{variant:?} ε {temperature_m} {condition:?}: dL/dc[{i}] = {}, finite difference {fd}",
                    dc[i]
                );
            }
        }
    }
}
