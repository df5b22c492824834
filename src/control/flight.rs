//! The flight state machine: connect → unlock → take off → settle → follow → hover at
//! the goal → land → done, with the failsafes that interrupt it. Every transition is a
//! [`FlightEvent`] with its cause.
//!
//! [`Pilot::tick`] is the whole control step: poses in, one setpoint out. While mocap is
//! fresh and trusted it commands collective thrust + body rates; while it is stale, lost
//! or untrusted it flies the dead-reckoned estimate in the firmware's angle mode (the
//! onboard IMU keeps the vehicle level, which body-rate commands on a stale attitude
//! could not).

use serde::{Deserialize, Serialize};

use super::config::{BlindFlight, ControlConfig};
use super::controller::{ControlOutput, Controller};
use super::descent::Descent;
use super::estimator::{Estimator, PoseRejection, StateEstimate};
use super::reference::{
    arrived_at_goal, min_jerk, min_jerk_duration, policy_stalls_at, Reactive, RefPoint,
    ReferenceMode, Trajectory, VelocityFilter,
};
use super::ControlError;
use crate::field::{FieldQuery, NavigationField};
use crate::link::crtp::Setpoint;
use crate::mocap::{MocapPose, Staleness};
use crate::scene::{ClearanceMap, Goal, Point2};

/// After radio loss, the longest the state machine waits for the vehicle to come down
/// before it declares the flight over, s: the on-board failsafe app stops (≤ 1 s at
/// cruise speed), hovers 0.5 s and lands at 0.3 m/s from flight height
/// (`firmware-config/app_failsafe`); without the app the watchdog cuts at 2 s.
const RADIO_LOST_WAIT_S: f64 = 15.0;
/// After radio loss, mocap showing the vehicle on the floor this long ends the flight, s
/// (the app's landing is over; the supervisor counts a vehicle as landed after 2 s).
const RADIO_LOST_LANDED_S: f64 = 1.0;
/// Mocap height above the touchdown height below which the vehicle counts as on the
/// floor after radio loss, m.
const RADIO_LOST_FLOOR_MARGIN_M: f64 = 0.03;
/// Extra time a landing may take beyond its reference before the motors are cut, s.
const LANDING_GRACE_S: f64 = 2.0;
/// A landing in place on dead reckoning aims this far below the floor, m.
const BLIND_LANDING_OVERSHOOT_M: f64 = 0.3;
/// Touchdown speed of a landing in place, m/s (well below the 1 m/s at which touching
/// the floor damages a Crazyflie), flown below [`BLIND_SLOW_BELOW_M`].
const BLIND_DESCENT_M_S: f64 = 0.25;
/// Speed of a landing in place while high, m/s: the less time blind, the less drift.
const BLIND_FAST_DESCENT_M_S: f64 = 0.5;
/// Reference height below which a landing in place slows to its touchdown speed, m (the
/// firmware's z loop, gain 2/s, trails a 0.5 m/s reference by 0.25 m and needs ~1 s to
/// settle on the slower one).
const BLIND_SLOW_BELOW_M: f64 = 0.35;
/// Rate at which a landing in place changes its speed, m/s².
const BLIND_DESCENT_ACCEL_M_S2: f64 = 1.0;
/// At the end of the take-off move, the vehicle must have reached this fraction of the
/// flight height (under fresh mocap), or the flight stops.
const NO_LIFT_OFF_FRACTION: f64 = 0.5;
/// Shortest take-off or landing move, s.
const MIN_VERTICAL_MOVE_S: f64 = 1.0;
/// Identical consecutive poses while airborne after which further repeats are refused
/// as a frozen tracker.
const FROZEN_AFTER_REPEATS: u32 = 2;

/// What the vehicle is asked to do.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Mission {
    /// Goal region.
    pub goal: Goal,
    /// Flight height, m.
    pub height_m: f64,
    /// Speed limit of the horizontal reference, m/s.
    pub max_speed_m_s: f64,
    /// Vehicle radius (rotor tip to centre), m.
    pub robot_radius_m: f64,
    /// Reference generation mode.
    pub mode: ReferenceMode,
}

/// Phases of a flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FlightPhase {
    /// Connected, waiting for the first fresh mocap pose.
    WaitingForMocap,
    /// Sending zero-thrust setpoints (arms / unlocks the commander).
    Unlocking,
    /// Climbing to the flight height.
    TakingOff,
    /// Hovering at the take-off point before following.
    Settling,
    /// Following the field.
    Following,
    /// Hovering at the goal.
    HoveringAtGoal,
    /// Descending to touch down.
    Landing,
    /// Mocap stale: hovering on the last estimate.
    Holding,
    /// Left the free space or too close to an obstacle: stopped, hovering.
    Braking,
    /// Mocap lost or untrusted: descending on the dead-reckoned estimate.
    LandingInPlace,
    /// Radio lost: hovering on the estimate while the firmware's watchdog levels out and
    /// cuts the motors; if the link comes back before the cut, a controlled landing.
    RadioLost,
    /// Motors stopped; the flight is over.
    Done,
}

impl FlightPhase {
    /// True while the vehicle may be off the ground.
    pub fn is_airborne(self) -> bool {
        !matches!(self, Self::WaitingForMocap | Self::Unlocking | Self::Done)
    }
}

impl std::fmt::Display for FlightPhase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        std::fmt::Debug::fmt(self, f)
    }
}

