//! `groundstation fly --rerun`: the flight goes to rerun as it flies. A SITL flight of
//! case1 written live to an `.rrd` reads back with rerun's own decoder and holds every
//! item a review needs (room, inflated obstacles, mesh coloured by V, streamlines,
//! planned and reference paths, the drone's body transform with its quadrotor shape,
//! the flown trail, time series, events), one pose per pose in the MCAP record, and the
//! same entities as `replay --rrd` makes of that flight's MCAP. A viewer that is not
//! listening costs a warning, not the flight; a bad target is a one-line error.

use crate::cli_support;

use std::path::Path;

#[cfg(feature = "rerun")]
use cli_support::stdout_of;
use cli_support::{assert_bad_input, groundstation};

fn scene_path(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(format!("{name}.toml"))
        .display()
        .to_string()
}

/// `fly --scene case1 --fast --rerun TARGET` in `dir`.
fn fly_case1_with_rerun(target: &str, dir: &Path) -> std::process::Output {
    groundstation(
        &[
            "fly",
            "--scene",
            &scene_path("case1"),
            "--fast",
            "--rerun",
            target,
        ],
        dir,
    )
}

#[cfg(feature = "rerun")]
mod with_rerun {
    use super::*;
    use groundstation::daemon::Record;
    use groundstation::record::rrd::{verify_rrd, RrdCheck, RrdEntity};
    use std::path::PathBuf;

    /// The one flight record under `dir/logs/`.
    fn the_mcap(dir: &Path) -> PathBuf {
        let logs = cli_support::flight_records(dir);
        assert_eq!(logs.len(), 1, "{logs:?}");
        logs[0].clone()
    }

    const TRANSFORM: &str = "rerun.archetypes.Transform3D";
    const STRIPS: &str = "rerun.archetypes.LineStrips3D";
    const MESH: &str = "rerun.archetypes.Mesh3D";
    const SCALARS: &str = "rerun.archetypes.Scalars";
    const TEXT_LOG: &str = "rerun.archetypes.TextLog";

