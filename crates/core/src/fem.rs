//! Finite element exterior calculus (lowest order, 2-D): the geometric operators of a
//! mesh and the weighted system matrix of the desirability problem.
//!
//! Takes a [`Mesh`]; hands on [`Operators`]: the signed incidence `d0` (nodes → edges),
//! the Whitney 0- and 1-form mass matrices `M0`, `M1`, the lumped `M0`, the diagonal
//! circumcentric Hodge star `⋆1` (cotangent weights) and the P1 stiffness. These depend on
//! the geometry only and are built once per mesh. The system matrix
//! `A(k, c) = d0ᵀ M1(k) d0 + M0(c)` of the paper's eq. (discrete_desirability) is
//! assembled as a fixed sparsity pattern ([`SystemPattern`], the node adjacency graph)
//! whose values are refilled for each coefficient pair (k, c) by
//! [`Operators::fill_system`]; `solve` factors it.
//!
//! Conventions: edge `e = [i, j]` with `i < j` is oriented from `i` to `j`, so
//! `(d0 z)_e = z_j − z_i`; the Whitney form of that edge is `λ_i ∇λ_j − λ_j ∇λ_i`.
//! Nodal conductivity is moved to edges by `k_e = (k_i + k_j) / 2`; the weighted forms
//! are `M1(k) = K^{1/2} M1 K^{1/2}` with `K = diag(k_e)` and `M0(c) = C^{1/2} M0 C^{1/2}`
//! with `C = diag(c_i)`.

use faer::sparse::{SparseColMat, SymbolicSparseColMat, SymbolicSparseColMatRef};
use thiserror::Error;

use crate::mesh::Mesh;

/// Errors from filling operator values.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FemError {
    /// A coefficient or value array does not have one entry per node (or per pattern slot).
    #[error("{what} has {got} entries, expected {expected}")]
    LengthMismatch {
        /// Which array.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length the mesh requires.
        expected: usize,
    },
}

/// Which discrete Hodge operators build the system matrix.
///
/// The default is [`Variant::Diagonal`] because it carries a guarantee the paper's
/// consistent discretization lacks: with the circumcentric star `⋆1` (cotangent weights,
/// all ≥ 0 on a Delaunay mesh with no obtuse boundary angles) and the lumped `M0`,
/// `A = d0ᵀ ⋆1(k) d0 + M0_lumped(c)` has non-positive off-diagonals and is strictly
/// diagonally dominant wherever `c > 0`: a Stieltjes M-matrix. Its inverse is then
/// entrywise non-negative, so for every `k, c > 0` the discrete solution is positive,
/// obeys the discrete maximum principle, and `V = −log z` has no local minimum outside
/// the goal. [`Variant::Whitney`] (consistent `M1`, `M0`) is the paper's choice: more
/// accurate on smooth data but its off-diagonals can be positive, so positivity and the
/// absence of spurious minima hold only approximately.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// Circumcentric diagonal `⋆1` and lumped `M0`: an M-matrix, maximum principle for all
    /// positive coefficients (the default).
    #[default]
    Diagonal,
    /// Consistent Whitney `M1` and `M0`, as in the paper.
    Whitney,
}

impl crate::Choice for Variant {
    const ALL: &'static [Self] = &[Self::Diagonal, Self::Whitney];

    fn name(self) -> &'static str {
        match self {
            Self::Diagonal => "diagonal",
            Self::Whitney => "whitney",
        }
    }

    fn help(self) -> &'static str {
        match self {
            Self::Diagonal => "circumcentric diagonal ⋆1 and lumped M0 (maximum principle)",
            Self::Whitney => "consistent Whitney M1 and M0, as in the paper",
        }
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::Choice::name(*self))
    }
}

/// The sparsity pattern of the node-by-node system matrix (the node adjacency graph with
/// the diagonal), in compressed sparse column form with sorted rows, both triangles
/// stored, plus the value slots each mesh entity writes into.
#[derive(Debug, Clone)]
pub struct SystemPattern {
    symbolic: SymbolicSparseColMat<usize>,
    /// Slot of entry (i, i).
    diagonal_slot: Vec<usize>,
    /// Slots of entries (i, j) and (j, i) of edge `[i, j]`.
    edge_slots: Vec<[usize; 2]>,
    /// Slots of entries (tri[p], tri[q]) at index `3 p + q`.
    triangle_slots: Vec<[usize; 9]>,
}

