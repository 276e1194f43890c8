//! Port 0 channel 0: console text from the Crazyflie, and a line assembler.
//!
//! Source: crazyflie-firmware: src/modules/src/console.c,
//! docs/functional-areas/crtp/crtp_console.md. The firmware sends a packet when 30 bytes are
//! buffered, on a newline, or on flush, so a line may span packets, a packet may hold several
//! lines, a multi-byte UTF-8 character may be split between packets, and the bytes need not be
//! text at all.

use crate::command::{Command, Describe, Field, Value};
use crate::error::DecodeError;
use crate::packet::{MAX_DATA, Packet, PacketError, port};
use crate::setpoint::checked_packet;

/// One console packet: 0..=30 raw bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConsoleText {
    buf: [u8; MAX_DATA],
    len: u8,
}

impl ConsoleText {
    /// A console packet with `bytes` (at most 30).
    pub fn new(bytes: &[u8]) -> Result<ConsoleText, PacketError> {
        if bytes.len() > MAX_DATA {
            return Err(PacketError::TooLong { len: bytes.len() });
        }
        let mut buf = [0u8; MAX_DATA];
        buf[..bytes.len()].copy_from_slice(bytes);
        Ok(ConsoleText {
            buf,
            len: bytes.len() as u8,
        })
    }

    /// Split `text` into console packets of at most 30 bytes, as the firmware would send it
    /// (for the simulator). Splits may fall inside a UTF-8 character.
    pub fn chunks(text: &[u8]) -> impl Iterator<Item = ConsoleText> + '_ {
        text.chunks(MAX_DATA)
            .filter_map(|c| ConsoleText::new(c).ok())
    }

    /// The raw bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.buf[..self.len as usize]
    }

    /// The bytes as text, invalid UTF-8 replaced (a character split across packets shows as
    /// U+FFFD here; use [`ConsoleAssembler`] to rejoin it).
    pub fn text(&self) -> String {
        String::from_utf8_lossy(self.bytes()).into_owned()
    }
}

impl Command for ConsoleText {
    const PORT: u8 = port::CONSOLE;
    const CHANNEL: u8 = 0;

    fn encode(&self) -> Packet {
        checked_packet(Self::PORT, Self::CHANNEL, self.bytes())
    }

    fn decode(packet: &Packet) -> Result<Self, DecodeError> {
        Self::check_port(packet, "console packet")?;
        ConsoleText::new(packet.data()).map_err(|_| DecodeError::Length {
            what: "console packet",
            expected: MAX_DATA,
            got: packet.data_len(),
        })
    }
}

impl Describe for ConsoleText {
    fn kind(&self) -> &'static str {
        "console"
    }

    fn fields(&self) -> Vec<Field> {
        vec![Field::new("text", Value::Text(self.text()))]
    }
}

/// Default bound of a [`ConsoleAssembler`] line buffer, bytes.
pub const DEFAULT_MAX_LINE: usize = 1024;

/// Reassembles console packets into lines.
///
/// Bytes are buffered until `\n`; a complete line is returned without its `\n` (and without a
/// trailing `\r`), invalid UTF-8 replaced by U+FFFD. Decoding happens per line, so a character
/// split across packets comes out whole. When the buffer reaches its bound without a newline,
/// the buffered bytes are returned as a line of their own, so memory stays bounded whatever the
/// Crazyflie sends. Never panics.
#[derive(Debug, Clone)]
pub struct ConsoleAssembler {
    buf: Vec<u8>,
    max_line: usize,
}

impl Default for ConsoleAssembler {
    fn default() -> Self {
        ConsoleAssembler::new(DEFAULT_MAX_LINE)
    }
}

impl ConsoleAssembler {
    /// An assembler that breaks lines longer than `max_line` bytes (at least 1).
    pub fn new(max_line: usize) -> ConsoleAssembler {
        ConsoleAssembler {
            buf: Vec::new(),
            max_line: max_line.max(1),
        }
    }

