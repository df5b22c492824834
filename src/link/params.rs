//! The parameter set pushed to the Crazyflie on connect (`firmware-config/params.toml`),
//! checked against a table of known Crazyflie parameters, and the client that pushes it
//! over any [`Link`]: it downloads the drone's parameter TOC (ids are per firmware build),
//! then writes each value by id and waits for the firmware's echo, retrying lost packets.
//! Every byte goes through the shared encoder [`crate::link::crtp`].

use std::collections::BTreeMap;

use super::crtp::{self, Decoded, Packet, ParamToc, ParamValue};
use super::toc_cache::{toc_key, DiskTocCache};
use super::{Link, LinkError};

/// The parameter file shipped with the program.
pub const DEFAULT_PARAMS_TOML: &str = include_str!("../../firmware-config/params.toml");

/// Type of a known parameter (`param.h`: `PARAM_UINT8` 0x08, `PARAM_UINT16` 0x09,
/// `PARAM_UINT32` 0x0A, `PARAM_FLOAT` 0x06; flag bits above the low nibble such as
/// `PARAM_RONLY` 0x40 and `PARAM_CORE` 0x20 are masked off).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    /// `uint8_t`.
    U8,
    /// `uint16_t`.
    U16,
    /// `uint32_t`.
    U32,
    /// `float`.
    F32,
}

impl ParamKind {
    /// The kind a TOC type byte stands for, if it is one we write.
    pub fn from_type_byte(type_byte: u8) -> Option<Self> {
        match type_byte & 0x0F {
            0x08 => Some(Self::U8),
            0x09 => Some(Self::U16),
            0x0A => Some(Self::U32),
            0x06 => Some(Self::F32),
            _ => None,
        }
    }
}

/// Crazyflie parameters this program knows, by group and name, with their types and the
/// firmware file that declares them (bitcraze/crazyflie-firmware, `src/modules/src/`
/// unless noted). A name outside this table is refused before any radio traffic.
pub const KNOWN_PARAMS: &[(&str, &str, ParamKind)] = &[
    // crtp_commander_rpyt.c: 0 = rate, 1 = angle.
    ("flightmode", "stabModeRoll", ParamKind::U8),
    ("flightmode", "stabModePitch", ParamKind::U8),
    ("flightmode", "stabModeYaw", ParamKind::U8),
    // crtp_localization_service.c.
    ("locSrv", "extPosStdDev", ParamKind::F32),
    ("locSrv", "extQuatStdDev", ParamKind::F32),
    // commander.c (deprecated, ignored).
    ("commander", "enHighLevel", ParamKind::U8),
    // stabilizer.c.
    ("stabilizer", "controller", ParamKind::U8),
    ("stabilizer", "estimator", ParamKind::U8),
    ("stabilizer", "stop", ParamKind::U8),
    // estimator_kalman.c.
    ("kalman", "resetEstimation", ParamKind::U8),
    // controller/attitude_pid_controller.c.
    ("pid_rate", "roll_kp", ParamKind::F32),
    ("pid_rate", "roll_ki", ParamKind::F32),
    ("pid_rate", "roll_kd", ParamKind::F32),
    ("pid_rate", "pitch_kp", ParamKind::F32),
    ("pid_rate", "pitch_ki", ParamKind::F32),
    ("pid_rate", "pitch_kd", ParamKind::F32),
    ("pid_rate", "yaw_kp", ParamKind::F32),
    ("pid_rate", "yaw_ki", ParamKind::F32),
    ("pid_rate", "yaw_kd", ParamKind::F32),
    ("pid_attitude", "roll_kp", ParamKind::F32),
    ("pid_attitude", "pitch_kp", ParamKind::F32),
    ("pid_attitude", "yaw_kp", ParamKind::F32),
    // drivers/src/ledring12.c and health.c.
    ("ring", "effect", ParamKind::U8),
    ("health", "startPropTest", ParamKind::U8),
];

/// One parameter to push.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamSetting {
    /// Group, e.g. `locSrv`.
    pub group: String,
    /// Name, e.g. `extPosStdDev`.
    pub name: String,
    /// Value, typed per [`KNOWN_PARAMS`].
    pub value: ParamValue,
}

