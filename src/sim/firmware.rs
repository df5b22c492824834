//! Emulation of the Crazyflie firmware between the radio and the motors: it consumes the
//! exact CRTP bytes (decoded with [`crate::link::crtp`]), keeps the commander setpoint with
//! the legacy RPYT thrust lock, runs the supervisor's setpoint watchdog, the PID
//! controller's attitude and body-rate loops at 500 Hz and the legacy power distribution
//! to four motor commands. It also answers parameter TOC requests and writes for a small
//! emulated table. Beyond the low-level commander it runs what flies the vehicle when
//! the ground falls silent: the commander's priorities (a low-level setpoint takes the
//! commander and stops the high-level planner; `notifySetpointsStop` relaxes it), the
//! high-level commander's planner ([`super::hlc`]) feeding the PID controller's position
//! and velocity loops ([`super::position`]) on the on-board estimate
//! ([`super::estimator`], fed by the external poses the ground forwards), and the
//! link-loss failsafe app ([`super::app`]) at 100 Hz.
//!
//! Behaviour follows bitcraze/crazyflie-firmware (commit 2a18fc2): `crtp_commander.c`,
//! `crtp_commander_rpyt.c`, `crtp_commander_generic.c`, `supervisor.c`,
//! `controller_pid.c`, `attitude_pid_controller.c`, `pid.c`,
//! `power_distribution_quadrotor.c`, `param_logic.c`, `platform_defaults_cf2.h`,
//! `commander.c`, `stabilizer.c`. The attitude and rate loops run on the true attitude
//! and rates (a mocap-fed attitude estimate); the position loops on the estimate. The
//! supervisor is the firmware's state machine at its 25 Hz ([`super::supervisor`]): it
//! levels a stale setpoint out only in flight, locks on an emergency stop from any state
//! but Landed, and puts a drone that tumbles in flight in Crashed. The differential test
//! (`tests/sim_differential.rs`) runs the same scenarios on the real firmware and
//! compares the answers.

use crate::link::crtp::{
    self, protocol_version_reply, Decoded, ExtPose, ExtPosition, Packet, ParamToc, Setpoint,
    CHANNEL_PLATFORM_VERSION, PORT_PLATFORM, RPYT_MAX_THRUST, RPYT_MIN_THRUST,
    VERSION_GET_PROTOCOL,
};

use nalgebra::Vector3;

use super::app::{AppAction, AppConfig, AppInput, AppPhase, FailsafeApp};
use super::estimator::OnboardEstimator;
use super::hlc::{FullState, Planner, PlannerState, StartState};
use super::pid::Pid;
use super::position::{PositionController, POSITION_RATE_HZ};
use super::quad::BodyState;
use super::supervisor::{Conditions, Supervisor, SupervisorState};
use super::telemetry::{self, LogSample, Telemetry};

/// The CRTP protocol version the emulated firmware reports (`crtp.h`,
/// `CRTP_PROTOCOL_VERSION` = 12 at the firmware commit cited above, release 2026.08).
pub const CRTP_PROTOCOL_VERSION: i32 = 12;

/// Rate of the attitude and rate loops, Hz (`controller_pid.c`, `ATTITUDE_RATE` = 500 Hz).
pub const CONTROL_RATE_HZ: f64 = 500.0;
/// Setpoint age after which the supervisor levels out, s (`supervisor.c`,
/// `COMMANDER_WDT_TIMEOUT_STABILIZE`).
pub const WATCHDOG_LEVEL_OUT_S: f64 = 0.5;
/// Setpoint age after which the supervisor cuts the motors, s (`supervisor.c`,
/// `COMMANDER_WDT_TIMEOUT_SHUTDOWN`).
pub const WATCHDOG_SHUTDOWN_S: f64 = 2.0;
/// Time without thrust after which the body no longer counts as flying, s
/// (`supervisor.c`, `IS_FLYING_HYSTERESIS_THRESHOLD`).
const FLYING_HYSTERESIS_S: f64 = 2.0;
/// Tumble check (`supervisor.c`, `isTumbledCheck`; `platform_defaults.h`): tilted when
/// the accelerometer's z reads below 0.5 g (60° at rest) for more than 1 s, or below
/// −0.2 g (upside down) for more than 0.1 s; free fall (all axes below 0.1 g) resets it.
const TUMBLE_TILT_ACC_Z_G: f64 = 0.5;
const TUMBLE_TILT_TIME_S: f64 = 1.0;
const TUMBLE_UPSIDE_DOWN_ACC_Z_G: f64 = -0.2;
const TUMBLE_UPSIDE_DOWN_TIME_S: f64 = 0.1;
const FREE_FALL_ACC_G: f64 = 0.1;
/// Commander priorities (`commander.h`): none yet, the high-level commander, a
/// low-level CRTP stream.
pub const PRIORITY_DISABLE: u8 = 0;
/// `COMMANDER_PRIORITY_HIGHLEVEL` (= `COMMANDER_PRIORITY_LOWEST`).
pub const PRIORITY_HIGH_LEVEL: u8 = 1;
/// `COMMANDER_PRIORITY_CRTP`.
pub const PRIORITY_CRTP: u8 = 2;
/// Control steps per 100 Hz tick (high-level commander, position loop, the app).
const STEPS_PER_100_HZ: u64 = (CONTROL_RATE_HZ / POSITION_RATE_HZ) as u64;
/// Reply byte for an unknown parameter id (`param.h`, `PARAM_NOT_FOUND`).
const PARAM_NOT_FOUND: u8 = 2;
/// Parameter type bytes (`param.h`).
const PARAM_UINT8: u8 = 0x08;
/// Type flag of a parameter the firmware declares with `PARAM_ADD_CORE` (`param.h`,
/// `PARAM_CORE`): every firmware parameter of the emulated table is one, the app's are not.
const PARAM_CORE: u8 = 0x20;
const PARAM_FLOAT: u8 = 0x06;
const PARAM_UINT16: u8 = 0x09;

/// Rate PID gains (kp, ki, kd, integration limit) for roll, pitch and yaw rate
/// (`platform_defaults_cf2.h`, `PID_*_RATE_*`).
const RATE_GAINS: [[f64; 4]; 3] = [
    [250.0, 500.0, 2.5, 33.3],
    [250.0, 500.0, 2.5, 33.3],
    [120.0, 16.7, 0.0, 166.7],
];
/// Attitude PID gains (kp, ki, kd, integration limit) for roll, pitch and yaw
/// (`platform_defaults_cf2.h`, `PID_ROLL_*`, `PID_PITCH_*`, `PID_YAW_*`).
const ATTITUDE_GAINS: [[f64; 4]; 3] = [
    [6.0, 3.0, 0.0, 20.0],
    [6.0, 3.0, 0.0, 20.0],
    [6.0, 1.0, 0.35, 360.0],
];

/// Where the supervisor's setpoint watchdog stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogLevel {
    /// Setpoint younger than 500 ms (or none received yet).
    Fresh,
    /// Older than 500 ms: roll/pitch levelled, yaw rate 0, thrust kept.
    LevelOut,
    /// Older than 2 s: motors cut; if it was flying the supervisor locks.
    Shutdown,
}

