//! The flight state machine's transitions, table-driven, without a simulator: a drone
//! that is exactly where the reference puts it (on the floor it stays on the floor), an
//! analytic field that points at the goal, a room without walls, and a script of what
//! goes wrong when. Each case names the phases it must pass through, in order, and the
//! cause of the failsafe that starts it, if any; whole SITL flights check the physics
//! (tests/flight_*), these check the sequence.

use super::{
    ControlConfig, EventCause, FailsafeReason, FlightPhase, Mission, OperatorRequest, Pilot,
    ReferenceMode, TickInput,
};
use crate::field::{FieldQuery, NavigationField};
use crate::mocap::MocapPose;
use crate::scene::{ClearanceMap, Goal, Point2};

/// V = |p − goal|: the policy points straight at the goal.
struct Cone {
    goal: Point2,
}

impl NavigationField for Cone {
    fn query(&self, p: Point2) -> FieldQuery {
        let d = [self.goal[0] - p[0], self.goal[1] - p[1]];
        let n = d[0].hypot(d[1]).max(1e-12);
        FieldQuery::Inside {
            value: n,
            grad_value: [-d[0] / n, -d[1] / n],
            policy: [d[0] / n, d[1] / n],
        }
    }
}

/// A room without walls.
struct Open;

impl ClearanceMap for Open {
    fn clearance_m(&self, _point: Point2) -> f64 {
        10.0
    }
}

/// What the script changes at a tick.
#[derive(Debug, Clone, Copy, Default)]
struct Conditions {
    /// No pose reaches the ground.
    mocap_silent: bool,
    /// The pose sent is the last one sent, again (a frozen tracker).
    mocap_frozen: bool,
    /// The pose sent is this far off the drone in x, m (a tracker jump).
    mocap_offset_m: f64,
    /// Since when the link has been silent, s on the flight clock.
    link_silent_since_s: Option<f64>,
    battery_v: Option<f64>,
    operator: OperatorRequest,
    /// The drone does not move (its motors do not lift it).
    stuck: bool,
}

/// What goes wrong, from [`FAULT_S`] on (in cruise: following from ~6.3 s, at the goal
/// ~12 s).
#[derive(Debug, Clone, Copy)]
enum Fault {
    None,
    MocapLost,
    /// Mocap silent this long, s.
    MocapGap(f64),
    MocapFrozen,
    /// One pose 1 m off.
    MocapJump,
    /// The link silent this long, s.
    RadioSilent(f64),
    LowBattery,
    Operator(OperatorRequest),
    /// From the start: the motors never lift the drone.
    NoLiftOff,
}

const FAULT_S: f64 = 8.0;

impl Fault {
    /// The conditions at time `t`.
    fn at(self, t: f64) -> Conditions {
        let on = t >= FAULT_S;
        let within = |d: f64| (FAULT_S..FAULT_S + d).contains(&t);
        let mut c = Conditions::default();
        match self {
            Self::None => {}
            Self::MocapLost => c.mocap_silent = on,
            Self::MocapGap(d) => c.mocap_silent = within(d),
            Self::MocapFrozen => c.mocap_frozen = on,
            Self::MocapJump => c.mocap_offset_m = if within(0.011) { 1.0 } else { 0.0 },
            Self::RadioSilent(d) => c.link_silent_since_s = within(d).then_some(FAULT_S),
            Self::LowBattery => c.battery_v = on.then_some(3.0),
            Self::Operator(request) if on => c.operator = request,
            Self::Operator(_) => {}
            Self::NoLiftOff => c.stuck = true,
        }
        c
    }
}

use FlightPhase::{
    Done, Following, Holding, HoveringAtGoal, Landing, LandingInPlace, RadioLost, Settling,
    TakingOff, Unlocking,
};

/// Up to cruise.
const UP: [FlightPhase; 4] = [Unlocking, TakingOff, Settling, Following];

/// The table: the fault, the phases after cruise (all but the no-lift-off case start
/// with [`UP`]), the failsafe reason's name it must show, if any.
const CASES: [(Fault, &[FlightPhase], Option<&str>); 11] = [
    (Fault::None, &[HoveringAtGoal, Landing, Done], None),
    (
        Fault::MocapLost,
        &[Holding, LandingInPlace, Done],
        Some("MocapLost"),
    ),
    (
        Fault::MocapGap(0.3),
        &[Holding, Following, HoveringAtGoal, Landing, Done],
        Some("MocapStale"),
    ),
    (
        Fault::MocapFrozen,
        &[Holding, LandingInPlace, Done],
        Some("MocapFrozen"),
    ),
    (Fault::MocapJump, &[Landing, Done], Some("PoseJump")),
    (
        Fault::RadioSilent(0.3),
        &[
            RadioLost,
            Settling,
            Following,
            HoveringAtGoal,
            Landing,
            Done,
        ],
        Some("RadioLost"),
    ),
    (
        Fault::RadioSilent(2.0),
        &[RadioLost, Landing, Done],
        Some("RadioLost"),
    ),
    (Fault::LowBattery, &[Landing, Done], Some("LowBattery")),
    (
        Fault::Operator(OperatorRequest::Land),
        &[Landing, Done],
        None,
    ),
    (Fault::Operator(OperatorRequest::StopMotors), &[Done], None),
    (Fault::NoLiftOff, &[], Some("NoLiftOff")),
];

