//! Swarm files: the shipped ones load against their scenes, and each broken rule is one
//! line naming the file, the key (the drone's index) and the reason, as scene files do.

use std::path::Path;

use groundstation::scene::Scene;
use groundstation::swarm::{Swarm, SwarmError};

fn case1() -> Scene {
    Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/case1.toml")).expect("case1")
}

const GOOD: &str = r#"
[[drone]]
name = "cf1"
uri = "sitl"
start = [-1.6, -1.1]
goal = [1.6, 1.1]

[[drone]]
name = "cf2"
uri = "udp://127.0.0.1:19850"
mocap_object = "crazy2"
start = [1.6, 1.1]
goal = [-1.6, -1.1]
goal_radius = 0.15
max_speed = 0.3
"#;

/// `GOOD` with its second drone's `line` replaced by `with`.
fn broken(line: &str, with: &str) -> String {
    let (head, tail) = GOOD.split_at(GOOD.find("name = \"cf2\"").expect("cf2"));
    assert!(tail.contains(line), "{line}");
    format!("{head}{}", tail.replacen(line, with, 1))
}

fn error_of(text: &str) -> SwarmError {
    Swarm::from_toml_str(text, "test.toml", &case1()).expect_err("must be refused")
}

fn assert_one_line(e: &SwarmError) -> String {
    let message = e.to_string();
    assert!(!message.contains('\n'), "{message:?}");
    assert!(message.starts_with("test.toml: "), "{message}");
    message
}

/// `GOOD` with `line` of its second drone replaced by `with` is refused in one line
/// naming `key`; the line.
fn refused_at(line: &str, with: &str, key: &str) -> String {
    let e = error_of(&broken(line, with));
    let message = assert_one_line(&e);
    assert_eq!(e.key(), Some(key), "{message}");
    message
}

#[test]
fn loads_a_good_swarm_file_with_defaults_from_the_scene() {
    let scene = case1();
    let swarm = Swarm::from_toml_str(GOOD, "test.toml", &scene).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(swarm.drones.len(), 2);
    let (a, b) = (&swarm.drones[0], &swarm.drones[1]);
    assert_eq!(a.mocap_object(), "cf1");
    assert_eq!(b.mocap_object(), "crazy2");
    assert_eq!(a.goal(&scene).radius_m, scene.goal.radius_m);
    assert_eq!(b.goal(&scene).radius_m, 0.15);
    assert_eq!(a.max_speed_m_s(&scene), scene.flight.max_speed_m_s);
    assert_eq!(b.max_speed_m_s(&scene), 0.3);
    assert_eq!(a.height_m(&scene), scene.flight.height_m);
}

#[test]
fn the_fingerprint_follows_every_key_and_ignores_comments_and_layout() {
    // Ground stations sharing a mission compare it: the same file read twice, or with
    // other comments and spacing, agrees; a moved start does not.
    let scene = case1();
    let load = |text: &str| Swarm::from_toml_str(text, "t.toml", &scene).expect("loads");
    let base = load(GOOD).fingerprint();
    assert_eq!(base, load(GOOD).fingerprint());
    let respaced = format!("# another comment\n\n{}", GOOD.replace(" = ", "   =   "));
    assert_eq!(base, load(&respaced).fingerprint());
    let mut moved = load(GOOD);
    moved.drones[0].start[0] += 0.01;
    assert_ne!(base, moved.fingerprint());
    let mut stationed = load(GOOD);
    stationed.drones[1].station = Some("west".into());
    assert_ne!(base, stationed.fingerprint());
}

#[test]
fn loads_every_shipped_swarm_file() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("swarms");
    let mut count = 0;
    for entry in std::fs::read_dir(&dir).expect("swarms/") {
        let path = entry.expect("entry").path();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        // `<scene>-swarm<N>.toml` flies `scenes/<scene>.toml`.
        let scene_name = name.split("-swarm").next().expect("scene prefix");
        let scene = Scene::load(
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("scenes")
                .join(format!("{scene_name}.toml")),
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        Swarm::load(&path, &scene).unwrap_or_else(|e| panic!("{e}"));
        count += 1;
    }
    assert!(count >= 4, "{count} swarm files");
}

#[test]
fn rejects_an_unknown_key_naming_it() {
    let e = error_of(&broken("max_speed = 0.3", "max_sped = 0.3"));
    let message = assert_one_line(&e);
    assert!(
        message.contains("drone[1]: unknown field `max_sped`"),
        "{message}"
    );
    assert!(
        matches!(e, SwarmError::Syntax { line: 15, .. }),
        "{message}"
    );
    let e = error_of(&format!("{GOOD}\n[separation]\nmargin = 0.1\n"));
    let message = assert_one_line(&e);
    assert!(
        message.contains("separation: unknown field `margin`"),
        "{message}"
    );
}

