//! The mission bus: what the ground stations of one mission share when a lab's drones
//! hang on radios attached to several computers, each station flying the drones of the
//! swarm file that name it (`drone[i].station`).
//!
//! Takes in this station's drones every control tick (each one's estimate, whether it is
//! done, in the SITL its true position) and the operator's request; hands on the other
//! stations' drones and requests, so that every drone's separation layer sees every
//! other drone, an operator's landing or emergency stop at any station reaches every
//! drone, and every station ends the mission together. The messages
//! ([`BusMessage`]) are serde types in postcard (every `f64` exact), carried by a
//! [`BusTransport`]: Zenoh's publish/subscribe (`bus::zenoh`, the `zenoh` feature) or, in
//! tests, an in-process [`LocalBus`]. Nothing here is a network protocol of its own: the
//! transport delivers each station's messages in order, and this module only says what
//! they mean.
//!
//! [`Station::join`] meets the other stations before the flight (each checks the others
//! fly the same swarm file and the drones it expects, and all agree on when the flight
//! clock starts); then either [`Station::exchange`] (lock-step SITL: tick `k` goes on once
//! every station's tick `k` is in, so a mission split between processes flies exactly as
//! in one) or [`Station::publish`] and [`Station::poll`] (real time: each station's
//! newest tick, aged by when it arrived).

pub mod ros2;
#[cfg(feature = "zenoh")]
pub mod ros2_mirror;
#[cfg(feature = "zenoh")]
pub mod zenoh;

use std::collections::BTreeMap;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::control::OperatorRequest;
use crate::swarm::DroneState;

/// What went wrong on the mission bus; each is one line.
#[derive(Debug, Error)]
pub enum BusError {
    /// The transport failed (Zenoh could not open, a put failed, the bus closed).
    #[error("mission bus: {0}")]
    Transport(String),
    /// A message that does not decode (another program on the key space, another
    /// version of this one).
    #[error("mission bus: undecodable message ({len} bytes): {reason}")]
    Decode {
        /// Its length.
        len: usize,
        /// What postcard said.
        reason: String,
    },
    /// Another station disagrees about the mission.
    #[error("mission bus: station \"{station}\" {reason}")]
    Mismatch {
        /// The other station.
        station: String,
        /// What differs.
        reason: String,
    },
    /// A station said nothing for too long.
    #[error("mission bus: no word from station{} {} for {:.1} s ({waiting_for})", if stations.len() > 1 { "s" } else { "" }, stations.join(", "), waited.as_secs_f64())]
    Silent {
        /// The stations not heard.
        stations: Vec<String>,
        /// For how long.
        waited: Duration,
        /// What was awaited (`"joining"`, `"tick 1234"`).
        waiting_for: String,
    },
}

/// A station's greeting before the flight, sent until every other station has heard it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// Its name (the swarm file's `station`).
    pub station: String,
    /// The swarm file's [`crate::swarm::Swarm::fingerprint`].
    pub swarm: u64,
    /// The drones it flies, as places in the swarm file.
    pub drones: Vec<u32>,
    /// When its flight clock may start, s on its simulated clock (lock-step: the last of
    /// its drones' parameter pushes done); the mission starts at the latest of all.
    pub t_start_s: f64,
    /// The stations it has heard so far.
    pub heard: Vec<String>,
}

/// One drone of a [`StationTick`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PeerDrone {
    /// Its place in the swarm file.
    pub index: u32,
    /// Its estimate and whether it is following (`None`: no estimate yet).
    pub state: Option<DroneState>,
    /// In the SITL, its true position (the mission's least-separation figure, from the
    /// simulator's truth as in one process); `None` on real links.
    pub truth_m: Option<[f64; 3]>,
    /// It has landed and stopped, or is no longer flown.
    pub finished: bool,
}

