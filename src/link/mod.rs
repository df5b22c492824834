//! Links to the drone: CRTP bytes and the transports that carry them.
//!
//! [`Link`] is the one seam between the flight stack and a Crazyflie: send CRTP packets
//! (bytes made by [`crtp`], the shared encoder), receive the drone's packets, report
//! statistics. Transports implement it: [`udp::UdpLink`] (one CRTP packet per datagram,
//! as cflib's UDP driver and CrazySim), with the `radio` feature `radio::RadioLink` (a
//! Crazyradio through crazyflie-lib, its dongle or, for `radio+udp://`, a UDP air
//! ([`air`]) in the dongle's place), and the simulator's own `sim::SitlLink`.
//! [`session`] is a Crazyradio connection run packet by packet, with a latest-only
//! uplink, and [`uplink`] the latest-only slots between the control loop and the link
//! task. [`params`] pushes the `firmware-config/` parameter set over any link, and
//! [`toc_cache`] keeps TOCs on disk by their CRC.

pub mod air;
pub mod crtp;
pub mod downlink;
pub mod driver;
pub mod params;
#[cfg(feature = "radio")]
pub mod radio;
pub mod session;
pub mod toc_cache;
pub mod udp;
pub mod uplink;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// What can go wrong on a link.
#[derive(Debug, Error)]
pub enum LinkError {
    /// A URI this program does not understand.
    #[error("bad link URI {uri:?}: {reason}")]
    BadUri {
        /// The URI.
        uri: String,
        /// Why.
        reason: String,
    },
    /// A transport error (socket, USB).
    #[error("link I/O: {0}")]
    Io(String),
    /// The drone did not answer in time.
    #[error("timed out waiting for {0}")]
    Timeout(String),
    /// A parameter push failed.
    #[error("parameter {name}: {reason}")]
    Param {
        /// `group.name`.
        name: String,
        /// Why.
        reason: String,
    },
    /// The link is closed.
    #[error("link closed")]
    Closed,
    /// The drone speaks a CRTP protocol version this ground station does not.
    #[error(
        "the Crazyflie speaks CRTP protocol {found}; this link speaks {min}-{max} (the radio \
         crazyflie-lib 0.8.2's 12-13, firmware 2026.04 or later; UDP and the SITL from 10, \
         release 2025.09, the first with the manual setpoint our rate commands need): update \
         its firmware; nothing was written to it"
    )]
    ProtocolVersion {
        /// What the drone reported.
        found: i32,
        /// Oldest version spoken.
        min: i32,
        /// Newest version spoken.
        max: i32,
    },
    /// The drone's supervisor says it cannot fly; nothing was written to it.
    #[error("the Crazyflie cannot fly: {reason}")]
    CannotFly {
        /// Why, in the supervisor's terms.
        reason: String,
    },
}

/// Link counters and health.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)] // records written before a field existed read it as its default
pub struct LinkStats {
    /// Packets handed to the transport.
    pub sent: u64,
    /// Packets the transport refused or reported lost (no acknowledgement).
    pub send_failures: u64,
    /// Packets received from the drone.
    pub received: u64,
    /// Seconds since the last sign of life from the drone (ack or packet), if known.
    pub silent_s: Option<f64>,
    /// Fraction of acknowledged packets over the recent window (radio), if known.
    pub link_quality: Option<f64>,
    /// Received signal strength, dBm (radio), if known.
    pub rssi_dbm: Option<f64>,
    /// Battery voltage the link last reported, V, if any.
    pub battery_v: Option<f64>,
    /// Connections that died (no ack for the link timeout) and were opened again.
    pub link_deaths: u64,
    /// Time from hand-over to acknowledgement of the newest delivered setpoint, s, where
    /// the transport sees acks.
    pub setpoint_latency_s: Option<f64>,
    /// The supervisor's state bitfield (`supervisor.info`, the bits of
    /// [`crtp::supervisor_bits`]) the drone last logged, where the link logs it.
    pub supervisor_info: Option<u16>,
    /// Hits and misses of the TOC cache over the connect, where the link keeps one.
    pub toc_cache: Option<toc_cache::TocCacheStats>,
}

