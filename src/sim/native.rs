//! The real Crazyflie firmware as the SITL's brain: our rigid body becomes the physics
//! server of a natively built firmware process (`groundstation sitl --firmware CF2`).
//!
//! The firmware is bitcraze/crazyflie-firmware built for the host with the port CrazySim
//! (gtfactslab) runs it with: FreeRTOS's POSIX port and a UDP "socket link" in place of
//! the radio (its `socketlink.c`, `sensors_sitl.c`, `power_distribution_sitl.c`; the
//! build command is `firmware-config/sitl/build.sh`). What crosses that socket, and what
//! this module does with it:
//! - the firmware sends one byte `0xF3` to the server until `0xF3` comes back
//!   ([`HANDSHAKE`]); from then on every datagram is one raw CRTP packet, both ways;
//! - every millisecond the server steps the body once and sends an IMU sample on the
//!   simulator port, channel 0 ([`encode_imu`]): the specific force and the body rates,
//!   with the noise and the bias of [`ImuModel`], quantised to the firmware's LSBs; each
//!   sample releases one 1 kHz stabilizer step, so the firmware's control runs in
//!   lock-step with the physics (its FreeRTOS clock, which times its watchdogs and apps,
//!   is the host's wall clock: the server runs in real time);
//! - the firmware answers with its four motor PWM values on the same port
//!   ([`decode_motors`]), which [`motor_thrust_n`] turns into rotor thrust;
//! - every other packet is the ground station's business: the server relays the ground's
//!   CRTP datagrams (on the `--crtp` socket, as [`super::serve`] answers them) to the
//!   firmware and the firmware's replies back, and answers the null packet `0xFF` itself,
//!   as the Crazyradio's link layer does for a real drone.
//!
//! The simulator port is 0x0A on the port provided with this project (0x09 is the
//! supervisor's on 2a18fc2) and 0x09 on CrazySim's own fork ([`NativeOptions::sim_port`]).
//! The socket carries IMU, barometer and magnetometer only; the port builds no power
//! module (`pm_stm32f4.c` is not in its CMake sources), so the firmware has no battery
//! reading at all: no `pm` log group, and its battery compensation is compiled out.
//!
//! [`Physics`] is the synchronous part (body, motors, IMU, mocap; every random draw from
//! ChaCha streams of one seed); [`run`] is the loop on a thread of its own that paces it
//! and moves the datagrams.

use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::mocap::MocapEmulator;
use super::quad::QuadBody;
use super::{rng_stream, BodyState, MocapFrame, SimConfig, GRAVITY_M_S2, PHYSICS_RATE_HZ};
use crate::link::crtp::NULL_PACKET_HEADER;

/// The byte the firmware's socket link sends until the server sends it back
/// (`socketlink.c`, `socketlinkInit`).
pub const HANDSHAKE: u8 = 0xF3;
/// The simulator port of the port provided with this project.
pub const DEFAULT_SIM_PORT: u8 = 0x0A;
/// The simulator port of CrazySim's own firmware fork (branch `sitl-release`).
pub const CRAZYSIM_SIM_PORT: u8 = 0x09;
/// Accelerometer LSB, g (`sensors_sitl.c`, `SENSORS_G_PER_LSB_CFG`: ±16 g in 16 bits).
pub const ACC_G_PER_LSB: f64 = 32.0 / 65536.0;
/// Gyro LSB, °/s (`sensors_sitl.c`, `SENSORS_DEG_PER_LSB_CFG`: ±2000 °/s in 16 bits).
pub const GYRO_DEG_S_PER_LSB: f64 = 4000.0 / 65536.0;
/// First payload byte of an IMU sample (`sensors_sitl.c`, `SENSOR_GYRO_ACC_SIM`).
const SENSOR_GYRO_ACC: u8 = 0;
/// Per-motor static thrust against the PWM command u = 0…65535, N:
/// F = A·u² + B·u + C (Förster 2015, "System identification of the Crazyflie 2.0 nano
/// quadrocopter", ETH Zürich; the firmware's own force-to-PWM inversion,
/// `power_distribution_sitl.c` `pwmToThrustA/B` = 0.091492681 / 0.067673604 N at
/// u = 65535, is this curve without its constant).
const FORSTER_A: f64 = 2.130295e-11;
const FORSTER_B: f64 = 1.032633e-6;
const FORSTER_C: f64 = 5.484560e-4;
/// How long the server waits for the firmware's first handshake byte.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// Most physics steps the loop runs back to back to catch up after a late wake-up; a
/// longer stall is dropped from simulated time (and counted in [`LoopReport`]).
const MAX_CATCH_UP_STEPS: u64 = 20;
/// Dropped steps between two warnings that the physics fell behind real time.
const STEPS_PER_WARNING: u64 = 1000;
/// Largest datagram read (a CRTP packet is at most 31 bytes).
const MAX_DATAGRAM: usize = 64;
/// Random stream ids of the IMU (the mocap's is the emulation's, so the same seed gives
/// the same mocap noise in both SITLs).
const STREAM_IMU_NOISE: u64 = 11;
const STREAM_IMU_BIAS: u64 = 12;

