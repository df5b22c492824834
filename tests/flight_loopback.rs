//! End to end over real loopback sockets, as hardware is flown: `groundstation sitl`
//! in one process answers CRTP over UDP like a Crazyflie and streams its pose as Vicon
//! UDP; `groundstation fly --uri udp://… --mocap vicon://…` in another flies it, paced
//! in real time, and must reach the goal with no failsafe. Through a proxy that blacks
//! out the CRTP datagrams for 1 s or 3 s in cruise it must land clear of every wall, and
//! killed in cruise it must leave the drone landed, clear and locked.

use std::process::Command;

use crate::sitl_support::{
    assert_reached_the_goal, fly_case1, fly_through_a_blackout, kill_in_cruise, sitl_process,
    Killed,
};

#[test]
fn flies_case1_over_udp_crtp_and_vicon_udp_against_the_sitl_process() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = sitl_process(bin, dir.path(), &[]);
    let (stdout, json) = fly_case1(
        bin,
        dir.path(),
        &[
            "--uri",
            &format!("udp://127.0.0.1:{crtp}"),
            "--mocap",
            &format!("vicon://127.0.0.1:{vicon}"),
        ],
        &[],
    );
    // A loaded host (CI runs on two shared cores) can stall either process for more than
    // the 0.1 s stale limit; the pilot then holds until poses flow again, which is the
    // right answer, not a fault of the link. Anything else is.
    assert_reached_the_goal(&json, &["mocap stale"]);
    assert!(
        json["min_clearance_m"].as_f64().expect("number") >= 0.05,
        "{json}"
    );
    // The supervisor's state and the console came over the same CRTP socket.
    let states: Vec<u64> = json["supervisor"]
        .as_array()
        .expect("supervisor states listed")
        .iter()
        .filter_map(|c| c["info"].as_u64())
        .collect();
    let flying = u64::from(groundstation::link::crtp::supervisor_bits::FLYING);
    assert!(states.iter().any(|i| i & flying != 0), "{json}");
    assert!(
        json["console_lines"].as_u64().expect("number") > 0,
        "{json}"
    );
    let vicon_datagrams = stdout.contains("vicon socket");
    assert!(
        vicon_datagrams,
        "the flight did not read the Vicon socket:\n{stdout}"
    );
    // The frame clock measured the stream: the SITL's 120 Hz, and the excess receive
    // delay of loopback (a paced SITL on a loaded host: well under the hold threshold).
    let timing = &json["mocap"]["source"]["timing"];
    let rate = timing["fitted_rate_hz"].as_f64().expect("a fitted rate");
    assert!((rate - 120.0).abs() < 2.0, "{timing}");
    let p50 = timing["excess_delay_p50_s"].as_f64().expect("a median");
    assert!(p50 < 0.05, "{timing}");
    assert!(stdout.contains("vicon timing"), "{stdout}");
    println!("loopback vicon timing: {timing}");
}

#[test]
fn groundstation_stop_latches_the_sitl_processs_emergency_stop() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = sitl_process(bin, dir.path(), &[]);
    let uri = format!("udp://127.0.0.1:{crtp}");
    let out = Command::new(bin)
        .args(["stop", "--uri", &uri])
        .output()
        .expect("stop runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("supervisor reports locked"),
        "stop failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Latched: a flight is now refused before anything is written.
    let out = Command::new(bin)
        .args(["fly", "--scene", "case1", "--uri", &uri])
        .args(["--mocap", &format!("vicon://127.0.0.1:{vicon}")])
        .current_dir(dir.path())
        .output()
        .expect("fly runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("cannot fly") && stderr.contains("locked"),
        "a locked drone was not refused:\n{stderr}"
    );
}

#[test]
fn groundstation_stop_refuses_the_in_process_simulator() {
    let out = Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args(["stop", "--uri", "sitl"])
        .output()
        .expect("stop runs");
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("udp://"));
}

#[test]
fn a_one_second_blackout_through_real_sockets_ends_landed_clear_of_every_wall() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = sitl_process(bin, dir.path(), &[]);
    fly_through_a_blackout(bin, dir.path(), crtp, vicon, 1.0);
}

#[test]
fn a_three_second_blackout_through_real_sockets_ends_landed_clear_of_every_wall() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = sitl_process(bin, dir.path(), &[]);
    fly_through_a_blackout(bin, dir.path(), crtp, vicon, 3.0);
}

