//! The separation layer: a control-barrier-function filter on each drone's velocity
//! reference that keeps every pair of drones apart and never pushes a drone into a wall.
//!
//! For drone i and each neighbour j, with Δ = p_i − p_j in the horizontal plane and
//! d = 2 robot radii + [`SeparationConfig::margin_m`], the barrier h = |Δ|² − d² must
//! satisfy ḣ ≥ −α h. A neighbour that flies the same filter (it is following its field)
//! takes half of that: drone i asks 2Δ·v_i ≥ −α h / 2, and the two halves add up to the
//! whole. A neighbour that does not (taking off, hovering at its goal, landing, failing)
//! is treated as moving on at its estimated velocity v_j, and drone i takes all of it:
//! 2Δ·v_i ≥ 2Δ·v_j − α h. The walls give one more half-plane from the room's true
//! clearance c (gradient n, by central differences): n·v ≥ −α_w (c − c_w), c_w the
//! planner's inflation. It lets a drone approach a wall no faster than that: nothing at
//! the inflated boundary the policy is tangent to, and only outwards inside it, so
//! however the neighbours push, the filter never carries a drone into a wall and the
//! walls' guarantee holds. (A bound relative to the policy's own approach speed is not
//! enough: a neighbour that takes away a drone's sideways motion along a wall leaves
//! its approach, and the drone flies straight in.) A drone with no neighbour within
//! its vertical band is not filtered at all: it flies its policy as a lone drone does.
//!
//! The filtered velocity is the point nearest to the policy's velocity that satisfies
//! every half-plane: a QP in two unknowns with a handful of constraints. It is solved
//! exactly here by enumerating the active sets (none, each constraint alone, each pair)
//! rather than with a solver crate: for two unknowns that is exact, deterministic (the
//! same inputs give the same bits, which the lock-step runs and their tests rely on),
//! takes microseconds, and adds no dependency. When the constraints admit no velocity
//! (drones already closer than d and squeezed against a wall) the candidate that keeps
//! the wall's half-plane, then has the smallest worst violation, is flown: the wall
//! comes first.
//!
//! Deadlocks (a head-on pair, two drones meeting in a door) are broken by one rule:
//! **everyone yields to the right**. When a neighbour's constraint is active and the
//! filtered speed has collapsed below [`SeparationConfig::collapse_ratio`] of the
//! preferred speed, the preferred velocity is turned clockwise by
//! [`SeparationConfig::yield_angle_deg`] and the filter solved again: two drones facing
//! each other both veer to their right and pass left side to left side, and the
//! constraints still hold while they do.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use super::SwarmError;
use crate::control::VelocityFilter;
use crate::scene::{ClearanceMap, Point2};

/// Step of the central differences that give the clearance's gradient, m.
const GRADIENT_STEP_M: f64 = 0.005;
/// A constraint counts as active within this slack, m/s (scaled by its normal's length).
const ACTIVE_TOLERANCE: f64 = 1e-6;
/// Feasibility slack of a candidate, as [`ACTIVE_TOLERANCE`].
const FEASIBLE_TOLERANCE: f64 = 1e-9;
/// Preferred speeds below this are left alone by the yield rule, m/s.
const MIN_YIELD_SPEED_M_S: f64 = 1e-3;

/// The separation layer's settings (`[separation]` of a swarm file).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SeparationConfig {
    /// Kept between two drones beyond two robot radii, centre to centre, m. Default 0.1.
    pub margin_m: f64,
    /// Decay rate α of the pair barrier, 1/s. Default 1.5.
    pub gain_per_s: f64,
    /// Decay rate α_w of the wall barrier, 1/s. Default 2.0.
    pub wall_gain_per_s: f64,
    /// Neighbours whose height differs by more than this are not constraints (a drone
    /// on the floor under one flying over it), m. Default 0.3.
    pub vertical_band_m: f64,
    /// Turn of the preferred velocity to the right when a drone yields, degrees.
    /// Default 45.
    pub yield_angle_deg: f64,
    /// A drone yields when its filtered speed falls below this fraction of the
    /// preferred speed while a neighbour's constraint is active. Default 0.5 (at 0.25,
    /// 9 of the 16 drones of `swarms/case1-swarm16.toml` stayed jammed in the middle
    /// until their flights timed out; at 0.5 all arrived).
    pub collapse_ratio: f64,
}

