//! The ground station's uplink between the control loop and the link task: one slot per
//! streamed packet kind, so nothing queues up behind a slow or stalled transport.
//!
//! Takes packets from the control loop ([`Uplink::put`]); hands the link task
//! everything waiting ([`Uplink::take`]) in the order it should go on the air:
//! one-off packets first, in order (parameters, notify-stop), then the newest setpoint,
//! then the newest external pose, then the newest keep-alive. A setpoint the link task has not picked up yet is
//! overwritten by the next one (counted), never queued behind it: after a stall the
//! transport gets the current setpoint, not a backlog. The lanes are
//! [`super::session::Lane`]'s.
//!
//! The uplink is the slow path: the paced daemon's control loop sends straight to the
//! transport when the link task is not holding it and nothing is waiting here, and
//! puts its packets here only otherwise. Waking the link task for every tick cost the
//! tick 15–21 µs (p50) of its ~25 µs, and up to 600 µs at p99 on a loaded VM.

use std::collections::VecDeque;
use std::sync::{Mutex, MutexGuard, PoisonError};

use tokio::sync::Notify;

use super::session::{Lane, CONTROL_QUEUE_LEN};

/// What the uplink holds.
#[derive(Debug, Default)]
struct Slots {
    setpoint: Option<Vec<u8>>,
    ext_pose: Option<Vec<u8>>,
    keepalive: Option<Vec<u8>>,
    control: VecDeque<Vec<u8>>,
    closed: bool,
    overwritten: u64,
    refused: u64,
}

/// The control loop's side puts, the link task's side takes; share it in an `Arc`.
#[derive(Debug, Default)]
pub struct Uplink {
    slots: Mutex<Slots>,
    ready: Notify,
}

/// Counters of an [`Uplink`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct UplinkStats {
    /// Setpoints and poses overwritten before the link task took them.
    pub overwritten: u64,
    /// One-off packets refused because [`CONTROL_QUEUE_LEN`] were waiting.
    pub refused: u64,
}

impl Uplink {
    /// An empty, open uplink.
    pub fn new() -> Self {
        Self::default()
    }

    fn slots(&self) -> MutexGuard<'_, Slots> {
        // The slots hold plain data: a panic elsewhere cannot leave them inconsistent.
        self.slots.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Puts a packet in its lane; false once the uplink is closed or when the one-off
    /// queue is full.
    pub fn put(&self, bytes: Vec<u8>) -> bool {
        self.put_lanes(std::iter::once(bytes)) == Some(0)
    }

    /// Puts each packet in its lane and wakes the reader once (a tick's setpoint, pose and
    /// keep-alive in one hand-over); false once the uplink is closed. One-off packets the
    /// full queue refuses are counted ([`UplinkStats::refused`]).
    pub fn put_all(&self, packets: impl IntoIterator<Item = Vec<u8>>) -> bool {
        self.put_lanes(packets).is_some()
    }

    /// The packets into their lanes: `None` once closed, else how many were refused.
    fn put_lanes(&self, packets: impl IntoIterator<Item = Vec<u8>>) -> Option<usize> {
        let mut slots = self.slots();
        if slots.closed {
            return None;
        }
        let mut refused = 0;
        for bytes in packets {
            let slot = match Lane::of(&bytes) {
                Lane::Setpoint => &mut slots.setpoint,
                Lane::ExtPose => &mut slots.ext_pose,
                Lane::Keepalive => &mut slots.keepalive,
                Lane::Control => {
                    if slots.control.len() >= CONTROL_QUEUE_LEN {
                        slots.refused += 1;
                        refused += 1;
                    } else {
                        slots.control.push_back(bytes);
                    }
                    continue;
                }
            };
            if slot.replace(bytes).is_some() {
                slots.overwritten += 1;
            }
        }
        drop(slots);
        self.ready.notify_one();
        Some(refused)
    }

    /// Everything waiting, in sending order; empties the slots.
    pub fn take(&self) -> Vec<Vec<u8>> {
        let mut slots = self.slots();
        let mut out: Vec<Vec<u8>> = slots.control.drain(..).collect();
        out.extend(slots.setpoint.take());
        out.extend(slots.ext_pose.take());
        out.extend(slots.keepalive.take());
        out
    }

    /// Whether nothing is waiting.
    pub fn is_empty(&self) -> bool {
        let slots = self.slots();
        slots.control.is_empty()
            && slots.setpoint.is_none()
            && slots.ext_pose.is_none()
            && slots.keepalive.is_none()
    }

    /// Waits until something was put: true; false once the uplink is closed and drained.
    /// Takes nothing: the reader takes ([`Self::take`]) while it holds the transport, so
    /// that a writer that sends straight to the transport when the uplink is empty
    /// never overtakes what the reader took.
    pub async fn ready(&self) -> bool {
        loop {
            // Register before looking, so a put between the look and the wait wakes us.
            let notified = self.ready.notified();
            if !self.is_empty() {
                return true;
            }
            if self.slots().closed {
                return false;
            }
            notified.await;
        }
    }

    /// Closes the uplink: later puts fail; what is waiting can still be taken.
    pub fn close(&self) {
        self.slots().closed = true;
        self.ready.notify_one();
    }

    /// Counters so far.
    pub fn stats(&self) -> UplinkStats {
        let slots = self.slots();
        UplinkStats {
            overwritten: slots.overwritten,
            refused: slots.refused,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::crtp::ExtPose;
    use crate::link::session::test_setpoint as setpoint;

    #[test]
    fn a_stalled_reader_gets_the_newest_setpoint_not_a_backlog() {
        let up = Uplink::new();
        for thrust in [1000, 2000, 3000] {
            assert!(up.put(setpoint(thrust)));
        }
        let pose = ExtPose {
            pos_in_world_m: [0.0; 3],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        }
        .encode()
        .to_bytes();
        assert!(up.put(pose.clone()));
        assert!(up.put(vec![0x20, 1]));
        assert!(up.put(vec![0x20, 2]));
        assert_eq!(
            up.take(),
            vec![vec![0x20, 1], vec![0x20, 2], setpoint(3000), pose]
        );
        assert!(up.take().is_empty());
        assert_eq!(up.stats().overwritten, 2);
    }

    #[test]
    fn closing_refuses_new_packets_and_ends_the_reader_after_the_rest() {
        let up = Uplink::new();
        assert!(up.put(setpoint(1000)));
        up.close();
        assert!(!up.put(setpoint(2000)));
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("runtime");
        assert!(rt.block_on(up.ready()));
        assert_eq!(up.take(), vec![setpoint(1000)]);
        assert!(!rt.block_on(up.ready()));
    }

    #[test]
    fn the_reader_wakes_on_a_put_from_another_thread() {
        let up = std::sync::Arc::new(Uplink::new());
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .expect("runtime");
        let writer = {
            let up = up.clone();
            std::thread::spawn(move || {
                std::thread::sleep(std::time::Duration::from_millis(20));
                up.put(setpoint(1234));
            })
        };
        let got = rt.block_on(async {
            tokio::time::timeout(std::time::Duration::from_secs(5), up.ready()).await
        });
        writer.join().expect("writer");
        assert!(got.expect("woken"));
        assert_eq!(up.take(), vec![setpoint(1234)]);
    }

    #[test]
    fn the_one_off_queue_is_bounded() {
        let up = Uplink::new();
        for _ in 0..CONTROL_QUEUE_LEN {
            assert!(up.put(vec![0x20]));
        }
        assert!(!up.put(vec![0x20]));
        assert_eq!(up.stats().refused, 1);
    }
}
