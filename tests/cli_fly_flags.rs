//! Every flag of `fly` acts or is refused: each pair of flags that cannot fly together is
//! refused by the command line itself, in one line naming both, before anything starts
//! (no field planned, no record, no link opened).

use crate::cli_support::{assert_bad_input, groundstation};

/// A flag with its value, if it takes one.
type Flag = (&'static str, Option<&'static str>);

/// The illegal pairs: (the flag given, the flag it cannot go with, why).
const ILLEGAL: [(Flag, Flag, &str); 9] = [
    (
        ("--swarm", Some("case1-swarm4")),
        ("--uri", Some("udp://127.0.0.1:19850")),
        "each drone's link is in the swarm file",
    ),
    (
        ("--swarm", Some("case1-swarm4")),
        ("--start", Some("0,0")),
        "each drone's start is in the swarm file",
    ),
    (
        ("--swarm", Some("case1-swarm4")),
        ("--mocap-object", Some("cf9")),
        "each drone's object is in the swarm file",
    ),
    (
        ("--swarm", Some("case1-swarm4")),
        ("--mode", Some("trajectory")),
        "a swarm flies reactive",
    ),
    (
        ("--swarm", Some("case1-swarm4")),
        ("--rerun", Some("x.rrd")),
        "a swarm's record is reviewed with replay",
    ),
    (
        ("--firmware", Some("cf2")),
        ("--uri", Some("udp://127.0.0.1:19850")),
        "the firmware has its own loopback link",
    ),
    (
        ("--firmware", Some("cf2")),
        ("--mocap", Some("vicon://0.0.0.0:51001")),
        "the firmware has its own mocap",
    ),
    (
        ("--firmware", Some("cf2")),
        ("--fast", None),
        "the firmware runs in real time",
    ),
    (
        ("--firmware", Some("cf2")),
        ("--swarm", Some("case1-swarm4")),
        "the firmware flies one drone",
    ),
];

#[test]
fn every_illegal_pair_of_fly_flags_is_refused_in_one_line_naming_both() {
    let dir = tempfile::tempdir().expect("tempdir");
    for ((a, a_value), (b, b_value), why) in ILLEGAL {
        let mut args = vec!["fly", "--scene", "case1", a];
        args.extend(a_value);
        args.push(b);
        args.extend(b_value);
        let out = groundstation(&args, dir.path());
        let line = assert_bad_input(&out, &format!("{a} with {b} ({why})"));
        if b == "--rerun" && !cfg!(feature = "rerun") {
            // A build without rerun refuses any --rerun first, when it parses the value.
            assert!(
                line.contains("--rerun") && line.contains("--features rerun"),
                "{line}"
            );
            continue;
        }
        assert!(line.contains(a) && line.contains(b), "{a} with {b}: {line}");
    }
    // Refused before anything started: no field, no record.
    assert!(!dir.path().join("logs").exists(), "something was written");
}

#[test]
fn a_malformed_uri_or_rerun_target_is_refused_when_the_command_line_is_read() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (flag, value) in [("--uri", "tcp://nowhere"), ("--rerun", "not-a-viewer")] {
        let out = groundstation(&["fly", "--scene", "case1", flag, value], dir.path());
        let line = assert_bad_input(&out, flag);
        assert!(line.contains(flag), "{flag}: {line}");
    }
    assert!(!dir.path().join("logs").exists(), "something was written");
}