/// A compressed-sparse-column pattern coupling every pair of indices that share a
/// 3-tuple (the nodes, or the edges, of a triangle), plus every diagonal; rows sorted.
struct TuplePattern {
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
}

impl TuplePattern {
    fn build(n: usize, tuples: &[[u32; 3]]) -> Self {
        // Candidates of each column in one flat buffer (a counting sort by column, no
        // allocation per column): the diagonal, then the members of every tuple holding
        // the column; each column's run is then sorted and deduplicated in place.
        let mut start = vec![0usize; n + 1];
        for col in 0..n {
            start[col + 1] = 1;
        }
        for tuple in tuples {
            for &col in tuple {
                start[col as usize + 1] += 3;
            }
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let mut candidates = vec![0usize; start[n]];
        let mut next = start.clone();
        for col in 0..n {
            candidates[next[col]] = col;
            next[col] += 1;
        }
        for tuple in tuples {
            for &col in tuple {
                let at = &mut next[col as usize];
                for (slot, &row) in candidates[*at..*at + 3].iter_mut().zip(tuple) {
                    *slot = row as usize;
                }
                *at += 3;
            }
        }
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::with_capacity(candidates.len());
        col_ptr.push(0);
        for col in 0..n {
            let rows = &mut candidates[start[col]..start[col + 1]];
            rows.sort_unstable();
            let mut last = None;
            for &row in rows.iter() {
                if last != Some(row) {
                    row_idx.push(row);
                    last = Some(row);
                }
            }
            col_ptr.push(row_idx.len());
        }
        Self { col_ptr, row_idx }
    }

    /// Slot of entry (row, col), which the construction guarantees is present.
    fn slot(&self, row: usize, col: usize) -> usize {
        let start = self.col_ptr[col];
        start
            + self.row_idx[start..self.col_ptr[col + 1]]
                .binary_search(&row)
                .unwrap_or_else(|_| unreachable!("pattern misses ({row}, {col})"))
    }

    /// Slots of entries (tuple[p], tuple[q]) at index `3 p + q`, per tuple.
    fn tuple_slots(&self, tuples: &[[u32; 3]]) -> Vec<[usize; 9]> {
        tuples
            .iter()
            .map(|t| std::array::from_fn(|pq| self.slot(t[pq / 3] as usize, t[pq % 3] as usize)))
            .collect()
    }

    fn into_symbolic(self) -> SymbolicSparseColMat<usize> {
        let n = self.col_ptr.len() - 1;
        SymbolicSparseColMat::new_checked(n, n, self.col_ptr, None, self.row_idx)
    }
}

impl SystemPattern {
    fn build(mesh: &Mesh) -> Self {
        let pattern = TuplePattern::build(mesh.node_count(), &mesh.triangles);
        let diagonal_slot = (0..mesh.node_count()).map(|i| pattern.slot(i, i)).collect();
        let edge_slots = mesh
            .edges
            .iter()
            .map(|&[i, j]| {
                let (i, j) = (i as usize, j as usize);
                [pattern.slot(i, j), pattern.slot(j, i)]
            })
            .collect();
        let triangle_slots = pattern.tuple_slots(&mesh.triangles);
        Self {
            symbolic: pattern.into_symbolic(),
            diagonal_slot,
            edge_slots,
            triangle_slots,
        }
    }

    /// The symbolic structure (both triangles, sorted rows).
    pub fn symbolic(&self) -> &SymbolicSparseColMat<usize> {
        &self.symbolic
    }

    /// Number of stored entries (the length of a value array for this pattern).
    pub fn nnz(&self) -> usize {
        self.symbolic.row_idx().len()
    }