impl ParamSetting {
    /// `group.name`.
    pub fn full_name(&self) -> String {
        format!("{}.{}", self.group, self.name)
    }
}

fn param_error(name: &str, reason: impl Into<String>) -> LinkError {
    LinkError::Param {
        name: name.to_string(),
        reason: reason.into(),
    }
}

/// Parses a parameter file: one TOML table per group, one key per parameter. Unknown
/// groups or names, wrong types and out-of-range values are errors naming the key.
pub fn parse_params(text: &str) -> Result<Vec<ParamSetting>, LinkError> {
    let doc: BTreeMap<String, toml::Value> =
        toml::from_str(text).map_err(|e| param_error("(file)", e.message().to_string()))?;
    let mut out = Vec::new();
    for (group, table) in &doc {
        let toml::Value::Table(table) = table else {
            return Err(param_error(
                group,
                "expected a table [group] of name = value",
            ));
        };
        for (name, value) in table {
            let full = format!("{group}.{name}");
            let kind = KNOWN_PARAMS
                .iter()
                .find(|(g, n, _)| g == group && n == name)
                .map(|(_, _, k)| *k)
                .ok_or_else(|| {
                    let in_group: Vec<&str> = KNOWN_PARAMS
                        .iter()
                        .filter(|(g, ..)| g == group)
                        .map(|(_, n, _)| *n)
                        .collect();
                    let hint = if in_group.is_empty() {
                        format!("no known group `{group}`")
                    } else {
                        format!("known in `{group}`: {}", in_group.join(", "))
                    };
                    param_error(&full, format!("unknown Crazyflie parameter ({hint})"))
                })?;
            out.push(ParamSetting {
                group: group.clone(),
                name: name.clone(),
                value: typed_value(&full, kind, value)?,
            });
        }
    }
    Ok(out)
}

fn typed_value(full: &str, kind: ParamKind, value: &toml::Value) -> Result<ParamValue, LinkError> {
    let int = || {
        value
            .as_integer()
            .ok_or_else(|| param_error(full, "expected an integer"))
    };
    let out_of_range = |v: i64| param_error(full, format!("{v} out of range for {kind:?}"));
    Ok(match kind {
        ParamKind::U8 => {
            let v = int()?;
            ParamValue::U8(u8::try_from(v).map_err(|_| out_of_range(v))?)
        }
        ParamKind::U16 => {
            let v = int()?;
            ParamValue::U16(u16::try_from(v).map_err(|_| out_of_range(v))?)
        }
        ParamKind::U32 => {
            let v = int()?;
            ParamValue::U32(u32::try_from(v).map_err(|_| out_of_range(v))?)
        }
        ParamKind::F32 => {
            let v = value
                .as_float()
                .or_else(|| value.as_integer().map(|i| i as f64))
                .ok_or_else(|| param_error(full, "expected a number"))?;
            if !v.is_finite() {
                return Err(param_error(full, "must be finite"));
            }
            ParamValue::F32(v as f32)
        }
    })
}

fn kind_of(value: ParamValue) -> ParamKind {
    match value {
        ParamValue::U8(_) => ParamKind::U8,
        ParamValue::U16(_) => ParamKind::U16,
        ParamValue::U32(_) => ParamKind::U32,
        ParamValue::F32(_) => ParamKind::F32,
    }
}

/// CRTP protocol versions crazyflie-lib 0.8.2 accepts (`MIN_SUPPORTED_PROTOCOL_VERSION`,
/// `MAX_SUPPORTED_PROTOCOL_VERSION`; it refuses others at connect, after our push would
/// already have written parameters, so the push checks first).
pub const SUPPORTED_PROTOCOL_VERSIONS: std::ops::RangeInclusive<i32> = 12..=13;
/// The oldest CRTP protocol version flown, on the links of our own (UDP, the in-process
/// SITL): release 2025.09, the first with the generic "manual" setpoint (type 11,
/// bitcraze/crazyflie-firmware f45d6bc, 2025-04-01) that carries the ground's rate and
/// angle commands, each packet saying which. Older firmware (CrazySim's fork at 7 has
/// setpoint types 0–7 only) would take them for nothing, and stay on the floor: it is
/// refused. Firmware older than [`crtp::SUPERVISOR_PORT_SINCE_PROTOCOL`] (2025.09 and
/// 2025.12 speak 10) is armed and stopped by the older paths
/// ([`crtp::SafetyPaths::Legacy`]).
pub const OLDEST_PROTOCOL_VERSION: i32 = 10;
/// The CRTP protocol versions the links of our own speak.
pub const OWN_LINK_PROTOCOL_VERSIONS: std::ops::RangeInclusive<i32> = OLDEST_PROTOCOL_VERSION..=13;

