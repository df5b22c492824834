//! Shared pieces of the record tests: a scene file matching the flight tests' empty
//! square room, and a SITL flight recorded to MCAP while its records are counted.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use groundstation::daemon::{run_lockstep, FlightPlan, FlightSummary, LockstepHooks, Record};
use groundstation::field::NavigationField;
use groundstation::mocap::MocapPose;
use groundstation::record::{RecordStats, Recorder, RunMetadata, Topic};
use groundstation::scene::{ClearanceMap, Scene};

/// The flight tests' `Room::empty()` as a scene file: the ±1.5 m square, goal (1, 1),
/// inflation 0.05 + 0.05 m.
pub const SQUARE_ROOM_TOML: &str = r#"
name = "square"
description = "empty 3 m x 3 m room (the flight tests' Room::empty)"

[arena]
polygon = [[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 1.5]]

[goal]
position = [1.0, 1.0]
radius = 0.1

[flight]
start = [-1.0, -1.0]
height = 1.0
max_speed = 0.5
robot_radius = 0.05
margin = 0.05
"#;

/// Writes the square room into `dir` and loads it.
pub fn square_scene(dir: &Path) -> Scene {
    let path = dir.join("square.toml");
    std::fs::write(&path, SQUARE_ROOM_TOML).expect("writes the scene");
    Scene::load(&path).expect("the square room loads")
}

/// A recorded flight: what the daemon produced and what the recorder said.
pub struct Recorded {
    pub path: PathBuf,
    pub summary: FlightSummary,
    pub produced: Vec<Record>,
    pub stats: RecordStats,
}

impl Recorded {
    /// Records produced per topic name.
    pub fn produced_per_topic(&self) -> BTreeMap<String, u64> {
        let mut counts = BTreeMap::new();
        for r in &self.produced {
            *counts.entry(Topic::of(r).name().to_string()).or_insert(0) += 1;
        }
        counts
    }
}

/// Flies `plan` lock-step, recording every record to `path` (and keeping a copy); from
/// `blackout_from_s` on, every mocap pose is dropped before the pilot sees it.
pub fn record_flight(
    plan: &FlightPlan,
    field: &dyn NavigationField,
    room: &dyn ClearanceMap,
    metadata: RunMetadata,
    path: &Path,
    blackout_from_s: Option<f64>,
) -> Recorded {
    let handle = Recorder::start(path, metadata).expect("recorder starts");
    let sink = handle.sink();
    let mut produced = Vec::new();
    let mut on_record = |r: &Record| {
        produced.push(r.clone());
        sink.push(r.clone());
    };
    let mut blackout = |t: f64, poses: &mut Vec<MocapPose>| {
        if blackout_from_s.is_some_and(|t0| t >= t0) {
            poses.clear();
        }
    };
    let hooks = LockstepHooks {
        on_record: Some(&mut on_record),
        tamper_mocap: Some(&mut blackout),
        ..LockstepHooks::default()
    };
    let summary = run_lockstep(plan, field, room, hooks).expect("flight runs");
    let stats = handle.finish().expect("recorder finishes");
    Recorded {
        path: path.to_path_buf(),
        summary,
        produced,
        stats,
    }
}
