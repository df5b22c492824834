//! A flight file must survive the process that writes it being killed: SIGKILL gives
//! the recorder no chance to write its summary, so the file ends mid-chunk, and replay
//! must still return every record of every chunk the recorder had flushed before the
//! kill, and say how many bytes after them were lost.
//!
//! The writer is a real child process: this test binary run again on the ignored
//! `child_writes_records_until_killed`, which records continuously and prints the
//! recorder's count of flushed records each time it grows.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use groundstation::control::FlightPhase;
use groundstation::daemon::Record;
use groundstation::record::{read_flight, replay, Recorder, RecorderOptions, RunMetadata};

/// Environment variable naming the child's output file.
const CHILD_PATH_ENV: &str = "GROUNDSTATION_RECORD_CHILD_PATH";
/// Flushes the parent waits to see before killing the child.
const FLUSHES_BEFORE_KILL: usize = 4;

#[test]
#[ignore = "the child process of recovers_flushed_chunks_after_sigkill"]
fn child_writes_records_until_killed() {
    let path = std::env::var(CHILD_PATH_ENV).expect("run by the parent test");
    let options = RecorderOptions {
        flush_period_s: 0.2,
        ..RecorderOptions::default()
    };
    let handle =
        Recorder::start_with(path.as_ref(), RunMetadata::new("kill"), &options).expect("starts");
    let mut reported = 0;
    let started = std::time::Instant::now();
    for k in 0u64.. {
        let t_s = k as f64 * 0.01;
        handle.push(Record::Tick {
            t_s,
            phase: FlightPhase::Following,
            jitter_s: Some(1e-5),
            compute_s: 1e-4,
            compute_cpu_s: None,
        });
        handle.push(Record::Battery {
            t_s,
            voltage_v: 4.0 - 1e-5 * k as f64,
        });
        let flushed = handle.flushed_records();
        if flushed > reported {
            reported = flushed;
            println!("flushed {flushed}");
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
        // A parent that died must not leave this running.
        assert!(started.elapsed().as_secs() < 60, "never killed");
    }
}

/// The child test's full name in this binary (`record_recovery::child_…`): the module
/// path without the crate's own name.
fn child_test_name() -> String {
    let module = module_path!().split_once("::").map_or("", |(_, m)| m);
    format!("{module}::child_writes_records_until_killed")
}

#[test]
fn recovers_flushed_chunks_after_sigkill() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("killed.mcap");
    let exe = std::env::current_exe().expect("test binary");
    let mut child = Command::new(exe)
        .args([
            "--ignored",
            "--exact",
            &child_test_name(),
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD_PATH_ENV, &path)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("child starts");
    let stdout = child.stdout.take().expect("piped");
    let mut flushed = Vec::new();
    for line in BufReader::new(stdout).lines() {
        let line = line.expect("child output");
        if let Some(n) = line.strip_prefix("flushed ") {
            flushed.push(n.parse::<u64>().expect("a count"));
            if flushed.len() >= FLUSHES_BEFORE_KILL {
                break;
            }
        }
    }
    // Child::kill sends SIGKILL on Unix.
    child.kill().expect("kill");
    let status = child.wait().expect("reaped");
    assert!(!status.success());
    assert_eq!(
        flushed.len(),
        FLUSHES_BEFORE_KILL,
        "the child stopped early"
    );
    let flushed_before_kill = *flushed.last().expect("counts");

    let log = read_flight(&path).expect("a killed file is recoverable");
    assert!(
        !log.summary.complete,
        "a SIGKILLed recorder cannot have finished its file"
    );
    assert!(log.summary.recorder.is_none());
    assert!(
        log.records.len() as u64 >= flushed_before_kill,
        "recovered {} records, {flushed_before_kill} were flushed before the kill",
        log.records.len()
    );
    // What came back is the stream as written: alternating ticks and battery records
    // with consecutive stamps, from the first.
    for (k, pair) in log.records.chunks(2).enumerate() {
        let t = k as f64 * 0.01;
        assert!(
            matches!(pair[0], Record::Tick { t_s, .. } if t_s == t),
            "record {}",
            2 * k
        );
        if let Some(b) = pair.get(1) {
            assert!(
                matches!(b, Record::Battery { t_s, .. } if *t_s == t),
                "record {}",
                2 * k + 1
            );
        }
    }
    let summary = replay(&path).expect("replays");
    let text = summary.to_string();
    assert!(
        text.contains("TRUNCATED") && text.contains("lost"),
        "{text}"
    );
}
