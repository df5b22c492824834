//! The PID of the Crazyflie firmware (`pid.c`, `pidUpdate`), shared by the emulated
//! attitude, rate, position and velocity loops: derivative on the measurement, an
//! integral clamped to its limit, and the sum clamped to an output limit when one is set.
//! The optional derivative low-pass filter is not emulated: every loop we emulate either
//! runs with it disabled (attitude, rate) or has kd = 0 (position, velocity).

/// One PID.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Pid {
    kp: f64,
    ki: f64,
    kd: f64,
    i_limit: f64,
    /// Output clamp; 0 means none (`outputLimit`).
    pub(crate) output_limit: f64,
    integ: f64,
    prev_measured: f64,
}

impl Pid {
    /// `[kp, ki, kd, integration limit]`, no output limit.
    pub(crate) fn new(g: [f64; 4]) -> Self {
        Self {
            kp: g[0],
            ki: g[1],
            kd: g[2],
            i_limit: g[3],
            output_limit: 0.0,
            integ: 0.0,
            prev_measured: 0.0,
        }
    }

    /// `pidReset` with the measurement the derivative starts from.
    pub(crate) fn reset(&mut self, actual: f64) {
        self.integ = 0.0;
        self.prev_measured = actual;
    }

    /// One update; `is_yaw` wraps errors to ±180° (degrees).
    pub(crate) fn update(&mut self, desired: f64, measured: f64, dt: f64, is_yaw: bool) -> f64 {
        let wrap = |x: f64| {
            if !is_yaw {
                x
            } else if x > 180.0 {
                x - 360.0
            } else if x < -180.0 {
                x + 360.0
            } else {
                x
            }
        };
        let error = wrap(desired - measured);
        let delta = wrap(-(measured - self.prev_measured));
        self.prev_measured = measured;
        self.integ = (self.integ + error * dt).clamp(-self.i_limit, self.i_limit);
        let out = self.kp * error + self.kd * delta / dt + self.ki * self.integ;
        if self.output_limit > 0.0 {
            out.clamp(-self.output_limit, self.output_limit)
        } else {
            out
        }
    }
}
