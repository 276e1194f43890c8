//! Port 13: platform services — continuous-wave test, legacy arming and crash recovery, user
//! notification (channel 0) and version queries (channel 1).
//!
//! Source: crazyflie-firmware: src/modules/src/platformservice.c,
//! docs/functional-areas/crtp/crtp_platform.md; cflib: crazyflie/platformservice.py.
//!
//! Channel 0 answers by echoing the request packet, rewritten for arming and recovery. On
//! protocol ≥ 12 arming and recovery moved to the supervisor port
//! ([`crate::supervisor::SafetyCommand`] picks the right one).

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::packet::{MAX_DATA, Packet, port};
use crate::setpoint::writer_packet;
use crate::wire::{Reader, Writer};

/// Channel 0 command byte: continuous wave.
pub const CMD_SET_CONTINUOUS_WAVE: u8 = 0;
/// Channel 0 command byte: arm/disarm (deprecated for the supervisor port).
pub const CMD_ARM: u8 = 1;
/// Channel 0 command byte: crash recovery (deprecated for the supervisor port).
pub const CMD_CRASH_RECOVERY: u8 = 2;
/// Channel 0 command byte: user notification LED sequence.
pub const CMD_USER_NOTIFICATION: u8 = 3;

/// Channel 1 command byte: CRTP protocol version.
pub const VERSION_PROTOCOL: u8 = 0;
/// Channel 1 command byte: firmware version tag.
pub const VERSION_FIRMWARE: u8 = 1;
/// Channel 1 command byte: device type name.
pub const VERSION_DEVICE_TYPE: u8 = 2;

/// Longest version or device-type string a reply carries (30 data bytes minus the command).
pub const MAX_VERSION_STRING: usize = MAX_DATA - 1;

fn flag(r: &mut Reader<'_>) -> Result<bool, DecodeError> {
    Ok(r.u8()? != 0)
}

fn unknown(channel: u8, byte: u8) -> DecodeError {
    DecodeError::UnknownType {
        port: port::PLATFORM,
        channel,
        byte,
    }
}

/// A channel-0 platform command (host to Crazyflie). Flags decode as non-zero = true.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlatformCommand {
    /// `00 <enable>`: unmodulated carrier on the Crazyflie's radio (jams the link; for RF
    /// tests, over USB). Echoed back unchanged.
    SetContinuousWave {
        /// carrier on
        enable: bool,
    },
    /// `01 <arm>`: arm or disarm (protocol < 12).
    Arm {
        /// true arms, false disarms
        arm: bool,
    },
    /// `02`: recover from a crash (protocol < 12).
    CrashRecovery,
    /// `03 <ok>`: play the success or failure LED sequence.
    UserNotification {
        /// true: success pattern, false: failure pattern
        success: bool,
    },
}

impl PlatformCommand {
    /// cflib `PlatformService.send_arming_request` on protocol < 12.
    pub fn arming_request(arm: bool) -> PlatformCommand {
        PlatformCommand::Arm { arm }
    }

    /// cflib `PlatformService.send_crash_recovery_request` on protocol < 12.
    pub fn crash_recovery() -> PlatformCommand {
        PlatformCommand::CrashRecovery
    }
}

impl Command for PlatformCommand {
    const PORT: u8 = port::PLATFORM;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        match *self {
            PlatformCommand::SetContinuousWave { enable } => {
                w.u8(CMD_SET_CONTINUOUS_WAVE).u8(u8::from(enable));
            }
            PlatformCommand::Arm { arm } => {
                w.u8(CMD_ARM).u8(u8::from(arm));
            }
            PlatformCommand::CrashRecovery => {
                w.u8(CMD_CRASH_RECOVERY);
            }
            PlatformCommand::UserNotification { success } => {
                w.u8(CMD_USER_NOTIFICATION).u8(u8::from(success));
            }
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "platform command")?;
        let mut r = Reader::new(packet.data(), "platform command");
        let c = match r.u8()? {
            CMD_SET_CONTINUOUS_WAVE => PlatformCommand::SetContinuousWave {
                enable: flag(&mut r)?,
            },
            CMD_ARM => PlatformCommand::Arm { arm: flag(&mut r)? },
            CMD_CRASH_RECOVERY => PlatformCommand::CrashRecovery,
            CMD_USER_NOTIFICATION => PlatformCommand::UserNotification {
                success: flag(&mut r)?,
            },
            b => return Err(unknown(Self::CHANNEL, b)),
        };
        r.finish()?;
        Ok(c)
    }
}