/// The landing after a radio blackout, judged by the true track over many runs: each
/// run flies case1 through a 3 s socket blackout in cruise (seed = run number) with the
/// Vicon stream recorded on its way to `fly`, and every run's landing must stay within
/// 0.10 m horizontally below 0.35 m and never come within a robot radius of a wall. A
/// measurement, run by hand (about 30 s a run):
/// `cargo test --test main flight_loopback::after_a_three_second -- --ignored --nocapture`
/// (`GS_RUNS=N` for another count; `GS_BLACKOUT_AFTER_S=S` to start the blackout S s
/// after the first thrust instead of 7; `GS_FIRMWARE_BIN=…` flies the real firmware).
#[test]
#[ignore = "a measurement: 40 real-time flights, about 20 minutes"]
fn after_a_three_second_socket_blackout_the_landing_never_skids() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let runs: u64 = std::env::var("GS_RUNS").map_or(40, |r| r.parse().expect("GS_RUNS: a count"));
    let case1 = groundstation::scene::Scene::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/case1.toml"),
    )
    .expect("case1");
    let mut worst = Vec::new();
    for run in 0..runs {
        let dir = tempfile::tempdir().expect("tempdir");
        let seed = run.to_string();
        let (_sitl, crtp, vicon) = match std::env::var("GS_FIRMWARE_BIN") {
            Ok(_) => crate::sitl_support::firmware_sitl(bin, dir.path(), "case1"),
            Err(_) => sitl_process(bin, dir.path(), &["--seed", &seed]),
        };
        let to = crate::sitl_support::free_port();
        let (track, stop) = crate::sitl_support::vicon_tee(vicon, to);
        let json = crate::sitl_support::blackout_flight(bin, dir.path(), crtp, to, 3.0);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let track = track.lock().expect("track").clone();
        let (excursion, least) = crate::sitl_support::landing_excursion(&track, &case1, 0.35);
        let events: Vec<String> = json["events"]
            .as_array()
            .map(|e| {
                e.iter()
                    .map(|e| format!("{}→{}", e["from"], e["to"]).replace('"', ""))
                    .collect()
            })
            .unwrap_or_default();
        println!(
            "run {run:2}: lateral excursion below 0.35 m {excursion:.3} m, least clearance {least:.3} m, {} frames; {}",
            track.len(),
            events.join(" ")
        );
        worst.push((run, excursion, least));
    }
    let skids: Vec<_> = worst.iter().filter(|(_, e, _)| *e > 0.10).collect();
    let contacts: Vec<_> = worst.iter().filter(|(_, _, l)| *l < 0.05).collect();
    let max = worst.iter().map(|w| w.1).fold(0.0, f64::max);
    println!(
        "{runs} runs: {} over 0.10 m (largest {max:.3} m), {} within a robot radius of a wall",
        skids.len(),
        contacts.len()
    );
    assert!(
        skids.is_empty() && contacts.is_empty(),
        "{skids:?} {contacts:?}"
    );
}

#[test]
fn a_ground_station_killed_in_cruise_leaves_the_drone_landed_clear_and_locked() {
    // `fly` is killed (SIGKILL: nothing of it runs after) a second into following. The
    // on-board app hands over 150 ms into the silence and feeds the e-stop watchdog while
    // it stops and lands the drone; once it has landed the watchdog runs out and locks
    // the supervisor: a drone left by its ground station ends on the floor and stays there.
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = sitl_process(bin, dir.path(), &[]);
    kill_in_cruise(bin, dir.path(), crtp, vicon);
}

/// How a swarm's drones are linked to the ground station.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
// The Crazyradio kinds fly only in a build with the `radio` feature.
#[cfg_attr(not(feature = "radio"), allow(dead_code))]
enum Links {
    /// CRTP over UDP (`udp://`), one socket each.
    Udp,
    /// The Crazyradio link's whole stack (`radio+udp://`), an emulated dongle each.
    RadioEach,
    /// The same, every drone on one emulated dongle (`?dongle=0`).
    RadioShared,
    /// As [`Links::RadioShared`], the poses in packed broadcasts (`[radio] poses =
    /// "packed-broadcast"`), each simulator on address `E7E7E7E7` + its id.
    RadioSharedPacked,
}

/// One `groundstation sitl` process per drone of `drones` (name, start, goal) in case1,
/// each answering CRTP (or Crazyradio transactions, as `links` says) on its own port and
/// streaming its own object to one shared Vicon port, as several drones in one Tracker
/// stream; the processes, the swarm file and the Vicon port.
fn swarm_processes(
    bin: &str,
    dir: &std::path::Path,
    drones: &[(&str, [f64; 2], [f64; 2])],
    links: Links,
) -> (Vec<Killed>, std::path::PathBuf, u16) {
    swarm_processes_with(bin, dir, drones, links, &|_| Vec::new())
}

