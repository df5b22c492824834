//! Flights from many random collision-free starts, in both reference modes, under the
//! issue's fault model (mocap noise 1 mm, 10 ms latency, 5 % radio loss): every flight
//! must reach the goal within 0.1 m, keep the drone centre at least one robot radius
//! from every true wall and obstacle, and fire no failsafe. The analytic rooms' policies
//! reach the goal from everywhere and are tangent to the inflated obstacles, so any
//! failure is the flight stack's.

use crate::flight_support;

use flight_support::{faulty_plan, fly_starts, report_and_check, Room};
use groundstation::control::ReferenceMode;
use groundstation::daemon::FlightSummary;

const STARTS: usize = 50;

fn fly_many(room: Room, mode: ReferenceMode, seed: u64) -> Vec<FlightSummary> {
    let starts = room.random_starts(STARTS, seed);
    fly_starts(&room, &room, &starts, |start, i| {
        faulty_plan(&room, start, mode, seed * 1000 + i as u64)
    })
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
