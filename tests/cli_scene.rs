//! What a user sees from `groundstation scene`: an occupancy grid becomes a scene file
//! that loads, meshes and plans; bad grids and bad goals are one-line errors, exit 2.

use crate::cli_support;

use cli_support::{assert_bad_input, groundstation, stdout_of};

/// A 16 × 12 Moving AI map: a room with a wall that has a door in it.
const ROOM_MAP: &str = "type octile\r\nheight 12\r\nwidth 16\r\nmap\r\n\
@@@@@@@@@@@@@@@@\r\n\
@..............@\r\n\
@..............@\r\n\
@.......@......@\r\n\
@.......@......@\r\n\
@.......@......@\r\n\
@.......@......@\r\n\
@.......@......@\r\n\
@..............@\r\n\
@..............@\r\n\
@..............@\r\n\
@@@@@@@@@@@@@@@@\r\n";

#[test]
fn an_occupancy_grid_becomes_a_scene_that_plans() {
    let dir = tempfile::tempdir().expect("tempdir");
    let map = dir.path().join("room.map");
    std::fs::write(&map, ROOM_MAP).expect("write map");
    let scene = dir.path().join("room.toml");
    // Cells of 0.25 m; row 0 is the top, so y grows upward from the bottom row.
    let out = groundstation(
        &[
            "scene",
            "from-grid",
            map.to_str().expect("utf-8"),
            "--cell",
            "0.25",
            "--goal",
            "3.4,1.4",
            "--start",
            "0.6,1.4",
            "-o",
            scene.to_str().expect("utf-8"),
        ],
        dir.path(),
    );
    stdout_of(&out, "from-grid");
    let out = groundstation(
        &["scene", "check", scene.to_str().expect("utf-8")],
        dir.path(),
    );
    assert!(stdout_of(&out, "check").contains("0 negative cotangent weights"));
    let field = dir.path().join("room.field");
    let out = groundstation(
        &[
            "plan",
            "--scene",
            scene.to_str().expect("utf-8"),
            "--out",
            field.to_str().expect("utf-8"),
        ],
        dir.path(),
    );
    stdout_of(&out, "plan");
    assert!(field.exists());
}

#[test]
fn from_grid_rejects_bad_grids_and_goals_in_one_line_writing_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let map = dir.path().join("room.map");
    std::fs::write(&map, ROOM_MAP).expect("write map");
    let broken = dir.path().join("broken.map");
    std::fs::write(&broken, "type octile\nheight 3\nwidth 3\nmap\n...\n..\n").expect("write");
    let scene = dir.path().join("out.toml");
    let s = scene.to_str().expect("utf-8");
    let cases: Vec<Vec<String>> = vec![
        // goal inside the wall of the map
        vec![
            "scene".into(),
            "from-grid".into(),
            map.display().to_string(),
            "--goal".into(),
            "0.1,0.1".into(),
            "-o".into(),
            s.into(),
        ],
        // truncated map
        vec![
            "scene".into(),
            "from-grid".into(),
            broken.display().to_string(),
            "--goal".into(),
            "0.3,0.3".into(),
            "-o".into(),
            s.into(),
        ],
        // missing file
        vec![
            "scene".into(),
            "from-grid".into(),
            dir.path().join("none.map").display().to_string(),
            "--goal".into(),
            "1,1".into(),
            "-o".into(),
            s.into(),
        ],
        // crop outside the map
        vec![
            "scene".into(),
            "from-grid".into(),
            map.display().to_string(),
            "--crop".into(),
            "10,10,20,20".into(),
            "--goal".into(),
            "1,1".into(),
            "-o".into(),
            s.into(),
        ],
    ];
    for args in cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = groundstation(&args, dir.path());
        assert_bad_input(&out, &format!("{args:?}"));
        assert!(!scene.exists(), "{args:?}: a scene was written");
    }
}