/// The firmware state tests and tools may inspect.
#[derive(Debug, Clone, PartialEq)]
pub struct FirmwareState {
    /// The supervisor's state ([`super::supervisor`]).
    pub supervisor: SupervisorState,
    /// Supervisor locked: motors stay off until a reboot (a new [`super::Sitl`]).
    pub locked: bool,
    /// The supervisor's tumble check holds (tilted past 60° for 1 s, or upside down).
    pub tumbled: bool,
    /// The supervisor's crashed flag: set on a tumble in flight (state Crashed, motors
    /// off), cleared by a crash-recovery request once no longer tumbled.
    pub crashed: bool,
    /// Legacy RPYT thrust lock: set until one RPYT packet with thrust 0 arrives.
    pub thrust_locked: bool,
    /// Watchdog level at the last control step.
    pub watchdog: WatchdogLevel,
    /// Age of the newest setpoint at the last control step, s; `None` before the first.
    pub last_setpoint_age_s: Option<f64>,
    /// The newest setpoint as decoded.
    pub last_setpoint: Option<Setpoint>,
    /// Whether a notifySetpointsStop arrived after the newest setpoint.
    pub setpoints_stop_notified: bool,
    /// Motor commands M1..M4 at the last control step (0..=65535).
    pub motor_pwm: [u16; 4],
    /// Whether the supervisor says it flies (`supervisorIsFlying`: Flying or
    /// WarningLevelOut; it enters Flying once a motor runs, and leaves it for Landed 2 s
    /// after the last one stopped).
    pub flying: bool,
    /// The newest external pose and its arrival time, s.
    pub ext_pose: Option<(f64, ExtPose)>,
    /// The newest external position and its arrival time, s.
    pub ext_position: Option<(f64, ExtPosition)>,
    /// Other drones' items of packed external poses (`peerLocalizationTellPosition`):
    /// counted, not used (nothing here flies on its peers' positions).
    pub peer_poses: u64,
    /// Packets decoded and acted on.
    pub packets_accepted: u64,
    /// Packets rejected as malformed (the real firmware would assert on some).
    pub packets_rejected: u64,
    /// Who holds the commander ([`PRIORITY_DISABLE`], [`PRIORITY_HIGH_LEVEL`],
    /// [`PRIORITY_CRTP`]).
    pub commander_priority: u8,
    /// The high-level planner's state.
    pub planner: PlannerState,
    /// The failsafe app's phase (`Watching` when the firmware has no app).
    pub app_phase: AppPhase,
    /// Times the app took the vehicle over.
    pub app_handovers: u32,
    /// The on-board position estimate, m.
    pub estimate_position_m: [f64; 3],
    /// Armed (auto-armed at boot unless the platform requires an arming request).
    pub armed: bool,
    /// An emergency stop was requested (latched until a reboot; it locks the
    /// supervisor from any state but Landed, and from Landed once its landing timeout
    /// resets it).
    pub emergency_stopped: bool,
    /// The newest notification of the emergency-stop watchdog (the ground's
    /// `CMD_EMERGENCY_STOP_WATCHDOG`, or the failsafe app's), s; `None` while it was never
    /// armed.
    pub estop_watchdog_fed_s: Option<f64>,
    /// When the supervisor first saw the emergency-stop watchdog run out, s (from then
    /// on it raises an emergency stop at every tick until fed again).
    pub estop_watchdog_tripped_s: Option<f64>,
}

/// A parameter of the emulated table.
#[derive(Debug, Clone, PartialEq)]
struct Param {
    group: &'static str,
    name: &'static str,
    type_byte: u8,
    value: Vec<u8>,
}

/// Index of `flightmode.stabModeRoll` etc. in [`default_params`].
const P_STAB_ROLL: usize = 0;
const P_STAB_PITCH: usize = 1;
const P_STAB_YAW: usize = 2;

/// The emulated parameter TOC. Ids are indices here; a real Crazyflie has other ids, so a
/// ground station must learn them from the TOC, as it must with hardware.
fn default_params(with_app: bool) -> Vec<Param> {
    let app = AppConfig::default();
    let u16p = |group, name, v: u32| Param {
        group,
        name,
        type_byte: PARAM_UINT16,
        value: u16::try_from(v).unwrap_or(u16::MAX).to_le_bytes().to_vec(),
    };
    let u8p = |group, name, v: u8| Param {
        group,
        name,
        type_byte: PARAM_UINT8,
        value: vec![v],
    };
    let f32p = |group, name, v: f32| Param {
        group,
        name,
        type_byte: PARAM_FLOAT,
        value: v.to_le_bytes().to_vec(),
    };
    let mut params = vec![
        // 1 = ANGLE, 0 = RATE (`crtp_commander_rpyt.c`, `RPYType`; defaults ANGLE, ANGLE, RATE).
        u8p("flightmode", "stabModeRoll", 1),
        u8p("flightmode", "stabModePitch", 1),
        u8p("flightmode", "stabModeYaw", 0),
        // `crtp_localization_service.c` defaults.
        f32p("locSrv", "extPosStdDev", 0.01),
        f32p("locSrv", "extQuatStdDev", 4.5e-3),
        // `commander.c`: deprecated, accepted and ignored.
        u8p("commander", "enHighLevel", 0),
        // `stabilizer.c`: controller selection (0 = auto/PID); only PID is emulated.
        u8p("stabilizer", "controller", 0),
        // `estimator.c`: estimator selection (0 = auto, 1 complementary, 2 Kalman);
        // stored; the emulation always runs its Kalman stand-in.
        u8p("stabilizer", "estimator", 0),
    ];
    for p in &mut params {
        p.type_byte |= PARAM_CORE;
    }
    if with_app {
        // The failsafe app's group (`firmware-config/app_failsafe/src/app_failsafe.c`).
        params.extend([
            u8p("gsfs", "enable", 1),
            u16p("gsfs", "handoverMs", app.handover_ms),
            u16p("gsfs", "hoverMs", app.hover_ms),
            f32p("gsfs", "brakeAcc", app.brake_accel_m_s2),
            f32p("gsfs", "minStop", app.min_stop_s),
            f32p("gsfs", "landVel", app.land_speed_m_s),
            f32p("gsfs", "minHeight", app.min_height_m),
        ]);
    }
    params
}

/// How an axis is commanded.
#[derive(Debug, Clone, Copy, PartialEq)]
enum AxisMode {
    /// Angle, deg.
    Abs(f64),
    /// Rate, deg/s.
    Velocity(f64),
}

/// The setpoint as the controller sees it (`setpoint_t`, reduced to what we emulate).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Command {
    roll: AxisMode,
    pitch: AxisMode,
    yaw: AxisMode,
    thrust: f64,
}

impl Command {
    /// The all-zero setpoint (`memset` in the decoders, `nullSetpoint` in `supervisor.c`).
    /// In `setpoint_t` every mode is then `modeDisable`; treating roll/pitch as level
    /// angles is equivalent for the PID controller with zero thrust.
    const NULL: Self = Self {
        roll: AxisMode::Abs(0.0),
        pitch: AxisMode::Abs(0.0),
        yaw: AxisMode::Velocity(0.0),
        thrust: 0.0,
    };

    fn same_modes(&self, other: &Self) -> bool {
        let same = |a: AxisMode, b: AxisMode| {
            matches!(
                (a, b),
                (AxisMode::Abs(_), AxisMode::Abs(_))
                    | (AxisMode::Velocity(_), AxisMode::Velocity(_))
            )
        };
        same(self.roll, other.roll) && same(self.pitch, other.pitch) && same(self.yaw, other.yaw)
    }
}

/// What the position loops fly toward: an absolute position (the high-level planner's
/// setpoint, or a streamed generic position, type 7), or a height alone under the
/// ground's roll and pitch (a streamed zDistance, type 9: `mode.z = modeAbs`).
#[derive(Debug, Clone, Copy, PartialEq)]
enum LoopTarget {
    Position(FullState),
    Height(f64),
}

/// The emulated firmware.
#[derive(Debug, Clone)]
pub(crate) struct Firmware {
    state: FirmwareState,
    params: Vec<Param>,
    command: Command,
    command_time_s: Option<f64>,
    previous_modes: Option<Command>,
    rate_pid: [Pid; 3],
    attitude_pid: [Pid; 3],
    yaw_desired_deg: f64,
    last_motor_on_s: Option<f64>,
    tumble_start_s: Option<f64>,
    protocol_version: i32,
    /// Control steps run.
    steps: u64,
    /// The planner's newest setpoint while the high-level commander holds the commander
    /// (`None`: the low-level command, or the idle planner's null setpoint, is in force).
    high_level: Option<FullState>,
    /// The target of the ground's newest setpoint where the position loops fly it.
    streamed: Option<LoopTarget>,
    /// Whether the last control step ran the position loops (mode changes reset them).
    position_mode: bool,
    planner: Planner,
    position: PositionController,
    estimator: OnboardEstimator,
    app: Option<FailsafeApp>,
    /// Yaw at the last control step, rad (the estimate's yaw).
    yaw_rad: f64,
    /// The platform needs an arming request before its motors run (CF2.1 Brushless,
    /// Bolt: `CONFIG_MOTORS_REQUIRE_ARMING`); a CF2 arms itself.
    requires_arming: bool,
    /// The id it takes from packed external poses: its radio address's low byte.
    radio_id: u8,
    /// The log, memory and console ports ([`super::telemetry`]).
    telemetry: Telemetry,
    /// The supervisor's state machine, ticked at 25 Hz.
    supervisor: Supervisor,
    /// Time of the newest control step or packet, s.
    now_s: f64,
}

