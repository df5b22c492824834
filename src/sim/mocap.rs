//! Motion-capture emulation: samples the true body at the mocap rate and passes each frame
//! through seeded faults (Gaussian noise, latency and jitter, random and scheduled
//! dropouts, occlusions, frozen frames, jumps, NaN injection, a wrong object name), each
//! either drawn per frame or scheduled in windows of simulated time ([`TimeWindow`]). Each
//! frame is stamped with its time of validity (the physics time of the sampled state) and
//! its delivery time.

use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::channel::{in_any, DelayLine, TimeWindow};
use super::quad::BodyState;
use super::radio::{check_non_negative, check_probability, half_normal};
use super::{rng_stream, SimError};
use crate::mocap::vicon::vicon_euler_from_rotation;

/// Name an object carries when the wrong-name fault fires.
pub const WRONG_OBJECT_NAME: &str = "intruder";

/// A scheduled displacement of the reported position: the tracker mislabels markers and
/// reports the object `offset_m` away from where it is while the window lasts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseOffset {
    /// When the reported pose is displaced.
    pub window: TimeWindow,
    /// Displacement added to the position, m, world frame.
    pub offset_m: [f64; 3],
}

/// Faults of the mocap emulation. All probabilities are per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MocapFaults {
    /// Frame rate, Hz. Default 120 (the paper's Vicon setup).
    pub rate_hz: f64,
    /// Standard deviation of position noise per axis, m. Default 0.0005.
    pub position_noise_std_m: f64,
    /// Standard deviation of noise on each Euler angle, rad. Default 0.002.
    pub rotation_noise_std_rad: f64,
    /// Latency from validity to delivery, s. Default 0.005.
    pub latency_s: f64,
    /// Standard deviation of extra, non-negative (half-normal) latency, s. Default 0.
    pub latency_jitter_s: f64,
    /// Probability that a frame is not delivered. Default 0.
    pub dropout_probability: f64,
    /// Windows in which no frame is delivered. Default none.
    pub dropout_windows: Vec<TimeWindow>,
    /// Windows in which the object is occluded: frames arrive with `occluded = true` and
    /// zero pose. Default none.
    pub occlusion_windows: Vec<TimeWindow>,
    /// Windows in which frames repeat the last pose delivered before the window (a frozen
    /// tracker), with new frame numbers and times. Default none.
    pub frozen_windows: Vec<TimeWindow>,
    /// Probability that a frame's position jumps by `jump_magnitude_m` in a random
    /// direction (one-frame outlier). Default 0.
    pub jump_probability: f64,
    /// Size of a jump, m. Default 0.3.
    pub jump_magnitude_m: f64,
    /// Probability that a frame's position and rotation are NaN. Default 0.
    pub nan_probability: f64,
    /// Probability that a frame carries [`WRONG_OBJECT_NAME`] instead of the object's name.
    /// Default 0.
    pub wrong_name_probability: f64,
    /// Scheduled jumps: windows in which the position is displaced. Default none.
    pub offset_windows: Vec<PoseOffset>,
    /// Windows in which every frame's position and rotation are NaN. Default none.
    pub nan_windows: Vec<TimeWindow>,
    /// Windows in which every frame carries [`WRONG_OBJECT_NAME`]. Default none.
    pub wrong_name_windows: Vec<TimeWindow>,
}

impl Default for MocapFaults {
    fn default() -> Self {
        Self {
            rate_hz: 120.0,
            position_noise_std_m: 0.0005,
            rotation_noise_std_rad: 0.002,
            latency_s: 0.005,
            latency_jitter_s: 0.0,
            dropout_probability: 0.0,
            dropout_windows: Vec::new(),
            occlusion_windows: Vec::new(),
            frozen_windows: Vec::new(),
            jump_probability: 0.0,
            jump_magnitude_m: 0.3,
            nan_probability: 0.0,
            wrong_name_probability: 0.0,
            offset_windows: Vec::new(),
            nan_windows: Vec::new(),
            wrong_name_windows: Vec::new(),
        }
    }
}

impl MocapFaults {
    /// Exact, immediate frames at 120 Hz.
    pub fn ideal() -> Self {
        Self {
            position_noise_std_m: 0.0,
            rotation_noise_std_rad: 0.0,
            latency_s: 0.0,
            ..Self::default()
        }
    }

