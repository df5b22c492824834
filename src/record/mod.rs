//! Flight records: everything a flight saw and did, kept on disk and turned into
//! something a person can look at.
//!
//! Takes the daemon's stream of [`Record`]s (lock-step or paced) and a
//! [`RunMetadata`]; hands on one MCAP file per run (`logs/<UTC>-<scene>.mcap`, written by
//! a dedicated thread behind a bounded queue that never blocks the control loop), and,
//! from any such file, complete or cut short by a crash: a [`ReplaySummary`] of what it
//! holds and what was lost ([`replay`]), the decoded [`FlightLog`] ([`read_flight`]), a
//! printed flight report with PNG plots ([`report`]) and, with the `rerun` feature, a
//! rerun recording (`rrd::write_rrd`). [`LiveRerun`] streams a flight into a rerun viewer
//! or an `.rrd` file as it flies, through the same logger the conversion uses.
//!
//! File layout (see `mcap.rs`): one JSON-encoded channel per record kind, Foxglove's
//! well-known schemas where one fits (`foxglove.PoseInFrame` for mocap poses, the
//! estimate and the SITL truth, `foxglove.Log` for flight events, `foxglove.SceneUpdate`
//! for the walls, obstacles and paths), each message carrying the full [`Record`] under
//! its `record` key so that a log decodes back into the exact stream that was flown;
//! a `groundstation.run` metadata record (scene, field, gains, revision, command line,
//! seed) first and a `groundstation.recorder` record (counts, drops) at the end.

mod live;
mod mcap;
mod merge;
mod replay;
mod report;
#[cfg(feature = "rerun")]
pub mod rrd;
mod stream;

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use self::live::{LiveRerun, LiveStats, RerunTarget, DEFAULT_VIEWER_URL};
pub use self::mcap::{RecordSink, RecordStats, Recorder, RecorderHandle, RecorderOptions, Topic};
pub use self::merge::{merge_missions, MergeSummary};
pub use self::replay::{
    read_drone, read_flight, read_flight_bytes, read_mission, replay, FlightLog, ReplaySummary,
    TickAssembler, TickRow,
};
pub use self::report::{report, report_drone, report_mission, MissionReport, ReportSummary};
pub(crate) use self::stream::tick_records;
pub use self::stream::{JitterSummary, Record, TruthSample};
use crate::scene::{Goal, Point2, Scene};

/// What a rerun logger logged: a live view (`fly --rerun`) or `replay --rrd`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoggedCounts {
    /// Records taken in.
    pub records: u64,
    /// Ticks (rows of records sharing a stamp) logged on the timeline.
    pub ticks: usize,
    /// Drone poses (body transforms) logged.
    pub poses: usize,
}

/// Name of the MCAP metadata record describing the run.
pub const RUN_METADATA_NAME: &str = "groundstation.run";
/// Name of the MCAP metadata record the recorder writes when it finishes.
pub const RECORDER_METADATA_NAME: &str = "groundstation.recorder";
/// MCAP profile string of our files.
pub const MCAP_PROFILE: &str = "groundstation";

