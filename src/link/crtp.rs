//! CRTP (Crazy RealTime Protocol) packets as bytes: the one encoder and decoder shared by
//! the radio link, the UDP link and the SITL's firmware emulation.
//!
//! It takes in typed commands ([`Setpoint`], [`ExtPose`], [`ExtPosition`], parameter
//! requests) and hands on [`Packet`]s whose [`Packet::to_bytes`] is exactly what travels
//! over the air (header byte + at most [`CRTP_MAX_DATA_SIZE`] payload bytes). The reverse,
//! [`Packet::decode`], turns raw bytes into a [`Decoded`] value and never panics: malformed
//! input is a [`CrtpError`].
//!
//! Layouts come from the Bitcraze firmware (github.com/bitcraze/crazyflie-firmware, read
//! at commit 2a18fc2, 2026-08-21); every constant below names the file it comes from. All
//! multi-byte fields are little-endian (the STM32 is little-endian and the structs are
//! `__attribute__((packed))`).
//!
//! # Which setpoint carries collective thrust + body rates
//! We send the generic setpoint type 11 "manual" (`crtp_commander_generic.c`,
//! `struct manualPacket_s {float roll, pitch, yawrate; uint16_t thrust; char rate}`) with
//! `rate = 1`. Each packet says by itself that roll and pitch are rates, so no parameter
//! write (`flightmode.stabModeRoll/Pitch`) must succeed first, as it would for the legacy
//! RPYT packet on port 3 (`crtp_commander_rpyt.c`), whose meaning silently flips to angles
//! if the parameter write is lost. The manual decoder has no thrust lock, no clamp and no
//! yaw inversion; the legacy packet has all three. Both are provided here.
//!
//! # Sign conventions (firmware frame vs. right-handed body frame)
//! The firmware's body frame is x forward, y left, z up, but its *pitch* angle and pitch
//! rate are positive nose-up: `controller_pid.c` feeds the rate PID
//! `(gyro.x, -gyro.y, gyro.z)`. So a right-handed body rate ω = (p, q, r) is sent as
//! `roll_rate = p`, `pitch_rate = -q`, `yaw_rate = r` in the manual packet
//! ([`Setpoint::rate_thrust_from_body_rates`]). The legacy RPYT yaw rate is inverted by
//! the firmware ("legacy rate input is inverted", `crtp_commander_rpyt.c`), so there it
//! would be `-r`. cflib and crazyflie-lib-rs negate the *user's* pitch before packing a
//! legacy RPYT packet (crazyflie-lib `commander.rs::setpoint_rpyt`); the values in
//! [`Setpoint::LegacyRpyt`] are the raw wire values, after any such negation.

use thiserror::Error;

/// Most payload bytes one CRTP packet carries (`crtp.h`, `CRTP_MAX_DATA_SIZE`).
pub const CRTP_MAX_DATA_SIZE: usize = 30;

/// Console port (`crtp.h`, `CRTP_PORT_CONSOLE`).
pub const PORT_CONSOLE: u8 = 0x00;
/// Parameter port (`crtp.h`, `CRTP_PORT_PARAM`).
pub const PORT_PARAM: u8 = 0x02;
/// Legacy RPYT setpoint port (`crtp.h`, `CRTP_PORT_SETPOINT`).
pub const PORT_SETPOINT: u8 = 0x03;
/// Memory port (`crtp.h`, `CRTP_PORT_MEM`).
pub const PORT_MEM: u8 = 0x04;
/// Log port (`crtp.h`, `CRTP_PORT_LOG`).
pub const PORT_LOG: u8 = 0x05;
/// Localization port (`crtp.h`, `CRTP_PORT_LOCALIZATION`).
pub const PORT_LOCALIZATION: u8 = 0x06;
/// Generic setpoint port (`crtp.h`, `CRTP_PORT_SETPOINT_GENERIC`).
pub const PORT_SETPOINT_GENERIC: u8 = 0x07;
/// High-level commander port (`crtp.h`, `CRTP_PORT_SETPOINT_HL`).
pub const PORT_SETPOINT_HL: u8 = 0x08;
/// Supervisor port (`crtp.h`, `CRTP_PORT_SUPERVISOR`).
pub const PORT_SUPERVISOR: u8 = 0x09;
/// Platform port (`crtp.h`, `CRTP_PORT_PLATFORM`).
pub const PORT_PLATFORM: u8 = 0x0D;
/// Link port (`crtp.h`, `CRTP_PORT_LINK`).
pub const PORT_LINK: u8 = 0x0F;

/// The null / probe packet: port 15, channel 3, reserved bits set. The firmware treats any
/// header with `(header & 0xF3) == 0xF3` as null (`crtp.h`, `CRTP_IS_NULL_PACKET`); cflib's
/// `udpdriver.py` and CrazySim probe with this single byte.
pub const NULL_PACKET_HEADER: u8 = 0xFF;
/// Mask and value of a null header (`crtp.h`, `CRTP_IS_NULL_PACKET`).
const NULL_HEADER_MASK: u8 = 0xF3;

/// Legacy RPYT channel on [`PORT_SETPOINT`] (`crtp_commander.c`, `pk->channel == 0`).
pub const CHANNEL_RPYT: u8 = 0;
/// Setpoint channel of [`PORT_SETPOINT_GENERIC`] (`crtp_commander.c`, `SET_SETPOINT_CHANNEL`).
pub const CHANNEL_GENERIC_SETPOINT: u8 = 0;
/// Meta-command channel of [`PORT_SETPOINT_GENERIC`] (`crtp_commander.c`, `META_COMMAND_CHANNEL`).
pub const CHANNEL_GENERIC_META: u8 = 1;

/// Generic setpoint type "stop" (`crtp_commander_generic.c`, `stopType`).
pub const GENERIC_TYPE_STOP: u8 = 0;
/// Generic setpoint type "fullState" (`crtp_commander_generic.c`, `fullStateType`).
pub const GENERIC_TYPE_FULL_STATE: u8 = 6;
/// Generic setpoint type "position" (`crtp_commander_generic.c`, `positionType`).
pub const GENERIC_TYPE_POSITION: u8 = 7;
/// Generic setpoint type "velocityWorld" (`crtp_commander_generic.c`, `velocityWorldType`).
pub const GENERIC_TYPE_VELOCITY_WORLD: u8 = 8;
/// Generic setpoint type "zDistance" (`crtp_commander_generic.c`, `zDistanceType`).
pub const GENERIC_TYPE_Z_DISTANCE: u8 = 9;
/// Generic setpoint type "hover" (`crtp_commander_generic.c`, `hoverType`).
pub const GENERIC_TYPE_HOVER: u8 = 10;
/// Generic setpoint type "manual" (`crtp_commander_generic.c`, `manualType`).
pub const GENERIC_TYPE_MANUAL: u8 = 11;
/// Meta-command notifySetpointsStop (`crtp_commander.c`, `metaNotifySetpointsStop`).
pub const META_NOTIFY_SETPOINTS_STOP: u8 = 0;

