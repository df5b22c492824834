//! Every command that reads a file, given a file that is missing, empty, truncated,
//! foreign (another format) or hostile (huge numbers, NaN, deep nesting, a 10k-vertex
//! polygon, binary junk), answers with exactly one line on stderr and exit code 2, and
//! writes nothing. One table lists the commands, one the bad files of each kind of
//! input; the test runs every pairing.
//!
//! A flight record cut off after its first flush is not in the table: `replay` and
//! `report` recover such a file by design (tests/record_recovery.rs); the truncated
//! record here is cut inside its header, before anything can be recovered.

use crate::cli_support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use cli_support::assert_bad_input;

/// Longest any bad-input answer may take before the test calls it a hang.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(60);

/// What a command expects to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Input {
    Scene,
    Field,
    Record,
    MapGrid,
    PngGrid,
    ControlConfig,
    Params,
}

impl Input {
    /// File extension the bad file gets (the grid loader chooses its parser by it).
    fn extension(self) -> &'static str {
        match self {
            Input::Scene | Input::ControlConfig | Input::Params => "toml",
            Input::Field => "field",
            Input::Record => "mcap",
            Input::MapGrid => "map",
            Input::PngGrid => "png",
        }
    }
}

/// One command under test: its name, what it reads and its arguments given the input
/// path and a directory it may be told to write into.
struct CommandCase {
    name: &'static str,
    input: Input,
    args: fn(&str, &str) -> Vec<String>,
}

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| (*s).to_string()).collect()
}

fn repo(rel: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(rel)
        .display()
        .to_string()
}

fn from_grid_args(grid: &str, out: &str) -> Vec<String> {
    let scene = format!("{out}/s.toml");
    strings(&[
        "scene",
        "from-grid",
        grid,
        "--goal",
        "0.5,0.5",
        "--out",
        &scene,
    ])
}

/// Every command that reads a file (learning commands are tested with their module).
fn commands() -> Vec<CommandCase> {
    vec![
        CommandCase {
            name: "plan --scene",
            input: Input::Scene,
            args: |f, out| strings(&["plan", "--scene", f, "--out", &format!("{out}/x.field")]),
        },
        CommandCase {
            name: "scene check",
            input: Input::Scene,
            args: |f, _| strings(&["scene", "check", f]),
        },
        CommandCase {
            name: "fly --scene",
            input: Input::Scene,
            args: |f, _| strings(&["fly", "--scene", f, "--fast"]),
        },
        CommandCase {
            name: "sitl --scene",
            input: Input::Scene,
            args: |f, _| strings(&["sitl", "--scene", f, "--crtp", "127.0.0.1:0"]),
        },
        CommandCase {
            name: "fly --control-config",
            input: Input::ControlConfig,
            args: |f, _| {
                strings(&[
                    "fly",
                    "--scene",
                    &repo("scenes/case1.toml"),
                    "--control-config",
                    f,
                    "--fast",
                ])
            },
        },
        CommandCase {
            name: "fly --params",
            input: Input::Params,
            args: |f, _| {
                strings(&[
                    "fly",
                    "--scene",
                    &repo("scenes/case1.toml"),
                    "--params",
                    f,
                    "--fast",
                ])
            },
        },
        CommandCase {
            name: "scene from-grid (.map)",
            input: Input::MapGrid,
            args: from_grid_args,
        },
        CommandCase {
            name: "scene from-grid (.png)",
            input: Input::PngGrid,
            args: from_grid_args,
        },
        CommandCase {
            name: "field export",
            input: Input::Field,
            args: |f, out| strings(&["field", "export", f, "--out", &format!("{out}/csv")]),
        },
        CommandCase {
            name: "field query",
            input: Input::Field,
            args: |f, _| strings(&["field", "query", f, "0", "0"]),
        },
        CommandCase {
            name: "replay",
            input: Input::Record,
            args: |f, _| strings(&["replay", f]),
        },
        #[cfg(feature = "rerun")]
        CommandCase {
            name: "replay --rrd",
            input: Input::Record,
            args: |f, out| strings(&["replay", f, "--rrd", &format!("{out}/x.rrd")]),
        },
        CommandCase {
            name: "report",
            input: Input::Record,
            args: |f, out| strings(&["report", f, "--out", &format!("{out}/plots")]),
        },
    ]
}

/// A bad file: its label and its bytes (`None`: the file does not exist).
type BadFile = (String, Option<Vec<u8>>);

