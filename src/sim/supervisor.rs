//! The Crazyflie supervisor's state machine, as the emulated firmware runs it: states,
//! the conditions evaluated at every supervisor tick, and the transition each state takes
//! on them, in the order the firmware tries them (bitcraze/crazyflie-firmware 2a18fc2,
//! `supervisor.c` and `supervisor_state_machine.c`; checked against the native build by
//! the differential test, `tests/sim_differential.rs`).
//!
//! The firmware evaluates it at 25 Hz from the stabilizer loop ([`SUPERVISOR_PERIOD_S`]);
//! a state change takes one tick, so e.g. an emergency stop reaches Locked through
//! ExceptFreeFall 40 ms after it. What it decides: whether the motors may run
//! ([`Supervisor::motors_allowed`]), whether a setpoint is levelled out (WarningLevelOut)
//! or replaced by the null setpoint (every state without motors), and the state bits of
//! `supervisor.info`. Boards here have no DSHOT, so arming never waits for the rotors
//! (`SUPERVISOR_CB_RPM_AT_ARMING_VALID` always set) and no motor is ever "not
//! responding"; no deck reports a fault.

use serde::{Deserialize, Serialize};

/// Period of the supervisor's update, s (`supervisor.c`, `RATE_SUPERVISOR` = 25 Hz).
pub const SUPERVISOR_PERIOD_S: f64 = 0.04;
/// How long Landed lasts before the supervisor resets (and, with an emergency stop
/// raised, locks), s (`platform_defaults.h`, `LANDING_TIMEOUT_MS`).
pub const LANDING_TIMEOUT_S: f64 = 3.0;
/// How long ReadyToFly waits for a take-off before it disarms, s
/// (`platform_defaults.h`, `PREFLIGHT_TIMEOUT_MS`).
pub const PREFLIGHT_TIMEOUT_S: f64 = 30.0;

/// The supervisor's states (`supervisor_state_machine.h`, `supervisorState_t`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SupervisorState {
    /// Pre-flight checks not passed (tumbled, or just reset).
    PreFlChecksNotPassed,
    /// Checks passed, not armed.
    PreFlChecksPassed,
    /// Armed, waiting for the motors to spin up.
    Arming,
    /// Armed; setpoints fly.
    ReadyToFly,
    /// Motors above idle within the last 2 s.
    Flying,
    /// Motors idle for 2 s after flying.
    Landed,
    /// Passes straight to PreFlChecksNotPassed.
    Reset,
    /// The setpoint is older than 500 ms: levelled out, thrust kept.
    WarningLevelOut,
    /// Motors off; Locked at the next tick.
    ExceptFreeFall,
    /// Motors off until a reboot.
    Locked,
    /// Tumbled in flight: motors off until a crash-recovery request.
    Crashed,
}

/// The conditions of one tick (`supervisorConditionBits_t`), as flags.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Conditions {
    /// Arming activated.
    pub armed: bool,
    /// A motor above idle within the last 2 s (`isFlyingCheck`).
    pub is_flying: bool,
    /// The tumble check fired (`isTumbledCheck`).
    pub is_tumbled: bool,
    /// The setpoint is older than 500 ms.
    pub wdt_warning: bool,
    /// The setpoint is older than 2 s.
    pub wdt_timeout: bool,
    /// An emergency stop: requested (latched), or the emergency-stop watchdog ran out.
    pub emergency_stop: bool,
    /// The crashed flag is set (entering Crashed sets it; a recovery clears it).
    pub crashed: bool,
    /// ReadyToFly for longer than [`PREFLIGHT_TIMEOUT_S`] since arming.
    pub preflight_timeout: bool,
    /// Longer than [`LANDING_TIMEOUT_S`] since the latest entry into Landed.
    pub landing_timeout: bool,
}