/// Localization channel for external position (`crtp_localization_service.c`, `EXT_POSITION`).
pub const CHANNEL_LOC_EXT_POSITION: u8 = 0;
/// Localization channel for typed messages (`crtp_localization_service.c`, `GENERIC_TYPE`).
pub const CHANNEL_LOC_GENERIC: u8 = 1;
/// Localization generic type "external pose" (`crtp_localization_service.h`, `EXT_POSE`).
pub const LOC_TYPE_EXT_POSE: u8 = 8;
/// Localization generic type "packed external poses" (`crtp_localization_service.h`,
/// `EXT_POSE_PACKED`): several drones' poses in one packet, each drone taking the item
/// whose id is its radio address's low byte (`extPosePackedHandler`).
pub const LOC_TYPE_EXT_POSE_PACKED: u8 = 9;
/// Items of a packed external pose in one packet (`crtp_localization_service.c`: "up
/// to 2 items per CRTP packet"; 1 type byte + 2 × 11 bytes fit CRTP's 30).
pub const EXT_POSE_PACKED_ITEMS: usize = 2;

/// Parameter TOC channel (`param.h`, `TOC_CH`).
pub const CHANNEL_PARAM_TOC: u8 = 0;
/// Parameter read channel (`param.h`, `READ_CH`).
pub const CHANNEL_PARAM_READ: u8 = 1;
/// Parameter write channel (`param.h`, `WRITE_CH`).
pub const CHANNEL_PARAM_WRITE: u8 = 2;
/// Parameter misc channel (`param.h`, `MISC_CH`).
pub const CHANNEL_PARAM_MISC: u8 = 3;
/// TOC command "get item", version 2 (`param_logic.c`, `CMD_GET_ITEM_V2`).
pub const PARAM_TOC_GET_ITEM_V2: u8 = 2;
/// TOC command "get info", version 2 (`param_logic.c`, `CMD_GET_INFO_V2`).
pub const PARAM_TOC_GET_INFO_V2: u8 = 3;

/// Below this the legacy RPYT thrust reads as 0 (`crtp_commander_rpyt.c`, `MIN_THRUST`).
pub const RPYT_MIN_THRUST: u16 = 1000;
/// The legacy RPYT thrust is clamped here (`crtp_commander_rpyt.c`, `MAX_THRUST`).
pub const RPYT_MAX_THRUST: u16 = 60000;

/// Payload length of `struct manualPacket_s` plus the type byte.
const MANUAL_LEN: usize = 1 + 4 * 3 + 2 + 1;
/// Payload length of `struct positionPacket_s` (and of `struct zDistancePacket_s`) plus
/// the type byte.
const POSITION_LEN: usize = 1 + 4 * 4;
/// Payload length of `struct CommanderCrtpLegacyValues` (`crtp_commander_rpyt.c`).
const RPYT_LEN: usize = 4 * 3 + 2;
/// Payload length of `struct notifySetpointsStopPacket` plus the meta-command byte.
const NOTIFY_STOP_LEN: usize = 1 + 4;
/// Payload length of `struct CrtpExtPosition` (`crtp_localization_service.h`).
const EXT_POSITION_LEN: usize = 4 * 3;
/// Payload length of `struct CrtpExtPose` plus the type byte (`crtp_localization_service.h`).
const EXT_POSE_LEN: usize = 1 + 4 * 7;
/// Length of one `extPosePackedItem` (`crtp_localization_service.c`: `u8 id`,
/// `i16 x, y, z` in mm, `u32 quat` compressed), packed.
const EXT_POSE_PACKED_ITEM_LEN: usize = 1 + 2 * 3 + 4;

/// What can go wrong turning bytes into a CRTP packet or command.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum CrtpError {
    /// No bytes at all (a CRTP packet has at least its header).
    #[error("empty CRTP packet")]
    Empty,
    /// More than [`CRTP_MAX_DATA_SIZE`] payload bytes.
    #[error("CRTP payload of {0} bytes exceeds the maximum of 30")]
    TooLong(usize),
    /// Port or channel out of range when building a packet.
    #[error("port {port} / channel {channel} out of range (port < 16, channel < 4)")]
    BadAddress {
        /// The port asked for.
        port: u8,
        /// The channel asked for.
        channel: u8,
    },
    /// The payload length does not match the layout of the message.
    #[error("{what}: expected {expected} payload bytes, got {got}")]
    BadLength {
        /// The message being decoded.
        what: &'static str,
        /// The length its packed struct has.
        expected: usize,
        /// The length received.
        got: usize,
    },
    /// A type byte the decoder does not know for this port/channel.
    #[error("unknown {what} type {value}")]
    UnknownType {
        /// The message family.
        what: &'static str,
        /// The type byte received.
        value: u8,
    },
    /// A float field was NaN or infinite.
    #[error("{0}: non-finite float field")]
    NonFinite(&'static str),
    /// A value the message's fixed-point field cannot carry.
    #[error("{what}: {value} is out of range")]
    OutOfRange {
        /// The field.
        what: &'static str,
        /// The value asked for.
        value: String,
    },
}

/// One CRTP packet: port, channel and payload. Built only through [`Packet::new`] or
/// [`Packet::from_bytes`], so its fields are always in range.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Packet {
    port: u8,
    channel: u8,
    payload: Vec<u8>,
}

impl Packet {
    /// A packet on `port` (< 16), `channel` (< 4) with at most 30 payload bytes.
    pub fn new(port: u8, channel: u8, payload: Vec<u8>) -> Result<Self, CrtpError> {
        if port > 0x0F || channel > 0x03 {
            return Err(CrtpError::BadAddress { port, channel });
        }
        if payload.len() > CRTP_MAX_DATA_SIZE {
            return Err(CrtpError::TooLong(payload.len()));
        }
        Ok(Self {
            port,
            channel,
            payload,
        })
    }

    /// Internal constructor for packets whose sizes are known to be valid.
    fn known(port: u8, channel: u8, payload: Vec<u8>) -> Self {
        debug_assert!(port <= 0x0F && channel <= 0x03 && payload.len() <= CRTP_MAX_DATA_SIZE);
        Self {
            port,
            channel,
            payload,
        }
    }

    /// The null / probe packet (header 0xFF, no payload).
    pub fn null() -> Self {
        Self::known(0x0F, 0x03, Vec::new())
    }

    /// The port (0..=15).
    pub fn port(&self) -> u8 {
        self.port
    }

    /// The channel (0..=3).
    pub fn channel(&self) -> u8 {
        self.channel
    }

    /// The payload bytes after the header.
    pub fn payload(&self) -> &[u8] {
        &self.payload
    }

    /// Whether this is a null packet (`crtp.h`, `CRTP_IS_NULL_PACKET`: port 15, channel 3).
    pub fn is_null(&self) -> bool {
        self.port == 0x0F && self.channel == 0x03
    }

    /// The header byte: port in the high nibble, channel in the low two bits. The two
    /// reserved bits are 0 (as `CRTP_HEADER` in `crtp.h` builds them), except for the null
    /// packet, which is 0xFF as the probes send it.
    pub fn header(&self) -> u8 {
        if self.is_null() {
            NULL_PACKET_HEADER
        } else {
            (self.port << 4) | self.channel
        }
    }

