//! The radio session: one Crazyradio connection run packet by packet as
//! crazyflie-link's connection thread runs it, with the uplink made latest-only.
//!
//! Takes the CRTP packets the flight stack wants sent ([`RadioSession::queue`]) and the
//! outcome of each radio transaction (acked with its payload, or not); hands on the
//! packet to put on the air next ([`RadioSession::transmission`]) and the drone's
//! packets that rode back in the acks. What crazyflie-link 0.5.1 does, and this keeps
//! (`crazyradio_connection.rs`, `ConnectionThread::run` and `parse_uri`, read at the
//! published 0.5.1 source):
//! - a packet that is not acked is sent again, with no limit and no delay, until it is
//!   acked or the link times out; loss on the air shows up as delay, never as a gap;
//! - with nothing to send, a one-byte null packet (`0xFF`) polls the drone, so its
//!   packets (which only travel in acks) come back at the transaction rate;
//! - the connection is dead once no ack of any kind (an empty one counts) arrived for
//!   its timeout (`?timeout=` in milliseconds, default 1000); after that every send
//!   fails and nothing reconnects by itself.
//!
//! What this changes: crazyflie-link queues every packet in an unbounded FIFO, so after
//! a radio burst the drone is fed every stale setpoint in order. Here each kind of
//! packet the flight stack streams has one slot ([`Lane`]): a newer setpoint (or
//! external pose) overwrites the one waiting, and replaces one still being resent. A
//! resend that carries other bytes is safe with safelink: if the old packet did reach
//! the drone and only its ack was lost, the drone takes the replacement (same sequence
//! bit) for a duplicate and drops it, so it flies on the older setpoint for one
//! transaction. One-off packets (parameters, logging, the supervisor) keep their order in
//! a short bounded queue and are never replaced.

use std::collections::VecDeque;

use super::crtp::{
    SafetyPaths, CHANNEL_GENERIC_SETPOINT, CHANNEL_LOC_EXT_POSITION, CHANNEL_LOC_GENERIC,
    LOC_TYPE_EXT_POSE, NULL_PACKET_HEADER, PORT_LOCALIZATION, PORT_SETPOINT, PORT_SETPOINT_GENERIC,
};

/// crazyflie-link's link timeout when the URI sets none, s (`parse_uri`: 1000 ms).
pub const DEFAULT_LINK_TIMEOUT_S: f64 = 1.0;
/// One-off packets that may wait at once; more are refused (a flight stack that queues
/// this many parameter or log requests without the radio draining them has a bug).
pub const CONTROL_QUEUE_LEN: usize = 64;
/// Window over which link quality is the fraction of acked transactions, s (as
/// crazyflie-link's statistics snapshot, `maybe_update_snapshot`: 1 s).
pub const QUALITY_WINDOW_S: f64 = 1.0;
/// A setpoint or pose not on the air within this long of its hand-over is dropped, and one
/// still unacked after it is abandoned, s. The ground streams both every 10 ms, so a
/// fresher one normally replaces it well before; after a blackout this is what keeps a
/// stale setpoint from reaching the drone (and taking the commander back from the
/// on-board failsafe app) when the link returns. crazyflie-link has no such rule: its
/// queue replays everything in order.
pub const STREAM_EXPIRY_S: f64 = 0.02;

/// The null packet a Crazyradio sends to poll the drone when it has nothing to say.
pub const NULL_PACKET: [u8; 1] = [NULL_PACKET_HEADER];

/// Which slot of the uplink a packet travels in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    /// Setpoints (legacy RPYT on port 3, generic setpoints on port 7 channel 0): only the
    /// newest matters.
    Setpoint,
    /// External position or pose (port 6): only the newest matters.
    ExtPose,
    /// The supervisor's emergency-stop watchdog notification (port 9, channel 1,
    /// `CMD_EMERGENCY_STOP_WATCHDOG`): the ground is alive; only the newest matters.
    Keepalive,
    /// Everything else (parameters, logging, notify-setpoints-stop, the supervisor, the
    /// high-level commander): in order, each delivered.
    Control,
}

