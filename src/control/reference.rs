//! References from the navigation field, in two modes.
//!
//! * `trajectory`: the policy is integrated from the start to the goal at the flight
//!   height (the paper's collision-free reference trajectory), smoothed, and time-
//!   parametrised under speed, tangential- and centripetal-acceleration limits.
//! * `reactive`: the velocity reference is the policy direction at the current position,
//!   speed-shaped so it slows smoothly into the goal, rate-limited by the acceleration
//!   limit.
//!
//! Both take the field as `&dyn NavigationField` per call and hand on [`RefPoint`]s.
//!
//! The goal is the goal region, by one rule ([`arrived_at_goal`]) for the trajectory's
//! end, the reactive mode's arrival and the flight summary: a point has arrived when it
//! is within a snap distance of the goal point, or inside the goal disk where the
//! approach along the policy ends (the policy's sink, the maximum of z, can sit
//! centimetres off the goal point; the streamline stalls there, and so would a reactive
//! vehicle, which [`policy_stalls_at`] tells).

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use super::config::ReferenceConfig;
use super::ControlError;
use crate::field::{
    follow_policy, FieldQuery, NavigationField, StreamlineEnd, StreamlineOptions, MIN_POLICY_NORM,
};
use crate::scene::{ClearanceMap, Goal, Point2};

/// Half-width of the finite difference that gives the trajectory's jerk, s.
const JERK_STEP_S: f64 = 0.02;

/// How the reference is generated from the field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReferenceMode {
    /// Integrate the policy into a time-parametrised trajectory before following it.
    #[default]
    Trajectory,
    /// Follow the policy at the current position.
    Reactive,
}

impl crate::Choice for ReferenceMode {
    const ALL: &'static [Self] = &[Self::Trajectory, Self::Reactive];

    fn name(self) -> &'static str {
        match self {
            Self::Trajectory => "trajectory",
            Self::Reactive => "reactive",
        }
    }

    fn help(self) -> &'static str {
        match self {
            Self::Trajectory => "integrate the policy into a timed trajectory, then follow it",
            Self::Reactive => "follow the policy at the current position",
        }
    }
}

impl std::fmt::Display for ReferenceMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::Choice::name(*self))
    }
}

/// One reference sample: flat outputs and derivatives, world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RefPoint {
    /// Position, m.
    pub position_m: [f64; 3],
    /// Velocity, m/s.
    pub velocity_m_s: [f64; 3],
    /// Acceleration, m/s².
    pub accel_m_s2: [f64; 3],
    /// Jerk, m/s³.
    pub jerk_m_s3: [f64; 3],
}

impl RefPoint {
    /// Hover at `position_m`.
    pub fn hover(position_m: [f64; 3]) -> Self {
        Self {
            position_m,
            ..Self::default()
        }
    }
}

/// The unit policy direction at `p`, or why there is none.
fn policy_direction(field: &dyn NavigationField, p: Point2) -> Result<Vector2<f64>, ControlError> {
    match field.query(p) {
        FieldQuery::Inside { policy, .. } => {
            let u = Vector2::from(policy);
            let n = u.norm();
            if n.is_finite() && n > MIN_POLICY_NORM {
                Ok(u / n)
            } else {
                Err(ControlError::CriticalPoint { at: p })
            }
        }
        FieldQuery::Outside { distance_m } => Err(ControlError::LeftField { at: p, distance_m }),
    }
}

/// The goal is the goal region: `p` has arrived at `goal` when it lies within `snap_m` of
/// the goal point, or inside the goal disk (`goal.radius_m`) where the approach along the
/// policy ended (`approach_ended`: the streamline stopped there, the policy stalls under
/// the vehicle, [`policy_stalls_at`], or the pilot hovered there). The one rule of
/// [`policy_path`] (where the trajectory is closed), the pilot's arrival in reactive mode
/// and the flight summary's verdict; no mode pushes on for the exact goal point once the
/// policy, whose sink can sit centimetres off it, ends elsewhere in the disk.
pub fn arrived_at_goal(goal: &Goal, p: Point2, snap_m: f64, approach_ended: bool) -> bool {
    let d = (p[0] - goal.position[0]).hypot(p[1] - goal.position[1]);
    d <= snap_m || (approach_ended && d <= goal.radius_m)
}

/// Whether the policy's approach ends at `p`: the policy vanishes there, or one step of
/// `step_m` along it lands where it points back by more than a right angle (its sink lies
/// within the step). A streamline of that step stalls there, going back and forth across
/// the sink; a vehicle following the policy dithers there.
pub fn policy_stalls_at(field: &dyn NavigationField, p: Point2, step_m: f64) -> bool {
    match policy_direction(field, p) {
        Ok(u) => {
            let q = Vector2::from(p) + u * step_m;
            match policy_direction(field, [q.x, q.y]) {
                Ok(w) => u.dot(&w) < 0.0,
                Err(ControlError::CriticalPoint { .. }) => true,
                Err(_) => false,
            }
        }
        Err(ControlError::CriticalPoint { .. }) => true,
        Err(_) => false,
    }
}

