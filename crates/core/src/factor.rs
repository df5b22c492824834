//! Factor: one symbolic Cholesky analysis per mesh, shared by every symmetric positive
//! definite system this crate solves on it.
//!
//! Takes a [`Mesh`] (or its assembled [`Operators`]); hands on a [`MeshSystem`], the
//! operators together with the symbolic factorization of their node pattern, to
//! `features` (the shifted Laplacian `L + σD` of the eigensolver, the Dirichlet Laplacian
//! of the Poisson depth, the reaction operator `L + cD` of the goal embedding) and to
//! `solve` (`A(k, c)` at every plan and training step). All of them live on one sparsity
//! pattern, the node adjacency graph with its diagonal ([`SystemPattern`]), so the
//! fill-reducing ordering (AMD), the elimination tree and the supernode partition are
//! computed once, in [`MeshSystem::new`]; each [`Cholesky`] is numeric work only.
//!
//! Conditions that remove unknowns keep the pattern: a Dirichlet node's row and column
//! are replaced by the identity ([`MeshSystem::pin_nodes`]) instead of being cut out,
//! which leaves the other unknowns' system, and so their solution, exactly as the
//! reduced one.

use std::sync::Arc;

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky,
    SymbolicCholeskyRaw, SymmetricOrdering,
};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::SparseColMatRef;
use faer::{Conj, MatMut, Par, Side};
use thiserror::Error;

use crate::fem::{for_each_entry, Operators, SystemPattern};
use crate::mesh::Mesh;

/// Errors from the shared factorization.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FactorError {
    /// The symbolic analysis failed (faer's message).
    #[error("symbolic Cholesky analysis failed: {0}")]
    Symbolic(String),
    /// The matrix is not (numerically) positive definite (faer's message).
    #[error("the matrix is not positive definite: {0}")]
    NotPositiveDefinite(String),
    /// A value array does not fit the pattern.
    #[error("{got} values for a pattern of {expected} entries")]
    Length {
        /// Values given.
        got: usize,
        /// Entries of the pattern.
        expected: usize,
    },
}

/// Which factorization kind the symbolic analysis picks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FactorKind {
    /// faer's choice from the predicted flop count per nonzero (the default).
    #[default]
    Auto,
    /// Column by column (best for very sparse factors).
    Simplicial,
    /// Dense blocks of columns with the same structure: matrix–matrix kernels, and
    /// block triangular solves that amortize the factor's memory traffic over many
    /// right-hand sides.
    Supernodal,
}

/// What a factor will mostly be used for, which decides its structure (both share the
/// one fill-reducing ordering of the mesh).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FactorUse {
    /// Many solves per factorization (the eigensolver's block sweeps, the features):
    /// the analysis's own choice ([`FactorKind`]), on this project's 2D meshes the
    /// simplicial factor, whose triangular sweeps are the fastest.
    Solves,
    /// A refactor per use with few solves (`A(k, c)` at every plan and training step):
    /// the supernodal factor, whose numeric factorization runs dense block kernels
    /// (on case1 at 19.6k nodes 18 ms against 25 ms simplicial, with solves 2.8 ms
    /// against 1.9 ms; `crates/core/examples/factor_probe.rs`).
    Refactors,
}

/// The geometric operators of one mesh and the symbolic Cholesky of their node pattern.
#[derive(Debug)]
pub struct MeshSystem {
    ops: Operators,
    symbolic: SymbolicCholesky<usize>,
    /// The supernodal structure on the same ordering, made at the first
    /// [`FactorUse::Refactors`] factor.
    refactor_symbolic: std::sync::OnceLock<Result<SymbolicCholesky<usize>, FactorError>>,
}

impl MeshSystem {
    /// Assembles the operators of `mesh` and analyses their pattern once.
    pub fn new(mesh: &Mesh) -> Result<Arc<Self>, FactorError> {
        Self::from_operators(Operators::assemble(mesh), FactorKind::Auto)
    }