    /// Header byte followed by the payload: what goes over the radio or into a datagram.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(1 + self.payload.len());
        out.push(self.header());
        out.extend_from_slice(&self.payload);
        out
    }

    /// Splits raw bytes into header fields and payload (the reserved bits are ignored, as
    /// the firmware's bitfield does).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, CrtpError> {
        let (&header, payload) = bytes.split_first().ok_or(CrtpError::Empty)?;
        if payload.len() > CRTP_MAX_DATA_SIZE {
            return Err(CrtpError::TooLong(payload.len()));
        }
        if header & NULL_HEADER_MASK == NULL_HEADER_MASK {
            return Ok(Self::known(0x0F, 0x03, payload.to_vec()));
        }
        Ok(Self::known(header >> 4, header & 0x03, payload.to_vec()))
    }

    /// Decodes raw bytes into the typed message they carry. Ports and channels we do not
    /// interpret come back as [`Decoded::Other`]; malformed known messages are errors.
    pub fn decode(bytes: &[u8]) -> Result<Decoded, CrtpError> {
        let packet = Self::from_bytes(bytes)?;
        packet.interpret()
    }

    /// Interprets an already split packet (see [`Packet::decode`]).
    pub fn interpret(self) -> Result<Decoded, CrtpError> {
        if self.is_null() {
            return Ok(Decoded::Null);
        }
        let p = self.payload.as_slice();
        match (self.port, self.channel) {
            (PORT_SETPOINT, CHANNEL_RPYT) => decode_rpyt(p).map(Decoded::Setpoint),
            (PORT_SETPOINT_GENERIC, CHANNEL_GENERIC_SETPOINT) => {
                decode_generic(p).map(Decoded::Setpoint)
            }
            (PORT_SETPOINT_GENERIC, CHANNEL_GENERIC_META) => decode_meta(p).map(Decoded::Setpoint),
            (PORT_LOCALIZATION, CHANNEL_LOC_EXT_POSITION) => {
                decode_ext_position(p).map(Decoded::ExtPosition)
            }
            (PORT_LOCALIZATION, CHANNEL_LOC_GENERIC) => match p.first() {
                Some(&LOC_TYPE_EXT_POSE) => decode_ext_pose(p).map(Decoded::ExtPose),
                Some(&LOC_TYPE_EXT_POSE_PACKED) => {
                    Ok(Decoded::ExtPosePacked(decode_ext_pose_packed(p)))
                }
                _ => Ok(Decoded::Other(self)),
            },
            (PORT_PARAM, CHANNEL_PARAM_WRITE) => decode_param_write(p),
            (PORT_PARAM, CHANNEL_PARAM_TOC) => decode_param_toc(p),
            _ => Ok(Decoded::Other(self)),
        }
    }
}

/// Platform port channel of the version requests (`platformservice.c`,
/// `versionCommandProcess`; crazyflie-lib 0.8.2 `subsystems/platform.rs`).
pub const CHANNEL_PLATFORM_VERSION: u8 = 1;
/// Version request: the CRTP protocol version; the reply is `[0, version as i32 LE]`.
pub const VERSION_GET_PROTOCOL: u8 = 0;

/// The request for the drone's CRTP protocol version (port 13, channel 1, `[0]`): the
/// first thing crazyflie-lib asks a connecting drone.
pub fn protocol_version_request() -> Packet {
    Packet::known(
        PORT_PLATFORM,
        CHANNEL_PLATFORM_VERSION,
        vec![VERSION_GET_PROTOCOL],
    )
}

/// Supervisor channels and commands (`crtp_supervisor.h`, firmware 2026.04+, port 9).
pub const CHANNEL_SUPERVISOR_INFO: u8 = 0;
/// Supervisor command channel.
pub const CHANNEL_SUPERVISOR_COMMAND: u8 = 1;
/// `CMD_ARM_SYSTEM`: byte 1 non-zero arms; reply `[0x81, success, is_armed]`.
pub const SUPERVISOR_ARM: u8 = 0x01;
/// `CMD_RECOVER_SYSTEM`: clears a crash unless still tumbled; reply `[0x82, success,
/// !is_crashed]`.
pub const SUPERVISOR_RECOVER: u8 = 0x02;
/// `CMD_EMERGENCY_STOP`: no reply; latches until reboot (supervisor → Locked).
pub const SUPERVISOR_EMERGENCY_STOP: u8 = 0x03;
/// `CMD_EMERGENCY_STOP_WATCHDOG`: no reply; the first one arms the supervisor's
/// emergency-stop watchdog, which from then on stops the motors and locks the supervisor
/// once none came for [`EMERGENCY_STOP_WATCHDOG_TIMEOUT_S`] (`crtp_supervisor.c`,
/// `supervisor.c` `checkEmergencyStopWatchdog`). Armed, it stays armed until a reboot.
pub const SUPERVISOR_EMERGENCY_STOP_WATCHDOG: u8 = 0x04;
/// `DEFAULT_EMERGENCY_STOP_WATCHDOG_TIMEOUT` (`supervisor.c`: `M2T(1000)`), s.
pub const EMERGENCY_STOP_WATCHDOG_TIMEOUT_S: f64 = 1.0;
/// `CMD_GET_STATE_BITFIELD` on the info channel: reply `[0x8C, u16 LE]`, the bits of
/// `supervisor.info`.
pub const SUPERVISOR_GET_STATE_BITFIELD: u8 = 0x0C;
/// Replies carry `0x80 | command`.
pub const SUPERVISOR_RESPONSE: u8 = 0x80;

/// Bits of the supervisor's state bitfield (`supervisor.c`, `updateLogData`).
pub mod supervisor_bits {
    /// Can be armed.
    pub const CAN_ARM: u16 = 1 << 0;
    /// Is armed.
    pub const ARMED: u16 = 1 << 1;
    /// Arms itself (auto-arm build).
    pub const AUTO_ARM: u16 = 1 << 2;
    /// Can fly.
    pub const CAN_FLY: u16 = 1 << 3;
    /// Is flying.
    pub const FLYING: u16 = 1 << 4;
    /// Tumbled.
    pub const TUMBLED: u16 = 1 << 5;
    /// Locked (reboot required).
    pub const LOCKED: u16 = 1 << 6;
    /// Crashed.
    pub const CRASHED: u16 = 1 << 7;
    /// The high-level commander is flying the drone (landing too).
    pub const HL_ACTIVE: u16 = 1 << 8;
    /// The high-level commander's trajectory has finished (or it has none).
    pub const HL_FINISHED: u16 = 1 << 9;
    /// The high-level commander is disabled.
    pub const HL_DISABLED: u16 = 1 << 10;
}

/// A supervisor command (port 9, channel 1).
pub fn supervisor_command(command: u8, args: &[u8]) -> Packet {
    let mut payload = vec![command];
    payload.extend_from_slice(args);
    Packet::known(PORT_SUPERVISOR, CHANNEL_SUPERVISOR_COMMAND, payload)
}

