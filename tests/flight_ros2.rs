//! A flight as ROS 2 sees it over rmw_zenoh (`fly --ros2`, the `zenoh` feature): a Zenoh
//! session in the test stands where `rmw_zenohd` would, and reads what a ROS 2 node on
//! rmw_zenoh reads (src/bus/ros2.rs cites the formats):
//! - the graph: one node token and three publisher tokens per drone, each withdrawn when
//!   the flight ends;
//! - every sample on its topic's key, with the 33-byte attachment whose sequence numbers
//!   rise from 1 and whose GID is that of its publisher's token;
//! - the payloads: each drone's last pose is where it landed, at its goal, and its last
//!   state says the flight is done.
//!
//! The options refuse, in one line, what cannot be published (and, without the feature,
//! a build with no bridge).

use crate::cli_support::{assert_bad_input, groundstation};

#[cfg(feature = "zenoh")]
mod live {
    use std::collections::BTreeMap;
    use std::path::Path;
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    use groundstation::bus::ros2::{self, POSE_STAMPED, STRING};
    use groundstation::bus::ros2_mirror::gid;
    use zenoh::sample::SampleKind;
    use zenoh::Wait;

    /// One sample: its attachment and its payload.
    type Sample = (Vec<u8>, Vec<u8>);

    /// What the ROS side saw: liveliness tokens (and whether each was withdrawn), and
    /// each key's samples.
    #[derive(Default)]
    struct Seen {
        tokens: BTreeMap<String, bool>,
        samples: BTreeMap<String, Vec<Sample>>,
    }

    fn f64_at(bytes: &[u8], at: usize) -> f64 {
        f64::from_le_bytes(bytes[at..at + 8].try_into().expect("8 bytes"))
    }