/// Sensor noise and bias of the simulated IMU (a Bosch BMI088, the Crazyflie 2.1's:
/// datasheet BST-BMI088-DS001, gyro rate noise 0.014 °/s/√Hz, accelerometer noise
/// density 175 µg/√Hz; integrated over the ~500 Hz band of 1 kHz samples).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImuModel {
    /// White noise on each gyro axis per sample, °/s. Default 0.31 (0.014·√500).
    pub gyro_noise_std_deg_s: f64,
    /// White noise on each accelerometer axis per sample, g. Default 0.0039 (175e-6·√500).
    pub accel_noise_std_g: f64,
    /// Constant gyro bias of each axis, drawn once per run, standard deviation, °/s.
    /// Default 0.5 (the firmware measures it while still and subtracts it).
    pub gyro_bias_std_deg_s: f64,
}

impl Default for ImuModel {
    fn default() -> Self {
        Self {
            gyro_noise_std_deg_s: 0.31,
            accel_noise_std_g: 0.0039,
            gyro_bias_std_deg_s: 0.5,
        }
    }
}

impl ImuModel {
    /// No noise and no bias.
    pub fn ideal() -> Self {
        Self {
            gyro_noise_std_deg_s: 0.0,
            accel_noise_std_g: 0.0,
            gyro_bias_std_deg_s: 0.0,
        }
    }
}

/// One IMU sample as the firmware receives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Specific force in the body frame, g.
    pub accel_g: Vector3<f64>,
    /// Body rates, °/s.
    pub gyro_deg_s: Vector3<f64>,
}

/// Static thrust of one motor at PWM command `pwm`, N (Förster's curve; nothing at 0).
pub fn motor_thrust_n(pwm: u16) -> f64 {
    if pwm == 0 {
        return 0.0;
    }
    let u = f64::from(pwm);
    FORSTER_A * u * u + FORSTER_B * u + FORSTER_C
}

/// The CRTP header of `port`, channel 0 (`crtp.h`, `CRTP_HEADER`).
fn header(port: u8) -> u8 {
    (port & 0x0F) << 4
}

/// The IMU datagram: `[header, 0x00, acc i16×3, gyro i16×3]`, little-endian, each value
/// rounded to the firmware's LSB and saturated at the 16-bit range.
pub fn encode_imu(sim_port: u8, sample: &ImuSample) -> [u8; 14] {
    let q = |v: f64, lsb: f64| (v / lsb).round().clamp(-32768.0, 32767.0) as i16;
    let mut out = [0u8; 14];
    out[0] = header(sim_port);
    out[1] = SENSOR_GYRO_ACC;
    for i in 0..3 {
        let a = q(sample.accel_g[i], ACC_G_PER_LSB).to_le_bytes();
        let g = q(sample.gyro_deg_s[i], GYRO_DEG_S_PER_LSB).to_le_bytes();
        out[2 + 2 * i..4 + 2 * i].copy_from_slice(&a);
        out[8 + 2 * i..10 + 2 * i].copy_from_slice(&g);
    }
    out
}

/// What one datagram from the firmware is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FromFirmware {
    /// Motor PWM M1..M4 (`power_distribution_sitl.c`: `[header, m1..m4 u16 LE]`).
    Motors([u16; 4]),
    /// The gyro bias was found (`sensors_sitl.c` answers `[0x01]` once).
    Calibrated,
    /// The handshake byte, repeated.
    Handshake,
    /// Anything else on the simulator port (ignored).
    OtherSim,
    /// A packet for the ground station.
    Ground,
}

