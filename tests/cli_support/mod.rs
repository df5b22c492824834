//! Running the `groundstation` binary in tests, and the one shape every bad-input
//! answer must have: exit code 2 and a single line on stderr.
#![allow(dead_code)] // each test binary uses its own part

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The flight records (`.mcap`) a run in `dir` wrote under `dir/logs/`, sorted.
pub fn flight_records(dir: &Path) -> Vec<PathBuf> {
    let mut records: Vec<PathBuf> = std::fs::read_dir(dir.join("logs"))
        .expect("logs/ written")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    records.sort();
    records
}

/// Runs the binary with `args` in `cwd`.
pub fn groundstation(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("binary runs")
}

/// Asserts `out` succeeded (showing its stderr when not) and returns its stdout.
pub fn stdout_of(out: &Output, context: &str) -> String {
    assert!(
        out.status.success(),
        "{context} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Asserts `out` is a bad-input answer (exit 2, one line on stderr) and returns that line.
pub fn assert_bad_input(out: &Output, context: &str) -> String {
    assert_eq!(out.status.code(), Some(2), "{context}: {out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "{context}: not one line: {stderr}"
    );
    stderr
}
