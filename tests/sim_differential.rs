//! The firmware emulation (`src/sim/firmware.rs`, `supervisor.rs`, `telemetry.rs`)
//! against the real firmware it stands in for: the same scripted scenarios, byte for byte
//! the same CRTP requests, run on both, and what each answers compared. The real firmware
//! is a native build of crazyflie-firmware 2a18fc2 (`firmware-config/build.sh sitl`) on
//! our physics ([`groundstation::sim::native`]); the emulation is the in-process SITL.
//!
//! Each scenario reduces what it saw to named facts (a supervisor state bitfield, a delay
//! to a bit, a reply's bytes, a count). A fact that differs between the two must be in
//! [`KNOWN_DIFFERENCES`] with its cause (docs/firmware.md shows the list): a difference not on
//! it fails the test, and so does a listed one that no longer differs (the list must stay
//! true). Run with the firmware built:
//! `GS_FIRMWARE_BIN=$(firmware-config/build.sh sitl) cargo test --test main sim_differential -- --ignored --nocapture`
//! (`.ci/run` does).

use std::collections::BTreeMap;
use std::net::UdpSocket;
use std::time::{Duration, Instant};

use groundstation::link::crtp::Setpoint;
use groundstation::sim::native::{ImuModel, NativeOptions, NativeSitl};
use groundstation::sim::{SimConfig, Sitl};

/// Facts that differ on purpose: (fact, cause). docs/firmware.md's "The emulation beside the
/// firmware" lists them.
pub const KNOWN_DIFFERENCES: &[(&str, &str)] = &[
    (
        "param TOC size",
        "the emulation carries only the 15 parameters the ground station and the app use, of the firmware's 252",
    ),
    (
        "param TOC CRC",
        "follows from the table's size",
    ),
    (
        "log TOC size",
        "the emulation carries only the 10 log variables the ground station and crazyflie-lib read, of the firmware's 382",
    ),
    (
        "log TOC CRC",
        "follows from the table's size",
    ),
    (
        "pm.vbat in the log TOC",
        "the native build has no power module (pm_stm32f4.c is hardware-only): no battery reading at all",
    ),
    (
        "stabilizer.estimator after writing 1",
        "the native port's CMake forces ESTIMATOR=Kalman: the firmware switches back and the parameter reads 2",
    ),
    (
        "stabilizer.estimator at boot",
        "the emulation boots with the complementary estimator's id 0 (auto); the native port's CMake forces ESTIMATOR=Kalman (2) at build time",
    ),
];

/// The emulation's TOC entries (`src/sim/firmware.rs` `default_params`, `telemetry.rs`):
/// each must be on the firmware, of the same type.
const EMULATED_ENTRIES: &[(&str, &str)] = &[
    ("param", "stabilizer.controller"),
    ("param", "stabilizer.estimator"),
    ("param", "locSrv.extPosStdDev"),
    ("param", "locSrv.extQuatStdDev"),
    ("param", "flightmode.stabModeRoll"),
    ("param", "flightmode.stabModePitch"),
    ("param", "flightmode.stabModeYaw"),
    ("param", "commander.enHighLevel"),
    ("param", "gsfs.enable"),
    ("param", "gsfs.handoverMs"),
    ("param", "gsfs.hoverMs"),
    ("param", "gsfs.brakeAcc"),
    ("param", "gsfs.minStop"),
    ("param", "gsfs.landVel"),
    ("param", "gsfs.minHeight"),
    ("log", "stateEstimate.x"),
    ("log", "stateEstimate.y"),
    ("log", "stateEstimate.z"),
    ("log", "sys.canfly"),
    ("log", "sys.isFlying"),
    ("log", "sys.isTumbled"),
    ("log", "supervisor.info"),
    ("log", "gsfs.phase"),
    ("log", "gsfs.handovers"),
];

