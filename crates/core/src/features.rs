//! Features: the intrinsic input channels of the coefficient model (paper §3.4 and
//! appendix "Intrinsic feature construction"), `Φ = [HKS (T channels), Poisson depth,
//! goal embedding, alignment] ∈ ℝ^{N×(T+3)}`.
//!
//! Takes a [`Mesh`] (and its [`MeshSystem`]: operators and one symbolic analysis) and a
//! [`Goal`]; hands on [`Features`], one row per node, to `model`. The goal-independent part (eigenpairs, HKS, depth, the
//! factor of the goal operator) is [`GeometryFeatures`], computed once per mesh and
//! reused for every goal by [`GeometryFeatures::with_goal`].
//!
//! Every channel is built from the Laplacian and the goal only, so it is invariant under
//! rigid motions of the scene (the cotangent stiffness and the lumped mass are), and it
//! is also made invariant under uniform scaling `x ↦ s x`, so that features transfer
//! across arena sizes. Under that scaling `λ ↦ λ/s²`, `D`-normalized eigenvectors
//! `φ ↦ φ/s`, nodal masses and the area `A ↦ s² A`, the stiffness is unchanged and P1
//! gradients scale by `1/s`:
//!
//! - **HKS** `h_j(i) = A · Σ_k e^{−λ_k t_j} φ_k(i)² / Σ_k e^{−λ_k t_j}` over the
//!   non-constant pairs `k = 1…K−1`, at times `t_j = τ_j / λ_1` with `τ_j` log-spaced
//!   over the fixed dimensionless range `[hks_tau_min, hks_tau_max]`. `λ_k t_j` and
//!   `A φ_k²` are scale-free, so `h_j` is. Dividing by the (truncated) heat trace
//!   makes each channel average 1 over the domain (`∫φ_k² = 1`), so channels at
//!   different times have comparable magnitudes; the constant pair (`A φ_0² ≡ 1`)
//!   carries no information and is skipped. Eigenvalue clusters are never split by
//!   the truncation: a trailing cluster that may continue past the last computed pair is
//!   dropped, so the sum stays independent of the basis chosen inside a degenerate
//!   eigenspace (which rotations of a symmetric domain can change).
//! - **Poisson depth** `u / max u` with `−Δu = 1`, `u = 0` on boundary nodes: `u ↦ s² u`,
//!   the ratio is scale-free and lies in `[0, 1]`.
//! - **Goal embedding** `u_G / max u_G` with `−Δu_G + c u_G = ρ_G` (Neumann),
//!   `c = goal_c_min / A` (decay length `√(A / goal_c_min)`) and `ρ_G` the unit-mass
//!   indicator of the goal disk (nodal masses inside the disk, normalized to sum 1; the
//!   nearest node when no node is inside). `L + c D` and the load are scale-free, so
//!   `u_G` is.
//! - **Alignment** `(∇g·∇d) / (|∇g| |∇d| + ε)` with `g`, `d` the two channels above and
//!   the gradients (per-triangle P1, area-averaged to nodes) multiplied by `√A`, so `ε`
//!   is dimensionless.
//!
//! The eigenpairs of a mesh finer than the HKS needs come from a coarser mesh of its own
//! outline ([`SpectrumOptions`]): computed there, interpolated, refined by one
//! shift-invert step on the mesh and projected onto its problem (a two-grid eigensolve).
//! On case1 at 19.6k nodes the HKS moves by 7.5e-5 (the channels average 1) and the
//! eigenvalues by 1.6e-4 relative from the mesh's own exact pairs, with a coarse mesh of
//! 2.1k nodes (5e-5 on case2 and forest).

use std::sync::Arc;

use faer::{Mat, Par};
use thiserror::Error;

use crate::eigen::{lowest_eigenpairs_on, ritz_pairs_on, EigenError, EigenOptions, EigenPairs};
use crate::factor::{Cholesky, FactorError, MeshSystem};
use crate::mesh::locate::TriangleGrid;
use crate::mesh::Mesh;
use crate::scene::Goal;

