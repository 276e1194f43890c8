//! Port 9 (protocol ≥ 12): the supervisor — arming, crash recovery, emergency stop and its
//! watchdog (channel 1), state queries (channel 0); plus [`SafetyCommand`], which picks the
//! port older firmware uses for the same request, as cflib does.
//!
//! Source: crazyflie-firmware: src/modules/src/crtp_supervisor.c,
//! src/modules/interface/crtp_supervisor.h, docs/functional-areas/crtp/crtp_supervisor.md;
//! cflib: crazyflie/supervisor.py. Replies carry `cmd | 0x80` in byte 0.

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::localization::LocalizationGeneric;
use crate::packet::{Packet, port};
use crate::platform::PlatformCommand;
use crate::setpoint::writer_packet;
use crate::wire::{Reader, Writer};

/// First CRTP protocol version with the supervisor port.
pub const SUPERVISOR_PROTOCOL_VERSION: u8 = 12;

/// Bit set in byte 0 of every supervisor reply.
pub const RESPONSE_BIT: u8 = 0x80;

/// Channel 1 command byte: arm/disarm.
pub const CMD_ARM: u8 = 0x01;
/// Channel 1 command byte: recover from a crash.
pub const CMD_RECOVER: u8 = 0x02;
/// Channel 1 command byte: emergency stop.
pub const CMD_EMERGENCY_STOP: u8 = 0x03;
/// Channel 1 command byte: emergency-stop watchdog keepalive.
pub const CMD_EMERGENCY_STOP_WATCHDOG: u8 = 0x04;

fn flag(r: &mut Reader<'_>) -> Result<bool, DecodeError> {
    Ok(r.u8()? != 0)
}

fn unknown(channel: u8, byte: u8) -> DecodeError {
    DecodeError::UnknownType {
        port: port::SUPERVISOR,
        channel,
        byte,
    }
}

/// A channel-1 supervisor command. No reply for the emergency stop and its watchdog.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorCommand {
    /// `01 <arm>`: arm (accepted only in PreFlChecksPassed) or disarm; non-zero = arm.
    Arm {
        /// true arms, false disarms
        arm: bool,
    },
    /// `02`: recover from the crashed state (only when upright).
    Recover,
    /// `03`: emergency stop, latched until reboot.
    EmergencyStop,
    /// `04`: watchdog keepalive; after the first, one must follow within 1000 ms or the
    /// supervisor stops the motors.
    EmergencyStopWatchdog,
}

impl SupervisorCommand {
    /// The command byte.
    pub fn command_byte(&self) -> u8 {
        match self {
            SupervisorCommand::Arm { .. } => CMD_ARM,
            SupervisorCommand::Recover => CMD_RECOVER,
            SupervisorCommand::EmergencyStop => CMD_EMERGENCY_STOP,
            SupervisorCommand::EmergencyStopWatchdog => CMD_EMERGENCY_STOP_WATCHDOG,
        }
    }
}

impl Command for SupervisorCommand {
    const PORT: u8 = port::SUPERVISOR;
    const CHANNEL: u8 = 1;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.command_byte());
        if let SupervisorCommand::Arm { arm } = self {
            w.u8(u8::from(*arm));
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "supervisor command")?;
        let mut r = Reader::new(packet.data(), "supervisor command");
        let c = match r.u8()? {
            CMD_ARM => SupervisorCommand::Arm { arm: flag(&mut r)? },
            CMD_RECOVER => SupervisorCommand::Recover,
            CMD_EMERGENCY_STOP => SupervisorCommand::EmergencyStop,
            CMD_EMERGENCY_STOP_WATCHDOG => SupervisorCommand::EmergencyStopWatchdog,
            b => return Err(unknown(Self::CHANNEL, b)),
        };
        r.finish()?;
        Ok(c)
    }
}

