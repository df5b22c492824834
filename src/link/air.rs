//! A Crazyradio air over UDP: the [`Transceiver`] that replaces the dongle's USB calls
//! with datagrams to `groundstation sitl --air ADDR`, so the radio link's whole stack
//! (driver thread, safelink, parameter push, crazyflie-lib) runs against the simulator
//! over loopback sockets (`radio+udp://HOST:PORT`).
//!
//! # Framing
//! One datagram each way per Crazyradio transaction, each opened by one byte:
//!
//! * request: `[seq, packet…]`, `seq` in 0..=127 ([`AIR_SEQ_MASK`]), the packet the
//!   dongle would put on the air (1 to [`AIR_MAX_PACKET`] bytes, CRTP header first);
//! * reply: `[status, ack payload…]`, `status` = the request's `seq`, with bit 7
//!   ([`AIR_ACKED`]) set when an ack came (its payload, possibly empty, follows) and
//!   clear when none did (nothing follows);
//! * broadcast: `[0x80, packet…]` ([`AIR_BROADCAST`]), a packet to the Crazyflies'
//!   broadcast address ([`BROADCAST_ADDRESS`]) with acks off: one try, never answered
//!   (the nRF51 acks no broadcast, `esb.c`).
//!
//! The client waits [`AIR_REPLY_TIMEOUT_MS`] for the reply with its `seq`, and sends the
//! same datagram again, up to [`AIR_TRIES`] in all, as the nRF24 retransmits a packet
//! whose ack did not come (ESB: the same packet id, 1 + 3 retries as crazyradio's
//! `reset` sets them); the server answers a repeated `seq` with the reply it already
//! gave, without a second transaction, as the nRF24 receiver acks a retransmission with
//! the same ack payload. No reply to any try is no ack, so a proxy that drops datagrams
//! is radio loss (and, like the air, mostly delay); a late reply (another `seq`) is
//! dropped. Transactions start at most one per [`AIR_MIN_PERIOD`]: the Crazyradio is
//! a USB full-speed device, whose host schedules its transfers in 1 ms frames (USB 2.0
//! specification: full-speed frames are 1 ms long), so a dongle makes at most one send-and-read-ack
//! exchange a millisecond.

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use thiserror::Error;

use super::driver::Transceiver;
use super::LinkError;

/// Reply status bit: an ack came.
pub const AIR_ACKED: u8 = 0x80;
/// Request bit: a broadcast (no ack, no reply); the other bits are zero.
pub const AIR_BROADCAST: u8 = 0x80;
/// The radio address every Crazyflie 2.x also listens on, for broadcasts: the nRF51's
/// logical address 1, prefix `0xFF` (`PREFIX0` byte 1) on base `0xE7E7E7E7` (`BASE1`),
/// acked never (crazyflie2-nrf-firmware, `src/esb.c`, `esbInit`: "local address 1 is
/// used for broadcasts"; "broadcast => no ack").
pub const BROADCAST_ADDRESS: [u8; 5] = [0xFF, 0xE7, 0xE7, 0xE7, 0xE7];
/// The sequence number's bits in the request's and the reply's first byte.
pub const AIR_SEQ_MASK: u8 = 0x7F;
/// Most bytes the nRF24 carries in one packet or ack (nRF24LU1+ datasheet, 32-byte
/// payload; crazyradio's `send_packet` takes up to 32).
pub const AIR_MAX_PACKET: usize = 32;
/// How long the client waits for the reply to one try, ms (well above a loopback round
/// trip, so a loaded host is seldom radio loss).
pub const AIR_REPLY_TIMEOUT_MS: u64 = 20;
/// Tries of one transaction's datagram: the first and 3 retransmissions, as the nRF24
/// (crazyradio 0.7.0, `Crazyradio::reset`: `set_arc(3)`).
pub const AIR_TRIES: u32 = 4;
/// Shortest time between transaction starts: one USB full-speed frame.
pub const AIR_MIN_PERIOD: Duration = Duration::from_millis(1);

/// A datagram that does not follow the framing.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum AirError {
    /// An empty datagram.
    #[error("empty air datagram")]
    Empty,
    /// A request without a packet, or one longer than the nRF carries.
    #[error("air request of {0} packet bytes (expected 1-32)")]
    PacketLength(usize),
    /// A reply with a payload although it says no ack, or one too long.
    #[error("malformed air reply: {0}")]
    Reply(&'static str),
    /// A broadcast where a transaction was expected.
    #[error("a broadcast, not a transaction")]
    Broadcast,
}

