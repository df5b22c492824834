//! The end-of-flight summary: what a user or a script needs to judge a flight.

use serde::{Deserialize, Serialize};

use crate::control::{
    arrived_at_goal, EventCause, FlightEvent, FlightPhase, ReferenceMode, TickOutput,
};
use crate::link::LinkStats;
use crate::mocap::MocapStats;
use crate::record::JitterSummary;
use crate::scene::{ClearanceMap, Goal};

/// Heights below which the vehicle counts as on the ground for clearance, m.
const GROUND_HEIGHT_M: f64 = 0.05;

/// Mocap figures of a flight.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MocapSummary {
    /// Poses received from the source.
    pub poses_received: u64,
    /// Poses the estimator used.
    pub poses_used: u64,
    /// Poses refused (jumps, NaN, out of order).
    pub poses_rejected: u64,
    /// Longest gap between received poses while airborne, s.
    pub max_gap_s: f64,
    /// Source counters (Vicon or NatNet UDP), when the source is a socket.
    pub source: Option<MocapStats>,
}

/// How a flight went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightSummary {
    /// Reached the goal region ([`arrived_at_goal`](crate::control::arrived_at_goal): the
    /// hover at the goal ended inside the goal disk), hovered there, landed, with no crash
    /// and no failsafe other than interruptions it rode out (a hold on stale mocap or a
    /// radio silence that recovered to the phase it interrupted; those are still listed
    /// in [`failsafes`](Self::failsafes)).
    pub reached_goal: bool,
    /// Horizontal distance to the goal centre when the hover at the goal ended (or at the
    /// end of the flight if it never got there), m.
    pub goal_error_m: f64,
    /// Smallest clearance of the drone centre to the true walls and obstacles while
    /// airborne, m (truth in the SITL, the estimate otherwise).
    pub min_clearance_m: f64,
    /// From take-off to touch-down, s.
    pub duration_s: f64,
    /// RMS distance between reference and position while following, m.
    pub tracking_rms_m: f64,
    /// Every failsafe that fired, in order.
    pub failsafes: Vec<String>,
    /// Every phase transition.
    pub events: Vec<FlightEvent>,
    /// Reference mode flown.
    pub mode: ReferenceMode,
    /// Whether the figures come from the simulator's truth.
    pub from_truth: bool,
    /// The simulator judged a crash (SITL only).
    pub crashed: Option<bool>,
    /// Mocap figures.
    pub mocap: MocapSummary,
    /// Link figures at the end.
    pub link: LinkStats,
    /// Control-loop timing (paced flights).
    pub jitter: Option<JitterSummary>,
    /// The simulator's true state when the flight ended (SITL only).
    #[serde(default)]
    pub final_truth: Option<super::TruthSample>,
    /// The emulated firmware's motor commands when the flight ended (SITL only).
    #[serde(default)]
    pub final_motor_pwm: Option<[u16; 4]>,
    /// Lowest battery voltage the link reported while airborne, V: what judges the pack
    /// (the voltage at the end, [`LinkStats::battery_v`], recovers once the motors stop).
    #[serde(default)]
    pub battery_min_v: Option<f64>,
    /// Largest time from hand-over to ack of a setpoint during the flight, s (links that
    /// see acks).
    #[serde(default)]
    pub max_setpoint_latency_s: Option<f64>,
    /// The supervisor's state (`supervisor.info`) each time it changed, as the link read
    /// it (the radio link's log block, the other links' state requests).
    #[serde(default)]
    pub supervisor: Vec<SupervisorChange>,
    /// The drone's console lines, the first [`CONSOLE_LINES_KEPT`] (all are in the
    /// record).
    #[serde(default)]
    pub console: Vec<ConsoleLine>,
    /// Console lines read in all.
    #[serde(default)]
    pub console_lines: u64,
}

/// Console lines a summary keeps (the record keeps every one).
pub const CONSOLE_LINES_KEPT: usize = 100;

/// A change of the supervisor's state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SupervisorChange {
    /// When the link read it, s.
    pub t_s: f64,
    /// The state bitfield (`crate::link::crtp::supervisor_bits`).
    pub info: u16,
}