impl Default for SeparationConfig {
    fn default() -> Self {
        Self {
            margin_m: 0.1,
            gain_per_s: 1.5,
            wall_gain_per_s: 2.0,
            vertical_band_m: 0.3,
            yield_angle_deg: 45.0,
            collapse_ratio: 0.5,
        }
    }
}

impl SeparationConfig {
    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), SwarmError> {
        let checks = [
            ("separation.margin_m", self.margin_m >= 0.0),
            ("separation.gain_per_s", self.gain_per_s > 0.0),
            ("separation.wall_gain_per_s", self.wall_gain_per_s > 0.0),
            ("separation.vertical_band_m", self.vertical_band_m > 0.0),
            (
                "separation.yield_angle_deg",
                self.yield_angle_deg > 0.0 && self.yield_angle_deg < 90.0,
            ),
            (
                "separation.collapse_ratio",
                self.collapse_ratio > 0.0 && self.collapse_ratio < 1.0,
            ),
        ];
        let values = [
            self.margin_m,
            self.gain_per_s,
            self.wall_gain_per_s,
            self.vertical_band_m,
            self.yield_angle_deg,
            self.collapse_ratio,
        ];
        for ((key, ok), v) in checks.into_iter().zip(values) {
            if !(ok && v.is_finite()) {
                return Err(SwarmError::Config(format!("{key}: out of range ({v})")));
            }
        }
        Ok(())
    }

    /// Least centre distance kept between two drones of radius `robot_radius_m`, m.
    pub fn min_distance_m(&self, robot_radius_m: f64) -> f64 {
        2.0 * robot_radius_m + self.margin_m
    }
}

/// What a drone knows of another drone this tick (from the other's estimate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Horizontal position, m.
    pub position_m: Point2,
    /// Horizontal velocity, m/s.
    pub velocity_m_s: [f64; 2],
    /// Whether it flies the separation filter too (then each takes half).
    pub cooperative: bool,
}

/// One drone's state as the swarm sees it: its estimate and whether it is following.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DroneState {
    /// Position, m.
    pub position_m: [f64; 3],
    /// Velocity, m/s.
    pub velocity_m_s: [f64; 3],
    /// Whether it is following its field (and so filtering).
    pub cooperative: bool,
}

/// The neighbours of drone `i` among `states` (`None`: no estimate yet): every other
/// drone within `vertical_band_m` of its height.
pub fn neighbours_of(
    states: &[Option<DroneState>],
    i: usize,
    vertical_band_m: f64,
) -> Vec<Neighbour> {
    let Some(Some(me)) = states.get(i) else {
        return Vec::new();
    };
    states
        .iter()
        .enumerate()
        .filter(|(j, _)| *j != i)
        .filter_map(|(_, s)| *s)
        .filter(|s| (s.position_m[2] - me.position_m[2]).abs() <= vertical_band_m)
        .map(|s| Neighbour {
            position_m: [s.position_m[0], s.position_m[1]],
            velocity_m_s: [s.velocity_m_s[0], s.velocity_m_s[1]],
            cooperative: s.cooperative,
        })
        .collect()
}

/// A half-plane a·v ≥ b of velocities, m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfPlane {
    /// Normal (any length).
    pub normal: [f64; 2],
    /// Bound.
    pub bound: f64,
}

impl HalfPlane {
    fn is_active(&self, v: Vector2<f64>) -> bool {
        let a = Vector2::from(self.normal);
        (a.dot(&v) - self.bound).abs() <= ACTIVE_TOLERANCE * a.norm().max(1.0)
    }
}

