//! The paced tokio daemon: mocap task, 100 Hz control loop, link task, record stream,
//! Ctrl-C handling and live status lines. Thin task adapters around the synchronous
//! [`Pilot`], [`Link`] and [`MocapSource`] (Vicon or NatNet).
//!
//! Crash safety: every task is watched. A panic in the mocap or link task reaches the
//! control loop as a fault, a panic inside the control step is caught there, and a record
//! stream left without its reader counts as the recorder's failure; each lands the drone
//! ([`Pilot::land_after_fault`]) and goes into the record as a failsafe event carrying
//! the panic message. When the link task is gone the control loop drives the link itself
//! (it lives behind a mutex for this); when the control step panics twice the motors stop.
//! The in-process SITL is the world, not a ground-station task: it keeps running.
//!
//! The loop's own tick stays short: it waits for its deadlines on its own thread and
//! rehearses the coming tick in the spin before each ([`super::pacer`],
//! [`super::tick::rehearse`]), and it sends its packets straight to the link when the
//! link task is not holding it, waking no other thread ([`LinkPath::send_tick`]); the
//! link task reads the drone, keeps the link's health and sends what the loop left it.

use std::panic::AssertUnwindSafe;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, mpsc, watch};
use tokio::task::JoinHandle;
use tokio::time::MissedTickBehavior;

use super::pacer::{ask_realtime, thread_cpu_time_s, Deadlines, Pacer, Pacing};
use super::summary::SummaryBuilder;
use super::tick::{rehearse, TickFrame, TickTiming};
use super::{
    panic_message, FlightPlan, FlightSummary, FlyError, Interrupts, PacketRules, SimPoses,
    TickPackets, AFTER_DONE_S,
};
use crate::control::{FailsafeReason, FlightEvent, FlightPhase, Pilot, TickInput, TickOutput};
use crate::field::NavigationField;
use crate::link::crtp::Setpoint;
use crate::link::params::{push_params_cached, PushTiming};
use crate::link::udp::UdpLink;
use crate::link::uplink::Uplink;
use crate::link::{Link, LinkError, LinkStats, LinkUri};
use crate::mocap::{MocapError, MocapPose, MocapSource, MocapStats, MocapUri, SenderFilter};
use crate::record::{Record, TruthSample};
use crate::scene::ClearanceMap;
use crate::sim::SitlLink;
use crate::sim::{MocapFrame, Sitl};

/// Period at which the paced SITL is advanced, s.
const SIM_PERIOD_S: f64 = 0.001;
/// Period at which the link task polls for downlink packets, s.
const LINK_POLL_PERIOD_S: f64 = 0.005;
/// Period of the status lines on stderr, s.
pub(super) const STATUS_PERIOD_S: f64 = 1.0;
/// Stop packets sent when the daemon exits.
const FINAL_STOP_PACKETS: usize = 5;
/// Capacity of the channel from the mocap task.
pub(super) const MOCAP_CHANNEL: usize = 1024;
/// How long the SITL runs on after the last packet, before its final state is read, s.
const SITL_SETTLE_S: f64 = 0.05;
/// How long to wait for the UDP peer's probe answer, s.
const UDP_PROBE_TIMEOUT_S: f64 = 5.0;

/// Where a paced flight's link and mocap are.
#[derive(Debug, Clone)]
pub struct Endpoints {
    /// The link (`sitl`, `udp://…`, `radio://…`, `radio+udp://…`).
    pub link: LinkUri,
    /// The mocap stream (`vicon://…`, `natnet://…`); `None` = the in-process SITL's
    /// mocap (SITL link only).
    pub mocap: Option<MocapUri>,
    /// Accept mocap datagrams only from this sender.
    pub mocap_sender: Option<SenderFilter>,
    /// Print ≈1 Hz status lines on stderr.
    pub status_lines: bool,
    /// Operator input and fault injection.
    pub hooks: PacedHooks,
}

/// Changes the poses the mocap task hands on, given the flight clock (fault injection).
pub type PoseTamper = Arc<dyn Fn(f64, &mut Vec<MocapPose>) + Send + Sync>;

/// Runs in the link task with the flight time before each packet goes out, holding the
/// link (a test's way to make the link task panic mid-flight).
pub type LinkTamper = Arc<dyn Fn(f64) + Send + Sync>;

/// Operator input and fault injection of a paced flight.
#[derive(Clone, Default)]
pub struct PacedHooks {
    /// Ctrl-C presses: the daemon's signal handler presses these; so may a test.
    pub interrupts: Interrupts,
    /// Runs in the mocap task on every batch of poses (a panic here is a mocap-task
    /// panic).
    pub tamper_mocap: Option<PoseTamper>,
    /// Runs in the link task whenever it takes the link, to send or to poll (a panic
    /// here is a link-task panic).
    pub tamper_link: Option<LinkTamper>,
}

