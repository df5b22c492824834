//! What the emulated firmware answers a connecting crazyflie-lib client besides the
//! platform, parameter and supervisor ports: the log port, the memory port and the
//! console. Followed from bitcraze/crazyflie-firmware at commit 2a18fc2:
//! `src/modules/src/log.c` (TOC info and items v2, the CRC chained over the TOC entries
//! with `crc32CalculateBuffer` of `src/utils/src/crc32.c`, the control channel's create,
//! append, delete, start, stop and reset and their errno answers, data packets of block
//! id, 3-byte millisecond timestamp and values, `LOG_MAX_BLOCKS`, `LOG_MAX_OPS`,
//! `LOG_MAX_LEN`), `src/modules/interface/log.h` (type numbers and flags),
//! `src/modules/src/crtp_mem.c` (the number of memories), `src/modules/src/console.c`
//! (text cut into packets at a newline or at 30 bytes) with `src/utils/interface/debug.h`
//! (`DEBUG_PRINT` prefixes the module name and ": "), and the lines printed by
//! `src/modules/src/system.c`, `src/modules/src/supervisor.c` and the failsafe app
//! (`firmware-config/app_failsafe/src/app_failsafe.c`). The variables offered are
//! declared in `pm_stm32f4.c` (`pm.vbat`), `stabilizer.c` (`stateEstimate.x/y/z`),
//! `supervisor.c` (`supervisor.info`, `sys.canfly/isFlying/isTumbled`) and the app
//! (`gsfs.phase/handovers`), with the types and `LOG_CORE` flags declared there.
//!
//! Reduced emulation: no memories are declared (the memory count is 0, so a client reads
//! none), memory-address log variables (id 0xFFFF) are refused with `ENOENT`, and the
//! single-shot start (period 0) emits one packet at the next control step.

use crate::link::crtp::{Packet, CRTP_MAX_DATA_SIZE, PORT_CONSOLE, PORT_LOG, PORT_MEM};

/// Log TOC channel (`log.c`, `TOC_CH`).
pub const LOG_CHANNEL_TOC: u8 = 0;
/// Log control channel (`log.c`, `CONTROL_CH`).
pub const LOG_CHANNEL_CONTROL: u8 = 1;
/// Log data channel (`log.c`, `LOG_CH`).
pub const LOG_CHANNEL_DATA: u8 = 2;
/// TOC item request/answer, v2 (`log.c`, `CMD_GET_ITEM_V2`).
pub const LOG_CMD_GET_ITEM_V2: u8 = 2;
/// TOC info request/answer, v2 (`log.c`, `CMD_GET_INFO_V2`).
pub const LOG_CMD_GET_INFO_V2: u8 = 3;
/// Control commands (`log.c`, `CONTROL_*`).
pub const LOG_CONTROL_DELETE_BLOCK: u8 = 2;
/// Start with the period in 10 ms units (`log.c`, `CONTROL_START_BLOCK`).
pub const LOG_CONTROL_START_BLOCK: u8 = 3;
/// `log.c`, `CONTROL_STOP_BLOCK`.
pub const LOG_CONTROL_STOP_BLOCK: u8 = 4;
/// `log.c`, `CONTROL_RESET`.
pub const LOG_CONTROL_RESET: u8 = 5;
/// `log.c`, `CONTROL_CREATE_BLOCK_V2`.
pub const LOG_CONTROL_CREATE_BLOCK_V2: u8 = 6;
/// `log.c`, `CONTROL_APPEND_BLOCK_V2`.
pub const LOG_CONTROL_APPEND_BLOCK_V2: u8 = 7;
/// Start with a 16-bit period in ms (`log.c`, `CONTROL_START_BLOCK_V2`).
pub const LOG_CONTROL_START_BLOCK_V2: u8 = 8;
/// Blocks at most (`log.c`, `LOG_MAX_BLOCKS`).
pub const LOG_MAX_BLOCKS: usize = 16;
/// Variables over all blocks at most (`log.c`, `LOG_MAX_OPS`).
pub const LOG_MAX_OPS: usize = 128;
/// Value bytes in one block (`log.c`, `LOG_MAX_LEN`: 30 less block id and timestamp).
pub const LOG_MAX_LEN: usize = 26;
/// Log types (`log.h`, `LOG_UINT8` … `LOG_FLOAT`).
pub const LOG_UINT8: u8 = 1;
/// `log.h`, `LOG_UINT16`.
pub const LOG_UINT16: u8 = 2;
/// `log.h`, `LOG_UINT32`.
pub const LOG_UINT32: u8 = 3;
/// `log.h`, `LOG_INT8`.
pub const LOG_INT8: u8 = 4;
/// `log.h`, `LOG_INT16`.
pub const LOG_INT16: u8 = 5;
/// `log.h`, `LOG_INT32`.
pub const LOG_INT32: u8 = 6;
/// `log.h`, `LOG_FLOAT`.
pub const LOG_FLOAT: u8 = 7;
/// `log.h`, `LOG_FP16`.
pub const LOG_FP16: u8 = 8;
/// Type bits of a TOC entry (`log.c`, `LOG_TYPE_MASK`).
const LOG_TYPE_MASK: u8 = 0x0F;
/// Flags of a TOC entry (`log.h`): core variable, group start/stop markers.
const LOG_CORE: u8 = 0x20;
const LOG_GROUP: u8 = 0x80;
const LOG_START: u8 = 1;
/// Marks a memory-address variable in an append request (`log.c`, `0xFFFFul`).
const LOG_MEMORY_VARIABLE_ID: u16 = 0xFFFF;
/// errno answers (newlib `errno.h`, as the firmware is built): no such block or
/// variable, block too long, unknown command, out of blocks/ops, block id taken.
pub const ENOENT: u8 = 2;
/// newlib `E2BIG`.
pub const E2BIG: u8 = 7;
/// newlib `ENOEXEC`.
pub const ENOEXEC: u8 = 8;
/// newlib `ENOMEM`.
pub const ENOMEM: u8 = 12;
/// newlib `EEXIST`.
pub const EEXIST: u8 = 17;
/// Memory settings channel and its count request (`crtp_mem.c`, `MEM_SETTINGS_CH`,
/// `MEM_CMD_GET_NBR`).
pub const MEM_CHANNEL_SETTINGS: u8 = 0;
/// `crtp_mem.c`, `MEM_CMD_GET_NBR`.
pub const MEM_CMD_GET_NBR: u8 = 1;
/// Memories this emulation declares (reduced: none; real firmware lists its EEPROM,
/// decks' one-wire memories and more).
const MEMORY_COUNT: u8 = 0;
/// Console channel (`console.c`, `CRTP_HEADER(CRTP_PORT_CONSOLE, 0)`).
const CONSOLE_CHANNEL: u8 = 0;
/// Device type name of a CF2.1 (`platform_cf2.c`, `deviceTypeName`).
const DEVICE_TYPE_NAME: &str = "Crazyflie 2.1";