    /// Feed raw console bytes; returns the lines they complete, in order.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<String> {
        let mut lines = Vec::new();
        for &b in bytes {
            if b == b'\n' {
                lines.push(self.take_line());
                continue;
            }
            self.buf.push(b);
            if self.buf.len() >= self.max_line {
                lines.push(self.take_line());
            }
        }
        lines
    }

    /// Feed a console packet (port 0 channel 0); other packets are an error.
    pub fn push_packet(&mut self, packet: &Packet) -> Result<Vec<String>, DecodeError> {
        let c = ConsoleText::decode(packet)?;
        Ok(self.push(c.bytes()))
    }

    /// Bytes buffered toward the next line.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Return the partial line buffered so far, if any (e.g. at disconnect).
    pub fn flush(&mut self) -> Option<String> {
        (!self.buf.is_empty()).then(|| self.take_line())
    }

    fn take_line(&mut self) -> String {
        if self.buf.last() == Some(&b'\r') {
            self.buf.pop();
        }
        let s = String::from_utf8_lossy(&self.buf).into_owned();
        self.buf.clear();
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::Command;
    use proptest::prelude::*;

    #[test]
    fn packet_layout() {
        let c = ConsoleText::new(b"SYS: hi\n").unwrap();
        assert_eq!(c.encode().to_vec(), b"\x0CSYS: hi\n".to_vec());
        assert_eq!(ConsoleText::decode(&c.encode()), Ok(c));
        assert!(ConsoleText::decode(&Packet::new(0, 1, b"x").unwrap()).is_err());
        assert_eq!(
            ConsoleText::new(&[b'a'; 31]),
            Err(PacketError::TooLong { len: 31 })
        );
    }

    #[test]
    fn lines_across_packets() {
        let mut a = ConsoleAssembler::default();
        assert!(a.push(b"SYS: Crazyflie 2.1 is up and ").is_empty());
        assert_eq!(
            a.push(b"running!\r\nEST: ok\nPA"),
            vec![
                "SYS: Crazyflie 2.1 is up and running!".to_string(),
                "EST: ok".to_string()
            ]
        );
        assert_eq!(a.pending(), 2);
        assert_eq!(a.flush(), Some("PA".to_string()));
        assert_eq!(a.flush(), None);
    }

    #[test]
    fn split_utf8_and_garbage() {
        let mut a = ConsoleAssembler::default();
        let s = "température 25°C\n".as_bytes();
        // Split inside the two-byte 'é'.
        let (x, y) = s.split_at(5);
        assert!(a.push(x).is_empty());
        assert_eq!(a.push(y), vec!["température 25°C".to_string()]);
        assert_eq!(
            a.push(&[0xFF, b'a', 0xC3, b'\n']),
            vec!["\u{FFFD}a\u{FFFD}".to_string()]
        );
    }

    #[test]
    fn bounded() {
        let mut a = ConsoleAssembler::new(8);
        let lines = a.push(b"0123456789abcdef01");
        assert_eq!(lines, vec!["01234567".to_string(), "89abcdef".to_string()]);
        assert_eq!(a.pending(), 2);
    }

    proptest! {
        #[test]
        fn reassembly_is_split_independent(text in "[a-zé°\n]{0,200}", cuts in prop::collection::vec(0usize..200, 0..10)) {
            let bytes = text.as_bytes();
            let mut whole = ConsoleAssembler::default();
            let mut expected = whole.push(bytes);
            expected.extend(whole.flush());
            let mut cuts: Vec<usize> = cuts.into_iter().filter(|&c| c <= bytes.len()).collect();
            cuts.sort_unstable();
            let mut a = ConsoleAssembler::default();
            let mut got = Vec::new();
            let mut start = 0;
            for c in cuts.into_iter().chain([bytes.len()]) {
                for chunk in ConsoleText::chunks(&bytes[start..c]) {
                    got.extend(a.push_packet(&chunk.encode()).unwrap());
                }
                start = c;
            }
            got.extend(a.flush());
            prop_assert_eq!(&got, &expected);
            let lines: Vec<&str> = text.split('\n').collect();
            let want: Vec<String> = if text.is_empty() { vec![] } else {
                let mut v: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
                if text.ends_with('\n') { v.pop(); }
                v
            };
            prop_assert_eq!(got, want);
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..300), max in 1usize..64) {
            let mut a = ConsoleAssembler::new(max);
            let lines = a.push(&bytes);
            prop_assert!(a.pending() < max);
            prop_assert!(lines.len() <= bytes.len());
            let _ = a.flush();
            prop_assert_eq!(a.pending(), 0);
        }

        #[test]
        fn decode_arbitrary_never_panics(bytes in crate::decode::strategies::raw_packet(&[(0, 0)])) {
            if let Ok(p) = Packet::try_from(&bytes[..]) {
                if let Ok(c) = ConsoleText::decode(&p) {
                    prop_assert_eq!(c.bytes(), p.data());
                    let _ = c.fields();
                }
                let mut a = ConsoleAssembler::default();
                let _ = a.push_packet(&p);
            }
        }
    }
}
