//! Every failsafe, triggered in the SITL and observed: the event with its reason, and what
//! the vehicle then does (hold and resume, land in place, brake and hover, firmware
//! watchdog). Flights start in the analytic empty room; faults are injected through the
//! simulator's fault model or by tampering with the poses the pilot receives.

use crate::flight_support;

use flight_support::{faulty_plan, Room};
use std::sync::{Arc, Mutex};

use groundstation::control::{
    EventCause, FailsafeReason, FlightEvent, FlightPhase, ReferenceMode, TickOutput,
};
use groundstation::daemon::{run_lockstep, FlightPlan, FlightSummary, Interrupts, LockstepHooks};
use groundstation::field::{FieldQuery, NavigationField};
use groundstation::link::crtp::{supervisor_command, SUPERVISOR_EMERGENCY_STOP};
use groundstation::link::params::{parse_params, push_params, PushTiming, DEFAULT_PARAMS_TOML};
use groundstation::link::{Link, LinkError};
use groundstation::mocap::MocapPose;
use groundstation::scene::{ClearanceMap, Point2};
use groundstation::sim::app::AppConfig;
use groundstation::sim::{SimConfig, Sitl, SitlLink, TimeWindow, WatchdogLevel};

/// Following starts ≈ 6 s after power-up (unlock + take-off + settle); faults start here.
const FAULT_AT_S: f64 = 8.0;
const START: Point2 = [-1.0, -1.0];

fn plan(mode: ReferenceMode) -> FlightPlan {
    faulty_plan(&Room::empty(), START, mode, 7)
}

struct Flight {
    summary: FlightSummary,
    /// Truth position at each tick.
    path: Vec<(f64, [f64; 3])>,
    watchdog: Vec<WatchdogLevel>,
    locked: bool,
    /// The supervisor's state at the last tick.
    supervisor: groundstation::sim::supervisor::SupervisorState,
    /// When the supervisor's emergency-stop watchdog stopped the motors, s.
    estop_tripped_s: Option<f64>,
    /// Packets the emulated firmware could not decode (a NaN external pose among them).
    packets_rejected: u64,
}

#[allow(clippy::type_complexity)] // one optional callback
fn fly(
    plan: &FlightPlan,
    field: &dyn NavigationField,
    room: &dyn ClearanceMap,
    tamper: Option<&mut dyn FnMut(f64, &mut Vec<MocapPose>)>,
    stop_at_s: Option<f64>,
) -> Flight {
    let mut path = Vec::new();
    let mut watchdog = Vec::new();
    let mut locked = false;
    let mut supervisor = groundstation::sim::supervisor::SupervisorState::ReadyToFly;
    let mut estop_tripped_s = None;
    let mut packets_rejected = 0;
    let mut on_tick = |sitl: &groundstation::sim::Sitl,
                       _out: &groundstation::control::TickOutput| {
        path.push((sitl.time_s(), sitl.truth().position_m.into()));
        let fw = sitl.firmware();
        if watchdog.last() != Some(&fw.watchdog) {
            watchdog.push(fw.watchdog);
        }
        locked = fw.locked;
        supervisor = fw.supervisor;
        estop_tripped_s = fw.estop_watchdog_tripped_s;
        packets_rejected = fw.packets_rejected;
    };
    let mut tamper = tamper;
    let mut tamper_local = |t: f64, poses: &mut Vec<MocapPose>| {
        if let Some(f) = tamper.as_mut() {
            f(t, poses);
        }
    };
    let hooks = LockstepHooks {
        tamper_mocap: Some(&mut tamper_local),
        on_tick: Some(&mut on_tick),
        stop_at_s,
        ..Default::default()
    };
    let summary = run_lockstep(plan, field, room, hooks).expect("flight runs");
    Flight {
        summary,
        path,
        watchdog,
        locked,
        supervisor,
        estop_tripped_s,
        packets_rejected,
    }
}

fn failsafe_event(s: &FlightSummary, pred: impl Fn(&FailsafeReason) -> bool) -> &FlightEvent {
    s.events
        .iter()
        .find(|e| match &e.cause {
            EventCause::Failsafe(r) => pred(r),
            _ => false,
        })
        .unwrap_or_else(|| panic!("failsafe not observed; events:\n{s}\n{:#?}", s.events))
}

fn position_at(f: &Flight, t: f64) -> [f64; 3] {
    f.path
        .iter()
        .find(|(ts, _)| *ts >= t)
        .map_or(f.path[f.path.len() - 1].1, |(_, p)| *p)
}

