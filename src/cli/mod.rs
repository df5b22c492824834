//! The command line: parses arguments, runs one command, maps errors to exit codes.
//!
//! Exit codes: 0 success; 1 the command ran but failed (e.g. a flight that did not
//! reach its goal, an I/O failure while writing); 2 bad input (usage, a scene,
//! field or other input file that does not load) — in that case one line on
//! stderr says which file, which key and why, and nothing is written.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod fly;
mod fly_options;
mod fly_swarm;
#[cfg(feature = "learn")]
mod learn;
mod native;
mod ros2;
mod timing;

use crate::fem::Variant;
use crate::field::{Field, FieldQuery, NavigationField};
use crate::model::CoefficientModel;
use crate::plan::{GoalMode, ModelChoice, PlanOptions, Stage};
use crate::scene::Scene;
use crate::Choice;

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
    /// Work with scene files.
    #[command(subcommand)]
    Scene(SceneCommand),
    /// Fly a scene: plans the field if it is missing or stale, then flies it (SITL by default).
    Fly(Box<FlyArgs>),
    /// Build learning datasets (meshes, features, targets); export or time a training batch.
    #[cfg(feature = "learn")]
    #[command(subcommand)]
    Dataset(learn::DatasetCommand),
    /// Train the coefficient network on a dataset through the solve.
    #[cfg(feature = "learn")]
    Train(learn::TrainArgs),
    /// Score models (relative L2 %, policy cosine distance) on a dataset or on scene files.
    #[cfg(feature = "learn")]
    Eval(learn::EvalArgs),
    /// Run the simulated Crazyflie as its own process: CRTP over UDP in, Vicon UDP out.
    Sitl(SitlArgs),
    /// Read a flight record (also a truncated one) and say what it holds and what was lost;
    /// optionally convert it to a rerun recording.
    Replay {
        /// Flight record (`logs/<run>.mcap`).
        record: PathBuf,
        /// Also write a rerun recording here.
        #[arg(long)]
        rrd: Option<PathBuf>,
        /// Open the rerun viewer on the recording (needs `rerun` on PATH).
        #[arg(long, requires = "rrd")]
        spawn: bool,
        /// The drone of a mission record (`fly --swarm`) to convert with `--rrd`.
        #[arg(long, requires = "rrd")]
        drone: Option<String>,
    },
    /// Latch a Crazyflie's emergency stop (supervisor, port 9): motors off until it is
    /// rebooted. For a drone left flying by another program, or to lock one before
    /// handling it.
    Stop {
        /// Link to the drone: `udp://HOST:PORT` (e.g. `groundstation sitl`),
        /// `radio://DONGLE/CHANNEL/RATE/ADDRESS` or `radio+udp://HOST:PORT` (`sitl --air`).
        #[arg(long)]
        uri: String,
    },
    /// Print a flight's summary and write plots (top-down path, tracking error, thrust).
    Report {
        /// Flight record (`logs/<run>.mcap`).
        record: PathBuf,
        /// Directory for the plots (default: beside the record).
        #[arg(long)]
        out: Option<PathBuf>,
        /// One drone of a mission record (`fly --swarm`); without it a mission is
        /// reported drone by drone, with one picture of every drone's path.
        #[arg(long)]
        drone: Option<String>,
    },
    /// Join the records of a mission's ground stations (`fly --swarm --station`) into
    /// one mission record with every drone's channels.
    Merge {
        /// The stations' mission records (`logs/<run>-<station>.mcap`).
        #[arg(required = true, num_args = 2..)]
        records: Vec<PathBuf>,
        /// The mission record to write.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Debug, clap::Args)]
struct SitlArgs {
    /// Scene name or file: the drone starts at its `flight.start` unless `--start` is given.
    #[arg(long)]
    scene: String,
    /// Start position `x,y`, metres.
    #[arg(long, value_parser = parse_point_arg, allow_hyphen_values = true)]
    start: Option<[f64; 2]>,
    /// Address the simulated Crazyflie answers CRTP on (one packet per datagram).
    #[arg(long, default_value = "127.0.0.1:19850")]
    crtp: std::net::SocketAddr,
    /// Where the Vicon-style pose stream is sent.
    #[arg(long, default_value = "127.0.0.1:51001")]
    vicon: std::net::SocketAddr,
    /// Name of the drone's object in the Vicon stream (and of its NatNet rigid body):
    /// several simulators streaming to one port, each its own object, are one swarm's
    /// mocap.
    #[arg(long, default_value = "cf1")]
    object: String,
    /// Also stream the pose as OptiTrack NatNet frames of data to this address (a host's
    /// data port or a multicast group, e.g. 239.255.42.99:1511).
    #[arg(long)]
    natnet: Option<std::net::SocketAddr>,
    /// Streaming id of the drone's rigid body in the NatNet stream.
    #[arg(long, default_value_t = 1)]
    natnet_id: i32,
    /// NatNet version of the frames' layout (3.0 to 4.1).
    #[arg(long, default_value = "4.1")]
    natnet_version: crate::mocap::natnet::NatNetVersion,
    /// Up axis of the NatNet stream, as Motive's streaming setting: y (Motive's default) or z.
    #[arg(long, default_value = "y", value_parser = parse_up_axis)]
    natnet_up: crate::mocap::natnet::UpAxis,
    /// Also serve a NatNet command port on this UDP address, as Motive's (1510) does:
    /// model definitions (the rigid body named as `--object`, default `cf1`, so `fly
    /// --mocap natnet://…?name=cf1&server=ADDR` finds it by name) and the unicast stream
    /// (`fly --mocap "natnet://0.0.0.0:0?unicast&id=1&server=ADDR"`: frames go to each
    /// client that connected and keeps sending keep-alives, with or without `--natnet`).
    #[arg(long)]
    natnet_command: Option<std::net::SocketAddr>,
    /// Also answer Crazyradio transactions on this UDP address, one per datagram (the
    /// dongle's place for `--uri radio+udp://ADDR`).
    #[arg(long)]
    air: Option<std::net::SocketAddr>,
    /// Simulation speed relative to real time.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Seed of the simulated faults.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The simulated Crazyflie's radio address, 10 hex digits (default E7E7E7E7E7): its
    /// last byte is the id it takes its pose by from a swarm's packed broadcasts.
    #[arg(long, value_parser = parse_radio_address)]
    radio_address: Option<u64>,
    #[command(flatten)]
    firmware: native::FirmwareArgs,
}

/// A radio address of 10 hex digits, as a Crazyradio URI spells it.
fn parse_radio_address(text: &str) -> Result<u64, String> {
    let hex = text.trim_start_matches("0x");
    if hex.len() != 10 {
        return Err(format!("{text:?}: expected 10 hex digits (E7E7E7E701)"));
    }
    u64::from_str_radix(hex, 16).map_err(|_| format!("{text:?}: expected 10 hex digits"))
}

#[derive(Debug, Subcommand)]
enum SceneCommand {
    /// Check a scene file and print what it holds and how it meshes.
    Check {
        /// Scene file or shipped scene name.
        scene: String,
    },
    /// Turn an occupancy grid (Moving AI `.map`, or a PNG where dark is blocked) into a scene file.
    FromGrid {
        /// Grid file.
        grid: PathBuf,
        /// Crop `x,y,w,h` in cells (row 0 at the top of the map).
        #[arg(long, value_parser = parse_crop)]
        crop: Option<[usize; 4]>,
        /// Edge length of one cell, metres.
        #[arg(long, default_value_t = 0.25)]
        cell: f64,
        /// Goal `x,y` in metres in the scene frame.
        #[arg(long, value_parser = parse_point_arg, allow_hyphen_values = true)]
        goal: [f64; 2],
        /// Start `x,y` in metres in the scene frame.
        #[arg(long, value_parser = parse_point_arg, allow_hyphen_values = true)]
        start: Option<[f64; 2]>,
        /// Scene name (default: from the grid file name).
        #[arg(long)]
        name: Option<String>,
        /// Output scene file.
        #[arg(short = 'o', long = "out")]
        out: PathBuf,
    },
}

/// `groundstation stop --uri URI`.
fn emergency_stop(uri: &str) -> Result<(), CliError> {
    use crate::link::params::{emergency_stop, PushTiming};
    use crate::link::LinkUri;
    let parsed: LinkUri = uri.parse().map_err(CliError::input)?;
    let start = std::time::Instant::now();
    let mut wait = || {
        std::thread::sleep(std::time::Duration::from_millis(1));
        start.elapsed().as_secs_f64()
    };
    let state = match parsed {
        LinkUri::Sitl { .. } => {
            return Err(CliError::input(
                "the in-process simulator has no drone to stop: give udp://HOST:PORT for `groundstation sitl`",
            ))
        }
        LinkUri::Udp(addr) => {
            let mut link = crate::link::udp::UdpLink::connect(addr).map_err(CliError::failure)?;
            emergency_stop(&mut link, &mut wait, PushTiming::default())
        }
        #[cfg(feature = "radio")]
        LinkUri::Radio(uri) => {
            let runtime = tokio::runtime::Runtime::new().map_err(CliError::failure)?;
            let mut link = runtime
                .block_on(crate::link::radio::RadioLink::open(&uri))
                .map_err(CliError::failure)?;
            emergency_stop(&mut link, &mut wait, PushTiming::default())
        }
        #[cfg(not(feature = "radio"))]
        LinkUri::Radio(uri) => {
            return Err(CliError::input(format!(
                "{uri}: built without the `radio` feature"
            )))
        }
    }
    .map_err(CliError::failure)?;
    match state {
        Some(state) => println!(
            "emergency stop latched: the supervisor reports locked (state bits {state:#06x}); reboot the Crazyflie to fly it again"
        ),
        None => println!(
            "emergency stop sent by the older path (localization port): this firmware predates the supervisor port and cannot confirm the lock; reboot the Crazyflie to fly it again"
        ),
    }
    Ok(())
}

pub(crate) fn parse_point_arg(text: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let bad = || format!("expected x,y in metres, got {text:?}");
    match parts.as_slice() {
        [x, y] => {
            let (x, y): (f64, f64) = (x.parse().map_err(|_| bad())?, y.parse().map_err(|_| bad())?);
            if x.is_finite() && y.is_finite() {
                Ok([x, y])
            } else {
                Err(bad())
            }
        }
        _ => Err(bad()),
    }
}

fn parse_crop(text: &str) -> Result<[usize; 4], String> {
    let v: Result<Vec<usize>, _> = text.split(',').map(|p| p.trim().parse::<usize>()).collect();
    match v {
        Ok(v) if v.len() == 4 && v[2] > 0 && v[3] > 0 => Ok([v[0], v[1], v[2], v[3]]),
        _ => Err(format!(
            "expected x,y,w,h in cells (w, h > 0), got {text:?}"
        )),
    }
}

/// `fly`: the flight options and the coefficient model that plans a stale field.
#[derive(Debug, clap::Args)]
struct FlyArgs {
    #[command(flatten)]
    opts: fly_options::FlyOptions,
    /// Coefficient model when the field must be planned: `unlearned`, `unlearned:ε`
    /// (k = c = 1 at temperature ε metres) or a .safetensors file (default: the shipped
    /// models/rooms.safetensors).
    #[arg(long)]
    model: Option<ModelChoice>,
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
    #[arg(long, value_parser = choice::<Variant>(), default_value_t = Variant::Diagonal)]
    variant: Variant,
    /// How the goal enters the problem.
    #[arg(long, value_parser = choice::<GoalMode>(), default_value_t = GoalMode::Forcing)]
    goal_mode: GoalMode,
    /// Target mesh edge length in metres (default: the scene's, else chosen from its size).
    #[arg(long)]
    max_edge: Option<f64>,
    /// Coefficient model: `unlearned` (k = 1, c = 4), `unlearned:ε` (k = c = 1 at
    /// temperature ε metres) or a .safetensors file (default: the shipped
    /// models/rooms.safetensors).
    #[arg(long)]
    model: Option<ModelChoice>,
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
    /// List the equilibria of the policy a drone flies (found exactly: it is affine per
    /// triangle) with their kind; exit 1 when a sink lies outside the goal disk.
    Check {
        /// Field file.
        field: PathBuf,
    },
    /// Time the planner core on the field's mesh, stage by stage (medians), for the side
    /// by side comparison with the paper's Python stack (`benches/peer/compare.py`).
    Time {
        /// Field file.
        field: PathBuf,
        /// Runs per stage; the median is reported.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Print one JSON object instead of a line of text.
        #[arg(long)]
        json: bool,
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
        Self {
            code: EXIT_BAD_INPUT,
            message: e.to_string(),
        }
    }
    /// Runtime failure: exit code 1.
    pub fn failure(e: impl std::fmt::Display) -> Self {
        Self {
            code: EXIT_FAILURE,
            message: e.to_string(),
        }
    }
}

/// Parses the process arguments and runs the command.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return usage_error(&e),
    };
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", e.message.replace('\n', " "));
            ExitCode::from(e.code)
        }
    }
}

