//! One mission shared by several ground stations over the mission bus (Zenoh, the
//! `zenoh` feature), each process flying the swarm file's drones that name it:
//! - lock-step in the SITL, two processes on loopback fly the eight-drone crossing of
//!   case1 exactly as one process flies it (every drone's separation layer sees the same
//!   neighbours at the same tick, so every figure agrees to the last bit);
//! - paced in real time, two stations, each with its own simulator, link and Vicon port,
//!   learn of the other's drone only over the bus, and their crossing keeps apart;
//! - the station options refuse, in one line, a file without stations, a station no
//!   drone names, and (without the feature) a build with no bus.

use std::path::Path;
#[cfg(feature = "zenoh")]
use std::process::Command;
use std::process::Output;

use crate::cli_support::{assert_bad_input, groundstation};

#[cfg(feature = "zenoh")]
fn repo(path: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// Reads the summary JSON `path` written by `out`'s run.
#[cfg(feature = "zenoh")]
fn summary(out: &Output, path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|_| {
        panic!(
            "no summary {}: {}\n{}",
            path.display(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    serde_json::from_str(&text).expect("json")
}

/// Runs `groundstation` with `args` in `dir`, in the background.
#[cfg(feature = "zenoh")]
fn spawn(args: &[String], dir: &Path) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args(args)
        .current_dir(dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("binary runs")
}

#[cfg(feature = "zenoh")]
fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| (*s).to_string()).collect()
}

#[cfg(feature = "zenoh")]
#[test]
fn two_ground_stations_on_zenoh_fly_the_eight_drone_crossing_exactly_as_one_process() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = repo("swarms/case1-swarm8-stations.toml");
    let file = file.to_str().expect("utf-8 path");
    let fly = ["fly", "--scene", "case1", "--fast", "--swarm", file];
    let one_json = dir.path().join("one.json");
    let mut args = strings(&fly);
    args.extend(["--summary-json".into(), one_json.display().to_string()]);
    let out = Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args(&args)
        .current_dir(dir.path())
        .output()
        .expect("runs");
    let one = summary(&out, &one_json);
    assert_eq!(one["reached_goal"], true, "{one}");
    let endpoint = format!("tcp/127.0.0.1:{}", crate::sitl_support::free_tcp_port());
    let stations: Vec<_> = [("east", "--zenoh-listen"), ("west", "--zenoh-connect")]
        .into_iter()
        .map(|(name, how)| {
            let json = dir.path().join(format!("{name}.json"));
            let mut args = strings(&fly);
            args.extend(
                ["--station", name, how, &endpoint, "--summary-json"]
                    .iter()
                    .map(|s| (*s).to_string()),
            );
            args.push(json.display().to_string());
            (spawn(&args, dir.path()), json)
        })
        .collect();
    let by_name = |s: &serde_json::Value| -> Vec<(String, serde_json::Value)> {
        s["drones"]
            .as_array()
            .expect("drones")
            .iter()
            .map(|d| (d["name"].as_str().expect("name").to_string(), d.clone()))
            .collect()
    };
    let whole = by_name(&one);
    let mut flown = Vec::new();
    for (child, json) in stations {
        let out = child.wait_with_output().expect("station runs");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let s = summary(&out, &json);
        assert_eq!(s["drones"].as_array().expect("drones").len(), 4, "{s}");
        assert_eq!(s["min_separation_m"], one["min_separation_m"], "{s}");
        for (name, d) in by_name(&s) {
            let (_, same) = whole.iter().find(|(n, _)| *n == name).expect("in the file");
            for key in ["reached_goal", "min_clearance_m", "failsafes"] {
                assert_eq!(d[key], same[key], "{name}.{key}");
            }
            flown.push(name);
        }
    }
    flown.sort();
    assert_eq!(flown, (1..=8).map(|i| format!("cf{i}")).collect::<Vec<_>>());
    // Each station recorded its own drones, in its own mission record.
    let records = crate::cli_support::flight_records(dir.path()).len();
    assert_eq!(records, 3, "one record per process");
    merged_records_match_one_process(dir.path());
}

/// Merged, the two stations' records in `dir/logs` are the mission's one record: every
/// drone's estimates as the one process recorded them.
#[cfg(feature = "zenoh")]
fn merged_records_match_one_process(dir: &Path) {
    let logs = crate::cli_support::flight_records(dir);
    let named = |suffix: &str| {
        logs.iter()
            .find(|p| p.to_string_lossy().ends_with(suffix))
            .unwrap_or_else(|| panic!("no record *{suffix} in {logs:?}"))
            .clone()
    };
    let (east, west, whole) = (
        named("-east.mcap"),
        named("-west.mcap"),
        named("-swarm8.mcap"),
    );
    let merged = dir.join("mission.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args([
            "merge".as_ref(),
            east.as_os_str(),
            west.as_os_str(),
            "--out".as_ref(),
            merged.as_os_str(),
        ])
        .output()
        .expect("merge runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let estimates = |log: &groundstation::record::FlightLog| -> Vec<groundstation::record::Record> {
        log.records
            .iter()
            .filter(|r| matches!(r, groundstation::record::Record::Estimate { .. }))
            .cloned()
            .collect()
    };
    let mut mission = groundstation::record::read_mission(&merged).expect("merged reads");
    let mut one = groundstation::record::read_mission(&whole).expect("one reads");
    mission.sort_by(|a, b| a.0.cmp(&b.0));
    one.sort_by(|a, b| a.0.cmp(&b.0));
    assert_eq!(mission.len(), 8);
    for ((name, log), (same, whole_log)) in mission.iter().zip(&one) {
        assert_eq!(name, same);
        let (a, b) = (estimates(log), estimates(whole_log));
        assert!(!a.is_empty(), "{name}: no estimates");
        assert_eq!(
            a, b,
            "{name}: the merged estimates differ from one process's"
        );
    }
}