/// Errors from building features.
#[derive(Debug, Error)]
pub enum FeatureError {
    /// An option is out of range.
    #[error("feature option `{key}` is invalid: {reason}")]
    InvalidOption {
        /// Name of the option field.
        key: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The eigensolve failed.
    #[error("eigenpairs for the heat kernel signature: {0}")]
    Eigen(#[from] EigenError),
    /// The mesh is too small or degenerate for the features.
    #[error("mesh unsuitable for features: {0}")]
    Mesh(String),
    /// A sparse factorization failed.
    #[error("factorization of the {what} operator failed: {source}")]
    Factorization {
        /// Which operator.
        what: &'static str,
        /// What failed.
        source: FactorError,
    },
    /// The operators belong to a mesh with another node count.
    #[error("operators have {operators} nodes but the mesh has {mesh}")]
    Mismatch {
        /// Nodes of the operators.
        operators: usize,
        /// Nodes of the mesh.
        mesh: usize,
    },
    /// The goal is unusable.
    #[error("goal is invalid: {0}")]
    Goal(String),
}

/// Options of the feature construction.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeatureOptions {
    /// Number of HKS channels `T` (default 8, as in the paper).
    pub hks_times: usize,
    /// Eigenpairs `K` for the HKS, the constant one included (default 64).
    pub eigenpairs: usize,
    /// Smallest dimensionless HKS time `τ = t λ_1` (default 0.25). The heat kernel is
    /// truncated to `K` pairs, so `e^{−(λ_{K−1} − λ_1) t}` should be small at this
    /// time; [`GeometryFeatures::hks_truncation_weight`] reports it.
    pub hks_tau_min: f64,
    /// Largest dimensionless HKS time (default 16): beyond a few units only the lowest
    /// modes remain.
    pub hks_tau_max: f64,
    /// Relative gap below which consecutive eigenvalues count as one cluster when the
    /// HKS truncation is placed (default 1e-6).
    pub cluster_rel: f64,
    /// Reaction coefficient of the goal embedding in units of `1/area`, dimensionless
    /// (default 1: decay length `√area`).
    pub goal_c_min: f64,
    /// `ε` of the alignment channel, dimensionless (default 1e-3; the scaled gradients
    /// are O(1)). It damps the channel to 0 where either gradient nearly vanishes
    /// (maxima of the depth), where the direction is undefined and rounding would
    /// otherwise decide the sign.
    pub align_eps: f64,
    /// Eigensolver tuning.
    pub eigen: EigenOptions,
    /// Where the eigenpairs are computed: on this mesh, or on a coarser mesh of the
    /// same domain and carried back. Files written before this option (datasets, their
    /// manifests) computed them on the mesh, so a missing key reads as
    /// [`SpectrumOptions::exact`], and that value is left out when written, so those
    /// files' content hashes stay what they were.
    #[serde(
        default = "SpectrumOptions::exact",
        skip_serializing_if = "SpectrumOptions::is_exact"
    )]
    pub spectrum: SpectrumOptions,
    /// Which form of the HKS and the depth the matrix carries ([`FeatureVariant`];
    /// default the paper's). Both forms are computed from the same eigenpairs and
    /// depth solve; the paper's is left out when written, so files written before
    /// this option keep their content hashes.
    #[serde(default, skip_serializing_if = "FeatureVariant::is_paper")]
    pub variant: FeatureVariant,
}

/// The form of the geometry channels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FeatureVariant {
    /// The paper's: HKS at times `τ_j / λ_1` divided by the heat trace, depth divided
    /// by its maximum (`hks_j`, `poisson_depth`). Scale-free, but every value depends
    /// on the whole room.
    #[default]
    Paper,
    /// Local: the HKS at fixed physical times `t_j` log-spaced over
    /// [`LOCAL_HKS_T_MIN_M2`, `LOCAL_HKS_T_MAX_M2`], as `4π t_j Σ_k e^{−λ_k t_j} φ_k(i)²`
    /// over every retained pair (the constant one included), divided by the share of
    /// the kernel Weyl's law gives the retained pairs, so a node far from every wall
    /// reads about 1 at short times and a node on a wall about 2 (its mirror image),
    /// whatever the room's size; and the depth as
    /// `√(2u)` in metres (half the width at the middle of a corridor). What a node reads
    /// depends on the room within a few `√t_j` of it, not on the room's size (`hks_local_j`,
    /// `depth_m`).
    Local,
}

impl crate::Choice for FeatureVariant {
    const ALL: &'static [Self] = &[Self::Paper, Self::Local];

    fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Local => "local",
        }
    }

    fn help(self) -> &'static str {
        match self {
            Self::Paper => "HKS at times from λ₁ over the heat trace, depth over its maximum",
            Self::Local => "HKS at fixed physical times, depth in metres",
        }
    }
}

impl FeatureVariant {
    /// The paper's form.
    pub fn is_paper(&self) -> bool {
        *self == Self::Paper
    }

    /// The stem of its HKS columns (`<stem>_<j>`) and the name of its depth column.
    pub fn column_stems(&self) -> (&'static str, &'static str) {
        match self {
            Self::Paper => ("hks", "poisson_depth"),
            Self::Local => ("hks_local", "depth_m"),
        }
    }

    /// The form whose columns `names` are: local when any is a local column.
    pub fn of_names<S: AsRef<str>>(names: &[S]) -> Self {
        let local = names.iter().any(|n| {
            let n = n.as_ref();
            n == "depth_m" || n.starts_with("hks_local_")
        });
        if local {
            Self::Local
        } else {
            Self::Paper
        }
    }
}

/// Shortest local HKS time, m²: `√t` = 0.32 m. The 64 pairs of an 18 m² room reach
/// λ ≈ 45 /m², so its truncated tail weighs `e^{−4.5}` here (at 0.05 m² the corrected
/// channel still moved by 9 % near a corner between a 3 × 3 m and a 6 × 3 m room).
pub const LOCAL_HKS_T_MIN_M2: f64 = 0.1;
/// Longest local HKS time, m²: `√t` = 1 m, a third of a 3 m room.
pub const LOCAL_HKS_T_MAX_M2: f64 = 1.0;