/// One side of the comparison: CRTP in, CRTP out, time passing.
trait Peer {
    /// Time since the peer started, s (simulated for the emulation, the wall clock for
    /// the firmware, whose clock that is).
    fn now(&self) -> f64;
    /// Sends one CRTP packet.
    fn send(&mut self, packet: &[u8]);
    /// Lets `dt_s` pass; the packets that came meanwhile.
    fn wait(&mut self, dt_s: f64) -> Vec<Vec<u8>>;
}

/// The emulation, stepped in simulated time.
struct Emulation(Sitl);

impl Peer for Emulation {
    fn now(&self) -> f64 {
        self.0.time_s()
    }
    fn send(&mut self, packet: &[u8]) {
        self.0.send_crtp(packet);
    }
    fn wait(&mut self, dt_s: f64) -> Vec<Vec<u8>> {
        let end = self.0.time_s() + dt_s;
        let mut got = Vec::new();
        while self.0.time_s() + 1e-9 < end {
            self.0.advance_to(self.0.time_s() + 0.001);
            got.extend(self.0.poll_crtp());
        }
        got
    }
}

/// The real firmware over its loopback CRTP socket, in real time.
struct Native {
    _sitl: NativeSitl,
    socket: UdpSocket,
    start: Instant,
}

impl Peer for Native {
    fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
    fn send(&mut self, packet: &[u8]) {
        self.socket.send(packet).expect("send");
    }
    fn wait(&mut self, dt_s: f64) -> Vec<Vec<u8>> {
        let end = Instant::now() + Duration::from_secs_f64(dt_s);
        let mut got = Vec::new();
        let mut buf = [0u8; 64];
        loop {
            let left = end.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return got;
            }
            self.socket
                .set_read_timeout(Some(left.max(Duration::from_micros(100))))
                .expect("timeout");
            if let Ok(n) = self.socket.recv(&mut buf) {
                got.push(buf[..n].to_vec());
            }
        }
    }
}

fn emulation() -> Emulation {
    Emulation(Sitl::new(SimConfig::ideal()))
}

fn native() -> Native {
    let binary = std::env::var("GS_FIRMWARE_BIN")
        .expect("GS_FIRMWARE_BIN: the native firmware (firmware-config/build.sh sitl)");
    let crtp = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let addr = crtp.local_addr().expect("addr");
    let sitl = NativeSitl::start(
        SimConfig::ideal(),
        ImuModel::default(),
        NativeOptions::new(binary),
        crtp,
        Box::new(|_| {}),
    )
    .expect("the firmware starts");
    if !sitl.wait_calibrated(Duration::from_secs(15)) {
        let why = sitl.stop().map(|r| {
            format!(
                "{} steps, {} motor packets, {} late wake-ups",
                r.steps, r.motor_packets, r.late_wakeups
            )
        });
        panic!("no gyro calibration: {why:?}");
    }
    let socket = UdpSocket::bind("127.0.0.1:0").expect("bind");
    socket.connect(addr).expect("connect");
    Native {
        _sitl: sitl,
        socket,
        start: Instant::now(),
    }
}

const SUPERVISOR_INFO: u8 = 0x90;
const SUPERVISOR_COMMAND: u8 = 0x91;

/// The supervisor's state bitfield, asked as `groundstation stop` asks it (again, up to
/// three times, when a loaded host leaves a request unanswered for 100 ms).
fn bitfield(peer: &mut dyn Peer) -> Option<u16> {
    let reply = ask(peer, &[SUPERVISOR_INFO, 0x0C], |p| {
        p.len() == 4 && p[1] == 0x8C
    })?;
    Some(u16::from_le_bytes([reply[2], reply[3]]))
}

