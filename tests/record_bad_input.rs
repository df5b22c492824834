//! Bad input to replay and report must end in one error line that names the file:
//! a missing file, an empty one, a file that is not MCAP, an MCAP file groundstation
//! did not write, and a flight file damaged inside (a chunk whose bytes were changed
//! must fail its CRC, not decode into wrong records).

use std::collections::BTreeMap;
use std::path::Path;

use groundstation::control::FlightPhase;
use groundstation::daemon::Record;
use groundstation::record::{read_flight, replay, report, RecordError, Recorder, RunMetadata};

fn one_line_naming(err: &RecordError, path: &Path) -> String {
    let text = err.to_string();
    assert!(!text.contains('\n'), "not one line: {text:?}");
    assert!(
        text.contains(&path.display().to_string()),
        "does not name {}: {text}",
        path.display()
    );
    text
}

fn fails_everywhere(path: &Path) -> RecordError {
    let out = path.with_extension("report");
    let r = report(path, &out).expect_err("report refuses");
    one_line_naming(&r, path);
    let e = replay(path).expect_err("replay refuses");
    one_line_naming(&e, path);
    e
}

#[test]
fn missing_file_is_an_io_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("nothing.mcap");
    assert!(matches!(fails_everywhere(&path), RecordError::Io { .. }));
}

#[test]
fn empty_file_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("empty.mcap");
    std::fs::write(&path, b"").expect("writes");
    assert!(matches!(fails_everywhere(&path), RecordError::Empty { .. }));
}

#[test]
fn text_file_is_not_mcap() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("notes.mcap");
    std::fs::write(&path, "name = \"case1\"\n[arena]\n").expect("writes");
    assert!(matches!(
        fails_everywhere(&path),
        RecordError::NotMcap { .. }
    ));
}

#[test]
fn foreign_mcap_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("foreign.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&path).expect("creates"));
        let mut w = mcap::Writer::new(file).expect("writer");
        let channel = w
            .add_channel(0, "/chatter", "json", &BTreeMap::new())
            .expect("channel");
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 1,
            log_time: 5,
            publish_time: 5,
        };
        w.write_to_known_channel(&header, br#"{"data":"hello"}"#)
            .expect("message");
        w.finish().expect("finish");
    }
    assert!(matches!(
        fails_everywhere(&path),
        RecordError::Foreign { .. }
    ));
}

#[test]
fn damaged_chunk_is_corruption_not_data() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("damaged.mcap");
    let handle = Recorder::start(&path, RunMetadata::new("damaged")).expect("starts");
    for k in 0..2000 {
        let t_s = f64::from(k) * 0.01;
        handle.push(Record::Tick {
            t_s,
            phase: FlightPhase::Following,
            jitter_s: None,
            compute_s: 1e-4,
            compute_cpu_s: None,
        });
    }
    handle.finish().expect("finishes");
    assert_eq!(read_flight(&path).expect("intact").records.len(), 2000);
    let mut bytes = std::fs::read(&path).expect("reads");
    // Flip bytes in the middle of the largest chunk (the records').
    let summary = mcap::Summary::read(&bytes)
        .expect("summary")
        .expect("present");
    let chunk = summary
        .chunk_indexes
        .iter()
        .max_by_key(|c| c.chunk_length)
        .expect("a chunk");
    let mid = usize::try_from(chunk.chunk_start_offset + chunk.chunk_length / 2).expect("fits");
    for b in &mut bytes[mid..mid + 16] {
        *b ^= 0x5A;
    }
    std::fs::write(&path, &bytes).expect("writes");
    assert!(matches!(
        fails_everywhere(&path),
        RecordError::Corrupt { .. }
    ));
}