impl Describe for SupervisorCommand {
    fn kind(&self) -> &'static str {
        match self {
            SupervisorCommand::Arm { .. } => "supervisor_arm",
            SupervisorCommand::Recover => "supervisor_recover",
            SupervisorCommand::EmergencyStop => "supervisor_emergency_stop",
            SupervisorCommand::EmergencyStopWatchdog => "supervisor_emergency_stop_watchdog",
        }
    }

    fn fields(&self) -> Vec<Field> {
        match self {
            SupervisorCommand::Arm { arm } => vec![Field::new("arm", Value::Bool(*arm))],
            _ => vec![],
        }
    }
}

/// A channel-1 reply: `81 <success> <isArmed>` or `82 <success> <notCrashed>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorCommandReply {
    /// Answer to [`SupervisorCommand::Arm`].
    Arm {
        /// the request was accepted
        success: bool,
        /// armed after the request
        is_armed: bool,
    },
    /// Answer to [`SupervisorCommand::Recover`].
    Recover {
        /// the request was accepted
        success: bool,
        /// no longer crashed
        not_crashed: bool,
    },
}

impl Command for SupervisorCommandReply {
    const PORT: u8 = port::SUPERVISOR;
    const CHANNEL: u8 = 1;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        let (cmd, a, b) = match *self {
            SupervisorCommandReply::Arm { success, is_armed } => (CMD_ARM, success, is_armed),
            SupervisorCommandReply::Recover {
                success,
                not_crashed,
            } => (CMD_RECOVER, success, not_crashed),
        };
        w.u8(cmd | RESPONSE_BIT).u8(u8::from(a)).u8(u8::from(b));
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "supervisor command reply")?;
        let mut r = Reader::new(packet.data(), "supervisor command reply");
        let c = match r.u8()? {
            b if b == CMD_ARM | RESPONSE_BIT => SupervisorCommandReply::Arm {
                success: flag(&mut r)?,
                is_armed: flag(&mut r)?,
            },
            b if b == CMD_RECOVER | RESPONSE_BIT => SupervisorCommandReply::Recover {
                success: flag(&mut r)?,
                not_crashed: flag(&mut r)?,
            },
            b => return Err(unknown(Self::CHANNEL, b)),
        };
        r.finish()?;
        Ok(c)
    }
}

impl Describe for SupervisorCommandReply {
    fn kind(&self) -> &'static str {
        match self {
            SupervisorCommandReply::Arm { .. } => "supervisor_arm_reply",
            SupervisorCommandReply::Recover { .. } => "supervisor_recover_reply",
        }
    }

    fn fields(&self) -> Vec<Field> {
        match *self {
            SupervisorCommandReply::Arm { success, is_armed } => vec![
                Field::new("success", Value::Bool(success)),
                Field::new("is_armed", Value::Bool(is_armed)),
            ],
            SupervisorCommandReply::Recover {
                success,
                not_crashed,
            } => vec![
                Field::new("success", Value::Bool(success)),
                Field::new("not_crashed", Value::Bool(not_crashed)),
            ],
        }
    }
}

/// A channel-0 state query: one byte, 1..=12. Queries 1..=11 ask for bit `n − 1` of the
/// state bitfield; 12 asks for the whole bitfield.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SupervisorQuery {
    /// 0x01
    CanBeArmed,
    /// 0x02
    IsArmed,
    /// 0x03
    IsAutoArmed,
    /// 0x04
    CanFly,
    /// 0x05
    IsFlying,
    /// 0x06
    IsTumbled,
    /// 0x07
    IsLocked,
    /// 0x08
    IsCrashed,
    /// 0x09
    HlControlActive,
    /// 0x0A
    HlTrajFinished,
    /// 0x0B
    HlControlDisabled,
    /// 0x0C: the full bitfield (cflib `read_bitfield`).
    StateBitfield,
}

const QUERIES: [SupervisorQuery; 12] = [
    SupervisorQuery::CanBeArmed,
    SupervisorQuery::IsArmed,
    SupervisorQuery::IsAutoArmed,
    SupervisorQuery::CanFly,
    SupervisorQuery::IsFlying,
    SupervisorQuery::IsTumbled,
    SupervisorQuery::IsLocked,
    SupervisorQuery::IsCrashed,
    SupervisorQuery::HlControlActive,
    SupervisorQuery::HlTrajFinished,
    SupervisorQuery::HlControlDisabled,
    SupervisorQuery::StateBitfield,
];