/// Sorts a datagram from the firmware.
pub fn classify(sim_port: u8, bytes: &[u8]) -> FromFirmware {
    match bytes {
        [HANDSHAKE] => FromFirmware::Handshake,
        [h, rest @ ..] if h >> 4 == sim_port && h & 0x03 == 0 => match rest {
            [a, b, c, d, e, f, g, h] => FromFirmware::Motors([
                u16::from_le_bytes([*a, *b]),
                u16::from_le_bytes([*c, *d]),
                u16::from_le_bytes([*e, *f]),
                u16::from_le_bytes([*g, *h]),
            ]),
            [1] => FromFirmware::Calibrated,
            _ => FromFirmware::OtherSim,
        },
        _ => FromFirmware::Ground,
    }
}

/// The world without a firmware emulation: the body, its motors, the IMU and the mocap,
/// stepped at [`PHYSICS_RATE_HZ`].
#[derive(Debug, Clone)]
pub struct Physics {
    cfg: SimConfig,
    imu: ImuModel,
    steps: u64,
    body: QuadBody,
    pwm: [u16; 4],
    gyro_bias_deg_s: Vector3<f64>,
    noise: ChaCha8Rng,
    mocap: MocapEmulator,
}

impl Physics {
    /// The drone at rest at the configured start (`cfg` validated by the caller).
    pub fn new(cfg: SimConfig, imu: ImuModel) -> Self {
        let state = BodyState::at_rest(Vector3::from(cfg.initial_position_m), cfg.initial_yaw_rad);
        let mut bias_rng = rng_stream(cfg.seed, STREAM_IMU_BIAS);
        let mut normal = || -> f64 { bias_rng.sample(rand_distr::StandardNormal) };
        let gyro_bias_deg_s = Vector3::new(normal(), normal(), normal()) * imu.gyro_bias_std_deg_s;
        let mut body = QuadBody::new(cfg.quad.clone(), state);
        // The firmware starts with its motors off, wherever the body is.
        body.motor_n = [0.0; 4];
        Self {
            mocap: MocapEmulator::new(
                cfg.mocap.clone(),
                cfg.object_name.clone(),
                cfg.seed,
                super::STREAM_MOCAP,
            ),
            noise: rng_stream(cfg.seed, STREAM_IMU_NOISE),
            imu,
            steps: 0,
            body,
            pwm: [0; 4],
            gyro_bias_deg_s,
            cfg,
        }
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.steps as f64 / PHYSICS_RATE_HZ
    }

    /// The firmware's newest motor command.
    pub fn set_motors(&mut self, pwm: [u16; 4]) {
        self.pwm = pwm;
    }

    /// One physics step under the motor command in force; the IMU sample it ends with.
    pub fn step(&mut self) -> ImuSample {
        let t = self.time_s();
        let mut cmd_n = self.pwm.map(motor_thrust_n);
        if self.body.crashed {
            cmd_n = [0.0; 4];
        }
        let wind = self.cfg.wind.map_or_else(Vector3::zeros, |g| g.force_at(t));
        let dt = 1.0 / PHYSICS_RATE_HZ;
        let v0 = self.body.state.velocity_m_s;
        self.body.step(dt, &cmd_n, &wind);
        let a_world = (self.body.state.velocity_m_s - v0) / dt;
        let specific_g = self
            .body
            .state
            .attitude
            .inverse_transform_vector(&(a_world + Vector3::new(0.0, 0.0, GRAVITY_M_S2)))
            / GRAVITY_M_S2;
        let mut normal = || -> f64 { self.noise.sample(rand_distr::StandardNormal) };
        let acc_noise = Vector3::new(normal(), normal(), normal()) * self.imu.accel_noise_std_g;
        let gyro_noise = Vector3::new(normal(), normal(), normal()) * self.imu.gyro_noise_std_deg_s;
        self.steps += 1;
        let t1 = self.time_s();
        while self.mocap.next_due_s() <= t1 + 1e-9 {
            self.mocap.sample(t1, &self.body.state);
        }
        ImuSample {
            accel_g: specific_g + acc_noise,
            gyro_deg_s: self.body.state.body_rates_rad_s.map(f64::to_degrees)
                + self.gyro_bias_deg_s
                + gyro_noise,
        }
    }

    /// Mocap frames whose delivery time has passed, in delivery order.
    pub fn poll_mocap(&mut self) -> Vec<MocapFrame> {
        let now = self.time_s();
        self.mocap.poll(now)
    }

    /// The true body state.
    pub fn truth(&self) -> &BodyState {
        &self.body.state
    }

    /// Whether the body hit the floor too fast or tipped over.
    pub fn crashed(&self) -> bool {
        self.body.crashed
    }
}