/// The request datagram of transaction `seq` (taken modulo 128) carrying `packet`.
pub fn encode_request(seq: u8, packet: &[u8]) -> Result<Vec<u8>, AirError> {
    framed(seq & AIR_SEQ_MASK, packet)
}

/// `first` then `packet` (1 to [`AIR_MAX_PACKET`] bytes).
fn framed(first: u8, packet: &[u8]) -> Result<Vec<u8>, AirError> {
    if packet.is_empty() || packet.len() > AIR_MAX_PACKET {
        return Err(AirError::PacketLength(packet.len()));
    }
    let mut out = Vec::with_capacity(1 + packet.len());
    out.push(first);
    out.extend_from_slice(packet);
    Ok(out)
}

/// A request datagram's sequence number and packet (a broadcast is refused: see
/// [`decode_air`]).
pub fn decode_request(datagram: &[u8]) -> Result<(u8, &[u8]), AirError> {
    match decode_air(datagram)? {
        AirRequest::Transaction { seq, packet } => Ok((seq, packet)),
        AirRequest::Broadcast(_) => Err(AirError::Broadcast),
    }
}

/// The broadcast datagram carrying `packet`.
pub fn encode_broadcast(packet: &[u8]) -> Result<Vec<u8>, AirError> {
    framed(AIR_BROADCAST, packet)
}

/// What a datagram to the air asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AirRequest<'a> {
    /// A transaction `seq` (answered).
    Transaction {
        /// Its sequence number.
        seq: u8,
        /// The packet.
        packet: &'a [u8],
    },
    /// A broadcast (never answered).
    Broadcast(&'a [u8]),
}

/// A datagram to the air: a transaction or a broadcast.
pub fn decode_air(datagram: &[u8]) -> Result<AirRequest<'_>, AirError> {
    let (&first, packet) = datagram.split_first().ok_or(AirError::Empty)?;
    if packet.is_empty() || packet.len() > AIR_MAX_PACKET {
        return Err(AirError::PacketLength(packet.len()));
    }
    if first & AIR_BROADCAST != 0 {
        return Ok(AirRequest::Broadcast(packet));
    }
    Ok(AirRequest::Transaction {
        seq: first & AIR_SEQ_MASK,
        packet,
    })
}

/// The reply datagram to request `seq`: the ack's payload, `None` when no ack came.
pub fn encode_reply(seq: u8, ack: Option<&[u8]>) -> Result<Vec<u8>, AirError> {
    let seq = seq & AIR_SEQ_MASK;
    match ack {
        None => Ok(vec![seq]),
        Some(p) if p.len() > AIR_MAX_PACKET => Err(AirError::Reply("ack payload over 32 bytes")),
        Some(p) => {
            let mut out = Vec::with_capacity(1 + p.len());
            out.push(seq | AIR_ACKED);
            out.extend_from_slice(p);
            Ok(out)
        }
    }
}

/// A reply datagram's sequence number and ack (`None`: no ack).
pub fn decode_reply(datagram: &[u8]) -> Result<(u8, Option<&[u8]>), AirError> {
    let (&first, payload) = datagram.split_first().ok_or(AirError::Empty)?;
    if payload.len() > AIR_MAX_PACKET {
        return Err(AirError::Reply("ack payload over 32 bytes"));
    }
    if first & AIR_ACKED == 0 {
        if !payload.is_empty() {
            return Err(AirError::Reply("a payload without an ack"));
        }
        return Ok((first & AIR_SEQ_MASK, None));
    }
    Ok((first & AIR_SEQ_MASK, Some(payload)))
}

/// What the UDP air saw, for tests and reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AirStats {
    /// Transactions sent.
    pub transactions: u64,
    /// Replies that said acked.
    pub acked: u64,
    /// Transactions without a reply to any try.
    pub timeouts: u64,
    /// Datagrams sent again after no reply in time.
    pub retries: u64,
    /// Late or foreign datagrams dropped.
    pub dropped: u64,
    /// Broadcasts sent.
    pub broadcasts: u64,
}

/// The Crazyradio's place taken by a UDP socket to `groundstation sitl --air`.
#[derive(Debug)]
pub struct UdpAir {
    socket: UdpSocket,
    reply_timeout: Duration,
    seq: u8,
    last_start: Option<Instant>,
    stats: AirStats,
}

