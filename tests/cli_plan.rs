//! What a user sees from `groundstation plan` and `groundstation field`: files
//! written on success, one line and exit code 2 on bad input, with nothing written.

use crate::cli_support;

use cli_support::{assert_bad_input, groundstation, stdout_of};
use std::path::Path;

fn scene_path(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(format!("{name}.toml"))
        .display()
        .to_string()
}

#[test]
fn plan_writes_a_field_and_a_picture_that_field_commands_read() {
    let dir = tempfile::tempdir().expect("tempdir");
    let field = dir.path().join("case1.field");
    let out = groundstation(
        &[
            "plan",
            "--scene",
            &scene_path("case1"),
            "--out",
            field.to_str().expect("utf-8"),
        ],
        dir.path(),
    );
    let stdout = stdout_of(&out, "plan");
    assert!(stdout.contains("nodes"), "summary line: {stdout}");
    let png = std::fs::read(dir.path().join("case1.png")).expect("picture written");
    assert_eq!(&png[1..4], b"PNG");

    let csv = dir.path().join("csv");
    let out = groundstation(
        &[
            "field",
            "export",
            field.to_str().expect("utf-8"),
            "--out",
            csv.to_str().expect("utf-8"),
        ],
        dir.path(),
    );
    stdout_of(&out, "field export");
    let nodes = std::fs::read_to_string(csv.join("nodes.csv")).expect("nodes.csv");
    assert!(nodes.starts_with("x,y,V,u_x,u_y,k,c,boundary,goal\n"));
    let tris = std::fs::read_to_string(csv.join("triangles.csv")).expect("triangles.csv");
    assert!(tris.lines().count() > 100);

    // The goal of case1 is inside free space; a point far away is outside.
    let goal = groundstation::scene::Scene::load(Path::new(&scene_path("case1")))
        .expect("scene")
        .goal
        .position;
    let (gx, gy) = (goal[0].to_string(), goal[1].to_string());
    let out = groundstation(
        &["field", "query", field.to_str().expect("utf-8"), &gx, &gy],
        dir.path(),
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).starts_with("V "),
        "{out:?}"
    );
    let out = groundstation(
        &[
            "field",
            "query",
            field.to_str().expect("utf-8"),
            "100",
            "-100",
        ],
        dir.path(),
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).starts_with("outside "),
        "{out:?}"
    );
    // The flown policy's only sink is in the goal.
    let out = groundstation(
        &["field", "check", field.to_str().expect("utf-8")],
        dir.path(),
    );
    let stdout = stdout_of(&out, "field check");
    assert!(stdout.contains("in the goal"), "{stdout}");
    assert!(stdout.contains("0 outside the goal"), "{stdout}");
}

#[test]
fn plan_rejects_bad_scenes_with_one_line_and_exit_code_2_writing_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cases: &[(&str, &str)] = &[
        ("missing.toml", ""),
        ("empty.toml", " "),
        ("garbage.toml", "\u{0}\u{1}not toml at all ]]]"),
        (
            "unknown-key.toml",
            "name = \"x\"\ncolour = 3\n[arena]\npolygon = [[0,0],[1,0],[1,1],[0,1]]\n[goal]\nposition = [0.5, 0.5]\n",
        ),
    ];
    for (file, text) in cases {
        let path = dir.path().join(file);
        if !text.is_empty() {
            std::fs::write(&path, text).expect("write");
        }
        let out_field = dir.path().join(format!("{file}.field"));
        let out = groundstation(
            &[
                "plan",
                "--scene",
                path.to_str().expect("utf-8"),
                "--out",
                out_field.to_str().expect("utf-8"),
            ],
            dir.path(),
        );
        let stderr = assert_bad_input(&out, file);
        assert!(
            stderr.contains(file),
            "{file}: error does not name the file: {stderr}"
        );
        assert!(!out_field.exists(), "{file}: a field was written");
    }
}

#[test]
fn field_commands_reject_files_that_are_not_fields() {
    let dir = tempfile::tempdir().expect("tempdir");
    let bogus = dir.path().join("bogus.field");
    std::fs::write(&bogus, b"GSFIELD\0\x01\0\0\0garbage").expect("write");
    let scene = dir.path().join("scene.field");
    std::fs::copy(scene_path("case1"), &scene).expect("copy");
    for path in [&bogus, &scene, &dir.path().join("absent.field")] {
        let out = groundstation(
            &["field", "query", path.to_str().expect("utf-8"), "0", "0"],
            dir.path(),
        );
        assert_bad_input(&out, &path.display().to_string());
    }
}