    /// Slot of the diagonal entry of node `i`.
    pub fn diagonal_slot(&self, i: usize) -> usize {
        self.diagonal_slot[i]
    }
}

/// Per-triangle geometry reused by every refill.
#[derive(Debug, Clone, Copy)]
struct Element {
    /// Whitney 1-form mass of the triangle's edges, with edge `a` (opposite local vertex
    /// `a`) oriented from local vertex `a+1` to `a+2`.
    mass1: [[f64; 3]; 3],
    /// Area, square metres.
    area: f64,
}

/// The geometric FEEC operators of one mesh.
#[derive(Debug, Clone)]
pub struct Operators {
    /// Signed incidence, `N1 × N0`: `(d0 z)_e = z_j − z_i` for edge `[i, j]`.
    pub d0: SparseColMat<usize, f64>,
    /// Consistent P1 (Whitney 0-form) mass, `N0 × N0`, square metres.
    pub mass0: SparseColMat<usize, f64>,
    /// Row sums of `mass0` (barycentric lumping: a third of each adjacent area).
    pub mass0_lumped: Vec<f64>,
    /// Whitney 1-form mass, `N1 × N1`.
    pub mass1: SparseColMat<usize, f64>,
    /// Circumcentric Hodge star on 1-forms: `(cot α + cot β) / 2` per edge, one term on
    /// boundary edges.
    pub star1: Vec<f64>,
    /// P1 stiffness (the cotangent Laplacian, positive semi-definite), `N0 × N0`.
    pub stiffness: SparseColMat<usize, f64>,
    pattern: SystemPattern,
    elements: Vec<Element>,
    triangles: Vec<[u32; 3]>,
    triangle_edges: Vec<[u32; 3]>,
    edges: Vec<[u32; 2]>,
}

/// Gradients of the barycentric coordinates of a triangle (constant on it), and its area.
fn barycentric_gradients(corners: [[f64; 2]; 3]) -> ([[f64; 2]; 3], f64) {
    let area2 = crate::mesh::signed_area2(corners[0], corners[1], corners[2]);
    let mut grads = [[0.0; 2]; 3];
    for (p, g) in grads.iter_mut().enumerate() {
        let b = corners[(p + 1) % 3];
        let c = corners[(p + 2) % 3];
        *g = [(b[1] - c[1]) / area2, (c[0] - b[0]) / area2];
    }
    (grads, 0.5 * area2)
}

/// `∫_T λ_p λ_q = |T| (1 + δ_pq) / 12`.
fn p1_mass_entry(area: f64, p: usize, q: usize) -> f64 {
    if p == q {
        area / 6.0
    } else {
        area / 12.0
    }
}

/// Whitney 1-form mass of one triangle, edge `a` oriented from local `a+1` to `a+2`:
/// `∫ (λ_i∇λ_j − λ_j∇λ_i)·(λ_k∇λ_l − λ_l∇λ_k)` expanded with constant `∇λ`.
fn whitney_mass1(grads: &[[f64; 2]; 3], area: f64) -> [[f64; 3]; 3] {
    let g = |p: usize, q: usize| grads[p][0] * grads[q][0] + grads[p][1] * grads[q][1];
    let m = |p: usize, q: usize| p1_mass_entry(area, p, q);
    let mut out = [[0.0; 3]; 3];
    for (a, row) in out.iter_mut().enumerate() {
        let (i, j) = ((a + 1) % 3, (a + 2) % 3);
        for (b, entry) in row.iter_mut().enumerate() {
            let (k, l) = ((b + 1) % 3, (b + 2) % 3);
            *entry = g(j, l) * m(i, k) - g(j, k) * m(i, l) - g(i, l) * m(j, k) + g(i, k) * m(j, l);
        }
    }
    out
}

/// +1 when the global edge `[lo, hi]` runs from local vertex `a+1` to `a+2` of `tri`.
fn local_edge_sign(tri: &[u32; 3], a: usize) -> f64 {
    if tri[(a + 1) % 3] < tri[(a + 2) % 3] {
        1.0
    } else {
        -1.0
    }
}

/// Edge conductivity `k_e = (k_i + k_j) / 2` of edge `[i, j]`.
fn edge_mean(k: &[f64], edge: [u32; 2]) -> f64 {
    0.5 * (k[edge[0] as usize] + k[edge[1] as usize])
}

fn check_len(what: &'static str, got: usize, expected: usize) -> Result<(), FemError> {
    if got == expected {
        Ok(())
    } else {
        Err(FemError::LengthMismatch {
            what,
            got,
            expected,
        })
    }
}

/// The signed incidence `d0` (`N1 × N0`) built column by column.
fn incidence(n0: usize, edges: &[[u32; 2]]) -> SparseColMat<usize, f64> {
    // Column (node) i holds the edges that start or end there; filled in edge order, so
    // every column's rows come out sorted.
    let mut col_ptr = vec![0usize; n0 + 1];
    for &[i, j] in edges {
        col_ptr[i as usize + 1] += 1;
        col_ptr[j as usize + 1] += 1;
    }
    for k in 0..n0 {
        col_ptr[k + 1] += col_ptr[k];
    }
    let mut next = col_ptr.clone();
    let mut row_idx = vec![0usize; 2 * edges.len()];
    let mut values = vec![0.0; 2 * edges.len()];
    for (e, &[i, j]) in edges.iter().enumerate() {
        for (node, sign) in [(i, -1.0), (j, 1.0)] {
            let at = &mut next[node as usize];
            row_idx[*at] = e;
            values[*at] = sign;
            *at += 1;
        }
    }
    let symbolic = SymbolicSparseColMat::new_checked(edges.len(), n0, col_ptr, None, row_idx);
    SparseColMat::new(symbolic, values)
}

impl Operators {
    /// Builds every geometric operator of `mesh` and the system sparsity pattern.
    pub fn assemble(mesh: &Mesh) -> Self {
        let n0 = mesh.node_count();
        let n1 = mesh.edges.len();
        let mut elements = Vec::with_capacity(mesh.triangles.len());
        let mut star1 = vec![0.0; n1];
        let mut mass0_lumped = vec![0.0; n0];
        let pattern = SystemPattern::build(mesh);
        let edge_pattern = TuplePattern::build(n1, &mesh.triangle_edges);
        let edge_slots = edge_pattern.tuple_slots(&mesh.triangle_edges);
        let mut m0 = vec![0.0; pattern.nnz()];
        let mut stiff = vec![0.0; pattern.nnz()];
        let mut m1 = vec![0.0; edge_pattern.row_idx.len()];
        for (t, tri) in mesh.triangles.iter().enumerate() {
            let (grads, area) = barycentric_gradients(mesh.corners(t));
            let mass1 = whitney_mass1(&grads, area);
            let te = mesh.triangle_edges[t];
            for a in 0..3 {
                // Cotangent of the angle at local vertex a, which faces edge a:
                // cot = −2|T| ∇λ_{a+1}·∇λ_{a+2}, so the edge gains cot/2.
                let (i, j) = ((a + 1) % 3, (a + 2) % 3);
                let dot = grads[i][0] * grads[j][0] + grads[i][1] * grads[j][1];
                star1[te[a] as usize] += -area * dot;
                for b in 0..3 {
                    let sign = local_edge_sign(tri, a) * local_edge_sign(tri, b);
                    m1[edge_slots[t][3 * a + b]] += sign * mass1[a][b];
                }
            }
            for p in 0..3 {
                mass0_lumped[tri[p] as usize] += area / 3.0;
                for q in 0..3 {
                    let slot = pattern.triangle_slots[t][3 * p + q];
                    m0[slot] += p1_mass_entry(area, p, q);
                    stiff[slot] += area * (grads[p][0] * grads[q][0] + grads[p][1] * grads[q][1]);
                }
            }
            // The element keeps M1 in the local orientation (a+1 → a+2) that the refill's
            // local incidence uses; the global matrix above carries the global signs.
            elements.push(Element { mass1, area });
        }
        Self {
            d0: incidence(n0, &mesh.edges),
            mass0: SparseColMat::new(pattern.symbolic.clone(), m0),
            mass0_lumped,
            mass1: SparseColMat::new(edge_pattern.into_symbolic(), m1),
            star1,
            stiffness: SparseColMat::new(pattern.symbolic.clone(), stiff),
            pattern,
            elements,
            triangles: mesh.triangles.clone(),
            triangle_edges: mesh.triangle_edges.clone(),
            edges: mesh.edges.clone(),
        }
    }