/// A bidirectional CRTP link. Synchronous and non-blocking, so the same object serves the
/// lock-step runner and the daemon's link task.
pub trait Link: Send {
    /// Sends one CRTP packet (header + payload) at `now_s` on the flight clock. Returns
    /// at once, never waiting on the transport (a queue slot, a non-blocking datagram;
    /// in the SITL, at most the world's lock while it takes a physics step): the paced
    /// daemon's control loop calls it on its deadline thread.
    fn send(&mut self, now_s: f64, packet: &[u8]) -> Result<(), LinkError>;
    /// Every packet from the drone that has arrived by `now_s`.
    fn receive(&mut self, now_s: f64) -> Result<Vec<Vec<u8>>, LinkError>;
    /// Counters and health as of `now_s`.
    fn stats(&self, now_s: f64) -> LinkStats;
    /// Whether the drone side wants the mocap pose forwarded as external pose (real
    /// Crazyflies with an onboard estimator).
    fn forwards_ext_pose(&self) -> bool {
        false
    }
    /// The CRTP protocol versions a drone on this link may speak: crazyflie-lib 0.8.2's
    /// ([`params::SUPPORTED_PROTOCOL_VERSIONS`]) where it takes the link over after the
    /// push (the radio); links of our own also fly older firmware, down to
    /// [`params::OLDEST_PROTOCOL_VERSION`], by its [`crtp::SafetyPaths::Legacy`].
    fn protocol_versions(&self) -> std::ops::RangeInclusive<i32> {
        params::SUPPORTED_PROTOCOL_VERSIONS
    }
    /// Notes the drone's CRTP protocol version (the parameter push reads it before
    /// anything else), which decides its [`Link::safety_paths`].
    fn note_protocol_version(&mut self, version: i32) {
        let _ = version;
    }
    /// By which paths the drone takes arming and the emergency stop and its watchdog:
    /// the supervisor port, unless a noted protocol version predates it.
    fn safety_paths(&self) -> crtp::SafetyPaths {
        crtp::SafetyPaths::Supervisor
    }
    /// Console lines the drone printed since the last call (links that read the console
    /// port; empty for the others).
    fn console_lines(&mut self) -> Vec<String> {
        Vec::new()
    }
    /// Puts `packets` on the broadcast address of this link's channel, heard by every
    /// Crazyflie there (no ack, one try), replacing a batch not yet sent; false where the
    /// link cannot broadcast (only a Crazyradio can).
    fn broadcast(&mut self, packets: Vec<Vec<u8>>) -> bool {
        let _ = packets;
        false
    }
}

/// Which transport a `--uri` names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUri {
    /// The in-process simulator (`sitl` or no URI; `sitl?timeout=MS` sets the link
    /// timeout of its Crazyradio emulation, default 1000 ms as crazyflie-link's).
    Sitl {
        /// Link timeout, ms.
        timeout_ms: u64,
    },
    /// CRTP over UDP to `host:port` (`udp://127.0.0.1:19850`).
    Udp(std::net::SocketAddr),
    /// A Crazyradio URI as crazyflie-lib takes it (`radio://0/80/2M/E7E7E7E7E7`), with
    /// crazyflie-link's options `?timeout=MS`, `safelink=0|1`, `ackfilter=0|1`; or
    /// `radio+udp://HOST:PORT[?timeout=MS&safelink=0|1&dongle=N]`, the same link's whole
    /// stack with the dongle replaced by a UDP socket to `groundstation sitl --air`
    /// ([`RadioEndpoint`]). Links on one dongle (`radio://N/…`, or `dongle=N`) share it.
    Radio(String),
}

impl LinkUri {
    /// The in-process simulator with the default link timeout.
    pub fn sitl() -> Self {
        Self::Sitl {
            timeout_ms: DEFAULT_TIMEOUT_MS,
        }
    }

    /// Whether this is the in-process simulator.
    pub fn is_sitl(&self) -> bool {
        matches!(self, Self::Sitl { .. })
    }
}

/// A `radio://` URI taken apart: the one parser of Crazyradio URIs, for [`LinkUri`] and
/// the radio link (crazyflie-link 0.5.1's `parse_uri` rules, except that the address must
/// have all 10 hex digits, and the rate segment, which crazyflie-link ignores, is
/// honoured).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RadioTarget {
    /// Which Crazyradio (0 = the first).
    pub dongle: usize,
    /// nRF channel, 0–125.
    pub channel: u8,
    /// Air data rate: 0 = 250K, 1 = 1M, 2 = 2M.
    pub datarate: u8,
    /// Radio address, 5 bytes (10 hex digits in the URI).
    pub address: [u8; 5],
    /// Link timeout, ms.
    pub timeout_ms: u64,
    /// Safelink on (default) or off (`safelink=0`).
    pub safelink: bool,
}

