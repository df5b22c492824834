//! The height profile of a landing in place, flown without mocap: fast while high, slow
//! near the floor, and never stopping, because a dead-reckoned estimate cannot tell where
//! the floor is.
//!
//! Without mocap nothing measures the drone's horizontal position, and it drifts: on the
//! real firmware a residual tilt of 0.1–0.4° after the brake moved it 0.05–0.5 m over a
//! 4 s descent at a steady 0.25 m/s (measured in `flight_firmware::every_fault`, mocap
//! cells; the drift grows with the square of the time). The descent therefore spends as
//! little time in the air as the touchdown allows: it accelerates to a fast speed, keeps
//! it down to a height, slows to the touchdown speed there and keeps that until the floor
//! stops it. Every segment has a constant acceleration, so the height and the vertical
//! speed are continuous.

/// A descent from rest at `z0`: down at `fast_m_s` until `slow_below_m`, then on at
/// `slow_m_s` for ever, changing speed at `accel_m_s2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Descent {
    z0: f64,
    accel_m_s2: f64,
    /// Durations of the speed-up, the fast run and the slow-down, s (the speed-up ends at
    /// the fast speed, or less when the descent starts too low to reach it).
    segments_s: [f64; 3],
}

/// One constant-acceleration piece of a [`Descent`]: from `t0_s`, at height `z0` and
/// vertical speed `v0`, for `duration_s` (the last for ever) at `accel_m_s2`.
#[derive(Debug, Clone, Copy)]
struct Segment {
    t0_s: f64,
    z0: f64,
    v0: f64,
    duration_s: f64,
    accel_m_s2: f64,
}

impl Segment {
    /// Height and speed `dt` into the segment.
    fn at(&self, dt: f64) -> (f64, f64) {
        let a = self.accel_m_s2;
        (self.z0 + self.v0 * dt + 0.5 * a * dt * dt, self.v0 + a * dt)
    }
}

impl Descent {
    /// The profile from rest at `z0`. When `z0` is already below `slow_below_m` (or too
    /// close above it to speed up and slow down again) it speeds up to at most what it
    /// can shed before that height, and never to less than `slow_m_s`.
    pub(crate) fn new(
        z0: f64,
        slow_below_m: f64,
        fast_m_s: f64,
        slow_m_s: f64,
        accel_m_s2: f64,
    ) -> Self {
        let a = accel_m_s2;
        let drop = (z0 - slow_below_m).max(0.0);
        // Speeding up to v and slowing to the slow speed covers (2v² − v_s²) / 2a.
        let reachable = (a * drop + 0.5 * slow_m_s * slow_m_s).sqrt();
        let peak = reachable.min(fast_m_s).max(slow_m_s);
        let up_s = peak / a;
        let down_s = (peak - slow_m_s) / a;
        let used = (2.0 * peak * peak - slow_m_s * slow_m_s) / (2.0 * a);
        let fast_s = ((drop - used) / peak).max(0.0);
        Self {
            z0,
            accel_m_s2: a,
            segments_s: [up_s, fast_s, down_s],
        }
    }

    /// The speed-up, the fast run, the slow-down and the slow run for ever.
    fn segments(&self) -> [Segment; 4] {
        let a = self.accel_m_s2;
        let mut at = Segment {
            t0_s: 0.0,
            z0: self.z0,
            v0: 0.0,
            duration_s: self.segments_s[0],
            accel_m_s2: -a,
        };
        let durations = [self.segments_s[1], self.segments_s[2], f64::INFINITY];
        let accels = [0.0, a, 0.0];
        let mut out = [at; 4];
        for (i, (duration_s, accel_m_s2)) in durations.into_iter().zip(accels).enumerate() {
            let (z0, v0) = at.at(at.duration_s);
            at = Segment {
                t0_s: at.t0_s + at.duration_s,
                z0,
                v0,
                duration_s,
                accel_m_s2,
            };
            out[i + 1] = at;
        }
        out
    }

    /// Height, vertical velocity and vertical acceleration `t_s` after the start (before
    /// it, the start at rest).
    pub(crate) fn sample(&self, t_s: f64) -> (f64, f64, f64) {
        let t = t_s.max(0.0);
        let segments = self.segments();
        let s = segments
            .iter()
            .find(|s| t <= s.t0_s + s.duration_s)
            .unwrap_or(&segments[3]);
        let (z, v) = s.at(t - s.t0_s);
        (z, v, s.accel_m_s2)
    }