    /// Checks ranges, naming the bad key.
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(SimError::Config("mocap.rate_hz".into()));
        }
        check_non_negative("mocap.position_noise_std_m", self.position_noise_std_m)?;
        check_non_negative("mocap.rotation_noise_std_rad", self.rotation_noise_std_rad)?;
        check_non_negative("mocap.latency_s", self.latency_s)?;
        check_non_negative("mocap.latency_jitter_s", self.latency_jitter_s)?;
        check_non_negative("mocap.jump_magnitude_m", self.jump_magnitude_m)?;
        check_probability("mocap.dropout_probability", self.dropout_probability)?;
        check_probability("mocap.jump_probability", self.jump_probability)?;
        check_probability("mocap.nan_probability", self.nan_probability)?;
        check_probability("mocap.wrong_name_probability", self.wrong_name_probability)?;
        for (key, ws) in [
            ("mocap.dropout_windows", &self.dropout_windows),
            ("mocap.occlusion_windows", &self.occlusion_windows),
            ("mocap.frozen_windows", &self.frozen_windows),
            ("mocap.nan_windows", &self.nan_windows),
            ("mocap.wrong_name_windows", &self.wrong_name_windows),
        ] {
            if ws.iter().any(|w| !w.is_valid()) {
                return Err(SimError::Config(key.into()));
            }
        }
        let offset_ok =
            |o: &PoseOffset| o.window.is_valid() && o.offset_m.iter().all(|v| v.is_finite());
        if !self.offset_windows.iter().all(offset_ok) {
            return Err(SimError::Config("mocap.offset_windows".into()));
        }
        Ok(())
    }
}

/// One mocap frame as delivered to the ground station.
#[derive(Debug, Clone, PartialEq)]
pub struct MocapFrame {
    /// Tracker frame counter (counts every sampled frame, delivered or not).
    pub frame_number: u32,
    /// Simulated time at which the pose was true, s.
    pub time_of_validity_s: f64,
    /// Simulated time at which the frame reaches the ground station, s.
    pub delivered_s: f64,
    /// Object name.
    pub object_name: String,
    /// Position in the world, m.
    pub position_m: [f64; 3],
    /// Vicon Euler rotation (see [`crate::mocap::vicon::rotation_from_vicon_euler`]), rad.
    pub rotation_rad: [f64; 3],
    /// Whether the object was occluded (then the pose is zero).
    pub occluded: bool,
}

/// Draws made for every frame whatever the faults, so that one fault's schedule does not
/// shift the random stream of the others.
struct Draws {
    pos_noise: [f64; 3],
    rot_noise: [f64; 3],
    jitter_s: f64,
    dropout: f64,
    jump: f64,
    jump_dir: [f64; 3],
    nan: f64,
    wrong_name: f64,
}

/// The mocap emulation for one object.
#[derive(Debug, Clone)]
pub(crate) struct MocapEmulator {
    faults: MocapFaults,
    object_name: String,
    rng: ChaCha8Rng,
    next_frame: u64,
    line: DelayLine<MocapFrame>,
    last_pose: Option<([f64; 3], [f64; 3])>,
}

impl MocapEmulator {
    pub(crate) fn new(faults: MocapFaults, object_name: String, seed: u64, stream: u64) -> Self {
        Self {
            faults,
            object_name,
            rng: rng_stream(seed, stream),
            next_frame: 0,
            line: DelayLine::default(),
            last_pose: None,
        }
    }

    /// Time the next frame is due, s.
    pub(crate) fn next_due_s(&self) -> f64 {
        self.next_frame as f64 / self.faults.rate_hz
    }

    fn draw(&mut self) -> Draws {
        let f = &self.faults;
        let (sp, sr, sj) = (
            f.position_noise_std_m,
            f.rotation_noise_std_rad,
            f.latency_jitter_s,
        );
        let mut normal = || -> f64 { self.rng.sample(rand_distr::StandardNormal) };
        let pos_noise = [normal() * sp, normal() * sp, normal() * sp];
        let rot_noise = [normal() * sr, normal() * sr, normal() * sr];
        let jump_dir = [normal(), normal(), normal()];
        let jitter_s = half_normal(&mut self.rng, sj);
        Draws {
            pos_noise,
            rot_noise,
            jitter_s,
            dropout: self.rng.random(),
            jump: self.rng.random(),
            jump_dir,
            nan: self.rng.random(),
            wrong_name: self.rng.random(),
        }
    }