impl SupervisorChange {
    /// The state in the supervisor's words: the gravest bit set.
    pub fn state(&self) -> &'static str {
        use crate::link::crtp::supervisor_bits as bit;
        let has = |mask: u16| self.info & mask != 0;
        if has(bit::LOCKED) {
            "locked"
        } else if has(bit::CRASHED) || has(bit::TUMBLED) {
            "crashed"
        } else if has(bit::FLYING) {
            "flying"
        } else if has(bit::CAN_FLY) {
            "can fly"
        } else if has(bit::CAN_ARM) {
            "not armed"
        } else {
            "cannot fly"
        }
    }
}

/// A line of the drone's console.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConsoleLine {
    /// When the ground read it, s.
    pub t_s: f64,
    /// The text.
    pub line: String,
}

/// Whether every failsafe in `events` was an interruption that later recovered (a hold
/// on stale mocap, or a radio silence the link came back from): the flight was
/// interrupted, not aborted. A loaded host can stall the stream for a tenth of a second.
fn rode_out_every_failsafe(events: &[FlightEvent]) -> bool {
    let interruption =
        |phase: FlightPhase| matches!(phase, FlightPhase::Holding | FlightPhase::RadioLost);
    let mut interrupted = false;
    for e in events {
        match e.cause {
            EventCause::Failsafe(_) if interruption(e.to) => interrupted = true,
            EventCause::Failsafe(_) => return false,
            EventCause::Recovered if interruption(e.from) => interrupted = false,
            _ => {}
        }
    }
    !interrupted
}

/// The socket source's lines of the summary (`vicon socket`, `natnet timing`, …).
fn write_source(f: &mut std::fmt::Formatter<'_>, s: &MocapStats) -> std::fmt::Result {
    let socket = format!("{} socket", s.format.label());
    writeln!(
        f,
        "  {socket:<16}{} datagrams, {} malformed, {} without the object, {} occluded, {} from other senders (dropped)",
        s.datagrams, s.malformed, s.missing_object, s.occluded, s.foreign_sender
    )?;
    if s.timing.frames > 0 {
        let timing = format!("{} timing", s.format.label());
        writeln!(f, "  {timing:<16}{}", s.timing)?;
    }
    Ok(())
}

impl std::fmt::Display for FlightSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let verdict = if self.reached_goal {
            "reached the goal"
        } else {
            "did NOT reach the goal"
        };
        writeln!(f, "flight ({} mode): {verdict}", self.mode)?;
        writeln!(f, "  duration        {:.2} s", self.duration_s)?;
        writeln!(f, "  goal error      {:.3} m", self.goal_error_m)?;
        writeln!(
            f,
            "  min clearance   {:.3} m{}",
            self.min_clearance_m,
            if self.from_truth {
                " (truth)"
            } else {
                " (estimate)"
            }
        )?;
        writeln!(f, "  tracking RMS    {:.3} m", self.tracking_rms_m)?;
        if let Some(c) = self.crashed {
            writeln!(f, "  crashed         {c}")?;
        }
        writeln!(
            f,
            "  mocap           {} received, {} used, {} rejected, longest gap {:.3} s",
            self.mocap.poses_received,
            self.mocap.poses_used,
            self.mocap.poses_rejected,
            self.mocap.max_gap_s
        )?;
        if let Some(s) = &self.mocap.source {
            write_source(f, s)?;
        }
        let quality = self
            .link
            .link_quality
            .map_or("n/a".to_string(), |q| format!("{:.1} %", 100.0 * q));
        writeln!(
            f,
            "  link            {} sent, {} lost/failed, {} received, quality {quality}",
            self.link.sent, self.link.send_failures, self.link.received
        )?;
        if self.link.link_deaths > 0 {
            writeln!(
                f,
                "  link deaths     {} (no ack for the link timeout; reconnected)",
                self.link.link_deaths
            )?;
        }
        if let Some(c) = self.link.toc_cache {
            writeln!(f, "  TOC cache       {}", toc_cache_line(c))?;
        }
        if let Some(l) = self.max_setpoint_latency_s {
            writeln!(
                f,
                "  setpoint delay  max {:.1} ms (hand-over to ack)",
                l * 1e3
            )?;
        }
        self.fmt_drone_reports(f)?;
        if let Some(j) = self.jitter {
            writeln!(
                f,
                "  loop jitter     p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs over {} ticks (compute p99 {:.0} µs{}{})",
                j.p50_us,
                j.p99_us,
                j.max_us,
                j.ticks,
                j.compute_p99_us,
                j.compute_cpu_p99_us
                    .map_or_else(String::new, |c| format!(", {c:.0} µs of it on the CPU")),
                match j.realtime_priority {
                    Some(true) => "; deadline thread at SCHED_FIFO",
                    Some(false) => "; deadline thread, no real-time priority granted",
                    None => "",
                }
            )?;
        }
        if self.failsafes.is_empty() {
            writeln!(f, "  failsafes       none")?;
        } else {
            for r in &self.failsafes {
                writeln!(f, "  failsafe        {r}")?;
            }
        }
        Ok(())
    }
}