/// Why a failsafe fired.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum FailsafeReason {
    /// No mocap for longer than the hold threshold.
    MocapStale {
        /// Age of the newest pose, s.
        age_s: f64,
    },
    /// No mocap for longer than the land threshold.
    MocapLost {
        /// Age of the newest pose, s (∞ if none ever).
        age_s: f64,
    },
    /// A pose jumped farther than physically possible: it is dropped and the vehicle
    /// lands where it is, under mocap while the frames that follow pass the gate (on
    /// dead reckoning only if they stop coming).
    PoseJump {
        /// Distance from the prediction, m.
        jump_m: f64,
    },
    /// A pose with NaN or infinite values: dropped; the vehicle lands as for a jump.
    PoseNotFinite,
    /// The tracker repeats one pose (frozen) for longer than the hold threshold.
    MocapFrozen {
        /// Age of the newest pose that moved, s.
        age_s: f64,
    },
    /// A task of the ground station panicked; the flight lands.
    TaskPanicked {
        /// Which task (`mocap`, `control`, `link`, `recorder`).
        task: String,
        /// The panic message.
        message: String,
    },
    /// No downlink traffic: the radio is lost.
    RadioLost {
        /// Silence so far, s.
        silent_s: f64,
    },
    /// The vehicle left the planned free space.
    LeftFreeSpace {
        /// Distance outside, m.
        distance_m: f64,
    },
    /// The true clearance fell below the robot radius plus margin.
    ClearanceLow {
        /// Clearance, m.
        clearance_m: f64,
    },
    /// The field has no usable policy here (critical point).
    CriticalPoint,
    /// The reference could not be generated.
    ReferenceFailed {
        /// What went wrong.
        message: String,
    },
    /// The battery voltage stayed low.
    LowBattery {
        /// Voltage, V.
        voltage_v: f64,
    },
    /// The take-off ended with the vehicle far below the flight height (motors that do
    /// not run, a firmware that ignores the setpoints, a wrong thrust map): it is not
    /// flown on.
    NoLiftOff {
        /// Height the vehicle reached, m.
        height_m: f64,
    },
    /// The flight lasted longer than allowed.
    FlightTimeout,
}

impl std::fmt::Display for FailsafeReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::MocapStale { age_s } => write!(f, "mocap stale ({age_s:.3} s): hold"),
            Self::NoLiftOff { height_m } => write!(
                f,
                "the take-off ended at {height_m:.3} m, far below the flight height: motors stopped"
            ),
            Self::MocapLost { age_s } => write!(f, "mocap lost ({age_s:.3} s): land in place"),
            Self::PoseJump { jump_m } => write!(f, "pose jumped {jump_m:.3} m: land"),
            Self::PoseNotFinite => write!(f, "pose not finite: land"),
            Self::MocapFrozen { age_s } => {
                write!(f, "mocap frozen (same pose for {age_s:.3} s): hold")
            }
            Self::TaskPanicked { task, message } => {
                write!(f, "{task} task panicked ({message}): land")
            }
            Self::RadioLost { silent_s } => {
                write!(
                    f,
                    "radio silent {silent_s:.3} s: stream stopped, on-board failsafe"
                )
            }
            Self::LeftFreeSpace { distance_m } => {
                write!(
                    f,
                    "left the planned free space by {distance_m:.3} m: brake and hover"
                )
            }
            Self::ClearanceLow { clearance_m } => {
                write!(
                    f,
                    "clearance {clearance_m:.3} m below the margin: brake and hover"
                )
            }
            Self::CriticalPoint => write!(f, "policy vanishes (critical point): brake and hover"),
            Self::ReferenceFailed { message } => write!(f, "reference failed ({message}): land"),
            Self::LowBattery { voltage_v } => write!(f, "battery low ({voltage_v:.2} V): land"),
            Self::FlightTimeout => write!(f, "flight timeout: land"),
        }
    }
}

/// Why a phase changed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum EventCause {
    /// The normal sequence moved on.
    Sequence,
    /// A failsafe fired.
    Failsafe(FailsafeReason),
    /// The condition behind a hold cleared.
    Recovered,
    /// The operator asked to land (Ctrl-C).
    StopRequested,
    /// The operator asked to stop the motors at once (a second Ctrl-C).
    AbortRequested,
}

/// What the operator asks for; a daemon maps Ctrl-C presses to it
/// ([`OperatorRequest::from_presses`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum OperatorRequest {
    /// Fly the mission.
    #[default]
    Fly,
    /// Land where the vehicle is, then stop (first Ctrl-C).
    Land,
    /// Stop the motors now, wherever the vehicle is (second Ctrl-C).
    StopMotors,
}

impl OperatorRequest {
    /// The request after `presses` Ctrl-C presses: none flies, one lands, more stop.
    pub fn from_presses(presses: u32) -> Self {
        match presses {
            0 => Self::Fly,
            1 => Self::Land,
            _ => Self::StopMotors,
        }
    }
}

/// One phase transition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightEvent {
    /// When, s on the flight clock.
    pub t_s: f64,
    /// Phase before.
    pub from: FlightPhase,
    /// Phase after.
    pub to: FlightPhase,
    /// Why.
    pub cause: EventCause,
}

impl std::fmt::Display for FlightEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "t={:.2}s {} → {}", self.t_s, self.from, self.to)?;
        match &self.cause {
            EventCause::Sequence => Ok(()),
            EventCause::Failsafe(r) => write!(f, " (failsafe: {r})"),
            EventCause::Recovered => write!(f, " (recovered)"),
            EventCause::StopRequested => write!(f, " (stop requested)"),
            EventCause::AbortRequested => write!(f, " (motors stopped by the operator)"),
        }
    }
}

/// What one tick gets from the outside world.
#[derive(Debug, Clone, Copy)]
pub struct TickInput<'a> {
    /// Now, s on the flight clock (the clock the poses are stamped on).
    pub now_s: f64,
    /// Poses received since the last tick, oldest first.
    pub poses: &'a [MocapPose],
    /// Latest battery voltage, V, if the link reports one.
    pub battery_v: Option<f64>,
    /// Seconds since the last downlink packet, if the link can tell.
    pub link_silent_s: Option<f64>,
    /// What the operator asks for.
    pub operator: OperatorRequest,
    /// A filter on the reactive reference's velocity this tick (a swarm's separation
    /// layer); `None` flies the policy as it is.
    pub velocity_filter: Option<&'a dyn VelocityFilter>,
}

impl<'a> TickInput<'a> {
    /// A tick at `now_s` with `poses` and nothing else to say: no battery or link
    /// reading, the operator letting it fly, no velocity filter.
    pub fn flying(now_s: f64, poses: &'a [MocapPose]) -> Self {
        Self {
            now_s,
            poses,
            battery_v: None,
            link_silent_s: None,
            operator: OperatorRequest::Fly,
            velocity_filter: None,
        }
    }
}