impl std::fmt::Debug for PacedHooks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PacedHooks")
            .field("interrupts", &self.interrupts)
            .field("tamper_mocap", &self.tamper_mocap.is_some())
            .field("tamper_link", &self.tamper_link.is_some())
            .finish()
    }
}

/// A task that ended by panicking, as the control loop learns of it.
#[derive(Debug)]
pub(super) struct TaskFault {
    pub(super) task: &'static str,
    pub(super) message: String,
}

/// Watches `handle`; a panic becomes a [`TaskFault`] on `faults`.
fn watch_task(
    task: &'static str,
    handle: JoinHandle<()>,
    faults: mpsc::UnboundedSender<TaskFault>,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        if let Err(e) = handle.await {
            if e.is_panic() {
                let message = panic_message(e.into_panic().as_ref());
                let _ = faults.send(TaskFault { task, message });
            }
        }
    })
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The flight clock: seconds since the daemon started.
#[derive(Debug, Clone, Copy)]
pub(super) struct Clock(pub(super) Instant);

impl Clock {
    pub(super) fn now_s(self) -> f64 {
        self.0.elapsed().as_secs_f64()
    }

    /// The flight clock's reading at `at`.
    pub(super) fn at_s(self, at: Instant) -> f64 {
        at.saturating_duration_since(self.0).as_secs_f64()
    }
}

/// Aborts the tasks it holds when dropped.
pub(super) struct Tasks(pub(super) Vec<tokio::task::AbortHandle>);

impl Tasks {
    pub(super) fn push<T>(&mut self, handle: &JoinHandle<T>) {
        self.0.push(handle.abort_handle());
    }
}

impl Drop for Tasks {
    fn drop(&mut self) {
        for t in &self.0 {
            t.abort();
        }
    }
}

/// The simulated world, advanced in real time; its mocap frames go to `frames` (or
/// nowhere once that is closed).
fn spawn_sim(
    sitl: Arc<Mutex<Sitl>>,
    clock: Clock,
    frames: mpsc::UnboundedSender<Vec<MocapFrame>>,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs_f64(SIM_PERIOD_S));
        tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
        loop {
            tick.tick().await;
            let batch = {
                let mut s = lock(&sitl);
                s.advance_to(clock.now_s());
                s.poll_mocap()
            };
            if !batch.is_empty() {
                // A closed channel: the mocap task is gone, the world goes on.
                let _ = frames.send(batch);
            }
        }
    })
}

/// The ground station's mocap task on the SITL's frames.
fn spawn_sim_mocap(
    mut frames: mpsc::UnboundedReceiver<Vec<MocapFrame>>,
    mut reading: SimPoses,
    clock: Clock,
    tamper: Option<PoseTamper>,
    tx: mpsc::Sender<MocapPose>,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        while let Some(batch) = frames.recv().await {
            let mut poses = reading.poses(&batch);
            if let Some(t) = tamper.as_ref() {
                t(clock.now_s(), &mut poses);
            }
            for pose in poses {
                if tx.send(pose).await.is_err() {
                    return;
                }
            }
        }
    })
}

/// The daemon's Ctrl-C handler: every press counts on `interrupts`.
pub(super) fn spawn_ctrl_c(interrupts: Interrupts) -> JoinHandle<()> {
    tokio::spawn(async move {
        while tokio::signal::ctrl_c().await.is_ok() {
            interrupts.press();
        }
    })
}

/// The socket `uri` names, bound (and its multicast group joined), for tokio.
fn mocap_socket(uri: &MocapUri) -> Result<tokio::net::UdpSocket, MocapError> {
    let bind = uri.bind_addr();
    let socket = crate::mocap::open_socket(bind, uri.multicast())?;
    tokio::net::UdpSocket::from_std(socket).map_err(|source| MocapError::Socket {
        addr: bind.to_string(),
        source,
    })
}

/// A mocap stream's socket; for Motive's unicast stream also the session that asks the
/// server for it from that socket and keeps it coming.
pub(super) struct MocapReceiver {
    socket: tokio::net::UdpSocket,
    unicast: Option<(crate::mocap::natnet::UnicastSession, tokio::time::Interval)>,
}

impl MocapReceiver {
    /// Binds `uri`'s socket ([`mocap_socket`]).
    pub(super) fn open(uri: &MocapUri) -> Result<Self, MocapError> {
        let unicast = match uri {
            MocapUri::NatNet(n) => n.unicast_session().map(|s| {
                let mut every = tokio::time::interval(crate::mocap::natnet::KEEP_ALIVE_PERIOD);
                every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                (s, every)
            }),
            MocapUri::Vicon(_) => None,
        };
        Ok(Self {
            socket: mocap_socket(uri)?,
            unicast,
        })
    }

