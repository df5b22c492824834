//! Differential-flatness feedback linearization: position/velocity/acceleration reference
//! and state estimate in, collective thrust and body rates out (or, when flying on a
//! dead-reckoned estimate, collective thrust and level-referenced attitude angles).

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::config::ControllerConfig;
use super::estimator::StateEstimate;
use super::reference::RefPoint;

/// Largest raw thrust command of the Crazyflie's 16-bit thrust field.
const THRUST_CMD_MAX: f64 = 65535.0;
/// Vertical acceleration floor as a fraction of g: the thrust axis never points down.
const MIN_VERTICAL_ACCEL_FRACTION: f64 = 0.3;

/// What the controller commands for one tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ControlOutput {
    /// Collective thrust, N.
    pub thrust_n: f64,
    /// Right-handed body rates (x forward, y left, z up), rad/s.
    pub body_rates_rad_s: [f64; 3],
    /// Desired roll and pitch (right-handed ZYX Euler angles), rad, and the fixed yaw.
    pub attitude_rpy_rad: [f64; 3],
    /// Commanded acceleration including gravity compensation, world frame, m/s².
    pub accel_cmd_m_s2: [f64; 3],
    /// True when a tilt, rate or thrust limit clipped the command this tick.
    pub saturated: bool,
}

/// The feedback-linearizing position controller. Holds only its configuration and the
/// vertical integrator.
#[derive(Debug, Clone)]
pub struct Controller {
    config: ControllerConfig,
    integral_z_m_s2: f64,
}

impl Controller {
    /// A controller with the given gains and limits.
    pub fn new(config: ControllerConfig) -> Self {
        Self {
            config,
            integral_z_m_s2: 0.0,
        }
    }

    /// The configuration in use.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// Current vertical integrator contribution, m/s².
    pub fn integral_z_m_s2(&self) -> f64 {
        self.integral_z_m_s2
    }

    /// Forgets the integrator (before take-off).
    pub fn reset(&mut self) {
        self.integral_z_m_s2 = 0.0;
    }

    /// Collective thrust that holds a hover with the current integrator, N.
    pub fn hover_thrust_n(&self) -> f64 {
        self.config.mass_kg * (self.config.gravity_m_s2 + self.integral_z_m_s2)
    }

    /// One control step: `dt_s` is the time since the last step (integrator only).
    pub fn update(
        &mut self,
        estimate: &StateEstimate,
        reference: &RefPoint,
        dt_s: f64,
        integrate: bool,
    ) -> ControlOutput {
        let c = &self.config;
        let p = Vector3::from(estimate.position_m);
        let v = Vector3::from(estimate.velocity_m_s);
        let e_p = Vector3::from(reference.position_m) - p;
        let e_v = Vector3::from(reference.velocity_m_s) - v;
        if integrate && dt_s.is_finite() && dt_s > 0.0 {
            self.integral_z_m_s2 = (self.integral_z_m_s2 + c.ki_z_s3 * e_p.z * dt_s)
                .clamp(-c.integral_limit_m_s2, c.integral_limit_m_s2);
        }
        let feedback = Vector3::new(
            c.kp_xy_s2 * e_p.x + c.kv_xy_s * e_v.x,
            c.kp_xy_s2 * e_p.y + c.kv_xy_s * e_v.y,
            c.kp_z_s2 * e_p.z + c.kv_z_s * e_v.z + self.integral_z_m_s2,
        );
        let mut a_cmd =
            Vector3::from(reference.accel_m_s2) + feedback + Vector3::new(0.0, 0.0, c.gravity_m_s2);
        let mut saturated = false;
        // Thrust bounds in acceleration units, then the tilt cone.
        let a_z_min =
            (MIN_VERTICAL_ACCEL_FRACTION * c.gravity_m_s2).max(c.min_thrust_n / c.mass_kg);
        if a_cmd.z < a_z_min {
            a_cmd.z = a_z_min;
            saturated = true;
        }
        let max_horizontal = a_cmd.z * c.max_tilt_deg.to_radians().tan();
        let horizontal = a_cmd.xy().norm();
        if horizontal > max_horizontal {
            let scale = max_horizontal / horizontal;
            a_cmd.x *= scale;
            a_cmd.y *= scale;
            saturated = true;
        }
        let a_max = c.max_thrust_n / c.mass_kg;
        if a_cmd.norm() > a_max {
            a_cmd *= a_max / a_cmd.norm();
            saturated = true;
        }
        let yaw = c.yaw_deg.to_radians();
        let world_from_desired = desired_attitude(&a_cmd, yaw);
        let world_from_body = estimate.world_from_body();
        let b3 = world_from_body * Vector3::z();
        let mut thrust_n = c.mass_kg * a_cmd.dot(&b3);
        if !(c.min_thrust_n..=c.max_thrust_n).contains(&thrust_n) {
            thrust_n = thrust_n.clamp(c.min_thrust_n, c.max_thrust_n);
            saturated = true;
        }
        // Attitude error in the body frame, shortest way round.
        let body_from_desired = world_from_body.inverse() * world_from_desired;
        let q = body_from_desired.quaternion();
        let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
        let k_rp = 2.0 / c.attitude_tau_s;
        let k_yaw = 2.0 / c.yaw_tau_s;
        // Feedforward from the reference jerk (differential flatness).
        let r_des = world_from_desired.to_rotation_matrix();
        let (b1_d, b2_d, b3_d) = (
            r_des.matrix().column(0).into_owned(),
            r_des.matrix().column(1).into_owned(),
            r_des.matrix().column(2).into_owned(),
        );
        let jerk = Vector3::from(reference.jerk_m_s3);
        let h_omega = (jerk - b3_d * b3_d.dot(&jerk)) / a_cmd.norm();
        let ff = Vector3::new(-h_omega.dot(&b2_d), h_omega.dot(&b1_d), 0.0);
        let mut rates = Vector3::new(
            k_rp * sign * q.i + ff.x,
            k_rp * sign * q.j + ff.y,
            k_yaw * sign * q.k,
        );
        let limits = [
            c.max_rate_roll_pitch_rad_s,
            c.max_rate_roll_pitch_rad_s,
            c.max_rate_yaw_rad_s,
        ];
        for (rate, limit) in rates.iter_mut().zip(limits) {
            if rate.abs() > limit {
                *rate = rate.clamp(-limit, limit);
                saturated = true;
            }
        }
        let (roll, pitch, _) = world_from_desired.euler_angles();
        ControlOutput {
            thrust_n,
            body_rates_rad_s: [rates.x, rates.y, rates.z],
            attitude_rpy_rad: [roll, pitch, yaw],
            accel_cmd_m_s2: [a_cmd.x, a_cmd.y, a_cmd.z],
            saturated,
        }
    }