impl SupervisorQuery {
    /// The query byte (1..=12).
    pub fn byte(self) -> u8 {
        QUERIES
            .iter()
            .position(|&q| q == self)
            .map_or(0, |i| i as u8 + 1)
    }

    /// From the query byte.
    pub fn from_byte(b: u8) -> Option<SupervisorQuery> {
        QUERIES.get(usize::from(b).checked_sub(1)?).copied()
    }

    /// The queried state's name, the firmware's in snake case (`canBeArmed` → `can_be_armed`).
    pub fn name(self) -> &'static str {
        match self {
            SupervisorQuery::CanBeArmed => "can_be_armed",
            SupervisorQuery::IsArmed => "is_armed",
            SupervisorQuery::IsAutoArmed => "is_auto_armed",
            SupervisorQuery::CanFly => "can_fly",
            SupervisorQuery::IsFlying => "is_flying",
            SupervisorQuery::IsTumbled => "is_tumbled",
            SupervisorQuery::IsLocked => "is_locked",
            SupervisorQuery::IsCrashed => "is_crashed",
            SupervisorQuery::HlControlActive => "hl_control_active",
            SupervisorQuery::HlTrajFinished => "hl_traj_finished",
            SupervisorQuery::HlControlDisabled => "hl_control_disabled",
            SupervisorQuery::StateBitfield => "bitfield",
        }
    }
}

impl Command for SupervisorQuery {
    const PORT: u8 = port::SUPERVISOR;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.byte());
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "supervisor query")?;
        let mut r = Reader::new(packet.data(), "supervisor query");
        let b = r.u8()?;
        let q = SupervisorQuery::from_byte(b).ok_or(unknown(Self::CHANNEL, b))?;
        r.finish()?;
        Ok(q)
    }
}

impl Describe for SupervisorQuery {
    fn kind(&self) -> &'static str {
        "supervisor_query"
    }

    fn fields(&self) -> Vec<Field> {
        vec![
            Field::new("cmd", Value::Int(i64::from(self.byte()))),
            Field::new("state", Value::Text(self.name().to_string())),
        ]
    }
}

/// The supervisor state bitfield (port 9 query 0x0C, log `supervisor.info`): bit `n − 1` is
/// query `n`; bit 11 flags a deck fault. Unknown bits are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct SupervisorState(pub u16);

impl SupervisorState {
    /// Bit 0: pre-flight checks passed, arming possible.
    pub const CAN_BE_ARMED: u16 = 1 << 0;
    /// Bit 1: armed.
    pub const IS_ARMED: u16 = 1 << 1;
    /// Bit 2: armed automatically (platforms without arming).
    pub const IS_AUTO_ARMED: u16 = 1 << 2;
    /// Bit 3: ready to fly.
    pub const CAN_FLY: u16 = 1 << 3;
    /// Bit 4: flying.
    pub const IS_FLYING: u16 = 1 << 4;
    /// Bit 5: tumbled.
    pub const IS_TUMBLED: u16 = 1 << 5;
    /// Bit 6: locked (emergency stop or watchdog; reboot required).
    pub const IS_LOCKED: u16 = 1 << 6;
    /// Bit 7: crashed.
    pub const IS_CRASHED: u16 = 1 << 7;
    /// Bit 8: the high-level commander is in control.
    pub const HL_CONTROL_ACTIVE: u16 = 1 << 8;
    /// Bit 9: the high-level trajectory has finished.
    pub const HL_TRAJ_FINISHED: u16 = 1 << 9;
    /// Bit 10: the high-level commander is disabled.
    pub const HL_CONTROL_DISABLED: u16 = 1 << 10;
    /// Bit 11: a deck reported a fault.
    pub const DECK_FAULT: u16 = 1 << 11;

