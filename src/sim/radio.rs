//! Radio emulation, two models of the air between the ground and the drone.
//!
//! - [`RadioModel::Crazyradio`] (the default): what a Crazyradio and a Crazyflie do. Every
//!   transaction is one packet up and its ack down; the nRF24 hardware retries a packet
//!   whose ack does not come [`HARDWARE_RETRIES`] times (crazyradio 0.7.0 `reset()`:
//!   `set_arc(3)`), and the drone's own packets travel only in acks. [`CrazyradioAir`]
//!   draws each try's fate; the ground's side of the protocol (resend until acked, null
//!   polls, the link timeout) is [`crate::link::session::RadioSession`], which the
//!   simulator drives once a physics step. Loss on the air therefore shows up as delay
//!   and, past the link timeout, as a dead link, never as a silent gap.
//! - [`RadioModel::IndependentDrop`], a named fault: each packet is dropped or delayed on
//!   its own, with no acknowledgement or retry, one [`RadioChannel`] per direction. It
//!   is also how datagram transports behave (the UDP server of [`super::serve`]).
//!
//! Each direction draws from its own seeded stream.

use std::collections::VecDeque;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::channel::{in_any, DelayLine, TimeWindow};
use super::{rng_stream, SimError};
use crate::link::crtp::PORT_SUPERVISOR;
use crate::link::session::Lane;

/// Retransmissions the nRF24 hardware makes of a packet whose ack did not come, before
/// the transaction counts as lost (crazyradio 0.7.0, `Crazyradio::reset`: `set_arc(3)`).
pub const HARDWARE_RETRIES: usize = 3;

/// Which model of the air the in-process link flies through.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RadioModel {
    /// A Crazyradio: acked transactions retried until they get through, one per physics
    /// step (1 ms), the link dead after its timeout without an ack.
    #[default]
    Crazyradio,
    /// A named fault: packets dropped and delayed independently, no acks, no retries.
    IndependentDrop,
}

/// Faults applied to CRTP packets in both directions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RadioFaults {
    /// Model of the air. Default [`RadioModel::Crazyradio`].
    pub model: RadioModel,
    /// One-way latency, s (independent-drop model and datagram transports; a Crazyradio
    /// transaction takes one physics step). Default 0.002.
    pub latency_s: f64,
    /// Standard deviation of extra, non-negative (half-normal) latency, s (as
    /// `latency_s`). Default 0.
    pub latency_jitter_s: f64,
    /// Probability that a packet is lost on the air: per hardware try and direction
    /// (Crazyradio), or per packet (independent drop). Default 0.
    pub loss_probability: f64,
    /// Windows of simulated time during which nothing gets through the air. Default none.
    pub burst_losses: Vec<TimeWindow>,
}

impl Default for RadioFaults {
    fn default() -> Self {
        Self {
            model: RadioModel::Crazyradio,
            latency_s: 0.002,
            latency_jitter_s: 0.0,
            loss_probability: 0.0,
            burst_losses: Vec::new(),
        }
    }
}

impl RadioFaults {
    /// No latency and no loss.
    pub fn ideal() -> Self {
        Self {
            latency_s: 0.0,
            ..Self::default()
        }
    }

    /// Checks ranges, naming the bad key.
    pub fn validate(&self) -> Result<(), SimError> {
        check_non_negative("radio.latency_s", self.latency_s)?;
        check_non_negative("radio.latency_jitter_s", self.latency_jitter_s)?;
        check_probability("radio.loss_probability", self.loss_probability)?;
        if self.burst_losses.iter().any(|w| !w.is_valid()) {
            return Err(SimError::Config("radio.burst_losses".into()));
        }
        Ok(())
    }
}

pub(crate) fn check_non_negative(key: &str, v: f64) -> Result<(), SimError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(SimError::Config(key.into()))
    }
}

pub(crate) fn check_probability(key: &str, v: f64) -> Result<(), SimError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(SimError::Config(key.into()))
    }
}

/// Draws a half-normal extra delay with standard deviation `sigma_s`.
pub(crate) fn half_normal(rng: &mut ChaCha8Rng, sigma_s: f64) -> f64 {
    if sigma_s <= 0.0 {
        return 0.0;
    }
    let z: f64 = rng.sample(rand_distr::StandardNormal);
    z.abs() * sigma_s
}

/// What became of one Crazyradio transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Transaction {
    /// The packet reached the drone on at least one try.
    pub delivered: bool,
    /// An ack reached the ground.
    pub acked: bool,
}