/// Help and version go out as clap writes them; a usage error is one line on stderr
/// (clap's message and its list of possible values) and exit 2.
fn usage_error(e: &clap::Error) -> ExitCode {
    use clap::error::ErrorKind;
    if matches!(
        e.kind(),
        ErrorKind::DisplayHelp
            | ErrorKind::DisplayVersion
            | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
    ) {
        let _ = e.print();
        return if e.use_stderr() {
            ExitCode::from(EXIT_BAD_INPUT)
        } else {
            ExitCode::SUCCESS
        };
    }
    let rendered = e.render().to_string();
    let line = rendered
        .lines()
        .map(str::trim)
        .take_while(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(" ");
    eprintln!("{line}");
    ExitCode::from(EXIT_BAD_INPUT)
}

/// Loads the `--model` of `plan` or `fly` (default the shipped rooms model); a file
/// that is missing or does not load is bad input.
fn load_model(choice: Option<&ModelChoice>) -> Result<Box<dyn CoefficientModel>, CliError> {
    let choice = choice.cloned().unwrap_or_default();
    choice.load().map_err(|e| match choice {
        ModelChoice::File(_) | ModelChoice::UnlearnedAt(_) => {
            CliError::input(format!("--model: {e}"))
        }
        ModelChoice::Unlearned | ModelChoice::Shipped => CliError::failure(e),
    })
}

fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Plan(args) => plan(args),
        #[cfg(feature = "learn")]
        Command::Dataset(learn::DatasetCommand::Build(args)) => learn::dataset_build(args),
        #[cfg(feature = "learn")]
        Command::Dataset(learn::DatasetCommand::Export(args)) => learn::dataset_export(args),
        #[cfg(feature = "learn")]
        Command::Dataset(learn::DatasetCommand::TimeStep(args)) => learn::dataset_time_step(args),
        #[cfg(feature = "learn")]
        Command::Train(args) => learn::train(args),
        #[cfg(feature = "learn")]
        Command::Eval(args) => learn::eval(args),
        Command::Field(FieldCommand::Export { field, out }) => export(&field, &out),
        Command::Field(FieldCommand::Query { field, x, y }) => query(&field, x, y),
        Command::Field(FieldCommand::Check { field }) => check_field(&field),
        Command::Field(FieldCommand::Time {
            field,
            repeats,
            json,
        }) => timing::time_field(&field, repeats, json),
        Command::Fly(args) => {
            let args = *args;
            fly::fly(args.opts, args.model.as_ref())
        }
        Command::Sitl(args) => sitl(args),
        Command::Stop { uri } => emergency_stop(&uri),
        Command::Replay {
            record,
            rrd,
            spawn,
            drone,
        } => replay(&record, rrd.as_deref(), spawn, drone.as_deref()),
        Command::Report { record, out, drone } => {
            let out =
                out.unwrap_or_else(|| record.parent().map_or_else(PathBuf::new, Path::to_path_buf));
            match drone {
                Some(name) => {
                    let summary = crate::record::report_drone(&record, &name, &out)
                        .map_err(CliError::input)?;
                    println!("{summary}");
                }
                None => match crate::record::report(&record, &out) {
                    Ok(summary) => println!("{summary}"),
                    Err(crate::record::RecordError::Mission { .. }) => {
                        let mission = crate::record::report_mission(&record, &out)
                            .map_err(CliError::input)?;
                        print!("{mission}");
                    }
                    Err(e) => return Err(CliError::input(e)),
                },
            }
            Ok(())
        }
        Command::Merge { records, out } => {
            let summary = crate::record::merge_missions(&records, &out).map_err(CliError::input)?;
            println!("{summary}");
            Ok(())
        }
        Command::Scene(SceneCommand::Check { scene }) => check_scene(&scene),
        Command::Scene(SceneCommand::FromGrid {
            grid,
            crop,
            cell,
            goal,
            start,
            name,
            out,
        }) => from_grid(&grid, crop, cell, goal, start, name, &out),
    }
}

