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

/// A UDP proxy between `fly` and the SITL process that drops every datagram, both ways,
/// for `blackout_s`, starting `after_s` after the first setpoint with thrust (cruise).
pub fn blackout_proxy(
    sitl: std::net::SocketAddr,
    after_s: f64,
    blackout_s: f64,
) -> (
    std::net::SocketAddr,
    std::sync::Arc<std::sync::atomic::AtomicBool>,
) {
    use groundstation::link::crtp::{Decoded, Packet, Setpoint};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::{Duration, Instant};
    let front = std::net::UdpSocket::bind("127.0.0.1:0").expect("proxy front");
    let back = std::net::UdpSocket::bind("127.0.0.1:0").expect("proxy back");
    back.connect(sitl).expect("to the sitl");
    let addr = front.local_addr().expect("addr");
    for s in [&front, &back] {
        s.set_nonblocking(true).expect("nonblocking");
    }
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let done = stop.clone();
    std::thread::spawn(move || {
        let mut client = None;
        let mut flying_since: Option<Instant> = None;
        let mut buf = [0u8; 64];
        while !done.load(Ordering::Relaxed) {
            let dark = flying_since.is_some_and(|t| {
                let s = t.elapsed().as_secs_f64();
                s >= after_s && s < after_s + blackout_s
            });
            let mut idle = true;
            while let Ok((n, from)) = front.recv_from(&mut buf) {
                idle = false;
                client = Some(from);
                let thrust = matches!(
                    Packet::decode(&buf[..n]),
                    Ok(Decoded::Setpoint(Setpoint::RateThrust { thrust, .. })) if thrust > 0
                );
                if thrust && flying_since.is_none() {
                    flying_since = Some(Instant::now());
                }
                if !dark {
                    let _ = back.send(&buf[..n]);
                }
            }
            while let Ok(n) = back.recv(&mut buf) {
                idle = false;
                if let (false, Some(c)) = (dark, client) {
                    let _ = front.send_to(&buf[..n], c);
                }
            }
            if idle {
                std::thread::sleep(Duration::from_micros(100));
            }
        }
    });
    (addr, stop)
}

