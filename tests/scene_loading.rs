//! The scene loader accepts every file that follows `scene-format.md` and rejects each
//! broken rule with one line naming the file, the key and the reason.

use std::io::Write;
use std::path::{Path, PathBuf};

use groundstation::scene::{Obstacle, Scene, SceneError};
use sha2::{Digest, Sha256};

const VALID: &str = r#"
name = "room"
description = "one of each obstacle kind"

[arena]
polygon = [[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 1.5]]

[[obstacles]]
kind = "circle"
center = [0.0, 0.2]
radius = 0.1524

[[obstacles]]
kind = "rectangle"
center = [0.6, -0.4]
size = [0.5, 0.3]
angle_deg = 30.0

[[obstacles]]
kind = "polygon"
points = [[-0.8, 0.4], [-0.2, 0.4], [-0.2, 0.6], [-0.8, 0.6]]

[goal]
position = [1.1, 1.1]
radius = 0.1

[flight]
start = [-1.1, -1.1]
height = 1.0
max_speed = 0.5
robot_radius = 0.05
margin = 0.05

[mesh]
max_edge = 0.05
"#;

fn write_scene(text: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("scene.toml");
    let mut f = std::fs::File::create(&path).expect("create");
    f.write_all(text.as_bytes()).expect("write");
    (dir, path)
}

/// Loads `text` from a file, expects an error, and checks it is one line that starts
/// with the file and names `key`.
fn rejection(text: &str, key: &str) -> String {
    let (_dir, path) = write_scene(text);
    let err = match Scene::load(&path) {
        Ok(_) => panic!("expected {key} to be rejected"),
        Err(e) => e,
    };
    let line = err.to_string();
    assert!(!line.contains('\n'), "not one line: {line}");
    let file = path.display().to_string();
    assert!(line.starts_with(&format!("{file}: ")), "no file in: {line}");
    assert!(
        line.contains(&format!(": {key}: ")),
        "no key {key} in: {line}"
    );
    line
}

/// `VALID` with one line replaced.
fn edit(from: &str, to: &str) -> String {
    assert!(VALID.contains(from), "{from} not in VALID");
    VALID.replacen(from, to, 1)
}

fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(format!("{name}.toml"))
}

#[test]
fn every_scene_file_in_scenes_is_listed_as_shipped() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
    let mut files: Vec<String> = std::fs::read_dir(&dir)
        .expect("scenes/")
        .filter_map(|e| {
            let name = e.ok()?.file_name().into_string().ok()?;
            name.strip_suffix(".toml").map(str::to_string)
        })
        .collect();
    files.sort();
    let mut listed: Vec<String> = groundstation::scene::SHIPPED_SCENES
        .iter()
        .map(|s| s.to_string())
        .collect();
    listed.sort();
    assert_eq!(files, listed);
}