    /// Number of nodes `N0`.
    pub fn node_count(&self) -> usize {
        self.mass0_lumped.len()
    }

    /// Number of edges `N1`.
    pub fn edge_count(&self) -> usize {
        self.star1.len()
    }

    /// The system matrix sparsity pattern (fixed per mesh).
    pub fn system_pattern(&self) -> &SystemPattern {
        &self.pattern
    }

    /// Edge conductivities `k_e = (k_i + k_j) / 2` from nodal `k`.
    pub fn edge_conductivity(&self, k: &[f64]) -> Result<Vec<f64>, FemError> {
        check_len("k", k.len(), self.node_count())?;
        Ok(self.edges.iter().map(|&e| edge_mean(k, e)).collect())
    }

    /// `M1(k) = K^{1/2} M1 K^{1/2}` with `K = diag(k_e)`, from nodal `k`.
    pub fn weighted_mass1(&self, k: &[f64]) -> Result<SparseColMat<usize, f64>, FemError> {
        let root: Vec<f64> = self
            .edge_conductivity(k)?
            .iter()
            .map(|v| v.sqrt())
            .collect();
        Ok(scale_symmetric(&self.mass1, &root))
    }

    /// `M0(c) = C^{1/2} M0 C^{1/2}` with `C = diag(c_i)`, from nodal `c`.
    pub fn weighted_mass0(&self, c: &[f64]) -> Result<SparseColMat<usize, f64>, FemError> {
        check_len("c", c.len(), self.node_count())?;
        let root: Vec<f64> = c.iter().map(|v| v.sqrt()).collect();
        Ok(scale_symmetric(&self.mass0, &root))
    }