/// Errors of the firmware-in-the-loop server.
#[derive(Debug, Error)]
pub enum NativeError {
    /// The firmware binary could not be started.
    #[error("firmware {path}: cannot start it: {source}")]
    Spawn {
        /// The binary.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The firmware never opened its socket link.
    #[error(
        "firmware {path}: no handshake (0xF3) within {}s: is it a native SITL build (firmware-config/sitl/build.sh)?",
        HANDSHAKE_TIMEOUT.as_secs()
    )]
    NoHandshake {
        /// The binary.
        path: PathBuf,
    },
    /// The firmware never found its gyro bias, however often it was started.
    #[error("firmware {path}: no gyro calibration in {attempts} starts (is the physics loop starved of CPU?)")]
    NoCalibration {
        /// The binary.
        path: PathBuf,
        /// Starts tried.
        attempts: u32,
    },
    /// The firmware process ended while the server ran.
    #[error("firmware process ended ({status})")]
    Exited {
        /// Its exit status.
        status: std::process::ExitStatus,
    },
    /// A socket error.
    #[error("firmware-in-the-loop I/O: {0}")]
    Io(#[from] std::io::Error),
    /// A configuration value out of range.
    #[error(transparent)]
    Config(#[from] super::SimError),
}

/// How the firmware process is run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NativeOptions {
    /// The native firmware binary (`cf2` of a SITL build).
    pub binary: PathBuf,
    /// The firmware's simulator CRTP port: [`DEFAULT_SIM_PORT`] or [`CRAZYSIM_SIM_PORT`].
    pub sim_port: u8,
    /// Where the firmware's own standard output and error go (its console text also
    /// reaches the ground over CRTP); `None` discards them.
    pub console: Option<PathBuf>,
    /// Ask for a real-time priority (`SCHED_FIFO`) for the physics loop, and a raised
    /// one (nice −10) for the firmware process, where the OS grants them.
    pub realtime: bool,
}

impl NativeOptions {
    /// The firmware at `binary`, the default simulator port, console discarded, real-time
    /// priority asked for.
    pub fn new(binary: impl Into<PathBuf>) -> Self {
        Self {
            binary: binary.into(),
            sim_port: DEFAULT_SIM_PORT,
            console: None,
            realtime: true,
        }
    }
}

/// Where the server streams the mocap.
pub type MocapSink = Box<dyn FnMut(&MocapFrame) + Send>;

/// The sink, shared by the starts of one server.
type SharedSink = Arc<std::sync::Mutex<MocapSink>>;

/// Starts of a firmware that does not calibrate, at most.
pub const START_ATTEMPTS: u32 = 3;
/// How long a start waits for the gyro calibration (about 1.03 s when it comes).
const CALIBRATION_TIMEOUT: Duration = Duration::from_secs(4);

/// Steps between two samples of [`LoopReport::truth_track`] (50 Hz).
const TRACK_EVERY_STEPS: u64 = 20;

/// What the loop measured of itself, and the true track.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LoopReport {
    /// Physics steps run (IMU samples sent).
    pub steps: u64,
    /// Motor packets received.
    pub motor_packets: u64,
    /// Ground → firmware packets relayed.
    pub uplink: u64,
    /// Firmware → ground packets relayed.
    pub downlink: u64,
    /// Wake-ups more than one step late.
    pub late_wakeups: u64,
    /// Steps dropped from simulated time after a stall longer than the catch-up.
    pub dropped_steps: u64,
    /// The latest wake-up, s after its deadline.
    pub max_lateness_s: f64,
    /// Whether the OS granted the loop a real-time priority.
    pub realtime: bool,
    /// Simulated time when the firmware reported its gyro calibrated, s.
    pub calibrated_s: Option<f64>,
    /// The true position at 50 Hz: (simulated time s, position m).
    #[serde(skip)]
    pub truth_track: Vec<(f64, [f64; 3])>,
    /// Whether the body hit the floor too fast or tipped over.
    pub crashed: bool,
}

/// A running firmware process and the physics loop that drives it.
pub struct NativeSitl {
    stop: Arc<AtomicBool>,
    calibrated: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<LoopReport, NativeError>>>,
}

