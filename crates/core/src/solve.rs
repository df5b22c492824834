//! The global elliptic solve: desirability `z` from coefficient fields, and the value
//! `V = −log z` with the range over which it can be trusted.
//!
//! Takes nodal conductivity `k` and running cost `c` (from `model`) and a goal condition
//! on a mesh; hands on a [`Solution`] (nodal `z`, `V`, a per-node trust mask, timings)
//! to `field`. The system `A(k, c) z = b_G` of paper eq. (discrete_desirability) is
//! refilled into a fixed sparsity pattern and factored by a sparse Cholesky whose
//! symbolic analysis (fill-reducing ordering, elimination tree) is done once per mesh,
//! in the [`MeshSystem`] that the features share ([`Solver::on_system`]); each
//! [`Solver::solve`] is a numeric refactor and triangular solves. [`Solver::adjoint`]
//! and [`Solver::coefficient_gradients`] reuse the factor to differentiate a loss
//! through the solve.
//!
//! Dynamic range. `z` decays like `exp(−√(c/k)·distance)`, so over a room it can span
//! hundreds of orders of magnitude, and `V = −log z` is meaningful only where `z` is
//! resolved. After the solve (for `Whitney` improved by [`WHITNEY_REFINEMENT_STEPS`]
//! steps of iterative refinement) the solver bounds the error of each entry a posteriori: with `r = b − A ẑ`
//! and the rounding of that residual, `ρ = |r| + γ (|A| |ẑ| + |b|)`, the error is
//! `|z − ẑ| ≤ A⁻¹ ρ` componentwise whenever `A⁻¹ ≥ 0`, which holds for the
//! [`Variant::Diagonal`] M-matrix (for [`Variant::Whitney`] it is an estimate, to which
//! the last refinement correction is added). A node is *trusted* when that bound is below
//! [`TRUST_RELATIVE_ERROR`] of `ẑ` and `ẑ` is above [`MIN_RESOLVED_Z`] (below which the
//! residual's own products approach the subnormal range); untrusted nodes get
//! `V = +∞`, never a logarithm of rounding noise.

use std::sync::Arc;
use std::time::Instant;

use faer::Par;
use thiserror::Error;

use crate::factor::{Cholesky, FactorError, FactorUse, MeshSystem};
use crate::fem::{for_each_entry, sparse_matvec, FemError, Operators, Variant};
use crate::mesh::Mesh;
use crate::scene::Goal;

/// Iterative-refinement steps after the first triangular solve for the `Whitney`
/// variant (each: one residual and one solve), whose factor error is only normwise
/// small. The `Diagonal` variant needs none: for an M-matrix the Cholesky factor has
/// `|L||Lᵀ| = |A|`, every substitution adds terms of one sign, and the computed `z` is
/// accurate componentwise (relative to each entry, not to `max z`), which the corridor
/// test confirms down to `z ≈ 1e-280`.
pub const WHITNEY_REFINEMENT_STEPS: usize = 1;

/// A node is trusted when its a-posteriori error bound is at most this fraction of `z`,
/// so that `V = −log z` there is accurate to about this absolute amount.
pub const TRUST_RELATIVE_ERROR: f64 = 1e-6;

/// Smallest `z` (relative to nothing: absolute) that is ever trusted. Below it the
/// products `A_ij z_j` of the residual come within a few hundred orders of the
/// subnormal range, where rounding stops being relative. `−ln(1e-280) ≈ 645`.
pub const MIN_RESOLVED_Z: f64 = 1e-280;