/// A time-parametrised trajectory from the policy.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Trajectory {
    height_m: f64,
    /// Samples along the path, uniform in arc length.
    points: Vec<[f64; 2]>,
    /// Arc-length step between samples, m.
    ds_m: f64,
    /// Speed at each sample, m/s.
    speed_m_s: Vec<f64>,
    /// Time at each sample, s (from the start of the trajectory).
    time_s: Vec<f64>,
    /// Smallest true clearance along the path, m (∞ when no map was given).
    min_clearance_m: f64,
}

impl Trajectory {
    /// Integrates the policy from `start` until within `goal_snap_m` of the goal point,
    /// or until it ends inside the goal disk ([`policy_path`]), closes with a
    /// straight segment to the goal point, smooths, and time-parametrises at
    /// `max_speed_m_s`.
    pub fn plan(
        field: &dyn NavigationField,
        room: Option<&dyn ClearanceMap>,
        start: Point2,
        goal: &Goal,
        height_m: f64,
        max_speed_m_s: f64,
        config: &ReferenceConfig,
    ) -> Result<Self, ControlError> {
        let (raw, reached) = policy_path(field, start, goal, config);
        reached?;
        let window = (config.smoothing_window_m / config.step_m).round() as usize;
        let smoothed = smooth(&raw, window / 2);
        let (points, ds_m) = resample(&smoothed, config.step_m);
        let min_clearance_m = room.map_or(f64::INFINITY, |room| {
            points
                .iter()
                .map(|p| room.clearance_m(*p))
                .fold(f64::INFINITY, f64::min)
        });
        let speed_m_s = speed_profile(&points, ds_m, max_speed_m_s, config);
        let mut time_s = Vec::with_capacity(points.len());
        let mut t = 0.0;
        time_s.push(t);
        for w in speed_m_s.windows(2) {
            t += 2.0 * ds_m / (w[0] + w[1]);
            time_s.push(t);
        }
        Ok(Self {
            height_m,
            points,
            ds_m,
            speed_m_s,
            time_s,
            min_clearance_m,
        })
    }

    /// Duration, s.
    pub fn duration_s(&self) -> f64 {
        self.time_s.last().copied().unwrap_or(0.0)
    }

    /// Path length, m.
    pub fn length_m(&self) -> f64 {
        self.ds_m * (self.points.len().saturating_sub(1)) as f64
    }

    /// Smallest true clearance along the path, m.
    pub fn min_clearance_m(&self) -> f64 {
        self.min_clearance_m
    }

    /// The path samples (xy, m).
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// First sample (xy).
    pub fn start(&self) -> Point2 {
        self.points.first().copied().unwrap_or([0.0, 0.0])
    }

    /// Last sample (xy): the goal.
    pub fn end(&self) -> Point2 {
        self.points.last().copied().unwrap_or([0.0, 0.0])
    }

    /// Position, velocity and acceleration at `t_s` (clamped to the trajectory).
    fn kinematics(&self, t_s: f64) -> ([f64; 2], [f64; 2], [f64; 2]) {
        let n = self.points.len();
        if n < 2 {
            return (self.start(), [0.0; 2], [0.0; 2]);
        }
        let t = t_s.clamp(0.0, self.duration_s());
        let i = match self.time_s.binary_search_by(|x| x.total_cmp(&t)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        };
        let (v0, v1) = (self.speed_m_s[i], self.speed_m_s[i + 1]);
        let a_t = (v1 * v1 - v0 * v0) / (2.0 * self.ds_m);
        let tau = t - self.time_s[i];
        let s = (v0 * tau + 0.5 * a_t * tau * tau).clamp(0.0, self.ds_m);
        let v = (v0 + a_t * tau).max(0.0);
        let p0 = Vector2::from(self.points[i]);
        let p1 = Vector2::from(self.points[i + 1]);
        let tangent = (p1 - p0) / self.ds_m;
        let p = p0 + tangent * s;
        // Curvature from the neighbouring samples (turning angle per arc length).
        let j = if s < 0.5 * self.ds_m { i } else { i + 1 };
        let normal_accel = if j >= 1 && j + 1 < n {
            let a = Vector2::from(self.points[j]) - Vector2::from(self.points[j - 1]);
            let b = Vector2::from(self.points[j + 1]) - Vector2::from(self.points[j]);
            let turn = a.perp(&b).atan2(a.dot(&b));
            let kappa = turn / self.ds_m;
            Vector2::new(-tangent.y, tangent.x) * (kappa * v * v)
        } else {
            Vector2::zeros()
        };
        let accel = tangent * a_t + normal_accel;
        let vel = tangent * v;
        ([p.x, p.y], [vel.x, vel.y], [accel.x, accel.y])
    }

    /// The reference at `t_s` after the start of the trajectory.
    pub fn sample(&self, t_s: f64) -> RefPoint {
        let (p, v, a) = self.kinematics(t_s);
        let (_, _, a_before) = self.kinematics(t_s - JERK_STEP_S);
        let (_, _, a_after) = self.kinematics(t_s + JERK_STEP_S);
        let jerk = [
            (a_after[0] - a_before[0]) / (2.0 * JERK_STEP_S),
            (a_after[1] - a_before[1]) / (2.0 * JERK_STEP_S),
            0.0,
        ];
        RefPoint {
            position_m: [p[0], p[1], self.height_m],
            velocity_m_s: [v[0], v[1], 0.0],
            accel_m_s2: [a[0], a[1], 0.0],
            jerk_m_s3: jerk,
        }
    }
}