    /// Analyses the pattern of operators already assembled, with the factorization kind
    /// `kind`.
    pub fn from_operators(ops: Operators, kind: FactorKind) -> Result<Arc<Self>, FactorError> {
        let threshold = match kind {
            FactorKind::Auto => SupernodalThreshold::AUTO,
            FactorKind::Simplicial => SupernodalThreshold::FORCE_SIMPLICIAL,
            FactorKind::Supernodal => SupernodalThreshold::FORCE_SUPERNODAL,
        };
        let symbolic = factorize_symbolic_cholesky(
            ops.system_pattern().symbolic().as_ref(),
            Side::Lower,
            SymmetricOrdering::Amd,
            CholeskySymbolicParams {
                supernodal_flop_ratio_threshold: threshold,
                ..Default::default()
            },
        )
        .map_err(|e| FactorError::Symbolic(format!("{e:?}")))?;
        Ok(Arc::new(Self {
            ops,
            symbolic,
            refactor_symbolic: std::sync::OnceLock::new(),
        }))
    }

    /// The symbolic structure for `usage`.
    fn symbolic_for(&self, usage: FactorUse) -> Result<&SymbolicCholesky<usize>, FactorError> {
        match usage {
            FactorUse::Solves => Ok(&self.symbolic),
            FactorUse::Refactors if self.is_supernodal() => Ok(&self.symbolic),
            FactorUse::Refactors => self
                .refactor_symbolic
                .get_or_init(|| {
                    let ordering = match self.symbolic.perm() {
                        Some(perm) => SymmetricOrdering::Custom(perm),
                        None => SymmetricOrdering::Identity,
                    };
                    factorize_symbolic_cholesky(
                        self.pattern().symbolic().as_ref(),
                        Side::Lower,
                        ordering,
                        CholeskySymbolicParams {
                            supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SUPERNODAL,
                            ..Default::default()
                        },
                    )
                    .map_err(|e| FactorError::Symbolic(format!("{e:?}")))
                })
                .as_ref()
                .map_err(Clone::clone),
        }
    }

    /// The geometric operators.
    pub fn operators(&self) -> &Operators {
        &self.ops
    }

    /// The node pattern every system here lives on.
    pub fn pattern(&self) -> &SystemPattern {
        self.ops.system_pattern()
    }

    /// Number of nodes.
    pub fn node_count(&self) -> usize {
        self.ops.node_count()
    }

    /// True when the analysis chose the supernodal factorization.
    pub fn is_supernodal(&self) -> bool {
        matches!(self.symbolic.raw(), SymbolicCholeskyRaw::Supernodal(_))
    }

    /// Values of `L + s · diag(d)` on the pattern (`L` the stiffness).
    pub fn shifted_stiffness(&self, scale: f64, diagonal: &[f64]) -> Vec<f64> {
        let mut values = self.ops.stiffness.val().to_vec();
        for (i, &d) in diagonal.iter().enumerate() {
            values[self.pattern().diagonal_slot(i)] += scale * d;
        }
        values
    }

    /// Replaces the rows and columns of the nodes where `pinned` is true by the
    /// identity, in `values` laid out on the pattern.
    pub fn pin_nodes(&self, pinned: &[bool], values: &mut [f64]) {
        for_each_entry(self.pattern().symbolic().as_ref(), |slot, row, col| {
            if pinned[row] || pinned[col] {
                values[slot] = if row == col { 1.0 } else { 0.0 };
            }
        });
    }

    /// The numeric Cholesky factor of the matrix with `values` on the pattern (lower
    /// triangle read), factored and solved with `par`, for many solves
    /// ([`FactorUse::Solves`]).
    pub fn factor(self: &Arc<Self>, values: &[f64], par: Par) -> Result<Cholesky, FactorError> {
        self.factor_for(FactorUse::Solves, values, par)
    }

