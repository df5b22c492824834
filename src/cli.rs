//! The command line: parses arguments, runs one command, maps errors to exit codes.
//!
//! Exit codes: 0 success; 1 the command ran but failed (e.g. a flight that did not
//! reach its goal, an I/O failure while writing); 2 bad input (usage, a scene,
//! field or other input file that does not load) — in that case one line on
//! stderr says which file, which key and why, and nothing is written.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::fem::Variant;
use crate::field::{Field, FieldQuery, NavigationField};
use crate::plan::{GoalMode, PlanOptions, Stage};
use crate::scene::Scene;

/// Exit code for a command that ran but failed.
pub const EXIT_FAILURE: u8 = 1;
/// Exit code for bad input (usage, unreadable or invalid files).
pub const EXIT_BAD_INPUT: u8 = 2;

/// Flies Crazyflie quadrotors through cluttered rooms with Neural Navigation Functions.
#[derive(Debug, Parser)]
#[command(name = "groundstation", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Plan a navigation field for a scene: mesh, features, solve; writes the field and a PNG.
    Plan(PlanArgs),
    /// Work with a planned field file.
    #[command(subcommand)]
    Field(FieldCommand),
}

#[derive(Debug, clap::Args)]
struct PlanArgs {
    /// Scene file, or the name of a shipped scene (e.g. `case1` for scenes/case1.toml).
    #[arg(long)]
    scene: String,
    /// Output field file (default: logs/<scene>.field).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Output picture (default: the field path with .png).
    #[arg(long)]
    png: Option<PathBuf>,
    /// Operator variant: `diagonal` keeps the discrete maximum principle for every k, c > 0.
    #[arg(long, value_enum, default_value_t = Variant::Diagonal)]
    variant: Variant,
    /// How the goal enters the problem.
    #[arg(long, value_enum, default_value_t = GoalMode::Forcing)]
    goal_mode: GoalMode,
    /// Target mesh edge length in metres (default: the scene's, else chosen from its size).
    #[arg(long)]
    max_edge: Option<f64>,
}

#[derive(Debug, Subcommand)]
enum FieldCommand {
    /// Write a field as CSV for other tools: nodes.csv and triangles.csv.
    Export {
        /// Field file.
        field: PathBuf,
        /// Output directory (created).
        #[arg(long)]
        out: PathBuf,
    },
    /// Print V, ∇V and the policy at a point (or `outside` with the distance to free space).
    Query {
        /// Field file.
        field: PathBuf,
        /// x, metres.
        #[arg(allow_hyphen_values = true)]
        x: f64,
        /// y, metres.
        #[arg(allow_hyphen_values = true)]
        y: f64,
    },
}

/// An error with the exit code it maps to.
#[derive(Debug)]
pub struct CliError {
    /// Exit code.
    pub code: u8,
    /// One-line message.
    pub message: String,
}

impl CliError {
    /// Bad input: exit code 2.
    pub fn input(e: impl std::fmt::Display) -> Self {
        Self { code: EXIT_BAD_INPUT, message: e.to_string() }
    }
    /// Runtime failure: exit code 1.
    pub fn failure(e: impl std::fmt::Display) -> Self {
        Self { code: EXIT_FAILURE, message: e.to_string() }
    }
}

/// Parses the process arguments and runs the command.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", e.message.replace('\n', " "));
            ExitCode::from(e.code)
        }
    }
}

fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Plan(args) => plan(args),
        Command::Field(FieldCommand::Export { field, out }) => export(&field, &out),
        Command::Field(FieldCommand::Query { field, x, y }) => query(&field, x, y),
    }
}

/// Resolves `--scene`: an existing path, else a shipped scene name under `scenes/`
/// (relative to the working directory, then to the package's own directory).
pub fn resolve_scene_path(arg: &str) -> PathBuf {
    let direct = PathBuf::from(arg);
    if direct.exists() || arg.ends_with(".toml") || arg.contains('/') {
        return direct;
    }
    let local = Path::new("scenes").join(format!("{arg}.toml"));
    if local.exists() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes").join(format!("{arg}.toml"))
}

/// Loads a scene named on the command line; a failure is bad input.
pub fn load_scene(arg: &str) -> Result<Scene, CliError> {
    Scene::load(&resolve_scene_path(arg)).map_err(CliError::input)
}

/// Default field path for a scene: `logs/<scene>.field`.
pub fn default_field_path(scene: &Scene) -> PathBuf {
    Path::new("logs").join(format!("{}.field", scene.name))
}

