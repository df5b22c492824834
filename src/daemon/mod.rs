//! Flight orchestration: wires the simulator or the real world (mocap source, link) to
//! the synchronous flight stack in [`crate::control`].
//!
//! Two runners share the same [`crate::control::Pilot`]:
//! * [`run_lockstep`] / [`fly_sitl_fast`]: no tokio, the SITL in process, advanced tick
//!   by tick as fast as the CPU allows (tests, `fly --fast`);
//! * [`fly`]: the tokio daemon, paced in real time — a mocap task (SITL or Vicon UDP),
//!   the 100 Hz control loop (interval with a missed-tick policy, jitter measured), a
//!   link task (SITL, UDP or Crazyradio), Ctrl-C handling, ≈1 Hz status lines on stderr,
//!   and a [`tokio::sync::broadcast`] stream of [`Record`]s for a recorder.
//!
//! Both end with a [`FlightSummary`]. [`run_swarm_lockstep`] flies several drones in
//! one room lock-step, one lock-step drone each, and [`fly_swarm`] flies them paced over
//! their own links with one mocap stream; both end with a [`SwarmSummary`].

mod lockstep;
mod paced;
mod paced_swarm;
pub mod pacer;

mod summary;
mod swarm;
mod tick;

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;

use thiserror::Error;

pub use crate::record::{JitterSummary, Record, TruthSample};
pub use lockstep::{fly_sitl_fast, run_lockstep, LockstepHooks};
pub use paced::{fly, Endpoints, LinkTamper, PacedHooks, PoseTamper};
pub use paced_swarm::{fly_swarm, SwarmEndpoints, SwarmRecords};
pub use summary::{FlightSummary, MocapSummary};
pub use swarm::{
    run_swarm_lockstep, DroneSummary, SwarmDrone, SwarmHooks, SwarmPlan, SwarmSummary,
};

use crate::control::{ControlConfig, ControlError, Mission, OperatorRequest};
use crate::link::params::ParamSetting;
use crate::link::{Link, LinkError};
use crate::mocap::{MocapError, MocapPose};
use crate::scene::Point2;
use crate::sim::{MocapFrame, SimConfig, SimError};

/// Default name of the tracked object.
pub const DEFAULT_MOCAP_OBJECT: &str = "cf1";

/// Every runner, lock-step or paced, one drone or a swarm, ticks on this long after the
/// flight is done, so the record and the simulator show where it ended, s (the lock-step
/// runners used 0.5, the paced ones 0.3).
pub(crate) const AFTER_DONE_S: f64 = 0.5;

/// What can stop a flight from being flown.
#[derive(Debug, Error)]
pub enum FlyError {
    /// Bad control configuration or mission.
    #[error(transparent)]
    Control(#[from] ControlError),
    /// The link failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The mocap source failed.
    #[error(transparent)]
    Mocap(#[from] MocapError),
    /// The simulator refused its configuration.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Anything else (task failure, summary file).
    #[error("{0}")]
    Other(String),
}

/// Ctrl-C presses, shared between whoever presses (the daemon's signal handler, a test)
/// and the runner that turns them into an [`OperatorRequest`]. Cheap to clone.
#[derive(Debug, Clone, Default)]
pub struct Interrupts(Arc<AtomicU32>);

impl Interrupts {
    /// One press.
    pub fn press(&self) {
        self.0.fetch_add(1, Ordering::SeqCst);
    }

    /// Presses so far.
    pub fn presses(&self) -> u32 {
        self.0.load(Ordering::SeqCst)
    }

    /// What the presses so far ask for.
    pub fn request(&self) -> OperatorRequest {
        OperatorRequest::from_presses(self.presses())
    }
}

/// The message of a caught panic's payload.
pub(crate) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "non-text panic payload".to_string())
}

