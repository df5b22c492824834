//! The mission bus over Zenoh (the `zenoh` feature): each station publishes its messages
//! on `groundstation/<mission>/station/<name>` and subscribes to every other station's
//! under `groundstation/<mission>/station/*`.
//!
//! Zenoh's reliable channel keeps each publisher's messages in order, and the publisher
//! blocks rather than drops when the network is congested, as the lock-step exchange
//! needs; a real-time tick still waiting when a newer one comes is dropped for it, so
//! a congested link delays the other stations' view of this one's drones by one
//! message at most, never by a backlog (the receiver ages what it gets by when it
//! came). The control tick never waits on the network: sending hands the bytes to a
//! publishing thread of this module, and the subscriber's callback (on Zenoh's own
//! threads) puts what arrives into a channel the station reads. So a [`ZenohBus`] works
//! from any thread, the daemon's current-thread control runtime included, where Zenoh's
//! blocking calls would panic.
//!
//! A station is a Zenoh peer: with `listen` and `connect` endpoints it meets the others
//! on exactly those (and multicast scouting is off, so nothing else is tried); with
//! neither it finds them by Zenoh's multicast scouting on the lab's network; a Zenoh
//! configuration file (JSON5, Zenoh's own format) may say anything else, a router
//! included.

use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Duration;

use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Locality;
use zenoh::Wait;

use super::{BusError, BusTransport};

/// Where a station meets the others (`fly --zenoh-listen`, `--zenoh-connect`,
/// `--zenoh-config`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ZenohConfig {
    /// Zenoh's configuration file (JSON5) to start from. Default: Zenoh's defaults (a
    /// peer that scouts by multicast).
    pub config_file: Option<PathBuf>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints of other stations (or a router) to connect to.
    pub connect: Vec<String>,
}

impl ZenohConfig {
    /// Zenoh's configuration: the file (or Zenoh's defaults) in peer mode, with the
    /// endpoints given, and multicast scouting off when any is given.
    pub(super) fn zenoh(&self) -> Result<zenoh::Config, BusError> {
        let bad = |what: &str, e: zenoh::Error| BusError::Transport(format!("{what}: {e}"));
        let mut config = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| bad(&format!("--zenoh-config {}", path.display()), e))?,
            None => zenoh::Config::default(),
        };
        for (key, endpoints, flag) in [
            ("listen/endpoints", &self.listen, "--zenoh-listen"),
            ("connect/endpoints", &self.connect, "--zenoh-connect"),
        ] {
            if !endpoints.is_empty() {
                let json = serde_json::to_string(endpoints).unwrap_or_default();
                config
                    .insert_json5(key, &json)
                    .map_err(|e| bad(&format!("{flag} {}", endpoints.join(",")), e))?;
            }
        }
        if !(self.listen.is_empty() && self.connect.is_empty()) {
            config
                .insert_json5("scouting/multicast/enabled", "false")
                .map_err(|e| bad("scouting", e))?;
        }
        Ok(config)
    }
}

/// The key station `station` of `mission` publishes on.
pub fn station_key(mission: &str, station: &str) -> String {
    format!("groundstation/{mission}/station/{station}")
}

/// What the publishing thread is handed: a message that must go out, or the newest
/// real-time one (any older one still waiting is dropped for it).
enum Outgoing {
    Every(Vec<u8>),
    Latest(Vec<u8>),
}

/// One station's end of the mission bus on a Zenoh session.
pub struct ZenohBus {
    outbox: Option<mpsc::Sender<Outgoing>>,
    publishing: Option<std::thread::JoinHandle<()>>,
    inbox: mpsc::Receiver<Vec<u8>>,
    failed: mpsc::Receiver<String>,
    _subscriber: Subscriber<()>,
    _session: zenoh::Session,
}