/// `fly` through a [`blackout_proxy`] dark for `blackout_s` from 7 s after the first
/// thrust, against the SITL process on `crtp`, with its mocap on `vicon`; the summary.
pub fn blackout_flight(
    bin: &str,
    dir: &std::path::Path,
    crtp: u16,
    vicon: u16,
    blackout_s: f64,
) -> serde_json::Value {
    assert!(blackout_s > 0.5, "past the ground's resume window");
    let crtp_addr = format!("127.0.0.1:{crtp}").parse().expect("addr");
    // `GS_BLACKOUT_AFTER_S` moves the blackout's start (s after the first thrust) for
    // the measurements run by hand; 7 s (cruise) otherwise.
    let after_s = std::env::var("GS_BLACKOUT_AFTER_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(7.0);
    let (proxy, stop) = blackout_proxy(crtp_addr, after_s, blackout_s);
    let summary = dir.join("summary.json");
    let out = Command::new(bin)
        .args(["fly", "--scene", "case1"])
        .args(["--uri", &format!("udp://{proxy}")])
        .args(["--mocap", &format!("vicon://127.0.0.1:{vicon}")])
        .args(["--summary-json", summary.to_str().expect("utf-8")])
        .current_dir(dir)
        .output()
        .expect("fly runs");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap_or_else(|_| {
            panic!(
                "no summary:\n{}\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            )
        }))
        .expect("json");
    json
}

/// Flies case1 with `fly` against the SITL process on `crtp` / `vicon` through a
/// [`blackout_proxy`] dark for `blackout_s` from 7 s
/// after the first thrust (2 s climb, 1 s settle, then ~4 s of cruise), the SITL
/// process's Vicon stream straight (mocap sees it all), and checks that it ends as every
/// blackout must: a radio-silence failsafe, clear of every wall by a robot radius, taken
/// back by the ground when the link returns, landed and over.
pub fn fly_through_a_blackout(
    bin: &str,
    dir: &std::path::Path,
    crtp: u16,
    vicon: u16,
    blackout_s: f64,
) {
    let json = blackout_flight(bin, dir, crtp, vicon, blackout_s);
    assert_a_blackout_ended_as_it_must(&json);
}

/// What every blackout must end as: a radio-silence failsafe, clear of every wall by a
/// robot radius, taken back by the ground into a landing when the link returns, over.
pub fn assert_a_blackout_ended_as_it_must(json: &serde_json::Value) {
    let json = json.clone();
    let failsafes = json["failsafes"].as_array().expect("failsafes listed");
    assert!(
        failsafes
            .iter()
            .any(|f| f.as_str().is_some_and(|f| f.starts_with("radio silent"))),
        "{json}"
    );
    // The on-board app stopped it; mocap (not through the proxy) saw it all.
    assert!(
        json["min_clearance_m"].as_f64().expect("number") >= 0.05,
        "{json}"
    );
    // Back while the app still has it in the air (its stop, 0.5 s hover and 0.3 m/s
    // descent take longer than 3 s): the ground lands it under mocap from where it is,
    // never resuming the mission past `radio_resume_within_s`.
    let events = json["events"].as_array().expect("events");
    let taken_back: Vec<_> = events
        .iter()
        .filter(|e| e["from"] == "RadioLost" && e["cause"] == "Recovered")
        .collect();
    assert!(
        !taken_back.is_empty() && taken_back.iter().all(|e| e["to"] == "Landing"),
        "{json}"
    );
    assert!(events.last().is_some_and(|e| e["to"] == "Done"), "{json}");
}

/// What the SITL process's Vicon stream showed after the ground station died: per frame,
/// its time on the mocap's own clock (frame number at 120 Hz, from the first frame seen)
/// and the position.
pub fn watch_vicon(port: u16, for_s: f64) -> Vec<(f64, [f64; 3])> {
    use std::time::{Duration, Instant};
    let socket = std::net::UdpSocket::bind(("127.0.0.1", port)).expect("the dead fly's port");
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .expect("timeout");
    let start = Instant::now();
    let mut seen = Vec::new();
    let mut first = None;
    let mut buf = [0u8; 1024];
    while start.elapsed().as_secs_f64() < for_s {
        if let Ok(n) = socket.recv(&mut buf) {
            if let Ok(d) = groundstation::mocap::vicon::parse_datagram(&buf[..n]) {
                if let Some(o) = d.objects.first() {
                    let f0 = *first.get_or_insert(d.frame_number);
                    seen.push((
                        f64::from(d.frame_number.wrapping_sub(f0)) / 120.0,
                        o.translation_mm.map(|mm| mm / 1000.0),
                    ));
                }
            }
        }
    }
    seen
}

/// The SITL process's supervisor state bitfield, asked over its CRTP socket as
/// `groundstation stop` asks it.
pub fn supervisor_state(crtp: u16) -> Option<u16> {
    use groundstation::link::params::{supervisor_state, PushTiming};
    use groundstation::link::udp::UdpLink;
    let mut link = UdpLink::connect(([127, 0, 0, 1], crtp).into()).ok()?;
    let start = std::time::Instant::now();
    let mut wait = || {
        std::thread::sleep(std::time::Duration::from_millis(1));
        start.elapsed().as_secs_f64()
    };
    supervisor_state(&mut link, &mut wait, PushTiming::default()).ok()
}

/// The height above the floor within which a landing on the drone's own estimate, with
/// no pose since the ground died, may end in a drop, m.
pub const BLIND_TOUCHDOWN_ALLOWANCE_M: f64 = 0.15;

/// Kills `fly` (SIGKILL) a second into following case1 against `sitl` (its CRTP and
/// Vicon ports) and checks, from the Vicon stream and the supervisor, that the drone
/// ends landed, clear of every wall and locked.
pub fn kill_in_cruise(bin: &str, dir: &std::path::Path, crtp: u16, vicon: u16) {
    use std::io::BufRead;
    let mut fly = Killed(
        Command::new(bin)
            .args(["fly", "--scene", "case1"])
            .args(["--uri", &format!("udp://127.0.0.1:{crtp}")])
            .args(["--mocap", &format!("vicon://127.0.0.1:{vicon}")])
            .current_dir(dir)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("fly starts"),
    );
    let stderr = fly.0.stderr.take().expect("stderr");
    let mut following = false;
    for line in std::io::BufReader::new(stderr).lines() {
        let line = line.expect("utf-8 status");
        if line.contains("→ Following") {
            following = true;
            break;
        }
    }
    assert!(following, "fly never started following");
    std::thread::sleep(std::time::Duration::from_millis(1000));
    fly.0.kill().expect("kill -9");
    let _ = fly.0.wait();
    let seen = watch_vicon(vicon, 9.0);
    assert!(seen.len() > 500, "{} Vicon frames", seen.len());
    let height_at = |t: f64| {
        seen.iter()
            .find(|(ts, _)| *ts >= t)
            .map_or(f64::NAN, |(_, p)| p[2])
    };
    assert!(
        height_at(1.2) > 0.5,
        "cut in the air: z = {}",
        height_at(1.2)
    );
    let end = seen.last().expect("frames").1;
    assert!(end[2] < 0.05, "not on the floor after 9 s: {end:?}");
    // A landing, not a fall: above the last 0.15 m the descent over any 0.1 s stays
    // below 1 m/s (a fall from 1 m ends at 4.4 m/s). The app lands on the drone's own
    // estimate, which has had no pose since the ground died: on the real firmware its
    // landing trajectory has ended (motors off) up to 0.09 m above the floor, a drop
    // the last 0.15 m allow.
    let fastest = seen
        .windows(13)
        .filter(|w| w[0].1[2] > BLIND_TOUCHDOWN_ALLOWANCE_M)
        .map(|w| (w[0].1[2] - w[12].1[2]) / (w[12].0 - w[0].0))
        .fold(0.0, f64::max);
    let profile: Vec<String> = seen
        .iter()
        .step_by(12)
        .map(|(t, p)| format!("{t:.1}:{:.3}", p[2]))
        .collect();
    assert!(fastest < 1.0, "descended at {fastest:.2} m/s: {profile:?}");
    let case1 = groundstation::scene::Scene::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/case1.toml"),
    )
    .expect("case1");
    use groundstation::scene::ClearanceMap;
    let least = seen
        .iter()
        .map(|(_, p)| case1.clearance_m([p[0], p[1]]))
        .fold(f64::INFINITY, f64::min);
    assert!(least >= 0.05, "came within {least:.3} m of a wall");
    let info = supervisor_state(crtp).expect("the supervisor answers");
    let locked = groundstation::link::crtp::supervisor_bits::LOCKED;
    assert!(info & locked != 0, "not locked: {info:#06x}");
}