impl Lane {
    /// The lane of a CRTP packet (header byte first).
    pub fn of(packet: &[u8]) -> Self {
        let Some(&header) = packet.first() else {
            return Self::Control;
        };
        let (port, channel) = (header >> 4, header & 0x03);
        match (port, channel) {
            (PORT_SETPOINT, _) => Self::Setpoint,
            (PORT_SETPOINT_GENERIC, CHANNEL_GENERIC_SETPOINT) => Self::Setpoint,
            (PORT_LOCALIZATION, CHANNEL_LOC_EXT_POSITION) => Self::ExtPose,
            (PORT_LOCALIZATION, CHANNEL_LOC_GENERIC)
                if packet.get(1) == Some(&LOC_TYPE_EXT_POSE) =>
            {
                Self::ExtPose
            }
            _ if SafetyPaths::is_watchdog_notification(packet) => Self::Keepalive,
            _ => Self::Control,
        }
    }
}

/// Why a packet was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SessionError {
    /// The connection timed out (no ack for the timeout); it takes nothing any more.
    #[error("radio link dead: no acknowledgement for {timeout_ms} ms")]
    Dead {
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// The one-off queue is full.
    #[error("radio uplink: {CONTROL_QUEUE_LEN} one-off packets already waiting")]
    ControlQueueFull,
}

/// A packet waiting or on the air, with when the flight stack handed it over.
#[derive(Debug, Clone, PartialEq)]
struct Queued {
    bytes: Vec<u8>,
    queued_s: f64,
    lane: Lane,
}

/// What a session has done so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SessionStats {
    /// Transactions put on the air (first sends, resends and null polls).
    pub transactions: u64,
    /// Transactions acked.
    pub acked: u64,
    /// Packets of the flight stack acked (delivered).
    pub delivered: u64,
    /// Resends of a packet not yet acked.
    pub resends: u64,
    /// Setpoints and poses overwritten by a newer one before they were acked.
    pub superseded: u64,
    /// Packets of the drone that rode back in acks.
    pub downlink: u64,
    /// Setpoints and poses dropped or abandoned after [`STREAM_EXPIRY_S`].
    pub expired: u64,
    /// Time from hand-over to ack of the newest delivered setpoint, s.
    pub last_setpoint_latency_s: Option<f64>,
}

/// One connection of a Crazyradio to one Crazyflie (see the module docs).
#[derive(Debug, Clone)]
pub struct RadioSession {
    timeout_s: f64,
    opened_s: f64,
    setpoint: Option<Queued>,
    ext_pose: Option<Queued>,
    keepalive: Option<Queued>,
    control: VecDeque<Queued>,
    in_flight: Option<Queued>,
    /// A null poll is on the air and not acked: like any packet it is resent until acked
    /// (crazyflie-link resends whatever it sent), so the drone, which may have taken it,
    /// drops the resend as a duplicate instead of a packet that carries something.
    null_in_flight: bool,
    /// Lane of the last streamed packet sent, so setpoints and poses take turns.
    last_streamed: Lane,
    last_ack_s: Option<f64>,
    dead: bool,
    /// `(time, acked)` of the transactions in the quality window.
    window: VecDeque<(f64, bool)>,
    stats: SessionStats,
}

impl RadioSession {
    /// A connection opened at `now_s` that dies after `timeout_s` without an ack.
    pub fn open(now_s: f64, timeout_s: f64) -> Self {
        Self {
            timeout_s,
            opened_s: now_s,
            setpoint: None,
            ext_pose: None,
            keepalive: None,
            control: VecDeque::new(),
            in_flight: None,
            null_in_flight: false,
            last_streamed: Lane::ExtPose,
            last_ack_s: None,
            dead: false,
            window: VecDeque::new(),
            stats: SessionStats::default(),
        }
    }

    /// The link timeout, s.
    pub fn timeout_s(&self) -> f64 {
        self.timeout_s
    }

    fn dead_error(&self) -> SessionError {
        SessionError::Dead {
            timeout_ms: (self.timeout_s * 1000.0).round() as u64,
        }
    }

