//! The Crazyradio driver: what puts a [`RadioSession`] on the air, one transaction at a
//! time, through anything that can send a packet and report its ack (a [`Transceiver`]:
//! the Crazyradio dongle in [`super::radio`], the SITL's air in tests).
//!
//! It replaces crazyflie-link's connection thread, whose unbounded queue replays every
//! packet it was handed, in order, after a blackout. The session decides what goes out
//! (latest-only setpoint and pose slots, nothing older than
//! [`super::session::STREAM_EXPIRY_S`]); the driver adds the link layer crazyflie-link
//! 0.5.1 puts around it (`crazyradio_connection.rs`, read for this): safelink, negotiated
//! with the null-port command `[0xFF, 0x05, 0x01]` (up to 10 tries, the ack echoing it),
//! then a sequence bit per direction in each header (bit 3 up, flipped on every ack;
//! bit 2 down, flipped on every new downlink payload, a repeated one dropped), and acks
//! whose payload is a null packet counted as empty.

use super::session::{RadioSession, SessionError};
use super::LinkError;

/// The null-port command that turns safelink on; the Crazyflie echoes it in the ack.
pub const SAFELINK_ENABLE: [u8; 3] = [0xFF, 0x05, 0x01];
/// Tries of the safelink negotiation (`enable_safelink`).
const SAFELINK_TRIES: usize = 10;
/// The header's link bits (bit 3 up, bit 2 down); the rest is port and channel.
const LINK_BITS: u8 = 0x0C;

/// Sends one packet and reports what came back.
pub trait Transceiver {
    /// Puts `packet` on the air (with the hardware's own retries); `Some(payload)` when
    /// an ack came (the payload may be empty), `None` when none did.
    fn transact(&mut self, packet: &[u8]) -> Result<Option<Vec<u8>>, LinkError>;
}

/// Safelink's two sequence bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Safelink {
    up: bool,
    down: bool,
}

impl Safelink {
    /// Negotiates safelink: `Some` once the Crazyflie echoed the command, `None` after
    /// [`SAFELINK_TRIES`] without (crazyflie-link then goes on without it).
    pub fn negotiate(radio: &mut dyn Transceiver) -> Result<Option<Self>, LinkError> {
        for _ in 0..SAFELINK_TRIES {
            if radio.transact(&SAFELINK_ENABLE)?.as_deref() == Some(&SAFELINK_ENABLE[..]) {
                return Ok(Some(Self::default()));
            }
        }
        Ok(None)
    }

    /// `packet` with the current sequence bits in its header.
    pub fn outgoing(&self, packet: &[u8]) -> Vec<u8> {
        let mut p = packet.to_vec();
        if let Some(h) = p.first_mut() {
            *h = (*h & !LINK_BITS) | (u8::from(self.up) << 3) | (u8::from(self.down) << 2);
        }
        p
    }

    /// The ack of the last outgoing packet: the up bit moves on; a payload whose down bit
    /// is the one expected is new (the down bit moves on), any other is a repeat and
    /// reads as empty.
    pub fn incoming(&mut self, ack: Option<Vec<u8>>) -> Option<Vec<u8>> {
        let mut payload = ack?;
        self.up = !self.up;
        match payload.first() {
            Some(h) if (h & 0x04 != 0) == self.down => self.down = !self.down,
            _ => payload.clear(),
        }
        Some(payload)
    }
}

/// A session on the air: what one transaction did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Step {
    /// A transaction ran; the drone's packet that came back, if any.
    Transacted(Option<Vec<u8>>),
    /// The session is dead (no ack for its timeout): connect again.
    Dead,
}

/// One connection: the session, its safelink state, and the link bits stripped from
/// what comes back.
#[derive(Debug, Clone)]
pub struct Driver {
    session: RadioSession,
    safelink: Option<Safelink>,
}

impl Driver {
    /// Opens a connection at `now_s` with `timeout_s`, negotiating safelink when asked.
    pub fn connect(
        now_s: f64,
        timeout_s: f64,
        use_safelink: bool,
        radio: &mut dyn Transceiver,
    ) -> Result<Self, LinkError> {
        let safelink = if use_safelink {
            Safelink::negotiate(radio)?
        } else {
            None
        };
        Ok(Self {
            session: RadioSession::open(now_s, timeout_s),
            safelink,
        })
    }

    /// Whether safelink is on.
    pub fn safelink(&self) -> bool {
        self.safelink.is_some()
    }

    /// The session.
    pub fn session(&self) -> &RadioSession {
        &self.session
    }

    /// Hands a packet to the session (see [`RadioSession::queue`]).
    pub fn queue(&mut self, now_s: f64, packet: Vec<u8>) -> Result<(), SessionError> {
        self.session.queue(now_s, packet)
    }

