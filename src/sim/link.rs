//! The in-process SITL link: the flight stack's [`Link`] to a [`Sitl`] it shares with
//! whoever advances it, for lock-step tests and paced SITL flights.
//!
//! With the default [`RadioModel::Crazyradio`] the link is what a Crazyradio link is:
//! packets go into the simulator's radio session (latest-only slots, resent until
//! acked, [`crate::link::session`]) and the drone's packets come back in acks. When the
//! session dies (no ack for its timeout, as crazyflie-link's does), the link opens a new
//! one at once, as a ground station that reconnects must: crazyflie-link itself never
//! reconnects, and a new connection to a drone that is still out of reach dies again
//! after the timeout. Each death is counted ([`LinkStats::link_deaths`]). With the
//! [`RadioModel::IndependentDrop`] fault the packets go through the simulator's
//! independent-drop channel instead, and a drop shows as a missing ack. The console and
//! the supervisor's state are read from the drone's packets as a ground station without
//! crazyflie-lib reads them ([`DownlinkReader`]).

use std::sync::{Arc, Mutex};

use super::{RadioModel, Sitl};
use crate::link::downlink::DownlinkReader;
use crate::link::driver::Transceiver;
use crate::link::session::{SessionError, DEFAULT_LINK_TIMEOUT_S};
use crate::link::{Link, LinkError, LinkStats};

/// A link to a simulator shared with whoever advances it.
#[derive(Debug, Clone)]
pub struct SitlLink {
    sitl: Arc<Mutex<Sitl>>,
    timeout_s: f64,
    stats: LinkStats,
    last_ack_s: Option<f64>,
    downlink: DownlinkReader,
}

impl SitlLink {
    /// A link to `sitl` with crazyflie-link's default timeout (1 s).
    pub fn new(sitl: Arc<Mutex<Sitl>>) -> Self {
        Self::with_timeout(sitl, DEFAULT_LINK_TIMEOUT_S)
    }

    /// A link to `sitl` whose connections die after `timeout_s` without an ack
    /// (`sitl?timeout=MS`).
    pub fn with_timeout(sitl: Arc<Mutex<Sitl>>, timeout_s: f64) -> Self {
        if let Ok(mut s) = sitl.lock() {
            if s.config().radio.model == RadioModel::Crazyradio {
                s.connect_radio(timeout_s);
            }
        }
        Self {
            sitl,
            timeout_s,
            stats: LinkStats::default(),
            last_ack_s: None,
            downlink: DownlinkReader::new(),
        }
    }

    /// The simulator behind the link.
    pub fn sitl(&self) -> &Arc<Mutex<Sitl>> {
        &self.sitl
    }
}

impl Link for SitlLink {
    fn send(&mut self, now_s: f64, packet: &[u8]) -> Result<(), LinkError> {
        self.send_one(now_s, packet)?;
        if let Some(poll) = self.downlink.poll_due(now_s) {
            self.send_one(now_s, &poll)?;
        }
        Ok(())
    }

    fn receive(&mut self, _now_s: f64) -> Result<Vec<Vec<u8>>, LinkError> {
        let packets = self.receive_all()?;
        self.downlink.take(&packets);
        Ok(packets)
    }

    fn forwards_ext_pose(&self) -> bool {
        // The emulated firmware's estimator flies the on-board failsafe on them.
        true
    }

    fn protocol_versions(&self) -> std::ops::RangeInclusive<i32> {
        // The emulation may play an older firmware (`SimConfig::protocol_version`).
        crate::link::params::OWN_LINK_PROTOCOL_VERSIONS
    }

    fn note_protocol_version(&mut self, version: i32) {
        self.downlink.note_protocol_version(version);
    }

    fn safety_paths(&self) -> crate::link::crtp::SafetyPaths {
        self.downlink.safety_paths()
    }

    fn stats(&self, now_s: f64) -> LinkStats {
        LinkStats {
            supervisor_info: self.downlink.supervisor_info(),
            ..self.radio_stats(now_s)
        }
    }