    /// Whether the connection is alive at `now_s`; it dies (for good) once no ack came
    /// for the timeout since the last ack, or since it opened.
    pub fn alive(&mut self, now_s: f64) -> bool {
        if !self.dead {
            let since = self.last_ack_s.unwrap_or(self.opened_s);
            // crazyflie-link loops `while last_pk_time.elapsed() < timeout`.
            if now_s - since >= self.timeout_s {
                self.dead = true;
            }
        }
        !self.dead
    }

    /// Hands a packet over at `now_s`: into its lane's slot (overwriting a waiting
    /// setpoint or pose) or onto the one-off queue.
    pub fn queue(&mut self, now_s: f64, bytes: Vec<u8>) -> Result<(), SessionError> {
        if !self.alive(now_s) {
            return Err(self.dead_error());
        }
        let lane = Lane::of(&bytes);
        let packet = Queued {
            bytes,
            queued_s: now_s,
            lane,
        };
        let slot = match lane {
            Lane::Setpoint => &mut self.setpoint,
            Lane::ExtPose => &mut self.ext_pose,
            Lane::Keepalive => &mut self.keepalive,
            Lane::Control => {
                if self.control.len() >= CONTROL_QUEUE_LEN {
                    return Err(SessionError::ControlQueueFull);
                }
                self.control.push_back(packet);
                return Ok(());
            }
        };
        if slot.replace(packet).is_some() {
            self.stats.superseded += 1;
        }
        Ok(())
    }

    /// The bytes to put on the air at `now_s`: the packet not yet acked (or the newer
    /// packet of its lane that replaces it), else the next waiting one, else a null
    /// poll; `None` once the connection is dead.
    pub fn transmission(&mut self, now_s: f64) -> Option<Vec<u8>> {
        if !self.alive(now_s) {
            return None;
        }
        self.drop_expired(now_s);
        if let Some(current) = &self.in_flight {
            let newer = match current.lane {
                Lane::Setpoint => self.setpoint.take(),
                Lane::ExtPose => self.ext_pose.take(),
                Lane::Keepalive => self.keepalive.take(),
                Lane::Control => None,
            };
            if let Some(newer) = newer {
                self.stats.superseded += 1;
                self.in_flight = Some(newer);
            } else {
                self.stats.resends += 1;
            }
        } else if self.null_in_flight {
            self.stats.resends += 1;
        } else {
            self.in_flight = self.next_waiting();
            self.null_in_flight = self.in_flight.is_none();
        }
        self.stats.transactions += 1;
        Some(
            self.in_flight
                .as_ref()
                .map_or_else(|| NULL_PACKET.to_vec(), |p| p.bytes.clone()),
        )
    }

    /// Drops waiting streamed packets, and abandons an unacked one, older than
    /// [`STREAM_EXPIRY_S`].
    fn drop_expired(&mut self, now_s: f64) {
        let expired = |p: &Queued| p.lane != Lane::Control && now_s - p.queued_s > STREAM_EXPIRY_S;
        for slot in [&mut self.setpoint, &mut self.ext_pose, &mut self.keepalive] {
            if slot.as_ref().is_some_and(expired) {
                *slot = None;
                self.stats.expired += 1;
            }
        }
        if self.in_flight.as_ref().is_some_and(expired) {
            // The drone may have taken it (only the ack was lost): a null poll takes its
            // sequence slot, so nothing that matters is dropped as a duplicate.
            self.in_flight = None;
            self.null_in_flight = true;
            self.stats.expired += 1;
        }
    }

    /// The next packet to send: one-off packets first, then setpoints and poses in
    /// turn (the older first when only one kind waits, each kind when both do), then
    /// the keep-alive.
    fn next_waiting(&mut self) -> Option<Queued> {
        if let Some(p) = self.control.pop_front() {
            return Some(p);
        }
        let take_setpoint = match (&self.setpoint, &self.ext_pose) {
            (Some(_), None) => true,
            (None, Some(_)) => false,
            // The keep-alive goes when no setpoint or pose waits: the stream comes first,
            // and a keep-alive a few transactions late still comes within its second.
            (None, None) => return self.keepalive.take(),
            (Some(_), Some(_)) => self.last_streamed == Lane::ExtPose,
        };
        let packet = if take_setpoint {
            self.setpoint.take()
        } else {
            self.ext_pose.take()
        };
        if let Some(p) = &packet {
            self.last_streamed = p.lane;
        }
        packet
    }