/// How a push went.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PushReport {
    /// The CRTP protocol version the drone reported before anything was written.
    pub protocol_version: i32,
    /// Parameters in the drone's TOC.
    pub toc_size: u16,
    /// Parameters written and confirmed.
    pub written: Vec<String>,
    /// Requests sent again after no reply.
    pub retries: u32,
    /// TOC items asked of the drone (0 when the TOC came from the cache).
    pub toc_items_downloaded: u16,
    /// Whether the TOC came from the cache (`None`: no cache was given).
    pub toc_cache_hit: Option<bool>,
}

/// Timing of the push client.
#[derive(Debug, Clone, Copy)]
pub struct PushTiming {
    /// Wait for a reply before resending, s.
    pub reply_timeout_s: f64,
    /// Sends of one request before giving up.
    pub attempts: u32,
}

impl Default for PushTiming {
    fn default() -> Self {
        Self {
            reply_timeout_s: 0.05,
            attempts: 20,
        }
    }
}

/// The request/reply client of one push: the link, the clock, the timing and the
/// count of resends so far.
struct Exchanger<'a> {
    link: &'a mut dyn Link,
    wait: &'a mut dyn FnMut() -> f64,
    timing: PushTiming,
    retries: u32,
}

impl<'a> Exchanger<'a> {
    fn new(link: &'a mut dyn Link, wait: &'a mut dyn FnMut() -> f64, timing: PushTiming) -> Self {
        Self {
            link,
            wait,
            timing,
            retries: 0,
        }
    }

    /// The supervisor's state bitfield.
    fn supervisor_state(&mut self) -> Result<u16, LinkError> {
        self.ask(
            &crtp::supervisor_state_request(),
            "supervisor state",
            crtp::parse_supervisor_state,
        )
    }

    /// The supervisor's state bitfield, asked every [`SUPERVISOR_POLL_S`] until `done`
    /// holds of it or `within_s` has passed; the last answer either way.
    fn supervisor_state_until(
        &mut self,
        done: impl Fn(u16) -> bool,
        within_s: f64,
    ) -> Result<u16, LinkError> {
        let since = (self.wait)();
        let mut state = self.supervisor_state()?;
        while !done(state) && (self.wait)() - since < within_s {
            self.pause(SUPERVISOR_POLL_S);
            state = self.supervisor_state()?;
        }
        Ok(state)
    }

    /// Lets `s` seconds pass on the exchange's clock.
    fn pause(&mut self, s: f64) {
        let from = (self.wait)();
        while (self.wait)() - from < s {}
    }

    /// The drone's CRTP protocol version, asked and noted on the link (it decides the
    /// drone's [`crtp::SafetyPaths`]).
    fn protocol_version(&mut self) -> Result<i32, LinkError> {
        let version = self.ask(
            &crtp::protocol_version_request(),
            "CRTP protocol version",
            crtp::parse_protocol_version,
        )?;
        self.link.note_protocol_version(version);
        Ok(version)
    }

    /// Sends `request` until `accept` picks a reply out of the incoming packets. `wait`
    /// lets time pass (sleeps, or advances a simulator) and returns the new time.
    fn exchange<T>(
        &mut self,
        request: &Packet,
        what: &str,
        accept: &mut dyn FnMut(&Decoded) -> Option<T>,
    ) -> Result<T, LinkError> {
        let bytes = request.to_bytes();
        let mut now = (self.wait)();
        for attempt in 0..self.timing.attempts {
            if attempt > 0 {
                self.retries += 1;
            }
            self.link.send(now, &bytes)?;
            let deadline = now + self.timing.reply_timeout_s;
            while now < deadline {
                now = (self.wait)();
                for reply in self.link.receive(now)? {
                    if let Some(v) = Packet::decode(&reply).ok().as_ref().and_then(&mut *accept) {
                        return Ok(v);
                    }
                }
            }
        }
        Err(LinkError::Timeout(what.to_string()))
    }