/// The request for the supervisor's state bitfield (port 9, channel 0, `[0x0C]`).
pub fn supervisor_state_request() -> Packet {
    Packet::known(
        PORT_SUPERVISOR,
        CHANNEL_SUPERVISOR_INFO,
        vec![SUPERVISOR_GET_STATE_BITFIELD],
    )
}

/// The state bitfield a supervisor reply carries, if `packet` is one.
pub fn parse_supervisor_state(packet: &Packet) -> Option<u16> {
    if packet.port() != PORT_SUPERVISOR || packet.channel() != CHANNEL_SUPERVISOR_INFO {
        return None;
    }
    match packet.payload() {
        [r, lo, hi, ..] if *r == SUPERVISOR_RESPONSE | SUPERVISOR_GET_STATE_BITFIELD => {
            Some(u16::from_le_bytes([*lo, *hi]))
        }
        _ => None,
    }
}

/// Whether `packet` answers an arming request (the supervisor's `[0x81, success,
/// is_armed]`, the platform port's `[0x01, success, is_armed]`, or an older platform
/// port's `[0x01, success]`), and armed (or, from the last, whether it succeeded).
pub fn parse_arm_reply(packet: &Packet) -> Option<bool> {
    match (packet.port(), packet.channel(), packet.payload()) {
        (PORT_SUPERVISOR, CHANNEL_SUPERVISOR_COMMAND, [r, _success, armed, ..])
            if *r == SUPERVISOR_RESPONSE | SUPERVISOR_ARM =>
        {
            Some(*armed != 0)
        }
        (PORT_PLATFORM, CHANNEL_PLATFORM_COMMAND, [PLATFORM_ARM_SYSTEM, _, armed, ..])
        | (PORT_PLATFORM, CHANNEL_PLATFORM_COMMAND, [PLATFORM_ARM_SYSTEM, armed]) => {
            Some(*armed != 0)
        }
        _ => None,
    }
}

/// Platform port channel of the platform commands (`platformservice.c`, `platformCommand`).
pub const CHANNEL_PLATFORM_COMMAND: u8 = 0;
/// Platform command `armSystem`: `[0x01, arm]`, reply `[0x01, success, is_armed]`
/// (`platformservice.c`, `platformCommandProcess`; "deprecated: moved to crtp_supervisor"
/// at 2a18fc2, still answered there). Before the supervisor port (2025.12, protocol 10;
/// CrazySim's fork 6a4d2d0, protocol 7) the reply is `[0x01, success]`: `p->size = 2`
/// drops the armed byte it wrote; the fork's SITL build echoes the request unchanged.
pub const PLATFORM_ARM_SYSTEM: u8 = 0x01;
/// Localization generic type `EMERGENCY_STOP` (`crtp_localization_service.h`): the
/// older path of the supervisor's emergency stop, no reply.
pub const LOC_TYPE_EMERGENCY_STOP: u8 = 3;
/// Localization generic type `EMERGENCY_STOP_WATCHDOG` (`crtp_localization_service.h`):
/// the older path of the emergency-stop watchdog's notification, no reply.
pub const LOC_TYPE_EMERGENCY_STOP_WATCHDOG: u8 = 4;
/// The first CRTP protocol version whose firmware takes the safety requests on the
/// supervisor port (port 9): the port came with protocol 11 (bitcraze/crazyflie-firmware
/// 578a53f and b4b3698, 2025-11-19) and took the emergency stop and its watchdog with 12
/// (5821eb0, 2026-02-24); no release spoke 11 (2025.12 speaks 10, 2026.04 12). Older
/// firmware takes arming on the platform port and the emergency stop and its watchdog
/// as localization messages.
pub const SUPERVISOR_PORT_SINCE_PROTOCOL: i32 = 12;

/// By which paths a firmware takes the safety requests (arming, the emergency stop, the
/// emergency-stop watchdog): its supervisor port, or the older ones that a firmware
/// predating that port (protocol < [`SUPERVISOR_PORT_SINCE_PROTOCOL`], e.g. CrazySim's
/// fork at protocol 7) has. Firmware 2026.08 still accepts the older paths (each marked
/// "deprecated: use CRTP_PORT_SUPERVISOR"), but an older firmware reads port 9 as
/// something else (CrazySim's fork: its simulator packets), so each drone gets the paths
/// its protocol version says it has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafetyPaths {
    /// The supervisor port (port 9): arming, state bits, e-stop and its watchdog.
    #[default]
    Supervisor,
    /// The older paths: arming on the platform port (13, channel 0), the e-stop and its
    /// watchdog as localization generic types 3 and 4 (port 6, channel 1); no state bits.
    Legacy,
}

impl SafetyPaths {
    /// The paths a firmware reporting CRTP protocol `version` has.
    pub fn for_protocol(version: i32) -> Self {
        if version >= SUPERVISOR_PORT_SINCE_PROTOCOL {
            Self::Supervisor
        } else {
            Self::Legacy
        }
    }

    /// The paths of a drone whose protocol `version` is known, the supervisor port's
    /// until it is.
    pub fn of(version: Option<i32>) -> Self {
        version.map_or(Self::Supervisor, Self::for_protocol)
    }

    /// The emergency stop (latches until a reboot; no reply on either path).
    pub fn emergency_stop(self) -> Packet {
        match self {
            Self::Supervisor => supervisor_command(SUPERVISOR_EMERGENCY_STOP, &[]),
            Self::Legacy => Packet::known(
                PORT_LOCALIZATION,
                CHANNEL_LOC_GENERIC,
                vec![LOC_TYPE_EMERGENCY_STOP],
            ),
        }
    }

    /// The emergency-stop watchdog's notification (the first arms the watchdog).
    pub fn emergency_stop_watchdog(self) -> Packet {
        match self {
            Self::Supervisor => supervisor_command(SUPERVISOR_EMERGENCY_STOP_WATCHDOG, &[]),
            Self::Legacy => Packet::known(
                PORT_LOCALIZATION,
                CHANNEL_LOC_GENERIC,
                vec![LOC_TYPE_EMERGENCY_STOP_WATCHDOG],
            ),
        }
    }

    /// The arming (`arm`) or disarming request; [`parse_arm_reply`] reads either answer.
    pub fn arming_request(self, arm: bool) -> Packet {
        match self {
            Self::Supervisor => supervisor_command(SUPERVISOR_ARM, &[u8::from(arm)]),
            Self::Legacy => Packet::known(
                PORT_PLATFORM,
                CHANNEL_PLATFORM_COMMAND,
                vec![PLATFORM_ARM_SYSTEM, u8::from(arm)],
            ),
        }
    }

    /// Whether `packet` is the emergency-stop watchdog's notification on either path
    /// (the header's reserved bits aside).
    pub fn is_watchdog_notification(packet: &[u8]) -> bool {
        let Ok(p) = Packet::from_bytes(packet) else {
            return false;
        };
        [Self::Supervisor, Self::Legacy].iter().any(|paths| {
            let n = paths.emergency_stop_watchdog();
            (n.port(), n.channel(), n.payload().first())
                == (p.port(), p.channel(), p.payload().first())
        })
    }
}