    /// Thrust in newtons to the firmware's 16-bit command: per-motor force
    /// = cmd / 65535 × `motor_max_thrust_n` with the firmware's battery compensation
    /// (firmware `motors.c`, facts.md), so collective = 4 × that.
    pub fn thrust_command(&self, thrust_n: f64) -> u16 {
        thrust_n_to_command(thrust_n, self.config.motor_max_thrust_n)
    }
}

/// Collective thrust (N) to the 16-bit command for motors of `motor_max_thrust_n` each.
pub fn thrust_n_to_command(thrust_n: f64, motor_max_thrust_n: f64) -> u16 {
    if !thrust_n.is_finite() || thrust_n <= 0.0 {
        return 0;
    }
    let cmd = (thrust_n / (4.0 * motor_max_thrust_n) * THRUST_CMD_MAX).round();
    // The clamp makes the cast exact.
    cmd.clamp(0.0, THRUST_CMD_MAX) as u16
}

/// `world_from_desired`: thrust axis along `a_cmd`, heading `yaw_rad`.
fn desired_attitude(a_cmd: &Vector3<f64>, yaw_rad: f64) -> UnitQuaternion<f64> {
    let b3 = a_cmd.normalize();
    let x_c = Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0);
    let b2 = b3.cross(&x_c).normalize();
    let b1 = b2.cross(&b3);
    let m = Matrix3::from_columns(&[b1, b2, b3]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hover_estimate() -> StateEstimate {
        StateEstimate {
            t_s: 0.0,
            position_m: [0.0, 0.0, 1.0],
            velocity_m_s: [0.0; 3],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        }
    }

    fn reference_at(p: [f64; 3]) -> RefPoint {
        RefPoint {
            position_m: p,
            ..RefPoint::default()
        }
    }

    #[test]
    fn hover_needs_weight_and_no_rates() {
        let mut c = Controller::new(ControllerConfig::default());
        let out = c.update(
            &hover_estimate(),
            &reference_at([0.0, 0.0, 1.0]),
            0.01,
            false,
        );
        let weight = 0.029 * 9.81;
        assert!((out.thrust_n - weight).abs() < 1e-12);
        assert!(out.body_rates_rad_s.iter().all(|w| w.abs() < 1e-12));
        assert!(!out.saturated);
    }

    #[test]
    fn hover_thrust_command_matches_firmware_scaling() {
        // 29 g hovers near 38 800 (facts.md).
        let c = Controller::new(ControllerConfig::default());
        let cmd = c.thrust_command(0.029 * 9.81);
        assert!((38_700..=38_900).contains(&cmd), "{cmd}");
        assert_eq!(c.thrust_command(-1.0), 0);
        assert_eq!(c.thrust_command(10.0), 65535);
        assert_eq!(c.thrust_command(f64::NAN), 0);
    }

    #[test]
    fn target_ahead_in_x_pitches_nose_down() {
        // Right-handed: accelerating towards +x needs a positive rotation about body y.
        let mut c = Controller::new(ControllerConfig::default());
        let out = c.update(
            &hover_estimate(),
            &reference_at([0.1, 0.0, 1.0]),
            0.01,
            false,
        );
        assert!(out.body_rates_rad_s[1] > 0.0, "{out:?}");
        assert!(out.body_rates_rad_s[0].abs() < 1e-9);
        let out = c.update(
            &hover_estimate(),
            &reference_at([0.0, 0.1, 1.0]),
            0.01,
            false,
        );
        // Towards +y: negative roll (left side down).
        assert!(out.body_rates_rad_s[0] < 0.0, "{out:?}");
    }

    #[test]
    fn tilt_and_rates_are_saturated() {
        let mut c = Controller::new(ControllerConfig::default());
        let out = c.update(
            &hover_estimate(),
            &reference_at([50.0, 0.0, 1.0]),
            0.01,
            false,
        );
        assert!(out.saturated);
        let a = Vector3::from(out.accel_cmd_m_s2);
        let tilt = a.xy().norm().atan2(a.z).to_degrees();
        assert!(tilt <= 25.0 + 1e-9, "{tilt}");
        assert!(out.body_rates_rad_s[1] <= 8.0 + 1e-12);
        assert!(out.thrust_n <= 0.42 + 1e-12);
    }

    #[test]
    fn integrator_winds_towards_a_persistent_height_error() {
        let mut c = Controller::new(ControllerConfig::default());
        for _ in 0..100 {
            c.update(
                &hover_estimate(),
                &reference_at([0.0, 0.0, 1.1]),
                0.01,
                true,
            );
        }
        assert!(c.integral_z_m_s2() > 0.15 && c.integral_z_m_s2() < 0.25);
    }
}
