//! A SITL flight recorded to MCAP must read back as exactly the stream the daemon
//! produced: the same records, in the same order, the same count on every channel, no
//! drops; every channel's schema is a JSON Schema naming itself; log times never run
//! backwards on a channel (each channel is written in flight-clock order); and the
//! report computed from the file alone agrees with the daemon's own end-of-flight
//! summary. A flight with a mocap blackout shows its failsafes, with their reasons, in
//! the log and in the report.

use crate::flight_support;
use crate::record_support;

use std::time::SystemTime;

use flight_support::{faulty_plan, Room};
use groundstation::control::{EventCause, ReferenceMode};
use groundstation::daemon::Record;
use groundstation::record::{default_log_path, read_flight, replay, report, RunMetadata, Topic};
use record_support::{record_flight, square_scene};

fn metadata(scene: &groundstation::scene::Scene, seed: u64) -> RunMetadata {
    let mut meta = RunMetadata::new("square").with_scene(scene);
    meta.seed = seed;
    meta.command_line = vec![
        "groundstation".into(),
        "fly".into(),
        "--scene".into(),
        "square".into(),
    ];
    meta.controller_gains = serde_json::json!({ "note": "defaults" });
    meta
}

/// The report computed from the file alone must agree with the daemon's summary.
fn check_report(
    path: &std::path::Path,
    out: &std::path::Path,
    s: &groundstation::daemon::FlightSummary,
) {
    let rep = report(path, out).expect("reports");
    assert!(
        (rep.duration_s - s.duration_s).abs() < 1e-9,
        "{} vs {}",
        rep.duration_s,
        s.duration_s
    );
    let goal_error = rep.goal_error_m.expect("goal error");
    assert!(
        (goal_error - s.goal_error_m).abs() < 1e-9,
        "{goal_error} vs {}",
        s.goal_error_m
    );
    let rms = rep.tracking_rms_m.expect("tracking RMS");
    assert!(
        (rms - s.tracking_rms_m).abs() < 1e-9,
        "{rms} vs {}",
        s.tracking_rms_m
    );
    let clearance = rep.min_clearance_m.expect("clearance");
    assert!(
        (clearance - s.min_clearance_m).abs() < 1e-6,
        "{clearance} vs {}",
        s.min_clearance_m
    );
    assert_eq!(rep.drops, Some(0));
    assert!(rep.failsafes.is_empty());
    assert_eq!(rep.plots.len(), 3);
    for plot in &rep.plots {
        let bytes = std::fs::read(plot).expect("plot written");
        assert!(bytes.starts_with(b"\x89PNG"), "{}", plot.display());
    }
    let printed = rep.to_string();
    for figure in [
        "duration",
        "goal error",
        "min clearance",
        "tracking RMS",
        "jitter",
        "drops",
        "failsafes",
    ] {
        assert!(
            printed.contains(figure),
            "report lacks {figure}:\n{printed}"
        );
    }
}