/// Deterministic junk bytes (xorshift), so a failure reproduces.
fn junk(len: usize, mut state: u64) -> Vec<u8> {
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state.to_le_bytes()[0]
        })
        .collect()
}

fn read(rel: &str) -> Vec<u8> {
    std::fs::read(repo(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

/// TOML text cut just after its last `=`: a key with no value, a syntax error whatever
/// the key.
fn truncated_toml(text: &[u8]) -> Vec<u8> {
    let cut = text
        .iter()
        .rposition(|&b| b == b'=')
        .expect("the file has a key");
    text[..=cut].to_vec()
}

/// A real PNG: a 4 × 4 grey square with a dark pixel.
fn real_png() -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, 4, 4);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().expect("png header");
        let mut pixels = [255u8; 16];
        pixels[5] = 0;
        w.write_image_data(&pixels).expect("png data");
    }
    out
}

/// A PNG header claiming a 100 000 × 100 000 RGBA image (40 GB decoded), with a valid
/// CRC, and no image data.
fn png_bomb() -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend_from_slice(&100_000u32.to_be_bytes());
    ihdr.extend_from_slice(&100_000u32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 6, 0, 0, 0]);
    out.extend_from_slice(&13u32.to_be_bytes());
    out.extend_from_slice(&ihdr);
    out.extend_from_slice(&crc32(&ihdr).to_be_bytes());
    out
}

/// CRC-32 (ISO-HDLC, as PNG chunks use it).
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = u32::MAX;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// A scene whose arena has `n` vertices on a zig-zag that crosses itself.
fn scene_with_polygon(n: usize) -> Vec<u8> {
    let points: Vec<String> = (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * std::f64::consts::TAU * 7.0;
            format!("[{:.6}, {:.6}]", 1.5 * a.cos(), 1.5 * (a * 1.001).sin())
        })
        .collect();
    format!(
        "name = \"many\"\n[arena]\npolygon = [{}]\n[goal]\nposition = [0.0, 0.0]\n",
        points.join(", ")
    )
    .into_bytes()
}

/// TOML nested 10 000 arrays deep under `key`.
fn deep_toml(key: &str) -> Vec<u8> {
    format!("{key} = {}{}\n", "[".repeat(10_000), "]".repeat(10_000)).into_bytes()
}

/// An MCAP file: the magic, then one record claiming `len` body bytes.
fn mcap_with_record(opcode: u8, len: u64, body: &[u8]) -> Vec<u8> {
    let mut out = b"\x89MCAP0\r\n".to_vec();
    out.push(opcode);
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(body);
    out
}

