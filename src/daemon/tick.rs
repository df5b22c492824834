//! One control tick as both runners fly it: the poses and link health that came in go
//! (and the drone's console lines) into the summary and become the
//! [`Pilot`](crate::control::Pilot)'s input; its output
//! becomes the tick's packets; then the summary and the record stream take in what the
//! tick did. The lock-step runner and the paced daemon differ only in where the poses,
//! the link and the clock come from, and in what they do around a tick (fault handling,
//! pacing, status lines).

use super::summary::SummaryBuilder;
use super::{tick_packets, PacketRules, TickPackets};
use crate::control::{OperatorRequest, Pilot, TickInput, TickOutput, VelocityFilter};
use crate::field::NavigationField;
use crate::link::LinkStats;
use crate::mocap::MocapPose;
use crate::record::{tick_records, Record, TruthSample};
use crate::scene::ClearanceMap;
use crate::sim::BodyState;

/// What came in for one tick.
pub(super) struct TickFrame<'a> {
    /// The flight clock at the tick, s.
    pub(super) now_s: f64,
    /// The poses received since the last tick, oldest first.
    pub(super) poses: &'a [MocapPose],
    /// The link's health now.
    pub(super) stats: LinkStats,
    /// The drone's console lines read since the last tick.
    pub(super) console: &'a [String],
    /// The separation layer's filter of this tick (swarm flights), else `None`.
    pub(super) velocity_filter: Option<&'a dyn VelocityFilter>,
}

/// How long the paced daemon's tick took (the lock-step runner keeps no time).
#[derive(Debug, Clone, Copy)]
pub(super) struct TickTiming {
    /// Lateness against the schedule, s.
    pub(super) lateness_s: f64,
    /// From the tick's start to its packets handed to the link, s (wall clock).
    pub(super) compute_s: f64,
    /// The CPU time the control thread spent over the same span, s (without the time
    /// it was preempted); `None` where the OS does not say.
    pub(super) compute_cpu_s: Option<f64>,
}

/// The simulator's state after the tick (SITL runs only).
pub(super) type Truth = (BodyState, bool);

impl<'a> TickFrame<'a> {
    /// Counts the frame into `summary` (`airborne`: the pilot's phase before the tick)
    /// and makes the pilot's input.
    pub(super) fn input(
        &self,
        summary: &mut SummaryBuilder,
        airborne: bool,
        operator: OperatorRequest,
    ) -> TickInput<'a> {
        summary.poses_received(self.now_s, self.poses.len(), airborne);
        summary.link_sample(self.now_s, &self.stats, airborne);
        summary.console(self.now_s, self.console);
        self.pilot_input(operator)
    }

    /// The pilot's input, nothing counted.
    fn pilot_input(&self, operator: OperatorRequest) -> TickInput<'a> {
        TickInput {
            now_s: self.now_s,
            poses: self.poses,
            battery_v: self.stats.battery_v,
            link_silent_s: self.stats.silent_s,
            operator,
            velocity_filter: self.velocity_filter,
        }
    }

    /// The packets of the pilot's output, in the order they go out.
    pub(super) fn packets(&self, out: &TickOutput, rules: PacketRules) -> TickPackets {
        tick_packets(out, rules)
    }

    /// Takes what the tick did into `summary` and, when `emit` is given, into the record
    /// stream: the raw poses, the tick's own records, the truth, the battery, the link
    /// and, for a paced tick, its timing.
    #[allow(clippy::too_many_arguments)] // one tick's whole outcome
    pub(super) fn conclude(
        &self,
        summary: &mut SummaryBuilder,
        out: &TickOutput,
        setpoint: &[u8],
        truth: Option<Truth>,
        timing: Option<TickTiming>,
        room: &dyn ClearanceMap,
        emit: Option<&mut dyn FnMut(Record)>,
    ) {
        summary.tick(out, truth.map(|(b, c)| (b.position_m.into(), c)), room);
        if let Some(t) = timing {
            summary.timing(t.lateness_s, t.compute_s, t.compute_cpu_s);
        }
        let Some(emit) = emit else { return };
        let t_s = self.now_s;
        for pose in self.poses {
            emit(Record::MocapRaw { t_s, pose: *pose });
        }
        for r in tick_records(t_s, out, setpoint) {
            emit(r);
        }
        if let Some((body, crashed)) = truth {
            emit(Record::Truth {
                t_s,
                truth: TruthSample::from_body(&body, crashed),
            });
        }
        if let Some(voltage_v) = self.stats.battery_v {
            emit(Record::Battery { t_s, voltage_v });
        }
        emit(Record::Link {
            t_s,
            stats: self.stats,
        });
        for line in self.console {
            emit(Record::Console {
                t_s,
                line: line.clone(),
            });
        }
        if let Some(t) = timing {
            emit(Record::Tick {
                t_s,
                phase: out.phase,
                jitter_s: Some(t.lateness_s),
                compute_s: t.compute_s,
                compute_cpu_s: t.compute_cpu_s,
            });
        }
    }
}

/// Ticks a copy of `pilot` at `now_s` (no new poses, the link as in `stats`), encodes
/// its packets and drops it all: the paced loop's warm-up before a deadline
/// ([`super::pacer::Deadlines::wait_warming`]), so that the tick itself finds the
/// pilot's code and the field's data in the caches. A panic here is left to the tick.
pub(super) fn rehearse(
    pilot: &Pilot,
    now_s: f64,
    stats: LinkStats,
    operator: OperatorRequest,
    (field, room): (&dyn NavigationField, &dyn ClearanceMap),
    rules: PacketRules,
) {
    let frame = TickFrame {
        now_s,
        poses: &[],
        stats,
        console: &[],
        velocity_filter: None,
    };
    let mut copy = pilot.clone();
    let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let out = copy.tick(&frame.pilot_input(operator), field, room);
        std::hint::black_box(frame.packets(&out, rules));
    }));
}
