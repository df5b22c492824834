//! Typed, documented configuration of the flight stack: controller gains and limits,
//! reference shaping, estimator noise, failsafe thresholds and flight-phase timing.
//!
//! Loaded from a TOML file (`config/control.toml` documents every key); every field has a
//! default, unknown keys are rejected and [`ControlConfig::validate`] names the bad key.

use serde::{Deserialize, Serialize};

use super::ControlError;

/// Feedback-linearization gains and actuator limits.
///
/// Default gains follow the firmware's `controller_brescianini.c` (Brescianini, Hehn,
/// D'Andrea 2013): position time constant 0.3 s with damping 0.85 gives
/// kp = (1/0.3)² ≈ 11.1 s⁻², kd = 2·0.85/0.3 ≈ 5.7 s⁻¹; attitude time constant 0.25 s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// Vehicle mass the controller assumes, kg. Default 0.029 (firmware
    /// `platform_defaults_cf2.h`, CF 2.x with battery).
    pub mass_kg: f64,
    /// Gravity, m/s². Default 9.81.
    pub gravity_m_s2: f64,
    /// Horizontal position gain K_p, s⁻². Default 11.1.
    pub kp_xy_s2: f64,
    /// Vertical position gain K_p, s⁻². Default 11.1.
    pub kp_z_s2: f64,
    /// Horizontal velocity gain K_v, s⁻¹. Default 5.7.
    pub kv_xy_s: f64,
    /// Vertical velocity gain K_v, s⁻¹. Default 5.7.
    pub kv_z_s: f64,
    /// Vertical integral gain, s⁻³ (absorbs mass and thrust-map error). Default 2.0.
    pub ki_z_s3: f64,
    /// Bound on the vertical integral's acceleration contribution, m/s². Default 1.5.
    pub integral_limit_m_s2: f64,
    /// Roll/pitch attitude time constant τ: rate = (2/τ)·q_err, s. Default 0.25.
    pub attitude_tau_s: f64,
    /// Yaw attitude time constant, s. Default 0.6.
    pub yaw_tau_s: f64,
    /// Fixed yaw the vehicle holds, degrees. Default 0.
    pub yaw_deg: f64,
    /// Largest tilt of the commanded thrust axis from vertical, degrees. Default 25.
    pub max_tilt_deg: f64,
    /// Roll and pitch rate limit, rad/s. Default 8.
    pub max_rate_roll_pitch_rad_s: f64,
    /// Yaw rate limit, rad/s. Default 3.
    pub max_rate_yaw_rad_s: f64,
    /// Smallest collective thrust commanded in flight, N. Default 0.05.
    pub min_thrust_n: f64,
    /// Largest collective thrust commanded, N. Default 0.42 (of 4 × 0.12 N).
    pub max_thrust_n: f64,
    /// Thrust of one motor at command 65535 with battery compensation, N. Default 0.12
    /// (Crazyflie 2.1 with legacy props, firmware `motors.c` thrust compensation).
    pub motor_max_thrust_n: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            mass_kg: 0.029,
            gravity_m_s2: 9.81,
            kp_xy_s2: 11.1,
            kp_z_s2: 11.1,
            kv_xy_s: 5.7,
            kv_z_s: 5.7,
            ki_z_s3: 2.0,
            integral_limit_m_s2: 1.5,
            attitude_tau_s: 0.25,
            yaw_tau_s: 0.6,
            yaw_deg: 0.0,
            max_tilt_deg: 25.0,
            max_rate_roll_pitch_rad_s: 8.0,
            max_rate_yaw_rad_s: 3.0,
            min_thrust_n: 0.05,
            max_thrust_n: 0.42,
            motor_max_thrust_n: 0.12,
        }
    }
}