/// The bitfield sampled every 40 ms for `for_s` while `each` runs before every sample
/// (setpoints, feeds); (time from the start, bits) at each change.
fn watch(
    peer: &mut dyn Peer,
    for_s: f64,
    each: &mut dyn FnMut(&mut dyn Peer, f64),
) -> Vec<(f64, u16)> {
    let t0 = peer.now();
    let mut seen: Vec<(f64, u16)> = Vec::new();
    loop {
        let t = peer.now() - t0;
        if t >= for_s {
            return seen;
        }
        each(peer, t);
        if let Some(bits) = bitfield(peer) {
            let t = peer.now() - t0;
            if seen.last().is_none_or(|(_, b)| *b != bits) {
                seen.push((t, bits));
            }
        }
        let next = t + 0.04;
        let left = next - (peer.now() - t0);
        if left > 0.0 {
            peer.wait(left);
        }
    }
}

const LOCKED: u16 = 0x40;
const FLYING: u16 = 0x10;

fn first_with(seen: &[(f64, u16)], bit: u16) -> Option<f64> {
    seen.iter().find(|(_, b)| b & bit != 0).map(|(t, _)| *t)
}

fn setpoint(thrust: u16) -> Vec<u8> {
    Setpoint::RateThrust {
        roll_rate_deg_s: 0.0,
        pitch_rate_deg_s: 0.0,
        yaw_rate_deg_s: 0.0,
        thrust,
    }
    .encode()
    .to_bytes()
}

/// A delay as a fact: two delays within [`DELAY_TOLERANCE_S`] of each other are the
/// same fact.
fn delay(t: Option<f64>) -> String {
    t.map_or("never".into(), |t| format!("≈{t:.2} s"))
}

/// See [`delay`]: the supervisor's 25 Hz tick and the 40 ms sampling on each side, and
/// the firmware's supervisor ticking with its IMU-paced stabilizer, which slips on a
/// loaded host (0.21 s seen with a cargo build beside it; 0.06 s alone). The behaviours
/// it tells apart differ by 0.5 s or more.
const DELAY_TOLERANCE_S: f64 = 0.25;

/// Whether two facts are the same: equal text, or delays within the tolerance.
fn same(a: &str, b: &str) -> bool {
    let secs = |v: &str| {
        v.strip_prefix('≈')
            .and_then(|v| v.strip_suffix(" s"))
            .and_then(|v| v.parse::<f64>().ok())
    };
    match (secs(a), secs(b)) {
        (Some(x), Some(y)) => (x - y).abs() <= DELAY_TOLERANCE_S,
        _ => a == b,
    }
}

/// Every fact of every scenario on one peer.
fn facts(peer: &mut dyn Peer) -> BTreeMap<String, String> {
    let mut f = BTreeMap::new();
    peer.wait(0.3);
    f.insert(
        "bits at rest".into(),
        format!("{:#06x}", bitfield(peer).unwrap_or(0xFFFF)),
    );
    toc_facts(peer, &mut f);
    // Setpoints stopping while ready on the floor (thrust 0): nothing happens.
    let mut sent = false;
    let seen = watch(peer, 2.6, &mut |p, _| {
        if !sent {
            p.send(&setpoint(0));
            sent = true;
        }
    });
    f.insert(
        "setpoints stop while ready: locked after".into(),
        delay(first_with(&seen, LOCKED)),
    );
    // Parameters: read, write, read back (the estimator: present on both).
    param_facts(peer, &mut f);
    // A log block of supervisor.info every 100 ms for 2 s.
    log_facts(peer, &mut f);
    // Motors running on the floor (thrust above idle, below the weight), then silence:
    // flying, levelled out past 0.5 s, locked past 2 s.
    let mut last_sent = 0.0;
    let seen = watch(peer, 3.2, &mut |p, t| {
        if t < 0.5 {
            p.send(&setpoint(12_000));
            last_sent = t;
        }
    });
    f.insert(
        "setpoints stop while flying: flying after".into(),
        delay(first_with(&seen, FLYING)),
    );
    f.insert(
        "setpoints stop while flying: locked after the last".into(),
        delay(first_with(&seen, LOCKED).map(|t| t - last_sent)),
    );
    println!("  flying then silent: {seen:04x?}");
    f.insert(
        "setpoints stop while flying: final bits".into(),
        format!("{:#06x}", seen.last().map_or(0xFFFF, |s| s.1)),
    );
    f
}