    const NAMES: [(&'static str, u16); 12] = [
        ("can_be_armed", Self::CAN_BE_ARMED),
        ("is_armed", Self::IS_ARMED),
        ("is_auto_armed", Self::IS_AUTO_ARMED),
        ("can_fly", Self::CAN_FLY),
        ("is_flying", Self::IS_FLYING),
        ("is_tumbled", Self::IS_TUMBLED),
        ("is_locked", Self::IS_LOCKED),
        ("is_crashed", Self::IS_CRASHED),
        ("hl_control_active", Self::HL_CONTROL_ACTIVE),
        ("hl_traj_finished", Self::HL_TRAJ_FINISHED),
        ("hl_control_disabled", Self::HL_CONTROL_DISABLED),
        ("deck_fault", Self::DECK_FAULT),
    ];

    /// True if every bit of `mask` is set.
    pub fn contains(self, mask: u16) -> bool {
        self.0 & mask == mask
    }

    /// The answer to single-bit `query`, or `None` for [`SupervisorQuery::StateBitfield`].
    pub fn answer(self, query: SupervisorQuery) -> Option<bool> {
        match query {
            SupervisorQuery::StateBitfield => None,
            q => Some(self.0 >> (q.byte() - 1) & 1 == 1),
        }
    }

    /// Can be armed.
    pub fn can_be_armed(self) -> bool {
        self.contains(Self::CAN_BE_ARMED)
    }
    /// Armed.
    pub fn is_armed(self) -> bool {
        self.contains(Self::IS_ARMED)
    }
    /// Flying.
    pub fn is_flying(self) -> bool {
        self.contains(Self::IS_FLYING)
    }
    /// Locked (reboot required).
    pub fn is_locked(self) -> bool {
        self.contains(Self::IS_LOCKED)
    }
    /// Crashed.
    pub fn is_crashed(self) -> bool {
        self.contains(Self::IS_CRASHED)
    }
    /// Tumbled.
    pub fn is_tumbled(self) -> bool {
        self.contains(Self::IS_TUMBLED)
    }
    /// Ready to fly.
    pub fn can_fly(self) -> bool {
        self.contains(Self::CAN_FLY)
    }

    /// Named flags, one field per known bit, then the raw value.
    pub fn fields(self) -> Vec<Field> {
        let mut v: Vec<Field> = Self::NAMES
            .iter()
            .map(|&(n, m)| Field::new(n, Value::Bool(self.contains(m))))
            .collect();
        v.push(Field::new("bitfield", Value::Int(i64::from(self.0))));
        v
    }
}

/// A channel-0 reply: `cmd|0x80, u8 0/1` for queries 1..=11, `8C, u16` for the bitfield.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorInfoReply {
    /// Answer to a single-bit query (never [`SupervisorQuery::StateBitfield`]).
    Flag {
        /// the query answered
        query: SupervisorQuery,
        /// the state bit
        value: bool,
    },
    /// Answer to [`SupervisorQuery::StateBitfield`].
    Bitfield(SupervisorState),
}

impl SupervisorInfoReply {
    /// The firmware's answer to `query` given its state (for the simulator).
    pub fn answer(query: SupervisorQuery, state: SupervisorState) -> SupervisorInfoReply {
        match state.answer(query) {
            Some(value) => SupervisorInfoReply::Flag { query, value },
            None => SupervisorInfoReply::Bitfield(state),
        }
    }
}

