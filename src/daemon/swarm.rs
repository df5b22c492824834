//! The lock-step swarm runner: several drones in one room, each its own
//! [`LockstepDrone`] (pilot, simulated Crazyflie and link, summary) on one simulated
//! clock, ticked one after the other every control period.
//!
//! The SITL simulates every drone (one `Sitl` each, with its own radio, fault seed and
//! mocap object); their mocap frames are merged into one stream per tick, in delivery
//! order, as one Vicon Tracker frame carries every object, and each drone's pilot picks
//! its own object by name. Before a drone's tick the others' estimates (taken at the
//! tick's time, before any drone ticks) become its neighbours, and its reactive reference
//! goes through a [`SeparationFilter`]. Every drone keeps its own failsafes: one whose
//! mocap fails lands alone while the others go on. The run ends when every drone is done
//! (or at the time limit) with a [`SwarmSummary`].

use serde::Serialize;

use super::lockstep::LockstepDrone;
use super::{FlightPlan, FlightSummary, FlyError, Interrupts, JitterSummary, Record};
use crate::bus::{PeerDrone, Station, StationTick};
use crate::control::{ControlConfig, FlightPhase, Mission, OperatorRequest, Pilot, ReferenceMode};
use crate::field::NavigationField;
use crate::link::crtp;
use crate::link::params::ParamSetting;
use crate::link::LinkStats;
use crate::mocap::MocapPose;
use crate::scene::{ClearanceMap, Scene};
use crate::sim::{MocapFrame, Sitl};
use crate::swarm::{
    neighbours_of, DroneState, Neighbour, PoseDelivery, RadioConfig, SeparationConfig,
    SeparationFilter, Swarm,
};

/// One drone of a swarm flight.
#[derive(Debug, Clone)]
pub struct SwarmDrone {
    /// Its name (the swarm file's).
    pub name: String,
    /// Its place in the swarm file (the mission bus names drones by it).
    pub index: usize,
    /// The id it takes its pose by from packed broadcasts (its radio address's low byte;
    /// the simulator's address ends in it).
    pub radio_id: u8,
    /// Its flight: mission, control, simulator, mocap object.
    pub plan: FlightPlan,
}

/// Everything a swarm flight needs besides the fields and the room.
#[derive(Debug, Clone)]
pub struct SwarmPlan {
    /// The drones, in file order.
    pub drones: Vec<SwarmDrone>,
    /// The separation layer.
    pub separation: SeparationConfig,
    /// Clearance to the true walls the separation layer keeps (the planner's
    /// inflation, robot radius + margin), m.
    pub wall_clearance_m: f64,
    /// Give up after this long on the flight clock, s.
    pub max_duration_s: f64,
    /// How poses reach the drones, and the broadcast emergency stop.
    pub radio: RadioConfig,
    /// Drones in the swarm file: [`SwarmPlan::drones`] are all of them, or, for one
    /// station of a mission shared over the mission bus, its own.
    pub file_drones: usize,
}

impl SwarmPlan {
    /// The plan of `swarm` in `scene`: each drone in reactive mode (the separation layer
    /// filters the reactive reference; a precomputed trajectory could not yield) with
    /// `control` and `params`, its simulator seeded `seed + index`, on the floor at its
    /// start, tracked by its mocap object.
    pub fn new(
        scene: &Scene,
        swarm: &Swarm,
        control: &ControlConfig,
        params: &[ParamSetting],
        seed: u64,
    ) -> Self {
        let drones = swarm
            .drones
            .iter()
            .zip(0u64..)
            .map(|(d, i)| {
                let radio_id = d.packed_id(i as usize);
                let mission = Mission {
                    goal: d.goal(scene),
                    height_m: d.height_m(scene),
                    max_speed_m_s: d.max_speed_m_s(scene),
                    robot_radius_m: scene.flight.robot_radius_m,
                    mode: ReferenceMode::Reactive,
                };
                let mut plan = FlightPlan::new(mission, d.start);
                plan.control = control.clone();
                plan.params = params.to_vec();
                plan.sim.seed = seed.wrapping_add(i);
                plan.mocap_object = d.mocap_object().to_string();
                plan.sim.object_name = d.mocap_object().to_string();
                plan.sim.radio_address =
                    (crate::sim::DEFAULT_RADIO_ADDRESS & !0xFF) | u64::from(radio_id);
                SwarmDrone {
                    name: d.name.clone(),
                    index: i as usize,
                    radio_id,
                    plan,
                }
            })
            .collect();
        Self {
            drones,
            separation: swarm.separation,
            wall_clearance_m: scene.inflation_m(),
            max_duration_s: 180.0,
            radio: swarm.radio,
            file_drones: swarm.drones.len(),
        }
    }