/// What one tick hands on.
#[derive(Debug, Clone, PartialEq)]
pub struct TickOutput {
    /// The setpoint to send now; `None` while the radio is lost: the low-level stream
    /// stops, so that no stale setpoint can reach the drone and take the commander back
    /// from the on-board failsafe app once the link returns.
    pub setpoint: Option<Setpoint>,
    /// Phase after this tick.
    pub phase: FlightPhase,
    /// Estimate used, if any.
    pub estimate: Option<StateEstimate>,
    /// Reference tracked, if any.
    pub reference: Option<RefPoint>,
    /// Controller output, if the controller ran.
    pub control: Option<ControlOutput>,
    /// True when the setpoint is in angle mode (flying on dead reckoning).
    pub dead_reckoning: bool,
    /// Field at the estimated position, when airborne.
    pub field: Option<FieldQuery>,
    /// True clearance at the estimated position, m, when airborne.
    pub clearance_m: Option<f64>,
    /// Poses accepted this tick.
    pub poses_used: Vec<MocapPose>,
    /// Poses refused this tick, with the reason.
    pub poses_rejected: Vec<(MocapPose, PoseRejection)>,
    /// Transitions this tick.
    pub events: Vec<FlightEvent>,
}

/// A vertical move (take-off or landing) above a fixed point: minimum-jerk between two
/// heights, or (`descent`) a descent that never stops, for landing on a dead-reckoned
/// estimate that cannot tell where the floor is.
#[derive(Debug, Clone, Copy)]
struct VerticalMove {
    xy: Point2,
    z0: f64,
    z1: f64,
    t0_s: f64,
    duration_s: f64,
    descent: Option<Descent>,
}

impl VerticalMove {
    fn new(xy: Point2, z0: f64, z1: f64, t0_s: f64, speed: f64) -> Self {
        let duration_s = min_jerk_duration(z1 - z0, speed, MIN_VERTICAL_MOVE_S);
        Self {
            xy,
            z0,
            z1,
            t0_s,
            duration_s,
            descent: None,
        }
    }

    /// The blind landing's descent from `z0`; its duration ends when it passes `z1`.
    fn blind_descent(xy: Point2, z0: f64, z1: f64, t0_s: f64) -> Self {
        let descent = Descent::new(
            z0,
            BLIND_SLOW_BELOW_M,
            BLIND_FAST_DESCENT_M_S,
            BLIND_DESCENT_M_S,
            BLIND_DESCENT_ACCEL_M_S2,
        );
        Self {
            xy,
            z0,
            z1,
            t0_s,
            duration_s: descent.time_to(z1),
            descent: Some(descent),
        }
    }

    fn sample(&self, t_s: f64) -> RefPoint {
        if let Some(descent) = self.descent {
            let (z, vz, az) = descent.sample(t_s - self.t0_s);
            return RefPoint {
                position_m: [self.xy[0], self.xy[1], z],
                velocity_m_s: [0.0, 0.0, vz],
                accel_m_s2: [0.0, 0.0, az],
                jerk_m_s3: [0.0; 3],
            };
        }
        let [z, vz, az, jz] = min_jerk(self.z0, self.z1, self.duration_s, t_s - self.t0_s);
        RefPoint {
            position_m: [self.xy[0], self.xy[1], z],
            velocity_m_s: [0.0, 0.0, vz],
            accel_m_s2: [0.0, 0.0, az],
            jerk_m_s3: [0.0, 0.0, jz],
        }
    }

    fn finished(&self, t_s: f64) -> bool {
        t_s >= self.t0_s + self.duration_s
    }
}

/// The flight state machine with its estimator, reference and controller.
#[derive(Debug, Clone)]
pub struct Pilot {
    config: ControlConfig,
    mission: Mission,
    estimator: Estimator,
    controller: Controller,
    phase: FlightPhase,
    phase_since_s: f64,
    last_tick_s: Option<f64>,
    vertical: Option<VerticalMove>,
    hold_point: [f64; 3],
    trajectory: Option<Trajectory>,
    trajectory_t0_s: f64,
    reactive: Option<Reactive>,
    resume: Option<(FlightPhase, f64)>,
    mocap_trusted: bool,
    low_battery_since_s: Option<f64>,
    takeoff_s: Option<f64>,
    /// The last pose received and how many times in a row it came identical.
    last_pose: Option<MocapPose>,
    pose_repeats: u32,
    /// A task failed: the field and the room are no longer queried (the failure may be
    /// theirs); the vehicle lands on the estimate alone.
    degraded: bool,
    /// While dead-reckoning: the thrust axis the firmware has reached so far, following
    /// the commanded one with [`EstimatorConfig::attitude_lag_s`](super::EstimatorConfig).
    dead_reckoned_axis: Option<nalgebra::Vector3<f64>>,
    /// The phase the radio loss interrupted.
    radio_lost_from: Option<FlightPhase>,
    /// After radio loss: since when mocap shows the vehicle on the floor.
    landed_since_s: Option<f64>,
}

impl Pilot {
    /// A pilot for `mission` with a validated `config`.
    pub fn new(config: ControlConfig, mission: Mission) -> Result<Self, ControlError> {
        config.validate()?;
        let finite = [
            mission.height_m,
            mission.max_speed_m_s,
            mission.robot_radius_m,
        ]
        .iter()
        .chain(mission.goal.position.iter())
        .all(|v| v.is_finite());
        if !finite || mission.height_m <= 0.0 || mission.max_speed_m_s <= 0.0 {
            return Err(ControlError::Config(
                "mission: height and max speed must be finite and > 0".into(),
            ));
        }
        Ok(Self {
            estimator: Estimator::new(config.estimator.clone(), &config.failsafe),
            controller: Controller::new(config.controller.clone()),
            config,
            mission,
            phase: FlightPhase::WaitingForMocap,
            phase_since_s: 0.0,
            last_tick_s: None,
            vertical: None,
            hold_point: [0.0; 3],
            trajectory: None,
            trajectory_t0_s: 0.0,
            reactive: None,
            resume: None,
            mocap_trusted: true,
            low_battery_since_s: None,
            takeoff_s: None,
            last_pose: None,
            pose_repeats: 0,
            degraded: false,
            dead_reckoned_axis: None,
            radio_lost_from: None,
            landed_since_s: None,
        })
    }

