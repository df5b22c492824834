//! What the fuzz targets (`fuzz/`) rely on and what they found. The seed corpus under
//! `fuzz/corpus/<target>/` is real input made by the project's own encoders, planner and
//! recorder; a seed its parser rejects (after a format change) would leave the fuzzer
//! mutating garbage, so the suite checks every seed still loads. Every crash, hang or
//! unbounded allocation a fuzz run finds gets a test here that replays its input.
//!
//! The seeds are written by the ignored test `writes_the_fuzz_seed_corpus`:
//! `cargo test --test main regressions_fuzz:: -- --ignored` (it needs a built binary for the
//! flight record, which `cargo test` provides).

use std::path::{Path, PathBuf};

use groundstation::field::Field;
use groundstation::link::crtp::{
    param_write, ExtPose, ExtPosition, Packet, ParamToc, ParamValue, Setpoint,
};
use groundstation::mocap::natnet::{
    encode_frame, parse_frame, NatNetMarkerSet, NatNetRigidBody, NatNetVersion,
};
use groundstation::mocap::vicon::{encode_datagram, parse_datagram, ViconObject};
use groundstation::model::NeuralModel;
use groundstation::record::read_flight_bytes;
use groundstation::scene::Scene;

fn corpus(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(target)
}

/// The seeds of `target`, with their bytes; at least one.
fn seeds(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out: Vec<_> = std::fs::read_dir(corpus(target))
        .unwrap_or_else(|e| panic!("{target}: {e}"))
        .map(|e| {
            let path = e.expect("entry").path();
            let bytes = std::fs::read(&path).expect("reads a seed");
            (path, bytes)
        })
        .collect();
    out.sort();
    assert!(!out.is_empty(), "{target} has no seeds");
    out
}

/// The packets of a `crtp_packet` input: one length byte, then that many bytes.
fn split_packets(mut bytes: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    while let Some((&len, tail)) = bytes.split_first() {
        let len = usize::from(len).min(tail.len());
        let (packet, tail) = tail.split_at(len);
        out.push(packet);
        bytes = tail;
    }
    out
}

/// The `natnet_frame` seeds, named by their layout version: one rigid body (4.1), and
/// a marker set with a tracked and an untracked body (4.1 and 3.0).
fn natnet_seeds() -> Vec<(&'static str, NatNetVersion, Vec<u8>)> {
    let v41 = NatNetVersion { major: 4, minor: 1 };
    let v30 = NatNetVersion { major: 3, minor: 0 };
    let body = |id, quat_xyzw, tracking_valid| NatNetRigidBody {
        id,
        position_m: if tracking_valid {
            [0.5, 1.0, 0.25]
        } else {
            [0.0; 3]
        },
        quat_xyzw,
        mean_error_m: 0.0,
        tracking_valid,
    };
    let one = [body(1, [0.0, 0.0, 0.0, 1.0], true)];
    let two = [
        body(1, [0.0, 0.5, 0.0, 0.75], true),
        body(2, [0.0; 4], false),
    ];
    let sets = [NatNetMarkerSet {
        name: "cf1".into(),
        markers: vec![[0.5, 1.0, 0.25], [0.5, 1.0, 0.5]],
    }];
    let frame = |v, n, sets: &[NatNetMarkerSet], bodies: &[NatNetRigidBody]| {
        encode_frame(v, n, sets, bodies, 0.5).expect("a seed fits")
    };
    vec![
        ("v41-one-body", v41, frame(v41, 41, &[], &one)),
        ("v41-marker-set-two-bodies", v41, frame(v41, 7, &sets, &two)),
        ("v30-marker-set-two-bodies", v30, frame(v30, 7, &sets, &two)),
    ]
}