impl Command for SupervisorInfoReply {
    const PORT: u8 = port::SUPERVISOR;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        match *self {
            SupervisorInfoReply::Flag { query, value } => {
                // A Flag holding the bitfield query is not a valid reply; encode its
                // bitfield form so the packet stays well-formed.
                if query == SupervisorQuery::StateBitfield {
                    w.u8(query.byte() | RESPONSE_BIT).u16(u16::from(value));
                } else {
                    w.u8(query.byte() | RESPONSE_BIT).u8(u8::from(value));
                }
            }
            SupervisorInfoReply::Bitfield(s) => {
                w.u8(SupervisorQuery::StateBitfield.byte() | RESPONSE_BIT)
                    .u16(s.0);
            }
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "supervisor info reply")?;
        let mut r = Reader::new(packet.data(), "supervisor info reply");
        let b = r.u8()?;
        let query = (b & RESPONSE_BIT != 0)
            .then(|| SupervisorQuery::from_byte(b & !RESPONSE_BIT))
            .flatten()
            .ok_or(unknown(Self::CHANNEL, b))?;
        let reply = if query == SupervisorQuery::StateBitfield {
            SupervisorInfoReply::Bitfield(SupervisorState(r.u16()?))
        } else {
            SupervisorInfoReply::Flag {
                query,
                value: flag(&mut r)?,
            }
        };
        r.finish()?;
        Ok(reply)
    }
}

impl Describe for SupervisorInfoReply {
    fn kind(&self) -> &'static str {
        match self {
            SupervisorInfoReply::Flag { .. } => "supervisor_info_reply",
            SupervisorInfoReply::Bitfield(_) => "supervisor_state",
        }
    }

    fn fields(&self) -> Vec<Field> {
        match *self {
            SupervisorInfoReply::Flag { query, value } => {
                vec![Field::new(query.name(), Value::Bool(value))]
            }
            SupervisorInfoReply::Bitfield(s) => s.fields(),
        }
    }
}

/// A safety request routed by protocol version, as cflib's `Supervisor` does: the supervisor
/// port on protocol ≥ 12, else the platform port (arming, recovery) or the localization port
/// (emergency stop and watchdog).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SafetyCommand {
    /// Protocol ≥ 12.
    Supervisor(SupervisorCommand),
    /// Protocol < 12: arming and crash recovery (port 13 ch 0).
    Platform(PlatformCommand),
    /// Protocol < 12: emergency stop and watchdog (port 6 ch 1 types 3/4).
    Localization(LocalizationGeneric),
}

impl SafetyCommand {
    /// cflib `send_arming_request`.
    pub fn arming_request(arm: bool, protocol_version: u8) -> SafetyCommand {
        if protocol_version >= SUPERVISOR_PROTOCOL_VERSION {
            SafetyCommand::Supervisor(SupervisorCommand::Arm { arm })
        } else {
            SafetyCommand::Platform(PlatformCommand::Arm { arm })
        }
    }

    /// cflib `send_crash_recovery_request`.
    pub fn crash_recovery(protocol_version: u8) -> SafetyCommand {
        if protocol_version >= SUPERVISOR_PROTOCOL_VERSION {
            SafetyCommand::Supervisor(SupervisorCommand::Recover)
        } else {
            SafetyCommand::Platform(PlatformCommand::CrashRecovery)
        }
    }

    /// cflib `send_emergency_stop`.
    pub fn emergency_stop(protocol_version: u8) -> SafetyCommand {
        if protocol_version >= SUPERVISOR_PROTOCOL_VERSION {
            SafetyCommand::Supervisor(SupervisorCommand::EmergencyStop)
        } else {
            SafetyCommand::Localization(LocalizationGeneric::EmergencyStop)
        }
    }

    /// cflib `send_emergency_stop_watchdog`.
    pub fn emergency_stop_watchdog(protocol_version: u8) -> SafetyCommand {
        if protocol_version >= SUPERVISOR_PROTOCOL_VERSION {
            SafetyCommand::Supervisor(SupervisorCommand::EmergencyStopWatchdog)
        } else {
            SafetyCommand::Localization(LocalizationGeneric::EmergencyStopWatchdog)
        }
    }

    /// The packet to send.
    pub fn encode(&self) -> Packet {
        match self {
            SafetyCommand::Supervisor(c) => c.encode(),
            SafetyCommand::Platform(c) => c.encode(),
            SafetyCommand::Localization(c) => c.encode(),
        }
    }