    /// Current phase.
    pub fn phase(&self) -> FlightPhase {
        self.phase
    }

    /// The mission.
    pub fn mission(&self) -> &Mission {
        &self.mission
    }

    /// The configuration.
    pub fn config(&self) -> &ControlConfig {
        &self.config
    }

    /// The trajectory being followed (trajectory mode, once planned).
    pub fn trajectory(&self) -> Option<&Trajectory> {
        self.trajectory.as_ref()
    }

    /// The current estimate at `t_s`.
    pub fn estimate_at(&self, t_s: f64) -> Option<StateEstimate> {
        self.estimator.estimate_at(t_s)
    }

    fn transition(
        &mut self,
        now: f64,
        to: FlightPhase,
        cause: EventCause,
        events: &mut Vec<FlightEvent>,
    ) {
        events.push(FlightEvent {
            t_s: now,
            from: self.phase,
            to,
            cause,
        });
        self.phase = to;
        self.phase_since_s = now;
    }

    /// One control step.
    pub fn tick(
        &mut self,
        input: &TickInput<'_>,
        field: &dyn NavigationField,
        room: &dyn ClearanceMap,
    ) -> TickOutput {
        let now = input.now_s;
        let nominal_dt = 1.0 / self.config.phases.control_rate_hz;
        let dt = self
            .last_tick_s
            .map_or(nominal_dt, |t| (now - t).clamp(0.0, 0.1));
        self.last_tick_s = Some(now);
        let mut events = Vec::new();
        let mut poses_used = Vec::new();
        let mut poses_rejected = Vec::new();
        for pose in input.poses {
            if !self.mocap_trusted {
                break;
            }
            if self.is_frozen_repeat(pose) {
                poses_rejected.push((*pose, PoseRejection::Repeated));
                continue;
            }
            match self.estimator.add_frame(pose) {
                Ok(()) => poses_used.push(*pose),
                Err(reason) => {
                    poses_rejected.push((*pose, reason));
                    let failsafe = match reason {
                        PoseRejection::NotFinite => Some(FailsafeReason::PoseNotFinite),
                        PoseRejection::Jump { jump_m, .. } => {
                            Some(FailsafeReason::PoseJump { jump_m })
                        }
                        PoseRejection::OutOfOrder | PoseRejection::Repeated => None,
                    };
                    if let (Some(reason), true) = (failsafe, self.phase.is_airborne()) {
                        self.start_landing(now, EventCause::Failsafe(reason), &mut events);
                    }
                }
            }
        }
        let age_s = self
            .estimator
            .is_initialized()
            .then(|| now - self.estimator.last_frame_s());
        let staleness = Staleness::of_age(
            age_s,
            self.config.failsafe.mocap_hold_after_s,
            self.config.failsafe.mocap_land_after_s,
        );
        let estimate = self.estimator.estimate_at(now);
        self.supervise(input, staleness, age_s, estimate.as_ref(), &mut events);
        let (field_q, clearance_m) = match (self.phase.is_airborne(), estimate.as_ref()) {
            (true, Some(e)) if !self.degraded => {
                let xy = [e.position_m[0], e.position_m[1]];
                (Some(field.query(xy)), Some(room.clearance_m(xy)))
            }
            _ => (None, None),
        };
        if let (Some(e), false) = (estimate.as_ref(), self.degraded) {
            self.check_space(now, e, field_q, clearance_m, &mut events);
        }
        let reference = estimate.as_ref().and_then(|e| {
            self.reference(now, dt, e, field, room, input.velocity_filter, &mut events)
        });
        let dead_reckoning = !(self.mocap_trusted && staleness == Staleness::Fresh);
        let (setpoint, control) = if self.phase == FlightPhase::RadioLost {
            // The drone flies itself; between poses predict it as unforced (it brakes
            // to a hover on board).
            if let Some(e) = estimate.as_ref() {
                self.estimator.set_input(e.t_s, [0.0; 3], [0.0; 3]);
            }
            (None, None)
        } else {
            let (s, c) = self.command(estimate.as_ref(), reference.as_ref(), dt, dead_reckoning);
            (Some(s), c)
        };
        TickOutput {
            setpoint,
            phase: self.phase,
            estimate,
            reference,
            control,
            dead_reckoning: dead_reckoning
                && matches!(
                    setpoint,
                    Some(
                        Setpoint::AttitudeThrust { .. }
                            | Setpoint::AttitudeHeight { .. }
                            | Setpoint::Position { .. }
                    )
                ),
            field: field_q,
            clearance_m,
            poses_used,
            poses_rejected,
            events,
        }
    }

    /// Whether `pose` repeats the poses before it often enough, while airborne, to be a
    /// frozen tracker's.
    fn is_frozen_repeat(&mut self, pose: &MocapPose) -> bool {
        let same = self
            .last_pose
            .is_some_and(|p| p.position_m == pose.position_m && p.quat_xyzw == pose.quat_xyzw);
        self.last_pose = Some(*pose);
        self.pose_repeats = if same { self.pose_repeats + 1 } else { 0 };
        self.phase.is_airborne() && self.pose_repeats >= FROZEN_AFTER_REPEATS
    }

    /// A task of the daemon failed (`reason`, typically [`FailsafeReason::TaskPanicked`]):
    /// from now on the field and the room are not queried, and the vehicle lands — under
    /// mocap where it still has it (`mocap_alive`), in place on dead reckoning otherwise.
    /// Returns the transition.
    pub fn land_after_fault(
        &mut self,
        now_s: f64,
        reason: FailsafeReason,
        mocap_alive: bool,
    ) -> Vec<FlightEvent> {
        let mut events = Vec::new();
        self.degraded = true;
        let cause = EventCause::Failsafe(reason);
        if self.phase == FlightPhase::RadioLost || !self.phase.is_airborne() {
            // The firmware watchdog has it, or it never left the floor: stop.
            if self.phase != FlightPhase::Done {
                self.transition(now_s, FlightPhase::Done, cause, &mut events);
            }
        } else if mocap_alive {
            if self.phase == FlightPhase::Landing {
                // Already landing: note the failure, keep landing.
                events.push(FlightEvent {
                    t_s: now_s,
                    from: self.phase,
                    to: self.phase,
                    cause,
                });
            } else {
                self.start_landing(now_s, cause, &mut events);
            }
        } else {
            self.mocap_trusted = false;
            self.start_landing_in_place(now_s, cause, &mut events);
        }
        events
    }