    /// The next datagram into `buf`. On a unicast stream, while it waits, the server is
    /// sent its connect request or keep-alive every second from the same socket (a send
    /// that fails is tried again a second later).
    pub(super) async fn recv(
        &mut self,
        buf: &mut [u8],
    ) -> std::io::Result<(usize, std::net::SocketAddr)> {
        let Some((session, every)) = self.unicast.as_mut() else {
            return self.socket.recv_from(buf).await;
        };
        loop {
            tokio::select! {
                received = self.socket.recv_from(buf) => {
                    if received.is_ok() {
                        session.heard(std::time::Instant::now());
                    }
                    return received;
                }
                _ = every.tick() => {
                    let bytes = session.due(std::time::Instant::now());
                    let _ = self.socket.send_to(&bytes, session.server()).await;
                }
            }
        }
    }
}

/// The socket task of every mocap stream: the format is the source's.
async fn spawn_socket_mocap(
    uri: MocapUri,
    source: MocapSource,
    clock: Clock,
    stats: Arc<Mutex<MocapStats>>,
    tamper: Option<PoseTamper>,
    tx: mpsc::Sender<MocapPose>,
) -> Result<JoinHandle<()>, MocapError> {
    let mut socket = MocapReceiver::open(&uri)?;
    *lock(&stats) = source.stats();
    Ok(tokio::spawn(async move {
        let mut source = source;
        let mut buf = vec![0u8; crate::mocap::MAX_DATAGRAM];
        while let Ok((n, from)) = socket.recv(&mut buf).await {
            let now = clock.now_s();
            let mut poses: Vec<MocapPose> = source
                .accept_from(&buf[..n], from, now)
                .into_iter()
                .collect();
            *lock(&stats) = source.stats();
            if let Some(t) = tamper.as_ref() {
                t(now, &mut poses);
            }
            for pose in poses {
                if tx.send(pose).await.is_err() {
                    return;
                }
            }
        }
    }))
}

/// The link shared by the link task and, once that is gone, the control loop.
pub(super) type SharedLink = Arc<Mutex<Box<dyn Link>>>;

fn spawn_link(
    link: SharedLink,
    clock: Clock,
    uplink: Arc<Uplink>,
    stats: watch::Sender<LinkStats>,
    console: mpsc::UnboundedSender<String>,
    tamper: Option<LinkTamper>,
) -> JoinHandle<Result<(), LinkError>> {
    tokio::spawn(async move {
        let mut poll = tokio::time::interval(Duration::from_secs_f64(LINK_POLL_PERIOD_S));
        poll.set_missed_tick_behavior(MissedTickBehavior::Skip);
        loop {
            tokio::select! {
                open = uplink.ready() => {
                    if !open {
                        return Ok(());
                    }
                    let now = clock.now_s();
                    let mut link = lock(&link);
                    if let Some(tamper) = &tamper {
                        tamper(now);
                    }
                    // Taken under the link's lock: see `LinkPath::send_tick`.
                    for bytes in uplink.take() {
                        link.send(now, &bytes)?;
                    }
                },
                _ = poll.tick() => {
                    let now = clock.now_s();
                    let mut link = lock(&link);
                    if let Some(tamper) = &tamper {
                        tamper(now);
                    }
                    link.receive(now)?;
                    let _ = stats.send(link.stats(now));
                    for line in link.console_lines() {
                        // The loop is gone only when the flight is over.
                        let _ = console.send(line);
                    }
                }
            }
        }
    })
}

/// How the control loop reaches the link: straight, or through the link task, or itself
/// once the task has panicked.
pub(super) struct LinkPath {
    pub(super) link: SharedLink,
    /// Latest-only slots to the link task.
    pub(super) uplink: Arc<Uplink>,
    pub(super) task: JoinHandle<Result<(), LinkError>>,
    pub(super) task_alive: bool,
    /// The error of a packet the loop sent straight to the link, reported by the next
    /// [`Self::check`] as the link task's own would be.
    sent_error: Option<LinkError>,
}

impl LinkPath {
    /// Starts the link task over `link` (`tamper`: the test hook it runs, see
    /// [`PacedHooks::tamper_link`]), kept in `tasks`: the path, and the task's link stats
    /// and console lines.
    pub(super) fn start(
        link: SharedLink,
        clock: Clock,
        tamper: Option<LinkTamper>,
        tasks: &mut Tasks,
    ) -> (
        Self,
        watch::Receiver<LinkStats>,
        mpsc::UnboundedReceiver<String>,
    ) {
        let uplink = Arc::new(Uplink::new());
        let (stats_tx, stats_rx) = watch::channel(LinkStats::default());
        let (console_tx, console_rx) = mpsc::unbounded_channel();
        let task = spawn_link(
            link.clone(),
            clock,
            uplink.clone(),
            stats_tx,
            console_tx,
            tamper,
        );
        tasks.push(&task);
        (Self::new(link, uplink, task), stats_rx, console_rx)
    }

