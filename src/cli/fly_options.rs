//! What every `fly` shares, one drone or a swarm: its options, the flight configuration
//! read from them, the mocap source, the record's metadata and the summary at the end.
//! `fly` (one drone), `fly_swarm` and `ros2` build on it; none of them on each other
//! but `fly` handing a swarm over to `fly_swarm`.

use std::path::{Path, PathBuf};

use super::{choice, parse_point_arg, write_parent, CliError};
use crate::control::{ControlConfig, ReferenceMode};
use crate::daemon::{FlightPlan, DEFAULT_MOCAP_OBJECT};
use crate::field::Field;
use crate::link::params::ParamSetting;
use crate::link::LinkUri;
use crate::record::{RerunTarget, RunMetadata};
use crate::scene::{Point2, Scene};

/// The options of `groundstation fly`.
#[derive(Debug, Clone, clap::Args)]
pub(super) struct FlyOptions {
    /// Scene file, or the name of a shipped scene (case1, case2, …; ./scenes/NAME.toml wins).
    #[arg(long)]
    pub(super) scene: String,
    /// How the reference is made from the field (a swarm flies reactive, always).
    #[arg(long, value_parser = choice::<ReferenceMode>(), default_value_t = ReferenceMode::Trajectory,
          conflicts_with = "swarm")]
    pub(super) mode: ReferenceMode,
    /// Link: `sitl` (default), `udp://HOST:PORT`, `radio://DONGLE/CHANNEL/RATE/ADDRESS` or
    /// `radio+udp://HOST:PORT` (the radio link with a `groundstation sitl --air` socket
    /// in the dongle's place).
    #[arg(long, value_parser = parse_link_uri, conflicts_with_all = ["swarm", "firmware"])]
    pub(super) uri: Option<LinkUri>,
    /// Mocap: `vicon://BIND:PORT`, or `natnet://HOST[:PORT]?id=N[&version=4.1][&iface=IP]`
    /// (OptiTrack NatNet; a multicast HOST is joined; default 239.255.42.99:1511; with
    /// `&unicast&server=IP`, Motive's unicast stream, asked for and kept alive on its
    /// command port); default: the SITL's own mocap.
    #[arg(long, conflicts_with = "firmware")]
    pub(super) mocap: Option<String>,
    /// Start position `x,y` (m) of the simulated drone (default: the scene's).
    #[arg(long, value_parser = parse_point_arg, allow_hyphen_values = true, conflicts_with = "swarm")]
    pub(super) start: Option<Point2>,
    /// Run the SITL lock-step, as fast as possible (SITL link only).
    #[arg(long, conflicts_with = "firmware")]
    pub(super) fast: bool,
    /// Fly several drones in the scene's room: a swarm file, or the name of a shipped
    /// swarm (./swarms/NAME.toml wins). Needs --fast and `uri = "sitl"` for every drone.
    #[arg(long, conflicts_with = "firmware")]
    pub(super) swarm: Option<String>,
    /// With --swarm: fly only this ground station's drones (those whose `station` it
    /// is) and share the mission with the swarm file's other stations over the mission
    /// bus (Zenoh; a build with `--features zenoh`).
    #[arg(long, requires = "swarm")]
    pub(super) station: Option<String>,
    /// The mission's name on the bus, the same at every station (default: the swarm
    /// file's name without its extension).
    #[arg(long, requires = "station")]
    pub(super) mission: Option<String>,
    /// Mission bus: a Zenoh endpoint to listen on for the other stations, e.g.
    /// `tcp/0.0.0.0:7447` (repeatable; with none and no --zenoh-connect, the stations
    /// find each other by Zenoh's multicast scouting).
    #[arg(long, requires = "station")]
    pub(super) zenoh_listen: Vec<String>,
    /// Mission bus: another station's (or a Zenoh router's) endpoint to connect to, e.g.
    /// `tcp/192.168.1.20:7447` (repeatable).
    #[arg(long, requires = "station")]
    pub(super) zenoh_connect: Vec<String>,
    /// Mission bus: Zenoh's own configuration file (JSON5) to start from; the endpoint
    /// options above are applied on top.
    #[arg(long, requires = "station")]
    pub(super) zenoh_config: Option<PathBuf>,
    /// Seed of the simulator's faults.
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Also write the summary as JSON here.
    #[arg(long)]
    pub(super) summary_json: Option<PathBuf>,
    /// Controller configuration TOML (default: built-in defaults, see config/control.toml).
    #[arg(long)]
    pub(super) control_config: Option<PathBuf>,
    /// Parameter file pushed on connect (default: the shipped firmware-config/params.toml, built into the binary).
    #[arg(long)]
    pub(super) params: Option<PathBuf>,
    /// Name of the tracked object in the Vicon stream (a NatNet stream's rigid body is
    /// chosen by `natnet://…?id=N`).
    #[arg(long, default_value = DEFAULT_MOCAP_OBJECT, conflicts_with = "swarm")]
    pub(super) mocap_object: String,
    /// Also send the flight to rerun as it flies: a viewer's gRPC URL (default, without
    /// a value: rerun+http://127.0.0.1:9876/proxy) or a path ending in .rrd.
    #[arg(long, value_name = "TARGET", num_args = 0..=1, value_parser = RerunTarget::parse,
          default_missing_value = crate::record::DEFAULT_VIEWER_URL, conflicts_with = "swarm")]
    pub(super) rerun: Option<RerunTarget>,
    /// Also publish every drone's pose, goal and flight state as ROS 2 topics, as
    /// rmw_zenoh publishes them (`/PREFIX/DRONE/pose`, `…/goal`, `…/state`): connect to
    /// this Zenoh endpoint (default, without a value: tcp/localhost:7447, where `ros2 run
    /// rmw_zenoh_cpp rmw_zenohd` listens). A build with `--features zenoh`.
    #[arg(long, value_name = "ENDPOINT", num_args = 0..=1,
          default_missing_value = "tcp/localhost:7447")]
    pub(super) ros2: Option<String>,
    /// With --ros2: the ROS domain (default: $ROS_DOMAIN_ID, else 0).
    #[arg(long, requires = "ros2")]
    pub(super) ros2_domain: Option<u32>,
    /// With --ros2: the first name of every topic.
    #[arg(long, requires = "ros2", default_value = "groundstation")]
    pub(super) ros2_prefix: String,
    /// Accept mocap datagrams (Vicon or NatNet) only from this sender, `IP` or `IP:PORT`; others are
    /// dropped and counted in the summary (default: any sender).
    #[arg(long, value_parser = crate::mocap::parse_sender)]
    pub(super) mocap_source: Option<crate::mocap::SenderFilter>,
    /// The real firmware in the loop (`--firmware CF2_BINARY`): started in this process
    /// on loopback and flown over UDP CRTP and a Vicon stream, as `groundstation sitl
    /// --firmware` is.
    #[command(flatten)]
    pub(super) firmware: super::native::FirmwareArgs,
}

