//! Reading flight files back, whole or cut short.
//!
//! Takes an MCAP path; hands on the decoded [`FlightLog`] (run metadata, every record in
//! the order it was written, per-channel log times) and a [`ReplaySummary`] of what the
//! file held and what was lost. The file is walked record by record from its start
//! (no summary section needed): a file that ends mid-record, as one does after SIGKILL,
//! yields every complete chunk before the cut, and the summary says how many bytes
//! after it were unreadable. Damage inside the file (a chunk whose CRC, compression or
//! JSON fails) is an error naming the offset, not a silent partial read.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ::mcap::records::{op, Record as McapRecord};

use super::mcap::{record_time_s, Topic};
use super::{RecordError, RecordStats, RunMetadata, RECORDER_METADATA_NAME, RUN_METADATA_NAME};
use crate::control::{ControlOutput, FlightPhase, RefPoint, StateEstimate};
use crate::field::FieldQuery;
use crate::link::LinkStats;
use crate::record::{Record, TruthSample};

/// Bytes of a record's opcode and length prefix.
const RECORD_PREFIX_BYTES: usize = 9;
/// Largest uncompressed chunk replay accepts, bytes (the recorder closes chunks at
/// 1 MiB by default).
const MAX_CHUNK_BYTES: usize = 1 << 30;

/// What a flight file holds.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplaySummary {
    /// The file.
    pub path: PathBuf,
    /// Its size, bytes.
    pub file_bytes: u64,
    /// The file ends with its footer and magic (the recorder finished it).
    pub complete: bool,
    /// Bytes after the last complete record (a cut-off chunk or summary), lost.
    pub bytes_lost: u64,
    /// Complete chunks read.
    pub chunks: u64,
    /// Messages read, per topic (including the recorder's own channels).
    pub messages_per_topic: BTreeMap<String, u64>,
    /// Daemon records decoded.
    pub records: u64,
    /// Flight-clock time of the first and last record, s.
    pub span_s: Option<(f64, f64)>,
    /// The run's metadata.
    pub metadata: Option<RunMetadata>,
    /// What the recorder said it wrote (complete files only).
    pub recorder: Option<RecordStats>,
}

impl ReplaySummary {
    /// Records the recorder wrote that this read did not find (complete files: should
    /// be 0), or `None` where the recorder's count is missing (cut-off files).
    pub fn records_missing(&self) -> Option<u64> {
        self.recorder
            .as_ref()
            .map(|r| r.records_written.saturating_sub(self.records))
    }
}

impl std::fmt::Display for ReplaySummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let scene = self
            .metadata
            .as_ref()
            .map_or("?", |m| m.scene_name.as_str());
        let state = if self.complete {
            "complete"
        } else {
            "TRUNCATED (not finalized)"
        };
        writeln!(
            f,
            "{}: {state}, scene {scene}, {} bytes",
            self.path.display(),
            self.file_bytes
        )?;
        let span = self.span_s.map_or("no records".to_string(), |(a, b)| {
            format!("t = {a:.3} … {b:.3} s")
        });
        writeln!(
            f,
            "  {} records in {} chunks, {span}",
            self.records, self.chunks
        )?;
        for (topic, n) in &self.messages_per_topic {
            writeln!(f, "  {topic:<18} {n}")?;
        }
        if let Some(r) = &self.recorder {
            writeln!(
                f,
                "  recorder wrote {} records, dropped {}",
                r.records_written, r.drops
            )?;
        }
        if !self.complete {
            writeln!(
                f,
                "  lost: {} bytes after the last complete record (the unflushed tail: at most one \
                 flush period of flight after t = {:.3} s, and the summary)",
                self.bytes_lost,
                self.span_s.map_or(0.0, |s| s.1)
            )?;
        }
        Ok(())
    }
}

/// A decoded flight file.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightLog {
    /// What the file held.
    pub summary: ReplaySummary,
    /// Every daemon record, in the order written.
    pub records: Vec<Record>,
    /// MCAP log times per topic, ns, in file order.
    pub log_times_ns: BTreeMap<String, Vec<u64>>,
    /// JSON Schemas per topic, as stored.
    pub schemas: BTreeMap<String, (String, Vec<u8>)>,
}