impl RadioTarget {
    /// Parses `radio://DONGLE/CHANNEL/RATE/ADDRESS[?options]`.
    pub fn parse(uri: &str) -> Result<Self, LinkError> {
        let bad = |reason: &str| LinkError::BadUri {
            uri: uri.to_string(),
            reason: reason.into(),
        };
        let (base, query) = split_query(uri);
        let rest = base
            .strip_prefix("radio://")
            .ok_or_else(|| bad("expected radio://"))?;
        let LinkOptions {
            timeout_ms,
            safelink,
            ..
        } = parse_link_options(query, &["timeout", "safelink", "ackfilter"])
            .map_err(|r| bad(&r))?;
        let parts: Vec<&str> = rest.split('/').collect();
        let [dongle, channel, rate, address] = parts.as_slice() else {
            return Err(bad("expected radio://DONGLE/CHANNEL/RATE/ADDRESS"));
        };
        let dongle = dongle
            .parse()
            .map_err(|_| bad("dongle: expected a number"))?;
        let channel = channel
            .parse::<u8>()
            .ok()
            .filter(|c| *c <= 125)
            .ok_or_else(|| bad("channel: expected 0-125"))?;
        let datarate = match *rate {
            "250K" => 0,
            "1M" => 1,
            "2M" => 2,
            _ => return Err(bad("rate: expected 250K, 1M or 2M")),
        };
        if address.len() != 10 || !address.chars().all(|c| c.is_ascii_hexdigit()) {
            return Err(bad("address: expected 10 hex digits"));
        }
        let value = u64::from_str_radix(address, 16).map_err(|_| bad("address: not hex"))?;
        let b = value.to_be_bytes();
        Ok(Self {
            dongle,
            channel,
            datarate,
            address: [b[3], b[4], b[5], b[6], b[7]],
            timeout_ms,
            safelink,
        })
    }
}

/// Where a Crazyradio link's transactions go: a dongle, or a UDP air
/// ([`air::UdpAir`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RadioEndpoint {
    /// `radio://DONGLE/CHANNEL/RATE/ADDRESS[?options]`.
    Dongle(RadioTarget),
    /// `radio+udp://HOST:PORT[?timeout=MS&safelink=0|1&dongle=N]`.
    Udp {
        /// The simulator's air socket.
        air: std::net::SocketAddr,
        /// `dongle=N`: the emulated Crazyradio this link shares with every other link
        /// that names the same `N` (one driver thread, retuned per transaction, as the
        /// links on one real dongle are); none: a dongle of its own.
        dongle: Option<usize>,
        /// Link timeout, ms.
        timeout_ms: u64,
        /// Safelink on (default) or off.
        safelink: bool,
    },
}

/// Scheme of the Crazyradio link over a UDP air.
pub const RADIO_UDP_SCHEME: &str = "radio+udp://";

impl RadioEndpoint {
    /// Parses a `radio://` or `radio+udp://` URI.
    pub fn parse(uri: &str) -> Result<Self, LinkError> {
        let bad = |reason: &str| LinkError::BadUri {
            uri: uri.to_string(),
            reason: reason.into(),
        };
        let (base, query) = split_query(uri);
        let Some(host_port) = base.strip_prefix(RADIO_UDP_SCHEME) else {
            return RadioTarget::parse(uri).map(Self::Dongle);
        };
        let LinkOptions {
            timeout_ms,
            safelink,
            dongle,
        } = parse_link_options(query, &["timeout", "safelink", "dongle"]).map_err(|r| bad(&r))?;
        use std::net::ToSocketAddrs;
        let air = host_port
            .to_socket_addrs()
            .ok()
            .and_then(|mut a| a.next())
            .ok_or_else(|| bad("expected radio+udp://HOST:PORT"))?;
        Ok(Self::Udp {
            air,
            dongle,
            timeout_ms,
            safelink,
        })
    }