impl FlightSummary {
    /// What the drone reported (the supervisor's states, the console's last lines, the
    /// battery), as the summary prints them.
    fn fmt_drone_reports(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if !self.supervisor.is_empty() {
            let states: Vec<String> = self
                .supervisor
                .iter()
                .map(|c| format!("{} ({:.1} s)", c.state(), c.t_s))
                .collect();
            writeln!(f, "  supervisor      {}", states.join(" → "))?;
        }
        if self.console_lines > 0 {
            writeln!(f, "  console         {} lines", self.console_lines)?;
            for c in self.console.iter().rev().take(3).rev() {
                writeln!(f, "    {:>7.2} s     {}", c.t_s, c.line)?;
            }
        }
        match (self.battery_min_v, self.link.battery_v) {
            (Some(min), Some(end)) => writeln!(
                f,
                "  battery         {min:.2} V lowest in flight, {end:.2} V at the end"
            ),
            (None, Some(end)) => writeln!(f, "  battery         {end:.2} V at the end"),
            _ => Ok(()),
        }
    }
}

/// Accumulates a [`FlightSummary`] tick by tick (shared by the lock-step runner and the
/// daemon).
#[derive(Debug, Clone)]
pub(crate) struct SummaryBuilder {
    goal: Goal,
    mode: ReferenceMode,
    events: Vec<FlightEvent>,
    takeoff_s: Option<f64>,
    done_s: Option<f64>,
    min_clearance_m: f64,
    tracking_sq: f64,
    tracking_n: u64,
    /// Where the hover at the goal ended (the goal error's point).
    hover_end_xy: Option<[f64; 2]>,
    last_xy: [f64; 2],
    mocap: MocapSummary,
    last_pose_rx_s: Option<f64>,
    from_truth: bool,
    crashed: Option<bool>,
    lateness_s: Vec<f64>,
    compute_s: Vec<f64>,
    compute_cpu_s: Vec<f64>,
    battery_min_v: Option<f64>,
    max_setpoint_latency_s: Option<f64>,
    supervisor: Vec<SupervisorChange>,
    console: Vec<ConsoleLine>,
    console_lines: u64,
}

impl SummaryBuilder {
    pub(crate) fn new(goal: Goal, mode: ReferenceMode) -> Self {
        Self {
            goal,
            mode,
            events: Vec::new(),
            takeoff_s: None,
            done_s: None,
            min_clearance_m: f64::INFINITY,
            tracking_sq: 0.0,
            tracking_n: 0,
            hover_end_xy: None,
            last_xy: [f64::NAN; 2],
            mocap: MocapSummary::default(),
            last_pose_rx_s: None,
            from_truth: false,
            crashed: None,
            lateness_s: Vec::new(),
            compute_s: Vec::new(),
            compute_cpu_s: Vec::new(),
            battery_min_v: None,
            max_setpoint_latency_s: None,
            supervisor: Vec::new(),
            console: Vec::new(),
            console_lines: 0,
        }
    }

    /// The link's health at a tick: the battery counts towards the in-flight minimum
    /// while `airborne`, the setpoint latency always.
    pub(crate) fn link_sample(&mut self, t_s: f64, stats: &LinkStats, airborne: bool) {
        if let Some(info) = stats.supervisor_info {
            if self.supervisor.last().map(|c| c.info) != Some(info) {
                self.supervisor.push(SupervisorChange { t_s, info });
            }
        }
        let lower = |a: Option<f64>, b: f64| Some(a.map_or(b, |a| a.min(b)));
        let higher = |a: Option<f64>, b: f64| Some(a.map_or(b, |a| a.max(b)));
        if let (Some(v), true) = (stats.battery_v, airborne) {
            self.battery_min_v = lower(self.battery_min_v, v);
        }
        if let Some(l) = stats.setpoint_latency_s {
            self.max_setpoint_latency_s = higher(self.max_setpoint_latency_s, l);
        }
    }