    /// The path over `link`, whose task `task` reads `uplink`.
    pub(super) fn new(
        link: SharedLink,
        uplink: Arc<Uplink>,
        task: JoinHandle<Result<(), LinkError>>,
    ) -> Self {
        Self {
            link,
            uplink,
            task,
            task_alive: true,
            sent_error: None,
        }
    }

    /// Sends one tick's packets, the setpoint (empty: none) first; false when the
    /// setpoint could not be sent because the link is closed for good (the rest is best
    /// effort).
    ///
    /// While the link task runs, the packets go straight to the link when the task is
    /// not holding it and nothing handed to the task is still waiting (so nothing
    /// overtakes what it took: it takes only while it holds the link), else in one
    /// hand-over to the task. Every [`Link::send`] returns at once, so the loop never
    /// waits on the transport; only on the task's hold of it, which it skips.
    pub(super) fn send_tick(&mut self, now_s: f64, setpoint: Vec<u8>, extra: Vec<Vec<u8>>) -> bool {
        let has_setpoint = !setpoint.is_empty();
        if self.task_alive {
            let packets = std::iter::once(setpoint)
                .filter(|b| !b.is_empty())
                .chain(extra);
            if let Ok(mut link) = self.link.try_lock() {
                if self.uplink.is_empty() {
                    for bytes in packets {
                        if let Err(e) = link.send(now_s, &bytes) {
                            self.sent_error.get_or_insert(e);
                        }
                    }
                    return true;
                }
            }
            return self.uplink.put_all(packets) || !has_setpoint;
        }
        let mut link = lock(&self.link);
        let sent = !has_setpoint || link.send(now_s, &setpoint).is_ok();
        for p in &extra {
            let _ = link.send(now_s, p);
        }
        sent
    }

    /// Checks the link task: a panic is returned as a fault (and the loop takes the link
    /// over), a link error ends the flight.
    pub(super) async fn check(&mut self) -> Result<Option<TaskFault>, FlyError> {
        if let Some(e) = self.sent_error.take() {
            return Err(e.into());
        }
        if !self.task_alive || !self.task.is_finished() {
            return Ok(None);
        }
        self.task_alive = false;
        match (&mut self.task).await {
            Ok(Ok(())) => Ok(None),
            Ok(Err(e)) => Err(e.into()),
            Err(e) if e.is_panic() => Ok(Some(TaskFault {
                task: "link",
                message: panic_message(e.into_panic().as_ref()),
            })),
            Err(e) => Err(FlyError::Other(format!("link task: {e}"))),
        }
    }

    /// The drone's console lines since the last call: from the task while it runs, else
    /// from the link itself.
    pub(super) fn console(&self, from_task: &mut mpsc::UnboundedReceiver<String>) -> Vec<String> {
        let mut lines = Vec::new();
        while let Ok(line) = from_task.try_recv() {
            lines.push(line);
        }
        if !self.task_alive {
            lines.extend(lock(&self.link).console_lines());
        }
        lines
    }

    /// Stats: from the task's watch while it runs, else from the link itself.
    pub(super) fn stats(&self, now_s: f64, watched: &watch::Receiver<LinkStats>) -> LinkStats {
        if self.task_alive {
            *watched.borrow()
        } else {
            let mut link = lock(&self.link);
            // Downlink traffic still counts towards the link's health.
            let _ = link.receive(now_s);
            link.stats(now_s)
        }
    }

    /// Closes the link task (it sends what is waiting), then sends the final stop
    /// packets on the link itself: several, for transports without acks, which the
    /// uplink's single setpoint slot would fold into one.
    pub(super) async fn close(self, now_s: f64) -> Result<(), FlyError> {
        self.uplink.close();
        let result = if self.task_alive {
            match self.task.await {
                Ok(result) => result.map_err(FlyError::from),
                Err(e) => Err(FlyError::Other(format!("link task: {e}"))),
            }
        } else {
            Ok(())
        };
        let mut link = lock(&self.link);
        for _ in 0..FINAL_STOP_PACKETS {
            let _ = link.send(now_s, &Setpoint::Stop.encode().to_bytes());
        }
        result
    }
}