impl Firmware {
    /// Firmware of the release the emulation follows, with the failsafe app (tests).
    #[cfg(test)]
    pub(crate) fn new() -> Self {
        Self::with_options(CRTP_PROTOCOL_VERSION, true, false)
    }

    /// Firmware that reports `protocol_version` (an older or newer release), with or
    /// without the failsafe app.
    pub(crate) fn with_options(
        protocol_version: i32,
        with_app: bool,
        requires_arming: bool,
    ) -> Self {
        Self {
            protocol_version,
            state: FirmwareState {
                supervisor: SupervisorState::PreFlChecksNotPassed,
                locked: false,
                tumbled: false,
                crashed: false,
                thrust_locked: true,
                watchdog: WatchdogLevel::Fresh,
                last_setpoint_age_s: None,
                last_setpoint: None,
                setpoints_stop_notified: false,
                motor_pwm: [0; 4],
                flying: false,
                ext_pose: None,
                ext_position: None,
                peer_poses: 0,
                packets_accepted: 0,
                packets_rejected: 0,
                commander_priority: PRIORITY_DISABLE,
                planner: PlannerState::Idle,
                app_phase: AppPhase::Watching,
                app_handovers: 0,
                estimate_position_m: [0.0; 3],
                armed: false,
                emergency_stopped: false,
                estop_watchdog_fed_s: None,
                estop_watchdog_tripped_s: None,
            },
            params: default_params(with_app),
            command: Command::NULL,
            command_time_s: None,
            previous_modes: None,
            rate_pid: RATE_GAINS.map(Pid::new),
            attitude_pid: ATTITUDE_GAINS.map(Pid::new),
            yaw_desired_deg: 0.0,
            last_motor_on_s: None,
            tumble_start_s: None,
            steps: 0,
            high_level: None,
            streamed: None,
            position_mode: false,
            planner: Planner::default(),
            position: PositionController::default(),
            // `kalman.initialX/Y/Z` = 0: the first external pose moves it.
            estimator: OnboardEstimator::new(Vector3::zeros()),
            app: with_app.then(|| FailsafeApp::new(AppConfig::default())),
            yaw_rad: 0.0,
            requires_arming,
            telemetry: Telemetry::new(with_app, requires_arming),
            radio_id: (super::DEFAULT_RADIO_ADDRESS & 0xFF) as u8,
            supervisor: Supervisor::started(!requires_arming, false),
            now_s: 0.0,
        }
        .synced()
    }

    /// The state fields brought in line with the supervisor.
    fn synced(mut self) -> Self {
        self.sync_supervisor();
        self
    }

    /// The same firmware on a drone that starts in the air, as if it had been flying:
    /// the supervisor in Flying, the motors counted as running.
    pub(crate) fn airborne(mut self) -> Self {
        self.supervisor = Supervisor::started(!self.requires_arming, true);
        self.last_motor_on_s = Some(0.0);
        self.synced()
    }

    /// The same firmware on a Crazyflie whose radio address is `address`.
    pub(crate) fn with_radio_address(mut self, address: u64) -> Self {
        self.radio_id = (address & 0xFF) as u8;
        self
    }

    pub(crate) fn state(&self) -> &FirmwareState {
        &self.state
    }

    /// The log blocks due and the console text at a control step at `now_s`, the
    /// battery at `battery_v` ([`super::telemetry`]). `supervisor.info` is what the
    /// supervisor port answers.
    pub(crate) fn telemetry_step(&mut self, now_s: f64, battery_v: f64) -> Vec<Vec<u8>> {
        let supervisor_info = self.supervisor_info();
        let st = &self.state;
        let sample = LogSample {
            battery_v,
            supervisor_info,
            can_fly: supervisor_info & crtp::supervisor_bits::CAN_FLY != 0,
            flying: st.flying,
            tumbled: st.tumbled,
            locked: st.locked,
            estimate_m: st.estimate_position_m,
            app: self.app.as_ref().map(|a| (a.phase() as u8, a.handovers())),
            link_up: st.packets_accepted > 0,
        };
        self.telemetry.step(now_s, &sample)
    }

    /// Handles one packet arriving at `now_s`; returns reply packets (drone → ground).
    pub(crate) fn receive(&mut self, now_s: f64, bytes: &[u8]) -> Vec<Vec<u8>> {
        self.now_s = self.now_s.max(now_s);
        let decoded = match Packet::decode(bytes) {
            Ok(d) => d,
            Err(_) => {
                self.state.packets_rejected += 1;
                return Vec::new();
            }
        };
        self.state.packets_accepted += 1;
        match decoded {
            Decoded::Other(p)
                if p.port() == PORT_PLATFORM
                    && p.channel() == CHANNEL_PLATFORM_VERSION
                    && p.payload().first() == Some(&VERSION_GET_PROTOCOL) =>
            {
                vec![protocol_version_reply(self.protocol_version).to_bytes()]
            }
            // A firmware older than the supervisor port has no handler there (CrazySim's
            // fork reads port 9 as its simulator's): nothing happens, nothing answers.
            Decoded::Other(p) if p.port() == crtp::PORT_SUPERVISOR => {
                if self.safety_paths() == crtp::SafetyPaths::Supervisor {
                    self.on_supervisor(now_s, &p)
                } else {
                    Vec::new()
                }
            }
            Decoded::Other(p)
                if p.port() == PORT_PLATFORM && p.channel() == crtp::CHANNEL_PLATFORM_COMMAND =>
            {
                self.on_platform_command(&p)
            }
            Decoded::Other(p)
                if p.port() == crtp::PORT_LOCALIZATION
                    && p.channel() == crtp::CHANNEL_LOC_GENERIC =>
            {
                // The older paths of the stop and its watchdog, still taken by 2026.08
                // (`crtp_localization_service.c`: "deprecated: use CRTP_PORT_SUPERVISOR").
                match p.payload().first() {
                    Some(&crtp::LOC_TYPE_EMERGENCY_STOP) => self.emergency_stop(),
                    Some(&crtp::LOC_TYPE_EMERGENCY_STOP_WATCHDOG) => {
                        self.feed_estop_watchdog(now_s)
                    }
                    _ => {}
                }
                Vec::new()
            }
            Decoded::Other(p) if p.port() == crtp::PORT_LINK => link_service(&p),
            Decoded::Other(p)
                if p.port() == crtp::PORT_PARAM && p.channel() == crtp::CHANNEL_PARAM_READ =>
            {
                vec![self.on_param_read(&p)]
            }
            Decoded::Other(p) if telemetry::serves(p.port()) => self.telemetry.receive(now_s, &p),
            Decoded::Null | Decoded::Other(_) => Vec::new(),
            Decoded::Setpoint(sp) => {
                self.on_setpoint(now_s, sp);
                Vec::new()
            }
            Decoded::ExtPose(p) => {
                self.fuse_external(now_s, p.pos_in_world_m);
                self.state.ext_pose = Some((now_s, p));
                Vec::new()
            }
            Decoded::ExtPosePacked(items) => {
                // `extPosePackedHandler`: this drone's item into the estimator as an
                // external pose, every other one to peer localization.
                for item in items {
                    if item.id == self.radio_id {
                        let pose = item.pose();
                        self.fuse_external(now_s, pose.pos_in_world_m);
                        self.state.ext_pose = Some((now_s, pose));
                    } else {
                        self.state.peer_poses += 1;
                    }
                }
                Vec::new()
            }
            Decoded::ExtPosition(p) => {
                self.fuse_external(now_s, p.pos_in_world_m);
                self.state.ext_position = Some((now_s, p));
                Vec::new()
            }
            Decoded::ParamWrite { id, value } => vec![self.on_param_write(id, &value, bytes)],
            Decoded::ParamToc(req) => self.on_param_toc(&req),
        }
    }

