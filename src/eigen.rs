//! Eigen: the lowest eigenpairs of the mesh Laplacian, for the spectral features.
//!
//! Takes the cotangent stiffness matrix `L` and the lumped (diagonal) mass `D` that `fem`
//! assembles; hands on the lowest `count` pairs of the generalized problem
//! `L φ = λ D φ` (homogeneous Neumann conditions), eigenvalues ascending and eigenvectors
//! `D`-orthonormal (`φ_iᵀ D φ_j = δ_ij`), which `features` turns into heat kernel
//! signatures.
//!
//! Method: shift-invert Lanczos. `L` is singular under Neumann conditions (constants lie
//! in its kernel), so a small shift `σ > 0` is added: the symmetric operator
//! `S = D^{1/2} (L + σD)^{-1} D^{1/2}` has eigenvalues `1/(λ + σ)` and eigenvectors
//! `D^{1/2} φ`, so the lowest `λ` become the largest eigenvalues of `S`, which
//! faer's restarted Krylov–Schur/Lanczos solver finds quickly. `S` is applied through one
//! sparse Cholesky factor of `L + σD`, computed once. Meshes too small for a Krylov
//! subspace fall back to a dense solve of `D^{-1/2} L D^{-1/2} ψ = λ ψ`.
//!
//! Scales: `σ`, the tolerance and the starting vector are all set relative to the Weyl
//! estimate `λ_k ≈ 4πk / area`, so the same options serve a 1 m and a 10 m arena.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::solvers::Solve;
use faer::matrix_free::eigen::{
    partial_self_adjoint_eigen, partial_self_adjoint_eigen_scratch, PartialEigenParams,
};
use faer::matrix_free::LinOp;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, SparseColMatRef, Triplet};
use faer::{Mat, MatMut, MatRef, Par, Side};
use thiserror::Error;

/// Errors from the eigensolver.
#[derive(Debug, Error)]
pub enum EigenError {
    /// The stiffness and mass do not describe one square problem.
    #[error("stiffness is {rows}×{cols} but the lumped mass has {mass} entries")]
    Shape {
        /// Rows of the stiffness matrix.
        rows: usize,
        /// Columns of the stiffness matrix.
        cols: usize,
        /// Entries of the lumped mass.
        mass: usize,
    },
    /// A lumped mass entry is not positive and finite.
    #[error("lumped mass of node {node} is {value}, expected a positive finite value")]
    BadMass {
        /// Node index.
        node: usize,
        /// The offending mass, square metres.
        value: f64,
    },
    /// More eigenpairs were asked for than the problem has.
    #[error("asked for {requested} eigenpairs of a problem with {size} unknowns")]
    TooMany {
        /// Requested count.
        requested: usize,
        /// Problem size.
        size: usize,
    },
    /// An option is out of range.
    #[error("eigen option `{key}` is invalid: {reason}")]
    InvalidOption {
        /// Name of the option field.
        key: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The Cholesky factorization of `L + σD` failed (not positive definite).
    #[error("Cholesky factorization of L + σD failed: {0}")]
    Factorization(String),
    /// The dense fallback failed.
    #[error("dense eigen decomposition failed: {0}")]
    Dense(String),
    /// Lanczos stopped before all requested pairs met the tolerance.
    #[error("only {converged} of {requested} eigenpairs converged within {restarts} restarts")]
    NotConverged {
        /// Pairs that met the tolerance.
        converged: usize,
        /// Pairs asked for.
        requested: usize,
        /// Restart limit that was hit.
        restarts: usize,
    },
}

/// Tuning of the shift-invert Lanczos solve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EigenOptions {
    /// Shift `σ` as a fraction of the Weyl estimate of the first nonzero eigenvalue,
    /// `4π / area` (default 0.05). Must be positive: `L` alone is singular.
    pub shift_rel: f64,
    /// Largest Krylov subspace dimension; 0 picks `max(2·count, count + 48)`
    /// (default 0). Larger means fewer restarts but costlier orthogonalization.
    pub krylov_dim: usize,
    /// Convergence tolerance on the Ritz residual, relative to the estimated magnitude
    /// of the smallest wanted eigenvalue of `S` (default 1e-9). The relative error of
    /// each eigenvalue is at most about this.
    pub tolerance_rel: f64,
    /// Restart limit of the Krylov–Schur iteration (default 200).
    pub max_restarts: usize,
    /// Problems with at most this many unknowns are solved densely (default 400).
    pub dense_max_size: usize,
}