/// The phases a case must pass through, in order.
fn expected_phases(fault: Fault, after_cruise: &[FlightPhase]) -> Vec<FlightPhase> {
    match fault {
        Fault::NoLiftOff => vec![Unlocking, TakingOff, Done],
        _ => UP.iter().chain(after_cruise).copied().collect(),
    }
}

/// What a case's flight went through: the phases entered, the failsafe reasons shown,
/// the drone's last position.
struct Flown {
    phases: Vec<FlightPhase>,
    failsafes: Vec<String>,
    end_m: [f64; 3],
}

fn fly(fault: Fault) -> Flown {
    let mission = Mission {
        goal: Goal {
            position: [2.0, 0.0],
            radius_m: 0.1,
        },
        height_m: 1.0,
        max_speed_m_s: 0.5,
        robot_radius_m: 0.05,
        mode: ReferenceMode::Trajectory,
    };
    let field = Cone {
        goal: mission.goal.position,
    };
    let mut pilot = Pilot::new(ControlConfig::default(), mission).expect("valid");
    let mut drone = [0.0, 0.0, 0.0];
    let mut last_sent: Option<MocapPose> = None;
    let mut flown = Flown {
        phases: Vec::new(),
        failsafes: Vec::new(),
        end_m: drone,
    };
    let dt = 0.01;
    for tick in 0..6000u32 {
        let t = f64::from(tick) * dt;
        let c = fault.at(t);
        let pose = MocapPose {
            t_valid_s: t,
            frame_number: tick,
            // A tenth of a millimetre of tracker noise: bit-identical poses are a
            // frozen tracker's (`MocapFrozen`), and a real one is never that still.
            position_m: [
                drone[0] + c.mocap_offset_m + 1e-4 * (f64::from(tick) * 1.7).sin(),
                drone[1] + 1e-4 * (f64::from(tick) * 2.3).cos(),
                drone[2],
            ],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            t_received_s: Some(t),
        };
        let sent = match (c.mocap_silent, c.mocap_frozen, last_sent) {
            (true, _, _) => None,
            (false, true, Some(last)) => Some(last),
            _ => Some(pose),
        };
        if sent.is_some() && !c.mocap_frozen {
            last_sent = sent;
        }
        let poses: Vec<MocapPose> = sent.into_iter().collect();
        let input = TickInput {
            battery_v: c.battery_v,
            link_silent_s: Some(c.link_silent_since_s.map_or(0.0, |s| t - s)),
            operator: c.operator,
            ..TickInput::flying(t, &poses)
        };
        let out = pilot.tick(&input, &field, &Open);
        for e in &out.events {
            if e.from != e.to {
                flown.phases.push(e.to);
            }
            if let EventCause::Failsafe(reason) = &e.cause {
                flown.failsafes.push(failsafe_name(reason));
            }
        }
        // The drone is where the reference puts it, above the floor, while a setpoint
        // that flies it goes out.
        let flying = out
            .setpoint
            .is_some_and(|s| !matches!(s, crate::link::crtp::Setpoint::Stop));
        if let (Some(r), true, false) = (out.reference, flying, c.stuck) {
            drone = [r.position_m[0], r.position_m[1], r.position_m[2].max(0.0)];
        }
        if out.phase == Done {
            break;
        }
    }
    flown.end_m = drone;
    flown
}

/// The failsafe reason's variant name.
fn failsafe_name(reason: &FailsafeReason) -> String {
    let text = format!("{reason:?}");
    text.split([' ', '{', '('])
        .next()
        .unwrap_or_default()
        .to_string()
}

#[test]
fn every_fault_goes_through_the_phases_its_table_row_names() {
    let mut wrong = Vec::new();
    for (fault, after_cruise, failsafe) in CASES {
        let flown = fly(fault);
        let expected = expected_phases(fault, after_cruise);
        if flown.phases != expected {
            wrong.push(format!(
                "{fault:?}: {:?}, expected {expected:?}",
                flown.phases
            ));
        }
        match failsafe {
            Some(reason) if !flown.failsafes.iter().any(|f| f == reason) => wrong.push(format!(
                "{fault:?}: failsafes {:?}, expected {reason}",
                flown.failsafes
            )),
            None if !flown.failsafes.is_empty() => {
                wrong.push(format!("{fault:?}: failsafes {:?}", flown.failsafes));
            }
            _ => {}
        }
    }
    assert!(wrong.is_empty(), "\n{}", wrong.join("\n"));
}

#[test]
fn a_flight_ends_on_the_floor_and_only_a_clean_one_at_the_goal() {
    for (fault, after_cruise, _) in CASES {
        let flown = fly(fault);
        if !matches!(fault, Fault::Operator(OperatorRequest::StopMotors)) {
            assert!(
                flown.end_m[2] < 0.05,
                "{fault:?}: ends at {:?}",
                flown.end_m
            );
        }
        let at_goal = (flown.end_m[0] - 2.0).hypot(flown.end_m[1]) < 0.1;
        let should = after_cruise.contains(&HoveringAtGoal);
        assert_eq!(at_goal, should, "{fault:?}: ends at {:?}", flown.end_m);
    }
}
