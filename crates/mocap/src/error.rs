//! Errors of the decoders and of the URI parser.

use thiserror::Error;

/// Why bytes could not be decoded. Every variant names the byte offset, counted from the start
/// of the buffer the decoder was given (a NatNet datagram including its 4-byte header, a VRPN
/// message including its 24-byte header, a recording file, a pcapng file).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DecodeError {
    /// Fewer bytes than the layout needs.
    #[error("{what}: truncated at offset {offset}: needs {needed} bytes, {available} left")]
    Truncated {
        /// the field or message being decoded
        what: &'static str,
        /// byte offset where the field starts
        offset: usize,
        /// bytes the field needs
        needed: usize,
        /// bytes left from `offset`
        available: usize,
    },
    /// A field whose value the protocol does not allow.
    #[error("{what}: invalid at offset {offset}: {reason}")]
    Invalid {
        /// the field being decoded
        what: &'static str,
        /// byte offset of the field
        offset: usize,
        /// what was wrong
        reason: String,
    },
    /// Bytes left over after a message that must end there (strict decoding).
    #[error("{what}: {extra} trailing bytes at offset {offset}")]
    Trailing {
        /// the message being decoded
        what: &'static str,
        /// offset of the first byte not consumed
        offset: usize,
        /// how many bytes were left
        extra: usize,
    },
    /// A protocol version this decoder does not implement.
    #[error("unsupported {what} version {version} at offset {offset}")]
    UnsupportedVersion {
        /// the protocol
        what: &'static str,
        /// the version found
        version: String,
        /// byte offset of the version field
        offset: usize,
    },
}

impl DecodeError {
    /// The byte offset the error refers to.
    pub fn offset(&self) -> usize {
        match self {
            DecodeError::Truncated { offset, .. }
            | DecodeError::Invalid { offset, .. }
            | DecodeError::Trailing { offset, .. }
            | DecodeError::UnsupportedVersion { offset, .. } => *offset,
        }
    }

    /// The same error with its offset moved by `base` (for a sub-buffer decoded on its own).
    pub fn shifted(self, base: usize) -> DecodeError {
        match self {
            DecodeError::Truncated {
                what,
                offset,
                needed,
                available,
            } => DecodeError::Truncated {
                what,
                offset: offset.saturating_add(base),
                needed,
                available,
            },
            DecodeError::Invalid {
                what,
                offset,
                reason,
            } => DecodeError::Invalid {
                what,
                offset: offset.saturating_add(base),
                reason,
            },
            DecodeError::Trailing {
                what,
                offset,
                extra,
            } => DecodeError::Trailing {
                what,
                offset: offset.saturating_add(base),
                extra,
            },
            DecodeError::UnsupportedVersion {
                what,
                version,
                offset,
            } => DecodeError::UnsupportedVersion {
                what,
                version,
                offset: offset.saturating_add(base),
            },
        }
    }
}