/// The field `fly` flies: the one at `logs/<scene>.field` when it was planned from
/// exactly this scene file, model and options; otherwise planned again and saved.
pub(crate) fn current_field(
    scene: &Scene,
    opts: &PlanOptions,
    model: &dyn CoefficientModel,
) -> Result<Field, CliError> {
    let path = default_field_path(scene);
    if let Ok(field) = Field::load(&path) {
        if crate::plan::is_current(&field, scene, opts, model) {
            eprintln!("using the planned field {}", path.display());
            return Ok(field);
        }
        eprintln!(
            "{} is stale (scene, model or version changed): planning again",
            path.display()
        );
    }
    let (field, report) = plan_with_progress(scene, opts, model)?;
    write_parent(&path)?;
    field.save(&path).map_err(CliError::failure)?;
    let png = path.with_extension("png");
    crate::plot::render_field_png(&field, scene, &png, &crate::plot::PlotOptions::default())
        .map_err(CliError::failure)?;
    eprintln!(
        "planned {} nodes in {:.0} ms: {} and {}",
        report.nodes,
        report.total_ms,
        path.display(),
        png.display()
    );
    Ok(field)
}

fn replay(
    record: &Path,
    rrd: Option<&Path>,
    spawn: bool,
    drone: Option<&str>,
) -> Result<(), CliError> {
    let summary = crate::record::replay(record).map_err(CliError::input)?;
    print!("{summary}");
    if let Some(rrd) = rrd {
        rrd_convert(record, rrd, spawn, drone)?;
    }
    Ok(())
}

