//! The Crazyradio link as the SITL models it: every transaction retried until acked, the
//! connection dead after its timeout without an ack and opened again, and a latest-only
//! uplink. A radio blackout in cruise must not end with the drone fed a backlog of
//! stale setpoints (the SITL counts the age of every setpoint the firmware acts on), and
//! heavy loss must show as delay, not as lost setpoints.

use crate::shipped_rooms;

use groundstation::control::{EventCause, FlightPhase, TickOutput};
use groundstation::daemon::{run_lockstep, FlightPlan, FlightSummary, LockstepHooks};
use groundstation::sim::{RadioReport, Sitl, TimeWindow, STALE_SETPOINT_S};
use shipped_rooms::{shipped_room, trajectory_mission, ShippedRoom};

/// Faults strike here, s: the fault matrix's cruise time.
const FAULT_AT_S: f64 = 7.0;

fn case1() -> &'static ShippedRoom {
    static ROOM: std::sync::OnceLock<ShippedRoom> = std::sync::OnceLock::new();
    ROOM.get_or_init(|| shipped_room("case1", 21, 4))
}

/// Flies start `s` of case1 with `fault` applied; the summary and what the drone saw.
fn fly(s: usize, fault: impl Fn(&mut FlightPlan)) -> (FlightSummary, RadioReport) {
    let room = case1();
    let mut plan = FlightPlan::new(trajectory_mission(&room.scene), room.starts[s]);
    plan.sim.seed = 500 + s as u64;
    plan.max_duration_s = 90.0;
    fault(&mut plan);
    let mut report = RadioReport::default();
    let mut on_tick = |sitl: &Sitl, _: &TickOutput| report = sitl.radio_report();
    let hooks = LockstepHooks {
        on_tick: Some(&mut on_tick),
        ..Default::default()
    };
    let summary = run_lockstep(&plan, &room.field, &room.scene, hooks).expect("flight runs");
    (summary, report)
}

#[test]
fn a_clean_radio_delivers_every_setpoint_fresh_and_reaches_the_goal() {
    let (summary, report) = fly(0, |_| {});
    assert!(summary.reached_goal, "{summary}");
    assert!(report.setpoints > 1000, "{report:?}");
    assert_eq!(report.stale_setpoints, 0, "{report:?}");
    assert_eq!(report.connections, 1, "{report:?}");
}

#[test]
fn after_a_blackout_shorter_than_the_timeout_no_stale_setpoint_reaches_the_drone() {
    // 0.5 s: the connection lives through it, resending the packet on the air. A FIFO
    // would resend the setpoint of 7.0 s until 7.5 s and then replay the backlog; the
    // latest-only uplink swaps in the newest setpoint at every resend.
    for s in 0..2 {
        let (summary, report) = fly(s, |p| {
            p.sim.radio.burst_losses = vec![TimeWindow::lasting(FAULT_AT_S, 0.5)];
        });
        assert_eq!(report.connections, 1, "start {s}: {report:?}");
        assert_eq!(report.stale_setpoints, 0, "start {s}: {report:?}");
        assert!(
            report.max_setpoint_age_s <= STALE_SETPOINT_S,
            "start {s}: {report:?}"
        );
        assert!(report.setpoints > 1000, "start {s}: {report:?}, {summary}");
    }
}

#[test]
fn a_blackout_past_the_timeout_kills_the_connection_and_the_link_reconnects() {
    for s in 0..2 {
        let (summary, report) = fly(s, |p| {
            p.sim.radio.burst_losses = vec![TimeWindow::lasting(FAULT_AT_S, 1.5)];
        });
        // No ack for 1 s: the connection died; the link opened new ones until the air
        // came back, and the ground's landing went through the last of them (the link
        // came back after `radio_resume_within_s`, so it lands rather than resumes).
        assert!(report.connections >= 2, "start {s}: {report:?}");
        assert!(summary.link.link_deaths >= 1, "start {s}: {summary}");
        assert_eq!(report.stale_setpoints, 0, "start {s}: {report:?}");
        let back = summary
            .events
            .iter()
            .find(|e| e.cause == EventCause::Recovered && e.from == FlightPhase::RadioLost)
            .unwrap_or_else(|| panic!("start {s}: never taken back\n{summary}"));
        assert!(back.t_s >= FAULT_AT_S + 1.5, "start {s}: {back}");
        assert_eq!(back.to, FlightPhase::Landing, "start {s}: {back}");
        assert!(
            summary
                .events
                .last()
                .is_some_and(|e| e.to == FlightPhase::Done),
            "start {s}: {summary}"
        );
        assert_eq!(summary.crashed, Some(false), "start {s}: {summary}");
    }
}

#[test]
fn heavy_loss_shows_as_delay_not_as_lost_setpoints() {
    let (summary, report) = fly(1, |p| p.sim.radio.loss_probability = 0.5);
    // A try gets through with 0.25; a transaction (four tries) with 68 %: setpoints are
    // delayed by resends, and a newer one replaces a resent one, so none grows old.
    assert!(summary.reached_goal, "{summary}");
    assert_eq!(report.stale_setpoints, 0, "{report:?}");
    assert_eq!(
        report.connections, 1,
        "the link never timed out: {report:?}"
    );
}