/// The eigenpairs from a coarser mesh (a two-grid eigensolve): the HKS weighs the
/// `k`-th pair by `e^{−λ_k t}`, so it needs the low end of the spectrum only as finely
/// as the last wanted eigenfunction varies, not at the resolution a fine plan meshes
/// at. When the mesh is finer than that, its outline is meshed again at the coarse
/// edge, the lowest `K + 1 + extra_pairs` pairs are computed there, interpolated onto
/// this mesh (P1), improved by `refine_steps` shift-invert steps on this mesh and
/// projected (Rayleigh–Ritz) onto this mesh's problem. How far the HKS moves is
/// measured by `cargo run -p groundstation-core --example lanczos_probe` and bounded in
/// `tests/features_invariance.rs`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpectrumOptions {
    /// Elements per wavelength of the last wanted eigenfunction on the coarse mesh
    /// (default 6; 0 never coarsens). The wavelength is Weyl's `√(π A / K)`, so the
    /// coarse edge is `√(π A / K) / coarse_elements_per_wavelength` (0.11 m for a 3 m
    /// square room and K = 65). On case1 at 19.6k nodes, 6 per wavelength (a 2.1k-node
    /// coarse mesh) moved the HKS by 7.5e-5 and 8 (2.9k nodes) by 3.6e-5, at 236 and
    /// 325 ms against 536 ms with the pairs on the mesh itself (`lanczos_probe`).
    pub coarse_elements_per_wavelength: f64,
    /// The coarse mesh is used only when its edge is at least this many times the
    /// mesh's mean edge (default 1.5), so a mesh near the coarse resolution keeps its
    /// own exact pairs.
    pub min_coarsening: f64,
    /// Coarse pairs beyond the wanted ones in the Ritz basis (default 8; 16 and 32 moved
    /// the HKS by the same to within 20 % and cost more).
    pub extra_pairs: usize,
    /// Shift-invert subspace steps on the mesh before the projection (default 1).
    pub refine_steps: usize,
    /// Lanczos tolerance on the coarse mesh, relative as in [`EigenOptions`] (default
    /// 1e-4): the refinement and projection on the mesh decide the accuracy, so the
    /// coarse pairs need not be converged far (on case1 at 19.6k nodes, with 16 extra
    /// pairs, the HKS moved from the exact pairs by the same 7.1e-5 at 6 elements per
    /// wavelength and 2.5e-5 at 10 whether the coarse tolerance was 1e-9, 1e-6, 1e-4
    /// or 1e-2).
    pub coarse_tolerance_rel: f64,
}

impl Default for SpectrumOptions {
    fn default() -> Self {
        Self {
            coarse_elements_per_wavelength: 6.0,
            min_coarsening: 1.5,
            extra_pairs: 8,
            refine_steps: 1,
            coarse_tolerance_rel: 1e-4,
        }
    }
}

impl SpectrumOptions {
    /// The pairs always computed on the mesh itself (what training data uses, so that
    /// the documented datasets stay the shipped models' training sets).
    pub fn exact() -> Self {
        Self {
            coarse_elements_per_wavelength: 0.0,
            ..Self::default()
        }
    }

    /// Whether the pairs are always computed on the mesh itself.
    pub fn is_exact(&self) -> bool {
        self.coarse_elements_per_wavelength == 0.0
    }
}

impl FeatureOptions {
    /// These options with the eigenpairs always computed on the mesh itself.
    pub fn with_exact_spectrum(self) -> Self {
        Self {
            spectrum: SpectrumOptions::exact(),
            ..self
        }
    }
}

/// Where [`GeometryFeatures`] took its eigenpairs from.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum SpectrumSource {
    /// Computed on the mesh itself.
    Mesh,
    /// Computed on a coarser mesh of the same domain and projected onto this one.
    Coarse {
        /// Nodes of the coarse mesh.
        nodes: usize,
        /// Its target edge, metres.
        max_edge_m: f64,
    },
}

impl Default for FeatureOptions {
    fn default() -> Self {
        Self {
            hks_times: 8,
            eigenpairs: 64,
            hks_tau_min: 0.25,
            hks_tau_max: 16.0,
            cluster_rel: 1e-6,
            goal_c_min: 1.0,
            align_eps: 1e-3,
            eigen: EigenOptions::default(),
            spectrum: SpectrumOptions::default(),
            variant: FeatureVariant::Paper,
        }
    }
}

fn positive(key: &'static str, value: f64) -> Result<(), FeatureError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(FeatureError::InvalidOption {
            key,
            reason: format!("{value} is not a positive finite number"),
        })
    }
}

