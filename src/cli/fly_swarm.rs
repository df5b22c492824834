//! `groundstation fly --swarm FILE`: several drones in the scene's room from one
//! process. Reads the swarm file against the scene, plans one field per drone on one
//! mesh (the geometry features once, one goal solve each), opens one mission record
//! (every drone's channels under `/<name>/…`, its run metadata in the mission's) and
//! flies them: lock-step in the SITL with `--fast` (every drone `uri = "sitl"`), or paced
//! in real time over each drone's own link (`udp://`, `radio://`, `radio+udp://`) with one
//! mocap stream for all (`--mocap vicon://…`, or `natnet://…?server=IP`: each drone's
//! rigid body found by its `mocap_object` in the server's model definitions). Anything
//! else, and the single-drone options the swarm file replaces (`--uri`, `--start`), are
//! refused with one line.

use std::path::Path;
use std::sync::Arc;

use super::fly_options::{conclude, flight_config, mocap_source, run_metadata, FlyOptions};
use super::{load_model, load_named, load_scene, write_parent, CliError};
use crate::bus::{BusTransport, Station, StationConfig};
use crate::daemon::{fly_swarm as fly_paced_swarm, run_swarm_lockstep, SwarmEndpoints};
use crate::daemon::{SwarmHooks, SwarmPlan, SwarmSummary};
use crate::field::{Field, NavigationField};
use crate::link::LinkUri;
use crate::mocap::MocapUri;
use crate::plan::{ModelChoice, PlanOptions};
use crate::record::{MissionDrone, Record, Recorder, RunMetadata};
use crate::scene::Scene;
use crate::swarm::{plan_fields, Swarm};

/// How a swarm flies, from the options and the swarm file.
enum SwarmRun {
    /// `--fast`: lock-step in the SITL.
    Lockstep,
    /// Paced over each drone's link, with this mocap stream (and, for NatNet, each
    /// drone's rigid-body id).
    Paced(Vec<LinkUri>, MocapUri, Vec<i32>),
}

/// Refuses what the swarm runners do not fly, naming the option or the drone.
fn check_supported(opts: &FlyOptions, swarm: &Swarm) -> Result<SwarmRun, CliError> {
    // `--uri`, `--start`, `--mocap-object`, `--mode` and `--rerun` are refused beside
    // `--swarm` by the command line: the swarm file gives each drone's link, start and
    // object, a swarm flies reactive, and its record is reviewed with `replay`.
    let links: Vec<LinkUri> = swarm
        .drones
        .iter()
        .map(|d| d.uri.parse::<LinkUri>().map_err(CliError::input))
        .collect::<Result<_, _>>()?;
    if opts.fast {
        if opts.mocap.is_some() {
            return Err(CliError::input(
                "--mocap: not with --swarm --fast: the lock-step SITL swarm is its own mocap",
            ));
        }
        if let Some((i, d)) = swarm
            .drones
            .iter()
            .enumerate()
            .find(|(i, _)| !links[*i].is_sitl())
        {
            return Err(CliError::input(format!(
                "{}: drone[{i}].uri: \"{}\" (drone \"{}\"): --fast flies uri = \"sitl\" only (drop --fast to fly real links paced)",
                swarm.source, d.uri, d.name
            )));
        }
        return Ok(SwarmRun::Lockstep);
    }
    if let Some((i, d)) = swarm
        .drones
        .iter()
        .enumerate()
        .find(|(i, _)| links[*i].is_sitl())
    {
        return Err(CliError::input(format!(
            "{}: drone[{i}].uri: \"sitl\" (drone \"{}\"): the paced swarm flies real links (udp://, radio://, radio+udp://); the in-process SITL swarm needs --fast",
            swarm.source, d.name
        )));
    }
    let packed = swarm.radio.poses == crate::swarm::PoseDelivery::PackedBroadcast;
    if let Some((i, d)) = swarm
        .drones
        .iter()
        .enumerate()
        .find(|(i, _)| packed && !matches!(links[*i], LinkUri::Radio(_)))
    {
        return Err(CliError::input(format!(
            "{}: drone[{i}].uri (drone \"{}\"): radio.poses = \"packed-broadcast\" broadcasts on a Crazyradio: every drone needs a radio:// or radio+udp:// link (or use \"unicast\")",
            swarm.source, d.name
        )));
    }
    let Some(uri) = opts.mocap.as_deref() else {
        return Err(CliError::input(
            "--swarm without --fast: needs --mocap vicon://BIND:PORT, the stream every drone's object is in",
        ));
    };
    if !uri.starts_with("natnet://") {
        return Ok(SwarmRun::Paced(links, mocap_source(uri)?, Vec::new()));
    }
    // NatNet: one stream, each drone's rigid body found by its mocap_object in one look
    // at the server's model definitions.
    let stream = crate::mocap::parse_natnet_stream(uri).map_err(CliError::input)?;
    let names: Vec<&str> = swarm.drones.iter().map(|d| d.mocap_object()).collect();
    let ids = crate::mocap::rigid_body_ids(
        &stream,
        &names,
        super::fly_options::MODEL_DEFINITIONS_TRIES,
        super::fly_options::MODEL_DEFINITIONS_TIMEOUT,
    )
    .map_err(CliError::input)?;
    for ((d, name), id) in swarm.drones.iter().zip(&names).zip(&ids) {
        eprintln!(
            "natnet: {}'s rigid body {name:?} is streaming id {id}",
            d.name
        );
    }
    Ok(SwarmRun::Paced(links, MocapUri::NatNet(stream), ids))
}