    /// Exchanges `request` for the first reply `parse` reads (a platform or supervisor
    /// packet).
    fn ask<T>(
        &mut self,
        request: &Packet,
        what: &str,
        parse: fn(&Packet) -> Option<T>,
    ) -> Result<T, LinkError> {
        self.exchange(request, what, &mut |d| match d {
            Decoded::Other(p) => parse(p),
            _ => None,
        })
    }

    /// Encodes a TOC request and exchanges it.
    fn toc<T>(
        &mut self,
        request: ParamToc,
        what: &str,
        accept: &mut dyn FnMut(&Decoded) -> Option<T>,
    ) -> Result<T, LinkError> {
        let packet = request.encode().map_err(|e| LinkError::Io(e.to_string()))?;
        self.exchange(&packet, what, accept)
    }
}

/// The supervisor's state bitfield (`supervisor.info` bits), asked over `link`.
pub fn supervisor_state(
    link: &mut dyn Link,
    wait: &mut dyn FnMut() -> f64,
    timing: PushTiming,
) -> Result<u16, LinkError> {
    Exchanger::new(link, wait, timing).supervisor_state()
}

/// Latches the drone's emergency stop (`groundstation stop`): asks its protocol version
/// (which says by which path it takes the stop), sends the stop a few times (it has no
/// reply; the firmware takes the first and stays locked until a reboot), then asks the
/// supervisor's state to confirm the lock. Returns the state bits; `None` from a firmware
/// older than the supervisor port, which has no state to ask (the stop went by the
/// localization port's older path).
pub fn emergency_stop(
    link: &mut dyn Link,
    wait: &mut dyn FnMut() -> f64,
    timing: PushTiming,
) -> Result<Option<u16>, LinkError> {
    let version = Exchanger::new(link, wait, timing).protocol_version()?;
    let paths = crtp::SafetyPaths::for_protocol(version);
    let stop = paths.emergency_stop().to_bytes();
    for _ in 0..EMERGENCY_STOP_SENDS {
        let now = wait();
        link.send(now, &stop)?;
    }
    if paths == crtp::SafetyPaths::Legacy {
        return Ok(None);
    }
    // The supervisor acts on it at its next 25 Hz tick and locks one tick later; a
    // landed drone only once its 3 s landing timeout has reset it.
    let state = Exchanger::new(link, wait, timing).supervisor_state_until(
        |state| state & crtp::supervisor_bits::LOCKED != 0,
        EMERGENCY_STOP_CONFIRM_S,
    )?;
    if state & crtp::supervisor_bits::LOCKED == 0 {
        return Err(LinkError::Io(format!(
            "emergency stop sent, but the supervisor did not report locked within {EMERGENCY_STOP_CONFIRM_S} s (state bits {state:#06x})"
        )));
    }
    Ok(Some(state))
}

/// How long `emergency_stop` waits for the lock to show, s: a landed supervisor takes
/// the stop only after its 3 s landing timeout (`supervisor_state_machine.c`).
const EMERGENCY_STOP_CONFIRM_S: f64 = 4.0;

/// Sends of the emergency stop, one per `wait`.
const EMERGENCY_STOP_SENDS: usize = 5;

