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
//! connection over the same driver (`Crazyflie::connect_from_link`: the protocol
//! version, the log and parameter TOCs, the log reset, the memory count, the console)
//! and starts one log block of `pm.vbat` and `supervisor.info`
//! ([`LinkStats::battery_v`], [`LinkStats::supervisor_info`]); crazyflie-lib's console
//! lines come out of [`Link::console_lines`]. Both TOCs go through one cache keyed by
//! their CRC ([`super::toc_cache`]), so a connect downloads each at most once and a
//! connect to an unchanged Crazyflie none.
//!
//! Every link on one dongle shares its driver thread ([`hub`]): several Crazyflies on
//! one Crazyradio, each on its own address, taking turns transaction by transaction.
//!
//! The driver thread is generic over its [`Transceiver`]: the dongle, or for
//! `radio+udp://HOST:PORT` a UDP socket to `groundstation sitl --air` ([`super::air`]),
//! which replaces only the dongle's USB calls, so the whole stack above is flown against
//! the simulator in `tests/link_crazyflie_lib.rs`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crazyflie_lib::crazyflie_link::crazyradio::{Channel, Crazyradio, Datarate};
use crazyflie_lib::crazyflie_link::RadioLinkStatistics;
use crazyflie_lib::crazyflie_link::{self, Connection, ConnectionStatus, ConnectionTrait, Packet};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use super::driver::{Driver, Transceiver};
use super::params::{push_params_cached, ParamSetting, PushReport, PushTiming};
use super::session::SessionError;
use super::toc_cache::{DiskTocCache, TocCacheStats};
use super::{Link, LinkError, LinkStats, RadioEndpoint};

/// Telemetry log period, ms (log blocks run at 10–2550 ms).
const TELEMETRY_LOG_PERIOD_MS: u64 = 100;
/// Battery voltage log variable (`pm_stm32f4.c`, `LOG_ADD_CORE(LOG_FLOAT, vbat, ...)` in
/// group `pm`).
const BATTERY_LOG_VARIABLE: &str = "pm.vbat";
/// Supervisor state log variable (`supervisor.c`, `LOG_ADD(LOG_UINT16, info, ...)` in
/// group `supervisor`); a firmware without it still connects, without the bits.
const SUPERVISOR_LOG_VARIABLE: &str = "supervisor.info";
/// How long crazyflie-lib may take to connect (its TOC downloads do not retry: a reply
/// lost for good would otherwise hang the connect), s.
const LIB_CONNECT_TIMEOUT_S: u64 = 20;
/// Pause before opening a connection again after a USB error, s.
const USB_ERROR_BACKOFF_S: f64 = 0.05;
/// Longest a dropped link waits for its dongle's thread to take it off the air.
const LEAVE_TIMEOUT: Duration = Duration::from_secs(2);

mod hub;

use hub::{AirSet, HubKey, Join, Joined, SharedTransceiver, Tuning};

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

impl SharedTransceiver for Dongle {
    fn tune(&mut self, tuning: &Tuning) -> Result<(), LinkError> {
        // crazyradio skips each USB transfer when the value is the one it last set.
        let address = self.on_channel_of(tuning)?;
        self.0.set_address(&address).map_err(io)?;
        self.0.set_ack_enable(true).map_err(io)
    }

    fn broadcast(&mut self, like: &Tuning, packet: &[u8]) -> Result<(), LinkError> {
        self.on_channel_of(like)?;
        self.0
            .set_address(&super::air::BROADCAST_ADDRESS)
            .map_err(io)?;
        // As crazyswarm's broadcaster does: acks off, or the dongle would retry a
        // packet that nobody acks.
        self.0.set_ack_enable(false).map_err(io)?;
        self.0.send_packet_no_ack(packet).map_err(io)
    }
}

