//! CRTP over UDP: one CRTP packet (header + ≤ 30 bytes) per datagram, the convention of
//! cflib's `udpdriver.py` and of CrazySim's firmware-in-the-loop simulator, and what
//! `groundstation sitl` answers. A null packet (0xFF) probes the peer every
//! [`PROBE_PERIOD_S`]; its answer keeps [`LinkStats::silent_s`] current. The console and
//! the supervisor's state are read as [`DownlinkReader`] reads them.

use std::net::{SocketAddr, UdpSocket};

use super::crtp::{CRTP_MAX_DATA_SIZE, NULL_PACKET_HEADER};
use super::downlink::DownlinkReader;
use super::{Link, LinkError, LinkStats};

/// Period of the null-packet probe, s.
pub const PROBE_PERIOD_S: f64 = 0.01;
/// Largest datagram read.
const MAX_DATAGRAM: usize = 64;

/// A UDP socket connected to one simulated or emulated Crazyflie.
#[derive(Debug)]
pub struct UdpLink {
    socket: UdpSocket,
    stats: LinkStats,
    last_rx_s: Option<f64>,
    last_probe_s: f64,
    buffer: [u8; MAX_DATAGRAM],
    downlink: DownlinkReader,
    /// The TOC cache the connect's parameter push used, for its counts.
    toc_cache: Option<super::toc_cache::DiskTocCache>,
}

impl UdpLink {
    /// Connects a socket on an ephemeral local port to `peer`.
    pub fn connect(peer: SocketAddr) -> Result<Self, LinkError> {
        let io = |e: std::io::Error| LinkError::Io(format!("udp {peer}: {e}"));
        let local: SocketAddr = if peer.is_ipv4() {
            SocketAddr::from(([0, 0, 0, 0], 0))
        } else {
            SocketAddr::from(([0u16; 8], 0))
        };
        let socket = UdpSocket::bind(local).map_err(io)?;
        socket.connect(peer).map_err(io)?;
        socket.set_nonblocking(true).map_err(io)?;
        Ok(Self {
            socket,
            stats: LinkStats::default(),
            last_rx_s: None,
            last_probe_s: f64::NEG_INFINITY,
            buffer: [0; MAX_DATAGRAM],
            downlink: DownlinkReader::new(),
            toc_cache: None,
        })
    }

    /// Reports the counts of `cache` (the one the connect's parameter push used) in
    /// [`LinkStats::toc_cache`].
    pub fn set_toc_cache(&mut self, cache: super::toc_cache::DiskTocCache) {
        self.toc_cache = Some(cache);
    }

