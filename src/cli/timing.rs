//! `groundstation field time`: times the planner core on a planned field's mesh, stage by
//! stage, the way `benches/peer/compare.py` times the paper's SciPy/CHOLMOD stack on
//! the same mesh (which `field export` writes), so the two can be set side by side as
//! ratios from one run.
//!
//! What is timed, each as the median of `--repeats` runs in this process:
//! - `features`: assembly, the one symbolic analysis, 64 eigenpairs, Poisson depth and
//!   the goal factor (`GeometryFeatures::compute`); the peer: `eigsh` (shift-invert) plus
//!   a CHOLMOD solve of the Poisson problem;
//! - `eigen`: the eigenpairs alone (64 + 1, as the features ask);
//! - `cold_factor_solve`: symbolic analysis, numeric factor and one solve of `A(k, c)`
//!   from assembled operators (the peer: CHOLMOD `analyze` + `factorize` + solve);
//! - `refactor_solve`: numeric refactor and one solve with the field's `k` and `c`, on
//!   the supernodal structure the planner's solver refactors (the peer:
//!   `cholesky_inplace` + solve);
//! - `plan_solve`: what a plan's solve costs, with the iterative refinement and the
//!   componentwise error bound (`Solver::solve`).

use std::path::Path;
use std::time::Instant;

use faer::Par;

use crate::eigen::lowest_eigenpairs_on;
use crate::factor::{FactorKind, FactorUse, MeshSystem};
use crate::features::{FeatureOptions, GeometryFeatures, SpectrumSource};
use crate::fem::Variant;
use crate::field::Field;
use crate::solve::{GoalCondition, Solver};

use super::CliError;

/// Median wall times of each stage, milliseconds.
#[derive(Debug, serde::Serialize)]
struct StageTimes {
    nodes: usize,
    repeats: usize,
    supernodal: bool,
    /// Nodes of the mesh the HKS eigenpairs came from (this mesh's own count when the
    /// pairs were computed on it, else the coarse mesh's).
    spectrum_nodes: usize,
    features_ms: f64,
    /// The features with the eigenpairs computed on this mesh itself.
    features_exact_ms: f64,
    eigen_ms: f64,
    cold_factor_solve_ms: f64,
    refactor_solve_ms: f64,
    plan_solve_ms: f64,
}

impl StageTimes {
    /// Prints the times as one line.
    fn print_line(&self) {
        println!(
            "{} nodes ({} factor), median of {}: features {:.1} ms (eigenpairs from {} \
             nodes; {:.1} ms with them on this mesh, the pairs alone {:.1} ms), \
             cold factor+solve {:.2} ms, refactor+solve {:.2} ms, plan solve {:.2} ms",
            self.nodes,
            if self.supernodal {
                "supernodal"
            } else {
                "simplicial"
            },
            self.repeats,
            self.features_ms,
            self.spectrum_nodes,
            self.features_exact_ms,
            self.eigen_ms,
            self.cold_factor_solve_ms,
            self.refactor_solve_ms,
            self.plan_solve_ms
        );
    }
}

/// Median of `repeats` timings of `f`, milliseconds.
fn median_ms(repeats: usize, mut f: impl FnMut() -> Result<(), CliError>) -> Result<f64, CliError> {
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// Runs `field time`: prints one line per stage, or one JSON object with `json`.
pub(super) fn time_field(path: &Path, repeats: usize, json: bool) -> Result<(), CliError> {
    if repeats == 0 {
        return Err(CliError::input("--repeats must be at least 1"));
    }
    let field = Field::load(path).map_err(CliError::input)?;
    let mesh = field.mesh();
    let (k, c) = (field.conductivity(), field.running_cost());
    let opts = FeatureOptions::default();
    let mut spectrum = SpectrumSource::Mesh;
    let features_ms = median_ms(repeats, || {
        GeometryFeatures::compute(mesh, &opts)
            .map(|g| spectrum = g.spectrum_source())
            .map_err(CliError::failure)
    })?;
    let exact = opts.with_exact_spectrum();
    let features_exact_ms = median_ms(repeats, || {
        GeometryFeatures::compute(mesh, &exact)
            .map(drop)
            .map_err(CliError::failure)
    })?;
    let system = MeshSystem::new(mesh).map_err(CliError::failure)?;
    let eigen_ms = median_ms(repeats, || {
        lowest_eigenpairs_on(&system, opts.eigenpairs + 1, &opts.eigen)
            .map(drop)
            .map_err(CliError::failure)
    })?;
    let ops = system.operators();
    let mut values = vec![0.0; ops.system_pattern().nnz()];
    ops.fill_system(Variant::Diagonal, k, c, &mut values)
        .map_err(CliError::failure)?;
    let b: Vec<f64> = ops.mass0_lumped.clone();
    // The plan's own cold path: the analysis of the pattern, the structure for
    // refactors on its ordering (supernodal), the numeric factor and a solve. The
    // operators each analysis takes are copied before the clock starts.
    let mut copies: Vec<_> = (0..repeats).map(|_| ops.clone()).collect();
    let cold_factor_solve_ms = median_ms(repeats, || {
        let copy = copies
            .pop()
            .ok_or_else(|| CliError::failure("no operators left"))?;
        let cold = MeshSystem::from_operators(copy, FactorKind::Auto).map_err(CliError::failure)?;
        let factor = cold
            .factor_for(FactorUse::Refactors, &values, Par::Seq)
            .map_err(CliError::failure)?;
        let mut x = b.clone();
        factor.solve_vec_in_place(&mut x);
        Ok(())
    })?;
    let mut factor = system
        .factor_for(FactorUse::Refactors, &values, Par::Seq)
        .map_err(CliError::failure)?;
    let refactor_solve_ms = median_ms(repeats, || {
        factor.refactor(&values).map_err(CliError::failure)?;
        let mut x = b.clone();
        factor.solve_vec_in_place(&mut x);
        Ok(())
    })?;
    let mut solver =
        Solver::on_system(mesh, system.clone(), Variant::Diagonal).map_err(CliError::failure)?;
    let goal = GoalCondition::Forcing { goal: field.goal() };
    let plan_solve_ms = median_ms(repeats, || {
        solver
            .solve(k, c, &goal)
            .map(drop)
            .map_err(CliError::failure)
    })?;
    let times = StageTimes {
        nodes: mesh.node_count(),
        repeats,
        supernodal: system.is_supernodal(),
        spectrum_nodes: match spectrum {
            SpectrumSource::Mesh => mesh.node_count(),
            SpectrumSource::Coarse { nodes, .. } => nodes,
        },
        features_ms,
        features_exact_ms,
        eigen_ms,
        cold_factor_solve_ms,
        refactor_solve_ms,
        plan_solve_ms,
    };
    if json {
        let line = serde_json::to_string(&times).map_err(CliError::failure)?;
        println!("{line}");
    } else {
        times.print_line();
    }
    Ok(())
}