/// Whether a port is served here (log, memory, console).
pub(crate) fn serves(port: u8) -> bool {
    matches!(port, PORT_LOG | PORT_MEM | PORT_CONSOLE)
}

/// The firmware state the log variables read, at one control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LogSample {
    /// `pm.vbat`, V.
    pub battery_v: f64,
    /// `supervisor.info`: the bitfield the supervisor port answers.
    pub supervisor_info: u16,
    /// `sys.canfly`, `sys.isFlying`, `sys.isTumbled`.
    pub can_fly: bool,
    /// See `can_fly`.
    pub flying: bool,
    /// See `can_fly`.
    pub tumbled: bool,
    /// Supervisor locked (for its console line).
    pub locked: bool,
    /// `stateEstimate.x/y/z`, m.
    pub estimate_m: [f64; 3],
    /// `gsfs.phase` and `gsfs.handovers` (with the app).
    pub app: Option<(u8, u32)>,
    /// Whether the ground has sent anything yet (the console waits for a link).
    pub link_up: bool,
}

/// One TOC entry: a group marker or a variable.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TocEntry {
    /// `type` byte as declared (flags included).
    type_byte: u8,
    /// Variable or group name (a stop marker's is `stop_GROUP`, as `LOG_GROUP_STOP`).
    name: &'static str,
    /// What a variable reads (`None` for group markers).
    read: Option<Read>,
}

/// Which sample field a variable reads.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Read {
    Vbat,
    SupervisorInfo,
    CanFly,
    IsFlying,
    IsTumbled,
    Estimate(usize),
    AppPhase,
    AppHandovers,
}

impl Read {
    fn value(self, s: &LogSample) -> f64 {
        match self {
            Self::Vbat => s.battery_v,
            Self::SupervisorInfo => f64::from(s.supervisor_info),
            Self::CanFly => f64::from(u8::from(s.can_fly)),
            Self::IsFlying => f64::from(u8::from(s.flying)),
            Self::IsTumbled => f64::from(u8::from(s.tumbled)),
            Self::Estimate(i) => s.estimate_m[i],
            Self::AppPhase => s.app.map_or(0.0, |(p, _)| f64::from(p)),
            Self::AppHandovers => s.app.map_or(0.0, |(_, h)| f64::from(h)),
        }
    }
}

