//! Crash safety of the paced daemon, proven in the SITL: a panic in the control step (a
//! field whose query panics) or in the mocap task (a pose filter that panics) must land
//! the drone — it ends on the floor, motors stopped, not crashed — and leave a finalized
//! flight record, readable by `groundstation replay`, that carries the panic message as a
//! failsafe event. The operator path is the daemon's own: the same `Interrupts` its
//! Ctrl-C handler presses; a first press lands, a second stops the motors at once.

use crate::flight_support;

use std::sync::Arc;
use std::time::Duration;

use flight_support::{faulty_plan, Room};
use groundstation::control::{EventCause, FailsafeReason, FlightPhase, ReferenceMode};
use groundstation::daemon::{
    fly, Endpoints, FlightSummary, Interrupts, LinkTamper, PacedHooks, PoseTamper, Record,
};
use groundstation::field::{FieldQuery, NavigationField};
use groundstation::link::LinkUri;
use groundstation::record::{read_flight, Recorder, RunMetadata};
use groundstation::scene::{ClearanceMap, Point2};

/// Faults strike here, while following (which starts ≈ 6 s after power-up), s.
const FAULT_AT_S: f64 = 7.0;
/// Truth heights below which the vehicle is on the floor, m.
const FLOOR_M: f64 = 0.05;

/// The empty room's field, panicking on every query from `from` on (a wall-clock
/// instant: the paced loop also asks a copy of its pilot before each tick, so a count
/// of queries does not say when).
struct PanickyField {
    room: Room,
    from: std::time::Instant,
}

impl NavigationField for PanickyField {
    fn query(&self, p: Point2) -> FieldQuery {
        assert!(
            std::time::Instant::now() < self.from,
            "injected field panic {FAULT_AT_S} s into the flight"
        );
        self.room.query(p)
    }
}

/// A paced SITL flight of the empty room, recorded; what it left behind.
struct Flown {
    summary: FlightSummary,
    records: Vec<Record>,
    path: std::path::PathBuf,
    _dir: tempfile::TempDir,
}

fn fly_paced(
    field: Arc<dyn NavigationField>,
    tamper: Option<PoseTamper>,
    tamper_link: Option<LinkTamper>,
    presses_at_s: &[f64],
) -> Flown {
    let room = Room::empty();
    let mut plan = faulty_plan(&room, [-1.0, -1.0], ReferenceMode::Trajectory, 5);
    plan.max_duration_s = 40.0;
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("crash.mcap");
    let recorder = Recorder::start(&path, RunMetadata::new("crash")).expect("recorder");
    let (tx, rx) = tokio::sync::broadcast::channel(1 << 16);
    let forward = recorder.sink().forward_broadcast(rx);
    let interrupts = Interrupts::default();
    let endpoints = Endpoints {
        link: LinkUri::sitl(),
        mocap: None,
        mocap_sender: None,
        status_lines: false,
        hooks: PacedHooks {
            interrupts: interrupts.clone(),
            tamper_mocap: tamper,
            tamper_link,
        },
    };
    let presses: Vec<f64> = presses_at_s.to_vec();
    let presser = std::thread::spawn(move || {
        let start = std::time::Instant::now();
        for at in presses {
            let wait = at - start.elapsed().as_secs_f64();
            std::thread::sleep(Duration::from_secs_f64(wait.max(0.0)));
            interrupts.press();
        }
    });
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let room_map: Arc<dyn ClearanceMap> = Arc::new(room);
    let summary = runtime
        .block_on(fly(plan, endpoints, field, room_map, Some(tx)))
        .expect("flight runs");
    presser.join().expect("presser");
    forward.join().expect("forwarder");
    let stats = recorder.finish().expect("record finalized");
    assert_eq!(stats.drops, 0, "records dropped");
    let log = read_flight(&path).expect("record reads back");
    assert!(log.summary.complete, "the record is finalized");
    Flown {
        summary,
        records: log.records,
        path,
        _dir: dir,
    }
}