    /// When the height reaches `z1`, s after the start (0 when it starts below).
    pub(crate) fn time_to(&self, z1: f64) -> f64 {
        if z1 >= self.z0 {
            return 0.0;
        }
        let segments = self.segments();
        // The height only falls, and the last segment falls for ever: some segment ends
        // at or below `z1`.
        let s = segments
            .iter()
            .find(|s| s.duration_s.is_infinite() || s.at(s.duration_s).0 <= z1)
            .unwrap_or(&segments[3]);
        // Solve z0 + v0 t + a t²/2 = z1 for the first t ≥ 0 (v0 ≤ 0).
        let (a, v, dz) = (s.accel_m_s2, s.v0, z1 - s.z0);
        let t = if a.abs() < 1e-12 {
            dz / v
        } else {
            (-v - (v * v + 2.0 * a * dz).max(0.0).sqrt()) / a
        };
        let t = if t.is_finite() && t >= 0.0 { t } else { 0.0 };
        s.t0_s + t.min(s.duration_s)
    }

    /// The speed at the end of the speed-up, m/s.
    #[cfg(test)]
    fn peak_m_s(&self) -> f64 {
        self.segments_s[0] * self.accel_m_s2
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn descent_from(z0: f64) -> Descent {
        Descent::new(z0, 0.35, 0.5, 0.25, 1.0)
    }

    #[test]
    fn a_descent_from_a_metre_runs_fast_then_slows_before_the_floor() {
        let d = descent_from(1.0);
        assert!((d.peak_m_s() - 0.5).abs() < 1e-12);
        let (z, v, _) = d.sample(1.0);
        assert!((v + 0.5).abs() < 1e-12, "fast at 1 s: {v}");
        assert!(z > 0.35);
        let t_slow = d.time_to(0.35);
        let (_, v, _) = d.sample(t_slow + 1e-9);
        assert!((v + 0.25).abs() < 1e-6, "slow from 0.35 m: {v}");
        // It never stops: past the floor it goes on at the slow speed.
        let (z, v, _) = d.sample(100.0);
        assert!(z < -10.0 && (v + 0.25).abs() < 1e-12);
    }

    #[test]
    fn the_two_speed_descent_reaches_the_floor_sooner_than_the_slow_one() {
        let two = descent_from(1.0).time_to(0.0);
        let slow = Descent::new(1.0, 0.35, 0.25, 0.25, 1.0).time_to(0.0);
        // From 1 m: 0.25 s + 0.375 m at 0.5 m/s + ... against 4 s at 0.25 m/s.
        assert!(two < slow - 1.0, "{two} s against {slow} s");
    }

    #[test]
    fn a_descent_starting_below_the_slow_height_runs_at_the_slow_speed() {
        let d = descent_from(0.2);
        assert!((d.peak_m_s() - 0.25).abs() < 1e-12);
        let (_, v, _) = d.sample(2.0);
        assert!((v + 0.25).abs() < 1e-12);
    }

    proptest! {
        #[test]
        fn height_and_speed_are_continuous_and_the_speed_never_exceeds_the_fast_one(
            z0 in -0.5f64..3.0,
            slow_below in 0.0f64..1.0,
            fast in 0.3f64..1.5,
            slow_frac in 0.1f64..1.0,
            accel in 0.3f64..3.0,
        ) {
            let slow = fast * slow_frac;
            let d = Descent::new(z0, slow_below, fast, slow, accel);
            let dt = 1e-4;
            let mut last = d.sample(0.0);
            prop_assert!((last.0 - z0).abs() < 1e-12 && last.1.abs() < 1e-12);
            let mut t = dt;
            while t < 8.0 {
                let s = d.sample(t);
                prop_assert!((s.0 - last.0).abs() <= fast * dt + 1e-9, "height jumps at {}", t);
                prop_assert!((s.1 - last.1).abs() <= accel * dt + 1e-9, "speed jumps at {}", t);
                prop_assert!(s.1 <= 1e-12 && s.1 >= -fast - 1e-9);
                last = s;
                t += dt;
            }
            // Below the slow height it is at most at the slow speed (within one step).
            let t_slow = d.time_to(slow_below);
            let (_, v, _) = d.sample(t_slow + 1e-6);
            prop_assert!(v >= -slow - 1e-3 * fast - accel * 1e-6, "{} at the slow height", v);
        }

        #[test]
        fn the_time_to_a_height_is_where_the_profile_reaches_it(
            z0 in 0.0f64..3.0,
            z1 in -0.5f64..3.0,
        ) {
            let d = descent_from(z0);
            let t = d.time_to(z1);
            if z1 >= z0 {
                prop_assert!(t == 0.0);
            } else {
                prop_assert!((d.sample(t).0 - z1).abs() < 1e-9, "{} at {} s", d.sample(t).0, t);
                prop_assert!(d.sample(t - 1e-3).0 > z1);
            }
        }
    }
}