/// One control tick of a flight, gathered from its records.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TickRow {
    /// Tick time, s.
    pub t_s: f64,
    /// Flight phase after the tick (from the phase events), if known.
    pub phase: Option<FlightPhase>,
    /// The estimate.
    pub estimate: Option<StateEstimate>,
    /// The reference.
    pub reference: Option<RefPoint>,
    /// The controller output.
    pub control: Option<ControlOutput>,
    /// SITL truth.
    pub truth: Option<TruthSample>,
    /// Field answer and true clearance at the estimate.
    pub field: Option<(FieldQuery, Option<f64>)>,
    /// Link statistics.
    pub link: Option<LinkStats>,
    /// Battery voltage, V.
    pub battery_v: Option<f64>,
    /// Lateness of the tick, s (paced runs).
    pub jitter_s: Option<f64>,
}

impl TickRow {
    /// The best position known: the truth in the SITL, else the estimate.
    pub fn position_m(&self) -> Option<[f64; 3]> {
        self.truth
            .map(|t| t.position_m)
            .or(self.estimate.map(|e| e.position_m))
    }
}

impl FlightLog {
    /// The records grouped by tick (a new row whenever the stamp changes), with the
    /// phase carried from event to event.
    pub fn ticks(&self) -> Vec<TickRow> {
        let mut ticks = TickAssembler::default();
        let mut rows: Vec<TickRow> = self.records.iter().filter_map(|r| ticks.push(r)).collect();
        rows.extend(ticks.finish());
        rows
    }
}

/// Groups a record stream into [`TickRow`]s as it arrives (a new row whenever the
/// stamp changes, the phase carried from event to event): what [`FlightLog::ticks`]
/// does to a whole file, and what a live consumer does record by record.
#[derive(Debug, Clone, Default)]
pub struct TickAssembler {
    row: Option<TickRow>,
    phase: Option<FlightPhase>,
}

impl TickAssembler {
    /// Takes in `record`; hands back the previous row when `record` starts a new one.
    pub fn push(&mut self, record: &Record) -> Option<TickRow> {
        let t = record_time_s(record);
        let done = match &self.row {
            Some(row) if row.t_s == t => None,
            _ => self.row.replace(TickRow {
                t_s: t,
                phase: self.phase,
                ..TickRow::default()
            }),
        };
        let row = self.row.get_or_insert_with(TickRow::default);
        match record {
            Record::Estimate { estimate, .. } => row.estimate = Some(*estimate),
            Record::Reference { reference, .. } => row.reference = Some(*reference),
            Record::Control { output, .. } => row.control = *output,
            Record::Truth { truth, .. } => row.truth = Some(*truth),
            Record::Field {
                sample,
                clearance_m,
                ..
            } => row.field = Some((*sample, *clearance_m)),
            Record::Link { stats, .. } => row.link = Some(*stats),
            Record::Battery { voltage_v, .. } => row.battery_v = Some(*voltage_v),
            Record::Tick {
                phase: p, jitter_s, ..
            } => {
                row.phase = Some(*p);
                row.jitter_s = *jitter_s;
                self.phase = Some(*p);
            }
            Record::Event { event } => {
                row.phase = Some(event.to);
                self.phase = Some(event.to);
            }
            Record::MocapRaw { .. }
            | Record::MocapUsed { .. }
            | Record::MocapRejected { .. }
            | Record::Console { .. } => {}
        }
        done
    }

    /// The row still being gathered, once the stream has ended.
    pub fn finish(self) -> Option<TickRow> {
        self.row
    }
}

/// Reads `path` and summarizes it (the `groundstation replay` command).
pub fn replay(path: &Path) -> Result<ReplaySummary, RecordError> {
    let buf = std::fs::read(path).map_err(|e| RecordError::io(path, e))?;
    walk_file(&buf, path).map(|(log, _)| log.summary)
}

/// One top-level record: its offset, opcode and body.
type Framed<'a> = (usize, u8, &'a [u8]);

/// Top-level records of `buf` (past the magic) as (offset, opcode, body), up to the
/// first one that does not fit, and the offset where that is.
fn frame(buf: &[u8]) -> (Vec<Framed<'_>>, usize) {
    frame_from(buf, ::mcap::MAGIC.len())
}