/// A station's drones at one control tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StationTick {
    /// Its name.
    pub station: String,
    /// The tick, counted from the mission's start (lock-step: every station's tick `k`
    /// is at the same time on the flight clock).
    pub tick: u64,
    /// What its operator asks of every drone (a Ctrl-C there lands or stops them all).
    pub operator: OperatorRequest,
    /// Its drones.
    pub drones: Vec<PeerDrone>,
}

impl StationTick {
    /// Every one of its drones is finished.
    pub fn finished(&self) -> bool {
        self.drones.iter().all(|d| d.finished)
    }
}

/// What goes over the bus.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum BusMessage {
    /// Before the flight.
    Hello(Hello),
    /// Every control tick.
    Tick(StationTick),
}

impl BusMessage {
    /// Its bytes (postcard).
    pub fn encode(&self) -> Vec<u8> {
        // A message of owned plain data: serialising it into a Vec cannot fail.
        postcard::to_allocvec(self).unwrap_or_default()
    }

    /// The message in `bytes`.
    pub fn decode(bytes: &[u8]) -> Result<Self, BusError> {
        postcard::from_bytes(bytes).map_err(|e| BusError::Decode {
            len: bytes.len(),
            reason: e.to_string(),
        })
    }

    /// The station that sent it.
    pub fn station(&self) -> &str {
        match self {
            Self::Hello(h) => &h.station,
            Self::Tick(t) => &t.station,
        }
    }
}

/// Carries one station's messages to every other station of the mission, each
/// station's in the order it sent them, and brings theirs (never its own).
pub trait BusTransport: Send {
    /// Sends `bytes` to every other station.
    fn send(&mut self, bytes: &[u8]) -> Result<(), BusError>;
    /// Sends `bytes` to every other station unless a newer one sent this way replaces it
    /// before it goes out (real-time ticks: a station must never fly against a backlog
    /// of old ones). Messages sent with [`BusTransport::send`] before it still go first.
    fn send_latest(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        self.send(bytes)
    }
    /// The next message from another station, waiting up to `timeout` (zero: only what
    /// is already in); `None` when none came.
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Vec<u8>>, BusError>;
}

/// An in-process bus between stations on threads of one process: each sends to every
/// other. For tests and for splitting a mission between threads.
pub struct LocalBus {
    peers: Vec<mpsc::Sender<Vec<u8>>>,
    inbox: mpsc::Receiver<Vec<u8>>,
}

impl LocalBus {
    /// `n` connected ends.
    pub fn mesh(n: usize) -> Vec<Self> {
        let (txs, rxs): (Vec<_>, Vec<_>) = (0..n).map(|_| mpsc::channel()).unzip();
        rxs.into_iter()
            .enumerate()
            .map(|(i, inbox)| Self {
                peers: txs
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, t)| t.clone())
                    .collect(),
                inbox,
            })
            .collect()
    }
}

impl BusTransport for LocalBus {
    fn send(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        // A peer that has gone is simply not heard any more, as on a network.
        for peer in &self.peers {
            let _ = peer.send(bytes.to_vec());
        }
        Ok(())
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Vec<u8>>, BusError> {
        match self.inbox.recv_timeout(timeout) {
            Ok(bytes) => Ok(Some(bytes)),
            Err(mpsc::RecvTimeoutError::Timeout | mpsc::RecvTimeoutError::Disconnected) => Ok(None),
        }
    }
}

/// How a station meets the others and how long it waits for them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StationConfig {
    /// How often a greeting is repeated while joining.
    pub hello_period: Duration,
    /// How long joining may take before the stations not heard are named.
    pub join_timeout: Duration,
    /// Lock-step: how long a tick waits for the other stations' before naming them.
    pub tick_timeout: Duration,
    /// Real time: a station whose newest tick is older than this is stale (its drones
    /// are kept as obstacles where last seen, not trusted to yield).
    pub stale_after: Duration,
}

impl Default for StationConfig {
    fn default() -> Self {
        Self {
            hello_period: Duration::from_millis(100),
            join_timeout: Duration::from_secs(30),
            tick_timeout: Duration::from_secs(10),
            stale_after: Duration::from_millis(500),
        }
    }
}