/// A true track as [`vicon_tee`] records it: (time s, position m) samples.
pub type Track = std::sync::Arc<std::sync::Mutex<Vec<(f64, [f64; 3])>>>;
/// A flag shared with a helper thread (stop it, or it says what it did).
pub type Flag = std::sync::Arc<std::sync::atomic::AtomicBool>;

/// The true track, as the SITL process's Vicon stream shows it, recorded on its way to
/// `fly`: bound on `from` (where the SITL sends), forwarded to `to` (where `fly`
/// listens). Each sample: time on the mocap's clock (frame number at 120 Hz) and
/// position, m. Runs until `stop`.
pub fn vicon_tee(from: u16, to: u16) -> (Track, Flag) {
    let (track, stop, _) = vicon_tee_with_cut(from, to, None);
    (track, stop)
}

/// [`vicon_tee`] that stops forwarding (the track goes on) `cut_after_s` after the drone
/// first reached 0.9 m, when given; the third handle says whether it has cut.
pub fn vicon_tee_with_cut(from: u16, to: u16, cut_after_s: Option<f64>) -> (Track, Flag, Flag) {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    let socket = std::net::UdpSocket::bind(("127.0.0.1", from)).expect("the tee's port");
    socket
        .set_read_timeout(Some(std::time::Duration::from_millis(20)))
        .expect("timeout");
    let track = Arc::new(Mutex::new(Vec::new()));
    let stop = Arc::new(AtomicBool::new(false));
    let cut = Arc::new(AtomicBool::new(false));
    let (t, done, cutting) = (track.clone(), stop.clone(), cut.clone());
    std::thread::spawn(move || {
        let mut buf = [0u8; 1024];
        let mut first = None;
        let mut cruise_s: Option<f64> = None;
        while !done.load(Ordering::Relaxed) {
            let Ok(n) = socket.recv(&mut buf) else {
                continue;
            };
            if !cutting.load(Ordering::Relaxed) {
                let _ = socket.send_to(&buf[..n], ("127.0.0.1", to));
            }
            if let Ok(d) = groundstation::mocap::vicon::parse_datagram(&buf[..n]) {
                if let Some(o) = d.objects.first() {
                    let f0 = *first.get_or_insert(d.frame_number);
                    let sample = (
                        f64::from(d.frame_number.wrapping_sub(f0)) / 120.0,
                        o.translation_mm.map(|mm| mm / 1000.0),
                    );
                    if sample.1[2] > 0.9 && cruise_s.is_none() {
                        cruise_s = Some(sample.0);
                    }
                    if let (Some(after), Some(c)) = (cut_after_s, cruise_s) {
                        if sample.0 >= c + after {
                            cutting.store(true, Ordering::Relaxed);
                        }
                    }
                    if let Ok(mut t) = t.lock() {
                        t.push(sample);
                    }
                }
            }
        }
    });
    (track, stop, cut)
}