/// The firmware's reply to [`protocol_version_request`].
pub fn protocol_version_reply(version: i32) -> Packet {
    let mut payload = vec![VERSION_GET_PROTOCOL];
    payload.extend_from_slice(&version.to_le_bytes());
    Packet::known(PORT_PLATFORM, CHANNEL_PLATFORM_VERSION, payload)
}

/// The protocol version a platform reply carries, if `packet` is one: the i32 the
/// firmware writes, or its first byte alone (all crazyflie-lib reads) from a shorter
/// reply.
pub fn parse_protocol_version(packet: &Packet) -> Option<i32> {
    if packet.port() != PORT_PLATFORM || packet.channel() != CHANNEL_PLATFORM_VERSION {
        return None;
    }
    match packet.payload() {
        [VERSION_GET_PROTOCOL, a, b, c, d, ..] => Some(i32::from_le_bytes([*a, *b, *c, *d])),
        [VERSION_GET_PROTOCOL, v] => Some(i32::from(*v)),
        _ => None,
    }
}

/// A decoded CRTP message.
#[derive(Debug, Clone, PartialEq)]
pub enum Decoded {
    /// The null / probe packet.
    Null,
    /// A commander setpoint (port 3 or 7).
    Setpoint(Setpoint),
    /// External position (localization channel 0).
    ExtPosition(ExtPosition),
    /// External pose (localization channel 1, type 8).
    ExtPose(ExtPose),
    /// Packed external poses of several drones (localization channel 1, type 9).
    ExtPosePacked(Vec<PackedPoseItem>),
    /// Parameter write by id (`param_logic.c`, `paramWriteProcess`: `u16 id` + value bytes).
    ParamWrite {
        /// Index of the parameter in the firmware's TOC.
        id: u16,
        /// Little-endian value bytes; their length is the parameter's type length.
        value: Vec<u8>,
    },
    /// A parameter TOC request (ground → drone) or reply (drone → ground).
    ParamToc(ParamToc),
    /// A packet whose port/channel this crate does not interpret.
    Other(Packet),
}

/// A commander setpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// Collective thrust + body rates: generic "manual" with `rate = 1`. Rates are in the
    /// firmware convention (pitch positive nose-up; see the module docs); thrust is the raw
    /// 16-bit command (per-motor force ≈ thrust/65535 × 0.12 N with battery compensation).
    RateThrust {
        /// Roll rate about body x, deg/s.
        roll_rate_deg_s: f32,
        /// Pitch rate, positive nose-up (= −ω_y), deg/s.
        pitch_rate_deg_s: f32,
        /// Yaw rate about body z, deg/s.
        yaw_rate_deg_s: f32,
        /// Collective thrust command, 0..=65535.
        thrust: u16,
    },
    /// Generic "manual" with `rate = 0`: roll/pitch angles, yaw rate.
    AttitudeThrust {
        /// Roll angle, deg.
        roll_deg: f32,
        /// Pitch angle, positive nose-up, deg.
        pitch_deg: f32,
        /// Yaw rate, deg/s.
        yaw_rate_deg_s: f32,
        /// Collective thrust command.
        thrust: u16,
    },
    /// Legacy RPYT packet on port 3 with its raw wire values. Its meaning depends on the
    /// `flightmode.stabMode*` parameters (rate or angle) and the firmware inverts its yaw.
    LegacyRpyt {
        /// Roll (deg or deg/s).
        roll: f32,
        /// Pitch (deg or deg/s), firmware convention.
        pitch: f32,
        /// Yaw field (inverted by the firmware in rate mode).
        yaw: f32,
        /// Thrust (locked until a 0, < 1000 → 0, clamped at 60000 by the firmware).
        thrust: u16,
    },
    /// Generic "position" (type 7, `struct positionPacket_s {float x, y, z, yaw}`): an
    /// absolute position and yaw in the world frame, which the firmware's position and
    /// velocity loops fly on its own state estimate (`positionDecoder`: every axis
    /// `modeAbs`).
    Position {
        /// Position, m (world frame).
        position_m: [f32; 3],
        /// Yaw, deg.
        yaw_deg: f32,
    },
    /// Generic "zDistance" (type 9, `struct zDistancePacket_s {float roll, pitch,
    /// yawrate, zDistance}`): roll and pitch angles (pitch positive nose-up) and a yaw
    /// rate as in [`Setpoint::AttitudeThrust`], and instead of a thrust an absolute height
    /// in the world frame, which the firmware's z loops hold on its own estimate
    /// (`zDistanceDecoder`: `mode.z = modeAbs`).
    AttitudeHeight {
        /// Roll angle, deg.
        roll_deg: f32,
        /// Pitch angle, positive nose-up, deg.
        pitch_deg: f32,
        /// Yaw rate, deg/s.
        yaw_rate_deg_s: f32,
        /// Height, m.
        z_m: f32,
    },
    /// Generic "stop": all setpoint fields zero, motors stop.
    Stop,
    /// notifySetpointsStop meta-command: hands priority back to the high-level commander.
    NotifyStop {
        /// Legacy argument, ignored by current firmware (`crtp_commander.c`).
        remain_valid_ms: u32,
    },
}

impl Setpoint {
    /// A [`Setpoint::RateThrust`] from right-handed body rates (rad/s, x forward, y left,
    /// z up) and a thrust command, applying the firmware's pitch negation.
    pub fn rate_thrust_from_body_rates(body_rates_rad_s: [f64; 3], thrust: u16) -> Self {
        let [p, q, r] = body_rates_rad_s;
        Self::RateThrust {
            roll_rate_deg_s: p.to_degrees() as f32,
            pitch_rate_deg_s: (-q).to_degrees() as f32,
            yaw_rate_deg_s: r.to_degrees() as f32,
            thrust,
        }
    }