#[test]
fn rejects_a_duplicate_name_naming_the_drone() {
    let message = refused_at("name = \"cf2\"", "name = \"cf1\"", "drone[1].name");
    assert!(message.contains("drone[0]"), "{message}");
}

#[test]
fn rejects_a_duplicate_mocap_object() {
    let with = "mocap_object = \"cf1\"";
    refused_at("mocap_object = \"crazy2\"", with, "drone[1].mocap_object");
}

#[test]
fn rejects_a_start_inside_an_obstacle_naming_the_drone() {
    // The cylinder at (0, −0.2).
    let message = refused_at(
        "start = [1.6, 1.1]",
        "start = [0.0, -0.2]",
        "drone[1].start",
    );
    assert!(
        message.contains("\"cf2\"") && message.contains("obstacles[2]"),
        "{message}"
    );
}

#[test]
fn rejects_a_start_outside_the_arena() {
    let message = refused_at("start = [1.6, 1.1]", "start = [2.5, 0.0]", "drone[1].start");
    assert!(message.contains("outside the arena"), "{message}");
}

#[test]
fn rejects_a_goal_inside_an_obstacle() {
    refused_at("goal = [-1.6, -1.1]", "goal = [1.1, 0.2]", "drone[1].goal");
}

#[test]
fn rejects_starts_closer_than_the_separation_distance() {
    refused_at(
        "start = [1.6, 1.1]",
        "start = [-1.55, -1.1]",
        "drone[1].start",
    );
}

#[test]
fn rejects_a_bad_uri_and_a_bad_separation_setting() {
    let e = error_of(&broken(
        "uri = \"udp://127.0.0.1:19850\"",
        "uri = \"carrier-pigeon\"",
    ));
    assert_one_line(&e);
    assert_eq!(e.key(), Some("drone[1].uri"));
    let e = error_of(&format!("{GOOD}\n[separation]\ngain_per_s = -1.0\n"));
    assert_one_line(&e);
    assert_eq!(e.key(), Some("separation.gain_per_s"));
}

#[test]
fn packed_poses_need_a_distinct_radio_id_per_drone_and_an_id_its_address_agrees_with() {
    let packed = |text: &str| format!("{text}\n[radio]\nposes = \"packed-broadcast\"\n");
    // By default the ids are the drones' places in the file plus one.
    let swarm = Swarm::from_toml_str(&packed(GOOD), "test.toml", &case1())
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        (swarm.drones[0].packed_id(0), swarm.drones[1].packed_id(1)),
        (1, 2)
    );
    let same = broken("max_speed = 0.3", "max_speed = 0.3\nradio_id = 1");
    let e = error_of(&packed(&same));
    let message = assert_one_line(&e);
    assert_eq!(e.key(), Some("drone[1].radio_id"), "{message}");
    assert!(
        message.contains("0x01") && message.contains("cf1"),
        "{message}"
    );
    // Unicast poses do not care.
    Swarm::from_toml_str(&same, "test.toml", &case1()).unwrap_or_else(|e| panic!("{e}"));
    // A radio URI's address gives the id, and a radio_id must agree with it.
    let radio = broken(
        "uri = \"udp://127.0.0.1:19850\"",
        "uri = \"radio://0/80/2M/E7E7E7E70A\"",
    );
    let swarm = Swarm::from_toml_str(&packed(&radio), "test.toml", &case1())
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(swarm.drones[1].packed_id(1), 0x0A);
    let contradicts = radio.replacen("max_speed = 0.3", "max_speed = 0.3\nradio_id = 11", 1);
    let e = error_of(&contradicts);
    let message = assert_one_line(&e);
    assert_eq!(e.key(), Some("drone[1].radio_id"), "{message}");
    assert!(message.contains("0x0A"), "{message}");
    let e = error_of(&format!("{GOOD}\n[radio]\nposes = \"smoke-signals\"\n"));
    assert_one_line(&e);
}

#[test]
fn rejects_a_file_without_drones() {
    let e = error_of("[separation]\nmargin_m = 0.1\n");
    assert_one_line(&e);
    assert_eq!(e.key(), Some("drone"));
}

fn shipped_swarm(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("swarms")
        .join(name)
        .display()
        .to_string()
}

