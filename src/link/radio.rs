//! The Crazyradio link (cargo feature `radio`).
//!
//! `radio://DONGLE/CHANNEL/RATE/ADDRESS` opens the dongle through the crazyradio crate
//! (re-exported by crazyflie-link; its `reset` sets ARC 3, ARD for 32-byte acks, acks on)
//! and runs [`super::driver::Driver`] on a thread of its own, one transaction after the
//! other as crazyflie-link's connection thread does, but with our session in charge:
//! one slot each for the newest setpoint and pose, nothing older than
//! [`super::session::STREAM_EXPIRY_S`] put on the air, link health from acks. A dead
//! connection (no ack for `?timeout=`) is opened again at once, safelink and all, and
//! counted. Every packet this program sends (parameter TOC requests and writes,
//! setpoints, external pose) is made by the shared encoder [`crate::link::crtp`], exactly
//! as the SITL and UDP links carry it. On connect, [`RadioLink::connect`] pushes the
//! `firmware-config/` parameters ([`super::params`]), then hands crazyflie-lib a
//! connection over the same driver only to read the battery (`pm.vbat` log block,
//! whose TOC and block requests crazyflie-lib makes). Hardware is needed to run it; it
//! compiles in CI, and the driver it runs is flown against the SITL's air in
//! `tests/link_radio_driver.rs`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crazyflie_lib::crazyflie_link::crazyradio::{Channel, Crazyradio, Datarate};
use crazyflie_lib::crazyflie_link::RadioLinkStatistics;
use crazyflie_lib::crazyflie_link::{self, Connection, ConnectionStatus, ConnectionTrait, Packet};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use super::driver::{Driver, Transceiver};
use super::params::{push_params, ParamSetting, PushReport, PushTiming};
use super::session::SessionError;
use super::{Link, LinkError, LinkStats, RadioTarget};

/// Battery log period, ms (log blocks run at 10–2550 ms).
const BATTERY_LOG_PERIOD_MS: u64 = 100;
/// Battery voltage log variable (`pm.c`, `LOG_ADD(LOG_FLOAT, vbat, ...)` in group `pm`).
const BATTERY_LOG_VARIABLE: &str = "pm.vbat";
/// Pause before opening a connection again after a USB error, s.
const USB_ERROR_BACKOFF_S: f64 = 0.05;

fn io(e: impl std::fmt::Display) -> LinkError {
    LinkError::Io(e.to_string())
}

/// The dongle as a [`Transceiver`].
struct Dongle(Crazyradio);

impl Transceiver for Dongle {
    fn transact(&mut self, packet: &[u8]) -> Result<Option<Vec<u8>>, LinkError> {
        let mut ack = [0u8; 32];
        let a = self.0.send_packet(packet, &mut ack).map_err(io)?;
        Ok(a.received.then(|| ack[..a.length.min(ack.len())].to_vec()))
    }
}

/// What the driver thread and the link's users share.
#[derive(Debug)]
struct Shared {
    driver: Driver,
    /// Connections that died and were opened again.
    deaths: u64,
    /// The last ack of the connections before this one, s.
    earlier_ack_s: Option<f64>,
    /// USB errors of the driver thread, which keeps trying (counted as send failures;
    /// if the radio stays down, the silence of acks says so: radio lost).
    usb_errors: u64,
    battery_v: Option<f64>,
    /// crazyflie-lib's copy of the downlink, once it reads.
    lib_tx: Option<mpsc::UnboundedSender<Vec<u8>>>,
}