impl Default for EigenOptions {
    fn default() -> Self {
        Self {
            shift_rel: 0.05,
            krylov_dim: 0,
            tolerance_rel: 1e-9,
            max_restarts: 200,
            dense_max_size: 400,
        }
    }
}

impl EigenOptions {
    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), EigenError> {
        if !(self.shift_rel.is_finite() && self.shift_rel > 0.0) {
            return Err(EigenError::InvalidOption {
                key: "shift_rel",
                reason: format!("{} is not a positive finite number", self.shift_rel),
            });
        }
        if !(self.tolerance_rel.is_finite() && self.tolerance_rel > 0.0) {
            return Err(EigenError::InvalidOption {
                key: "tolerance_rel",
                reason: format!("{} is not a positive finite number", self.tolerance_rel),
            });
        }
        if self.max_restarts == 0 {
            return Err(EigenError::InvalidOption {
                key: "max_restarts",
                reason: "must be at least 1".into(),
            });
        }
        Ok(())
    }
}

/// The lowest eigenpairs of `L φ = λ D φ`.
#[derive(Debug, Clone)]
pub struct EigenPairs {
    /// Eigenvalues ascending, 1/m² (the first is ≈ 0 under Neumann conditions).
    pub values: Vec<f64>,
    /// Eigenvectors as columns (N × count), `D`-orthonormal; each is signed so that its
    /// entry of largest magnitude is positive.
    pub vectors: Mat<f64>,
}

/// The lowest `count` eigenpairs of `stiffness φ = λ diag(mass_lumped) φ`.
///
/// `stiffness` must be symmetric positive semidefinite with a one-dimensional kernel or
/// none (a connected mesh); only its lower triangle is read.
pub fn lowest_eigenpairs(
    stiffness: SparseColMatRef<'_, usize, f64>,
    mass_lumped: &[f64],
    count: usize,
    opts: &EigenOptions,
) -> Result<EigenPairs, EigenError> {
    opts.validate()?;
    let n = mass_lumped.len();
    check_problem(stiffness, mass_lumped, count)?;
    if count == 0 {
        return Ok(EigenPairs {
            values: Vec::new(),
            vectors: Mat::zeros(n, 0),
        });
    }
    let krylov_dim = krylov_dimension(count, opts);
    let mut pairs = if n <= opts.dense_max_size || krylov_dim >= n {
        dense_pairs(stiffness, mass_lumped, count)?
    } else {
        shift_invert_pairs(stiffness, mass_lumped, count, krylov_dim, opts)?
    };
    normalize_signs(pairs.vectors.as_mut());
    Ok(pairs)
}

/// Checks that `stiffness` and `mass_lumped` form one problem with at least `count` pairs.
fn check_problem(
    stiffness: SparseColMatRef<'_, usize, f64>,
    mass_lumped: &[f64],
    count: usize,
) -> Result<(), EigenError> {
    let n = mass_lumped.len();
    if stiffness.nrows() != n || stiffness.ncols() != n {
        return Err(EigenError::Shape {
            rows: stiffness.nrows(),
            cols: stiffness.ncols(),
            mass: n,
        });
    }
    if let Some((node, &value)) = mass_lumped
        .iter()
        .enumerate()
        .find(|(_, m)| !(m.is_finite() && **m > 0.0))
    {
        return Err(EigenError::BadMass { node, value });
    }
    if count > n {
        return Err(EigenError::TooMany {
            requested: count,
            size: n,
        });
    }
    Ok(())
}

/// The Krylov dimension the options ask for.
fn krylov_dimension(count: usize, opts: &EigenOptions) -> usize {
    if opts.krylov_dim == 0 {
        (2 * count).max(count + 48)
    } else {
        opts.krylov_dim.max(count + 1)
    }
}

/// Weyl's estimate of the `k`-th eigenvalue of a planar domain, `4πk / area`.
fn weyl_eigenvalue(k: usize, area_m2: f64) -> f64 {
    4.0 * std::f64::consts::PI * k as f64 / area_m2
}

