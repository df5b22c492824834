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

use std::process::Command;

use crate::sitl_support::{
    assert_reached_the_goal, firmware_sitl, fly_through_a_blackout, kill_in_cruise,
};

fn fly_on_the_firmware(scene: &str, mode: &str, toc_cache: &std::path::Path) -> serde_json::Value {
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let (_sitl, crtp, vicon) = firmware_sitl(bin, dir.path(), scene);
    let summary = dir.path().join("summary.json");
    let out = Command::new(bin)
        .args(["fly", "--scene", scene, "--mode", mode])
        .args(["--uri", &format!("udp://127.0.0.1:{crtp}")])
        .args(["--mocap", &format!("vicon://127.0.0.1:{vicon}")])
        .args(["--summary-json", summary.to_str().expect("utf-8")])
        .env("GROUNDSTATION_TOC_CACHE", toc_cache)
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
    // The emulation tracks case1 / case2 at 0.02–0.03 m RMS (docs/firmware.md, "The real firmware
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
fn the_real_firmware_flies_case1_and_case2_and_its_toc_comes_from_the_cache_the_second_time() {
    // Each flight is a fresh firmware (the e-stop watchdog locks the first once its
    // ground station has gone); the second finds the first's TOC, by its CRC, on disk.
    let cache = tempfile::tempdir().expect("tempdir");
    let first = fly_on_the_firmware("case1", "trajectory", cache.path());
    assert_a_clean_flight(&first);
    assert_eq!(
        first["link"]["toc_cache"]["misses"].as_u64(),
        Some(1),
        "{first}"
    );
    let second = fly_on_the_firmware("case2", "reactive", cache.path());
    assert_a_clean_flight(&second);
    assert_eq!(
        (
            second["link"]["toc_cache"]["hits"].as_u64(),
            second["link"]["toc_cache"]["misses"].as_u64()
        ),
        (Some(1), Some(0)),
        "{second}"
    );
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

/// Starts of case1 for the fault cells (the scene's own first).
const FAULT_STARTS: [[f64; 2]; 5] = [
    [-1.6, -1.1],
    [-1.6, 1.1],
    [-1.7, 0.0],
    [0.0, -1.2],
    [-0.3, -1.0],
];

/// A fault of the matrix below.
#[derive(Debug, Clone, Copy)]
enum Fault {
    /// Every CRTP datagram dropped both ways for this long, 7 s after the first thrust.
    Blackout(f64),
    /// The same, for good.
    BlackoutForGood,
    /// `fly` killed (SIGKILL) a second into following.
    GroundKilled,
    /// The Vicon stream cut for good 3 s after the drone first reached 0.9 m.
    MocapLost,
    /// Two Ctrl-C a second into following: the operator's latching emergency stop.
    EmergencyStop,
}

/// The supervisor's bits over `crtp`, asked until they show `bit` or 10 s pass (a
/// drone left to the app lands for about 4.5 s and locks 1 s later).
fn supervisor_bits_within(crtp: u16, bit: u16) -> Option<u16> {
    let until = std::time::Instant::now() + std::time::Duration::from_secs(10);
    let mut last = None;
    while std::time::Instant::now() < until {
        last = crate::sitl_support::supervisor_state(crtp);
        if last.is_some_and(|b| b & bit != 0) {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    last
}

/// `fly` against `crtp` / `mocap`, signalled `signals` (e.g. `["-INT", "-INT"]`) one
/// second into following, 0.3 s apart; returns once it has exited.
fn fly_and_signal(bin: &str, dir: &std::path::Path, crtp: u16, mocap: u16, signals: &[&str]) {
    use std::io::BufRead;
    let mut fly = crate::sitl_support::Killed(
        Command::new(bin)
            .args(["fly", "--scene", "case1"])
            .args(["--uri", &format!("udp://127.0.0.1:{crtp}")])
            .args(["--mocap", &format!("vicon://127.0.0.1:{mocap}")])
            .current_dir(dir)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("fly starts"),
    );
    let stderr = fly.0.stderr.take().expect("stderr");
    let mut lines = std::io::BufReader::new(stderr)
        .lines()
        .map_while(Result::ok);
    assert!(
        lines.any(|l| l.contains("→ Following")),
        "fly never started following"
    );
    std::thread::sleep(std::time::Duration::from_secs(1));
    for signal in signals {
        let _ = Command::new("kill")
            .args([*signal, fly.0.id().to_string().as_str()])
            .status();
        std::thread::sleep(std::time::Duration::from_millis(300));
    }
    // Drain its output so it never blocks on a full pipe, then wait for it.
    for _ in lines {}
    let _ = fly.0.wait();
}

/// One fault cell from `start`: flies it with the Vicon stream recorded, and checks the
/// end the fault table of docs/firmware.md writes down for it. Returns a line for the table.
fn fault_cell(fault: Fault, start: [f64; 2]) -> String {
    use crate::sitl_support::{
        assert_a_blackout_ended_as_it_must, blackout_flight, firmware_sitl_with, free_port,
        landing_excursion,
    };
    use groundstation::link::crtp::supervisor_bits::LOCKED;
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let start_arg = format!("--start={},{}", start[0], start[1]);
    // `GS_SEED=N` draws other sensor noise and gyro bias (the flights are otherwise
    // repeatable: the physics steps in lock-step with the firmware).
    let seed_arg = format!(
        "--seed={}",
        std::env::var("GS_SEED").unwrap_or_else(|_| "0".into())
    );
    // The firmware's console, kept with the cell (`GS_KEEP_DIR=1`): its loop-rate
    // warnings say whether the host kept the lock-step physics in real time.
    let console = dir.path().join("console.txt");
    let console_arg = format!("--firmware-console={}", console.display());
    let (_sitl, crtp, vicon) = firmware_sitl_with(
        bin,
        dir.path(),
        "case1",
        &[&start_arg, &seed_arg, &console_arg],
    );
    let to = free_port();
    let cut_after = matches!(fault, Fault::MocapLost).then_some(3.0);
    let (track, stop, _cut) = crate::sitl_support::vicon_tee_with_cut(vicon, to, cut_after);
    let case1 = groundstation::scene::Scene::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/case1.toml"),
    )
    .expect("case1");
    let mut notes = String::new();
    match fault {
        Fault::Blackout(s) => {
            let json = blackout_flight(bin, dir.path(), crtp, to, s);
            assert_a_blackout_ended_as_it_must(&json);
        }
        Fault::BlackoutForGood => {
            let json = blackout_flight(bin, dir.path(), crtp, to, 1e6);
            let failsafes = json["failsafes"].to_string();
            assert!(failsafes.contains("radio silent"), "{json}");
        }
        Fault::GroundKilled => fly_and_signal(bin, dir.path(), crtp, to, &["-KILL"]),
        Fault::EmergencyStop => fly_and_signal(bin, dir.path(), crtp, to, &["-INT", "-INT"]),
        Fault::MocapLost => {
            // The tee forwards until the cut; the track goes on being recorded.
            let summary = dir.path().join("summary.json");
            let _ = Command::new(bin)
                .args(["fly", "--scene", "case1"])
                .args(["--uri", &format!("udp://127.0.0.1:{crtp}")])
                .args(["--mocap", &format!("vicon://127.0.0.1:{to}")])
                .args(["--summary-json", summary.to_str().expect("utf-8")])
                .current_dir(dir.path())
                .output()
                .expect("fly runs");
            let json: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary"))
                    .expect("json");
            let failsafes = json["failsafes"].to_string();
            assert!(failsafes.contains("mocap"), "{json}");
            notes = json["events"]
                .as_array()
                .map(|e| {
                    e.iter()
                        .map(|e| e["to"].to_string())
                        .collect::<Vec<_>>()
                        .join("→")
                })
                .unwrap_or_default();
        }
    }
    // Where every cell ends: on the floor, clear of every wall, locked (the e-stop
    // watchdog runs out after the ground stops feeding it, or the stop latched).
    let bits = supervisor_bits_within(crtp, LOCKED);
    std::thread::sleep(std::time::Duration::from_millis(300));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let track = track.lock().expect("track").clone();
    let (excursion, least) = landing_excursion(&track, &case1, 0.35);
    let touchdown = crate::sitl_support::touchdown_speed(&track);
    let end = track.last().map_or([f64::NAN; 3], |t| t.1);
    let slow_loops = firmware_rate_warnings(&console);
    let line = format!(
        "{fault:?} from ({:.1}, {:.1}): end z {:.3} m, touchdown {touchdown:.2} m/s, least clearance {least:.3} m, landing excursion {excursion:.3} m, supervisor {}, firmware loop-rate warnings {slow_loops}{}",
        start[0],
        start[1],
        end[2],
        bits.map_or("silent".into(), |b| format!("{b:#06x}")),
        if notes.is_empty() { String::new() } else { format!(", {notes}") }
    );
    println!("{line}");
    // `GS_KEEP_DIR=1` keeps each cell's folder (its flight record under logs/) with the
    // true track beside it, `track.csv` (t s, x, y, z m), for a look at a failed cell.
    if std::env::var_os("GS_KEEP_DIR").is_some() {
        keep_cell(dir, &track);
    }
    // `GS_NO_ASSERT=1` runs every cell to the end, for the table.
    if std::env::var_os("GS_NO_ASSERT").is_some() {
        return line;
    }
    assert!(end[2] < 0.05, "not on the floor: {line}");
    // On the floor is not landed: a drop from more than ~0.1 m is a crash, except where
    // the table writes one down (the latching e-stop stops the motors in the air).
    if !matches!(fault, Fault::EmergencyStop) {
        assert!(touchdown < 1.5, "it fell to the floor: {line}");
    }
    assert!(least >= 0.05, "within a robot radius of a wall: {line}");
    assert!(bits.is_some_and(|b| b & LOCKED != 0), "not locked: {line}");
    line
}

/// Keeps a cell's folder (its record under logs/, the firmware's console) and writes its
/// true track beside it, `track.csv` (t s, x, y, z m).
fn keep_cell(dir: tempfile::TempDir, track: &[(f64, [f64; 3])]) {
    let csv: String = track
        .iter()
        .map(|(t, p)| format!("{t:.3},{:.4},{:.4},{:.4}\n", p[0], p[1], p[2]))
        .collect();
    let kept = dir.keep();
    std::fs::write(kept.join("track.csv"), csv).expect("track.csv");
    println!("kept {}", kept.display());
}

/// The firmware's own warnings that its stabilizer or Kalman loop ran off rate, in its
/// console: one at start-up is usual. Many mean the physics server did not deliver its
/// 1 000 IMU samples a second, and the firmware, whose clock is the wall clock, may have
/// integrated its estimate on the wrong time base (docs/firmware.md: of 15 killed-ground
/// runs with 1–15 warnings, the one whose loop ran at 756 Hz flew 7 m out of the arena).
fn firmware_rate_warnings(console: &std::path::Path) -> usize {
    std::fs::read_to_string(console).map_or(0, |text| {
        text.lines()
            .filter(|l| l.contains("rate off") || l.contains("rate is off"))
            .count()
    })
}

/// Every fault cell of the table in docs/firmware.md on the real firmware with the app, from five
/// starts each (`GS_STARTS=N` for fewer; `GS_FAULTS=killed,mocap` for some of the
/// cells: blackout1, blackout3, forgood, killed, mocap, estop; `GS_SEED=N` for other
/// sensor noise; `GS_KEEP_DIR=1` keeps each
/// cell's record and true track, `GS_NO_ASSERT=1` runs on past a failed cell): a
/// measurement, run by hand,
/// `GS_FIRMWARE_BIN=… cargo test --test main flight_firmware::every_fault -- --ignored --nocapture`.
#[test]
#[ignore = "a measurement: 6 faults × 5 starts on the real firmware, about 15 minutes"]
fn every_fault_cell_on_the_real_firmware_ends_where_the_table_says() {
    let n: usize = std::env::var("GS_STARTS").map_or(5, |s| s.parse().expect("GS_STARTS"));
    let faults = [
        ("blackout1", Fault::Blackout(1.0)),
        ("blackout3", Fault::Blackout(3.0)),
        ("forgood", Fault::BlackoutForGood),
        ("killed", Fault::GroundKilled),
        ("mocap", Fault::MocapLost),
        ("estop", Fault::EmergencyStop),
    ];
    let chosen = std::env::var("GS_FAULTS").ok();
    let mut lines = Vec::new();
    for (name, fault) in faults {
        if chosen
            .as_ref()
            .is_some_and(|c| !c.split(',').any(|n| n == name))
        {
            continue;
        }
        for start in FAULT_STARTS.iter().take(n) {
            lines.push(fault_cell(fault, *start));
        }
    }
    println!("{}", lines.join("\n"));
}