/// Errors from the elliptic solve.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SolveError {
    /// A coefficient is not finite and strictly positive.
    #[error("{field} at node {node} is {value}; coefficients must be finite and > 0")]
    InvalidCoefficient {
        /// `"k"` or `"c"`.
        field: &'static str,
        /// Node index.
        node: usize,
        /// The offending value.
        value: f64,
    },
    /// A coefficient array does not match the mesh.
    #[error(transparent)]
    Fem(#[from] FemError),
    /// The goal disk has a non-finite centre or a negative or non-finite radius.
    #[error("goal at {position:?} with radius {radius_m} m is not a valid disk")]
    InvalidGoal {
        /// Centre, metres.
        position: [f64; 2],
        /// Radius, metres.
        radius_m: f64,
    },
    /// The mesh has no nodes.
    #[error("the mesh has no nodes")]
    EmptyMesh,
    /// The symbolic analysis or the numeric factorization failed (a non-positive
    /// pivot: the system matrix is not numerically positive definite).
    #[error(transparent)]
    Factor(#[from] FactorError),
    /// A resolved (trusted-accuracy) entry of `z` is not positive, so `V = −log z` is
    /// undefined there. Cannot happen for [`Variant::Diagonal`].
    #[error("z = {z:e} at node {node} is resolved but not positive")]
    NonPositive {
        /// Node index.
        node: usize,
        /// The computed desirability.
        z: f64,
    },
    /// An adjoint or gradient was asked for before any successful solve.
    #[error("no factorization yet: call Solver::solve first")]
    NotFactored,
    /// The temperature is not a positive finite length.
    #[error("temperature {temperature_m} m must be positive and finite")]
    InvalidTemperature {
        /// The value given, metres.
        temperature_m: f64,
    },
}

/// How the goal region enters the problem.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GoalCondition {
    /// Goal-forced problem (the paper's experiments): `b_G = M0 χ_G / (1ᵀ M0 χ_G)`, the
    /// variant's mass (lumped for `Diagonal`, consistent for `Whitney`) applied to the
    /// indicator of the goal nodes, normalised to total 1: a unit source spread
    /// uniformly over the goal disk, whatever its area or mesh resolution.
    Forcing {
        /// The goal disk.
        goal: Goal,
    },
    /// Absorbing goal (the optimal-control form): `z = 1` on the goal nodes, which are
    /// eliminated (their rows and columns replaced by the identity, keeping the matrix
    /// symmetric and the pattern unchanged).
    Dirichlet {
        /// The goal disk.
        goal: Goal,
    },
}

impl GoalCondition {
    /// The goal disk.
    pub fn goal(&self) -> Goal {
        match *self {
            Self::Forcing { goal } | Self::Dirichlet { goal } => goal,
        }
    }
}

/// The result of one solve.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// Desirability at each node (dimensionless up to the forcing's scale).
    pub z: Vec<f64>,
    /// `V_i = −ε ln(z_i / z_ref)` (ε the solver's temperature, 1 m unless set) with
    /// `z_ref` the largest `z` over the goal nodes, so the best goal node has `V = 0`
    /// (for `Dirichlet`, `z_ref = 1` and `V = −ε ln z`); `+∞` at untrusted nodes.
    pub value: Vec<f64>,
    /// True where `z` is resolved to [`TRUST_RELATIVE_ERROR`] and above
    /// [`MIN_RESOLVED_Z`].
    pub trusted: Vec<bool>,
    /// Nodes inside the goal disk (or the nearest node(s) when none lies inside).
    pub goal_nodes: Vec<u32>,
    /// Wall time of refilling `A` and the numeric factorization, milliseconds.
    pub factor_ms: f64,
    /// Wall time of the solves, refinement and error bound, milliseconds.
    pub solve_ms: f64,
}

/// The elliptic-solve pipeline stage for one mesh: the shared [`MeshSystem`], the
/// current factor and the values it was made from.
pub struct Solver {
    system: Arc<MeshSystem>,
    nodes: Vec<[f64; 2]>,
    variant: Variant,
    par: Par,
    /// The factor of `system_values`; `None` before the first successful refactor.
    factor: Option<Cholesky>,
    /// `A(k, c)` of the current factor, on the pattern.
    a_values: Vec<f64>,
    /// The factored matrix: `A` with eliminated goal rows and columns.
    system_values: Vec<f64>,
    /// `k` of the current factor.
    k: Vec<f64>,
    /// Nodes eliminated by a Dirichlet goal in the current factor.
    eliminated: Vec<bool>,
    /// The temperature ε, metres: the system carries `c / ε²` and `V = −ε ln z`.
    temperature_m: f64,
    /// `c / ε²` of the current factor.
    c_scaled: Vec<f64>,
}

impl Solver {
    /// Assembles the operators of `mesh` and analyses the sparsity of `A` once.
    pub fn new(mesh: &Mesh, variant: Variant) -> Result<Self, SolveError> {
        if mesh.node_count() == 0 {
            return Err(SolveError::EmptyMesh);
        }
        Self::on_system(mesh, MeshSystem::new(mesh)?, variant)
    }