/// Of a true track, the landing after a blackout: the largest horizontal distance, m,
/// between any two frames below `below_m` that come after the drone first climbed above
/// 0.5 m (the final descent and touchdown, whoever flew them), and the track's least
/// clearance in `scene`, m.
pub fn landing_excursion(
    track: &[(f64, [f64; 3])],
    scene: &groundstation::scene::Scene,
    below_m: f64,
) -> (f64, f64) {
    use groundstation::scene::ClearanceMap;
    let airborne = track
        .iter()
        .position(|(_, p)| p[2] > 0.5)
        .unwrap_or(track.len());
    let low: Vec<[f64; 3]> = track[airborne..]
        .iter()
        .map(|(_, p)| *p)
        .filter(|p| p[2] < below_m)
        .collect();
    let mut excursion: f64 = 0.0;
    for a in &low {
        for b in &low {
            excursion = excursion.max((a[0] - b[0]).hypot(a[1] - b[1]));
        }
    }
    let least = track
        .iter()
        .map(|(_, p)| scene.clearance_m([p[0], p[1]]))
        .fold(f64::INFINITY, f64::min);
    (excursion, least)
}

/// Of a true track, how fast the drone met the floor: the largest downward speed, m/s,
/// over 50 ms (six frames at 120 Hz) while below 0.3 m, after it first climbed above
/// 0.5 m. A landing comes down at its 0.25–0.4 m/s; a cut 0.1 m up hits at 1.4 m/s; a
/// cut at flight height at 4–5 m/s.
pub fn touchdown_speed(track: &[(f64, [f64; 3])]) -> f64 {
    let airborne = track
        .iter()
        .position(|(_, p)| p[2] > 0.5)
        .unwrap_or(track.len());
    track[airborne..]
        .windows(7)
        .filter(|w| w[6].1[2] < 0.3)
        .map(|w| (w[0].1[2] - w[6].1[2]) / (w[6].0 - w[0].0).max(1e-6))
        .fold(0.0, f64::max)
}

/// The native firmware binary named by `GS_FIRMWARE_BIN`.
pub fn firmware_bin() -> String {
    std::env::var("GS_FIRMWARE_BIN").unwrap_or_else(|_| {
        panic!("GS_FIRMWARE_BIN is not set: build the native firmware with firmware-config/build.sh sitl and point it at the binary")
    })
}

/// `groundstation sitl --scene SCENE --firmware …` on free loopback ports, waited for
/// until the firmware has found its gyro bias ("ready to fly"); the process and its CRTP
/// and Vicon ports.
pub fn firmware_sitl(bin: &str, dir: &std::path::Path, scene: &str) -> (Killed, u16, u16) {
    firmware_sitl_with(bin, dir, scene, &[])
}

/// [`firmware_sitl`] with `extra` arguments (a start, a seed).
pub fn firmware_sitl_with(
    bin: &str,
    dir: &std::path::Path,
    scene: &str,
    extra: &[&str],
) -> (Killed, u16, u16) {
    let (crtp, vicon) = (free_port(), free_port());
    let mut child = Killed(
        Command::new(bin)
            .args(["sitl", "--scene", scene, "--firmware", &firmware_bin()])
            .args(extra)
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
        for line in std::io::BufRead::lines(std::io::BufReader::new(stderr)).map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let mut said = Vec::new();
    loop {
        match rx.recv_timeout(std::time::Duration::from_secs(20)) {
            Ok(line) if line.contains("ready to fly") => break,
            Ok(line) => said.push(line),
            Err(_) => panic!("the firmware never got ready:\n{}", said.join("\n")),
        }
    }
    (child, crtp, vicon)
}