    fn start_landing_in_place(
        &mut self,
        now: f64,
        cause: EventCause,
        events: &mut Vec<FlightEvent>,
    ) {
        if matches!(
            self.phase,
            FlightPhase::LandingInPlace | FlightPhase::Done | FlightPhase::RadioLost
        ) {
            return;
        }
        let e = self.estimator.estimate_at(now);
        let p = e.map_or([0.0, 0.0, 0.0], |e| e.position_m);
        // Dead reckoning drifts: aim below the floor so the descent goes on until the
        // floor stops it, and cut only when even that target is reached or time is up.
        self.vertical = Some(VerticalMove::blind_descent(
            [p[0], p[1]],
            p[2],
            -BLIND_LANDING_OVERSHOOT_M,
            now,
        ));
        self.transition(now, FlightPhase::LandingInPlace, cause, events);
    }

    fn start_landing(&mut self, now: f64, cause: EventCause, events: &mut Vec<FlightEvent>) {
        if matches!(
            self.phase,
            FlightPhase::Landing
                | FlightPhase::LandingInPlace
                | FlightPhase::Done
                | FlightPhase::RadioLost
        ) {
            return;
        }
        if !self.phase.is_airborne() {
            self.transition(now, FlightPhase::Done, cause, events);
            return;
        }
        self.begin_landing(now, cause, events);
    }

    /// A controlled landing from wherever the vehicle is, whatever the phase.
    fn begin_landing(&mut self, now: f64, cause: EventCause, events: &mut Vec<FlightEvent>) {
        let p = self
            .estimator
            .estimate_at(now)
            .map_or(self.hold_point, |e| e.position_m);
        // After radio loss the drone stopped on board, wherever that was: from there.
        let xy = if matches!(
            self.phase,
            FlightPhase::HoveringAtGoal | FlightPhase::Braking
        ) {
            [self.hold_point[0], self.hold_point[1]]
        } else {
            [p[0], p[1]]
        };
        self.vertical = Some(VerticalMove::new(
            xy,
            p[2],
            0.0,
            now,
            self.config.reference.vertical_speed_m_s,
        ));
        self.transition(now, FlightPhase::Landing, cause, events);
    }

    fn start_hover(
        &mut self,
        now: f64,
        to: FlightPhase,
        cause: EventCause,
        events: &mut Vec<FlightEvent>,
    ) {
        if let Some(e) = self.estimator.estimate_at(now) {
            self.hold_point = e.position_m;
        }
        self.transition(now, to, cause, events);
    }

    /// Holds on stale mocap, resumes when it is fresh again, lands in place when it is
    /// lost.
    fn supervise_mocap(
        &mut self,
        now: f64,
        staleness: Staleness,
        age_s: Option<f64>,
        events: &mut Vec<FlightEvent>,
    ) {
        match staleness {
            Staleness::Lost => {
                let age_s = age_s.unwrap_or(f64::INFINITY);
                self.start_landing_in_place(
                    now,
                    EventCause::Failsafe(FailsafeReason::MocapLost { age_s }),
                    events,
                );
            }
            Staleness::Hold
                if !matches!(
                    self.phase,
                    FlightPhase::Holding
                        | FlightPhase::Landing
                        | FlightPhase::LandingInPlace
                        | FlightPhase::RadioLost
                ) =>
            {
                self.resume = Some((self.phase, now));
                let age_s = age_s.unwrap_or(f64::INFINITY);
                let reason = if self.pose_repeats >= FROZEN_AFTER_REPEATS {
                    FailsafeReason::MocapFrozen { age_s }
                } else {
                    FailsafeReason::MocapStale { age_s }
                };
                self.start_hover(
                    now,
                    FlightPhase::Holding,
                    EventCause::Failsafe(reason),
                    events,
                );
            }
            Staleness::Fresh if self.phase == FlightPhase::Holding => {
                if let Some((phase, since)) = self.resume.take() {
                    // The held time does not count against the trajectory or moves.
                    let held = now - since;
                    self.trajectory_t0_s += held;
                    if let Some(v) = self.vertical.as_mut() {
                        v.t0_s += held;
                    }
                    self.transition(now, phase, EventCause::Recovered, events);
                }
            }
            _ => {}
        }
    }

    /// While the radio is lost the drone flies itself (the on-board app stops it and lands
    /// it). When the link comes back within `radio_resume_within_s` with the drone in the
    /// air, the ground takes it back where it stopped and goes on (a new trajectory from
    /// there); later, it lands it under mocap from where it is. Mocap showing it on the
    /// floor, or no link for [`RADIO_LOST_WAIT_S`], ends the flight.
    fn supervise_radio_lost(
        &mut self,
        now: f64,
        link_silent_s: Option<f64>,
        estimate: Option<&StateEstimate>,
        events: &mut Vec<FlightEvent>,
    ) {
        let f = &self.config.failsafe;
        let in_phase = now - self.phase_since_s;
        let back = link_silent_s.is_some_and(|s| s <= f.link_lost_after_s);
        let resume_within_s = f.radio_resume_within_s;
        let floor = self.config.phases.touchdown_height_m + RADIO_LOST_FLOOR_MARGIN_M;
        let on_floor = self.mocap_trusted && estimate.is_some_and(|e| e.position_m[2] <= floor);
        if on_floor {
            let since = *self.landed_since_s.get_or_insert(now);
            if now - since >= RADIO_LOST_LANDED_S || back {
                self.transition(now, FlightPhase::Done, EventCause::Sequence, events);
                return;
            }
        } else {
            self.landed_since_s = None;
        }
        if back && self.mocap_trusted && estimate.is_some() {
            let was = self.radio_lost_from.take();
            let resumable = matches!(
                was,
                Some(FlightPhase::Following | FlightPhase::Settling | FlightPhase::TakingOff)
            );
            if resumable && in_phase <= resume_within_s {
                self.controller.reset();
                self.start_hover(now, FlightPhase::Settling, EventCause::Recovered, events);
            } else {
                self.begin_landing(now, EventCause::Recovered, events);
            }
        } else if in_phase >= RADIO_LOST_WAIT_S {
            self.transition(now, FlightPhase::Done, EventCause::Sequence, events);
        }
    }