    /// Decode whichever of the three forms `packet` is.
    pub fn decode(packet: &Packet) -> Result<SafetyCommand, DecodeError> {
        match (packet.port(), packet.channel()) {
            (port::SUPERVISOR, 1) => {
                SupervisorCommand::decode(packet).map(SafetyCommand::Supervisor)
            }
            (port::PLATFORM, 0) => match PlatformCommand::decode(packet)? {
                c @ (PlatformCommand::Arm { .. } | PlatformCommand::CrashRecovery) => {
                    Ok(SafetyCommand::Platform(c))
                }
                _ => Err(unknown_platform(packet)),
            },
            (port::LOCALIZATION, 1) => match LocalizationGeneric::decode(packet)? {
                c @ (LocalizationGeneric::EmergencyStop
                | LocalizationGeneric::EmergencyStopWatchdog) => Ok(SafetyCommand::Localization(c)),
                _ => Err(unknown_platform(packet)),
            },
            (p, c) => Err(DecodeError::WrongPort {
                port: p,
                channel: c,
                expected: "safety command (port 9 ch 1, 13 ch 0 or 6 ch 1)",
            }),
        }
    }
}

fn unknown_platform(packet: &Packet) -> DecodeError {
    DecodeError::UnknownType {
        port: packet.port(),
        channel: packet.channel(),
        byte: packet.data().first().copied().unwrap_or(0),
    }
}