    /// A solver on the operators and symbolic analysis of `system`, built for `mesh`
    /// (shared with the features: no assembly or ordering of its own).
    pub fn on_system(
        mesh: &Mesh,
        system: Arc<MeshSystem>,
        variant: Variant,
    ) -> Result<Self, SolveError> {
        let n = mesh.node_count();
        if n == 0 {
            return Err(SolveError::EmptyMesh);
        }
        if system.node_count() != n {
            return Err(FemError::LengthMismatch {
                what: "mesh nodes",
                got: n,
                expected: system.node_count(),
            }
            .into());
        }
        let nnz = system.pattern().nnz();
        Ok(Self {
            system,
            nodes: mesh.nodes.clone(),
            variant,
            par: Par::Seq,
            factor: None,
            a_values: vec![0.0; nnz],
            system_values: vec![0.0; nnz],
            k: Vec::new(),
            eliminated: vec![false; n],
            temperature_m: 1.0,
            c_scaled: Vec::new(),
        })
    }

    /// Solves at temperature `temperature_m` (ε, metres; default 1): the system is
    /// `d0ᵀ M1(k) d0 + M0(c / ε²)` and the value `V = −ε ln(z / z_ref)`. With `k = c = 1`
    /// that is `z ≈ exp(−d / ε)`, so `V` approaches the distance `d` as ε shrinks, and
    /// the viscous layers at walls and cut loci are about ε wide. `V` is a monotone map
    /// of `z` whatever ε is, so the guarantees on `z` (no spurious minima) hold at every
    /// temperature; the dynamic range needed grows like `exp(d_max / ε)`.
    pub fn with_temperature(mut self, temperature_m: f64) -> Result<Self, SolveError> {
        self.set_temperature(temperature_m)?;
        Ok(self)
    }

    /// Sets the temperature of the next solves ([`Solver::with_temperature`]). A new
    /// value drops the current factor, so the adjoint and the gradients are never taken
    /// at a temperature other than the factor's; the same value keeps it.
    pub fn set_temperature(&mut self, temperature_m: f64) -> Result<(), SolveError> {
        if !(temperature_m.is_finite() && temperature_m > 0.0) {
            return Err(SolveError::InvalidTemperature { temperature_m });
        }
        if temperature_m != self.temperature_m {
            self.temperature_m = temperature_m;
            self.factor = None;
        }
        Ok(())
    }

    /// The temperature ε, metres.
    pub fn temperature_m(&self) -> f64 {
        self.temperature_m
    }

    /// Uses `par` for factorization and solves (default `Par::Seq`).
    pub fn with_parallelism(mut self, par: Par) -> Self {
        self.par = par;
        self.factor = None;
        self
    }

    /// The geometric operators of the mesh.
    pub fn operators(&self) -> &Operators {
        self.system.operators()
    }

    /// The shared operators and symbolic analysis.
    pub fn system(&self) -> &Arc<MeshSystem> {
        &self.system
    }

    /// The discretization variant.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// Refactors `A(k, c)` (nodal, finite, > 0) and solves for the goal condition.
    pub fn solve(
        &mut self,
        k: &[f64],
        c: &[f64],
        goal: &GoalCondition,
    ) -> Result<Solution, SolveError> {
        let n = self.nodes.len();
        check_coefficient("k", k, n)?;
        check_coefficient("c", c, n)?;
        let goal_nodes = goal_nodes(&self.nodes, &goal.goal())?;
        let started = Instant::now();
        self.refactor(k, c, goal, &goal_nodes)?;
        let factor_ms = started.elapsed().as_secs_f64() * 1e3;

        let started = Instant::now();
        let b = self.right_hand_side(goal, &goal_nodes);
        let factor = self.factor.as_ref().ok_or(SolveError::NotFactored)?;
        let (z, error_bound) = self.refined_solve(factor, &b);
        let (value, trusted) = self.value_and_trust(&z, &error_bound, &goal_nodes)?;
        Ok(Solution {
            z,
            value,
            trusted,
            goal_nodes,
            factor_ms,
            solve_ms: started.elapsed().as_secs_f64() * 1e3,
        })
    }