/// Opens the link `uri` (pushing the plan's parameters where the link supports them).
pub(super) async fn open_link(
    plan: &FlightPlan,
    uri: &LinkUri,
    sitl: Option<&Arc<Mutex<Sitl>>>,
) -> Result<Box<dyn Link>, FlyError> {
    let mut toc_cache = None;
    let mut link: Box<dyn Link> = match (uri, sitl) {
        (LinkUri::Sitl { timeout_ms }, Some(sitl)) => Box::new(SitlLink::with_timeout(
            sitl.clone(),
            *timeout_ms as f64 / 1000.0,
        )),
        (LinkUri::Sitl { .. }, None) => {
            return Err(FlyError::Other("the SITL link needs the SITL".into()))
        }
        (LinkUri::Udp(addr), _) => {
            // The push below goes through the TOC cache, as the radio link's does: a
            // Crazyflie (or a firmware in the loop) met before is not asked for its TOC
            // again; the link reports the cache's counts.
            let addr = *addr;
            let cache = crate::link::toc_cache::DiskTocCache::from_env();
            toc_cache = Some(cache.clone());
            let link = tokio::task::spawn_blocking(move || {
                let mut link = UdpLink::connect(addr)?;
                link.probe(UDP_PROBE_TIMEOUT_S)?;
                link.set_toc_cache(cache);
                Ok::<_, LinkError>(link)
            })
            .await
            .map_err(|e| FlyError::Other(e.to_string()))??;
            Box::new(link)
        }
        #[cfg(feature = "radio")]
        (LinkUri::Radio(uri), _) => {
            let link = crate::link::radio::RadioLink::connect(uri, &plan.params).await?;
            return Ok(Box::new(link));
        }
        #[cfg(not(feature = "radio"))]
        (LinkUri::Radio(uri), _) => {
            return Err(FlyError::Other(format!(
                "{uri}: built without the `radio` feature"
            )));
        }
    };
    if !plan.params.is_empty() {
        let params = plan.params.clone();
        link = tokio::task::spawn_blocking(move || {
            let start = Instant::now();
            let mut wait = || {
                std::thread::sleep(Duration::from_millis(1));
                start.elapsed().as_secs_f64()
            };
            push_params_cached(
                link.as_mut(),
                &params,
                &mut wait,
                PushTiming::default(),
                toc_cache.as_ref(),
            )
            .map(|_| link)
        })
        .await
        .map_err(|e| FlyError::Other(e.to_string()))??;
    }
    Ok(link)
}

pub(super) fn status_line(
    t: f64,
    out: &TickOutput,
    mocap_age_s: Option<f64>,
    link: &LinkStats,
) -> String {
    let pos = out.estimate.map_or("      —      ".to_string(), |e| {
        format!(
            "({:+.2}, {:+.2}, {:+.2})",
            e.position_m[0], e.position_m[1], e.position_m[2]
        )
    });
    let err = match (out.estimate, out.reference) {
        (Some(e), Some(r)) => {
            let d: f64 = (0..3)
                .map(|i| (e.position_m[i] - r.position_m[i]).powi(2))
                .sum();
            format!("{:.3} m", d.sqrt())
        }
        _ => "—".into(),
    };
    let clearance = out.clearance_m.map_or("—".into(), |c| format!("{c:.2} m"));
    let age = mocap_age_s.map_or("—".into(), |a| format!("{:.0} ms", a * 1e3));
    let quality = link
        .link_quality
        .map_or("—".into(), |q| format!("{:.0} %", q * 100.0));
    let battery = link.battery_v.map_or("—".into(), |v| format!("{v:.2} V"));
    format!(
        "[{t:7.2} s] {:<15} pos {pos} err {err} clearance {clearance} mocap age {age} link {quality} battery {battery}",
        out.phase.to_string()
    )
}

/// Starts the mocap tasks (and the SITL's world task) for `endpoints`, all watched.
/// Runs the control loop `control` to its end on a new thread with a runtime of its
/// own, the caller's worker handed back to its runtime meanwhile; `realtime` says
/// whether that thread got a real-time priority.
pub(super) fn on_deadline_thread<F>(
    control: F,
    realtime: &std::sync::atomic::AtomicBool,
) -> Result<(), FlyError>
where
    F: std::future::Future<Output = Result<(), FlyError>> + Send,
{
    let other = |e: std::io::Error| FlyError::Other(format!("control thread: {e}"));
    tokio::task::block_in_place(|| {
        std::thread::scope(|scope| {
            let handle = std::thread::Builder::new()
                .name("control".into())
                .spawn_scoped(scope, move || {
                    realtime.store(ask_realtime(), std::sync::atomic::Ordering::Relaxed);
                    let rt = tokio::runtime::Builder::new_current_thread()
                        .enable_all()
                        .build()
                        .map_err(other)?;
                    rt.block_on(control)
                })
                .map_err(other)?;
            handle.join().unwrap_or_else(|p| {
                Err(FlyError::Other(format!(
                    "control thread panicked: {}",
                    panic_message(p.as_ref())
                )))
            })
        })
    })
}