    /// Writes the values of `A(k, c)` for `variant` into `values` (laid out on
    /// [`Operators::system_pattern`]), overwriting them:
    /// `Whitney`: `d0ᵀ M1(k) d0 + M0(c)`; `Diagonal`: `d0ᵀ ⋆1 K d0 + diag(c_i m_i)` with
    /// `m` the lumped mass. `k` and `c` are nodal and expected positive (not checked here).
    pub fn fill_system(
        &self,
        variant: Variant,
        k: &[f64],
        c: &[f64],
        values: &mut [f64],
    ) -> Result<(), FemError> {
        check_len("k", k.len(), self.node_count())?;
        check_len("c", c.len(), self.node_count())?;
        check_len("values", values.len(), self.pattern.nnz())?;
        values.fill(0.0);
        match variant {
            Variant::Diagonal => self.fill_diagonal(k, c, values),
            Variant::Whitney => self.fill_whitney(k, c, values),
        }
        Ok(())
    }

    fn fill_diagonal(&self, k: &[f64], c: &[f64], values: &mut [f64]) {
        let p = &self.pattern;
        for (e, &edge) in self.edges.iter().enumerate() {
            let w = self.star1[e] * edge_mean(k, edge);
            let [ij, ji] = p.edge_slots[e];
            values[ij] -= w;
            values[ji] -= w;
            values[p.diagonal_slot[edge[0] as usize]] += w;
            values[p.diagonal_slot[edge[1] as usize]] += w;
        }
        for (i, (&ci, &mi)) in c.iter().zip(&self.mass0_lumped).enumerate() {
            values[p.diagonal_slot[i]] += ci * mi;
        }
    }

    fn fill_whitney(&self, k: &[f64], c: &[f64], values: &mut [f64]) {
        for (t, slots) in self.pattern.triangle_slots.iter().enumerate() {
            let local = self.whitney_element_matrix(t, k, c);
            for (&slot, v) in slots.iter().zip(local.iter()) {
                values[slot] += v;
            }
        }
    }

    /// The 3×3 node block `Dᵀ S M1_T S D + R M0_T R` of triangle `t` (row-major), with
    /// `S = diag(√k_e)`, `R = diag(√c_p)` and `D` the local incidence (a+1 → a+2).
    fn whitney_element_matrix(&self, t: usize, k: &[f64], c: &[f64]) -> [f64; 9] {
        let el = &self.elements[t];
        let tri = self.triangles[t];
        let te = self.triangle_edges[t];
        let s: [f64; 3] = std::array::from_fn(|a| edge_mean(k, self.edges[te[a] as usize]).sqrt());
        let r: [f64; 3] = std::array::from_fn(|p| c[tri[p] as usize].sqrt());
        let w: [[f64; 3]; 3] =
            std::array::from_fn(|a| std::array::from_fn(|b| s[a] * s[b] * el.mass1[a][b]));
        let mut out = [0.0; 9];
        // D[a][a+1] = −1, D[a][a+2] = +1, so (Dᵀ W D)_pq sums ±w over edge pairs.
        for (a, row) in w.iter().enumerate() {
            for (b, &wab) in row.iter().enumerate() {
                let (a1, a2) = ((a + 1) % 3, (a + 2) % 3);
                let (b1, b2) = ((b + 1) % 3, (b + 2) % 3);
                out[3 * a1 + b1] += wab;
                out[3 * a1 + b2] -= wab;
                out[3 * a2 + b1] -= wab;
                out[3 * a2 + b2] += wab;
            }
        }
        for p in 0..3 {
            for q in 0..3 {
                out[3 * p + q] += r[p] * r[q] * p1_mass_entry(el.area, p, q);
            }
        }
        out
    }