    /// The supervisor's state bitfield (`supervisor.c`, `updateLogData`: the log variable
    /// `supervisor.info` and the answer to `CMD_GET_STATE_BITFIELD`).
    fn supervisor_info(&self) -> u16 {
        use crtp::supervisor_bits as bit;
        let sup = &self.supervisor;
        let planner = self.planner.state();
        [
            (sup.can_arm(), bit::CAN_ARM),
            (sup.armed(), bit::ARMED),
            (!self.requires_arming, bit::AUTO_ARM),
            (sup.can_fly(), bit::CAN_FLY),
            (sup.is_flying(), bit::FLYING),
            (self.state.tumbled, bit::TUMBLED),
            (sup.state() == SupervisorState::Locked, bit::LOCKED),
            (sup.crashed(), bit::CRASHED),
            (planner != PlannerState::Idle, bit::HL_ACTIVE),
            (self.planner.is_finished(self.now_s), bit::HL_FINISHED),
        ]
        .iter()
        .filter(|(on, _)| *on)
        .fold(0, |bits, (_, mask)| bits | mask)
    }

    /// The supervisor port (`crtp_supervisor.c`): the state bitfield, arming, the
    /// latching emergency stop, the emergency-stop watchdog's notification. Returns the
    /// replies.
    fn on_supervisor(&mut self, now_s: f64, p: &Packet) -> Vec<Vec<u8>> {
        let reply = |channel: u8, payload: Vec<u8>| {
            Packet::new(crtp::PORT_SUPERVISOR, channel, payload)
                .map(|p| vec![p.to_bytes()])
                .unwrap_or_default()
        };
        match (p.channel(), p.payload()) {
            (crtp::CHANNEL_SUPERVISOR_INFO, [crtp::SUPERVISOR_GET_STATE_BITFIELD, ..]) => {
                let bits = self.supervisor_info();
                let mut payload =
                    vec![crtp::SUPERVISOR_RESPONSE | crtp::SUPERVISOR_GET_STATE_BITFIELD];
                payload.extend_from_slice(&bits.to_le_bytes());
                reply(crtp::CHANNEL_SUPERVISOR_INFO, payload)
            }
            (crtp::CHANNEL_SUPERVISOR_COMMAND, [crtp::SUPERVISOR_ARM, arm, ..]) => {
                let ok = self.request_arming(*arm != 0);
                reply(
                    crtp::CHANNEL_SUPERVISOR_COMMAND,
                    vec![
                        crtp::SUPERVISOR_RESPONSE | crtp::SUPERVISOR_ARM,
                        u8::from(ok),
                        u8::from(self.supervisor.armed()),
                    ],
                )
            }
            (crtp::CHANNEL_SUPERVISOR_COMMAND, [crtp::SUPERVISOR_RECOVER, ..]) => {
                let ok = self.supervisor.request_crash_recovery(self.state.tumbled);
                self.sync_supervisor();
                reply(
                    crtp::CHANNEL_SUPERVISOR_COMMAND,
                    vec![
                        crtp::SUPERVISOR_RESPONSE | crtp::SUPERVISOR_RECOVER,
                        u8::from(ok),
                        u8::from(!self.supervisor.crashed()),
                    ],
                )
            }
            (crtp::CHANNEL_SUPERVISOR_COMMAND, [crtp::SUPERVISOR_EMERGENCY_STOP, ..]) => {
                self.emergency_stop();
                Vec::new()
            }
            (crtp::CHANNEL_SUPERVISOR_COMMAND, [crtp::SUPERVISOR_EMERGENCY_STOP_WATCHDOG, ..]) => {
                self.feed_estop_watchdog(now_s);
                Vec::new()
            }
            _ => Vec::new(),
        }
    }

    /// By which paths this firmware takes the safety requests (its protocol version's).
    fn safety_paths(&self) -> crtp::SafetyPaths {
        crtp::SafetyPaths::for_protocol(self.protocol_version)
    }

    /// Arming is granted from "pre-flight checks passed" only; disarming always
    /// (`supervisorRequestArming`). Returns whether it was granted.
    fn request_arming(&mut self, arm: bool) -> bool {
        let ok = self.supervisor.request_arming(arm);
        self.sync_supervisor();
        ok
    }

    /// The emergency stop: latched until a reboot; the supervisor acts on it at its next
    /// tick.
    fn emergency_stop(&mut self) {
        self.state.emergency_stopped = true;
    }

    /// `emergencyStopWatchdogNotificationTick = xTaskGetTickCount()`, no reply.
    fn feed_estop_watchdog(&mut self, now_s: f64) {
        self.state.estop_watchdog_fed_s = Some(now_s);
    }

    /// The platform port's commands (`platformservice.c`, `platformCommandProcess`): only
    /// `armSystem` is emulated, answered `[0x01, success, is_armed]` as 2026.08 does, or
    /// `[0x01, success]` as firmware before the supervisor port does (2025.12 sets
    /// `p->size = 2` after writing both bytes).
    fn on_platform_command(&mut self, p: &Packet) -> Vec<Vec<u8>> {
        let [crtp::PLATFORM_ARM_SYSTEM, arm, ..] = p.payload() else {
            return Vec::new();
        };
        let ok = self.request_arming(*arm != 0);
        let mut payload = vec![crtp::PLATFORM_ARM_SYSTEM, u8::from(ok)];
        if self.safety_paths() == crtp::SafetyPaths::Supervisor {
            payload.push(u8::from(self.supervisor.armed()));
        }
        Packet::new(PORT_PLATFORM, crtp::CHANNEL_PLATFORM_COMMAND, payload)
            .map(|p| vec![p.to_bytes()])
            .unwrap_or_default()
    }

    /// An external position into the estimator, trusted as `locSrv.extPosStdDev` says.
    fn fuse_external(&mut self, now_s: f64, position_m: [f32; 3]) {
        let std_m = self.param_f32("locSrv", "extPosStdDev").unwrap_or(0.01);
        self.estimator
            .fuse_position(now_s, &Vector3::from(position_m.map(f64::from)), std_m);
        self.state.estimate_position_m = self.estimator.position_m().into();
    }

    fn param(&self, group: &str, name: &str) -> Option<&Param> {
        self.params
            .iter()
            .find(|p| p.group == group && p.name == name)
    }

    fn param_f32(&self, group: &str, name: &str) -> Option<f64> {
        let p = self.param(group, name)?;
        let bytes: [u8; 4] = p.value.as_slice().try_into().ok()?;
        Some(f64::from(f32::from_le_bytes(bytes)))
    }

    fn param_uint(&self, group: &str, name: &str) -> Option<u32> {
        let p = self.param(group, name)?;
        match p.value.as_slice() {
            [b] => Some(u32::from(*b)),
            [lo, hi] => Some(u32::from(u16::from_le_bytes([*lo, *hi]))),
            _ => None,
        }
    }

    fn param_u8(&self, index: usize) -> u8 {
        self.params
            .get(index)
            .and_then(|p| p.value.first().copied())
            .unwrap_or(0)
    }