    fn refactor(
        &mut self,
        k: &[f64],
        c: &[f64],
        goal: &GoalCondition,
        goal_nodes: &[u32],
    ) -> Result<(), SolveError> {
        let ops = self.system.operators();
        let inv_t2 = self.temperature_m.powi(-2);
        self.c_scaled.clear();
        self.c_scaled.extend(c.iter().map(|v| v * inv_t2));
        ops.fill_system(self.variant, k, &self.c_scaled, &mut self.a_values)?;
        self.k.clear();
        self.k.extend_from_slice(k);
        self.system_values.copy_from_slice(&self.a_values);
        self.eliminated.fill(false);
        if let GoalCondition::Dirichlet { .. } = goal {
            for &g in goal_nodes {
                self.eliminated[g as usize] = true;
            }
            self.system
                .pin_nodes(&self.eliminated, &mut self.system_values);
        }
        let refactored = match self.factor.as_mut() {
            Some(factor) => factor.refactor(&self.system_values),
            None => self
                .system
                .factor_for(FactorUse::Refactors, &self.system_values, self.par)
                .map(|f| self.factor = Some(f)),
        };
        if refactored.is_err() {
            self.factor = None;
        }
        Ok(refactored?)
    }

    /// `b` of the factored system.
    fn right_hand_side(&self, goal: &GoalCondition, goal_nodes: &[u32]) -> Vec<f64> {
        let n = self.nodes.len();
        let mut indicator = vec![0.0; n];
        for &g in goal_nodes {
            indicator[g as usize] = 1.0;
        }
        match goal {
            GoalCondition::Forcing { .. } => {
                let mut b = vec![0.0; n];
                match self.variant {
                    Variant::Diagonal => {
                        for (bi, (xi, mi)) in b
                            .iter_mut()
                            .zip(indicator.iter().zip(&self.operators().mass0_lumped))
                        {
                            *bi = xi * mi;
                        }
                    }
                    Variant::Whitney => {
                        let m = &self.operators().mass0;
                        sparse_matvec(m.symbolic(), m.val(), &indicator, &mut b);
                    }
                }
                let total: f64 = b.iter().sum();
                b.iter_mut().for_each(|v| *v /= total);
                b
            }
            GoalCondition::Dirichlet { .. } => {
                // b_F = −A_FG 1, b_G = 1.
                let pattern = self.system.pattern().symbolic();
                let mut a_g = vec![0.0; n];
                sparse_matvec(pattern.as_ref(), &self.a_values, &indicator, &mut a_g);
                (0..n)
                    .map(|i| if self.eliminated[i] { 1.0 } else { -a_g[i] })
                    .collect()
            }
        }
    }

    /// Solves the factored system with iterative refinement; returns `ẑ` and the
    /// componentwise error bound.
    fn refined_solve(&self, factor: &Cholesky, b: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = b.len();
        let mut z = b.to_vec();
        factor.solve_vec_in_place(&mut z);
        let mut correction = vec![0.0; n];
        let steps = match self.variant {
            Variant::Diagonal => 0,
            Variant::Whitney => WHITNEY_REFINEMENT_STEPS,
        };
        for _ in 0..steps {
            self.residual(b, &z, &mut correction);
            factor.solve_vec_in_place(&mut correction);
            z.iter_mut().zip(&correction).for_each(|(zi, di)| *zi += di);
        }
        let mut bound = self.rounding_bound(b, &z);
        factor.solve_vec_in_place(&mut bound);
        for (e, d) in bound.iter_mut().zip(&correction) {
            // `correction` is still zero when no step ran.
            *e = e.abs() + d.abs();
        }
        (z, bound)
    }

    /// `r = b − A' z` with the factored matrix `A'`.
    fn residual(&self, b: &[f64], z: &[f64], r: &mut [f64]) {
        let pattern = self.system.pattern().symbolic();
        sparse_matvec(pattern.as_ref(), &self.system_values, z, r);
        r.iter_mut().zip(b).for_each(|(ri, bi)| *ri = bi - *ri);
    }

    /// `ρ = |b − A' z| + γ_i (|A'| |z| + |b|)_i`, `γ_i = (nnz_i + 2) u`: the residual of
    /// `z` plus a bound on the rounding made computing it.
    fn rounding_bound(&self, b: &[f64], z: &[f64]) -> Vec<f64> {
        let n = b.len();
        let pattern = self.system.pattern().symbolic();
        let col_ptr = pattern.col_ptr();
        let mut r = vec![0.0; n];
        self.residual(b, z, &mut r);
        let mut magnitude: Vec<f64> = b.iter().map(|v| v.abs()).collect();
        for_each_entry(pattern.as_ref(), |slot, row, col| {
            magnitude[row] += (self.system_values[slot] * z[col]).abs();
        });
        let unit_roundoff = 0.5 * f64::EPSILON;
        (0..n)
            .map(|i| {
                // The pattern is symmetric, so column i's length is row i's.
                let gamma = (col_ptr[i + 1] - col_ptr[i] + 2) as f64 * unit_roundoff;
                r[i].abs() + gamma * magnitude[i]
            })
            .collect()
    }