    /// The part of this plan one station flies: the drones at `indices` of the swarm
    /// file, each as it is in the whole plan (seed, radio id, mission).
    pub fn station_part(&self, indices: &[usize]) -> Self {
        Self {
            drones: self
                .drones
                .iter()
                .filter(|d| indices.contains(&d.index))
                .cloned()
                .collect(),
            ..self.clone()
        }
    }

    /// The separation layer of drone `i` against `neighbours` in `room`.
    pub(super) fn separation_filter<'a>(
        &self,
        i: usize,
        neighbours: &'a [Neighbour],
        room: &'a dyn ClearanceMap,
    ) -> SeparationFilter<'a> {
        SeparationFilter::new(
            self.separation,
            self.drones[i].plan.mission.robot_radius_m,
            self.wall_clearance_m,
            neighbours,
            room,
        )
    }
}

/// How one drone of a swarm flight went.
#[derive(Debug, Clone, Serialize)]
pub struct DroneSummary {
    /// Its name.
    pub name: String,
    /// Reached its goal ([`FlightSummary::reached_goal`]).
    pub reached_goal: bool,
    /// Least clearance of its centre to the true walls while airborne, m.
    pub min_clearance_m: f64,
    /// Every failsafe that fired, in order.
    pub failsafes: Vec<String>,
    /// Its link's figures at the end ([`FlightSummary::link`]): packets, losses, link
    /// quality, setpoint latency; per drone, so drones sharing a Crazyradio show what
    /// each got of it.
    pub link: LinkStats,
    /// Its ticks' timing in a paced flight ([`FlightSummary::jitter`]): lateness, and the
    /// compute from its tick's start to its packets handed to its link.
    pub jitter: Option<JitterSummary>,
    /// Its whole summary (not written to `--summary-json`; the record has it).
    #[serde(skip)]
    pub flight: FlightSummary,
}

impl DroneSummary {
    /// Drone `name`'s line of the swarm summary, from its flight's summary.
    pub fn of(name: String, flight: FlightSummary) -> Self {
        Self {
            name,
            reached_goal: flight.reached_goal,
            min_clearance_m: flight.min_clearance_m,
            failsafes: flight.failsafes.clone(),
            link: flight.link,
            jitter: flight.jitter,
            flight,
        }
    }
}

/// How a swarm flight went.
#[derive(Debug, Clone, Serialize)]
pub struct SwarmSummary {
    /// Each drone, in file order.
    pub drones: Vec<DroneSummary>,
    /// Least centre distance between any two drones over the flight, in 3-D, m: the
    /// simulator's truth in the lock-step SITL, the drones' estimates in a paced flight.
    pub min_separation_m: f64,
    /// Whether [`SwarmSummary::min_separation_m`] is the simulator's truth.
    #[serde(skip)]
    pub separation_from_truth: bool,
    /// Every drone reached its goal.
    pub reached_goal: bool,
}

impl std::fmt::Display for SwarmSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let reached = self.drones.iter().filter(|d| d.reached_goal).count();
        writeln!(
            f,
            "swarm of {}: {reached} reached their goals, least separation {:.3} m ({})",
            self.drones.len(),
            self.min_separation_m,
            if self.separation_from_truth {
                "truth"
            } else {
                "estimates"
            }
        )?;
        for d in &self.drones {
            writeln!(
                f,
                "  {:<12} {:<20} min clearance {:.3} m{}",
                d.name,
                if d.reached_goal {
                    "reached the goal"
                } else {
                    "did NOT reach it"
                },
                d.min_clearance_m,
                if d.failsafes.is_empty() {
                    String::new()
                } else {
                    format!(", failsafes: {}", d.failsafes.join("; "))
                }
            )?;
        }
        Ok(())
    }
}

/// Optional observers of a swarm run.
#[derive(Default)]
#[allow(clippy::type_complexity)] // plain callback slots
pub struct SwarmHooks<'a> {
    /// Sees every record, with the index of the drone it is about.
    pub on_record: Option<&'a mut dyn FnMut(usize, &Record)>,
    /// The operator's Ctrl-C presses, read every tick and asked of every drone (one:
    /// land, two: abort, with the swarm's broadcast emergency stop).
    pub interrupts: Option<Interrupts>,
    /// Sees every drone's simulator after each tick of the swarm.
    pub on_tick: Option<&'a mut dyn FnMut(f64, &[&Sitl])>,
    /// The other ground stations of a shared mission: the plan is this station's part.
    pub bus: Option<&'a mut Station>,
}

/// What the swarm knows of drone `d` at `now_s`: its estimate, and whether it filters.
pub(super) fn drone_state(pilot: &Pilot, now_s: f64) -> Option<DroneState> {
    let e = pilot.estimate_at(now_s)?;
    Some(DroneState {
        position_m: e.position_m,
        velocity_m_s: e.velocity_m_s,
        cooperative: pilot.phase() == FlightPhase::Following,
    })
}