/// Another station as this one knows it.
#[derive(Debug, Clone)]
struct Peer {
    name: String,
    /// The drones the swarm file gives it.
    drones: Vec<u32>,
    /// Its greeting, once heard.
    hello: Option<Hello>,
    /// Lock-step: its ticks not yet used, by tick.
    ahead: BTreeMap<u64, StationTick>,
    /// Real time: its newest tick and when it came.
    newest: Option<(Instant, StationTick)>,
}

/// One ground station on the mission bus.
pub struct Station {
    name: String,
    swarm: u64,
    drones: Vec<u32>,
    peers: Vec<Peer>,
    transport: Box<dyn BusTransport>,
    config: StationConfig,
}

/// Another station's newest tick in real time, and how old it is.
#[derive(Debug, Clone)]
pub struct PeerView<'a> {
    /// Its name.
    pub station: &'a str,
    /// Its newest tick.
    pub tick: &'a StationTick,
    /// Time since it came, s.
    pub age_s: f64,
    /// Older than [`StationConfig::stale_after`].
    pub stale: bool,
}

impl Station {
    /// Station `name` of the swarm with `fingerprint`, flying the swarm file's drones
    /// `drones`; `others` are the other stations and the drones each flies.
    pub fn new(
        name: &str,
        fingerprint: u64,
        drones: Vec<u32>,
        others: Vec<(String, Vec<u32>)>,
        transport: Box<dyn BusTransport>,
        config: StationConfig,
    ) -> Self {
        Self {
            name: name.to_string(),
            swarm: fingerprint,
            drones,
            peers: others
                .into_iter()
                .map(|(name, drones)| Peer {
                    name,
                    drones,
                    hello: None,
                    ahead: BTreeMap::new(),
                    newest: None,
                })
                .collect(),
            transport,
            config,
        }
    }

    /// Its name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The other stations' names.
    pub fn peers(&self) -> impl Iterator<Item = &str> {
        self.peers.iter().map(|p| p.name.as_str())
    }

    fn send(&mut self, message: &BusMessage) -> Result<(), BusError> {
        self.transport.send(&message.encode())
    }

    fn hello(&self, t_start_s: f64) -> BusMessage {
        BusMessage::Hello(Hello {
            station: self.name.clone(),
            swarm: self.swarm,
            drones: self.drones.clone(),
            t_start_s,
            heard: self
                .peers
                .iter()
                .filter(|p| p.hello.is_some())
                .map(|p| p.name.clone())
                .collect(),
        })
    }

    /// Takes in one message: a greeting checked against what the swarm file says of its
    /// sender, a tick kept for [`Station::exchange`] and [`Station::poll`]. A message
    /// from a station not in the mission is an error naming it.
    fn take(&mut self, bytes: &[u8], at: Instant) -> Result<(), BusError> {
        let message = BusMessage::decode(bytes)?;
        let (swarm, me) = (self.swarm, self.name.clone());
        let Some(peer) = self.peers.iter_mut().find(|p| p.name == message.station()) else {
            if message.station() == me {
                return Err(BusError::Mismatch {
                    station: me,
                    reason: "is on the bus twice: another process flies this station".into(),
                });
            }
            return Err(BusError::Mismatch {
                station: message.station().to_string(),
                reason: "is not a station of this swarm file".into(),
            });
        };
        match message {
            BusMessage::Hello(h) => {
                if h.swarm != swarm {
                    return Err(BusError::Mismatch {
                        station: peer.name.clone(),
                        reason: "flies another swarm file (its fingerprint differs)".into(),
                    });
                }
                if h.drones != peer.drones {
                    return Err(BusError::Mismatch {
                        station: peer.name.clone(),
                        reason: format!(
                            "flies drones {:?}, the swarm file gives it {:?}",
                            h.drones, peer.drones
                        ),
                    });
                }
                peer.hello = Some(h);
            }
            BusMessage::Tick(t) => {
                if let Some(d) = t.drones.iter().find(|d| !peer.drones.contains(&d.index)) {
                    return Err(BusError::Mismatch {
                        station: peer.name.clone(),
                        reason: format!("sent drone {}, which is not its", d.index),
                    });
                }
                peer.ahead.insert(t.tick, t.clone());
                peer.newest = Some((at, t));
            }
        }
        Ok(())
    }