    /// Sequence and failsafes that depend on time, mocap, link and battery.
    fn supervise(
        &mut self,
        input: &TickInput<'_>,
        staleness: Staleness,
        age_s: Option<f64>,
        estimate: Option<&StateEstimate>,
        events: &mut Vec<FlightEvent>,
    ) {
        let now = input.now_s;
        let f = self.config.failsafe.clone();
        let airborne = self.phase.is_airborne();
        match input.operator {
            _ if self.phase == FlightPhase::Done => {}
            OperatorRequest::StopMotors => {
                self.transition(now, FlightPhase::Done, EventCause::AbortRequested, events);
                return;
            }
            OperatorRequest::Land => self.start_landing(now, EventCause::StopRequested, events),
            OperatorRequest::Fly => {}
        }
        let link_silent_s = input.link_silent_s;
        if self.phase == FlightPhase::RadioLost {
            self.supervise_radio_lost(now, link_silent_s, estimate, events);
        } else if airborne {
            if let Some(silent_s) = link_silent_s.filter(|s| *s > f.link_lost_after_s) {
                // Stop the stream: the on-board app hands over to the high-level
                // commander once the drone has heard nothing for its handover time.
                self.radio_lost_from = Some(self.phase);
                self.landed_since_s = None;
                self.transition(
                    now,
                    FlightPhase::RadioLost,
                    EventCause::Failsafe(FailsafeReason::RadioLost { silent_s }),
                    events,
                );
            }
        }
        if airborne && self.mocap_trusted {
            self.supervise_mocap(now, staleness, age_s, events);
        }
        if let Some(v) = input.battery_v.filter(|_| airborne) {
            if v < f.low_battery_v {
                let since = *self.low_battery_since_s.get_or_insert(now);
                if now - since >= f.low_battery_for_s {
                    self.start_landing(
                        now,
                        EventCause::Failsafe(FailsafeReason::LowBattery { voltage_v: v }),
                        events,
                    );
                }
            } else {
                self.low_battery_since_s = None;
            }
        }
        if let Some(t0) = self.takeoff_s {
            if now - t0 > self.config.phases.max_flight_s {
                self.start_landing(
                    now,
                    EventCause::Failsafe(FailsafeReason::FlightTimeout),
                    events,
                );
            }
        }
        self.sequence(now, staleness, estimate, events);
    }

    /// The normal sequence of phases.
    fn sequence(
        &mut self,
        now: f64,
        staleness: Staleness,
        estimate: Option<&StateEstimate>,
        events: &mut Vec<FlightEvent>,
    ) {
        let in_phase = now - self.phase_since_s;
        let p = &self.config.phases;
        match self.phase {
            FlightPhase::WaitingForMocap => {
                if let (Staleness::Fresh, Some(_)) = (staleness, estimate) {
                    self.transition(now, FlightPhase::Unlocking, EventCause::Sequence, events);
                }
            }
            FlightPhase::Unlocking if in_phase >= p.unlock_s => {
                let Some(e) = estimate else { return };
                let [x, y, z] = e.position_m;
                self.controller.reset();
                self.takeoff_s = Some(now);
                self.vertical = Some(VerticalMove::new(
                    [x, y],
                    z,
                    self.mission.height_m,
                    now,
                    self.config.reference.vertical_speed_m_s,
                ));
                self.transition(now, FlightPhase::TakingOff, EventCause::Sequence, events);
            }
            FlightPhase::TakingOff if self.vertical.is_some_and(|v| v.finished(now)) => {
                // Under fresh mocap a drone below half its flight height after the whole
                // take-off move is not flying as commanded: stop, do not fly it on.
                let reached = estimate.map(|e| e.position_m[2]);
                if let Some(height_m) = reached.filter(|z| {
                    staleness == Staleness::Fresh
                        && self.mocap_trusted
                        && *z < NO_LIFT_OFF_FRACTION * self.mission.height_m
                }) {
                    self.transition(
                        now,
                        FlightPhase::Done,
                        EventCause::Failsafe(FailsafeReason::NoLiftOff { height_m }),
                        events,
                    );
                    return;
                }
                self.hold_point = self
                    .vertical
                    .map_or(self.hold_point, |v| v.sample(now).position_m);
                self.transition(now, FlightPhase::Settling, EventCause::Sequence, events);
            }
            FlightPhase::Settling if in_phase >= p.settle_s => {
                self.trajectory_t0_s = now;
                self.reactive = None;
                self.trajectory = None;
                self.transition(now, FlightPhase::Following, EventCause::Sequence, events);
            }
            FlightPhase::HoveringAtGoal if in_phase >= p.hover_at_goal_s => {
                self.start_landing(now, EventCause::Sequence, events);
            }
            FlightPhase::Braking if in_phase >= self.config.failsafe.brake_hover_s => {
                self.start_landing(now, EventCause::Sequence, events);
            }
            FlightPhase::Landing | FlightPhase::LandingInPlace => {
                let Some(v) = self.vertical else { return };
                let touchdown = if self.phase == FlightPhase::LandingInPlace {
                    p.touchdown_height_m - BLIND_LANDING_OVERSHOOT_M
                } else {
                    p.touchdown_height_m
                };
                let low = estimate.is_some_and(|e| e.position_m[2] <= touchdown);
                let late = now > v.t0_s + v.duration_s + LANDING_GRACE_S
                    || (v.descent.is_some() && v.finished(now));
                if (low && now >= v.t0_s + 0.5 * v.duration_s) || late {
                    self.transition(now, FlightPhase::Done, EventCause::Sequence, events);
                }
            }
            _ => {}
        }
    }