    fn on_setpoint(&mut self, now_s: f64, sp: Setpoint) {
        let command = match sp {
            Setpoint::RateThrust {
                roll_rate_deg_s,
                pitch_rate_deg_s,
                yaw_rate_deg_s,
                thrust,
            } => Command {
                roll: AxisMode::Velocity(f64::from(roll_rate_deg_s)),
                pitch: AxisMode::Velocity(f64::from(pitch_rate_deg_s)),
                yaw: AxisMode::Velocity(f64::from(yaw_rate_deg_s)),
                thrust: f64::from(thrust),
            },
            Setpoint::AttitudeThrust {
                roll_deg,
                pitch_deg,
                yaw_rate_deg_s,
                thrust,
            } => Command {
                roll: AxisMode::Abs(f64::from(roll_deg)),
                pitch: AxisMode::Abs(f64::from(pitch_deg)),
                yaw: AxisMode::Velocity(f64::from(yaw_rate_deg_s)),
                thrust: f64::from(thrust),
            },
            Setpoint::LegacyRpyt {
                roll,
                pitch,
                yaw,
                thrust,
            } => self.legacy_command(roll, pitch, yaw, thrust),
            Setpoint::Position {
                position_m,
                yaw_deg,
            } => {
                // `positionDecoder`: the position loops take it from their next 100 Hz
                // tick; the attitude loop keeps the last command until then.
                self.streamed = Some(LoopTarget::Position(FullState {
                    position_m: Vector3::from(position_m.map(f64::from)),
                    velocity_m_s: Vector3::zeros(),
                    acceleration_m_s2: Vector3::zeros(),
                    yaw_rad: f64::from(yaw_deg).to_radians(),
                }));
                self.take_commander(now_s, sp, self.command);
                return;
            }
            Setpoint::AttitudeHeight {
                roll_deg,
                pitch_deg,
                yaw_rate_deg_s,
                z_m,
            } => {
                // `zDistanceDecoder`: the z loops hold the height from their next 100 Hz
                // tick; roll, pitch and the yaw rate are the ground's at once.
                self.streamed = Some(LoopTarget::Height(f64::from(z_m)));
                let command = Command {
                    roll: AxisMode::Abs(f64::from(roll_deg)),
                    pitch: AxisMode::Abs(f64::from(pitch_deg)),
                    yaw: AxisMode::Velocity(f64::from(yaw_rate_deg_s)),
                    thrust: self.command.thrust,
                };
                self.take_commander(now_s, sp, command);
                return;
            }
            Setpoint::Stop => Command::NULL,
            Setpoint::NotifyStop { .. } => {
                self.state.setpoints_stop_notified = true;
                self.relax_priority();
                return;
            }
        };
        self.streamed = None;
        self.take_commander(now_s, sp, command);
    }

    /// `commanderSetSetpoint` at `COMMANDER_PRIORITY_CRTP`: the ground's setpoint `sp`
    /// (as `command` for the attitude loop) takes the commander and stops the high-level
    /// planner.
    fn take_commander(&mut self, now_s: f64, sp: Setpoint, command: Command) {
        self.state.commander_priority = PRIORITY_CRTP;
        self.planner.stop();
        self.high_level = None;
        self.command = command;
        self.command_time_s = Some(now_s);
        self.state.last_setpoint = Some(sp);
        self.state.setpoints_stop_notified = false;
    }

    /// `commanderRelaxPriority`: the planner learns the current state, the commander's
    /// priority drops to the lowest; the stored setpoint keeps ageing until the planner's
    /// next one replaces it.
    fn relax_priority(&mut self) {
        self.planner.tell_state(self.start_state());
        self.state.commander_priority = self.state.commander_priority.min(PRIORITY_HIGH_LEVEL);
    }

    fn start_state(&self) -> StartState {
        StartState {
            position_m: self.estimator.position_m(),
            velocity_m_s: self.estimator.velocity_m_s(),
            yaw_rad: self.yaw_rad,
        }
    }

    /// `crtpCommanderRpytDecodeSetpoint` without the assist modes (althold, poshold,
    /// posSet), which we never enable.
    fn legacy_command(&mut self, roll: f32, pitch: f32, yaw: f32, thrust: u16) -> Command {
        if thrust == 0 {
            self.state.thrust_locked = false;
        }
        let thrust_out = if self.state.thrust_locked || thrust < RPYT_MIN_THRUST {
            0.0
        } else {
            f64::from(thrust.min(RPYT_MAX_THRUST))
        };
        let axis = |rate_mode: bool, v: f32| {
            if rate_mode {
                AxisMode::Velocity(f64::from(v))
            } else {
                AxisMode::Abs(f64::from(v))
            }
        };
        let yaw_rate_mode = self.param_u8(P_STAB_YAW) == 0;
        Command {
            roll: axis(self.param_u8(P_STAB_ROLL) == 0, roll),
            pitch: axis(self.param_u8(P_STAB_PITCH) == 0, pitch),
            // "legacy rate input is inverted" (`crtp_commander_rpyt.c`).
            yaw: axis(yaw_rate_mode, if yaw_rate_mode { -yaw } else { yaw }),
            thrust: thrust_out,
        }
    }

    /// A parameter read (`param_logic.c`, `paramReadProcess`): `[id u16, 0, value]`, or
    /// `[id u16, ENOENT]` for an id the table does not have.
    fn on_param_read(&self, p: &Packet) -> Vec<u8> {
        let (lo, hi) = match p.payload() {
            [lo, hi, ..] => (*lo, *hi),
            _ => (0xFF, 0xFF),
        };
        let mut data = vec![lo, hi];
        match self.params.get(usize::from(u16::from_le_bytes([lo, hi]))) {
            Some(param) => {
                data.push(0);
                data.extend_from_slice(&param.value);
            }
            None => data.push(PARAM_NOT_FOUND),
        }
        Packet::new(p.port(), p.channel(), data)
            .map(|r| r.to_bytes())
            .unwrap_or_default()
    }

    fn on_param_write(&mut self, id: u16, value: &[u8], request: &[u8]) -> Vec<u8> {
        match self.params.get_mut(usize::from(id)) {
            Some(p) if p.value.len() == value.len() => {
                p.value = value.to_vec();
                self.apply_app_params();
                request.to_vec()
            }
            _ => {
                let [lo, hi] = id.to_le_bytes();
                let header = crtp::Packet::new(crtp::PORT_PARAM, crtp::CHANNEL_PARAM_WRITE, vec![])
                    .map(|p| p.header())
                    .unwrap_or(0);
                vec![header, lo, hi, PARAM_NOT_FOUND]
            }
        }
    }

    /// The app copies its `gsfs` parameters into its config every cycle; here once per
    /// write.
    fn apply_app_params(&mut self) {
        let uint = |n| self.param_uint("gsfs", n);
        let float = |n| self.param_f32("gsfs", n);
        let (handover, hover) = (uint("handoverMs"), uint("hoverMs"));
        let (brake, min_stop, land, min_height) = (
            float("brakeAcc"),
            float("minStop"),
            float("landVel"),
            float("minHeight"),
        );
        let Some(app) = self.app.as_mut() else { return };
        let c = app.config_mut();
        #[allow(clippy::cast_possible_truncation)] // the parameters are f32 on board
        let f = |v: Option<f64>, old: f32| v.map_or(old, |v| v as f32);
        c.handover_ms = handover.unwrap_or(c.handover_ms);
        c.hover_ms = hover.unwrap_or(c.hover_ms);
        c.brake_accel_m_s2 = f(brake, c.brake_accel_m_s2);
        c.min_stop_s = f(min_stop, c.min_stop_s);
        c.land_speed_m_s = f(land, c.land_speed_m_s);
        c.min_height_m = f(min_height, c.min_height_m);
    }

    fn on_param_toc(&self, req: &ParamToc) -> Vec<Vec<u8>> {
        let reply = match *req {
            ParamToc::GetInfo => ParamToc::Info {
                count: self.params.len() as u16,
                crc: toc_crc(&self.params),
            },
            ParamToc::GetItem { id } => match self.params.get(usize::from(id)) {
                Some(p) => ParamToc::Item {
                    id,
                    type_byte: p.type_byte,
                    group: p.group.to_owned(),
                    name: p.name.to_owned(),
                },
                None => ParamToc::NoSuchItem,
            },
            // Replies travelling the wrong way are ignored.
            _ => return Vec::new(),
        };
        reply
            .encode()
            .map(|p| vec![p.to_bytes()])
            .unwrap_or_default()
    }

    /// `isTumbledCheck` on the accelerometer reading `acc_g` (body frame, g).
    fn tumble_check(&mut self, now_s: f64, acc_g: &Vector3<f64>) -> bool {
        if acc_g.iter().all(|a| a.abs() < FREE_FALL_ACC_G) {
            self.tumble_start_s = None;
        }
        if acc_g.z < TUMBLE_TILT_ACC_Z_G {
            let start = *self.tumble_start_s.get_or_insert(now_s);
            let tumbling_s = now_s - start;
            (acc_g.z < TUMBLE_UPSIDE_DOWN_ACC_Z_G && tumbling_s > TUMBLE_UPSIDE_DOWN_TIME_S)
                || tumbling_s > TUMBLE_TILT_TIME_S
        } else {
            self.tumble_start_s = None;
            false
        }
    }

