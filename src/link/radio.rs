//! The Crazyradio link through crazyflie-lib (cargo feature `radio`).
//!
//! `radio://DONGLE/CHANNEL/RATE/ADDRESS` opens a crazyflie-link connection. Every packet
//! this program sends on it (parameter TOC requests and writes, setpoints, external pose)
//! is made by the shared encoder [`crate::link::crtp`] and written raw, exactly as the
//! SITL and UDP links carry it. On connect, [`RadioLink::connect`] pushes the
//! `firmware-config/` parameters ([`super::params`]) over the raw connection, then hands
//! a tap of the same connection to a `crazyflie_lib::Crazyflie` only to read the battery
//! (`pm.vbat` log block, whose TOC and block requests crazyflie-lib makes) while the tap
//! copies every downlink packet to this link's receiver. Link quality and RSSI come from
//! crazyflie-link's radio statistics. Hardware is needed to run it; it compiles in CI.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crazyflie_lib::crazyflie_link::{
    self, Connection, ConnectionStatus, ConnectionTrait, LinkContext, Packet, RadioLinkStatistics,
};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use super::params::{push_params, ParamSetting, PushReport, PushTiming};
use super::{Link, LinkError, LinkStats};

/// Battery log period, ms (log blocks run at 10–2550 ms).
const BATTERY_LOG_PERIOD_MS: u64 = 100;
/// Battery voltage log variable (`pm.c`, `LOG_ADD(LOG_FLOAT, vbat, ...)` in group `pm`).
const BATTERY_LOG_VARIABLE: &str = "pm.vbat";
/// Period of the radio statistics poll, s.
const STATS_PERIOD_S: f64 = 0.5;

/// Health shared between the link's tasks and its synchronous face.
#[derive(Debug, Default)]
struct Shared {
    last_rx: Option<Instant>,
    radio: Option<RadioLinkStatistics>,
    battery_v: Option<f64>,
    send_failures: u64,
}

