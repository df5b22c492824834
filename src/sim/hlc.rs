//! The high-level commander's planner, as the SITL emulates it: go-to and land as one
//! jerk-free 7th-order polynomial per axis from the planner's start state to a rest at
//! the target, sampled at 100 Hz into full-state setpoints (position, velocity,
//! acceleration, yaw) for the on-board position controller.
//!
//! Behaviour follows bitcraze/crazyflie-firmware 2026.08 (`crtp_commander_high_level.c`,
//! `planner.c`, `pptraj.c` `piecewise_plan_7th_order_no_jerk`): a plan starts from the
//! current goal while the planner flies, and from the state the commander last told it
//! (`crtpCommanderHighLevelTellState`) while it is idle; a landing becomes idle when its
//! trajectory ends, and an idle planner's setpoint stops the motors; any setpoint of the
//! low-level commander stops the planner.

use nalgebra::{Matrix4, Vector3, Vector4};

/// `enum trajectory_state` (`planner.h`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum PlannerState {
    /// Motors off (the planner's setpoints are null).
    Idle,
    /// Following a trajectory or holding its end.
    Flying,
    /// Following a landing trajectory; idle when it ends.
    Landing,
}

/// One axis of a jerk-free rest-to-rest-or-from-motion segment: position, velocity,
/// acceleration and jerk given at both ends (jerk 0, end velocity and acceleration 0).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Poly7 {
    c: [f64; 8],
}

impl Poly7 {
    /// From `(p0, v0, a0)` with zero jerk to rest at `p1` (zero velocity, acceleration,
    /// jerk) after `t` seconds.
    fn new(p0: f64, v0: f64, a0: f64, p1: f64, t: f64) -> Self {
        let (c0, c1, c2, c3) = (p0, v0, 0.5 * a0, 0.0);
        // The end conditions on c4..c7 after removing the known low-order terms.
        let t2 = t * t;
        let t3 = t2 * t;
        let m = Matrix4::new(
            t3 * t,
            t3 * t2,
            t3 * t3,
            t3 * t3 * t,
            4.0 * t3,
            5.0 * t3 * t,
            6.0 * t3 * t2,
            7.0 * t3 * t3,
            12.0 * t2,
            20.0 * t3,
            30.0 * t3 * t,
            42.0 * t3 * t2,
            24.0 * t,
            60.0 * t2,
            120.0 * t3,
            210.0 * t3 * t,
        );
        let rhs = Vector4::new(
            p1 - (c0 + c1 * t + c2 * t2 + c3 * t3),
            -(c1 + 2.0 * c2 * t + 3.0 * c3 * t2),
            -(2.0 * c2 + 6.0 * c3 * t),
            -(6.0 * c3),
        );
        let high = m.lu().solve(&rhs).unwrap_or_else(Vector4::zeros);
        Self {
            c: [c0, c1, c2, c3, high[0], high[1], high[2], high[3]],
        }
    }

    /// Position, velocity and acceleration at `t` (held at the end after it).
    fn eval(&self, t: f64, duration: f64) -> [f64; 3] {
        let t = t.clamp(0.0, duration);
        let c = &self.c;
        let mut p = 0.0;
        let mut v = 0.0;
        let mut a = 0.0;
        for k in (0..8).rev() {
            p = p * t + c[k];
        }
        for k in (1..8).rev() {
            v = v * t + k as f64 * c[k];
        }
        for k in (2..8).rev() {
            a = a * t + (k * (k - 1)) as f64 * c[k];
        }
        [p, v, a]
    }
}

/// A full-state setpoint of the planner (`setpoint_t` with position, velocity and
/// acceleration in `modeAbs` and an absolute yaw).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FullState {
    /// Position, m.
    pub position_m: Vector3<f64>,
    /// Velocity, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Acceleration, m/s².
    pub acceleration_m_s2: Vector3<f64>,
    /// Yaw, rad.
    pub yaw_rad: f64,
}