impl Describe for PlatformCommand {
    fn kind(&self) -> &'static str {
        match self {
            PlatformCommand::SetContinuousWave { .. } => "platform_set_continuous_wave",
            PlatformCommand::Arm { .. } => "platform_arm",
            PlatformCommand::CrashRecovery => "platform_crash_recovery",
            PlatformCommand::UserNotification { .. } => "platform_user_notification",
        }
    }

    fn fields(&self) -> Vec<Field> {
        match *self {
            PlatformCommand::SetContinuousWave { enable } => {
                vec![Field::new("enable", Value::Bool(enable))]
            }
            PlatformCommand::Arm { arm } => vec![Field::new("arm", Value::Bool(arm))],
            PlatformCommand::CrashRecovery => vec![],
            PlatformCommand::UserNotification { success } => {
                vec![Field::new("success", Value::Bool(success))]
            }
        }
    }
}

/// A channel-0 answer (Crazyflie to host).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlatformReply {
    /// `00 <enable>`: the continuous-wave request echoed.
    ContinuousWave {
        /// carrier on
        enable: bool,
    },
    /// `01 <success> <isArmed>`.
    Arm {
        /// the request was accepted
        success: bool,
        /// armed after the request
        is_armed: bool,
    },
    /// `02 <success> <notCrashed>`.
    CrashRecovery {
        /// the request was accepted
        success: bool,
        /// no longer in the crashed state
        not_crashed: bool,
    },
    /// An empty packet: the acknowledgement of a user notification.
    UserNotificationAck,
}

impl Command for PlatformReply {
    const PORT: u8 = port::PLATFORM;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        match *self {
            PlatformReply::ContinuousWave { enable } => {
                w.u8(CMD_SET_CONTINUOUS_WAVE).u8(u8::from(enable));
            }
            PlatformReply::Arm { success, is_armed } => {
                w.u8(CMD_ARM).u8(u8::from(success)).u8(u8::from(is_armed));
            }
            PlatformReply::CrashRecovery {
                success,
                not_crashed,
            } => {
                w.u8(CMD_CRASH_RECOVERY)
                    .u8(u8::from(success))
                    .u8(u8::from(not_crashed));
            }
            PlatformReply::UserNotificationAck => {}
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "platform reply")?;
        if packet.data_len() == 0 {
            return Ok(PlatformReply::UserNotificationAck);
        }
        let mut r = Reader::new(packet.data(), "platform reply");
        let c = match r.u8()? {
            CMD_SET_CONTINUOUS_WAVE => PlatformReply::ContinuousWave {
                enable: flag(&mut r)?,
            },
            CMD_ARM => PlatformReply::Arm {
                success: flag(&mut r)?,
                is_armed: flag(&mut r)?,
            },
            CMD_CRASH_RECOVERY => PlatformReply::CrashRecovery {
                success: flag(&mut r)?,
                not_crashed: flag(&mut r)?,
            },
            b => return Err(unknown(Self::CHANNEL, b)),
        };
        r.finish()?;
        Ok(c)
    }
}

impl Describe for PlatformReply {
    fn kind(&self) -> &'static str {
        match self {
            PlatformReply::ContinuousWave { .. } => "platform_continuous_wave_reply",
            PlatformReply::Arm { .. } => "platform_arm_reply",
            PlatformReply::CrashRecovery { .. } => "platform_crash_recovery_reply",
            PlatformReply::UserNotificationAck => "platform_user_notification_ack",
        }
    }

    fn fields(&self) -> Vec<Field> {
        match *self {
            PlatformReply::ContinuousWave { enable } => {
                vec![Field::new("enable", Value::Bool(enable))]
            }
            PlatformReply::Arm { success, is_armed } => vec![
                Field::new("success", Value::Bool(success)),
                Field::new("is_armed", Value::Bool(is_armed)),
            ],
            PlatformReply::CrashRecovery {
                success,
                not_crashed,
            } => vec![
                Field::new("success", Value::Bool(success)),
                Field::new("not_crashed", Value::Bool(not_crashed)),
            ],
            PlatformReply::UserNotificationAck => vec![],
        }
    }
}

/// A channel-1 version request: one command byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum VersionRequest {
    /// `00`: CRTP protocol version.
    ProtocolVersion,
    /// `01`: firmware version tag.
    FirmwareVersion,
    /// `02`: device type name.
    DeviceType,
}

impl VersionRequest {
    /// The command byte.
    pub fn byte(self) -> u8 {
        match self {
            VersionRequest::ProtocolVersion => VERSION_PROTOCOL,
            VersionRequest::FirmwareVersion => VERSION_FIRMWARE,
            VersionRequest::DeviceType => VERSION_DEVICE_TYPE,
        }
    }
}