#[cfg(feature = "zenoh")]
#[test]
fn two_paced_stations_each_with_its_own_mocap_keep_their_drones_apart_over_zenoh() {
    use crate::sitl_support::{free_port, swarm_drone_sitl};
    let bin = env!("CARGO_BIN_EXE_groundstation");
    let dir = tempfile::tempdir().expect("tempdir");
    let drones = [
        ("cf1", "east", [-1.6, -1.1], [1.6, 1.1]),
        ("cf2", "west", [1.6, 1.1], [-1.6, -1.1]),
    ];
    let mut sims = Vec::new();
    let mut vicons = Vec::new();
    let mut swarm = String::new();
    for (i, (name, station, start, goal)) in drones.iter().enumerate() {
        let (crtp, vicon) = (free_port(), free_port());
        let args = [
            "--crtp".to_string(),
            format!("127.0.0.1:{crtp}"),
            "--vicon".to_string(),
            format!("127.0.0.1:{vicon}"),
        ];
        sims.push(swarm_drone_sitl(bin, dir.path(), i, name, *start, &args));
        vicons.push(vicon);
        swarm.push_str(&format!(
            "[[drone]]\nname = \"{name}\"\nstation = \"{station}\"\nuri = \"udp://127.0.0.1:{crtp}\"\nstart = [{}, {}]\ngoal = [{}, {}]\n\n",
            start[0], start[1], goal[0], goal[1]
        ));
    }
    let file = dir.path().join("stations.toml");
    std::fs::write(&file, swarm).expect("swarm file");
    std::thread::sleep(std::time::Duration::from_millis(500));
    let endpoint = format!("tcp/127.0.0.1:{}", crate::sitl_support::free_tcp_port());
    let stations: Vec<_> = drones
        .iter()
        .zip(&vicons)
        .zip(["--zenoh-listen", "--zenoh-connect"])
        .map(|(((_, station, _, _), vicon), how)| {
            let json = dir.path().join(format!("{station}.json"));
            let args: Vec<String> = [
                "fly",
                "--scene",
                "case1",
                "--swarm",
                file.to_str().expect("utf-8 path"),
                "--station",
                station,
                "--mocap",
                &format!("vicon://127.0.0.1:{vicon}"),
                how,
                &endpoint,
                "--summary-json",
                json.to_str().expect("utf-8 path"),
            ]
            .iter()
            .map(|s| (*s).to_string())
            .collect();
            (spawn(&args, dir.path()), json)
        })
        .collect();
    for (child, json) in stations {
        let out = child.wait_with_output().expect("station runs");
        let s = summary(&out, &json);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(s["reached_goal"], true, "{s}\n{stderr}");
        let d = &s["drones"][0];
        assert!(
            d["min_clearance_m"].as_f64().expect("number") >= 0.05,
            "{d}"
        );
        // One drone per station: the least separation can only be against the other
        // station's drone, known over the bus alone (a number, not the null of none).
        let sep = s["min_separation_m"].as_f64();
        assert!(sep.is_some_and(|m| m >= 0.1), "{s}\n{stderr}");
    }
    drop(sims);
}

/// A swarm file with its stations named, or not.
fn write_swarm(dir: &Path, name: &str, stations: [Option<&str>; 2]) -> std::path::PathBuf {
    let mut text = String::new();
    for ((name, start, goal), station) in [
        ("cf1", "[-1.6, -1.1]", "[1.6, 1.1]"),
        ("cf2", "[1.6, 1.1]", "[-1.6, -1.1]"),
    ]
    .into_iter()
    .zip(stations)
    {
        text.push_str(&format!(
            "[[drone]]\nname = \"{name}\"\nuri = \"sitl\"\nstart = {start}\ngoal = {goal}\n"
        ));
        if let Some(s) = station {
            text.push_str(&format!("station = \"{s}\"\n"));
        }
        text.push('\n');
    }
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, text).expect("swarm file");
    file
}

#[test]
fn the_station_options_refuse_what_cannot_be_shared_in_one_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let fly = |file: &Path, station: &str| -> Output {
        let f = file.to_str().expect("utf-8 path");
        groundstation(
            &[
                "fly",
                "--scene",
                "case1",
                "--fast",
                "--swarm",
                f,
                "--station",
                station,
            ],
            dir.path(),
        )
    };
    let unnamed = write_swarm(dir.path(), "unnamed", [Some("east"), None]);
    let line = assert_bad_input(&fly(&unnamed, "east"), "a drone without a station");
    assert!(line.contains("drone[1].station: missing"), "{line}");
    let named = write_swarm(dir.path(), "named", [Some("east"), Some("west")]);
    let line = assert_bad_input(&fly(&named, "north"), "a station no drone names");
    assert!(
        line.contains("no drone names station \"north\"") && line.contains("east, west"),
        "{line}"
    );
    let bad = write_swarm(dir.path(), "bad", [Some("east"), Some("we st")]);
    let line = assert_bad_input(&fly(&bad, "east"), "a malformed station");
    assert!(line.contains("drone[1].station"), "{line}");
    #[cfg(not(feature = "zenoh"))]
    {
        let line = assert_bad_input(&fly(&named, "east"), "no bus in this build");
        assert!(line.contains("--features zenoh"), "{line}");
    }
}
