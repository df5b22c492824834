//! The paced swarm daemon: several drones, each on a link of its own (CRTP over UDP, a
//! Crazyradio), tracked by one mocap stream that carries every object, flown by one
//! control loop in real time.
//!
//! The single-drone daemon's parts, one set per drone: the link and its task
//! ([`super::paced`]'s link path: latest-only uplink slots, stats, console, the final
//! stop packets), the guarded pilot (a panicking control step lands that drone) and the
//! summary. One mocap socket feeds every drone's [`MocapSource`] (each picks its own
//! object, so a Vicon Tracker frame that carries several objects, or several senders on
//! one port, serve them all). Every control period the loop ticks each drone in file
//! order: its poses, its neighbours' estimates (taken at the tick's time, before any
//! drone ticks) through the [`SeparationFilter`], its pilot, its packets handed to its
//! link. A drone whose link closes for good is left to its firmware's failsafes and the
//! others fly on; Ctrl-C lands every drone, a second one stops every motor. The loop runs
//! on its own thread (at a real-time priority where granted), as the single daemon's.
//! Without a simulator there is no truth: the least separation is taken from the
//! drones' estimates. The stream is Vicon Tracker's (objects by name) or Motive's NatNet
//! (rigid bodies by streaming id, found by name in the server's model definitions).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;

use super::paced::{
    lock, on_deadline_thread, open_link, spawn_ctrl_c, status_line, Clock, GuardedPilot, LinkPath,
    MocapReceiver, SharedLink, Tasks, MOCAP_CHANNEL, STATUS_PERIOD_S,
};
use super::pacer::{thread_cpu_time_s, Deadlines};
use super::summary::SummaryBuilder;
use super::swarm::{least_distance_m, tick_broadcasts, FleetView};
use super::tick::{rehearse, TickFrame, TickTiming};
use super::{
    DroneSummary, FlyError, Interrupts, PacketRules, Record, SwarmPlan, SwarmSummary, TickPackets,
    AFTER_DONE_S,
};
use crate::bus::{PeerDrone, Station, StationTick};
use crate::control::OperatorRequest;
use crate::control::{FailsafeReason, FlightPhase, Pilot};
use crate::field::NavigationField;
use crate::link::{LinkStats, LinkUri, RadioEndpoint};
use crate::mocap::{MocapError, MocapPose, MocapSource, MocapStats, MocapUri, SenderFilter};
use crate::scene::ClearanceMap;
use crate::swarm::{neighbours_of, PoseDelivery};

/// The time left before a deadline under which no more drones are rehearsed
/// ([`rehearse`]): a rehearsal takes 5–20 µs when cold.
const WARM_MARGIN: Duration = Duration::from_micros(100);
/// The warm-up's lead before each deadline, per drone ([`Deadlines::with_lead`]).
const WARM_PER_DRONE: Duration = Duration::from_micros(60);

/// The drones that hear one broadcast, by channel: the Crazyradio links of `links` on
/// one dongle and one channel and rate (`radio://N/CH/RATE/…`), or on one emulated
/// dongle (`radio+udp://…?dongle=N`); a `radio+udp://` link without `dongle=` hears only
/// its own; a link of another kind hears none.
fn broadcast_channels(links: &[LinkUri]) -> Vec<Vec<usize>> {
    /// Where a broadcast is heard.
    #[derive(PartialEq)]
    enum Heard {
        /// Dongle `N` on one channel and rate.
        Radio(usize, u8, u8),
        /// Emulated dongle `N`.
        Emulated(usize),
        /// Drone `i`'s own emulated dongle.
        Own(usize),
    }
    let mut groups: Vec<(Heard, Vec<usize>)> = Vec::new();
    for (i, uri) in links.iter().enumerate() {
        let LinkUri::Radio(text) = uri else { continue };
        let key = match RadioEndpoint::parse(text) {
            Ok(RadioEndpoint::Dongle(t)) => Heard::Radio(t.dongle, t.channel, t.datarate),
            Ok(RadioEndpoint::Udp {
                dongle: Some(n), ..
            }) => Heard::Emulated(n),
            Ok(RadioEndpoint::Udp { dongle: None, .. }) => Heard::Own(i),
            Err(_) => continue,
        };
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, members)) => members.push(i),
            None => groups.push((key, vec![i])),
        }
    }
    groups.into_iter().map(|(_, members)| members).collect()
}