/// A second scenario on a fresh peer: the emergency-stop watchdog fed once on the floor.
fn estop_watchdog_facts(peer: &mut dyn Peer) -> BTreeMap<String, String> {
    let mut f = BTreeMap::new();
    peer.wait(0.3);
    let mut fed = None;
    let seen = watch(peer, 1.6, &mut |p, t| {
        if fed.is_none() {
            p.send(&[SUPERVISOR_COMMAND, 0x04]);
            fed = Some(t);
        }
    });
    f.insert(
        "e-stop watchdog fed once while ready: locked after".into(),
        delay(first_with(&seen, LOCKED).zip(fed).map(|(l, f)| l - f)),
    );
    // Locked: arming is refused.
    let reply = ask(peer, &[SUPERVISOR_COMMAND, 0x01, 0x01], |p| {
        p.get(1) == Some(&0x81)
    });
    f.insert("arming while locked: reply".into(), format!("{reply:02x?}"));
    f
}

/// A third: the watchdog fed once after a landing (motors on, then off for 2 s: Landed).
fn landed_estop_facts(peer: &mut dyn Peer) -> BTreeMap<String, String> {
    let mut f = BTreeMap::new();
    peer.wait(0.3);
    let mut fed_at = None;
    let seen = watch(peer, 6.5, &mut |p, t| {
        match t {
            t if t < 0.4 => p.send(&setpoint(12_000)),
            // Fresh zero-thrust setpoints keep the setpoint watchdog quiet.
            _ => p.send(&setpoint(0)),
        }
        if t >= 2.8 && fed_at.is_none() {
            p.send(&[SUPERVISOR_COMMAND, 0x04]);
            fed_at = Some(t);
        }
    });
    let landed = seen
        .iter()
        .skip_while(|(_, b)| b & FLYING == 0)
        .find(|(_, b)| b & FLYING == 0)
        .map(|(t, _)| *t);
    f.insert(
        "landed after motors stop".into(),
        delay(landed.map(|t| t - 0.4)),
    );
    println!("  landed, then fed once: {seen:04x?}");
    f.insert(
        "e-stop watchdog fed once while landed: locked after landing".into(),
        delay(first_with(&seen, LOCKED).zip(landed).map(|(l, d)| l - d)),
    );
    // The crash-recovery request with nothing crashed: granted, not crashed.
    let reply = ask(peer, &[SUPERVISOR_COMMAND, 0x02], |p| {
        p.get(1) == Some(&0x82)
    });
    f.insert("crash recovery: reply".into(), format!("{reply:02x?}"));
    f
}

/// TOC sizes and CRCs of both tables, and whether `pm.vbat` is in the log TOC.
fn toc_facts(peer: &mut dyn Peer, f: &mut BTreeMap<String, String>) {
    for (name, header) in [("param", 0x20u8), ("log", 0x50u8)] {
        let info = ask(peer, &[header, 0x03], |p| p.len() >= 8 && p[1] == 0x03);
        let (count, crc) = info.map_or((0, 0), |p| {
            (
                u16::from_le_bytes([p[2], p[3]]),
                u32::from_le_bytes([p[4], p[5], p[6], p[7]]),
            )
        });
        f.insert(format!("{name} TOC size"), count.to_string());
        f.insert(format!("{name} TOC CRC"), format!("{crc:#010x}"));
        let names = toc_names(peer, header, count);
        // Every entry the emulation has must exist on the firmware with its type.
        for entry in EMULATED_ENTRIES.iter().filter(|(t, _)| *t == name) {
            f.insert(
                format!("{name} {} type", entry.1),
                names
                    .get(entry.1)
                    .map_or("absent".into(), |(_, t)| format!("{t:#04x}")),
            );
        }
        if name == "log" {
            f.insert(
                "pm.vbat in the log TOC".into(),
                names.contains_key("pm.vbat").to_string(),
            );
            f.insert(
                "supervisor.info type".into(),
                names
                    .get("supervisor.info")
                    .map_or("absent".into(), |(_, t)| format!("{t:#04x}")),
            );
        }
    }
}