/// The `groundstation replay` command reads the record (exit 0).
fn replays(path: &std::path::Path) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_groundstation"))
        .arg("replay")
        .arg(path)
        .output()
        .expect("runs groundstation");
    assert!(
        out.status.success(),
        "replay failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Lands after a `task` panic whose message contains `needle`, recorded.
fn landed_after_panic(f: &Flown, task: &str, needle: &str) {
    let is_panic = |cause: &EventCause| {
        matches!(cause, EventCause::Failsafe(FailsafeReason::TaskPanicked { task: t, message })
            if t == task && message.contains(needle))
    };
    let event = f
        .summary
        .events
        .iter()
        .find(|e| is_panic(&e.cause))
        .unwrap_or_else(|| panic!("no {task} panic event: {:#?}", f.summary.events));
    assert!(
        (event.t_s - FAULT_AT_S).abs() < 1.0,
        "panic handled at {}",
        event.t_s
    );
    assert!(
        f.records
            .iter()
            .any(|r| matches!(r, Record::Event { event } if is_panic(&event.cause))),
        "the record carries the panic"
    );
    let truth = f.summary.final_truth.expect("SITL truth");
    assert!(truth.position_m[2] < FLOOR_M, "on the floor: {truth:?}");
    assert!(!truth.crashed, "not crashed");
    assert_eq!(f.summary.crashed, Some(false));
    assert_eq!(f.summary.final_motor_pwm, Some([0; 4]), "motors stopped");
    assert_eq!(
        f.summary.events.last().map(|e| e.to),
        Some(FlightPhase::Done)
    );
    replays(&f.path);
}

#[test]
fn a_panic_in_the_control_step_lands_the_drone_and_is_recorded() {
    let field = Arc::new(PanickyField {
        room: Room::empty(),
        from: std::time::Instant::now() + std::time::Duration::from_secs_f64(FAULT_AT_S),
    });
    let f = fly_paced(field, None, None, &[]);
    landed_after_panic(&f, "control", "injected field panic");
}

#[test]
fn a_panic_in_the_mocap_task_lands_the_drone_and_is_recorded() {
    let tamper: PoseTamper = Arc::new(|t_s, _poses| {
        assert!(t_s < FAULT_AT_S, "injected mocap panic");
    });
    let f = fly_paced(Arc::new(Room::empty()), Some(tamper), None, &[]);
    landed_after_panic(&f, "mocap", "injected mocap panic");
}

#[test]
fn a_panic_in_the_link_task_lands_the_drone_over_the_same_link_and_is_recorded() {
    // The panic strikes while the task holds the link: the control loop takes the
    // (poisoned) link over and sends the landing itself.
    let tamper: LinkTamper = Arc::new(|t_s| {
        assert!(t_s < FAULT_AT_S, "injected link panic");
    });
    let f = fly_paced(Arc::new(Room::empty()), None, Some(tamper), &[]);
    landed_after_panic(&f, "link", "injected link panic");
}

#[test]
fn a_second_ctrl_c_stops_the_motors_at_once_in_the_paced_daemon() {
    let f = fly_paced(
        Arc::new(Room::empty()),
        None,
        None,
        &[FAULT_AT_S, FAULT_AT_S + 0.5],
    );
    let events = &f.summary.events;
    let land = events
        .iter()
        .find(|e| e.cause == EventCause::StopRequested)
        .expect("first press lands");
    assert_eq!(land.to, FlightPhase::Landing);
    let stop = events
        .iter()
        .find(|e| e.cause == EventCause::AbortRequested)
        .expect("second press stops");
    assert_eq!(stop.to, FlightPhase::Done);
    assert!(
        stop.t_s - land.t_s > 0.3 && stop.t_s - land.t_s < 0.7,
        "{land} / {stop}"
    );
    assert_eq!(f.summary.final_motor_pwm, Some([0; 4]), "motors stopped");
    let truth = f.summary.final_truth.expect("SITL truth");
    assert!(
        truth.position_m[2] > 0.3,
        "stopped at once, in the air, not after a landing: {truth:?}"
    );
    replays(&f.path);
}
