//! Analytic rooms for flight tests: a square arena, optionally with one disk obstacle,
//! each with a navigation field whose policy provably reaches the goal and is tangent to
//! the inflated obstacle boundary (so the integral curves never leave the free space),
//! plus the true clearance map.
#![allow(dead_code)]

use groundstation::control::{Mission, ReferenceMode};
use groundstation::daemon::{fly_sitl_fast, FlightPlan, FlightSummary};
use groundstation::field::{FieldQuery, NavigationField};
use groundstation::scene::{ClearanceMap, Goal, Point2};
use groundstation::sim::{MocapFaults, RadioFaults, SimConfig};
use rand::{Rng, SeedableRng};

/// Half-width of the square arena, m.
pub const HALF_WIDTH_M: f64 = 1.5;
/// Robot radius + margin: the planner's inflation, m.
pub const INFLATION_M: f64 = 0.1;
/// Robot radius, m.
pub const ROBOT_RADIUS_M: f64 = 0.05;
/// Band next to an inflated obstacle in which the policy's inward component is removed, m.
const SLIDE_BAND_M: f64 = 0.15;

/// A square arena with an optional disk obstacle and a point goal.
#[derive(Debug, Clone, Copy)]
pub struct Room {
    pub goal: Point2,
    /// Disk obstacle: centre and true radius.
    pub disk: Option<(Point2, f64)>,
}

impl Room {
    pub fn empty() -> Self {
        Self {
            goal: [1.0, 1.0],
            disk: None,
        }
    }

    pub fn with_disk() -> Self {
        Self {
            goal: [1.0, 0.9],
            disk: Some(([0.1, 0.0], 0.25)),
        }
    }

    fn wall_clearance(p: Point2) -> f64 {
        (HALF_WIDTH_M - p[0].abs()).min(HALF_WIDTH_M - p[1].abs())
    }

    fn disk_clearance(&self, p: Point2) -> f64 {
        self.disk.map_or(f64::INFINITY, |(c, r)| {
            ((p[0] - c[0]).hypot(p[1] - c[1])) - r
        })
    }

    pub fn mission(&self, mode: ReferenceMode) -> Mission {
        Mission {
            goal: Goal {
                position: self.goal,
                radius_m: 0.1,
            },
            height_m: 1.0,
            max_speed_m_s: 0.5,
            robot_radius_m: ROBOT_RADIUS_M,
            mode,
        }
    }

    /// `count` starts uniformly in the free space, ≥ `INFLATION_M + 0.05` from every true
    /// obstacle and ≥ 0.5 m from the goal.
    pub fn random_starts(&self, count: usize, seed: u64) -> Vec<Point2> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::new();
        while out.len() < count {
            let p = [rng.random_range(-1.4..1.4), rng.random_range(-1.4..1.4)];
            let far_from_goal = (p[0] - self.goal[0]).hypot(p[1] - self.goal[1]) >= 0.5;
            if self.clearance_m(p) >= INFLATION_M + 0.05 && far_from_goal {
                out.push(p);
            }
        }
        out
    }
}

impl ClearanceMap for Room {
    fn clearance_m(&self, p: Point2) -> f64 {
        Self::wall_clearance(p).min(self.disk_clearance(p))
    }
}

impl NavigationField for Room {
    fn query(&self, p: Point2) -> FieldQuery {
        let outside =
            (INFLATION_M - Self::wall_clearance(p)).max(INFLATION_M - self.disk_clearance(p));
        if outside > 0.0 {
            return FieldQuery::Outside {
                distance_m: outside,
            };
        }
        let (dx, dy) = (self.goal[0] - p[0], self.goal[1] - p[1]);
        let dist = dx.hypot(dy).max(1e-12);
        // Straight to the goal (V = |p − g|): the arena is convex, so walls never bind.
        let mut u = [dx / dist, dy / dist];
        if let Some((c, r)) = self.disk {
            let (nx, ny) = (p[0] - c[0], p[1] - c[1]);
            let nd = nx.hypot(ny);
            let n = [nx / nd, ny / nd];
            let gap = nd - r - INFLATION_M;
            let inward = u[0] * n[0] + u[1] * n[1];
            if inward < 0.0 && gap < SLIDE_BAND_M {
                // Remove the inward component fully at the inflated boundary, linearly
                // less farther out: the flow slides round the disk, tangent at contact.
                let w = 1.0 - gap / SLIDE_BAND_M;
                u = [u[0] - w * inward * n[0], u[1] - w * inward * n[1]];
            }
        }
        FieldQuery::Inside {
            value: dist,
            grad_value: [-dx / dist, -dy / dist],
            policy: u,
        }
    }
}

/// A scene's own mission (goal, height, speed, robot radius) flown in `mode`.
pub fn scene_mission(scene: &groundstation::scene::Scene, mode: ReferenceMode) -> Mission {
    Mission {
        goal: scene.goal,
        height_m: scene.flight.height_m,
        max_speed_m_s: scene.flight.max_speed_m_s,
        robot_radius_m: scene.flight.robot_radius_m,
        mode,
    }
}

/// The fault model: mocap noise 1 mm, 10 ms latency, 5 % radio loss.
pub fn faulty_sim(start: Point2, seed: u64) -> SimConfig {
    SimConfig {
        mocap: MocapFaults {
            position_noise_std_m: 0.001,
            latency_s: 0.010,
            ..MocapFaults::default()
        },
        radio: RadioFaults {
            loss_probability: 0.05,
            ..RadioFaults::default()
        },
        seed,
        initial_position_m: [start[0], start[1], 0.0],
        ..SimConfig::default()
    }
}

/// A plan flying `room` from `start` in `mode` with the faults.
pub fn faulty_plan(room: &Room, start: Point2, mode: ReferenceMode, seed: u64) -> FlightPlan {
    let mut plan = FlightPlan::new(room.mission(mode), start);
    plan.sim = faulty_sim(start, seed);
    plan.max_duration_s = 60.0;
    plan
}

/// Flies `plan_for(start, index)` from every start, lock-step, on two threads.
pub fn fly_starts(
    field: &(dyn NavigationField + Sync),
    room: &(dyn ClearanceMap + Sync),
    starts: &[Point2],
    plan_for: impl Fn(Point2, usize) -> FlightPlan + Sync,
) -> Vec<FlightSummary> {
    let indexed: Vec<(usize, Point2)> = starts.iter().copied().enumerate().collect();
    let plan_for = &plan_for;
    let mut results: Vec<(usize, FlightSummary)> = std::thread::scope(|scope| {
        let handles: Vec<_> = indexed
            .chunks(starts.len().div_ceil(2).max(1))
            .map(|chunk| {
                scope.spawn(move || {
                    chunk
                        .iter()
                        .map(|&(i, start)| {
                            let summary = fly_sitl_fast(&plan_for(start, i), field, room)
                                .expect("flight runs");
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

/// Prints the distribution of a batch of flights and asserts the bounds: goal
/// within 0.1 m, drone centre ≥ one robot radius from every true wall, no failsafe,
/// no crash.
pub fn report_and_check(name: &str, flights: &[FlightSummary]) {
    let stats = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (v[0], v[v.len() / 2], v[v.len() - 1])
    };
    let (e0, e50, e100) = stats(flights.iter().map(|f| f.goal_error_m).collect());
    let (c0, c50, c100) = stats(flights.iter().map(|f| f.min_clearance_m).collect());
    let (r0, r50, r100) = stats(flights.iter().map(|f| f.tracking_rms_m).collect());
    let (d0, d50, d100) = stats(flights.iter().map(|f| f.duration_s).collect());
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
