//! The Crazyflie 2.x as a rigid body: parameters ([`QuadParams`]), the true state
//! ([`BodyState`]), 6-DoF dynamics with first-order motor lag integrated by RK4, ground
//! contact, and a simple battery.
//!
//! Frames: world is z up; body is x forward, y left, z up (the firmware's body frame).
//! Motors in the firmware's X layout (`power_distribution_quadrotor.c`,
//! `powerDistributionForceTorque`): M1 front-right (+x, −y), M2 back-right (−x, −y),
//! M3 back-left (−x, +y), M4 front-left (+x, +y); M1 and M3 produce a −z reaction torque,
//! M2 and M4 a +z one.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::SimError;

/// Standard gravity, m/s².
pub const GRAVITY_M_S2: f64 = 9.81;

/// Physical parameters of the simulated quadrotor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QuadParams {
    /// Take-off mass, kg. Default 0.029 (`platform_defaults_cf2.h`, `CF_MASS`).
    pub mass_kg: f64,
    /// Centre-to-motor distance, m. Default 0.046 (`platform_defaults_cf2.h`, `ARM_LENGTH`).
    pub arm_m: f64,
    /// Principal inertia (Ixx, Iyy, Izz), kg·m². Default (16.57, 16.66, 29.26)·10⁻⁶
    /// (Förster 2015, "System identification of the Crazyflie 2.0 nano quadrocopter").
    pub inertia_kg_m2: [f64; 3],
    /// Force of one motor at command 65535, N. Default 0.12: with battery compensation the
    /// firmware maps command/65535 linearly to force (`platform_defaults_cf2.h`,
    /// `THRUST_MAX` for 2.1+ and legacy propellers; `docs/functional-areas/battery_compensation.md`).
    pub max_motor_thrust_n: f64,
    /// Reaction torque per unit thrust, m. Default 0.006 (firmware `THRUST2TORQUE`
    /// 0.005964552 in older `platform_defaults_cf2.h`; 0.00699 for 2.1+ propellers).
    pub thrust_to_torque_m: f64,
    /// First-order time constant from motor command to thrust, s. Default 0.02; see
    /// `DEFAULT_MOTOR_TIME_CONSTANT_S` for the reasoning.
    pub motor_time_constant_s: f64,
    /// Linear drag per body axis, N/(m/s). Default (7.3, 7.3, 5.4)·10⁻³: RotorPy's rotor
    /// drag k_d = 1.025e-6 and k_z = 7.553e-7 N/(m/s)/(rad/s) (`crazyflie_params.py`) times
    /// 4 rotors at the hover speed of 1788 rad/s.
    pub drag_n_per_m_s: [f64; 3],
    /// Vertical speed above which touching the ground is a crash, m/s. Default 1.0.
    pub crash_speed_m_s: f64,
    /// Tilt from upright above which a grounded body has tipped over, rad. Default π/4.
    pub tip_over_tilt_rad: f64,
    /// Battery: open-circuit voltage full, V. Default 4.2 (one LiPo cell).
    pub battery_full_v: f64,
    /// Battery: open-circuit voltage empty, V. Default 3.3.
    pub battery_empty_v: f64,
    /// Battery capacity, mAh. Default 250 (the Crazyflie 2.x battery).
    pub battery_capacity_mah: f64,
    /// Current drawn at hover, A. Default 2.1 (≈ 7 min of hover on 250 mAh, Bitcraze's
    /// stated flight time).
    pub hover_current_a: f64,
    /// Internal resistance, Ω. Default 0.15.
    pub battery_resistance_ohm: f64,
}

/// Motor lag. Measured in this SITL with the firmware's own 500 Hz rate PID (kp 250,
/// ki 500, kd 2.5, tuned on hardware), a 2 rad/s roll-rate step at hover thrust peaks at
/// +3 % (τ = 5 ms), +8 % (20 ms), +16 % (30 ms), +28 % (50 ms) and +37 % with ringing for
/// RotorPy's 72 ms (chosen there for a 100 Hz loop). Bitcraze's tuning gives a crisp,
/// barely overshooting rate response in flight, which rules out the slow end; 20 ms lies
/// in the 15–30 ms range reported for brushed 7 mm motors with 45 mm propellers.
/// `tests/sim_dynamics.rs` (`rate_loop_tracks_a_roll_rate_step_with_small_overshoot`)
/// pins the resulting response.
pub const DEFAULT_MOTOR_TIME_CONSTANT_S: f64 = 0.02;