#[test]
fn fly_refuses_the_swarm_combinations_it_does_not_fly() {
    use crate::cli_support::{assert_bad_input, groundstation};
    let dir = tempfile::tempdir().expect("tempdir");
    let swarm4 = shipped_swarm("case1-swarm4.toml");
    let paced = groundstation(&["fly", "--scene", "case1", "--swarm", &swarm4], dir.path());
    let line = assert_bad_input(&paced, "a paced swarm of sitl drones");
    assert!(
        line.contains("drone[0].uri") && line.contains("--fast"),
        "{line}"
    );
    let radio = dir.path().join("radio.toml");
    let text = std::fs::read_to_string(&swarm4).expect("swarm file");
    std::fs::write(
        &radio,
        text.replace("uri = \"sitl\"", "uri = \"udp://127.0.0.1:19850\""),
    )
    .expect("write");
    let radio = radio.display().to_string();
    let out = groundstation(
        &["fly", "--scene", "case1", "--swarm", &radio, "--fast"],
        dir.path(),
    );
    let line = assert_bad_input(&out, "--swarm --fast with a udp drone");
    assert!(
        line.contains("drone[0].uri") && line.contains("sitl"),
        "{line}"
    );
    let out = groundstation(&["fly", "--scene", "case1", "--swarm", &radio], dir.path());
    let line = assert_bad_input(&out, "a paced swarm without --mocap");
    assert!(line.contains("--mocap"), "{line}");
    let out = groundstation(
        &[
            "fly",
            "--scene",
            "case1",
            "--swarm",
            &radio,
            "--mocap",
            "natnet://127.0.0.1:1511?id=1",
        ],
        dir.path(),
    );
    let line = assert_bad_input(&out, "a paced swarm on one NatNet rigid body");
    assert!(line.contains("mocap_object"), "{line}");
    let packed = dir.path().join("packed.toml");
    std::fs::write(
        &packed,
        format!(
            "{}\n[radio]\nposes = \"packed-broadcast\"\n",
            std::fs::read_to_string(&radio).expect("swarm file")
        ),
    )
    .expect("write");
    let packed = packed.display().to_string();
    let out = groundstation(
        &[
            "fly",
            "--scene",
            "case1",
            "--swarm",
            &packed,
            "--mocap",
            "vicon://127.0.0.1:51001",
        ],
        dir.path(),
    );
    let line = assert_bad_input(&out, "packed broadcast poses over udp links");
    assert!(
        line.contains("drone[0].uri") && line.contains("radio://"),
        "{line}"
    );
    assert!(
        !dir.path().join("logs").exists(),
        "nothing is written on bad input"
    );
}

#[test]
fn fly_swarm_writes_a_summary_of_every_drone() {
    use crate::cli_support::{groundstation, stdout_of};
    let dir = tempfile::tempdir().expect("tempdir");
    let summary = dir.path().join("swarm.json");
    let out = groundstation(
        &[
            "fly",
            "--scene",
            "case1",
            "--swarm",
            "case1-swarm4",
            "--fast",
            "--model",
            "unlearned",
            "--summary-json",
            &summary.display().to_string(),
        ],
        dir.path(),
    );
    let stdout = stdout_of(&out, "fly --swarm");
    assert!(
        stdout.contains("swarm of 4: 4 reached their goals"),
        "{stdout}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary")).expect("JSON");
    assert_eq!(json["reached_goal"], true);
    assert!(json["min_separation_m"].as_f64().expect("number") >= 0.1);
    let drones = json["drones"].as_array().expect("drones");
    assert_eq!(drones.len(), 4);
    for d in drones {
        for key in ["name", "reached_goal", "min_clearance_m", "failsafes"] {
            assert!(d.get(key).is_some(), "{key} missing: {d}");
        }
    }
    let files: Vec<_> = std::fs::read_dir(dir.path().join("logs"))
        .expect("logs")
        .map(|e| e.expect("entry").path())
        .collect();
    let records: Vec<_> = files
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .cloned()
        .collect();
    assert_eq!(records.len(), 1, "one mission record: {files:?}");
    let fields = files
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "field"))
        .count();
    assert_eq!(fields, 4, "each drone's field beside the record: {files:?}");
    check_mission_record(&records[0], dir.path());
}