impl std::fmt::Debug for NativeSitl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NativeSitl")
            .field("calibrated", &self.calibrated.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

impl NativeSitl {
    /// Starts the firmware and the physics loop: the ground's CRTP is answered on
    /// `crtp` (already bound), mocap frames go to `mocap`. Returns once the firmware has
    /// found its gyro bias (about 1 s of still samples) and is ready to fly.
    ///
    /// One boot in about ten of the native build never gets there (its stabilizer never
    /// starts: no motor packet, no calibration; seen here 1 of 8 and 1 of 9 starts, with
    /// and without a console file, loaded or not): such a firmware is stopped and started
    /// again, up to [`START_ATTEMPTS`] times, with a warning on standard error.
    pub fn start(
        cfg: SimConfig,
        imu: ImuModel,
        options: NativeOptions,
        crtp: UdpSocket,
        mocap: MocapSink,
    ) -> Result<Self, NativeError> {
        cfg.validate()?;
        let mocap = Arc::new(std::sync::Mutex::new(mocap));
        for attempt in 1..=START_ATTEMPTS {
            let sitl = Self::start_once(
                cfg.clone(),
                imu.clone(),
                options.clone(),
                crtp.try_clone()?,
                mocap.clone(),
            )?;
            if sitl.wait_calibrated(CALIBRATION_TIMEOUT) {
                return Ok(sitl);
            }
            let report = sitl.stop()?;
            eprintln!(
                "warning: firmware {}: no gyro calibration {} s after its start ({} IMU samples sent, {} motor packets back): started it again ({attempt} of {START_ATTEMPTS})",
                options.binary.display(),
                CALIBRATION_TIMEOUT.as_secs(),
                report.steps,
                report.motor_packets
            );
        }
        Err(NativeError::NoCalibration {
            path: options.binary,
            attempts: START_ATTEMPTS,
        })
    }

    fn start_once(
        cfg: SimConfig,
        imu: ImuModel,
        options: NativeOptions,
        crtp: UdpSocket,
        mocap: SharedSink,
    ) -> Result<Self, NativeError> {
        let firmware_socket = UdpSocket::bind(("127.0.0.1", 0))?;
        let port = firmware_socket.local_addr()?.port();
        let mut child = spawn_firmware(&options, port)?;
        let firmware_addr = match handshake(&firmware_socket, &mut child) {
            Ok(Some(addr)) => addr,
            Ok(None) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(NativeError::NoHandshake {
                    path: options.binary.clone(),
                });
            }
            Err(e) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(e);
            }
        };
        let stop = Arc::new(AtomicBool::new(false));
        let calibrated = Arc::new(AtomicBool::new(false));
        let thread = {
            let stop = stop.clone();
            let calibrated = calibrated.clone();
            std::thread::Builder::new()
                .name("firmware-physics".into())
                .spawn(move || {
                    let realtime = options.realtime && crate::daemon::pacer::ask_realtime();
                    let mut ends = Ends {
                        firmware: firmware_socket,
                        firmware_addr,
                        crtp,
                        ground: None,
                        mocap,
                    };
                    let result = run(
                        Physics::new(cfg, imu),
                        options.sim_port,
                        &mut ends,
                        &mut child,
                        &stop,
                        &calibrated,
                    );
                    let _ = child.kill();
                    let _ = child.wait();
                    result.map(|r| LoopReport { realtime, ..r })
                })?
        };
        Ok(Self {
            stop,
            calibrated,
            thread: Some(thread),
        })
    }

    /// Whether the firmware has found its gyro bias (about 1 s of still samples).
    pub fn calibrated(&self) -> bool {
        self.calibrated.load(Ordering::Relaxed)
    }

    /// Waits up to `timeout` for the gyro calibration; whether it came.
    pub fn wait_calibrated(&self, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if self.calibrated() {
                return true;
            }
            if self.thread.as_ref().is_none_or(|t| t.is_finished()) {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        self.calibrated()
    }

    /// Whether the loop has ended (the firmware exited, or an I/O error).
    pub fn finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Stops the loop and the firmware; what the loop measured.
    pub fn stop(mut self) -> Result<LoopReport, NativeError> {
        self.stop.store(true, Ordering::Relaxed);
        match self.thread.take().map(std::thread::JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(NativeError::Io(std::io::Error::other(
                "the physics thread panicked",
            ))),
            None => Ok(LoopReport::default()),
        }
    }
}