/// Where a paced swarm's links and mocap are.
#[derive(Debug, Clone)]
pub struct SwarmEndpoints {
    /// Each drone's link, in the plan's order (`udp://…`, `radio://…`,
    /// `radio+udp://…`; not the in-process SITL).
    pub links: Vec<LinkUri>,
    /// The one mocap stream every drone's object is in: Vicon Tracker's (each drone's
    /// object by its `mocap_object` name) or Motive's NatNet stream (each drone's rigid
    /// body by `natnet_ids`).
    pub mocap: MocapUri,
    /// With a NatNet stream, each drone's rigid-body streaming id, in the plan's order
    /// (`resolve_rigid_body_name` finds them by name); unused for Vicon.
    pub natnet_ids: Vec<i32>,
    /// Accept mocap datagrams only from this sender.
    pub mocap_sender: Option<SenderFilter>,
    /// Print ≈1 Hz status lines on stderr, one per drone.
    pub status_lines: bool,
    /// Ctrl-C presses: the daemon's signal handler presses these; so may a test.
    pub interrupts: Interrupts,
}

/// Sees every record with the index of the drone it is about (from the control thread).
pub type SwarmRecords = Box<dyn FnMut(usize, Record) + Send>;

/// One drone's part of the loop.
struct PacedDrone {
    name: String,
    pilot: GuardedPilot,
    link: LinkPath,
    rules: PacketRules,
    stats_rx: watch::Receiver<LinkStats>,
    console_rx: mpsc::UnboundedReceiver<String>,
    summary: SummaryBuilder,
    /// Its poses of this tick.
    poses: Vec<MocapPose>,
    done_at: Option<f64>,
    /// Why it is no longer ticked (its link closed for good, its pilot panicked twice).
    retired: Option<String>,
}

impl PacedDrone {
    fn finished(&self, now_s: f64) -> bool {
        self.retired.is_some() || self.done_at.is_some_and(|d| now_s - d >= AFTER_DONE_S)
    }
}

/// The mocap task: every datagram to every drone's source; `(drone, pose)` out.
async fn spawn_swarm_mocap(
    uri: &MocapUri,
    mut sources: Vec<MocapSource>,
    clock: Clock,
    stats: Arc<Mutex<Vec<MocapStats>>>,
    tx: mpsc::Sender<(usize, MocapPose)>,
) -> Result<JoinHandle<()>, MocapError> {
    let mut socket = MocapReceiver::open(uri)?;
    Ok(tokio::spawn(async move {
        let mut buf = vec![0u8; crate::mocap::MAX_DATAGRAM];
        while let Ok((n, from)) = socket.recv(&mut buf).await {
            let now = clock.now_s();
            let mut out = Vec::new();
            for (i, source) in sources.iter_mut().enumerate() {
                out.extend(source.accept_from(&buf[..n], from, now).map(|p| (i, p)));
            }
            for (slot, source) in lock(&stats).iter_mut().zip(&sources) {
                *slot = source.stats();
            }
            for item in out {
                if tx.send(item).await.is_err() {
                    return;
                }
            }
        }
    }))
}

/// This station's end of a mission shared in real time: the bus, and which stations
/// have gone quiet (said once each when they do, and when they are heard again).
struct SharedMission {
    station: Station,
    quiet: Vec<String>,
    failed: bool,
}

impl SharedMission {
    fn new(station: Station) -> Self {
        Self {
            station,
            quiet: Vec::new(),
            failed: false,
        }
    }

    /// Publishes this station's `tick` and adds every other station's newest to
    /// `fleet`, aged ([`FleetView::add_aged`]); a station not heard yet is not added (its
    /// drones are unknown). A failing bus is said once; the
    /// flight goes on with the other stations' drones as last seen, then as obstacles.
    fn share(&mut self, tick: StationTick, fleet: &mut FleetView, say: bool) {
        if let Err(e) = self.station.publish(tick) {
            if !self.failed && say {
                eprintln!("{e}: the other stations no longer hear this one");
            }
            self.failed = true;
        }
        let heard = match self.station.poll() {
            Ok(views) => views,
            Err(e) => {
                if say {
                    eprintln!("{e}");
                }
                return;
            }
        };
        for view in &heard {
            let known_quiet = self.quiet.iter().any(|q| q == view.station);
            if view.stale != known_quiet && say {
                eprintln!(
                    "station {}: {}",
                    view.station,
                    if view.stale {
                        "no word for a while: its drones are kept as obstacles where last seen"
                    } else {
                        "heard again"
                    }
                );
            }
            fleet.add_aged(view.tick, view.age_s, view.stale);
        }
        self.quiet = heard
            .iter()
            .filter(|v| v.stale)
            .map(|v| v.station.to_string())
            .collect();
    }
}