/// The log TOC in declaration order, group markers included (they enter the CRC).
fn log_toc(with_app: bool) -> Vec<TocEntry> {
    let group = |name, start| TocEntry {
        type_byte: LOG_GROUP | if start { LOG_START } else { 0 },
        name,
        read: None,
    };
    let var = |type_byte, name, read| TocEntry {
        type_byte,
        name,
        read: Some(read),
    };
    let mut toc = vec![
        group("pm", true),
        var(LOG_FLOAT | LOG_CORE, "vbat", Read::Vbat),
        group("stop_pm", false),
        group("stateEstimate", true),
        var(LOG_FLOAT | LOG_CORE, "x", Read::Estimate(0)),
        var(LOG_FLOAT | LOG_CORE, "y", Read::Estimate(1)),
        var(LOG_FLOAT | LOG_CORE, "z", Read::Estimate(2)),
        group("stop_stateEstimate", false),
        group("sys", true),
        var(LOG_UINT8 | LOG_CORE, "canfly", Read::CanFly),
        var(LOG_UINT8 | LOG_CORE, "isFlying", Read::IsFlying),
        var(LOG_UINT8 | LOG_CORE, "isTumbled", Read::IsTumbled),
        group("stop_sys", false),
        group("supervisor", true),
        var(LOG_UINT16, "info", Read::SupervisorInfo),
        group("stop_supervisor", false),
    ];
    if with_app {
        toc.extend([
            group("gsfs", true),
            var(LOG_UINT8, "phase", Read::AppPhase),
            var(LOG_UINT32, "handovers", Read::AppHandovers),
            group("stop_gsfs", false),
        ]);
    }
    toc
}

/// CRC-32 (reflected polynomial 0xEDB88320, initial and final XOR 0xFFFFFFFF:
/// `crc32.c`).
pub(crate) fn crc32(bytes: &[u8]) -> u32 {
    let mut crc: u32 = 0xFFFF_FFFF;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            let mask = (crc & 1).wrapping_neg();
            crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
        }
    }
    !crc
}

/// The TOC hash as `logInit` chains it: for each entry, the CRC of the previous CRC
/// (4 bytes, little-endian), the entry's type byte and its name.
fn toc_crc(toc: &[TocEntry]) -> u32 {
    toc.iter().fold(0, |crc, e| {
        let mut buf = crc.to_le_bytes().to_vec();
        buf.push(e.type_byte);
        buf.extend_from_slice(e.name.as_bytes());
        crc32(&buf)
    })
}

/// Bytes of a log type (`log.c`, `typeLength`); `None` for a type it does not know.
fn type_length(log_type: u8) -> Option<usize> {
    match log_type {
        LOG_UINT8 | LOG_INT8 => Some(1),
        LOG_UINT16 | LOG_INT16 | LOG_FP16 => Some(2),
        LOG_UINT32 | LOG_INT32 | LOG_FLOAT => Some(4),
        _ => None,
    }
}

/// `value` as log type `log_type`, little-endian (`logRunBlock`: integers are cast,
/// floats stored as f32; FP16 as half precision).
#[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // C casts
fn encode_value(log_type: u8, value: f64) -> Vec<u8> {
    match log_type {
        LOG_UINT8 => vec![value as u8],
        LOG_INT8 => (value as i8).to_le_bytes().to_vec(),
        LOG_UINT16 => (value as u16).to_le_bytes().to_vec(),
        LOG_INT16 => (value as i16).to_le_bytes().to_vec(),
        LOG_UINT32 => (value as u32).to_le_bytes().to_vec(),
        LOG_INT32 => (value as i32).to_le_bytes().to_vec(),
        LOG_FP16 => f32_to_f16(value as f32).to_le_bytes().to_vec(),
        _ => (value as f32).to_le_bytes().to_vec(),
    }
}

/// IEEE half precision of `v` (truncating the mantissa; enough for telemetry).
fn f32_to_f16(v: f32) -> u16 {
    let bits = v.to_bits();
    let sign = ((bits >> 16) & 0x8000) as u16;
    let exp = ((bits >> 23) & 0xFF) as i32 - 127 + 15;
    let mant = ((bits >> 13) & 0x3FF) as u16;
    if v.is_nan() {
        sign | 0x7E00
    } else if exp >= 0x1F {
        sign | 0x7C00
    } else if exp <= 0 {
        sign
    } else {
        sign | ((exp as u16) << 10) | mant
    }
}

/// One variable of a block: the TOC variable index and the type it is logged as.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Op {
    variable: usize,
    log_type: u8,
}

/// A log block (`struct log_block`).
#[derive(Debug, Clone, PartialEq)]
struct Block {
    id: u8,
    ops: Vec<Op>,
    /// Running with this period, s (its timer); `None` when stopped.
    period_s: Option<f64>,
    /// When it next sends, s.
    next_s: f64,
    /// A single-shot run is pending (start with period 0).
    single_shot: bool,
}

impl Block {
    fn length(&self) -> usize {
        self.ops
            .iter()
            .filter_map(|o| type_length(o.log_type))
            .sum()
    }
}

