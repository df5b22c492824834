//! Software-in-the-loop simulator: stands in for the outside world (the Crazyflie, its
//! radio and the Vicon system) so that the ground station's own logic runs unchanged.
//!
//! It takes in the exact CRTP bytes the ground station sends ([`Sitl::send_crtp`]) and hands
//! on mocap frames ([`Sitl::poll_mocap`]) and drone → ground packets
//! ([`Sitl::poll_crtp`]). Inside: a radio emulation ([`RadioFaults`]) in both directions, a
//! firmware emulation (commander, supervisor watchdog, 500 Hz PID rate loop, power
//! distribution; [`FirmwareState`]; the log, memory and console ports a connecting
//! crazyflie-lib asks for in `telemetry`), a 6-DoF rigid body with motor lag integrated by RK4 at
//! 1 kHz ([`QuadParams`], [`BodyState`]) and a mocap emulation at 120 Hz
//! ([`MocapFaults`], [`MocapFrame`]). Time is simulated and advanced only by
//! [`Sitl::advance_to`]; every random draw comes from ChaCha streams of one seed, so a run
//! is reproducible bit for bit. [`serve`] runs a `Sitl` in paced real time behind UDP
//! (CRTP datagrams, and with an air socket Crazyradio transactions through
//! [`Sitl::air_transact`]).

pub mod app;
mod channel;
mod estimator;
mod firmware;
pub mod hlc;
pub mod link;
mod mocap;
pub mod native;
mod pid;
mod position;
mod quad;
mod radio;
pub mod serve;
pub mod supervisor;
mod telemetry;

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use channel::TimeWindow;
pub use firmware::{
    FirmwareState, WatchdogLevel, CONTROL_RATE_HZ, CRTP_PROTOCOL_VERSION, WATCHDOG_LEVEL_OUT_S,
    WATCHDOG_SHUTDOWN_S,
};
pub use link::{SitlAir, SitlLink};
pub use mocap::{frame_attitude, MocapFaults, MocapFrame, PoseOffset, WRONG_OBJECT_NAME};
pub use quad::{BodyState, QuadParams, DEFAULT_MOTOR_TIME_CONSTANT_S, GRAVITY_M_S2};
pub use radio::{RadioFaults, RadioModel, HARDWARE_RETRIES};

use crate::link::driver::SAFELINK_ENABLE;
use crate::link::session::{Lane, RadioSession, SessionError, NULL_PACKET};
pub use serve::{serve, serve_socket};

/// Physics step rate, Hz (fixed step).
pub const PHYSICS_RATE_HZ: f64 = 1000.0;
/// Physics steps per firmware control step (1 kHz / 500 Hz).
const STEPS_PER_CONTROL: u64 = 2;

/// Random stream ids (one per fault source).
const STREAM_UPLINK: u64 = 1;
const STREAM_DOWNLINK: u64 = 2;
const STREAM_MOCAP: u64 = 3;
const STREAM_AIR: u64 = 4;
const STREAM_BROADCAST: u64 = 5;

/// A setpoint older than this when the drone acts on it counts as stale, s: two
/// control periods at 100 Hz.
pub const STALE_SETPOINT_S: f64 = 0.02;

/// What the Crazyradio link delivered to the drone, as the drone saw it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RadioReport {
    /// Setpoints the drone acted on.
    pub setpoints: u64,
    /// Of those, how many were older than [`STALE_SETPOINT_S`] when it did.
    pub stale_setpoints: u64,
    /// The oldest setpoint it acted on: age at arrival, s.
    pub max_setpoint_age_s: f64,
    /// Packets dropped as safelink duplicates.
    pub duplicates_dropped: u64,
    /// Connections opened (the first and every reconnect).
    pub connections: u64,
}

/// What can go wrong in the simulator.
#[derive(Debug, Error)]
pub enum SimError {
    /// A configuration value out of range; names the key.
    #[error("invalid simulator config value `{0}`")]
    Config(String),
    /// A socket error in the UDP server.
    #[error("simulator I/O: {0}")]
    Io(#[from] std::io::Error),
}

/// A force step on the body (wind gust) in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gust {
    /// Start, s of simulated time.
    pub start_s: f64,
    /// Duration, s.
    pub duration_s: f64,
    /// Force, N, world frame.
    pub force_n: [f64; 3],
}