#[test]
fn sitl_flight_reads_back_exactly_as_flown() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = square_scene(dir.path());
    let room = Room::empty();
    let plan = faulty_plan(&room, [-1.0, -1.0], ReferenceMode::Trajectory, 7);
    let path = default_log_path(&dir.path().join("logs"), "square", SystemTime::now());
    let flight = record_flight(&plan, &room, &room, metadata(&scene, 7), &path, None);
    assert!(flight.summary.reached_goal, "{}", flight.summary);
    assert_eq!(flight.stats.drops, 0);
    assert_eq!(flight.stats.records_written, flight.produced.len() as u64);

    let log = read_flight(&path).expect("reads back");
    assert!(log.summary.complete);
    assert_eq!(log.summary.bytes_lost, 0);
    assert!(log.summary.chunks >= 1);
    assert_eq!(
        log.records, flight.produced,
        "decoded records differ from those flown"
    );
    let read_counts: std::collections::BTreeMap<String, u64> = log
        .summary
        .messages_per_topic
        .iter()
        .filter(|(t, _)| Topic::from_name(t).is_some_and(Topic::carries_records))
        .map(|(t, n)| (t.clone(), *n))
        .collect();
    assert_eq!(read_counts, flight.produced_per_topic());
    assert_eq!(read_counts, flight.stats.messages_per_topic);
    assert_eq!(log.summary.records_missing(), Some(0));
    // The drone's console is in the record, its boot lines first, as the summary has them.
    let console: Vec<&str> = log
        .records
        .iter()
        .filter_map(|r| match r {
            groundstation::record::Record::Console { line, .. } => Some(line.as_str()),
            _ => None,
        })
        .collect();
    assert!(
        console.iter().any(|l| l.contains("is up and running")),
        "{console:?}"
    );
    assert_eq!(console.len() as u64, flight.summary.console_lines);
    let meta = log.summary.metadata.as_ref().expect("run metadata");
    assert_eq!(meta.seed, 7);
    assert_eq!(meta.scene_sha256.as_deref(), Some(scene.sha256.as_str()));

    for (topic, (schema_name, data)) in &log.schemas {
        let schema: serde_json::Value =
            serde_json::from_slice(data).expect("schema parses as JSON");
        assert_eq!(schema["type"], "object", "{topic}");
        assert_eq!(schema["title"], schema_name.as_str(), "{topic}");
        let expected = Topic::from_name(topic)
            .expect("a known topic")
            .schema_name();
        assert_eq!(schema_name, expected, "{topic}");
    }
    assert_eq!(log.schemas.len(), Topic::ALL.len());
    for (topic, times) in &log.log_times_ns {
        assert!(
            times.windows(2).all(|w| w[0] <= w[1]),
            "log times run backwards on {topic}"
        );
    }

    let summary = replay(&path).expect("replays");
    assert_eq!(summary, log.summary);
    let text = summary.to_string();
    assert!(
        text.contains("complete") && text.contains("/control"),
        "{text}"
    );

    check_report(&path, &dir.path().join("report"), &flight.summary);
}

#[test]
fn mocap_blackout_failsafes_appear_with_reasons() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = square_scene(dir.path());
    let room = Room::empty();
    let plan = faulty_plan(&room, [-1.0, -1.0], ReferenceMode::Trajectory, 3);
    let path = dir.path().join("blackout.mcap");
    // Every pose vanishes from 6 s on: the pilot must hold, then land in place.
    let flight = record_flight(&plan, &room, &room, metadata(&scene, 3), &path, Some(6.0));
    assert!(
        !flight.summary.failsafes.is_empty(),
        "the blackout fired no failsafe:\n{}",
        flight.summary
    );

    let log = read_flight(&path).expect("reads back");
    let logged: Vec<String> = log
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Event { event } => match &event.cause {
                EventCause::Failsafe(reason) => Some(reason.to_string()),
                _ => None,
            },
            _ => None,
        })
        .collect();
    assert_eq!(logged, flight.summary.failsafes);
    assert!(logged.iter().any(|r| r.contains("mocap")), "{logged:?}");

    let rep = report(&path, &dir.path().join("report")).expect("reports");
    assert_eq!(rep.failsafes.len(), flight.summary.failsafes.len());
    for (line, reason) in rep.failsafes.iter().zip(&flight.summary.failsafes) {
        assert!(line.ends_with(reason.as_str()), "{line} / {reason}");
    }
    assert!(rep.to_string().contains("failsafe "), "{rep}");
}

#[cfg(feature = "rerun")]
#[test]
fn recording_converts_to_an_rrd_that_rerun_decodes() {
    use groundstation::record::rrd::{convert, verify_rrd};
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = square_scene(dir.path());
    let room = Room::empty();
    let plan = faulty_plan(&room, [-1.0, 0.5], ReferenceMode::Reactive, 11);
    let path = dir.path().join("flight.mcap");
    let flight = record_flight(&plan, &room, &room, metadata(&scene, 11), &path, None);
    let rrd = dir.path().join("flight.rrd");
    let written = convert(&path, &rrd, None).expect("converts");
    let ticks = flight
        .produced
        .iter()
        .filter(|r| matches!(r, Record::Control { .. }))
        .count();
    assert_eq!(written.ticks, ticks);
    let check = verify_rrd(&rrd).expect("rerun decodes it");
    // The recording and its blueprint announce themselves; every tick logs at least a
    // pose and a thrust sample (rerun batches rows into fewer chunks).
    assert!(check.stores >= 2, "{check:?}");
    assert!(check.data_messages >= 1, "{check:?}");
    assert!(check.data_rows >= 2 * ticks, "{check:?} for {ticks} ticks");
}