    /// The CRTP packet carrying this setpoint.
    pub fn encode(&self) -> Packet {
        match *self {
            Self::RateThrust {
                roll_rate_deg_s,
                pitch_rate_deg_s,
                yaw_rate_deg_s,
                thrust,
            } => manual_packet(roll_rate_deg_s, pitch_rate_deg_s, yaw_rate_deg_s, thrust, 1),
            Self::AttitudeThrust {
                roll_deg,
                pitch_deg,
                yaw_rate_deg_s,
                thrust,
            } => manual_packet(roll_deg, pitch_deg, yaw_rate_deg_s, thrust, 0),
            Self::LegacyRpyt {
                roll,
                pitch,
                yaw,
                thrust,
            } => {
                let mut w = Writer::with_capacity(RPYT_LEN);
                w.f32(roll).f32(pitch).f32(yaw).u16(thrust);
                Packet::known(PORT_SETPOINT, CHANNEL_RPYT, w.0)
            }
            Self::Position {
                position_m: [x, y, z],
                yaw_deg,
            } => {
                let mut w = Writer::with_capacity(POSITION_LEN);
                w.u8(GENERIC_TYPE_POSITION)
                    .f32(x)
                    .f32(y)
                    .f32(z)
                    .f32(yaw_deg);
                Packet::known(PORT_SETPOINT_GENERIC, CHANNEL_GENERIC_SETPOINT, w.0)
            }
            Self::AttitudeHeight {
                roll_deg,
                pitch_deg,
                yaw_rate_deg_s,
                z_m,
            } => {
                let mut w = Writer::with_capacity(POSITION_LEN);
                w.u8(GENERIC_TYPE_Z_DISTANCE)
                    .f32(roll_deg)
                    .f32(pitch_deg)
                    .f32(yaw_rate_deg_s)
                    .f32(z_m);
                Packet::known(PORT_SETPOINT_GENERIC, CHANNEL_GENERIC_SETPOINT, w.0)
            }
            Self::Stop => Packet::known(
                PORT_SETPOINT_GENERIC,
                CHANNEL_GENERIC_SETPOINT,
                vec![GENERIC_TYPE_STOP],
            ),
            Self::NotifyStop { remain_valid_ms } => {
                let mut w = Writer::with_capacity(NOTIFY_STOP_LEN);
                w.u8(META_NOTIFY_SETPOINTS_STOP).u32(remain_valid_ms);
                Packet::known(PORT_SETPOINT_GENERIC, CHANNEL_GENERIC_META, w.0)
            }
        }
    }
}

fn manual_packet(roll: f32, pitch: f32, yaw_rate: f32, thrust: u16, rate: u8) -> Packet {
    let mut w = Writer::with_capacity(MANUAL_LEN);
    w.u8(GENERIC_TYPE_MANUAL)
        .f32(roll)
        .f32(pitch)
        .f32(yaw_rate)
        .u16(thrust)
        .u8(rate);
    Packet::known(PORT_SETPOINT_GENERIC, CHANNEL_GENERIC_SETPOINT, w.0)
}

/// External position in the world frame (`struct CrtpExtPosition`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtPosition {
    /// Position, m.
    pub pos_in_world_m: [f32; 3],
}

impl ExtPosition {
    /// The CRTP packet (localization channel 0).
    pub fn encode(&self) -> Packet {
        let mut w = Writer::with_capacity(EXT_POSITION_LEN);
        for v in self.pos_in_world_m {
            w.f32(v);
        }
        Packet::known(PORT_LOCALIZATION, CHANNEL_LOC_EXT_POSITION, w.0)
    }
}

/// External pose in the world frame (`struct CrtpExtPose`): position and the quaternion
/// `world_from_body` as (qx, qy, qz, qw).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtPose {
    /// Position, m.
    pub pos_in_world_m: [f32; 3],
    /// Attitude quaternion `world_from_body`, order x, y, z, w.
    pub quat_xyzw: [f32; 4],
}

impl ExtPose {
    /// The CRTP packet (localization channel 1, type 8).
    pub fn encode(&self) -> Packet {
        let mut w = Writer::with_capacity(EXT_POSE_LEN);
        w.u8(LOC_TYPE_EXT_POSE);
        for v in self.pos_in_world_m.iter().chain(self.quat_xyzw.iter()) {
            w.f32(*v);
        }
        Packet::known(PORT_LOCALIZATION, CHANNEL_LOC_GENERIC, w.0)
    }
}

/// One drone's pose in a packed external pose (`extPosePackedItem`): millimetres and a
/// quaternion compressed to 32 bits ([`quat_compress`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PackedPoseItem {
    /// The drone it is for: the low byte of its radio address (`my_id = address & 0xFF`
    /// in `locSrvInit`).
    pub id: u8,
    /// Position, mm.
    pub pos_mm: [i16; 3],
    /// Attitude `world_from_body`, compressed.
    pub quat: u32,
}

impl PackedPoseItem {
    /// `pose` for drone `id`, rounded to the millimetre; positions beyond ±32.767 m (an
    /// `i16` of mm) and non-finite values are refused.
    pub fn new(id: u8, pose: &ExtPose) -> Result<Self, CrtpError> {
        let mut pos_mm = [0i16; 3];
        for (mm, &m) in pos_mm.iter_mut().zip(&pose.pos_in_world_m) {
            let v = (f64::from(m) * 1000.0).round();
            if !(v.is_finite() && (f64::from(i16::MIN)..=f64::from(i16::MAX)).contains(&v)) {
                return Err(CrtpError::OutOfRange {
                    what: "packed ext pose position, mm",
                    value: v.to_string(),
                });
            }
            #[allow(clippy::cast_possible_truncation)] // checked just above
            {
                *mm = v as i16;
            }
        }
        finite("packed ext pose", &pose.quat_xyzw)?;
        Ok(Self {
            id,
            pos_mm,
            quat: quat_compress(pose.quat_xyzw),
        })
    }

    /// The pose the firmware makes of it (`extPosePackedHandler`: `x / 1000.0f`, then
    /// `quatdecompress`).
    pub fn pose(&self) -> ExtPose {
        ExtPose {
            pos_in_world_m: self.pos_mm.map(|mm| f32::from(mm) / 1000.0),
            quat_xyzw: quat_decompress(self.quat),
        }
    }
}

/// The packets of packed external poses for `items`: [`EXT_POSE_PACKED_ITEMS`] to a
/// packet, in order (Crazyswarm's broadcaster packs a mocap frame this way).
pub fn ext_pose_packed(items: &[PackedPoseItem]) -> Vec<Packet> {
    items
        .chunks(EXT_POSE_PACKED_ITEMS)
        .map(|chunk| {
            let mut w = Writer::with_capacity(1 + chunk.len() * EXT_POSE_PACKED_ITEM_LEN);
            w.u8(LOC_TYPE_EXT_POSE_PACKED);
            for item in chunk {
                w.u8(item.id);
                for v in item.pos_mm {
                    w.u16(v as u16);
                }
                w.u32(item.quat);
            }
            Packet::known(PORT_LOCALIZATION, CHANNEL_LOC_GENERIC, w.0)
        })
        .collect()
}

/// A unit quaternion (x, y, z, w) in 32 bits, as the firmware's `quatcompress`
/// (`quatcompress.h`) packs it: the index of the largest-magnitude element in the top
/// two bits, then each other element in order as a sign bit and 9 bits of
/// `|q_i| / (1/√2)` (the sign flipped when the largest is negative, since −q is the same
/// rotation).
pub fn quat_compress(q: [f32; 4]) -> u32 {
    let mut largest = 0;
    for i in 1..4 {
        if q[i].abs() > q[largest].abs() {
            largest = i;
        }
    }
    let negate = q[largest] < 0.0;
    let mask = (1u32 << 9) - 1;
    let mut comp = largest as u32;
    for (i, &v) in q.iter().enumerate() {
        if i != largest {
            let negbit = u32::from((v < 0.0) ^ negate);
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // 0..=511
            let mag = ((mask as f32) * (v.abs() / std::f32::consts::FRAC_1_SQRT_2) + 0.5) as u32;
            comp = (comp << 10) | (negbit << 9) | mag.min(mask);
        }
    }
    comp
}