/// Records of `buf` from offset `at` on, as [`frame`] gives them.
fn frame_from(buf: &[u8], mut at: usize) -> (Vec<Framed<'_>>, usize) {
    let mut out = Vec::new();
    while at + RECORD_PREFIX_BYTES <= buf.len() {
        let opcode = buf[at];
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&buf[at + 1..at + RECORD_PREFIX_BYTES]);
        let Ok(len) = usize::try_from(u64::from_le_bytes(len_bytes)) else {
            break;
        };
        let body_start = at + RECORD_PREFIX_BYTES;
        let Some(end) = body_start.checked_add(len).filter(|e| *e <= buf.len()) else {
            break;
        };
        out.push((at, opcode, &buf[body_start..end]));
        at = end;
        if opcode == op::FOOTER {
            break;
        }
    }
    (out, at)
}

/// The state of one walk through a file.
struct Walk<'a> {
    path: &'a Path,
    schemas: BTreeMap<u16, (String, Vec<u8>)>,
    channels: BTreeMap<u16, String>,
    log: FlightLog,
    /// A mission's records, per drone name (from its channels' `/<name>/…` prefix).
    by_drone: BTreeMap<String, Vec<Record>>,
}

/// The drone and topic of a channel name: `/estimate` is `(None, Estimate)`,
/// `/cf1/estimate` is `(Some("cf1"), Estimate)`; `None` for names of neither form.
fn split_topic(name: &str) -> Option<(Option<&str>, Topic)> {
    if let Some(topic) = Topic::from_name(name) {
        return Some((None, topic));
    }
    let (drone, rest) = name.strip_prefix('/')?.split_once('/')?;
    let topic = Topic::from_name(&name[drone.len() + 1..]).filter(|t| t.carries_records())?;
    (!drone.is_empty() && !rest.is_empty()).then_some((Some(drone), topic))
}