/// The next state from `state` under `c`: the first transition of the state's list whose
/// trigger holds (`findTransition`; none of the lists used here has a blocker that can
/// hold, but PreFlChecksNotPassed's, which is the tumble).
pub fn next_state(state: SupervisorState, c: &Conditions) -> SupervisorState {
    use SupervisorState as S;
    let estop = c.emergency_stop;
    match state {
        S::PreFlChecksNotPassed if estop => S::ExceptFreeFall,
        S::PreFlChecksNotPassed if !c.is_tumbled => S::PreFlChecksPassed,
        S::PreFlChecksPassed if estop => S::ExceptFreeFall,
        S::PreFlChecksPassed if c.is_tumbled => S::PreFlChecksNotPassed,
        S::PreFlChecksPassed if c.armed => S::Arming,
        S::Arming if estop => S::ExceptFreeFall,
        S::Arming if c.is_tumbled || !c.armed => S::PreFlChecksNotPassed,
        S::Arming => S::ReadyToFly,
        S::ReadyToFly if estop => S::ExceptFreeFall,
        S::ReadyToFly if c.is_tumbled || c.preflight_timeout || !c.armed => S::PreFlChecksNotPassed,
        S::ReadyToFly if c.is_flying => S::Flying,
        S::Flying if c.wdt_timeout || estop => S::ExceptFreeFall,
        S::Flying if c.is_tumbled => S::Crashed,
        S::Flying if !c.armed => S::Reset,
        S::Flying if c.wdt_warning => S::WarningLevelOut,
        S::Flying if !c.is_flying => S::Landed,
        // No emergency stop here: a landed drone ignores it until its landing timeout
        // (or a disarm) resets the supervisor, whose next state then takes it.
        S::Landed if c.landing_timeout || !c.armed => S::Reset,
        S::Landed if c.is_flying => S::Flying,
        S::Reset => S::PreFlChecksNotPassed,
        S::WarningLevelOut if c.wdt_timeout || c.is_tumbled || estop => S::ExceptFreeFall,
        S::WarningLevelOut if !c.wdt_warning && !c.wdt_timeout => S::Flying,
        S::ExceptFreeFall => S::Locked,
        S::Crashed if !c.crashed && !c.is_tumbled => S::PreFlChecksNotPassed,
        S::Crashed if estop => S::Locked,
        other => other,
    }
}

/// The supervisor's memory between ticks.
#[derive(Debug, Clone, PartialEq)]
pub struct Supervisor {
    state: SupervisorState,
    /// `isArmingActivated`.
    armed: bool,
    /// `isCrashed`.
    crashed: bool,
    auto_arm: bool,
    latest_arming_s: f64,
    /// The latest entry into Landed; never cleared (`latestLandingTick`).
    latest_landing_s: Option<f64>,
    /// Time of the next tick, s.
    next_tick_s: f64,
}

impl Supervisor {
    /// At boot: PreFlChecksNotPassed (NotInitialized passes there at once), arming
    /// itself when `auto_arm` (a CF2; a Brushless or a Bolt waits for a request).
    pub fn new(auto_arm: bool) -> Self {
        Self {
            state: SupervisorState::PreFlChecksNotPassed,
            armed: false,
            crashed: false,
            auto_arm,
            latest_arming_s: 0.0,
            latest_landing_s: None,
            next_tick_s: 0.0,
        }
    }

    /// A supervisor long past its boot when the simulation starts (the SITL's t = 0 is
    /// when the ground connects): ready to fly and armed where the platform arms itself
    /// (pre-flight checks passed otherwise), or flying, armed, for a drone started in
    /// the air.
    pub fn started(auto_arm: bool, airborne: bool) -> Self {
        let mut s = Self::new(auto_arm);
        (s.state, s.armed) = match (airborne, auto_arm) {
            (true, _) => (SupervisorState::Flying, true),
            (false, true) => (SupervisorState::ReadyToFly, true),
            (false, false) => (SupervisorState::PreFlChecksPassed, false),
        };
        s
    }

    /// The state.
    pub fn state(&self) -> SupervisorState {
        self.state
    }

    /// Whether arming is activated.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Whether the crashed flag is set.
    pub fn crashed(&self) -> bool {
        self.crashed
    }