    /// As [`MeshSystem::factor`], with the structure suited to `usage`.
    pub fn factor_for(
        self: &Arc<Self>,
        usage: FactorUse,
        values: &[f64],
        par: Par,
    ) -> Result<Cholesky, FactorError> {
        let symbolic = self.symbolic_for(usage)?;
        let scratch = symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default());
        let mut factor = Cholesky {
            l_values: vec![0.0; symbolic.len_val()],
            factor_scratch: MemBuffer::new(scratch),
            factor_scratch_req: scratch,
            system: Arc::clone(self),
            usage,
            par,
        };
        factor.refactor(values)?;
        Ok(factor)
    }
}

/// A numeric Cholesky factor on a [`MeshSystem`]'s pattern.
pub struct Cholesky {
    system: Arc<MeshSystem>,
    l_values: Vec<f64>,
    usage: FactorUse,
    par: Par,
    /// Scratch of the numeric factorization, made once and reused by every refactor
    /// (a training step refactors each sample's system), and its size.
    factor_scratch: MemBuffer,
    factor_scratch_req: StackReq,
}

impl std::fmt::Debug for Cholesky {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cholesky")
            .field("nodes", &self.system.node_count())
            .field("factor_entries", &self.l_values.len())
            .field("usage", &self.usage)
            .field("par", &self.par)
            .finish_non_exhaustive()
    }
}

impl Clone for Cholesky {
    fn clone(&self) -> Self {
        Self {
            system: Arc::clone(&self.system),
            l_values: self.l_values.clone(),
            usage: self.usage,
            par: self.par,
            factor_scratch: MemBuffer::new(self.factor_scratch_req),
            factor_scratch_req: self.factor_scratch_req,
        }
    }
}

impl Cholesky {
    /// The system this factor belongs to.
    pub fn system(&self) -> &Arc<MeshSystem> {
        &self.system
    }

    /// Refactors in place for new `values` on the same pattern, without allocating. On
    /// failure the factor holds garbage until the next successful refactor.
    pub fn refactor(&mut self, values: &[f64]) -> Result<(), FactorError> {
        let pattern = self.system.pattern().symbolic();
        let expected = pattern.row_idx().len();
        if values.len() != expected {
            return Err(FactorError::Length {
                got: values.len(),
                expected,
            });
        }
        let symbolic = self.system.symbolic_for(self.usage)?;
        symbolic
            .factorize_numeric_llt(
                &mut self.l_values,
                SparseColMatRef::new(pattern.as_ref(), values),
                Side::Lower,
                LltRegularization::default(),
                self.par,
                MemStack::new(&mut self.factor_scratch),
                Default::default(),
            )
            .map_err(|e| FactorError::NotPositiveDefinite(format!("{e:?}")))?;
        Ok(())
    }

    /// Overwrites `rhs` (one right-hand side per column) with the solution.
    pub fn solve_in_place(&self, rhs: MatMut<'_, f64>) {
        // The structure was made when this factor was (it is never cleared).
        let Ok(symbolic) = self.system.symbolic_for(self.usage) else {
            return;
        };
        let mut stack =
            MemBuffer::new(symbolic.solve_in_place_scratch::<f64>(rhs.ncols(), self.par));
        LltRef::new(symbolic, &self.l_values).solve_in_place_with_conj(
            Conj::No,
            rhs,
            self.par,
            MemStack::new(&mut stack),
        );
    }

    /// Overwrites `x` with the solution of one right-hand side.
    pub fn solve_vec_in_place(&self, x: &mut [f64]) {
        let n = x.len();
        self.solve_in_place(MatMut::from_column_major_slice_mut(x, n, 1));
    }
}

#[cfg(test)]
mod tests {
    //! The shared analysis must factor every system on the pattern exactly as a fresh
    //! one would, and a pinned node must leave the rest of the system as the reduced one.

    use super::*;
    use crate::fem::tests::irregular_mesh;

