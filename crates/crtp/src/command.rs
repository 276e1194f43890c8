//! The trait every typed CRTP command and reply implements.

use crate::error::DecodeError;
use crate::packet::Packet;

/// A CRTP message with a fixed port and channel that encodes to exactly one packet and decodes
/// from one.
///
/// Both directions exist for every message, because the simulator decodes what the station
/// encodes and the station decodes what the simulator answers. `decode(&encode(x)) == x` holds
/// for every value (up to the quantisation a layout imposes, documented on the type).
pub trait Command: Sized {
    /// CRTP port, 0..=15.
    const PORT: u8;
    /// CRTP channel, 0..=3.
    const CHANNEL: u8;

    /// The packet for this command (link bits set as cflib does).
    fn encode(&self) -> Packet;

    /// Decode from a packet; checks port and channel first.
    fn decode(packet: &Packet) -> Result<Self, DecodeError>;

    /// Error unless `packet` is on this command's port and channel.
    fn check_port(packet: &Packet, expected: &'static str) -> Result<(), DecodeError> {
        if packet.port() == Self::PORT && packet.channel() == Self::CHANNEL {
            Ok(())
        } else {
            Err(DecodeError::WrongPort {
                port: packet.port(),
                channel: packet.channel(),
                expected,
            })
        }
    }
}

/// A decoded field's value, for display and JSON output (`streamline crtp decode`).
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A real number, already converted to the SI unit named in [`Field::unit`].
    Float(f64),
    /// An integer (ids, counts, raw enumerations).
    Int(i64),
    /// A flag.
    Bool(bool),
    /// Text (names, console output).
    Text(String),
    /// Raw bytes that have no finer structure.
    Bytes(Vec<u8>),
}

/// One named field of a decoded message.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    /// Field name as the protocol reference spells it (e.g. `vx`, `group_mask`, `timescale`).
    pub name: &'static str,
    /// The value, in SI units where it is a physical quantity.
    pub value: Value,
    /// Unit of a physical quantity (`"m"`, `"m/s"`, `"rad"`, `"s"`, `"deg/s"` where the wire
    /// carries degrees and converting would lose the protocol's meaning), or `None`.
    pub unit: Option<&'static str>,
}

impl Field {
    /// A field without a unit.
    pub fn new(name: &'static str, value: Value) -> Field {
        Field {
            name,
            value,
            unit: None,
        }
    }

    /// A physical quantity with its unit.
    pub fn with_unit(name: &'static str, value: f64, unit: &'static str) -> Field {
        Field {
            name,
            value: Value::Float(value),
            unit: Some(unit),
        }
    }
}

/// A message that can describe itself as a name and a list of fields.
pub trait Describe {
    /// Short message name, e.g. `"velocity_world"`, `"hl_go_to_2"`, `"param_read_reply"`.
    fn kind(&self) -> &'static str;

    /// The message's fields in wire order.
    fn fields(&self) -> Vec<Field>;
}