/// The velocity nearest to `preferred` (Euclidean) in every half-plane of `constraints`:
/// the exact solution of the two-variable QP, by enumerating its active sets (none, one,
/// two). When no velocity satisfies them all, the candidate that least violates the first
/// `hard` constraints, then has the smallest worst violation, then is the nearest.
///
/// The QP is strictly convex, so when it is feasible its solution is the nearest
/// feasible candidate: a candidate is checked (one pass over the constraints, stopping
/// at the first it violates) only when it is nearer than the best found so far. This
/// picks the same candidate, in the same order, as scoring every one against every
/// constraint, at a fraction of the work; only an infeasible set is scored in full.
pub fn project_velocity(preferred: [f64; 2], constraints: &[HalfPlane], hard: usize) -> [f64; 2] {
    let v0 = Vector2::from(preferred);
    let (norms, unit) = unit_normals(constraints);
    let feasible = |v: &Vector2<f64>| unit.iter().all(|(a, b)| b - a.dot(v) <= FEASIBLE_TOLERANCE);
    let mut nearest: Option<(f64, Vector2<f64>)> = None;
    let consider = |nearest: &mut Option<(f64, Vector2<f64>)>, v: Vector2<f64>| {
        let d = (v - v0).norm_squared();
        if v.iter().all(|x| x.is_finite())
            && nearest.is_none_or(|(best, _)| d < best)
            && feasible(&v)
        {
            *nearest = Some((d, v));
        }
    };
    consider(&mut nearest, v0);
    consider(&mut nearest, Vector2::zeros());
    // Each line's squared distance from v0: a point on two lines is no nearer than
    // either, so a pair whose farther line is clearly farther than the best is skipped
    // (the margin keeps rounding from skipping what full scoring would pick).
    let mut line_d2 = Vec::with_capacity(constraints.len());
    for c in constraints {
        match projection(v0, c) {
            Some((v, d2)) => {
                consider(&mut nearest, v);
                line_d2.push(d2);
            }
            None => line_d2.push(f64::INFINITY),
        }
    }
    for (k, c) in constraints.iter().enumerate() {
        for (l, d) in constraints.iter().enumerate().skip(k + 1) {
            let far = line_d2[k].max(line_d2[l]);
            if nearest.is_some_and(|(best, _)| far > best * (1.0 + 1e-9)) {
                continue;
            }
            if let Some(v) = intersection(c, d, norms[k] * norms[l]) {
                consider(&mut nearest, v);
            }
        }
    }
    if let Some((_, v)) = nearest {
        return [v.x, v.y];
    }
    least_violating(v0, constraints, hard, &norms, &unit)
}

/// `v0` projected onto the line of `c`, and its squared distance from `v0`; `None` for
/// a zero normal.
fn projection(v0: Vector2<f64>, c: &HalfPlane) -> Option<(Vector2<f64>, f64)> {
    let a = Vector2::from(c.normal);
    let n2 = a.norm_squared();
    let r = c.bound - a.dot(&v0);
    (n2 > 0.0).then(|| (v0 + a * (r / n2), r * r / n2))
}

/// The normals' lengths, and each constraint with its normal made unit (so that a
/// candidate's violation of each is one dot product).
#[allow(clippy::type_complexity)] // two parallel lists
fn unit_normals(constraints: &[HalfPlane]) -> (Vec<f64>, Vec<(Vector2<f64>, f64)>) {
    let norms: Vec<f64> = constraints
        .iter()
        .map(|c| Vector2::from(c.normal).norm())
        .collect();
    let unit = constraints
        .iter()
        .zip(&norms)
        .map(|(c, &n)| {
            if n > 0.0 {
                (Vector2::from(c.normal) / n, c.bound / n)
            } else {
                (Vector2::zeros(), c.bound)
            }
        })
        .collect();
    (norms, unit)
}

/// Every candidate scored against every constraint: the least violation of the first
/// `hard`, then of all, then the nearest (the answer when feasible, too); `norms` and
/// `unit` are [`unit_normals`] of `constraints`.
fn least_violating(
    v0: Vector2<f64>,
    constraints: &[HalfPlane],
    hard: usize,
    norms: &[f64],
    unit: &[(Vector2<f64>, f64)],
) -> [f64; 2] {
    let hard = hard.min(constraints.len());
    let worst = |cs: &[(Vector2<f64>, f64)], v: &Vector2<f64>| {
        let w = cs.iter().map(|(a, b)| b - a.dot(v)).fold(0.0, f64::max);
        if w <= FEASIBLE_TOLERANCE {
            0.0
        } else {
            w
        }
    };
    let (hard, all) = (&unit[..hard], unit);
    let mut best = v0;
    let mut best_key = (f64::INFINITY, f64::INFINITY, f64::INFINITY);
    for v in candidates(v0, constraints, norms) {
        let key = (worst(hard, &v), worst(all, &v), (v - v0).norm_squared());
        if key < best_key {
            best_key = key;
            best = v;
        }
    }
    [best.x, best.y]
}