impl FeatureOptions {
    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), FeatureError> {
        if self.hks_times == 0 {
            return Err(FeatureError::InvalidOption {
                key: "hks_times",
                reason: "must be at least 1".into(),
            });
        }
        if self.eigenpairs < 2 {
            return Err(FeatureError::InvalidOption {
                key: "eigenpairs",
                reason: "must be at least 2 (the constant pair is skipped)".into(),
            });
        }
        positive("hks_tau_min", self.hks_tau_min)?;
        positive("hks_tau_max", self.hks_tau_max)?;
        if self.hks_tau_max < self.hks_tau_min {
            return Err(FeatureError::InvalidOption {
                key: "hks_tau_max",
                reason: format!(
                    "{} is below hks_tau_min {}",
                    self.hks_tau_max, self.hks_tau_min
                ),
            });
        }
        positive("cluster_rel", self.cluster_rel)?;
        positive("goal_c_min", self.goal_c_min)?;
        positive("align_eps", self.align_eps)?;
        self.eigen.validate()?;
        let sp = &self.spectrum;
        if !(sp.coarse_elements_per_wavelength.is_finite()
            && sp.coarse_elements_per_wavelength >= 0.0)
        {
            return Err(FeatureError::InvalidOption {
                key: "spectrum.coarse_elements_per_wavelength",
                reason: format!(
                    "{} is not a nonnegative finite number",
                    sp.coarse_elements_per_wavelength
                ),
            });
        }
        positive("spectrum.min_coarsening", sp.min_coarsening)?;
        positive("spectrum.coarse_tolerance_rel", sp.coarse_tolerance_rel)?;
        Ok(())
    }

    /// Column names: `hks_0 … hks_{T−1}`, `poisson_depth`, `goal`, `align`, or with
    /// [`FeatureVariant::Local`] `hks_local_0 … hks_local_{T−1}`, `depth_m`, `goal`,
    /// `align`.
    pub fn names(&self) -> Vec<String> {
        let (hks, depth) = self.variant.column_stems();
        (0..self.hks_times)
            .map(|j| format!("{hks}_{j}"))
            .chain([depth, "goal", "align"].map(String::from))
            .collect()
    }
}

/// The feature matrix of one mesh and goal, row-major `N × (T + 3)`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Features {
    /// Column names.
    pub names: Vec<String>,
    /// Rows (mesh nodes).
    pub rows: usize,
    /// Row-major values.
    pub data: Vec<f64>,
}

impl Features {
    /// Number of columns.
    pub fn columns(&self) -> usize {
        self.names.len()
    }

    /// The features of node `i`.
    pub fn row(&self, i: usize) -> &[f64] {
        let c = self.columns();
        &self.data[i * c..(i + 1) * c]
    }

    /// Column `j` as a vector.
    pub fn column(&self, j: usize) -> Vec<f64> {
        let c = self.columns();
        (0..self.rows).map(|i| self.data[i * c + j]).collect()
    }
}

/// The goal-independent features of one mesh, and what each goal then needs.
#[derive(Debug, Clone)]
pub struct GeometryFeatures {
    opts: FeatureOptions,
    /// HKS, row-major `N × T`.
    hks: Vec<f64>,
    /// Local HKS ([`FeatureVariant::Local`]), row-major `N × T`.
    hks_local: Vec<f64>,
    /// Normalized Poisson depth per node.
    depth: Vec<f64>,
    /// `√(2u)` per node, m.
    depth_m: Vec<f64>,
    /// `√A ∇depth` per node.
    depth_gradient: Vec<[f64; 2]>,
    area_m2: f64,
    mass_lumped: Vec<f64>,
    /// Factor of `L + (goal_c_min / A) D`.
    goal_factor: Cholesky,
    hks_times_s: Vec<f64>,
    eigenvalues: Vec<f64>,
    hks_truncation_weight: f64,
    spectrum_source: SpectrumSource,
}

impl GeometryFeatures {
    /// Assembles the operators of `mesh`, analyses their pattern and computes the
    /// goal-independent features.
    pub fn compute(mesh: &Mesh, opts: &FeatureOptions) -> Result<Self, FeatureError> {
        let system = MeshSystem::new(mesh).map_err(|source| FeatureError::Factorization {
            what: "mesh",
            source,
        })?;
        Self::on_system(mesh, &system, opts)
    }

    /// As [`GeometryFeatures::compute`], on the operators and symbolic analysis of
    /// `system` (built for `mesh`): every factorization here is numeric only.
    pub fn on_system(
        mesh: &Mesh,
        system: &Arc<MeshSystem>,
        opts: &FeatureOptions,
    ) -> Result<Self, FeatureError> {
        opts.validate()?;
        let n = mesh.node_count();
        let ops = system.operators();
        if ops.node_count() != n {
            return Err(FeatureError::Mismatch {
                operators: ops.node_count(),
                mesh: n,
            });
        }
        if n < 3 {
            return Err(FeatureError::Mesh(format!("{n} nodes")));
        }
        let area_m2: f64 = ops.mass0_lumped.iter().sum();
        // The eigensolve beside the two factorizations that do not need it.
        let (hks, others) = rayon::join(
            || HeatKernel::compute(mesh, system, opts, area_m2),
            || {
                let depth = poisson_depth(mesh, system)?;
                let reaction =
                    system.shifted_stiffness(opts.goal_c_min / area_m2, &ops.mass0_lumped);
                let goal_factor = system.factor(&reaction, Par::Seq).map_err(|source| {
                    FeatureError::Factorization {
                        what: "goal",
                        source,
                    }
                })?;
                Ok::<_, FeatureError>((depth, goal_factor))
            },
        );
        let (hks, ((depth, depth_m), goal_factor)) = (hks?, others?);
        let depth_gradient = scaled_gradients(mesh, &depth, area_m2);
        Ok(Self {
            opts: *opts,
            hks: hks.values,
            hks_local: hks.local,
            depth,
            depth_m,
            depth_gradient,
            area_m2,
            mass_lumped: ops.mass0_lumped.clone(),
            goal_factor,
            hks_times_s: hks.times,
            eigenvalues: hks.eigenvalues,
            hks_truncation_weight: hks.truncation_weight,
            spectrum_source: hks.source,
        })
    }