    fn entity<'a>(check: &'a RrdCheck, path: &str) -> &'a RrdEntity {
        check.entities.get(path).unwrap_or_else(|| {
            panic!(
                "{path} missing; the recording has {:?}",
                check.entities.keys().collect::<Vec<_>>()
            )
        })
    }

    /// `path` holds `archetype`, statically or on the flight timeline as asked.
    fn assert_holds(check: &RrdCheck, path: &str, archetype: &str, on_timeline: bool) {
        let e = entity(check, path);
        assert!(e.archetypes.contains(archetype), "{path}: {e:?}");
        if on_timeline {
            assert!(e.temporal_rows > 0, "{path} has no rows over time: {e:?}");
            assert!(e.timelines.contains("flight_time"), "{path}: {e:?}");
        } else {
            assert!(e.static_rows > 0, "{path} is not static: {e:?}");
        }
    }

    /// Everything issue 5 lists for a flight review.
    fn assert_review_items(check: &RrdCheck) {
        for room in [
            "/world/room/walls",
            "/world/room/inflated",
            "/world/room/goal",
        ] {
            assert_holds(check, room, STRIPS, false);
        }
        assert_holds(check, "/world/field/mesh", MESH, false);
        let mesh = entity(check, "/world/field/mesh");
        for c in [
            "Mesh3D:vertex_positions",
            "Mesh3D:triangle_indices",
            "Mesh3D:vertex_colors",
        ] {
            assert!(mesh.components.contains(c), "mesh lacks {c}: {mesh:?}");
        }
        assert_holds(check, "/world/field/streamlines", STRIPS, false);
        assert_holds(check, "/world/paths/planned", STRIPS, false);
        assert_holds(check, "/world/paths/reference", STRIPS, true);
        assert_holds(check, "/world/paths/flown", STRIPS, true);
        assert_holds(check, "/world/drone", TRANSFORM, true);
        let drone = entity(check, "/world/drone");
        for c in ["Transform3D:translation", "Transform3D:quaternion"] {
            assert!(drone.components.contains(c), "pose lacks {c}: {drone:?}");
        }
        assert_holds(check, "/world/drone/shape", STRIPS, false);
        for series in [
            "/plots/thrust_n",
            "/plots/body_rates_rad_s/x",
            "/plots/body_rates_rad_s/y",
            "/plots/body_rates_rad_s/z",
            "/plots/distance_m/tracking_error",
            "/plots/distance_m/clearance",
            "/plots/link/quality",
        ] {
            assert_holds(check, series, SCALARS, true);
        }
        assert_holds(check, "/events", TEXT_LOG, true);
    }

    #[test]
    fn a_live_rrd_holds_the_whole_review_and_matches_the_replay_of_its_mcap() {
        let dir = tempfile::tempdir().expect("tempdir");
        let rrd = dir.path().join("live/out.rrd");
        let out = fly_case1_with_rerun(rrd.to_str().expect("utf-8"), dir.path());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "fly failed: {stderr}");
        let live_line = stderr
            .lines()
            .find(|l| l.starts_with("rerun "))
            .unwrap_or_else(|| panic!("no live-view summary: {stderr}"));
        assert!(live_line.ends_with(" 0 dropped"), "{live_line}");

        let live = verify_rrd(&rrd).expect("rerun's decoder reads the live recording");
        assert_review_items(&live);

        let mcap = the_mcap(dir.path());
        let flight = groundstation::record::read_flight(&mcap).expect("the MCAP reads back");
        let truth_poses = flight
            .records
            .iter()
            .filter(|r| matches!(r, Record::Truth { .. }))
            .count();
        assert!(truth_poses > 100, "{truth_poses} poses");
        assert_eq!(
            entity(&live, "/world/drone").temporal_rows,
            truth_poses,
            "one body transform per SITL pose in the record"
        );

        let replayed = dir.path().join("replay.rrd");
        let out = groundstation(
            &[
                "replay",
                mcap.to_str().expect("utf-8"),
                "--rrd",
                replayed.to_str().expect("utf-8"),
            ],
            dir.path(),
        );
        stdout_of(&out, "replay");
        let replay = verify_rrd(&replayed).expect("rerun's decoder reads the replay");
        assert_eq!(
            live.entities.keys().collect::<Vec<_>>(),
            replay.entities.keys().collect::<Vec<_>>(),
            "live and replay log the same entities"
        );
        for (path, e) in &live.entities {
            let r = &replay.entities[path];
            assert_eq!(e.archetypes, r.archetypes, "{path}");
            assert_eq!(e.components, r.components, "{path}");
        }
        assert_eq!(
            entity(&replay, "/world/drone").temporal_rows,
            truth_poses,
            "the replay logs the same poses"
        );
    }

    #[test]
    fn a_flight_goes_on_without_a_viewer_and_warns_once() {
        let dir = tempfile::tempdir().expect("tempdir");
        // A port nothing listens on: bind one, then close it.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let url = format!("rerun+http://127.0.0.1:{port}/proxy");
        let out = fly_case1_with_rerun(&url, dir.path());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "fly failed: {stderr}");
        let warnings: Vec<&str> = stderr
            .lines()
            .filter(|l| l.contains("rerun viewer"))
            .collect();
        assert_eq!(warnings.len(), 1, "{stderr}");
        assert!(warnings[0].contains(&url), "{}", warnings[0]);
        let flight = groundstation::record::read_flight(&the_mcap(dir.path())).expect("reads");
        assert!(flight.summary.complete);
    }

    #[test]
    fn a_mission_record_becomes_one_recording_of_every_drone() {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = groundstation(
            &[
                "fly",
                "--scene",
                &scene_path("case1"),
                "--swarm",
                "case1-swarm4",
                "--fast",
                "--model",
                "unlearned",
            ],
            dir.path(),
        );
        assert!(
            out.status.success(),
            "fly --swarm: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let mcap = the_mcap(dir.path());
        let rrd = dir.path().join("mission.rrd");
        let out = groundstation(
            &[
                "replay",
                &mcap.display().to_string(),
                "--rrd",
                &rrd.display().to_string(),
            ],
            dir.path(),
        );
        stdout_of(&out, "replay --rrd of a mission");
        let check = verify_rrd(&rrd).expect("reads back");
        for name in ["cf1", "cf2", "cf3", "cf4"] {
            assert_holds(&check, &format!("/world/drones/{name}"), TRANSFORM, true);
            assert_holds(&check, &format!("/world/paths/{name}/flown"), STRIPS, true);
            assert_holds(&check, &format!("/world/goals/{name}"), STRIPS, false);
            assert_holds(&check, &format!("/plots/thrust_n/{name}"), SCALARS, true);
            assert_holds(&check, &format!("/world/fields/{name}/mesh"), MESH, false);
        }
        assert_holds(&check, "/world/room/walls", STRIPS, false);
        assert_holds(&check, "/events", TEXT_LOG, true);
        // One drone alone, as a one-drone flight's recording.
        let one = dir.path().join("cf2.rrd");
        let out = groundstation(
            &[
                "replay",
                &mcap.display().to_string(),
                "--rrd",
                &one.display().to_string(),
                "--drone",
                "cf2",
            ],
            dir.path(),
        );
        stdout_of(&out, "replay --rrd --drone cf2");
        let check = verify_rrd(&one).expect("reads back");
        assert_holds(&check, "/world/drone", TRANSFORM, true);
        assert!(!check.entities.contains_key("/world/drones/cf1"));
    }

    #[test]
    fn a_target_that_is_neither_a_url_nor_an_rrd_is_bad_input() {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = fly_case1_with_rerun("flight.mcap", dir.path());
        let line = assert_bad_input(&out, "--rerun flight.mcap");
        assert!(line.contains(".rrd"), "{line}");
        assert!(!dir.path().join("logs").exists(), "nothing written");
    }
}

#[cfg(not(feature = "rerun"))]
#[test]
fn without_the_rerun_feature_rerun_is_bad_input() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = fly_case1_with_rerun("out.rrd", dir.path());
    let line = assert_bad_input(&out, "--rerun without the feature");
    assert!(line.contains("rerun"), "{line}");
    assert!(!dir.path().join("logs").exists(), "nothing written");
}
