//! The MCAP recorder: a dedicated writer thread fed through a bounded queue.
//!
//! [`Recorder::start`] creates the file, writes the header, one schema and channel per
//! [`Topic`], the `groundstation.run` metadata and the scene, then hands back a
//! [`RecorderHandle`]. Producers push [`Record`]s through a [`RecordSink`] with
//! `try_send`: a full queue drops the record and counts it, so the control loop never
//! waits on the disk. The writer closes the current chunk (lz4) and flushes it to the
//! OS every [`RecorderOptions::flush_period_s`], so a crash loses at most that much;
//! [`RecorderHandle::finish`] (also run on drop) writes the reference path, the
//! `groundstation.recorder` statistics and the summary section.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::{
    RecordError, RunMetadata, SceneOutline, MCAP_PROFILE, RECORDER_METADATA_NAME, RUN_METADATA_NAME,
};
use crate::control::EventCause;
use crate::record::Record;

/// Schema encoding of every channel.
pub(crate) const SCHEMA_ENCODING: &str = "jsonschema";
/// Message encoding of every channel.
pub(crate) const MESSAGE_ENCODING: &str = "json";
/// Frame of every pose and scene entity.
const WORLD_FRAME: &str = "world";
/// `foxglove.Log` levels (Foxglove schema `LogLevel`).
const LOG_LEVEL_INFO: u8 = 2;
/// `foxglove.Log` WARNING.
const LOG_LEVEL_WARNING: u8 = 3;
/// `foxglove.LinePrimitive` type LINE_STRIP.
const LINE_STRIP: u8 = 0;
/// `foxglove.LinePrimitive` type LINE_LOOP.
const LINE_LOOP: u8 = 1;

/// One channel of a flight file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Topic {
    /// [`Record::MocapRaw`].
    MocapRaw,
    /// [`Record::MocapUsed`].
    MocapUsed,
    /// [`Record::MocapRejected`].
    MocapRejected,
    /// [`Record::Estimate`].
    Estimate,
    /// [`Record::Reference`].
    Reference,
    /// [`Record::Control`].
    Control,
    /// [`Record::Field`].
    Field,
    /// [`Record::Link`].
    Link,
    /// [`Record::Battery`].
    Battery,
    /// [`Record::Truth`].
    Truth,
    /// [`Record::Event`].
    Events,
    /// [`Record::Tick`].
    Tick,
    /// Walls, obstacles and paths (`foxglove.SceneUpdate`), written by the recorder.
    Scene,
    /// The recorder's own log lines (drops), written by the recorder.
    RecorderLog,
    /// [`Record::Console`].
    Console,
}

impl Topic {
    /// Every topic, in channel-id order.
    pub const ALL: [Topic; 15] = [
        Topic::MocapRaw,
        Topic::MocapUsed,
        Topic::MocapRejected,
        Topic::Estimate,
        Topic::Reference,
        Topic::Control,
        Topic::Field,
        Topic::Link,
        Topic::Battery,
        Topic::Truth,
        Topic::Events,
        Topic::Tick,
        Topic::Scene,
        Topic::RecorderLog,
        Topic::Console,
    ];

