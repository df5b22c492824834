//! Links to the drone: CRTP bytes and the transports that carry them.
//!
//! [`Link`] is the one seam between the flight stack and a Crazyflie: send CRTP packets
//! (bytes made by [`crtp`], the shared encoder), receive the drone's packets, report
//! statistics. Three transports implement it: [`sitl::SitlLink`] (the simulator in
//! process), [`udp::UdpLink`] (one CRTP packet per datagram, as cflib's UDP driver and
//! CrazySim) and, with the `radio` feature, `radio::RadioLink` (a Crazyradio through
//! crazyflie-lib). [`params`] pushes the `firmware-config/` parameter set over any link.

pub mod crtp;
pub mod params;
#[cfg(feature = "radio")]
pub mod radio;
pub mod sitl;
pub mod udp;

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
}

/// Link counters and health.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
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
}

/// A bidirectional CRTP link. Synchronous and non-blocking, so the same object serves the
/// lock-step runner and the daemon's link task.
pub trait Link: Send {
    /// Sends one CRTP packet (header + payload) at `now_s` on the flight clock.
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
}

/// Which transport a `--uri` names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUri {
    /// The in-process simulator (`sitl` or no URI).
    Sitl,
    /// CRTP over UDP to `host:port` (`udp://127.0.0.1:19850`).
    Udp(std::net::SocketAddr),
    /// A Crazyradio URI as crazyflie-lib takes it (`radio://0/80/2M/E7E7E7E7E7`).
    Radio(String),
}

impl std::str::FromStr for LinkUri {
    type Err = LinkError;

    fn from_str(uri: &str) -> Result<Self, LinkError> {
        let bad = |reason: &str| LinkError::BadUri {
            uri: uri.to_string(),
            reason: reason.into(),
        };
        if uri == "sitl" || uri == "sitl://" {
            return Ok(Self::Sitl);
        }
        if let Some(rest) = uri.strip_prefix("udp://") {
            return rest
                .parse()
                .map(Self::Udp)
                .map_err(|_| bad("expected udp://HOST:PORT"));
        }
        if let Some(rest) = uri.strip_prefix("radio://") {
            let parts: Vec<&str> = rest.split('/').collect();
            let ok = parts.len() == 4
                && parts[0].parse::<u32>().is_ok()
                && parts[1].parse::<u8>().is_ok_and(|c| c <= 125)
                && matches!(parts[2], "250K" | "1M" | "2M")
                && parts[3].len() == 10
                && parts[3].chars().all(|c| c.is_ascii_hexdigit());
            return if ok {
                Ok(Self::Radio(uri.to_string()))
            } else {
                Err(bad(
                    "expected radio://DONGLE/CHANNEL(0-125)/250K|1M|2M/ADDRESS(10 hex digits)",
                ))
            };
        }
        Err(bad("expected sitl, udp://HOST:PORT or radio://…"))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;

    #[test]
    fn parses_the_three_uri_kinds() {
        assert_eq!("sitl".parse::<LinkUri>().expect("sitl"), LinkUri::Sitl);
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
        ] {
            let err = bad.parse::<LinkUri>().unwrap_err();
            assert!(err.to_string().contains(bad), "{err}");
        }
    }
}