impl Describe for SafetyCommand {
    fn kind(&self) -> &'static str {
        match self {
            SafetyCommand::Supervisor(c) => c.kind(),
            SafetyCommand::Platform(c) => c.kind(),
            SafetyCommand::Localization(c) => c.kind(),
        }
    }

    fn fields(&self) -> Vec<Field> {
        match self {
            SafetyCommand::Supervisor(c) => c.fields(),
            SafetyCommand::Platform(c) => c.fields(),
            SafetyCommand::Localization(c) => c.fields(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn vectors_9_2() {
        // #24, #25
        assert_eq!(
            SafetyCommand::arming_request(true, 12).encode().to_vec(),
            [0x9D, 0x01, 0x01]
        );
        assert_eq!(
            SafetyCommand::arming_request(true, 10).encode().to_vec(),
            [0xDC, 0x01, 0x01]
        );
        // #26, #27
        assert_eq!(
            SafetyCommand::emergency_stop(12).encode().to_vec(),
            [0x9D, 0x03]
        );
        assert_eq!(
            SafetyCommand::emergency_stop(10).encode().to_vec(),
            [0x6D, 0x03]
        );
        // #28
        assert_eq!(
            SafetyCommand::emergency_stop_watchdog(12).encode().to_vec(),
            [0x9D, 0x04]
        );
        assert_eq!(
            SafetyCommand::emergency_stop_watchdog(11).encode().to_vec(),
            [0x6D, 0x04]
        );
        // #29
        assert_eq!(
            SupervisorQuery::StateBitfield.encode().to_vec(),
            [0x9C, 0x0C]
        );
        assert_eq!(
            SafetyCommand::crash_recovery(12).encode().to_vec(),
            [0x9D, 0x02]
        );
        assert_eq!(
            SafetyCommand::crash_recovery(11).encode().to_vec(),
            [0xDC, 0x02]
        );
        for pv in [10, 12] {
            for c in [
                SafetyCommand::arming_request(false, pv),
                SafetyCommand::crash_recovery(pv),
                SafetyCommand::emergency_stop(pv),
                SafetyCommand::emergency_stop_watchdog(pv),
            ] {
                assert_eq!(SafetyCommand::decode(&c.encode()), Ok(c));
            }
        }
        assert!(SafetyCommand::decode(&PlatformCommand::CrashRecovery.encode()).is_ok());
        assert!(
            SafetyCommand::decode(&PlatformCommand::SetContinuousWave { enable: true }.encode())
                .is_err()
        );
    }

    #[test]
    fn replies() {
        let s = SupervisorState(SupervisorState::CAN_BE_ARMED | SupervisorState::IS_FLYING);
        let r = SupervisorInfoReply::answer(SupervisorQuery::StateBitfield, s);
        assert_eq!(r.encode().to_vec(), [0x9C, 0x8C, 0x11, 0x00]);
        assert_eq!(SupervisorInfoReply::decode(&r.encode()), Ok(r));
        let r = SupervisorInfoReply::answer(SupervisorQuery::IsFlying, s);
        assert_eq!(r.encode().to_vec(), [0x9C, 0x85, 0x01]);
        assert_eq!(
            SupervisorInfoReply::answer(SupervisorQuery::IsArmed, s),
            SupervisorInfoReply::Flag {
                query: SupervisorQuery::IsArmed,
                value: false
            }
        );
        let a = SupervisorCommandReply::Arm {
            success: true,
            is_armed: true,
        };
        assert_eq!(a.encode().to_vec(), [0x9D, 0x81, 0x01, 0x01]);
        assert_eq!(SupervisorCommandReply::decode(&a.encode()), Ok(a));
        // Requests are not replies.
        assert!(SupervisorInfoReply::decode(&SupervisorQuery::IsArmed.encode()).is_err());
        assert!(SupervisorCommandReply::decode(&SupervisorCommand::Recover.encode()).is_err());
        assert!(s.is_flying() && s.can_be_armed() && !s.is_locked());
        assert_eq!(s.fields().len(), 13);
    }

    #[test]
    fn query_bytes() {
        for b in 1..=12u8 {
            assert_eq!(SupervisorQuery::from_byte(b).unwrap().byte(), b);
        }
        assert_eq!(SupervisorQuery::from_byte(0), None);
        assert_eq!(SupervisorQuery::from_byte(13), None);
        // Query n reads bit n-1.
        for b in 1..=11u8 {
            let q = SupervisorQuery::from_byte(b).unwrap();
            assert_eq!(SupervisorState(1 << (b - 1)).answer(q), Some(true));
            assert_eq!(SupervisorState(!(1 << (b - 1))).answer(q), Some(false));
        }
    }

    proptest! {
        #[test]
        fn round_trips(q in 1u8..=12, bits in any::<u16>(), arm in any::<bool>(), a in any::<bool>(), b in any::<bool>()) {
            let q = SupervisorQuery::from_byte(q).unwrap();
            prop_assert_eq!(SupervisorQuery::decode(&q.encode()), Ok(q));
            let r = SupervisorInfoReply::answer(q, SupervisorState(bits));
            prop_assert_eq!(SupervisorInfoReply::decode(&r.encode()), Ok(r));
            for c in [SupervisorCommand::Arm { arm }, SupervisorCommand::Recover,
                      SupervisorCommand::EmergencyStop, SupervisorCommand::EmergencyStopWatchdog] {
                prop_assert_eq!(SupervisorCommand::decode(&c.encode()), Ok(c));
            }
            for c in [SupervisorCommandReply::Arm { success: a, is_armed: b },
                      SupervisorCommandReply::Recover { success: a, not_crashed: b }] {
                prop_assert_eq!(SupervisorCommandReply::decode(&c.encode()), Ok(c));
            }
        }

        #[test]
        fn decode_arbitrary_never_panics(bytes in crate::decode::strategies::raw_packet(&[(9, 0), (9, 1), (13, 0), (6, 1)])) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                if let Ok(m) = SupervisorCommand::decode(&p) { prop_assert_eq!(m.encode().data_len(), p.data_len()); let _ = m.fields(); }
                if let Ok(m) = SupervisorCommandReply::decode(&p) { prop_assert_eq!(m.encode().data_len(), p.data_len()); let _ = m.fields(); }
                if let Ok(m) = SupervisorQuery::decode(&p) { prop_assert_eq!(m.encode().data_len(), p.data_len()); let _ = m.fields(); }
                if let Ok(m) = SupervisorInfoReply::decode(&p) { prop_assert_eq!(m.encode().data_len(), p.data_len()); let _ = m.fields(); }
                if let Ok(m) = SafetyCommand::decode(&p) { prop_assert_eq!(m.encode().data_len(), p.data_len()); let _ = m.fields(); }
            }
        }
    }
}