fn io(e: impl std::fmt::Display) -> LinkError {
    LinkError::Io(e.to_string())
}

impl UdpAir {
    /// A socket on the loopback or any interface, as `air` is, connected to `air`.
    pub fn connect(air: SocketAddr, reply_timeout: Duration) -> Result<Self, LinkError> {
        let bind: SocketAddr = if air.is_ipv4() {
            ([0, 0, 0, 0], 0).into()
        } else {
            (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
        };
        let socket = UdpSocket::bind(bind).map_err(io)?;
        socket.connect(air).map_err(io)?;
        Ok(Self {
            socket,
            reply_timeout,
            seq: 0,
            last_start: None,
            stats: AirStats::default(),
        })
    }

    /// What it saw so far.
    pub fn stats(&self) -> AirStats {
        self.stats
    }

    /// Puts `packet` on the broadcast address: one datagram, no reply waited for. Not
    /// paced here: one broadcast reaches every drone on the channel at once, so the
    /// emulated dongle paces it once for all its drones.
    pub fn broadcast(&mut self, packet: &[u8]) -> Result<(), LinkError> {
        let datagram = encode_broadcast(packet).map_err(io)?;
        self.stats.broadcasts += 1;
        match self.socket.send(&datagram) {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => Ok(()),
            Err(e) => Err(io(e)),
        }
    }

    /// Waits for the reply to `seq` until `deadline`: `Some(ack)` when it came (`ack`
    /// `None`: it says no ack), `None` when none came in time.
    #[allow(clippy::option_option)] // no reply vs. a reply that says no ack
    fn await_reply(
        &mut self,
        seq: u8,
        deadline: Instant,
    ) -> Result<Option<Option<Vec<u8>>>, LinkError> {
        let mut buf = [0u8; 64];
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            self.socket.set_read_timeout(Some(left)).map_err(io)?;
            match self.socket.recv(&mut buf) {
                Ok(n) => match decode_reply(&buf[..n]) {
                    Ok((got, ack)) if got == seq => {
                        if ack.is_some() {
                            self.stats.acked += 1;
                        }
                        return Ok(Some(ack.map(<[u8]>::to_vec)));
                    }
                    _ => self.stats.dropped += 1,
                },
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    return Ok(None);
                }
                // Nobody listening (ICMP port unreachable): no drone, no ack. Wait out
                // the timeout, as a dongle would with nothing on its channel.
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                    std::thread::sleep(deadline.saturating_duration_since(Instant::now()));
                    return Ok(None);
                }
                Err(e) => return Err(io(e)),
            }
        }
    }
}

/// Waits until [`AIR_MIN_PERIOD`] after the transaction started at `last_start`, then
/// marks the next one started: one transaction a USB frame.
pub(crate) fn pace_transaction(last_start: &mut Option<Instant>) {
    if let Some(last) = *last_start {
        let next = last + AIR_MIN_PERIOD;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
    }
    *last_start = Some(Instant::now());
}