impl ZenohBus {
    /// Opens a Zenoh session as `config` says, for station `station` of `mission` (a
    /// key-expression chunk: `[A-Za-z0-9_-]+`, as the swarm file's names). Call it
    /// outside any current-thread tokio runtime (Zenoh blocks on its own).
    pub fn open(config: &ZenohConfig, mission: &str, station: &str) -> Result<Self, BusError> {
        let transport = |what: &str, e: zenoh::Error| BusError::Transport(format!("{what}: {e}"));
        let session = zenoh::open(config.zenoh()?)
            .wait()
            .map_err(|e| transport("opening the Zenoh session", e))?;
        let (in_tx, inbox) = mpsc::channel();
        let subscriber = session
            .declare_subscriber(format!("groundstation/{mission}/station/*"))
            .allowed_origin(Locality::Remote)
            .callback(move |sample| {
                let _ = in_tx.send(sample.payload().to_bytes().into_owned());
            })
            .wait()
            .map_err(|e| transport("subscribing", e))?;
        let publisher = session
            .declare_publisher(station_key(mission, station))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| transport("declaring the publisher", e))?;
        let (outbox, out_rx) = mpsc::channel::<Outgoing>();
        let (fail_tx, failed) = mpsc::channel();
        let publishing = std::thread::Builder::new()
            .name("zenoh-publish".into())
            .spawn(move || {
                while let Ok(first) = out_rx.recv() {
                    // Everything waiting, in order, but only the newest real-time one.
                    let mut batch = vec![first];
                    batch.extend(out_rx.try_iter());
                    let newest = batch.iter().rposition(|m| matches!(m, Outgoing::Latest(_)));
                    for (i, m) in batch.into_iter().enumerate() {
                        let bytes = match m {
                            Outgoing::Every(b) => b,
                            Outgoing::Latest(b) if Some(i) == newest => b,
                            Outgoing::Latest(_) => continue,
                        };
                        if let Err(e) = publisher.put(bytes).wait() {
                            let _ = fail_tx.send(e.to_string());
                            return;
                        }
                    }
                }
            })
            .map_err(|e| BusError::Transport(format!("publishing thread: {e}")))?;
        Ok(Self {
            outbox: Some(outbox),
            publishing: Some(publishing),
            inbox,
            failed,
            _subscriber: subscriber,
            _session: session,
        })
    }
}

impl ZenohBus {
    fn hand_over(&mut self, message: Outgoing) -> Result<(), BusError> {
        if let Ok(e) = self.failed.try_recv() {
            return Err(BusError::Transport(format!("publishing: {e}")));
        }
        self.outbox
            .as_ref()
            .and_then(|o| o.send(message).ok())
            .ok_or_else(|| BusError::Transport("the publishing thread has stopped".into()))
    }
}

impl BusTransport for ZenohBus {
    fn send(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        self.hand_over(Outgoing::Every(bytes.to_vec()))
    }

    fn send_latest(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        self.hand_over(Outgoing::Latest(bytes.to_vec()))
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Vec<u8>>, BusError> {
        match self.inbox.recv_timeout(timeout) {
            Ok(bytes) => Ok(Some(bytes)),
            Err(mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(mpsc::RecvTimeoutError::Disconnected) => Err(BusError::Transport(
                "the Zenoh subscriber has closed".into(),
            )),
        }
    }
}

impl Drop for ZenohBus {
    fn drop(&mut self) {
        // Everything handed over goes out before the session closes.
        self.outbox = None;
        if let Some(t) = self.publishing.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_stations_on_loopback_hear_each_other_in_order_and_not_themselves() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut a = ZenohBus::open(
            &ZenohConfig {
                listen: vec![endpoint.clone()],
                ..ZenohConfig::default()
            },
            "unit",
            "a",
        )
        .expect("a opens");
        let mut b = ZenohBus::open(
            &ZenohConfig {
                connect: vec![endpoint],
                ..ZenohConfig::default()
            },
            "unit",
            "b",
        )
        .expect("b opens");
        // Until the two sessions have met, what is sent is not heard: say hello until
        // something comes.
        let began = std::time::Instant::now();
        let first = loop {
            b.send(&[0]).expect("send");
            if let Some(m) = a.recv_timeout(Duration::from_millis(50)).expect("recv") {
                break m;
            }
            assert!(began.elapsed() < Duration::from_secs(20), "never met");
        };
        assert_eq!(first, vec![0]);
        while a
            .recv_timeout(Duration::from_millis(100))
            .expect("recv")
            .is_some()
        {}
        for i in 1..=200u8 {
            b.send(&[i, i]).expect("send");
        }
        for i in 1..=200u8 {
            let m = a.recv_timeout(Duration::from_secs(5)).expect("recv");
            assert_eq!(m, Some(vec![i, i]));
        }
        a.send(&[9]).expect("send");
        assert_eq!(
            b.recv_timeout(Duration::from_secs(5))
                .expect("recv")
                .map(|m| m[0]),
            Some(9)
        );
        assert_eq!(
            a.recv_timeout(Duration::from_millis(200)).expect("recv"),
            None,
            "a hears itself"
        );
        // Real-time ticks sent faster than they go out: some may be dropped, never
        // reordered, the newest always arrives, and what is sent with `send` after them
        // still comes (after them).
        while b
            .recv_timeout(Duration::from_millis(50))
            .expect("recv")
            .is_some()
        {}
        for i in 0..1000u16 {
            a.send_latest(&i.to_le_bytes()).expect("send");
        }
        a.send(&[0xAB]).expect("send");
        let mut got = Vec::new();
        loop {
            let m = b
                .recv_timeout(Duration::from_secs(5))
                .expect("recv")
                .expect("the marker comes");
            if m == [0xAB] {
                break;
            }
            got.push(u16::from_le_bytes([m[0], m[1]]));
        }
        assert!(got.windows(2).all(|w| w[0] < w[1]), "reordered");
        assert_eq!(got.last(), Some(&999), "the newest is lost");
    }
}