/// [`swarm_processes`] with `extra(i)` arguments for drone `i`'s simulator.
fn swarm_processes_with(
    bin: &str,
    dir: &std::path::Path,
    drones: &[(&str, [f64; 2], [f64; 2])],
    links: Links,
    extra: &dyn Fn(usize) -> Vec<String>,
) -> (Vec<Killed>, std::path::PathBuf, u16) {
    use crate::sitl_support::free_port;
    let vicon = free_port();
    let mut swarm = String::new();
    let mut sims = Vec::new();
    for (i, (name, start, goal)) in drones.iter().enumerate() {
        let (crtp, air) = (free_port(), free_port());
        let mut args: Vec<String> = [
            "--crtp".into(),
            format!("127.0.0.1:{crtp}"),
            "--air".into(),
            format!("127.0.0.1:{air}"),
            "--vicon".into(),
            format!("127.0.0.1:{vicon}"),
            // Its packed-pose id: the swarm file's default for drone i, i + 1.
            "--radio-address".into(),
            format!("E7E7E7E7{:02X}", i + 1),
        ]
        .into();
        args.extend(extra(i));
        sims.push(crate::sitl_support::swarm_drone_sitl(
            bin, dir, i, name, *start, &args,
        ));
        let uri = match links {
            Links::Udp => format!("udp://127.0.0.1:{crtp}"),
            Links::RadioEach => format!("radio+udp://127.0.0.1:{air}"),
            Links::RadioShared | Links::RadioSharedPacked => {
                format!("radio+udp://127.0.0.1:{air}?dongle=0")
            }
        };
        swarm.push_str(&format!(
            "[[drone]]\nname = \"{name}\"\nuri = \"{uri}\"\nstart = [{}, {}]\ngoal = [{}, {}]\n\n",
            start[0], start[1], goal[0], goal[1]
        ));
    }
    if links == Links::RadioSharedPacked {
        swarm.push_str("[radio]\nposes = \"packed-broadcast\"\n");
    }
    let file = dir.join("swarm.toml");
    std::fs::write(&file, swarm).expect("swarm file");
    std::thread::sleep(std::time::Duration::from_millis(500));
    (sims, file, vicon)
}

/// `fly --swarm FILE --mocap vicon://…` (paced) in `dir`; its exit success, stdout and
/// summary JSON.
fn fly_swarm_paced(
    bin: &str,
    dir: &std::path::Path,
    file: &std::path::Path,
    vicon: u16,
) -> (bool, String, serde_json::Value) {
    fly_swarm_on(bin, dir, file, &format!("vicon://127.0.0.1:{vicon}"))
}

/// `fly --swarm FILE --mocap MOCAP` (paced) in `dir`; its exit success, stdout and
/// summary JSON.
fn fly_swarm_on(
    bin: &str,
    dir: &std::path::Path,
    file: &std::path::Path,
    mocap: &str,
) -> (bool, String, serde_json::Value) {
    let summary = dir.join("summary.json");
    let out = Command::new(bin)
        .args(["fly", "--scene", "case1", "--swarm"])
        .arg(file)
        .args(["--mocap", mocap])
        .arg("--summary-json")
        .arg(&summary)
        .current_dir(dir)
        .output()
        .expect("fly runs");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let text = std::fs::read_to_string(&summary).unwrap_or_else(|_| {
        panic!(
            "no summary:\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (
        out.status.success(),
        stdout,
        serde_json::from_str(&text).expect("json"),
    )
}

/// The failsafes of drone `d` of a swarm summary, as text.
fn failsafes_of(d: &serde_json::Value) -> Vec<String> {
    d["failsafes"]
        .as_array()
        .expect("failsafes")
        .iter()
        .map(|f| f.as_str().expect("text").to_string())
        .collect()
}

/// Two drones crossing case1, flown paced over `links` and one Vicon port.
fn paced_crossing(links: Links) {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let drones = [
        ("cf1", [-1.6, -1.1], [1.6, 1.1]),
        ("cf2", [1.6, 1.1], [-1.6, -1.1]),
    ];
    let (_sims, file, vicon) = swarm_processes(bin, dir.path(), &drones, links);
    let (ok, stdout, json) = fly_swarm_paced(bin, dir.path(), &file, vicon);
    assert!(ok, "{stdout}\n{json}");
    assert_eq!(json["reached_goal"], true, "{json}");
    for d in json["drones"].as_array().expect("drones") {
        assert!(
            d["min_clearance_m"].as_f64().expect("number") >= 0.05,
            "{d}"
        );
        // Each drone's own link carried its flight, on a shared dongle too.
        assert!(d["link"]["sent"].as_u64().expect("count") > 1000, "{d}");
        // As for one drone: a loaded host may stall a process past the stale limit.
        for f in failsafes_of(d) {
            assert!(f.starts_with("mocap stale"), "{}: {f}", d["name"]);
        }
    }
    assert!(
        json["min_separation_m"].as_f64().expect("number") >= 0.1,
        "{json}"
    );
    assert!(stdout.contains("(estimates)"), "{stdout}");
    let logs = crate::cli_support::flight_records(dir.path());
    assert_eq!(logs.len(), 1, "one mission record");
}

#[test]
fn a_paced_swarm_crosses_case1_over_one_udp_link_per_drone_and_one_vicon_port() {
    paced_crossing(Links::Udp);
}

#[cfg(feature = "radio")]
#[test]
fn a_paced_swarm_crosses_case1_over_one_crazyradio_link_per_drone() {
    paced_crossing(Links::RadioEach);
}

#[cfg(feature = "radio")]
#[test]
fn a_paced_swarm_crosses_case1_with_both_drones_on_one_crazyradio() {
    paced_crossing(Links::RadioShared);
}

#[cfg(feature = "radio")]
#[test]
fn a_paced_swarm_on_one_crazyradio_crosses_case1_on_packed_broadcast_poses() {
    paced_crossing(Links::RadioSharedPacked);
}

/// A drone whose simulator dies in cruise (its link and its mocap object gone at once)
/// is left to its own failsafes while the other flies on to its goal.
#[test]
fn in_a_paced_swarm_a_drone_that_goes_silent_is_left_behind_and_the_other_arrives() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let drones = [
        ("cf1", [-1.6, -1.1], [1.6, 1.1]),
        ("cf2", [1.6, -1.1], [-1.6, 1.1]),
    ];
    let (mut sims, file, vicon) = swarm_processes(bin, dir.path(), &drones, Links::Udp);
    let mut silent = sims.pop().expect("cf2's simulator");
    let killer = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_secs(10));
        let _ = silent.0.kill();
        let _ = silent.0.wait();
    });
    let (ok, stdout, json) = fly_swarm_paced(bin, dir.path(), &file, vicon);
    killer.join().expect("killer");
    assert!(!ok, "not every drone arrived: exit 1\n{stdout}");
    let drones = json["drones"].as_array().expect("drones");
    assert_eq!(drones[0]["reached_goal"], true, "{json}");
    for f in failsafes_of(&drones[0]) {
        assert!(f.starts_with("mocap stale"), "cf1: {f}\n{json}");
    }
    assert_eq!(drones[1]["reached_goal"], false, "{json}");
    let lost = failsafes_of(&drones[1]);
    // Its downlink and its mocap object went quiet together: whichever the ground sees
    // first, it stops commanding it (the radio's failsafe leaves it to the on-board one,
    // the mocap's lands it), as for one drone.
    assert!(
        lost.iter()
            .any(|f| f.starts_with("radio silent") || f.starts_with("mocap lost")),
        "cf2 noticed it: {lost:?}\n{json}"
    );
}

