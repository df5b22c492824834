//! Flights from many random collision-free starts, in both reference modes, under the
//! issue's fault model (mocap noise 1 mm, 10 ms latency, 5 % radio loss): every flight
//! must reach the goal within 0.1 m, keep the drone centre at least one robot radius
//! from every true wall and obstacle, and fire no failsafe. The analytic rooms' policies
//! reach the goal from everywhere and are tangent to the inflated obstacles, so any
//! failure is the flight stack's.

mod flight_support;

use flight_support::{faulty_plan, Room, ROBOT_RADIUS_M};
use groundstation::control::ReferenceMode;
use groundstation::daemon::{fly_sitl_fast, FlightSummary};

const STARTS: usize = 50;

fn fly_many(room: Room, mode: ReferenceMode, seed: u64) -> Vec<FlightSummary> {
    let starts = room.random_starts(STARTS, seed);
    let chunks: Vec<Vec<(usize, [f64; 2])>> = {
        let indexed: Vec<(usize, [f64; 2])> = starts.into_iter().enumerate().collect();
        indexed
            .chunks(STARTS.div_ceil(2))
            .map(<[_]>::to_vec)
            .collect()
    };
    let mut results: Vec<(usize, FlightSummary)> = std::thread::scope(|scope| {
        let handles: Vec<_> = chunks
            .into_iter()
            .map(|chunk| {
                scope.spawn(move || {
                    chunk
                        .into_iter()
                        .map(|(i, start)| {
                            let plan = faulty_plan(&room, start, mode, seed * 1000 + i as u64);
                            let summary = fly_sitl_fast(&plan, &room, &room).expect("flight runs");
                            (i, summary)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("thread"))
            .collect()
    });
    results.sort_by_key(|(i, _)| *i);
    results.into_iter().map(|(_, s)| s).collect()
}

fn report_and_check(name: &str, flights: &[FlightSummary]) {
    let mut errors: Vec<f64> = flights.iter().map(|f| f.goal_error_m).collect();
    let mut clearances: Vec<f64> = flights.iter().map(|f| f.min_clearance_m).collect();
    let mut rms: Vec<f64> = flights.iter().map(|f| f.tracking_rms_m).collect();
    let mut durations: Vec<f64> = flights.iter().map(|f| f.duration_s).collect();
    let stats = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (v[0], v[v.len() / 2], v[v.len() - 1])
    };
    let (e0, e50, e100) = stats(&mut errors);
    let (c0, c50, c100) = stats(&mut clearances);
    let (r0, r50, r100) = stats(&mut rms);
    let (d0, d50, d100) = stats(&mut durations);
    println!("{name}: {} flights", flights.len());
    println!("  goal error     min {e0:.4}  median {e50:.4}  max {e100:.4} m");
    println!("  min clearance  min {c0:.4}  median {c50:.4}  max {c100:.4} m");
    println!("  tracking RMS   min {r0:.4}  median {r50:.4}  max {r100:.4} m");
    println!("  duration       min {d0:.2}  median {d50:.2}  max {d100:.2} s");
    for (i, f) in flights.iter().enumerate() {
        assert!(
            f.reached_goal,
            "{name} flight {i} did not reach the goal:\n{f}"
        );
        assert!(
            f.goal_error_m <= 0.1,
            "{name} flight {i}: goal error {}",
            f.goal_error_m
        );
        assert!(
            f.min_clearance_m >= ROBOT_RADIUS_M,
            "{name} flight {i}: clearance {}\n{f}",
            f.min_clearance_m
        );
        assert!(
            f.failsafes.is_empty(),
            "{name} flight {i}: failsafes {:?}",
            f.failsafes
        );
        assert_eq!(f.crashed, Some(false), "{name} flight {i} crashed");
    }
}

#[test]
fn flies_an_empty_room_from_random_starts_in_both_modes() {
    for mode in [ReferenceMode::Trajectory, ReferenceMode::Reactive] {
        let flights = fly_many(Room::empty(), mode, 1);
        report_and_check(&format!("empty room, {mode}"), &flights);
    }
}

#[test]
fn flies_around_a_disk_obstacle_from_random_starts_in_both_modes() {
    for mode in [ReferenceMode::Trajectory, ReferenceMode::Reactive] {
        let flights = fly_many(Room::with_disk(), mode, 2);
        report_and_check(&format!("disk room, {mode}"), &flights);
    }
}