/// Everything a flight needs besides the field and the room.
#[derive(Debug, Clone)]
pub struct FlightPlan {
    /// Goal, height, speed, radius, mode.
    pub mission: Mission,
    /// Controller, reference, estimator, failsafe and phase settings.
    pub control: ControlConfig,
    /// The simulator (SITL links): start position, faults, seed.
    pub sim: SimConfig,
    /// Parameters pushed on connect (`firmware-config/params.toml`).
    pub params: Vec<ParamSetting>,
    /// Name of the tracked object in the mocap stream.
    pub mocap_object: String,
    /// Give up after this long on the flight clock, s.
    pub max_duration_s: f64,
    /// How the in-process SITL's mocap frames are stamped.
    pub sim_mocap_stamps: SimMocapStamps,
}

/// How the in-process SITL's mocap frames reach the estimator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum SimMocapStamps {
    /// Stamped with the emulator's time of validity, as a source that stamps its frames
    /// would (the default: the estimator sees no receive jitter at all).
    #[default]
    Truth,
    /// As a Vicon stream reaches the ground: stamped from the frames' delivery times the
    /// way `control.mocap.stamps` says (the fitted frame clock, or the raw delivery time),
    /// duplicate and reordered frames dropped.
    Stream,
}

/// The ground station's reading of the in-process SITL's mocap frames.
pub(crate) struct SimPoses {
    object: String,
    /// The stamping and frame clock of [`SimMocapStamps::Stream`].
    stream: Option<(crate::mocap::MocapStamps, crate::mocap::FrameClock)>,
}

impl SimPoses {
    pub(crate) fn new(plan: &FlightPlan) -> Self {
        let m = plan.control.mocap;
        Self {
            object: plan.mocap_object.clone(),
            stream: (plan.sim_mocap_stamps == SimMocapStamps::Stream)
                .then(|| (m.stamps, crate::mocap::FrameClock::new(m.fit_window_frames))),
        }
    }

    /// The poses of the tracked object among `frames` (in delivery order).
    pub(crate) fn poses(&mut self, frames: &[MocapFrame]) -> Vec<MocapPose> {
        let Some((stamps, clock)) = self.stream.as_mut() else {
            return poses_from_sim(frames, &self.object);
        };
        let object = self.object.as_str();
        frames
            .iter()
            .filter_map(|f| {
                let fitted_s = match clock.observe(f.frame_number, f.delivered_s) {
                    crate::mocap::Observed::Stale => return None,
                    crate::mocap::Observed::Fresh { fitted_s, .. } => fitted_s,
                };
                let t_valid_s = match stamps {
                    crate::mocap::MocapStamps::FrameClock => fitted_s,
                    crate::mocap::MocapStamps::Received => f.delivered_s,
                };
                sim_pose(f, object).map(|p| MocapPose { t_valid_s, ..p })
            })
            .collect()
    }
}

impl FlightPlan {
    /// A plan with default configuration, the simulator's drone on the floor at `start`.
    pub fn new(mission: Mission, start: Point2) -> Self {
        Self {
            mission,
            control: ControlConfig::default(),
            sim: SimConfig {
                initial_position_m: [start[0], start[1], 0.0],
                ..SimConfig::default()
            },
            params: Vec::new(),
            mocap_object: DEFAULT_MOCAP_OBJECT.to_string(),
            max_duration_s: 180.0,
            sim_mocap_stamps: SimMocapStamps::default(),
        }
    }
}

/// What a flight puts on the air beside the pilot's setpoints (both runners).
#[derive(Debug, Clone, Copy)]
pub(crate) struct PacketRules {
    /// Forward the newest pose as external pose (the link says whether the drone wants it).
    pub(crate) forwards_ext_pose: bool,
    /// Keep the supervisor's emergency-stop watchdog fed (`failsafe.estop_watchdog`).
    pub(crate) estop_watchdog: bool,
    /// By which paths the drone takes the emergency stop and its watchdog (its link
    /// knows its protocol version once the push has read it).
    pub(crate) safety: crate::link::crtp::SafetyPaths,
}

impl PacketRules {
    /// The rules for `link` under `failsafe`.
    pub(crate) fn new(link: &dyn Link, failsafe: &crate::control::FailsafeConfig) -> Self {
        Self {
            forwards_ext_pose: link.forwards_ext_pose(),
            estop_watchdog: failsafe.estop_watchdog,
            safety: link.safety_paths(),
        }
    }
}