/// Opens drone `i`'s link (pushing its parameters) and starts its link task.
async fn open_drone(
    plan: &SwarmPlan,
    i: usize,
    uri: &LinkUri,
    clock: Clock,
    tasks: &mut Tasks,
) -> Result<PacedDrone, FlyError> {
    let d = &plan.drones[i];
    if uri.is_sitl() {
        return Err(FlyError::Other(format!(
            "drone {}: the paced swarm flies real links (udp://, radio://); the in-process SITL swarm is lock-step (--fast)",
            d.name
        )));
    }
    let link: SharedLink =
        Arc::new(Mutex::new(open_link(&d.plan, uri, None).await.map_err(
            |e| FlyError::Other(format!("drone {}: {e}", d.name)),
        )?));
    let mut rules = PacketRules::new(&**lock(&link), &d.plan.control.failsafe);
    if plan.radio.poses == PoseDelivery::PackedBroadcast {
        // Its pose goes out in the swarm's packed broadcasts instead.
        rules.forwards_ext_pose = false;
    }
    let (link, stats_rx, console_rx) = LinkPath::start(link, clock, None, tasks);
    Ok(PacedDrone {
        name: d.name.clone(),
        pilot: GuardedPilot {
            pilot: Pilot::new(d.plan.control.clone(), d.plan.mission)?,
            control_panics: 0,
        },
        link,
        rules,
        stats_rx,
        console_rx,
        summary: SummaryBuilder::new(d.plan.mission.goal, d.plan.mission.mode),
        poses: Vec::new(),
        done_at: None,
        retired: None,
    })
}

