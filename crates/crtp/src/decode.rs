//! Decode any command or reply of the typed command modules into a name and fields, for
//! display (`streamline crtp decode`).
//!
//! The same port and channel often carry a request one way and a reply the other (port 8, 9,
//! 13, 15), so the caller says which way the packet travelled. Ports without a decoder
//! (memory, client debug) are reported as [`DecodeError::WrongPort`].
//!
//! A null header (`(h & 0xF3) == 0xF3`) with data is not CRTP but a service packet the
//! Crazyflie's radio chip handles itself (nrf-firmware: src/esb.c; see
//! `docs/crazyflie-protocol.md` §2.3): `FF 05 xx` is cflib's safelink handshake (the nRF echoes
//! it in the ack) and `FF 03 cmd value` radio control. These decode as `safelink` (uplink) /
//! `safelink_ack` (downlink) with the field `enable`, and `radio_control` with `command` and
//! `value`.

use crate::command::{Command, Describe, Field, Value};
use crate::console::ConsoleText;
use crate::error::DecodeError;
use crate::hl::{HlCommand, HlReply};
use crate::link_service::{LinkEcho, LinkSink, NullPacket, SourceReply, SourceRequest};
use crate::localization::{ExternalPosition, LocalizationGeneric, PackedPositions};
use crate::packet::{Packet, port};
use crate::platform::{PlatformCommand, PlatformReply, VersionReply, VersionRequest};
use crate::rpyt::RpytSetpoint;
use crate::setpoint::{GenericSetpoint, NotifySetpointsStop};
use crate::supervisor::{
    SupervisorCommand, SupervisorCommandReply, SupervisorInfoReply, SupervisorQuery,
};

pub use crate::pcap::Direction;

/// A decoded message: its kind and fields (see [`Describe`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Described {
    /// message name, e.g. `"velocity_world"`
    pub kind: &'static str,
    /// fields in wire order
    pub fields: Vec<Field>,
}

fn described<T: Describe>(m: T) -> Described {
    Described {
        kind: m.kind(),
        fields: m.fields(),
    }
}

fn boxed(m: Box<dyn Describe>) -> Described {
    Described {
        kind: m.kind(),
        fields: m.fields(),
    }
}

fn with<T: Command + Describe>(p: &Packet) -> Result<Described, DecodeError> {
    T::decode(p).map(described)
}

/// Service byte of the safelink handshake after a null header (nrf-firmware: src/esb.c).
const NRF_SAFELINK: u8 = 0x05;
/// Service byte of radio control (channel, data rate, power) after a null header.
const NRF_RADIO_CONTROL: u8 = 0x03;

/// A null-header packet with data: one of the services the nRF51 answers without the STM32.
fn nrf_service(data: &[u8], direction: Direction) -> Result<Described, DecodeError> {
    let unknown = |byte| DecodeError::UnknownType {
        port: port::LINK,
        channel: 3,
        byte,
    };
    match data {
        [NRF_SAFELINK, rest @ ..] => {
            let what = "safelink packet";
            let enable = match rest {
                [0] => false,
                [1] => true,
                [_] => {
                    return Err(DecodeError::Invalid {
                        what,
                        offset: 1,
                        reason: "enable must be 0 (off) or 1 (on)",
                    });
                }
                _ => {
                    return Err(DecodeError::Length {
                        what,
                        expected: 2,
                        got: data.len(),
                    });
                }
            };
            Ok(Described {
                kind: match direction {
                    Direction::Uplink => "safelink",
                    Direction::Downlink => "safelink_ack",
                },
                fields: vec![Field::new("enable", Value::Bool(enable))],
            })
        }
        [NRF_RADIO_CONTROL, command, value] => Ok(Described {
            kind: "radio_control",
            fields: vec![
                Field::new("command", Value::Int(i64::from(*command))),
                Field::new("value", Value::Int(i64::from(*value))),
            ],
        }),
        [NRF_RADIO_CONTROL, ..] => Err(DecodeError::Length {
            what: "radio control packet",
            expected: 3,
            got: data.len(),
        }),
        [byte, ..] => Err(unknown(*byte)),
        [] => Err(DecodeError::Length {
            what: "null-header service packet",
            expected: 1,
            got: 0,
        }),
    }
}