    /// The assembled `A(k, c)` as an owned sparse matrix (for analysis and tests; the
    /// solver refills a value array in place instead).
    pub fn system_matrix(
        &self,
        variant: Variant,
        k: &[f64],
        c: &[f64],
    ) -> Result<SparseColMat<usize, f64>, FemError> {
        let mut values = vec![0.0; self.pattern.nnz()];
        self.fill_system(variant, k, c, &mut values)?;
        Ok(SparseColMat::new(self.pattern.symbolic.clone(), values))
    }

    /// `∂/∂k` and `∂/∂c` (nodal) of the bilinear form `λᵀ A(k, c) z`. For `A z = b` with
    /// `b` independent of (k, c) and `Aᵀ λ = ∂L/∂z`, the loss gradients are the negatives.
    pub fn bilinear_coefficient_gradients(
        &self,
        variant: Variant,
        k: &[f64],
        c: &[f64],
        z: &[f64],
        lambda: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>), FemError> {
        let n = self.node_count();
        for (what, v) in [("k", k), ("c", c), ("z", z), ("lambda", lambda)] {
            check_len(what, v.len(), n)?;
        }
        let mut dk = vec![0.0; n];
        let mut dc = vec![0.0; n];
        match variant {
            Variant::Diagonal => {
                for (e, &[i, j]) in self.edges.iter().enumerate() {
                    let (i, j) = (i as usize, j as usize);
                    // λᵀ A z ∋ ⋆1_e k_e (λ_j − λ_i)(z_j − z_i), k_e = (k_i + k_j)/2.
                    let g = 0.5 * self.star1[e] * (lambda[j] - lambda[i]) * (z[j] - z[i]);
                    dk[i] += g;
                    dk[j] += g;
                }
                for (i, d) in dc.iter_mut().enumerate() {
                    *d = self.mass0_lumped[i] * lambda[i] * z[i];
                }
            }
            Variant::Whitney => {
                for (t, tri) in self.triangles.iter().enumerate() {
                    self.whitney_element_gradients(t, tri, k, c, z, lambda, &mut dk, &mut dc);
                }
            }
        }
        Ok((dk, dc))
    }