/// The first reply of `peer` to `request` that `matches`.
fn ask(peer: &mut dyn Peer, request: &[u8], matches: impl Fn(&[u8]) -> bool) -> Option<Vec<u8>> {
    for _ in 0..3 {
        peer.send(request);
        for _ in 0..20 {
            if let Some(p) = peer.wait(0.005).into_iter().find(|p| {
                p.first().map(|h| h & 0xF3) == request.first().map(|h| h & 0xF3) && matches(p)
            }) {
                return Some(p);
            }
        }
    }
    None
}

/// A TOC's entries, "group.name" → (id, type byte).
fn toc_names(peer: &mut dyn Peer, header: u8, count: u16) -> BTreeMap<String, (u16, u8)> {
    let mut names = BTreeMap::new();
    for id in 0..count {
        let [lo, hi] = id.to_le_bytes();
        let Some(p) = ask(peer, &[header, 0x02, lo, hi], |p| {
            p.len() > 5 && p[1] == 0x02 && p[2] == lo && p[3] == hi
        }) else {
            continue;
        };
        let text: Vec<&[u8]> = p[5..].split(|&b| b == 0).collect();
        if let [group, name, ..] = text[..] {
            names.insert(
                format!(
                    "{}.{}",
                    String::from_utf8_lossy(group),
                    String::from_utf8_lossy(name)
                ),
                (id, p[4]),
            );
        }
    }
    names
}

fn param_facts(peer: &mut dyn Peer, f: &mut BTreeMap<String, String>) {
    let count = ask(peer, &[0x20, 0x03], |p| p.len() >= 8 && p[1] == 0x03)
        .map_or(0, |p| u16::from_le_bytes([p[2], p[3]]));
    let names = toc_names(peer, 0x20, count);
    let Some(&(id, type_byte)) = names.get("stabilizer.estimator") else {
        f.insert("stabilizer.estimator".into(), "absent".into());
        return;
    };
    f.insert(
        "stabilizer.estimator type".into(),
        format!("{type_byte:#04x}"),
    );
    let [lo, hi] = id.to_le_bytes();
    let read = |peer: &mut dyn Peer| {
        ask(peer, &[0x21, lo, hi], |p| {
            p.len() >= 4 && p[1] == lo && p[2] == hi
        })
        .map(|p| format!("{:02x?}", &p[3..]))
    };
    f.insert(
        "stabilizer.estimator at boot".into(),
        format!("{:?}", read(peer)),
    );
    let write = ask(peer, &[0x22, lo, hi, 1], |p| {
        p.len() >= 3 && p[1] == lo && p[2] == hi
    });
    f.insert(
        "stabilizer.estimator write 1: echo".into(),
        format!("{:02x?}", write.map(|p| p[3..].to_vec())),
    );
    f.insert(
        "stabilizer.estimator after writing 1".into(),
        format!("{:?}", read(peer)),
    );
    let unknown = ask(peer, &[0x21, 0xFF, 0x7F], |p| p.len() >= 4 && p[1] == 0xFF);
    f.insert(
        "param read of an unknown id".into(),
        format!("{:02x?}", unknown.map(|p| p[3..].to_vec())),
    );
}