fn landed_safely(f: &Flight) {
    let end = f.path[f.path.len() - 1].1;
    assert!(end[2] < 0.05, "ends on the floor, got z = {}", end[2]);
    assert_eq!(f.summary.crashed, Some(false), "{}", f.summary);
    assert!(f
        .summary
        .events
        .last()
        .is_some_and(|e| e.to == FlightPhase::Done));
}

#[test]
fn stale_mocap_holds_then_resumes_and_still_reaches_the_goal() {
    let mut plan = plan(ReferenceMode::Trajectory);
    plan.sim.mocap.dropout_windows = vec![TimeWindow {
        start_s: FAULT_AT_S,
        end_s: FAULT_AT_S + 0.3,
    }];
    let f = fly(&plan, &Room::empty(), &Room::empty(), None, None);
    let hold = failsafe_event(&f.summary, |r| {
        matches!(r, FailsafeReason::MocapStale { .. })
    });
    assert_eq!(hold.to, FlightPhase::Holding);
    let resumed = f
        .summary
        .events
        .iter()
        .find(|e| e.cause == EventCause::Recovered)
        .expect("recovers");
    assert_eq!(resumed.to, FlightPhase::Following);
    assert!(resumed.t_s - hold.t_s < 0.4);
    // Hovering on the dead-reckoned estimate keeps it within a few cm of where it was.
    let drift = {
        let (a, b) = (position_at(&f, hold.t_s), position_at(&f, resumed.t_s));
        (a[0] - b[0]).hypot(a[1] - b[1])
    };
    assert!(drift < 0.1, "drift {drift}");
    assert!(f.summary.goal_error_m < 0.1, "{}", f.summary);
    landed_safely(&f);
}

#[test]
fn lost_mocap_lands_in_place() {
    let mut plan = plan(ReferenceMode::Trajectory);
    plan.sim.mocap.dropout_windows = vec![TimeWindow {
        start_s: FAULT_AT_S,
        end_s: 1e6,
    }];
    let f = fly(&plan, &Room::empty(), &Room::empty(), None, None);
    failsafe_event(&f.summary, |r| {
        matches!(r, FailsafeReason::MocapStale { .. })
    });
    let land = failsafe_event(
        &f.summary,
        |r| matches!(r, FailsafeReason::MocapLost { age_s } if *age_s > 0.5),
    );
    assert_eq!(land.to, FlightPhase::LandingInPlace);
    let (a, b) = (position_at(&f, land.t_s), f.path[f.path.len() - 1].1);
    assert!(
        (a[0] - b[0]).hypot(a[1] - b[1]) < 0.3,
        "lands near where mocap was lost: {a:?} → {b:?}"
    );
    assert!(!f.summary.reached_goal);
    landed_safely(&f);
}

fn tampered_flight(corrupt: fn(&mut MocapPose)) -> Flight {
    let mut done = false;
    let mut tamper = |t: f64, poses: &mut Vec<MocapPose>| {
        if t >= FAULT_AT_S && !done {
            if let Some(p) = poses.first_mut() {
                corrupt(p);
                done = true;
            }
        }
    };
    fly(
        &plan(ReferenceMode::Trajectory),
        &Room::empty(),
        &Room::empty(),
        Some(&mut tamper),
        None,
    )
}

#[test]
fn a_pose_jump_lands_under_mocap_where_it_struck() {
    let f = tampered_flight(|p| p.position_m[0] += 0.4);
    let e = failsafe_event(
        &f.summary,
        |r| matches!(r, FailsafeReason::PoseJump { jump_m } if *jump_m > 0.3),
    );
    // The bad frame is rejected and the tracker still trusted: a controlled landing
    // under mocap, not a blind one on dead reckoning.
    assert_eq!(e.to, FlightPhase::Landing);
    landed_near_the_fault(&f);
}

/// Ends on the floor within 0.35 m (a braking distance from cruise) of where it was at
/// the fault.
fn landed_near_the_fault(f: &Flight) {
    let (a, b) = (position_at(f, FAULT_AT_S), f.path[f.path.len() - 1].1);
    assert!(
        (a[0] - b[0]).hypot(a[1] - b[1]) < 0.35,
        "lands near where the fault struck: {a:?} → {b:?}"
    );
    landed_safely(f);
}

#[test]
fn a_nan_pose_lands_under_mocap_where_it_struck() {
    let f = tampered_flight(|p| p.position_m[1] = f64::NAN);
    let e = failsafe_event(&f.summary, |r| *r == FailsafeReason::PoseNotFinite);
    assert_eq!(e.to, FlightPhase::Landing);
    // The rejected pose never reached the drone's estimator (a real Kalman filter would
    // have taken the NaN; the emulation's decoder refuses it and counts it).
    assert_eq!(f.packets_rejected, 0);
    landed_near_the_fault(&f);
}

