//! The paced tokio daemon: mocap task, 100 Hz control loop, link task, record stream,
//! Ctrl-C handling and live status lines. Thin task adapters around the synchronous
//! [`Pilot`], [`Link`] and [`ViconSource`].

use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, mpsc, watch};
use tokio::task::JoinHandle;
use tokio::time::MissedTickBehavior;

use super::record::{tick_records, Record, TruthSample};
use super::summary::SummaryBuilder;
use super::{poses_from_sim, FlightPlan, FlightSummary, FlyError};
use crate::control::{FlightPhase, Pilot, TickInput, TickOutput};
use crate::field::NavigationField;
use crate::link::crtp::{ExtPose, Setpoint};
use crate::link::params::{push_params, PushTiming};
use crate::link::sitl::SitlLink;
use crate::link::udp::UdpLink;
use crate::link::{Link, LinkError, LinkStats, LinkUri};
use crate::mocap::{MocapError, MocapPose, MocapStats, ViconSource};
use crate::scene::ClearanceMap;
use crate::sim::Sitl;

/// Period at which the paced SITL is advanced, s.
const SIM_PERIOD_S: f64 = 0.001;
/// Period at which the link task polls for downlink packets, s.
const LINK_POLL_PERIOD_S: f64 = 0.005;
/// Period of the status lines on stderr, s.
const STATUS_PERIOD_S: f64 = 1.0;
/// Keep ticking this long after the flight is done, s.
const AFTER_DONE_S: f64 = 0.3;
/// Stop packets sent when the daemon exits.
const FINAL_STOP_PACKETS: usize = 5;
/// Capacity of the channel from the mocap task.
const MOCAP_CHANNEL: usize = 1024;
/// How long to wait for the UDP peer's probe answer, s.
const UDP_PROBE_TIMEOUT_S: f64 = 5.0;

/// Where a paced flight's link and mocap are.
#[derive(Debug, Clone)]
pub struct Endpoints {
    /// The link (`sitl`, `udp://…`, `radio://…`).
    pub link: LinkUri,
    /// Vicon UDP bind address; `None` = the in-process SITL's mocap (SITL link only).
    pub mocap: Option<SocketAddr>,
    /// Accept Vicon datagrams only from this address.
    pub mocap_sender: Option<IpAddr>,
    /// Print ≈1 Hz status lines on stderr.
    pub status_lines: bool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The flight clock: seconds since the daemon started.
#[derive(Debug, Clone, Copy)]
struct Clock(Instant);

impl Clock {
    fn now_s(self) -> f64 {
        self.0.elapsed().as_secs_f64()
    }
}

/// Aborts the tasks it holds when dropped.
struct Tasks(Vec<JoinHandle<()>>);

impl Drop for Tasks {
    fn drop(&mut self) {
        for t in &self.0 {
            t.abort();
        }
    }
}

fn spawn_sim(
    sitl: Arc<Mutex<Sitl>>,
    clock: Clock,
    object: String,
    tx: mpsc::Sender<MocapPose>,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs_f64(SIM_PERIOD_S));
        tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
        loop {
            tick.tick().await;
            let frames = {
                let mut s = lock(&sitl);
                s.advance_to(clock.now_s());
                s.poll_mocap()
            };
            for pose in poses_from_sim(&frames, &object) {
                if tx.send(pose).await.is_err() {
                    return;
                }
            }
        }
    })
}

async fn spawn_vicon(
    bind: SocketAddr,
    source: ViconSource,
    clock: Clock,
    stats: Arc<Mutex<MocapStats>>,
    tx: mpsc::Sender<MocapPose>,
) -> Result<JoinHandle<()>, MocapError> {
    let socket = tokio::net::UdpSocket::bind(bind)
        .await
        .map_err(|source| MocapError::Socket {
            addr: bind.to_string(),
            source,
        })?;
    Ok(tokio::spawn(async move {
        let mut source = source;
        let mut buf = vec![0u8; 2048];
        while let Ok((n, from)) = socket.recv_from(&mut buf).await {
            let pose = source.accept(&buf[..n], from.ip(), clock.now_s());
            *lock(&stats) = source.stats();
            if let Some(pose) = pose {
                if tx.send(pose).await.is_err() {
                    return;
                }
            }
        }
    }))
}

