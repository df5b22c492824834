//! Deadline pacing of the paced control loop: absolute deadlines (tick k is due at
//! start + k·period, so lateness never accumulates), slept to shortly before each and
//! spun the rest. [`Deadlines`] waits on the calling thread: `fly` runs its loop on a
//! thread of its own that asks for a real-time priority (`SCHED_FIFO`, where the OS
//! grants one: Linux with `CAP_SYS_NICE` or an `rtprio` limit) and waits there, with no
//! hand-over between threads. [`Pacer`] waits on a thread of its own and wakes an async
//! loop that shares its runtime with other tasks (a current-thread runtime, in tests).
//!
//! The spin before a deadline is also when the loop warms itself: [`Deadlines::wait_warming`]
//! runs a caller's rehearsal there (the paced daemon ticks a copy of its pilot at the
//! coming deadline and encodes its packets, then drops them). After 10 ms asleep the
//! control thread finds its code and the field's data out of the caches, and a tick that
//! takes 1.6 µs back to back took 21 µs (p50) and 92 µs (p99) after a sleep; with the
//! rehearsal 3.1 and 12.6 µs (the pilot's trajectory tick on case1's planned field, this
//! 2-core VM).
//!
//! tokio's own timer rounds to whole milliseconds, which is what the loop's lateness
//! was made of before (p50 0.76 ms, p99 3.0 ms on `fly --scene case1`). Ticks the loop
//! is too slow to take are skipped, never queued: the loop always gets the newest.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::watch;

/// How long before a deadline the pacer stops sleeping and spins.
const SPIN_BEFORE: Duration = Duration::from_micros(300);
/// Real-time priority asked for (1–99 under `SCHED_FIFO`).
const RT_PRIORITY: i32 = 50;

/// One tick: its number and when it was due.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Tick number, from 1.
    pub k: u64,
    /// When it was due.
    pub due: Instant,
}

/// Absolute deadlines, waited for on the calling thread.
#[derive(Debug, Clone, Copy)]
pub struct Deadlines {
    start: Instant,
    period: Duration,
    k: u64,
    /// How long before each deadline the sleep ends (the warm-up, then the spin).
    lead: Duration,
}

impl Deadlines {
    /// Deadlines every `period`, the first one period from now.
    pub fn new(period: Duration) -> Self {
        Self {
            start: Instant::now(),
            period,
            k: 0,
            lead: SPIN_BEFORE,
        }
    }

    /// As [`Deadlines::new`], the sleep ending `lead` before each deadline instead of
    /// 300 µs (at least that; at most half the period): room for a longer warm-up, as
    /// a swarm's, one rehearsal per drone.
    pub fn with_lead(period: Duration, lead: Duration) -> Self {
        Self {
            lead: lead.max(SPIN_BEFORE).min(period / 2),
            ..Self::new(period)
        }
    }

    /// Blocks until the next deadline still ahead (those already past are skipped).
    pub fn wait(&mut self) -> Tick {
        self.wait_warming(|_| {})
    }

    /// As [`Self::wait`], and runs `warm` once, with the deadline, when the sleep ends and
    /// the spin begins (a late tick, or one whose sleep overran it, is not warmed). What `warm` does must have no effect
    /// but on the caches: it runs 300 µs (or the lead of [`Deadlines::with_lead`])
    /// before the deadline, and a `warm` that takes longer makes the tick late.
    pub fn wait_warming(&mut self, warm: impl FnOnce(Instant)) -> Tick {
        let mut warm = Some(warm);
        loop {
            self.k += 1;
            let due = self.start + self.period.mul_f64(self.k as f64);
            let now = Instant::now();
            if due <= now {
                // Late already (this thread was not scheduled): skip to the next
                // deadline that is still ahead.
                let behind = (now - self.start).as_secs_f64() / self.period.as_secs_f64();
                self.k = behind.floor() as u64;
                continue;
            }
            if let Some(sleep) = (due - now).checked_sub(self.lead) {
                std::thread::sleep(sleep);
                // A sleep that overran the deadline leaves no time to warm.
                if Instant::now() < due {
                    if let Some(warm) = warm.take() {
                        warm(due);
                    }
                }
            }
            while Instant::now() < due {
                std::hint::spin_loop();
            }
            return Tick { k: self.k, due };
        }
    }
}

/// How the loop is paced: on its own thread, or woken by a pacing thread.
#[derive(Debug)]
pub enum Pacing {
    /// The loop has a thread to itself and waits there.
    Inline(Deadlines),
    /// A pacing thread wakes the loop.
    Thread(Pacer),
}

impl Pacing {
    /// The next tick.
    pub async fn tick(&mut self) -> Tick {
        self.tick_warming(|_| {}).await
    }

    /// As [`Self::tick`], warming with `warm` before the deadline where the loop waits on
    /// its own thread ([`Deadlines::wait_warming`]); a [`Pacer`] thread's loop is not
    /// warmed (it waits on another thread).
    pub async fn tick_warming(&mut self, warm: impl FnOnce(Instant)) -> Tick {
        match self {
            Self::Inline(d) => d.wait_warming(warm),
            Self::Thread(p) => p.tick().await,
        }
    }
}

/// The pacing thread.
#[derive(Debug)]
pub struct Pacer {
    rx: watch::Receiver<Tick>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    realtime: bool,
}

/// Asks for `SCHED_FIFO` on the calling thread; whether the OS granted it.
#[cfg(target_os = "linux")]
pub fn ask_realtime() -> bool {
    let param = libc::sched_param {
        sched_priority: RT_PRIORITY,
    };
    // SAFETY: sets the scheduling policy of the calling thread with a valid parameter.
    unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) == 0 }
}