    /// Console lines read at `t_s`.
    pub(crate) fn console(&mut self, t_s: f64, lines: &[String]) {
        self.console_lines += lines.len() as u64;
        let room = CONSOLE_LINES_KEPT.saturating_sub(self.console.len());
        self.console
            .extend(lines.iter().take(room).map(|line| ConsoleLine {
                t_s,
                line: line.clone(),
            }));
    }

    /// Poses arrived at `t_s`.
    pub(crate) fn poses_received(&mut self, t_s: f64, count: usize, airborne: bool) {
        if count == 0 {
            return;
        }
        self.mocap.poses_received += count as u64;
        if let (Some(last), true) = (self.last_pose_rx_s, airborne) {
            self.mocap.max_gap_s = self.mocap.max_gap_s.max(t_s - last);
        }
        self.last_pose_rx_s = Some(t_s);
    }

    pub(crate) fn timing(&mut self, lateness_s: f64, compute_s: f64, compute_cpu_s: Option<f64>) {
        self.lateness_s.push(lateness_s);
        self.compute_s.push(compute_s);
        self.compute_cpu_s.extend(compute_cpu_s);
    }

    /// One tick; `truth` is the simulator's position (SITL) and crash flag.
    pub(crate) fn tick(
        &mut self,
        out: &TickOutput,
        truth: Option<([f64; 3], bool)>,
        room: &dyn ClearanceMap,
    ) {
        self.mocap.poses_used += out.poses_used.len() as u64;
        self.mocap.poses_rejected += out.poses_rejected.len() as u64;
        for e in &out.events {
            if e.to == FlightPhase::TakingOff {
                self.takeoff_s = Some(e.t_s);
            }
            if e.to == FlightPhase::Done {
                self.done_s = Some(e.t_s);
            }
            if e.from == FlightPhase::HoveringAtGoal && self.hover_end_xy.is_none() {
                self.hover_end_xy = Some(self.last_xy);
            }
        }
        self.events.extend(out.events.iter().cloned());
        let position = match truth {
            Some((p, crashed)) => {
                self.from_truth = true;
                self.crashed = Some(self.crashed.unwrap_or(false) || crashed);
                Some(p)
            }
            None => out.estimate.map(|e| e.position_m),
        };
        let Some(p) = position else { return };
        self.last_xy = [p[0], p[1]];
        if self.takeoff_s.is_some() && self.done_s.is_none() && p[2] > GROUND_HEIGHT_M {
            self.min_clearance_m = self.min_clearance_m.min(room.clearance_m(self.last_xy));
        }
        if let (FlightPhase::Following, Some(r)) = (out.phase, out.reference) {
            let d2: f64 = (0..3).map(|i| (r.position_m[i] - p[i]).powi(2)).sum();
            self.tracking_sq += d2;
            self.tracking_n += 1;
        }
    }

    fn goal_distance(&self, xy: [f64; 2]) -> f64 {
        ((xy[0] - self.goal.position[0]).powi(2) + (xy[1] - self.goal.position[1]).powi(2)).sqrt()
    }

    pub(crate) fn finish(
        mut self,
        end_s: f64,
        link: LinkStats,
        source: Option<MocapStats>,
    ) -> FlightSummary {
        let failsafes: Vec<String> = self
            .events
            .iter()
            .filter_map(|e| match &e.cause {
                EventCause::Failsafe(r) => Some(r.to_string()),
                _ => None,
            })
            .collect();
        let end_xy = self.hover_end_xy.unwrap_or(self.last_xy);
        let goal_error_m = self.goal_distance(end_xy);
        let hovered = self
            .events
            .iter()
            .any(|e| e.from == FlightPhase::HoveringAtGoal);
        let landed = self.done_s.is_some();
        let crashed = self.crashed.unwrap_or(false);
        // The pilot hovered at the goal where its approach ended; the goal region rule
        // then asks for the goal disk (no snap distance: only that hover counts).
        let reached_goal = arrived_at_goal(&self.goal, end_xy, 0.0, hovered)
            && landed
            && rode_out_every_failsafe(&self.events)
            && !crashed;
        let duration_s = match self.takeoff_s {
            Some(t0) => self.done_s.unwrap_or(end_s) - t0,
            None => 0.0,
        };
        let tracking_rms_m = if self.tracking_n > 0 {
            (self.tracking_sq / self.tracking_n as f64).sqrt()
        } else {
            0.0
        };
        self.mocap.source = source;
        let jitter = (!self.lateness_s.is_empty()).then(|| {
            let (p50, p99, max) = percentiles(&mut self.lateness_s);
            let (c50, c99, _) = percentiles(&mut self.compute_s);
            let cpu = (self.compute_cpu_s.len() == self.compute_s.len()).then(|| {
                let (p50, p99, _) = percentiles(&mut self.compute_cpu_s);
                (p50 * 1e6, p99 * 1e6)
            });
            JitterSummary {
                ticks: self.lateness_s.len() as u64,
                p50_us: p50 * 1e6,
                p99_us: p99 * 1e6,
                max_us: max * 1e6,
                compute_p50_us: c50 * 1e6,
                compute_p99_us: c99 * 1e6,
                compute_cpu_p50_us: cpu.map(|c| c.0),
                compute_cpu_p99_us: cpu.map(|c| c.1),
                realtime_priority: None,
            }
        });
        FlightSummary {
            reached_goal,
            goal_error_m,
            min_clearance_m: self.min_clearance_m,
            duration_s,
            tracking_rms_m,
            failsafes,
            events: self.events,
            mode: self.mode,
            from_truth: self.from_truth,
            crashed: self.crashed,
            mocap: self.mocap,
            link,
            jitter,
            final_truth: None,
            final_motor_pwm: None,
            battery_min_v: self.battery_min_v,
            max_setpoint_latency_s: self.max_setpoint_latency_s,
            supervisor: self.supervisor.clone(),
            console: self.console.clone(),
            console_lines: self.console_lines,
        }
    }
}