    /// The outcome of the transaction put on the air by the last
    /// [`RadioSession::transmission`]: `Some(payload)` when acked (the payload is the
    /// drone's packet riding in the ack, empty or a null packet when it had none),
    /// `None` when no ack came. Returns the drone's packet, if any.
    pub fn complete(&mut self, now_s: f64, ack: Option<Vec<u8>>) -> Option<Vec<u8>> {
        while self
            .window
            .front()
            .is_some_and(|(t, _)| now_s - t > QUALITY_WINDOW_S)
        {
            self.window.pop_front();
        }
        self.window.push_back((now_s, ack.is_some()));
        let payload = ack?;
        self.stats.acked += 1;
        self.last_ack_s = Some(now_s);
        self.null_in_flight = false;
        if let Some(done) = self.in_flight.take() {
            self.stats.delivered += 1;
            if done.lane == Lane::Setpoint {
                self.stats.last_setpoint_latency_s = Some(now_s - done.queued_s);
            }
        }
        let is_null = payload.is_empty() || payload[0] & 0xF3 == 0xF3;
        if is_null {
            return None;
        }
        self.stats.downlink += 1;
        Some(payload)
    }

    /// Fraction of the transactions of the last second that were acked (crazyflie-link's
    /// `link_quality`); `None` before the first.
    pub fn link_quality(&self) -> Option<f64> {
        if self.window.is_empty() {
            return None;
        }
        let acked = self.window.iter().filter(|(_, a)| *a).count();
        Some(acked as f64 / self.window.len() as f64)
    }

    /// When the packet now on the air was handed over, s (`None` for a null poll).
    pub fn in_flight_queued_s(&self) -> Option<f64> {
        self.in_flight.as_ref().map(|p| p.queued_s)
    }

    /// Time of the last ack, s.
    pub fn last_ack_s(&self) -> Option<f64> {
        self.last_ack_s
    }

    /// Counters so far.
    pub fn stats(&self) -> SessionStats {
        self.stats
    }
}