/// The log, memory and console services of the emulated firmware.
#[derive(Debug, Clone)]
pub(crate) struct Telemetry {
    toc: Vec<TocEntry>,
    /// Indices into `toc` of the variables, by variable id.
    variables: Vec<usize>,
    crc: u32,
    blocks: Vec<Block>,
    /// The firmware clock at the last packet or step, s (a started block's timer runs
    /// from it).
    now_s: f64,
    /// Console text not yet sent.
    console: String,
    previous: Option<LogSample>,
    requires_arming: bool,
}

impl Telemetry {
    /// The services of a firmware with or without the failsafe app; the boot lines
    /// (`system.c`, and the app's `appMain`) wait in the console buffer.
    pub(crate) fn new(with_app: bool, requires_arming: bool) -> Self {
        let toc = log_toc(with_app);
        let variables = toc
            .iter()
            .enumerate()
            .filter(|(_, e)| e.type_byte & LOG_GROUP == 0)
            .map(|(i, _)| i)
            .collect();
        let crc = toc_crc(&toc);
        let mut t = Self {
            toc,
            variables,
            crc,
            blocks: Vec::new(),
            now_s: 0.0,
            console: String::new(),
            previous: None,
            requires_arming,
        };
        t.print("SYS", "----------------------------");
        t.print("SYS", &format!("{DEVICE_TYPE_NAME} is up and running!"));
        if with_app {
            // The app prints its hand-over time from `appMain`; the default, as its
            // parameter declares.
            let ms = super::app::AppConfig::default().handover_ms;
            t.print(
                "GSFS",
                &format!("link-loss failsafe: hands over after {ms} ms of ground silence"),
            );
        }
        t
    }

    /// Number of log variables and the TOC's CRC (the TOC info answer).
    pub(crate) fn toc_info(&self) -> (u16, u32) {
        (
            u16::try_from(self.variables.len()).unwrap_or(u16::MAX),
            self.crc,
        )
    }

    /// Queues a console line as `DEBUG_PRINT` from module `module` prints it.
    pub(crate) fn print(&mut self, module: &str, line: &str) {
        self.console.push_str(module);
        self.console.push_str(": ");
        self.console.push_str(line);
        self.console.push('\n');
    }

    /// A packet for one of [`serves`]'s ports at `now_s`; the replies.
    pub(crate) fn receive(&mut self, now_s: f64, p: &Packet) -> Vec<Vec<u8>> {
        self.now_s = now_s;
        let reply = |port: u8, channel: u8, payload: Vec<u8>| {
            Packet::new(port, channel, payload)
                .map(|p| vec![p.to_bytes()])
                .unwrap_or_default()
        };
        match (p.port(), p.channel()) {
            (PORT_LOG, LOG_CHANNEL_TOC) => match self.toc_answer(p.payload()) {
                Some(payload) => reply(PORT_LOG, LOG_CHANNEL_TOC, payload),
                None => Vec::new(),
            },
            (PORT_LOG, LOG_CHANNEL_CONTROL) => {
                let Some(&command) = p.payload().first() else {
                    return Vec::new();
                };
                let ret = self.control(p.payload());
                // `logControlProcess` answers in the request's buffer: command, block
                // id, result.
                let id = p.payload().get(1).copied().unwrap_or(0);
                reply(PORT_LOG, LOG_CHANNEL_CONTROL, vec![command, id, ret])
            }
            (PORT_MEM, MEM_CHANNEL_SETTINGS) if p.payload().first() == Some(&MEM_CMD_GET_NBR) => {
                reply(
                    PORT_MEM,
                    MEM_CHANNEL_SETTINGS,
                    vec![MEM_CMD_GET_NBR, MEMORY_COUNT],
                )
            }
            _ => Vec::new(),
        }
    }

    /// `logTOCProcess`: the info or an item, v2; nothing for other commands.
    fn toc_answer(&self, payload: &[u8]) -> Option<Vec<u8>> {
        match *payload {
            [LOG_CMD_GET_INFO_V2, ..] => {
                let (count, crc) = self.toc_info();
                let mut out = vec![LOG_CMD_GET_INFO_V2];
                out.extend_from_slice(&count.to_le_bytes());
                out.extend_from_slice(&crc.to_le_bytes());
                out.push(LOG_MAX_BLOCKS as u8);
                out.push(LOG_MAX_OPS as u8);
                Some(out)
            }
            [LOG_CMD_GET_ITEM_V2, lo, hi, ..] => {
                let id = u16::from_le_bytes([lo, hi]);
                let Some(&index) = self.variables.get(usize::from(id)) else {
                    // Out of range: the command byte alone.
                    return Some(vec![LOG_CMD_GET_ITEM_V2]);
                };
                let group = self.toc[..index]
                    .iter()
                    .rev()
                    .find(|e| e.type_byte & LOG_GROUP != 0)
                    .filter(|e| e.type_byte & LOG_START != 0)
                    .map_or("", |e| e.name);
                let entry = self.toc[index];
                let mut out = vec![LOG_CMD_GET_ITEM_V2, lo, hi, entry.type_byte & LOG_TYPE_MASK];
                out.extend_from_slice(group.as_bytes());
                out.push(0);
                out.extend_from_slice(entry.name.as_bytes());
                out.push(0);
                Some(out)
            }
            _ => None,
        }
    }