/// A permanent blackout in cruise on stock firmware (no failsafe app).
fn stock_firmware_blackout(estop_watchdog: bool) -> Flight {
    stock_firmware_blackout_on(estop_watchdog, groundstation::sim::CRTP_PROTOCOL_VERSION)
}

/// [`stock_firmware_blackout`] on a firmware that speaks CRTP protocol `version`.
fn stock_firmware_blackout_on(estop_watchdog: bool, version: i32) -> Flight {
    let mut plan = plan(ReferenceMode::Trajectory);
    plan.sim.onboard_app = false;
    plan.sim.protocol_version = version;
    // The push reads the protocol version, which picks the watchdog's path.
    plan.params = parse_params(DEFAULT_PARAMS_TOML).expect("shipped params");
    plan.control.failsafe.estop_watchdog = estop_watchdog;
    plan.sim.radio.burst_losses = vec![TimeWindow::from_on(FAULT_AT_S)];
    let f = fly(&plan, &Room::empty(), &Room::empty(), None, None);
    let e = failsafe_event(&f.summary, |r| {
        matches!(r, FailsafeReason::RadioLost { .. })
    });
    assert_eq!(e.to, FlightPhase::RadioLost);
    assert!(e.t_s >= FAULT_AT_S + 0.1 && e.t_s < FAULT_AT_S + 0.2, "{e}");
    assert!(f.locked, "the supervisor locks after a cut in flight");
    f
}

#[test]
fn on_stock_firmware_a_dead_ground_is_cut_by_the_estop_watchdog_after_one_second() {
    // The last keep-alive got through just before the blackout: the watchdog stops the
    // motors 1 s later, in the air, where the commander's watchdog would only have
    // levelled out (0.5 s) and cut at 2 s.
    let f = stock_firmware_blackout(true);
    let cut = cut_a_second_after_the_fault(&f);
    assert!(position_at(&f, cut)[2] > 0.5, "it was flying when cut");
}

/// When the e-stop watchdog of `f` stopped the motors: 1 s after the last notification,
/// which got through just before the fault.
fn cut_a_second_after_the_fault(f: &Flight) -> f64 {
    let cut = f
        .estop_tripped_s
        .expect("the e-stop watchdog cut the motors");
    assert!(
        (FAULT_AT_S + 0.98..FAULT_AT_S + 1.03).contains(&cut),
        "cut at {cut:.3} s"
    );
    cut
}

#[test]
fn a_firmware_older_than_the_supervisor_port_gets_its_estop_watchdog_by_the_localization_port() {
    // Protocol 10 (releases 2025.09 and 2025.12) has no supervisor port: the ground feeds
    // the watchdog as localization type 4, and the cut comes 1 s after the last one, as
    // on 2026.08.
    // Fed on port 9, it would never have been armed, and the drone would fly on to the
    // commander's 2 s cut.
    cut_a_second_after_the_fault(&stock_firmware_blackout_on(true, 10));
}

#[test]
fn on_stock_firmware_without_the_estop_watchdog_radio_loss_ends_in_the_commanders_cut() {
    // Without the app the firmware levels out after 500 ms without setpoints, then cuts
    // and locks at 2 s: the vehicle falls.
    let f = stock_firmware_blackout(false);
    assert_eq!(f.estop_tripped_s, None);
    assert_eq!(
        f.watchdog,
        vec![
            WatchdogLevel::Fresh,
            WatchdogLevel::LevelOut,
            WatchdogLevel::Shutdown
        ]
    );
}

