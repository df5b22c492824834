//! What the ground reads of the drone's own reports on the links that do not run
//! crazyflie-lib (the in-process SITL link and CRTP over UDP): the console and the
//! supervisor's state.
//!
//! Takes every packet the drone sent ([`DownlinkReader::take`]) and the link's clock;
//! hands on the console text assembled into lines (port 0: the firmware's `consolePutchar`
//! sends raw text, up to 30 bytes a packet, lines ending in `\n`; `console.c`) and the
//! newest supervisor state bitfield (`supervisor.info`), which it asks for itself every
//! [`SUPERVISOR_POLL_PERIOD_S`] with the supervisor port's `CMD_GET_STATE_BITFIELD`
//! ([`DownlinkReader::poll_due`]), as a Crazyflie answers it, unless the drone's
//! protocol version, once noted, says its firmware predates that port (an older firmware
//! reads port 9 as something else: CrazySim's fork as its simulator's packets). The radio
//! link reads the same two through crazyflie-lib instead: the console subsystem and a log
//! block.

use super::crtp::{self, Packet, PORT_CONSOLE};

/// How often the supervisor's state is asked for, s (as often as the radio link's log
/// block delivers `supervisor.info`).
pub const SUPERVISOR_POLL_PERIOD_S: f64 = 0.1;
/// Longest console line kept; longer text is cut into lines of this length.
pub const CONSOLE_LINE_MAX: usize = 256;

/// The console and supervisor reader of one link.
#[derive(Debug, Clone, Default)]
pub struct DownlinkReader {
    partial: String,
    lines: Vec<String>,
    supervisor_info: Option<u16>,
    last_poll_s: Option<f64>,
    protocol_version: Option<i32>,
}

impl DownlinkReader {
    /// A reader that has seen nothing.
    pub fn new() -> Self {
        Self::default()
    }

    /// Reads the console and supervisor packets among `packets`.
    pub fn take(&mut self, packets: &[Vec<u8>]) {
        for bytes in packets {
            let Ok(packet) = Packet::from_bytes(bytes) else {
                continue;
            };
            if packet.port() == PORT_CONSOLE && packet.channel() == 0 {
                self.console_text(&String::from_utf8_lossy(packet.payload()));
            } else if let Some(info) = crtp::parse_supervisor_state(&packet) {
                self.supervisor_info = Some(info);
            }
        }
    }

    fn console_text(&mut self, text: &str) {
        for c in text.chars() {
            match c {
                '\n' => self.lines.push(std::mem::take(&mut self.partial)),
                '\r' => {}
                c => {
                    self.partial.push(c);
                    if self.partial.len() >= CONSOLE_LINE_MAX {
                        self.lines.push(std::mem::take(&mut self.partial));
                    }
                }
            }
        }
    }

    /// Notes the drone's CRTP protocol version (its link's
    /// [`super::Link::note_protocol_version`]).
    pub fn note_protocol_version(&mut self, version: i32) {
        self.protocol_version = Some(version);
    }

    /// The drone's safety paths by its noted protocol version (the supervisor port's
    /// until one is noted).
    pub fn safety_paths(&self) -> crtp::SafetyPaths {
        crtp::SafetyPaths::of(self.protocol_version)
    }

    /// The supervisor state request, when one is due at `now_s` (never to a firmware
    /// without the supervisor port).
    pub fn poll_due(&mut self, now_s: f64) -> Option<Vec<u8>> {
        if self.safety_paths() == crtp::SafetyPaths::Legacy {
            return None;
        }
        let due = self
            .last_poll_s
            .is_none_or(|t| now_s - t >= SUPERVISOR_POLL_PERIOD_S || now_s < t);
        due.then(|| {
            self.last_poll_s = Some(now_s);
            crtp::supervisor_state_request().to_bytes()
        })
    }

    /// The newest supervisor state bitfield, if one came.
    pub fn supervisor_info(&self) -> Option<u16> {
        self.supervisor_info
    }

    /// The console lines completed since the last call.
    pub fn console_lines(&mut self) -> Vec<String> {
        std::mem::take(&mut self.lines)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn console(text: &str) -> Vec<u8> {
        Packet::new(PORT_CONSOLE, 0, text.as_bytes().to_vec())
            .expect("fits")
            .to_bytes()
    }

    #[test]
    fn console_packets_are_joined_into_lines() {
        let mut r = DownlinkReader::new();
        r.take(&[
            console("SYS: Crazyflie 2.0 is up"),
            console(" and running\nSUP: "),
        ]);
        assert_eq!(
            r.console_lines(),
            vec!["SYS: Crazyflie 2.0 is up and running"]
        );
        assert!(r.console_lines().is_empty());
        r.take(&[console("Locked, reboot required\r\n")]);
        assert_eq!(r.console_lines(), vec!["SUP: Locked, reboot required"]);
    }

    #[test]
    fn the_supervisor_state_is_polled_and_read() {
        let mut r = DownlinkReader::new();
        let request = r.poll_due(0.0).expect("first poll at once");
        assert_eq!(request, crtp::supervisor_state_request().to_bytes());
        assert_eq!(r.poll_due(0.05), None);
        assert!(r.poll_due(0.1).is_some());
        let mut payload = vec![crtp::SUPERVISOR_RESPONSE | crtp::SUPERVISOR_GET_STATE_BITFIELD];
        payload.extend_from_slice(&0x0058u16.to_le_bytes());
        let reply = Packet::new(
            crtp::PORT_SUPERVISOR,
            crtp::CHANNEL_SUPERVISOR_INFO,
            payload,
        )
        .expect("fits")
        .to_bytes();
        r.take(&[vec![0xFF], reply]);
        assert_eq!(r.supervisor_info(), Some(0x0058));
    }
}