    /// The MCAP topic name.
    pub fn name(self) -> &'static str {
        match self {
            Topic::MocapRaw => "/mocap/raw",
            Topic::MocapUsed => "/mocap/used",
            Topic::MocapRejected => "/mocap/rejected",
            Topic::Estimate => "/estimate",
            Topic::Reference => "/reference",
            Topic::Control => "/control",
            Topic::Field => "/field",
            Topic::Link => "/link",
            Topic::Battery => "/battery",
            Topic::Truth => "/truth",
            Topic::Events => "/events",
            Topic::Tick => "/tick",
            Topic::Scene => "/scene",
            Topic::RecorderLog => "/recorder",
            Topic::Console => "/console",
        }
    }

    /// The topic of `name`.
    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == name)
    }

    /// The topic a record goes to.
    pub fn of(record: &Record) -> Topic {
        match record {
            Record::MocapRaw { .. } => Topic::MocapRaw,
            Record::MocapUsed { .. } => Topic::MocapUsed,
            Record::MocapRejected { .. } => Topic::MocapRejected,
            Record::Estimate { .. } => Topic::Estimate,
            Record::Reference { .. } => Topic::Reference,
            Record::Control { .. } => Topic::Control,
            Record::Field { .. } => Topic::Field,
            Record::Link { .. } => Topic::Link,
            Record::Battery { .. } => Topic::Battery,
            Record::Truth { .. } => Topic::Truth,
            Record::Event { .. } => Topic::Events,
            Record::Tick { .. } => Topic::Tick,
            Record::Console { .. } => Topic::Console,
        }
    }

    /// Whether the topic carries daemon records (as opposed to the recorder's own).
    pub fn carries_records(self) -> bool {
        !matches!(self, Topic::Scene | Topic::RecorderLog)
    }

    /// The schema name: Foxglove's well-known name where one fits.
    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::MocapRaw
            | Topic::MocapUsed
            | Topic::MocapRejected
            | Topic::Estimate
            | Topic::Truth => "foxglove.PoseInFrame",
            Topic::Events | Topic::RecorderLog | Topic::Console => "foxglove.Log",
            Topic::Scene => "foxglove.SceneUpdate",
            Topic::Reference => "groundstation.Reference",
            Topic::Control => "groundstation.Control",
            Topic::Field => "groundstation.Field",
            Topic::Link => "groundstation.Link",
            Topic::Battery => "groundstation.Battery",
            Topic::Tick => "groundstation.Tick",
        }
    }

    /// The JSON Schema of the topic's messages.
    pub fn schema(self) -> Value {
        let title = self.schema_name();
        match self.schema_name() {
            "foxglove.PoseInFrame" => pose_in_frame_schema(title),
            "foxglove.Log" => log_schema(title),
            "foxglove.SceneUpdate" => scene_update_schema(),
            _ => object_schema(
                title,
                "A groundstation flight record, stamped on the flight clock.",
                json!({ "timestamp": time_schema(), "record": record_property() }),
            ),
        }
    }
}

fn object_schema(title: &str, description: &str, properties: Value) -> Value {
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
    })
}

fn time_schema() -> Value {
    json!({
        "type": "object",
        "title": "time",
        "properties": {
            "sec": { "type": "integer", "minimum": 0 },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 },
        },
    })
}

fn xyz_schema(with_w: bool) -> Value {
    let mut p = json!({
        "x": { "type": "number" },
        "y": { "type": "number" },
        "z": { "type": "number" },
    });
    if with_w {
        p["w"] = json!({ "type": "number" });
    }
    json!({ "type": "object", "properties": p })
}

fn pose_schema() -> Value {
    json!({
        "type": "object",
        "properties": { "position": xyz_schema(false), "orientation": xyz_schema(true) },
    })
}

fn record_property() -> Value {
    json!({
        "type": "object",
        "description": "The groundstation::daemon::Record this message was made from, as serde's externally tagged JSON.",
    })
}

fn pose_in_frame_schema(title: &str) -> Value {
    object_schema(
        title,
        "A timestamped pose in a named frame (Foxglove's PoseInFrame), plus the groundstation record.",
        json!({
            "timestamp": time_schema(),
            "frame_id": { "type": "string" },
            "pose": pose_schema(),
            "record": record_property(),
        }),
    )
}

fn log_schema(title: &str) -> Value {
    object_schema(
        title,
        "A log message (Foxglove's Log), plus the groundstation record where there is one.",
        json!({
            "timestamp": time_schema(),
            "level": { "type": "integer", "enum": [0, 1, 2, 3, 4, 5] },
            "message": { "type": "string" },
            "name": { "type": "string" },
            "file": { "type": "string" },
            "line": { "type": "integer", "minimum": 0 },
            "record": record_property(),
        }),
    )
}

fn scene_update_schema() -> Value {
    let color = json!({
        "type": "object",
        "properties": {
            "r": { "type": "number" }, "g": { "type": "number" },
            "b": { "type": "number" }, "a": { "type": "number" },
        },
    });
    let line = json!({
        "type": "object",
        "properties": {
            "type": { "type": "integer", "enum": [0, 1, 2] },
            "pose": pose_schema(),
            "thickness": { "type": "number" },
            "scale_invariant": { "type": "boolean" },
            "points": { "type": "array", "items": xyz_schema(false) },
            "color": color,
            "colors": { "type": "array", "items": color },
            "indices": { "type": "array", "items": { "type": "integer" } },
        },
    });
    let unused = json!({ "type": "array", "description": "not used by groundstation" });
    let entity = json!({
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": { "type": "string" },
            "id": { "type": "string" },
            "lifetime": time_schema(),
            "frame_locked": { "type": "boolean" },
            "metadata": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": { "key": { "type": "string" }, "value": { "type": "string" } },
                },
            },
            "arrows": unused, "cubes": unused, "spheres": unused, "cylinders": unused,
            "lines": { "type": "array", "items": line },
            "triangles": unused, "texts": unused, "models": unused,
        },
    });
    object_schema(
        "foxglove.SceneUpdate",
        "An update to the entities of a 3D scene (Foxglove's SceneUpdate).",
        json!({
            "deletions": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "timestamp": time_schema(),
                        "type": { "type": "integer", "enum": [0, 1] },
                        "id": { "type": "string" },
                    },
                },
            },
            "entities": { "type": "array", "items": entity },
        }),
    )
}

