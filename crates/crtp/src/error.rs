//! The error every CRTP decoder returns.

use thiserror::Error;

/// Why a packet could not be decoded as the command or reply asked for.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DecodeError {
    /// The packet is on another port or channel than the decoder handles.
    #[error("packet on port {port} channel {channel} is not a {expected}")]
    WrongPort {
        /// port of the packet
        port: u8,
        /// channel of the packet
        channel: u8,
        /// what the decoder expected, e.g. "high-level commander packet"
        expected: &'static str,
    },
    /// Fewer bytes than the layout needs.
    #[error("{what}: truncated, needs {needed} bytes at offset {offset}, packet has {len}")]
    Truncated {
        /// the field or command being decoded
        what: &'static str,
        /// byte offset in the data (after the header) where the field starts
        offset: usize,
        /// bytes the field needs
        needed: usize,
        /// data bytes in the packet
        len: usize,
    },
    /// A fixed-size command with extra or missing bytes.
    #[error("{what}: expected {expected} data bytes, got {got}")]
    Length {
        /// the command being decoded
        what: &'static str,
        /// exact data length required
        expected: usize,
        /// data length found
        got: usize,
    },
    /// A command or type byte this decoder does not know.
    #[error("unknown type byte 0x{byte:02x} on port {port} channel {channel}")]
    UnknownType {
        /// port of the packet
        port: u8,
        /// channel of the packet
        channel: u8,
        /// the unknown type or command byte
        byte: u8,
    },
    /// A field whose value is outside what the protocol allows.
    #[error("{what}: invalid value at offset {offset}: {reason}")]
    Invalid {
        /// the field being decoded
        what: &'static str,
        /// byte offset in the data (after the header)
        offset: usize,
        /// what was wrong, e.g. "string not NUL-terminated"
        reason: &'static str,
    },
}