fn spawn_link(
    mut link: Box<dyn Link>,
    clock: Clock,
    mut packets: mpsc::UnboundedReceiver<Vec<u8>>,
    stats: watch::Sender<LinkStats>,
) -> JoinHandle<Result<(), LinkError>> {
    tokio::spawn(async move {
        let mut poll = tokio::time::interval(Duration::from_secs_f64(LINK_POLL_PERIOD_S));
        poll.set_missed_tick_behavior(MissedTickBehavior::Skip);
        loop {
            tokio::select! {
                packet = packets.recv() => match packet {
                    Some(bytes) => link.send(clock.now_s(), &bytes)?,
                    None => return Ok(()),
                },
                _ = poll.tick() => {
                    let now = clock.now_s();
                    link.receive(now)?;
                    let _ = stats.send(link.stats(now));
                }
            }
        }
    })
}

/// Opens the link `uri` (pushing the plan's parameters where the link supports them).
async fn open_link(
    plan: &FlightPlan,
    uri: &LinkUri,
    sitl: Option<&Arc<Mutex<Sitl>>>,
) -> Result<Box<dyn Link>, FlyError> {
    let mut link: Box<dyn Link> = match (uri, sitl) {
        (LinkUri::Sitl, Some(sitl)) => Box::new(SitlLink::new(sitl.clone())),
        (LinkUri::Sitl, None) => {
            return Err(FlyError::Other("the SITL link needs the SITL".into()))
        }
        (LinkUri::Udp(addr), _) => {
            let addr = *addr;
            let link = tokio::task::spawn_blocking(move || {
                let mut link = UdpLink::connect(addr)?;
                link.probe(UDP_PROBE_TIMEOUT_S)?;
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
            push_params(link.as_mut(), &params, &mut wait, PushTiming::default()).map(|_| link)
        })
        .await
        .map_err(|e| FlyError::Other(e.to_string()))??;
    }
    Ok(link)
}

fn status_line(t: f64, out: &TickOutput, mocap_age_s: Option<f64>, link: &LinkStats) -> String {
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
    let mut pilot = Pilot::new(plan.control.clone(), plan.mission)?;
    let clock = Clock(Instant::now());
    let (mocap_tx, mut mocap_rx) = mpsc::channel::<MocapPose>(MOCAP_CHANNEL);
    let mut tasks = Tasks(Vec::new());
    let uses_sitl = endpoints.link == LinkUri::Sitl;
    let sitl = uses_sitl.then(|| Arc::new(Mutex::new(Sitl::new(plan.sim.clone()))));
    let vicon_stats = Arc::new(Mutex::new(MocapStats::default()));
    match (endpoints.mocap, sitl.as_ref()) {
        (Some(bind), _) => {
            let source = ViconSource::new(&plan.mocap_object, endpoints.mocap_sender);
            let task =
                spawn_vicon(bind, source, clock, vicon_stats.clone(), mocap_tx.clone()).await?;
            tasks.0.push(task);
            if let Some(sitl) = sitl.as_ref() {
                // The SITL must still run in time; its own mocap goes nowhere.
                let (tx, mut rx) = mpsc::channel(MOCAP_CHANNEL);
                tasks.0.push(spawn_sim(
                    sitl.clone(),
                    clock,
                    plan.mocap_object.clone(),
                    tx,
                ));
                tasks.0.push(tokio::spawn(
                    async move { while rx.recv().await.is_some() {} },
                ));
            }
        }
        (None, Some(sitl)) => {
            tasks.0.push(spawn_sim(
                sitl.clone(),
                clock,
                plan.mocap_object.clone(),
                mocap_tx.clone(),
            ));
        }
        (None, None) => {
            return Err(FlyError::Other(
                "a UDP or radio link needs a mocap source (--mocap vicon://HOST:PORT)".into(),
            ));
        }
    }
    drop(mocap_tx);
    let link = open_link(&plan, &endpoints.link, sitl.as_ref()).await?;
    let forwards_ext_pose = link.forwards_ext_pose();
    let (link_tx, link_rx) = mpsc::unbounded_channel::<Vec<u8>>();
    let (stats_tx, stats_rx) = watch::channel(LinkStats::default());
    let link_task = spawn_link(link, clock, link_rx, stats_tx);
    let interrupts = Arc::new(AtomicU32::new(0));
    {
        let interrupts = interrupts.clone();
        tasks.0.push(tokio::spawn(async move {
            while tokio::signal::ctrl_c().await.is_ok() {
                interrupts.fetch_add(1, Ordering::SeqCst);
            }
        }));
    }
    let emit = |r: Record| {
        if let Some(tx) = records.as_ref() {
            // No subscriber is not an error.
            let _ = tx.send(r);
        }
    };
    let mut summary = SummaryBuilder::new(plan.mission.goal, plan.mission.mode);
    let period = Duration::from_secs_f64(1.0 / plan.control.phases.control_rate_hz);
    let mut interval = tokio::time::interval(period);
    interval.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let mut last_status_s = f64::NEG_INFINITY;
    let mut last_pose_s: Option<f64> = None;
    let mut done_at: Option<f64> = None;
    let mut poses = Vec::new();
    loop {
        let scheduled = interval.tick().await;
        let lateness_s = Instant::now()
            .saturating_duration_since(scheduled.into_std())
            .as_secs_f64();
        let compute_start = Instant::now();
        let now = clock.now_s();
        poses.clear();
        while let Ok(p) = mocap_rx.try_recv() {
            poses.push(p);
        }
        summary.poses_received(now, poses.len(), pilot.phase().is_airborne());
        if let Some(p) = poses.last() {
            last_pose_s = Some(p.t_valid_s);
        }
        let stats = *stats_rx.borrow();
        let presses = interrupts.load(Ordering::SeqCst);
        let input = TickInput {
            now_s: now,
            poses: &poses,
            battery_v: stats.battery_v,
            link_silent_s: stats.silent_s,
            stop_requested: presses >= 1,
        };
        let out = pilot.tick(&input, field.as_ref(), room.as_ref());
        let bytes = out.setpoint.encode().to_bytes();
        let sent = link_tx.send(bytes.clone()).is_ok();
        if forwards_ext_pose {
            if let Some(p) = poses.last() {
                let ext = ExtPose {
                    pos_in_world_m: p.position_m.map(|v| v as f32),
                    quat_xyzw: p.quat_xyzw.map(|v| v as f32),
                };
                let _ = link_tx.send(ext.encode().to_bytes());
            }
        }
        let truth = sitl.as_ref().map(|s| {
            let s = lock(s);
            (*s.truth(), s.crashed())
        });
        summary.tick(
            &out,
            truth.map(|(b, c)| (b.position_m.into(), c)),
            room.as_ref(),
        );
        let compute_s = compute_start.elapsed().as_secs_f64();
        summary.timing(lateness_s, compute_s);
        if records.is_some() {
            for p in &poses {
                emit(Record::MocapRaw { t_s: now, pose: *p });
            }
            for r in tick_records(now, &out, &bytes) {
                emit(r);
            }
            if let Some((b, c)) = truth {
                emit(Record::Truth {
                    t_s: now,
                    truth: TruthSample::from_body(&b, c),
                });
            }
            if let Some(v) = stats.battery_v {
                emit(Record::Battery {
                    t_s: now,
                    voltage_v: v,
                });
            }
            emit(Record::Link { t_s: now, stats });
            emit(Record::Tick {
                t_s: now,
                phase: out.phase,
                jitter_s: Some(lateness_s),
                compute_s,
            });
        }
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
    for _ in 0..FINAL_STOP_PACKETS {
        let _ = link_tx.send(Setpoint::Stop.encode().to_bytes());
    }
    drop(link_tx);
    match link_task.await {
        Ok(result) => result?,
        Err(e) => return Err(FlyError::Other(format!("link task: {e}"))),
    }
    let end = clock.now_s();
    let source = endpoints.mocap.map(|_| *lock(&vicon_stats));
    let final_stats = *stats_rx.borrow();
    let mut result = summary.finish(end, final_stats, source);
    if let Some(s) = sitl.as_ref() {
        result.crashed = Some(lock(s).crashed());
    }
    drop(tasks);
    Ok(result)
}
