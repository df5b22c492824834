//! Soak: the paced daemon flies the SITL mission after mission, in real time, under the
//! issue's 5 % radio-loss profile (mocap noise 1 mm, 10 ms latency), each mission
//! recorded to its own MCAP file, for `SOAK_S` seconds (default 600). It must not grow
//! (resident memory after the last mission within `SOAK_RSS_GROWTH_MB`, default 8 MB, of
//! that after the second: the first missions fill the allocator's per-thread arenas),
//! keep its control-loop jitter p99 stable (the median mission p99 of the last quarter
//! within twice that of the first quarter plus 1 ms) and drop no record. Not run in CI:
//!
//! ```text
//! SOAK_S=600 cargo test --test main flight_soak:: -- --ignored --nocapture
//! ```

use crate::flight_support;

use std::sync::Arc;
use std::time::Instant;

use flight_support::{faulty_plan, Room};
use groundstation::control::ReferenceMode;
use groundstation::daemon::{fly, Endpoints, PacedHooks};
use groundstation::field::NavigationField;
use groundstation::link::LinkUri;
use groundstation::record::{Recorder, RunMetadata};
use groundstation::scene::ClearanceMap;

/// Resident set size of this process, kB (`VmRSS` in `/proc/self/status`).
fn rss_kb() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("procfs");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS")
}

fn env_f64(key: &str, default: f64) -> f64 {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// One mission's figures.
struct Mission {
    rss_kb: u64,
    p99_us: f64,
    max_us: f64,
    drops: u64,
    records: u64,
    reached_goal: bool,
}

#[test]
#[ignore = "a 10-minute real-time soak; see the module doc for the command"]
fn paced_missions_under_5_percent_loss_do_not_grow_drift_or_drop_records() {
    let soak_s = env_f64("SOAK_S", 600.0);
    let growth_mb = env_f64("SOAK_RSS_GROWTH_MB", 8.0);
    let room = Room::empty();
    let field: Arc<dyn NavigationField> = Arc::new(room);
    let map: Arc<dyn ClearanceMap> = Arc::new(room);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let dir = tempfile::tempdir().expect("temp dir");
    let starts = room.random_starts(64, 9);
    let began = Instant::now();
    let mut missions: Vec<Mission> = Vec::new();
    while began.elapsed().as_secs_f64() < soak_s {
        let i = missions.len();
        let start = starts[i % starts.len()];
        let plan = faulty_plan(&room, start, ReferenceMode::Trajectory, 100 + i as u64);
        let path = dir.path().join(format!("soak-{i}.mcap"));
        let recorder = Recorder::start(&path, RunMetadata::new("soak")).expect("recorder");
        let (tx, rx) = tokio::sync::broadcast::channel(4096);
        let forward = recorder.sink().forward_broadcast(rx);
        let endpoints = Endpoints {
            link: LinkUri::sitl(),
            mocap: None,
            mocap_sender: None,
            status_lines: false,
            hooks: PacedHooks::default(),
        };
        let summary = runtime
            .block_on(fly(plan, endpoints, field.clone(), map.clone(), Some(tx)))
            .expect("mission flies");
        forward.join().expect("forwarder");
        let stats = recorder.finish().expect("record finalized");
        std::fs::remove_file(&path).expect("record removed");
        let jitter = summary.jitter.expect("paced timing");
        let m = Mission {
            rss_kb: rss_kb(),
            p99_us: jitter.p99_us,
            max_us: jitter.max_us,
            drops: stats.drops,
            records: stats.records_written,
            reached_goal: summary.reached_goal,
        };
        println!(
            "mission {i:3} at {:6.1} s: goal {} | jitter p99 {:7.0} µs max {:7.0} µs | {} records, {} dropped | RSS {} kB",
            began.elapsed().as_secs_f64(),
            m.reached_goal,
            m.p99_us,
            m.max_us,
            m.records,
            m.drops,
            m.rss_kb
        );
        missions.push(m);
    }
    assert!(missions.len() >= 3, "too short a soak: give SOAK_S ≥ 60");
    let warm = &missions[1];
    let last = &missions[missions.len() - 1];
    let growth_kb = last.rss_kb.saturating_sub(warm.rss_kb);
    println!(
        "soak: {} missions in {:.0} s, RSS {} → {} kB (+{growth_kb} kB after mission 1), jitter p99 {:.0} … {:.0} µs, {} records dropped",
        missions.len(),
        began.elapsed().as_secs_f64(),
        warm.rss_kb,
        last.rss_kb,
        missions.iter().map(|m| m.p99_us).fold(f64::INFINITY, f64::min),
        missions.iter().map(|m| m.p99_us).fold(0.0, f64::max),
        missions.iter().map(|m| m.drops).sum::<u64>()
    );
    assert!(
        (growth_kb as f64) <= growth_mb * 1024.0,
        "RSS grew by {growth_kb} kB"
    );
    // Stable, not quiet: the machine is shared, so one mission's p99 may spike with
    // someone else's build; a leak or a growing queue shows as a drift of the typical
    // mission, so the last quarter's median p99 is held to the first quarter's.
    let quarter = missions.len().div_ceil(4);
    let early = median(missions[..quarter].iter().map(|m| m.p99_us).collect());
    let late = median(
        missions[missions.len() - quarter..]
            .iter()
            .map(|m| m.p99_us)
            .collect(),
    );
    let p99_bound_us = 2.0 * early + 1000.0;
    println!("jitter p99 median: first quarter {early:.0} µs, last quarter {late:.0} µs");
    assert!(
        late <= p99_bound_us,
        "jitter p99 drifted: last quarter's median {late} µs beyond {p99_bound_us} µs"
    );
    for (i, m) in missions.iter().enumerate() {
        assert!(m.reached_goal, "mission {i} did not reach the goal");
        assert_eq!(m.drops, 0, "mission {i} dropped records");
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