#[cfg(feature = "rerun")]
fn rrd_convert(
    record: &Path,
    rrd: &Path,
    spawn: bool,
    drone: Option<&str>,
) -> Result<(), CliError> {
    write_parent(rrd)?;
    let summary = crate::record::rrd::convert(record, rrd, drone).map_err(|e| match e {
        crate::record::RecordError::Mission { .. } => CliError::input(e),
        other => CliError::failure(other),
    })?;
    println!("wrote {}: {summary:?}", rrd.display());
    if spawn {
        crate::record::rrd::spawn_viewer(rrd).map_err(CliError::failure)?;
    }
    Ok(())
}

#[cfg(not(feature = "rerun"))]
fn rrd_convert(
    _record: &Path,
    _rrd: &Path,
    _spawn: bool,
    _drone: Option<&str>,
) -> Result<(), CliError> {
    Err(CliError::input(
        "--rrd: this build has no rerun support (build with --features rerun)",
    ))
}

/// `y` or `z` (`sitl --natnet-up`).
fn parse_up_axis(text: &str) -> Result<crate::mocap::natnet::UpAxis, String> {
    match text {
        "y" => Ok(crate::mocap::natnet::UpAxis::Y),
        "z" => Ok(crate::mocap::natnet::UpAxis::Z),
        _ => Err(format!("expected y or z, got {text:?}")),
    }
}

