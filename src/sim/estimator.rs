//! The on-board state estimate the SITL's firmware flies on when its own position loop
//! runs (high-level commander): a stand-in for the Crazyflie's extended Kalman filter
//! (`stabilizer.estimator` = 2) fed with external poses.
//!
//! Per axis it is a linear Kalman filter on position and velocity with the firmware's
//! prediction model and noise (bitcraze/crazyflie-firmware 2026.08, `kalman_core.c`
//! `kalmanCorePredict`, `kalmanCoreAddProcessNoise`; `mm_pose.c`): in flight the
//! prediction takes only the thrust axis of the accelerometer (the body's x and y
//! specific force is assumed zero), on the ground the whole accelerometer; each external
//! pose corrects the position with `locSrv.extPosStdDev`. The attitude is taken as exact
//! (mocap-fed orientation, gyro bias calibrated at rest). So while poses arrive the
//! estimate tracks the truth within millimetres, and while none does (a radio blackout
//! takes the external poses with it) it drifts the way the real filter does: rotor drag
//! and wind, which the flight model of the prediction leaves out, integrate into
//! velocity and position error.

use nalgebra::{Matrix2, UnitQuaternion, Vector2, Vector3};

use super::GRAVITY_M_S2;

/// Process noise of the acceleration, m/s², horizontal and vertical (`kalman_core.c`,
/// `procNoiseAcc_xy` = 0.5, `procNoiseAcc_z` = 1.0).
const PROC_NOISE_ACC_M_S2: [f64; 3] = [0.5, 0.5, 1.0];
/// Initial standard deviations of position and velocity, m and m/s (`kalman_core.c`,
/// `stdDevInitialPosition_xy` = 100, `_z` = 1, `stdDevInitialVelocity` = 0.01).
const INITIAL_STD: [[f64; 2]; 3] = [[100.0, 0.01], [100.0, 0.01], [1.0, 0.01]];

/// Position and velocity per axis with their covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct OnboardEstimator {
    x: [Vector2<f64>; 3],
    cov: [Matrix2<f64>; 3],
    /// External poses fused.
    pub poses_fused: u64,
    /// Time of the newest fused pose, s.
    pub last_pose_s: Option<f64>,
}

impl OnboardEstimator {
    /// The filter as it boots, at `position_m` at rest (`kalman.initialX/Y/Z`).
    pub fn new(position_m: Vector3<f64>) -> Self {
        Self {
            x: [0, 1, 2].map(|i| Vector2::new(position_m[i], 0.0)),
            cov: INITIAL_STD.map(|[p, v]| Matrix2::new(p * p, 0.0, 0.0, v * v)),
            poses_fused: 0,
            last_pose_s: None,
        }
    }

    /// Estimated position, m.
    pub fn position_m(&self) -> Vector3<f64> {
        Vector3::new(self.x[0][0], self.x[1][0], self.x[2][0])
    }

    /// Estimated velocity, m/s (world frame).
    pub fn velocity_m_s(&self) -> Vector3<f64> {
        Vector3::new(self.x[0][1], self.x[1][1], self.x[2][1])
    }

    /// Prediction over `dt_s` from the accelerometer's specific force `acc_g` (body frame,
    /// g) and the attitude; `flying` selects the thrust-axis-only model.
    pub fn predict(
        &mut self,
        dt_s: f64,
        attitude: &UnitQuaternion<f64>,
        acc_g: &Vector3<f64>,
        flying: bool,
    ) {
        let specific = if flying {
            Vector3::new(0.0, 0.0, acc_g.z)
        } else {
            *acc_g
        };
        let a = attitude * specific * GRAVITY_M_S2 - Vector3::new(0.0, 0.0, GRAVITY_M_S2);
        let f = Matrix2::new(1.0, dt_s, 0.0, 1.0);
        for i in 0..3 {
            let x = self.x[i];
            self.x[i] = Vector2::new(
                x[0] + x[1] * dt_s + 0.5 * a[i] * dt_s * dt_s,
                x[1] + a[i] * dt_s,
            );
            let q = PROC_NOISE_ACC_M_S2[i];
            let mut p = f * self.cov[i] * f.transpose();
            p[(0, 0)] += (q * dt_s * dt_s).powi(2);
            p[(1, 1)] += (q * dt_s).powi(2);
            self.cov[i] = p;
        }
    }

    /// Fuses an external position measured at `now_s` with standard deviation `std_m`.
    pub fn fuse_position(&mut self, now_s: f64, measured_m: &Vector3<f64>, std_m: f64) {
        if !measured_m.iter().all(|v| v.is_finite()) {
            return;
        }
        let r = std_m.max(1e-4).powi(2);
        for i in 0..3 {
            let p = self.cov[i];
            let s = p[(0, 0)] + r;
            let k = Vector2::new(p[(0, 0)] / s, p[(1, 0)] / s);
            let innovation = measured_m[i] - self.x[i][0];
            self.x[i] += k * innovation;
            let h = Vector2::new(1.0, 0.0);
            self.cov[i] = (Matrix2::identity() - k * h.transpose()) * p;
        }
        self.poses_fused += 1;
        self.last_pose_s = Some(now_s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converges_onto_steady_poses_from_a_wrong_start() {
        let mut e = OnboardEstimator::new(Vector3::zeros());
        let truth = Vector3::new(1.0, -2.0, 0.5);
        let level = UnitQuaternion::identity();
        for k in 0..200 {
            e.predict(0.01, &level, &Vector3::z(), false);
            e.fuse_position(f64::from(k) * 0.01, &truth, 0.01);
        }
        assert!((e.position_m() - truth).norm() < 1e-3, "{}", e.position_m());
        assert!(e.velocity_m_s().norm() < 1e-2, "{}", e.velocity_m_s());
    }

    #[test]
    fn in_flight_it_cannot_see_a_horizontal_specific_force() {
        // Drag decelerates the body (a horizontal specific force in the accelerometer);
        // the flight model drops it, so the estimate keeps the old velocity.
        let level = UnitQuaternion::identity();
        let drag = Vector3::new(-0.02, 0.0, 1.0);
        let mut flying = OnboardEstimator::new(Vector3::zeros());
        let mut ground = OnboardEstimator::new(Vector3::zeros());
        for _ in 0..100 {
            flying.predict(0.01, &level, &drag, true);
            ground.predict(0.01, &level, &drag, false);
        }
        assert!(flying.velocity_m_s().x.abs() < 1e-12);
        assert!((ground.velocity_m_s().x + 0.02 * GRAVITY_M_S2).abs() < 1e-9);
        // Hover thrust balances gravity exactly: no vertical drift either way.
        assert!(flying.velocity_m_s().z.abs() < 1e-12);
    }
}