impl Gust {
    fn force_at(&self, t_s: f64) -> Vector3<f64> {
        if t_s >= self.start_s && t_s < self.start_s + self.duration_s {
            Vector3::from(self.force_n)
        } else {
            Vector3::zeros()
        }
    }
}

/// Everything a simulation run is made of.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// The quadrotor. Default: [`QuadParams::default`] (Crazyflie 2.x).
    pub quad: QuadParams,
    /// Mocap faults. Default: [`MocapFaults::default`] (120 Hz, 0.5 mm noise, 5 ms).
    pub mocap: MocapFaults,
    /// Radio faults, both directions. Default: [`RadioFaults::default`] (2 ms, no loss).
    pub radio: RadioFaults,
    /// Seed of every random stream. Default 0.
    pub seed: u64,
    /// Start position, m. z = 0: on the floor, motors off; z > 0: in the air with the
    /// motors at hover thrust. Default (0, 0, 0).
    pub initial_position_m: [f64; 3],
    /// Start heading, rad. Default 0.
    pub initial_yaw_rad: f64,
    /// Name of the tracked object. Default "cf1".
    pub object_name: String,
    /// Optional wind gust. Default none.
    pub wind: Option<Gust>,
    /// CRTP protocol version the firmware reports. Default
    /// [`firmware::CRTP_PROTOCOL_VERSION`] (12, release 2026.08); 10 stands for a
    /// 2025.12 firmware.
    pub protocol_version: i32,
    /// Whether the firmware carries the link-loss failsafe app of
    /// `firmware-config/app_failsafe` ([`app`]). Default true (the firmware this project
    /// ships); false stands for a stock firmware, whose only answer to a silent ground
    /// station is the supervisor's watchdog.
    pub onboard_app: bool,
    /// Whether the platform needs an arming request (supervisor port 9) before its
    /// motors run, as a CF2.1 Brushless or a Bolt does. Default false (a CF2 arms itself).
    pub requires_arming: bool,
    /// The Crazyflie's radio address; its low byte is the id it takes from packed
    /// external poses (`locSrvInit`: `my_id = address & 0xFF`). Default 0xE7E7E7E7E7,
    /// the firmware's (`config.h`, `RADIO_ADDRESS`).
    pub radio_address: u64,
}

/// The firmware's default radio address (`config.h`, `RADIO_ADDRESS`).
pub const DEFAULT_RADIO_ADDRESS: u64 = 0xE7_E7E7_E7E7;

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            quad: QuadParams::default(),
            mocap: MocapFaults::default(),
            radio: RadioFaults::default(),
            seed: 0,
            initial_position_m: [0.0; 3],
            initial_yaw_rad: 0.0,
            object_name: "cf1".to_owned(),
            wind: None,
            protocol_version: firmware::CRTP_PROTOCOL_VERSION,
            onboard_app: true,
            requires_arming: false,
            radio_address: DEFAULT_RADIO_ADDRESS,
        }
    }
}

impl SimConfig {
    /// No noise, latency or loss anywhere: for tests of logic rather than robustness.
    pub fn ideal() -> Self {
        Self {
            mocap: MocapFaults::ideal(),
            radio: RadioFaults::ideal(),
            ..Self::default()
        }
    }

    /// Checks every value, naming the first bad key.
    pub fn validate(&self) -> Result<(), SimError> {
        self.quad.validate()?;
        self.mocap.validate()?;
        self.radio.validate()?;
        if !self.initial_position_m.iter().all(|v| v.is_finite())
            || self.initial_position_m[2] < 0.0
        {
            return Err(SimError::Config("initial_position_m".into()));
        }
        if !self.initial_yaw_rad.is_finite() {
            return Err(SimError::Config("initial_yaw_rad".into()));
        }
        if self.object_name.is_empty() || self.object_name.len() >= crate::mocap::vicon::NAME_LEN {
            return Err(SimError::Config("object_name".into()));
        }
        if let Some(g) = &self.wind {
            let ok = g.start_s.is_finite()
                && g.duration_s.is_finite()
                && g.duration_s >= 0.0
                && g.force_n.iter().all(|f| f.is_finite());
            if !ok {
                return Err(SimError::Config("wind".into()));
            }
        }
        Ok(())
    }
}

