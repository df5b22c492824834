//! The on-board position and velocity loops of the Crazyflie's PID controller, as the SITL
//! emulates them for high-level-commander flight: position error → velocity command →
//! roll, pitch and thrust, on the on-board estimate, at 100 Hz.
//!
//! Behaviour follows bitcraze/crazyflie-firmware 2026.08 (`position_controller_pid.c`
//! `positionController`, `velocityController`; gains from `platform_defaults_cf2.h`):
//! errors are rotated into the frame of the estimated yaw; in position mode there is no
//! velocity or acceleration feed-forward; pitch = −PID(vx), roll = −PID(vy) in the legacy
//! angle convention (nose-up pitch positive), each within ±20°; thrust = 1000·PID(vz) +
//! 36000, at least 20000.

use nalgebra::Vector3;

use super::hlc::FullState;
use super::pid::Pid;

/// Rate of the position loop, Hz (`stabilizer_types.h`, `POSITION_RATE`).
pub(crate) const POSITION_RATE_HZ: f64 = 100.0;
/// `DEFAULT_PID_INTEGRATION_LIMIT` (`pid.h`): the position loops keep it.
const I_LIMIT: f64 = 5000.0;
/// Position gains kp, ki, kd for x, y, z (`PID_POS_*`).
const POS_GAINS: [[f64; 3]; 3] = [[2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 0.5, 0.0]];
/// Velocity gains kp, ki, kd for x, y, z (`PID_VEL_*`).
const VEL_GAINS: [[f64; 3]; 3] = [[25.0, 1.0, 0.0], [25.0, 1.0, 0.0], [25.0, 15.0, 0.0]];
/// Velocity command limit: `PID_POS_VEL_*_MAX` (1 m/s) × `velMaxOverhead` (1.1).
const VEL_LIMIT_M_S: f64 = 1.1;
/// Roll and pitch limit, deg (`PID_VEL_ROLL_MAX`, `PID_VEL_PITCH_MAX`), and the velocity
/// PIDs' output limit (× `rpLimitOverhead` 1.1).
const RP_LIMIT_DEG: f64 = 20.0;
const RP_OUTPUT_LIMIT_DEG: f64 = 22.0;
/// Thrust = `thrustScale` · PID(vz) + `thrustBase`, at least `thrustMin` (PWM units).
const THRUST_SCALE: f64 = 1000.0;
const THRUST_BASE: f64 = 36000.0;
const THRUST_MIN: f64 = 20000.0;

/// What the loops hand the attitude loop: absolute roll and pitch (deg, legacy sign), an
/// absolute yaw (deg) and a thrust command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AttitudeCommand {
    pub(crate) roll_deg: f64,
    pub(crate) pitch_deg: f64,
    pub(crate) yaw_deg: f64,
    pub(crate) thrust: f64,
}

/// The six PIDs.
#[derive(Debug, Clone)]
pub(crate) struct PositionController {
    pos: [Pid; 3],
    vel: [Pid; 3],
}

impl Default for PositionController {
    fn default() -> Self {
        let pid = |g: [f64; 3], limit: f64| {
            let mut p = Pid::new([g[0], g[1], g[2], I_LIMIT]);
            p.output_limit = limit;
            p
        };
        Self {
            pos: POS_GAINS.map(|g| pid(g, VEL_LIMIT_M_S)),
            vel: [
                pid(VEL_GAINS[0], RP_OUTPUT_LIMIT_DEG),
                pid(VEL_GAINS[1], RP_OUTPUT_LIMIT_DEG),
                pid(VEL_GAINS[2], f64::from(u16::MAX) / 2.0 / THRUST_SCALE),
            ],
        }
    }
}

fn yaw_frame(v: &Vector3<f64>, cy: f64, sy: f64) -> [f64; 3] {
    [v.x * cy + v.y * sy, -v.x * sy + v.y * cy, v.z]
}