    #[test]
    fn a_swarm_flown_with_ros2_is_seen_over_zenoh_as_rmw_zenoh_publishes_it() {
        let port = crate::sitl_support::free_tcp_port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut config = zenoh::Config::default();
        config
            .insert_json5("listen/endpoints", &format!("[\"{endpoint}\"]"))
            .expect("listen");
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .expect("scouting");
        let session = zenoh::open(config).wait().expect("the ROS side opens");
        let seen = Arc::new(Mutex::new(Seen::default()));
        let s = seen.clone();
        let _tokens = session
            .liveliness()
            .declare_subscriber("@ros2_lv/3/**")
            .history(true)
            .callback(move |sample| {
                let gone = sample.kind() == SampleKind::Delete;
                s.lock()
                    .expect("lock")
                    .tokens
                    .insert(sample.key_expr().to_string(), gone);
            })
            .wait()
            .expect("liveliness subscriber");
        let s = seen.clone();
        let _samples = session
            .declare_subscriber("3/**")
            .callback(move |sample| {
                let attachment = sample
                    .attachment()
                    .map(|a| a.to_bytes().into_owned())
                    .unwrap_or_default();
                s.lock()
                    .expect("lock")
                    .samples
                    .entry(sample.key_expr().to_string())
                    .or_default()
                    .push((attachment, sample.payload().to_bytes().into_owned()));
            })
            .wait()
            .expect("subscriber");

        let dir = tempfile::tempdir().expect("tempdir");
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("swarms/case1-swarm4.toml");
        let out = crate::cli_support::groundstation(
            &[
                "fly",
                "--scene",
                "case1",
                "--fast",
                "--swarm",
                file.to_str().expect("utf-8 path"),
                "--ros2",
                &endpoint,
                "--ros2-domain",
                "3",
                "--ros2-prefix",
                "lab",
            ],
            dir.path(),
        );
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{stderr}");
        assert!(
            stderr.contains("ROS 2: ") && stderr.contains(" 0 dropped"),
            "{stderr}"
        );
        // The flight is over: its tokens go once the session has closed.
        let began = Instant::now();
        while !seen.lock().expect("lock").tokens.values().all(|gone| *gone)
            && began.elapsed() < Duration::from_secs(10)
        {
            std::thread::sleep(Duration::from_millis(50));
        }
        let seen = seen.lock().expect("lock");
        let nodes: Vec<_> = seen.tokens.keys().filter(|k| k.contains("/NN/")).collect();
        assert_eq!(nodes.len(), 1, "{:?}", seen.tokens);
        assert!(nodes[0].ends_with("/NN/%/%/groundstation"), "{}", nodes[0]);
        assert!(
            seen.tokens.values().all(|gone| *gone),
            "not withdrawn: {:?}",
            seen.tokens
        );
        let goals = [
            ("cf1", [1.6, 1.1]),
            ("cf2", [-1.6, -1.1]),
            ("cf3", [1.6, -1.1]),
            ("cf4", [-1.6, 1.1]),
        ];
        assert_eq!(seen.tokens.len(), 1 + 3 * goals.len(), "{:?}", seen.tokens);
        for (name, goal) in goals {
            for (leaf, ty) in [
                ("pose", POSE_STAMPED),
                ("goal", POSE_STAMPED),
                ("state", STRING),
            ] {
                let topic = format!("/lab/{name}/{leaf}");
                let key = ros2::topic_keyexpr(3, &topic, ty);
                let token = seen
                    .tokens
                    .keys()
                    .find(|k| {
                        k.contains("/MP/") && k.contains(&format!("/{}/", topic.replace('/', "%")))
                    })
                    .unwrap_or_else(|| panic!("no publisher token for {topic}"));
                assert!(
                    token.ends_with(&format!("/{}/{}/::,10:,:,:,,", ty.dds_name, ty.hash)),
                    "{token}"
                );
                let samples = seen
                    .samples
                    .get(&key)
                    .unwrap_or_else(|| panic!("nothing on {key}"));
                for (i, (attachment, _)) in samples.iter().enumerate() {
                    assert_eq!(attachment.len(), 33, "{key}");
                    let sequence = i64::from_le_bytes(attachment[..8].try_into().expect("8"));
                    assert_eq!(
                        sequence,
                        i as i64 + 1,
                        "{key}: every sample, in order, from 1"
                    );
                    assert_eq!(attachment[16], 16, "{key}");
                    assert_eq!(attachment[17..], gid(token), "{key}: GID of its token");
                }
                let (_, last) = samples.last().expect("a sample");
                match leaf {
                    "state" => {
                        let text = String::from_utf8_lossy(&last[8..last.len() - 1]);
                        assert!(text.ends_with("→ Done"), "{name}: {text}");
                    }
                    _ => {
                        assert_eq!(&last[16..22], b"world\0", "{key}");
                        let (x, y, z) = (f64_at(last, 28), f64_at(last, 36), f64_at(last, 44));
                        let off = ((x - goal[0]).powi(2) + (y - goal[1]).powi(2)).sqrt();
                        assert!(off < 0.1, "{key}: last at ({x}, {y}), goal {goal:?}");
                        let height = if leaf == "pose" { 0.0 } else { 1.0 };
                        assert!((z - height).abs() < 0.05, "{key}: z {z}");
                    }
                }
                if leaf == "pose" {
                    assert!(samples.len() > 1000, "{key}: {} poses", samples.len());
                }
            }
        }
    }
}

#[test]
fn the_ros2_options_refuse_what_cannot_be_published_in_one_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = groundstation(
        &["fly", "--scene", "case1", "--fast", "--ros2-domain", "1"],
        dir.path(),
    );
    assert_eq!(
        out.status.code(),
        Some(2),
        "--ros2-domain without --ros2: {out:?}"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .args(["fly", "--scene", "case1", "--fast", "--ros2"])
        .env("ROS_DOMAIN_ID", "lab")
        .current_dir(dir.path())
        .output()
        .expect("runs");
    let line = assert_bad_input(&out, "a ROS_DOMAIN_ID that is no number");
    assert!(line.contains("ROS_DOMAIN_ID"), "{line}");
    #[cfg(feature = "zenoh")]
    {
        let out = groundstation(
            &[
                "fly",
                "--scene",
                "case1",
                "--fast",
                "--ros2",
                "--mocap-object",
                "1cf",
            ],
            dir.path(),
        );
        let line = assert_bad_input(&out, "a drone name ROS 2 refuses");
        assert!(line.contains("\"1cf\"") && line.contains("digit"), "{line}");
    }
    #[cfg(not(feature = "zenoh"))]
    {
        let out = groundstation(&["fly", "--scene", "case1", "--fast", "--ros2"], dir.path());
        let line = assert_bad_input(&out, "no bridge in this build");
        assert!(line.contains("--features zenoh"), "{line}");
    }
}