impl Dongle {
    /// Tunes to `tuning`'s channel and data rate (0 = 250K, 1 = 1M, 2 = 2M); its address.
    fn on_channel_of(&mut self, tuning: &Tuning) -> Result<[u8; 5], LinkError> {
        let &Tuning::Radio {
            channel,
            datarate,
            address,
        } = tuning
        else {
            return Err(LinkError::Io("a Crazyradio tuned to a UDP air".into()));
        };
        self.0
            .set_channel(Channel::from_number(channel).map_err(io)?)
            .map_err(io)?;
        let rate = match datarate {
            0 => Datarate::Dr250K,
            1 => Datarate::Dr1M,
            _ => Datarate::Dr2M,
        };
        self.0.set_datarate(rate).map_err(io)?;
        Ok(address)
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
    supervisor_info: Option<u16>,
    /// Console lines crazyflie-lib assembled, not yet taken.
    console: Vec<String>,
    /// crazyflie-lib's copy of the downlink, once it reads.
    lib_tx: Option<mpsc::UnboundedSender<Vec<u8>>>,
    /// Console packets that came before crazyflie-lib read (the boot lines, printed as
    /// the link comes up, arrive during the parameter push), handed to it first.
    early_console: Vec<Vec<u8>>,
    /// The newest batch of broadcasts to put on this link's channel before its next
    /// transaction (latest-only: a batch not yet sent is replaced, never queued).
    broadcasts: Option<Vec<Vec<u8>>>,
}

impl Shared {
    fn new(driver: Driver) -> Self {
        Self {
            driver,
            deaths: 0,
            earlier_ack_s: None,
            usb_errors: 0,
            battery_v: None,
            supervisor_info: None,
            console: Vec::new(),
            lib_tx: None,
            early_console: Vec::new(),
            broadcasts: None,
        }
    }
}

/// Console packets kept for crazyflie-lib before it reads (about 30 lines).
const EARLY_CONSOLE_PACKETS: usize = 64;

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
        match lock(&self.shared).driver.queue(now, Vec::from(packet)) {
            // Lost with a dead connection, as radio loss (the driver thread opens a new
            // one); an error here would end crazyflie-lib's uplink task for good.
            Ok(()) | Err(SessionError::Dead { .. }) => Ok(()),
            Err(_) => Err(crazyflie_link::Error::Timeout),
        }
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
    /// Set by the dongle's thread once this link is off the air.
    gone: Arc<AtomicBool>,
    tasks: Vec<JoinHandle<()>>,
    stats: LinkStats,
    /// What the parameter push did.
    pub push_report: PushReport,
    toc_cache: Option<DiskTocCache>,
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
        // Off the air before the link is gone (the thread leaves it between rounds);
        // the last link to leave closes the dongle.
        let deadline = Instant::now() + LEAVE_TIMEOUT;
        while !self.gone.load(Ordering::Relaxed) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// Opens Crazyradio number `dongle`; the hub tunes it to each link before its first
/// transaction ([`SharedTransceiver::tune`]).
fn open_dongle(dongle: usize) -> Result<Dongle, LinkError> {
    Crazyradio::open_nth(dongle).map(Dongle).map_err(io)
}

impl RadioLink {
    /// Opens `uri` and joins its dongle's driver thread (starting it for the dongle's
    /// first link), nothing more: no parameter push, no crazyflie-lib
    /// (`groundstation stop`).
    pub async fn open(uri: &str) -> Result<Self, LinkError> {
        let endpoint = RadioEndpoint::parse(uri)?;
        let clock = Clock(Instant::now());
        let join = Join {
            tuning: match &endpoint {
                RadioEndpoint::Dongle(t) => Tuning::Radio {
                    channel: t.channel,
                    datarate: t.datarate,
                    address: t.address,
                },
                RadioEndpoint::Udp { air, .. } => Tuning::Air(*air),
            },
            timeout_s: endpoint.timeout_ms() as f64 / 1000.0,
            safelink: endpoint.safelink(),
            clock,
        };
        let joined = tokio::task::spawn_blocking(move || match endpoint {
            RadioEndpoint::Dongle(target) => hub::join(
                HubKey::Dongle(target.dongle),
                move || {
                    open_dongle(target.dongle).map(|d| Box::new(d) as Box<dyn SharedTransceiver>)
                },
                join,
            ),
            RadioEndpoint::Udp { dongle, .. } => {
                let reply = Duration::from_millis(super::air::AIR_REPLY_TIMEOUT_MS);
                hub::join(
                    dongle.map_or_else(HubKey::own, HubKey::Air),
                    move || Ok(Box::new(AirSet::new(reply)) as Box<dyn SharedTransceiver>),
                    join,
                )
            }
        })
        .await
        .map_err(io)??;
        let Joined {
            shared,
            downlink,
            stop,
            gone,
        } = joined;
        Ok(Self {
            shared,
            downlink,
            clock,
            stop,
            gone,
            tasks: Vec::new(),
            stats: LinkStats::default(),
            push_report: PushReport::default(),
            toc_cache: None,
        })
    }

    /// Opens `uri`, pushes `params`, starts the telemetry log, with the TOC cache where
    /// the environment says ([`DiskTocCache::from_env`]). Needs a tokio runtime with
    /// more than one worker (the push blocks one).
    pub async fn connect(uri: &str, params: &[ParamSetting]) -> Result<Self, LinkError> {
        Self::connect_with_cache(uri, params, DiskTocCache::from_env()).await
    }