impl Command for VersionRequest {
    const PORT: u8 = port::PLATFORM;
    const CHANNEL: u8 = 1;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        w.u8(self.byte());
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "version request")?;
        let mut r = Reader::new(packet.data(), "version request");
        let q = match r.u8()? {
            VERSION_PROTOCOL => VersionRequest::ProtocolVersion,
            VERSION_FIRMWARE => VersionRequest::FirmwareVersion,
            VERSION_DEVICE_TYPE => VersionRequest::DeviceType,
            b => return Err(unknown(Self::CHANNEL, b)),
        };
        r.finish()?;
        Ok(q)
    }
}

impl Describe for VersionRequest {
    fn kind(&self) -> &'static str {
        match self {
            VersionRequest::ProtocolVersion => "get_protocol_version",
            VersionRequest::FirmwareVersion => "get_firmware_version",
            VersionRequest::DeviceType => "get_device_type",
        }
    }

    fn fields(&self) -> Vec<Field> {
        vec![]
    }
}

/// A channel-1 version reply.
///
/// Strings carry no NUL on the wire (the firmware sends `strlen + 1` bytes, command included);
/// decoding drops trailing NULs and replaces invalid UTF-8; encoding truncates to
/// [`MAX_VERSION_STRING`] bytes as the firmware does (at a byte, so a multi-byte character may be
/// cut and come back as U+FFFD).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum VersionReply {
    /// `00` + `i32` LE (the docs say one byte; the firmware writes an `int`, cflib reads byte 1).
    ProtocolVersion(i32),
    /// `01` + tag, e.g. "2026.08".
    FirmwareVersion(String),
    /// `02` + name: "CF2.1", "CF20", "C21B", "RZ10", "RR10".
    DeviceType(String),
}

impl VersionReply {
    /// The protocol version as cflib sees it (low byte), if this is that reply.
    pub fn protocol_version(&self) -> Option<u8> {
        match self {
            VersionReply::ProtocolVersion(v) => Some((*v & 0xFF) as u8),
            _ => None,
        }
    }
}

fn text(bytes: &[u8]) -> String {
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

impl Command for VersionReply {
    const PORT: u8 = port::PLATFORM;
    const CHANNEL: u8 = 1;

    fn encode(&self) -> Packet {
        let mut w = Writer::new();
        match self {
            VersionReply::ProtocolVersion(v) => {
                w.u8(VERSION_PROTOCOL).i32(*v);
            }
            VersionReply::FirmwareVersion(s) | VersionReply::DeviceType(s) => {
                let cmd = if matches!(self, VersionReply::FirmwareVersion(_)) {
                    VERSION_FIRMWARE
                } else {
                    VERSION_DEVICE_TYPE
                };
                let b = s.as_bytes();
                w.u8(cmd).bytes(&b[..b.len().min(MAX_VERSION_STRING)]);
            }
        }
        writer_packet(&w, Self::PORT, Self::CHANNEL)
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "version reply")?;
        let mut r = Reader::new(packet.data(), "version reply");
        let v = match r.u8()? {
            VERSION_PROTOCOL => {
                let v = r.i32()?;
                r.finish()?;
                VersionReply::ProtocolVersion(v)
            }
            VERSION_FIRMWARE => VersionReply::FirmwareVersion(text(r.remaining())),
            VERSION_DEVICE_TYPE => VersionReply::DeviceType(text(r.remaining())),
            b => return Err(unknown(Self::CHANNEL, b)),
        };
        Ok(v)
    }
}