    /// Number of nodes.
    pub fn rows(&self) -> usize {
        self.depth.len()
    }

    /// HKS, row-major `N × T`.
    pub fn hks(&self) -> &[f64] {
        &self.hks
    }

    /// Normalized Poisson depth per node, in `[0, 1]`.
    pub fn depth(&self) -> &[f64] {
        &self.depth
    }

    /// Domain area, m².
    pub fn area_m2(&self) -> f64 {
        self.area_m2
    }

    /// The HKS diffusion times `t_j`, m² (the Laplacian's time unit).
    pub fn hks_times(&self) -> &[f64] {
        &self.hks_times_s
    }

    /// The eigenvalues the HKS uses (constant pair first), 1/m².
    pub fn eigenvalues(&self) -> &[f64] {
        &self.eigenvalues
    }

    /// Relative weight of the last retained pair at the smallest HKS time,
    /// `e^{−(λ_last − λ_1) t_0}`: small means the truncation is harmless.
    pub fn hks_truncation_weight(&self) -> f64 {
        self.hks_truncation_weight
    }

    /// Where the eigenpairs came from.
    pub fn spectrum_source(&self) -> SpectrumSource {
        self.spectrum_source
    }

    /// The full feature matrix for `goal`, in the options' variant.
    pub fn with_goal(&self, mesh: &Mesh, goal: &Goal) -> Result<Features, FeatureError> {
        self.with_goal_as(mesh, goal, self.opts.variant)
    }

    /// The feature matrix for `goal` in `variant` (both are kept, from one eigensolve).
    pub fn with_goal_as(
        &self,
        mesh: &Mesh,
        goal: &Goal,
        variant: FeatureVariant,
    ) -> Result<Features, FeatureError> {
        let n = self.rows();
        if mesh.node_count() != n {
            return Err(FeatureError::Mismatch {
                operators: n,
                mesh: mesh.node_count(),
            });
        }
        let mut raw = vec![0.0; n];
        for (i, w) in goal_load(mesh, &self.mass_lumped, goal)? {
            raw[i] = w;
        }
        self.goal_factor.solve_vec_in_place(&mut raw);
        let goal_field = normalized_by_max(&raw, "goal embedding")?;
        let goal_gradient = scaled_gradients(mesh, &goal_field, self.area_m2);
        let t = self.opts.hks_times;
        let cols = t + 3;
        let (hks, depth) = match variant {
            FeatureVariant::Paper => (&self.hks, &self.depth),
            FeatureVariant::Local => (&self.hks_local, &self.depth_m),
        };
        let mut data = Vec::with_capacity(n * cols);
        for i in 0..n {
            data.extend_from_slice(&hks[i * t..(i + 1) * t]);
            let (g, d) = (goal_gradient[i], self.depth_gradient[i]);
            let dot = g[0] * d[0] + g[1] * d[1];
            let norms = g[0].hypot(g[1]) * d[0].hypot(d[1]);
            data.extend_from_slice(&[depth[i], goal_field[i], dot / (norms + self.opts.align_eps)]);
        }
        Ok(Features {
            names: FeatureOptions {
                variant,
                ..self.opts
            }
            .names(),
            rows: n,
            data,
        })
    }
}

/// The features of `mesh` for `goal` (assembles operators and solves everything once;
/// use [`GeometryFeatures`] to reuse the geometry part across goals).
pub fn compute(mesh: &Mesh, goal: &Goal, opts: &FeatureOptions) -> Result<Features, FeatureError> {
    GeometryFeatures::compute(mesh, opts)?.with_goal(mesh, goal)
}

/// The HKS channels and their bookkeeping.
struct HeatKernel {
    values: Vec<f64>,
    /// [`FeatureVariant::Local`]'s channels, row-major `N × T`.
    local: Vec<f64>,
    times: Vec<f64>,
    eigenvalues: Vec<f64>,
    truncation_weight: f64,
    source: SpectrumSource,
}

