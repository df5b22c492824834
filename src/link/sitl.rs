//! The in-process SITL link: CRTP bytes straight into a [`Sitl`] (through its radio
//! emulation), for lock-step tests and paced SITL flights.
//!
//! A Crazyradio learns of a lost packet from the missing acknowledgement; this link
//! emulates that by watching the SITL's uplink loss counter around each send.

use std::sync::{Arc, Mutex};

use super::{Link, LinkError, LinkStats};
use crate::sim::Sitl;

/// A link to a simulator shared with whoever advances it.
#[derive(Debug, Clone)]
pub struct SitlLink {
    sitl: Arc<Mutex<Sitl>>,
    stats: LinkStats,
    last_ack_s: Option<f64>,
}

impl SitlLink {
    /// A link to `sitl`.
    pub fn new(sitl: Arc<Mutex<Sitl>>) -> Self {
        Self {
            sitl,
            stats: LinkStats::default(),
            last_ack_s: None,
        }
    }

    /// The simulator behind the link.
    pub fn sitl(&self) -> &Arc<Mutex<Sitl>> {
        &self.sitl
    }
}

impl Link for SitlLink {
    fn send(&mut self, now_s: f64, packet: &[u8]) -> Result<(), LinkError> {
        let mut sitl = self.sitl.lock().map_err(|_| LinkError::Closed)?;
        let (lost_before, _) = sitl.packets_lost();
        sitl.send_crtp(packet);
        let (lost_after, _) = sitl.packets_lost();
        self.stats.sent += 1;
        if lost_after > lost_before {
            self.stats.send_failures += 1;
        } else {
            self.last_ack_s = Some(now_s);
        }
        Ok(())
    }

    fn receive(&mut self, _now_s: f64) -> Result<Vec<Vec<u8>>, LinkError> {
        let packets = self.sitl.lock().map_err(|_| LinkError::Closed)?.poll_crtp();
        self.stats.received += packets.len() as u64;
        Ok(packets)
    }

    fn stats(&self, now_s: f64) -> LinkStats {
        let battery_v = self.sitl.lock().ok().map(|s| s.battery_v());
        let quality = (self.stats.sent > 0)
            .then(|| 1.0 - self.stats.send_failures as f64 / self.stats.sent as f64);
        LinkStats {
            silent_s: self.last_ack_s.map(|t| (now_s - t).max(0.0)),
            link_quality: quality,
            battery_v,
            ..self.stats
        }
    }
}