impl Default for QuadParams {
    fn default() -> Self {
        Self {
            mass_kg: 0.029,
            arm_m: 0.046,
            inertia_kg_m2: [16.57e-6, 16.66e-6, 29.26e-6],
            max_motor_thrust_n: 0.12,
            thrust_to_torque_m: 0.006,
            motor_time_constant_s: DEFAULT_MOTOR_TIME_CONSTANT_S,
            drag_n_per_m_s: [7.3e-3, 7.3e-3, 5.4e-3],
            crash_speed_m_s: 1.0,
            tip_over_tilt_rad: std::f64::consts::FRAC_PI_4,
            battery_full_v: 4.2,
            battery_empty_v: 3.3,
            battery_capacity_mah: 250.0,
            hover_current_a: 2.1,
            battery_resistance_ohm: 0.15,
        }
    }
}

impl QuadParams {
    /// The collective thrust command (same on all four motors) that balances gravity.
    pub fn hover_thrust_command(&self) -> f64 {
        self.mass_kg * GRAVITY_M_S2 / (4.0 * self.max_motor_thrust_n) * f64::from(u16::MAX)
    }

    /// Checks every value is finite and positive where it must be, naming the bad key.
    pub fn validate(&self) -> Result<(), SimError> {
        let positive = [
            ("quad.mass_kg", self.mass_kg),
            ("quad.arm_m", self.arm_m),
            ("quad.inertia_kg_m2", self.inertia_kg_m2[0]),
            ("quad.inertia_kg_m2", self.inertia_kg_m2[1]),
            ("quad.inertia_kg_m2", self.inertia_kg_m2[2]),
            ("quad.max_motor_thrust_n", self.max_motor_thrust_n),
            ("quad.motor_time_constant_s", self.motor_time_constant_s),
            ("quad.crash_speed_m_s", self.crash_speed_m_s),
            ("quad.tip_over_tilt_rad", self.tip_over_tilt_rad),
            ("quad.battery_capacity_mah", self.battery_capacity_mah),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::Config(key.into()));
            }
        }
        let non_negative = [
            ("quad.thrust_to_torque_m", self.thrust_to_torque_m),
            ("quad.drag_n_per_m_s", self.drag_n_per_m_s[0]),
            ("quad.drag_n_per_m_s", self.drag_n_per_m_s[1]),
            ("quad.drag_n_per_m_s", self.drag_n_per_m_s[2]),
            ("quad.hover_current_a", self.hover_current_a),
            ("quad.battery_resistance_ohm", self.battery_resistance_ohm),
        ];
        for (key, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::Config(key.into()));
            }
        }
        if !(self.battery_empty_v < self.battery_full_v && self.battery_empty_v > 0.0) {
            return Err(SimError::Config("quad.battery_empty_v".into()));
        }
        Ok(())
    }
}

/// The true rigid-body state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyState {
    /// Position of the centre of mass in the world, m.
    pub position_m: Vector3<f64>,
    /// Velocity in the world, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Attitude, `world_from_body`.
    pub attitude: UnitQuaternion<f64>,
    /// Angular velocity in the body frame, rad/s.
    pub body_rates_rad_s: Vector3<f64>,
}

impl BodyState {
    /// At rest at `position_m` with heading `yaw_rad`.
    pub fn at_rest(position_m: Vector3<f64>, yaw_rad: f64) -> Self {
        Self {
            position_m,
            velocity_m_s: Vector3::zeros(),
            attitude: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
            body_rates_rad_s: Vector3::zeros(),
        }
    }

    /// Angle between body z and world z, rad.
    pub fn tilt_rad(&self) -> f64 {
        let z = self.attitude * Vector3::z();
        z.z.clamp(-1.0, 1.0).acos()
    }

    /// Kinetic energy (translational + rotational), J.
    pub fn kinetic_energy_j(&self, quad: &QuadParams) -> f64 {
        let i = Vector3::from(quad.inertia_kg_m2);
        let w = self.body_rates_rad_s;
        0.5 * quad.mass_kg * self.velocity_m_s.norm_squared() + 0.5 * (i.component_mul(&w)).dot(&w)
    }