/// Where the lines of `c` and `d` cross (`norms`: the product of their normals'
/// lengths), unless they are parallel.
fn intersection(c: &HalfPlane, d: &HalfPlane, norms: f64) -> Option<Vector2<f64>> {
    let (a, b) = (c.normal, d.normal);
    let det = a[0] * b[1] - a[1] * b[0];
    (det.abs() > 1e-12 * norms.max(1e-300)).then(|| {
        Vector2::new(
            (c.bound * b[1] - d.bound * a[1]) / det,
            (a[0] * d.bound - b[0] * c.bound) / det,
        )
    })
}

/// The QP's candidates, finite ones only: `v0` itself, zero, `v0` projected onto each
/// constraint's line, and each pair of lines' intersection (`norms`: the normals' lengths).
fn candidates<'c>(
    v0: Vector2<f64>,
    constraints: &'c [HalfPlane],
    norms: &'c [f64],
) -> impl Iterator<Item = Vector2<f64>> + 'c {
    let projections = constraints
        .iter()
        .filter_map(move |c| projection(v0, c).map(|(v, _)| v));
    let pairs = constraints.iter().enumerate().flat_map(move |(k, c)| {
        constraints[k + 1..]
            .iter()
            .zip(&norms[k + 1..])
            .filter_map(move |(d, &nd)| intersection(c, d, norms[k] * nd))
    });
    [v0, Vector2::zeros()]
        .into_iter()
        .chain(projections)
        .chain(pairs)
        .filter(|v| v.iter().all(|x| x.is_finite()))
}

/// The separation filter of one drone for one tick: its neighbours, the room and the
/// settings; a [`VelocityFilter`] for its pilot.
pub struct SeparationFilter<'a> {
    config: SeparationConfig,
    /// Least centre distance to a neighbour, m.
    min_distance_m: f64,
    /// Clearance to the true walls the wall barrier keeps (the planner's inflation), m.
    wall_clearance_m: f64,
    neighbours: &'a [Neighbour],
    room: &'a dyn ClearanceMap,
}

impl std::fmt::Debug for SeparationFilter<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SeparationFilter")
            .field("config", &self.config)
            .field("min_distance_m", &self.min_distance_m)
            .field("wall_clearance_m", &self.wall_clearance_m)
            .field("neighbours", &self.neighbours)
            .finish_non_exhaustive()
    }
}

impl<'a> SeparationFilter<'a> {
    /// The filter of a drone of `robot_radius_m` among `neighbours` in `room`, keeping
    /// `wall_clearance_m` from its true walls.
    pub fn new(
        config: SeparationConfig,
        robot_radius_m: f64,
        wall_clearance_m: f64,
        neighbours: &'a [Neighbour],
        room: &'a dyn ClearanceMap,
    ) -> Self {
        Self {
            min_distance_m: config.min_distance_m(robot_radius_m),
            config,
            wall_clearance_m,
            neighbours,
            room,
        }
    }

    /// The neighbours' half-planes at `p`.
    pub fn neighbour_constraints(&self, p: Point2) -> Vec<HalfPlane> {
        let alpha = self.config.gain_per_s;
        let d2 = self.min_distance_m * self.min_distance_m;
        self.neighbours
            .iter()
            .map(|n| {
                let delta = Vector2::from(p) - Vector2::from(n.position_m);
                let h = delta.norm_squared() - d2;
                let a = delta * 2.0;
                let bound = if n.cooperative {
                    -0.5 * alpha * h
                } else {
                    a.dot(&Vector2::from(n.velocity_m_s)) - alpha * h
                };
                HalfPlane {
                    normal: [a.x, a.y],
                    bound,
                }
            })
            .collect()
    }

    /// The wall's half-plane at `p`: no faster approach to the nearest wall than
    /// α_w (c − c_w). `None` where the clearance has no usable gradient.
    pub fn wall_constraint(&self, p: Point2) -> Option<HalfPlane> {
        let s = GRADIENT_STEP_M;
        let c = |x: f64, y: f64| self.room.clearance_m([x, y]);
        let g = Vector2::new(
            c(p[0] + s, p[1]) - c(p[0] - s, p[1]),
            c(p[0], p[1] + s) - c(p[0], p[1] - s),
        ) / (2.0 * s);
        let norm = g.norm();
        if !(norm > 1e-6 && norm.is_finite()) {
            return None;
        }
        let n = g / norm;
        let barrier =
            -self.config.wall_gain_per_s * (self.room.clearance_m(p) - self.wall_clearance_m);
        Some(HalfPlane {
            normal: [n.x, n.y],
            bound: barrier,
        })
    }