    /// Whether a tick is due at `now_s` (every [`SUPERVISOR_PERIOD_S`]).
    pub fn due(&self, now_s: f64) -> bool {
        now_s + 1e-9 >= self.next_tick_s
    }

    /// The conditions that depend on the supervisor's own memory, added to `c`.
    fn own_conditions(&self, now_s: f64, mut c: Conditions) -> Conditions {
        c.armed = self.armed;
        c.crashed = self.crashed;
        c.preflight_timeout = self.state == SupervisorState::ReadyToFly
            && now_s - self.latest_arming_s > PREFLIGHT_TIMEOUT_S;
        c.landing_timeout = self
            .latest_landing_s
            .is_some_and(|t| now_s - t > LANDING_TIMEOUT_S);
        c
    }

    /// One tick at `now_s` under `c` (completed by [`Self::own_conditions`]); the
    /// transition taken, if any.
    pub fn tick(
        &mut self,
        now_s: f64,
        c: Conditions,
    ) -> Option<(SupervisorState, SupervisorState)> {
        self.next_tick_s = now_s + SUPERVISOR_PERIOD_S;
        let c = self.own_conditions(now_s, c);
        let from = self.state;
        let to = next_state(from, &c);
        if to == from {
            return None;
        }
        self.state = to;
        use SupervisorState as S;
        match to {
            S::ReadyToFly => self.latest_arming_s = now_s,
            S::Landed => self.latest_landing_s = Some(now_s),
            // `supervisorRequestCrashRecovery(false)`.
            S::Crashed => self.crashed = true,
            _ => {}
        }
        if !matches!(
            to,
            S::Arming | S::ReadyToFly | S::Flying | S::WarningLevelOut | S::Landed
        ) {
            self.armed = false;
        }
        if self.auto_arm && to == S::PreFlChecksPassed {
            self.armed = true;
        }
        Some((from, to))
    }

    /// An arming request (`supervisorRequestArming`): granted when it changes nothing,
    /// or it disarms, or the checks have passed.
    pub fn request_arming(&mut self, arm: bool) -> bool {
        if arm == self.armed {
            return true;
        }
        if arm && !self.can_arm() {
            return false;
        }
        self.armed = arm;
        true
    }

    /// A crash-recovery request (`supervisorRequestCrashRecovery(true)`): clears the
    /// crashed flag unless still tumbled; whether it succeeded.
    pub fn request_crash_recovery(&mut self, tumbled: bool) -> bool {
        if self.crashed && tumbled {
            return false;
        }
        self.crashed = false;
        true
    }

    /// `supervisorCanArm`.
    pub fn can_arm(&self) -> bool {
        self.state == SupervisorState::PreFlChecksPassed
    }

    /// `supervisorCanFly`.
    pub fn can_fly(&self) -> bool {
        use SupervisorState as S;
        matches!(
            self.state,
            S::ReadyToFly | S::Flying | S::WarningLevelOut | S::Landed
        )
    }

    /// `supervisorIsFlying` (the state's, not the thrust check's).
    pub fn is_flying(&self) -> bool {
        matches!(
            self.state,
            SupervisorState::Flying | SupervisorState::WarningLevelOut
        )
    }

    /// `supervisorAreMotorsAllowedToRun`.
    pub fn motors_allowed(&self) -> bool {
        self.can_fly() || self.state == SupervisorState::Arming
    }