impl PositionController {
    /// `positionControllerResetAllPID` with the current estimate.
    pub(crate) fn reset(&mut self, position_m: &Vector3<f64>, velocity_m_s: &Vector3<f64>) {
        for i in 0..3 {
            self.pos[i].reset(position_m[i]);
            self.vel[i].reset(velocity_m_s[i]);
        }
    }

    /// One 100 Hz step towards `sp` from the estimate (`yaw_rad` the estimated yaw).
    pub(crate) fn step(
        &mut self,
        sp: &FullState,
        position_m: &Vector3<f64>,
        velocity_m_s: &Vector3<f64>,
        yaw_rad: f64,
    ) -> AttitudeCommand {
        let dt = 1.0 / POSITION_RATE_HZ;
        let (sy, cy) = yaw_rad.sin_cos();
        let sp_b = yaw_frame(&sp.position_m, cy, sy);
        let pos_b = yaw_frame(position_m, cy, sy);
        let vel_b = yaw_frame(velocity_m_s, cy, sy);
        let v_cmd = [0, 1, 2].map(|i| self.pos[i].update(sp_b[i], pos_b[i], dt, false));
        let pitch = -self.vel[0].update(v_cmd[0], vel_b[0], dt, false);
        let roll = -self.vel[1].update(v_cmd[1], vel_b[1], dt, false);
        let thrust_raw = self.vel[2].update(v_cmd[2], vel_b[2], dt, false);
        let thrust = (thrust_raw * THRUST_SCALE + THRUST_BASE)
            .max(THRUST_MIN)
            .min(f64::from(u16::MAX));
        AttitudeCommand {
            roll_deg: roll.clamp(-RP_LIMIT_DEG, RP_LIMIT_DEG),
            pitch_deg: pitch.clamp(-RP_LIMIT_DEG, RP_LIMIT_DEG),
            yaw_deg: sp.yaw_rad.to_degrees(),
            thrust,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hover_at(p: [f64; 3]) -> FullState {
        FullState {
            position_m: Vector3::from(p),
            velocity_m_s: Vector3::zeros(),
            acceleration_m_s2: Vector3::zeros(),
            yaw_rad: 0.0,
        }
    }

    #[test]
    fn a_target_ahead_pitches_nose_down_and_one_to_the_left_rolls_left_in_any_yaw() {
        for yaw in [0.0, 1.0, -2.5] {
            let mut c = PositionController::default();
            let (s, co) = f64::sin_cos(yaw);
            // 0.3 m ahead along the body x axis.
            let ahead = hover_at([0.3 * co, 0.3 * s, 1.0]);
            let out = c.step(&ahead, &Vector3::new(0.0, 0.0, 1.0), &Vector3::zeros(), yaw);
            assert!(out.pitch_deg < -1.0 && out.roll_deg.abs() < 1e-9, "{out:?}");
            let mut c = PositionController::default();
            // 0.3 m along the body y axis (left): negative roll accelerates +y.
            let left = hover_at([-0.3 * s, 0.3 * co, 1.0]);
            let out = c.step(&left, &Vector3::new(0.0, 0.0, 1.0), &Vector3::zeros(), yaw);
            assert!(out.roll_deg < -1.0 && out.pitch_deg.abs() < 1e-9, "{out:?}");
        }
    }

    #[test]
    fn commands_stay_within_the_firmware_limits() {
        let mut c = PositionController::default();
        let far = hover_at([50.0, -50.0, 30.0]);
        let out = c.step(&far, &Vector3::zeros(), &Vector3::new(-3.0, 3.0, -2.0), 0.0);
        assert!(out.roll_deg.abs() <= RP_LIMIT_DEG && out.pitch_deg.abs() <= RP_LIMIT_DEG);
        assert!(out.thrust <= f64::from(u16::MAX) && out.thrust >= THRUST_MIN);
        let below = hover_at([0.0, 0.0, -30.0]);
        let out = c.step(&below, &Vector3::zeros(), &Vector3::new(0.0, 0.0, 3.0), 0.0);
        assert!((out.thrust - THRUST_MIN).abs() < 1e-9, "{out:?}");
    }
}