    /// [`RadioLink::connect`] with the TOC cache `cache`.
    pub async fn connect_with_cache(
        uri: &str,
        params: &[ParamSetting],
        cache: DiskTocCache,
    ) -> Result<Self, LinkError> {
        let link = Self::open(uri).await?;
        let (shared, clock, stop) = (link.shared.clone(), link.clock, link.stop.clone());
        // Phase 1: we alone read the downlink while the parameters are pushed.
        let settings = params.to_vec();
        let push_cache = cache.clone();
        let mut link = tokio::task::spawn_blocking(move || {
            let mut link = link;
            let start = Instant::now();
            let mut wait = || {
                std::thread::sleep(Duration::from_millis(1));
                start.elapsed().as_secs_f64()
            };
            let report = push_params_cached(
                &mut link,
                &settings,
                &mut wait,
                PushTiming::default(),
                Some(&push_cache),
            );
            report.map(|r| {
                link.push_report = r;
                link
            })
        })
        .await
        .map_err(io)??;
        link.toc_cache = Some(cache.clone());
        // Phase 2: crazyflie-lib reads a copy of the downlink.
        let (lib_tx, lib_rx) = mpsc::unbounded_channel();
        {
            let mut s = lock(&shared);
            for packet in std::mem::take(&mut s.early_console) {
                let _ = lib_tx.send(packet);
            }
            s.lib_tx = Some(lib_tx);
        }
        let connection = DriverConnection {
            shared: shared.clone(),
            rx: tokio::sync::Mutex::new(lib_rx),
            clock,
            stop,
        };
        let crazyflie = tokio::time::timeout(
            Duration::from_secs(LIB_CONNECT_TIMEOUT_S),
            crazyflie_lib::Crazyflie::connect_from_link(
                Connection::new(Box::new(connection)),
                cache,
            ),
        )
        .await
        .map_err(|_| LinkError::Timeout("crazyflie-lib's connect (TOCs, log reset)".into()))?
        .map_err(io)?;
        let mut lines = crazyflie.console.line_stream().await;
        let console_shared = shared.clone();
        link.tasks.push(tokio::spawn(async move {
            use futures::StreamExt;
            while let Some(line) = lines.next().await {
                lock(&console_shared).console.push(line);
            }
        }));
        let mut block = crazyflie.log.create_block().await.map_err(io)?;
        block.add_variable(BATTERY_LOG_VARIABLE).await.map_err(io)?;
        match block.add_variable(SUPERVISOR_LOG_VARIABLE).await {
            Ok(()) => {}
            Err(crazyflie_lib::Error::VariableNotFound) => {
                eprintln!("warning: this Crazyflie logs no {SUPERVISOR_LOG_VARIABLE}");
            }
            Err(e) => return Err(io(e)),
        }
        let period =
            crazyflie_lib::subsystems::log::LogPeriod::from_millis(TELEMETRY_LOG_PERIOD_MS)
                .map_err(io)?;
        let stream = block.start(period).await.map_err(io)?;
        let telemetry = tokio::spawn(async move {
            // The Crazyflie lives as long as this task.
            let _crazyflie = crazyflie;
            while let Ok(sample) = stream.next().await {
                let mut s = lock(&shared);
                if let Some(v) = sample.data.get(BATTERY_LOG_VARIABLE) {
                    s.battery_v = Some(v.to_f64_lossy());
                }
                if let Some(v) = sample.data.get(SUPERVISOR_LOG_VARIABLE) {
                    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                    // a uint16 on board
                    let bits = v.to_f64_lossy() as u16;
                    s.supervisor_info = Some(bits);
                }
            }
        });
        link.tasks.push(telemetry);
        Ok(link)
    }

    /// Hits and misses of the TOC cache over this connect (the push's parameter TOC
    /// and crazyflie-lib's log and parameter TOCs); `None` before a connect.
    pub fn toc_cache_stats(&self) -> Option<TocCacheStats> {
        self.toc_cache.as_ref().map(DiskTocCache::stats)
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
            supervisor_info: s.supervisor_info,
            toc_cache: self.toc_cache_stats(),
            // The flight goes on through USB errors (to the radio-lost failsafe if the
            // radio stays down) rather than ending mid-air; they count as failures.
            send_failures: self.stats.send_failures + s.usb_errors,
            ..self.stats
        }
    }

    fn forwards_ext_pose(&self) -> bool {
        true
    }

    fn console_lines(&mut self) -> Vec<String> {
        std::mem::take(&mut lock(&self.shared).console)
    }

    fn broadcast(&mut self, packets: Vec<Vec<u8>>) -> bool {
        lock(&self.shared).broadcasts = Some(packets);
        true
    }
}