    fn residual_norm(ops: &Operators, values: &[f64], x: &[f64], b: &[f64]) -> f64 {
        let mut ax = vec![0.0; b.len()];
        crate::fem::sparse_matvec(ops.system_pattern().symbolic().as_ref(), values, x, &mut ax);
        ax.iter()
            .zip(b)
            .map(|(p, q)| (p - q) * (p - q))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn every_kind_solves_shifted_laplacians_to_rounding() {
        let mesh = irregular_mesh();
        for kind in [
            FactorKind::Auto,
            FactorKind::Simplicial,
            FactorKind::Supernodal,
        ] {
            let system =
                MeshSystem::from_operators(Operators::assemble(&mesh), kind).expect("analysis");
            match kind {
                FactorKind::Simplicial => assert!(!system.is_supernodal()),
                FactorKind::Supernodal => assert!(system.is_supernodal()),
                FactorKind::Auto => {}
            }
            let cases = [1e-3, 1.0, 1e3]
                .into_iter()
                .flat_map(|shift| [(shift, FactorUse::Solves), (shift, FactorUse::Refactors)]);
            for (shift, usage) in cases {
                let values = system.shifted_stiffness(shift, &system.operators().mass0_lumped);
                let mut factor = system.factor_for(usage, &values, Par::Seq).expect("SPD");
                // A refactor on reused scratch, and a clone, must factor the same matrix.
                factor.refactor(&values).expect("SPD again");
                let factor = factor.clone();
                let b: Vec<f64> = (0..system.node_count()).map(|i| (i as f64).sin()).collect();
                let mut x = b.clone();
                factor.solve_vec_in_place(&mut x);
                let norm_b = b.iter().map(|v| v * v).sum::<f64>().sqrt();
                let r = residual_norm(system.operators(), &values, &x, &b);
                assert!(
                    r <= 1e-10 * norm_b,
                    "{kind:?} {usage:?} shift {shift}: residual {r:e}"
                );
            }
        }
    }

    #[test]
    fn pinned_nodes_solve_to_their_right_hand_side_and_decouple() {
        let mesh = irregular_mesh();
        let system = MeshSystem::new(&mesh).expect("analysis");
        let n = system.node_count();
        let pinned: Vec<bool> = (0..n).map(|i| mesh.boundary_node[i]).collect();
        assert!(pinned.iter().any(|&p| p) && pinned.iter().any(|&p| !p));
        let mut values = system.shifted_stiffness(0.0, &system.operators().mass0_lumped);
        system.pin_nodes(&pinned, &mut values);
        let factor = system
            .factor(&values, Par::Seq)
            .expect("Dirichlet Laplacian is SPD");
        let b: Vec<f64> = (0..n)
            .map(|i| {
                if pinned[i] {
                    0.0
                } else {
                    system.operators().mass0_lumped[i]
                }
            })
            .collect();
        let mut x = b.clone();
        factor.solve_vec_in_place(&mut x);
        for i in (0..n).filter(|&i| pinned[i]) {
            assert_eq!(x[i], 0.0, "pinned node {i}");
        }
        // The interior equations of the unpinned Laplacian hold with x = 0 on the pins.
        let stiffness = &system.operators().stiffness;
        let mut lx = vec![0.0; n];
        crate::fem::sparse_matvec(stiffness.symbolic(), stiffness.val(), &x, &mut lx);
        for i in (0..n).filter(|&i| !pinned[i]) {
            assert!(
                (lx[i] - b[i]).abs() <= 1e-12 * b[i].abs().max(1e-3),
                "node {i}"
            );
        }
    }

    #[test]
    fn wrong_length_and_indefinite_values_are_errors() {
        let system = MeshSystem::new(&irregular_mesh()).expect("analysis");
        let values = system.shifted_stiffness(1.0, &system.operators().mass0_lumped);
        assert!(matches!(
            system.factor(&values[1..], Par::Seq),
            Err(FactorError::Length { .. })
        ));
        let negated: Vec<f64> = values.iter().map(|v| -v).collect();
        assert!(matches!(
            system.factor(&negated, Par::Seq),
            Err(FactorError::NotPositiveDefinite(_))
        ));
    }
}
