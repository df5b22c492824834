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
//! `D^{1/2} φ`, so the lowest `λ` become the largest eigenvalues of `S`. `S` is applied
//! through one sparse Cholesky factor of `L + σD` (faer), computed once, to a block of
//! vectors at a time; a block Lanczos recursion with full re-orthogonalization grows a
//! Krylov basis until the Rayleigh–Ritz pairs of the wanted `count` meet the tolerance
//! (no restarts: the basis stays near `2·count` because shift-invert separates the low
//! end of the spectrum well). Meshes too small for a Krylov basis fall back to a dense
//! solve of `D^{-1/2} L D^{-1/2} ψ = λ ψ`.
//!
//! Why not faer's `matrix_free::eigen::partial_self_adjoint_eigen`: it was the first
//! choice, but on a 17.9k-node mesh (64 pairs) it spent ≈ 5.5 s of 6.1 s outside the
//! 216 operator applications, in vector-at-a-time re-orthogonalization, and with a
//! looser tolerance it did not finish in ten minutes. The block recursion below does
//! its orthogonalization with matrix–matrix products and solves many right-hand sides
//! per Cholesky sweep.
//!
//! Scales: `σ` and the tolerance are set relative to the Weyl estimate
//! `λ_k ≈ 4πk / area`, so the same options serve a 1 m and a 10 m arena.

use std::sync::Arc;

use faer::linalg::matmul::matmul;
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::matmul::sparse_dense_matmul;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, SparseColMatRef, Triplet};
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};
use rand::{Rng, SeedableRng};
use thiserror::Error;

use crate::factor::{Cholesky, FactorUse, MeshSystem};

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
    /// The Krylov basis reached its size limit before all requested pairs met the
    /// tolerance, or the recursion broke down.
    #[error("only {converged} of {requested} eigenpairs converged in a Krylov basis of {basis}")]
    NotConverged {
        /// Leading pairs that met the tolerance.
        converged: usize,
        /// Pairs asked for.
        requested: usize,
        /// Basis size reached.
        basis: usize,
    },
}

/// Tuning of the shift-invert Lanczos solve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EigenOptions {
    /// Shift `σ` as a fraction of the Weyl estimate of the first nonzero eigenvalue,
    /// `4π / area` (default 0.05). Must be positive: `L` alone is singular.
    pub shift_rel: f64,
    /// Largest Krylov basis; 0 picks `max(4·count, count + 128)` (default 0). The solve
    /// stops as soon as the wanted pairs converge, usually near `2·count`.
    pub krylov_dim: usize,
    /// Vectors per block of the block Lanczos recursion (default 4): more right-hand
    /// sides per Cholesky sweep and safer with multiple eigenvalues, but the Krylov
    /// polynomial degree for a given basis size drops as `basis / block_size`.
    pub block_size: usize,
    /// Convergence tolerance on the Ritz residual, relative to the estimated magnitude
    /// of the smallest wanted eigenvalue of `S` (default 1e-9). The relative error of
    /// each eigenvalue is at most about this. A looser 1e-6 moved the HKS of case1 at
    /// 19.6k nodes by 1e-14 and saved under a tenth of the time
    /// (`crates/core/examples/lanczos_probe.rs`); the default stays, because datasets
    /// are identified by their feature options and the shipped models name theirs.
    pub tolerance_rel: f64,
    /// Problems with at most this many unknowns are solved densely (default 400).
    pub dense_max_size: usize,
}