    /// Writes the state as little-endian f64 bytes (13 values), for bit-exact comparisons.
    pub fn to_le_bytes(&self) -> Vec<u8> {
        let q = self.attitude.quaternion();
        self.position_m
            .iter()
            .chain(self.velocity_m_s.iter())
            .chain([q.w, q.i, q.j, q.k].iter())
            .chain(self.body_rates_rad_s.iter())
            .flat_map(|v| v.to_le_bytes())
            .collect()
    }
}

/// Everything the RK4 integrates: body plus motor forces.
#[derive(Debug, Clone, Copy)]
struct Full {
    p: Vector3<f64>,
    v: Vector3<f64>,
    q: Quaternion<f64>,
    w: Vector3<f64>,
    motor_n: [f64; 4],
}

/// Time derivative of [`Full`].
#[derive(Debug, Clone, Copy)]
struct Rate {
    p: Vector3<f64>,
    v: Vector3<f64>,
    q: Quaternion<f64>,
    w: Vector3<f64>,
    motor_n: [f64; 4],
}

impl Full {
    fn add(&self, d: &Rate, h: f64) -> Self {
        let mut motor_n = self.motor_n;
        for (m, dm) in motor_n.iter_mut().zip(d.motor_n) {
            *m += h * dm;
        }
        Self {
            p: self.p + d.p * h,
            v: self.v + d.v * h,
            q: self.q + d.q * h,
            w: self.w + d.w * h,
            motor_n,
        }
    }
}

/// Body frame x/y signs of motors M1..M4 and the sign of their reaction torque.
const MOTOR_X_SIGN: [f64; 4] = [1.0, -1.0, -1.0, 1.0];
const MOTOR_Y_SIGN: [f64; 4] = [-1.0, -1.0, 1.0, 1.0];
const MOTOR_YAW_SIGN: [f64; 4] = [-1.0, 1.0, -1.0, 1.0];

/// The rigid body with its motors: integrates the dynamics, holds no other state.
#[derive(Debug, Clone)]
pub(crate) struct QuadBody {
    pub(crate) params: QuadParams,
    pub(crate) state: BodyState,
    /// Current thrust of each motor, N.
    pub(crate) motor_n: [f64; 4],
    pub(crate) crashed: bool,
    pub(crate) on_ground: bool,
}

impl QuadBody {
    /// A body in `state`. Started in the air, its motors spin at hover thrust (as if it
    /// had been hovering), so the first setpoint does not meet a body already falling.
    pub(crate) fn new(params: QuadParams, state: BodyState) -> Self {
        let on_ground = state.position_m.z <= 0.0;
        let motor = if on_ground {
            0.0
        } else {
            params.mass_kg * GRAVITY_M_S2 / 4.0
        };
        Self {
            params,
            state,
            motor_n: [motor; 4],
            crashed: false,
            on_ground,
        }
    }

    /// Total thrust along body z, N.
    pub(crate) fn total_thrust_n(&self) -> f64 {
        self.motor_n.iter().sum()
    }

    fn derivative(&self, s: &Full, cmd_n: &[f64; 4], external_n: &Vector3<f64>) -> Rate {
        let p = &self.params;
        let q_unit = UnitQuaternion::from_quaternion(s.q);
        let thrust: f64 = s.motor_n.iter().sum();
        let d = p.arm_m * std::f64::consts::FRAC_1_SQRT_2;
        let mut torque = Vector3::zeros();
        for i in 0..4 {
            torque.x += MOTOR_Y_SIGN[i] * d * s.motor_n[i];
            torque.y -= MOTOR_X_SIGN[i] * d * s.motor_n[i];
            torque.z += MOTOR_YAW_SIGN[i] * p.thrust_to_torque_m * s.motor_n[i];
        }
        let v_body = q_unit.inverse_transform_vector(&s.v);
        let drag_body = -Vector3::from(p.drag_n_per_m_s).component_mul(&v_body);
        let force = q_unit * (Vector3::new(0.0, 0.0, thrust) + drag_body) + external_n
            - Vector3::new(0.0, 0.0, p.mass_kg * GRAVITY_M_S2);
        let inertia = Vector3::from(p.inertia_kg_m2);
        let gyro = s.w.cross(&inertia.component_mul(&s.w));
        let w_dot = (torque - gyro).component_div(&inertia);
        let q_dot = s.q * Quaternion::from_imag(s.w) * 0.5;
        let mut motor_dot = [0.0; 4];
        for (md, (c, m)) in motor_dot.iter_mut().zip(cmd_n.iter().zip(s.motor_n)) {
            *md = (c - m) / p.motor_time_constant_s;
        }
        Rate {
            p: s.v,
            v: force / p.mass_kg,
            q: q_dot,
            w: w_dot,
            motor_n: motor_dot,
        }
    }

