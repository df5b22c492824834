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

/// A case: its name, what goes wrong at time t, the phases it must go through after the
/// start (`WaitingForMocap`), and the failsafe reason's name it must show, if any.
struct Case {
    name: &'static str,
    script: fn(f64) -> Conditions,
    phases: &'static [FlightPhase],
    failsafe: Option<&'static str>,
}

/// The fault time of every case: in cruise (following from ~6.3 s, to the goal ~12 s).
const FAULT_S: f64 = 8.0;

fn after(t: f64, from: f64, c: Conditions) -> Conditions {
    if t >= from {
        c
    } else {
        Conditions::default()
    }
}

use FlightPhase::{
    Done, Following, Holding, HoveringAtGoal, Landing, LandingInPlace, RadioLost, Settling,
    TakingOff, Unlocking,
};

const NORMAL: &[FlightPhase] = &[
    Unlocking,
    TakingOff,
    Settling,
    Following,
    HoveringAtGoal,
    Landing,
    Done,
];

fn cases() -> Vec<Case> {
    vec![
        Case {
            name: "a clean flight",
            script: |_| Conditions::default(),
            phases: NORMAL,
            failsafe: None,
        },
        Case {
            name: "mocap lost for good in cruise",
            script: |t| {
                after(
                    t,
                    FAULT_S,
                    Conditions {
                        mocap_silent: true,
                        ..Conditions::default()
                    },
                )
            },
            phases: &[
                Unlocking,
                TakingOff,
                Settling,
                Following,
                Holding,
                LandingInPlace,
                Done,
            ],
            failsafe: Some("MocapLost"),
        },
        Case {
            name: "mocap gone 0.3 s in cruise",
            script: |t| Conditions {
                mocap_silent: (FAULT_S..FAULT_S + 0.3).contains(&t),
                ..Conditions::default()
            },
            phases: &[
                Unlocking,
                TakingOff,
                Settling,
                Following,
                Holding,
                Following,
                HoveringAtGoal,
                Landing,
                Done,
            ],
            failsafe: Some("MocapStale"),
        },
        Case {
            name: "a frozen tracker in cruise",
            script: |t| {
                after(
                    t,
                    FAULT_S,
                    Conditions {
                        mocap_frozen: true,
                        ..Conditions::default()
                    },
                )
            },
            phases: &[
                Unlocking,
                TakingOff,
                Settling,
                Following,
                Holding,
                LandingInPlace,
                Done,
            ],
            failsafe: Some("MocapFrozen"),
        },
        Case {
            name: "a tracker jump in cruise",
            script: |t| Conditions {
                mocap_offset_m: if (FAULT_S..FAULT_S + 0.011).contains(&t) {
                    1.0
                } else {
                    0.0
                },
                ..Conditions::default()
            },
            phases: &[Unlocking, TakingOff, Settling, Following, Landing, Done],
            failsafe: Some("PoseJump"),
        },
        Case {
            name: "the radio silent 0.3 s in cruise",
            script: |t| Conditions {
                link_silent_since_s: (FAULT_S..FAULT_S + 0.3).contains(&t).then_some(FAULT_S),
                ..Conditions::default()
            },
            phases: &[
                Unlocking,
                TakingOff,
                Settling,
                Following,
                RadioLost,
                Settling,
                Following,
                HoveringAtGoal,
                Landing,
                Done,
            ],
            failsafe: Some("RadioLost"),
        },
        Case {
            name: "the radio silent 2 s in cruise",
            script: |t| Conditions {
                link_silent_since_s: (FAULT_S..FAULT_S + 2.0).contains(&t).then_some(FAULT_S),
                ..Conditions::default()
            },
            phases: &[
                Unlocking, TakingOff, Settling, Following, RadioLost, Landing, Done,
            ],
            failsafe: Some("RadioLost"),
        },
        Case {
            name: "a low battery in cruise",
            script: |t| {
                after(
                    t,
                    FAULT_S,
                    Conditions {
                        battery_v: Some(3.0),
                        ..Conditions::default()
                    },
                )
            },
            phases: &[Unlocking, TakingOff, Settling, Following, Landing, Done],
            failsafe: Some("LowBattery"),
        },
        Case {
            name: "the operator asks to land in cruise",
            script: |t| {
                after(
                    t,
                    FAULT_S,
                    Conditions {
                        operator: OperatorRequest::Land,
                        ..Conditions::default()
                    },
                )
            },
            phases: &[Unlocking, TakingOff, Settling, Following, Landing, Done],
            failsafe: None,
        },
        Case {
            name: "the operator stops the motors in cruise",
            script: |t| {
                after(
                    t,
                    FAULT_S,
                    Conditions {
                        operator: OperatorRequest::StopMotors,
                        ..Conditions::default()
                    },
                )
            },
            phases: &[Unlocking, TakingOff, Settling, Following, Done],
            failsafe: None,
        },
        Case {
            name: "a drone that never lifts off",
            script: |_| Conditions {
                stuck: true,
                ..Conditions::default()
            },
            phases: &[Unlocking, TakingOff, Done],
            failsafe: Some("NoLiftOff"),
        },
    ]
}

/// What a case's flight went through: the phases entered, the failsafe reasons shown,
/// the drone's last position.
struct Flown {
    phases: Vec<FlightPhase>,
    failsafes: Vec<String>,
    end_m: [f64; 3],
}

fn fly(script: fn(f64) -> Conditions) -> Flown {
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
        let c = script(t);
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
    for case in cases() {
        let flown = fly(case.script);
        if flown.phases != case.phases {
            wrong.push(format!(
                "{}: {:?}, expected {:?}",
                case.name, flown.phases, case.phases
            ));
        }
        if let Some(reason) = case.failsafe {
            if !flown.failsafes.iter().any(|f| f == reason) {
                wrong.push(format!(
                    "{}: failsafes {:?}, expected {reason}",
                    case.name, flown.failsafes
                ));
            }
        } else if !flown.failsafes.is_empty() {
            wrong.push(format!("{}: failsafes {:?}", case.name, flown.failsafes));
        }
    }
    assert!(wrong.is_empty(), "\n{}", wrong.join("\n"));
}

#[test]
fn a_flight_ends_on_the_floor_and_only_a_clean_one_at_the_goal() {
    for case in cases() {
        let flown = fly(case.script);
        let stops_in_the_air = case.name.contains("stops the motors");
        if !stops_in_the_air {
            assert!(
                flown.end_m[2] < 0.05,
                "{}: ends at {:?}",
                case.name,
                flown.end_m
            );
        }
        let at_goal = (flown.end_m[0] - 2.0).hypot(flown.end_m[1]) < 0.1;
        let should = case.phases.contains(&HoveringAtGoal);
        assert_eq!(at_goal, should, "{}: ends at {:?}", case.name, flown.end_m);
    }
}