/// Flight-clock seconds to an MCAP time, ns, against `epoch_ns`.
pub(crate) fn log_time_ns(epoch_ns: u64, t_s: f64) -> u64 {
    let offset = if t_s.is_finite() && t_s > 0.0 {
        (t_s * 1e9).round() as u64
    } else {
        0
    };
    epoch_ns.saturating_add(offset)
}

fn time_json(ns: u64) -> Value {
    json!({ "sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000 })
}

fn pose_json(position_m: [f64; 3], quat_xyzw: [f64; 4]) -> Value {
    let [x, y, z] = position_m;
    let [qx, qy, qz, qw] = quat_xyzw;
    json!({
        "position": { "x": x, "y": y, "z": z },
        "orientation": { "x": qx, "y": qy, "z": qz, "w": qw },
    })
}

/// The flight-clock time a record is stamped with.
pub(crate) fn record_time_s(record: &Record) -> f64 {
    match record {
        Record::MocapRaw { t_s, .. }
        | Record::MocapUsed { t_s, .. }
        | Record::MocapRejected { t_s, .. }
        | Record::Estimate { t_s, .. }
        | Record::Reference { t_s, .. }
        | Record::Control { t_s, .. }
        | Record::Field { t_s, .. }
        | Record::Link { t_s, .. }
        | Record::Battery { t_s, .. }
        | Record::Truth { t_s, .. }
        | Record::Tick { t_s, .. }
        | Record::Console { t_s, .. } => *t_s,
        Record::Event { event } => event.t_s,
    }
}

/// The JSON message of `record` and its MCAP log time.
pub(crate) fn encode_record(
    record: &Record,
    epoch_ns: u64,
) -> Result<(u64, Vec<u8>), serde_json::Error> {
    let log_time = log_time_ns(epoch_ns, record_time_s(record));
    let stamp = time_json(log_time);
    let pose = |t_valid_s: f64, position_m, quat_xyzw| {
        json!({
            "timestamp": time_json(log_time_ns(epoch_ns, t_valid_s)),
            "frame_id": WORLD_FRAME,
            "pose": pose_json(position_m, quat_xyzw),
        })
    };
    let mut message = match record {
        Record::MocapRaw { pose: p, .. }
        | Record::MocapUsed { pose: p, .. }
        | Record::MocapRejected { pose: p, .. } => pose(p.t_valid_s, p.position_m, p.quat_xyzw),
        Record::Estimate { estimate: e, .. } => pose(e.t_s, e.position_m, e.quat_xyzw),
        Record::Truth { t_s, truth } => pose(*t_s, truth.position_m, truth.quat_xyzw),
        Record::Event { event } => {
            let failsafe = matches!(event.cause, EventCause::Failsafe(_));
            json!({
                "timestamp": stamp,
                "level": if failsafe { LOG_LEVEL_WARNING } else { LOG_LEVEL_INFO },
                "message": event.to_string(),
                "name": "flight",
                "file": "",
                "line": 0,
            })
        }
        Record::Console { line, .. } => json!({
            "timestamp": stamp,
            "level": LOG_LEVEL_INFO,
            "message": line,
            "name": "crazyflie",
            "file": "",
            "line": 0,
        }),
        _ => json!({ "timestamp": stamp }),
    };
    message["record"] = serde_json::to_value(record)?;
    Ok((log_time, serde_json::to_vec(&message)?))
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({ "r": r, "g": g, "b": b, "a": a })
}

fn line_json(
    kind: u8,
    points: impl Iterator<Item = [f64; 3]>,
    thickness_m: f64,
    color: Value,
) -> Value {
    let points: Vec<Value> = points
        .map(|[x, y, z]| json!({ "x": x, "y": y, "z": z }))
        .collect();
    json!({
        "type": kind,
        "pose": pose_json([0.0; 3], [0.0, 0.0, 0.0, 1.0]),
        "thickness": thickness_m,
        "scale_invariant": false,
        "points": points,
        "color": color,
        "colors": [],
        "indices": [],
    })
}

fn entity_json(stamp_ns: u64, id: &str, lines: Vec<Value>) -> Value {
    json!({
        "timestamp": time_json(stamp_ns),
        "frame_id": WORLD_FRAME,
        "id": id,
        "lifetime": { "sec": 0, "nsec": 0 },
        "frame_locked": false,
        "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
        "lines": lines,
        "triangles": [], "texts": [], "models": [],
    })
}

fn rings_at(rings: &[Vec<[f64; 2]>], z_m: f64, color: &Value) -> Vec<Value> {
    rings
        .iter()
        .map(|r| {
            line_json(
                LINE_LOOP,
                r.iter().map(|p| [p[0], p[1], z_m]),
                0.01,
                color.clone(),
            )
        })
        .collect()
}

/// The scene entities of an outline: walls and obstacles (dark, at the floor and the
/// flight height), the inflated configuration space (light), the goal and the planned
/// path.
fn scene_update_json(outline: &SceneOutline, stamp_ns: u64) -> Value {
    let dark = rgba(0.15, 0.15, 0.15, 1.0);
    let light = rgba(0.9, 0.5, 0.2, 0.8);
    let h = outline.height_m;
    let mut walls = rings_at(&outline.free_boundary_m, 0.0, &dark);
    walls.extend(rings_at(&outline.free_boundary_m, h, &dark));
    let inflated = rings_at(&outline.config_boundary_m, h, &light);
    let goal = outline.goal;
    let circle = (0..=48).map(|k| {
        let a = std::f64::consts::TAU * f64::from(k) / 48.0;
        [
            goal.position[0] + goal.radius_m * a.cos(),
            goal.position[1] + goal.radius_m * a.sin(),
            h,
        ]
    });
    let mut entities = vec![
        entity_json(stamp_ns, "walls_and_obstacles", walls),
        entity_json(stamp_ns, "inflated", inflated),
        entity_json(
            stamp_ns,
            "goal",
            vec![line_json(LINE_LOOP, circle, 0.01, rgba(0.1, 0.7, 0.2, 1.0))],
        ),
    ];
    if !outline.planned_path_m.is_empty() {
        let path = outline.planned_path_m.iter().map(|p| [p[0], p[1], h]);
        entities.push(entity_json(
            stamp_ns,
            "planned_path",
            vec![line_json(LINE_STRIP, path, 0.01, rgba(0.2, 0.4, 0.9, 1.0))],
        ));
    }
    json!({ "deletions": [], "entities": entities })
}

fn path_update_json(id: &str, points: &[[f64; 3]], stamp_ns: u64) -> Value {
    let line = line_json(
        LINE_STRIP,
        points.iter().copied(),
        0.008,
        rgba(0.8, 0.1, 0.6, 1.0),
    );
    json!({ "deletions": [], "entities": [entity_json(stamp_ns, id, vec![line])] })
}

/// Settings of a [`Recorder`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderOptions {
    /// Records the queue holds before new ones are dropped. Default 65 536 (over 20 s of
    /// a 100 Hz flight's ≈25 records a tick).
    pub queue_capacity: usize,
    /// Longest time between chunk flushes, s. Default 0.5.
    pub flush_period_s: f64,
    /// Uncompressed size at which a chunk is closed early, bytes. Default 1 MiB.
    pub chunk_size_bytes: u64,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            queue_capacity: 65_536,
            flush_period_s: 0.5,
            chunk_size_bytes: 1 << 20,
        }
    }
}