    /// Meets every other station: greets them every [`StationConfig::hello_period`]
    /// until each has greeted back and heard this one, checks they fly this swarm file
    /// and the drones it gives them, and returns when the mission's flight clock starts:
    /// the latest of every station's `t_start_s`.
    pub fn join(&mut self, t_start_s: f64) -> Result<f64, BusError> {
        let began = Instant::now();
        let mut last_hello: Option<Instant> = None;
        let mut heard_count = usize::MAX;
        loop {
            let heard = self.peers.iter().filter(|p| p.hello.is_some()).count();
            let due = last_hello.is_none_or(|t| t.elapsed() >= self.config.hello_period);
            if due || heard != heard_count {
                // Repeated, and at once whenever one more station is heard, so that its
                // greeting says so.
                let hello = self.hello(t_start_s);
                self.send(&hello)?;
                last_hello = Some(Instant::now());
                heard_count = heard;
            }
            let all_know_me = self.peers.iter().all(|p| {
                p.hello
                    .as_ref()
                    .is_some_and(|h| h.heard.contains(&self.name))
            });
            if all_know_me {
                return Ok(self
                    .peers
                    .iter()
                    .filter_map(|p| p.hello.as_ref().map(|h| h.t_start_s))
                    .fold(t_start_s, f64::max));
            }
            if began.elapsed() > self.config.join_timeout {
                return Err(BusError::Silent {
                    stations: self
                        .peers
                        .iter()
                        .filter(|p| p.hello.is_none())
                        .map(|p| p.name.clone())
                        .collect(),
                    waited: began.elapsed(),
                    waiting_for: "joining the mission".into(),
                });
            }
            let wait = self
                .config
                .hello_period
                .saturating_sub(last_hello.map_or(Duration::ZERO, |t| t.elapsed()));
            if let Some(bytes) = self.transport.recv_timeout(wait)? {
                self.take(&bytes, Instant::now())?;
            }
        }
    }

    /// Lock-step: sends this station's tick and returns every other station's tick of
    /// the same number, in the order of [`Station::peers`], waiting for them up to
    /// [`StationConfig::tick_timeout`].
    pub fn exchange(&mut self, mine: StationTick) -> Result<Vec<StationTick>, BusError> {
        let k = mine.tick;
        self.send(&BusMessage::Tick(mine))?;
        let began = Instant::now();
        loop {
            for p in &mut self.peers {
                // Ticks before this one are of no more use.
                p.ahead = p.ahead.split_off(&k);
            }
            if self.peers.iter().all(|p| p.ahead.contains_key(&k)) {
                return Ok(self
                    .peers
                    .iter_mut()
                    .filter_map(|p| p.ahead.remove(&k))
                    .collect());
            }
            let left = self.config.tick_timeout.saturating_sub(began.elapsed());
            if left.is_zero() {
                return Err(BusError::Silent {
                    stations: self
                        .peers
                        .iter()
                        .filter(|p| !p.ahead.contains_key(&k))
                        .map(|p| p.name.clone())
                        .collect(),
                    waited: began.elapsed(),
                    waiting_for: format!("tick {k}"),
                });
            }
            if let Some(bytes) = self.transport.recv_timeout(left)? {
                self.take(&bytes, Instant::now())?;
            }
        }
    }

    /// Real time: sends this station's tick without waiting for anyone; one the
    /// transport has not sent yet is replaced by it ([`BusTransport::send_latest`]).
    pub fn publish(&mut self, mine: StationTick) -> Result<(), BusError> {
        self.transport.send_latest(&BusMessage::Tick(mine).encode())
    }