    /// One 500 Hz control step at `now_s` with the true `body` and the accelerometer
    /// reading `acc_g` (specific force in the body frame, g); returns motor commands.
    pub(crate) fn control_step(
        &mut self,
        now_s: f64,
        body: &BodyState,
        acc_g: &Vector3<f64>,
    ) -> [u16; 4] {
        self.now_s = self.now_s.max(now_s);
        self.state.tumbled = self.tumble_check(now_s, acc_g);
        let dt = 1.0 / CONTROL_RATE_HZ;
        self.estimator
            .predict(dt, &body.attitude, acc_g, self.state.flying);
        self.state.estimate_position_m = self.estimator.position_m().into();
        self.yaw_rad = body.attitude.euler_angles().2;
        let tick_100_hz = self.steps.is_multiple_of(STEPS_PER_100_HZ);
        self.steps += 1;
        if tick_100_hz {
            self.run_app(now_s, body);
            self.run_high_level(now_s);
        }
        let age = self.command_time_s.map(|t| now_s - t);
        self.state.last_setpoint_age_s = age;
        self.state.watchdog = match age {
            Some(a) if a > WATCHDOG_SHUTDOWN_S => WatchdogLevel::Shutdown,
            Some(a) if a > WATCHDOG_LEVEL_OUT_S => WatchdogLevel::LevelOut,
            _ => WatchdogLevel::Fresh,
        };
        if self.supervisor.due(now_s) {
            self.supervisor_tick(now_s);
        }
        // `supervisorOverrideSetpoint`: levelled out in WarningLevelOut, the null
        // setpoint wherever the motors may not run, the command as it is elsewhere.
        let mut command = if self.supervisor.levels_out() {
            Command {
                roll: AxisMode::Abs(0.0),
                pitch: AxisMode::Abs(0.0),
                yaw: AxisMode::Velocity(0.0),
                thrust: self.command.thrust,
            }
        } else {
            self.command
        };
        // The high-level planner's setpoint, or the ground's streamed position or height:
        // each goes through the position loops on the on-board estimate.
        match self.high_level.map(LoopTarget::Position).or(self.streamed) {
            Some(target) if self.supervisor.can_fly() && !self.supervisor.levels_out() => {
                if !self.position_mode {
                    // `controllerPidReinitialize` on the change of setpoint modes.
                    self.position
                        .reset(&self.estimator.position_m(), &self.estimator.velocity_m_s());
                    self.position_mode = true;
                }
                if tick_100_hz {
                    let (_, _, yaw) = body.attitude.euler_angles();
                    let sp = match target {
                        LoopTarget::Position(sp) => sp,
                        // The z loops alone: x and y held where the estimate is, so their
                        // PIDs see no error.
                        LoopTarget::Height(z) => FullState {
                            position_m: Vector3::new(
                                self.estimator.position_m().x,
                                self.estimator.position_m().y,
                                z,
                            ),
                            velocity_m_s: Vector3::zeros(),
                            acceleration_m_s2: Vector3::zeros(),
                            yaw_rad: yaw,
                        },
                    };
                    let out = self.position.step(
                        &sp,
                        &self.estimator.position_m(),
                        &self.estimator.velocity_m_s(),
                        yaw,
                    );
                    self.command = match target {
                        LoopTarget::Position(_) => Command {
                            roll: AxisMode::Abs(out.roll_deg),
                            pitch: AxisMode::Abs(out.pitch_deg),
                            yaw: AxisMode::Abs(out.yaw_deg),
                            thrust: out.thrust,
                        },
                        // The attitude is the ground's.
                        LoopTarget::Height(_) => Command {
                            thrust: out.thrust,
                            ..self.command
                        },
                    };
                }
                command = self.command;
            }
            _ => self.position_mode = false,
        }
        if !self.supervisor.motors_allowed() {
            // `supervisorAreMotorsAllowedToRun`.
            command = Command::NULL;
        }
        let pwm = self.pid_controller(&command, body, dt);
        if pwm.iter().any(|&m| m > 0) {
            self.last_motor_on_s = Some(now_s);
        }
        self.state.motor_pwm = pwm;
        pwm
    }

    /// The emergency-stop watchdog (`supervisor.c`, `checkEmergencyStopWatchdog`): once
    /// armed by a first notification, a tick at or past the timeout since the newest one
    /// raises an emergency stop (not latched: a notification lowers it again, but the
    /// states it leads to lock).
    fn estop_watchdog_expired(&mut self, now_s: f64) -> bool {
        let Some(fed_s) = self.state.estop_watchdog_fed_s else {
            return false;
        };
        let expired = now_s >= fed_s + crtp::EMERGENCY_STOP_WATCHDOG_TIMEOUT_S;
        if expired && self.state.estop_watchdog_tripped_s.is_none() {
            self.state.estop_watchdog_tripped_s = Some(now_s);
        }
        expired
    }

    /// One 25 Hz tick of the supervisor (`supervisorUpdate`): the conditions, the
    /// transition, and the console line the firmware prints for it.
    fn supervisor_tick(&mut self, now_s: f64) {
        let age = self.state.last_setpoint_age_s.unwrap_or(0.0);
        let estop = self.estop_watchdog_expired(now_s) || self.state.emergency_stopped;
        let c = Conditions {
            // `isFlyingCheck`: a motor above idle within the last 2 s.
            is_flying: self
                .last_motor_on_s
                .is_some_and(|t| now_s - t < FLYING_HYSTERESIS_S),
            is_tumbled: self.state.tumbled,
            wdt_warning: age > WATCHDOG_LEVEL_OUT_S,
            wdt_timeout: age > WATCHDOG_SHUTDOWN_S,
            emergency_stop: estop,
            ..Conditions::default()
        };
        if let Some((_, to)) = self.supervisor.tick(now_s, c) {
            let line = match to {
                SupervisorState::ExceptFreeFall => Some("free falling!"),
                SupervisorState::Locked => Some("Locked, reboot required"),
                SupervisorState::Crashed => Some("Crashed, recovery required"),
                _ => None,
            };
            if let Some(line) = line {
                self.telemetry.print("SUP", line);
            }
        }
        self.sync_supervisor();
    }

    /// The state fields that mirror the supervisor.
    fn sync_supervisor(&mut self) {
        let sup = &self.supervisor;
        self.state.supervisor = sup.state();
        self.state.locked = sup.state() == SupervisorState::Locked;
        self.state.crashed = sup.crashed();
        self.state.armed = sup.armed();
        self.state.flying = sup.is_flying();
    }

    /// One 100 Hz cycle of the failsafe app (`appMain`'s loop), and what it asks for.
    fn run_app(&mut self, now_s: f64, body: &BodyState) {
        if self.param_uint("gsfs", "enable") == Some(0) {
            return;
        }
        let inactivity_s = self.command_time_s.map_or(0.0, |t| (now_s - t).max(0.0));
        let (_, _, yaw) = body.attitude.euler_angles();
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // ms ticks
        let input = AppInput {
            now_ms: (now_s * 1000.0).round() as u32,
            inactivity_ms: (inactivity_s * 1000.0).round() as u32,
            ground_in_control: self.state.commander_priority == PRIORITY_CRTP,
            flying: self.supervisor.is_flying(),
            position_m: self.estimator.position_m(),
            velocity_m_s: self.estimator.velocity_m_s(),
            yaw_rad: yaw,
            trajectory_finished: self.planner.is_finished(now_s),
        };
        let Some(app) = self.app.as_mut() else { return };
        let action = app.step(&input);
        self.state.app_phase = app.phase();
        self.state.app_handovers = app.handovers();
        if app.notifies_watchdog() {
            // `crtpSupervisorNotifyEmergencyStopWatchdog()`: only an armed watchdog runs,
            // and this is the same tick a notification from the ground sets.
            self.state.estop_watchdog_fed_s = Some(now_s);
        }
        match action {
            Some(AppAction::StopAt {
                target_m,
                yaw_rad,
                duration_s,
            }) => {
                self.relax_priority();
                self.planner.go_to(now_s, target_m, yaw_rad, duration_s);
                let line = telemetry::app_stop_line(input.inactivity_ms, &target_m);
                self.telemetry.print("GSFS", &line);
            }
            Some(AppAction::Land {
                height_m,
                speed_m_s,
            }) => {
                self.planner.land_with_velocity(now_s, height_m, speed_m_s);
                self.telemetry.print("GSFS", telemetry::APP_LAND_LINE);
            }
            None => {}
        }
    }