fn sitl(args: SitlArgs) -> Result<(), CliError> {
    let scene = load_scene(&args.scene)?;
    let Some(start) = args.start.or(scene.flight.start) else {
        return Err(CliError::input(format!(
            "{}: flight.start: the scene has no start: give --start x,y",
            scene.source
        )));
    };
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err(CliError::input(format!(
            "--speed: {} is not a positive factor",
            args.speed
        )));
    }
    let cfg = crate::sim::SimConfig {
        seed: args.seed,
        initial_position_m: [start[0], start[1], 0.0],
        object_name: args.object.clone(),
        radio_address: args
            .radio_address
            .unwrap_or(crate::sim::DEFAULT_RADIO_ADDRESS),
        ..crate::sim::SimConfig::default()
    };
    if let Some(binary) = &args.firmware.firmware {
        let refused = [
            (args.air.is_some(), "--air"),
            (args.natnet.is_some(), "--natnet"),
            (args.natnet_command.is_some(), "--natnet-command"),
            (args.speed != 1.0, "--speed"),
        ];
        if let Some((_, flag)) = refused.iter().find(|(given, _)| *given) {
            return Err(CliError::input(format!(
                "{flag}: not with --firmware (the firmware runs in real time and answers CRTP over UDP, with a Vicon stream)"
            )));
        }
        return native::serve(cfg, &args.firmware, binary, args.crtp, args.vicon);
    }
    let air = args
        .air
        .map(|a| format!(", Crazyradio air on radio+udp://{a}"))
        .unwrap_or_default();
    let runtime = tokio::runtime::Runtime::new().map_err(CliError::failure)?;
    let unicast = match args.natnet_command {
        Some(addr) => Some(crate::sim::serve::UnicastClients::new(
            runtime
                .block_on(tokio::net::UdpSocket::bind(addr))
                .map_err(|e| CliError::input(format!("--natnet-command {addr}: {e}")))?,
        )),
        None => None,
    };
    let natnet =
        (args.natnet.is_some() || unicast.is_some()).then(|| crate::sim::serve::NatNetTarget {
            addr: args.natnet,
            unicast: unicast.clone(),
            rigid_body_id: args.natnet_id,
            version: args.natnet_version,
            up: args.natnet_up,
        });
    let natnet_line = natnet.as_ref().map(natnet_line).unwrap_or_default();
    eprintln!(
        "simulated Crazyflie at ({:.2}, {:.2}): CRTP on udp://{}{air}, Vicon stream to {}{natnet_line}",
        start[0], start[1], args.crtp, args.vicon
    );
    let bodies = vec![crate::mocap::natnet::NatNetRigidBodyDescription {
        name: cfg.object_name.clone(),
        id: args.natnet_id,
        parent_id: -1,
        offset_m: [0.0; 3],
    }];
    runtime.block_on(async {
        let commands = async {
            match unicast {
                Some(clients) => {
                    if let Ok(addr) = clients.local_addr() {
                        eprintln!(
                            "NatNet command port (model definitions: rigid body {:?}, id {}; unicast stream) on udp://{addr}",
                            bodies[0].name, bodies[0].id
                        );
                    }
                    crate::sim::serve::serve_natnet_commands(clients, args.natnet_version, bodies)
                        .await
                }
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            r = crate::sim::serve::serve(cfg, args.crtp, args.air, args.vicon, natnet, args.speed) => r.map_err(CliError::failure),
            r = commands => r.map_err(CliError::failure),
            _ = tokio::signal::ctrl_c() => Ok(()),
        }
    })
}

