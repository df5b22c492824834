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

use super::fly::{conclude, flight_config, mocap_source, run_metadata, FlyOptions};
use super::{load_model, load_scene, resolve_named_path, write_parent, CliError};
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
    for (flag, given) in [
        ("--uri", opts.uri.is_some()),
        ("--start", opts.start.is_some()),
    ] {
        if given {
            return Err(CliError::input(format!(
                "{flag}: not with --swarm: the swarm file gives each drone's link and start"
            )));
        }
    }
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
        super::fly::MODEL_DEFINITIONS_TRIES,
        super::fly::MODEL_DEFINITIONS_TIMEOUT,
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

/// Where drone `name`'s field of the mission recorded at `record` is saved.
fn drone_field_path(record: &Path, name: &str) -> std::path::PathBuf {
    let stem = record
        .file_stem()
        .map_or_else(|| "mission".into(), |s| s.to_string_lossy().into_owned());
    record.with_file_name(format!("{stem}-{name}.field"))
}

/// Runs `fly --swarm`: exit 0 when every drone reached its goal, 1 otherwise.
pub(super) fn fly_swarm(
    opts: &FlyOptions,
    swarm_arg: &str,
    model: Option<&ModelChoice>,
) -> Result<(), CliError> {
    let scene = load_scene(&opts.scene)?;
    let swarm =
        Swarm::load(&resolve_named_path(swarm_arg, "swarms"), &scene).map_err(CliError::input)?;
    let run = check_supported(opts, &swarm)?;
    let model = load_model(model)?;
    let (control, params) = flight_config(opts)?;
    let plan = SwarmPlan::new(&scene, &swarm, &control, &params, opts.seed);
    let start = std::time::Instant::now();
    let fields = plan_fields(
        &scene,
        &swarm,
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
        &format!("{}-swarm{}", scene.name, plan.drones.len()),
        now,
    );
    write_parent(&path)?;
    let mut mission = RunMetadata::new(&scene.name).with_scene(&scene);
    mission.git_revision = RunMetadata::detect_git_revision();
    mission.seed = opts.seed;
    mission.drones = plan
        .drones
        .iter()
        .zip(&fields)
        .map(|(d, field)| {
            let mut run = run_metadata(&scene, field, &d.plan, opts, true);
            // Each drone's field is planned for its own goal: saved beside the record
            // (`<record>-<name>.field`) for the review, not the scene's field file.
            let field_path = drone_field_path(&path, &d.name);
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
    let recorder = Recorder::start(&path, mission).map_err(CliError::failure)?;
    let sinks: Vec<_> = (0..plan.drones.len())
        .map(|i| recorder.sink().for_drone(i))
        .collect();
    let summary = match run {
        SwarmRun::Lockstep => {
            // Lock-step: the simulated clock may run ahead of the writer, so wait for
            // room rather than drop.
            let mut on_record = |i: usize, r: &Record| sinks[i].push_waiting(r.clone());
            let hooks = SwarmHooks {
                on_record: Some(&mut on_record),
                ..SwarmHooks::default()
            };
            let field_refs: Vec<&dyn NavigationField> =
                fields.iter().map(|f| f as &dyn NavigationField).collect();
            run_swarm_lockstep(&plan, &field_refs, &scene, hooks).map_err(CliError::failure)?
        }
        SwarmRun::Paced(links, mocap, natnet_ids) => {
            // Real time: a record the writer has no room for is dropped and counted,
            // never waited for.
            let records = Box::new(move |i: usize, r: Record| sinks[i].push(r));
            let endpoints = SwarmEndpoints {
                links,
                mocap,
                natnet_ids,
                mocap_sender: opts.mocap_source,
                status_lines: true,
                interrupts: crate::daemon::Interrupts::default(),
            };
            fly_paced(plan, endpoints, fields, &scene, records)?
        }
    };
    let stats = recorder.finish().map_err(CliError::failure)?;
    eprintln!("{stats}");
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
        ))
        .map_err(CliError::failure)
}