/// The same pairs as [`lowest_eigenpairs`] by a dense solve of `D^{-1/2} L D^{-1/2} ψ = λψ`,
/// mapped back by `φ = D^{-1/2} ψ`: O(N³), the fallback for small meshes and the
/// reference the Lanczos path is tested against. Eigenvector signs are as faer returns.
pub fn lowest_eigenpairs_dense(
    stiffness: SparseColMatRef<'_, usize, f64>,
    mass_lumped: &[f64],
    count: usize,
) -> Result<EigenPairs, EigenError> {
    check_problem(stiffness, mass_lumped, count)?;
    dense_pairs(stiffness, mass_lumped, count)
}

fn dense_pairs(
    stiffness: SparseColMatRef<'_, usize, f64>,
    mass_lumped: &[f64],
    count: usize,
) -> Result<EigenPairs, EigenError> {
    let n = mass_lumped.len();
    let inv_sqrt: Vec<f64> = mass_lumped.iter().map(|m| m.sqrt().recip()).collect();
    let mut a = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        let rows = stiffness.row_idx_of_col_raw(j);
        let vals = stiffness.val_of_col(j);
        for (&i, &v) in rows.iter().zip(vals) {
            a[(i, j)] += v * inv_sqrt[i] * inv_sqrt[j];
        }
    }
    // Symmetrize from the lower triangle, the only part the contract promises.
    for j in 0..n {
        for i in 0..j {
            a[(i, j)] = a[(j, i)];
        }
    }
    let evd = a
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| EigenError::Dense(format!("{e:?}")))?;
    let s = evd.S().column_vector();
    let u = evd.U();
    let values: Vec<f64> = (0..count).map(|k| s[k]).collect();
    let vectors = Mat::from_fn(n, count, |i, k| u[(i, k)] * inv_sqrt[i]);
    Ok(EigenPairs { values, vectors })
}

/// The shift-invert operator `S = D^{1/2} (L + σD)^{-1} D^{1/2}`.
#[derive(Debug)]
struct ShiftInvert {
    factor: Llt<usize, f64>,
    sqrt_mass: Vec<f64>,
}

impl LinOp<f64> for ShiftInvert {
    fn apply_scratch(&self, _rhs_ncols: usize, _par: Par) -> StackReq {
        // The sparse Cholesky solve allocates its own workspace.
        StackReq::EMPTY
    }

    fn nrows(&self) -> usize {
        self.sqrt_mass.len()
    }

    fn ncols(&self) -> usize {
        self.sqrt_mass.len()
    }

    fn apply(&self, out: MatMut<'_, f64>, rhs: MatRef<'_, f64>, _par: Par, _stack: &mut MemStack) {
        let mut out = out;
        for j in 0..rhs.ncols() {
            for i in 0..rhs.nrows() {
                out[(i, j)] = self.sqrt_mass[i] * rhs[(i, j)];
            }
        }
        self.factor.solve_in_place(out.as_mut());
        for j in 0..out.ncols() {
            for i in 0..out.nrows() {
                out[(i, j)] *= self.sqrt_mass[i];
            }
        }
    }

    fn conj_apply(
        &self,
        out: MatMut<'_, f64>,
        rhs: MatRef<'_, f64>,
        par: Par,
        stack: &mut MemStack,
    ) {
        // Real symmetric: the conjugate is the operator itself.
        self.apply(out, rhs, par, stack);
    }
}

/// `L + s·diag(d)` as a new sparse matrix (duplicates of the diagonal are summed).
pub(crate) fn add_diagonal(
    stiffness: SparseColMatRef<'_, usize, f64>,
    scale: f64,
    diagonal: &[f64],
) -> Result<SparseColMat<usize, f64>, String> {
    let n = diagonal.len();
    let mut triplets = Vec::with_capacity(stiffness.compute_nnz() + n);
    for j in 0..n {
        let rows = stiffness.row_idx_of_col_raw(j);
        let vals = stiffness.val_of_col(j);
        for (&i, &v) in rows.iter().zip(vals) {
            triplets.push(Triplet::new(i, j, v));
        }
        triplets.push(Triplet::new(j, j, scale * diagonal[j]));
    }
    SparseColMat::try_new_from_triplets(n, n, &triplets).map_err(|e| format!("{e:?}"))
}