async fn start_mocap(
    plan: &FlightPlan,
    endpoints: &Endpoints,
    sitl: Option<&Arc<Mutex<Sitl>>>,
    clock: Clock,
    vicon_stats: &Arc<Mutex<MocapStats>>,
    tasks: &mut Tasks,
    faults: &mpsc::UnboundedSender<TaskFault>,
) -> Result<mpsc::Receiver<MocapPose>, FlyError> {
    let (mocap_tx, mocap_rx) = mpsc::channel::<MocapPose>(MOCAP_CHANNEL);
    let tamper = endpoints.hooks.tamper_mocap.clone();
    let (frames_tx, frames_rx) = mpsc::unbounded_channel();
    if let Some(sitl) = sitl {
        let world = spawn_sim(sitl.clone(), clock, frames_tx);
        tasks.push(&world);
    }
    let mocap = match (endpoints.mocap.clone(), sitl) {
        (Some(uri), _) => {
            // The SITL still runs in time; its own frames go nowhere.
            drop(frames_rx);
            let m = plan.control.mocap;
            let source = match &uri {
                MocapUri::Vicon(_) => {
                    MocapSource::with_sender_filter(&plan.mocap_object, endpoints.mocap_sender)
                        .with_euler(m.euler)
                }
                MocapUri::NatNet(n) => {
                    MocapSource::natnet(n, m.natnet_up_axis, endpoints.mocap_sender)
                }
            }
            .with_stamps(m.stamps, m.fit_window_frames);
            spawn_socket_mocap(uri, source, clock, vicon_stats.clone(), tamper, mocap_tx).await?
        }
        (None, Some(_)) => spawn_sim_mocap(frames_rx, SimPoses::new(plan), clock, tamper, mocap_tx),
        (None, None) => {
            return Err(FlyError::Other(
                "a UDP or radio link needs a mocap source (--mocap vicon://HOST:PORT or natnet://HOST:PORT?id=N)".into(),
            ));
        }
    };
    tasks.push(&mocap);
    let watcher = watch_task("mocap", mocap, faults.clone());
    tasks.push(&watcher);
    Ok(mocap_rx)
}

/// One control step, caught: a panic lands the drone (a second one stops the motors).
pub(super) struct GuardedPilot {
    pub(super) pilot: Pilot,
    pub(super) control_panics: u32,
}

impl GuardedPilot {
    /// The tick's output (with the failsafe event of a panic first), or `None` when the
    /// pilot cannot be trusted any more (the caller stops the motors).
    pub(super) fn tick(
        &mut self,
        input: &TickInput<'_>,
        field: &dyn NavigationField,
        room: &dyn ClearanceMap,
        mocap_alive: bool,
    ) -> Option<TickOutput> {
        let attempt =
            std::panic::catch_unwind(AssertUnwindSafe(|| self.pilot.tick(input, field, room)));
        let payload = match attempt {
            Ok(out) => return Some(out),
            Err(payload) => payload,
        };
        self.control_panics += 1;
        if self.control_panics > 1 {
            return None;
        }
        let reason = FailsafeReason::TaskPanicked {
            task: "control".into(),
            message: panic_message(payload.as_ref()),
        };
        let events = self
            .pilot
            .land_after_fault(input.now_s, reason, mocap_alive);
        // Tick again, degraded: the field is no longer asked.
        let retry =
            std::panic::catch_unwind(AssertUnwindSafe(|| self.pilot.tick(input, field, room)));
        match retry {
            Ok(mut out) => {
                out.events.splice(0..0, events);
                Some(out)
            }
            Err(_) => {
                self.control_panics += 1;
                None
            }
        }
    }
}