/// The quaternion (x, y, z, w) of [`quat_compress`]'s bits, as the firmware's
/// `quatdecompress` makes it: the three small elements from their 10 bits, the largest
/// as `√(1 − Σ others²)`.
pub fn quat_decompress(comp: u32) -> [f32; 4] {
    let mask = (1u32 << 9) - 1;
    let largest = (comp >> 30) as usize;
    let mut bits = comp;
    let mut q = [0.0f32; 4];
    let mut sum_squares = 0.0f32;
    for i in (0..4).rev() {
        if i != largest {
            let mag = bits & mask;
            let negative = (bits >> 9) & 1 == 1;
            bits >>= 10;
            #[allow(clippy::cast_precision_loss)] // at most 511
            let v = std::f32::consts::FRAC_1_SQRT_2 * (mag as f32) / (mask as f32);
            q[i] = if negative { -v } else { v };
            sum_squares += q[i] * q[i];
        }
    }
    q[largest] = (1.0 - sum_squares).max(0.0).sqrt();
    q
}

/// A parameter value as the firmware stores it (the bytes after the id in a write).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamValue {
    /// `PARAM_UINT8`.
    U8(u8),
    /// `PARAM_UINT16`.
    U16(u16),
    /// `PARAM_UINT32`.
    U32(u32),
    /// `PARAM_FLOAT`.
    F32(f32),
}

impl ParamValue {
    fn write_to(self, w: &mut Writer) {
        match self {
            Self::U8(v) => {
                w.u8(v);
            }
            Self::U16(v) => {
                w.u16(v);
            }
            Self::U32(v) => {
                w.u32(v);
            }
            Self::F32(v) => {
                w.f32(v);
            }
        }
    }
}

/// The packet writing `value` to the parameter with TOC index `id` (`param_logic.c`,
/// `paramWriteProcess`: `u16 id` then the value, on [`CHANNEL_PARAM_WRITE`]). The firmware
/// echoes the packet back on success.
pub fn param_write(id: u16, value: ParamValue) -> Packet {
    let mut w = Writer::with_capacity(6);
    w.u16(id);
    value.write_to(&mut w);
    Packet::known(PORT_PARAM, CHANNEL_PARAM_WRITE, w.0)
}

/// Parameter TOC traffic (`param_logic.c`, `paramTOCProcess`, version-2 commands).
#[derive(Debug, Clone, PartialEq)]
pub enum ParamToc {
    /// Ground → drone: ask for the TOC size and CRC (`CMD_GET_INFO_V2`).
    GetInfo,
    /// Ground → drone: ask for the entry with this index (`CMD_GET_ITEM_V2`).
    GetItem {
        /// TOC index.
        id: u16,
    },
    /// Drone → ground: number of parameters and TOC CRC.
    Info {
        /// Number of parameters.
        count: u16,
        /// CRC32 of the TOC.
        crc: u32,
    },
    /// Drone → ground: one entry.
    Item {
        /// TOC index.
        id: u16,
        /// Type byte (`param.h`).
        type_byte: u8,
        /// Group name.
        group: String,
        /// Parameter name.
        name: String,
    },
    /// Drone → ground: the asked index does not exist (a 1-byte reply).
    NoSuchItem,
}

impl ParamToc {
    /// The packet on [`CHANNEL_PARAM_TOC`]. A request or reply whose names do not fit in
    /// 30 bytes is refused.
    pub fn encode(&self) -> Result<Packet, CrtpError> {
        let mut w = Writer::with_capacity(CRTP_MAX_DATA_SIZE);
        match self {
            Self::GetInfo => {
                w.u8(PARAM_TOC_GET_INFO_V2);
            }
            Self::GetItem { id } => {
                w.u8(PARAM_TOC_GET_ITEM_V2).u16(*id);
            }
            Self::Info { count, crc } => {
                w.u8(PARAM_TOC_GET_INFO_V2).u16(*count).u32(*crc);
            }
            Self::Item {
                id,
                type_byte,
                group,
                name,
            } => {
                w.u8(PARAM_TOC_GET_ITEM_V2).u16(*id).u8(*type_byte);
                w.0.extend_from_slice(group.as_bytes());
                w.u8(0);
                w.0.extend_from_slice(name.as_bytes());
                w.u8(0);
            }
            Self::NoSuchItem => {
                w.u8(PARAM_TOC_GET_ITEM_V2);
            }
        }
        Packet::new(PORT_PARAM, CHANNEL_PARAM_TOC, w.0)
    }
}

fn decode_generic(p: &[u8]) -> Result<Setpoint, CrtpError> {
    let (&kind, _) = p.split_first().ok_or(CrtpError::BadLength {
        what: "generic setpoint",
        expected: 1,
        got: 0,
    })?;
    match kind {
        // The firmware's stopDecoder ignores any bytes after the type.
        GENERIC_TYPE_STOP => Ok(Setpoint::Stop),
        GENERIC_TYPE_MANUAL => {
            let mut r = Reader::exact(p, MANUAL_LEN, "manual setpoint")?;
            r.skip(1);
            let roll = r.f32();
            let pitch = r.f32();
            let yaw_rate = r.f32();
            let thrust = r.u16();
            let rate = r.u8();
            finite("manual setpoint", &[roll, pitch, yaw_rate])?;
            // `values->rate == true` compares the char with 1 (`crtp_commander_generic.c`).
            Ok(if rate == 1 {
                Setpoint::RateThrust {
                    roll_rate_deg_s: roll,
                    pitch_rate_deg_s: pitch,
                    yaw_rate_deg_s: yaw_rate,
                    thrust,
                }
            } else {
                Setpoint::AttitudeThrust {
                    roll_deg: roll,
                    pitch_deg: pitch,
                    yaw_rate_deg_s: yaw_rate,
                    thrust,
                }
            })
        }
        GENERIC_TYPE_Z_DISTANCE => {
            let mut r = Reader::exact(p, POSITION_LEN, "zDistance setpoint")?;
            r.skip(1);
            let (roll_deg, pitch_deg, yaw_rate_deg_s, z_m) = (r.f32(), r.f32(), r.f32(), r.f32());
            finite(
                "zDistance setpoint",
                &[roll_deg, pitch_deg, yaw_rate_deg_s, z_m],
            )?;
            Ok(Setpoint::AttitudeHeight {
                roll_deg,
                pitch_deg,
                yaw_rate_deg_s,
                z_m,
            })
        }
        GENERIC_TYPE_POSITION => {
            let mut r = Reader::exact(p, POSITION_LEN, "position setpoint")?;
            r.skip(1);
            let position_m = [r.f32(), r.f32(), r.f32()];
            let yaw_deg = r.f32();
            finite(
                "position setpoint",
                &[position_m[0], position_m[1], position_m[2], yaw_deg],
            )?;
            Ok(Setpoint::Position {
                position_m,
                yaw_deg,
            })
        }
        other => Err(CrtpError::UnknownType {
            what: "generic setpoint",
            value: other,
        }),
    }
}

