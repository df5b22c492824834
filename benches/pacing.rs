//! Lateness of the control loop's deadline pacing (src/daemon/pacer.rs) at 100 Hz, as
//! the loop sees it: a thread of its own, at a real-time priority where granted, with a
//! current-thread runtime, waiting for each deadline itself, as `fly` runs its loop. Run quiet and with a CPU load beside it (one busy thread per
//! core, standing in for a build):
//!
//!     cargo bench --profile dev --bench pacing
//!
//! Prints the median, 99th percentile and largest lateness of 2000 ticks per case, and
//! whether the OS granted the real-time priority. Jitter is a tail statistic, so this
//! reports percentiles rather than criterion's mean-time estimates.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use groundstation::daemon::pacer::{ask_realtime, Deadlines, Pacing};

const TICKS: usize = 2000;
const PERIOD: Duration = Duration::from_millis(10);

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn run(label: &str) {
    let handle = std::thread::spawn(|| {
        let realtime = ask_realtime();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async {
            let mut pacing = Pacing::Inline(Deadlines::new(PERIOD));
            let mut late = Vec::with_capacity(TICKS);
            for _ in 0..TICKS {
                let t = pacing.tick().await;
                late.push(
                    Instant::now()
                        .saturating_duration_since(t.due)
                        .as_secs_f64()
                        * 1e6,
                );
            }
            (late, realtime)
        })
    });
    let (mut late, realtime) = handle.join().expect("bench thread");
    late.sort_by(f64::total_cmp);
    println!(
        "pacing {label:<28} p50 {:>6.0} µs  p99 {:>6.0} µs  max {:>6.0} µs  ({TICKS} ticks at 100 Hz, real-time priority {})",
        percentile(&late, 0.5),
        percentile(&late, 0.99),
        percentile(&late, 1.0),
        if realtime { "granted" } else { "not granted" }
    );
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` runs it too (briefly).
    run("quiet");
    let stop = Arc::new(AtomicBool::new(false));
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let load: Vec<_> = (0..cores)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                    std::hint::black_box(x);
                }
            })
        })
        .collect();
    run(&format!("with {cores} busy threads"));
    stop.store(true, Ordering::Relaxed);
    for t in load {
        let _ = t.join();
    }
}