/// The mission bus of `--station NAME` (`None` without it): this station's drones (the
/// file's that name it), the other stations the file names and their drones, on Zenoh
/// under `--mission` (default: the file's stem).
fn open_station(
    opts: &FlyOptions,
    swarm: &Swarm,
) -> Result<Option<(Station, Vec<usize>)>, CliError> {
    let Some(name) = opts.station.as_deref() else {
        return Ok(None);
    };
    let own = swarm.drones_of_station(name).map_err(CliError::input)?;
    let ids = |v: &[usize]| v.iter().map(|&i| i as u32).collect::<Vec<u32>>();
    let mut others = Vec::new();
    for other in swarm.stations().into_iter().filter(|s| *s != name) {
        let theirs = swarm.drones_of_station(other).map_err(CliError::input)?;
        others.push((other.to_string(), ids(&theirs)));
    }
    let mission = match &opts.mission {
        Some(m) => m.clone(),
        None => Path::new(&swarm.source)
            .file_stem()
            .map_or_else(|| "mission".into(), |s| s.to_string_lossy().into_owned()),
    };
    if !crate::swarm::is_plain_name(&mission) {
        return Err(CliError::input(format!(
            "--mission: \"{mission}\" (the bus's key for this mission; default the swarm file's name): must be of [A-Za-z0-9_-]"
        )));
    }
    let transport = open_transport(opts, &mission, name)?;
    eprintln!(
        "station {name}: flies {} of {} drones of mission \"{mission}\" with station{} {}",
        own.len(),
        swarm.drones.len(),
        if others.len() == 1 { "" } else { "s" },
        others
            .iter()
            .map(|(s, _)| s.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let station = Station::new(
        name,
        swarm.fingerprint(),
        ids(&own),
        others,
        transport,
        StationConfig::default(),
    );
    Ok(Some((station, own)))
}

/// Station `name`'s Zenoh session for `mission`, as the `--zenoh-*` options say.
#[cfg(feature = "zenoh")]
fn open_transport(
    opts: &FlyOptions,
    mission: &str,
    name: &str,
) -> Result<Box<dyn BusTransport>, CliError> {
    let config = crate::bus::zenoh::ZenohConfig {
        config_file: opts.zenoh_config.clone(),
        listen: opts.zenoh_listen.clone(),
        connect: opts.zenoh_connect.clone(),
    };
    crate::bus::zenoh::ZenohBus::open(&config, mission, name)
        .map(|b| Box::new(b) as Box<dyn BusTransport>)
        .map_err(CliError::input)
}

/// Without the `zenoh` feature there is no bus to share a mission on.
#[cfg(not(feature = "zenoh"))]
fn open_transport(
    _opts: &FlyOptions,
    _mission: &str,
    _name: &str,
) -> Result<Box<dyn BusTransport>, CliError> {
    Err(CliError::input(
        "--station: this build has no mission bus: build it with `cargo build --features zenoh`",
    ))
}

/// Where drone `name`'s field of the mission recorded at `record` is saved.
fn drone_field_path(record: &Path, name: &str) -> std::path::PathBuf {
    let stem = record
        .file_stem()
        .map_or_else(|| "mission".into(), |s| s.to_string_lossy().into_owned());
    record.with_file_name(format!("{stem}-{name}.field"))
}

/// `--ros2` for this process's drones, as node `groundstation` (on a shared mission,
/// `groundstation_<station>`, so that each station is its own node).
fn ros2_plan(
    opts: &FlyOptions,
    bus: Option<&Station>,
    plan: &SwarmPlan,
) -> Result<Option<super::ros2::Ros2Plan>, CliError> {
    let node = match bus {
        Some(b) => format!("groundstation_{}", b.name()),
        None => "groundstation".to_string(),
    };
    let mirrored = plan
        .drones
        .iter()
        .map(|d| super::ros2::drone(&d.name, d.plan.mission.goal, d.plan.mission.height_m))
        .collect();
    super::ros2::plan(opts, &node, mirrored)
}

/// The mission record's metadata: the scene's, and each drone's run (its field saved
/// beside the record at `path`).
fn mission_metadata(
    scene: &Scene,
    plan: &SwarmPlan,
    fields: &[Field],
    path: &Path,
    opts: &FlyOptions,
) -> Result<RunMetadata, CliError> {
    let mut mission = RunMetadata::new(&scene.name).with_scene(scene);
    mission.git_revision = RunMetadata::detect_git_revision();
    mission.seed = opts.seed;
    mission.drones = plan
        .drones
        .iter()
        .zip(fields)
        .map(|(d, field)| {
            let mut run = run_metadata(scene, field, &d.plan, opts, true);
            // Each drone's field is planned for its own goal: saved beside the record
            // (`<record>-<name>.field`) for the review, not the scene's field file.
            let field_path = drone_field_path(path, &d.name);
            field.save(&field_path).map_err(CliError::failure)?;
            run.field_file = Some(field_path.display().to_string());
            if let Some(outline) = run.scene.as_mut() {
                outline.goal = d.plan.mission.goal;
            }
            Ok(MissionDrone {
                name: d.name.clone(),
                run,
            })
        })
        .collect::<Result<_, CliError>>()?;
    Ok(mission)
}

/// Loads `--swarm` (a file, or a shipped swarm by name) against `scene`.
fn load_swarm(arg: &str, scene: &crate::scene::Scene) -> Result<Swarm, CliError> {
    load_named(
        arg,
        ("--swarm", "swarms", &crate::swarm::SHIPPED_SWARMS),
        |path| Swarm::load(path, scene),
        |name| Swarm::shipped(name, scene),
    )
}

/// Runs `fly --swarm`: exit 0 when every drone reached its goal, 1 otherwise.
pub(super) fn fly_swarm(
    opts: &FlyOptions,
    swarm_arg: &str,
    model: Option<&ModelChoice>,
) -> Result<(), CliError> {
    let scene = load_scene(&opts.scene)?;
    let swarm = load_swarm(swarm_arg, &scene)?;
    let station = open_station(opts, &swarm)?;
    let own: Vec<usize> = match &station {
        Some((_, own)) => own.clone(),
        None => (0..swarm.drones.len()).collect(),
    };
    let mut bus = station.map(|(s, _)| s);
    // What this process flies: the whole file, or this station's drones.
    let flown = swarm.subset(&own);
    let run = check_supported(opts, &flown)?;
    let model = load_model(model)?;
    let (control, params) = flight_config(opts)?;
    let plan = SwarmPlan::new(&scene, &swarm, &control, &params, opts.seed).station_part(&own);
    let ros2 = ros2_plan(opts, bus.as_ref(), &plan)?;
    let start = std::time::Instant::now();
    let fields = plan_fields(
        &scene,
        &flown,
        &PlanOptions::default(),
        model.as_ref(),
        &mut |_| {},
    )
    .map_err(|e| CliError::failure(format!("planning {}: {e}", scene.source)))?;
    eprintln!(
        "planned {} fields on one mesh in {:.2} s",
        fields.len(),
        start.elapsed().as_secs_f64()
    );
    let now = std::time::SystemTime::now();
    let path = crate::record::default_log_path(
        Path::new("logs"),
        &match &bus {
            Some(b) => format!("{}-swarm{}-{}", scene.name, swarm.drones.len(), b.name()),
            None => format!("{}-swarm{}", scene.name, swarm.drones.len()),
        },
        now,
    );
    write_parent(&path)?;
    let mission = mission_metadata(&scene, &plan, &fields, &path, opts)?;
    let ros2 = super::ros2::start(ros2)?;
    let feed = ros2.as_ref().map(super::ros2::Ros2Mirror::feed);
    let recorder = Recorder::start(&path, mission).map_err(CliError::failure)?;
    let sinks: Vec<_> = (0..plan.drones.len())
        .map(|i| recorder.sink().for_drone(i))
        .collect();
    let summary = match run {
        SwarmRun::Lockstep => {
            // Lock-step: the simulated clock may run ahead of the writer, so wait for
            // room rather than drop. (The feed ends with this arm, so that the mirror's
            // queue closes.)
            let lockstep_feed = feed;
            let mut on_record = |i: usize, r: &Record| {
                if let Some(f) = &lockstep_feed {
                    f.push(i, r);
                }
                sinks[i].push_waiting(r.clone());
            };
            let hooks = SwarmHooks {
                on_record: Some(&mut on_record),
                bus: bus.as_mut(),
                ..SwarmHooks::default()
            };
            let field_refs: Vec<&dyn NavigationField> =
                fields.iter().map(|f| f as &dyn NavigationField).collect();
            run_swarm_lockstep(&plan, &field_refs, &scene, hooks).map_err(CliError::failure)?
        }
        SwarmRun::Paced(links, mocap, natnet_ids) => {
            // Real time: a record the writer has no room for is dropped and counted,
            // never waited for.
            let records = Box::new(move |i: usize, r: Record| {
                if let Some(f) = &feed {
                    f.push(i, &r);
                }
                sinks[i].push(r);
            });
            let endpoints = SwarmEndpoints {
                links,
                mocap,
                natnet_ids,
                mocap_sender: opts.mocap_source,
                status_lines: true,
                interrupts: crate::daemon::Interrupts::default(),
            };
            fly_paced(plan, endpoints, fields, &scene, records, bus)?
        }
    };
    let stats = recorder.finish().map_err(CliError::failure)?;
    eprintln!("{stats}");
    if let Some(mirror) = ros2 {
        eprintln!("{}", mirror.finish());
    }
    let failure = format!(
        "{}: not every drone of {} reached its goal",
        scene.name, swarm.source
    );
    conclude(&summary, summary.reached_goal, opts, failure)
}

/// The paced swarm daemon on a runtime of its own.
fn fly_paced(
    plan: SwarmPlan,
    endpoints: SwarmEndpoints,
    fields: Vec<Field>,
    scene: &Scene,
    records: crate::daemon::SwarmRecords,
    bus: Option<Station>,
) -> Result<SwarmSummary, CliError> {
    let runtime = tokio::runtime::Runtime::new().map_err(CliError::failure)?;
    let fields: Vec<Arc<dyn NavigationField>> = fields
        .into_iter()
        .map(|f| Arc::new(f) as Arc<dyn NavigationField>)
        .collect();
    let room: Arc<dyn crate::scene::ClearanceMap> = Arc::new(scene.clone());
    runtime
        .block_on(fly_paced_swarm(
            plan,
            endpoints,
            fields,
            room,
            Some(records),
            bus,
        ))
        .map_err(CliError::failure)
}