    /// One 100 Hz tick of the high-level commander (`crtpCommanderHighLevelGetSetpoint`
    /// then `commanderSetSetpoint` at its priority, as `stabilizerTask` runs them).
    fn run_high_level(&mut self, now_s: f64) {
        if !self.supervisor.can_fly() {
            // `crtpCommanderBlock(!supervisorCanFly())` stops a flying planner.
            self.planner.stop();
            return;
        }
        if self.planner.state() == PlannerState::Idle {
            self.planner.tell_state(self.start_state());
        }
        let setpoint = self.planner.setpoint(now_s);
        self.state.planner = self.planner.state();
        if self.state.commander_priority <= PRIORITY_HIGH_LEVEL {
            self.state.commander_priority = PRIORITY_HIGH_LEVEL;
            self.high_level = setpoint;
            if setpoint.is_none() {
                // The idle planner's null setpoint: motors off.
                self.command = Command::NULL;
            }
            self.command_time_s = Some(now_s);
        }
    }

    /// `controllerPid` (attitude + rate loops) and `powerDistributionLegacy` + cap.
    fn pid_controller(&mut self, cmd: &Command, body: &BodyState, dt: f64) -> [u16; 4] {
        let (roll, pitch_rh, yaw) = body.attitude.euler_angles();
        // Estimator attitude in the firmware's convention: degrees, pitch nose-up positive.
        let att = [roll.to_degrees(), -pitch_rh.to_degrees(), yaw.to_degrees()];
        let w = body.body_rates_rad_s;
        let gyro = [w.x.to_degrees(), -w.y.to_degrees(), w.z.to_degrees()];

        if self.previous_modes.is_none_or(|p| !p.same_modes(cmd)) {
            self.reinitialize(&att);
        }
        self.previous_modes = Some(*cmd);

        match cmd.yaw {
            AxisMode::Velocity(rate) => {
                self.yaw_desired_deg = cap_angle(self.yaw_desired_deg + rate * dt);
            }
            AxisMode::Abs(angle) => self.yaw_desired_deg = cap_angle(angle),
        }
        let abs = |m: AxisMode| match m {
            AxisMode::Abs(a) => a,
            AxisMode::Velocity(_) => 0.0,
        };
        let desired_att = [abs(cmd.roll), abs(cmd.pitch), self.yaw_desired_deg];
        let mut rate_desired = [0.0; 3];
        for axis in 0..3 {
            rate_desired[axis] =
                self.attitude_pid[axis].update(desired_att[axis], att[axis], dt, axis == 2);
        }
        if let AxisMode::Velocity(r) = cmd.roll {
            rate_desired[0] = r;
        }
        if let AxisMode::Velocity(r) = cmd.pitch {
            rate_desired[1] = r;
        }
        let mut out = [0.0; 3];
        for axis in 0..3 {
            out[axis] =
                saturate_i16(self.rate_pid[axis].update(rate_desired[axis], gyro[axis], dt, false));
        }
        // `control->yaw = -control->yaw` (`controller_pid.c`).
        let (c_roll, c_pitch, c_yaw) = (out[0], out[1], -out[2]);

        if cmd.thrust == 0.0 {
            self.reinitialize(&att);
            self.yaw_desired_deg = att[2];
            return [0; 4];
        }
        power_distribution(cmd.thrust, c_roll, c_pitch, c_yaw)
    }

    /// `controllerPidReinitialize`: reset the PIDs to the current attitude.
    fn reinitialize(&mut self, att: &[f64; 3]) {
        for ((attitude, rate), actual) in self
            .attitude_pid
            .iter_mut()
            .zip(self.rate_pid.iter_mut())
            .zip(att)
        {
            attitude.reset(*actual);
            rate.reset(0.0);
        }
    }
}

/// `powerDistributionLegacy` then `powerDistributionCap` (idle thrust 0 with auto-arming).
fn power_distribution(thrust: f64, roll: f64, pitch: f64, yaw: f64) -> [u16; 4] {
    // `int16_t r = control->roll / 2.0f` truncates toward zero.
    let r = (roll / 2.0).trunc();
    let p = (pitch / 2.0).trunc();
    let t = thrust.trunc();
    let uncapped = [
        t - r + p + yaw,
        t - r - p - yaw,
        t + r - p + yaw,
        t + r + p - yaw,
    ];
    let max_allowed = f64::from(u16::MAX);
    let highest = uncapped.iter().copied().fold(0.0, f64::max);
    let reduction = (highest - max_allowed).max(0.0);
    uncapped.map(|m| (m - reduction).clamp(0.0, max_allowed) as u16)
}

/// `saturateSignedInt16` of `attitude_pid_controller.c` (truncation toward zero).
fn saturate_i16(x: f64) -> f64 {
    let max = f64::from(i16::MAX);
    if x.is_nan() {
        0.0
    } else {
        x.clamp(-max, max).trunc()
    }
}

/// Wraps an angle to (−180, 180] degrees (`controller_pid.c`, `capAngle`). Beyond one
/// turn the exact remainder comes first, so a huge or infinite angle (a hostile yaw rate
/// integrated) cannot loop forever (found by fuzzing; tests/regressions_fuzz.rs); an
/// infinite one gives NaN.
fn cap_angle(mut a: f64) -> f64 {
    if a.abs() > 540.0 {
        a %= 360.0;
    }
    while a > 180.0 {
        a -= 360.0;
    }
    while a < -180.0 {
        a += 360.0;
    }
    a
}

/// A CRC32 over the TOC names (the real firmware hashes its TOC; any stable value serves
/// the ground station's cache check).
fn toc_crc(params: &[Param]) -> u32 {
    let mut crc: u32 = 0xFFFF_FFFF;
    for b in params
        .iter()
        .flat_map(|p| p.group.bytes().chain(p.name.bytes()).chain([p.type_byte]))
    {
        crc ^= u32::from(b);
        for _ in 0..8 {
            let mask = (crc & 1).wrapping_neg();
            crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
        }
    }
    !crc
}

/// The link service (`crtpservice.c`, port 15): channel 0 echoes the packet, channel 1
/// ("source") answers 30 bytes that start with "Bitcraze Crazyflie" and are zero after
/// it, the answer a standard client (cflib's `platformservice.py`) waits for before it
/// asks anything else; channel 2 ("sink") and the rest are dropped.
fn link_service(p: &Packet) -> Vec<Vec<u8>> {
    const SOURCE_MAGIC: &[u8] = b"Bitcraze Crazyflie";
    let reply = match p.channel() {
        LINK_CHANNEL_ECHO => Packet::new(p.port(), p.channel(), p.payload().to_vec()),
        LINK_CHANNEL_SOURCE => {
            let mut data = vec![0u8; crtp::CRTP_MAX_DATA_SIZE];
            data[..SOURCE_MAGIC.len()].copy_from_slice(SOURCE_MAGIC);
            Packet::new(p.port(), p.channel(), data)
        }
        _ => return Vec::new(),
    };
    reply.map(|r| vec![r.to_bytes()]).unwrap_or_default()
}

