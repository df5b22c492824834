//! Analytic rooms for flight tests: a square arena, optionally with one disk obstacle,
//! each with a navigation field whose policy provably reaches the goal and is tangent to
//! the inflated obstacle boundary (so the integral curves never leave the free space),
//! plus the true clearance map.
#![allow(dead_code)]

use groundstation::control::{Mission, ReferenceMode};
use groundstation::daemon::FlightPlan;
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