/// Asks the supervisor whether the drone can fly (`supervisor.info` bits over port 9):
/// a locked, crashed or tumbled drone is refused with the reason; one that needs an
/// arming request (CF2.1 Brushless, Bolt) gets it, and is refused if arming fails.
fn check_supervisor(ex: &mut Exchanger<'_>) -> Result<(), LinkError> {
    use crtp::supervisor_bits as bit;
    // A Crazyflie just started has not run its supervisor yet (the stabilizer waits for
    // the gyro calibration, about a second at rest) and then needs three of its 25 Hz
    // ticks to pass its checks and arm: until one of these bits shows, it is still
    // getting ready, and is asked again.
    let settled = bit::CAN_ARM | bit::ARMED | bit::LOCKED | bit::CRASHED | bit::TUMBLED;
    let state = ex.supervisor_state_until(|state| state & settled != 0, PREFLIGHT_WAIT_S)?;
    if state & settled == 0 {
        return Err(LinkError::CannotFly {
            reason: format!(
                "its pre-flight checks did not pass within {PREFLIGHT_WAIT_S} s (supervisor state bits {state:#06x}: sensors still calibrating? keep it still and level); nothing was written to it"
            ),
        });
    }
    let refuse = |reason: &str| {
        Err(LinkError::CannotFly {
            reason: format!(
                "{reason} (supervisor state bits {state:#06x}); nothing was written to it"
            ),
        })
    };
    if state & bit::LOCKED != 0 {
        return refuse("supervisor locked (an emergency stop or a cut in flight): reboot it");
    }
    if state & (bit::CRASHED | bit::TUMBLED) != 0 {
        return refuse("crashed or tumbled: set it upright, then recover or reboot it");
    }
    if state & bit::ARMED == 0 {
        if state & bit::AUTO_ARM != 0 {
            return refuse("not armed although it arms itself");
        }
        let armed = ex.ask(
            &crtp::SafetyPaths::Supervisor.arming_request(true),
            "arming request",
            crtp::parse_arm_reply,
        )?;
        if !armed {
            return refuse("the arming request was refused");
        }
    }
    Ok(())
}

/// A firmware without the supervisor port has no state bits to ask: it is asked to arm
/// on the platform port, again every [`SUPERVISOR_POLL_S`] while it refuses (it grants
/// arming only once its pre-flight checks pass, `supervisorRequestArming`; one that is
/// armed already says yes), for up to [`PREFLIGHT_WAIT_S`]. A locked or crashed one
/// shows only once it is told to fly.
fn arm_by_the_platform_port(ex: &mut Exchanger<'_>) -> Result<(), LinkError> {
    let request = crtp::SafetyPaths::Legacy.arming_request(true);
    let what = "arming request (platform port)";
    let since = (ex.wait)();
    while !ex.ask(&request, what, crtp::parse_arm_reply)? {
        if (ex.wait)() - since >= PREFLIGHT_WAIT_S {
            return Err(LinkError::CannotFly {
                reason: format!("it refused to arm for {PREFLIGHT_WAIT_S} s (a firmware older than the supervisor port, asked on the platform port: sensors still calibrating? keep it still and level); nothing was written to it"),
            });
        }
        ex.pause(SUPERVISOR_POLL_S);
    }
    Ok(())
}

/// How long a drone still in its pre-flight checks is waited for, s.
const PREFLIGHT_WAIT_S: f64 = 5.0;
/// How often the supervisor's state is asked while it is waited for, s.
const SUPERVISOR_POLL_S: f64 = 0.1;

/// Checks the drone (its CRTP protocol version, then its supervisor: locked, crashed,
/// not armed) before anything is written, then downloads the TOC and writes
/// every setting, confirming each by its echo.
pub fn push_params(
    link: &mut dyn Link,
    settings: &[ParamSetting],
    wait: &mut dyn FnMut() -> f64,
    timing: PushTiming,
) -> Result<PushReport, LinkError> {
    push_params_cached(link, settings, wait, timing, None)
}

/// A parameter TOC: (group, name) → (id, type byte).
type ParamTocMap = BTreeMap<(String, String), (u16, u8)>;

/// crazyflie-lib's name for a parameter type byte's low nibble (`param.rs`,
/// `ParamItemInfo::try_from`: the serde names of its `ValueType`).
const CACHE_TYPE_NAMES: [(u8, &str); 11] = [
    (0x08, "U8"),
    (0x09, "U16"),
    (0x0A, "U32"),
    (0x0B, "U64"),
    (0x00, "I8"),
    (0x01, "I16"),
    (0x02, "I32"),
    (0x03, "I64"),
    (0x05, "F16"),
    (0x06, "F32"),
    (0x07, "F64"),
];
/// Read-only and extended-type bits of a parameter type byte (`param.h`, as
/// crazyflie-lib's `param.rs` reads them).
const PARAM_READ_ONLY: u8 = 0x40;
const PARAM_EXTENDED: u8 = 0x10;