impl RecorderOptions {
    /// Checks the settings, naming the bad key.
    pub fn validate(&self) -> Result<(), String> {
        if self.queue_capacity == 0 {
            return Err("queue_capacity must be at least 1".into());
        }
        if !(self.flush_period_s > 0.0 && self.flush_period_s <= 1.0) {
            return Err(format!(
                "flush_period_s must be in (0, 1] s, got {}",
                self.flush_period_s
            ));
        }
        if self.chunk_size_bytes < 1024 {
            return Err(format!(
                "chunk_size_bytes must be at least 1024, got {}",
                self.chunk_size_bytes
            ));
        }
        Ok(())
    }
}

/// What a recorder wrote.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecordStats {
    /// The file.
    pub path: PathBuf,
    /// Daemon records written, per topic name.
    pub messages_per_topic: BTreeMap<String, u64>,
    /// Daemon records written in all.
    pub records_written: u64,
    /// Records dropped because the queue was full or the writer had stopped (should be 0).
    pub drops: u64,
    /// Chunk flushes done.
    pub flushes: u64,
}

impl std::fmt::Display for RecordStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "record {}: {} records, {} dropped, {} flushes",
            self.path.display(),
            self.records_written,
            self.drops,
            self.flushes
        )
    }
}

enum Msg {
    /// A record about the drone of this index (0 for a one-drone flight).
    Record(usize, Record),
    Finish,
}

