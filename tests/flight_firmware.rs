//! The real Crazyflie firmware in the loop: `groundstation sitl --firmware CF2` runs a
//! native build of bitcraze/crazyflie-firmware (with the project's failsafe app built in)
//! on our physics, in one process; `groundstation fly --uri udp://… --mocap vicon://…`
//! flies it from another, as it flies hardware. Every CRTP packet the ground sends goes to
//! the firmware: its commander, supervisor, Kalman estimator on the forwarded poses,
//! parameter and log TOCs, and the app.
//!
//! These need the native firmware and run only when asked: build it with
//! `firmware-config/build.sh sitl` (it prints the binary's path), then
//! `GS_FIRMWARE_BIN=<path> cargo test --test main flight_firmware -- --ignored --test-threads=1`
//! (`.ci/run` does both). They fly in real time: one at a time.

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::sitl_support::{
    assert_reached_the_goal, fly_through_a_blackout, free_port, kill_in_cruise, Killed,
};

/// The native firmware binary named by `GS_FIRMWARE_BIN`.
fn firmware_bin() -> String {
    std::env::var("GS_FIRMWARE_BIN").unwrap_or_else(|_| {
        panic!("GS_FIRMWARE_BIN is not set: build the native firmware with firmware-config/build.sh sitl and point it at the binary")
    })
}

/// `groundstation sitl --scene SCENE --firmware …` on free loopback ports, waited for
/// until the firmware has found its gyro bias ("ready to fly"); the process and its CRTP
/// and Vicon ports.
fn firmware_sitl(bin: &str, dir: &std::path::Path, scene: &str) -> (Killed, u16, u16) {
    let (crtp, vicon) = (free_port(), free_port());
    let mut child = Killed(
        Command::new(bin)
            .args(["sitl", "--scene", scene, "--firmware", &firmware_bin()])
            .args(["--crtp", &format!("127.0.0.1:{crtp}")])
            .args(["--vicon", &format!("127.0.0.1:{vicon}")])
            .current_dir(dir)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("sitl --firmware starts"),
    );
    let stderr = child.0.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    let mut said = Vec::new();
    loop {
        match rx.recv_timeout(Duration::from_secs(20)) {
            Ok(line) if line.contains("ready to fly") => break,
            Ok(line) => said.push(line),
            Err(_) => panic!("the firmware never got ready:\n{}", said.join("\n")),
        }
    }
    (child, crtp, vicon)
}

fn fly_on_the_firmware(scene: &str, mode: &str) -> serde_json::Value {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = firmware_sitl(bin, dir.path(), scene);
    let summary = dir.path().join("summary.json");
    let out = Command::new(bin)
        .args(["fly", "--scene", scene, "--mode", mode])
        .args(["--uri", &format!("udp://127.0.0.1:{crtp}")])
        .args(["--mocap", &format!("vicon://127.0.0.1:{vicon}")])
        .args(["--summary-json", summary.to_str().expect("utf-8")])
        .current_dir(dir.path())
        .output()
        .expect("fly runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "fly failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{scene} {mode} on the real firmware:\n{stdout}");
    serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary")).expect("json")
}

/// The flight must reach the goal clear of every wall, its tracking as tight as the
/// emulation's within the factor, the supervisor having reported flying.
fn assert_a_clean_flight(json: &serde_json::Value) {
    assert_reached_the_goal(json, &["mocap stale"]);
    assert!(
        json["min_clearance_m"].as_f64().expect("number") >= 0.05,
        "{json}"
    );
    // The emulation tracks case1 / case2 at 0.02–0.03 m RMS (README, "The real firmware
    // in the loop"); 1.5× the larger with room for a loaded host.
    assert!(
        json["tracking_rms_m"].as_f64().expect("number") <= 0.06,
        "{json}"
    );
    let flying = u64::from(groundstation::link::crtp::supervisor_bits::FLYING);
    let states = json["supervisor"].as_array().expect("supervisor states");
    assert!(
        states
            .iter()
            .filter_map(|c| c["info"].as_u64())
            .any(|i| i & flying != 0),
        "{json}"
    );
}

#[test]
#[ignore = "needs the native firmware: GS_FIRMWARE_BIN=$(firmware-config/build.sh sitl)"]
fn the_real_firmware_flies_case1_in_trajectory_mode_over_udp_and_vicon() {
    assert_a_clean_flight(&fly_on_the_firmware("case1", "trajectory"));
}

#[test]
#[ignore = "needs the native firmware: GS_FIRMWARE_BIN=$(firmware-config/build.sh sitl)"]
fn the_real_firmware_flies_case2_in_reactive_mode_over_udp_and_vicon() {
    assert_a_clean_flight(&fly_on_the_firmware("case2", "reactive"));
}

#[test]
#[ignore = "needs the native firmware: GS_FIRMWARE_BIN=$(firmware-config/build.sh sitl)"]
fn on_the_real_firmware_a_three_second_blackout_ends_landed_clear_of_every_wall() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = firmware_sitl(bin, dir.path(), "case1");
    fly_through_a_blackout(bin, dir.path(), crtp, vicon, 3.0);
}

#[test]
#[ignore = "needs the native firmware: GS_FIRMWARE_BIN=$(firmware-config/build.sh sitl)"]
fn on_the_real_firmware_a_ground_station_killed_in_cruise_leaves_the_drone_landed_and_locked() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = firmware_sitl(bin, dir.path(), "case1");
    kill_in_cruise(bin, dir.path(), crtp, vicon);
}