/// The state a plan starts from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartState {
    /// Position, m.
    pub position_m: Vector3<f64>,
    /// Velocity, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Yaw, rad.
    pub yaw_rad: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    t0_s: f64,
    duration_s: f64,
    axes: [Poly7; 3],
    yaw: Poly7,
}

impl Segment {
    fn sample(&self, now_s: f64) -> FullState {
        let t = now_s - self.t0_s;
        let [x, y, z] = self.axes.map(|a| a.eval(t, self.duration_s));
        FullState {
            position_m: Vector3::new(x[0], y[0], z[0]),
            velocity_m_s: Vector3::new(x[1], y[1], z[1]),
            acceleration_m_s2: Vector3::new(x[2], y[2], z[2]),
            yaw_rad: self.yaw.eval(t, self.duration_s)[0],
        }
    }

    fn finished(&self, now_s: f64) -> bool {
        now_s >= self.t0_s + self.duration_s
    }
}

/// The planner.
#[derive(Debug, Clone, PartialEq)]
pub struct Planner {
    state: PlannerState,
    segment: Option<Segment>,
    /// The state the commander last told an idle planner.
    told: StartState,
}

impl Default for Planner {
    fn default() -> Self {
        Self {
            state: PlannerState::Idle,
            segment: None,
            told: StartState {
                position_m: Vector3::zeros(),
                velocity_m_s: Vector3::zeros(),
                yaw_rad: 0.0,
            },
        }
    }
}

impl Planner {
    /// Where the planner stands.
    pub fn state(&self) -> PlannerState {
        self.state
    }

    /// `crtpCommanderHighLevelTellState`: the start of the next plan while idle.
    pub fn tell_state(&mut self, start: StartState) {
        self.told = start;
    }

    /// `crtpCommanderHighLevelStop`: idle, motors off.
    pub fn stop(&mut self) {
        self.state = PlannerState::Idle;
        self.segment = None;
    }

    /// `crtpCommanderHighLevelIsTrajectoryFinished`.
    pub fn is_finished(&self, now_s: f64) -> bool {
        self.segment.is_none_or(|s| s.finished(now_s))
    }

    fn start_from(&self, now_s: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>, f64) {
        match (self.state, self.segment) {
            (PlannerState::Flying | PlannerState::Landing, Some(seg)) => {
                let s = seg.sample(now_s);
                (s.position_m, s.velocity_m_s, s.acceleration_m_s2, s.yaw_rad)
            }
            _ => (
                self.told.position_m,
                self.told.velocity_m_s,
                Vector3::zeros(),
                self.told.yaw_rad,
            ),
        }
    }

