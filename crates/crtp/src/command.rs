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