/// A level rate setpoint with `thrust`, as bytes: the tests' setpoint lane packet.
#[cfg(test)]
pub(crate) fn test_setpoint(thrust: u16) -> Vec<u8> {
    super::crtp::Setpoint::RateThrust {
        roll_rate_deg_s: 0.0,
        pitch_rate_deg_s: 0.0,
        yaw_rate_deg_s: 0.0,
        thrust,
    }
    .encode()
    .to_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::crtp::{ExtPose, Setpoint};

    fn setpoint(thrust: u16) -> Vec<u8> {
        test_setpoint(thrust)
    }

    fn pose() -> Vec<u8> {
        ExtPose {
            pos_in_world_m: [0.0, 0.0, 1.0],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        }
        .encode()
        .to_bytes()
    }

    #[test]
    fn sorts_packets_into_lanes_by_port_and_channel() {
        assert_eq!(Lane::of(&setpoint(1000)), Lane::Setpoint);
        assert_eq!(
            Lane::of(&Setpoint::Stop.encode().to_bytes()),
            Lane::Setpoint
        );
        assert_eq!(Lane::of(&pose()), Lane::ExtPose);
        assert_eq!(Lane::of(&[0x20, 0, 0]), Lane::Control); // parameter TOC
        let notify = Setpoint::NotifyStop { remain_valid_ms: 0 }
            .encode()
            .to_bytes();
        assert_eq!(Lane::of(&notify), Lane::Control);
        assert_eq!(Lane::of(&[]), Lane::Control);
        // Both paths of the watchdog's notification are keep-alives; the stops are not.
        for paths in [SafetyPaths::Supervisor, SafetyPaths::Legacy] {
            let keepalive = paths.emergency_stop_watchdog().to_bytes();
            assert_eq!(Lane::of(&keepalive), Lane::Keepalive);
            let estop = paths.emergency_stop().to_bytes();
            assert_eq!(Lane::of(&estop), Lane::Control);
        }
    }

    #[test]
    fn keepalives_are_latest_only_and_go_after_the_stream() {
        let keepalive = SafetyPaths::Supervisor.emergency_stop_watchdog().to_bytes();
        let mut s = RadioSession::open(0.0, DEFAULT_LINK_TIMEOUT_S);
        s.queue(0.0, keepalive.clone()).expect("alive");
        s.queue(0.0, keepalive.clone()).expect("alive");
        s.queue(0.0, setpoint(1000)).expect("alive");
        assert_eq!(s.transmission(0.001), Some(setpoint(1000)));
        s.complete(0.001, Some(Vec::new()));
        assert_eq!(s.transmission(0.002), Some(keepalive));
        s.complete(0.002, Some(Vec::new()));
        // The second keep-alive overwrote the first: nothing else waits.
        assert_eq!(s.transmission(0.003), Some(NULL_PACKET.to_vec()));
        assert_eq!(s.stats().superseded, 1);
    }

    #[test]
    fn an_unacked_packet_is_resent_until_acked_and_loss_becomes_delay() {
        let mut s = RadioSession::open(0.0, DEFAULT_LINK_TIMEOUT_S);
        s.queue(0.0, setpoint(2000)).expect("alive");
        for k in 0..5 {
            let t = 0.001 * f64::from(k);
            assert_eq!(s.transmission(t), Some(setpoint(2000)));
            assert_eq!(s.complete(t, None), None);
        }
        assert_eq!(s.transmission(0.005), Some(setpoint(2000)));
        s.complete(0.005, Some(vec![]));
        let st = s.stats();
        assert_eq!((st.transactions, st.resends, st.delivered), (6, 5, 1));
        assert!((st.last_setpoint_latency_s.expect("delivered") - 0.005).abs() < 1e-12);
        // Nothing left: a null poll.
        assert_eq!(s.transmission(0.006), Some(NULL_PACKET.to_vec()));
    }

    #[test]
    fn an_unacked_null_poll_is_resent_before_anything_new_goes_out() {
        let mut s = RadioSession::open(0.0, DEFAULT_LINK_TIMEOUT_S);
        assert_eq!(s.transmission(0.0), Some(NULL_PACKET.to_vec()));
        s.complete(0.0, None);
        s.queue(0.0005, vec![0x20, 1]).expect("alive");
        // The drone may have taken the null: its resend (a duplicate it drops) comes
        // first, then the request under the next sequence bit.
        assert_eq!(s.transmission(0.001), Some(NULL_PACKET.to_vec()));
        s.complete(0.001, Some(vec![]));
        assert_eq!(s.transmission(0.002), Some(vec![0x20, 1]));
    }

    #[test]
    fn a_setpoint_past_its_expiry_is_never_sent_or_resent() {
        let mut s = RadioSession::open(0.0, DEFAULT_LINK_TIMEOUT_S);
        s.queue(0.0, setpoint(2000)).expect("alive");
        for k in 0..20 {
            let t = 0.001 * f64::from(k);
            assert_eq!(s.transmission(t), Some(setpoint(2000)), "at {t}");
            s.complete(t, None);
        }
        let t = STREAM_EXPIRY_S + 0.001;
        // Abandoned: a null poll (resent until acked) takes its sequence slot.
        assert_eq!(s.transmission(t), Some(NULL_PACKET.to_vec()));
        s.complete(t, Some(vec![]));
        // A setpoint that waited too long behind a blackout is dropped unsent.
        s.queue(t, setpoint(3000)).expect("alive");
        let later = t + STREAM_EXPIRY_S + 0.001;
        assert_eq!(s.transmission(later), Some(NULL_PACKET.to_vec()));
        assert_eq!(s.stats().expired, 2);
        assert_eq!(s.stats().delivered, 0);
    }

    #[test]
    fn a_newer_setpoint_replaces_the_waiting_and_the_resent_one() {
        let mut s = RadioSession::open(0.0, DEFAULT_LINK_TIMEOUT_S);
        s.queue(0.0, setpoint(2000)).expect("alive");
        s.queue(0.001, setpoint(3000)).expect("alive");
        assert_eq!(s.transmission(0.001), Some(setpoint(3000)));
        s.complete(0.001, None);
        s.queue(0.002, setpoint(4000)).expect("alive");
        // The resend carries the newest setpoint, not the stale one.
        assert_eq!(s.transmission(0.002), Some(setpoint(4000)));
        s.complete(0.002, Some(vec![]));
        assert_eq!(s.stats().superseded, 2);
        assert_eq!(s.stats().last_setpoint_latency_s, Some(0.0));
    }

    #[test]
    fn one_off_packets_keep_their_order_and_are_never_replaced() {
        let mut s = RadioSession::open(0.0, DEFAULT_LINK_TIMEOUT_S);
        s.queue(0.0, vec![0x20, 1]).expect("alive");
        s.queue(0.0, vec![0x20, 2]).expect("alive");
        s.queue(0.0, setpoint(2000)).expect("alive");
        assert_eq!(s.transmission(0.0), Some(vec![0x20, 1]));
        s.complete(0.0, None);
        // Not acked: the same one-off packet again, the setpoint waits.
        assert_eq!(s.transmission(0.001), Some(vec![0x20, 1]));
        s.complete(0.001, Some(vec![]));
        assert_eq!(s.transmission(0.002), Some(vec![0x20, 2]));
        s.complete(0.002, Some(vec![]));
        assert_eq!(s.transmission(0.003), Some(setpoint(2000)));
        for _ in 0..CONTROL_QUEUE_LEN {
            s.queue(0.003, vec![0x20]).expect("room");
        }
        assert_eq!(
            s.queue(0.003, vec![0x20]),
            Err(SessionError::ControlQueueFull)
        );
    }

    #[test]
    fn setpoints_and_poses_take_turns() {
        let mut s = RadioSession::open(0.0, DEFAULT_LINK_TIMEOUT_S);
        let mut sent = Vec::new();
        for k in 0..4 {
            let t = 0.001 * f64::from(k);
            s.queue(t, setpoint(2000)).expect("alive");
            s.queue(t, pose()).expect("alive");
            let p = s.transmission(t).expect("alive");
            s.complete(t, Some(vec![]));
            sent.push(Lane::of(&p));
        }
        assert_eq!(
            sent,
            [Lane::Setpoint, Lane::ExtPose, Lane::Setpoint, Lane::ExtPose]
        );
    }

    #[test]
    fn the_link_dies_after_its_timeout_without_an_ack_and_stays_dead() {
        let mut s = RadioSession::open(0.0, 0.5);
        s.queue(0.0, setpoint(2000)).expect("alive");
        s.transmission(0.0);
        s.complete(0.0, Some(vec![]));
        for k in 1..500 {
            let t = 0.001 * f64::from(k);
            assert!(s.transmission(t).is_some(), "alive at {t}");
            s.complete(t, None);
        }
        assert!(s.alive(0.4999));
        assert!(!s.alive(0.5));
        assert_eq!(s.transmission(0.5), None);
        assert_eq!(
            s.queue(0.5, setpoint(2000)),
            Err(SessionError::Dead { timeout_ms: 500 })
        );
        // An ack arriving late does not bring it back.
        s.complete(0.6, Some(vec![]));
        assert!(!s.alive(0.6));
    }

    #[test]
    fn acks_carry_the_drones_packets_and_empty_acks_count_for_liveness() {
        let mut s = RadioSession::open(0.0, 0.2);
        assert_eq!(s.transmission(0.0), Some(NULL_PACKET.to_vec()));
        assert_eq!(s.complete(0.0, Some(vec![0x21, 7])), Some(vec![0x21, 7]));
        s.transmission(0.15);
        assert_eq!(s.complete(0.15, Some(vec![0xFF])), None);
        assert!(s.alive(0.3), "the empty ack at 0.15 s kept it alive");
        assert_eq!(s.stats().downlink, 1);
        assert_eq!(s.link_quality(), Some(1.0));
        s.transmission(0.16);
        s.complete(0.16, None);
        assert_eq!(s.link_quality(), Some(2.0 / 3.0));
    }
}