    /// Every half-plane at `p`, the wall's (if any) first, and how many come before the
    /// neighbours' (0 or 1).
    pub fn constraints(&self, p: Point2) -> (Vec<HalfPlane>, usize) {
        let mut all: Vec<HalfPlane> = self.wall_constraint(p).into_iter().collect();
        let walls = all.len();
        all.extend(self.neighbour_constraints(p));
        (all, walls)
    }

    /// The velocity nearest to `objective` in every half-plane at `p` (the wall kept
    /// first when not all can be), and whether a neighbour's constraint is active there.
    fn solve(&self, p: Point2, objective: [f64; 2]) -> ([f64; 2], bool) {
        let (constraints, walls) = self.constraints(p);
        let v = project_velocity(objective, &constraints, walls);
        let neighbour_active = constraints[walls..]
            .iter()
            .any(|c| c.is_active(Vector2::from(v)));
        (v, neighbour_active)
    }
}

/// `v` turned clockwise (to the right of its heading) by `angle_rad`.
fn turn_right(v: [f64; 2], angle_rad: f64) -> [f64; 2] {
    let (s, c) = angle_rad.sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
}

impl VelocityFilter for SeparationFilter<'_> {
    fn filter(&self, position_xy: Point2, preferred_m_s: [f64; 2]) -> [f64; 2] {
        if self.neighbours.is_empty() {
            return preferred_m_s;
        }
        let (v, neighbour_active) = self.solve(position_xy, preferred_m_s);
        let preferred_speed = Vector2::from(preferred_m_s).norm();
        let collapsed = Vector2::from(v).norm() < self.config.collapse_ratio * preferred_speed;
        if neighbour_active && collapsed && preferred_speed > MIN_YIELD_SPEED_M_S {
            let turned = turn_right(preferred_m_s, self.config.yield_angle_deg.to_radians());
            return self.solve(position_xy, turned).0;
        }
        v
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Free space x < 1 (a wall along x = 1).
    struct WallAtX1;

    impl ClearanceMap for WallAtX1 {
        fn clearance_m(&self, p: Point2) -> f64 {
            1.0 - p[0]
        }
    }

    /// No walls in reach.
    struct OpenRoom;

    impl ClearanceMap for OpenRoom {
        fn clearance_m(&self, _: Point2) -> f64 {
            100.0
        }
    }

    fn satisfies(v: [f64; 2], cs: &[HalfPlane]) -> bool {
        cs.iter()
            .all(|c| c.normal[0] * v[0] + c.normal[1] * v[1] >= c.bound - 1e-7)
    }

    #[test]
    fn leaves_the_velocity_alone_when_no_constraint_is_active() {
        let config = SeparationConfig::default();
        let neighbours = [Neighbour {
            position_m: [3.0, 0.0],
            velocity_m_s: [0.0; 2],
            cooperative: true,
        }];
        let filter = SeparationFilter::new(config, 0.05, 0.1, &neighbours, &OpenRoom);
        let v = [0.4, 0.1];
        assert_eq!(filter.filter([0.0, 0.0], v), v);
        let none = SeparationFilter::new(config, 0.05, 0.1, &[], &WallAtX1);
        assert_eq!(none.filter([0.95, 0.0], v), v);
    }

    #[test]
    fn projection_solves_the_qp_exactly_on_a_corner() {
        // v_x ≤ 0.1 and v_y ≤ 0.2 from a preferred (1, 1): the corner (0.1, 0.2).
        let cs = [
            HalfPlane {
                normal: [-1.0, 0.0],
                bound: -0.1,
            },
            HalfPlane {
                normal: [0.0, -1.0],
                bound: -0.2,
            },
        ];
        let v = project_velocity([1.0, 1.0], &cs, 0);
        assert!(
            (v[0] - 0.1).abs() < 1e-12 && (v[1] - 0.2).abs() < 1e-12,
            "{v:?}"
        );
        // Only one active: the projection onto it.
        let v = project_velocity([1.0, 0.0], &cs, 0);
        assert!((v[0] - 0.1).abs() < 1e-12 && v[1].abs() < 1e-12, "{v:?}");
    }

    #[test]
    fn head_on_pair_yields_to_the_right() {
        // A at the origin heading +x, B 0.21 m ahead heading −x: the pair constraint is
        // nearly tight and straight-on motion collapses; each turns to its right.
        let config = SeparationConfig::default();
        let (a, b) = ([0.0, 0.0], [0.21, 0.0]);
        let of_a = [Neighbour {
            position_m: b,
            velocity_m_s: [-0.3, 0.0],
            cooperative: true,
        }];
        let of_b = [Neighbour {
            position_m: a,
            velocity_m_s: [0.3, 0.0],
            cooperative: true,
        }];
        let va = SeparationFilter::new(config, 0.05, 0.1, &of_a, &OpenRoom).filter(a, [0.3, 0.0]);
        let vb = SeparationFilter::new(config, 0.05, 0.1, &of_b, &OpenRoom).filter(b, [-0.3, 0.0]);
        assert!(va[1] < -0.05, "A must veer to its right (−y): {va:?}");
        assert!(vb[1] > 0.05, "B must veer to its right (+y): {vb:?}");
        // And neither closes in faster than its half of the barrier allows.
        for (v, p, n) in [(va, a, &of_a), (vb, b, &of_b)] {
            let f = SeparationFilter::new(config, 0.05, 0.1, n, &OpenRoom);
            assert!(satisfies(v, &f.neighbour_constraints(p)), "{v:?}");
        }
    }

    #[test]
    fn head_on_pair_without_the_rule_would_stall() {
        // The same pair just touching the barrier: the QP alone leaves them at rest.
        let config = SeparationConfig::default();
        let d = config.min_distance_m(0.05);
        let of_a = [Neighbour {
            position_m: [d, 0.0],
            velocity_m_s: [0.0; 2],
            cooperative: true,
        }];
        let f = SeparationFilter::new(config, 0.05, 0.1, &of_a, &OpenRoom);
        let (v, active) = f.solve([0.0, 0.0], [0.3, 0.0]);
        assert!(active && v[0].abs() < 1e-9 && v[1].abs() < 1e-9, "{v:?}");
        assert!(f.filter([0.0, 0.0], [0.3, 0.0])[1] < -0.1);
    }

    #[test]
    fn neighbours_are_the_others_within_the_vertical_band() {
        let at = |x: f64, z: f64, cooperative: bool| {
            Some(DroneState {
                position_m: [x, 0.0, z],
                velocity_m_s: [0.1, 0.2, 0.0],
                cooperative,
            })
        };
        // Drone 0 flies at 1 m; 1 beside it, 2 on the floor under it, 3 not yet seen.
        let states = [
            at(0.0, 1.0, true),
            at(0.5, 1.1, false),
            at(0.0, 0.0, true),
            None,
        ];
        let n = neighbours_of(&states, 0, 0.3);
        assert_eq!(
            n,
            vec![Neighbour {
                position_m: [0.5, 0.0],
                velocity_m_s: [0.1, 0.2],
                cooperative: false,
            }]
        );
        assert!(
            neighbours_of(&states, 3, 0.3).is_empty(),
            "no estimate, no neighbours"
        );
    }

    /// A neighbour out of reach of every constraint.
    const FAR: Neighbour = Neighbour {
        position_m: [-50.0, 50.0],
        velocity_m_s: [0.0; 2],
        cooperative: true,
    };

    fn point() -> impl Strategy<Value = [f64; 2]> {
        [-2.0..2.0f64, -2.0..2.0f64]
    }

    proptest! {
        /// Drones outside each other's barrier and off the wall's band: the origin is
        /// feasible, so the filter must return a velocity in every half-plane.
        #[test]
        fn output_satisfies_every_constraint(
            p in [-1.0..0.8f64, -1.0..1.0f64],
            preferred in [-0.6..0.6f64, -0.6..0.6f64],
            others in proptest::collection::vec((point(), [-0.5..0.5f64, -0.5..0.5f64], any::<bool>()), 0..6),
        ) {
            let config = SeparationConfig::default();
            let d = config.min_distance_m(0.05);
            let neighbours: Vec<Neighbour> = others
                .into_iter()
                .map(|(q, v, cooperative)| Neighbour { position_m: q, velocity_m_s: v, cooperative })
                .filter(|n| (n.position_m[0] - p[0]).hypot(n.position_m[1] - p[1]) > d)
                // One far away at least: a drone without neighbours is not filtered.
                .chain(std::iter::once(FAR))
                // Non-cooperative neighbours moving towards the drone can make the
                // origin infeasible; those are covered by the least-violation fallback.
                .map(|n| Neighbour { cooperative: true, ..n })
                .collect();
            let f = SeparationFilter::new(config, 0.05, 0.1, &neighbours, &WallAtX1);
            let v = f.filter(p, preferred);
            prop_assert!(satisfies(v, &f.constraints(p).0), "{v:?} breaks a constraint");
            prop_assert!(satisfies(v, &f.neighbour_constraints(p)));
        }

        /// The filter never lets a drone approach a wall faster than the wall barrier
        /// allows, α_w (c − c_w), neighbours pushing or not: off the band the approach
        /// slows to nothing at the inflated boundary the policy is tangent to, and inside
        /// the band (c < c_w) the drone only ever moves out, so the filter never
        /// deepens a wall penetration.
        #[test]
        fn never_increases_wall_penetration(
            x in 0.3..1.0f64,
            preferred in [-0.6..0.6f64, -0.6..0.6f64],
            others in proptest::collection::vec((point(), [-0.5..0.5f64, -0.5..0.5f64], any::<bool>()), 0..6),
        ) {
            let config = SeparationConfig::default();
            let d = config.min_distance_m(0.05);
            let p = [x, 0.0];
            let neighbours: Vec<Neighbour> = others
                .into_iter()
                .map(|(q, v, cooperative)| Neighbour { position_m: q, velocity_m_s: v, cooperative })
                .filter(|n| (n.position_m[0] - p[0]).hypot(n.position_m[1] - p[1]) > d)
                // One far away at least: a drone without neighbours is not filtered.
                .chain(std::iter::once(FAR))
                .collect();
            let f = SeparationFilter::new(config, 0.05, 0.1, &neighbours, &WallAtX1);
            let v = f.filter(p, preferred);
            // Towards the wall is +x, the clearance 1 − x, c_w = 0.1.
            let barrier = config.wall_gain_per_s * ((1.0 - x) - 0.1);
            prop_assert!(v[0] <= barrier + 1e-7, "v = {v:?}, barrier {barrier}");
            if x >= 0.9 {
                prop_assert!(v[0] <= 1e-7, "deeper into the band: {v:?}");
            }
        }

        /// The pruned search gives the same bits as scoring every candidate against
        /// every constraint, feasible or not (random sets, some infeasible).
        #[test]
        fn the_pruned_search_picks_the_candidate_that_full_scoring_picks(
            preferred in point(),
            cs in proptest::collection::vec((point(), -2.0f64..2.0), 0..12),
            hard in 0usize..2,
        ) {
            let constraints: Vec<HalfPlane> = cs
                .iter()
                .map(|(n, b)| HalfPlane { normal: *n, bound: *b })
                .collect();
            let fast = project_velocity(preferred, &constraints, hard);
            let (norms, unit) = unit_normals(&constraints);
            let full = least_violating(Vector2::from(preferred), &constraints, hard, &norms, &unit);
            prop_assert_eq!(fast.map(f64::to_bits), full.map(f64::to_bits));
        }

        /// The QP's answer is optimal: no feasible candidate nearby is closer to the
        /// preferred velocity.
        #[test]
        fn projection_is_optimal(
            preferred in [-1.0..1.0f64, -1.0..1.0f64],
            planes in proptest::collection::vec(([-1.0..1.0f64, -1.0..1.0f64], -1.0..0.0f64), 1..5),
            probes in proptest::collection::vec([-1.5..1.5f64, -1.5..1.5f64], 50),
        ) {
            let cs: Vec<HalfPlane> = planes.into_iter().map(|(normal, bound)| HalfPlane { normal, bound }).collect();
            let v = project_velocity(preferred, &cs, 0);
            prop_assert!(satisfies(v, &cs));
            let cost = |w: [f64; 2]| (w[0] - preferred[0]).powi(2) + (w[1] - preferred[1]).powi(2);
            for q in probes {
                if satisfies(q, &cs) {
                    prop_assert!(cost(v) <= cost(q) + 1e-9);
                }
            }
        }
    }
}