/// Errors of writing and reading flight records. Every variant names the file.
#[derive(Debug, Error)]
pub enum RecordError {
    /// The file could not be opened, read, created or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file has no bytes at all.
    #[error("{path}: empty file, not a flight record")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// The file does not start with the MCAP magic.
    #[error("{path}: not an MCAP file")]
    NotMcap {
        /// The file.
        path: PathBuf,
    },
    /// An MCAP file, but not one written by groundstation (no run metadata, no records).
    #[error("{path}: an MCAP file, but not a groundstation flight record ({reason})")]
    Foreign {
        /// The file.
        path: PathBuf,
        /// What is missing.
        reason: String,
    },
    /// Damaged inside (not merely cut short).
    #[error("{path}: corrupted at byte {offset}: {reason}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Where the damage starts, bytes from the file start.
        offset: u64,
        /// What failed.
        reason: String,
    },
    /// The MCAP writer failed.
    #[error("{path}: writing MCAP: {reason}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// A picture could not be drawn.
    #[error("{path}: drawing: {reason}")]
    Plot {
        /// The picture file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// A mission record was opened as one flight without naming a drone, or with a
    /// name it does not hold.
    #[error("{path}: a mission record of {} drones ({}): {reason}", drones.len(), drones.join(", "))]
    Mission {
        /// The file.
        path: PathBuf,
        /// The drones it holds.
        drones: Vec<String>,
        /// What was asked of it.
        reason: String,
    },
    /// Records that cannot be joined into one mission record.
    #[error("{path}: cannot merge: {reason}")]
    Merge {
        /// The record at fault.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The rerun recording could not be written or read back.
    #[error("{path}: rerun: {reason}")]
    Rerun {
        /// The recording file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
}

impl RecordError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Reads the paced daemon's broadcast stream on a thread of its own, handing
/// every record to `push` and the count of records the broadcast overwrote before the
/// thread read them to `lost`, until every sender is gone. Shared by the consumers of
/// the stream (the MCAP recorder, the live rerun view).
pub(crate) fn drain_broadcast(
    mut rx: tokio::sync::broadcast::Receiver<Record>,
    mut push: impl FnMut(Record) + Send + 'static,
    mut lost: impl FnMut(u64) + Send + 'static,
) -> std::thread::JoinHandle<()> {
    use tokio::sync::broadcast::error::RecvError;
    std::thread::spawn(move || loop {
        match rx.blocking_recv() {
            Ok(r) => push(r),
            Err(RecvError::Lagged(n)) => lost(n),
            Err(RecvError::Closed) => return,
        }
    })
}

/// The walls and obstacles of a flight's room, as rings in the plane (what the MCAP's
/// scene channel and the pictures draw without needing the scene file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneOutline {
    /// Every boundary ring of the true free space (the arena wall and the obstacle
    /// outlines), m.
    pub free_boundary_m: Vec<Vec<Point2>>,
    /// Every boundary ring of the configuration space the planner meshed (inflated by
    /// robot radius + margin), m.
    pub config_boundary_m: Vec<Vec<Point2>>,
    /// The goal disk.
    pub goal: Goal,
    /// Flight height, m.
    pub height_m: f64,
    /// A planned path to draw (e.g. the policy streamline from the start), m; may be
    /// empty.
    pub planned_path_m: Vec<Point2>,
}

impl SceneOutline {
    /// The outline of `scene`, with no planned path.
    pub fn from_scene(scene: &Scene) -> Self {
        Self {
            free_boundary_m: rings(&scene.free_space()),
            config_boundary_m: rings(&scene.config_space()),
            goal: scene.goal,
            height_m: scene.flight.height_m,
            planned_path_m: Vec::new(),
        }
    }
}

fn rings(shape: &geo::MultiPolygon<f64>) -> Vec<Vec<Point2>> {
    let ring = |l: &geo::LineString<f64>| l.coords().map(|c| [c.x, c.y]).collect::<Vec<_>>();
    shape
        .iter()
        .flat_map(|p| std::iter::once(ring(p.exterior())).chain(p.interiors().iter().map(ring)))
        .collect()
}

/// What a run was: the `groundstation.run` metadata record of every flight file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunMetadata {
    /// Scene name.
    pub scene_name: String,
    /// Scene file the flight used, if it came from a file.
    pub scene_file: Option<String>,
    /// SHA-256 (hex) of the scene file.
    pub scene_sha256: Option<String>,
    /// Field file flown, if any.
    pub field_file: Option<String>,
    /// Identifier of the field (e.g. its SHA-256 or provenance line).
    pub field_id: Option<String>,
    /// Identifier of the coefficient model that planned the field.
    pub model_id: Option<String>,
    /// Controller gains and the rest of the control configuration, as JSON.
    pub controller_gains: serde_json::Value,
    /// git revision of the groundstation build or checkout, if known.
    pub git_revision: Option<String>,
    /// Command line of the run.
    pub command_line: Vec<String>,
    /// Seed of the simulator's faults (SITL runs).
    pub seed: u64,
    /// Whether the flight was simulated.
    pub simulated: bool,
    /// Wall-clock time of flight-clock zero, ns since the Unix epoch: MCAP log times
    /// are this plus the flight clock.
    pub start_unix_ns: u64,
    /// The room, for drawing.
    pub scene: Option<SceneOutline>,
    /// A mission's drones (`fly --swarm`), each with its own run metadata (field,
    /// planned path, goal) and its own set of channels, `/<name>/estimate` and so on;
    /// empty for a one-drone flight, whose channels are `/estimate` and so on.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub drones: Vec<MissionDrone>,
}