/// Decode `packet` travelling in `direction` with the matching typed decoder.
pub fn describe(packet: &Packet, direction: Direction) -> Result<Described, DecodeError> {
    use Direction::{Downlink as Down, Uplink as Up};
    if packet.is_null() {
        return match packet.data() {
            [] => with::<NullPacket>(packet),
            data => nrf_service(data, direction),
        };
    }
    match (packet.port(), packet.channel(), direction) {
        (port::CONSOLE, 0, _) => with::<ConsoleText>(packet),
        (port::SETPOINT, 0, _) => with::<RpytSetpoint>(packet),
        (port::LOCALIZATION, 0, _) => with::<ExternalPosition>(packet),
        (port::LOCALIZATION, 1, _) => with::<LocalizationGeneric>(packet),
        (port::LOCALIZATION, 2, _) => with::<PackedPositions>(packet),
        (port::SETPOINT_GENERIC, 0, _) => with::<GenericSetpoint>(packet),
        (port::SETPOINT_GENERIC, 1, _) => with::<NotifySetpointsStop>(packet),
        (port::SETPOINT_HL, 0, Up) => with::<HlCommand>(packet),
        (port::SETPOINT_HL, 0, Down) => with::<HlReply>(packet),
        (port::SUPERVISOR, 0, Up) => with::<SupervisorQuery>(packet),
        (port::SUPERVISOR, 0, Down) => with::<SupervisorInfoReply>(packet),
        (port::SUPERVISOR, 1, Up) => with::<SupervisorCommand>(packet),
        (port::SUPERVISOR, 1, Down) => with::<SupervisorCommandReply>(packet),
        (port::PLATFORM, 0, Up) => with::<PlatformCommand>(packet),
        (port::PLATFORM, 0, Down) => with::<PlatformReply>(packet),
        (port::PLATFORM, 1, Up) => with::<VersionRequest>(packet),
        (port::PLATFORM, 1, Down) => with::<VersionReply>(packet),
        (port::LINK, 0, _) => with::<LinkEcho>(packet),
        (port::LINK, 1, Up) => with::<SourceRequest>(packet),
        (port::LINK, 1, Down) => with::<SourceReply>(packet),
        (port::LINK, 2, _) => with::<LinkSink>(packet),
        (port::PARAM, _, Up) => crate::param::decode_request(packet).map(boxed),
        (port::PARAM, _, Down) => crate::param::decode_reply(packet).map(boxed),
        (port::LOG, _, Up) => crate::log::decode_request(packet).map(boxed),
        (port::LOG, _, Down) => crate::log::decode_reply(packet).map(boxed),
        (p, c, _) => Err(DecodeError::WrongPort {
            port: p,
            channel: c,
            expected: "command of a port Streamline decodes",
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::Value;
    use proptest::prelude::*;

    #[test]
    fn dispatches_by_port_and_direction() {
        let p = GenericSetpoint::velocity_world(0.5, -0.25, 0.1, 30.0, 12).encode();
        let d = describe(&p, Direction::Uplink).unwrap();
        assert_eq!(d.kind, "velocity_world");
        assert_eq!(d.fields[0].name, "vx");
        assert_eq!(d.fields[0].value, Value::Float(0.5));
        assert_eq!(d.fields[0].unit, Some("m/s"));
        let p = HlReply {
            echoed: [7, 0, 0],
            errno: 0,
        }
        .encode();
        assert_eq!(describe(&p, Direction::Downlink).unwrap().kind, "hl_reply");
        assert!(describe(&p, Direction::Uplink).is_err());
        assert_eq!(
            describe(&Packet::NULL, Direction::Uplink).unwrap().kind,
            "null"
        );
        // Param and log go to their own decoders, request or reply by direction.
        let param = Packet::new(2, 0, &[3]).unwrap();
        assert!(describe(&param, Direction::Uplink).is_ok());
        let log_data = Packet::new(5, 2, &[1, 0x10, 0, 0, 0xAB]).unwrap();
        assert!(describe(&log_data, Direction::Downlink).is_ok());
        // cflib's safelink handshake and the nRF's echo of it (issue 10 item 17).
        let safelink = Packet::try_from(&[0xFFu8, 0x05, 0x01][..]).unwrap();
        let d = describe(&safelink, Direction::Uplink).unwrap();
        assert_eq!(d.kind, "safelink");
        assert_eq!(d.fields, vec![Field::new("enable", Value::Bool(true))]);
        let d = describe(&safelink, Direction::Downlink).unwrap();
        assert_eq!(d.kind, "safelink_ack");
        let off = Packet::try_from(&[0xFFu8, 0x05, 0x00][..]).unwrap();
        assert_eq!(
            describe(&off, Direction::Uplink).unwrap().fields[0].value,
            Value::Bool(false)
        );
        for bad in [
            &[0xFFu8, 0x05][..],
            &[0xFF, 0x05, 0x02],
            &[0xFF, 0x05, 1, 1],
        ] {
            let p = Packet::try_from(bad).unwrap();
            assert!(describe(&p, Direction::Uplink).is_err(), "{bad:02x?}");
        }
        let radio = Packet::try_from(&[0xFFu8, 0x03, 0x01, 0x50][..]).unwrap();
        assert_eq!(
            describe(&radio, Direction::Uplink).unwrap().kind,
            "radio_control"
        );
        assert!(matches!(
            describe(
                &Packet::try_from(&[0xF3u8, 0x42][..]).unwrap(),
                Direction::Uplink
            ),
            Err(DecodeError::UnknownType { byte: 0x42, .. })
        ));
        let mem = Packet::new(4, 0, &[1]).unwrap();
        assert!(matches!(
            describe(&mem, Direction::Uplink),
            Err(DecodeError::WrongPort { port: 4, .. })
        ));
    }

    proptest! {
        #[test]
        fn never_panics(bytes in strategies::raw_packet(&[(0, 0), (3, 0), (6, 1), (7, 1), (8, 0), (9, 0), (9, 1), (13, 0), (13, 1), (15, 1), (15, 3), (2, 0), (2, 1), (2, 2), (2, 3), (5, 0), (5, 1), (5, 2)]), up in any::<bool>()) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                let dir = if up { Direction::Uplink } else { Direction::Downlink };
                if let Ok(d) = describe(&p, dir) {
                    prop_assert!(!d.kind.is_empty());
                }
            }
        }
    }
}

/// Proptest strategies shared by the command modules' "never panics" tests.
#[cfg(test)]
pub(crate) mod strategies {
    use proptest::prelude::*;

    /// Raw packet bytes (header first) biased toward `targets` (port, channel) and toward
    /// small command/type bytes (optionally with the 0x80 reply bit), so decoders see their
    /// own packets often, not just wrong-port rejections.
    pub(crate) fn raw_packet(targets: &'static [(u8, u8)]) -> impl Strategy<Value = Vec<u8>> {
        let header = prop_oneof![
            any::<u8>(),
            (prop::sample::select(targets), 0u8..4)
                .prop_map(|((p, c), link)| (p << 4) | (link << 2) | c),
        ];
        let data = prop_oneof![
            prop::collection::vec(any::<u8>(), 0..=30),
            (
                0u8..16,
                any::<bool>(),
                prop::collection::vec(any::<u8>(), 0..=29)
            )
                .prop_map(|(b, reply, mut rest)| {
                    rest.insert(0, if reply { b | 0x80 } else { b });
                    rest
                }),
        ];
        (header, data).prop_map(|(h, mut d)| {
            d.insert(0, h);
            d
        })
    }
}