    /// Samples `body`, true at `t_s`, as the next frame and queues it for delivery.
    pub(crate) fn sample(&mut self, t_s: f64, body: &BodyState) {
        let frame_number = self.next_frame as u32;
        self.next_frame += 1;
        let d = self.draw();
        let f = &self.faults;
        if d.dropout < f.dropout_probability || in_any(&f.dropout_windows, t_s) {
            return;
        }
        let occluded = in_any(&f.occlusion_windows, t_s);
        let frozen = in_any(&f.frozen_windows, t_s);
        let (mut position_m, mut rotation_rad) = match (occluded, frozen, self.last_pose) {
            (true, _, _) => ([0.0; 3], [0.0; 3]),
            (false, true, Some(last)) => last,
            _ => {
                let p = body.position_m + Vector3::from(d.pos_noise);
                let e = vicon_euler_from_rotation(&body.attitude);
                let r = [
                    e[0] + d.rot_noise[0],
                    e[1] + d.rot_noise[1],
                    e[2] + d.rot_noise[2],
                ];
                ([p.x, p.y, p.z], r)
            }
        };
        if !occluded && !frozen {
            self.last_pose = Some((position_m, rotation_rad));
        }
        if !occluded && d.jump < f.jump_probability {
            let dir = Vector3::from(d.jump_dir);
            let dir = dir.try_normalize(1e-12).unwrap_or_else(Vector3::x);
            for (p, k) in position_m.iter_mut().zip(dir.iter()) {
                *p += k * f.jump_magnitude_m;
            }
        }
        if !occluded {
            for o in f.offset_windows.iter().filter(|o| o.window.contains(t_s)) {
                for (p, k) in position_m.iter_mut().zip(o.offset_m) {
                    *p += k;
                }
            }
        }
        if d.nan < f.nan_probability || in_any(&f.nan_windows, t_s) {
            position_m = [f64::NAN; 3];
            rotation_rad = [f64::NAN; 3];
        }
        let object_name =
            if d.wrong_name < f.wrong_name_probability || in_any(&f.wrong_name_windows, t_s) {
                WRONG_OBJECT_NAME.to_owned()
            } else {
                self.object_name.clone()
            };
        let delivered_s = t_s + f.latency_s + d.jitter_s;
        self.line.push(
            delivered_s,
            MocapFrame {
                frame_number,
                time_of_validity_s: t_s,
                delivered_s,
                object_name,
                position_m,
                rotation_rad,
                occluded,
            },
        );
    }

    /// Frames delivered by `now_s`, in delivery order.
    pub(crate) fn poll(&mut self, now_s: f64) -> Vec<MocapFrame> {
        self.line.pop_arrived(now_s)
    }
}

/// The true attitude as a unit quaternion from a frame's Euler rotation (for tests).
pub fn frame_attitude(frame: &MocapFrame) -> UnitQuaternion<f64> {
    crate::mocap::vicon::rotation_from_vicon_euler(frame.rotation_rad)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames of a body at rest at (1, 2, 3), sampled at 120 Hz for 3 s under `faults`.
    fn frames_at_rest(faults: MocapFaults) -> Vec<MocapFrame> {
        faults.validate().expect("valid faults");
        let body = BodyState::at_rest(Vector3::new(1.0, 2.0, 3.0), 0.0);
        let mut emu = MocapEmulator::new(faults, "cf1".into(), 3, 0);
        while emu.next_due_s() < 3.0 {
            let t = emu.next_due_s();
            emu.sample(t, &body);
        }
        emu.poll(10.0)
    }

    #[test]
    fn scheduled_jumps_nan_and_wrong_names_hit_only_their_windows() {
        let frames = frames_at_rest(MocapFaults {
            offset_windows: vec![PoseOffset {
                window: TimeWindow::lasting(0.5, 0.5),
                offset_m: [0.5, 0.0, 0.0],
            }],
            nan_windows: vec![TimeWindow::lasting(1.5, 0.25)],
            wrong_name_windows: vec![TimeWindow::from_on(2.5)],
            ..MocapFaults::ideal()
        });
        assert_eq!(frames.len(), 360);
        for f in &frames {
            let t = f.time_of_validity_s;
            let expected_x = if (0.5..1.0).contains(&t) { 1.5 } else { 1.0 };
            if (1.5..1.75).contains(&t) {
                assert!(f.position_m.iter().all(|v| v.is_nan()), "NaN at {t}");
            } else {
                assert_eq!(f.position_m[0], expected_x, "x at {t}");
            }
            let expected_name = if t >= 2.5 { WRONG_OBJECT_NAME } else { "cf1" };
            assert_eq!(f.object_name, expected_name, "name at {t}");
        }
    }

    #[test]
    fn a_permanent_dropout_delivers_nothing_after_its_start() {
        let frames = frames_at_rest(MocapFaults {
            dropout_windows: vec![TimeWindow::from_on(1.0)],
            ..MocapFaults::ideal()
        });
        assert_eq!(frames.len(), 120);
        assert!(frames.iter().all(|f| f.time_of_validity_s < 1.0));
    }

    #[test]
    fn rejects_malformed_schedules_naming_the_key() {
        let bad_offset = MocapFaults {
            offset_windows: vec![PoseOffset {
                window: TimeWindow::lasting(1.0, 1.0),
                offset_m: [f64::NAN, 0.0, 0.0],
            }],
            ..MocapFaults::default()
        };
        let err = bad_offset.validate().expect_err("NaN offset");
        assert!(err.to_string().contains("mocap.offset_windows"), "{err}");
        let bad_window = MocapFaults {
            nan_windows: vec![TimeWindow {
                start_s: 2.0,
                end_s: 1.0,
            }],
            ..MocapFaults::default()
        };
        let err = bad_window.validate().expect_err("reversed window");
        assert!(err.to_string().contains("mocap.nan_windows"), "{err}");
    }
}
