//! Planning: the whole Neural-NF pipeline for one scene, as one call.
//!
//! Takes a validated [`Scene`], a coefficient model and [`PlanOptions`]; runs
//! scene → mesh → features → model → solve and hands on a [`Field`] (V, ∇V and
//! the policy on the mesh, with provenance) plus a [`PlanReport`] of what each
//! stage did and how long it took. Fails, rather than returning noise, when the
//! solve cannot be trusted somewhere in the room.
//!
//! A [`Planner`] keeps what does not depend on the goal (the mesh, its operators and
//! symbolic factorization, the geometry features), so a re-plan for a new goal is the
//! goal embedding, the model and one numeric refactor and solve.

use std::time::Instant;

use thiserror::Error;

use crate::factor::{FactorError, MeshSystem};
use crate::features::{FeatureError, FeatureOptions, GeometryFeatures};
use crate::fem::Variant;
use crate::field::{Field, FieldError, FieldProvenance};
use crate::mesh::{Mesh, MeshError, MeshOptions, MeshQuality};
pub use crate::model::{shipped_model, ModelChoice, DEFAULT_MODEL_BYTES, DEFAULT_MODEL_FILE};
use crate::model::{CoefficientModel, ModelError, UnlearnedPde};
use crate::scene::{Goal, Scene};
use crate::solve::{GoalCondition, SolveError, Solver};

/// How the goal enters the elliptic problem.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GoalMode {
    /// Goal-forced source b_G over the goal disk (the paper's experiments). Default.
    #[default]
    Forcing,
    /// z = 1 fixed on the goal nodes (the exact optimal-control correspondence).
    Dirichlet,
}

impl crate::Choice for GoalMode {
    const ALL: &'static [Self] = &[Self::Forcing, Self::Dirichlet];

    fn name(self) -> &'static str {
        GoalMode::name(self)
    }

    fn help(self) -> &'static str {
        match self {
            Self::Forcing => "goal-forced source over the goal disk (the paper's experiments)",
            Self::Dirichlet => "z = 1 fixed on the goal nodes",
        }
    }
}

impl std::fmt::Display for GoalMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl GoalMode {
    /// Lower-case name, as on the command line.
    pub fn name(self) -> &'static str {
        match self {
            GoalMode::Forcing => "forcing",
            GoalMode::Dirichlet => "dirichlet",
        }
    }
}

/// Options of a plan.
#[derive(Debug, Clone, Default)]
pub struct PlanOptions {
    /// Operator variant; default `diagonal` (keeps the discrete maximum principle).
    pub variant: Variant,
    /// Goal condition; default `forcing`.
    pub goal_mode: GoalMode,
    /// Target mesh edge length, metres; default: the scene's `mesh.max_edge`, else the
    /// scene's default.
    pub max_edge_m: Option<f64>,
    /// Intrinsic feature options.
    pub features: FeatureOptions,
}

/// A stage of the pipeline, reported as it starts (for progress lines).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Meshing the inflated free space.
    Mesh,
    /// Computing intrinsic features (eigenpairs, depth, goal embedding).
    Features,
    /// Evaluating the coefficient model.
    Coefficients,
    /// Assembling, factoring and solving the elliptic problem.
    Solve,
    /// Building the field and its query index.
    Field,
}

impl Stage {
    /// Human-readable description of the stage.
    pub fn describe(self) -> &'static str {
        match self {
            Stage::Mesh => "meshing free space",
            Stage::Features => "computing intrinsic features",
            Stage::Coefficients => "evaluating coefficient model",
            Stage::Solve => "solving the elliptic problem",
            Stage::Field => "building the field",
        }
    }
}