/// The 4-drone mission record of case1: refused as one flight, read drone by drone
/// (each its own goal, its own channels), reported with one picture of every path.
fn check_mission_record(record: &Path, dir: &Path) {
    use crate::cli_support::{groundstation, stdout_of};
    // A mission is not one flight: refused by name, read drone by drone.
    match groundstation::record::read_flight(record) {
        Err(groundstation::record::RecordError::Mission { drones, .. }) => {
            assert_eq!(drones, ["cf1", "cf2", "cf3", "cf4"]);
        }
        other => panic!("a mission read as one flight: {other:?}"),
    }
    let flights = groundstation::record::read_mission(record).expect("mission");
    assert_eq!(flights.len(), 4);
    let mut starts = Vec::new();
    for (name, log) in &flights {
        let meta = log
            .summary
            .metadata
            .as_ref()
            .expect("the drone's run metadata");
        assert!(
            meta.drones.is_empty(),
            "{name}: a drone's run is one flight"
        );
        let rows = log.ticks();
        assert!(rows.len() > 100, "{name}: {} ticks", rows.len());
        let first = rows
            .iter()
            .find_map(|r| r.position_m())
            .expect("a position");
        let last = rows
            .iter()
            .rev()
            .find_map(|r| r.position_m())
            .expect("a position");
        let goal = meta.scene.as_ref().expect("outline").goal;
        // Paths in the record are as the run saw them, from its working directory.
        let field = groundstation::field::Field::load(
            &dir.join(meta.field_file.as_deref().expect("the drone's field file")),
        )
        .expect("the drone's field loads");
        let value = |p: [f64; 2]| match groundstation::field::NavigationField::query(&field, p) {
            groundstation::field::FieldQuery::Inside { value, .. } => value,
            outside => panic!("{name}: {p:?} is outside its field: {outside:?}"),
        };
        let (at_goal, at_start) = (value(goal.position), value([first[0], first[1]]));
        assert!(
            at_goal < 0.1 * at_start,
            "{name}'s field is not planned to its goal: V = {at_goal} there, {at_start} at its start"
        );
        let to_goal = (last[0] - goal.position[0]).hypot(last[1] - goal.position[1]);
        assert!(
            to_goal < 0.15,
            "{name} ended {to_goal:.3} m from its own goal"
        );
        assert!(
            log.summary.messages_per_topic.contains_key("/estimate"),
            "{name}: its channels under their one-drone names: {:?}",
            log.summary.messages_per_topic.keys()
        );
        starts.push(first);
    }
    for (i, a) in starts.iter().enumerate() {
        for b in &starts[i + 1..] {
            assert!(
                (a[0] - b[0]).hypot(a[1] - b[1]) > 0.2,
                "two drones' records mixed up"
            );
        }
    }
    let out = groundstation(
        &["report", &record.display().to_string(), "--out", "plots"],
        dir,
    );
    let stdout = stdout_of(&out, "report of a mission");
    assert!(stdout.contains("mission: 4 drones"), "{stdout}");
    for name in ["cf1", "cf4"] {
        assert!(stdout.contains(&format!("== drone {name}")), "{stdout}");
    }
    // Each drone's goal error is to its own goal, not to the scene's.
    let errors: Vec<f64> = stdout
        .lines()
        .filter_map(|l| l.trim().strip_prefix("goal error"))
        .map(|v| v.trim().trim_end_matches(" m").parse().expect("a distance"))
        .collect();
    assert_eq!(errors.len(), 4, "{stdout}");
    assert!(errors.iter().all(|e| *e < 0.15), "{errors:?}\n{stdout}");
    assert!(dir.join("plots").read_dir().expect("plots").any(|e| e
        .expect("entry")
        .file_name()
        .to_string_lossy()
        .ends_with("-mission.png")));
    let unknown = groundstation(
        &["report", &record.display().to_string(), "--drone", "cf9"],
        dir,
    );
    let line = crate::cli_support::assert_bad_input(&unknown, "report --drone cf9");
    assert!(
        line.contains("cf1, cf2, cf3, cf4") && line.contains("cf9"),
        "{line}"
    );
}

#[test]
fn the_swarms_compiled_into_the_binary_are_the_shipped_files_and_load() {
    let mut files: Vec<String> =
        std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("swarms"))
            .expect("swarms/")
            .filter_map(|e| {
                e.ok()?
                    .file_name()
                    .into_string()
                    .ok()?
                    .strip_suffix(".toml")
                    .map(str::to_string)
            })
            .collect();
    files.sort();
    let mut listed: Vec<String> = groundstation::swarm::SHIPPED_SWARMS
        .iter()
        .map(|s| s.to_string())
        .collect();
    listed.sort();
    assert_eq!(files, listed);
    for name in groundstation::swarm::SHIPPED_SWARMS {
        let file =
            std::fs::read_to_string(shipped_swarm(&format!("{name}.toml"))).expect("readable");
        assert_eq!(
            groundstation::swarm::shipped_swarm_text(name),
            Some(file.as_str()),
            "{name}"
        );
        let scene_name = name.split('-').next().expect("scene prefix");
        let scene = Scene::shipped(scene_name)
            .expect("its scene")
            .expect("valid");
        Swarm::shipped(name, &scene)
            .expect("shipped")
            .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}