/// The air between a Crazyradio and a Crazyflie.
#[derive(Debug, Clone)]
pub(crate) struct CrazyradioAir {
    faults: RadioFaults,
    rng: ChaCha8Rng,
    /// The drone took the last packet but its ack was lost: with safelink the ground
    /// resends under the same sequence bit, and the drone drops that as a duplicate.
    duplicate_pending: bool,
    /// The drone's packets waiting for an ack to ride in.
    pub(crate) to_ground: VecDeque<Vec<u8>>,
    /// Transactions whose every try was lost.
    pub(crate) lost: u64,
}

impl CrazyradioAir {
    pub(crate) fn new(faults: RadioFaults, seed: u64, stream: u64) -> Self {
        Self {
            faults,
            rng: rng_stream(seed, stream),
            duplicate_pending: false,
            to_ground: VecDeque::new(),
            lost: 0,
        }
    }

    /// Puts one transaction on the air at `now_s`: up to `1 + HARDWARE_RETRIES` tries,
    /// each a packet up and an ack down. The same number of random draws happens
    /// whatever the outcome, so a trajectory does not depend on faults elsewhere.
    pub(crate) fn transact(&mut self, now_s: f64) -> Transaction {
        let blackout = in_any(&self.faults.burst_losses, now_s);
        let mut delivered = false;
        let mut acked = false;
        for _ in 0..=HARDWARE_RETRIES {
            let up = self.rng.random::<f64>() >= self.faults.loss_probability;
            let down = self.rng.random::<f64>() >= self.faults.loss_probability;
            if blackout || acked {
                continue;
            }
            delivered |= up;
            acked = up && down;
        }
        if !acked {
            self.lost += 1;
        }
        Transaction { delivered, acked }
    }

    /// Whether the drone acts on a packet the air `delivered`: not when it is the
    /// duplicate of one it already took (safelink's sequence bit, see
    /// [`CrazyradioAir::duplicate_pending`]).
    pub(crate) fn accepts(&mut self, outcome: Transaction) -> bool {
        if !outcome.delivered {
            return false;
        }
        let fresh = !self.duplicate_pending;
        // Taken (or dropped as a duplicate) without an ack: the ground resends under the
        // same sequence bit. Acked: both sides move on to the next bit.
        self.duplicate_pending = !outcome.acked;
        fresh
    }

    /// The ack's payload: the drone's oldest waiting packet, or an empty ack.
    pub(crate) fn ack_payload(&mut self) -> Vec<u8> {
        self.to_ground.pop_front().unwrap_or_default()
    }
}

/// The air for broadcasts (Crazyradio, no ack): the nRF51 hands a packet on the
/// broadcast address to the STM32 as `SYSLINK_RADIO_RAW_BROADCAST`, which takes it best
/// effort and sends no ack (`radiolink.c`, `radiolinkSyslinkDispatch`: "broadcasts are
/// best effort", "no ack for broadcasts"), so the ground cannot know to send it again:
/// each broadcast is one try, lost with the air's loss probability or in a blackout,
/// drawn from a stream of its own so broadcasts leave the unicast draws as they were.
#[derive(Debug, Clone)]
pub(crate) struct BroadcastAir {
    faults: RadioFaults,
    rng: ChaCha8Rng,
    /// Broadcasts that reached the drone.
    pub(crate) received: u64,
    /// Broadcasts the air lost.
    pub(crate) lost: u64,
}

impl BroadcastAir {
    pub(crate) fn new(faults: RadioFaults, seed: u64, stream: u64) -> Self {
        Self {
            faults,
            rng: rng_stream(seed, stream),
            received: 0,
            lost: 0,
        }
    }

    /// Whether one broadcast at `now_s` reaches the drone (one draw whatever the outcome).
    pub(crate) fn arrives(&mut self, now_s: f64) -> bool {
        let up = self.rng.random::<f64>() >= self.faults.loss_probability;
        let arrives = up && !in_any(&self.faults.burst_losses, now_s);
        if arrives {
            self.received += 1;
        } else {
            self.lost += 1;
        }
        arrives
    }
}

/// Offset of the external-pose stream from a channel's own stream number.
const POSE_STREAM_OFFSET: u64 = 1000;
/// Offset of the supervisor port's stream (keep-alives, state requests) from a channel's
/// own stream number.
const SUPERVISOR_STREAM_OFFSET: u64 = 2000;

/// One direction of the radio.
#[derive(Debug, Clone)]
pub(crate) struct RadioChannel {
    faults: RadioFaults,
    rng: ChaCha8Rng,
    /// External poses draw from their own stream: whether the ground forwards them does
    /// not change which setpoints are lost.
    pose_rng: ChaCha8Rng,
    /// So does the supervisor port (the emergency-stop watchdog's keep-alives, the state
    /// requests of links that poll it).
    supervisor_rng: ChaCha8Rng,
    line: DelayLine<Vec<u8>>,
    /// Packets dropped so far.
    pub(crate) lost: u64,
}

