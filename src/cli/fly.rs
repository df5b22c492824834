//! `groundstation fly`: loads the scene and the flight configuration, makes sure the
//! field is current, opens the flight record and runs the lock-step or the paced daemon.
//!
//! Every input file is read and checked before anything is started, so a bad control
//! configuration or parameter file answers with one line and exit 2 and leaves no record.

use std::path::Path;
use std::sync::Arc;

use super::{current_field, load_scene, write_parent, CliError};
use crate::control::ControlConfig;
use crate::daemon::{Endpoints, FlightPlan, FlightSummary, FlyOptions};
use crate::field::{Field, NavigationField};
use crate::link::params::ParamSetting;
use crate::link::LinkUri;
use crate::plan::PlanOptions;
use crate::record::{Recorder, RecorderHandle, RunMetadata};
use crate::scene::Scene;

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
fn flight_config(opts: &FlyOptions) -> Result<(ControlConfig, Vec<ParamSetting>), CliError> {
    let control = match &opts.control_config {
        Some(path) => read_config(path, ControlConfig::from_toml_str)?,
        None => ControlConfig::default(),
    };
    let params_path = opts.params.clone().unwrap_or_else(|| {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware-config/params.toml")
    });
    let params = read_config(&params_path, crate::link::params::parse_params)?;
    Ok((control, params))
}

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

/// The record's metadata: scene and its hash, field and model ids, gains, revision,
/// command line, seed.
fn run_metadata(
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
    meta
}

/// Runs `fly`: exit 0 when the goal was reached, 1 when the flight did not reach it.
pub(super) fn fly(opts: FlyOptions) -> Result<(), CliError> {
    let scene = load_scene(&opts.scene)?;
    let (control, params) = flight_config(&opts)?;
    let link: LinkUri = match &opts.uri {
        Some(uri) => uri.parse().map_err(CliError::input)?,
        None => LinkUri::Sitl,
    };
    let mocap = match &opts.mocap {
        Some(uri) => Some(crate::mocap::parse_vicon_uri(uri).map_err(CliError::input)?),
        None => None,
    };
    let sitl = link == LinkUri::Sitl;
    let start = start_point(&opts, &scene, sitl)?;
    if opts.fast && !sitl {
        return Err(CliError::input(
            "--fast: only the in-process SITL link can run unpaced",
        ));
    }
    let field = current_field(&scene, &PlanOptions::default())?;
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
    // Every flight writes a complete record to logs/ (finalized on exit and on Ctrl-C).
    let log_path = crate::record::default_log_path(
        Path::new("logs"),
        &scene.name,
        std::time::SystemTime::now(),
    );
    write_parent(&log_path)?;
    let meta = run_metadata(&scene, &field, &plan, &opts, sitl);
    let recorder = Recorder::start(&log_path, meta).map_err(CliError::failure)?;
    let summary = if opts.fast {
        fly_lockstep(&plan, &field, &scene, &recorder)?
    } else {
        let endpoints = Endpoints {
            link,
            mocap,
            mocap_sender: None,
            status_lines: true,
        };
        fly_paced(plan, endpoints, field, &scene, &recorder)?
    };
    let stats = recorder.finish().map_err(CliError::failure)?;
    eprintln!("{stats}");
    println!("{summary}");
    if let Some(path) = &opts.summary_json {
        write_parent(path)?;
        crate::daemon::write_summary_json(&summary, path).map_err(CliError::failure)?;
    }
    if summary.reached_goal {
        Ok(())
    } else {
        Err(CliError::failure(format!(
            "{}: the flight did not reach the goal",
            scene.name
        )))
    }
}

/// The in-process SITL advanced as fast as the CPU allows (`--fast`).
fn fly_lockstep(
    plan: &FlightPlan,
    field: &Field,
    scene: &Scene,
    recorder: &RecorderHandle,
) -> Result<FlightSummary, CliError> {
    let sink = recorder.sink();
    let mut on_record = sink.as_callback();
    let hooks = crate::daemon::LockstepHooks {
        on_record: Some(&mut on_record),
        ..Default::default()
    };
    crate::daemon::run_lockstep(plan, field, scene, hooks).map_err(CliError::failure)
}

/// The tokio daemon in real time, its record stream forwarded to the recorder.
fn fly_paced(
    plan: FlightPlan,
    endpoints: Endpoints,
    field: Field,
    scene: &Scene,
    recorder: &RecorderHandle,
) -> Result<FlightSummary, CliError> {
    let runtime = tokio::runtime::Runtime::new().map_err(CliError::failure)?;
    let field: Arc<dyn NavigationField> = Arc::new(field);
    let room: Arc<dyn crate::scene::ClearanceMap> = Arc::new(scene.clone());
    let (tx, rx) = tokio::sync::broadcast::channel(4096);
    let forward = recorder.sink().forward_broadcast(rx);
    let result = runtime.block_on(crate::daemon::fly(plan, endpoints, field, room, Some(tx)));
    let _ = forward.join();
    result.map_err(CliError::failure)
}