/// The bad files shown to a command that reads `input`.
fn bad_files(input: Input) -> Vec<BadFile> {
    let mut files: Vec<BadFile> = vec![
        ("missing".into(), None),
        ("empty".into(), Some(Vec::new())),
        (
            "binary junk".into(),
            Some(junk(4096, 0x9E37_79B9_7F4A_7C15)),
        ),
        (
            "JSON".into(),
            Some(br#"{"name": "case1", "arena": [1, 2, 3]}"#.to_vec()),
        ),
    ];
    if input != Input::PngGrid {
        files.push(("PNG".into(), Some(real_png())));
    }
    let case1 = read("scenes/case1.toml");
    let huge = String::from_utf8(case1.clone())
        .expect("utf-8")
        .replace("2.0", "1e308");
    let nan = String::from_utf8(case1.clone())
        .expect("utf-8")
        .replace("radius = 0.1524", "radius = nan");
    match input {
        Input::Scene => files.extend([
            ("truncated".into(), Some(truncated_toml(&case1))),
            ("huge numbers".into(), Some(huge.into_bytes())),
            ("NaN".into(), Some(nan.into_bytes())),
            ("deep nesting".into(), Some(deep_toml("name"))),
            (
                "10k-vertex polygon".into(),
                Some(scene_with_polygon(10_000)),
            ),
        ]),
        Input::ControlConfig | Input::Params => {
            let rel = if input == Input::ControlConfig {
                "config/control.toml"
            } else {
                "firmware-config/params.toml"
            };
            let text = read(rel);
            files.extend([
                ("truncated".into(), Some(truncated_toml(&text))),
                ("scene file".into(), Some(case1)),
                ("deep nesting".into(), Some(deep_toml("x"))),
                ("huge numbers".into(), Some(b"[x]\ny = 1e400\n".to_vec())),
            ]);
        }
        Input::Field => {
            let field = read("fuzz/corpus/field_file/tiny.field");
            let mut hostile = field[..12].to_vec();
            hostile.extend_from_slice(&[0xFF; 64]);
            files.extend([
                ("truncated".into(), Some(field[..field.len() / 2].to_vec())),
                ("scene file".into(), Some(case1)),
                ("huge lengths".into(), Some(hostile)),
            ]);
        }
        Input::Record => {
            let record = read("fuzz/corpus/mcap_replay/flight.mcap");
            files.extend([
                ("truncated".into(), Some(record[..24].to_vec())),
                ("scene file".into(), Some(case1)),
                (
                    "record of u64::MAX bytes".into(),
                    Some(mcap_with_record(0x01, u64::MAX, &[0; 32])),
                ),
                (
                    "chunk claiming 2^60 bytes".into(),
                    Some(mcap_with_record(0x06, 40, &{
                        let mut b = vec![0u8; 40];
                        b[16..24].copy_from_slice(&(1u64 << 60).to_le_bytes());
                        b
                    })),
                ),
            ]);
        }
        Input::MapGrid => files.extend([
            (
                "truncated".into(),
                Some(b"type octile\nheight 4\nwidth 4\nmap\n....\n..".to_vec()),
            ),
            (
                "huge numbers".into(),
                Some(b"type octile\nheight 99999999999\nwidth 99999999999\nmap\n..\n".to_vec()),
            ),
            ("scene file".into(), Some(case1)),
        ]),
        Input::PngGrid => {
            let png = real_png();
            files.extend([
                ("truncated".into(), Some(png[..png.len() / 2].to_vec())),
                ("scene file".into(), Some(case1)),
                ("huge dimensions".into(), Some(png_bomb())),
            ]);
        }
    }
    files
}

/// Runs the binary in `cwd`, killing it when it takes longer than [`ANSWER_TIMEOUT`].
fn run_bounded(args: &[String], cwd: &Path) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args(args)
        .current_dir(cwd)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("binary starts");
    let started = Instant::now();
    while child.try_wait().expect("waits").is_none() {
        if started.elapsed() > ANSWER_TIMEOUT {
            child.kill().expect("kills");
            let out = child.wait_with_output().expect("collects");
            panic!("{args:?}: no answer within {ANSWER_TIMEOUT:?}: {out:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("collects")
}

/// Everything under `dir`, relative.
fn listing(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).expect("lists") {
        let path = entry.expect("entry").path();
        out.push(path.strip_prefix(dir).expect("inside").to_path_buf());
        if path.is_dir() {
            out.extend(
                listing(&path)
                    .into_iter()
                    .map(|p| path.strip_prefix(dir).expect("inside").join(p)),
            );
        }
    }
    out
}

#[test]
fn every_file_reading_command_answers_bad_files_with_one_line_and_exit_2() {
    let inputs = tempfile::tempdir().expect("tempdir");
    let mut failures = Vec::new();
    let mut runs = 0;
    for command in commands() {
        for (label, bytes) in bad_files(command.input) {
            let file = inputs.path().join(format!(
                "{}-{}.{}",
                command.name.replace([' ', '-', '(', ')', '.'], "_"),
                label.replace(' ', "_"),
                command.input.extension()
            ));
            if let Some(bytes) = &bytes {
                std::fs::write(&file, bytes).expect("writes the bad file");
            }
            let work = tempfile::tempdir().expect("tempdir");
            let out_dir = work.path().join("out");
            let args = (command.args)(
                file.to_str().expect("utf-8"),
                out_dir.to_str().expect("utf-8"),
            );
            let out = run_bounded(&args, work.path());
            runs += 1;
            let context = format!("{} given {label}", command.name);
            let verdict = std::panic::catch_unwind(|| assert_bad_input(&out, &context));
            let written = listing(work.path());
            match verdict {
                Ok(_) if written.is_empty() => {}
                Ok(_) => failures.push(format!("{context}: wrote {written:?}")),
                Err(_) => failures.push(format!(
                    "{context}: exit {:?}, stderr {:?}",
                    out.status.code(),
                    String::from_utf8_lossy(&out.stderr)
                )),
            }
        }
    }
    assert!(runs > 100, "the table ran {runs} cases");
    assert!(
        failures.is_empty(),
        "{} of {runs} cases failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
}