#[derive(Debug, Default)]
struct Shared {
    drops: AtomicU64,
    flushed_records: AtomicU64,
}

/// Feeds records to a recorder without ever blocking. Cheap to clone.
#[derive(Clone)]
pub struct RecordSink {
    tx: SyncSender<Msg>,
    shared: Arc<Shared>,
    /// The drone the records are about (its index in the mission; 0 for one drone).
    drone: usize,
}

impl RecordSink {
    /// Queues `record`; drops (and counts) it if the queue is full or the writer stopped.
    pub fn push(&self, record: Record) {
        match self.tx.try_send(Msg::Record(self.drone, record)) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.shared.drops.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Queues `record`, waiting for room in the queue: for the lock-step runners, whose
    /// clock is simulated and may run far ahead of the writer; counts it as dropped only
    /// if the writer has stopped.
    pub fn push_waiting(&self, record: Record) {
        if self.tx.send(Msg::Record(self.drone, record)).is_err() {
            self.shared.drops.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// A sink of the same recorder for the mission's drone `index`
    /// ([`super::RunMetadata::drones`]); records of an index the mission does not have
    /// are counted as drops by the writer.
    pub fn for_drone(&self, index: usize) -> RecordSink {
        RecordSink {
            drone: index,
            ..self.clone()
        }
    }

    /// A closure for the lock-step runner's `LockstepHooks::on_record`.
    pub fn as_callback(&self) -> impl FnMut(&Record) + '_ {
        move |r: &Record| self.push(r.clone())
    }

    /// Forwards the paced daemon's broadcast stream into the recorder from a thread of
    /// its own, until every sender is gone. Records the broadcast overwrote before the
    /// thread read them count as drops.
    pub fn forward_broadcast(
        &self,
        rx: tokio::sync::broadcast::Receiver<Record>,
    ) -> JoinHandle<()> {
        let sink = self.clone();
        let shared = self.shared.clone();
        let lost = move |n| {
            shared.drops.fetch_add(n, Ordering::Relaxed);
        };
        super::drain_broadcast(rx, move |r| sink.push(r), lost)
    }

    /// Records dropped so far.
    pub fn drops(&self) -> u64 {
        self.shared.drops.load(Ordering::Relaxed)
    }
}

/// Starts recorders.
#[derive(Debug, Clone, Copy, Default)]
pub struct Recorder;

impl Recorder {
    /// Creates `path` (and its directory) and starts the writer thread with default
    /// options.
    pub fn start(path: &Path, metadata: RunMetadata) -> Result<RecorderHandle, RecordError> {
        Self::start_with(path, metadata, &RecorderOptions::default())
    }

    /// [`Recorder::start`] with options.
    pub fn start_with(
        path: &Path,
        metadata: RunMetadata,
        options: &RecorderOptions,
    ) -> Result<RecorderHandle, RecordError> {
        options.validate().map_err(|reason| RecordError::Write {
            path: path.to_path_buf(),
            reason,
        })?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| RecordError::io(dir, e))?;
        }
        let writer = FileWriter::create(path, metadata, options)?;
        let (tx, rx) = sync_channel(options.queue_capacity);
        let shared = Arc::new(Shared::default());
        let period = Duration::from_secs_f64(options.flush_period_s);
        let thread = {
            let shared = shared.clone();
            std::thread::Builder::new()
                .name("mcap-recorder".into())
                .spawn(move || writer.run(&rx, &shared, period))
                .map_err(|e| RecordError::io(path, e))?
        };
        Ok(RecorderHandle {
            sink: RecordSink {
                tx,
                shared,
                drone: 0,
            },
            thread: Some(thread),
            path: path.to_path_buf(),
        })
    }
}

/// A running recorder. Finish it with [`RecorderHandle::finish`]; dropping it finishes
/// it too (ignoring errors), so the file is finalized on every normal exit path.
pub struct RecorderHandle {
    sink: RecordSink,
    thread: Option<JoinHandle<Result<RecordStats, RecordError>>>,
    path: PathBuf,
}

impl RecorderHandle {
    /// A sink to feed records into.
    pub fn sink(&self) -> RecordSink {
        self.sink.clone()
    }