/// How the reference is shaped from the field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReferenceConfig {
    /// Tangential acceleration limit of the reference, m/s². Default 0.8.
    pub max_accel_m_s2: f64,
    /// Centripetal acceleration limit along the trajectory, m/s². Default 0.8.
    pub max_lateral_accel_m_s2: f64,
    /// Arc-length step of the policy integration, m. Default 0.01.
    pub step_m: f64,
    /// Longest trajectory integrated before giving up, m. Default 60.
    pub max_path_length_m: f64,
    /// Smoothing window of the integrated path (removes element-edge kinks), m. Default 0.05.
    pub smoothing_window_m: f64,
    /// Distance to the goal at which the path is closed with a straight segment, m. Default 0.03.
    pub goal_snap_m: f64,
    /// Reactive mode: time constant of the final approach, v = d/τ near the goal, s. Default 1.0.
    pub approach_tau_s: f64,
    /// Climb and descent speed limit of take-off and landing, m/s. Default 0.4.
    pub vertical_speed_m_s: f64,
    /// Reactive mode: how far ahead along the velocity the policy is read, s (about the
    /// velocity loop's time constant 1/kv). Default 0.2.
    pub reactive_lookahead_s: f64,
    /// Reactive mode: width of the band along the walls of the free space in which the
    /// direction's component towards the nearest wall is removed, fully at the wall and
    /// not at all at this distance, m (0 turns the guard off). Default 0.1.
    pub reactive_wall_guard_m: f64,
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        Self {
            max_accel_m_s2: 0.8,
            max_lateral_accel_m_s2: 0.8,
            step_m: 0.01,
            max_path_length_m: 60.0,
            smoothing_window_m: 0.05,
            goal_snap_m: 0.03,
            approach_tau_s: 1.0,
            vertical_speed_m_s: 0.4,
            reactive_lookahead_s: 0.2,
            reactive_wall_guard_m: 0.1,
        }
    }
}

/// Mocap state estimator (constant-velocity Kalman filter with the commanded acceleration
/// as input).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// Standard deviation of one mocap position sample, m. Default 0.002.
    pub position_noise_m: f64,
    /// Spectral density of the unmodelled acceleration, m/s²/√Hz. Default 0.5.
    pub accel_noise_m_s2: f64,
    /// Latency taken off every frame's stamp, s: for a Vicon stream (which stamps
    /// nothing) the fixed delay from exposure to the fastest frames' receipt, which the
    /// frame clock cannot observe ([`crate::mocap::clock`]). Default 0: no published
    /// end-to-end figure for Tracker's UDP stream was found to set it from; measure it
    /// against an external reference for your setup.
    pub assumed_latency_s: f64,
    /// Linear drag per unit mass used when dead-reckoning, per axis, 1/s. Default
    /// (0.25, 0.25, 0.19): RotorPy's rotor drag (k_d 1.025e-6, k_z 7.553e-7 N/(m/s)/(rad/s),
    /// 4 rotors at the 1788 rad/s hover speed) over 0.029 kg.
    pub drag_per_s: [f64; 3],
    /// Time constant with which the firmware's angle loop brings the thrust axis to a
    /// commanded roll and pitch, used when dead-reckoning on angle setpoints, s. Default
    /// 0.08, identified in the SITL (whose angle and rate PIDs carry the firmware's
    /// gains): it gives the smallest median dead-reckoning error over the permanent
    /// mocap-dropout flights of the fault matrix, 0.052 m in case1 and 0.042 m in case2
    /// against 0.080 m and 0.071 m with no lag (`tests/flight_dead_reckoning.rs`). The angle
    /// PID's gain alone (`PID_ROLL_KP` = 6 /s) would suggest 1/6 s.
    pub attitude_lag_s: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            position_noise_m: 0.002,
            accel_noise_m_s2: 0.5,
            assumed_latency_s: 0.0,
            drag_per_s: [0.25, 0.25, 0.19],
            attitude_lag_s: 0.08,
        }
    }
}