    fn value_and_trust(
        &self,
        z: &[f64],
        error_bound: &[f64],
        goal_nodes: &[u32],
    ) -> Result<(Vec<f64>, Vec<bool>), SolveError> {
        // Resolved: clear of the range floor and of the error bound.
        let resolved = |i: usize| {
            z[i].abs() >= MIN_RESOLVED_Z && error_bound[i] <= TRUST_RELATIVE_ERROR * z[i].abs()
        };
        if let Some(node) = (0..z.len()).find(|&i| resolved(i) && z[i] < 0.0) {
            return Err(SolveError::NonPositive { node, z: z[node] });
        }
        let trusted: Vec<bool> = (0..z.len()).map(|i| resolved(i) && z[i] > 0.0).collect();
        let best = goal_nodes
            .iter()
            .map(|&g| g as usize)
            .max_by(|&a, &b| z[a].total_cmp(&z[b]))
            .ok_or(SolveError::EmptyMesh)?;
        if !trusted[best] {
            return Err(SolveError::NonPositive {
                node: best,
                z: z[best],
            });
        }
        let z_ref = z[best];
        let t = self.temperature_m;
        let value = (0..z.len())
            .map(|i| {
                if trusted[i] {
                    -t * (z[i] / z_ref).ln()
                } else {
                    f64::INFINITY
                }
            })
            .collect();
        Ok((value, trusted))
    }

    /// Solves `A' λ = rhs` with the current factor (`A'` symmetric), for the adjoint of a
    /// loss `L(z)` with `rhs = ∂L/∂z`. Entries at Dirichlet-eliminated goal nodes are
    /// ignored (their `λ` is 0, since `z` is fixed there).
    pub fn adjoint(&self, rhs: &[f64]) -> Result<Vec<f64>, SolveError> {
        let factor = self.factor.as_ref().ok_or(SolveError::NotFactored)?;
        if rhs.len() != self.nodes.len() {
            return Err(FemError::LengthMismatch {
                what: "rhs",
                got: rhs.len(),
                expected: self.nodes.len(),
            }
            .into());
        }
        let mut lambda: Vec<f64> = rhs
            .iter()
            .zip(&self.eliminated)
            .map(|(&r, &fixed)| if fixed { 0.0 } else { r })
            .collect();
        factor.solve_vec_in_place(&mut lambda);
        Ok(lambda)
    }

    /// `(∂L/∂k, ∂L/∂c)` (nodal) at the current factor's coefficients, from the solution
    /// `z` and the adjoint `λ = adjoint(∂L/∂z)`: `∂L/∂θ = −λᵀ (∂A/∂θ) z`. The forcing
    /// does not depend on (k, c); for a Dirichlet goal `λ = 0` on the goal, which
    /// accounts for the dependence of the eliminated right-hand side.
    pub fn coefficient_gradients(
        &self,
        z: &[f64],
        lambda: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>), SolveError> {
        if self.factor.is_none() {
            return Err(SolveError::NotFactored);
        }
        let (mut dk, mut dc) = self.operators().bilinear_coefficient_gradients(
            self.variant,
            &self.k,
            &self.c_scaled,
            z,
            lambda,
        )?;
        // The system carries c / ε²: ∂A/∂c = ∂A/∂(c/ε²) / ε².
        let inv_t2 = self.temperature_m.powi(-2);
        dk.iter_mut().for_each(|v| *v = -*v);
        dc.iter_mut().for_each(|v| *v = -*v * inv_t2);
        Ok((dk, dc))
    }
}

fn check_coefficient(field: &'static str, values: &[f64], n: usize) -> Result<(), SolveError> {
    if values.len() != n {
        return Err(FemError::LengthMismatch {
            what: field,
            got: values.len(),
            expected: n,
        }
        .into());
    }
    match values.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
        Some(node) => Err(SolveError::InvalidCoefficient {
            field,
            node,
            value: values[node],
        }),
        None => Ok(()),
    }
}