fn lock(shared: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    shared
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A connection that forwards to the real one and copies every downlink packet to us.
struct Tap {
    inner: Arc<Connection>,
    tee: mpsc::UnboundedSender<Vec<u8>>,
    shared: Arc<Mutex<Shared>>,
}

#[async_trait::async_trait]
impl ConnectionTrait for Tap {
    async fn wait_close(&self) -> String {
        self.inner.wait_close().await
    }
    async fn close(&self) {
        self.inner.close().await
    }
    async fn status(&self) -> ConnectionStatus {
        self.inner.status().await
    }
    async fn wait_disconnect(&self) {
        self.inner.wait_disconnect().await
    }
    async fn send_packet(&self, packet: Packet) -> crazyflie_link::error::Result<()> {
        self.inner.send_packet(packet).await
    }
    async fn recv_packet(&self) -> crazyflie_link::error::Result<Packet> {
        let packet = self.inner.recv_packet().await?;
        lock(&self.shared).last_rx = Some(Instant::now());
        // Nobody listening any more only means the link is being dropped.
        let _ = self.tee.send(Vec::from(packet.clone()));
        Ok(packet)
    }
    async fn link_statistics(&self) -> Option<RadioLinkStatistics> {
        self.inner.link_statistics().await
    }
}

/// A Crazyflie over a Crazyradio.
pub struct RadioLink {
    uplink: mpsc::UnboundedSender<Vec<u8>>,
    downlink: mpsc::UnboundedReceiver<Vec<u8>>,
    shared: Arc<Mutex<Shared>>,
    tasks: Vec<JoinHandle<()>>,
    stats: LinkStats,
    /// What the parameter push did.
    pub push_report: PushReport,
}

impl std::fmt::Debug for RadioLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RadioLink")
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Drop for RadioLink {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

fn io(e: impl std::fmt::Display) -> LinkError {
    LinkError::Io(e.to_string())
}

impl RadioLink {
    /// Opens `uri`, pushes `params`, starts the battery log. Needs a tokio runtime with
    /// more than one worker (the push blocks one).
    pub async fn connect(uri: &str, params: &[ParamSetting]) -> Result<Self, LinkError> {
        let context = LinkContext::new();
        let connection = Arc::new(context.open_link(uri).await.map_err(io)?);
        let shared = Arc::new(Mutex::new(Shared::default()));
        let (down_tx, down_rx) = mpsc::unbounded_channel();
        let (up_tx, mut up_rx) = mpsc::unbounded_channel::<Vec<u8>>();
        let writer = {
            let connection = connection.clone();
            let shared = shared.clone();
            tokio::spawn(async move {
                while let Some(bytes) = up_rx.recv().await {
                    if bytes.is_empty() {
                        continue;
                    }
                    if connection.send_packet(Packet::from(bytes)).await.is_err() {
                        lock(&shared).send_failures += 1;
                    }
                }
            })
        };
        // Phase 1: we alone read the connection while the parameters are pushed.
        let raw_reader = {
            let connection = connection.clone();
            let shared = shared.clone();
            let tee = down_tx.clone();
            tokio::spawn(async move {
                while let Ok(packet) = connection.recv_packet().await {
                    lock(&shared).last_rx = Some(Instant::now());
                    if tee.send(Vec::from(packet)).is_err() {
                        return;
                    }
                }
            })
        };
        let mut link = Self {
            uplink: up_tx,
            downlink: down_rx,
            shared: shared.clone(),
            tasks: vec![writer],
            stats: LinkStats::default(),
            push_report: PushReport::default(),
        };
        let settings = params.to_vec();
        let mut link = tokio::task::spawn_blocking(move || {
            let start = Instant::now();
            let mut wait = || {
                std::thread::sleep(Duration::from_millis(1));
                start.elapsed().as_secs_f64()
            };
            let report = push_params(&mut link, &settings, &mut wait, PushTiming::default());
            report.map(|r| {
                link.push_report = r;
                link
            })
        })
        .await
        .map_err(io)??;
        raw_reader.abort();
        // Phase 2: crazyflie-lib reads through the tap, for the battery log.
        let tap = Tap {
            inner: connection.clone(),
            tee: down_tx,
            shared: shared.clone(),
        };
        let crazyflie = crazyflie_lib::Crazyflie::connect_from_link(
            Connection::new(Box::new(tap)),
            crazyflie_lib::NoTocCache,
        )
        .await
        .map_err(io)?;
        let mut block = crazyflie.log.create_block().await.map_err(io)?;
        block.add_variable(BATTERY_LOG_VARIABLE).await.map_err(io)?;
        let period = crazyflie_lib::subsystems::log::LogPeriod::from_millis(BATTERY_LOG_PERIOD_MS)
            .map_err(io)?;
        let stream = block.start(period).await.map_err(io)?;
        let battery = {
            let shared = shared.clone();
            tokio::spawn(async move {
                // The Crazyflie lives as long as this task.
                let _crazyflie = crazyflie;
                while let Ok(sample) = stream.next().await {
                    if let Some(v) = sample.data.get(BATTERY_LOG_VARIABLE) {
                        lock(&shared).battery_v = Some(v.to_f64_lossy());
                    }
                }
            })
        };
        let stats = {
            let shared = shared.clone();
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(Duration::from_secs_f64(STATS_PERIOD_S));
                loop {
                    tick.tick().await;
                    let s = connection.link_statistics().await;
                    lock(&shared).radio = s;
                }
            })
        };
        link.tasks.push(battery);
        link.tasks.push(stats);
        Ok(link)
    }
}

impl Link for RadioLink {
    fn send(&mut self, _now_s: f64, packet: &[u8]) -> Result<(), LinkError> {
        self.stats.sent += 1;
        self.uplink
            .send(packet.to_vec())
            .map_err(|_| LinkError::Closed)
    }

    fn receive(&mut self, _now_s: f64) -> Result<Vec<Vec<u8>>, LinkError> {
        let mut out = Vec::new();
        while let Ok(p) = self.downlink.try_recv() {
            out.push(p);
        }
        self.stats.received += out.len() as u64;
        Ok(out)
    }

    fn stats(&self, _now_s: f64) -> LinkStats {
        let shared = lock(&self.shared);
        LinkStats {
            send_failures: shared.send_failures,
            silent_s: shared.last_rx.map(|t| t.elapsed().as_secs_f64()),
            link_quality: shared.radio.as_ref().map(|r| f64::from(r.link_quality)),
            rssi_dbm: shared.radio.as_ref().and_then(|r| r.rssi.map(f64::from)),
            battery_v: shared.battery_v,
            ..self.stats
        }
    }

    fn forwards_ext_pose(&self) -> bool {
        true
    }
}