impl Walk<'_> {
    fn corrupt(&self, offset: usize, reason: impl std::fmt::Display) -> RecordError {
        RecordError::Corrupt {
            path: self.path.to_path_buf(),
            offset: offset as u64,
            reason: reason.to_string(),
        }
    }

    /// Parses one framed record and takes it. Attachments are skipped unparsed: this
    /// recorder writes none, and mcap 0.26's parser slices out of bounds on a short
    /// attachment body (found by fuzzing replay; tests/regressions_fuzz.rs).
    fn parse_and_take(
        &mut self,
        offset: usize,
        opcode: u8,
        body: &[u8],
    ) -> Result<(), RecordError> {
        if opcode == op::ATTACHMENT {
            return Ok(());
        }
        let record = ::mcap::parse_record(opcode, body).map_err(|e| self.corrupt(offset, e))?;
        self.take(offset, record)
    }

    fn take(&mut self, offset: usize, record: McapRecord<'_>) -> Result<(), RecordError> {
        match record {
            McapRecord::Schema { header, data } => {
                self.schemas
                    .insert(header.id, (header.name, data.into_owned()));
            }
            McapRecord::Channel(c) => {
                if let Some(schema) = self.schemas.get(&c.schema_id) {
                    self.log.schemas.insert(c.topic.clone(), schema.clone());
                }
                self.channels.insert(c.id, c.topic);
            }
            McapRecord::Message { header, data } => {
                let Some(topic) = self.channels.get(&header.channel_id).cloned() else {
                    return Err(self.corrupt(
                        offset,
                        format!("message on unknown channel {}", header.channel_id),
                    ));
                };
                if let Some((drone, _)) = split_topic(&topic).filter(|(_, t)| t.carries_records()) {
                    let record = decode_message(&data)
                        .map_err(|e| self.corrupt(offset, format!("message on {topic}: {e}")))?;
                    match drone {
                        None => self.log.records.push(record),
                        Some(name) => self
                            .by_drone
                            .entry(name.to_string())
                            .or_default()
                            .push(record),
                    }
                }
                *self
                    .log
                    .summary
                    .messages_per_topic
                    .entry(topic.clone())
                    .or_insert(0) += 1;
                self.log
                    .log_times_ns
                    .entry(topic)
                    .or_default()
                    .push(header.log_time);
            }
            McapRecord::Chunk { header, data } => {
                let plain =
                    decompress_chunk(&header, &data).map_err(|e| self.corrupt(offset, e))?;
                let (records, end) = frame_from(&plain, 0);
                if end != plain.len() {
                    return Err(self.corrupt(offset, "chunk: a record runs past its end"));
                }
                for (_, opcode, body) in records {
                    self.parse_and_take(offset, opcode, body)?;
                }
                self.log.summary.chunks += 1;
            }
            McapRecord::Metadata(m) => {
                let json = m.metadata.get("json").map(String::as_str).unwrap_or("");
                if m.name == RUN_METADATA_NAME {
                    let meta = serde_json::from_str(json)
                        .map_err(|e| self.corrupt(offset, format!("run metadata: {e}")))?;
                    self.log.summary.metadata = Some(meta);
                } else if m.name == RECORDER_METADATA_NAME {
                    let stats = serde_json::from_str(json)
                        .map_err(|e| self.corrupt(offset, format!("recorder metadata: {e}")))?;
                    self.log.summary.recorder = Some(stats);
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// The records of a chunk, decompressed and checked against the chunk's CRC before any
/// of them is parsed.
fn decompress_chunk(header: &::mcap::records::ChunkHeader, data: &[u8]) -> Result<Vec<u8>, String> {
    use std::io::Read;
    let size =
        usize::try_from(header.uncompressed_size).map_err(|_| "chunk too large".to_string())?;
    if size > MAX_CHUNK_BYTES {
        return Err(format!(
            "chunk claims {size} bytes uncompressed, more than {MAX_CHUNK_BYTES}"
        ));
    }
    let plain = match header.compression.as_str() {
        "" => data.to_vec(),
        "lz4" => {
            let mut out = Vec::with_capacity(size);
            let decoder = lz4::Decoder::new(data).map_err(|e| format!("lz4: {e}"))?;
            decoder
                .take(header.uncompressed_size)
                .read_to_end(&mut out)
                .map_err(|e| format!("lz4: {e}"))?;
            out
        }
        other => return Err(format!("chunk compression {other:?} is not supported")),
    };
    if plain.len() != size {
        return Err(format!(
            "chunk holds {} bytes, its header says {size}",
            plain.len()
        ));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&plain) != header.uncompressed_crc {
        return Err("chunk CRC mismatch".into());
    }
    Ok(plain)
}

/// The record carried under a message's `record` key.
fn decode_message(data: &[u8]) -> Result<Record, serde_json::Error> {
    #[derive(serde::Deserialize)]
    struct Carrier {
        record: Record,
    }
    serde_json::from_slice::<Carrier>(data).map(|c| c.record)
}

/// Reads and decodes `path`, recovering what a cut-off file holds. A mission record
/// (`fly --swarm`) is refused, naming its drones: read one with [`read_drone`] or all
/// with [`read_mission`].
pub fn read_flight(path: &Path) -> Result<FlightLog, RecordError> {
    let buf = std::fs::read(path).map_err(|e| RecordError::io(path, e))?;
    read_flight_bytes(&buf, path)
}

/// Decodes the bytes of a flight record as [`read_flight`] does; `path` only names the
/// file in errors and in the summary.
pub fn read_flight_bytes(buf: &[u8], path: &Path) -> Result<FlightLog, RecordError> {
    let (log, _) = walk_file(buf, path)?;
    if log.is_mission() {
        return Err(mission_error(&log, path, "name one drone (--drone NAME)"));
    }
    Ok(log)
}

/// The flight of drone `name` in the mission record `path`, as a one-drone file would
/// hold it (its run metadata, its records, its channels without the `/<name>` prefix);
/// a one-drone file is read whole when `name` is `None`.
pub fn read_drone(path: &Path, name: Option<&str>) -> Result<FlightLog, RecordError> {
    let buf = std::fs::read(path).map_err(|e| RecordError::io(path, e))?;
    let (log, mut by_drone) = walk_file(&buf, path)?;
    match name {
        None if !log.is_mission() => Ok(log),
        None => Err(mission_error(&log, path, "name one drone (--drone NAME)")),
        Some(name) => {
            let found = log
                .summary
                .metadata
                .as_ref()
                .is_some_and(|m| m.drones.iter().any(|d| d.name == name));
            if !found {
                let reason = format!("it holds no drone {name:?}");
                return Err(if log.is_mission() {
                    mission_error(&log, path, &reason)
                } else {
                    RecordError::Mission {
                        path: path.to_path_buf(),
                        drones: Vec::new(),
                        reason: format!("a one-drone flight: --drone {name:?} names nothing"),
                    }
                });
            }
            let records = by_drone.remove(name).unwrap_or_default();
            Ok(drone_log(&log, records, name))
        }
    }
}

/// Every drone's flight in `path`, in the mission's order, as [`read_drone`] gives each;
/// a one-drone file is one flight named by its scene.
pub fn read_mission(path: &Path) -> Result<Vec<(String, FlightLog)>, RecordError> {
    read_mission_with_metadata(path).map(|(_, flights)| flights)
}

/// Each drone's name and flight, in the mission's order.
pub(super) type Flights = Vec<(String, FlightLog)>;

/// [`read_mission`], with the file's own run metadata (a mission's: its drones in the
/// order of the flights), from one read of the file.
pub(super) fn read_mission_with_metadata(
    path: &Path,
) -> Result<(Option<RunMetadata>, Flights), RecordError> {
    let buf = std::fs::read(path).map_err(|e| RecordError::io(path, e))?;
    let (log, mut by_drone) = walk_file(&buf, path)?;
    let file_meta = log.summary.metadata.clone();
    let Some(meta) = file_meta.as_ref().filter(|m| !m.drones.is_empty()) else {
        let name = file_meta
            .as_ref()
            .map_or(String::new(), |m| m.scene_name.clone());
        return Ok((file_meta, vec![(name, log)]));
    };
    let flights = meta
        .drones
        .iter()
        .map(|d| {
            let records = by_drone.remove(&d.name).unwrap_or_default();
            (d.name.clone(), drone_log(&log, records, &d.name))
        })
        .collect();
    Ok((file_meta, flights))
}

impl FlightLog {
    /// Whether the file is a mission record (drones in its run metadata).
    pub fn is_mission(&self) -> bool {
        self.summary
            .metadata
            .as_ref()
            .is_some_and(|m| !m.drones.is_empty())
    }
}

fn mission_error(log: &FlightLog, path: &Path, reason: &str) -> RecordError {
    RecordError::Mission {
        path: path.to_path_buf(),
        drones: log.summary.metadata.as_ref().map_or(Vec::new(), |m| {
            m.drones.iter().map(|d| d.name.clone()).collect()
        }),
        reason: reason.to_string(),
    }
}

/// Drone `name`'s part of a mission's `log`, given its `records`: its channels under
/// their one-drone names, its run metadata.
fn drone_log(log: &FlightLog, records: Vec<Record>, name: &str) -> FlightLog {
    let own = |topic: &str| -> Option<String> {
        match split_topic(topic) {
            Some((Some(d), t)) if d == name => Some(t.name().to_string()),
            Some((None, t)) if !t.carries_records() => Some(topic.to_string()),
            _ => None,
        }
    };
    let rename = |m: &BTreeMap<String, u64>| -> BTreeMap<String, u64> {
        m.iter()
            .filter_map(|(k, v)| own(k).map(|k| (k, *v)))
            .collect()
    };
    let mut summary = log.summary.clone();
    summary.messages_per_topic = rename(&log.summary.messages_per_topic);
    summary.metadata = log
        .summary
        .metadata
        .as_ref()
        .and_then(|m| m.drones.iter().find(|d| d.name == name))
        .map(|d| d.run.clone());
    summary.records = records.len() as u64;
    summary.span_s = span_of(&records);
    FlightLog {
        summary,
        records,
        log_times_ns: log
            .log_times_ns
            .iter()
            .filter_map(|(k, v)| own(k).map(|k| (k, v.clone())))
            .collect(),
        schemas: log
            .schemas
            .iter()
            .filter_map(|(k, v)| own(k).map(|k| (k, v.clone())))
            .collect(),
    }
}

/// First and last record time.
fn span_of(records: &[Record]) -> Option<(f64, f64)> {
    records.iter().map(record_time_s).fold(None, |acc, t| {
        Some(acc.map_or((t, t), |(a, b): (f64, f64)| (a.min(t), b.max(t))))
    })
}

/// Walks the whole file: the log of its unprefixed channels (every record of a
/// one-drone flight) and a mission's records per drone.
fn walk_file(
    buf: &[u8],
    path: &Path,
) -> Result<(FlightLog, BTreeMap<String, Vec<Record>>), RecordError> {
    if buf.is_empty() {
        return Err(RecordError::Empty {
            path: path.to_path_buf(),
        });
    }
    if !buf.starts_with(::mcap::MAGIC) {
        return Err(RecordError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    let (framed, end) = frame(buf);
    let complete = framed.last().is_some_and(|(_, o, _)| *o == op::FOOTER)
        && buf.len() == end + ::mcap::MAGIC.len()
        && buf[end..].starts_with(::mcap::MAGIC);
    let summary = ReplaySummary {
        path: path.to_path_buf(),
        file_bytes: buf.len() as u64,
        complete,
        bytes_lost: if complete {
            0
        } else {
            (buf.len() - end) as u64
        },
        chunks: 0,
        messages_per_topic: BTreeMap::new(),
        records: 0,
        span_s: None,
        metadata: None,
        recorder: None,
    };
    let log = FlightLog {
        summary,
        records: Vec::new(),
        log_times_ns: BTreeMap::new(),
        schemas: BTreeMap::new(),
    };
    let mut walk = Walk {
        path,
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        log,
        by_drone: BTreeMap::new(),
    };
    for (offset, opcode, body) in framed {
        walk.parse_and_take(offset, opcode, body)?;
    }
    let by_drone = walk.by_drone;
    let mut log = walk.log;
    if log.summary.metadata.is_none() {
        let reason = if log.summary.messages_per_topic.is_empty() && !complete {
            "no run metadata: cut off before its first flush, or not written by groundstation"
        } else {
            "no groundstation.run metadata record"
        };
        return Err(RecordError::Foreign {
            path: path.to_path_buf(),
            reason: reason.into(),
        });
    }
    log.summary.records =
        (log.records.len() + by_drone.values().map(Vec::len).sum::<usize>()) as u64;
    log.summary.span_s = span_of(&log.records).or_else(|| {
        by_drone
            .values()
            .filter_map(|r| span_of(r))
            .reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)))
    });
    if complete {
        check_summary_counts(path, buf, &log)?;
    }
    Ok((log, by_drone))
}

/// In a finished file, the summary's per-channel counts must match what was read.
fn check_summary_counts(path: &Path, buf: &[u8], log: &FlightLog) -> Result<(), RecordError> {
    let corrupt = |reason: String| RecordError::Corrupt {
        path: path.to_path_buf(),
        offset: 0,
        reason,
    };
    let summary = ::mcap::Summary::read(buf).map_err(|e| corrupt(format!("summary: {e}")))?;
    let Some(stats) = summary.and_then(|s| {
        let topics: BTreeMap<u16, String> = s
            .channels
            .iter()
            .map(|(id, c)| (*id, c.topic.clone()))
            .collect();
        s.stats.map(|st| (st, topics))
    }) else {
        return Ok(());
    };
    let (stats, topics) = stats;
    for (id, n) in &stats.channel_message_counts {
        let topic = topics.get(id).cloned().unwrap_or_default();
        let read = log
            .summary
            .messages_per_topic
            .get(&topic)
            .copied()
            .unwrap_or(0);
        if read != *n {
            return Err(corrupt(format!(
                "summary counts {n} messages on {topic}, the data holds {read}"
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn framing_stops_at_a_record_that_runs_past_the_end() {
        let mut buf = ::mcap::MAGIC.to_vec();
        buf.push(op::HEADER);
        buf.extend_from_slice(&3u64.to_le_bytes());
        buf.extend_from_slice(b"abc");
        let whole = buf.len();
        buf.push(op::CHUNK);
        buf.extend_from_slice(&100u64.to_le_bytes());
        buf.extend_from_slice(&[0; 10]);
        let (records, end) = frame(&buf);
        assert_eq!(records.len(), 1);
        assert_eq!(records[0].2, b"abc");
        assert_eq!(end, whole);
    }

    #[test]
    fn framing_survives_absurd_lengths() {
        let mut buf = ::mcap::MAGIC.to_vec();
        buf.push(op::CHUNK);
        buf.extend_from_slice(&u64::MAX.to_le_bytes());
        let (records, end) = frame(&buf);
        assert!(records.is_empty());
        assert_eq!(end, ::mcap::MAGIC.len());
    }
}