    /// Real time: takes in everything that has come, and returns every other station's
    /// newest tick (those heard from at all), aged.
    pub fn poll(&mut self) -> Result<Vec<PeerView<'_>>, BusError> {
        while let Some(bytes) = self.transport.recv_timeout(Duration::ZERO)? {
            self.take(&bytes, Instant::now())?;
        }
        let stale_after = self.config.stale_after;
        Ok(self
            .peers
            .iter_mut()
            .filter_map(|p| {
                p.ahead.clear();
                let (at, tick) = p.newest.as_ref()?;
                let age = at.elapsed();
                Some(PeerView {
                    station: &p.name,
                    tick,
                    age_s: age.as_secs_f64(),
                    stale: age > stale_after,
                })
            })
            .collect())
    }
}

/// The more severe of two operator requests: a landing anywhere lands everyone, an
/// emergency stop anywhere stops everyone.
pub fn most_severe(a: OperatorRequest, b: OperatorRequest) -> OperatorRequest {
    let rank = |r: OperatorRequest| match r {
        OperatorRequest::Fly => 0,
        OperatorRequest::Land => 1,
        OperatorRequest::StopMotors => 2,
    };
    if rank(b) > rank(a) {
        b
    } else {
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn station(name: &str, others: &[(&str, Vec<u32>)], drones: Vec<u32>, t: LocalBus) -> Station {
        Station::new(
            name,
            7,
            drones,
            others
                .iter()
                .map(|(n, d)| ((*n).to_string(), d.clone()))
                .collect(),
            Box::new(t),
            StationConfig {
                hello_period: Duration::from_millis(5),
                join_timeout: Duration::from_secs(5),
                tick_timeout: Duration::from_secs(5),
                stale_after: Duration::from_millis(50),
            },
        )
    }

    fn tick(station: &str, k: u64, index: u32, x: f64) -> StationTick {
        StationTick {
            station: station.into(),
            tick: k,
            operator: OperatorRequest::Fly,
            drones: vec![PeerDrone {
                index,
                state: Some(DroneState {
                    position_m: [x, 0.1 + x, 1.0],
                    velocity_m_s: [0.3, -0.2, 0.0],
                    cooperative: true,
                }),
                truth_m: Some([x, 1.0 / 3.0, 1.0]),
                finished: false,
            }],
        }
    }

    #[test]
    fn messages_come_back_exactly_from_their_bytes() {
        let m = BusMessage::Tick(tick("a", 12, 3, std::f64::consts::PI));
        assert_eq!(BusMessage::decode(&m.encode()).expect("decodes"), m);
        assert!(matches!(
            BusMessage::decode(&[0xFF, 0xFF, 0xFF]),
            Err(BusError::Decode { len: 3, .. })
        ));
    }

    #[test]
    fn three_stations_join_and_start_at_the_latest_clock() {
        let ends = LocalBus::mesh(3);
        let names = ["a", "b", "c"];
        let handles: Vec<_> = ends
            .into_iter()
            .enumerate()
            .map(|(i, t)| {
                let others: Vec<(&str, Vec<u32>)> = (0..3)
                    .filter(|&j| j != i)
                    .map(|j| (names[j], vec![j as u32]))
                    .collect();
                let mut s = station(names[i], &others, vec![i as u32], t);
                std::thread::spawn(move || s.join(1.0 + i as f64 * 0.25))
            })
            .collect();
        for h in handles {
            assert_eq!(h.join().expect("thread").expect("joined"), 1.5);
        }
    }

    #[test]
    fn lock_step_ticks_pair_up_by_number_whatever_the_pace() {
        let mut ends = LocalBus::mesh(2);
        let tb = ends.pop().expect("end");
        let ta = ends.pop().expect("end");
        let mut a = station("a", &[("b", vec![1])], vec![0], ta);
        let mut b = station("b", &[("a", vec![0])], vec![1], tb);
        let slow = std::thread::spawn(move || {
            b.join(0.0).expect("b joins");
            (0..50)
                .map(|k| {
                    if k % 7 == 0 {
                        std::thread::sleep(Duration::from_millis(3));
                    }
                    let got = b.exchange(tick("b", k, 1, k as f64)).expect("b's tick");
                    got[0].drones[0].state.expect("state").position_m[0]
                })
                .collect::<Vec<f64>>()
        });
        a.join(0.0).expect("a joins");
        for k in 0..50 {
            let got = a.exchange(tick("a", k, 0, -(k as f64))).expect("a's tick");
            assert_eq!(got.len(), 1);
            assert_eq!(got[0].tick, k);
            assert_eq!(
                got[0].drones[0].state.expect("state").position_m[0],
                k as f64
            );
        }
        let seen_by_b = slow.join().expect("thread");
        assert_eq!(seen_by_b, (0..50).map(|k| -(k as f64)).collect::<Vec<_>>());
    }

    #[test]
    fn a_silent_station_is_named_after_the_timeout() {
        let mut ends = LocalBus::mesh(2);
        let _b = ends.pop();
        let ta = ends.pop().expect("end");
        let mut a = station("a", &[("b", vec![1])], vec![0], ta);
        a.config.tick_timeout = Duration::from_millis(30);
        let err = a
            .exchange(tick("a", 0, 0, 0.0))
            .expect_err("b never answers");
        let text = err.to_string();
        assert!(
            text.contains("station b") && text.contains("tick 0"),
            "{text}"
        );
        a.config.join_timeout = Duration::from_millis(30);
        let err = a.join(0.0).expect_err("b never greets");
        assert!(err.to_string().contains("joining"), "{err}");
    }

    #[test]
    fn a_station_flying_another_file_or_other_drones_is_refused_by_name() {
        for (fingerprint, drones, expect) in [
            (8, vec![1], "another swarm file"),
            (7, vec![1, 2], "flies drones [1, 2]"),
        ] {
            let mut ends = LocalBus::mesh(2);
            let tb = ends.pop().expect("end");
            let ta = ends.pop().expect("end");
            let mut a = station("a", &[("b", vec![1])], vec![0], ta);
            let mut b = station("b", &[("a", vec![0])], drones, tb);
            b.swarm = fingerprint;
            b.config.join_timeout = Duration::from_millis(300);
            let other = std::thread::spawn(move || {
                let _ = b.join(0.0);
            });
            let err = a.join(0.0).expect_err("mismatch");
            assert!(err.to_string().contains(expect), "{err}");
            assert!(err.to_string().contains("station \"b\""), "{err}");
            drop(a);
            other.join().expect("thread");
        }
    }

    #[test]
    fn in_real_time_the_newest_tick_of_each_station_is_kept_and_aged() {
        let mut ends = LocalBus::mesh(2);
        let tb = ends.pop().expect("end");
        let ta = ends.pop().expect("end");
        let mut a = station("a", &[("b", vec![1])], vec![0], ta);
        let mut b = station("b", &[("a", vec![0])], vec![1], tb);
        assert!(a.poll().expect("poll").is_empty());
        for k in 0..5 {
            b.publish(tick("b", k, 1, k as f64)).expect("publish");
        }
        let views = a.poll().expect("poll");
        assert_eq!(views.len(), 1);
        assert_eq!(views[0].tick.tick, 4);
        assert!(!views[0].stale);
        std::thread::sleep(Duration::from_millis(60));
        let views = a.poll().expect("poll");
        assert!(views[0].stale && views[0].age_s >= 0.05);
    }

    #[test]
    fn the_most_severe_request_wins() {
        use OperatorRequest::{Fly, Land, StopMotors};
        for (a, b, want) in [
            (Fly, Fly, Fly),
            (Fly, Land, Land),
            (Land, Fly, Land),
            (StopMotors, Land, StopMotors),
            (Land, StopMotors, StopMotors),
        ] {
            assert_eq!(most_severe(a, b), want);
        }
    }
}
