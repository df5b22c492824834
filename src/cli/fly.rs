//! `groundstation fly`: loads the scene and the flight configuration, makes sure the
//! field is current, opens the flight record and runs the lock-step or the paced daemon.
//!
//! Every input file is read and checked before anything is started, so a bad control
//! configuration or parameter file answers with one line and exit 2 and leaves no record.
//!
//! With `--rerun [TARGET]` the record stream also goes, through its own bounded queue
//! and thread, to a rerun viewer or an `.rrd` file as the flight goes
//! ([`crate::record::LiveRerun`]); the MCAP record is written either way. With
//! `--ros2 [ENDPOINT]` the drone's pose, goal and state go out as ROS 2 topics
//! (`super::ros2`), the same way.

use std::path::Path;
use std::sync::Arc;

use super::fly_options::{conclude, flight_config, mocap_source, run_metadata, FlyOptions};
use super::ros2::Ros2Mirror;
use super::{current_field, load_model, load_scene, write_parent, CliError};
use crate::daemon::{Endpoints, FlightPlan, FlightSummary};
use crate::field::{Field, NavigationField};
use crate::link::LinkUri;
use crate::plan::{ModelChoice, PlanOptions};
use crate::record::{LiveRerun, Record, Recorder, RecorderHandle};
use crate::scene::Scene;

/// Where the drone starts: `--start`, else the scene's `flight.start`; a real drone
/// without either starts where the mocap sees it.
fn start_point(opts: &FlyOptions, scene: &Scene, sitl: bool) -> Result<[f64; 2], CliError> {
    match (opts.start, scene.flight.start) {
        (Some(s), _) | (None, Some(s)) => Ok(s),
        (None, None) if !sitl => Ok([0.0, 0.0]),
        (None, None) => Err(CliError::input(format!(
            "{}: flight.start: the scene has no start: give --start x,y",
            scene.source
        ))),
    }
}

/// Runs `fly`: exit 0 when the goal was reached, 1 when the flight did not reach it.
pub(super) fn fly(opts: FlyOptions, model: Option<&ModelChoice>) -> Result<(), CliError> {
    if let Some(swarm) = &opts.swarm {
        return super::fly_swarm::fly_swarm(&opts, swarm, model);
    }
    let scene = load_scene(&opts.scene)?;
    let model = load_model(model)?;
    let rerun_target = opts.rerun.clone();
    let (control, params) = flight_config(&opts)?;
    let firmware = start_firmware(&opts, &scene)?;
    let link: LinkUri = match (&firmware, &opts.uri) {
        (Some(f), _) => f.uri.parse().map_err(CliError::input)?,
        (None, Some(uri)) => uri.clone(),
        (None, None) => LinkUri::sitl(),
    };
    let mocap_uri = firmware
        .as_ref()
        .map(|f| f.mocap.clone())
        .or(opts.mocap.clone());
    let mocap = match &mocap_uri {
        Some(uri) => Some(mocap_source(uri)?),
        None => None,
    };
    let sitl = link.is_sitl();
    let start = start_point(&opts, &scene, sitl || firmware.is_some())?;
    if opts.fast && !sitl {
        return Err(CliError::input(
            "--fast: only the in-process SITL link can run unpaced",
        ));
    }
    let ros2 = super::ros2::plan(
        &opts,
        "groundstation",
        vec![super::ros2::drone(
            &opts.mocap_object,
            scene.goal,
            scene.flight.height_m,
        )],
    )?;
    let field = current_field(&scene, &PlanOptions::default(), model.as_ref())?;
    let plan = flight_plan(&opts, &scene, start, control, params);
    // Every flight writes a complete record to logs/ (finalized on exit and on Ctrl-C).
    let log_path = crate::record::default_log_path(
        Path::new("logs"),
        &scene.name,
        std::time::SystemTime::now(),
    );
    write_parent(&log_path)?;
    let meta = run_metadata(&scene, &field, &plan, &opts, sitl);
    let live = match &rerun_target {
        Some(target) => LiveRerun::start(target, &meta, &field, &scene).map_err(CliError::input)?,
        None => None,
    };
    let ros2 = super::ros2::start(ros2)?;
    let recorder = Recorder::start(&log_path, meta).map_err(CliError::failure)?;
    let mut summary = if opts.fast {
        fly_lockstep(
            &plan,
            &field,
            &scene,
            &recorder,
            live.as_ref(),
            ros2.as_ref(),
        )?
    } else {
        let endpoints = Endpoints {
            link,
            mocap,
            mocap_sender: opts.mocap_source,
            status_lines: true,
            hooks: crate::daemon::PacedHooks::default(),
        };
        fly_paced(
            plan,
            endpoints,
            field,
            &scene,
            &recorder,
            live.as_ref(),
            ros2.as_ref(),
        )?
    };
    if let Some(report) = firmware.and_then(super::native::InProcess::finish) {
        judge_by_truth(&mut summary, &report, &scene);
    }
    close_outputs(recorder, ros2, live)?;
    let failure = format!("{}: the flight did not reach the goal", scene.name);
    conclude(&summary, summary.reached_goal, &opts, failure)
}

/// The flight of one drone over `scene` from `start`, as `opts` ask for it.
fn flight_plan(
    opts: &FlyOptions,
    scene: &crate::scene::Scene,
    start: [f64; 2],
    control: crate::control::ControlConfig,
    params: Vec<crate::link::params::ParamSetting>,
) -> FlightPlan {
    let mission = crate::control::Mission {
        goal: scene.goal,
        height_m: scene.flight.height_m,
        max_speed_m_s: scene.flight.max_speed_m_s,
        robot_radius_m: scene.flight.robot_radius_m,
        mode: opts.mode,
    };
    let mut plan = FlightPlan::new(mission, start);
    plan.control = control;
    plan.params = params;
    plan.sim.seed = opts.seed;
    plan.mocap_object = opts.mocap_object.clone();
    plan.sim.object_name = opts.mocap_object.clone();
    plan
}