impl HeatKernel {
    fn compute(
        mesh: &Mesh,
        system: &Arc<MeshSystem>,
        opts: &FeatureOptions,
        area_m2: f64,
    ) -> Result<Self, FeatureError> {
        let n = system.node_count();
        // One pair beyond K shows whether the last cluster continues past the cut.
        let requested = (opts.eigenpairs + 1).min(n);
        let (pairs, source) = match coarse_pairs(mesh, system, requested, opts, area_m2) {
            Some(found) => found,
            None => (
                lowest_eigenpairs_on(system, requested, &opts.eigen)?,
                SpectrumSource::Mesh,
            ),
        };
        let lambda = &pairs.values;
        let mut end = opts.eigenpairs.min(requested);
        if requested > opts.eigenpairs {
            while end > 2 && lambda[end] - lambda[end - 1] <= opts.cluster_rel * lambda[end] {
                end -= 1;
            }
        }
        let lambda_1 = lambda[1];
        if lambda_1.is_nan() || lambda_1 <= opts.cluster_rel * lambda[end - 1] {
            return Err(FeatureError::Mesh(format!(
                "λ_1 = {lambda_1:e} is not positive: the mesh is disconnected"
            )));
        }
        let t_count = opts.hks_times;
        let times: Vec<f64> = log_spaced(t_count, opts.hks_tau_min, opts.hks_tau_max)
            .into_iter()
            .map(|tau| tau / lambda_1)
            .collect();
        // Weights relative to the first non-constant mode avoid underflow at long times.
        let weights: Vec<Vec<f64>> = times
            .iter()
            .map(|&t| {
                (1..end)
                    .map(|k| (-(lambda[k] - lambda_1) * t).exp())
                    .collect()
            })
            .collect();
        // values[i, j] = A / trace_j · Σ_k w_jk φ_k(i)², one pass over each eigenvector.
        let scales: Vec<f64> = weights
            .iter()
            .map(|w| area_m2 / w.iter().sum::<f64>())
            .collect();
        let mut values = vec![0.0; n * t_count];
        let mut wk = vec![0.0; t_count];
        for k in 1..end {
            for (j, w) in wk.iter_mut().enumerate() {
                *w = weights[j][k - 1] * scales[j];
            }
            let col = pairs.vectors.col_as_slice(k);
            for (row, &phi) in values.chunks_exact_mut(t_count).zip(col) {
                let phi2 = phi * phi;
                for (v, w) in row.iter_mut().zip(&wk) {
                    *v += w * phi2;
                }
            }
        }
        let truncation_weight = (-(lambda[end - 1] - lambda_1) * times[0]).exp();
        Ok(Self {
            values,
            local: local_hks(&pairs, end, t_count),
            times,
            eigenvalues: lambda[..end].to_vec(),
            truncation_weight,
            source,
        })
    }
}

/// `count` values log-spaced from `lo` to `hi` (just `lo` when `count` is 1).
fn log_spaced(count: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..count)
        .map(|j| {
            let f = if count == 1 {
                0.0
            } else {
                j as f64 / (count - 1) as f64
            };
            lo * (hi / lo).powf(f)
        })
        .collect()
}

/// [`FeatureVariant::Local`]'s HKS from the first `end` pairs: at each of `t_count`
/// times `t_j` log-spaced over [`LOCAL_HKS_T_MIN_M2`, `LOCAL_HKS_T_MAX_M2`],
/// `4π t_j Σ_{k<end} e^{−λ_k t_j} φ_k(i)² / (1 − e^{−λ_end t_j})`. Far from walls the heat
/// kernel's diagonal is `1/(4π t)` for small `t`, so the sum times `4π t` is about 1 less
/// what the truncation drops. By Weyl's law the spectral density is flat
/// (`λ_k ≈ 4π k / A`), so the pairs below `λ_end` carry the fraction
/// `∫₀^{λ_end} t e^{−λt} dλ = 1 − e^{−λ_end t}` of the kernel, at a wall as in the open
/// (where every density doubles); dividing by it restores the rest.
fn local_hks(pairs: &EigenPairs, end: usize, t_count: usize) -> Vec<f64> {
    let lambda = &pairs.values;
    let times = log_spaced(t_count, LOCAL_HKS_T_MIN_M2, LOCAL_HKS_T_MAX_M2);
    let cut = lambda.get(end).copied().unwrap_or(lambda[end - 1]);
    let scale: Vec<f64> = times
        .iter()
        .map(|t| 4.0 * std::f64::consts::PI * t / (1.0 - (-cut * t).exp()))
        .collect();
    let n = pairs.vectors.nrows();
    let mut values = vec![0.0; n * t_count];
    let mut wk = vec![0.0; t_count];
    for (k, &lambda_k) in lambda.iter().enumerate().take(end) {
        for ((w, t), s) in wk.iter_mut().zip(&times).zip(&scale) {
            *w = s * (-lambda_k.max(0.0) * t).exp();
        }
        let col = pairs.vectors.col_as_slice(k);
        for (row, &phi) in values.chunks_exact_mut(t_count).zip(col) {
            let phi2 = phi * phi;
            for (v, w) in row.iter_mut().zip(&wk) {
                *v += w * phi2;
            }
        }
    }
    values
}