#[test]
fn with_the_failsafe_app_radio_loss_for_good_stops_and_lands_on_board() {
    let mut plan = plan(ReferenceMode::Trajectory);
    plan.sim.radio.burst_losses = vec![TimeWindow::from_on(FAULT_AT_S)];
    let f = fly(&plan, &Room::empty(), &Room::empty(), None, None);
    let e = failsafe_event(&f.summary, |r| {
        matches!(r, FailsafeReason::RadioLost { .. })
    });
    assert_eq!(e.to, FlightPhase::RadioLost);
    // The high-level commander's setpoints keep the commander's watchdog fresh: no
    // level-out, no cut; the app feeds the emergency-stop watchdog while it stops and
    // lands, so that one runs out only after touchdown, with the motors already off.
    assert_eq!(f.watchdog, vec![WatchdogLevel::Fresh], "{}", f.summary);
    assert_eq!(f.summary.final_motor_pwm, Some([0; 4]));
    let cut = f.estop_tripped_s.unwrap_or_else(|| {
        panic!(
            "the flight runs on past touchdown: the e-stop watchdog runs out ({:?} at {:.2} s)\n{}",
            f.supervisor,
            f.path.last().map_or(0.0, |p| p.0),
            f.summary
        )
    });
    assert!(
        position_at(&f, cut - 0.05)[2] < 0.05,
        "the e-stop watchdog ran out at {cut:.2} s, before touchdown"
    );
    // On its way to the lock (free fall, then locked at the next 25 Hz tick) when the
    // flight ends: a reboot before the next flight.
    use groundstation::sim::supervisor::SupervisorState as S;
    assert!(
        matches!(f.supervisor, S::ExceptFreeFall | S::Locked),
        "{:?} at the end (e-stop watchdog out at {cut:.2} s, the flight ran to {:.2} s)",
        f.supervisor,
        f.path.last().map_or(0.0, |p| p.0)
    );
    landed_safely(&f);
    // It landed within a brake distance of where the link went: the app's handover
    // silence at cruise speed, then its stop (v·T/2), plus 0.1 m of drift while it
    // landed without poses.
    let app = AppConfig::default();
    let v = plan.mission.max_speed_m_s;
    let brake_m = v * f64::from(app.handover_ms) / 1000.0 + 0.5 * v * app.stop_duration_s(v);
    let at = position_at(&f, FAULT_AT_S);
    let end = f.path[f.path.len() - 1].1;
    let moved = (end[0] - at[0]).hypot(end[1] - at[1]);
    assert!(
        moved < brake_m + 0.1,
        "landed {moved:.3} m from {at:?} (brake distance {brake_m:.3} m)"
    );
}

/// The empty room's field, but undefined (outside the planned free space) for x > 0.
struct Truncated(Room);

impl NavigationField for Truncated {
    fn query(&self, p: Point2) -> FieldQuery {
        if p[0] > 0.0 {
            FieldQuery::Outside { distance_m: p[0] }
        } else {
            self.0.query(p)
        }
    }
}

#[test]
fn leaving_the_planned_free_space_brakes_and_hovers() {
    let room = Room::empty();
    let f = fly(
        &plan(ReferenceMode::Reactive),
        &Truncated(room),
        &room,
        None,
        None,
    );
    let e = failsafe_event(&f.summary, |r| {
        matches!(r, FailsafeReason::LeftFreeSpace { .. })
    });
    assert_eq!(e.to, FlightPhase::Braking);
    let at = position_at(&f, e.t_s);
    assert!(
        at[0] > -0.05 && at[0] < 0.1,
        "brakes at the edge of the field: {at:?}"
    );
    // Two seconds later it hovers: nearly still, close to where it braked.
    let (p1, p2) = (position_at(&f, e.t_s + 2.0), position_at(&f, e.t_s + 2.5));
    assert!(
        (p1[0] - p2[0]).hypot(p1[1] - p2[1]) < 0.04,
        "hovering: {p1:?} {p2:?}"
    );
    assert!((p1[0] - at[0]).hypot(p1[1] - at[1]) < 0.15);
    landed_safely(&f);
}

/// The empty room with a true obstacle the field does not know: a wall at y = −0.3.
struct HiddenWall;

impl ClearanceMap for HiddenWall {
    fn clearance_m(&self, p: Point2) -> f64 {
        Room::empty().clearance_m(p).min((p[1] + 0.3).abs())
    }
}

#[test]
fn clearance_below_the_margin_brakes_and_hovers() {
    let f = fly(
        &plan(ReferenceMode::Trajectory),
        &Room::empty(),
        &HiddenWall,
        None,
        None,
    );
    let e = failsafe_event(
        &f.summary,
        |r| matches!(r, FailsafeReason::ClearanceLow { clearance_m } if *clearance_m < 0.06),
    );
    assert_eq!(e.to, FlightPhase::Braking);
    assert!(
        f.summary.min_clearance_m > 0.0,
        "stops before the wall: {}",
        f.summary
    );
    landed_safely(&f);
}

#[test]
fn low_battery_lands() {
    let mut plan = plan(ReferenceMode::Trajectory);
    // A nearly empty battery: the voltage under load sags below 3.2 V within seconds.
    plan.sim.quad.battery_capacity_mah = 6.0;
    let f = fly(&plan, &Room::empty(), &Room::empty(), None, None);
    let e = failsafe_event(
        &f.summary,
        |r| matches!(r, FailsafeReason::LowBattery { voltage_v } if *voltage_v < 3.2),
    );
    assert_eq!(e.to, FlightPhase::Landing);
    landed_safely(&f);
}

