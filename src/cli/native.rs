//! `sitl --firmware CF2` and `fly --firmware CF2`: the real Crazyflie firmware, built
//! natively (`firmware-config/build.sh sitl`), flown on our physics
//! ([`crate::sim::native`]). `sitl` serves it as its own process, the way `sitl` serves
//! the emulation; `fly` starts it in-process on free loopback ports and flies it over
//! them exactly as it flies a `sitl` process (`--uri udp://… --mocap vicon://…`).

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::CliError;
use crate::sim::native::{ImuModel, LoopReport, MocapSink, NativeOptions, NativeSitl};
use crate::sim::serve::vicon_bytes;
use crate::sim::SimConfig;

/// How long `fly --firmware` waits for the firmware's gyro calibration.
const CALIBRATION_TIMEOUT: Duration = Duration::from_secs(15);

/// The firmware options shared by `sitl` and `fly`.
#[derive(Debug, Clone, clap::Args)]
pub(super) struct FirmwareArgs {
    /// Fly the real Crazyflie firmware: a native SITL build of it (`firmware-config/build.sh
    /// sitl` prints its path) is the drone, our quadrotor model its physics and mocap.
    #[arg(long, value_name = "CF2_BINARY")]
    pub(super) firmware: Option<PathBuf>,
    /// The firmware's simulator CRTP port: 10 (0x0A, the port built by
    /// firmware-config/build.sh) or 9 (CrazySim's own firmware fork).
    #[arg(long, default_value_t = crate::sim::native::DEFAULT_SIM_PORT, requires = "firmware",
          value_parser = clap::value_parser!(u8).range(0..16))]
    pub(super) sim_port: u8,
    /// Write the firmware process's own standard output (its console) to this file.
    #[arg(long, requires = "firmware")]
    pub(super) firmware_console: Option<PathBuf>,
}

impl FirmwareArgs {
    fn options(&self, binary: &Path) -> Result<NativeOptions, CliError> {
        if !binary.is_file() {
            return Err(CliError::input(format!(
                "--firmware {}: no such file (build one with firmware-config/build.sh sitl)",
                binary.display()
            )));
        }
        Ok(NativeOptions {
            sim_port: self.sim_port,
            console: self.firmware_console.clone(),
            ..NativeOptions::new(binary)
        })
    }
}

/// A mocap sink that streams Vicon datagrams to `target`.
fn vicon_sink(target: SocketAddr) -> Result<MocapSink, CliError> {
    let socket = UdpSocket::bind(crate::mocap::sender_bind(target)).map_err(CliError::failure)?;
    Ok(Box::new(move |frame| {
        // A full buffer or an absent listener loses the frame, as UDP would.
        let _ = socket.send_to(&vicon_bytes(frame), target);
    }))
}

/// Starts the firmware with its physics on `crtp`, streaming Vicon to `vicon`.
fn start(
    cfg: SimConfig,
    firmware: &FirmwareArgs,
    binary: &Path,
    crtp: SocketAddr,
    vicon: SocketAddr,
) -> Result<NativeSitl, CliError> {
    let options = firmware.options(binary)?;
    let socket =
        UdpSocket::bind(crtp).map_err(|e| CliError::input(format!("--crtp {crtp}: {e}")))?;
    NativeSitl::start(
        cfg,
        ImuModel::default(),
        options,
        socket,
        vicon_sink(vicon)?,
    )
    .map_err(CliError::failure)
}

/// One line of what the physics loop measured.
fn report_line(r: &LoopReport) -> String {
    format!(
        "firmware in the loop: {} physics steps ({:.1} s), {} motor packets, {} / {} CRTP packets up / down, \
         {} late wake-ups (worst {:.1} ms), {} steps dropped, real-time priority {}, gyro calibrated {}",
        r.steps,
        r.steps as f64 / crate::sim::PHYSICS_RATE_HZ,
        r.motor_packets,
        r.uplink,
        r.downlink,
        r.late_wakeups,
        r.max_lateness_s * 1e3,
        r.dropped_steps,
        if r.realtime { "granted" } else { "not granted" },
        r.calibrated_s
            .map_or("never".to_string(), |t| format!("at {t:.2} s")),
    )
}

/// `groundstation sitl --firmware CF2`: serves until Ctrl-C or the firmware's exit.
pub(super) fn serve(
    cfg: SimConfig,
    firmware: &FirmwareArgs,
    binary: &Path,
    crtp: SocketAddr,
    vicon: SocketAddr,
) -> Result<(), CliError> {
    let sitl = start(cfg, firmware, binary, crtp, vicon)?;
    eprintln!(
        "real Crazyflie firmware {} in the loop (simulator port {:#04x}): CRTP on udp://{crtp}, Vicon stream to {vicon}",
        binary.display(),
        firmware.sim_port
    );
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(CliError::failure)?;
    let mut said_calibrated = false;
    runtime.block_on(async {
        loop {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => break,
                _ = tokio::time::sleep(Duration::from_millis(100)) => {}
            }
            if sitl.calibrated() && !said_calibrated {
                eprintln!("firmware: gyro bias found, ready to fly");
                said_calibrated = true;
            }
            if sitl.finished() {
                break;
            }
        }
    });
    let report = sitl.stop().map_err(CliError::failure)?;
    eprintln!("{}", report_line(&report));
    Ok(())
}

/// The firmware in-process for `fly --firmware`: started on free loopback ports and
/// calibrated; the link and mocap URIs to fly it by.
pub(super) struct InProcess {
    sitl: NativeSitl,
    /// `udp://127.0.0.1:PORT`.
    pub(super) uri: String,
    /// `vicon://127.0.0.1:PORT`.
    pub(super) mocap: String,
}

impl InProcess {
    /// Starts the firmware with the drone on the floor at `start`.
    pub(super) fn start(
        cfg: SimConfig,
        firmware: &FirmwareArgs,
        binary: &Path,
    ) -> Result<Self, CliError> {
        let loopback = |what: &str| {
            UdpSocket::bind("127.0.0.1:0")
                .and_then(|s| s.local_addr())
                .map_err(|e| CliError::failure(format!("a free loopback port for {what}: {e}")))
        };
        let crtp = loopback("CRTP")?;
        let vicon = loopback("Vicon")?;
        let sitl = start(cfg, firmware, binary, crtp, vicon)?;
        eprintln!(
            "real Crazyflie firmware {} in the loop; waiting for its gyro calibration ...",
            binary.display()
        );
        if !sitl.wait_calibrated(CALIBRATION_TIMEOUT) {
            let why = match sitl.stop() {
                Err(e) => e.to_string(),
                Ok(r) => format!(
                    "no gyro calibration within {} s ({})",
                    CALIBRATION_TIMEOUT.as_secs(),
                    report_line(&r)
                ),
            };
            return Err(CliError::failure(format!("firmware: {why}")));
        }
        Ok(Self {
            sitl,
            uri: format!("udp://{crtp}"),
            mocap: format!("vicon://{vicon}"),
        })
    }

    /// Stops the firmware; prints what the physics loop measured and returns it.
    pub(super) fn finish(self) -> Option<LoopReport> {
        match self.sitl.stop() {
            Ok(r) => {
                eprintln!("{}", report_line(&r));
                Some(r)
            }
            Err(e) => {
                eprintln!("warning: firmware in the loop: {e}");
                None
            }
        }
    }
}