/// The least 3-D distance between any two of `positions`, m.
pub(super) fn least_distance_m(positions: &[[f64; 3]]) -> f64 {
    let mut least = f64::INFINITY;
    for (i, a) in positions.iter().enumerate() {
        for b in &positions[i + 1..] {
            let d2: f64 = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum();
            least = least.min(d2.sqrt());
        }
    }
    least
}

/// Every drone of the swarm file as one station sees it at a tick: its own drones'
/// states and truths, and those the other stations sent over the mission bus.
pub(super) struct FleetView {
    /// Each drone's state, in file order (`None`: no estimate yet, or not heard).
    pub states: Vec<Option<DroneState>>,
    /// The positions the least separation is taken from (truth where known).
    pub positions: Vec<[f64; 3]>,
    /// What the operators ask, the most severe of every station's.
    pub operator: OperatorRequest,
    /// Every other station's drones are finished.
    pub others_finished: bool,
}

impl FleetView {
    /// A station's view of the swarm file's `file_drones` before the others' ticks:
    /// its own drones `mine`, each at its truth where known, else its estimate.
    pub(super) fn of_station(
        file_drones: usize,
        mine: &[PeerDrone],
        operator: OperatorRequest,
    ) -> Self {
        let mut view = Self {
            states: vec![None; file_drones],
            positions: Vec::new(),
            operator,
            others_finished: true,
        };
        for m in mine {
            if let Some(slot) = view.states.get_mut(m.index as usize) {
                *slot = m.state;
            }
            view.positions
                .extend(m.truth_m.or(m.state.map(|s| s.position_m)));
        }
        view
    }

    /// Adds another station's tick as it is: its drones' states, their truths (or else
    /// estimates) for the separation figure, its operator's request.
    pub(super) fn add(&mut self, tick: &StationTick) {
        self.add_aged(tick, 0.0, false);
    }

    /// Adds another station's newest tick, `age_s` old: each drone moved on by its
    /// velocity for that long, or, when `stale`, kept where it was last seen and no
    /// longer trusted to yield (its station has gone quiet; it is an obstacle).
    pub(super) fn add_aged(&mut self, tick: &StationTick, age_s: f64, stale: bool) {
        for d in &tick.drones {
            let state = d.state.map(|mut s| {
                if stale {
                    s.cooperative = false;
                } else {
                    for k in 0..3 {
                        s.position_m[k] += s.velocity_m_s[k] * age_s;
                    }
                }
                s
            });
            if let Some(slot) = self.states.get_mut(d.index as usize) {
                *slot = state;
            }
            if let Some(p) = d.truth_m.or(state.map(|s| s.position_m)) {
                self.positions.push(p);
            }
        }
        self.operator = crate::bus::most_severe(self.operator, tick.operator);
        self.others_finished &= tick.finished();
    }
}

/// The broadcasts of one tick to the drones `members` (indices into the plan), in the
/// order they go out: the supervisor's emergency stop when the operator asks for the
/// motors to stop and the file says so, then, with packed poses, each member's newest
/// pose (`newest(i)`) under its id, two drones a packet. A drone with no pose this tick
/// is left out; a pose the packed form cannot carry (beyond ±32.767 m) is left out too,
/// and that drone's pilot sees its mocap as usual, so its failsafes decide.
pub(super) fn tick_broadcasts<'p>(
    plan: &SwarmPlan,
    operator: OperatorRequest,
    members: impl IntoIterator<Item = usize>,
    newest: impl Fn(usize) -> Option<&'p MocapPose>,
) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    if operator == OperatorRequest::StopMotors && plan.radio.broadcast_estop {
        // Only a Crazyradio broadcasts, and crazyflie-lib flies only firmware with the
        // supervisor port: that port's stop.
        out.push(crtp::SafetyPaths::Supervisor.emergency_stop().to_bytes());
    }
    if plan.radio.poses == PoseDelivery::PackedBroadcast {
        let items: Vec<crtp::PackedPoseItem> = members
            .into_iter()
            .filter_map(|i| {
                let pose = super::ext_pose(newest(i)?);
                crtp::PackedPoseItem::new(plan.drones[i].radio_id, &pose).ok()
            })
            .collect();
        out.extend(
            crtp::ext_pose_packed(&items)
                .iter()
                .map(crtp::Packet::to_bytes),
        );
    }
    out
}