    /// `logControlProcess`: runs a control command; the errno answer (0 = done).
    fn control(&mut self, payload: &[u8]) -> u8 {
        let id = payload.get(1).copied();
        match (payload.first().copied(), id) {
            (Some(LOG_CONTROL_RESET), _) => {
                self.blocks.clear();
                0
            }
            (Some(LOG_CONTROL_CREATE_BLOCK_V2), Some(id)) => {
                if self.blocks.iter().any(|b| b.id == id) {
                    return EEXIST;
                }
                if self.blocks.len() >= LOG_MAX_BLOCKS {
                    return ENOMEM;
                }
                self.blocks.push(Block {
                    id,
                    ops: Vec::new(),
                    period_s: None,
                    next_s: 0.0,
                    single_shot: false,
                });
                // As `logCreateBlockV2`: the block stays even if appending fails.
                self.append(id, &payload[2..])
            }
            (Some(LOG_CONTROL_APPEND_BLOCK_V2), Some(id)) => self.append(id, &payload[2..]),
            (Some(LOG_CONTROL_DELETE_BLOCK), Some(id)) => {
                let before = self.blocks.len();
                self.blocks.retain(|b| b.id != id);
                if self.blocks.len() == before {
                    ENOENT
                } else {
                    0
                }
            }
            (Some(LOG_CONTROL_START_BLOCK), Some(id)) => {
                let period_ms = u32::from(payload.get(2).copied().unwrap_or(0)) * 10;
                self.start(id, period_ms)
            }
            (Some(LOG_CONTROL_START_BLOCK_V2), Some(id)) => {
                let period_ms = match payload.get(2..4) {
                    Some(&[lo, hi]) => u32::from(u16::from_le_bytes([lo, hi])),
                    _ => 0,
                };
                self.start(id, period_ms)
            }
            (Some(LOG_CONTROL_STOP_BLOCK), Some(id)) => {
                match self.blocks.iter_mut().find(|b| b.id == id) {
                    Some(b) => {
                        b.period_s = None;
                        0
                    }
                    None => ENOENT,
                }
            }
            _ => ENOEXEC,
        }
    }

    /// `logAppendBlockV2`: `(type, id lo, id hi)` settings appended to block `id`.
    fn append(&mut self, id: u8, settings: &[u8]) -> u8 {
        let ops_in_use: usize = self.blocks.iter().map(|b| b.ops.len()).sum();
        let variables = self.variables.len();
        let Some(block) = self.blocks.iter_mut().find(|b| b.id == id) else {
            return ENOENT;
        };
        for (ops_in_use, s) in (ops_in_use..).zip(settings.chunks_exact(3)) {
            let log_type = s[0] & LOG_TYPE_MASK;
            let Some(len) = type_length(log_type) else {
                return ENOEXEC;
            };
            if block.length() + len > LOG_MAX_LEN {
                return E2BIG;
            }
            if ops_in_use >= LOG_MAX_OPS {
                return ENOMEM;
            }
            let var_id = u16::from_le_bytes([s[1], s[2]]);
            if var_id == LOG_MEMORY_VARIABLE_ID || usize::from(var_id) >= variables {
                return ENOENT;
            }
            block.ops.push(Op {
                variable: usize::from(var_id),
                log_type,
            });
        }
        0
    }

    /// `logStartBlock`: a timer at `period_ms`, or one run for period 0.
    fn start(&mut self, id: u8, period_ms: u32) -> u8 {
        let now = self.now_s;
        match self.blocks.iter_mut().find(|b| b.id == id) {
            Some(b) if period_ms > 0 => {
                let period_s = f64::from(period_ms) / 1000.0;
                b.period_s = Some(period_s);
                b.next_s = now + period_s;
                0
            }
            Some(b) => {
                b.single_shot = true;
                0
            }
            None => ENOENT,
        }
    }

