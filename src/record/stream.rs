//! The typed record stream a recorder (MCAP, rerun) consumes: everything the flight stack
//! saw and did, each stamped on the flight clock. The daemon produces it
//! ([`tick_records`] turns one control tick into records); `record` writes, replays and
//! reports it, without knowing the daemon.

use serde::{Deserialize, Serialize};

use crate::control::{
    ControlOutput, FlightEvent, FlightPhase, PoseRejection, RefPoint, StateEstimate, TickOutput,
};
use crate::field::FieldQuery;
use crate::link::LinkStats;
use crate::mocap::MocapPose;

/// The simulator's true state (SITL flights only).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthSample {
    /// Position, m.
    pub position_m: [f64; 3],
    /// Velocity, m/s.
    pub velocity_m_s: [f64; 3],
    /// Attitude `world_from_body` (x, y, z, w).
    pub quat_xyzw: [f64; 4],
    /// Whether the simulator judged a crash.
    pub crashed: bool,
}

impl TruthSample {
    /// From the simulator's body state.
    pub fn from_body(body: &crate::sim::BodyState, crashed: bool) -> Self {
        let q = body.attitude.quaternion();
        Self {
            position_m: body.position_m.into(),
            velocity_m_s: body.velocity_m_s.into(),
            quat_xyzw: [q.i, q.j, q.k, q.w],
            crashed,
        }
    }
}

/// One record of a flight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Record {
    /// A mocap pose as received (before the estimator judged it).
    MocapRaw {
        /// Receive time, s.
        t_s: f64,
        /// The pose (with its time of validity).
        pose: MocapPose,
    },
    /// A pose the estimator accepted.
    MocapUsed {
        /// Tick time, s.
        t_s: f64,
        /// The pose.
        pose: MocapPose,
    },
    /// A pose the estimator refused.
    MocapRejected {
        /// Tick time, s.
        t_s: f64,
        /// The pose.
        pose: MocapPose,
        /// Why.
        reason: PoseRejection,
    },
    /// The state estimate used by a tick.
    Estimate {
        /// Tick time, s.
        t_s: f64,
        /// The estimate.
        estimate: StateEstimate,
    },
    /// The reference tracked by a tick.
    Reference {
        /// Tick time, s.
        t_s: f64,
        /// The reference.
        reference: RefPoint,
    },
    /// The controller's output and the exact setpoint bytes sent.
    Control {
        /// Tick time, s.
        t_s: f64,
        /// Controller output, if it ran.
        output: Option<ControlOutput>,
        /// Angle-mode setpoint on a dead-reckoned estimate.
        dead_reckoning: bool,
        /// The CRTP packet (header + payload).
        setpoint_bytes: Vec<u8>,
    },
    /// The field and the true clearance at the estimated position.
    Field {
        /// Tick time, s.
        t_s: f64,
        /// Where it was queried (xy), m.
        position_m: [f64; 2],
        /// The answer.
        sample: FieldQuery,
        /// True clearance, m.
        clearance_m: Option<f64>,
    },
    /// Link statistics.
    Link {
        /// Time, s.
        t_s: f64,
        /// Counters.
        stats: LinkStats,
    },
    /// Battery voltage.
    Battery {
        /// Time, s.
        t_s: f64,
        /// Voltage, V.
        voltage_v: f64,
    },
    /// The simulator's true state.
    Truth {
        /// Time, s.
        t_s: f64,
        /// State.
        truth: TruthSample,
    },
    /// A phase transition.
    Event {
        /// The event.
        event: FlightEvent,
    },
    /// Timing of a control tick.
    Tick {
        /// Scheduled tick time, s.
        t_s: f64,
        /// Phase after the tick.
        phase: FlightPhase,
        /// Lateness of the tick against its schedule, s (paced runs).
        jitter_s: Option<f64>,
        /// Compute time of the tick, s (wall clock, from its start to its packets handed
        /// to the link).
        compute_s: f64,
        /// CPU time the control thread spent on it, s (records written before it was
        /// kept have none).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        compute_cpu_s: Option<f64>,
    },
    /// A line the drone printed on its console (port 0).
    Console {
        /// When the ground read it, s.
        t_s: f64,
        /// The line, without its newline.
        line: String,
    },
}

/// The records one tick produces (all but the raw mocap, link, battery and truth records,
/// which the runner adds from its sources).
pub(crate) fn tick_records(t_s: f64, out: &TickOutput, setpoint_bytes: &[u8]) -> Vec<Record> {
    let mut records = Vec::new();
    records.extend(
        out.poses_used
            .iter()
            .map(|p| Record::MocapUsed { t_s, pose: *p }),
    );
    records.extend(
        out.poses_rejected
            .iter()
            .map(|(p, reason)| Record::MocapRejected {
                t_s,
                pose: *p,
                reason: *reason,
            }),
    );
    if let Some(estimate) = out.estimate {
        records.push(Record::Estimate { t_s, estimate });
        if let Some(q) = out.field {
            records.push(Record::Field {
                t_s,
                position_m: [estimate.position_m[0], estimate.position_m[1]],
                sample: q,
                clearance_m: out.clearance_m,
            });
        }
    }
    if let Some(reference) = out.reference {
        records.push(Record::Reference { t_s, reference });
    }
    records.push(Record::Control {
        t_s,
        output: out.control,
        dead_reckoning: out.dead_reckoning,
        setpoint_bytes: setpoint_bytes.to_vec(),
    });
    records.extend(
        out.events
            .iter()
            .map(|e| Record::Event { event: e.clone() }),
    );
    records
}

/// Control-loop timing of a paced flight.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct JitterSummary {
    /// Ticks run.
    pub ticks: u64,
    /// Median lateness against the schedule, µs.
    pub p50_us: f64,
    /// 99th percentile lateness, µs.
    pub p99_us: f64,
    /// Largest lateness, µs.
    pub max_us: f64,
    /// Median compute time of a tick, µs.
    pub compute_p50_us: f64,
    /// 99th percentile compute time of a tick, µs.
    pub compute_p99_us: f64,
    /// Median CPU time of a tick, µs (the compute time less the time the control thread
    /// was preempted); `None` where unknown.
    #[serde(default)]
    pub compute_cpu_p50_us: Option<f64>,
    /// 99th percentile CPU time of a tick, µs.
    #[serde(default)]
    pub compute_cpu_p99_us: Option<f64>,
    /// Whether the pacing thread got a real-time priority (`SCHED_FIFO`); `None` where
    /// unknown (timings rebuilt from a record).
    #[serde(default)]
    pub realtime_priority: Option<bool>,
}