/// Link-service channels (`crtpservice.c`, `LinkNbr`).
const LINK_CHANNEL_ECHO: u8 = 0;
const LINK_CHANNEL_SOURCE: u8 = 1;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn power_distribution_maps_roll_pitch_yaw_to_the_x_layout() {
        let [m1, m2, m3, m4] = power_distribution(30000.0, 2000.0, 0.0, 0.0);
        // Positive roll output speeds up the left motors M3, M4.
        assert!(m3 > m1 && m4 > m2 && m1 == m2 && m3 == m4);
        let [m1, m2, m3, m4] = power_distribution(30000.0, 0.0, 0.0, 500.0);
        assert!(m1 > m2 && m3 > m4);
    }

    #[test]
    fn power_distribution_caps_by_lowering_all_motors() {
        let m = power_distribution(65000.0, 4000.0, 0.0, 0.0);
        assert_eq!(m.iter().copied().max(), Some(u16::MAX));
        assert_eq!(m[2] - m[0], 4000);
    }

    #[test]
    fn pid_derivative_acts_on_the_measurement() {
        let mut pid = Pid::new([1.0, 0.0, 1.0, 0.0]);
        pid.reset(0.0);
        // A setpoint jump gives no derivative kick.
        assert_eq!(pid.update(10.0, 0.0, 0.01, false), 10.0);
    }

    #[test]
    fn the_estop_watchdog_runs_only_once_fed_and_locks_a_second_after_the_last_feed() {
        let body = BodyState::at_rest(Vector3::zeros(), 0.0);
        let feed =
            crtp::supervisor_command(crtp::SUPERVISOR_EMERGENCY_STOP_WATCHDOG, &[]).to_bytes();
        let dt = 1.0 / CONTROL_RATE_HZ;
        let run = |fw: &mut Firmware, from: f64, to: f64| {
            let mut t = from;
            while t < to {
                fw.control_step(t, &body, &Vector3::z());
                t += dt;
            }
        };
        let mut fw = Firmware::new();
        run(&mut fw, 0.0, 3.0);
        assert!(!fw.state().locked, "never fed: never armed");
        assert!(fw.receive(3.0, &feed).is_empty(), "no reply");
        run(&mut fw, 3.0, 3.99);
        assert!(!fw.state().locked);
        assert!(fw.receive(3.99, &feed).is_empty());
        run(&mut fw, 3.99, 4.98);
        assert!(!fw.state().locked, "fed again in time");
        run(&mut fw, 4.98, 5.1);
        let st = fw.state();
        assert!(st.locked && !st.emergency_stopped, "{st:?}");
        // Seen at the supervisor's first 25 Hz tick past the timeout.
        let tripped = st.estop_watchdog_tripped_s.expect("tripped");
        let tick = super::super::supervisor::SUPERVISOR_PERIOD_S;
        assert!((4.99..4.99 + tick + dt).contains(&tripped), "{tripped}");
        // Latched: a late notification does not unlock it.
        fw.receive(5.1, &feed);
        run(&mut fw, 5.1, 5.2);
        assert!(fw.state().locked);
        // The supervisor said so on the console, as the firmware prints it.
        let console: String = fw
            .telemetry_step(5.2, 4.0)
            .iter()
            .filter(|p| p[0] >> 4 == crtp::PORT_CONSOLE)
            .map(|p| String::from_utf8_lossy(&p[1..]).into_owned())
            .collect();
        assert!(
            console.contains("SUP: free falling!\nSUP: Locked, reboot required\n"),
            "{console}"
        );
    }

    #[test]
    fn a_packed_pose_is_taken_by_the_drone_whose_address_ends_in_its_id() {
        let pose = |x: f32| crtp::ExtPose {
            pos_in_world_m: [x, 0.5, 1.0],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        };
        let items = [
            crtp::PackedPoseItem::new(0x03, &pose(-1.0)).expect("in range"),
            crtp::PackedPoseItem::new(0x07, &pose(2.0)).expect("in range"),
        ];
        let packet = crtp::ext_pose_packed(&items)[0].to_bytes();
        let mut fw = Firmware::new().with_radio_address(0xE7_E7E7_E707);
        assert!(fw.receive(1.0, &packet).is_empty());
        let (at, got) = fw.state().ext_pose.expect("its own item");
        assert_eq!(at, 1.0);
        assert_eq!(got.pos_in_world_m, [2.0, 0.5, 1.0]);
        assert_eq!(fw.state().peer_poses, 1);
        // The default address (…E7) takes neither.
        let mut other = Firmware::new();
        other.receive(1.0, &packet);
        assert!(other.state().ext_pose.is_none());
        assert_eq!(other.state().peer_poses, 2);
    }

    #[test]
    fn tumble_check_fires_after_a_second_tilted_or_a_tenth_upside_down() {
        let tilted = Vector3::new(0.0, 0.9, 0.4);
        let mut fw = Firmware::new();
        let dt = 1.0 / CONTROL_RATE_HZ;
        let steps = |fw: &mut Firmware, acc: &Vector3<f64>, from: f64, to: f64| {
            let mut t = from;
            let mut fired = false;
            while t < to {
                fired |= fw.tumble_check(t, acc);
                t += dt;
            }
            fired
        };
        assert!(!steps(&mut fw, &tilted, 0.0, 0.9));
        // Back upright resets the clock.
        assert!(!steps(&mut fw, &Vector3::z(), 0.9, 1.0));
        assert!(!steps(&mut fw, &tilted, 1.0, 1.9));
        assert!(steps(&mut fw, &tilted, 1.9, 2.2));
        let mut fw = Firmware::new();
        assert!(!steps(&mut fw, &-Vector3::z(), 0.0, 0.09));
        assert!(steps(&mut fw, &-Vector3::z(), 0.09, 0.2));
        // Free fall never counts as tumbling.
        let mut fw = Firmware::new();
        assert!(!steps(&mut fw, &Vector3::new(0.0, 0.0, 0.05), 0.0, 3.0));
    }

    #[test]
    fn answers_the_param_toc_and_writes_by_id() {
        let mut fw = Firmware::new();
        let info = ParamToc::GetInfo.encode().expect("fits").to_bytes();
        let reply = fw.receive(0.0, &info);
        let table = default_params(true).len();
        assert!(matches!(
            Packet::decode(&reply[0]),
            Ok(Decoded::ParamToc(ParamToc::Info { count, .. })) if usize::from(count) == table
        ));
        let get = ParamToc::GetItem { id: 1 }
            .encode()
            .expect("fits")
            .to_bytes();
        let reply = fw.receive(0.0, &get);
        match Packet::decode(&reply[0]) {
            Ok(Decoded::ParamToc(ParamToc::Item { group, name, .. })) => {
                assert_eq!(
                    (group.as_str(), name.as_str()),
                    ("flightmode", "stabModePitch")
                );
            }
            other => panic!("unexpected {other:?}"),
        }
        let write = crtp::param_write(1, crtp::ParamValue::U8(0)).to_bytes();
        assert_eq!(fw.receive(0.0, &write), vec![write.clone()]);
        assert_eq!(fw.param_u8(P_STAB_PITCH), 0);
        let bad = crtp::param_write(99, crtp::ParamValue::U8(0)).to_bytes();
        assert_eq!(fw.receive(0.0, &bad)[0][3], PARAM_NOT_FOUND);
    }

    #[test]
    fn the_link_service_answers_a_standard_clients_source_request_and_echoes() {
        let mut fw = Firmware::with_options(CRTP_PROTOCOL_VERSION, true, false);
        // cflib sets the two link bits of the header: port 15, channel 1 is 0xFD.
        let reply = fw.receive(0.0, &[0xFD, 0x00]);
        assert_eq!(reply.len(), 1, "{reply:?}");
        let r = &reply[0];
        assert_eq!((r[0] >> 4, r[0] & 0x03), (0x0F, 1));
        assert_eq!(r.len(), 31);
        assert_eq!(&r[1..19], b"Bitcraze Crazyflie");
        assert!(r[19..].iter().all(|&b| b == 0));
        let echo = fw.receive(0.0, &[0xF0, 1, 2, 3]);
        assert_eq!(echo, vec![vec![0xF0, 1, 2, 3]]);
        assert!(
            fw.receive(0.0, &[0xF2, 9]).is_empty(),
            "the sink answers nothing"
        );
    }

    #[test]
    fn a_parameter_read_answers_its_value_and_an_unknown_id_enoent() {
        let mut fw = Firmware::with_options(CRTP_PROTOCOL_VERSION, true, false);
        let value = fw.params[0].value.clone();
        let reply = fw.receive(0.0, &[0x21, 0, 0]);
        assert_eq!(reply[0][..4], [0x21, 0, 0, 0]);
        assert_eq!(reply[0][4..], value[..]);
        let unknown = fw.receive(0.0, &[0x21, 0xFF, 0x7F]);
        assert_eq!(unknown, vec![vec![0x21, 0xFF, 0x7F, PARAM_NOT_FOUND]]);
    }
}