    /// Brake when the estimate leaves the planned free space or nears an obstacle.
    fn check_space(
        &mut self,
        now: f64,
        estimate: &StateEstimate,
        field_q: Option<FieldQuery>,
        clearance_m: Option<f64>,
        events: &mut Vec<FlightEvent>,
    ) {
        if !matches!(
            self.phase,
            FlightPhase::Following | FlightPhase::HoveringAtGoal
        ) {
            return;
        }
        let _ = estimate;
        let f = &self.config.failsafe;
        let floor = self.mission.robot_radius_m + f.clearance_margin_m;
        let reason = match (field_q, clearance_m) {
            (Some(FieldQuery::Outside { distance_m }), _) if distance_m > f.outside_tolerance_m => {
                Some(FailsafeReason::LeftFreeSpace { distance_m })
            }
            (_, Some(c)) if c < floor => Some(FailsafeReason::ClearanceLow { clearance_m: c }),
            _ => None,
        };
        if let Some(reason) = reason {
            self.start_hover(
                now,
                FlightPhase::Braking,
                EventCause::Failsafe(reason),
                events,
            );
        }
    }

    /// The reference for this tick (and the Following → HoveringAtGoal transition).
    #[allow(clippy::too_many_arguments)] // one tick's inputs
    fn reference(
        &mut self,
        now: f64,
        dt: f64,
        estimate: &StateEstimate,
        field: &dyn NavigationField,
        room: &dyn ClearanceMap,
        velocity_filter: Option<&dyn VelocityFilter>,
        events: &mut Vec<FlightEvent>,
    ) -> Option<RefPoint> {
        let goal = self.mission.goal.position;
        match self.phase {
            FlightPhase::WaitingForMocap | FlightPhase::Unlocking | FlightPhase::Done => None,
            FlightPhase::TakingOff | FlightPhase::Landing | FlightPhase::LandingInPlace => {
                self.vertical.map(|v| v.sample(now))
            }
            FlightPhase::Settling
            | FlightPhase::Holding
            | FlightPhase::Braking
            | FlightPhase::RadioLost
            | FlightPhase::HoveringAtGoal => Some(RefPoint::hover(self.hold_point)),
            FlightPhase::Following => {
                let xy = [estimate.position_m[0], estimate.position_m[1]];
                let result = match self.mission.mode {
                    ReferenceMode::Trajectory => self.trajectory_reference(now, field, room),
                    ReferenceMode::Reactive => {
                        let (h, v) = (self.mission.height_m, self.mission.max_speed_m_s);
                        let tol = self.config.failsafe.outside_tolerance_m;
                        let reactive = self
                            .reactive
                            .get_or_insert_with(|| Reactive::new(goal, h, v, tol));
                        let v = [estimate.velocity_m_s[0], estimate.velocity_m_s[1]];
                        reactive.sample(field, xy, v, dt, &self.config.reference, velocity_filter)
                    }
                };
                // The trajectory ends where `policy_path` found the goal region; the
                // reactive vehicle arrives by the same rule where it is, also where the
                // policy vanishes under it inside the goal disk.
                let arrived = match (self.mission.mode, &result) {
                    (_, Err(e)) if !matches!(e, ControlError::CriticalPoint { .. }) => false,
                    (ReferenceMode::Trajectory, result) => {
                        result.is_ok()
                            && self
                                .trajectory
                                .as_ref()
                                .is_some_and(|t| now - self.trajectory_t0_s >= t.duration_s())
                    }
                    (ReferenceMode::Reactive, _) => arrived_at_goal(
                        &self.mission.goal,
                        xy,
                        self.config.phases.arrival_m,
                        policy_stalls_at(field, xy, self.config.reference.step_m),
                    ),
                };
                if arrived {
                    self.hold_point = [goal[0], goal[1], self.mission.height_m];
                    self.transition(
                        now,
                        FlightPhase::HoveringAtGoal,
                        EventCause::Sequence,
                        events,
                    );
                }
                match result {
                    Ok(r) => Some(r),
                    Err(_) if arrived => Some(RefPoint::hover(self.hold_point)),
                    Err(err) => {
                        let reason = match err {
                            ControlError::LeftField { distance_m, .. } => {
                                FailsafeReason::LeftFreeSpace { distance_m }
                            }
                            ControlError::CriticalPoint { .. } => FailsafeReason::CriticalPoint,
                            other => FailsafeReason::ReferenceFailed {
                                message: other.to_string(),
                            },
                        };
                        self.start_hover(
                            now,
                            FlightPhase::Braking,
                            EventCause::Failsafe(reason),
                            events,
                        );
                        Some(RefPoint::hover(self.hold_point))
                    }
                }
            }
        }
    }

    fn trajectory_reference(
        &mut self,
        now: f64,
        field: &dyn NavigationField,
        room: &dyn ClearanceMap,
    ) -> Result<RefPoint, ControlError> {
        if self.trajectory.is_none() {
            let start = [self.hold_point[0], self.hold_point[1]];
            let trajectory = Trajectory::plan(
                field,
                Some(room),
                start,
                &self.mission.goal,
                self.mission.height_m,
                self.mission.max_speed_m_s,
                &self.config.reference,
            )?;
            self.trajectory = Some(trajectory);
            self.trajectory_t0_s = now;
        }
        let t0 = self.trajectory_t0_s;
        Ok(self
            .trajectory
            .as_ref()
            .map_or(RefPoint::hover(self.hold_point), |t| t.sample(now - t0)))
    }

    /// Drag deceleration at the estimated velocity (world frame, m/s²).
    fn drag(&self, e: &StateEstimate) -> nalgebra::Vector3<f64> {
        let k = self.config.estimator.drag_per_s;
        let v = e.velocity_m_s;
        nalgebra::Vector3::new(k[0] * v[0], k[1] * v[1], k[2] * v[2])
    }

