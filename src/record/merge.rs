//! One mission record from its stations' records (`groundstation merge`): a mission
//! shared by several ground stations (`fly --swarm F --station NAME`) leaves one record
//! per station, each with its own drones' channels; joined, they are the mission's one
//! record with every drone's channels, which `report` and `replay --rrd --drone` read
//! like any other.
//!
//! Takes the station records (complete or cut short); hands on one mission record whose
//! run metadata is the first's, with every record's drones in the order given, and each
//! drone's records as its station wrote them. Nothing is re-timed: each drone keeps its
//! own run metadata, its station's wall-clock start among it, and its records their
//! flight-clock times; lock-step stations share one flight clock (they agree on its
//! start when they meet), paced stations each start their own, and the merged file's
//! start is the earliest. Records of another scene, a drone named twice, and one-drone
//! flight records are refused, naming the file.

use std::path::{Path, PathBuf};

use super::replay::read_mission_with_metadata;
use super::{RecordError, Recorder, RunMetadata};

/// What [`merge_missions`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct MergeSummary {
    /// The mission record written.
    pub out: PathBuf,
    /// Its drones, in channel order.
    pub drones: Vec<String>,
    /// Records written.
    pub records: u64,
    /// Station records read.
    pub inputs: usize,
}

impl std::fmt::Display for MergeSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: {} drones ({}) from {} records, {} records written",
            self.out.display(),
            self.drones.len(),
            self.drones.join(", "),
            self.inputs,
            self.records
        )
    }
}