impl Drop for NativeSitl {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts `cf2 PORT 127.0.0.1`: it binds a port of its own and shakes hands with ours.
fn spawn_firmware(options: &NativeOptions, port: u16) -> Result<Child, NativeError> {
    let spawn_error = |source| NativeError::Spawn {
        path: options.binary.clone(),
        source,
    };
    let (stdout, stderr) = match &options.console {
        Some(path) => {
            let file = std::fs::File::create(path).map_err(spawn_error)?;
            let copy = file.try_clone().map_err(spawn_error)?;
            (Stdio::from(file), Stdio::from(copy))
        }
        None => (Stdio::null(), Stdio::null()),
    };
    // Its standard output is a file: line-buffered through coreutils' stdbuf where there
    // is one, so a killed firmware's console is not lost in its stdio buffer.
    let mut command = match (&options.console, which("stdbuf")) {
        (Some(_), Some(stdbuf)) => {
            let mut c = Command::new(stdbuf);
            c.args(["-oL", "-eL"]).arg(&options.binary);
            c
        }
        _ => Command::new(&options.binary),
    };
    command
        .arg(port.to_string())
        .arg("127.0.0.1")
        .stdin(Stdio::null())
        .stdout(stdout)
        .stderr(stderr);
    tie_to_parent(&mut command, options.realtime);
    command.spawn().map_err(spawn_error)
}

/// `name` on the `PATH`, if it is there.
fn which(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|dir| dir.join(name))
            .find(|p| p.is_file())
    })
}