/// The start-up line's words for the SITL's NatNet stream `t`.
fn natnet_line(t: &crate::sim::serve::NatNetTarget) -> String {
    let to: Vec<String> = t
        .addr
        .map(|a| a.to_string())
        .into_iter()
        .chain(t.unicast.as_ref().map(|_| "unicast clients".to_string()))
        .collect();
    format!(
        ", NatNet {} stream (rigid body {}, {:?}-up) to {}",
        t.version,
        t.rigid_body_id,
        t.up,
        to.join(" and ")
    )
}

fn check_scene(arg: &str) -> Result<(), CliError> {
    let scene = load_scene(arg)?;
    let mesh = scene
        .mesh()
        .map_err(|e| CliError::failure(format!("{}: meshing: {e}", scene.source)))?;
    let q = mesh.quality();
    println!(
        "{}: {} obstacles, goal ({:.3}, {:.3}) r {:.3} m, start {}, inflation {:.3} m; mesh {} nodes, \
         {} triangles, angles {:.1}°–{:.1}°, {} negative cotangent weights",
        scene.name,
        scene.obstacles.len(),
        scene.goal.position[0],
        scene.goal.position[1],
        scene.goal.radius_m,
        scene.flight.start.map_or("none".to_string(), |s| format!("({:.3}, {:.3})", s[0], s[1])),
        scene.inflation_m(),
        q.nodes,
        q.triangles,
        q.min_angle_deg,
        q.max_angle_deg,
        q.negative_cot_edges
    );
    Ok(())
}

fn from_grid(
    path: &Path,
    crop: Option<[usize; 4]>,
    cell_m: f64,
    goal: [f64; 2],
    start: Option<[f64; 2]>,
    name: Option<String>,
    out: &Path,
) -> Result<(), CliError> {
    if !(cell_m.is_finite() && cell_m > 0.0) {
        return Err(CliError::input(format!(
            "--cell: {cell_m} is not a positive length"
        )));
    }
    let mut grid = crate::grid::OccupancyGrid::load(path).map_err(CliError::input)?;
    if let Some([x, y, w, h]) = crop {
        grid = grid.crop(x, y, w, h).map_err(CliError::input)?;
    }
    let name = name.unwrap_or_else(|| scene_name_from(path));
    let text = crate::grid::scene_toml_from_grid(&grid, cell_m, goal, start, &name)
        .map_err(CliError::input)?;
    // The written scene must load: check before writing anything.
    let scene = Scene::from_toml_str(&text, &out.display().to_string()).map_err(CliError::input)?;
    write_parent(out)?;
    std::fs::write(out, text).map_err(|e| CliError::failure(format!("{}: {e}", out.display())))?;
    println!(
        "wrote {} ({}: {} obstacles, {:.1} m × {:.1} m)",
        out.display(),
        scene.name,
        scene.obstacles.len(),
        grid.width as f64 * cell_m,
        grid.height as f64 * cell_m
    );
    Ok(())
}