/// p50, p99 and max of `values` (sorted in place); zeros when empty.
pub(crate) fn percentiles(values: &mut [f64]) -> (f64, f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    values.sort_by(f64::total_cmp);
    let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99), values[values.len() - 1])
}

/// The summary's TOC cache line after its label.
fn toc_cache_line(c: crate::link::toc_cache::TocCacheStats) -> String {
    let failures = if c.failures > 0 {
        format!(", {} read/write failures", c.failures)
    } else {
        String::new()
    };
    format!(
        "{} hits, {} misses (each miss a TOC downloaded){failures}",
        c.hits, c.misses
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::FailsafeReason;
    use FlightPhase::*;

    fn event(from: FlightPhase, to: FlightPhase, cause: EventCause) -> FlightEvent {
        FlightEvent {
            t_s: 0.0,
            from,
            to,
            cause,
        }
    }

    fn stale() -> EventCause {
        EventCause::Failsafe(FailsafeReason::MocapStale { age_s: 0.126 })
    }

    #[test]
    fn a_hold_that_recovered_does_not_spoil_the_mission() {
        let events = [
            event(Following, HoveringAtGoal, EventCause::Sequence),
            event(HoveringAtGoal, Holding, stale()),
            event(Holding, HoveringAtGoal, EventCause::Recovered),
            event(HoveringAtGoal, Landing, EventCause::Sequence),
        ];
        assert!(rode_out_every_failsafe(&events));
    }

    #[test]
    fn a_radio_silence_the_link_came_back_from_does_not_spoil_the_mission() {
        // The loopback flight on a loaded host: the stream stalled 0.12 s while landing.
        let silent = EventCause::Failsafe(FailsafeReason::RadioLost { silent_s: 0.12 });
        let events = [
            event(Following, HoveringAtGoal, EventCause::Sequence),
            event(HoveringAtGoal, Landing, EventCause::Sequence),
            event(Landing, RadioLost, silent.clone()),
            event(RadioLost, Landing, EventCause::Recovered),
            event(Landing, Done, EventCause::Sequence),
        ];
        assert!(rode_out_every_failsafe(&events));
        // Still silent at the end: spoiled.
        assert!(!rode_out_every_failsafe(&events[..3]));
    }

    #[test]
    fn a_hold_still_on_at_the_end_spoils_the_mission() {
        let events = [
            event(Following, Holding, stale()),
            event(Holding, Holding, EventCause::Sequence),
        ];
        assert!(!rode_out_every_failsafe(&events));
    }

    #[test]
    fn a_failsafe_landing_spoils_the_mission_even_after_a_recovered_hold() {
        let events = [
            event(Following, Holding, stale()),
            event(Holding, Following, EventCause::Recovered),
            event(
                Following,
                LandingInPlace,
                EventCause::Failsafe(FailsafeReason::PoseNotFinite),
            ),
            event(LandingInPlace, Done, EventCause::Sequence),
        ];
        assert!(!rode_out_every_failsafe(&events));
    }
}
