//! `groundstation fly --swarm FILE`: several drones in the scene's room from one
//! process. Reads the swarm file against the scene, plans one field per drone on one
//! mesh (the geometry features once, one goal solve each), opens one mission record
//! (every drone's channels under `/<name>/…`, its run metadata in the mission's) and
//! flies them all lock-step in the SITL.
//!
//! Only that combination is built: `--fast`, and `uri = "sitl"` for every drone. The
//! paced swarm and a swarm on real radios are refused with one line saying so, as are
//! the single-drone options the swarm file replaces (`--uri`, `--mocap`, `--start`).

use std::path::Path;

use super::fly::{conclude, flight_config, run_metadata, FlyOptions};
use super::{load_model, load_scene, resolve_named_path, write_parent, CliError};
use crate::daemon::{run_swarm_lockstep, SwarmHooks, SwarmPlan};
use crate::field::NavigationField;
use crate::link::LinkUri;
use crate::plan::{ModelChoice, PlanOptions};
use crate::record::{MissionDrone, Record, Recorder, RunMetadata};
use crate::swarm::{plan_fields, Swarm};

/// Refuses what the swarm runner does not fly yet, naming the option or the drone.
fn check_supported(opts: &FlyOptions, swarm: &Swarm) -> Result<(), CliError> {
    let not_built = "the paced and real-radio swarm is not built yet";
    if !opts.fast {
        return Err(CliError::input(format!(
            "--swarm: needs --fast (the lock-step SITL swarm); {not_built}"
        )));
    }
    for (flag, given) in [
        ("--uri", opts.uri.is_some()),
        ("--mocap", opts.mocap.is_some()),
        ("--start", opts.start.is_some()),
    ] {
        if given {
            return Err(CliError::input(format!(
                "{flag}: not with --swarm: the swarm file gives each drone's link, mocap object and start"
            )));
        }
    }
    for (i, d) in swarm.drones.iter().enumerate() {
        let sitl = d.uri.parse::<LinkUri>().is_ok_and(|u| u.is_sitl());
        if !sitl {
            return Err(CliError::input(format!(
                "{}: drone[{i}].uri: \"{}\" (drone \"{}\"): a swarm flies uri = \"sitl\" only; {not_built}",
                swarm.source, d.uri, d.name
            )));
        }
    }
    Ok(())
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
    check_supported(opts, &swarm)?;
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
    // Lock-step: the simulated clock may run ahead of the writer, so wait for room
    // rather than drop.
    let mut on_record = |i: usize, r: &Record| sinks[i].push_waiting(r.clone());
    let hooks = SwarmHooks {
        on_record: Some(&mut on_record),
        ..SwarmHooks::default()
    };
    let field_refs: Vec<&dyn NavigationField> =
        fields.iter().map(|f| f as &dyn NavigationField).collect();
    let summary =
        run_swarm_lockstep(&plan, &field_refs, &scene, hooks).map_err(CliError::failure)?;
    drop(sinks);
    let stats = recorder.finish().map_err(CliError::failure)?;
    eprintln!("{stats}");
    let failure = format!(
        "{}: not every drone of {} reached its goal",
        scene.name, swarm.source
    );
    conclude(&summary, summary.reached_goal, opts, failure)
}