    /// Advances by `dt_s` with motor force commands `cmd_n` (N) and an external world
    /// force `external_n`, then applies ground contact.
    pub(crate) fn step(&mut self, dt_s: f64, cmd_n: &[f64; 4], external_n: &Vector3<f64>) {
        let s0 = Full {
            p: self.state.position_m,
            v: self.state.velocity_m_s,
            q: *self.state.attitude.quaternion(),
            w: self.state.body_rates_rad_s,
            motor_n: self.motor_n,
        };
        let k1 = self.derivative(&s0, cmd_n, external_n);
        let k2 = self.derivative(&s0.add(&k1, dt_s / 2.0), cmd_n, external_n);
        let k3 = self.derivative(&s0.add(&k2, dt_s / 2.0), cmd_n, external_n);
        let k4 = self.derivative(&s0.add(&k3, dt_s), cmd_n, external_n);
        let s1 = s0
            .add(&k1, dt_s / 6.0)
            .add(&k2, dt_s / 3.0)
            .add(&k3, dt_s / 3.0)
            .add(&k4, dt_s / 6.0);
        self.state = BodyState {
            position_m: s1.p,
            velocity_m_s: s1.v,
            attitude: UnitQuaternion::from_quaternion(s1.q),
            body_rates_rad_s: s1.w,
        };
        self.motor_n = s1.motor_n.map(|m| m.max(0.0));
        self.ground_contact();
    }

    /// The floor at z = 0: the body cannot go below it; touching it faster than
    /// `crash_speed_m_s` or tipped over sets `crashed`. On the floor the body rests level
    /// (legs) with its heading kept, until the thrust lifts it.
    fn ground_contact(&mut self) {
        let s = &mut self.state;
        if s.position_m.z > 0.0 {
            self.on_ground = false;
            return;
        }
        let impact_m_s = -s.velocity_m_s.z;
        let tilt = {
            let z = s.attitude * Vector3::z();
            z.z.clamp(-1.0, 1.0).acos()
        };
        if impact_m_s > self.params.crash_speed_m_s || tilt > self.params.tip_over_tilt_rad {
            self.crashed = true;
        }
        s.position_m.z = 0.0;
        if s.velocity_m_s.z < 0.0 || !self.on_ground {
            s.velocity_m_s = Vector3::zeros();
        }
        // Friction holds the body in place while it sits on the floor.
        s.velocity_m_s.x = 0.0;
        s.velocity_m_s.y = 0.0;
        if !self.crashed {
            let (_, _, yaw) = s.attitude.euler_angles();
            s.attitude = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
            s.body_rates_rad_s.x = 0.0;
            s.body_rates_rad_s.y = 0.0;
        } else {
            s.body_rates_rad_s = Vector3::zeros();
        }
        self.on_ground = true;
    }
}

/// A single-cell LiPo: open-circuit voltage linear in charge, minus an IR drop from a
/// current that grows with thrust as (T/T_hover)^1.5 (rotor power ∝ thrust^1.5).
#[derive(Debug, Clone)]
pub(crate) struct Battery {
    charge_used_mah: f64,
    voltage_v: f64,
}

/// Current drawn with motors off (MCU, radio), A.
const IDLE_CURRENT_A: f64 = 0.05;

impl Battery {
    pub(crate) fn new(p: &QuadParams) -> Self {
        Self {
            charge_used_mah: 0.0,
            voltage_v: p.battery_full_v,
        }
    }

    pub(crate) fn step(&mut self, p: &QuadParams, dt_s: f64, total_thrust_n: f64) {
        let hover_n = p.mass_kg * GRAVITY_M_S2;
        let current_a =
            IDLE_CURRENT_A + p.hover_current_a * (total_thrust_n.max(0.0) / hover_n).powf(1.5);
        self.charge_used_mah += current_a * dt_s / 3.6;
        let soc = (1.0 - self.charge_used_mah / p.battery_capacity_mah).clamp(0.0, 1.0);
        let ocv = p.battery_empty_v + soc * (p.battery_full_v - p.battery_empty_v);
        self.voltage_v = ocv - current_a * p.battery_resistance_ohm;
    }