/// Sparse Cholesky factor of a symmetric positive definite matrix (lower triangle read,
/// fill-reducing ordering chosen by faer).
pub(crate) fn factor_spd(a: SparseColMatRef<'_, usize, f64>) -> Result<Llt<usize, f64>, String> {
    let symbolic = SymbolicLlt::try_new(a.symbolic(), Side::Lower).map_err(|e| format!("{e:?}"))?;
    Llt::try_new_with_symbolic(symbolic, a, Side::Lower).map_err(|e| format!("{e:?}"))
}

/// Shift-invert Lanczos through faer's partial self-adjoint eigensolver.
fn shift_invert_pairs(
    stiffness: SparseColMatRef<'_, usize, f64>,
    mass_lumped: &[f64],
    count: usize,
    krylov_dim: usize,
    opts: &EigenOptions,
) -> Result<EigenPairs, EigenError> {
    let n = mass_lumped.len();
    let area_m2: f64 = mass_lumped.iter().sum();
    let sigma = opts.shift_rel * weyl_eigenvalue(1, area_m2);
    let a = add_diagonal(stiffness, sigma, mass_lumped).map_err(EigenError::Factorization)?;
    let factor = factor_spd(a.as_ref()).map_err(EigenError::Factorization)?;
    let op = ShiftInvert {
        factor,
        sqrt_mass: mass_lumped.iter().map(|m| m.sqrt()).collect(),
    };

    // Smallest wanted eigenvalue of S, estimated from Weyl's law (which overestimates
    // Neumann eigenvalues, so this errs on the strict side).
    let theta_floor = 1.0 / (weyl_eigenvalue(count, area_m2) + sigma);
    let tolerance = opts.tolerance_rel * theta_floor;
    let params = PartialEigenParams {
        min_dim: count.max(krylov_dim / 2).min(krylov_dim - 1),
        max_dim: krylov_dim,
        max_restarts: opts.max_restarts,
        ..Default::default()
    };
    let par = faer::get_global_parallelism();
    let v0 = start_vector(mass_lumped);
    let mut vectors = Mat::<f64>::zeros(n, count);
    let mut theta = vec![0.0; count];
    let mut mem = MemBuffer::new(partial_self_adjoint_eigen_scratch(&op, count, par, params));
    let info = partial_self_adjoint_eigen(
        vectors.as_mut(),
        &mut theta,
        &op,
        v0.as_ref().col(0),
        tolerance,
        par,
        MemStack::new(&mut mem),
        params,
    );
    if info.n_converged_eigen < count {
        return Err(EigenError::NotConverged {
            converged: info.n_converged_eigen,
            requested: count,
            restarts: opts.max_restarts,
        });
    }
    // Largest θ first means smallest λ first.
    let values: Vec<f64> = theta.iter().map(|t| t.recip() - sigma).collect();
    let mut vectors = vectors;
    for k in 0..count {
        for i in 0..n {
            vectors[(i, k)] /= op.sqrt_mass[i];
        }
    }
    Ok(EigenPairs { values, vectors })
}

/// A fixed, deterministic start vector with components along every eigenvector:
/// `D^{1/2}` times a low-discrepancy sequence in [-1, 1].
fn start_vector(mass_lumped: &[f64]) -> Mat<f64> {
    // Golden-ratio (Weyl) sequence: equidistributed, no eigenvector of a mesh
    // Laplacian is orthogonal to it in practice, and it is the same on every run.
    let golden = 0.5 * (5.0_f64.sqrt() - 1.0);
    Mat::from_fn(mass_lumped.len(), 1, |i, _| {
        let x = ((i as f64 + 1.0) * golden).fract();
        (2.0 * x - 1.0) * mass_lumped[i].sqrt()
    })
}

/// Flips each column so that its entry of largest magnitude is positive.
fn normalize_signs(mut vectors: MatMut<'_, f64>) {
    for k in 0..vectors.ncols() {
        let mut best = 0.0_f64;
        for i in 0..vectors.nrows() {
            let v = vectors[(i, k)];
            if v.abs() > best.abs() {
                best = v;
            }
        }
        if best < 0.0 {
            for i in 0..vectors.nrows() {
                vectors[(i, k)] = -vectors[(i, k)];
            }
        }
    }
}