    /// Queues one record (see [`RecordSink::push`]).
    pub fn push(&self, record: Record) {
        self.sink.push(record);
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Records known to be in the file as closed chunks handed to the OS.
    pub fn flushed_records(&self) -> u64 {
        self.sink.shared.flushed_records.load(Ordering::Acquire)
    }

    /// Writes what is queued, closes the file and returns what was written.
    pub fn finish(mut self) -> Result<RecordStats, RecordError> {
        self.stop()
    }

    fn stop(&mut self) -> Result<RecordStats, RecordError> {
        let Some(thread) = self.thread.take() else {
            return Err(RecordError::Write {
                path: self.path.clone(),
                reason: "already finished".into(),
            });
        };
        // Blocking here is fine: the flight is over. A writer that already failed has
        // hung up, and join returns its error.
        let _ = self.sink.tx.send(Msg::Finish);
        match thread.join() {
            Ok(result) => result,
            Err(_) => Err(RecordError::Write {
                path: self.path.clone(),
                reason: "writer thread panicked".into(),
            }),
        }
    }
}

impl Drop for RecorderHandle {
    fn drop(&mut self) {
        if self.thread.is_some() {
            let _ = self.stop();
        }
    }
}

/// A channel of the file: the drone it is about (0 for one drone and for the shared
/// scene and recorder channels) and its topic.
type ChannelKey = (usize, Topic);

/// The writer thread's state: the MCAP writer and its channels.
struct FileWriter {
    mcap: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    channel_ids: BTreeMap<ChannelKey, u16>,
    /// Topic name of each channel: `/estimate`, or `/<drone>/estimate` in a mission.
    channel_names: BTreeMap<ChannelKey, String>,
    /// Channel-name prefixes of a mission's drones (`/<name>`; one empty one otherwise).
    drone_prefixes: Vec<String>,
    sequence: BTreeMap<ChannelKey, u32>,
    counts: BTreeMap<ChannelKey, u64>,
    epoch_ns: u64,
    last_t_s: f64,
    /// Each drone's reference positions, for the scene's closing path.
    reference_paths: BTreeMap<usize, Vec<[f64; 3]>>,
    flushes: u64,
    written: u64,
    /// Records for a drone index the mission does not have.
    unknown_drone: u64,
}

/// The channel-name prefixes of `metadata`'s drones, checked: names non-empty, unique,
/// without `/` or whitespace (they become topic names).
fn drone_prefixes(metadata: &RunMetadata) -> Result<Vec<String>, String> {
    if metadata.drones.is_empty() {
        return Ok(vec![String::new()]);
    }
    let mut seen = std::collections::BTreeSet::new();
    metadata
        .drones
        .iter()
        .map(|d| {
            let name = d.name.as_str();
            if name.is_empty() || name.contains('/') || name.chars().any(char::is_whitespace) {
                return Err(format!(
                    "drone name {name:?} cannot name channels (empty, or holds '/' or a space)"
                ));
            }
            if !seen.insert(name) {
                return Err(format!("drone name {name:?} appears twice"));
            }
            Ok(format!("/{name}"))
        })
        .collect()
}

/// The key of the channel a record about drone `drone` on `topic` goes to.
fn channel_key(drone: usize, topic: Topic) -> ChannelKey {
    if topic.carries_records() {
        (drone, topic)
    } else {
        (0, topic)
    }
}

impl FileWriter {
    fn create(
        path: &Path,
        metadata: RunMetadata,
        options: &RecorderOptions,
    ) -> Result<Self, RecordError> {
        let file = File::create(path).map_err(|e| RecordError::io(path, e))?;
        let werr = |e: ::mcap::McapError| RecordError::Write {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let mcap = ::mcap::WriteOptions::new()
            .compression(Some(::mcap::Compression::Lz4))
            .chunk_size(Some(options.chunk_size_bytes))
            .profile(MCAP_PROFILE)
            .create(BufWriter::new(file))
            .map_err(werr)?;
        let drone_prefixes = drone_prefixes(&metadata).map_err(|reason| RecordError::Write {
            path: path.to_path_buf(),
            reason,
        })?;
        let mut w = Self {
            mcap,
            path: path.to_path_buf(),
            channel_ids: BTreeMap::new(),
            channel_names: BTreeMap::new(),
            drone_prefixes,
            sequence: BTreeMap::new(),
            counts: BTreeMap::new(),
            epoch_ns: metadata.start_unix_ns,
            last_t_s: 0.0,
            reference_paths: BTreeMap::new(),
            flushes: 0,
            written: 0,
            unknown_drone: 0,
        };
        w.write_run_metadata(&metadata)?;
        for topic in Topic::ALL {
            let schema = serde_json::to_vec(&topic.schema()).map_err(|e| w.err(e))?;
            let schema_id = w
                .mcap
                .add_schema(topic.schema_name(), SCHEMA_ENCODING, &schema)
                .map_err(werr)?;
            let drones = if topic.carries_records() {
                w.drone_prefixes.len()
            } else {
                1
            };
            for drone in 0..drones {
                let name = if topic.carries_records() {
                    format!("{}{}", w.drone_prefixes[drone], topic.name())
                } else {
                    topic.name().to_string()
                };
                let id = w
                    .mcap
                    .add_channel(schema_id, &name, MESSAGE_ENCODING, &BTreeMap::new())
                    .map_err(werr)?;
                w.channel_ids.insert((drone, topic), id);
                w.channel_names.insert((drone, topic), name);
            }
        }
        if let Some(outline) = &metadata.scene {
            let stamp = w.epoch_ns;
            w.write_json(Topic::Scene, stamp, &scene_update_json(outline, stamp))?;
        }
        w.flush()?;
        Ok(w)
    }

    fn err(&self, e: impl std::fmt::Display) -> RecordError {
        RecordError::Write {
            path: self.path.clone(),
            reason: e.to_string(),
        }
    }

    fn write_run_metadata(&mut self, metadata: &RunMetadata) -> Result<(), RecordError> {
        let mut map = BTreeMap::new();
        map.insert(
            "json".to_string(),
            serde_json::to_string(metadata).map_err(|e| self.err(e))?,
        );
        // Flat copies for people browsing the file with generic MCAP tools.
        map.insert("scene_name".into(), metadata.scene_name.clone());
        for (key, value) in [
            ("scene_file", &metadata.scene_file),
            ("scene_sha256", &metadata.scene_sha256),
            ("field_id", &metadata.field_id),
            ("model_id", &metadata.model_id),
            ("git_revision", &metadata.git_revision),
        ] {
            if let Some(v) = value {
                map.insert(key.into(), v.clone());
            }
        }
        map.insert("command_line".into(), metadata.command_line.join(" "));
        map.insert("seed".into(), metadata.seed.to_string());
        map.insert(
            "controller_gains".into(),
            metadata.controller_gains.to_string(),
        );
        let record = ::mcap::records::Metadata {
            name: RUN_METADATA_NAME.into(),
            metadata: map,
        };
        self.mcap.write_metadata(&record).map_err(|e| self.err(e))
    }

    fn write_json(
        &mut self,
        topic: Topic,
        log_time: u64,
        message: &Value,
    ) -> Result<(), RecordError> {
        let data = serde_json::to_vec(message).map_err(|e| self.err(e))?;
        self.write_bytes((0, topic), log_time, &data)
    }

    fn write_bytes(
        &mut self,
        key: ChannelKey,
        log_time: u64,
        data: &[u8],
    ) -> Result<(), RecordError> {
        let channel_id = self
            .channel_ids
            .get(&key)
            .copied()
            .ok_or_else(|| self.err("unknown channel"))?;
        let seq = self.sequence.entry(key).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = ::mcap::records::MessageHeader {
            channel_id,
            sequence: *seq,
            log_time,
            publish_time: log_time,
        };
        self.mcap
            .write_to_known_channel(&header, data)
            .map_err(|e| self.err(e))?;
        *self.counts.entry(key).or_insert(0) += 1;
        Ok(())
    }

    fn write_record(&mut self, drone: usize, record: &Record) -> Result<(), RecordError> {
        if drone >= self.drone_prefixes.len() {
            self.unknown_drone += 1;
            return Ok(());
        }
        if let Record::Reference { reference, .. } = record {
            self.reference_paths
                .entry(drone)
                .or_default()
                .push(reference.position_m);
        }
        self.last_t_s = self.last_t_s.max(record_time_s(record));
        let (log_time, data) = encode_record(record, self.epoch_ns).map_err(|e| self.err(e))?;
        self.write_bytes(channel_key(drone, Topic::of(record)), log_time, &data)?;
        self.written += 1;
        Ok(())
    }

    fn flush(&mut self) -> Result<(), RecordError> {
        self.mcap.flush().map_err(|e| self.err(e))?;
        self.flushes += 1;
        Ok(())
    }

    fn log_drops(&mut self, drops: u64) -> Result<(), RecordError> {
        let stamp = log_time_ns(self.epoch_ns, self.last_t_s);
        let message = json!({
            "timestamp": time_json(stamp),
            "level": LOG_LEVEL_WARNING,
            "message": format!("recorder queue full: {drops} records dropped so far"),
            "name": "recorder",
            "file": "",
            "line": 0,
        });
        self.write_json(Topic::RecorderLog, stamp, &message)
    }

    /// The thread body: write, flush on time, finish on request or hang-up.
    fn run(
        mut self,
        rx: &Receiver<Msg>,
        shared: &Shared,
        period: Duration,
    ) -> Result<RecordStats, RecordError> {
        let mut next_flush = Instant::now() + period;
        let mut dirty = false;
        let mut logged_drops = 0;
        loop {
            let wait = next_flush.saturating_duration_since(Instant::now());
            match rx.recv_timeout(wait) {
                Ok(Msg::Record(drone, r)) => {
                    self.write_record(drone, &r)?;
                    dirty = true;
                }
                Ok(Msg::Finish) | Err(RecvTimeoutError::Disconnected) => break,
                Err(RecvTimeoutError::Timeout) => {}
            }
            if Instant::now() >= next_flush {
                let drops = shared.drops.load(Ordering::Relaxed);
                if drops > logged_drops {
                    self.log_drops(drops)?;
                    logged_drops = drops;
                    dirty = true;
                }
                if dirty {
                    self.flush()?;
                    shared
                        .flushed_records
                        .store(self.written, Ordering::Release);
                    dirty = false;
                }
                next_flush = Instant::now() + period;
            }
        }
        while let Ok(Msg::Record(drone, r)) = rx.try_recv() {
            self.write_record(drone, &r)?;
        }
        let drops = shared.drops.load(Ordering::Relaxed) + self.unknown_drone;
        self.close(drops)
    }

    fn close(mut self, drops: u64) -> Result<RecordStats, RecordError> {
        let stamp = log_time_ns(self.epoch_ns, self.last_t_s);
        for (drone, path) in std::mem::take(&mut self.reference_paths) {
            // `reference_path`, or `<drone>/reference_path` in a mission.
            let id = format!(
                "{}reference_path",
                self.drone_prefixes[drone]
                    .strip_prefix('/')
                    .map_or(String::new(), |n| format!("{n}/"))
            );
            self.write_json(Topic::Scene, stamp, &path_update_json(&id, &path, stamp))?;
        }
        let stats = RecordStats {
            path: self.path.clone(),
            messages_per_topic: self
                .counts
                .iter()
                .filter(|((_, t), _)| t.carries_records())
                .map(|(key, n)| (self.channel_names[key].clone(), *n))
                .collect(),
            records_written: self.written,
            drops,
            flushes: self.flushes + 1,
        };
        let mut map = BTreeMap::new();
        map.insert(
            "json".to_string(),
            serde_json::to_string(&stats).map_err(|e| self.err(e))?,
        );
        map.insert("drops".into(), drops.to_string());
        map.insert("records_written".into(), self.written.to_string());
        let record = ::mcap::records::Metadata {
            name: RECORDER_METADATA_NAME.into(),
            metadata: map,
        };
        self.mcap.write_metadata(&record).map_err(|e| self.err(e))?;
        self.mcap.finish().map_err(|e| self.err(e))?;
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schema_is_a_json_schema_object_with_its_title() {
        for topic in Topic::ALL {
            let s = topic.schema();
            assert_eq!(s["type"], "object", "{topic:?}");
            assert_eq!(s["title"], topic.schema_name(), "{topic:?}");
            let bytes = serde_json::to_vec(&s).expect("serializes");
            let back: Value = serde_json::from_slice(&bytes).expect("parses");
            assert_eq!(back, s);
        }
    }

    #[test]
    fn topic_names_are_unique_and_found_again() {
        for t in Topic::ALL {
            assert_eq!(Topic::from_name(t.name()), Some(t));
        }
        let names: std::collections::BTreeSet<_> = Topic::ALL.iter().map(|t| t.name()).collect();
        assert_eq!(names.len(), Topic::ALL.len());
    }

    #[test]
    fn log_times_add_the_flight_clock_to_the_epoch() {
        assert_eq!(log_time_ns(1_000, 1.5), 1_500_001_000);
        assert_eq!(log_time_ns(1_000, -1.0), 1_000);
        assert_eq!(log_time_ns(1_000, f64::NAN), 1_000);
    }

    #[test]
    fn rejects_bad_options_by_name() {
        let bad = RecorderOptions {
            flush_period_s: 2.0,
            ..RecorderOptions::default()
        };
        assert!(bad
            .validate()
            .expect_err("refused")
            .contains("flush_period_s"));
        let bad = RecorderOptions {
            queue_capacity: 0,
            ..RecorderOptions::default()
        };
        assert!(bad
            .validate()
            .expect_err("refused")
            .contains("queue_capacity"));
        assert!(RecorderOptions::default().validate().is_ok());
    }
}