impl Default for EigenOptions {
    fn default() -> Self {
        Self {
            shift_rel: 0.05,
            krylov_dim: 0,
            block_size: 4,
            tolerance_rel: 1e-9,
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
        if self.block_size == 0 {
            return Err(EigenError::InvalidOption {
                key: "block_size",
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
    lowest_with(stiffness, mass_lumped, count, opts, |sigma| {
        let a = add_diagonal(stiffness, sigma, mass_lumped).map_err(EigenError::Factorization)?;
        Ok(Box::new(
            factor_spd(a.as_ref()).map_err(EigenError::Factorization)?,
        ))
    })
}

/// As [`lowest_eigenpairs`] for the stiffness and lumped mass of `system`, factoring
/// `L + σD` on the system's shared symbolic analysis (no ordering of its own).
pub fn lowest_eigenpairs_on(
    system: &Arc<MeshSystem>,
    count: usize,
    opts: &EigenOptions,
) -> Result<EigenPairs, EigenError> {
    let ops = system.operators();
    let mass_lumped = ops.mass0_lumped.as_slice();
    lowest_with(ops.stiffness.as_ref(), mass_lumped, count, opts, |sigma| {
        let values = system.shifted_stiffness(sigma, mass_lumped);
        let factor = system
            .factor(&values, Par::Seq)
            .map_err(|e| EigenError::Factorization(e.to_string()))?;
        Ok(Box::new(factor))
    })
}

/// The lowest `count` Rayleigh–Ritz pairs of `L φ = λ D φ` of `system` on the span of
/// the columns of `basis` (N × m, m ≥ count, e.g. eigenvectors of a coarser mesh of
/// the same domain interpolated onto this one), after `refine_steps` steps of
/// shift-invert subspace iteration `V ← (L + σD)^{-1} D V` (σ as the Lanczos path sets
/// it). Values ascending, vectors `D`-orthonormal with the signs of
/// [`lowest_eigenpairs`]. Each Ritz value is at least the exact eigenvalue of the same
/// index (Courant–Fischer), and the pairs are exact when the span holds the
/// eigenvectors.
pub fn ritz_pairs_on(
    system: &Arc<MeshSystem>,
    mut basis: Mat<f64>,
    count: usize,
    refine_steps: usize,
    opts: &EigenOptions,
) -> Result<EigenPairs, EigenError> {
    opts.validate()?;
    let ops = system.operators();
    let mass = ops.mass0_lumped.as_slice();
    let (n, m) = (basis.nrows(), basis.ncols());
    check_problem(ops.stiffness.as_ref(), mass, count)?;
    if n != mass.len() || m < count {
        return Err(EigenError::Dense(format!(
            "a Ritz basis of {n} × {m} for {count} pairs of a {}-node problem",
            mass.len()
        )));
    }
    if refine_steps > 0 {
        let area_m2: f64 = mass.iter().sum();
        let sigma = opts.shift_rel * weyl_eigenvalue(1, area_m2);
        let factor = system
            .factor_for(
                FactorUse::Refactors,
                &system.shifted_stiffness(sigma, mass),
                Par::Seq,
            )
            .map_err(|e| EigenError::Factorization(e.to_string()))?;
        for _ in 0..refine_steps {
            scale_rows(&mut basis, mass);
            factor.solve_block(basis.as_mut());
        }
    }
    rayleigh_ritz(ops.stiffness.as_ref(), mass, &basis, count)
}

/// The `count` lowest Ritz pairs of `L φ = λ D φ` on the span of `basis`.
fn rayleigh_ritz(
    stiffness: SparseColMatRef<'_, usize, f64>,
    mass: &[f64],
    basis: &Mat<f64>,
    count: usize,
) -> Result<EigenPairs, EigenError> {
    let (n, m) = (basis.nrows(), basis.ncols());
    // Projections: G = Vᵀ D V and H = Vᵀ L V. Every product here is sequential: the
    // features run this beside the depth and goal factorizations, which hold the other
    // core, and split products spin in barriers when a core is taken.
    let mut dv = basis.clone();
    scale_rows(&mut dv, mass);
    let mut gram = Mat::<f64>::zeros(m, m);
    matmul(
        gram.as_mut(),
        Accum::Replace,
        basis.transpose(),
        dv.as_ref(),
        1.0,
        Par::Seq,
    );
    drop(dv);
    let mut lv = Mat::<f64>::zeros(n, m);
    sparse_dense_matmul(
        lv.as_mut(),
        Accum::Replace,
        stiffness,
        basis.as_ref(),
        1.0,
        Par::Seq,
    );
    let mut proj = Mat::<f64>::zeros(m, m);
    matmul(
        proj.as_mut(),
        Accum::Replace,
        basis.transpose(),
        lv.as_ref(),
        1.0,
        Par::Seq,
    );
    drop(lv);
    // G^{-1/2} from G's eigendecomposition, directions G barely sees dropped.
    let dense = |e: faer::linalg::evd::EvdError| EigenError::Dense(format!("{e:?}"));
    let g = gram.self_adjoint_eigen(Side::Lower).map_err(dense)?;
    let (gs, gu) = (g.S().column_vector(), g.U());
    let g_max = (0..m).map(|k| gs[k]).fold(0.0_f64, f64::max);
    let kept: Vec<usize> = (0..m).filter(|&k| gs[k] > 1e-10 * g_max).collect();
    if kept.len() < count {
        return Err(EigenError::Dense(format!(
            "the Ritz basis spans only {} of the {count} wanted directions",
            kept.len()
        )));
    }
    let whiten = Mat::from_fn(m, kept.len(), |i, j| gu[(i, kept[j])] / gs[kept[j]].sqrt());
    let mut half = Mat::<f64>::zeros(m, kept.len());
    matmul(
        half.as_mut(),
        Accum::Replace,
        proj.as_ref(),
        whiten.as_ref(),
        1.0,
        Par::Seq,
    );
    let mut reduced = Mat::<f64>::zeros(kept.len(), kept.len());
    matmul(
        reduced.as_mut(),
        Accum::Replace,
        whiten.transpose(),
        half.as_ref(),
        1.0,
        Par::Seq,
    );
    let r = reduced.self_adjoint_eigen(Side::Lower).map_err(dense)?;
    let (rs, ru) = (r.S().column_vector(), r.U());
    let mut coeffs = Mat::<f64>::zeros(m, count);
    matmul(
        coeffs.as_mut(),
        Accum::Replace,
        whiten.as_ref(),
        ru.subcols(0, count),
        1.0,
        Par::Seq,
    );
    let mut vectors = Mat::<f64>::zeros(n, count);
    matmul(
        vectors.as_mut(),
        Accum::Replace,
        basis.as_ref(),
        coeffs.as_ref(),
        1.0,
        Par::Seq,
    );
    normalize_signs(vectors.as_mut());
    Ok(EigenPairs {
        values: (0..count).map(|k| rs[k]).collect(),
        vectors,
    })
}

/// Multiplies row `i` of `x` by `d[i]`.
fn scale_rows(x: &mut Mat<f64>, d: &[f64]) {
    for j in 0..x.ncols() {
        for (v, s) in x.col_as_slice_mut(j).iter_mut().zip(d) {
            *v *= s;
        }
    }
}

/// The pairs, densely for small problems, else by shift-invert Lanczos with
/// `factor(σ)` factoring `L + σD`.
fn lowest_with(
    stiffness: SparseColMatRef<'_, usize, f64>,
    mass_lumped: &[f64],
    count: usize,
    opts: &EigenOptions,
    factor: impl FnOnce(f64) -> Result<Box<dyn BlockSolve>, EigenError>,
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
    let mut pairs = if n <= opts.dense_max_size || 2 * krylov_dim >= n {
        dense_pairs(stiffness, mass_lumped, count)?
    } else {
        shift_invert_pairs(mass_lumped, count, krylov_dim, opts, factor)?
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
    let dim = if opts.krylov_dim == 0 {
        (4 * count).max(count + 128)
    } else {
        opts.krylov_dim
    };
    dim.max(count + opts.block_size)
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

/// A factor of `L + σD` that solves a block of right-hand sides in place.
trait BlockSolve {
    fn solve_block(&self, rhs: MatMut<'_, f64>);
}

impl BlockSolve for Llt<usize, f64> {
    fn solve_block(&self, rhs: MatMut<'_, f64>) {
        self.solve_in_place(rhs);
    }
}

impl BlockSolve for Cholesky {
    /// Halves of the block are solved on two threads when rayon has them: the sparse
    /// triangular sweeps are bound by memory latency, not by arithmetic, so two sweeps
    /// side by side take little longer than one.
    fn solve_block(&self, rhs: MatMut<'_, f64>) {
        let cols = rhs.ncols();
        if cols < 2 || rayon::current_num_threads() < 2 {
            self.solve_in_place(rhs);
            return;
        }
        let (left, right) = rhs.split_at_col_mut(cols / 2);
        rayon::join(|| self.solve_in_place(left), || self.solve_in_place(right));
    }
}

/// The shift-invert operator `S = D^{1/2} (L + σD)^{-1} D^{1/2}`.
struct ShiftInvert {
    factor: Box<dyn BlockSolve>,
    sqrt_mass: Vec<f64>,
}

impl ShiftInvert {
    /// `out = S x` for a block `x` of columns of `basis` starting at `first`.
    ///
    /// The scalings work on column slices: faer's element-wise views cost several times
    /// a plain loop at these sizes, which showed in profiles of the recursion.
    fn apply(&self, basis: &Mat<f64>, first: usize, b: usize) -> Mat<f64> {
        let mut out = Mat::<f64>::zeros(basis.nrows(), b);
        for j in 0..b {
            let (x, y) = (basis.col_as_slice(first + j), out.col_as_slice_mut(j));
            for ((yi, xi), si) in y.iter_mut().zip(x).zip(&self.sqrt_mass) {
                *yi = si * xi;
            }
        }
        self.factor.solve_block(out.as_mut());
        for j in 0..b {
            for (yi, si) in out.col_as_slice_mut(j).iter_mut().zip(&self.sqrt_mass) {
                *yi *= si;
            }
        }
        out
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
    for (j, &d) in diagonal.iter().enumerate() {
        let rows = stiffness.row_idx_of_col_raw(j);
        let vals = stiffness.val_of_col(j);
        for (&i, &v) in rows.iter().zip(vals) {
            triplets.push(Triplet::new(i, j, v));
        }
        triplets.push(Triplet::new(j, j, scale * d));
    }
    SparseColMat::try_new_from_triplets(n, n, &triplets).map_err(|e| format!("{e:?}"))
}

/// Sparse Cholesky factor of a symmetric positive definite matrix (lower triangle read,
/// fill-reducing ordering chosen by faer).
pub(crate) fn factor_spd(a: SparseColMatRef<'_, usize, f64>) -> Result<Llt<usize, f64>, String> {
    let symbolic = SymbolicLlt::try_new(a.symbolic(), Side::Lower).map_err(|e| format!("{e:?}"))?;
    Llt::try_new_with_symbolic(symbolic, a, Side::Lower).map_err(|e| format!("{e:?}"))
}

/// Shift-invert block Lanczos with full re-orthogonalization and Rayleigh–Ritz.
/// `factor(σ)` factors `L + σD`.
fn shift_invert_pairs(
    mass_lumped: &[f64],
    count: usize,
    krylov_dim: usize,
    opts: &EigenOptions,
    factor: impl FnOnce(f64) -> Result<Box<dyn BlockSolve>, EigenError>,
) -> Result<EigenPairs, EigenError> {
    let n = mass_lumped.len();
    let area_m2: f64 = mass_lumped.iter().sum();
    let sigma = opts.shift_rel * weyl_eigenvalue(1, area_m2);
    let op = ShiftInvert {
        factor: factor(sigma)?,
        sqrt_mass: mass_lumped.iter().map(|m| m.sqrt()).collect(),
    };
    // Smallest wanted eigenvalue of S, estimated from Weyl's law (which overestimates
    // Neumann eigenvalues, so this errs on the strict side).
    let theta_floor = 1.0 / (weyl_eigenvalue(count, area_m2) + sigma);
    let tolerance = opts.tolerance_rel * theta_floor;
    let b = opts.block_size;
    let ritz = block_lanczos(&op, n, count, b, krylov_dim, tolerance)?;
    let values: Vec<f64> = ritz.theta.iter().map(|t| t.recip() - sigma).collect();
    let mut vectors = ritz.vectors;
    for k in 0..count {
        for (v, s) in vectors.col_as_slice_mut(k).iter_mut().zip(&op.sqrt_mass) {
            *v /= s;
        }
    }
    Ok(EigenPairs { values, vectors })
}

/// Leading Ritz pairs of `S`: values descending, orthonormal vectors as columns.
struct Ritz {
    theta: Vec<f64>,
    vectors: Mat<f64>,
}

/// Orthogonalizes the block `w` against the columns of `basis`, whose last `b` columns are
/// the block `w` was made from, and returns the projection coefficients `basisᵀ w`.
///
/// First against the last two blocks (the block three-term recurrence, which removes
/// nearly all of `w`'s projection), then one classical Gram–Schmidt pass against the
/// whole basis for what rounding has let through; a second whole pass runs only when the
/// first removed a large part of what was left (the Daniel–Gragg–Kaufman–Stewart test,
/// norm drop below 1/√2), so the usual cost is one pass instead of two.
fn orthogonalize(basis: MatRef<'_, f64>, w: MatMut<'_, f64>, b: usize, par: Par) -> Mat<f64> {
    let mut w = w;
    let m = basis.ncols();
    let mut coeffs = Mat::<f64>::zeros(m, w.ncols());
    let local_start = m.saturating_sub(2 * b);
    let mut project = |start: usize, w: MatMut<'_, f64>| {
        let part = basis.subcols(start, m - start);
        let h = part.transpose() * w.as_ref();
        matmul(w, Accum::Add, part, h.as_ref(), -1.0, par);
        let mut rows = coeffs.as_mut().subrows_mut(start, m - start);
        rows += &h;
    };
    project(local_start, w.as_mut());
    for _ in 0..2 {
        let before = w.norm_l2();
        project(0, w.as_mut());
        if w.norm_l2() >= std::f64::consts::FRAC_1_SQRT_2 * before {
            break;
        }
    }
    coeffs
}

/// Thin QR of a block whose columns must be independent: `w = q r`, or `None` when they
/// are not (to the rank tolerance).
///
/// Cholesky QR twice (`r = chol(wᵀw)`, `q = w r⁻¹`, repeated on `q`): two Gram products
/// and two triangular sweeps over the `n × b` block, a few times cheaper than Householder
/// for the skinny blocks of the recursion and as orthogonal for condition numbers up to
/// about 1e7. A block worse conditioned than that falls back to Householder.
fn thin_qr(w: &Mat<f64>) -> Option<(Mat<f64>, Mat<f64>)> {
    let scale = w.norm_l2().max(f64::MIN_POSITIVE);
    let rank_ok = |r: &Mat<f64>| (0..r.ncols()).all(|k| r[(k, k)].abs() > 1e-12 * scale);
    if let Some((q, r1)) = cholesky_qr_step(w) {
        if let Some((q, r2)) = cholesky_qr_step(&q) {
            let r = &r2 * &r1;
            return rank_ok(&r).then_some((q, r));
        }
    }
    let qr = w.qr();
    let r = qr.thin_R().to_owned();
    rank_ok(&r).then(|| (qr.compute_thin_Q(), r))
}

/// One Cholesky QR step: `r` upper triangular with `rᵀr = wᵀw`, `q = w r⁻¹`; `None` when
/// the Gram matrix is not numerically positive definite or is badly conditioned (its
/// Cholesky pivots spread by more than 1e7, where a second step no longer restores
/// orthogonality). Works on column slices (see [`ShiftInvert::apply`]).
fn cholesky_qr_step(w: &Mat<f64>) -> Option<(Mat<f64>, Mat<f64>)> {
    let b = w.ncols();
    let mut gram = Mat::<f64>::zeros(b, b);
    for i in 0..b {
        for j in 0..=i {
            let d = dot(w.col_as_slice(i), w.col_as_slice(j));
            gram[(i, j)] = d;
            gram[(j, i)] = d;
        }
    }
    let lower = gram.llt(Side::Lower).ok()?.L().to_owned();
    let (lo, hi) = (0..b).fold((f64::INFINITY, 0.0_f64), |(lo, hi), k| {
        (lo.min(lower[(k, k)]), hi.max(lower[(k, k)]))
    });
    if !(lo > 0.0 && hi <= 1e7 * lo) {
        return None;
    }
    // q = w L⁻ᵀ column by column: q_k = (w_k − Σ_{j<k} L_kj q_j) / L_kk.
    let mut q = Mat::<f64>::zeros(w.nrows(), b);
    for k in 0..b {
        let mut col = w.col_as_slice(k).to_vec();
        for j in 0..k {
            let l = lower[(k, j)];
            for (c, qj) in col.iter_mut().zip(q.col_as_slice(j)) {
                *c -= l * qj;
            }
        }
        let inv = lower[(k, k)].recip();
        for (dst, c) in q.col_as_slice_mut(k).iter_mut().zip(&col) {
            *dst = c * inv;
        }
    }
    Some((q, lower.transpose().to_owned()))
}

/// Block Lanczos on `op` until the `count` largest Ritz pairs have residual `≤ tol`.
fn block_lanczos(
    op: &ShiftInvert,
    n: usize,
    count: usize,
    b: usize,
    max_dim: usize,
    tol: f64,
) -> Result<Ritz, EigenError> {
    let par = faer::get_global_parallelism();
    let max_dim = max_dim.min(n);
    let not_converged = |converged: usize, basis: usize| EigenError::NotConverged {
        converged,
        requested: count,
        basis,
    };
    let mut basis = Mat::<f64>::zeros(n, max_dim);
    // Projection T = Vᵀ S V, filled block column by block column.
    let mut t = Mat::<f64>::zeros(max_dim, max_dim);
    let (q0, _) = thin_qr(&start_block(n, b)).ok_or_else(|| not_converged(0, 0))?;
    copy_columns(&mut basis, 0, &q0);
    let mut m = b;
    // Rayleigh–Ritz is checked once the basis can hold the wanted pairs, then each time
    // it has grown by an eighth, so its dense cost stays a small share.
    let mut next_check = count + b;
    loop {
        let mut w = op.apply(&basis, m - b, b);
        let h = orthogonalize(basis.as_ref().subcols(0, m), w.as_mut(), b, par);
        t.as_mut().submatrix_mut(0, m - b, m, b).copy_from(&h);
        let next = thin_qr(&w);
        // Rayleigh–Ritz on the symmetrized projection.
        if m >= next_check || m + b > max_dim || next.is_none() {
            next_check = m + (m / 8).max(b);
            let tm = t.as_ref().submatrix(0, 0, m, m);
            let sym = Mat::from_fn(m, m, |i, j| 0.5 * (tm[(i, j)] + tm[(j, i)]));
            let evd = sym
                .self_adjoint_eigen(Side::Lower)
                .map_err(|e| EigenError::Dense(format!("{e:?}")))?;
            // Ascending from faer: the wanted (largest) are the last `count`, reversed.
            let s = evd.S().column_vector();
            let u = evd.U();
            let wanted: Vec<usize> = (0..count.min(m)).map(|k| m - 1 - k).collect();
            let coupling = next.as_ref().map(|(_, r)| r.clone());
            let residual = |col: usize| match &coupling {
                Some(r) => (r * u.subrows(m - b, b).col(col)).norm_l2(),
                None => 0.0,
            };
            let converged = wanted.iter().take_while(|&&c| residual(c) <= tol).count();
            if converged >= count {
                let mut y = Mat::<f64>::zeros(m, count);
                for (k, &c) in wanted.iter().enumerate() {
                    y.col_mut(k).copy_from(u.col(c));
                }
                let vectors = basis.as_ref().subcols(0, m) * &y;
                return Ok(Ritz {
                    theta: wanted.iter().map(|&c| s[c]).collect(),
                    vectors,
                });
            }
            if m + b > max_dim || next.is_none() {
                return Err(not_converged(converged, m));
            }
        }
        let Some((q, r)) = next else {
            return Err(not_converged(0, m));
        };
        copy_columns(&mut basis, m, &q);
        t.as_mut().submatrix_mut(m, m - b, b, b).copy_from(&r);
        m += b;
    }
}

/// `xᵀy` with eight independent partial sums, so the compiler vectorizes it (one running
/// sum is a chain of dependent additions, several times slower at these lengths).
fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let tail: f64 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(p, q)| p * q)
        .sum();
    for (a, b) in xc.zip(yc) {
        for k in 0..8 {
            acc[k] += a[k] * b[k];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Copies the columns of `block` into `basis` from column `first` on.
fn copy_columns(basis: &mut Mat<f64>, first: usize, block: &Mat<f64>) {
    for j in 0..block.ncols() {
        basis
            .col_as_slice_mut(first + j)
            .copy_from_slice(block.col_as_slice(j));
    }
}

/// A fixed pseudo-random start block (seeded, so every run is the same).
fn start_block(n: usize, b: usize) -> Mat<f64> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x005e_ed4b);
    Mat::from_fn(n, b, |_, _| rng.random_range(-1.0..1.0))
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