    /// Blind flight on the drone's own estimate ([`BlindFlight::Onboard`]): the reference's
    /// position as a position setpoint, which the firmware's position loops fly on its
    /// Kalman filter. The ground predicts the drone as those loops would move it, for its
    /// own bookkeeping (when a landing in place is over).
    #[allow(clippy::cast_possible_truncation)] // the setpoint carries f32
    fn onboard_blind(&mut self, e: &StateEstimate, r: &RefPoint) -> Setpoint {
        self.dead_reckoned_axis = None;
        let accel = onboard_response(e, r);
        self.estimator.set_input(e.t_s, accel, [0.0; 3]);
        let (_, _, yaw) = e.world_from_body().euler_angles();
        Setpoint::Position {
            position_m: r.position_m.map(|v| v as f32),
            yaw_deg: yaw.to_degrees() as f32,
        }
    }

    /// The setpoint for this tick.
    fn command(
        &mut self,
        estimate: Option<&StateEstimate>,
        reference: Option<&RefPoint>,
        dt: f64,
        dead_reckoning: bool,
    ) -> (Setpoint, Option<ControlOutput>) {
        let idle = Setpoint::rate_thrust_from_body_rates([0.0; 3], 0);
        match self.phase {
            FlightPhase::WaitingForMocap | FlightPhase::Unlocking => return (idle, None),
            FlightPhase::Done => return (Setpoint::Stop, None),
            _ => {}
        }
        let (Some(e), Some(r)) = (estimate, reference) else {
            return (idle, None);
        };
        if dead_reckoning && self.config.failsafe.blind_flight == BlindFlight::Onboard {
            return (self.onboard_blind(e, r), None);
        }
        let integrate = !dead_reckoning && self.phase != FlightPhase::TakingOff;
        let out = self.controller.update(e, r, dt, integrate);
        let c = self.controller.config();
        let g = c.gravity_m_s2;
        if dead_reckoning {
            // The firmware turns to the commanded angles with its own IMU: the thrust axis
            // follows a_cmd's direction through the angle loop's lag, from the attitude the
            // vehicle had when mocap went silent; the magnitude is produced at once.
            let a = nalgebra::Vector3::from(out.accel_cmd_m_s2);
            let thrust_n = (c.mass_kg * a.norm()).clamp(c.min_thrust_n, c.max_thrust_n);
            let commanded_axis = a.normalize();
            let blend = 1.0 - (-dt / self.config.estimator.attitude_lag_s).exp();
            let axis = self
                .dead_reckoned_axis
                .unwrap_or_else(|| e.world_from_body() * nalgebra::Vector3::z());
            let axis = (axis + (commanded_axis - axis) * blend).normalize();
            self.dead_reckoned_axis = Some(axis);
            // The height is the drone's to hold, on its own estimate (zDistance): its
            // Kalman filter keeps z within millimetres on the thrust-axis accelerometer,
            // where a thrust sent open loop through the ground's thrust map drifts (on
            // the real firmware, blind landings climbed to 1.2 m and fell when cut). The
            // vertical prediction is its z loops' response; the horizontal one the tilt
            // at the thrust that gives that vertical acceleration.
            let a_z = onboard_response(e, r)[2];
            let tilt = axis.xy() / axis.z.max(0.5);
            let accel =
                nalgebra::Vector3::new(tilt.x * (g + a_z), tilt.y * (g + a_z), a_z) - self.drag(e);
            self.estimator
                .set_input(e.t_s, [accel.x, accel.y, accel.z], [0.0; 3]);
            let [roll, pitch, _] = out.attitude_rpy_rad;
            let setpoint = Setpoint::AttitudeHeight {
                roll_deg: roll.to_degrees() as f32,
                // Firmware pitch is positive nose-up: the negated right-handed pitch.
                pitch_deg: (-pitch).to_degrees() as f32,
                yaw_rate_deg_s: 0.0,
                z_m: r.position_m[2] as f32,
            };
            (setpoint, Some(ControlOutput { thrust_n, ..out }))
        } else {
            self.dead_reckoned_axis = None;
            let b3 = e.world_from_body() * nalgebra::Vector3::z();
            let deficit = nalgebra::Vector3::new(0.0, 0.0, g + self.controller.integral_z_m_s2());
            let accel = b3 * (out.thrust_n / c.mass_kg) - deficit - self.drag(e);
            self.estimator
                .set_input(e.t_s, [accel.x, accel.y, accel.z], out.body_rates_rad_s);
            let thrust = self.controller.thrust_command(out.thrust_n);
            (
                Setpoint::rate_thrust_from_body_rates(out.body_rates_rad_s, thrust),
                Some(out),
            )
        }
    }
}

/// Gain of the firmware's position loops, 1/s (`PID_POS_X_KP` = `_Y_` = `_Z_` = 2,
/// `platform_defaults_cf2.h`), and the velocity they command at most, m/s
/// (`PID_POS_VEL_*_MAX` 1 m/s × `velMaxOverhead` 1.1).
const ONBOARD_POSITION_GAIN_PER_S: f64 = 2.0;
const ONBOARD_VELOCITY_LIMIT_M_S: f64 = 1.1;
/// Time constants with which the firmware's velocity loops reach a commanded velocity, s:
/// horizontally `PID_VEL_X_KP` = 25 deg per m/s of error, g·tan 25° ≈ 4.6 m/s² per m/s;
/// vertically 25 × `thrustScale` 1000 PWM per m/s, ≈ 0.18 N over 4 motors at 0.12 N per
/// 65535, ≈ 6.3 m/s² per m/s on 0.029 kg.
const ONBOARD_VELOCITY_TIME_S: [f64; 3] = [0.22, 0.22, 0.16];

/// The acceleration the firmware's position and velocity loops give the drone at the
/// estimate `e` towards the reference `r` (no feed-forward: position mode).
fn onboard_response(e: &StateEstimate, r: &RefPoint) -> [f64; 3] {
    std::array::from_fn(|i| {
        let v_cmd = (ONBOARD_POSITION_GAIN_PER_S * (r.position_m[i] - e.position_m[i]))
            .clamp(-ONBOARD_VELOCITY_LIMIT_M_S, ONBOARD_VELOCITY_LIMIT_M_S);
        (v_cmd - e.velocity_m_s[i]) / ONBOARD_VELOCITY_TIME_S[i]
    })
}
