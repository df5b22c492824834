//! A copy of the binary, away from its source tree, flies the README's main job: what a
//! lab does when it carries a built ground station to its flight laptop.
//!
//! The copy has its debug information stripped (the DWARF names the build directory, and
//! nothing reads it at run time); what is left must not contain the source tree's path,
//! so no default can come from the checkout. It then runs from an empty directory with
//! an empty environment (but `PATH` and a `HOME` of its own).

use std::path::Path;
use std::process::Command;

/// The copy of the binary, stripped of its debug information, in `dir`.
fn stripped_copy(dir: &Path) -> std::path::PathBuf {
    let copy = dir.join("groundstation");
    let status = Command::new("objcopy")
        .args(["--strip-debug"])
        .arg(env!("CARGO_BIN_EXE_groundstation"))
        .arg(&copy)
        .status()
        .expect("objcopy (binutils) runs: it strips the copy's debug information");
    assert!(status.success(), "objcopy --strip-debug failed");
    copy
}

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

#[test]
fn a_copied_binary_has_no_source_path_and_flies_case1_from_an_empty_directory() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let bin_dir = tmp.path().join("bin");
    let run_dir = tmp.path().join("run");
    let home = tmp.path().join("home");
    for d in [&bin_dir, &run_dir, &home] {
        std::fs::create_dir_all(d).expect("mkdir");
    }
    let copy = stripped_copy(&bin_dir);
    let bytes = std::fs::read(&copy).expect("the copy");
    let source = env!("CARGO_MANIFEST_DIR");
    assert!(
        !contains(&bytes, source.as_bytes()),
        "the binary names its source tree ({source}): a default is read from the checkout"
    );
    let out = Command::new(&copy)
        .args(["fly", "--scene", "case1", "--summary-json", "summary.json"])
        .current_dir(&run_dir)
        .env_clear()
        .env("PATH", std::env::var_os("PATH").unwrap_or_default())
        .env("HOME", &home)
        .output()
        .expect("the copy runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "fly --scene case1 failed:\n{stderr}");
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("json");
    assert_eq!(summary["reached_goal"], true, "{summary}");
    let records = crate::cli_support::flight_records(&run_dir);
    assert_eq!(records.len(), 1, "one flight record under logs/");
}

#[test]
fn a_name_that_is_neither_a_file_nor_shipped_lists_the_shipped_ones() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args(["plan", "--scene", "no-such-room"])
        .current_dir(tmp.path())
        .output()
        .expect("runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("no-such-room") && stderr.contains("case1, case2"),
        "{stderr}"
    );
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
}