    fn plan(&mut self, now_s: f64, target: Vector3<f64>, yaw_rad: f64, duration_s: f64) {
        let (p, v, a, yaw0) = self.start_from(now_s);
        let d = duration_s.max(1e-3);
        let axis = |i: usize| Poly7::new(p[i], v[i], a[i], target[i], d);
        // The shorter way round to the target yaw.
        let dyaw = (yaw_rad - yaw0 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        self.segment = Some(Segment {
            t0_s: now_s,
            duration_s: d,
            axes: [axis(0), axis(1), axis(2)],
            yaw: Poly7::new(yaw0, 0.0, 0.0, yaw0 + dyaw, d),
        });
    }

    /// `crtpCommanderHighLevelGoTo2` (absolute, not linear).
    pub fn go_to(&mut self, now_s: f64, target_m: Vector3<f64>, yaw_rad: f64, duration_s: f64) {
        self.plan(now_s, target_m, yaw_rad, duration_s);
        self.state = PlannerState::Flying;
    }

    /// `crtpCommanderHighLevelLandWithVelocity` (absolute height): straight down from the
    /// start to `height_m`, taking |Δz| / `speed_m_s`.
    pub fn land_with_velocity(&mut self, now_s: f64, height_m: f64, speed_m_s: f64) {
        let (p, _, _, yaw) = self.start_from(now_s);
        let duration = (p.z - height_m).abs() / speed_m_s.max(1e-3);
        self.plan(now_s, Vector3::new(p.x, p.y, height_m), yaw, duration);
        self.state = PlannerState::Landing;
    }

    /// The setpoint at `now_s` (`None`: the null setpoint, motors off). A landing whose
    /// trajectory has ended becomes idle.
    pub fn setpoint(&mut self, now_s: f64) -> Option<FullState> {
        if self.state == PlannerState::Landing && self.is_finished(now_s) {
            self.stop();
        }
        match self.state {
            PlannerState::Idle => None,
            PlannerState::Flying | PlannerState::Landing => self.segment.map(|s| s.sample(now_s)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poly7_meets_both_ends_with_zero_jerk() {
        let (p0, v0, a0, p1, t) = (0.3, 0.8, -0.5, 1.1, 1.7);
        let p = Poly7::new(p0, v0, a0, p1, t);
        let [ps, vs, as_] = p.eval(0.0, t);
        assert!((ps - p0).abs() < 1e-12 && (vs - v0).abs() < 1e-12 && (as_ - a0).abs() < 1e-12);
        let [pe, ve, ae] = p.eval(t, t);
        assert!((pe - p1).abs() < 1e-9 && ve.abs() < 1e-9 && ae.abs() < 1e-9);
        // Jerk at both ends by central differences of the acceleration.
        let h = 1e-5;
        for at in [h, t - h] {
            let j = (p.eval(at + h, t)[2] - p.eval(at - h, t)[2]) / (2.0 * h);
            assert!(j.abs() < 1e-3, "jerk {j} at {at}");
        }
    }

    #[test]
    fn a_stop_placed_half_a_duration_ahead_is_monotone_with_the_smoothstep_peak() {
        // From speed v, target v·T/2 ahead: velocity falls monotonically to 0 and the peak
        // deceleration is (15/8)·v/T (the failsafe app's brake rule).
        let (v, t) = (0.6, 0.8);
        let p = Poly7::new(0.0, v, 0.0, 0.5 * v * t, t);
        let mut last_v = v;
        let mut peak: f64 = 0.0;
        for k in 1..=400 {
            let [_, vk, ak] = p.eval(t * f64::from(k) / 400.0, t);
            assert!(
                vk <= last_v + 1e-12 && vk >= -1e-12,
                "v {vk} after {last_v}"
            );
            last_v = vk;
            peak = peak.max(-ak);
        }
        assert!((peak - 15.0 / 8.0 * v / t).abs() < 1e-3, "peak {peak}");
    }

    #[test]
    fn landing_goes_idle_when_its_trajectory_ends() {
        let mut planner = Planner::default();
        planner.tell_state(StartState {
            position_m: Vector3::new(1.0, 1.0, 0.9),
            velocity_m_s: Vector3::zeros(),
            yaw_rad: 0.0,
        });
        planner.land_with_velocity(10.0, 0.0, 0.3);
        assert_eq!(planner.state(), PlannerState::Landing);
        let mid = planner.setpoint(11.5).expect("landing");
        assert!(mid.position_m.z < 0.9 && mid.position_m.z > 0.0);
        assert!((mid.position_m.x - 1.0).abs() < 1e-12);
        assert!(planner.setpoint(10.0 + 3.0 + 1e-6).is_none());
        assert_eq!(planner.state(), PlannerState::Idle);
    }

    #[test]
    fn a_go_to_while_flying_continues_from_the_current_goal() {
        let mut planner = Planner::default();
        planner.go_to(0.0, Vector3::new(1.0, 0.0, 1.0), 0.0, 2.0);
        let before = planner.setpoint(1.0).expect("flying");
        planner.go_to(1.0, Vector3::new(1.0, 1.0, 1.0), 0.0, 2.0);
        let after = planner.setpoint(1.0).expect("flying");
        assert!((before.position_m - after.position_m).norm() < 1e-9);
        assert!((before.velocity_m_s - after.velocity_m_s).norm() < 1e-9);
    }
}