/// `--uri`, parsed when the command line is (a typo is refused before anything starts).
fn parse_link_uri(text: &str) -> Result<LinkUri, String> {
    text.parse()
        .map_err(|e: crate::link::LinkError| e.to_string())
}

/// Reads `path` and parses it with `parse`; any failure is bad input naming the file.
fn read_config<T, E: std::fmt::Display>(
    path: &Path,
    parse: impl FnOnce(&str) -> Result<T, E>,
) -> Result<T, CliError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
    // An empty file is a mistake (a failed copy, a wrong path), not "all defaults".
    if text.trim().is_empty() {
        return Err(CliError::input(format!(
            "{}: the file is empty",
            path.display()
        )));
    }
    parse(&text).map_err(|e| CliError::input(format!("{}: {e}", path.display())))
}

/// The controller configuration (`--control-config`, else the defaults) and the
/// firmware parameters pushed on connect (`--params`, else `firmware-config/params.toml`).
pub(super) fn flight_config(
    opts: &FlyOptions,
) -> Result<(ControlConfig, Vec<ParamSetting>), CliError> {
    let control = match &opts.control_config {
        Some(path) => read_config(path, ControlConfig::from_toml_str)?,
        None => ControlConfig::default(),
    };
    // The shipped parameters are built into the binary, so an installed or copied
    // `groundstation` finds them without its checkout.
    let params = match &opts.params {
        Some(path) => read_config(path, crate::link::params::parse_params)?,
        None => crate::link::params::parse_params(crate::link::params::DEFAULT_PARAMS_TOML)
            .map_err(|e| {
                CliError::failure(format!("the built-in firmware-config/params.toml: {e}"))
            })?,
    };
    Ok((control, params))
}