    /// Whether the setpoint is levelled out (`supervisorOverrideSetpoint`).
    pub fn levels_out(&self) -> bool {
        self.state == SupervisorState::WarningLevelOut
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use SupervisorState as S;

    fn run(sup: &mut Supervisor, from_s: f64, to_s: f64, c: Conditions) -> f64 {
        let mut t = from_s;
        while t < to_s {
            if sup.due(t) {
                sup.tick(t, c);
            }
            t += 0.002;
        }
        t
    }

    fn booted() -> (Supervisor, f64) {
        let mut sup = Supervisor::new(true);
        let t = run(&mut sup, 0.0, 0.2, Conditions::default());
        (sup, t)
    }

    #[test]
    fn a_cf2_arms_itself_and_is_ready_to_fly_three_ticks_after_boot() {
        let mut sup = Supervisor::new(true);
        let mut seen = vec![sup.state()];
        for k in 0..4 {
            if let Some((_, to)) = sup.tick(f64::from(k) * 0.04, Conditions::default()) {
                seen.push(to);
            }
        }
        assert_eq!(
            seen,
            [
                S::PreFlChecksNotPassed,
                S::PreFlChecksPassed,
                S::Arming,
                S::ReadyToFly
            ]
        );
        assert!(sup.armed() && sup.can_fly() && sup.motors_allowed());
        // A platform that needs an arming request waits for it.
        let mut manual = Supervisor::new(false);
        run(&mut manual, 0.0, 0.5, Conditions::default());
        assert_eq!(manual.state(), S::PreFlChecksPassed);
        assert!(manual.request_arming(true));
        run(&mut manual, 0.5, 0.7, Conditions::default());
        assert_eq!(manual.state(), S::ReadyToFly);
    }

    #[test]
    fn a_landed_drone_ignores_an_emergency_stop_until_its_landing_timeout() {
        let (mut sup, t) = booted();
        let flying = Conditions {
            is_flying: true,
            ..Conditions::default()
        };
        let t = run(&mut sup, t, t + 0.2, flying);
        assert_eq!(sup.state(), S::Flying);
        let t = run(&mut sup, t, t + 0.1, Conditions::default());
        assert_eq!(sup.state(), S::Landed);
        let estop = Conditions {
            emergency_stop: true,
            ..Conditions::default()
        };
        let t = run(&mut sup, t, t + 2.8, estop);
        assert_eq!(sup.state(), S::Landed, "still landed within 3 s");
        run(&mut sup, t, t + 0.6, estop);
        assert_eq!(sup.state(), S::Locked, "reset, then the stop locks it");
        assert!(!sup.motors_allowed() && !sup.armed());
    }

    #[test]
    fn the_setpoint_watchdog_acts_only_in_flight() {
        let stale = Conditions {
            wdt_warning: true,
            wdt_timeout: true,
            ..Conditions::default()
        };
        // On the floor, armed: a stale setpoint changes nothing.
        let (mut sup, t) = booted();
        let t = run(&mut sup, t, t + 1.0, stale);
        assert_eq!(sup.state(), S::ReadyToFly);
        // In flight: level out past 500 ms, free fall and lock past 2 s.
        let flying = Conditions {
            is_flying: true,
            ..Conditions::default()
        };
        let t = run(&mut sup, t, t + 0.1, flying);
        let warning = Conditions {
            wdt_warning: true,
            ..flying
        };
        let t = run(&mut sup, t, t + 0.1, warning);
        assert_eq!(sup.state(), S::WarningLevelOut);
        assert!(sup.levels_out() && sup.motors_allowed());
        let t = run(&mut sup, t, t + 0.1, flying);
        assert_eq!(sup.state(), S::Flying, "a fresh setpoint takes it back");
        run(
            &mut sup,
            t,
            t + 0.2,
            Conditions {
                is_flying: true,
                ..stale
            },
        );
        assert_eq!(sup.state(), S::Locked);
    }

    #[test]
    fn a_tumble_in_flight_is_a_crash_that_a_recovery_request_clears() {
        let (mut sup, t) = booted();
        let flying = Conditions {
            is_flying: true,
            ..Conditions::default()
        };
        let t = run(&mut sup, t, t + 0.1, flying);
        let tumbled = Conditions {
            is_tumbled: true,
            ..flying
        };
        let t = run(&mut sup, t, t + 0.1, tumbled);
        assert_eq!(sup.state(), S::Crashed);
        assert!(sup.crashed() && !sup.motors_allowed());
        assert!(!sup.request_crash_recovery(true), "refused while tumbled");
        assert!(sup.request_crash_recovery(false));
        run(&mut sup, t, t + 0.3, Conditions::default());
        assert_eq!(sup.state(), S::ReadyToFly, "checks, auto-arm, ready");
    }
}