/// Asks for a real-time priority on the calling thread: none on this OS.
#[cfg(not(target_os = "linux"))]
pub fn ask_realtime() -> bool {
    false
}

/// The CPU time the calling thread has used, s (`CLOCK_THREAD_CPUTIME_ID`): what a
/// stretch of code costs, without the time the thread waited or was preempted.
#[cfg(unix)]
pub fn thread_cpu_time_s() -> Option<f64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) } == 0;
    ok.then_some(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
}

/// The CPU time the calling thread has used: unknown on this OS.
#[cfg(not(unix))]
pub fn thread_cpu_time_s() -> Option<f64> {
    None
}

impl Pacer {
    /// Starts ticking every `period`, the first tick one period from now.
    pub fn start(period: Duration) -> std::io::Result<Self> {
        let start = Instant::now();
        let (tx, rx) = watch::channel(Tick { k: 0, due: start });
        let stop = Arc::new(AtomicBool::new(false));
        let (granted_tx, granted_rx) = std::sync::mpsc::channel();
        let thread = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("pacer".into())
                .spawn(move || {
                    let _ = granted_tx.send(ask_realtime());
                    let mut deadlines = Deadlines {
                        start,
                        period,
                        k: 0,
                        lead: SPIN_BEFORE,
                    };
                    while !stop.load(Ordering::Relaxed) {
                        if tx.send(deadlines.wait()).is_err() {
                            return;
                        }
                    }
                })?
        };
        let realtime = granted_rx.recv().unwrap_or(false);
        Ok(Self {
            rx,
            stop,
            thread: Some(thread),
            realtime,
        })
    }

    /// Whether the OS granted the real-time priority.
    pub fn realtime(&self) -> bool {
        self.realtime
    }

    /// Waits for the next tick (the newest, if the caller fell behind).
    pub async fn tick(&mut self) -> Tick {
        if self.rx.changed().await.is_err() {
            // The thread ended: keep a steady beat on the runtime's timer instead.
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        *self.rx.borrow_and_update()
    }
}

impl Drop for Pacer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadlines_are_whole_periods_from_the_start_and_late_ones_are_skipped() {
        let period = Duration::from_millis(5);
        let mut d = Deadlines::new(period);
        let a = d.wait();
        assert!(Instant::now() >= a.due);
        std::thread::sleep(period * 3);
        let b = d.wait();
        assert!(b.k >= a.k + 3, "{} after {}", b.k, a.k);
        assert_eq!(
            b.due - a.due,
            period * u32::try_from(b.k - a.k).expect("small")
        );
    }

    #[test]
    fn the_warm_up_runs_at_most_once_a_tick_and_only_before_its_deadline() {
        let period = Duration::from_millis(5);
        let mut d = Deadlines::new(period);
        let mut warmed_ticks = 0;
        for _ in 0..20 {
            let mut warmed = Vec::new();
            let tick = d.wait_warming(|due| warmed.push((Instant::now(), due)));
            assert!(Instant::now() >= tick.due);
            assert!(warmed.len() <= 1, "once a tick");
            for (at, due) in warmed {
                assert_eq!(due, tick.due);
                assert!(at < due, "warmed before the deadline");
                warmed_ticks += 1;
            }
        }
        // A loaded host may oversleep a deadline now and then, never all of them.
        assert!(warmed_ticks > 0, "no tick warmed");

        // Asleep past the next deadlines: the late ticks are skipped, not warmed.
        let before = d.wait();
        std::thread::sleep(period * 3);
        let mut calls = 0;
        let late = d.wait_warming(|due| {
            calls += 1;
            assert!(Instant::now() < due);
        });
        assert!(late.k > before.k + 1);
        assert!(calls <= 1);
    }

    #[test]
    fn a_longer_lead_warms_that_long_before_the_deadline_within_half_a_period() {
        let period = Duration::from_millis(10);
        for (lead, expect) in [
            (Duration::from_millis(2), Duration::from_millis(2)),
            (Duration::from_micros(10), SPIN_BEFORE),
            (Duration::from_millis(8), Duration::from_millis(5)),
        ] {
            let mut d = Deadlines::with_lead(period, lead);
            assert_eq!(d.lead, expect);
            let mut earliest = Duration::ZERO;
            for _ in 0..10 {
                d.wait_warming(|due| {
                    earliest = earliest.max(due.saturating_duration_since(Instant::now()));
                });
            }
            // The sleep may overrun, never end early.
            assert!(earliest <= expect, "{lead:?}: warmed {earliest:?} ahead");
            assert!(earliest > Duration::ZERO, "{lead:?}: never warmed");
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn ticks_are_numbered_on_absolute_deadlines_and_late_ones_are_skipped() {
        let period = Duration::from_millis(5);
        let mut pacer = Pacer::start(period).expect("thread");
        let first = pacer.tick().await;
        let mut last = first;
        for _ in 0..5 {
            let t = pacer.tick().await;
            assert!(t.k > last.k);
            // Due times are whole periods apart, whatever the scheduling.
            let gap = t.due - last.due;
            assert_eq!(gap, period * u32::try_from(t.k - last.k).expect("small"));
            last = t;
        }
        // Fall behind by several periods: the next tick is a newer one, not a backlog.
        std::thread::sleep(period * 4);
        let t = pacer.tick().await;
        assert!(t.k >= last.k + 3, "{} after {}", t.k, last.k);
    }
}