/// One drone of a mission record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissionDrone {
    /// The drone's name in the swarm file: the prefix of its channels.
    pub name: String,
    /// Its run, as a one-drone flight file would hold it (no `drones` of its own).
    pub run: RunMetadata,
}

impl RunMetadata {
    /// The names of a mission's drones, in channel order (empty for one drone).
    pub fn drone_names(&self) -> Vec<&str> {
        self.drones.iter().map(|d| d.name.as_str()).collect()
    }
}

impl RunMetadata {
    /// Metadata for a run of `scene_name` starting now, with this process's command
    /// line and empty optional fields.
    pub fn new(scene_name: &str) -> Self {
        Self {
            scene_name: scene_name.to_string(),
            scene_file: None,
            scene_sha256: None,
            field_file: None,
            field_id: None,
            model_id: None,
            controller_gains: serde_json::Value::Null,
            git_revision: option_env!("GROUNDSTATION_GIT_REVISION").map(str::to_string),
            command_line: std::env::args().collect(),
            seed: 0,
            simulated: true,
            start_unix_ns: unix_ns(SystemTime::now()),
            scene: None,
            drones: Vec::new(),
        }
    }

    /// Fills the scene fields from a loaded scene (name, file, hash, outline).
    pub fn with_scene(mut self, scene: &Scene) -> Self {
        self.scene_name.clone_from(&scene.name);
        self.scene_file = Some(scene.source.clone());
        self.scene_sha256 = Some(scene.sha256.clone());
        self.scene = Some(SceneOutline::from_scene(scene));
        self
    }

    /// The `git rev-parse HEAD` of the working directory, when git is there.
    pub fn detect_git_revision() -> Option<String> {
        let out = std::process::Command::new("git")
            .args(["rev-parse", "HEAD"])
            .output()
            .ok()?;
        let rev = String::from_utf8(out.stdout).ok()?.trim().to_string();
        (out.status.success() && !rev.is_empty()).then_some(rev)
    }
}

/// Nanoseconds since the Unix epoch (0 before it).
pub(crate) fn unix_ns(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// `logs_dir/<UTC timestamp>-<scene>.mcap`, the timestamp as `YYYYMMDDTHHMMSSZ`.
pub fn default_log_path(logs_dir: &Path, scene_name: &str, at: SystemTime) -> PathBuf {
    let secs = at.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    logs_dir.join(format!("{}-{scene_name}.mcap", utc_stamp(secs)))
}

/// `YYYYMMDDTHHMMSSZ` of `secs` since the Unix epoch (proleptic Gregorian calendar).
fn utc_stamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let (y, m, d) = civil_from_days(days);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Year, month, day of `days` since 1970-01-01: the era-based conversion (400-year eras
/// of 146 097 days, years starting in March so the leap day comes last).
fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamps_match_known_dates() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        // 2000-02-29 12:34:56 UTC, a leap day in a century leap year.
        assert_eq!(utc_stamp(951_827_696), "20000229T123456Z");
        // 2026-12-14 20:47:00 UTC.
        assert_eq!(utc_stamp(1_797_281_220), "20261214T204700Z");
    }

    #[test]
    fn days_round_trip_through_the_calendar() {
        // Every day from 1900 to 2100 maps to a valid date, one day after the previous.
        let mut prev = civil_from_days(-25_568);
        for day in -25_567..47_482 {
            let (y, m, d) = civil_from_days(day);
            assert!((1..=12).contains(&m) && (1..=31).contains(&d));
            let next_day = (y, m, d) > prev;
            assert!(next_day, "day {day}: {prev:?} -> {:?}", (y, m, d));
            prev = (y, m, d);
        }
    }

    #[test]
    fn log_paths_carry_time_and_scene() {
        let at = UNIX_EPOCH + std::time::Duration::from_secs(951_827_696);
        let p = default_log_path(Path::new("logs"), "room", at);
        assert_eq!(p, Path::new("logs/20000229T123456Z-room.mcap"));
    }
}