    /// Link timeout, ms.
    pub fn timeout_ms(&self) -> u64 {
        match self {
            Self::Dongle(t) => t.timeout_ms,
            Self::Udp { timeout_ms, .. } => *timeout_ms,
        }
    }

    /// Whether safelink is asked for.
    pub fn safelink(&self) -> bool {
        match self {
            Self::Dongle(t) => t.safelink,
            Self::Udp { safelink, .. } => *safelink,
        }
    }
}

/// crazyflie-link's link timeout when the URI sets none, ms (`parse_uri`).
const DEFAULT_TIMEOUT_MS: u64 = 1000;

/// A URI before and after its `?`.
fn split_query(uri: &str) -> (&str, Option<&str>) {
    match uri.split_once('?') {
        Some((base, query)) => (base, Some(query)),
        None => (uri, None),
    }
}

/// The link options a URI's query sets.
struct LinkOptions {
    /// Link timeout, ms (default 1000).
    timeout_ms: u64,
    /// Safelink on (default) unless `safelink=0`.
    safelink: bool,
    /// `dongle=N` (`radio+udp://` only).
    dongle: Option<usize>,
}

/// Checks a URI's `?key=value&…` options against what crazyflie-link 0.5.1 reads
/// (`parse_uri`: `timeout` in ms as a u64, `safelink` and `ackfilter` flags; it ignores
/// other keys, which here are refused so a typo does not pass silently).
fn parse_link_options(query: Option<&str>, allowed: &[&str]) -> Result<LinkOptions, String> {
    let mut timeout_ms = DEFAULT_TIMEOUT_MS;
    let mut safelink = true;
    let mut dongle = None;
    for pair in query.into_iter().flat_map(|q| q.split('&')) {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        if !allowed.contains(&key) {
            return Err(format!(
                "unknown option {key:?} (known: {})",
                allowed.join(", ")
            ));
        }
        match key {
            "timeout" => {
                timeout_ms = value
                    .parse::<u64>()
                    .ok()
                    .filter(|&ms| ms > 0)
                    .ok_or_else(|| format!("timeout={value}: expected milliseconds > 0"))?;
            }
            "dongle" => {
                dongle = Some(
                    value
                        .parse::<usize>()
                        .map_err(|_| format!("dongle={value}: expected a dongle number"))?,
                );
            }
            _ if !matches!(value, "0" | "1") => {
                return Err(format!("{key}={value}: expected 0 or 1"));
            }
            "safelink" => safelink = value == "1",
            _ => {}
        }
    }
    Ok(LinkOptions {
        timeout_ms,
        safelink,
        dongle,
    })
}

impl std::str::FromStr for LinkUri {
    type Err = LinkError;

