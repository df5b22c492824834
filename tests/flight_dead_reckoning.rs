//! Blind flight when mocap goes silent in cruise: the pilot holds, then lands in place.
//! By default on the ground's own dead reckoning in angle mode
//! (`BlindFlight::GroundAngle`), which integrates the
//! acceleration its angle setpoints produce, the firmware reaching a commanded tilt through
//! its angle loop's lag (`EstimatorConfig::attitude_lag_s`), whose model keeps that
//! prediction within a few centimetres of the truth in the emulation. Flown lock-step in
//! both rooms from the fault matrix's 20 starts each, mocap cut for good at 7 s (cruise);
//! and on the drone's own estimate (`BlindFlight::Onboard`, position setpoints).

use crate::shipped_rooms;

use groundstation::control::{BlindFlight, TickOutput};
use groundstation::daemon::{run_lockstep, FlightPlan, LockstepHooks};
use groundstation::scene::ClearanceMap;
use groundstation::sim::{Sitl, TimeWindow};
use rayon::prelude::*;
use shipped_rooms::{shipped_room, trajectory_mission, ShippedRoom};

/// Mocap goes silent here, s: following starts ≈ 6 s after power-up.
const CUT_AT_S: f64 = 7.0;
/// Truth heights below which the vehicle is on the floor, m.
const FLOOR_M: f64 = 0.05;

/// A room with the fault matrix's seed for its flights.
struct Room {
    shipped: ShippedRoom,
    seed: u64,
}

/// The fault matrix's rooms and starts (`tests/flight_fault_matrix.rs`).
fn rooms() -> Vec<Room> {
    [("case1", 21, 31), ("case2", 22, 32)]
        .into_iter()
        .map(|(name, start_seed, seed)| Room {
            shipped: shipped_room(name, start_seed, 20),
            seed,
        })
        .collect()
}

/// What one blind flight did, m: the largest horizontal gap between the ground's
/// prediction and the truth while flying blind in the air, the smallest true clearance,
/// and how far from where it was when mocap went it landed (truth, horizontal).
struct Blind {
    error_m: f64,
    clearance_m: f64,
    drift_m: f64,
}

/// One blind flight from start `s` of `room`, its plan changed by `adjust`.
fn blind_flight(room: &Room, s: usize, adjust: &(dyn Fn(&mut FlightPlan) + Sync)) -> Blind {
    let scene = &room.shipped.scene;
    let mut plan = FlightPlan::new(trajectory_mission(scene), room.shipped.starts[s]);
    plan.sim.seed = room.seed * 10_000 + s as u64;
    plan.max_duration_s = 90.0;
    plan.sim.mocap.dropout_windows = vec![TimeWindow::from_on(CUT_AT_S)];
    adjust(&mut plan);
    let (mut error_m, mut clearance_m) = (0.0_f64, f64::INFINITY);
    let (mut at_cut, mut last) = (None, [0.0; 3]);
    let mut on_tick = |sitl: &Sitl, out: &TickOutput| {
        let p: [f64; 3] = sitl.truth().position_m.into();
        if sitl.time_s() >= CUT_AT_S && at_cut.is_none() {
            at_cut = Some(p);
        }
        last = p;
        if p[2] <= FLOOR_M {
            return;
        }
        clearance_m = clearance_m.min(scene.clearance_m([p[0], p[1]]));
        if let Some(e) = out.estimate.as_ref().filter(|_| out.dead_reckoning) {
            error_m = error_m.max((e.position_m[0] - p[0]).hypot(e.position_m[1] - p[1]));
        }
    };
    let hooks = LockstepHooks {
        on_tick: Some(&mut on_tick),
        ..Default::default()
    };
    run_lockstep(&plan, &room.shipped.field, scene, hooks).expect("flight runs");
    let cut = at_cut.expect("the flight outlasts the cut");
    assert!(
        last[2] <= FLOOR_M,
        "start {s}: not on the floor at the end: {last:?}"
    );
    Blind {
        error_m,
        clearance_m,
        drift_m: (last[0] - cut[0]).hypot(last[1] - cut[1]),
    }
}

/// Every start of `room`, blind from the cut, `adjust` changing each plan.
fn sweep(room: &Room, adjust: &(dyn Fn(&mut FlightPlan) + Sync)) -> Vec<Blind> {
    (0..room.shipped.starts.len())
        .into_par_iter()
        .map(|s| blind_flight(room, s, adjust))
        .collect()
}

/// The median of `values`.
fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// The smallest clearance over `flights`.
fn least_clearance(flights: &[Blind]) -> f64 {
    flights
        .iter()
        .map(|f| f.clearance_m)
        .fold(f64::INFINITY, f64::min)
}

/// Every blind landing in `room` stayed a robot radius from every obstacle.
fn assert_clear_of_obstacles(room: &Room, flights: &[Blind]) {
    let clearance = least_clearance(flights);
    assert!(
        clearance >= room.shipped.scene.flight.robot_radius_m,
        "{}: a blind landing came within {clearance} m of an obstacle",
        room.shipped.scene.name
    );
}

#[test]
fn modelling_the_angle_loop_lag_keeps_blind_landings_on_their_prediction_and_off_obstacles() {
    let default_lag = groundstation::control::EstimatorConfig::default().attitude_lag_s;
    let ground_angle = |lag: f64| {
        move |plan: &mut FlightPlan| {
            plan.control.failsafe.blind_flight = BlindFlight::GroundAngle;
            plan.control.estimator.attitude_lag_s = lag;
        }
    };
    for room in rooms() {
        let flights = sweep(&room, &ground_angle(default_lag));
        let lagged = median(flights.iter().map(|f| f.error_m).collect());
        let clearance = least_clearance(&flights);
        let instant = median(
            sweep(&room, &ground_angle(1e-3))
                .iter()
                .map(|f| f.error_m)
                .collect(),
        );
        println!(
            "{}: median worst prediction error {lagged:.3} m with the {default_lag} s lag, \
             {instant:.3} m without; min clearance {clearance:.3} m",
            room.shipped.scene.name
        );
        assert!(
            lagged < 0.07,
            "{}: median prediction error {lagged}",
            room.shipped.scene.name
        );
        assert!(
            lagged < 0.8 * instant,
            "{}: the lag model does not help: {lagged} vs {instant}",
            room.shipped.scene.name
        );
        assert_clear_of_obstacles(&room, &flights);
    }
}

#[test]
fn on_its_own_estimate_the_drone_lands_near_where_mocap_went_and_off_obstacles() {
    // Position setpoints, flown by the firmware on its estimate.
    let onboard = |plan: &mut FlightPlan| plan.control.failsafe.blind_flight = BlindFlight::Onboard;
    for room in rooms() {
        let flights = sweep(&room, &onboard);
        let drifts: Vec<f64> = flights.iter().map(|f| f.drift_m).collect();
        let worst = drifts.iter().copied().fold(0.0, f64::max);
        let clearance = least_clearance(&flights);
        let drift = median(drifts);
        println!(
            "{}: landed a median {drift:.3} m (worst {worst:.3} m) from where mocap went; min clearance {clearance:.3} m",
            room.shipped.scene.name
        );
        // A brake from cruise through the position loops (measured: 0.07 m in both rooms)
        // and the estimate's drift over a 5 s landing without poses.
        assert!(
            drift < 0.15 && worst < 0.2,
            "{}: {drift} {worst}",
            room.shipped.scene.name
        );
        assert_clear_of_obstacles(&room, &flights);
    }
}
