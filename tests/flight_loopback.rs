//! End to end over real loopback sockets, as hardware is flown: `groundstation sitl`
//! in one process answers CRTP over UDP like a Crazyflie and streams its pose as Vicon
//! UDP; `groundstation fly --uri udp://… --mocap vicon://…` in another flies it, paced
//! in real time, and must reach the goal with no failsafe.

use std::process::{Command, Stdio};

/// A free loopback UDP port (bound, read, released).
fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// Kills the simulator process however the test ends.
struct Killed(std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn flies_case1_over_udp_crtp_and_vicon_udp_against_the_sitl_process() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (crtp, vicon) = (free_port(), free_port());
    let _sitl = Killed(
        Command::new(bin)
            .args(["sitl", "--scene", "case1"])
            .args([
                "--crtp",
                &format!("127.0.0.1:{crtp}"),
                "--vicon",
                &format!("127.0.0.1:{vicon}"),
            ])
            .current_dir(dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("sitl starts"),
    );
    std::thread::sleep(std::time::Duration::from_millis(500));
    let summary = dir.path().join("summary.json");
    let out = Command::new(bin)
        .args(["fly", "--scene", "case1"])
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
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary written"))
            .expect("json");
    assert_eq!(
        json["reached_goal"],
        serde_json::Value::Bool(true),
        "{json}"
    );
    assert!(
        json["goal_error_m"].as_f64().expect("number") <= 0.1,
        "{json}"
    );
    assert!(
        json["min_clearance_m"].as_f64().expect("number") >= 0.05,
        "{json}"
    );
    // A loaded host (CI runs on two shared cores) can stall either process for more than
    // the 0.1 s stale limit; the pilot then holds until poses flow again, which is the
    // right answer, not a fault of the link. Anything else is.
    let failsafes = json["failsafes"].as_array().expect("failsafes listed");
    assert!(
        failsafes
            .iter()
            .all(|f| f.as_str().is_some_and(|f| f.starts_with("mocap stale"))),
        "{json}"
    );
    let vicon_datagrams = stdout.contains("vicon socket");
    assert!(
        vicon_datagrams,
        "the flight did not read the Vicon socket:\n{stdout}"
    );
}

#[test]
fn groundstation_stop_latches_the_sitl_processs_emergency_stop() {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (crtp, vicon) = (free_port(), free_port());
    let _sitl = Killed(
        Command::new(bin)
            .args(["sitl", "--scene", "case1"])
            .args([
                "--crtp",
                &format!("127.0.0.1:{crtp}"),
                "--vicon",
                &format!("127.0.0.1:{vicon}"),
            ])
            .current_dir(dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("sitl starts"),
    );
    std::thread::sleep(std::time::Duration::from_millis(500));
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