    /// Waits (blocking, up to `timeout_s`) for the peer to answer a probe.
    pub fn probe(&mut self, timeout_s: f64) -> Result<(), LinkError> {
        let start = std::time::Instant::now();
        while start.elapsed().as_secs_f64() < timeout_s {
            let now = start.elapsed().as_secs_f64();
            self.send_raw(&[NULL_PACKET_HEADER])?;
            let until = now + 0.05;
            while start.elapsed().as_secs_f64() < until {
                if let Ok(n) = self.socket.recv(&mut self.buffer) {
                    if n >= 1 && self.buffer[0] == NULL_PACKET_HEADER {
                        self.ask_protocol_version(start, timeout_s)?;
                        return Ok(());
                    }
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        }
        Err(LinkError::Timeout("an answer to the UDP probe".into()))
    }

    /// Asks the peer's CRTP protocol version before anything else goes to it (its
    /// supervisor polls included: a firmware older than the supervisor port must never
    /// get them), until `timeout_s` after `start`; a peer that does not answer is taken
    /// to have the supervisor port (the push asks again, and refuses it then).
    fn ask_protocol_version(
        &mut self,
        start: std::time::Instant,
        timeout_s: f64,
    ) -> Result<(), LinkError> {
        let request = super::crtp::protocol_version_request().to_bytes();
        let mut next_ask = 0.0;
        while start.elapsed().as_secs_f64() < timeout_s {
            let now = start.elapsed().as_secs_f64();
            if now >= next_ask {
                self.send_raw(&request)?;
                next_ask = now + 0.05;
            }
            if let Ok(n) = self.socket.recv(&mut self.buffer) {
                let version = super::crtp::Packet::from_bytes(&self.buffer[..n])
                    .ok()
                    .and_then(|p| super::crtp::parse_protocol_version(&p));
                if let Some(version) = version {
                    self.downlink.note_protocol_version(version);
                    return Ok(());
                }
            } else {
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        }
        Ok(())
    }

    fn send_raw(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        match self.socket.send(bytes) {
            Ok(_) => Ok(()),
            // Nobody listening yet (ICMP port unreachable) is a lost packet, not an error.
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                self.stats.send_failures += 1;
                Ok(())
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                self.stats.send_failures += 1;
                Ok(())
            }
            Err(e) => Err(LinkError::Io(e.to_string())),
        }
    }
}

impl Link for UdpLink {
    fn send(&mut self, now_s: f64, packet: &[u8]) -> Result<(), LinkError> {
        if packet.is_empty() || packet.len() > CRTP_MAX_DATA_SIZE + 1 {
            return Err(LinkError::Io(format!(
                "CRTP packet of {} bytes",
                packet.len()
            )));
        }
        self.stats.sent += 1;
        self.send_raw(packet)?;
        if now_s - self.last_probe_s >= PROBE_PERIOD_S {
            self.last_probe_s = now_s;
            self.send_raw(&[NULL_PACKET_HEADER])?;
        }
        if let Some(poll) = self.downlink.poll_due(now_s) {
            self.send_raw(&poll)?;
        }
        Ok(())
    }

    fn receive(&mut self, now_s: f64) -> Result<Vec<Vec<u8>>, LinkError> {
        let mut out = Vec::new();
        loop {
            match self.socket.recv(&mut self.buffer) {
                Ok(0) => continue,
                Ok(n) => {
                    self.last_rx_s = Some(now_s);
                    if self.buffer[0] != NULL_PACKET_HEADER {
                        self.stats.received += 1;
                        out.push(self.buffer[..n].to_vec());
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => break,
                Err(e) => return Err(LinkError::Io(e.to_string())),
            }
        }
        self.downlink.take(&out);
        Ok(out)
    }

    fn forwards_ext_pose(&self) -> bool {
        // A SITL (or any Crazyflie behind a UDP bridge) runs its estimator on them.
        true
    }

    fn protocol_versions(&self) -> std::ops::RangeInclusive<i32> {
        // A firmware behind UDP (CrazySim's fork, an older release in the loop) is ours
        // to speak to, not crazyflie-lib's.
        super::params::OWN_LINK_PROTOCOL_VERSIONS
    }

    fn note_protocol_version(&mut self, version: i32) {
        self.downlink.note_protocol_version(version);
    }

    fn safety_paths(&self) -> super::crtp::SafetyPaths {
        self.downlink.safety_paths()
    }

    fn stats(&self, now_s: f64) -> LinkStats {
        LinkStats {
            silent_s: self.last_rx_s.map(|t| (now_s - t).max(0.0)),
            supervisor_info: self.downlink.supervisor_info(),
            toc_cache: self
                .toc_cache
                .as_ref()
                .map(super::toc_cache::DiskTocCache::stats),
            ..self.stats
        }
    }

    fn console_lines(&mut self) -> Vec<String> {
        self.downlink.console_lines()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_packet_per_datagram_and_probe_replies_count_as_life() {
        let peer = UdpSocket::bind("127.0.0.1:0").expect("peer");
        let mut link = UdpLink::connect(peer.local_addr().expect("addr")).expect("link");
        link.send(0.0, &[0x70, 11, 0, 0]).expect("send");
        let mut buf = [0u8; 64];
        let (n, from) = peer.recv_from(&mut buf).expect("datagram");
        assert_eq!(&buf[..n], &[0x70, 11, 0, 0]);
        let (n, _) = peer.recv_from(&mut buf).expect("probe");
        assert_eq!(&buf[..n], &[NULL_PACKET_HEADER]);
        assert_eq!(link.stats(0.0).silent_s, None);
        peer.send_to(&[NULL_PACKET_HEADER], from).expect("answer");
        peer.send_to(&[0x20, 1, 2], from).expect("reply");
        let mut got = Vec::new();
        for _ in 0..100 {
            got.extend(link.receive(1.0).expect("receive"));
            if !got.is_empty() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        assert_eq!(got, vec![vec![0x20, 1, 2]]);
        assert_eq!(link.stats(1.5).silent_s, Some(0.5));
        assert!(link.send(2.0, &[0u8; 40]).is_err());
    }
}