/// A log block of `supervisor.info` every 100 ms: how many data packets in 2 s.
fn log_facts(peer: &mut dyn Peer, f: &mut BTreeMap<String, String>) {
    let count = ask(peer, &[0x50, 0x03], |p| p.len() >= 8 && p[1] == 0x03)
        .map_or(0, |p| u16::from_le_bytes([p[2], p[3]]));
    let names = toc_names(peer, 0x50, count);
    let Some(&(id, _)) = names.get("supervisor.info") else {
        f.insert("log block samples in 2 s".into(), "no variable".into());
        return;
    };
    let [lo, hi] = id.to_le_bytes();
    // Reset, then create block 7 (`log.c` v2: [CREATE_BLOCK_V2, block, fetch << 4 |
    // storage type (u16: 2), id u16]), start it at 10 × 10 ms.
    // The answer's command and error bytes (a reset's block byte is whatever the
    // request's buffer held on the firmware).
    let control = |peer: &mut dyn Peer, request: &[u8]| {
        ask(peer, request, |p| p.len() >= 4 && p[1] == request[1])
            .map(|p| format!("{:02x?}", [p[1], p[3]]))
    };
    f.insert(
        "log reset".into(),
        format!("{:?}", control(peer, &[0x51, 0x05])),
    );
    f.insert(
        "log create block".into(),
        format!("{:?}", control(peer, &[0x51, 0x06, 7, 0x22, lo, hi])),
    );
    f.insert(
        "log start block".into(),
        format!("{:?}", control(peer, &[0x51, 0x03, 7, 10])),
    );
    // The period as the firmware's own timestamps give it (the median interval between
    // consecutive samples), robust to a loaded host delaying or losing a packet.
    let stamps: Vec<u32> = peer
        .wait(2.0)
        .into_iter()
        .filter(|p| p.first().map(|h| h & 0xF3) == Some(0x52) && p.get(1) == Some(&7))
        .filter_map(|p| (p.len() >= 5).then(|| u32::from_le_bytes([p[2], p[3], p[4], 0])))
        .collect();
    let mut intervals: Vec<u32> = stamps.windows(2).map(|w| w[1].wrapping_sub(w[0])).collect();
    intervals.sort_unstable();
    f.insert(
        "log block period (median of its timestamps)".into(),
        intervals
            .get(intervals.len() / 2)
            .map_or("no samples".into(), |ms| format!("{ms} ms")),
    );
    f.insert(
        "log block samples in 2 s, at least 15".into(),
        (stamps.len() >= 15).to_string(),
    );
    f.insert(
        "log stop block".into(),
        format!("{:?}", control(peer, &[0x51, 0x04, 7])),
    );
}

fn compare(emulated: &BTreeMap<String, String>, real: &BTreeMap<String, String>) -> Vec<String> {
    let mut failures = Vec::new();
    for (fact, real_value) in real {
        let emu_value = emulated
            .get(fact)
            .cloned()
            .unwrap_or_else(|| "missing".into());
        let known = KNOWN_DIFFERENCES.iter().find(|(k, _)| k == fact);
        let differs = !same(&emu_value, real_value);
        println!(
            "{}{fact}: emulation {emu_value}, firmware {real_value}{}",
            if differs { "≠ " } else { "= " },
            known.map_or(String::new(), |(_, why)| format!(" (known: {why})"))
        );
        match (differs, known) {
            (true, None) => failures.push(format!(
                "{fact}: emulation {emu_value}, firmware {real_value}"
            )),
            (false, Some(_)) => failures.push(format!(
                "{fact}: listed as a known difference, but both answer {real_value}"
            )),
            _ => {}
        }
    }
    failures
}

/// A scripted scenario: what it found out of a peer, as named facts.
type Scenario = fn(&mut dyn Peer) -> BTreeMap<String, String>;

#[test]
#[ignore = "needs the native firmware: GS_FIRMWARE_BIN=$(firmware-config/build.sh sitl)"]
fn the_emulation_answers_the_scripted_scenarios_as_the_real_firmware_does() {
    let scenarios: [(&str, Scenario); 3] = [
        ("tables, setpoints, parameters, log blocks", facts),
        ("the e-stop watchdog on the floor", estop_watchdog_facts),
        ("the e-stop watchdog after a landing", landed_estop_facts),
    ];
    let mut failures = Vec::new();
    for (name, scenario) in scenarios {
        println!("-- {name}");
        let emulated = scenario(&mut emulation());
        let real = scenario(&mut native());
        failures.extend(compare(&emulated, &real));
    }
    assert!(
        failures.is_empty(),
        "differences not on the list:\n{}",
        failures.join("\n")
    );
}