/// What one tick hands to the link, in the order it is sent (both runners).
pub(crate) struct TickPackets {
    /// The setpoint's bytes; empty while the radio is lost (the stream stops).
    pub(crate) setpoint: Vec<u8>,
    /// Then: the supervisor's emergency stop (port 9, `CMD_EMERGENCY_STOP`, or its older
    /// path for a firmware without that port, [`crate::link::crtp::SafetyPaths`]) when this
    /// tick is the operator's abort (it latches on board: the supervisor locks until a
    /// reboot, so the motors stay off whatever setpoint arrives after it); the newest
    /// pose the pilot used as external pose (`locSrv` generic type 8) when the link forwards poses; and,
    /// from the first tick that commands the drone, the emergency-stop watchdog's
    /// notification (`CMD_EMERGENCY_STOP_WATCHDOG`), every tick, radio lost or not: the
    /// ground station is alive.
    pub(crate) extra: Vec<Vec<u8>>,
}

/// The packets of one tick's output (see [`TickPackets`]).
#[allow(clippy::cast_possible_truncation)] // the external pose carries f32
pub(crate) fn tick_packets(out: &crate::control::TickOutput, rules: PacketRules) -> TickPackets {
    let setpoint = out
        .setpoint
        .map_or_else(Vec::new, |s| s.encode().to_bytes());
    let mut extra = Vec::new();
    if out
        .events
        .iter()
        .any(|e| e.cause == crate::control::EventCause::AbortRequested)
    {
        extra.push(rules.safety.emergency_stop().to_bytes());
    }
    // Only a pose the pilot took: a rejected one (a jump, a NaN, a frozen tracker's
    // repeat, anything once mocap is untrusted) would mislead the drone's estimator too.
    if let Some(p) = out.poses_used.last().filter(|_| rules.forwards_ext_pose) {
        extra.push(ext_pose(p).encode().to_bytes());
    }
    if rules.estop_watchdog && out.phase != crate::control::FlightPhase::WaitingForMocap {
        extra.push(rules.safety.emergency_stop_watchdog().to_bytes());
    }
    TickPackets { setpoint, extra }
}

/// A mocap pose as the firmware takes it (`struct CrtpExtPose`: f32 position and
/// quaternion), for the unicast and the packed external pose alike.
#[allow(clippy::cast_possible_truncation)] // the external pose carries f32
pub(crate) fn ext_pose(p: &MocapPose) -> crate::link::crtp::ExtPose {
    crate::link::crtp::ExtPose {
        pos_in_world_m: p.position_m.map(|v| v as f32),
        quat_xyzw: p.quat_xyzw.map(|v| v as f32),
    }
}

/// The poses of `object` among the SITL's `frames`, stamped with their time of validity.
pub fn poses_from_sim(frames: &[MocapFrame], object: &str) -> Vec<MocapPose> {
    frames.iter().filter_map(|f| sim_pose(f, object)).collect()
}

/// The pose of one SITL frame of `object`, stamped with its time of validity; `None` for
/// another object or an occluded frame.
fn sim_pose(f: &MocapFrame, object: &str) -> Option<MocapPose> {
    (f.object_name == object && !f.occluded).then(|| MocapPose {
        t_valid_s: f.time_of_validity_s,
        frame_number: f.frame_number,
        position_m: f.position_m,
        quat_xyzw: crate::mocap::quat_from_vicon_euler(f.rotation_rad),
        t_received_s: Some(f.delivered_s),
    })
}

/// Writes `summary` (a [`FlightSummary`] or a [`SwarmSummary`]) as pretty JSON to `path`.
pub fn write_summary_json<S: serde::Serialize>(
    summary: &S,
    path: &std::path::Path,
) -> Result<(), FlyError> {
    let text = serde_json::to_string_pretty(summary).map_err(|e| FlyError::Other(e.to_string()))?;
    std::fs::write(path, text).map_err(|e| FlyError::Other(format!("{}: {e}", path.display())))
}