impl Transceiver for UdpAir {
    fn transact(&mut self, packet: &[u8]) -> Result<Option<Vec<u8>>, LinkError> {
        pace_transaction(&mut self.last_start);
        self.seq = (self.seq + 1) & AIR_SEQ_MASK;
        let seq = self.seq;
        let datagram = encode_request(seq, packet).map_err(io)?;
        self.stats.transactions += 1;
        for attempt in 0..AIR_TRIES {
            if attempt > 0 {
                self.stats.retries += 1;
            }
            match self.socket.send(&datagram) {
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {}
                Err(e) => return Err(io(e)),
            }
            if let Some(ack) = self.await_reply(seq, Instant::now() + self.reply_timeout)? {
                return Ok(ack);
            }
        }
        self.stats.timeouts += 1;
        Ok(None)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;

    #[test]
    fn requests_and_replies_frame_as_documented() {
        assert_eq!(encode_request(5, &[0x30, 1]).unwrap(), vec![5, 0x30, 1]);
        assert_eq!(encode_request(133, &[0xFF]).unwrap(), vec![5, 0xFF]);
        assert_eq!(
            decode_request(&[7, 0xFF, 5, 1]).unwrap(),
            (7, &[0xFF, 5, 1][..])
        );
        assert_eq!(encode_reply(7, None).unwrap(), vec![7]);
        assert_eq!(encode_reply(7, Some(&[])).unwrap(), vec![0x87]);
        assert_eq!(
            encode_reply(7, Some(&[0x20, 9])).unwrap(),
            vec![0x87, 0x20, 9]
        );
        assert_eq!(
            decode_reply(&[0x87, 0x20, 9]).unwrap(),
            (7, Some(&[0x20, 9][..]))
        );
        assert_eq!(decode_reply(&[0x87]).unwrap(), (7, Some(&[][..])));
        assert_eq!(decode_reply(&[7]).unwrap(), (7, None));
    }

    #[test]
    fn a_broadcast_frames_apart_from_every_transaction() {
        let b = encode_broadcast(&[0x61, 1, 2]).unwrap();
        assert_eq!(b, vec![0x80, 0x61, 1, 2]);
        assert_eq!(
            decode_air(&b).unwrap(),
            AirRequest::Broadcast(&[0x61, 1, 2])
        );
        assert_eq!(decode_request(&b), Err(AirError::Broadcast));
        for seq in 0..=AIR_SEQ_MASK {
            let t = encode_request(seq, &[0x30]).unwrap();
            assert_eq!(
                decode_air(&t).unwrap(),
                AirRequest::Transaction {
                    seq,
                    packet: &[0x30]
                }
            );
        }
        assert!(encode_broadcast(&[]).is_err());
    }

    #[test]
    fn malformed_datagrams_are_refused() {
        assert_eq!(decode_request(&[]), Err(AirError::Empty));
        assert_eq!(decode_request(&[1]), Err(AirError::PacketLength(0)));
        assert_eq!(decode_request(&[1; 34]), Err(AirError::PacketLength(33)));
        assert!(encode_request(1, &[]).is_err());
        assert!(decode_reply(&[]).is_err());
        assert!(decode_reply(&[7, 1]).is_err());
        assert!(decode_reply(&[0x80; 34]).is_err());
        assert!(encode_reply(1, Some(&[0; 33])).is_err());
    }

    #[test]
    fn a_lost_datagram_is_sent_again_and_late_replies_are_dropped() {
        let server = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = server.local_addr().unwrap();
        let mut air = UdpAir::connect(addr, Duration::from_millis(20)).unwrap();
        let handle = std::thread::spawn(move || {
            let mut buf = [0u8; 64];
            // Every try of the first transaction goes unanswered.
            let mut first = None;
            for _ in 0..AIR_TRIES {
                let (n, _) = server.recv_from(&mut buf).unwrap();
                let (seq, _) = decode_request(&buf[..n]).unwrap();
                assert_eq!(*first.get_or_insert(seq), seq, "a retry keeps its seq");
            }
            // The second: its first try is lost, the retry answered, after a late answer
            // to the first transaction.
            let (n, _) = server.recv_from(&mut buf).unwrap();
            let (seq, packet) = decode_request(&buf[..n]).unwrap();
            assert_eq!(packet, &[0x30, 1]);
            let (n, client) = server.recv_from(&mut buf).unwrap();
            assert_eq!(decode_request(&buf[..n]).unwrap().0, seq);
            let late = encode_reply(first.unwrap(), Some(&[0x11])).unwrap();
            server.send_to(&late, client).unwrap();
            let reply = encode_reply(seq, Some(&[0x22])).unwrap();
            server.send_to(&reply, client).unwrap();
        });
        assert_eq!(air.transact(&[0xFF]).unwrap(), None);
        assert_eq!(air.transact(&[0x30, 1]).unwrap(), Some(vec![0x22]));
        handle.join().unwrap();
        let s = air.stats();
        assert_eq!(
            (s.transactions, s.acked, s.timeouts, s.retries, s.dropped),
            (2, 1, 1, 4, 1)
        );
    }

    #[test]
    fn transactions_are_paced_to_one_a_millisecond() {
        let server = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = server.local_addr().unwrap();
        let handle = std::thread::spawn(move || {
            let mut buf = [0u8; 64];
            for _ in 0..10 {
                let (n, from) = server.recv_from(&mut buf).unwrap();
                let (seq, _) = decode_request(&buf[..n]).unwrap();
                server
                    .send_to(&encode_reply(seq, Some(&[])).unwrap(), from)
                    .unwrap();
            }
        });
        let mut air = UdpAir::connect(addr, Duration::from_millis(200)).unwrap();
        let start = Instant::now();
        for _ in 0..10 {
            assert_eq!(air.transact(&[0xFF]).unwrap(), Some(Vec::new()));
        }
        assert!(start.elapsed() >= Duration::from_millis(9));
        handle.join().unwrap();
    }
}