/// Flies `plan` lock-step in the SITL, drone `i` on `fields[i]`, all in `room`. With
/// [`SwarmHooks::bus`], `plan` is one station's part of a shared mission
/// ([`SwarmPlan::station_part`]): the stations meet before the flight, agree on when the
/// flight clock starts, and trade every tick's drones before anyone ticks, so the
/// mission flies as it would in one process.
#[allow(clippy::too_many_lines)] // one tick of the whole fleet, in order
pub fn run_swarm_lockstep(
    plan: &SwarmPlan,
    fields: &[&dyn NavigationField],
    room: &dyn ClearanceMap,
    mut hooks: SwarmHooks<'_>,
) -> Result<SwarmSummary, FlyError> {
    if fields.len() != plan.drones.len() {
        return Err(FlyError::Other(format!(
            "swarm: {} drones but {} fields",
            plan.drones.len(),
            fields.len()
        )));
    }
    let mut drones = plan
        .drones
        .iter()
        .map(|d| LockstepDrone::new(&d.plan))
        .collect::<Result<Vec<_>, _>>()?;
    let packed = plan.radio.poses == PoseDelivery::PackedBroadcast;
    if packed {
        for d in &mut drones {
            d.stop_forwarding_poses();
        }
    }
    // Parameter pushes took each simulator its own while: the flight clock starts once
    // the last is done (every station's, on a shared mission).
    let mut t_start = drones.iter().map(LockstepDrone::time_s).fold(0.0, f64::max);
    if let Some(bus) = hooks.bus.as_mut() {
        t_start = bus
            .join(t_start)
            .map_err(|e| FlyError::Other(e.to_string()))?;
    }
    let dt = drones.first().map_or(0.01, LockstepDrone::period_s);
    let mut min_separation_m = f64::INFINITY;
    let mut k: u64 = 0;
    loop {
        let now = t_start + k as f64 * dt;
        let mut frames: Vec<MocapFrame> =
            drones.iter_mut().flat_map(|d| d.advance_to(now)).collect();
        frames.sort_by(|a, b| a.delivered_s.total_cmp(&b.delivered_s));
        let own_operator = hooks
            .interrupts
            .as_ref()
            .map_or(OperatorRequest::Fly, Interrupts::request);
        let mine: Vec<PeerDrone> = drones
            .iter()
            .zip(&plan.drones)
            .map(|(d, spec)| PeerDrone {
                index: spec.index as u32,
                state: drone_state(&d.pilot, now),
                truth_m: Some(d.truth().0.position_m.into()),
                // A drone is finished once it has been done a while, so asking before
                // this tick or after it gives the same answer.
                finished: d.finished(now),
            })
            .collect();
        let mut fleet = FleetView::of_station(plan.file_drones, &mine, own_operator);
        if let Some(bus) = hooks.bus.as_mut() {
            let tick = StationTick {
                station: bus.name().to_string(),
                tick: k,
                operator: own_operator,
                drones: mine,
            };
            for other in bus
                .exchange(tick)
                .map_err(|e| FlyError::Other(e.to_string()))?
            {
                fleet.add(&other);
            }
        }
        k += 1;
        min_separation_m = min_separation_m.min(least_distance_m(&fleet.positions));
        let operator = fleet.operator;
        let poses: Vec<Vec<MocapPose>> = drones.iter_mut().map(|d| d.poses(&frames)).collect();
        let broadcasts = tick_broadcasts(plan, operator, 0..poses.len(), |i| poses[i].last());
        for packet in &broadcasts {
            for d in &drones {
                d.broadcast(packet);
            }
        }
        for (i, drone) in drones.iter_mut().enumerate() {
            let poses = &poses[i];
            let me = plan.drones[i].index;
            let neighbours = neighbours_of(&fleet.states, me, plan.separation.vertical_band_m);
            let filter = plan.separation_filter(i, &neighbours, room);
            let mut emit = hooks.on_record.as_mut().map(|f| move |r: Record| f(i, &r));
            drone.tick(
                now,
                poses,
                operator,
                Some(&filter),
                fields[i],
                room,
                emit.as_mut().map(|f| f as &mut dyn FnMut(Record)),
            )?;
        }
        if let Some(f) = hooks.on_tick.as_mut() {
            let guards: Vec<_> = drones.iter().map(LockstepDrone::sitl).collect();
            let sitls: Vec<&Sitl> = guards.iter().map(|g| &**g).collect();
            f(now, &sitls);
        }
        let finished = fleet.others_finished && drones.iter().all(|d| d.finished(now));
        if finished || now - t_start > plan.max_duration_s {
            let drones: Vec<DroneSummary> = drones
                .into_iter()
                .zip(&plan.drones)
                .map(|(d, spec)| {
                    let flight = d.finish(now);
                    DroneSummary::of(spec.name.clone(), flight)
                })
                .collect();
            return Ok(SwarmSummary {
                reached_goal: drones.iter().all(|d| d.reached_goal),
                drones,
                min_separation_m,
                separation_from_truth: true,
            });
        }
    }
}