#[test]
fn the_committed_natnet_seeds_are_the_encoders_frames_and_parse_as_their_version() {
    let (definitions, committed): (Vec<_>, Vec<_>) = seeds("natnet_frame")
        .into_iter()
        .partition(|(p, _)| p.to_string_lossy().ends_with("-model-definitions"));
    // The model-definition seeds are laid out by hand as Motive sends them (marker names,
    // a marker set, a skeleton or a force plate beside the rigid body).
    assert_eq!(definitions.len(), 2, "{definitions:?}");
    for (path, seed) in &definitions {
        let name = path.file_name().expect("name").to_string_lossy();
        let version = if name.starts_with("v41") {
            NatNetVersion { major: 4, minor: 1 }
        } else {
            NatNetVersion { major: 3, minor: 0 }
        };
        let bodies = groundstation::mocap::natnet::parse_model_definitions(seed, version)
            .unwrap_or_else(|e| panic!("{path:?}: {e}"));
        let found: Vec<_> = bodies.iter().map(|b| (b.name.as_str(), b.id)).collect();
        assert_eq!(found, [("cf1", 3)], "{path:?}");
    }
    let made = natnet_seeds();
    assert_eq!(committed.len(), made.len());
    for (name, version, bytes) in made {
        let (path, seed) = committed
            .iter()
            .find(|(p, _)| p.file_name().is_some_and(|f| f == name))
            .unwrap_or_else(|| panic!("no seed {name}"));
        assert_eq!(
            seed, &bytes,
            "{path:?}: rewrite the seeds (see the module docs)"
        );
        let frame = parse_frame(seed, version).unwrap_or_else(|e| panic!("{path:?}: {e}"));
        assert!(frame.rigid_body(1).is_some(), "{path:?}");
    }
}

#[test]
fn every_committed_fuzz_seed_loads_with_its_parser() {
    for (path, bytes) in seeds("vicon_datagram") {
        let d = parse_datagram(&bytes).unwrap_or_else(|e| panic!("{path:?}: {e}"));
        assert!(!d.objects.is_empty(), "{path:?} holds no object");
    }
    for (path, bytes) in seeds("crtp_packet") {
        let packets = split_packets(&bytes);
        assert!(packets.len() > 1, "{path:?}");
        for p in packets {
            Packet::decode(p).unwrap_or_else(|e| panic!("{path:?}: {p:?}: {e}"));
        }
    }
    for (path, bytes) in seeds("scene_toml") {
        let text = String::from_utf8(bytes).expect("utf-8");
        Scene::from_toml_str(&text, &path.display().to_string()).unwrap_or_else(|e| panic!("{e}"));
    }
    for (path, bytes) in seeds("field_file") {
        Field::from_bytes(&bytes, &path.display().to_string()).unwrap_or_else(|e| panic!("{e}"));
    }
    for (path, bytes) in seeds("model_file") {
        NeuralModel::from_bytes(&bytes, &path).unwrap_or_else(|e| panic!("{e}"));
    }
    for (path, bytes) in seeds("mcap_replay") {
        let log = read_flight_bytes(&bytes, &path).unwrap_or_else(|e| panic!("{e}"));
        assert!(log.summary.complete, "{path:?} is cut off");
        assert!(!log.records.is_empty(), "{path:?} holds no records");
    }
}

/// The seeds of the mocap targets (`vicon_datagram`, `natnet_frame`): target, name,
/// bytes.
fn mocap_seeds() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    let cf = |name: &str, x: f64| ViconObject {
        name: name.to_string(),
        translation_mm: [x, -250.0, 1000.0],
        rotation_rad: [0.01, -0.02, 1.2],
    };
    let mut out = vec![
        (
            "vicon_datagram",
            "one-object",
            encode_datagram(41, &[cf("cf1", 500.0)]),
        ),
        (
            "vicon_datagram",
            "two-objects",
            encode_datagram(7, &[cf("cf1", 500.0), cf("wand", -1200.0)]),
        ),
    ];
    for (name, _, bytes) in natnet_seeds() {
        out.push(("natnet_frame", name, bytes));
    }
    out
}

/// The length-prefixed concatenation of `packets` (the `crtp_packet` input format).
fn join_packets(packets: &[Packet]) -> Vec<u8> {
    let mut out = Vec::new();
    for p in packets {
        let bytes = p.to_bytes();
        out.push(u8::try_from(bytes.len()).expect("a CRTP packet is short"));
        out.extend_from_slice(&bytes);
    }
    out
}