    pub(crate) fn voltage_v(&self) -> f64 {
        self.voltage_v
    }
}

#[cfg(test)]
mod tests {
    //! Torque-free rigid-body motion conserves kinetic energy and the angular momentum in
    //! the world frame; RK4 must show its fourth-order error decay on that motion.
    use super::*;

    fn tumbling(dt_s: f64, duration_s: f64) -> QuadBody {
        let params = QuadParams {
            drag_n_per_m_s: [0.0; 3],
            ..QuadParams::default()
        };
        let mut state = BodyState::at_rest(Vector3::new(0.0, 0.0, 1000.0), 0.3);
        state.body_rates_rad_s = Vector3::new(3.0, -20.0, 5.0);
        state.velocity_m_s = Vector3::new(1.0, 2.0, 3.0);
        let mut body = QuadBody::new(params, state);
        body.motor_n = [0.0; 4];
        let steps = (duration_s / dt_s).round() as usize;
        for _ in 0..steps {
            body.step(dt_s, &[0.0; 4], &Vector3::zeros());
        }
        body
    }

    fn world_angular_momentum(b: &QuadBody) -> Vector3<f64> {
        let i = Vector3::from(b.params.inertia_kg_m2);
        b.state.attitude * i.component_mul(&b.state.body_rates_rad_s)
    }

    #[test]
    fn torque_free_tumble_conserves_energy_and_world_angular_momentum() {
        let start = tumbling(1e-3, 0.0);
        let end = tumbling(1e-3, 2.0);
        let rot = |b: &QuadBody| {
            let i = Vector3::from(b.params.inertia_kg_m2);
            0.5 * i
                .component_mul(&b.state.body_rates_rad_s)
                .dot(&b.state.body_rates_rad_s)
        };
        let (e0, e1) = (rot(&start), rot(&end));
        assert!((e1 - e0).abs() < 1e-6 * e0, "energy {e0} -> {e1}");
        let (l0, l1) = (world_angular_momentum(&start), world_angular_momentum(&end));
        assert!((l1 - l0).norm() < 1e-6 * l0.norm(), "momentum {l0} -> {l1}");
        // Free flight: velocity changes by gravity only.
        let dv = end.state.velocity_m_s - start.state.velocity_m_s;
        assert!((dv - Vector3::new(0.0, 0.0, -GRAVITY_M_S2 * 2.0)).norm() < 1e-9);
    }

    #[test]
    fn rk4_error_falls_with_the_fourth_power_of_the_step() {
        let reference = tumbling(1.25e-4, 0.5);
        let err = |dt: f64| {
            let b = tumbling(dt, 0.5);
            b.state.attitude.angle_to(&reference.state.attitude)
                + (b.state.body_rates_rad_s - reference.state.body_rates_rad_s).norm()
        };
        let (e1, e2) = (err(4e-3), err(2e-3));
        let order = (e1 / e2).log2();
        assert!(
            (3.5..4.6).contains(&order),
            "observed order {order} ({e1}, {e2})"
        );
    }

    #[test]
    fn resting_on_the_floor_with_motors_off_stays_put_and_uncrashed() {
        let mut body = QuadBody::new(
            QuadParams::default(),
            BodyState::at_rest(Vector3::zeros(), 1.0),
        );
        for _ in 0..1000 {
            body.step(1e-3, &[0.0; 4], &Vector3::zeros());
        }
        assert_eq!(body.state.position_m, Vector3::zeros());
        assert!(!body.crashed && body.on_ground);
    }

    #[test]
    fn hover_thrust_command_balances_weight() {
        let p = QuadParams::default();
        let per_motor = p.hover_thrust_command() / f64::from(u16::MAX) * p.max_motor_thrust_n;
        assert!((4.0 * per_motor - p.mass_kg * GRAVITY_M_S2).abs() < 1e-12);
        // facts.md: hover ≈ 38 800 for 29 g.
        assert!((p.hover_thrust_command() - 38_800.0).abs() < 100.0);
    }
}