    /// One control step at `now_s` with the firmware's `sample`: the data packets of
    /// every block due, then the console text (once the ground has spoken: the real
    /// firmware's queue waits for a link), and the console lines the supervisor prints
    /// on its transitions.
    pub(crate) fn step(&mut self, now_s: f64, sample: &LogSample) -> Vec<Vec<u8>> {
        self.now_s = now_s;
        self.supervisor_lines(sample);
        let mut out = Vec::new();
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // ms ticks
        let timestamp_ms = (now_s * 1000.0).round() as u32;
        for b in &mut self.blocks {
            let due = match b.period_s {
                Some(period) if now_s + 1e-9 >= b.next_s => {
                    // The timer reloads from its expiry; a step late does not drift.
                    b.next_s += period;
                    if b.next_s <= now_s {
                        b.next_s = now_s + period;
                    }
                    true
                }
                _ => false,
            };
            if !(due || std::mem::take(&mut b.single_shot)) {
                continue;
            }
            let mut payload = vec![b.id];
            payload.extend_from_slice(&timestamp_ms.to_le_bytes()[..3]);
            for op in &b.ops {
                let entry = &self.toc[self.variables[op.variable]];
                let value = entry.read.map_or(0.0, |r| r.value(sample));
                payload.extend(encode_value(op.log_type, value));
            }
            if let Ok(p) = Packet::new(PORT_LOG, LOG_CHANNEL_DATA, payload) {
                out.push(p.to_bytes());
            }
        }
        if sample.link_up {
            out.extend(self.console_packets());
        }
        out
    }

    /// `supervisor.c`'s "Ready to fly" line, from the change since the last step.
    fn supervisor_lines(&mut self, s: &LogSample) {
        let before = self.previous.replace(*s);
        let was = |f: fn(&LogSample) -> bool| before.as_ref().is_some_and(f);
        // The free-fall, lock and crash lines come with the supervisor's transitions
        // (`Firmware::supervisor_tick`).
        if self.requires_arming && s.can_fly && !was(|p| p.can_fly) {
            // Printed only where the platform does not arm itself.
            self.print("SUP", "Ready to fly");
        }
    }

    /// The console text as `consolePutchar` sends it: a packet at each newline or at
    /// 30 bytes.
    fn console_packets(&mut self) -> Vec<Vec<u8>> {
        let text = std::mem::take(&mut self.console);
        let mut out = Vec::new();
        let mut chunk = Vec::new();
        for b in text.bytes() {
            chunk.push(b);
            if b == b'\n' || chunk.len() >= CRTP_MAX_DATA_SIZE {
                if let Ok(p) =
                    Packet::new(PORT_CONSOLE, CONSOLE_CHANNEL, std::mem::take(&mut chunk))
                {
                    out.push(p.to_bytes());
                }
            }
        }
        // Text without a newline yet stays for the next step.
        self.console = String::from_utf8_lossy(&chunk).into_owned();
        out
    }
}

/// The failsafe app's hand-over line (`app_failsafe.c`, `GS_FS_ACT_STOP_AT`).
pub(crate) fn app_stop_line(inactivity_ms: u32, target_m: &nalgebra::Vector3<f64>) -> String {
    format!(
        "ground silent {inactivity_ms} ms: stopping at ({:.2}, {:.2}, {:.2})",
        target_m.x, target_m.y, target_m.z
    )
}