/// The same crossing tracked by NatNet: each simulator streams its rigid body (ids 1 and
/// 2) to one data port, and a stand-in for Motive's command port answers the model
/// definitions with both names, by which the swarm finds each drone's id.
#[test]
fn a_paced_swarm_finds_each_rigid_body_by_name_in_one_natnet_stream() {
    use crate::sitl_support::free_port;
    use groundstation::mocap::natnet::{
        encode_model_definitions, NatNetRigidBodyDescription, NatNetVersion,
    };
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let data = free_port();
    let command = std::net::UdpSocket::bind("127.0.0.1:0").expect("command port");
    let command_port = command.local_addr().expect("addr").port();
    let bodies: Vec<NatNetRigidBodyDescription> = [("cf1", 1), ("cf2", 2)]
        .iter()
        .map(|&(name, id)| NatNetRigidBodyDescription {
            name: name.into(),
            id,
            parent_id: -1,
            offset_m: [0.0; 3],
        })
        .collect();
    let answer = encode_model_definitions(NatNetVersion::default(), &bodies).expect("encodes");
    std::thread::spawn(move || {
        let mut buf = [0u8; 64];
        while let Ok((_, from)) = command.recv_from(&mut buf) {
            let _ = command.send_to(&answer, from);
        }
    });
    let drones = [
        ("cf1", [-1.6, -1.1], [1.6, 1.1]),
        ("cf2", [1.6, 1.1], [-1.6, -1.1]),
    ];
    let natnet = |i: usize| {
        vec![
            "--natnet".to_string(),
            format!("127.0.0.1:{data}"),
            "--natnet-id".to_string(),
            (i + 1).to_string(),
        ]
    };
    let (_sims, file, _vicon) = swarm_processes_with(bin, dir.path(), &drones, Links::Udp, &natnet);
    let mocap = format!("natnet://127.0.0.1:{data}?server=127.0.0.1:{command_port}");
    let (ok, stdout, json) = fly_swarm_on(bin, dir.path(), &file, &mocap);
    assert!(ok, "{stdout}\n{json}");
    assert_eq!(json["reached_goal"], true, "{json}");
    for d in json["drones"].as_array().expect("drones") {
        for f in failsafes_of(d) {
            assert!(f.starts_with("mocap stale"), "{}: {f}", d["name"]);
        }
    }
}