/// Failsafe thresholds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailsafeConfig {
    /// Mocap older than this: hold (hover on the last estimate), s. Default 0.1.
    pub mocap_hold_after_s: f64,
    /// Mocap older than this: land in place, s. Default 0.5.
    pub mocap_land_after_s: f64,
    /// Largest physically possible speed; a pose jumping faster is rejected, m/s. Default 4.
    pub max_physical_speed_m_s: f64,
    /// Slack added to the jump test (noise, occlusion re-acquisition), m. Default 0.05.
    pub jump_slack_m: f64,
    /// How far outside the planned (inflated) free space the vehicle may stray before
    /// braking, m. Default 0.03 (part of the scene's 0.05 m margin).
    pub outside_tolerance_m: f64,
    /// Clearance to the true geometry below which the vehicle brakes, added to the robot
    /// radius, m. Default 0.01.
    pub clearance_margin_m: f64,
    /// Battery voltage under load below which the vehicle lands, V. Default 3.2 (the
    /// firmware power management's low-battery level).
    pub low_battery_v: f64,
    /// How long the voltage must stay low before landing, s. Default 1.0.
    pub low_battery_for_s: f64,
    /// No ack (Crazyradio) or downlink traffic for this long counts as radio loss: the
    /// ground stops its setpoint stream, and the on-board failsafe app takes over once
    /// the drone has heard nothing for `gsfs.handoverMs` (150 ms, which this must stay
    /// below), s. Default 0.12.
    pub link_lost_after_s: f64,
    /// A link back within this long of its loss resumes the mission from where the drone
    /// stopped; later, the ground lands it where it is, s. Default 0.5.
    pub radio_resume_within_s: f64,
    /// After a brake-and-hover, hover this long before landing, s. Default 3.
    pub brake_hover_s: f64,
    /// Arm the supervisor's emergency-stop watchdog: from the first tick that commands
    /// the drone, the ground notifies it every tick, and the firmware stops the motors
    /// and locks 1 s after the last notification (`supervisor.c`), so a drone whose
    /// ground station died does not fly on. The failsafe app notifies it too while it
    /// stops and lands the drone, so a dead ground station still gets its landing. Armed,
    /// it stays armed until a reboot: the drone locks 1 s after the ground station lets
    /// go of it, also after a normal landing, and must be power-cycled before the next
    /// flight. Default true.
    pub estop_watchdog: bool,
    /// How the drone is flown while mocap is stale, lost or untrusted (the hold, and the
    /// landing in place). Default [`BlindFlight::GroundAngle`].
    pub blind_flight: BlindFlight,
}

/// Who flies the drone while the ground cannot see it. Measured on the real firmware
/// (2a18fc2, mocap cut in cruise, docs/firmware.md, "Faults on the real firmware"): with the ground's
/// angle mode and the drone holding the height, 15 of 15 cells touched down at
/// 0.26–0.30 m/s and 14 clear of every wall (one drifted 0.465 m onto an obstacle); the
/// drone's own estimate ended as written in 6 of 7, drifting up to 0.16 m while landing
/// (its Kalman filter's horizontal velocity drifts once the poses stop, measured beside the
/// truth with cflib: 0.07 m/s after a brake from cruise).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BlindFlight {
    /// The ground horizontally, the drone vertically: roll and pitch from the ground's
    /// dead reckoning (its estimator's prediction with the commanded acceleration, the
    /// angle loop's lag [`EstimatorConfig::attitude_lag_s`] and drag), and the height as
    /// a zDistance setpoint (generic type 9) that the firmware holds on its own estimate,
    /// whose z stays within millimetres on the thrust-axis accelerometer. The horizontal
    /// motion is open loop, so a flight model that differs from the drone's drifts
    /// unseen. (With the thrust sent open loop as well, the real firmware's blind
    /// landings climbed to 1.2 m and fell 1.2 m when the ground cut them.)
    #[default]
    GroundAngle,
    /// The drone, on its own estimate: the ground streams position setpoints (generic
    /// type 7: the hold point, then a descent below the floor), which the firmware's
    /// position and velocity loops fly on its Kalman filter, run on the IMU alone since
    /// the last forwarded pose. For a drone with its own position sensing (a Flow or
    /// Lighthouse deck) this is the better choice; on mocap alone the filter's estimate
    /// drifts through the landing.
    Onboard,
}