#[test]
fn an_operator_stop_lands_at_once() {
    let f = fly(
        &plan(ReferenceMode::Reactive),
        &Room::empty(),
        &Room::empty(),
        None,
        Some(FAULT_AT_S),
    );
    let e = f
        .summary
        .events
        .iter()
        .find(|e| e.cause == EventCause::StopRequested)
        .expect("stop seen");
    assert_eq!(e.to, FlightPhase::Landing);
    assert!((e.t_s - FAULT_AT_S).abs() < 0.02);
    assert!(f.summary.failsafes.is_empty());
    landed_safely(&f);
}

#[test]
fn a_second_ctrl_c_latches_the_supervisors_emergency_stop() {
    let plan = plan(ReferenceMode::Trajectory);
    let interrupts = Interrupts::default();
    let mut following_since = None;
    let mut presses = 0;
    let mut end = None;
    let mut on_tick = |sitl: &Sitl, out: &TickOutput| {
        let t = sitl.time_s();
        if out.phase == FlightPhase::Following && following_since.is_none() {
            following_since = Some(t);
        }
        if following_since.is_some_and(|t0| t >= t0 + 1.0 + 0.3 * f64::from(presses)) && presses < 2
        {
            interrupts.press();
            presses += 1;
        }
        let fw = sitl.firmware();
        end = Some((fw.emergency_stopped, fw.locked, fw.motor_pwm));
    };
    let hooks = LockstepHooks {
        on_tick: Some(&mut on_tick),
        interrupts: Some(interrupts.clone()),
        ..Default::default()
    };
    let summary = run_lockstep(&plan, &Room::empty(), &Room::empty(), hooks).expect("flies");
    assert!(summary
        .events
        .iter()
        .any(|e| e.cause == EventCause::AbortRequested));
    // The stop is the supervisor's: latched, motors off, until a reboot.
    assert_eq!(end, Some((true, true, [0; 4])), "{summary}");
    // The ground saw it: the supervisor's state and the console say so.
    let last = summary.supervisor.last().expect("supervisor states read");
    assert_eq!(last.state(), "locked", "{summary}");
    assert!(
        summary
            .console
            .iter()
            .any(|c| c.line.contains("Locked, reboot required")),
        "{summary}"
    );
}

#[test]
fn a_locked_drone_is_refused_before_anything_is_written() {
    let sitl = Arc::new(Mutex::new(Sitl::new(SimConfig::default())));
    let mut link = SitlLink::new(sitl.clone());
    let stop = supervisor_command(SUPERVISOR_EMERGENCY_STOP, &[]).to_bytes();
    link.send(0.0, &stop).expect("sent");
    // Two of the supervisor's 25 Hz ticks: free fall, then locked.
    sitl.lock().expect("sitl").advance_to(0.1);
    assert!(sitl.lock().expect("sitl").firmware().locked);
    let params = parse_params(DEFAULT_PARAMS_TOML).expect("shipped params");
    let mut wait = || {
        let mut s = sitl.lock().expect("sitl");
        let t = s.time_s() + 0.001;
        s.advance_to(t);
        t
    };
    let err = push_params(&mut link, &params, &mut wait, PushTiming::default())
        .expect_err("a locked drone cannot fly");
    assert!(
        matches!(&err, LinkError::CannotFly { reason } if reason.contains("locked")),
        "{err}"
    );
}

#[test]
fn a_platform_that_needs_arming_is_armed_on_connect_and_flies() {
    let mut plan = plan(ReferenceMode::Trajectory);
    plan.sim.requires_arming = true;
    // Without the arming request its motors never run: the take-off ends on the floor,
    // and the ground stops there instead of flying its reference away.
    let f = fly(&plan, &Room::empty(), &Room::empty(), None, None);
    assert!(!f.summary.reached_goal);
    let e = failsafe_event(
        &f.summary,
        |r| matches!(r, FailsafeReason::NoLiftOff { height_m } if *height_m < 0.05),
    );
    assert_eq!(e.to, FlightPhase::Done);
    plan.params = parse_params(DEFAULT_PARAMS_TOML).expect("shipped params");
    let f = fly(&plan, &Room::empty(), &Room::empty(), None, None);
    assert!(f.summary.reached_goal, "{}", f.summary);
}
