//! The synchronous lock-step runner: the SITL in process, advanced exactly one control
//! period per tick, no tokio, no wall clock. The same [`Pilot`] as the paced daemon.
//! One drone's part of it ([`LockstepDrone`]: its pilot, simulator, link and summary,
//! one tick at a time) is shared with the swarm runner, which flies several.

use std::sync::{Arc, Mutex, MutexGuard};

use super::summary::SummaryBuilder;
use super::tick::TickFrame;
use super::{
    FlightPlan, FlightSummary, FlyError, Interrupts, PacketRules, SimPoses, TickPackets,
    AFTER_DONE_S,
};
use crate::control::{FlightPhase, OperatorRequest, Pilot, TickOutput, VelocityFilter};
use crate::field::NavigationField;
use crate::link::params::{push_params, PushTiming};
use crate::link::Link;
use crate::mocap::MocapPose;
use crate::record::{Record, TruthSample};
use crate::scene::ClearanceMap;
use crate::sim::Sitl;
use crate::sim::SitlLink;

/// Simulated time stepped while waiting for parameter replies, s.
const PARAM_WAIT_STEP_S: f64 = 0.001;

/// Optional observers and fault injectors of a lock-step run.
#[derive(Default)]
#[allow(clippy::type_complexity)] // plain callback slots
pub struct LockstepHooks<'a> {
    /// Sees every record.
    pub on_record: Option<&'a mut dyn FnMut(&Record)>,
    /// May change the poses before the pilot sees them (fault injection in tests).
    pub tamper_mocap: Option<&'a mut dyn FnMut(f64, &mut Vec<MocapPose>)>,
    /// Sees the simulator and the tick output after each tick.
    pub on_tick: Option<&'a mut dyn FnMut(&Sitl, &TickOutput)>,
    /// Operator asks to land at this time, s.
    pub stop_at_s: Option<f64>,
    /// Ctrl-C presses, read every tick as the paced daemon reads them (a test presses
    /// them from `on_tick`, at the phase or time it chooses).
    pub interrupts: Option<Interrupts>,
}

fn lock(sitl: &Mutex<Sitl>) -> MutexGuard<'_, Sitl> {
    sitl.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The operator's request at `now_s`: the stronger of the timed stop and the presses.
fn operator_request(hooks: &LockstepHooks<'_>, now_s: f64) -> OperatorRequest {
    let pressed = hooks
        .interrupts
        .as_ref()
        .map_or(OperatorRequest::Fly, Interrupts::request);
    let timed = hooks.stop_at_s.is_some_and(|t| now_s >= t);
    match (pressed, timed) {
        (OperatorRequest::Fly, true) => OperatorRequest::Land,
        (request, _) => request,
    }
}

/// Flies `plan` in the SITL, lock-step, and summarizes it.
pub fn fly_sitl_fast(
    plan: &FlightPlan,
    field: &dyn NavigationField,
    room: &dyn ClearanceMap,
) -> Result<FlightSummary, FlyError> {
    run_lockstep(plan, field, room, LockstepHooks::default())
}

/// [`fly_sitl_fast`] with hooks.
pub fn run_lockstep(
    plan: &FlightPlan,
    field: &dyn NavigationField,
    room: &dyn ClearanceMap,
    mut hooks: LockstepHooks<'_>,
) -> Result<FlightSummary, FlyError> {
    let mut drone = LockstepDrone::new(plan)?;
    let t_start = drone.time_s();
    let dt = drone.period_s();
    let mut on_record = hooks.on_record.take().map(|f| move |r: Record| f(&r));
    let mut k: u64 = 0;
    loop {
        let now = t_start + k as f64 * dt;
        k += 1;
        let frames = drone.advance_to(now);
        let mut poses = drone.poses(&frames);
        if let Some(tamper) = hooks.tamper_mocap.as_mut() {
            tamper(now, &mut poses);
        }
        let out = drone.tick(
            now,
            &poses,
            operator_request(&hooks, now),
            None,
            field,
            room,
            on_record.as_mut().map(|f| f as &mut dyn FnMut(Record)),
        )?;
        if let Some(f) = hooks.on_tick.as_mut() {
            f(&lock(&drone.sitl), &out);
        }
        if drone.finished(now) || now - t_start > plan.max_duration_s {
            return Ok(drone.finish(now));
        }
    }
}

/// One drone of a lock-step run: its pilot, its simulated world and link, its summary.
/// [`run_lockstep`] flies one; the swarm runner flies several side by side, one
/// [`LockstepDrone::tick`] each per control period.
pub(super) struct LockstepDrone {
    pub(super) pilot: Pilot,
    sitl: Arc<Mutex<Sitl>>,
    link: SitlLink,
    rules: PacketRules,
    summary: SummaryBuilder,
    sim_poses: SimPoses,
    /// The simulator's truth after the last [`LockstepDrone::advance_to`].
    truth: (crate::sim::BodyState, bool),
    done_at: Option<f64>,
    period_s: f64,
}