/// A ChaCha8 stream `stream` of `seed`.
pub(crate) fn rng_stream(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// The simulated world: one Crazyflie, its radio and the mocap.
#[derive(Debug, Clone)]
pub struct Sitl {
    cfg: SimConfig,
    steps: u64,
    body: quad::QuadBody,
    motor_cmd_n: [f64; 4],
    /// Accelerometer reading of the last physics step (specific force, body frame), g.
    accel_g: Vector3<f64>,
    battery: quad::Battery,
    firmware: firmware::Firmware,
    uplink: radio::RadioChannel,
    downlink: radio::RadioChannel,
    air: radio::CrazyradioAir,
    broadcast_air: radio::BroadcastAir,
    session: Option<RadioSession>,
    /// Drone packets that came back in acks, not yet polled.
    radio_rx: Vec<Vec<u8>>,
    radio_report: RadioReport,
    /// The last ack of any Crazyradio connection, s.
    radio_last_ack_s: Option<f64>,
    /// The nRF's safelink down bit for the next new ack payload ([`Sitl::air_transact`]).
    safelink_down: bool,
    /// Whether the ground's newest packet came over the Crazyradio air (the firmware's
    /// unsolicited packets, log data and console, go back the same way).
    ground_on_air: bool,
    mocap: mocap::MocapEmulator,
}

impl Sitl {
    /// A new world at time 0 with the drone at rest at the configured start. The config
    /// is expected to be valid ([`SimConfig::validate`]); out-of-range values give
    /// meaningless but not panicking physics.
    pub fn new(cfg: SimConfig) -> Self {
        let state = BodyState::at_rest(Vector3::from(cfg.initial_position_m), cfg.initial_yaw_rad);
        Self {
            steps: 0,
            body: quad::QuadBody::new(cfg.quad.clone(), state),
            motor_cmd_n: [0.0; 4],
            accel_g: Vector3::z(),
            battery: quad::Battery::new(&cfg.quad),
            firmware: {
                let fw = firmware::Firmware::with_options(
                    cfg.protocol_version,
                    cfg.onboard_app,
                    cfg.requires_arming,
                )
                .with_radio_address(cfg.radio_address);
                if cfg.initial_position_m[2] > 0.0 {
                    fw.airborne()
                } else {
                    fw
                }
            },
            uplink: radio::RadioChannel::new(cfg.radio.clone(), cfg.seed, STREAM_UPLINK),
            downlink: radio::RadioChannel::new(cfg.radio.clone(), cfg.seed, STREAM_DOWNLINK),
            air: radio::CrazyradioAir::new(cfg.radio.clone(), cfg.seed, STREAM_AIR),
            broadcast_air: radio::BroadcastAir::new(cfg.radio.clone(), cfg.seed, STREAM_BROADCAST),
            session: None,
            radio_rx: Vec::new(),
            radio_report: RadioReport::default(),
            radio_last_ack_s: None,
            safelink_down: false,
            ground_on_air: false,
            mocap: mocap::MocapEmulator::new(
                cfg.mocap.clone(),
                cfg.object_name.clone(),
                cfg.seed,
                STREAM_MOCAP,
            ),
            cfg,
        }
    }

    /// The configuration this world was built from.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.steps as f64 / PHYSICS_RATE_HZ
    }

    /// Sends one CRTP packet (header + payload) from the ground at the current time as a
    /// datagram transport would (the UDP server, the independent-drop fault): through the
    /// uplink's independent loss and delay, no ack, no retry.
    pub fn send_crtp(&mut self, packet: &[u8]) {
        let now = self.time_s();
        self.uplink.send(now, packet.to_vec());
    }

    /// Puts one CRTP packet (header + payload) on the radio's broadcast address now, as a
    /// Crazyradio with acks off does for a swarm's packed poses and emergency stop:
    /// one try, no ack ([`radio::BroadcastAir`]), the firmware acting on it at once when
    /// it arrives (its replies, which no ack could carry, are dropped). Under the
    /// independent-drop fault it takes the uplink's loss and delay as any datagram does.
    /// [`Sitl::broadcasts`] counts what arrived.
    pub fn broadcast_crtp(&mut self, packet: &[u8]) {
        let now = self.time_s();
        if self.cfg.radio.model == radio::RadioModel::IndependentDrop {
            self.uplink.send(now, packet.to_vec());
        } else if self.broadcast_air.arrives(now) {
            let _no_ack_to_carry_them = self.firmware.receive(now, packet);
        }
    }

    /// Broadcasts that reached this drone and that the air lost
    /// ([`Sitl::broadcast_crtp`], Crazyradio model).
    pub fn broadcasts(&self) -> (u64, u64) {
        (self.broadcast_air.received, self.broadcast_air.lost)
    }

    /// Opens a Crazyradio connection now, dropping any earlier one: from here on the
    /// simulator runs one radio transaction a physics step ([`RadioSession`]).
    pub fn connect_radio(&mut self, timeout_s: f64) {
        self.session = Some(RadioSession::open(self.time_s(), timeout_s));
        self.radio_report.connections += 1;
    }

    /// Hands a packet to the Crazyradio connection (latest-only per lane). Errors when
    /// the connection is dead, or none was opened.
    pub fn radio_queue(&mut self, packet: &[u8]) -> Result<(), SessionError> {
        let now = self.time_s();
        match self.session.as_mut() {
            Some(session) => session.queue(now, packet.to_vec()),
            None => Err(SessionError::Dead { timeout_ms: 0 }),
        }
    }

    /// Whether a Crazyradio connection was opened and has died (no ack for its timeout).
    pub fn radio_connection_dead(&mut self) -> bool {
        let now = self.time_s();
        self.session.as_mut().is_some_and(|s| !s.alive(now))
    }

    /// Drone packets that came back in the Crazyradio connection's acks.
    pub fn poll_radio(&mut self) -> Vec<Vec<u8>> {
        std::mem::take(&mut self.radio_rx)
    }

    /// The Crazyradio connection, if one was opened.
    pub fn radio_session(&self) -> Option<&RadioSession> {
        self.session.as_ref()
    }

    /// The last ack any Crazyradio connection got, s.
    pub fn radio_last_ack_s(&self) -> Option<f64> {
        self.radio_last_ack_s
    }

    /// What the Crazyradio link delivered, as the drone saw it.
    pub fn radio_report(&self) -> RadioReport {
        self.radio_report
    }

    /// One Crazyradio transaction at `t` (see [`radio::CrazyradioAir`]).
    fn radio_transaction(&mut self, t: f64) {
        let Some(session) = self.session.as_mut() else {
            return;
        };
        let Some(bytes) = session.transmission(t) else {
            return;
        };
        let queued_s = session.in_flight_queued_s();
        let payload = self.exchange(t, &bytes, queued_s);
        if let Some(packet) = self.session.as_mut().and_then(|s| s.complete(t, payload)) {
            self.radio_rx.push(packet);
        }
    }

    /// One Crazyradio transaction of `bytes` now, put on the air by a ground-side driver
    /// that runs its own session and safelink ([`crate::link::driver`]): the nRF echoes
    /// the safelink command, and marks each new ack payload with its down bit. Returns
    /// the ack's payload, `None` when no ack came.
    pub fn air_transact(&mut self, bytes: &[u8]) -> Option<Vec<u8>> {
        let t = self.time_s();
        if bytes == SAFELINK_ENABLE {
            let outcome = self.air.transact(t);
            if outcome.delivered {
                // A connection that turns safelink on starts its down bit over, so the
                // first payload of a second connection is not taken for a repeat of the
                // last one of the first.
                self.safelink_down = false;
            }
            return outcome.acked.then(|| bytes.to_vec());
        }
        let mut payload = self.exchange(t, bytes, None)?;
        if let Some(h) = payload.first_mut() {
            *h = (*h & 0xF3) | (u8::from(self.safelink_down) << 2);
            self.safelink_down = !self.safelink_down;
        }
        Some(payload)
    }

    /// The air and the drone for one transaction of `bytes` at `t` (`queued_s`: when the
    /// ground handed a setpoint over, for the staleness count); the ack's payload.
    fn exchange(&mut self, t: f64, bytes: &[u8], queued_s: Option<f64>) -> Option<Vec<u8>> {
        let outcome = self.air.transact(t);
        // The ack's payload was loaded before this packet arrived.
        let payload = outcome.acked.then(|| self.air.ack_payload());
        if outcome.acked {
            self.radio_last_ack_s = Some(t);
        }
        let duplicate = outcome.delivered && !self.air.accepts(outcome);
        if duplicate {
            self.radio_report.duplicates_dropped += 1;
        } else if outcome.delivered && bytes[..] != NULL_PACKET {
            if let (Lane::Setpoint, Some(q)) = (Lane::of(bytes), queued_s) {
                let age = t - q;
                let r = &mut self.radio_report;
                r.setpoints += 1;
                if age > STALE_SETPOINT_S {
                    r.stale_setpoints += 1;
                }
                r.max_setpoint_age_s = r.max_setpoint_age_s.max(age);
            }
            self.ground_on_air = true;
            for reply in self.firmware.receive(t, bytes) {
                self.air.to_ground.push_back(reply);
            }
        }
        payload
    }

    /// Steps radio, firmware, physics and mocap up to `t_s` (to the last whole physics
    /// step not after it). Times in the past do nothing.
    pub fn advance_to(&mut self, t_s: f64) {
        if !t_s.is_finite() {
            return;
        }
        let target = (t_s * PHYSICS_RATE_HZ + 1e-6).floor().max(0.0) as u64;
        while self.steps < target {
            self.step_once();
        }
    }

    fn step_once(&mut self) {
        let t = self.time_s();
        self.radio_transaction(t);
        for packet in self.uplink.receive(t) {
            self.ground_on_air = false;
            for reply in self.firmware.receive(t, &packet) {
                self.downlink.send(t, reply);
            }
        }
        if self.steps.is_multiple_of(STEPS_PER_CONTROL) {
            let pwm = self
                .firmware
                .control_step(t, &self.body.state, &self.accel_g);
            let per_unit = self.cfg.quad.max_motor_thrust_n / f64::from(u16::MAX);
            self.motor_cmd_n = pwm.map(|m| f64::from(m) * per_unit);
            let battery_v = self.battery.voltage_v();
            for packet in self.firmware.telemetry_step(t, battery_v) {
                if self.ground_on_air {
                    self.air.to_ground.push_back(packet);
                } else {
                    self.downlink.send(t, packet);
                }
            }
        }
        if self.body.crashed {
            // A crashed Crazyflie's supervisor detects the tumble and stops the motors.
            self.motor_cmd_n = [0.0; 4];
        }
        let wind = self.cfg.wind.map_or_else(Vector3::zeros, |g| g.force_at(t));
        let dt = 1.0 / PHYSICS_RATE_HZ;
        let v0 = self.body.state.velocity_m_s;
        self.body.step(dt, &self.motor_cmd_n, &wind);
        // The accelerometer: specific force in the body frame, in g.
        let a_world = (self.body.state.velocity_m_s - v0) / dt;
        self.accel_g = self
            .body
            .state
            .attitude
            .inverse_transform_vector(&(a_world + Vector3::new(0.0, 0.0, GRAVITY_M_S2)))
            / GRAVITY_M_S2;
        self.battery
            .step(&self.cfg.quad, dt, self.body.total_thrust_n());
        self.steps += 1;
        let t1 = self.time_s();
        while self.mocap.next_due_s() <= t1 + 1e-9 {
            self.mocap.sample(t1, &self.body.state);
        }
    }

    /// Mocap frames whose delivery time (validity + latency) has passed, in delivery order.
    pub fn poll_mocap(&mut self) -> Vec<MocapFrame> {
        let now = self.time_s();
        self.mocap.poll(now)
    }

    /// Drone → ground packets that have arrived (parameter replies).
    pub fn poll_crtp(&mut self) -> Vec<Vec<u8>> {
        let now = self.time_s();
        self.downlink.receive(now)
    }

    /// The true body state.
    pub fn truth(&self) -> &BodyState {
        &self.body.state
    }

    /// Current thrust of motors M1..M4, N.
    pub fn motor_thrusts_n(&self) -> [f64; 4] {
        self.body.motor_n
    }

    /// The emulated firmware's state.
    pub fn firmware(&self) -> &FirmwareState {
        self.firmware.state()
    }

    /// Whether the body hit the floor too fast or tipped over.
    pub fn crashed(&self) -> bool {
        self.body.crashed
    }

    /// Battery voltage under load, V.
    pub fn battery_v(&self) -> f64 {
        self.battery.voltage_v()
    }

    /// Packets lost so far by the radio emulation (uplink, downlink).
    pub fn packets_lost(&self) -> (u64, u64) {
        (self.uplink.lost, self.downlink.lost)
    }
}