impl Default for FailsafeConfig {
    fn default() -> Self {
        Self {
            mocap_hold_after_s: 0.1,
            mocap_land_after_s: 0.5,
            max_physical_speed_m_s: 4.0,
            jump_slack_m: 0.05,
            outside_tolerance_m: 0.03,
            clearance_margin_m: 0.01,
            low_battery_v: 3.2,
            low_battery_for_s: 1.0,
            link_lost_after_s: 0.12,
            radio_resume_within_s: 0.5,
            brake_hover_s: 3.0,
            estop_watchdog: true,
            blind_flight: BlindFlight::GroundAngle,
        }
    }
}

/// Timing of the flight phases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhaseConfig {
    /// Control rate, Hz. Default 100.
    pub control_rate_hz: f64,
    /// Zero-thrust packets sent to unlock the thrust before take-off, s. Default 0.3.
    pub unlock_s: f64,
    /// Hover after take-off before following, s. Default 1.0.
    pub settle_s: f64,
    /// Hover at the goal before landing, s. Default 1.5.
    pub hover_at_goal_s: f64,
    /// Height at which the motors are cut when landing, m. Default 0.03.
    pub touchdown_height_m: f64,
    /// Reactive mode: distance to the goal point counted as arrived (then hover), m; the
    /// vehicle has also arrived where the policy stalls under it inside the goal disk
    /// ([`arrived_at_goal`](super::arrived_at_goal)). Default 0.03.
    pub arrival_m: f64,
    /// Longest flight before the state machine lands anyway, s. Default 120.
    pub max_flight_s: f64,
}

impl Default for PhaseConfig {
    fn default() -> Self {
        Self {
            control_rate_hz: 100.0,
            unlock_s: 0.3,
            settle_s: 1.0,
            hover_at_goal_s: 1.5,
            touchdown_height_m: 0.03,
            arrival_m: 0.03,
            max_flight_s: 120.0,
        }
    }
}

/// How the mocap stream is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MocapConfig {
    /// Euler convention of the Vicon stream's rotation. Default `intrinsic-xyz`
    /// (`R = Rx Ry Rz`, as Vicon's DataStream SDK composes it); `extrinsic-xyz` is
    /// `R = Rz Ry Rx`. See [`crate::mocap::vicon::EulerConvention`].
    pub euler: crate::mocap::vicon::EulerConvention,
    /// How a Vicon pose's time of validity is made, the stream carrying none: from the
    /// fitted frame clock (`frame-clock`, default: receive time less the frame's excess
    /// delay over the fastest frames) or the raw receive time (`received`). Either way
    /// the estimator then takes off `estimator.assumed_latency_s`. See
    /// [`crate::mocap::clock`].
    pub stamps: crate::mocap::MocapStamps,
    /// Frames the frame clock is fitted over, at least 8. Default 256 (≈ 2.1 s at
    /// 120 Hz).
    pub fit_window_frames: u32,
    /// Up axis of a NatNet stream (Motive's streaming "Up Axis"): `y` (default, Motive's
    /// default) or `z`. See [`crate::mocap::natnet::UpAxis`].
    pub natnet_up_axis: crate::mocap::natnet::UpAxis,
}

impl Default for MocapConfig {
    fn default() -> Self {
        Self {
            euler: crate::mocap::vicon::EulerConvention::default(),
            stamps: crate::mocap::MocapStamps::default(),
            fit_window_frames: crate::mocap::clock::DEFAULT_FIT_WINDOW_FRAMES,
            natnet_up_axis: crate::mocap::natnet::UpAxis::default(),
        }
    }
}

/// The whole flight-stack configuration (`config/control.toml`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Controller gains and limits.
    pub controller: ControllerConfig,
    /// Reference shaping.
    pub reference: ReferenceConfig,
    /// Estimator noise.
    pub estimator: EstimatorConfig,
    /// Failsafe thresholds.
    pub failsafe: FailsafeConfig,
    /// Phase timing.
    pub phases: PhaseConfig,
    /// How the mocap stream is read.
    pub mocap: MocapConfig,
}