    /// The bytes of the next transaction at `now_s`, with the link bits set; `None` once
    /// the session is dead.
    pub fn next_transmission(&mut self, now_s: f64) -> Option<Vec<u8>> {
        let bytes = self.session.transmission(now_s)?;
        Some(match &self.safelink {
            Some(s) => s.outgoing(&bytes),
            None => bytes,
        })
    }

    /// The outcome of the transaction [`Driver::next_transmission`] gave, at `now_s`;
    /// returns the drone's packet, if any, with the link bits cleared.
    pub fn complete(&mut self, now_s: f64, ack: Option<Vec<u8>>) -> Option<Vec<u8>> {
        let ack = match self.safelink.as_mut() {
            Some(s) => s.incoming(ack),
            None => ack,
        };
        let mut packet = self.session.complete(now_s, ack)?;
        if let Some(h) = packet.first_mut() {
            *h &= !LINK_BITS;
        }
        Some(packet)
    }

    /// One whole transaction at `now_s` (for callers that hold the radio themselves).
    pub fn step(&mut self, now_s: f64, radio: &mut dyn Transceiver) -> Result<Step, LinkError> {
        let Some(bytes) = self.next_transmission(now_s) else {
            return Ok(Step::Dead);
        };
        let ack = radio.transact(&bytes)?;
        Ok(Step::Transacted(self.complete(now_s, ack)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;

    /// A radio that acks per a script and answers the safelink command.
    struct Scripted {
        acks: VecDeque<Option<Vec<u8>>>,
        sent: Vec<Vec<u8>>,
    }

    impl Transceiver for Scripted {
        fn transact(&mut self, packet: &[u8]) -> Result<Option<Vec<u8>>, LinkError> {
            self.sent.push(packet.to_vec());
            if packet == SAFELINK_ENABLE {
                return Ok(Some(SAFELINK_ENABLE.to_vec()));
            }
            Ok(self.acks.pop_front().unwrap_or(Some(Vec::new())))
        }
    }

    #[test]
    fn safelink_sets_the_up_bit_per_ack_and_drops_a_repeated_payload() {
        let mut radio = Scripted {
            acks: VecDeque::from([
                None,                // lost: the resend keeps the up bit
                Some(vec![0x20, 7]), // acked, new payload with down bit 0
                Some(vec![0x20, 7]), // the same payload again (bit 0): a repeat
                Some(vec![0x24, 8]), // the next payload (down bit 1)
            ]),
            sent: Vec::new(),
        };
        let mut d = Driver::connect(0.0, 1.0, true, &mut radio).expect("connect");
        assert!(d.safelink());
        d.queue(0.0, vec![0x30, 1, 2]).expect("alive");
        assert_eq!(
            d.step(0.0, &mut radio).expect("radio"),
            Step::Transacted(None)
        );
        assert_eq!(
            d.step(0.001, &mut radio).expect("radio"),
            Step::Transacted(Some(vec![0x20, 7]))
        );
        assert_eq!(
            d.step(0.002, &mut radio).expect("radio"),
            Step::Transacted(None)
        );
        // The link bits are cleared from what the flight stack sees.
        assert_eq!(
            d.step(0.003, &mut radio).expect("radio"),
            Step::Transacted(Some(vec![0x20, 8]))
        );
        let headers: Vec<u8> = radio.sent[1..].iter().map(|p| p[0]).collect();
        // Sent, resent (same up bit 0), then null polls carrying (up, down) = (1, 1)
        // and (0, 1).
        assert_eq!(headers, vec![0x30, 0x30, 0xFF, 0xF7]);
    }

    #[test]
    fn without_an_echo_safelink_stays_off_after_ten_tries() {
        struct Deaf(usize);
        impl Transceiver for Deaf {
            fn transact(&mut self, _: &[u8]) -> Result<Option<Vec<u8>>, LinkError> {
                self.0 += 1;
                Ok(Some(Vec::new()))
            }
        }
        let mut radio = Deaf(0);
        let d = Driver::connect(0.0, 1.0, true, &mut radio).expect("connect");
        assert!(!d.safelink());
        assert_eq!(radio.0, SAFELINK_TRIES);
    }

    #[test]
    fn a_session_without_acks_for_its_timeout_reports_dead() {
        let mut radio = Scripted {
            acks: std::iter::repeat_n(None, 2000).collect(),
            sent: Vec::new(),
        };
        let mut d = Driver::connect(0.0, 0.05, false, &mut radio).expect("connect");
        let mut t = 0.0;
        while d.step(t, &mut radio).expect("radio") != Step::Dead {
            t += 0.001;
            assert!(t < 0.1, "never died");
        }
        assert!(t >= 0.05 - 1e-9);
    }
}