#[test]
fn loads_every_shipped_scene() {
    for name in groundstation::scene::SHIPPED_SCENES {
        let path = shipped(name);
        let scene = Scene::load(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(scene.name, name);
        assert!(scene.flight.start.is_some(), "{name} has a start");
        let bytes = std::fs::read(&path).expect("readable");
        let hex: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(scene.sha256, hex);
        assert_eq!(scene.source, path.display().to_string());
    }
}

#[test]
fn case1_has_twelve_inch_cylinders_and_case2_has_concave_polygons() {
    let case1 = Scene::load(&shipped("case1")).expect("loads");
    assert!((5..=7).contains(&case1.obstacles.len()));
    for o in &case1.obstacles {
        assert!(
            matches!(o, Obstacle::Circle { radius_m, .. } if (radius_m - 0.1524).abs() < 1e-12)
        );
    }
    let case2 = Scene::load(&shipped("case2")).expect("loads");
    assert!(case2
        .obstacles
        .iter()
        .all(|o| matches!(o, Obstacle::Polygon { points } if points.len() >= 6)));
}

#[test]
fn loads_the_documented_example_with_every_key() {
    let scene = Scene::from_toml_str(VALID, "example").expect("valid");
    assert_eq!(scene.obstacles.len(), 3);
    assert_eq!(scene.mesh.max_edge_m, Some(0.05));
    assert_eq!(scene.flight.start, Some([-1.1, -1.1]));
    assert!(matches!(
        scene.obstacles[1],
        Obstacle::Rectangle { size_m: [0.5, 0.3], angle_deg, .. } if angle_deg == 30.0
    ));
}

#[test]
fn applies_documented_defaults() {
    let text = r#"
name = "bare"
[arena]
polygon = [[0, 0], [3, 0], [3, 2], [0, 2]]
[goal]
position = [2, 1]
"#;
    let scene = Scene::from_toml_str(text, "bare").expect("valid");
    assert_eq!(scene.goal.radius_m, 0.1);
    assert_eq!(scene.flight.start, None);
    assert_eq!(scene.flight.height_m, 1.0);
    assert_eq!(scene.flight.max_speed_m_s, 0.5);
    assert_eq!(scene.flight.robot_radius_m, 0.05);
    assert_eq!(scene.flight.margin_m, 0.05);
    assert_eq!(scene.mesh.max_edge_m, None);
    assert!(scene.obstacles.is_empty());
    assert!((scene.inflation_m() - 0.1).abs() < 1e-15);
}

#[test]
fn accepts_integer_coordinates_and_closed_rings_of_either_winding() {
    let text = edit(
        "polygon = [[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 1.5]]",
        "polygon = [[-2, -2], [-2, 2], [2, 2], [2, -2], [-2, -2]]",
    );
    let scene = Scene::from_toml_str(&text, "closed").expect("valid");
    assert_eq!(scene.arena.len(), 4);
}

#[test]
fn accepts_obstacles_that_overlap_each_other_and_cross_the_wall() {
    let text = format!(
        "{VALID}\n[[obstacles]]\nkind = \"circle\"\ncenter = [0.1, 0.25]\nradius = 0.2\n\n[[obstacles]]\nkind = \"rectangle\"\ncenter = [1.5, 0.0]\nsize = [0.4, 0.4]\n"
    );
    Scene::from_toml_str(&text, "overlaps").expect("valid");
}

#[test]
fn rejects_unknown_key_with_its_path() {
    let line = rejection(
        &edit("radius = 0.1524", "radius = 0.1524\ncolour = \"red\""),
        "obstacles[0].colour",
    );
    assert!(line.contains("unknown key"), "{line}");
}

#[test]
fn rejects_unknown_top_level_table() {
    rejection(&format!("{VALID}\n[lighting]\nlux = 300\n"), "lighting");
}

#[test]
fn rejects_unknown_obstacle_kind() {
    rejection(
        &edit("kind = \"circle\"", "kind = \"sphere\""),
        "obstacles[0].kind",
    );
}

#[test]
fn rejects_missing_goal() {
    let text = edit("[goal]\nposition = [1.1, 1.1]\nradius = 0.1\n", "");
    rejection(&text, "goal");
}

#[test]
fn rejects_missing_obstacle_radius() {
    rejection(&edit("radius = 0.1524\n", ""), "obstacles[0].radius");
}

#[test]
fn rejects_wrong_type_with_its_path() {
    rejection(
        &edit("radius = 0.1524", "radius = \"big\""),
        "obstacles[0].radius",
    );
}

#[test]
fn rejects_point_without_two_coordinates() {
    rejection(
        &edit("position = [1.1, 1.1]", "position = [1.1]"),
        "goal.position",
    );
}

#[test]
fn reports_toml_syntax_errors_with_their_line() {
    let (_dir, path) = write_scene("name = \"x\"\n[arena\npolygon = []\n");
    let line = Scene::load(&path).expect_err("bad TOML").to_string();
    assert!(!line.contains('\n'), "{line}");
    assert!(
        line.starts_with(&format!("{}: line 2", path.display())),
        "{line}"
    );
}

#[test]
fn reports_unreadable_files() {
    let err = Scene::load(Path::new("/nonexistent/scene.toml")).expect_err("no file");
    assert!(matches!(err, SceneError::Io { .. }));
    assert!(err.to_string().starts_with("/nonexistent/scene.toml: "));
}

#[test]
fn rejects_name_outside_the_pattern() {
    rejection(&edit("name = \"room\"", "name = \"Room 1\""), "name");
}

#[test]
fn rejects_nan_anywhere() {
    rejection(
        &edit("center = [0.0, 0.2]", "center = [nan, 0.2]"),
        "obstacles[0].center[0]",
    );
}

#[test]
fn rejects_infinite_numbers() {
    rejection(
        &edit("max_speed = 0.5", "max_speed = inf"),
        "flight.max_speed",
    );
}

#[test]
fn rejects_arena_with_fewer_than_three_points() {
    rejection(
        &edit(
            "polygon = [[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 1.5]]",
            "polygon = [[-1.5, -1.5], [1.5, -1.5]]",
        ),
        "arena.polygon",
    );
}

#[test]
fn rejects_self_crossing_arena() {
    let line = rejection(
        &edit(
            "polygon = [[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 1.5]]",
            "polygon = [[-1.5, -1.5], [1.5, 1.5], [1.5, -1.5], [-1.5, 1.5]]",
        ),
        "arena.polygon",
    );
    assert!(line.contains("not a simple polygon"), "{line}");
}

#[test]
fn rejects_self_crossing_obstacle_polygon() {
    rejection(
        &edit(
            "points = [[-0.8, 0.4], [-0.2, 0.4], [-0.2, 0.6], [-0.8, 0.6]]",
            "points = [[-0.8, 0.4], [-0.2, 0.6], [-0.2, 0.4], [-0.8, 0.6]]",
        ),
        "obstacles[2].points",
    );
}

#[test]
fn rejects_obstacle_wholly_outside_the_arena() {
    let line = rejection(
        &edit("center = [0.6, -0.4]", "center = [3.0, -0.4]"),
        "obstacles[1]",
    );
    assert!(line.contains("wholly outside"), "{line}");
}

#[test]
fn rejects_non_positive_radius() {
    rejection(
        &edit("radius = 0.1524", "radius = 0.0"),
        "obstacles[0].radius",
    );
}

#[test]
fn rejects_non_positive_size() {
    rejection(
        &edit("size = [0.5, 0.3]", "size = [0.5, -0.3]"),
        "obstacles[1].size",
    );
}

#[test]
fn rejects_non_positive_goal_radius() {
    rejection(&edit("radius = 0.1\n", "radius = 0\n"), "goal.radius");
}

#[test]
fn rejects_non_positive_height() {
    rejection(&edit("height = 1.0", "height = -1.0"), "flight.height");
}

#[test]
fn rejects_non_positive_speed() {
    rejection(
        &edit("max_speed = 0.5", "max_speed = 0"),
        "flight.max_speed",
    );
}

#[test]
fn rejects_non_positive_robot_radius() {
    rejection(
        &edit("robot_radius = 0.05", "robot_radius = 0"),
        "flight.robot_radius",
    );
}

#[test]
fn rejects_negative_margin() {
    rejection(&edit("margin = 0.05", "margin = -0.01"), "flight.margin");
}

#[test]
fn accepts_zero_margin() {
    Scene::from_toml_str(&edit("margin = 0.05", "margin = 0.0"), "zero").expect("valid");
}

#[test]
fn rejects_non_positive_max_edge() {
    rejection(&edit("max_edge = 0.05", "max_edge = 0"), "mesh.max_edge");
}

#[test]
fn rejects_goal_inside_obstacle() {
    let line = rejection(
        &edit("position = [1.1, 1.1]", "position = [0.0, 0.2]"),
        "goal.position",
    );
    assert!(line.contains("inside obstacles[0]"), "{line}");
}

#[test]
fn rejects_goal_inside_inflated_obstacle() {
    // 0.2 m from the cylinder's centre: outside it (0.1524) but within 0.1524 + 0.1.
    let line = rejection(
        &edit("position = [1.1, 1.1]", "position = [0.0, 0.4]"),
        "goal.position",
    );
    assert!(line.contains("inflated"), "{line}");
}

#[test]
fn rejects_goal_outside_the_arena() {
    let line = rejection(
        &edit("position = [1.1, 1.1]", "position = [2.0, 0.0]"),
        "goal.position",
    );
    assert!(line.contains("outside the arena"), "{line}");
}

#[test]
fn rejects_goal_within_the_margin_of_the_wall() {
    rejection(
        &edit("position = [1.1, 1.1]", "position = [1.45, 1.1]"),
        "goal.position",
    );
}

#[test]
fn rejects_start_inside_inflated_obstacle() {
    rejection(
        &edit("start = [-1.1, -1.1]", "start = [0.6, -0.2]"),
        "flight.start",
    );
}

#[test]
fn rejects_start_that_cannot_reach_the_goal() {
    // A wall across the room, leaving gaps narrower than twice the inflation.
    let text = format!(
        "{VALID}\n[[obstacles]]\nkind = \"rectangle\"\ncenter = [0.0, 0.85]\nsize = [2.9, 0.1]\nangle_deg = 0.0\n"
    );
    let line = rejection(&text, "flight.start");
    assert!(line.contains("cannot reach the goal"), "{line}");
}

#[test]
fn without_a_start_a_split_free_space_is_accepted() {
    let text = format!(
        "{VALID}\n[[obstacles]]\nkind = \"rectangle\"\ncenter = [0.0, 0.85]\nsize = [2.9, 0.1]\n"
    );
    let text = text.replace("start = [-1.1, -1.1]\n", "");
    Scene::from_toml_str(&text, "split").expect("valid without a start");
}

#[test]
fn the_scenes_compiled_into_the_binary_are_the_shipped_files() {
    for name in groundstation::scene::SHIPPED_SCENES {
        let file = std::fs::read_to_string(shipped(name)).expect("readable");
        let text = groundstation::scene::shipped_scene_text(name).expect("compiled in");
        assert_eq!(text, file, "{name}");
        let scene = Scene::shipped(name).expect("shipped").expect("valid");
        let loaded = Scene::load(&shipped(name)).expect("loads");
        assert_eq!(scene.sha256, loaded.sha256, "{name}");
        assert_eq!(scene.source, format!("{name} (shipped)"));
    }
    assert!(Scene::shipped("no-such-room").is_none());
}