/// Joins the mission records `inputs` into one at `out`.
pub fn merge_missions(inputs: &[PathBuf], out: &Path) -> Result<MergeSummary, RecordError> {
    let refuse = |path: &Path, reason: String| RecordError::Merge {
        path: path.to_path_buf(),
        reason,
    };
    let Some(first) = inputs.first() else {
        return Err(refuse(out, "no station record given".into()));
    };
    let mut merged: Option<RunMetadata> = None;
    let mut flights = Vec::new();
    let mut owner: Vec<(String, PathBuf)> = Vec::new();
    for path in inputs {
        if path == out {
            return Err(refuse(path, "it is also the output".into()));
        }
        let (meta, logs) = read_mission_with_metadata(path)?;
        let meta = meta.filter(|m| !m.drones.is_empty()).ok_or_else(|| {
            refuse(
                path,
                "not a mission record (no drones in its run metadata)".into(),
            )
        })?;
        if let Some(m) = &merged {
            if m.scene_name != meta.scene_name {
                return Err(refuse(
                    path,
                    format!(
                        "a flight in {:?}, {} is in {:?}",
                        meta.scene_name,
                        first.display(),
                        m.scene_name
                    ),
                ));
            }
        }
        for d in &meta.drones {
            if let Some((_, other)) = owner.iter().find(|(n, _)| *n == d.name) {
                return Err(refuse(
                    path,
                    format!("drone {:?} is also in {}", d.name, other.display()),
                ));
            }
            owner.push((d.name.clone(), path.clone()));
        }
        // The flights come in the order of the metadata's drones.
        for (d, (_, log)) in meta.drones.iter().zip(logs) {
            flights.push((d.clone(), log.records));
        }
        let m = merged.get_or_insert_with(|| RunMetadata {
            drones: Vec::new(),
            ..meta.clone()
        });
        m.start_unix_ns = m.start_unix_ns.min(meta.start_unix_ns);
    }
    let mut meta = merged.ok_or_else(|| refuse(first, "nothing read".into()))?;
    meta.command_line = std::env::args().collect();
    let (drones, records): (Vec<_>, Vec<_>) = flights.into_iter().unzip();
    let names = drones.iter().map(|d| d.name.clone()).collect();
    meta.drones = drones;
    let recorder = Recorder::start(out, meta)?;
    let sink = recorder.sink();
    for (i, records) in records.into_iter().enumerate() {
        let sink = sink.for_drone(i);
        for r in records {
            sink.push_waiting(r);
        }
    }
    drop(sink);
    let stats = recorder.finish()?;
    Ok(MergeSummary {
        out: out.to_path_buf(),
        drones: names,
        records: stats.records_written,
        inputs: inputs.len(),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;
    use crate::control::StateEstimate;
    use crate::record::Record;
    use crate::record::{read_mission, replay, MissionDrone};

    /// A mission record at `path` of `drones`, each with three estimates.
    fn station_record(path: &Path, scene: &str, drones: &[&str], start_unix_ns: u64) {
        let mut meta = RunMetadata::new(scene);
        meta.start_unix_ns = start_unix_ns;
        meta.drones = drones
            .iter()
            .map(|n| MissionDrone {
                name: (*n).to_string(),
                run: RunMetadata::new(scene),
            })
            .collect();
        let recorder = Recorder::start(path, meta).unwrap();
        for (i, name) in drones.iter().enumerate() {
            let sink = recorder.sink().for_drone(i);
            for k in 0..3 {
                let x = name.len() as f64 + f64::from(k);
                sink.push_waiting(Record::Estimate {
                    t_s: 0.01 * f64::from(k),
                    estimate: StateEstimate {
                        t_s: 0.01 * f64::from(k),
                        position_m: [x, -x, 1.0],
                        velocity_m_s: [0.0; 3],
                        quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                    },
                });
            }
        }
        recorder.finish().unwrap();
    }

    #[test]
    fn two_station_records_merge_into_one_mission_with_every_drones_records() {
        let dir = tempfile::tempdir().unwrap();
        let (east, west) = (dir.path().join("east.mcap"), dir.path().join("west.mcap"));
        station_record(&east, "case1", &["cf1", "cf3"], 2_000);
        station_record(&west, "case1", &["cf22"], 1_000);
        let out = dir.path().join("mission.mcap");
        let summary = merge_missions(&[east.clone(), west.clone()], &out).unwrap();
        assert_eq!(summary.drones, ["cf1", "cf3", "cf22"]);
        assert_eq!(summary.records, 9);
        let merged = read_mission(&out).unwrap();
        let mut originals = read_mission(&east).unwrap();
        originals.extend(read_mission(&west).unwrap());
        assert_eq!(merged.len(), 3);
        for ((name, log), (orig_name, orig)) in merged.iter().zip(&originals) {
            assert_eq!(name, orig_name);
            assert_eq!(log.records, orig.records, "{name}");
        }
        let meta = replay(&out).unwrap().metadata.unwrap();
        assert_eq!(meta.start_unix_ns, 1_000, "the earliest station's start");
    }

    #[test]
    fn records_that_are_not_one_missions_stations_are_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = |n: &str| dir.path().join(n);
        station_record(&path("a.mcap"), "case1", &["cf1"], 0);
        station_record(&path("b.mcap"), "case1", &["cf1"], 0);
        station_record(&path("c.mcap"), "case2", &["cf2"], 0);
        let out = path("out.mcap");
        let err = |inputs: &[&str]| {
            let inputs: Vec<PathBuf> = inputs.iter().map(|n| path(n)).collect();
            merge_missions(&inputs, &out).unwrap_err().to_string()
        };
        let e = err(&["a.mcap", "b.mcap"]);
        assert!(
            e.contains("b.mcap") && e.contains("\"cf1\" is also in"),
            "{e}"
        );
        let e = err(&["a.mcap", "c.mcap"]);
        assert!(e.contains("c.mcap") && e.contains("case2"), "{e}");
        let e = err(&["a.mcap", "out.mcap"]);
        assert!(e.contains("also the output"), "{e}");
        // A one-drone flight record.
        let recorder = Recorder::start(&path("one.mcap"), RunMetadata::new("case1")).unwrap();
        recorder.finish().unwrap();
        let e = err(&["a.mcap", "one.mcap"]);
        assert!(
            e.contains("one.mcap") && e.contains("not a mission record"),
            "{e}"
        );
    }
}