/// The pilot's path: the policy's streamline ([`follow_policy`], the one integrator) with
/// arc-length step `config.step_m`, closed with a straight segment to the goal point.
/// [`Trajectory::plan`] smooths and times it; `fly` records it as the planned path.
///
/// The goal is the goal region ([`arrived_at_goal`]): a streamline that never comes within
/// `goal_snap_m` of the goal point but ends inside the goal disk (the policy's sink, the
/// maximum of z, can sit centimetres off the goal point, where the streamline stalls or
/// circles) is cut at its point nearest the goal point after it entered the disk, and
/// closed from there: the straight segment stays inside the disk. Otherwise the error
/// says why the streamline stopped, beside the points it went through.
pub fn policy_path(
    field: &dyn NavigationField,
    start: Point2,
    goal: &Goal,
    config: &ReferenceConfig,
) -> (Vec<Point2>, Result<(), ControlError>) {
    let g = goal.position;
    let line = follow_policy(
        field,
        start,
        &StreamlineOptions {
            step_m: config.step_m,
            goal: g,
            goal_radius_m: config.goal_snap_m.max(config.step_m),
            max_length_m: config.max_path_length_m,
        },
    );
    let mut points = line.points;
    let stopped = match line.end {
        StreamlineEnd::Goal => None,
        StreamlineEnd::CriticalPoint { at } => Some(ControlError::CriticalPoint { at }),
        StreamlineEnd::LeftField { at, distance_m } => {
            Some(ControlError::LeftField { at, distance_m })
        }
        StreamlineEnd::MaxLength => Some(ControlError::NoConvergence {
            length_m: config.max_path_length_m,
            at: points.last().copied().unwrap_or(start),
        }),
    };
    let distance = |p: &Point2| (p[0] - g[0]).hypot(p[1] - g[1]);
    let outcome = match stopped {
        None => Ok(()),
        Some(error) => match points
            .iter()
            .position(|p| arrived_at_goal(goal, *p, config.goal_snap_m, true))
        {
            Some(entered) => {
                let nearest = (entered..points.len())
                    .min_by(|&a, &b| distance(&points[a]).total_cmp(&distance(&points[b])))
                    .unwrap_or(entered);
                points.truncate(nearest + 1);
                Ok(())
            }
            None => Err(error),
        },
    };
    if outcome.is_ok() {
        points.push(g);
    }
    (points, outcome)
}

/// Moving average over `half` samples each side, endpoints pinned (the window shrinks
/// towards the ends so the start and the goal stay put).
fn smooth(path: &[Point2], half: usize) -> Vec<Point2> {
    let n = path.len();
    (0..n)
        .map(|i| {
            let h = half.min(i).min(n - 1 - i);
            let window = &path[i - h..=i + h];
            let k = window.len() as f64;
            let sx: f64 = window.iter().map(|p| p[0]).sum();
            let sy: f64 = window.iter().map(|p| p[1]).sum();
            [sx / k, sy / k]
        })
        .collect()
}