impl Describe for VersionReply {
    fn kind(&self) -> &'static str {
        match self {
            VersionReply::ProtocolVersion(_) => "protocol_version",
            VersionReply::FirmwareVersion(_) => "firmware_version",
            VersionReply::DeviceType(_) => "device_type",
        }
    }

    fn fields(&self) -> Vec<Field> {
        match self {
            VersionReply::ProtocolVersion(v) => {
                vec![Field::new("version", Value::Int(i64::from(*v)))]
            }
            VersionReply::FirmwareVersion(s) => vec![Field::new("tag", Value::Text(s.clone()))],
            VersionReply::DeviceType(s) => vec![Field::new("name", Value::Text(s.clone()))],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn layouts() {
        // #25 (protocol < 12 arming fallback).
        let a = PlatformCommand::arming_request(true);
        assert_eq!(a.encode().to_vec(), [0xDC, 0x01, 0x01]);
        assert_eq!(PlatformCommand::decode(&a.encode()), Ok(a));
        assert_eq!(
            PlatformCommand::crash_recovery().encode().to_vec(),
            [0xDC, 0x02]
        );
        assert_eq!(
            VersionRequest::ProtocolVersion.encode().to_vec(),
            [0xDD, 0x00]
        );
        let v = VersionReply::ProtocolVersion(12);
        assert_eq!(v.encode().to_vec(), [0xDD, 0x00, 12, 0, 0, 0]);
        assert_eq!(VersionReply::decode(&v.encode()), Ok(v.clone()));
        assert_eq!(v.protocol_version(), Some(12));
        let fw = VersionReply::FirmwareVersion("2026.08".into());
        assert_eq!(fw.encode().to_vec(), b"\xDD\x012026.08".to_vec());
        assert_eq!(VersionReply::decode(&fw.encode()), Ok(fw));
        let r = PlatformReply::Arm {
            success: true,
            is_armed: true,
        };
        assert_eq!(r.encode().to_vec(), [0xDC, 0x01, 0x01, 0x01]);
        assert_eq!(PlatformReply::decode(&r.encode()), Ok(r));
        let ack = Packet::new(13, 0, &[]).unwrap();
        assert_eq!(
            PlatformReply::decode(&ack),
            Ok(PlatformReply::UserNotificationAck)
        );
    }

    #[test]
    fn strings_are_bounded_and_lossy() {
        let long = VersionReply::DeviceType("x".repeat(40));
        let p = long.encode();
        assert_eq!(p.data_len(), 30);
        assert_eq!(
            VersionReply::decode(&p),
            Ok(VersionReply::DeviceType("x".repeat(29)))
        );
        let p = Packet::new(13, 1, &[2, b'C', 0xFF, b'F', 0, 0]).unwrap();
        assert_eq!(
            VersionReply::decode(&p),
            Ok(VersionReply::DeviceType("C\u{FFFD}F".into()))
        );
        let p = Packet::new(13, 1, &[0, 12, 0, 0, 0, 0]).unwrap();
        assert!(matches!(
            VersionReply::decode(&p),
            Err(DecodeError::Length { .. })
        ));
        let p = Packet::new(13, 1, &[1, 0]).unwrap();
        assert!(matches!(
            VersionRequest::decode(&p),
            Err(DecodeError::Length { .. })
        ));
    }

    fn command() -> impl Strategy<Value = PlatformCommand> {
        prop_oneof![
            any::<bool>().prop_map(|enable| PlatformCommand::SetContinuousWave { enable }),
            any::<bool>().prop_map(|arm| PlatformCommand::Arm { arm }),
            Just(PlatformCommand::CrashRecovery),
            any::<bool>().prop_map(|success| PlatformCommand::UserNotification { success }),
        ]
    }

    fn reply() -> impl Strategy<Value = PlatformReply> {
        prop_oneof![
            any::<bool>().prop_map(|enable| PlatformReply::ContinuousWave { enable }),
            (any::<bool>(), any::<bool>())
                .prop_map(|(success, is_armed)| PlatformReply::Arm { success, is_armed }),
            (any::<bool>(), any::<bool>()).prop_map(|(success, not_crashed)| {
                PlatformReply::CrashRecovery {
                    success,
                    not_crashed,
                }
            }),
            Just(PlatformReply::UserNotificationAck),
        ]
    }

    proptest! {
        #[test]
        fn round_trips(c in command(), r in reply(), v in any::<i32>(), s in "[ -~]{0,29}") {
            prop_assert_eq!(PlatformCommand::decode(&c.encode()), Ok(c));
            prop_assert_eq!(PlatformReply::decode(&r.encode()), Ok(r));
            let pv = VersionReply::ProtocolVersion(v);
            prop_assert_eq!(VersionReply::decode(&pv.encode()), Ok(pv));
            let fw = VersionReply::FirmwareVersion(s.trim_end_matches('\0').to_string());
            prop_assert_eq!(VersionReply::decode(&fw.encode()), Ok(fw));
            for q in [VersionRequest::ProtocolVersion, VersionRequest::FirmwareVersion, VersionRequest::DeviceType] {
                prop_assert_eq!(VersionRequest::decode(&q.encode()), Ok(q));
            }
        }

        #[test]
        fn decode_arbitrary_never_panics(bytes in crate::decode::strategies::raw_packet(&[(13, 0), (13, 1)])) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                if let Ok(m) = PlatformCommand::decode(&p) { prop_assert_eq!(m.encode().data_len(), p.data_len()); let _ = m.fields(); }
                if let Ok(m) = PlatformReply::decode(&p) { prop_assert_eq!(m.encode().data_len(), p.data_len()); let _ = m.fields(); }
                if let Ok(m) = VersionRequest::decode(&p) { let _ = m.fields(); }
                if let Ok(m) = VersionReply::decode(&p) { let _ = m.fields(); }
            }
        }
    }
}