/// A parameter TOC as crazyflie-lib caches it: `"group.name": [id, {"item_type": …,
/// "writable": …, "has_extended_type": …}]`.
fn toc_to_cache(toc: &ParamTocMap) -> Option<String> {
    let mut map = serde_json::Map::new();
    for ((group, name), &(id, type_byte)) in toc {
        let (_, item_type) = CACHE_TYPE_NAMES
            .iter()
            .find(|(code, _)| *code == type_byte & 0x0F)?;
        map.insert(
            format!("{group}.{name}"),
            serde_json::json!([id, {
                "item_type": item_type,
                "writable": type_byte & PARAM_READ_ONLY == 0,
                "has_extended_type": type_byte & PARAM_EXTENDED != 0,
            }]),
        );
    }
    serde_json::to_string(&map).ok()
}

/// The TOC back from crazyflie-lib's cache format; `None` if it is not that.
fn toc_from_cache(text: &str) -> Option<ParamTocMap> {
    let value: serde_json::Value = serde_json::from_str(text).ok()?;
    let mut toc = BTreeMap::new();
    for (full, item) in value.as_object()? {
        let (group, name) = full.split_once('.')?;
        let id = u16::try_from(item.get(0)?.as_u64()?).ok()?;
        let info = item.get(1)?;
        let type_name = info.get("item_type")?.as_str()?;
        let (code, _) = CACHE_TYPE_NAMES.iter().find(|(_, n)| *n == type_name)?;
        let mut type_byte = *code;
        if !info.get("writable")?.as_bool()? {
            type_byte |= PARAM_READ_ONLY;
        }
        if info
            .get("has_extended_type")
            .and_then(serde_json::Value::as_bool)
            == Some(true)
        {
            type_byte |= PARAM_EXTENDED;
        }
        toc.insert((group.to_owned(), name.to_owned()), (id, type_byte));
    }
    Some(toc)
}

/// The checks a push makes before anything is written: the drone's CRTP protocol
/// version, which the link notes (even a refused one; it decides the drone's [`crtp::SafetyPaths`]; a flight
/// with nothing to push assumes the supervisor port's), then its supervisor (locked,
/// crashed, not armed), or its arming on the platform port where it has no supervisor
/// port. Returns the protocol version.
fn check_before_writing(ex: &mut Exchanger<'_>) -> Result<i32, LinkError> {
    let protocol_version = ex.protocol_version()?;
    let spoken = ex.link.protocol_versions();
    if !spoken.contains(&protocol_version) {
        return Err(LinkError::ProtocolVersion {
            found: protocol_version,
            min: *spoken.start(),
            max: *spoken.end(),
        });
    }
    match crtp::SafetyPaths::for_protocol(protocol_version) {
        crtp::SafetyPaths::Supervisor => check_supervisor(ex)?,
        crtp::SafetyPaths::Legacy => arm_by_the_platform_port(ex)?,
    }
    Ok(protocol_version)
}

/// [`push_params`] with the parameter TOC looked up in `cache` by its CRC first, and
/// stored there after a download, in crazyflie-lib's format (so crazyflie-lib, asked
/// next on the same connection, finds it too).
pub fn push_params_cached(
    link: &mut dyn Link,
    settings: &[ParamSetting],
    wait: &mut dyn FnMut() -> f64,
    timing: PushTiming,
    cache: Option<&DiskTocCache>,
) -> Result<PushReport, LinkError> {
    let mut ex = Exchanger::new(link, wait, timing);
    let protocol_version = check_before_writing(&mut ex)?;
    let (count, crc) = ex.toc(ParamToc::GetInfo, "param TOC info", &mut |d| match d {
        Decoded::ParamToc(ParamToc::Info { count, crc }) => Some((*count, *crc)),
        _ => None,
    })?;
    let key = toc_key(crc);
    let cached = cache
        .and_then(|c| c.get(&key))
        .and_then(|text| toc_from_cache(&text));
    let toc_cache_hit = cache.map(|_| cached.is_some());
    let mut toc_items_downloaded = 0;
    let toc = match cached {
        Some(toc) => toc,
        None => {
            let toc = download_toc(&mut ex, count)?;
            toc_items_downloaded = count;
            if let (Some(cache), Some(text)) = (cache, toc_to_cache(&toc)) {
                cache.store(&key, &text);
            }
            toc
        }
    };
    let mut written = Vec::with_capacity(settings.len());
    for s in settings {
        let full = s.full_name();
        let (id, type_byte) = *toc
            .get(&(s.group.clone(), s.name.clone()))
            .ok_or_else(|| param_error(&full, "not in this Crazyflie's parameter TOC"))?;
        if ParamKind::from_type_byte(type_byte) != Some(kind_of(s.value)) {
            return Err(param_error(
                &full,
                format!(
                    "the drone declares type byte {type_byte:#04x}, we send {:?}",
                    kind_of(s.value)
                ),
            ));
        }
        if type_byte & 0x40 != 0 {
            return Err(param_error(&full, "read-only on this Crazyflie"));
        }
        let request = crtp::param_write(id, s.value);
        let expected = request.payload()[2..].to_vec();
        ex.exchange(&request, &format!("write of {full}"), &mut |d| match d {
            Decoded::ParamWrite { id: got, value } if *got == id && *value == expected => Some(()),
            _ => None,
        })?;
        written.push(full);
    }
    Ok(PushReport {
        protocol_version,
        toc_size: count,
        written,
        retries: ex.retries,
        toc_items_downloaded,
        toc_cache_hit,
    })
}