#[test]
#[ignore = "writes the seed corpus into fuzz/corpus; run by hand after a format change"]
fn writes_the_fuzz_seed_corpus() {
    let write = |target: &str, name: &str, bytes: &[u8]| {
        std::fs::create_dir_all(corpus(target)).expect("corpus dir");
        std::fs::write(corpus(target).join(name), bytes).expect("writes a seed");
    };
    for (target, name, bytes) in mocap_seeds() {
        write(target, name, &bytes);
    }

    let setpoints = [
        Setpoint::rate_thrust_from_body_rates([0.1, -0.2, 0.05], 30_000),
        Setpoint::AttitudeThrust {
            roll_deg: 2.0,
            pitch_deg: -1.0,
            yaw_rate_deg_s: 0.0,
            thrust: 35_000,
        },
        Setpoint::LegacyRpyt {
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.0,
            thrust: 0,
        },
        Setpoint::NotifyStop { remain_valid_ms: 0 },
        Setpoint::Stop,
    ];
    let mut flight: Vec<Packet> = setpoints.iter().map(Setpoint::encode).collect();
    flight.push(
        ExtPose {
            pos_in_world_m: [0.5, -0.25, 1.0],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        }
        .encode(),
    );
    flight.push(
        ExtPosition {
            pos_in_world_m: [0.5, -0.25, 1.0],
        }
        .encode(),
    );
    write("crtp_packet", "setpoints-and-poses", &join_packets(&flight));
    let params = [
        ParamToc::GetInfo.encode().expect("encodes"),
        ParamToc::GetItem { id: 3 }.encode().expect("encodes"),
        param_write(3, ParamValue::U8(1)),
        param_write(9, ParamValue::F32(0.5)),
        Packet::null(),
    ];
    write("crtp_packet", "params", &join_packets(&params));

    let scene_path = corpus("scene_toml").join("polygon.toml");
    let scene = Scene::load(&scene_path).expect("the polygon seed loads");
    let field = groundstation::plan::plan(&scene, &Default::default()).expect("plans");
    let dir = tempfile::tempdir().expect("tempdir");
    let field_path = dir.path().join("tiny.field");
    field.save(&field_path).expect("saves");
    write(
        "field_file",
        "tiny.field",
        &std::fs::read(&field_path).expect("reads"),
    );

    // A flight record of the same room, flown lock-step by the binary.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args([
            "fly",
            "--scene",
            scene_path.to_str().expect("utf-8"),
            "--fast",
        ])
        .current_dir(dir.path())
        .output()
        .expect("binary runs");
    // The coarse seed mesh may keep the flight from the goal (exit 1); its record is a
    // real one either way, failsafe events included.
    assert!(matches!(out.status.code(), Some(0 | 1)), "{out:?}");
    let log = crate::cli_support::flight_records(dir.path())
        .into_iter()
        .next()
        .expect("a record");
    // Its first records, written again by the recorder: a complete record small enough
    // for the fuzzer to mutate quickly.
    let flown = groundstation::record::read_flight(&log).expect("the record reads");
    let meta = flown.summary.metadata.clone().expect("run metadata");
    let short = dir.path().join("short.mcap");
    let handle = groundstation::record::Recorder::start(&short, meta).expect("recorder starts");
    let sink = handle.sink();
    for r in flown.records.iter().take(SEED_RECORDS) {
        sink.push(r.clone());
    }
    handle.finish().expect("recorder finishes");
    write(
        "mcap_replay",
        "flight.mcap",
        &std::fs::read(short).expect("reads"),
    );
}

/// Records in the MCAP seed (of a flight's ~12k).
const SEED_RECORDS: usize = 300;

fn regression_input(name: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fuzz_regressions")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path:?}: {e}"))
}

/// Runs `work` on its own thread and fails when it takes longer than `limit_s` (a hang
/// would otherwise stall the suite instead of failing it).
fn finishes_within<T: Send + 'static>(
    limit_s: u64,
    work: impl FnOnce() -> T + Send + 'static,
) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(work());
    });
    rx.recv_timeout(std::time::Duration::from_secs(limit_s))
        .unwrap_or_else(|_| panic!("did not finish within {limit_s} s"))
}

/// The `crtp_packet` harness: each packet decoded, sent up the SITL radio, then one
/// 2 ms step.
fn fly_packets(bytes: &[u8]) -> groundstation::sim::Sitl {
    let mut sitl = groundstation::sim::Sitl::new(groundstation::sim::SimConfig::ideal());
    let mut t = 0.0;
    for packet in split_packets(bytes).into_iter().take(64) {
        let _ = Packet::decode(packet);
        sitl.send_crtp(packet);
        t += 0.002;
        sitl.advance_to(t);
        let _ = sitl.poll_crtp();
    }
    sitl
}

#[test]
fn sitl_firmware_survives_a_setpoint_with_a_huge_yaw_rate() {
    // A generic setpoint whose yaw rate integrates to an angle where `angle - 360 ==
    // angle`: the firmware's angle wrap looped forever (fuzz: crtp_packet, timeout).
    let bytes = regression_input("crtp_huge_yaw_hang.bin");
    let sitl = finishes_within(30, move || fly_packets(&bytes));
    assert!(sitl.time_s() > 0.0);
}