    fn console_lines(&mut self) -> Vec<String> {
        self.downlink.console_lines()
    }
}

impl SitlLink {
    /// One packet into the simulator's radio (or its independent-drop channel).
    fn send_one(&mut self, now_s: f64, packet: &[u8]) -> Result<(), LinkError> {
        let mut sitl = self.sitl.lock().map_err(|_| LinkError::Closed)?;
        self.stats.sent += 1;
        if sitl.config().radio.model == RadioModel::IndependentDrop {
            let (lost_before, _) = sitl.packets_lost();
            sitl.send_crtp(packet);
            let (lost_after, _) = sitl.packets_lost();
            if lost_after > lost_before {
                self.stats.send_failures += 1;
            } else {
                self.last_ack_s = Some(now_s);
            }
            return Ok(());
        }
        match sitl.radio_queue(packet) {
            Ok(()) => Ok(()),
            Err(SessionError::Dead { .. }) => {
                // Reconnect and hand the packet to the new connection.
                self.stats.link_deaths += 1;
                self.stats.send_failures += 1;
                sitl.connect_radio(self.timeout_s);
                sitl.radio_queue(packet)
                    .map_err(|e| LinkError::Io(e.to_string()))
            }
            Err(e @ SessionError::ControlQueueFull) => {
                self.stats.send_failures += 1;
                Err(LinkError::Io(e.to_string()))
            }
        }
    }

    /// Every packet of the drone that came back.
    fn receive_all(&mut self) -> Result<Vec<Vec<u8>>, LinkError> {
        let mut sitl = self.sitl.lock().map_err(|_| LinkError::Closed)?;
        if sitl.radio_connection_dead() {
            // Reconnect even while nothing is sent (the stream stops when the radio is
            // lost), so the ground hears the drone again as soon as it is in reach.
            self.stats.link_deaths += 1;
            sitl.connect_radio(self.timeout_s);
        }
        let packets = if sitl.config().radio.model == RadioModel::IndependentDrop {
            sitl.poll_crtp()
        } else {
            sitl.poll_radio()
        };
        self.stats.received += packets.len() as u64;
        Ok(packets)
    }

    /// Counters and health from the simulator's radio.
    fn radio_stats(&self, now_s: f64) -> LinkStats {
        let Ok(sitl) = self.sitl.lock() else {
            return self.stats;
        };
        let battery_v = Some(sitl.battery_v());
        let Some(session) = sitl.radio_session() else {
            let quality = (self.stats.sent > 0)
                .then(|| 1.0 - self.stats.send_failures as f64 / self.stats.sent as f64);
            return LinkStats {
                silent_s: self.last_ack_s.map(|t| (now_s - t).max(0.0)),
                link_quality: quality,
                battery_v,
                ..self.stats
            };
        };
        let session_stats = session.stats();
        let sim_now = sitl.time_s();
        LinkStats {
            // Across reconnects: the last ack of any connection.
            silent_s: sitl.radio_last_ack_s().map(|t| (sim_now - t).max(0.0)),
            link_quality: session.link_quality(),
            battery_v,
            setpoint_latency_s: session_stats.last_setpoint_latency_s,
            ..self.stats
        }
    }
}

/// The SITL's air as a [`Transceiver`], for the ground-side radio driver
/// ([`crate::link::driver`]) that the Crazyradio link runs: one transaction now per call
/// ([`Sitl::air_transact`]); whoever drives it advances the simulator between calls. The
/// simulator must have no Crazyradio session of its own.
#[derive(Debug, Clone)]
pub struct SitlAir(pub Arc<Mutex<Sitl>>);

impl Transceiver for SitlAir {
    fn transact(&mut self, packet: &[u8]) -> Result<Option<Vec<u8>>, LinkError> {
        let mut sitl = self.0.lock().map_err(|_| LinkError::Closed)?;
        Ok(sitl.air_transact(packet))
    }
}