/// What a plan did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PlanReport {
    /// Mesh size and angle bounds.
    pub nodes: usize,
    /// Triangle count.
    pub triangles: usize,
    /// Smallest triangle angle, degrees.
    pub min_angle_deg: f64,
    /// Largest triangle angle, degrees.
    pub max_angle_deg: f64,
    /// Time meshing, ms.
    pub mesh_ms: f64,
    /// Time computing features, ms.
    pub features_ms: f64,
    /// Time in the coefficient model, ms.
    pub model_ms: f64,
    /// Time in numeric factorisation, ms.
    pub factor_ms: f64,
    /// Time in the triangular solves, ms.
    pub solve_ms: f64,
    /// Wall time of the whole plan, ms.
    pub total_ms: f64,
}

/// Errors from planning.
#[derive(Debug, Error)]
pub enum PlanError {
    /// Meshing failed.
    #[error("meshing: {0}")]
    Mesh(#[from] MeshError),
    /// The mesh has negative cotangent weights, so the maximum principle is lost.
    #[error("the mesh has {0} edges with negative cotangent weight (not Delaunay): refusing to plan on it")]
    NotDelaunay(usize),
    /// The symbolic analysis of the mesh's system pattern failed.
    #[error("factorization: {0}")]
    Factor(#[from] FactorError),
    /// Feature computation failed.
    #[error("features: {0}")]
    Features(#[from] FeatureError),
    /// The coefficient model failed.
    #[error("coefficient model: {0}")]
    Model(#[from] ModelError),
    /// The solve failed.
    #[error("solve: {0}")]
    Solve(#[from] SolveError),
    /// V is untrustworthy at some nodes (z below the factorisation's error floor).
    #[error(
        "V cannot be trusted at {count} of {nodes} nodes (z fell below the solver's error floor \
         {floor_m:.2} m and more from the goal): lower the running cost c or raise k"
    )]
    Untrusted {
        /// Untrusted node count.
        count: usize,
        /// Node count.
        nodes: usize,
        /// Smallest Euclidean goal distance of an untrusted node, metres.
        floor_m: f64,
    },
    /// The field could not be built.
    #[error("field: {0}")]
    Field(#[from] FieldError),
}

/// Plans `scene` with the default (unlearned PDE) coefficient model.
pub fn plan(scene: &Scene, opts: &PlanOptions) -> Result<Field, PlanError> {
    plan_with(scene, opts, &UnlearnedPde::default(), &mut |_| {}).map(|(f, _)| f)
}

/// Plans `scene` with `model`, calling `on_stage` as each stage starts.
pub fn plan_with(
    scene: &Scene,
    opts: &PlanOptions,
    model: &dyn CoefficientModel,
    on_stage: &mut dyn FnMut(Stage),
) -> Result<(Field, PlanReport), PlanError> {
    Planner::new(scene, opts, on_stage)?.plan(&scene.goal, model, on_stage)
}

/// Plans `scene` on a given mesh of its free space (for tests that move a mesh
/// rigidly, and for callers that mesh once).
pub fn plan_on_mesh(
    scene: &Scene,
    mesh: Mesh,
    opts: &PlanOptions,
    model: &dyn CoefficientModel,
    on_stage: &mut dyn FnMut(Stage),
) -> Result<(Field, PlanReport), PlanError> {
    Planner::on_mesh(scene, mesh, opts, on_stage)?.plan(&scene.goal, model, on_stage)
}

/// The goal-independent part of a plan of one room: its mesh, operators, symbolic
/// factorization and geometry features, and a solver on them.
pub struct Planner {
    scene: Scene,
    opts: PlanOptions,
    mesh: Mesh,
    quality: MeshQuality,
    geometry: GeometryFeatures,
    solver: Solver,
    /// Stage times of the goal-independent work, reported by the first plan.
    setup: Option<(f64, f64)>,
}

impl Planner {
    /// Meshes `scene`'s free space and computes everything that does not depend on the
    /// goal, calling `on_stage` as each stage starts.
    pub fn new(
        scene: &Scene,
        opts: &PlanOptions,
        on_stage: &mut dyn FnMut(Stage),
    ) -> Result<Self, PlanError> {
        let t0 = Instant::now();
        on_stage(Stage::Mesh);
        let mesh_opts = MeshOptions {
            max_edge_m: opts
                .max_edge_m
                .unwrap_or_else(|| scene.default_max_edge_m()),
            ..MeshOptions::default()
        };
        let mesh = crate::mesh::generate(&scene.config_space(), &mesh_opts)?;
        let mesh_ms = ms(t0);
        let mut planner = Self::on_mesh(scene, mesh, opts, on_stage)?;
        if let Some((m, _)) = planner.setup.as_mut() {
            *m = mesh_ms;
        }
        Ok(planner)
    }

    /// As [`Planner::new`] on a given mesh of the scene's free space.
    pub fn on_mesh(
        scene: &Scene,
        mesh: Mesh,
        opts: &PlanOptions,
        on_stage: &mut dyn FnMut(Stage),
    ) -> Result<Self, PlanError> {
        let quality: MeshQuality = mesh.quality();
        if quality.negative_cot_edges > 0 || quality.encroached_boundary_edges > 0 {
            return Err(PlanError::NotDelaunay(
                quality.negative_cot_edges + quality.encroached_boundary_edges,
            ));
        }
        on_stage(Stage::Features);
        let t1 = Instant::now();
        let system = MeshSystem::new(&mesh)?;
        let geometry = GeometryFeatures::on_system(&mesh, &system, &opts.features)?;
        let solver = Solver::on_system(&mesh, system, opts.variant)?;
        Ok(Self {
            scene: scene.clone(),
            opts: opts.clone(),
            mesh,
            quality,
            geometry,
            solver,
            setup: Some((0.0, ms(t1))),
        })
    }

    /// The mesh every plan of this room uses.
    pub fn mesh(&self) -> &Mesh {
        &self.mesh
    }

    /// Plans for `goal` with `model`: the goal embedding, the coefficients and one
    /// numeric refactor and solve. The first call's report includes the meshing and
    /// the geometry features; later calls report only their own work.
    pub fn plan(
        &mut self,
        goal: &Goal,
        model: &dyn CoefficientModel,
        on_stage: &mut dyn FnMut(Stage),
    ) -> Result<(Field, PlanReport), PlanError> {
        let t0 = Instant::now();
        let setup = self.setup.take();
        if setup.is_none() {
            // The first plan's feature stage was announced with the geometry features.
            on_stage(Stage::Features);
        }
        let (mesh_ms, geometry_ms) = setup.unwrap_or((0.0, 0.0));
        let t1 = Instant::now();
        let features = self
            .geometry
            .with_goal_as(&self.mesh, goal, model.feature_variant())?;
        let features_ms = geometry_ms + ms(t1);

        on_stage(Stage::Coefficients);
        let t2 = Instant::now();
        let coeffs = model.coefficients(&features)?;
        let model_ms = ms(t2);

        on_stage(Stage::Solve);
        let condition = match self.opts.goal_mode {
            GoalMode::Forcing => GoalCondition::Forcing { goal: *goal },
            GoalMode::Dirichlet => GoalCondition::Dirichlet { goal: *goal },
        };
        self.solver.set_temperature(model.temperature_m())?;
        let solution = self.solver.solve(&coeffs.k, &coeffs.c, &condition)?;
        let nodes = &self.mesh.nodes;
        let untrusted: Vec<usize> = (0..nodes.len()).filter(|&i| !solution.trusted[i]).collect();
        if !untrusted.is_empty() {
            let g = goal.position;
            let floor_m = untrusted
                .iter()
                .map(|&i| (nodes[i][0] - g[0]).hypot(nodes[i][1] - g[1]))
                .fold(f64::INFINITY, f64::min);
            return Err(PlanError::Untrusted {
                count: untrusted.len(),
                nodes: nodes.len(),
                floor_m,
            });
        }

        on_stage(Stage::Field);
        let provenance = FieldProvenance {
            scene_name: self.scene.name.clone(),
            scene_sha256: self.scene.sha256.clone(),
            model_id: model.id(),
            temperature_m: model.temperature_m(),
            variant: variant_name(self.opts.variant).to_string(),
            goal_condition: self.opts.goal_mode.name().to_string(),
            groundstation_version: env!("CARGO_PKG_VERSION").to_string(),
        };
        let q = &self.quality;
        let report = PlanReport {
            nodes: q.nodes,
            triangles: q.triangles,
            min_angle_deg: q.min_angle_deg,
            max_angle_deg: q.max_angle_deg,
            mesh_ms,
            features_ms,
            model_ms,
            factor_ms: solution.factor_ms,
            solve_ms: solution.solve_ms,
            total_ms: 0.0,
        };
        let field = Field::new(
            provenance,
            *goal,
            self.mesh.clone(),
            solution.value,
            coeffs.k,
            coeffs.c,
        )?;
        Ok((
            field,
            PlanReport {
                total_ms: mesh_ms + geometry_ms + ms(t0),
                ..report
            },
        ))
    }
}

/// Lower-case name of an operator variant, as on the command line.
pub fn variant_name(v: Variant) -> &'static str {
    crate::Choice::name(v)
}

/// True when `field` was planned from exactly this scene file with these options and
/// model, by this version: otherwise `fly` plans again.
pub fn is_current(
    field: &Field,
    scene: &Scene,
    opts: &PlanOptions,
    model: &dyn CoefficientModel,
) -> bool {
    let p = field.provenance();
    p.scene_sha256 == scene.sha256
        && p.model_id == model.id()
        && p.temperature_m == model.temperature_m()
        && p.variant == variant_name(opts.variant)
        && p.goal_condition == opts.goal_mode.name()
        && p.groundstation_version == env!("CARGO_PKG_VERSION")
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROOM: &str = r#"
name = "tiny"
[arena]
polygon = [[0.0, 0.0], [1.2, 0.0], [1.2, 1.2], [0.0, 1.2]]
[goal]
position = [0.9, 0.9]
[[obstacles]]
kind = "circle"
center = [0.5, 0.5]
radius = 0.15
"#;

    #[test]
    fn model_choice_reads_unlearned_and_paths() {
        assert_eq!("unlearned".parse(), Ok(ModelChoice::Unlearned));
        assert_eq!("UNLEARNED".parse(), Ok(ModelChoice::Unlearned));
        assert_eq!(
            "m/x.safetensors".parse(),
            Ok(ModelChoice::File("m/x.safetensors".into()))
        );
        assert_eq!(ModelChoice::default(), ModelChoice::Shipped);
    }

    #[test]
    fn a_missing_model_file_is_one_line_naming_it() {
        let err = ModelChoice::File("no/such/model.safetensors".into())
            .load()
            .err()
            .expect("missing file");
        let text = err.to_string();
        assert!(text.contains("no/such/model.safetensors"), "{text}");
        assert_eq!(text.lines().count(), 1);
    }

    #[test]
    fn a_field_is_stale_once_the_model_changes() {
        let scene = Scene::from_toml_str(ROOM, "tiny.toml").expect("scene");
        let opts = PlanOptions {
            max_edge_m: Some(0.1),
            ..PlanOptions::default()
        };
        let unlearned = ModelChoice::Unlearned.load().expect("unlearned");
        let neural = ModelChoice::default().load().expect("shipped model");
        let (field, _) = plan_with(&scene, &opts, neural.as_ref(), &mut |_| {}).expect("plan");
        assert!(is_current(&field, &scene, &opts, neural.as_ref()));
        assert!(!is_current(&field, &scene, &opts, unlearned.as_ref()));
        assert!(field.provenance().model_id.starts_with("neural-nf:rooms:"));
    }
}