/// Asks the drone for each of the `count` TOC items.
fn download_toc(ex: &mut Exchanger<'_>, count: u16) -> Result<ParamTocMap, LinkError> {
    let mut toc = BTreeMap::new();
    for id in 0..count {
        let item = ex.toc(
            ParamToc::GetItem { id },
            "param TOC item",
            &mut |d| match d {
                Decoded::ParamToc(ParamToc::Item {
                    id: got,
                    type_byte,
                    group,
                    name,
                }) if *got == id => Some(Some((group.clone(), name.clone(), *type_byte))),
                Decoded::ParamToc(ParamToc::NoSuchItem) => Some(None),
                _ => None,
            },
        )?;
        if let Some((group, name, type_byte)) = item {
            toc.insert((group, name), (id, type_byte));
        }
    }
    Ok(toc)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;

    #[test]
    fn shipped_parameter_file_is_known_and_typed() {
        let settings = parse_params(DEFAULT_PARAMS_TOML).expect("shipped file parses");
        assert!(!settings.is_empty());
        assert!(settings
            .iter()
            .any(|s| s.full_name() == "locSrv.extPosStdDev" && s.value == ParamValue::F32(0.01)));
    }

    #[test]
    fn the_param_toc_round_trips_through_crazyflie_libs_cache_format() {
        let mut toc = ParamTocMap::new();
        toc.insert(("flightmode".into(), "stabModeRoll".into()), (0, 0x08));
        toc.insert(("locSrv".into(), "extPosStdDev".into()), (3, 0x06));
        toc.insert(
            ("gsfs".into(), "handoverMs".into()),
            (9, 0x09 | PARAM_READ_ONLY),
        );
        let text = toc_to_cache(&toc).unwrap();
        // crazyflie-lib's serde of `BTreeMap<String, (u16, ParamItemInfo)>`.
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(
            v["locSrv.extPosStdDev"],
            serde_json::json!([3, {"item_type": "F32", "writable": true, "has_extended_type": false}])
        );
        assert_eq!(v["gsfs.handoverMs"][1]["writable"], false);
        assert_eq!(toc_from_cache(&text), Some(toc));
        assert_eq!(toc_from_cache("not json"), None);
        assert_eq!(
            toc_from_cache("{\"a.b\": [1, {\"item_type\": \"X\"}]}"),
            None
        );
    }

    #[test]
    fn unknown_names_and_bad_values_are_clear_errors() {
        let err = parse_params("[locSrv]\nextPosStdDv = 0.01\n")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("locSrv.extPosStdDv") && err.contains("extPosStdDev"),
            "{err}"
        );
        let err = parse_params("[nosuch]\nx = 1\n").unwrap_err().to_string();
        assert!(err.contains("no known group"), "{err}");
        let err = parse_params("[flightmode]\nstabModeRoll = 300\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("out of range"), "{err}");
        let err = parse_params("[flightmode]\nstabModeRoll = 0.5\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("integer"), "{err}");
    }
}