    fn from_str(uri: &str) -> Result<Self, LinkError> {
        let bad = |reason: &str| LinkError::BadUri {
            uri: uri.to_string(),
            reason: reason.into(),
        };
        let (base, query) = split_query(uri);
        if base == "sitl" || base == "sitl://" {
            let timeout_ms = parse_link_options(query, &["timeout"])
                .map_err(|r| bad(&r))?
                .timeout_ms;
            return Ok(Self::Sitl { timeout_ms });
        }
        if let Some(rest) = uri.strip_prefix("udp://") {
            return rest
                .parse()
                .map(Self::Udp)
                .map_err(|_| bad("expected udp://HOST:PORT"));
        }
        if base.starts_with("radio://") || base.starts_with(RADIO_UDP_SCHEME) {
            return RadioEndpoint::parse(uri).map(|_| Self::Radio(uri.to_string()));
        }
        Err(bad(
            "expected sitl, udp://HOST:PORT, radio://… or radio+udp://HOST:PORT",
        ))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;

    #[test]
    fn a_radio_uri_comes_apart_into_dongle_channel_rate_address_and_options() {
        let t = RadioTarget::parse("radio://1/80/250K/E7E7E7E7E7?timeout=300&safelink=0")
            .expect("parses");
        assert_eq!(
            t,
            RadioTarget {
                dongle: 1,
                channel: 80,
                datarate: 0,
                address: [0xE7; 5],
                timeout_ms: 300,
                safelink: false,
            }
        );
        let plain = RadioTarget::parse("radio://0/2/2M/00000000E7").expect("parses");
        assert_eq!(plain.address, [0, 0, 0, 0, 0xE7]);
        assert!(plain.safelink && plain.timeout_ms == DEFAULT_TIMEOUT_MS);
        for bad in [
            "radio://0/2/2M/E7",
            "radio://0/126/2M/E7",
            "radio://0/80/3M/E7",
            "radio://0/80/2M/XYZ",
            "radio://0/80/2M",
            "radio://0/80/2M/E7?speed=1",
        ] {
            assert!(RadioTarget::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn link_stats_of_older_records_load_without_the_new_fields() {
        let old: LinkStats = serde_json::from_str(r#"{"sent": 3, "battery_v": 4.0}"#).unwrap();
        assert_eq!(old.sent, 3);
        assert_eq!((old.supervisor_info, old.toc_cache), (None, None));
    }

    #[test]
    fn a_radio_udp_uri_names_the_air_socket_and_the_link_options() {
        assert_eq!(
            RadioEndpoint::parse("radio+udp://127.0.0.1:19851?timeout=300&safelink=0")
                .expect("parses"),
            RadioEndpoint::Udp {
                air: "127.0.0.1:19851".parse().expect("addr"),
                dongle: None,
                timeout_ms: 300,
                safelink: false,
            }
        );
        assert!(matches!(
            RadioEndpoint::parse("radio+udp://127.0.0.1:19851?dongle=3").expect("parses"),
            RadioEndpoint::Udp {
                dongle: Some(3),
                ..
            }
        ));
        for bad in ["?dongle=x", "?dongle=-1"] {
            let uri = format!("radio+udp://127.0.0.1:19851{bad}");
            assert!(RadioEndpoint::parse(&uri).is_err(), "{uri}");
        }
        assert!(
            RadioEndpoint::parse("radio://0/80/2M/E7E7E7E7E7?dongle=1").is_err(),
            "a real dongle is named by the URI's first number"
        );
        let plain = RadioEndpoint::parse("radio+udp://127.0.0.1:19851").expect("parses");
        assert!(plain.safelink() && plain.timeout_ms() == DEFAULT_TIMEOUT_MS);
        assert!(matches!(
            RadioEndpoint::parse("radio://0/80/2M/E7E7E7E7E7").expect("parses"),
            RadioEndpoint::Dongle(_)
        ));
        assert!(matches!(
            "radio+udp://127.0.0.1:19851"
                .parse::<LinkUri>()
                .expect("uri"),
            LinkUri::Radio(_)
        ));
    }

    #[test]
    fn parses_the_three_uri_kinds() {
        assert_eq!("sitl".parse::<LinkUri>().expect("sitl"), LinkUri::sitl());
        assert_eq!(
            "sitl?timeout=250".parse::<LinkUri>().expect("sitl"),
            LinkUri::Sitl { timeout_ms: 250 }
        );
        assert!(matches!(
            "radio://0/80/2M/E7E7E7E7E7?timeout=300&safelink=0"
                .parse::<LinkUri>()
                .expect("options"),
            LinkUri::Radio(_)
        ));
        assert_eq!(
            "udp://127.0.0.1:19850".parse::<LinkUri>().expect("udp"),
            LinkUri::Udp("127.0.0.1:19850".parse().expect("addr"))
        );
        assert!(matches!(
            "radio://0/80/2M/E7E7E7E7E7"
                .parse::<LinkUri>()
                .expect("radio"),
            LinkUri::Radio(_)
        ));
        for bad in [
            "radio://0/200/2M/E7E7E7E7E7",
            "radio://0/80/3M/E7E7E7E7E7",
            "tcp://x",
            "udp://nope",
            "radio://0/80/2M/E7E7E7E7E7?timeout=abc",
            "radio://0/80/2M/E7E7E7E7E7?timeout=0",
            "radio://0/80/2M/E7E7E7E7E7?timout=300",
            "radio://0/80/2M/E7E7E7E7E7?safelink=2",
            "sitl?safelink=0",
            "radio+udp://nope",
            "radio+udp://127.0.0.1:9?ackfilter=1",
            "radio+udp://127.0.0.1:9?timeout=0",
        ] {
            let err = bad.parse::<LinkUri>().unwrap_err();
            assert!(err.to_string().contains(bad), "{err}");
        }
    }
}