/// The record's metadata: scene and its hash, field and model ids, gains, revision,
/// command line, seed, and the planned path (the policy followed from the start).
pub(super) fn run_metadata(
    scene: &Scene,
    field: &Field,
    plan: &FlightPlan,
    opts: &FlyOptions,
    sitl: bool,
) -> RunMetadata {
    let mut meta = RunMetadata::new(&scene.name).with_scene(scene);
    meta.field_file = Some(super::default_field_path(scene).display().to_string());
    meta.model_id = Some(field.provenance().model_id.clone());
    meta.field_id = Some(format!(
        "{}:{}",
        field.provenance().model_id,
        field.provenance().variant
    ));
    meta.controller_gains = serde_json::to_value(&plan.control).unwrap_or_default();
    meta.git_revision = RunMetadata::detect_git_revision();
    meta.command_line = std::env::args().collect();
    meta.seed = opts.seed;
    meta.simulated = sitl;
    if let Some(outline) = meta.scene.as_mut() {
        // The path the pilot's reference starts from (before it is smoothed and timed),
        // or, where the policy does not reach the goal, as far as it goes.
        let start = plan.sim.initial_position_m;
        let (path, _) = crate::control::policy_path(
            field,
            [start[0], start[1]],
            &plan.mission.goal,
            &plan.control.reference,
        );
        outline.planned_path_m = path;
    }
    meta
}

/// How long to wait for the model definitions after each request.
pub(super) const MODEL_DEFINITIONS_TIMEOUT: std::time::Duration =
    std::time::Duration::from_millis(700);
/// Model-definition requests sent before giving up (UDP may lose one).
pub(super) const MODEL_DEFINITIONS_TRIES: u32 = 3;

/// `--mocap URI` parsed, a NatNet rigid body given by name looked up on its server.
pub(super) fn mocap_source(uri: &str) -> Result<crate::mocap::MocapUri, CliError> {
    let mut mocap = crate::mocap::parse_mocap_uri(uri).map_err(CliError::input)?;
    if let crate::mocap::MocapUri::NatNet(n) = &mut mocap {
        if let (Some(name), Some(server)) = (n.name.clone(), n.server) {
            crate::mocap::resolve_rigid_body_name(
                n,
                MODEL_DEFINITIONS_TRIES,
                MODEL_DEFINITIONS_TIMEOUT,
            )
            .map_err(CliError::input)?;
            eprintln!(
                "natnet: rigid body {name:?} is streaming id {} (model definitions of {server})",
                n.rigid_body_id
            );
        }
    }
    Ok(mocap)
}

/// Prints `summary`, writes it to `--summary-json` when asked, and fails with `failure`
/// (exit 1) unless the goal was `reached`.
pub(super) fn conclude<S: std::fmt::Display + serde::Serialize>(
    summary: &S,
    reached: bool,
    opts: &FlyOptions,
    failure: String,
) -> Result<(), CliError> {
    println!("{summary}");
    if let Some(path) = &opts.summary_json {
        write_parent(path)?;
        crate::daemon::write_summary_json(summary, path).map_err(CliError::failure)?;
    }
    if reached {
        Ok(())
    } else {
        Err(CliError::failure(failure))
    }
}