/// A scene name (`[a-z0-9_-]+`) from a file name.
fn scene_name_from(path: &Path) -> String {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("grid");
    let name: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else if c == '-' {
                '-'
            } else {
                '_'
            }
        })
        .collect();
    if name.is_empty() {
        "grid".to_string()
    } else {
        name
    }
}

/// A name on the command line: a file to read, or a name shipped with the binary.
enum Named {
    /// A path given, or `DIR/NAME.toml` found in the working directory (a user's own
    /// copy there wins over the shipped one).
    File(PathBuf),
    /// No such file: the shipped one of this name, if any.
    Shipped(String),
}

/// Resolves `--scene` or `--swarm`: an existing path, anything that looks like a path,
/// `dir/NAME.toml` in the working directory, else the name of a shipped file.
fn resolve_named(arg: &str, dir: &str) -> Named {
    let direct = PathBuf::from(arg);
    if direct.exists() || arg.ends_with(".toml") || arg.contains('/') {
        return Named::File(direct);
    }
    let local = Path::new(dir).join(format!("{arg}.toml"));
    if local.exists() {
        return Named::File(local);
    }
    Named::Shipped(arg.to_string())
}

/// Loads a scene named on the command line (a file, or a shipped scene by name); a
/// failure is bad input.
pub fn load_scene(arg: &str) -> Result<Scene, CliError> {
    load_named(
        arg,
        ("--scene", "scenes", &crate::scene::SHIPPED_SCENES),
        Scene::load,
        Scene::shipped,
    )
}

/// Loads `arg` of `flag` (a name looked up in `dir`, with its `shipped` names): the file
/// by `load`, else the shipped one by `shipped`; a failure, or a name that is neither,
/// is bad input in one line.
pub(crate) fn load_named<T, E: std::fmt::Display>(
    arg: &str,
    (flag, dir, shipped_names): (&str, &str, &[&str]),
    load: impl FnOnce(&Path) -> Result<T, E>,
    shipped: impl FnOnce(&str) -> Option<Result<T, E>>,
) -> Result<T, CliError> {
    match resolve_named(arg, dir) {
        Named::File(path) => load(&path).map_err(CliError::input),
        Named::Shipped(name) => shipped(&name)
            .ok_or_else(|| {
                CliError::input(format!(
                    "{flag} {name}: no such file, and nothing shipped of that name ({})",
                    shipped_names.join(", ")
                ))
            })?
            .map_err(CliError::input),
    }
}

/// Default field path for a scene: `logs/<scene>.field`.
pub fn default_field_path(scene: &Scene) -> PathBuf {
    Path::new("logs").join(format!("{}.field", scene.name))
}

fn plan(args: PlanArgs) -> Result<(), CliError> {
    let scene = load_scene(&args.scene)?;
    if let Some(e) = args.max_edge {
        if !(e.is_finite() && e > 0.0) {
            return Err(CliError::input(format!(
                "--max-edge: {e} is not a positive length"
            )));
        }
    }
    let opts = PlanOptions {
        variant: args.variant,
        goal_mode: args.goal_mode,
        max_edge_m: args.max_edge,
        ..PlanOptions::default()
    };
    let model = load_model(args.model.as_ref())?;
    let out = args.out.unwrap_or_else(|| default_field_path(&scene));
    let png = args.png.unwrap_or_else(|| out.with_extension("png"));
    let (field, report) = plan_with_progress(&scene, &opts, model.as_ref())?;
    write_parent(&out)?;
    write_parent(&png)?;
    field.save(&out).map_err(CliError::failure)?;
    crate::plot::render_field_png(&field, &scene, &png, &crate::plot::PlotOptions::default())
        .map_err(CliError::failure)?;
    println!(
        "planned {} with {}: {} nodes (angles {:.1}°–{:.1}°), mesh {:.0} ms, features {:.0} ms, \
         model {:.1} ms, factor {:.1} ms, solve {:.1} ms, total {:.0} ms; field {}, picture {}",
        scene.name,
        field.provenance().model_id,
        report.nodes,
        report.min_angle_deg,
        report.max_angle_deg,
        report.mesh_ms,
        report.features_ms,
        report.model_ms,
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
    model: &dyn CoefficientModel,
) -> Result<(Field, crate::plan::PlanReport), CliError> {
    let start = std::time::Instant::now();
    let mut step = 0;
    let mut on_stage = |s: Stage| {
        step += 1;
        eprintln!(
            "[{step}/5 {:>6.2} s] {}",
            start.elapsed().as_secs_f64(),
            s.describe()
        );
    };
    crate::plan::plan_with(scene, opts, model, &mut on_stage)
        .map_err(|e| CliError::failure(format!("planning {}: {e}", scene.source)))
}

pub(crate) fn write_parent(path: &Path) -> Result<(), CliError> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => std::fs::create_dir_all(dir)
            .map_err(|e| CliError::failure(format!("{}: {e}", dir.display()))),
        _ => Ok(()),
    }
}

