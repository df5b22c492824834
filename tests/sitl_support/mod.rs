//! The `groundstation sitl` process for the loopback flights (`flight_loopback`,
//! `flight_natnet`): free loopback ports, a child killed however the test ends, and
//! the server started on them.
#![allow(dead_code)]

use std::process::{Command, Stdio};

/// A free loopback UDP port (bound, read, released).
pub fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// A free loopback TCP port (bound, read, released), for Zenoh endpoints.
pub fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// Kills the simulator process however the test ends.
pub struct Killed(pub std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `groundstation sitl --scene case1` on two free loopback ports and `extra` arguments,
/// given half a second to bind them; its CRTP and Vicon ports.
pub fn sitl_process(bin: &str, dir: &std::path::Path, extra: &[&str]) -> (Killed, u16, u16) {
    let (crtp, vicon) = (free_port(), free_port());
    let sitl = Killed(
        Command::new(bin)
            .args(["sitl", "--scene", "case1"])
            .args([
                "--crtp",
                &format!("127.0.0.1:{crtp}"),
                "--vicon",
                &format!("127.0.0.1:{vicon}"),
            ])
            .args(extra)
            .current_dir(dir)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("sitl starts"),
    );
    std::thread::sleep(std::time::Duration::from_millis(500));
    (sitl, crtp, vicon)
}

/// `groundstation fly --scene case1` with `args` (its link and mocap) and `envs`, in
/// `dir`, writing its summary JSON there: asserts it exits 0 and returns its stdout and
/// the summary.
pub fn fly_case1(
    bin: &str,
    dir: &std::path::Path,
    args: &[&str],
    envs: &[(&str, &std::path::Path)],
) -> (String, serde_json::Value) {
    let summary = dir.join("summary.json");
    let out = Command::new(bin)
        .args(["fly", "--scene", "case1"])
        .args(args)
        .args(["--summary-json", summary.to_str().expect("utf-8")])
        .envs(envs.iter().copied())
        .current_dir(dir)
        .output()
        .expect("fly runs");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "fly failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json = serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary written"))
        .expect("json");
    (stdout, json)
}

/// Asserts the summary reached the goal within 0.1 m with no failsafe but those whose
/// text starts with one of `ridden_out` (a loaded host's stalls: see the callers).
pub fn assert_reached_the_goal(json: &serde_json::Value, ridden_out: &[&str]) {
    assert_eq!(
        json["reached_goal"],
        serde_json::Value::Bool(true),
        "{json}"
    );
    assert!(
        json["goal_error_m"].as_f64().expect("number") <= 0.1,
        "{json}"
    );
    let failsafes = json["failsafes"].as_array().expect("failsafes listed");
    assert!(
        failsafes.iter().all(|f| f
            .as_str()
            .is_some_and(|f| ridden_out.iter().any(|p| f.starts_with(p)))),
        "{json}"
    );
}

/// Drone `i` of a swarm as its own `groundstation sitl --scene case1` process: its
/// mocap object `name`, fault seed `i`, on the floor at `start`, with `args` (its CRTP,
/// Vicon and other addresses).
pub fn swarm_drone_sitl(
    bin: &str,
    dir: &std::path::Path,
    i: usize,
    name: &str,
    start: [f64; 2],
    args: &[String],
) -> Killed {
    Killed(
        Command::new(bin)
            .args(["sitl", "--scene", "case1", "--object", name, "--seed"])
            .arg(i.to_string())
            .arg(format!("--start={},{}", start[0], start[1]))
            .args(args)
            .current_dir(dir)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("sitl starts"),
    )
}