    #[allow(clippy::too_many_arguments)]
    fn whitney_element_gradients(
        &self,
        t: usize,
        tri: &[u32; 3],
        k: &[f64],
        c: &[f64],
        z: &[f64],
        lambda: &[f64],
        dk: &mut [f64],
        dc: &mut [f64],
    ) {
        let el = &self.elements[t];
        let te = self.triangle_edges[t];
        let node = |p: usize| tri[p] as usize;
        // Local edge differences (a+1 → a+2) of λ and z.
        let u: [f64; 3] =
            std::array::from_fn(|a| lambda[node((a + 2) % 3)] - lambda[node((a + 1) % 3)]);
        let v: [f64; 3] = std::array::from_fn(|a| z[node((a + 2) % 3)] - z[node((a + 1) % 3)]);
        let s: [f64; 3] = std::array::from_fn(|a| edge_mean(k, self.edges[te[a] as usize]).sqrt());
        for a in 0..3 {
            // ∂/∂s_a of Σ_ab s_a s_b m_ab u_a v_b, then ∂s_a/∂k_e = 1/(2 s_a),
            // ∂k_e/∂k_i = 1/2 for both endpoints.
            let ds: f64 = (0..3)
                .map(|b| s[b] * el.mass1[a][b] * (u[a] * v[b] + u[b] * v[a]))
                .sum();
            let dke = ds / (2.0 * s[a]);
            let [i, j] = self.edges[te[a] as usize];
            dk[i as usize] += 0.5 * dke;
            dk[j as usize] += 0.5 * dke;
        }
        let r: [f64; 3] = std::array::from_fn(|p| c[node(p)].sqrt());
        for p in 0..3 {
            let dr: f64 = (0..3)
                .map(|q| {
                    r[q] * p1_mass_entry(el.area, p, q)
                        * (lambda[node(p)] * z[node(q)] + lambda[node(q)] * z[node(p)])
                })
                .sum();
            dc[node(p)] += dr / (2.0 * r[p]);
        }
    }
}

/// `D M D` for diagonal `D = diag(scale)`.
fn scale_symmetric(m: &SparseColMat<usize, f64>, scale: &[f64]) -> SparseColMat<usize, f64> {
    let mut out = m.clone();
    let vals = out.val_mut();
    for_each_entry(m.symbolic(), |slot, row, col| {
        vals[slot] *= scale[row] * scale[col];
    });
    out
}

/// Calls `f(slot, row, col)` for every stored entry of `pattern`, column by column.
pub fn for_each_entry(
    pattern: SymbolicSparseColMatRef<'_, usize>,
    mut f: impl FnMut(usize, usize, usize),
) {
    let row_idx = pattern.row_idx();
    for (col, bounds) in pattern.col_ptr().windows(2).enumerate() {
        let slots = bounds[0]..bounds[1];
        for (slot, &row) in slots.clone().zip(&row_idx[slots]) {
            f(slot, row, col);
        }
    }
}

/// `y = A x` for a sparse column matrix given by pattern and values.
pub fn sparse_matvec(
    pattern: SymbolicSparseColMatRef<'_, usize>,
    values: &[f64],
    x: &[f64],
    y: &mut [f64],
) {
    y.fill(0.0);
    for_each_entry(pattern, |slot, row, col| y[row] += values[slot] * x[col]);
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use faer::Mat;

    /// A small irregular mesh: a perturbed 4×3 grid of a 3×2 rectangle, alternating
    /// diagonals, so no two triangles are congruent.
    pub(crate) fn irregular_mesh() -> Mesh {
        let (nx, ny) = (5usize, 4usize);
        let mut nodes = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                let interior = i > 0 && i + 1 < nx && j > 0 && j + 1 < ny;
                let jitter = if interior {
                    0.17 * ((i * 7 + j * 3) as f64).sin()
                } else {
                    0.0
                };
                nodes.push([i as f64 * 0.75 + jitter, j as f64 * 0.66 - 0.5 * jitter]);
            }
        }
        let id = |i: usize, j: usize| (j * nx + i) as u32;
        let mut tris = Vec::new();
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                if (i + j) % 2 == 0 {
                    tris.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                    tris.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
                } else {
                    tris.push([id(i, j), id(i + 1, j), id(i, j + 1)]);
                    tris.push([id(i + 1, j), id(i + 1, j + 1), id(i, j + 1)]);
                }
            }
        }
        Mesh::from_triangles(nodes, tris).expect("valid mesh")
    }

    fn dense(m: &SparseColMat<usize, f64>) -> Mat<f64> {
        m.as_ref().to_dense()
    }

    fn max_abs_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
        let mut worst = 0.0f64;
        for j in 0..a.ncols() {
            for i in 0..a.nrows() {
                worst = worst.max((a[(i, j)] - b[(i, j)]).abs());
            }
        }
        worst
    }

    fn coefficients(n: usize, seed: f64) -> Vec<f64> {
        (0..n)
            .map(|i| (0.9 * ((i as f64 + seed) * 1.3).sin()).exp())
            .collect()
    }

    #[test]
    fn whitney_mass_pulls_back_to_cotangent_stiffness() {
        let ops = Operators::assemble(&irregular_mesh());
        let d0 = dense(&ops.d0);
        let pulled = d0.transpose() * dense(&ops.mass1) * &d0;
        assert!(max_abs_diff(&pulled, &dense(&ops.stiffness)) < 1e-12);
    }

    #[test]
    fn stiffness_off_diagonals_are_minus_star1() {
        let mesh = irregular_mesh();
        let ops = Operators::assemble(&mesh);
        let k = dense(&ops.stiffness);
        for (e, &[i, j]) in mesh.edges.iter().enumerate() {
            assert!((k[(i as usize, j as usize)] + ops.star1[e]).abs() < 1e-12);
        }
    }

    #[test]
    fn stiffness_rows_sum_to_zero() {
        let ops = Operators::assemble(&irregular_mesh());
        let k = dense(&ops.stiffness);
        for i in 0..k.nrows() {
            let s: f64 = (0..k.ncols()).map(|j| k[(i, j)]).sum();
            assert!(s.abs() < 1e-12, "row {i} sums to {s}");
        }
    }

    #[test]
    fn mass0_sums_to_area_and_lumps_to_row_sums() {
        let mesh = irregular_mesh();
        let ops = Operators::assemble(&mesh);
        let m = dense(&ops.mass0);
        let area: f64 = (0..mesh.triangles.len()).map(|t| mesh.area(t)).sum();
        let total: f64 = (0..m.nrows())
            .flat_map(|i| (0..m.ncols()).map(move |j| (i, j)))
            .map(|(i, j)| m[(i, j)])
            .sum();
        assert!((total - area).abs() < 1e-12 * area);
        assert!((area - 3.0 * 2.0 * 0.99).abs() < 1e-12);
        for i in 0..m.nrows() {
            let s: f64 = (0..m.ncols()).map(|j| m[(i, j)]).sum();
            assert!((s - ops.mass0_lumped[i]).abs() < 1e-14);
        }
    }

    #[test]
    fn whitney_system_matches_weighted_operator_products() {
        let ops = Operators::assemble(&irregular_mesh());
        let n = ops.node_count();
        let (k, c) = (coefficients(n, 0.3), coefficients(n, 2.1));
        let d0 = dense(&ops.d0);
        let expected = d0.transpose() * dense(&ops.weighted_mass1(&k).expect("k")) * &d0
            + dense(&ops.weighted_mass0(&c).expect("c"));
        let a = dense(&ops.system_matrix(Variant::Whitney, &k, &c).expect("A"));
        assert!(max_abs_diff(&a, &expected) < 1e-12);
    }

    #[test]
    fn diagonal_system_matches_star_and_lumped_mass() {
        let ops = Operators::assemble(&irregular_mesh());
        let n = ops.node_count();
        let (k, c) = (coefficients(n, 0.7), coefficients(n, 1.4));
        let d0 = dense(&ops.d0);
        let ke = ops.edge_conductivity(&k).expect("k");
        let star = Mat::<f64>::from_fn(ke.len(), ke.len(), |i, j| {
            if i == j {
                ops.star1[i] * ke[i]
            } else {
                0.0
            }
        });
        let mass = Mat::<f64>::from_fn(n, n, |i, j| {
            if i == j {
                c[i] * ops.mass0_lumped[i]
            } else {
                0.0
            }
        });
        let expected = d0.transpose() * star * &d0 + mass;
        let a = dense(&ops.system_matrix(Variant::Diagonal, &k, &c).expect("A"));
        assert!(max_abs_diff(&a, &expected) < 1e-12);
    }

    #[test]
    fn bilinear_gradients_match_finite_differences() {
        let ops = Operators::assemble(&irregular_mesh());
        let n = ops.node_count();
        let (k, c) = (coefficients(n, 0.2), coefficients(n, 3.3));
        let (z, lam) = (coefficients(n, 5.0), coefficients(n, 8.0));
        for variant in [Variant::Diagonal, Variant::Whitney] {
            let form = |k: &[f64], c: &[f64]| {
                let a = ops.system_matrix(variant, k, c).expect("A");
                let mut az = vec![0.0; n];
                sparse_matvec(a.symbolic(), a.val(), &z, &mut az);
                az.iter().zip(&lam).map(|(x, y)| x * y).sum::<f64>()
            };
            let (dk, dc) = ops
                .bilinear_coefficient_gradients(variant, &k, &c, &z, &lam)
                .expect("grad");
            let h = 1e-6;
            for i in [0, 7, n - 1] {
                let (mut kp, mut km) = (k.clone(), k.clone());
                kp[i] += h;
                km[i] -= h;
                let fd = (form(&kp, &c) - form(&km, &c)) / (2.0 * h);
                assert!(
                    (fd - dk[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{variant:?} dk[{i}]"
                );
                let (mut cp, mut cm) = (c.clone(), c.clone());
                cp[i] += h;
                cm[i] -= h;
                let fd = (form(&k, &cp) - form(&k, &cm)) / (2.0 * h);
                assert!(
                    (fd - dc[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{variant:?} dc[{i}]"
                );
            }
        }
    }

    #[test]
    fn rejects_coefficients_of_wrong_length() {
        let ops = Operators::assemble(&irregular_mesh());
        let n = ops.node_count();
        let err = ops.system_matrix(Variant::Diagonal, &vec![1.0; n - 1], &vec![1.0; n]);
        assert!(matches!(
            err,
            Err(FemError::LengthMismatch { what: "k", .. })
        ));
    }
}