/// Flies `plan` paced in real time over `endpoints`, drone `i` on `fields[i]`, all in
/// `room`; `records` sees every drone's records.
#[allow(clippy::too_many_lines)] // the loop body is the daemon's whole schedule
pub async fn fly_swarm(
    plan: SwarmPlan,
    endpoints: SwarmEndpoints,
    fields: Vec<Arc<dyn NavigationField>>,
    room: Arc<dyn ClearanceMap>,
    mut records: Option<SwarmRecords>,
    mut bus: Option<Station>,
) -> Result<SwarmSummary, FlyError> {
    let n = plan.drones.len();
    if let Some(b) = bus.as_mut() {
        // The stations meet before anything starts here (this thread waits for them):
        // in real time each drone takes off once its own link is up, so their flight
        // clocks need not agree.
        b.join(0.0).map_err(|e| FlyError::Other(e.to_string()))?;
    }
    if fields.len() != n || endpoints.links.len() != n {
        return Err(FlyError::Other(format!(
            "swarm: {n} drones but {} fields and {} links",
            fields.len(),
            endpoints.links.len()
        )));
    }
    if matches!(endpoints.mocap, MocapUri::NatNet(_)) && endpoints.natnet_ids.len() != n {
        return Err(FlyError::Other(format!(
            "swarm: {n} drones but {} NatNet rigid-body ids",
            endpoints.natnet_ids.len()
        )));
    }
    let clock = Clock(std::time::Instant::now());
    let mut tasks = Tasks(Vec::new());
    let sources: Vec<MocapSource> = plan
        .drones
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let m = d.plan.control.mocap;
            match &endpoints.mocap {
                MocapUri::Vicon(_) => {
                    MocapSource::with_sender_filter(&d.plan.mocap_object, endpoints.mocap_sender)
                        .with_euler(m.euler)
                }
                MocapUri::NatNet(stream) => {
                    let body = crate::mocap::NatNetUri {
                        rigid_body_id: endpoints.natnet_ids[i],
                        ..stream.clone()
                    };
                    MocapSource::natnet(&body, m.natnet_up_axis, endpoints.mocap_sender)
                }
            }
            .with_stamps(m.stamps, m.fit_window_frames)
        })
        .collect();
    let mocap_stats = Arc::new(Mutex::new(vec![MocapStats::default(); n]));
    let (mocap_tx, mut mocap_rx) = mpsc::channel(MOCAP_CHANNEL * n.max(1));
    let mocap = spawn_swarm_mocap(
        &endpoints.mocap,
        sources,
        clock,
        mocap_stats.clone(),
        mocap_tx,
    )
    .await?;
    tasks.push(&mocap);
    let channels = broadcast_channels(&endpoints.links);
    let mut drones = Vec::with_capacity(n);
    for (i, uri) in endpoints.links.iter().enumerate() {
        drones.push(open_drone(&plan, i, uri, clock, &mut tasks).await?);
    }
    let interrupts = endpoints.interrupts.clone();
    tasks.push(&spawn_ctrl_c(interrupts.clone()));
    let rate_hz = plan
        .drones
        .first()
        .map_or(100.0, |d| d.plan.control.phases.control_rate_hz);
    // Room before each deadline to rehearse every drone (cold, one takes 5–20 µs; a
    // 16-drone tick back to back 250 µs, after 10 ms of sleep 490 µs at p50:
    // `cargo bench --profile dev --bench swarm`).
    let mut deadlines = Deadlines::with_lead(
        Duration::from_secs_f64(1.0 / rate_hz),
        WARM_PER_DRONE * u32::try_from(n).unwrap_or(u32::MAX),
    );
    let realtime = std::sync::atomic::AtomicBool::new(false);
    let mut min_separation_m = f64::INFINITY;
    let mut last_status_s = f64::NEG_INFINITY;
    let mut k: u64 = 0;
    let mut bus = bus.map(SharedMission::new);
    let control = async {
        loop {
            let scheduled = deadlines.wait_warming(|due| {
                let at_s = clock.at_s(due);
                let operator = interrupts.request();
                for (i, d) in drones.iter().enumerate() {
                    // Rehearsals that would run into the tick are skipped.
                    let left = due.saturating_duration_since(std::time::Instant::now());
                    if left < WARM_MARGIN {
                        break;
                    }
                    if d.retired.is_none() {
                        let stats = *d.stats_rx.borrow();
                        let map = (fields[i].as_ref(), room.as_ref());
                        rehearse(&d.pilot.pilot, at_s, stats, operator, map, d.rules);
                    }
                }
            });
            let now = clock.now_s();
            let lateness_s = std::time::Instant::now()
                .saturating_duration_since(scheduled.due)
                .as_secs_f64();
            for d in &mut drones {
                d.poses.clear();
            }
            while let Ok((i, pose)) = mocap_rx.try_recv() {
                drones[i].poses.push(pose);
            }
            let own_operator = interrupts.request();
            let mine: Vec<PeerDrone> = drones
                .iter()
                .zip(&plan.drones)
                .map(|(d, spec)| PeerDrone {
                    index: spec.index as u32,
                    state: super::swarm::drone_state(&d.pilot.pilot, now),
                    truth_m: None,
                    finished: d.finished(now),
                })
                .collect();
            let mut fleet = FleetView::of_station(plan.file_drones, &mine, own_operator);
            if let Some(b) = bus.as_mut() {
                let tick = StationTick {
                    station: b.station.name().to_string(),
                    tick: k,
                    operator: own_operator,
                    drones: mine,
                };
                b.share(tick, &mut fleet, endpoints.status_lines);
            }
            k += 1;
            min_separation_m = min_separation_m.min(least_distance_m(&fleet.positions));
            let operator = fleet.operator;
            for group in &channels {
                let batch = tick_broadcasts(&plan, operator, group.iter().copied(), |i| {
                    drones[i].poses.last()
                });
                // Any live link of the channel puts them on the air for all of it.
                let poster = group.iter().find(|&&i| drones[i].retired.is_none());
                if let (false, Some(&i)) = (batch.is_empty(), poster) {
                    lock(&drones[i].link.link).broadcast(batch);
                }
            }
            for (i, d) in drones.iter_mut().enumerate() {
                if d.retired.is_some() {
                    continue;
                }
                let started = std::time::Instant::now();
                let cpu_start = thread_cpu_time_s();
                let mut fault_events = Vec::new();
                match d.link.check().await {
                    Ok(None) => {}
                    Ok(Some(fault)) => {
                        let reason = FailsafeReason::TaskPanicked {
                            task: fault.task.to_string(),
                            message: fault.message,
                        };
                        fault_events.extend(d.pilot.pilot.land_after_fault(now, reason, true));
                    }
                    Err(e) => {
                        if endpoints.status_lines {
                            eprintln!(
                                "{}: link closed: {e}; its firmware's failsafes take over",
                                d.name
                            );
                        }
                        d.retired = Some(format!("link lost: {e}"));
                        continue;
                    }
                }
                let me = plan.drones[i].index;
                let neighbours = neighbours_of(&fleet.states, me, plan.separation.vertical_band_m);
                let filter = plan.separation_filter(i, &neighbours, room.as_ref());
                let console = d.link.console(&mut d.console_rx);
                let frame = TickFrame {
                    now_s: now,
                    poses: &d.poses,
                    stats: d.link.stats(now, &d.stats_rx),
                    console: &console,
                    velocity_filter: Some(&filter),
                };
                let airborne = d.pilot.pilot.phase().is_airborne();
                let input = frame.input(&mut d.summary, airborne, operator);
                let Some(mut out) = d
                    .pilot
                    .tick(&input, fields[i].as_ref(), room.as_ref(), true)
                else {
                    if endpoints.status_lines {
                        eprintln!("{}: control step panicked again: motors stopped", d.name);
                    }
                    d.link.send_tick(
                        now,
                        crate::link::crtp::Setpoint::Stop.encode().to_bytes(),
                        Vec::new(),
                    );
                    d.retired = Some("control step panicked twice: motors stopped".into());
                    continue;
                };
                out.events.splice(0..0, fault_events);
                let TickPackets { setpoint, extra } = frame.packets(&out, d.rules);
                let sent = d.link.send_tick(now, setpoint.clone(), extra);
                let timing = TickTiming {
                    lateness_s,
                    compute_s: started.elapsed().as_secs_f64(),
                    compute_cpu_s: cpu_start.zip(thread_cpu_time_s()).map(|(a, b)| b - a),
                };
                let mut emit = records.as_mut().map(|f| move |r: Record| f(i, r));
                frame.conclude(
                    &mut d.summary,
                    &out,
                    &setpoint,
                    None,
                    Some(timing),
                    room.as_ref(),
                    emit.as_mut().map(|f| f as &mut dyn FnMut(Record)),
                );
                if endpoints.status_lines {
                    for e in &out.events {
                        eprintln!("{}: {e}", d.name);
                    }
                    if now - last_status_s >= STATUS_PERIOD_S {
                        let age = d.poses.last().map(|p| now - p.t_valid_s);
                        eprintln!(
                            "{:<8} {}",
                            d.name,
                            status_line(now, &out, age, &frame.stats)
                        );
                    }
                }
                if out.phase == FlightPhase::Done && d.done_at.is_none() {
                    d.done_at = Some(now);
                }
                if !sent {
                    d.retired = Some("link lost: the link closed for good".into());
                }
            }
            if now - last_status_s >= STATUS_PERIOD_S {
                last_status_s = now;
            }
            let aborted = operator == OperatorRequest::StopMotors;
            if aborted || drones.iter().all(|d| d.finished(now)) || now > plan.max_duration_s {
                break;
            }
        }
        Ok::<(), FlyError>(())
    };
    on_deadline_thread(control, &realtime)?;
    let end = clock.now_s();
    let stats = lock(&mocap_stats).clone();
    let mut summaries = Vec::with_capacity(n);
    for (d, source) in drones.into_iter().zip(stats) {
        let final_stats = *d.stats_rx.borrow();
        d.link.close(end).await?;
        let mut flight = d.summary.finish(end, final_stats, Some(source));
        if let Some(j) = flight.jitter.as_mut() {
            j.realtime_priority = Some(realtime.load(std::sync::atomic::Ordering::Relaxed));
        }
        if let Some(reason) = d.retired {
            flight.failsafes.push(reason);
        }
        summaries.push(DroneSummary::of(d.name, flight));
    }
    drop(tasks);
    Ok(SwarmSummary {
        reached_goal: summaries.iter().all(|d| d.reached_goal),
        drones: summaries,
        min_separation_m,
        separation_from_truth: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_broadcast_is_heard_by_the_drones_of_one_dongle_and_channel() {
        let links: Vec<LinkUri> = [
            "radio://0/80/2M/E7E7E7E701",
            "radio://0/80/2M/E7E7E7E702",
            "radio://0/90/2M/E7E7E7E703",
            "radio://1/80/2M/E7E7E7E704",
            "udp://127.0.0.1:19850",
            "radio+udp://127.0.0.1:19851?dongle=0",
            "radio+udp://127.0.0.1:19852?dongle=0",
            "radio+udp://127.0.0.1:19853",
        ]
        .iter()
        .map(|u| u.parse().expect("uri"))
        .collect();
        assert_eq!(
            broadcast_channels(&links),
            vec![vec![0, 1], vec![2], vec![3], vec![5, 6], vec![7]]
        );
    }
}