fn lock(shared: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    shared
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The session clock: seconds since the link opened.
#[derive(Debug, Clone, Copy)]
struct Clock(Instant);

impl Clock {
    fn now_s(self) -> f64 {
        self.0.elapsed().as_secs_f64()
    }
}

/// The driver thread: transactions back to back until `stop`.
fn run_radio(
    mut dongle: Dongle,
    target: RadioTarget,
    shared: Arc<Mutex<Shared>>,
    downlink: mpsc::UnboundedSender<Vec<u8>>,
    clock: Clock,
    stop: Arc<AtomicBool>,
) {
    let timeout_s = target.timeout_ms as f64 / 1000.0;
    while !stop.load(Ordering::Relaxed) {
        let now = clock.now_s();
        let bytes = lock(&shared).driver.next_transmission(now);
        let Some(bytes) = bytes else {
            // Dead: open a new connection (crazyflie-link itself never does).
            match Driver::connect(now, timeout_s, target.safelink, &mut dongle) {
                Ok(d) => {
                    let mut s = lock(&shared);
                    s.earlier_ack_s = s.driver.session().last_ack_s().or(s.earlier_ack_s);
                    s.driver = d;
                    s.deaths += 1;
                }
                Err(_) => {
                    lock(&shared).usb_errors += 1;
                    std::thread::sleep(Duration::from_secs_f64(USB_ERROR_BACKOFF_S));
                }
            }
            continue;
        };
        let ack = match dongle.transact(&bytes) {
            Ok(ack) => ack,
            Err(_) => {
                lock(&shared).usb_errors += 1;
                std::thread::sleep(Duration::from_secs_f64(USB_ERROR_BACKOFF_S));
                None
            }
        };
        let mut s = lock(&shared);
        if let Some(packet) = s.driver.complete(clock.now_s(), ack) {
            if let Some(lib) = &s.lib_tx {
                // Nobody listening any more only means crazyflie-lib is gone.
                let _ = lib.send(packet.clone());
            }
            let _ = downlink.send(packet);
        }
    }
}

/// crazyflie-lib's view of the link: its requests go into the session's one-off queue,
/// and it reads a copy of the downlink.
struct DriverConnection {
    shared: Arc<Mutex<Shared>>,
    rx: tokio::sync::Mutex<mpsc::UnboundedReceiver<Vec<u8>>>,
    clock: Clock,
    stop: Arc<AtomicBool>,
}

#[async_trait::async_trait]
impl ConnectionTrait for DriverConnection {
    async fn wait_close(&self) -> String {
        self.wait_disconnect().await;
        "closed".into()
    }
    async fn close(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
    async fn status(&self) -> ConnectionStatus {
        if self.stop.load(Ordering::Relaxed) {
            ConnectionStatus::Disconnected("closed".into())
        } else {
            ConnectionStatus::Connected
        }
    }
    async fn wait_disconnect(&self) {
        while !self.stop.load(Ordering::Relaxed) {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    async fn send_packet(&self, packet: Packet) -> crazyflie_link::error::Result<()> {
        let now = self.clock.now_s();
        lock(&self.shared)
            .driver
            .queue(now, Vec::from(packet))
            .map_err(|_| crazyflie_link::Error::Timeout)
    }
    async fn recv_packet(&self) -> crazyflie_link::error::Result<Packet> {
        let mut rx = self.rx.lock().await;
        rx.recv()
            .await
            .map(Packet::from)
            .ok_or(crazyflie_link::Error::Timeout)
    }
    async fn link_statistics(&self) -> Option<RadioLinkStatistics> {
        None
    }
}

/// A Crazyflie over a Crazyradio.
pub struct RadioLink {
    shared: Arc<Mutex<Shared>>,
    downlink: mpsc::UnboundedReceiver<Vec<u8>>,
    clock: Clock,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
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
        self.stop.store(true, Ordering::Relaxed);
        for t in &self.tasks {
            t.abort();
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Opens and configures the dongle `target` names.
fn open_dongle(target: &RadioTarget) -> Result<Dongle, LinkError> {
    let mut radio = Crazyradio::open_nth(target.dongle).map_err(io)?;
    radio
        .set_channel(Channel::from_number(target.channel).map_err(io)?)
        .map_err(io)?;
    let rate = match target.datarate {
        0 => Datarate::Dr250K,
        1 => Datarate::Dr1M,
        _ => Datarate::Dr2M,
    };
    radio.set_datarate(rate).map_err(io)?;
    radio.set_address(&target.address).map_err(io)?;
    Ok(Dongle(radio))
}

impl RadioLink {
    /// Opens `uri` and starts the driver, nothing more: no parameter push, no
    /// crazyflie-lib (`groundstation stop`).
    pub async fn open(uri: &str) -> Result<Self, LinkError> {
        let target = RadioTarget::parse(uri)?;
        let clock = Clock(Instant::now());
        let (dongle, driver) = tokio::task::spawn_blocking(move || {
            let mut dongle = open_dongle(&target)?;
            let timeout_s = target.timeout_ms as f64 / 1000.0;
            let driver = Driver::connect(clock.now_s(), timeout_s, target.safelink, &mut dongle)?;
            Ok::<_, LinkError>((dongle, driver))
        })
        .await
        .map_err(io)??;
        let shared = Arc::new(Mutex::new(Shared {
            driver,
            deaths: 0,
            earlier_ack_s: None,
            usb_errors: 0,
            battery_v: None,
            lib_tx: None,
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (down_tx, down_rx) = mpsc::unbounded_channel();
        let thread = {
            let (shared, stop) = (shared.clone(), stop.clone());
            std::thread::Builder::new()
                .name("crazyradio".into())
                .spawn(move || run_radio(dongle, target, shared, down_tx, clock, stop))
                .map_err(io)?
        };
        Ok(Self {
            shared,
            downlink: down_rx,
            clock,
            stop,
            thread: Some(thread),
            tasks: Vec::new(),
            stats: LinkStats::default(),
            push_report: PushReport::default(),
        })
    }

    /// Opens `uri`, pushes `params`, starts the battery log. Needs a tokio runtime with
    /// more than one worker (the push blocks one).
    pub async fn connect(uri: &str, params: &[ParamSetting]) -> Result<Self, LinkError> {
        let link = Self::open(uri).await?;
        let (shared, clock, stop) = (link.shared.clone(), link.clock, link.stop.clone());
        // Phase 1: we alone read the downlink while the parameters are pushed.
        let settings = params.to_vec();
        let mut link = tokio::task::spawn_blocking(move || {
            let mut link = link;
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
        // Phase 2: crazyflie-lib reads a copy of the downlink, for the battery log.
        let (lib_tx, lib_rx) = mpsc::unbounded_channel();
        lock(&shared).lib_tx = Some(lib_tx);
        let connection = DriverConnection {
            shared: shared.clone(),
            rx: tokio::sync::Mutex::new(lib_rx),
            clock,
            stop,
        };
        let crazyflie = crazyflie_lib::Crazyflie::connect_from_link(
            Connection::new(Box::new(connection)),
            crazyflie_lib::NoTocCache,
        )
        .await
        .map_err(io)?;
        let mut block = crazyflie.log.create_block().await.map_err(io)?;
        block.add_variable(BATTERY_LOG_VARIABLE).await.map_err(io)?;
        let period = crazyflie_lib::subsystems::log::LogPeriod::from_millis(BATTERY_LOG_PERIOD_MS)
            .map_err(io)?;
        let stream = block.start(period).await.map_err(io)?;
        let battery = tokio::spawn(async move {
            // The Crazyflie lives as long as this task.
            let _crazyflie = crazyflie;
            while let Ok(sample) = stream.next().await {
                if let Some(v) = sample.data.get(BATTERY_LOG_VARIABLE) {
                    lock(&shared).battery_v = Some(v.to_f64_lossy());
                }
            }
        });
        link.tasks.push(battery);
        Ok(link)
    }
}

impl Link for RadioLink {
    fn send(&mut self, _now_s: f64, packet: &[u8]) -> Result<(), LinkError> {
        self.stats.sent += 1;
        let now = self.clock.now_s();
        let mut s = lock(&self.shared);
        match s.driver.queue(now, packet.to_vec()) {
            Ok(()) => Ok(()),
            // The driver thread opens a new connection; this packet is lost with the old.
            Err(SessionError::Dead { .. }) => {
                self.stats.send_failures += 1;
                Ok(())
            }
            Err(e) => {
                self.stats.send_failures += 1;
                Err(LinkError::Io(e.to_string()))
            }
        }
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
        let now = self.clock.now_s();
        let s = lock(&self.shared);
        let session = s.driver.session();
        LinkStats {
            // Across reconnects: the last ack of any connection.
            silent_s: session
                .last_ack_s()
                .or(s.earlier_ack_s)
                .map(|t| (now - t).max(0.0)),
            link_quality: session.link_quality(),
            battery_v: s.battery_v,
            link_deaths: s.deaths,
            setpoint_latency_s: session.stats().last_setpoint_latency_s,
            // The flight goes on through USB errors (to the radio-lost failsafe if the
            // radio stays down) rather than ending mid-air; they count as failures.
            send_failures: self.stats.send_failures + s.usb_errors,
            ..self.stats
        }
    }

    fn forwards_ext_pose(&self) -> bool {
        true
    }
}