impl ControlConfig {
    /// Parses TOML text and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, ControlError> {
        let config: Self =
            toml::from_str(text).map_err(|e| ControlError::Config(e.message().to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Reads and validates a TOML file.
    pub fn from_file(path: &std::path::Path) -> Result<Self, ControlError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ControlError::Config(format!("{}: {e}", path.display())))?;
        Self::from_toml_str(&text)
            .map_err(|e| ControlError::Config(format!("{}: {e}", path.display())))
    }

    /// Checks every value; the error names the offending key.
    #[allow(clippy::too_many_lines)] // one flat table of keys reads best
    pub fn validate(&self) -> Result<(), ControlError> {
        let c = &self.controller;
        let r = &self.reference;
        let e = &self.estimator;
        let f = &self.failsafe;
        let p = &self.phases;
        let positive = [
            ("controller.mass_kg", c.mass_kg),
            ("controller.gravity_m_s2", c.gravity_m_s2),
            ("controller.kp_xy_s2", c.kp_xy_s2),
            ("controller.kp_z_s2", c.kp_z_s2),
            ("controller.kv_xy_s", c.kv_xy_s),
            ("controller.kv_z_s", c.kv_z_s),
            ("controller.attitude_tau_s", c.attitude_tau_s),
            ("controller.yaw_tau_s", c.yaw_tau_s),
            ("controller.max_tilt_deg", c.max_tilt_deg),
            (
                "controller.max_rate_roll_pitch_rad_s",
                c.max_rate_roll_pitch_rad_s,
            ),
            ("controller.max_rate_yaw_rad_s", c.max_rate_yaw_rad_s),
            ("controller.max_thrust_n", c.max_thrust_n),
            ("controller.motor_max_thrust_n", c.motor_max_thrust_n),
            ("reference.max_accel_m_s2", r.max_accel_m_s2),
            ("reference.max_lateral_accel_m_s2", r.max_lateral_accel_m_s2),
            ("reference.step_m", r.step_m),
            ("reference.max_path_length_m", r.max_path_length_m),
            ("reference.goal_snap_m", r.goal_snap_m),
            ("reference.approach_tau_s", r.approach_tau_s),
            ("reference.vertical_speed_m_s", r.vertical_speed_m_s),
            ("estimator.position_noise_m", e.position_noise_m),
            ("estimator.accel_noise_m_s2", e.accel_noise_m_s2),
            ("estimator.attitude_lag_s", e.attitude_lag_s),
            ("failsafe.mocap_hold_after_s", f.mocap_hold_after_s),
            ("failsafe.mocap_land_after_s", f.mocap_land_after_s),
            ("failsafe.max_physical_speed_m_s", f.max_physical_speed_m_s),
            ("failsafe.low_battery_for_s", f.low_battery_for_s),
            ("failsafe.link_lost_after_s", f.link_lost_after_s),
            ("failsafe.radio_resume_within_s", f.radio_resume_within_s),
            ("phases.control_rate_hz", p.control_rate_hz),
            ("phases.arrival_m", p.arrival_m),
            ("phases.max_flight_s", p.max_flight_s),
        ];
        let non_negative = [
            ("controller.ki_z_s3", c.ki_z_s3),
            ("controller.integral_limit_m_s2", c.integral_limit_m_s2),
            ("controller.min_thrust_n", c.min_thrust_n),
            ("reference.smoothing_window_m", r.smoothing_window_m),
            ("estimator.assumed_latency_s", e.assumed_latency_s),
            ("reference.reactive_lookahead_s", r.reactive_lookahead_s),
            ("reference.reactive_wall_guard_m", r.reactive_wall_guard_m),
            ("failsafe.jump_slack_m", f.jump_slack_m),
            ("failsafe.outside_tolerance_m", f.outside_tolerance_m),
            ("failsafe.clearance_margin_m", f.clearance_margin_m),
            ("failsafe.low_battery_v", f.low_battery_v),
            ("failsafe.brake_hover_s", f.brake_hover_s),
            ("phases.unlock_s", p.unlock_s),
            ("phases.settle_s", p.settle_s),
            ("phases.hover_at_goal_s", p.hover_at_goal_s),
            ("phases.touchdown_height_m", p.touchdown_height_m),
        ];
        for (key, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ControlError::Config(format!(
                    "{key} = {value}: must be finite and > 0"
                )));
            }
        }
        for (key, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ControlError::Config(format!(
                    "{key} = {value}: must be finite and >= 0"
                )));
            }
        }
        if self.mocap.fit_window_frames < crate::mocap::clock::MIN_FIT_WINDOW_FRAMES {
            return Err(ControlError::Config(format!(
                "mocap.fit_window_frames = {}: must be >= {}",
                self.mocap.fit_window_frames,
                crate::mocap::clock::MIN_FIT_WINDOW_FRAMES
            )));
        }
        if !e.drag_per_s.iter().all(|d| d.is_finite() && *d >= 0.0) {
            return Err(ControlError::Config(
                "estimator.drag_per_s: must be finite and >= 0".into(),
            ));
        }
        if !c.yaw_deg.is_finite() {
            return Err(ControlError::Config(
                "controller.yaw_deg: must be finite".into(),
            ));
        }
        if c.max_tilt_deg >= 80.0 {
            return Err(ControlError::Config(format!(
                "controller.max_tilt_deg = {}: must be < 80",
                c.max_tilt_deg
            )));
        }
        if c.min_thrust_n >= c.max_thrust_n {
            return Err(ControlError::Config(
                "controller.min_thrust_n: must be below controller.max_thrust_n".into(),
            ));
        }
        if c.max_thrust_n > 4.0 * c.motor_max_thrust_n {
            return Err(ControlError::Config(format!(
                "controller.max_thrust_n = {}: exceeds 4 × controller.motor_max_thrust_n",
                c.max_thrust_n
            )));
        }
        if c.max_thrust_n <= c.mass_kg * c.gravity_m_s2 {
            return Err(ControlError::Config(
                "controller.max_thrust_n: cannot lift controller.mass_kg".into(),
            ));
        }
        if f.mocap_land_after_s <= f.mocap_hold_after_s {
            return Err(ControlError::Config(
                "failsafe.mocap_land_after_s: must exceed failsafe.mocap_hold_after_s".into(),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;

    #[test]
    fn shipped_config_file_matches_defaults() {
        let text = include_str!("../../config/control.toml");
        let parsed = ControlConfig::from_toml_str(text).expect("shipped config parses");
        assert_eq!(parsed, ControlConfig::default());
    }

    #[test]
    fn rejects_unknown_key() {
        let err = ControlConfig::from_toml_str("[controller]\nkp_xyz = 3.0\n").unwrap_err();
        assert!(err.to_string().contains("kp_xyz"), "{err}");
    }

    #[test]
    fn the_natnet_up_axis_reads_y_or_z_and_refuses_any_other_axis() {
        use crate::mocap::natnet::UpAxis;
        assert_eq!(ControlConfig::default().mocap.natnet_up_axis, UpAxis::Y);
        for (text, want) in [("y", UpAxis::Y), ("z", UpAxis::Z)] {
            let toml = format!("[mocap]\nnatnet_up_axis = \"{text}\"\n");
            let parsed = ControlConfig::from_toml_str(&toml).expect("parses");
            assert_eq!(parsed.mocap.natnet_up_axis, want);
        }
        let err = ControlConfig::from_toml_str("[mocap]\nnatnet_up_axis = \"x\"\n").unwrap_err();
        assert!(err.to_string().contains("`x`"), "{err}");
    }

    #[test]
    fn validate_names_the_bad_key() {
        let err = ControlConfig::from_toml_str("[controller]\nkp_xy_s2 = -1.0\n").unwrap_err();
        assert!(err.to_string().contains("controller.kp_xy_s2"), "{err}");
        let err = ControlConfig::from_toml_str(
            "[failsafe]\nmocap_hold_after_s = 0.6\nmocap_land_after_s = 0.5\n",
        )
        .unwrap_err();
        assert!(err.to_string().contains("mocap_land_after_s"), "{err}");
    }
}
