//! Dead reckoning when mocap goes silent in cruise: the pilot holds, then lands in place on
//! its own prediction, which integrates the acceleration the angle setpoints produce. The
//! firmware reaches a commanded tilt through its angle loop's lag
//! (`EstimatorConfig::attitude_lag_s`); modelling that lag is what keeps the prediction
//! within a few centimetres of the truth through the whole blind landing. Flown lock-step in
//! both rooms from the fault matrix's 20 starts each, mocap cut for good at 7 s (cruise).

use crate::shipped_rooms;

use groundstation::control::TickOutput;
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

/// One blind flight: the largest horizontal gap between prediction and truth while
/// dead-reckoning in the air, and the smallest true clearance, m.
fn blind_flight(room: &Room, s: usize, attitude_lag_s: f64) -> (f64, f64) {
    let scene = &room.shipped.scene;
    let mut plan = FlightPlan::new(trajectory_mission(scene), room.shipped.starts[s]);
    plan.sim.seed = room.seed * 10_000 + s as u64;
    plan.max_duration_s = 90.0;
    plan.control.estimator.attitude_lag_s = attitude_lag_s;
    plan.sim.mocap.dropout_windows = vec![TimeWindow::from_on(CUT_AT_S)];
    let (mut error_m, mut clearance_m) = (0.0_f64, f64::INFINITY);
    let mut on_tick = |sitl: &Sitl, out: &TickOutput| {
        let p: [f64; 3] = sitl.truth().position_m.into();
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
    (error_m, clearance_m)
}

/// Median of the per-flight largest prediction errors, and the smallest clearance, over
/// every start of `room`.
fn sweep(room: &Room, attitude_lag_s: f64) -> (f64, f64) {
    let flights: Vec<(f64, f64)> = (0..room.shipped.starts.len())
        .into_par_iter()
        .map(|s| blind_flight(room, s, attitude_lag_s))
        .collect();
    let mut errors: Vec<f64> = flights.iter().map(|f| f.0).collect();
    errors.sort_by(f64::total_cmp);
    let clearance = flights.iter().map(|f| f.1).fold(f64::INFINITY, f64::min);
    (errors[errors.len() / 2], clearance)
}

#[test]
fn modelling_the_angle_loop_lag_keeps_blind_landings_on_their_prediction_and_off_obstacles() {
    let default_lag = groundstation::control::EstimatorConfig::default().attitude_lag_s;
    for room in rooms() {
        let (lagged, clearance) = sweep(&room, default_lag);
        let (instant, _) = sweep(&room, 1e-3);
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
        assert!(
            clearance >= room.shipped.scene.flight.robot_radius_m,
            "{}: a blind landing came within {clearance} m of an obstacle",
            room.shipped.scene.name
        );
    }
}
