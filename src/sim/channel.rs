//! Delay lines and fault schedules shared by the radio and mocap emulations.
//!
//! A [`DelayLine`] holds items stamped with the simulated time at which they arrive and
//! hands them out in arrival order (ties in send order), so latency jitter can reorder
//! items as a real network does. A [`TimeWindow`] names a scheduled fault interval.

use serde::{Deserialize, Serialize};

/// A closed-open interval of simulated time `[start_s, end_s)`; `end_s = inf` (TOML
/// `inf`) makes a fault permanent from `start_s` on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimeWindow {
    /// Start, s of simulated time.
    pub start_s: f64,
    /// End (exclusive), s of simulated time.
    pub end_s: f64,
}

impl TimeWindow {
    /// Whether `t_s` lies in the window.
    pub fn contains(&self, t_s: f64) -> bool {
        t_s >= self.start_s && t_s < self.end_s
    }

    /// From `start_s` on, for ever (a permanent fault).
    pub fn from_on(start_s: f64) -> Self {
        Self {
            start_s,
            end_s: f64::INFINITY,
        }
    }

    /// `duration_s` long from `start_s`.
    pub fn lasting(start_s: f64, duration_s: f64) -> Self {
        Self {
            start_s,
            end_s: start_s + duration_s,
        }
    }

    /// Whether the window is well formed (finite start, `start_s <= end_s`, an end that
    /// may be `+inf`).
    pub fn is_valid(&self) -> bool {
        self.start_s.is_finite() && !self.end_s.is_nan() && self.start_s <= self.end_s
    }
}

/// Whether any window of `windows` contains `t_s`.
pub(crate) fn in_any(windows: &[TimeWindow], t_s: f64) -> bool {
    windows.iter().any(|w| w.contains(t_s))
}

/// Items waiting for their arrival time.
#[derive(Debug, Clone)]
pub(crate) struct DelayLine<T> {
    /// Sorted by (arrival, sequence number).
    pending: Vec<(f64, u64, T)>,
    next_seq: u64,
}

impl<T> Default for DelayLine<T> {
    fn default() -> Self {
        Self {
            pending: Vec::new(),
            next_seq: 0,
        }
    }
}

impl<T> DelayLine<T> {
    /// Queues `item` to arrive at `arrival_s`.
    pub(crate) fn push(&mut self, arrival_s: f64, item: T) {
        let seq = self.next_seq;
        self.next_seq += 1;
        let at = self
            .pending
            .partition_point(|(t, s, _)| (*t, *s) <= (arrival_s, seq));
        self.pending.insert(at, (arrival_s, seq, item));
    }

    /// Removes and returns, in arrival order, every item that has arrived by `now_s`.
    pub(crate) fn pop_arrived(&mut self, now_s: f64) -> Vec<T> {
        let n = self.pending.partition_point(|(t, _, _)| *t <= now_s);
        self.pending.drain(..n).map(|(_, _, item)| item).collect()
    }

    /// Arrival time of the earliest pending item.
    #[cfg(test)]
    pub(crate) fn next_arrival_s(&self) -> Option<f64> {
        self.pending.first().map(|(t, _, _)| *t)
    }

    /// Number of items still in flight.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.pending.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delivers_in_arrival_order_and_keeps_send_order_on_ties() {
        let mut d = DelayLine::default();
        d.push(0.3, "c");
        d.push(0.1, "a");
        d.push(0.3, "d");
        d.push(0.2, "b");
        assert_eq!(d.next_arrival_s(), Some(0.1));
        assert_eq!(d.pop_arrived(0.25), vec!["a", "b"]);
        assert_eq!(d.len(), 2);
        assert_eq!(d.pop_arrived(1.0), vec!["c", "d"]);
        assert!(d.pop_arrived(2.0).is_empty());
    }

    #[test]
    fn windows_are_closed_open() {
        let w = TimeWindow {
            start_s: 1.0,
            end_s: 2.0,
        };
        assert!(w.contains(1.0) && w.contains(1.999) && !w.contains(2.0) && !w.contains(0.5));
        assert!(in_any(&[w], 1.5));
    }
}