#[test]
fn scene_loader_answers_a_ring_that_panicked_geo_validation() {
    // geo 0.34's sweep-line validation asserted on this near-degenerate obstacle ring
    // (fuzz: scene_toml, panic in geo::algorithm::sweep). The loader must answer, not
    // panic; the ring is simple, so the answer is about something else or a scene.
    let text = String::from_utf8(regression_input("scene_geo_sweep_panic.toml")).expect("utf-8");
    match Scene::from_toml_str(&text, "sweep.toml") {
        Ok(scene) => assert_eq!(scene.obstacles.len(), 1),
        Err(e) => assert!(!e.to_string().contains("simple polygon"), "{e}"),
    }
}

fn square_room_with(points: &str) -> String {
    format!(
        "name = \"ring\"\n[arena]\npolygon = [[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]]\n\
         [[obstacles]]\nkind = \"polygon\"\npoints = {points}\n[goal]\nposition = [1.5, 1.5]\n\
         [flight]\nstart = [-1.5, -1.5]\n"
    )
}

#[test]
fn scene_loader_still_tells_simple_rings_from_crossing_ones() {
    // The pairwise ring check that replaced geo's validation keeps its verdicts.
    let simple = [
        "[[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]",
        // concave (a U), clockwise, and with a repeated closing point
        "[[-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [0.3, 0.5], [0.3, -0.3], [-0.3, -0.3], [-0.3, 0.5], [-0.5, 0.5]]",
        // a straight angle at a vertex
        "[[-0.5, -0.5], [0.0, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]",
    ];
    for ring in simple {
        Scene::from_toml_str(&square_room_with(ring), "ring.toml")
            .unwrap_or_else(|e| panic!("{ring}: {e}"));
    }
    let crossing = [
        // a bow tie
        "[[-0.5, -0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, 0.5]]",
        // a spike that folds back along its own edge
        "[[-0.5, -0.5], [0.5, -0.5], [0.0, -0.5], [0.0, 0.5]]",
        // all on one line: no area
        "[[-0.5, 0.0], [0.0, 0.0], [0.5, 0.0]]",
        // a vertex touching a non-neighbouring edge
        "[[-0.5, -0.5], [0.5, -0.5], [0.0, 0.0], [0.5, 0.5], [-0.5, 0.5], [0.0, -0.5]]",
        // two distinct points, one repeated
        "[[-0.5, -0.5], [0.5, 0.5], [0.5, 0.5], [0.5, 0.5], [-0.5, -0.5]]",
    ];
    for ring in crossing {
        let e = Scene::from_toml_str(&square_room_with(ring), "ring.toml")
            .expect_err(ring)
            .to_string();
        assert!(e.contains("obstacles[0].points"), "{ring}: {e}");
    }
}

#[test]
fn scene_loader_rejects_coordinates_too_large_for_the_geometry() {
    // An arena corner at y = -1.51e308 made i_overlay's offsetting panic with
    // "CoordinatesOutOfRange" (fuzz: scene_toml). It is now a one-line error naming the key.
    let text =
        String::from_utf8(regression_input("scene_huge_coordinate_panic.toml")).expect("utf-8");
    let e = Scene::from_toml_str(&text, "huge.toml")
        .expect_err("rejected")
        .to_string();
    assert!(e.contains("arena.polygon") && e.contains("beyond"), "{e}");
}

#[test]
fn replay_answers_a_record_with_a_short_attachment() {
    // mcap 0.26's parse_record sliced out of bounds on an attachment body shorter than
    // its header (fuzz: mcap_replay). Replay skips attachments (it writes none).
    let bytes = regression_input("mcap_short_attachment_panic.mcap");
    let path = Path::new("attachment.mcap");
    // A panic fails the test; an error or a partial log is an answer.
    let _ = read_flight_bytes(&bytes, path);
}

#[test]
fn replay_still_reads_the_chunked_seed_record_in_full() {
    // The chunk walk that replaced mcap's LinearReader keeps every record.
    let bytes = std::fs::read(corpus("mcap_replay").join("flight.mcap")).expect("seed");
    let log = read_flight_bytes(&bytes, Path::new("flight.mcap")).expect("reads");
    assert!(log.summary.chunks > 0, "{}", log.summary);
    assert_eq!(log.records.len(), SEED_RECORDS);
}