/// The real firmware in the loop of `--firmware`, started (with its physics server) from
/// the scene's start, or `None` without the flag; the flags it cannot fly with refused.
fn start_firmware(
    opts: &FlyOptions,
    scene: &crate::scene::Scene,
) -> Result<Option<super::native::InProcess>, CliError> {
    let Some(binary) = &opts.firmware.firmware else {
        return Ok(None);
    };
    // `--uri`, `--mocap` and `--fast` are refused beside it by the command line: the
    // firmware in the loop is flown over its own loopback link and mocap, in real time.
    let start = start_point(opts, scene, true)?;
    let cfg = crate::sim::SimConfig {
        seed: opts.seed,
        initial_position_m: [start[0], start[1], 0.0],
        object_name: opts.mocap_object.clone(),
        ..crate::sim::SimConfig::default()
    };
    super::native::InProcess::start(cfg, &opts.firmware, binary).map(Some)
}

/// The physics of a firmware flight ran in this process: the flight is judged by the true
/// track, as the in-process SITL's flights are.
fn judge_by_truth(
    summary: &mut crate::daemon::FlightSummary,
    report: &crate::sim::native::LoopReport,
    scene: &crate::scene::Scene,
) {
    use crate::scene::ClearanceMap;
    let least = report
        .truth_track
        .iter()
        .map(|(_, p)| scene.clearance_m([p[0], p[1]]))
        .fold(f64::INFINITY, f64::min);
    if least.is_finite() {
        summary.min_clearance_m = least;
        summary.from_truth = true;
    }
    summary.crashed = Some(report.crashed);
}

/// Finalizes the record, the ROS 2 mirror and the live view, reporting each. The
/// flight's outcome is the MCAP's and the summary's; a live view that failed on the way
/// is reported, not made the flight's failure.
fn close_outputs(
    recorder: RecorderHandle,
    ros2: Option<super::ros2::Ros2Mirror>,
    live: Option<LiveRerun>,
) -> Result<(), CliError> {
    let stats = recorder.finish().map_err(CliError::failure)?;
    eprintln!("{stats}");
    if let Some(mirror) = ros2 {
        eprintln!("{}", mirror.finish());
    }
    match live.map(LiveRerun::finish) {
        Some(Ok(live_stats)) => eprintln!("{live_stats}"),
        Some(Err(e)) => eprintln!("warning: {e}"),
        None => {}
    }
    Ok(())
}

/// The in-process SITL advanced as fast as the CPU allows (`--fast`).
fn fly_lockstep(
    plan: &FlightPlan,
    field: &Field,
    scene: &Scene,
    recorder: &RecorderHandle,
    live: Option<&LiveRerun>,
    ros2: Option<&Ros2Mirror>,
) -> Result<FlightSummary, CliError> {
    let sink = recorder.sink();
    let ros2 = ros2.map(Ros2Mirror::feed);
    let mut on_record = |r: &Record| {
        if let Some(live) = live {
            live.push(r.clone());
        }
        if let Some(feed) = &ros2 {
            feed.push(0, r);
        }
        sink.push(r.clone());
    };
    let hooks = crate::daemon::LockstepHooks {
        on_record: Some(&mut on_record),
        ..Default::default()
    };
    crate::daemon::run_lockstep(plan, field, scene, hooks).map_err(CliError::failure)
}

/// The tokio daemon in real time, its record stream forwarded to the recorder (and to
/// the live view).
fn fly_paced(
    plan: FlightPlan,
    endpoints: Endpoints,
    field: Field,
    scene: &Scene,
    recorder: &RecorderHandle,
    live: Option<&LiveRerun>,
    ros2: Option<&Ros2Mirror>,
) -> Result<FlightSummary, CliError> {
    let runtime = tokio::runtime::Runtime::new().map_err(CliError::failure)?;
    let field: Arc<dyn NavigationField> = Arc::new(field);
    let room: Arc<dyn crate::scene::ClearanceMap> = Arc::new(scene.clone());
    let (tx, rx) = tokio::sync::broadcast::channel(4096);
    let live_forward = live.map(|l| l.forward_broadcast(tx.subscribe()));
    let ros2_forward = ros2.map(|m| m.forward_broadcast(tx.subscribe()));
    let forward = recorder.sink().forward_broadcast(rx);
    let result = runtime.block_on(crate::daemon::fly(plan, endpoints, field, room, Some(tx)));
    for f in live_forward.into_iter().chain(ros2_forward) {
        let _ = f.join();
    }
    if let Err(payload) = forward.join() {
        // The daemon landed when the stream lost its reader; the message goes in directly.
        let t_s = result
            .as_ref()
            .ok()
            .and_then(|s| s.events.last())
            .map_or(0.0, |e| e.t_s);
        recorder.push(crate::daemon::Record::Event {
            event: crate::control::FlightEvent {
                t_s,
                from: crate::control::FlightPhase::Done,
                to: crate::control::FlightPhase::Done,
                cause: crate::control::EventCause::Failsafe(
                    crate::control::FailsafeReason::TaskPanicked {
                        task: "recorder".into(),
                        message: crate::daemon::panic_message(payload.as_ref()),
                    },
                ),
            },
        });
    }
    result.map_err(CliError::failure)
}