/// The firmware dies with the thread that started it (`PR_SET_PDEATHSIG`), however this
/// process ends (a SIGKILL too: nothing of ours would run to stop it, and a firmware
/// left behind keeps half a core busy); with `raise`, its threads run at nice −10 where
/// the OS allows it (root, or `CAP_SYS_NICE`). Not `SCHED_FIFO`: the POSIX port's tick
/// and idle threads would then compete with the physics loop on a two-core machine.
#[cfg(target_os = "linux")]
fn tie_to_parent(command: &mut Command, raise: bool) {
    use std::os::unix::process::CommandExt;
    // SAFETY: between fork and exec the closure makes two system calls with plain
    // integer arguments (async-signal-safe) and allocates nothing.
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if raise {
                // Inherited by every thread the firmware starts; refused without the
                // privilege, which leaves the priority as it was.
                let _ = libc::setpriority(libc::PRIO_PROCESS, 0, -10);
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn tie_to_parent(_command: &mut Command, _raise: bool) {}

/// Waits for the firmware's `0xF3` and answers it; the firmware's address, or `None`
/// after [`HANDSHAKE_TIMEOUT`].
fn handshake(socket: &UdpSocket, child: &mut Child) -> Result<Option<SocketAddr>, NativeError> {
    socket.set_read_timeout(Some(Duration::from_millis(50)))?;
    let until = Instant::now() + HANDSHAKE_TIMEOUT;
    let mut buf = [0u8; MAX_DATAGRAM];
    while Instant::now() < until {
        if let Some(status) = child.try_wait()? {
            return Err(NativeError::Exited { status });
        }
        match socket.recv_from(&mut buf) {
            Ok((1, from)) if buf[0] == HANDSHAKE => {
                socket.send_to(&[HANDSHAKE], from)?;
                return Ok(Some(from));
            }
            Ok(_) => {}
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(None)
}

/// The loop's sockets and the mocap's sink.
struct Ends {
    firmware: UdpSocket,
    firmware_addr: SocketAddr,
    crtp: UdpSocket,
    /// Whoever sent the ground's latest datagram.
    ground: Option<SocketAddr>,
    mocap: SharedSink,
}

/// The physics loop: every millisecond, the datagrams that came, one physics step (more
/// to catch up after a late wake-up) with its IMU sample, and the mocap frames due.
/// Runs until `stop`, the firmware's exit or an I/O error.
fn run(
    mut physics: Physics,
    sim_port: u8,
    ends: &mut Ends,
    child: &mut Child,
    stop: &AtomicBool,
    calibrated: &AtomicBool,
) -> Result<LoopReport, NativeError> {
    ends.firmware.set_nonblocking(true)?;
    ends.crtp.set_nonblocking(true)?;
    let period = Duration::from_secs_f64(1.0 / PHYSICS_RATE_HZ);
    let start = Instant::now();
    let mut report = LoopReport::default();
    let mut buf = [0u8; MAX_DATAGRAM];
    let mut k: u64 = 0;
    while !stop.load(Ordering::Relaxed) {
        report.crashed = physics.crashed();
        if report.steps.is_multiple_of(100) {
            if let Some(status) = child.try_wait()? {
                return Err(NativeError::Exited { status });
            }
        }
        relay(
            &mut physics,
            sim_port,
            ends,
            &mut report,
            &mut buf,
            calibrated,
        )?;
        // Steps due by now (wall time since start, less the steps dropped).
        let due = (start.elapsed().as_secs_f64() * PHYSICS_RATE_HZ) as u64;
        let behind = due.saturating_sub(report.dropped_steps).saturating_sub(k);
        if behind > 1 {
            report.late_wakeups += 1;
            let lateness = (behind - 1) as f64 / PHYSICS_RATE_HZ;
            report.max_lateness_s = report.max_lateness_s.max(lateness);
        }
        if behind > MAX_CATCH_UP_STEPS {
            let dropped = behind - MAX_CATCH_UP_STEPS;
            // Said as it happens (the first time, then once per second of simulated time
            // lost): the firmware's clock is the wall clock, so from here its estimate
            // integrates on a time base the physics did not keep, and the flight measures
            // the host more than the flight stack.
            if report.dropped_steps / STEPS_PER_WARNING
                != (report.dropped_steps + dropped) / STEPS_PER_WARNING
                || report.dropped_steps == 0
            {
                eprintln!(
                    "warning: the physics fell {:.0} ms behind real time at {:.2} s ({} steps dropped so far): the firmware's estimate may be off",
                    behind as f64 * 1e3 / PHYSICS_RATE_HZ,
                    physics.time_s(),
                    report.dropped_steps + dropped
                );
            }
            report.dropped_steps += dropped;
        }
        for _ in 0..behind.min(MAX_CATCH_UP_STEPS) {
            let sample = physics.step();
            k += 1;
            report.steps += 1;
            if report.steps.is_multiple_of(TRACK_EVERY_STEPS) {
                let p = physics.truth().position_m;
                report.truth_track.push((physics.time_s(), [p.x, p.y, p.z]));
            }
            send(
                &ends.firmware,
                &encode_imu(sim_port, &sample),
                ends.firmware_addr,
            )?;
            let frames = physics.poll_mocap();
            if !frames.is_empty() {
                let mut sink = ends
                    .mocap
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
                for frame in &frames {
                    (sink)(frame);
                }
            }
        }
        if calibrated.load(Ordering::Relaxed) && report.calibrated_s.is_none() {
            report.calibrated_s = Some(physics.time_s());
        }
        let next = start + period.mul_f64((k + report.dropped_steps + 1) as f64);
        if let Some(sleep) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(sleep);
        }
    }
    Ok(report)
}

/// Moves every datagram waiting on either socket.
fn relay(
    physics: &mut Physics,
    sim_port: u8,
    ends: &mut Ends,
    report: &mut LoopReport,
    buf: &mut [u8; MAX_DATAGRAM],
    calibrated: &AtomicBool,
) -> Result<(), NativeError> {
    while let Some((n, _)) = recv(&ends.firmware, buf)? {
        let bytes = &buf[..n];
        match classify(sim_port, bytes) {
            FromFirmware::Motors(pwm) => {
                report.motor_packets += 1;
                physics.set_motors(pwm);
            }
            FromFirmware::Calibrated => calibrated.store(true, Ordering::Relaxed),
            FromFirmware::Handshake | FromFirmware::OtherSim => {}
            FromFirmware::Ground => {
                if let Some(to) = ends.ground {
                    report.downlink += 1;
                    send(&ends.crtp, bytes, to)?;
                }
            }
        }
    }
    while let Some((n, from)) = recv(&ends.crtp, buf)? {
        ends.ground = Some(from);
        let bytes = &buf[..n];
        match bytes.first() {
            // The null packet is the link layer's: answered here, as a radio acks it.
            Some(&h) if h & 0xF3 == 0xF3 => send(&ends.crtp, &[NULL_PACKET_HEADER], from)?,
            // The simulator port is the physics server's, never the ground's.
            Some(&h) if h >> 4 == sim_port => {}
            Some(_) => {
                report.uplink += 1;
                send(&ends.firmware, bytes, ends.firmware_addr)?;
            }
            None => {}
        }
    }
    Ok(())
}

/// One datagram if one is waiting.
fn recv(socket: &UdpSocket, buf: &mut [u8]) -> Result<Option<(usize, SocketAddr)>, NativeError> {
    match socket.recv_from(buf) {
        Ok(got) => Ok(Some(got)),
        Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(None),
        // A datagram to a peer that has gone (ICMP port unreachable) surfaces here.
        Err(e) if e.kind() == ErrorKind::ConnectionRefused => Ok(None),
        Err(e) => Err(e.into()),
    }
}

/// Sends one datagram; a full socket buffer or a vanished peer loses it, as the air would.
fn send(socket: &UdpSocket, bytes: &[u8], to: SocketAddr) -> Result<(), NativeError> {
    match socket.send_to(bytes, to) {
        Ok(_) => Ok(()),
        Err(e)
            if matches!(
                e.kind(),
                ErrorKind::WouldBlock | ErrorKind::ConnectionRefused
            ) =>
        {
            Ok(())
        }
        Err(e) => Err(e.into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forster_thrust_hovers_a_29_g_crazyflie_near_the_firmwares_hover_pwm() {
        // Four motors at the PWM that holds 29 g: about 58 % of full scale.
        let weight = 0.029 * GRAVITY_M_S2 / 4.0;
        let pwm = (0..=u16::MAX)
            .find(|&u| motor_thrust_n(u) >= weight)
            .expect("enough thrust");
        assert!((37_000..40_000).contains(&pwm), "hover pwm {pwm}");
        assert_eq!(motor_thrust_n(0), 0.0);
        // The firmware's own inversion (a·p² + b·p, p = u/65535) at full scale.
        assert!((motor_thrust_n(u16::MAX) - (0.091492681 + 0.067673604 + FORSTER_C)).abs() < 1e-6);
    }

    #[test]
    fn imu_datagram_is_the_firmwares_layout_in_its_lsbs() {
        let sample = ImuSample {
            accel_g: Vector3::new(0.0, -0.5, 1.0),
            gyro_deg_s: Vector3::new(100.0, 0.0, -2000.0),
        };
        let bytes = encode_imu(DEFAULT_SIM_PORT, &sample);
        assert_eq!(bytes[0], 0xA0);
        assert_eq!(bytes[1], 0);
        let at = |i: usize| i16::from_le_bytes([bytes[i], bytes[i + 1]]);
        assert_eq!(at(2), 0);
        assert_eq!(at(4), -1024);
        assert_eq!(at(6), 2048);
        assert_eq!(at(8), 1638);
        assert_eq!(at(12), -32768);
        assert_eq!(encode_imu(CRAZYSIM_SIM_PORT, &sample)[0], 0x90);
    }

    #[test]
    fn datagrams_from_the_firmware_are_sorted_by_port_and_shape() {
        let motors = [0xA0, 1, 0, 2, 0, 0xFF, 0xFF, 0, 0x80];
        assert_eq!(
            classify(DEFAULT_SIM_PORT, &motors),
            FromFirmware::Motors([1, 2, 0xFFFF, 0x8000])
        );
        assert_eq!(
            classify(DEFAULT_SIM_PORT, &[0xA0, 1]),
            FromFirmware::Calibrated
        );
        assert_eq!(classify(DEFAULT_SIM_PORT, &[0xF3]), FromFirmware::Handshake);
        // The supervisor's port 9 is the ground's on the provided port, CrazySim's sim
        // port on its fork.
        assert_eq!(
            classify(DEFAULT_SIM_PORT, &[0x91, 0x04]),
            FromFirmware::Ground
        );
        assert_eq!(
            classify(CRAZYSIM_SIM_PORT, &[0x90, 1]),
            FromFirmware::Calibrated
        );
        assert_eq!(
            classify(DEFAULT_SIM_PORT, &[0x30, 1, 2]),
            FromFirmware::Ground
        );
    }

    #[test]
    fn a_still_body_reads_one_g_up_and_its_bias_on_the_gyro() {
        let cfg = SimConfig {
            seed: 3,
            ..SimConfig::ideal()
        };
        let imu = ImuModel {
            gyro_noise_std_deg_s: 0.0,
            accel_noise_std_g: 0.0,
            ..ImuModel::default()
        };
        let mut physics = Physics::new(cfg, imu);
        let first = physics.step();
        for _ in 0..999 {
            let s = physics.step();
            assert_eq!(s, first, "a still body reads the same every step");
        }
        assert!((first.accel_g - Vector3::z()).norm() < 1e-9, "{first:?}");
        assert!(first.gyro_deg_s.norm() > 0.0 && first.gyro_deg_s.norm() < 5.0);
        assert_eq!(physics.truth().position_m, Vector3::zeros());
        assert!((physics.time_s() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn full_thrust_lifts_the_body_and_the_accelerometer_reads_the_thrust() {
        let mut physics = Physics::new(SimConfig::ideal(), ImuModel::ideal());
        physics.set_motors([u16::MAX; 4]);
        let mut last = physics.step();
        for _ in 0..500 {
            last = physics.step();
        }
        let thrust_g = 4.0 * motor_thrust_n(u16::MAX) / (0.029 * GRAVITY_M_S2);
        assert!(physics.truth().position_m.z > 0.1, "{:?}", physics.truth());
        // Specific force = thrust less drag, along body z.
        assert!(
            (last.accel_g.z - thrust_g).abs() < 0.05 * thrust_g,
            "{last:?}"
        );
    }
}