fn plan(args: PlanArgs) -> Result<(), CliError> {
    let scene = load_scene(&args.scene)?;
    if let Some(e) = args.max_edge {
        if !(e.is_finite() && e > 0.0) {
            return Err(CliError::input(format!("--max-edge: {e} is not a positive length")));
        }
    }
    let opts = PlanOptions {
        variant: args.variant,
        goal_mode: args.goal_mode,
        max_edge_m: args.max_edge,
        ..PlanOptions::default()
    };
    let out = args.out.unwrap_or_else(|| default_field_path(&scene));
    let png = args.png.unwrap_or_else(|| out.with_extension("png"));
    let (field, report) = plan_with_progress(&scene, &opts)?;
    write_parent(&out)?;
    write_parent(&png)?;
    field.save(&out).map_err(CliError::failure)?;
    crate::plot::render_field_png(&field, &scene, &png, &crate::plot::PlotOptions::default())
        .map_err(CliError::failure)?;
    println!(
        "planned {}: {} nodes (angles {:.1}°–{:.1}°), mesh {:.0} ms, features {:.0} ms, \
         factor {:.1} ms, solve {:.1} ms, total {:.0} ms; field {}, picture {}",
        scene.name,
        report.nodes,
        report.min_angle_deg,
        report.max_angle_deg,
        report.mesh_ms,
        report.features_ms,
        report.factor_ms,
        report.solve_ms,
        report.total_ms,
        out.display(),
        png.display()
    );
    Ok(())
}

/// Plans with staged progress lines on stderr.
pub fn plan_with_progress(
    scene: &Scene,
    opts: &PlanOptions,
) -> Result<(Field, crate::plan::PlanReport), CliError> {
    let model = crate::model::UnlearnedPde::default();
    let start = std::time::Instant::now();
    let mut step = 0;
    let mut on_stage = |s: Stage| {
        step += 1;
        eprintln!("[{step}/5 {:>6.2} s] {}", start.elapsed().as_secs_f64(), s.describe());
    };
    crate::plan::plan_with(scene, opts, &model, &mut on_stage).map_err(|e| {
        CliError::failure(format!("planning {}: {e}", scene.source))
    })
}

fn write_parent(path: &Path) -> Result<(), CliError> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => std::fs::create_dir_all(dir)
            .map_err(|e| CliError::failure(format!("{}: {e}", dir.display()))),
        _ => Ok(()),
    }
}

fn export(field_path: &Path, out: &Path) -> Result<(), CliError> {
    use std::io::Write;
    let field = Field::load(field_path).map_err(CliError::input)?;
    std::fs::create_dir_all(out).map_err(|e| CliError::failure(format!("{}: {e}", out.display())))?;
    let io = |p: &Path, e: std::io::Error| CliError::failure(format!("{}: {e}", p.display()));
    let nodes_path = out.join("nodes.csv");
    let mut w = std::io::BufWriter::new(std::fs::File::create(&nodes_path).map_err(|e| io(&nodes_path, e))?);
    let mesh = field.mesh();
    writeln!(w, "x,y,V,u_x,u_y,k,c,boundary,goal").map_err(|e| io(&nodes_path, e))?;
    for i in 0..mesh.node_count() {
        let p = mesh.nodes[i];
        let u = field.policy_node(i);
        writeln!(
            w,
            "{},{},{},{},{},{},{},{},{}",
            p[0],
            p[1],
            field.value()[i],
            u[0],
            u[1],
            field.conductivity()[i],
            field.running_cost()[i],
            u8::from(mesh.boundary_node[i]),
            u8::from(field.goal_node()[i])
        )
        .map_err(|e| io(&nodes_path, e))?;
    }
    w.flush().map_err(|e| io(&nodes_path, e))?;
    let tri_path = out.join("triangles.csv");
    let mut w = std::io::BufWriter::new(std::fs::File::create(&tri_path).map_err(|e| io(&tri_path, e))?);
    writeln!(w, "a,b,c").map_err(|e| io(&tri_path, e))?;
    for t in &mesh.triangles {
        writeln!(w, "{},{},{}", t[0], t[1], t[2]).map_err(|e| io(&tri_path, e))?;
    }
    w.flush().map_err(|e| io(&tri_path, e))?;
    println!(
        "wrote {} ({} nodes) and {} ({} triangles)",
        nodes_path.display(),
        mesh.node_count(),
        tri_path.display(),
        mesh.triangles.len()
    );
    Ok(())
}

fn query(field_path: &Path, x: f64, y: f64) -> Result<(), CliError> {
    let field = Field::load(field_path).map_err(CliError::input)?;
    match field.query([x, y]) {
        FieldQuery::Inside { value, grad_value, policy } => println!(
            "V {value:.6} grad_V {:.6} {:.6} u {:.6} {:.6}",
            grad_value[0], grad_value[1], policy[0], policy[1]
        ),
        FieldQuery::Outside { distance_m } => println!("outside {distance_m:.6}"),
    }
    Ok(())
}
