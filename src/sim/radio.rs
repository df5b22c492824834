//! Radio emulation: latency, latency jitter, i.i.d. packet loss and scheduled burst losses
//! for CRTP packets, one [`RadioChannel`] per direction, each with its own seeded stream.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::channel::{in_any, DelayLine, TimeWindow};
use super::{rng_stream, SimError};

/// Faults applied to CRTP packets in both directions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RadioFaults {
    /// One-way latency, s. Default 0.002 (a Crazyradio PA round trip is a few ms).
    pub latency_s: f64,
    /// Standard deviation of extra, non-negative (half-normal) latency, s. Default 0.
    pub latency_jitter_s: f64,
    /// Probability that a packet is lost, independently per packet. Default 0.
    pub loss_probability: f64,
    /// Windows of simulated time during which every packet sent is lost. Default none.
    pub burst_losses: Vec<TimeWindow>,
}

impl Default for RadioFaults {
    fn default() -> Self {
        Self {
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

/// One direction of the radio.
#[derive(Debug, Clone)]
pub(crate) struct RadioChannel {
    faults: RadioFaults,
    rng: ChaCha8Rng,
    line: DelayLine<Vec<u8>>,
    /// Packets dropped so far.
    pub(crate) lost: u64,
}

impl RadioChannel {
    pub(crate) fn new(faults: RadioFaults, seed: u64, stream: u64) -> Self {
        Self {
            faults,
            rng: rng_stream(seed, stream),
            line: DelayLine::default(),
            lost: 0,
        }
    }

    /// Sends `packet` at `now_s`; it is lost or queued for arrival. Random draws happen
    /// for every packet whatever the outcome, so a trajectory does not depend on which
    /// faults are scheduled elsewhere.
    pub(crate) fn send(&mut self, now_s: f64, packet: Vec<u8>) {
        let lost_iid = self.rng.random::<f64>() < self.faults.loss_probability;
        let jitter = half_normal(&mut self.rng, self.faults.latency_jitter_s);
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