fn export(field_path: &Path, out: &Path) -> Result<(), CliError> {
    use std::io::Write;
    let field = Field::load(field_path).map_err(CliError::input)?;
    std::fs::create_dir_all(out)
        .map_err(|e| CliError::failure(format!("{}: {e}", out.display())))?;
    let io = |p: &Path, e: std::io::Error| CliError::failure(format!("{}: {e}", p.display()));
    let nodes_path = out.join("nodes.csv");
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(&nodes_path).map_err(|e| io(&nodes_path, e))?,
    );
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
    let mut w =
        std::io::BufWriter::new(std::fs::File::create(&tri_path).map_err(|e| io(&tri_path, e))?);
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
        FieldQuery::Inside {
            value,
            grad_value,
            policy,
        } => println!(
            "V {value:.6} grad_V {:.6} {:.6} u {:.6} {:.6}",
            grad_value[0], grad_value[1], policy[0], policy[1]
        ),
        FieldQuery::Outside { distance_m } => println!("outside {distance_m:.6}"),
    }
    Ok(())
}

fn check_field(field_path: &Path) -> Result<(), CliError> {
    use crate::field::EquilibriumKind;
    let field = Field::load(field_path).map_err(CliError::input)?;
    let equilibria = field.policy_equilibria();
    for e in &equilibria {
        println!(
            "{:<10} ({:+.4}, {:+.4}) m{}",
            format!("{:?}", e.kind).to_lowercase(),
            e.position_m[0],
            e.position_m[1],
            if e.in_goal { "  in the goal" } else { "" }
        );
    }
    let count = |kind| equilibria.iter().filter(|e| e.kind == kind).count();
    let stray = equilibria
        .iter()
        .filter(|e| e.kind == EquilibriumKind::Sink && !e.in_goal)
        .count();
    println!(
        "{}: {} sink(s), {stray} outside the goal; {} saddle(s), {} source(s), {} degenerate",
        field_path.display(),
        count(EquilibriumKind::Sink),
        count(EquilibriumKind::Saddle),
        count(EquilibriumKind::Source),
        count(EquilibriumKind::Degenerate)
    );
    if stray > 0 {
        return Err(CliError::failure(format!(
            "{}: {stray} sink(s) of the flown policy outside the goal: a drone can stop there",
            field_path.display()
        )));
    }
    Ok(())
}

/// The value parser of a [`Choice`] option (`--variant`, `--goal-mode`, `--mode`,
/// `--family`, …): its names as the possible values, each with its help line.
pub(crate) fn choice<T: Choice>() -> impl clap::builder::TypedValueParser<Value = T> {
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    PossibleValuesParser::new(
        T::ALL
            .iter()
            .map(|c| PossibleValue::new(c.name()).help(c.help())),
    )
    // The possible-values check has already refused any other name.
    .map(|name| T::from_name(&name).unwrap_or(T::ALL[0]))
}

#[cfg(test)]
mod point_tests {
    use super::parse_point_arg;

    #[test]
    fn parses_start_points_and_refuses_anything_else() {
        assert_eq!(parse_point_arg("1.5,-0.25"), Ok([1.5, -0.25]));
        assert_eq!(parse_point_arg(" 1 , 2 "), Ok([1.0, 2.0]));
        assert!(parse_point_arg("1").is_err());
        assert!(parse_point_arg("a,b").is_err());
        assert!(parse_point_arg("nan,0").is_err());
    }
}