impl LockstepDrone {
    /// The pilot and the simulated drone of `plan`, connected, its parameters pushed.
    pub(super) fn new(plan: &FlightPlan) -> Result<Self, FlyError> {
        plan.sim.validate()?;
        let pilot = Pilot::new(plan.control.clone(), plan.mission)?;
        let sitl = Arc::new(Mutex::new(Sitl::new(plan.sim.clone())));
        let mut link = SitlLink::new(sitl.clone());
        if !plan.params.is_empty() {
            let mut wait = || {
                let mut s = lock(&sitl);
                let t = s.time_s() + PARAM_WAIT_STEP_S;
                s.advance_to(t);
                t
            };
            push_params(&mut link, &plan.params, &mut wait, PushTiming::default())?;
        }
        let rules = PacketRules::new(&link, &plan.control.failsafe);
        let truth = {
            let s = lock(&sitl);
            (*s.truth(), s.crashed())
        };
        Ok(Self {
            pilot,
            sitl,
            link,
            rules,
            summary: SummaryBuilder::new(plan.mission.goal, plan.mission.mode),
            sim_poses: SimPoses::new(plan),
            truth,
            done_at: None,
            period_s: 1.0 / plan.control.phases.control_rate_hz,
        })
    }

    /// The simulator's clock, s.
    pub(super) fn time_s(&self) -> f64 {
        lock(&self.sitl).time_s()
    }

    /// The control period, s.
    pub(super) fn period_s(&self) -> f64 {
        self.period_s
    }

    /// The simulator's true state after the last advance, and whether it crashed.
    pub(super) fn truth(&self) -> &(crate::sim::BodyState, bool) {
        &self.truth
    }

    /// Advances the simulated drone to `now_s`; the mocap frames it delivered meanwhile.
    pub(super) fn advance_to(&mut self, now_s: f64) -> Vec<crate::sim::MocapFrame> {
        let mut s = lock(&self.sitl);
        s.advance_to(now_s);
        self.truth = (*s.truth(), s.crashed());
        s.poll_mocap()
    }

    /// Leaves this drone's pose to the swarm's packed broadcasts: its own link no
    /// longer forwards it.
    pub(super) fn stop_forwarding_poses(&mut self) {
        self.rules.forwards_ext_pose = false;
    }

    /// Puts `packet` on its simulator's broadcast address (one try, no ack).
    pub(super) fn broadcast(&self, packet: &[u8]) {
        lock(&self.sitl).broadcast_crtp(packet);
    }

    /// Its simulator, locked.
    pub(super) fn sitl(&self) -> MutexGuard<'_, Sitl> {
        lock(&self.sitl)
    }

    /// This drone's poses among `frames` (its mocap object's), as the ground reads them.
    pub(super) fn poses(&mut self, frames: &[crate::sim::MocapFrame]) -> Vec<MocapPose> {
        self.sim_poses.poses(frames)
    }

    /// One control tick at `now_s` on `poses`: the link read, the pilot's tick (through
    /// `velocity_filter` when given), its packets sent, the summary and `emit` told.
    #[allow(clippy::too_many_arguments)] // one tick's inputs
    pub(super) fn tick(
        &mut self,
        now_s: f64,
        poses: &[MocapPose],
        operator: OperatorRequest,
        velocity_filter: Option<&dyn VelocityFilter>,
        field: &dyn NavigationField,
        room: &dyn ClearanceMap,
        emit: Option<&mut dyn FnMut(Record)>,
    ) -> Result<TickOutput, FlyError> {
        // Drone → ground traffic (parameter echoes, the console, the supervisor's state)
        // carries nothing for the pilot; the link reads what the record keeps.
        self.link.receive(now_s)?;
        let console = self.link.console_lines();
        let frame = TickFrame {
            now_s,
            poses,
            stats: self.link.stats(now_s),
            console: &console,
            velocity_filter,
        };
        let airborne = self.pilot.phase().is_airborne();
        let input = frame.input(&mut self.summary, airborne, operator);
        let out = self.pilot.tick(&input, field, room);
        let TickPackets { setpoint, extra } = frame.packets(&out, self.rules);
        for p in std::iter::once(&setpoint)
            .filter(|b| !b.is_empty())
            .chain(&extra)
        {
            self.link.send(now_s, p)?;
        }
        frame.conclude(
            &mut self.summary,
            &out,
            &setpoint,
            Some(self.truth),
            None,
            room,
            emit,
        );
        if out.phase == FlightPhase::Done && self.done_at.is_none() {
            self.done_at = Some(now_s);
        }
        Ok(out)
    }

    /// Whether the flight is over and the simulator has shown where it ended.
    pub(super) fn finished(&self, now_s: f64) -> bool {
        self.done_at.is_some_and(|d| now_s - d >= AFTER_DONE_S)
    }

    /// The flight's summary at `now_s`, with the simulator's end state.
    pub(super) fn finish(self, now_s: f64) -> FlightSummary {
        let end_stats = self.link.stats(now_s);
        let mut result = self.summary.finish(now_s, end_stats, None);
        let s = lock(&self.sitl);
        result.crashed = Some(s.crashed());
        result.final_truth = Some(TruthSample::from_body(s.truth(), s.crashed()));
        result.final_motor_pwm = Some(s.firmware().motor_pwm);
        result
    }
}