/// Nodes inside the closed goal disk. When none lies inside (a disk smaller than the
/// local mesh size), the node(s) nearest the centre stand in: every node within a
/// relative `1e-9` of the smallest distance, so symmetric ties keep their symmetry.
pub fn goal_nodes(nodes: &[[f64; 2]], goal: &Goal) -> Result<Vec<u32>, SolveError> {
    let [gx, gy] = goal.position;
    if !(gx.is_finite() && gy.is_finite() && goal.radius_m.is_finite() && goal.radius_m >= 0.0) {
        return Err(SolveError::InvalidGoal {
            position: goal.position,
            radius_m: goal.radius_m,
        });
    }
    let dist2: Vec<f64> = nodes
        .iter()
        .map(|p| (p[0] - gx).powi(2) + (p[1] - gy).powi(2))
        .collect();
    let r2 = goal.radius_m * goal.radius_m;
    let inside: Vec<u32> = (0..nodes.len() as u32)
        .filter(|&i| dist2[i as usize] <= r2)
        .collect();
    if !inside.is_empty() {
        return Ok(inside);
    }
    let nearest = dist2.iter().copied().fold(f64::INFINITY, f64::min);
    if !nearest.is_finite() {
        return Err(SolveError::EmptyMesh);
    }
    let tie = nearest * (1.0 + 2e-9);
    Ok((0..nodes.len() as u32)
        .filter(|&i| dist2[i as usize] <= tie)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fem::tests::irregular_mesh;

    fn goal(x: f64, y: f64, r: f64) -> Goal {
        Goal {
            position: [x, y],
            radius_m: r,
        }
    }

    #[test]
    fn rejects_nonpositive_coefficient_naming_the_node() {
        let mesh = irregular_mesh();
        let mut solver = Solver::new(&mesh, Variant::Diagonal).expect("solver");
        let n = mesh.node_count();
        let mut c = vec![1.0; n];
        c[7] = 0.0;
        let err = solver.solve(
            &vec![1.0; n],
            &c,
            &GoalCondition::Forcing {
                goal: goal(1.5, 1.0, 0.4),
            },
        );
        assert_eq!(
            err,
            Err(SolveError::InvalidCoefficient {
                field: "c",
                node: 7,
                value: 0.0
            })
        );
        let mut k = vec![1.0; n];
        k[3] = f64::NAN;
        let err = solver.solve(
            &k,
            &vec![1.0; n],
            &GoalCondition::Forcing {
                goal: goal(1.5, 1.0, 0.4),
            },
        );
        assert!(matches!(
            err,
            Err(SolveError::InvalidCoefficient {
                field: "k",
                node: 3,
                ..
            })
        ));
    }

    #[test]
    fn tiny_goal_falls_back_to_nearest_node() {
        let mesh = irregular_mesh();
        let nodes = goal_nodes(&mesh.nodes, &goal(0.76, 0.02, 0.001)).expect("goal");
        assert_eq!(nodes, vec![1]);
    }

    #[test]
    fn tied_nearest_nodes_are_all_kept() {
        let mesh = irregular_mesh();
        let nodes = goal_nodes(&mesh.nodes, &goal(0.375, 0.0, 0.01)).expect("goal");
        assert_eq!(nodes, vec![0, 1]);
    }

    #[test]
    fn dirichlet_goal_pins_z_to_one_and_value_to_zero() {
        let mesh = irregular_mesh();
        let n = mesh.node_count();
        let mut solver = Solver::new(&mesh, Variant::Whitney).expect("solver");
        let sol = solver
            .solve(
                &vec![0.5; n],
                &vec![2.0; n],
                &GoalCondition::Dirichlet {
                    goal: goal(0.0, 0.0, 0.8),
                },
            )
            .expect("solve");
        assert!(sol.goal_nodes.len() >= 3);
        for &g in &sol.goal_nodes {
            assert_eq!(sol.z[g as usize], 1.0);
            assert_eq!(sol.value[g as usize], 0.0);
        }
        assert!(sol.trusted.iter().all(|&t| t));
    }

    #[test]
    fn adjoint_before_solve_is_an_error() {
        let solver = Solver::new(&irregular_mesh(), Variant::Diagonal).expect("solver");
        assert_eq!(solver.adjoint(&[0.0; 20]), Err(SolveError::NotFactored));
    }
}