/// Resamples a polyline to (nearly) uniform arc-length spacing near `step`; returns the
/// points and the exact spacing.
fn resample(path: &[Point2], step: f64) -> (Vec<Point2>, f64) {
    let mut cumulative = vec![0.0];
    for w in path.windows(2) {
        let d = (Vector2::from(w[1]) - Vector2::from(w[0])).norm();
        cumulative.push(cumulative.last().copied().unwrap_or(0.0) + d);
    }
    let total = cumulative.last().copied().unwrap_or(0.0);
    if total <= 0.0 || path.len() < 2 {
        let p = path.first().copied().unwrap_or([0.0, 0.0]);
        return (vec![p, p], step);
    }
    let segments = (total / step).ceil().max(1.0) as usize;
    let ds = total / segments as f64;
    let mut out = Vec::with_capacity(segments + 1);
    let mut j = 0;
    for k in 0..=segments {
        let s = (k as f64 * ds).min(total);
        while j + 2 < cumulative.len() && cumulative[j + 1] < s {
            j += 1;
        }
        let len = cumulative[j + 1] - cumulative[j];
        let f = if len > 0.0 {
            ((s - cumulative[j]) / len).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (a, b) = (path[j], path[j + 1]);
        out.push([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]);
    }
    (out, ds)
}

/// Speed at each sample: ≤ `max_speed`, ≤ √(a_lat/κ) in bends, 0 at both ends, and
/// reachable under the tangential limit (forward and backward passes).
fn speed_profile(points: &[Point2], ds: f64, max_speed: f64, config: &ReferenceConfig) -> Vec<f64> {
    let n = points.len();
    let curvature: Vec<f64> = (0..n)
        .map(|i| {
            if i == 0 || i + 1 == n {
                return 0.0;
            }
            let a = Vector2::from(points[i]) - Vector2::from(points[i - 1]);
            let b = Vector2::from(points[i + 1]) - Vector2::from(points[i]);
            (a.perp(&b).atan2(a.dot(&b)) / ds).abs()
        })
        .collect();
    // A sample's speed also bounds the bend at its neighbours: the reference between two
    // samples uses the nearer sample's curvature with the interpolated speed.
    let mut v: Vec<f64> = (0..n)
        .map(|i| {
            if i == 0 || i + 1 == n {
                return 0.0;
            }
            let kappa = curvature[i - 1].max(curvature[i]).max(curvature[i + 1]);
            if kappa > 1e-9 {
                max_speed.min((config.max_lateral_accel_m_s2 / kappa).sqrt())
            } else {
                max_speed
            }
        })
        .collect();
    let a = config.max_accel_m_s2;
    for i in 1..n {
        v[i] = v[i].min((v[i - 1] * v[i - 1] + 2.0 * a * ds).sqrt());
    }
    for i in (0..n.saturating_sub(1)).rev() {
        v[i] = v[i].min((v[i + 1] * v[i + 1] + 2.0 * a * ds).sqrt());
    }
    // Interior samples must move, or the time parametrisation divides by zero.
    let floor = (2.0 * a * ds).sqrt() * 0.5;
    for s in v.iter_mut().take(n.saturating_sub(1)).skip(1) {
        *s = s.max(floor);
    }
    v
}

/// Directions probed around a point just outside the field to find the free space.
const RING_DIRECTIONS: usize = 16;
/// How far beyond the reported distance the ring is probed, m.
const RING_SLACK_M: f64 = 0.005;

/// The nearest probed point of the free space around `p`, which lies `distance_m`
/// outside it.
fn nearest_inside(
    field: &dyn NavigationField,
    p: Point2,
    distance_m: f64,
) -> Option<(Point2, Vector2<f64>)> {
    let r = distance_m + RING_SLACK_M;
    (0..RING_DIRECTIONS)
        .filter_map(|k| {
            let a = std::f64::consts::TAU * k as f64 / RING_DIRECTIONS as f64;
            let q = [p[0] + r * a.cos(), p[1] + r * a.sin()];
            match field.query(q) {
                FieldQuery::Inside { policy, .. } => {
                    let u = Vector2::from(policy);
                    (u.norm() > MIN_POLICY_NORM).then(|| (q, u / u.norm()))
                }
                FieldQuery::Outside { .. } => None,
            }
        })
        .next()
}

/// Reactive velocity reference: the policy direction at the current position, at a
/// speed shaped by the distance to the goal and rate-limited by the acceleration limit.
///
/// A vehicle that strays just outside the planned free space (by at most the failsafe
/// tolerance, as tracking error along a boundary the policy is tangent to can make it)
/// follows the policy of the nearest free point, bent halfway back inwards.
#[derive(Debug, Clone)]
pub struct Reactive {
    goal: Point2,
    height_m: f64,
    max_speed_m_s: f64,
    outside_tolerance_m: f64,
    /// The policy's velocity of the last call (before any filter): the speed's rate
    /// limit starts from it.
    last_velocity: Vector2<f64>,
    /// The velocity flown at the last call (after the filter): the acceleration
    /// feed-forward starts from it. Equal to `last_velocity` without a filter.
    last_flown: Vector2<f64>,
}

/// A per-tick filter on the reactive reference's horizontal velocity: the velocity the
/// policy asks for goes in, the one the vehicle is to fly comes out (a swarm's
/// separation layer keeps drones apart this way). The pilot applies it after the policy
/// and its speed shaping, before the acceleration feed-forward and the controller; a
/// tick without one flies the policy unchanged.
pub trait VelocityFilter: std::fmt::Debug {
    /// The horizontal velocity to fly at `position_xy` instead of `preferred_m_s`, m/s.
    fn filter(&self, position_xy: Point2, preferred_m_s: [f64; 2]) -> [f64; 2];
}

/// Probe length for the reactive mode's curvature estimate, m.
const REACTIVE_PROBE_M: f64 = 0.1;

/// Curvature (1/m) of the policy's integral curve through `p`, from the turn of the
/// policy direction over `probe_m` along it; `None` where the policy is undefined or
/// straight.
fn policy_curvature(field: &dyn NavigationField, p: Point2, probe_m: f64) -> Option<f64> {
    let here = policy_direction(field, p).ok()?;
    let q = Vector2::from(p) + here * probe_m;
    let ahead = policy_direction(field, [q.x, q.y]).ok()?;
    let theta = here.dot(&ahead).clamp(-1.0, 1.0).acos();
    (theta > 1e-9).then(|| theta / probe_m)
}

/// The unit `direction` at `p` with its component towards the nearest wall point `wall`
/// removed in proportion to how deep `p` is in the guard band of width `guard_m`: fully
/// at the wall, not at all `guard_m` from it. The policy read ahead along the velocity
/// cuts the inside of tight bends (around a wall's end it already points back); near a
/// wall that would carry the vehicle out of the free space, so the guard keeps it
/// sliding along the wall instead. Directions along or away from the wall pass as they
/// are, and so does one that would be left without a tangential part.
fn wall_guard(
    direction: Vector2<f64>,
    p: Vector2<f64>,
    wall: Point2,
    guard_m: f64,
) -> Vector2<f64> {
    let to_wall = Vector2::from(wall) - p;
    let d = to_wall.norm();
    if !(guard_m > 0.0 && d < guard_m && d > 0.0) {
        return direction;
    }
    let n = to_wall / d;
    let towards = direction.dot(&n);
    if towards <= 0.0 {
        return direction;
    }
    let guarded = direction - n * (towards * (1.0 - d / guard_m));
    if guarded.norm() > MIN_POLICY_NORM {
        guarded / guarded.norm()
    } else {
        direction
    }
}

impl Reactive {
    /// Starts at rest.
    pub fn new(goal: Point2, height_m: f64, max_speed_m_s: f64, outside_tolerance_m: f64) -> Self {
        Self {
            goal,
            height_m,
            max_speed_m_s,
            outside_tolerance_m,
            last_velocity: Vector2::zeros(),
            last_flown: Vector2::zeros(),
        }
    }

    fn direction(
        &self,
        field: &dyn NavigationField,
        p: Point2,
    ) -> Result<Vector2<f64>, ControlError> {
        match field.query(p) {
            FieldQuery::Outside { distance_m } if distance_m <= self.outside_tolerance_m => {
                let (q, u) = nearest_inside(field, p, distance_m)
                    .ok_or(ControlError::LeftField { at: p, distance_m })?;
                let back = Vector2::from(q) - Vector2::from(p);
                let v = u + back / back.norm();
                Ok(if v.norm() > MIN_POLICY_NORM {
                    v / v.norm()
                } else {
                    back / back.norm()
                })
            }
            _ => policy_direction(field, p),
        }
    }

    /// The reference for a vehicle at `position_xy`, `dt_s` after the previous call.
    /// Errors when the position is outside the field or at a critical point.
    ///
    /// The policy is read `config.reactive_lookahead_s` ahead along `velocity_xy`: where
    /// the velocity loop's lag will have carried the vehicle by the time it responds.
    /// With a `filter` (a swarm's separation layer) the policy's velocity passes
    /// through it before it becomes the reference.
    pub fn sample(
        &mut self,
        field: &dyn NavigationField,
        position_xy: Point2,
        velocity_xy: [f64; 2],
        dt_s: f64,
        config: &ReferenceConfig,
        filter: Option<&dyn VelocityFilter>,
    ) -> Result<RefPoint, ControlError> {
        let p = Vector2::from(position_xy);
        let to_goal = Vector2::from(self.goal) - p;
        let d = to_goal.norm();
        let ahead = p + Vector2::from(velocity_xy) * config.reactive_lookahead_s;
        let direction = if d <= config.goal_snap_m.max((ahead - p).norm()) {
            if d > 0.0 {
                to_goal / d
            } else {
                Vector2::zeros()
            }
        } else {
            // A look-ahead point beyond the walls says nothing about the vehicle, which
            // may still be well inside (heading for a wall it is about to turn along):
            // read the policy where the vehicle is then.
            let read = match self.direction(field, [ahead.x, ahead.y]) {
                Err(ControlError::LeftField { .. }) => self.direction(field, position_xy)?,
                other => other?,
            };
            // The guard is for a vehicle inside: from outside, the nearest wall point
            // lies back inwards, the way the steer-back should go.
            let inside = matches!(field.query(position_xy), FieldQuery::Inside { .. });
            match field.nearest_boundary(position_xy) {
                Some(wall) if inside => wall_guard(read, p, wall, config.reactive_wall_guard_m),
                _ => read,
            }
        };
        // The speed is rate-limited; the direction follows the policy at once (a lagging
        // direction would carry the vehicle into the obstacles the policy turns it from).
        // Bends: the policy's turn rate over a short probe bounds the speed by the
        // lateral acceleration limit, v ≤ √(a_lat / κ), as trajectory mode does.
        let mut wanted_speed = self.max_speed_m_s.min(d / config.approach_tau_s);
        if let Some(kappa) = policy_curvature(field, position_xy, REACTIVE_PROBE_M) {
            wanted_speed = wanted_speed.min((config.max_lateral_accel_m_s2 / kappa).sqrt());
        }
        let last_speed = self.last_velocity.norm();
        let max_dv = config.max_accel_m_s2 * dt_s.max(0.0);
        let speed = wanted_speed
            .clamp(last_speed - max_dv, last_speed + max_dv)
            .max(0.0);
        let preferred = direction * speed;
        // The filter's cut does not slow the policy's own speed ramp: a drone held back
        // by a neighbour (or yielding sideways to it) goes on at the policy's speed once
        // released, instead of ramping up from the filtered speed.
        let velocity = filter.map_or(preferred, |f| {
            Vector2::from(f.filter(position_xy, [preferred.x, preferred.y]))
        });
        let mut accel = if dt_s > 0.0 {
            (velocity - self.last_flown) / dt_s
        } else {
            Vector2::zeros()
        };
        let max_accel = config.max_accel_m_s2 + config.max_lateral_accel_m_s2;
        if accel.norm() > max_accel {
            accel *= max_accel / accel.norm();
        }
        self.last_velocity = preferred;
        self.last_flown = velocity;
        Ok(RefPoint {
            position_m: [p.x, p.y, self.height_m],
            velocity_m_s: [velocity.x, velocity.y, 0.0],
            accel_m_s2: [accel.x, accel.y, 0.0],
            jerk_m_s3: [0.0; 3],
        })
    }
}

/// A minimum-jerk vertical move between two heights over `duration_s`: position,
/// velocity, acceleration and jerk along z at `t_s`.
pub(crate) fn min_jerk(z0: f64, z1: f64, duration_s: f64, t_s: f64) -> [f64; 4] {
    let tau = (t_s / duration_s).clamp(0.0, 1.0);
    let dz = z1 - z0;
    let (t2, t3) = (tau * tau, tau * tau * tau);
    let pos = z0 + dz * (10.0 * t3 - 15.0 * t3 * tau + 6.0 * t3 * t2);
    let vel = dz / duration_s * (30.0 * t2 - 60.0 * t3 + 30.0 * t2 * t2);
    let acc = dz / duration_s.powi(2) * (60.0 * tau - 180.0 * t2 + 120.0 * t3);
    let jerk = dz / duration_s.powi(3) * (60.0 - 360.0 * tau + 360.0 * t2);
    if t_s >= duration_s {
        [z1, 0.0, 0.0, 0.0]
    } else {
        [pos, vel, acc, jerk]
    }
}

/// Duration of a minimum-jerk move of `distance_m` whose peak speed (1.875 d/T) stays at
/// `max_speed_m_s`, and at least `min_s`.
pub(crate) fn min_jerk_duration(distance_m: f64, max_speed_m_s: f64, min_s: f64) -> f64 {
    (1.875 * distance_m.abs() / max_speed_m_s).max(min_s)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;

    /// V = |p − g|: the policy points straight at the goal.
    struct Cone {
        goal: Point2,
    }

    impl NavigationField for Cone {
        fn query(&self, p: Point2) -> FieldQuery {
            let d = Vector2::from(self.goal) - Vector2::from(p);
            let n = d.norm().max(1e-12);
            FieldQuery::Inside {
                value: n,
                grad_value: [-d.x / n, -d.y / n],
                policy: [d.x / n, d.y / n],
            }
        }
    }

    /// Rotational field around the origin with an inward pull: curved paths.
    struct Spiral;

    impl NavigationField for Spiral {
        fn query(&self, p: Point2) -> FieldQuery {
            let r = Vector2::from(p);
            if r.norm() > 5.0 {
                return FieldQuery::Outside {
                    distance_m: r.norm() - 5.0,
                };
            }
            let u = Vector2::new(-r.y, r.x) - r * 0.3;
            FieldQuery::Inside {
                value: r.norm(),
                grad_value: [r.x, r.y],
                policy: [u.x, u.y],
            }
        }
    }

    #[test]
    fn straight_trajectory_respects_limits_and_ends_at_rest_on_the_goal() {
        let config = ReferenceConfig::default();
        let goal = [1.0, 1.0];
        let disk = Goal {
            position: goal,
            radius_m: 0.1,
        };
        let traj = Trajectory::plan(&Cone { goal }, None, [-1.0, -0.5], &disk, 1.0, 0.5, &config)
            .expect("plans");
        let expected_len = (2.0_f64.powi(2) + 1.5_f64.powi(2)).sqrt();
        assert!(
            (traj.length_m() - expected_len).abs() < 0.01,
            "{}",
            traj.length_m()
        );
        let mut t = 0.0;
        let mut last_v = 0.0;
        while t <= traj.duration_s() {
            let r = traj.sample(t);
            let v = Vector2::new(r.velocity_m_s[0], r.velocity_m_s[1]).norm();
            assert!(v <= 0.5 + 1e-9);
            assert!(
                (v - last_v).abs() <= 0.8 * 0.01 + 1e-3,
                "accel limit at t={t}"
            );
            last_v = v;
            t += 0.01;
        }
        let end = traj.sample(traj.duration_s() + 1.0);
        assert_eq!(end.position_m, [1.0, 1.0, 1.0]);
        assert!(end.velocity_m_s.iter().all(|v| v.abs() < 1e-9));
        // Time at cruise + ramps: T ≈ L/v + v/a.
        let expected_t = expected_len / 0.5 + 0.5 / 0.8;
        assert!(
            (traj.duration_s() - expected_t).abs() < 0.1,
            "{}",
            traj.duration_s()
        );
    }

    #[test]
    fn curved_trajectory_respects_the_centripetal_limit() {
        let config = ReferenceConfig::default();
        let origin = Goal {
            position: [0.0, 0.0],
            radius_m: 0.1,
        };
        let traj =
            Trajectory::plan(&Spiral, None, [1.0, 0.0], &origin, 1.0, 0.5, &config).expect("plans");
        let mut t = 0.0;
        while t < traj.duration_s() {
            let r = traj.sample(t);
            let a = Vector2::new(r.accel_m_s2[0], r.accel_m_s2[1]).norm();
            assert!(a <= 0.8 * 2.0_f64.sqrt() + 0.05, "a = {a} at {t}");
            t += 0.05;
        }
    }

    #[test]
    fn trajectory_leaving_the_field_is_an_error() {
        struct Away;
        impl NavigationField for Away {
            fn query(&self, p: Point2) -> FieldQuery {
                if p[0] > 0.5 {
                    FieldQuery::Outside {
                        distance_m: p[0] - 0.5,
                    }
                } else {
                    FieldQuery::Inside {
                        value: 0.0,
                        grad_value: [-1.0, 0.0],
                        policy: [1.0, 0.0],
                    }
                }
            }
        }
        let err = Trajectory::plan(
            &Away,
            None,
            [0.0, 0.0],
            &Goal {
                position: [0.0, 3.0],
                radius_m: 0.1,
            },
            1.0,
            0.5,
            &ReferenceConfig::default(),
        )
        .unwrap_err();
        assert!(matches!(err, ControlError::LeftField { .. }), "{err}");
    }

    #[test]
    fn a_policy_whose_sink_is_off_the_goal_point_still_ends_in_the_goal_disk() {
        // The sink sits 3.3 cm from the goal point, inside the 10 cm disk (as on a city
        // street crop), off to the side of the approach from the start: the streamline
        // stalls there, never within the 3 cm snap, and the trajectory must still end on
        // the goal point, through the disk.
        let sink = [1.0 - 0.6 * 0.033, 1.0 + 0.8 * 0.033];
        let goal = Goal {
            position: [1.0, 1.0],
            radius_m: 0.1,
        };
        let config = ReferenceConfig::default();
        let traj = Trajectory::plan(
            &Cone { goal: sink },
            None,
            [-1.0, -0.5],
            &goal,
            1.0,
            0.5,
            &config,
        )
        .expect("ends in the goal disk");
        let end = traj.sample(traj.duration_s() + 1.0);
        assert_eq!(end.position_m, [1.0, 1.0, 1.0]);
        // The same sink outside a smaller disk is still an error.
        let tight = Goal {
            radius_m: 0.02,
            ..goal
        };
        let err = Trajectory::plan(
            &Cone { goal: sink },
            None,
            [-1.0, -0.5],
            &tight,
            1.0,
            0.5,
            &config,
        )
        .expect_err("the sink is outside the disk");
        assert!(
            matches!(
                err,
                ControlError::NoConvergence { .. } | ControlError::CriticalPoint { .. }
            ),
            "{err}"
        );
    }

    #[test]
    fn a_vehicle_at_a_sink_off_the_goal_point_has_arrived_only_inside_the_goal_disk() {
        // The sink 6 cm from the goal point, inside the 10 cm disk: the policy stalls at
        // the sink, not on the way there, and the vehicle there has arrived although it
        // is farther than the 3 cm arrival distance from the goal point.
        let sink = [1.06, 1.0];
        let field = Cone { goal: sink };
        let goal = Goal {
            position: [1.0, 1.0],
            radius_m: 0.1,
        };
        let step = ReferenceConfig::default().step_m;
        let at_sink = [1.062, 1.0];
        assert!(policy_stalls_at(&field, at_sink, step));
        assert!(!policy_stalls_at(&field, [1.03, 1.0], step));
        assert!(arrived_at_goal(&goal, at_sink, 0.03, true));
        // On the way in, or with the sink outside a smaller disk: not yet, or never.
        assert!(!arrived_at_goal(&goal, [1.03, 1.05], 0.03, false));
        let tight = Goal {
            radius_m: 0.05,
            ..goal
        };
        assert!(!arrived_at_goal(&tight, at_sink, 0.03, true));
        // Within the snap distance the goal point itself counts, stalled or not.
        assert!(arrived_at_goal(&tight, [1.02, 1.0], 0.03, false));
        // Where the policy vanishes the approach ends too.
        assert!(policy_stalls_at(&field, sink, step));
    }

    #[test]
    fn reactive_reference_slows_into_the_goal_and_is_rate_limited() {
        let config = ReferenceConfig::default();
        let goal = [1.0, 0.0];
        let mut reactive = Reactive::new(goal, 1.0, 0.5, 0.03);
        let field = Cone { goal };
        let first = reactive
            .sample(&field, [-1.0, 0.0], [0.0; 2], 0.01, &config, None)
            .expect("inside");
        assert!((first.velocity_m_s[0] - 0.008).abs() < 1e-12, "{first:?}");
        for _ in 0..200 {
            reactive
                .sample(&field, [-1.0, 0.0], [0.0; 2], 0.01, &config, None)
                .expect("inside");
        }
        let cruise = reactive
            .sample(&field, [-1.0, 0.0], [0.0; 2], 0.01, &config, None)
            .expect("inside");
        assert!((cruise.velocity_m_s[0] - 0.5).abs() < 1e-9);
        let mut near = Reactive::new(goal, 1.0, 0.5, 0.03);
        for _ in 0..300 {
            near.sample(&field, [0.9, 0.0], [0.0; 2], 0.01, &config, None)
                .expect("inside");
        }
        let slow = near
            .sample(&field, [0.9, 0.0], [0.0; 2], 0.01, &config, None)
            .expect("inside");
        assert!((slow.velocity_m_s[0] - 0.1).abs() < 1e-6, "{slow:?}");
    }

    /// Free space x < 0 with its wall at x = 0 and a uniform `policy`.
    struct HalfPlane {
        policy: [f64; 2],
    }

    /// Along the wall (+y).
    const ALONG: HalfPlane = HalfPlane { policy: [0.0, 1.0] };
    /// Into the wall at 45°.
    const SLANTED: HalfPlane = HalfPlane {
        policy: [
            std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        ],
    };

    impl NavigationField for HalfPlane {
        fn query(&self, p: Point2) -> FieldQuery {
            if p[0] > 0.0 {
                FieldQuery::Outside { distance_m: p[0] }
            } else {
                FieldQuery::Inside {
                    value: 0.0,
                    grad_value: [-self.policy[0], -self.policy[1]],
                    policy: self.policy,
                }
            }
        }

        fn nearest_boundary(&self, p: Point2) -> Option<Point2> {
            Some([0.0, p[1]])
        }
    }

    /// A field that hides its walls (so no wall guard applies).
    struct Unwalled<'a>(&'a dyn NavigationField);

    impl NavigationField for Unwalled<'_> {
        fn query(&self, p: Point2) -> FieldQuery {
            self.0.query(p)
        }
    }

    #[test]
    fn reactive_reference_steers_back_from_just_outside() {
        let config = ReferenceConfig::default();
        let mut reactive = Reactive::new([0.0, 10.0], 1.0, 0.5, 0.03);
        let r = reactive
            .sample(&ALONG, [0.02, 0.0], [0.0; 2], 0.01, &config, None)
            .expect("within tolerance");
        assert!(r.velocity_m_s[0] < 0.0 && r.velocity_m_s[1] > 0.0, "{r:?}");
        // From out here the nearest wall point lies inwards: the wall guard must not take
        // the steer-back's inward part away, so the walls change nothing.
        let unguarded = Reactive::new([0.0, 10.0], 1.0, 0.5, 0.03)
            .sample(
                &Unwalled(&ALONG),
                [0.02, 0.0],
                [0.0; 2],
                0.01,
                &config,
                None,
            )
            .expect("within tolerance");
        assert_eq!(r.velocity_m_s, unguarded.velocity_m_s);
        let err = reactive
            .sample(&ALONG, [0.05, 0.0], [0.0; 2], 0.01, &config, None)
            .unwrap_err();
        assert!(matches!(err, ControlError::LeftField { .. }));
    }

    #[test]
    fn the_wall_guard_bends_the_direction_along_the_wall_only_inside_its_band() {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let into = Vector2::new(s, s);
        let wall = [0.0, 0.0];
        // At the wall: tangent. Half-way through the band: half the normal part gone.
        let at = wall_guard(into, Vector2::new(-1e-9, 0.0), wall, 0.1);
        assert!(at.x.abs() < 1e-6 && (at.y - 1.0).abs() < 1e-6, "{at:?}");
        let half = wall_guard(into, Vector2::new(-0.05, 0.0), wall, 0.1);
        let expected = Vector2::new(0.5 * s, s).normalize();
        assert!((half - expected).norm() < 1e-12, "{half:?}");
        // Outside the band, heading away, or with the guard off: untouched.
        for (p, d, guard) in [
            (-0.1, into, 0.1),
            (-0.02, Vector2::new(-s, s), 0.1),
            (-0.02, into, 0.0),
        ] {
            assert_eq!(wall_guard(d, Vector2::new(p, 0.0), wall, guard), d);
        }
        // Straight into the wall leaves no tangent: the direction is kept, not zeroed.
        let head_on = Vector2::new(1.0, 0.0);
        assert_eq!(
            wall_guard(head_on, Vector2::new(-1e-9, 0.0), wall, 0.1),
            head_on
        );
    }

    #[test]
    fn reactive_reads_the_policy_at_the_vehicle_when_the_look_ahead_is_past_the_wall() {
        // 0.04 m from the wall at 0.5 m/s: the look-ahead point (0.1 m on) lies 0.06 m
        // beyond it, past the 0.03 m tolerance; the vehicle itself is inside.
        let config = ReferenceConfig::default();
        let mut reactive = Reactive::new([0.0, 10.0], 1.0, 0.5, 0.03);
        let r = reactive
            .sample(&SLANTED, [-0.04, 0.0], [0.5, 0.0], 0.01, &config, None)
            .expect("the vehicle is inside");
        // Guarded at 0.04 m into a 0.1 m band: the x part shrinks to 40 % of the y part.
        let (vx, vy) = (r.velocity_m_s[0], r.velocity_m_s[1]);
        assert!(vy > 0.0 && (vx / vy - 0.4).abs() < 1e-9, "{r:?}");
    }

    #[test]
    fn min_jerk_starts_and_ends_at_rest() {
        let [p0, v0, a0, _] = min_jerk(0.0, 1.0, 2.0, 0.0);
        let [p1, v1, a1, _] = min_jerk(0.0, 1.0, 2.0, 2.0);
        assert_eq!((p0, v0, a0), (0.0, 0.0, 0.0));
        assert!((p1 - 1.0).abs() < 1e-12 && v1.abs() < 1e-12 && a1.abs() < 1e-12);
        let [_, vmid, _, _] = min_jerk(0.0, 1.0, 2.0, 1.0);
        assert!((vmid - 1.875 / 2.0).abs() < 1e-12);
        // Velocity is the derivative of position.
        let h = 1e-6;
        let [pa, ..] = min_jerk(0.0, 1.0, 2.0, 0.7 - h);
        let [pb, ..] = min_jerk(0.0, 1.0, 2.0, 0.7 + h);
        let [_, v, ..] = min_jerk(0.0, 1.0, 2.0, 0.7);
        assert!(((pb - pa) / (2.0 * h) - v).abs() < 1e-6);
    }
}