fn decode_rpyt(p: &[u8]) -> Result<Setpoint, CrtpError> {
    let mut r = Reader::exact(p, RPYT_LEN, "legacy RPYT setpoint")?;
    let roll = r.f32();
    let pitch = r.f32();
    let yaw = r.f32();
    let thrust = r.u16();
    finite("legacy RPYT setpoint", &[roll, pitch, yaw])?;
    Ok(Setpoint::LegacyRpyt {
        roll,
        pitch,
        yaw,
        thrust,
    })
}

fn decode_meta(p: &[u8]) -> Result<Setpoint, CrtpError> {
    match p.first() {
        Some(&META_NOTIFY_SETPOINTS_STOP) => {
            let mut r = Reader::exact(p, NOTIFY_STOP_LEN, "notifySetpointsStop")?;
            r.skip(1);
            Ok(Setpoint::NotifyStop {
                remain_valid_ms: r.u32(),
            })
        }
        Some(&other) => Err(CrtpError::UnknownType {
            what: "meta-command",
            value: other,
        }),
        None => Err(CrtpError::BadLength {
            what: "meta-command",
            expected: 1,
            got: 0,
        }),
    }
}

fn decode_ext_position(p: &[u8]) -> Result<ExtPosition, CrtpError> {
    let mut r = Reader::exact(p, EXT_POSITION_LEN, "ext position")?;
    let pos = [r.f32(), r.f32(), r.f32()];
    finite("ext position", &pos)?;
    Ok(ExtPosition {
        pos_in_world_m: pos,
    })
}

fn decode_ext_pose(p: &[u8]) -> Result<ExtPose, CrtpError> {
    let mut r = Reader::exact(p, EXT_POSE_LEN, "ext pose")?;
    r.skip(1);
    let pos = [r.f32(), r.f32(), r.f32()];
    let quat = [r.f32(), r.f32(), r.f32(), r.f32()];
    finite("ext pose", &pos)?;
    finite("ext pose", &quat)?;
    Ok(ExtPose {
        pos_in_world_m: pos,
        quat_xyzw: quat,
    })
}

/// The items of a packed external pose, as `extPosePackedHandler` reads them: as many
/// whole items as follow the type byte, trailing bytes ignored.
fn decode_ext_pose_packed(p: &[u8]) -> Vec<PackedPoseItem> {
    p.get(1..)
        .unwrap_or_default()
        .chunks_exact(EXT_POSE_PACKED_ITEM_LEN)
        .map(|b| {
            let i16_at = |k: usize| i16::from_le_bytes([b[k], b[k + 1]]);
            PackedPoseItem {
                id: b[0],
                pos_mm: [i16_at(1), i16_at(3), i16_at(5)],
                quat: u32::from_le_bytes([b[7], b[8], b[9], b[10]]),
            }
        })
        .collect()
}

fn decode_param_write(p: &[u8]) -> Result<Decoded, CrtpError> {
    if p.len() < 3 {
        return Err(CrtpError::BadLength {
            what: "param write",
            expected: 3,
            got: p.len(),
        });
    }
    let id = u16::from_le_bytes([p[0], p[1]]);
    Ok(Decoded::ParamWrite {
        id,
        value: p[2..].to_vec(),
    })
}

fn decode_param_toc(p: &[u8]) -> Result<Decoded, CrtpError> {
    let toc = match (p.first(), p.len()) {
        (Some(&PARAM_TOC_GET_INFO_V2), 1) => ParamToc::GetInfo,
        (Some(&PARAM_TOC_GET_INFO_V2), 7) => {
            let mut r = Reader::exact(p, 7, "param TOC info")?;
            r.skip(1);
            ParamToc::Info {
                count: r.u16(),
                crc: r.u32(),
            }
        }
        (Some(&PARAM_TOC_GET_ITEM_V2), 1) => ParamToc::NoSuchItem,
        (Some(&PARAM_TOC_GET_ITEM_V2), 3) => ParamToc::GetItem {
            id: u16::from_le_bytes([p[1], p[2]]),
        },
        (Some(&PARAM_TOC_GET_ITEM_V2), n) if n >= 6 => decode_toc_item(p)?,
        (Some(&other), n) if other == PARAM_TOC_GET_INFO_V2 || other == PARAM_TOC_GET_ITEM_V2 => {
            return Err(CrtpError::BadLength {
                what: "param TOC",
                expected: 3,
                got: n,
            })
        }
        (Some(&other), _) => {
            return Err(CrtpError::UnknownType {
                what: "param TOC command",
                value: other,
            })
        }
        (None, _) => {
            return Err(CrtpError::BadLength {
                what: "param TOC",
                expected: 1,
                got: 0,
            })
        }
    };
    Ok(Decoded::ParamToc(toc))
}

fn decode_toc_item(p: &[u8]) -> Result<ParamToc, CrtpError> {
    let id = u16::from_le_bytes([p[1], p[2]]);
    let type_byte = p[3];
    let mut names = p[4..].split(|&b| b == 0);
    let bad = CrtpError::BadLength {
        what: "param TOC item names",
        expected: p.len() + 1,
        got: p.len(),
    };
    let group = names.next().ok_or_else(|| bad.clone())?;
    let name = names.next().ok_or_else(|| bad.clone())?;
    // Both names must be NUL-terminated: the split leaves a final empty piece.
    if names.next() != Some(&[][..]) || names.next().is_some() {
        return Err(bad);
    }
    let text = |b: &[u8]| {
        std::str::from_utf8(b)
            .map(str::to_owned)
            .map_err(|_| CrtpError::UnknownType {
                what: "param TOC name (not UTF-8)",
                value: type_byte,
            })
    };
    Ok(ParamToc::Item {
        id,
        type_byte,
        group: text(group)?,
        name: text(name)?,
    })
}

fn finite(what: &'static str, values: &[f32]) -> Result<(), CrtpError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(CrtpError::NonFinite(what))
    }
}

/// Little-endian packer.
struct Writer(Vec<u8>);

impl Writer {
    fn with_capacity(n: usize) -> Self {
        Self(Vec::with_capacity(n))
    }
    fn u8(&mut self, v: u8) -> &mut Self {
        self.0.push(v);
        self
    }
    fn u16(&mut self, v: u16) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn f32(&mut self, v: f32) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
}

/// Little-endian reader over a slice whose length was checked up front.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn exact(bytes: &'a [u8], len: usize, what: &'static str) -> Result<Self, CrtpError> {
        if bytes.len() == len {
            Ok(Self { bytes, at: 0 })
        } else {
            Err(CrtpError::BadLength {
                what,
                expected: len,
                got: bytes.len(),
            })
        }
    }
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        // The length was checked in `exact`; a short read leaves zeros rather than panic.
        if let Some(src) = self.bytes.get(self.at..self.at + N) {
            out.copy_from_slice(src);
        }
        self.at += N;
        out
    }
    fn skip(&mut self, n: usize) {
        self.at += n;
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
}