impl RadioChannel {
    pub(crate) fn new(faults: RadioFaults, seed: u64, stream: u64) -> Self {
        Self {
            faults,
            rng: rng_stream(seed, stream),
            pose_rng: rng_stream(seed, stream + POSE_STREAM_OFFSET),
            supervisor_rng: rng_stream(seed, stream + SUPERVISOR_STREAM_OFFSET),
            line: DelayLine::default(),
            lost: 0,
        }
    }

    /// Sends `packet` at `now_s`; it is lost or queued for arrival. Random draws happen
    /// for every packet whatever the outcome, so a trajectory does not depend on which
    /// faults are scheduled elsewhere.
    pub(crate) fn send(&mut self, now_s: f64, packet: Vec<u8>) {
        let rng = if packet.first().is_some_and(|h| h >> 4 == PORT_SUPERVISOR) {
            &mut self.supervisor_rng
        } else if Lane::of(&packet) == Lane::ExtPose {
            &mut self.pose_rng
        } else {
            &mut self.rng
        };
        let lost_iid = rng.random::<f64>() < self.faults.loss_probability;
        let jitter = half_normal(rng, self.faults.latency_jitter_s);
        if lost_iid || in_any(&self.faults.burst_losses, now_s) {
            self.lost += 1;
            return;
        }
        self.line
            .push(now_s + self.faults.latency_s + jitter, packet);
    }

    /// Packets that have arrived by `now_s`.
    pub(crate) fn receive(&mut self, now_s: f64) -> Vec<Vec<u8>> {
        self.line.pop_arrived(now_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn air(loss: f64) -> CrazyradioAir {
        CrazyradioAir::new(
            RadioFaults {
                loss_probability: loss,
                burst_losses: vec![TimeWindow::lasting(1.0, 0.5)],
                ..RadioFaults::default()
            },
            3,
            1,
        )
    }

    #[test]
    fn hardware_retries_make_a_lossy_air_mostly_reliable() {
        let mut a = air(0.3);
        let n = 20_000;
        let acked = (0..n)
            .filter(|k| a.transact(f64::from(*k) * 1e-5).acked)
            .count();
        // A try gets through with 0.7 * 0.7 = 0.49; four tries fail with 0.51^4 = 6.8 %.
        let lost = 1.0 - acked as f64 / f64::from(n);
        assert!((0.055..0.08).contains(&lost), "{lost}");
    }

    #[test]
    fn nothing_gets_through_in_a_blackout() {
        let mut a = air(0.0);
        assert!(a.transact(0.99).acked);
        let t = a.transact(1.2);
        assert_eq!((t.delivered, t.acked), (false, false));
        assert!(a.transact(1.5).acked);
    }

    #[test]
    fn a_packet_taken_without_ack_makes_the_next_one_a_duplicate() {
        let mut a = air(0.0);
        let lost_ack = Transaction {
            delivered: true,
            acked: false,
        };
        let ok = Transaction {
            delivered: true,
            acked: true,
        };
        assert!(a.accepts(lost_ack), "the drone takes it");
        assert!(!a.accepts(lost_ack), "resend: duplicate, ack lost again");
        assert!(!a.accepts(ok), "resend: duplicate, acked");
        assert!(a.accepts(ok), "in step again");
    }

    #[test]
    fn delays_packets_by_the_latency() {
        let mut ch = RadioChannel::new(
            RadioFaults {
                latency_s: 0.01,
                ..RadioFaults::default()
            },
            1,
            0,
        );
        ch.send(0.0, vec![1]);
        assert!(ch.receive(0.009).is_empty());
        assert_eq!(ch.receive(0.0101), vec![vec![1]]);
    }

    #[test]
    fn loses_about_the_configured_fraction_and_all_in_bursts() {
        let mut ch = RadioChannel::new(
            RadioFaults {
                loss_probability: 0.2,
                burst_losses: vec![TimeWindow {
                    start_s: 10.0,
                    end_s: 11.0,
                }],
                ..RadioFaults::ideal()
            },
            7,
            0,
        );
        for i in 0..10_000 {
            ch.send(f64::from(i) * 1e-3, vec![0]);
        }
        let got = ch.receive(100.0).len();
        assert!((7700..8300).contains(&got), "received {got} of 10000");
        for i in 0..100 {
            ch.send(10.0 + f64::from(i) * 1e-3, vec![0]);
        }
        assert!(ch.receive(100.0).is_empty());
    }
}