/// Flies `plan` paced in real time over `endpoints`. Records go to `records` when given.
/// Ctrl-C lands; a second Ctrl-C stops the motors and returns at once.
#[allow(clippy::too_many_lines)] // the loop body is the daemon's whole schedule
pub async fn fly(
    plan: FlightPlan,
    endpoints: Endpoints,
    field: Arc<dyn NavigationField>,
    room: Arc<dyn ClearanceMap>,
    records: Option<broadcast::Sender<Record>>,
) -> Result<FlightSummary, FlyError> {
    plan.sim.validate()?;
    let mut pilot = GuardedPilot {
        pilot: Pilot::new(plan.control.clone(), plan.mission)?,
        control_panics: 0,
    };
    let clock = Clock(Instant::now());
    let mut tasks = Tasks(Vec::new());
    let (faults_tx, mut faults_rx) = mpsc::unbounded_channel::<TaskFault>();
    let uses_sitl = endpoints.link.is_sitl();
    let sitl = uses_sitl.then(|| Arc::new(Mutex::new(Sitl::new(plan.sim.clone()))));
    let vicon_stats = Arc::new(Mutex::new(MocapStats::default()));
    let mut mocap_rx = start_mocap(
        &plan,
        &endpoints,
        sitl.as_ref(),
        clock,
        &vicon_stats,
        &mut tasks,
        &faults_tx,
    )
    .await?;
    let link: SharedLink = Arc::new(Mutex::new(
        open_link(&plan, &endpoints.link, sitl.as_ref()).await?,
    ));
    let rules = PacketRules::new(&**lock(&link), &plan.control.failsafe);
    let (mut link, stats_rx, mut console_rx) =
        LinkPath::start(link, clock, endpoints.hooks.tamper_link.clone(), &mut tasks);
    let interrupts = endpoints.hooks.interrupts.clone();
    tasks.push(&spawn_ctrl_c(interrupts.clone()));
    let mut recorder_alive = records.is_some();
    let mut emit = |r: Record| {
        if let Some(tx) = records.as_ref() {
            // No subscriber is not an error here; the loop checks for a lost reader.
            let _ = tx.send(r);
        }
    };
    let mut summary = SummaryBuilder::new(plan.mission.goal, plan.mission.mode);
    let period = Duration::from_secs_f64(1.0 / plan.control.phases.control_rate_hz);
    // The loop runs on a thread of its own (at a real-time priority where granted) and
    // waits for its deadlines there, so the simulator, mocap, link and recorder tasks of
    // this runtime never delay a tick; on a current-thread runtime a pacing thread wakes
    // it instead.
    let own_thread = tokio::runtime::Handle::current().runtime_flavor()
        == tokio::runtime::RuntimeFlavor::MultiThread;
    let mut pacer = if own_thread {
        Pacing::Inline(Deadlines::new(period))
    } else {
        Pacing::Thread(Pacer::start(period).map_err(|e| FlyError::Other(e.to_string()))?)
    };
    let realtime = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut last_status_s = f64::NEG_INFINITY;
    let mut last_pose_s: Option<f64> = None;
    let mut done_at: Option<f64> = None;
    let mut mocap_alive = true;
    let mut poses = Vec::new();
    let control = async {
        loop {
            let scheduled = pacer
                .tick_warming(|due| {
                    rehearse(
                        &pilot.pilot,
                        clock.at_s(due),
                        *stats_rx.borrow(),
                        interrupts.request(),
                        (field.as_ref(), room.as_ref()),
                        rules,
                    );
                })
                .await;
            let lateness_s = Instant::now()
                .saturating_duration_since(scheduled.due)
                .as_secs_f64();
            let compute_start = Instant::now();
            let cpu_start = thread_cpu_time_s();
            let now = clock.now_s();
            let mut fault_events: Vec<FlightEvent> = Vec::new();
            let mut task_faults = Vec::new();
            if let Some(fault) = link.check().await? {
                task_faults.push(fault);
            }
            while let Ok(fault) = faults_rx.try_recv() {
                task_faults.push(fault);
            }
            if recorder_alive && records.as_ref().is_some_and(|tx| tx.receiver_count() == 0) {
                recorder_alive = false;
                task_faults.push(TaskFault {
                    task: "recorder",
                    message: "the record stream lost its reader".into(),
                });
            }
            for fault in task_faults {
                if fault.task == "mocap" {
                    mocap_alive = false;
                }
                if endpoints.status_lines {
                    eprintln!("{} task panicked: {}", fault.task, fault.message);
                }
                let reason = FailsafeReason::TaskPanicked {
                    task: fault.task.to_string(),
                    message: fault.message,
                };
                fault_events.extend(pilot.pilot.land_after_fault(now, reason, mocap_alive));
            }
            poses.clear();
            while let Ok(p) = mocap_rx.try_recv() {
                poses.push(p);
            }
            if let Some(p) = poses.last() {
                last_pose_s = Some(p.t_valid_s);
            }
            let console = link.console(&mut console_rx);
            let frame = TickFrame {
                now_s: now,
                poses: &poses,
                stats: link.stats(now, &stats_rx),
                console: &console,
                velocity_filter: None,
            };
            let presses = interrupts.presses();
            let airborne = pilot.pilot.phase().is_airborne();
            let input = frame.input(&mut summary, airborne, interrupts.request());
            let Some(mut out) = pilot.tick(&input, field.as_ref(), room.as_ref(), mocap_alive)
            else {
                if endpoints.status_lines {
                    eprintln!("control step panicked again: motors stopped");
                }
                break;
            };
            out.events.splice(0..0, fault_events);
            let TickPackets { setpoint, extra } = frame.packets(&out, rules);
            let sent = link.send_tick(now, setpoint.clone(), extra);
            // The tick's work ends with its packets handed to the link; the simulator's
            // truth and the bookkeeping below are not the ground station's control path.
            let timing = TickTiming {
                lateness_s,
                compute_s: compute_start.elapsed().as_secs_f64(),
                compute_cpu_s: cpu_start.zip(thread_cpu_time_s()).map(|(a, b)| b - a),
            };
            let truth = sitl.as_ref().map(|s| {
                let s = lock(s);
                (*s.truth(), s.crashed())
            });
            frame.conclude(
                &mut summary,
                &out,
                &setpoint,
                truth,
                Some(timing),
                room.as_ref(),
                records
                    .as_ref()
                    .map(|_| &mut emit as &mut dyn FnMut(Record)),
            );
            let stats = frame.stats;
            if endpoints.status_lines {
                for e in &out.events {
                    eprintln!("{e}");
                }
                if now - last_status_s >= STATUS_PERIOD_S {
                    last_status_s = now;
                    eprintln!(
                        "{}",
                        status_line(now, &out, last_pose_s.map(|t| now - t), &stats)
                    );
                }
            }
            if out.phase == FlightPhase::Done && done_at.is_none() {
                done_at = Some(now);
            }
            let aborted = presses >= 2;
            if aborted && endpoints.status_lines {
                eprintln!("second Ctrl-C: motors stopped");
            }
            if !sent
                || aborted
                || done_at.is_some_and(|d| now - d >= AFTER_DONE_S)
                || now > plan.max_duration_s
            {
                break;
            }
        }
        Ok::<(), FlyError>(())
    };
    if own_thread {
        on_deadline_thread(control, &realtime)?;
    } else {
        control.await?;
    }
    link.close(clock.now_s()).await?;
    if sitl.is_some() {
        // Let the world take in the last stop packets before it is read.
        tokio::time::sleep(Duration::from_secs_f64(SITL_SETTLE_S)).await;
    }
    let end = clock.now_s();
    let source = endpoints.mocap.map(|_| *lock(&vicon_stats));
    let final_stats = *stats_rx.borrow();
    let mut result = summary.finish(end, final_stats, source);
    if let Some(j) = result.jitter.as_mut() {
        j.realtime_priority = Some(if own_thread {
            realtime.load(std::sync::atomic::Ordering::Relaxed)
        } else {
            matches!(&pacer, Pacing::Thread(p) if p.realtime())
        });
    }
    if let Some(s) = sitl.as_ref() {
        let s = lock(s);
        result.crashed = Some(s.crashed());
        result.final_truth = Some(TruthSample::from_body(s.truth(), s.crashed()));
        result.final_motor_pwm = Some(s.firmware().motor_pwm);
    }
    drop(tasks);
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::session::test_setpoint as setpoint;

    /// A link that keeps what it was sent, failing on packets that start with `0xFF`.
    struct Kept(Arc<Mutex<Vec<Vec<u8>>>>);

    impl Link for Kept {
        fn send(&mut self, _now_s: f64, packet: &[u8]) -> Result<(), LinkError> {
            if packet.first() == Some(&0xFF) {
                return Err(LinkError::Io("refused".into()));
            }
            lock(&self.0).push(packet.to_vec());
            Ok(())
        }
        fn receive(&mut self, _now_s: f64) -> Result<Vec<Vec<u8>>, LinkError> {
            Ok(Vec::new())
        }
        fn stats(&self, _now_s: f64) -> LinkStats {
            LinkStats::default()
        }
    }

    /// A path over a [`Kept`] link whose task never takes anything (the test takes).
    fn path() -> (LinkPath, Arc<Mutex<Vec<Vec<u8>>>>, tokio::runtime::Runtime) {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("runtime");
        let sent = Arc::new(Mutex::new(Vec::new()));
        let link: SharedLink = Arc::new(Mutex::new(Box::new(Kept(sent.clone()))));
        let task = runtime.spawn(std::future::pending());
        (
            LinkPath::new(link, Arc::new(Uplink::new()), task),
            sent,
            runtime,
        )
    }

    #[test]
    fn a_tick_goes_straight_to_a_free_link_and_to_the_uplink_while_the_task_holds_it() {
        let (mut path, sent, _rt) = path();
        let param = vec![0x20, 1];
        assert!(path.send_tick(0.0, setpoint(1000), vec![param.clone()]));
        assert_eq!(*lock(&sent), vec![setpoint(1000), param.clone()]);
        assert!(path.uplink.is_empty(), "nothing handed over");

        // The task holds the link: the tick waits in the uplink.
        let link = path.link.clone();
        let held = lock(&link);
        assert!(path.send_tick(0.01, setpoint(2000), vec![param.clone()]));
        drop(held);
        assert_eq!(lock(&sent).len(), 2, "nothing sent past the task's hold");

        // The link is free again but the task has not taken the last tick: this one
        // queues behind it instead of overtaking it.
        assert!(path.send_tick(0.02, setpoint(3000), Vec::new()));
        assert_eq!(lock(&sent).len(), 2);
        assert_eq!(path.uplink.take(), vec![param, setpoint(3000)]);
    }

    #[test]
    fn a_packet_the_link_refuses_ends_the_flight_at_the_next_check_as_the_tasks_would() {
        let (mut path, _sent, rt) = path();
        assert!(path.send_tick(0.0, setpoint(1000), vec![vec![0xFF]]));
        let checked = rt.block_on(path.check());
        assert!(
            matches!(checked, Err(FlyError::Link(LinkError::Io(ref m))) if m == "refused"),
            "{checked:?}"
        );
        assert!(
            matches!(rt.block_on(path.check()), Ok(None)),
            "reported once"
        );
    }
}