/// The failsafe app's landing line (`app_failsafe.c`, `GS_FS_ACT_LAND`).
pub(crate) const APP_LAND_LINE: &str = "landing";

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;

    fn request(channel: u8, payload: Vec<u8>) -> Packet {
        Packet::new(PORT_LOG, channel, payload).unwrap()
    }

    fn sample() -> LogSample {
        LogSample {
            battery_v: 4.0,
            supervisor_info: 0x000E,
            can_fly: true,
            flying: false,
            tumbled: false,
            locked: false,
            estimate_m: [1.0, -2.0, 0.5],
            app: Some((0, 0)),
            link_up: false,
        }
    }

    fn control(t: &mut Telemetry, payload: Vec<u8>) -> Vec<u8> {
        let r = t.receive(0.0, &request(LOG_CHANNEL_CONTROL, payload));
        assert_eq!(r.len(), 1);
        r[0].clone()
    }

    /// The id of `group.name` from the TOC items.
    fn id_of(t: &mut Telemetry, full: &str) -> u16 {
        let (count, _) = t.toc_info();
        for id in 0..count {
            let [lo, hi] = id.to_le_bytes();
            let r = t.receive(0.0, &request(0, vec![LOG_CMD_GET_ITEM_V2, lo, hi]));
            let p = Packet::from_bytes(&r[0]).unwrap();
            let mut parts = p.payload()[4..].split(|b| *b == 0);
            let g = String::from_utf8_lossy(parts.next().unwrap()).into_owned();
            let n = String::from_utf8_lossy(parts.next().unwrap()).into_owned();
            if format!("{g}.{n}") == full {
                return id;
            }
        }
        panic!("{full} not in the TOC")
    }

    #[test]
    fn crc32_is_the_standard_one() {
        // `crc32.c`, `CHECK_VALUE`.
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn toc_info_is_stable_and_changes_with_the_toc() {
        let a = Telemetry::new(true, false);
        let b = Telemetry::new(true, false);
        assert_eq!(a.toc_info(), b.toc_info());
        assert_eq!(a.toc_info().0, 10);
        let without = Telemetry::new(false, false);
        assert_eq!(without.toc_info().0, 8);
        assert_ne!(a.toc_info().1, without.toc_info().1);
        // Pinned (computed independently with zlib's CRC-32 over the same chain): the
        // cache key of every client depends on it.
        assert_eq!(a.toc_info().1, 0xB297_1562);
        assert_eq!(without.toc_info().1, 0x0DD9_8BB2);
        let mut t = Telemetry::new(true, false);
        let r = t.receive(0.0, &request(0, vec![LOG_CMD_GET_INFO_V2]));
        let p = Packet::from_bytes(&r[0]).unwrap();
        let (count, crc) = a.toc_info();
        let mut want = vec![LOG_CMD_GET_INFO_V2];
        want.extend_from_slice(&count.to_le_bytes());
        want.extend_from_slice(&crc.to_le_bytes());
        want.extend_from_slice(&[16, 128]);
        assert_eq!(p.payload(), &want[..]);
    }

    #[test]
    fn toc_items_name_group_and_type() {
        let mut t = Telemetry::new(true, false);
        let r = t.receive(0.0, &request(0, vec![LOG_CMD_GET_ITEM_V2, 0, 0]));
        let p = Packet::from_bytes(&r[0]).unwrap();
        assert_eq!(p.payload(), b"\x02\x00\x00\x07pm\0vbat\0");
        let id = id_of(&mut t, "supervisor.info");
        let [lo, hi] = id.to_le_bytes();
        let r = t.receive(0.0, &request(0, vec![LOG_CMD_GET_ITEM_V2, lo, hi]));
        assert_eq!(Packet::from_bytes(&r[0]).unwrap().payload()[3], LOG_UINT16);
        // Past the end: the command byte alone.
        let r = t.receive(0.0, &request(0, vec![LOG_CMD_GET_ITEM_V2, 99, 0]));
        assert_eq!(
            Packet::from_bytes(&r[0]).unwrap().payload(),
            &[LOG_CMD_GET_ITEM_V2]
        );
    }

    #[test]
    fn a_block_is_created_started_and_sends_its_values_at_its_period() {
        let mut t = Telemetry::new(true, false);
        let vbat = id_of(&mut t, "pm.vbat").to_le_bytes();
        let info = id_of(&mut t, "supervisor.info").to_le_bytes();
        let reset = control(&mut t, vec![LOG_CONTROL_RESET]);
        assert_eq!(&reset[1..], &[LOG_CONTROL_RESET, 0, 0]);
        let created = control(
            &mut t,
            vec![LOG_CONTROL_CREATE_BLOCK_V2, 3, LOG_FLOAT, vbat[0], vbat[1]],
        );
        assert_eq!(created, vec![0x51, LOG_CONTROL_CREATE_BLOCK_V2, 3, 0]);
        let appended = control(
            &mut t,
            vec![LOG_CONTROL_APPEND_BLOCK_V2, 3, LOG_UINT16, info[0], info[1]],
        );
        assert_eq!(&appended[1..], &[LOG_CONTROL_APPEND_BLOCK_V2, 3, 0]);
        // 10 × 10 ms.
        let started = control(&mut t, vec![LOG_CONTROL_START_BLOCK, 3, 10]);
        assert_eq!(&started[1..], &[LOG_CONTROL_START_BLOCK, 3, 0]);
        let s = sample();
        let mut data = Vec::new();
        for k in 0..=500 {
            let now = f64::from(k) * 0.002;
            data.extend(t.step(now, &s).into_iter().map(|p| (now, p)));
        }
        // Data at 0.1 s, 0.2 s, … 1.0 s: ten packets.
        assert_eq!(data.len(), 10, "{data:?}");
        let (now, first) = &data[0];
        assert!((now - 0.1).abs() < 1e-9);
        let mut want = vec![0x52, 3, 100, 0, 0];
        want.extend_from_slice(&4.0f32.to_le_bytes());
        want.extend_from_slice(&0x000Eu16.to_le_bytes());
        assert_eq!(first, &want);
        let stopped = control(&mut t, vec![LOG_CONTROL_STOP_BLOCK, 3]);
        assert_eq!(&stopped[1..], &[LOG_CONTROL_STOP_BLOCK, 3, 0]);
        assert!((0..100).all(|k| t.step(1.0 + f64::from(k) * 0.01, &s).is_empty()));
        let deleted = control(&mut t, vec![LOG_CONTROL_DELETE_BLOCK, 3]);
        assert_eq!(&deleted[1..], &[LOG_CONTROL_DELETE_BLOCK, 3, 0]);
    }

    #[test]
    fn bad_requests_get_the_firmware_errno() {
        let mut t = Telemetry::new(false, false);
        let vbat = id_of(&mut t, "pm.vbat").to_le_bytes();
        let code = |r: Vec<u8>| r[3];
        // Unknown block.
        assert_eq!(
            code(control(&mut t, vec![LOG_CONTROL_START_BLOCK, 9, 1])),
            ENOENT
        );
        assert_eq!(
            code(control(&mut t, vec![LOG_CONTROL_STOP_BLOCK, 9])),
            ENOENT
        );
        assert_eq!(
            code(control(&mut t, vec![LOG_CONTROL_DELETE_BLOCK, 9])),
            ENOENT
        );
        assert_eq!(
            code(control(
                &mut t,
                vec![LOG_CONTROL_APPEND_BLOCK_V2, 9, LOG_FLOAT, 0, 0]
            )),
            ENOENT
        );
        // Unknown variable, memory variable.
        assert_eq!(
            code(control(
                &mut t,
                vec![LOG_CONTROL_CREATE_BLOCK_V2, 1, LOG_FLOAT, 200, 0]
            )),
            ENOENT
        );
        assert_eq!(
            code(control(
                &mut t,
                vec![LOG_CONTROL_APPEND_BLOCK_V2, 1, LOG_FLOAT, 0xFF, 0xFF]
            )),
            ENOENT
        );
        // Block id taken.
        assert_eq!(
            code(control(&mut t, vec![LOG_CONTROL_CREATE_BLOCK_V2, 1])),
            EEXIST
        );
        // More than 26 value bytes: six floats fit, the seventh does not.
        let mut six = vec![LOG_CONTROL_CREATE_BLOCK_V2, 2];
        for _ in 0..6 {
            six.extend_from_slice(&[LOG_FLOAT, vbat[0], vbat[1]]);
        }
        assert_eq!(code(control(&mut t, six)), 0);
        assert_eq!(
            code(control(
                &mut t,
                vec![LOG_CONTROL_APPEND_BLOCK_V2, 2, LOG_FLOAT, vbat[0], vbat[1]]
            )),
            E2BIG
        );
        // Out of blocks.
        for id in 3..(LOG_MAX_BLOCKS as u8 + 1) {
            assert_eq!(
                code(control(&mut t, vec![LOG_CONTROL_CREATE_BLOCK_V2, id])),
                0
            );
        }
        assert_eq!(
            code(control(&mut t, vec![LOG_CONTROL_CREATE_BLOCK_V2, 100])),
            ENOMEM
        );
        // Unknown command.
        assert_eq!(code(control(&mut t, vec![42, 1])), ENOEXEC);
    }

    /// The console text among `packets`.
    fn console_text(packets: &[Vec<u8>]) -> String {
        packets
            .iter()
            .filter_map(|b| Packet::from_bytes(b).ok())
            .filter(|p| p.port() == PORT_CONSOLE)
            .map(|p| String::from_utf8_lossy(p.payload()).into_owned())
            .collect()
    }

    #[test]
    fn the_failsafe_apps_hand_over_prints_its_line_through_the_sitl() {
        use crate::link::crtp::Setpoint;
        let mut sitl = super::super::Sitl::new(super::super::SimConfig::ideal());
        let mut down = Vec::new();
        // Half a second of climbing thrust from the ground, then silence.
        for k in 0..50 {
            let sp = Setpoint::rate_thrust_from_body_rates([0.0; 3], 42_000);
            sitl.send_crtp(&sp.encode().to_bytes());
            sitl.advance_to(f64::from(k + 1) * 0.01);
            down.extend(sitl.poll_crtp());
        }
        sitl.advance_to(1.5);
        down.extend(sitl.poll_crtp());
        let text = console_text(&down);
        assert!(text.starts_with("SYS: ----"), "{text}");
        assert!(text.contains("GSFS: ground silent "), "{text}");
        assert!(text.contains("ms: stopping at ("), "{text}");
    }

    #[test]
    fn memory_count_and_console_lines() {
        let mut t = Telemetry::new(true, false);
        let mem = Packet::new(PORT_MEM, MEM_CHANNEL_SETTINGS, vec![MEM_CMD_GET_NBR]).unwrap();
        let r = t.receive(0.0, &mem);
        assert_eq!(
            Packet::from_bytes(&r[0]).unwrap().payload(),
            &[MEM_CMD_GET_NBR, 0]
        );
        let mut s = sample();
        // Nothing before the ground has spoken.
        assert!(t.step(0.0, &s).is_empty());
        s.link_up = true;
        let text: String = t
            .step(0.002, &s)
            .iter()
            .map(|b| {
                let p = Packet::from_bytes(b).unwrap();
                assert_eq!(p.port(), PORT_CONSOLE);
                assert!(p.payload().len() <= CRTP_MAX_DATA_SIZE);
                String::from_utf8_lossy(p.payload()).into_owned()
            })
            .collect();
        assert!(
            text.contains("SYS: Crazyflie 2.1 is up and running!\n"),
            "{text}"
        );
        assert!(
            text.contains("GSFS: link-loss failsafe: hands over after"),
            "{text}"
        );
    }
}