/// The `requested` lowest pairs of `system` through a coarser mesh of `mesh`'s domain
/// ([`SpectrumOptions`]), or `None` when the mesh is not fine enough for that to pay,
/// or any step of it fails (the caller then solves on the mesh itself, which is exact).
fn coarse_pairs(
    mesh: &Mesh,
    system: &Arc<MeshSystem>,
    requested: usize,
    opts: &FeatureOptions,
    area_m2: f64,
) -> Option<(EigenPairs, SpectrumSource)> {
    let sp = &opts.spectrum;
    if sp.coarse_elements_per_wavelength <= 0.0 || mesh.edges.is_empty() {
        return None;
    }
    let wavelength_m = (std::f64::consts::PI * area_m2 / requested as f64).sqrt();
    let coarse_edge_m = wavelength_m / sp.coarse_elements_per_wavelength;
    let mean_edge_m = mesh.edge_lengths().sum::<f64>() / mesh.edges.len() as f64;
    if coarse_edge_m < sp.min_coarsening * mean_edge_m {
        return None;
    }
    let coarse = mesh.coarsened(coarse_edge_m)?.ok()?;
    let wanted = requested + sp.extra_pairs;
    if wanted > coarse.node_count() {
        return None;
    }
    let coarse_system = MeshSystem::new(&coarse).ok()?;
    let coarse_eigen = EigenOptions {
        tolerance_rel: sp.coarse_tolerance_rel,
        ..opts.eigen
    };
    let coarse_pairs = lowest_eigenpairs_on(&coarse_system, wanted, &coarse_eigen).ok()?;
    let basis = interpolate_columns(&coarse, &coarse_pairs.vectors, mesh)?;
    let pairs = ritz_pairs_on(system, basis, requested, sp.refine_steps, &opts.eigen).ok()?;
    Some((
        pairs,
        SpectrumSource::Coarse {
            nodes: coarse.node_count(),
            max_edge_m: coarse_edge_m,
        },
    ))
}

/// The P1 interpolants of the columns of `values` (nodal on `from`) at the nodes of
/// `to`; a node of `to` outside `from` takes the value at the nearest point of `from`.
fn interpolate_columns(from: &Mesh, values: &Mat<f64>, to: &Mesh) -> Option<Mat<f64>> {
    let grid = TriangleGrid::new(from);
    let stencils: Vec<([u32; 3], [f64; 3])> = to
        .nodes
        .iter()
        .map(|&p| {
            grid.locate_or_nearest(from, p)
                .map(|(t, bary)| (from.triangles[t as usize], bary))
        })
        .collect::<Option<_>>()?;
    let mut out = Mat::<f64>::zeros(to.node_count(), values.ncols());
    for k in 0..values.ncols() {
        let src = values.col_as_slice(k);
        for (v, (tri, bary)) in out.col_as_slice_mut(k).iter_mut().zip(&stencils) {
            *v = (0..3).map(|c| bary[c] * src[tri[c] as usize]).sum();
        }
    }
    Some(out)
}

/// `−Δu = 1` with `u = 0` on boundary nodes, divided by its maximum: the stiffness with
/// the boundary nodes pinned, on the shared pattern.
/// The Poisson depth `u` (`−Δu = 1`, 0 on the boundary) divided by its maximum, and
/// `√(2u)` in metres.
fn poisson_depth(
    mesh: &Mesh,
    system: &Arc<MeshSystem>,
) -> Result<(Vec<f64>, Vec<f64>), FeatureError> {
    let ops = system.operators();
    if mesh.boundary_node.iter().all(|&b| b) {
        return Err(FeatureError::Mesh(
            "no interior node for the Poisson depth".into(),
        ));
    }
    let mut values = ops.stiffness.val().to_vec();
    system.pin_nodes(&mesh.boundary_node, &mut values);
    let factor =
        system
            .factor(&values, Par::Seq)
            .map_err(|source| FeatureError::Factorization {
                what: "Poisson depth",
                source,
            })?;
    // Load ∫ 1·φ_i = row sum of the consistent mass = lumped mass; 0 on the pins.
    let mut u: Vec<f64> = (0..mesh.node_count())
        .map(|i| {
            if mesh.boundary_node[i] {
                0.0
            } else {
                ops.mass0_lumped[i]
            }
        })
        .collect();
    factor.solve_vec_in_place(&mut u);
    let metres = u.iter().map(|v| (2.0 * v.max(0.0)).sqrt()).collect();
    Ok((normalized_by_max(&u, "Poisson depth")?, metres))
}

/// Goal load: nodal masses of the nodes in the goal disk (the nearest node if none is
/// inside), normalized to a unit total.
fn goal_load(mesh: &Mesh, mass: &[f64], goal: &Goal) -> Result<Vec<(usize, f64)>, FeatureError> {
    let finite = goal.radius_m.is_finite() && goal.position.iter().all(|v| v.is_finite());
    if !finite || goal.radius_m < 0.0 {
        return Err(FeatureError::Goal(format!("{goal:?}")));
    }
    let dist2 = |p: [f64; 2]| (p[0] - goal.position[0]).powi(2) + (p[1] - goal.position[1]).powi(2);
    let r2 = goal.radius_m * goal.radius_m;
    let mut inside: Vec<(usize, f64)> = mesh
        .nodes
        .iter()
        .enumerate()
        .filter(|(_, p)| dist2(**p) <= r2)
        .map(|(i, _)| (i, mass[i]))
        .collect();
    if inside.is_empty() {
        let nearest = mesh
            .nodes
            .iter()
            .enumerate()
            .min_by(|a, b| dist2(*a.1).total_cmp(&dist2(*b.1)))
            .map(|(i, _)| i)
            .ok_or_else(|| FeatureError::Mesh("empty mesh".into()))?;
        inside.push((nearest, 1.0));
    }
    let total: f64 = inside.iter().map(|(_, w)| w).sum();
    Ok(inside.into_iter().map(|(i, w)| (i, w / total)).collect())
}

/// `values / max(values)`; the maximum must be positive.
fn normalized_by_max(values: &[f64], what: &str) -> Result<Vec<f64>, FeatureError> {
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !(max.is_finite() && max > 0.0) {
        return Err(FeatureError::Mesh(format!("{what} has maximum {max}")));
    }
    Ok(values.iter().map(|v| v / max).collect())
}

/// Nodal gradients of the P1 interpolant of `values`, times `√area`: per-triangle
/// gradients averaged to nodes with triangle-area weights.
pub(crate) fn scaled_gradients(mesh: &Mesh, values: &[f64], area_m2: f64) -> Vec<[f64; 2]> {
    let n = mesh.node_count();
    let mut sum = vec![[0.0; 2]; n];
    let mut weight = vec![0.0; n];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let p = mesh.corners(t);
        let area2 = crate::mesh::signed_area2(p[0], p[1], p[2]);
        let mut g = [0.0; 2];
        for k in 0..3 {
            // ∇λ_k = left normal of the opposite edge / (2|T|) on a counter-clockwise triangle.
            let (b, c) = (p[(k + 1) % 3], p[(k + 2) % 3]);
            let v = values[tri[k] as usize];
            g[0] += v * (b[1] - c[1]) / area2;
            g[1] += v * (c[0] - b[0]) / area2;
        }
        for &v in tri {
            let v = v as usize;
            sum[v][0] += 0.5 * area2 * g[0];
            sum[v][1] += 0.5 * area2 * g[1];
            weight[v] += 0.5 * area2;
        }
    }
    let s = area_m2.sqrt();
    sum.iter()
        .zip(&weight)
        .map(|(g, &w)| {
            if w > 0.0 {
                [s * g[0] / w, s * g[1] / w]
            } else {
                [0.0; 2]
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    //! Unit checks of the pieces with closed forms: the P1 gradient of a linear field is
    //! exact, the goal load has unit mass, and options reject bad keys by name.
    use super::*;

    fn square() -> Mesh {
        let nodes = vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.4, 0.55]];
        let tris = vec![[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]];
        Mesh::from_triangles(nodes, tris).expect("valid")
    }

    #[test]
    fn gradient_of_a_linear_field_is_exact_at_every_node() {
        let mesh = square();
        let values: Vec<f64> = mesh
            .nodes
            .iter()
            .map(|p| 2.0 * p[0] - 3.0 * p[1] + 1.0)
            .collect();
        for g in scaled_gradients(&mesh, &values, 4.0) {
            assert!(
                (g[0] - 4.0).abs() < 1e-12 && (g[1] + 6.0).abs() < 1e-12,
                "{g:?}"
            );
        }
    }

    #[test]
    fn options_written_before_the_coarse_spectrum_read_as_the_exact_one_and_keep_their_text() {
        let old = serde_json::json!({ "hks_times": 8, "eigenpairs": 64 });
        let read: FeatureOptions = serde_json::from_value(old).expect("old options load");
        assert!(read.spectrum.is_exact());
        let exact = FeatureOptions::default().with_exact_spectrum();
        let text = serde_json::to_value(exact).expect("serializes");
        assert!(text.get("spectrum").is_none(), "{text}");
        let coarse = FeatureOptions::default();
        let back: FeatureOptions =
            serde_json::from_value(serde_json::to_value(coarse).expect("serializes"))
                .expect("loads");
        assert_eq!(back, coarse);
        assert!(!coarse.spectrum.is_exact());
    }

    #[test]
    fn goal_load_has_unit_mass_and_falls_back_to_the_nearest_node() {
        let mesh = square();
        let mass = vec![1.0, 2.0, 3.0, 4.0, 5.0];
        let wide = Goal {
            position: [0.5, 0.5],
            radius_m: 0.8,
        };
        let load = goal_load(&mesh, &mass, &wide).expect("valid");
        assert_eq!(load.len(), 5);
        assert!((load.iter().map(|(_, w)| w).sum::<f64>() - 1.0).abs() < 1e-15);
        let tiny = Goal {
            position: [0.95, 0.9],
            radius_m: 0.01,
        };
        assert_eq!(
            goal_load(&mesh, &mass, &tiny).expect("valid"),
            vec![(2, 1.0)]
        );
    }

    #[test]
    fn options_name_the_bad_key() {
        let opts = FeatureOptions {
            hks_tau_max: 0.1,
            ..FeatureOptions::default()
        };
        assert!(matches!(
            opts.validate(),
            Err(FeatureError::InvalidOption {
                key: "hks_tau_max",
                ..
            })
        ));
        assert_eq!(FeatureOptions::default().names().len(), 11);
    }
}
