//! CRTP captures in the PCAP layout cflib writes, readable by Wireshark with Bitcraze's CRTP
//! dissector.
//!
//! # Format
//!
//! Sources: cflib: cflib/crtp/pcap.py (the writer, 0.1.34), cflib: cflib/drivers/crazyradio.py
//! and cflib/drivers/cfusb.py (what is logged), cflib: tools/crtp-dissector.lua (how Wireshark
//! splits a record). Every integer is little-endian.
//!
//! A file is one 24-byte global header followed by records.
//!
//! | offset | size | field | value |
//! |---|---|---|---|
//! | 0 | 4 | magic | `0xA1B2C3D4` (bytes `D4 C3 B2 A1`: little-endian, microsecond stamps) |
//! | 4 | 2 | major version | 2 |
//! | 6 | 2 | minor version | 4 |
//! | 8 | 4 | time zone correction | 0 |
//! | 12 | 4 | time stamp accuracy | 0 |
//! | 16 | 4 | snapshot length | 65535 |
//! | 20 | 4 | link-layer type | 162 (`LINKTYPE_USER15`, which the dissector registers for) |
//!
//! Each record is a 16-byte record header and a body.
//!
//! | size | field |
//! |---|---|
//! | 4 | seconds since the Unix epoch |
//! | 4 | microseconds within that second (below 1 000 000) |
//! | 4 | bytes of body stored |
//! | 4 | bytes of body on the wire (cflib writes the same value) |
//!
//! The body starts with cflib's own pseudo-header, then the CRTP bytes:
//!
//! | size | field |
//! |---|---|
//! | 1 | medium: 1 radio, 2 USB |
//! | 1 | direction: 0 host to Crazyflie, 1 Crazyflie to host |
//! | 5 (radio) or 12 (USB) | radio address in URI order (most significant byte first), or the USB serial number as bytes |
//! | 1 | radio channel (0 over USB) |
//! | 1 | device number: dongle index, or USB port number |
//! | rest | CRTP bytes, header first |
//!
//! What cflib puts there: uplink records hold the bytes sent, link bits included; downlink
//! records hold the ack payload as received, including the nRF's one-byte empty-ack markers and
//! with the link bits not yet cleared. cflib logs an uplink packet once the dongle answered
//! (acked or not) and a downlink record for every acked transaction with a non-empty payload.
//!
//! # Time
//!
//! PCAP stores wall-clock time. This module never reads a clock: records carry a [`Timestamp`]
//! and the writer is given the Unix time of `Timestamp::ZERO` (`epoch`); the reader subtracts
//! the same offset (`Duration::ZERO` by default, giving time since the Unix epoch).
//!
//! ```
//! use std::time::Duration;
//! use streamline_core::Timestamp;
//! use streamline_crtp::pcap::{Direction, Medium, PcapReader, PcapRecord, PcapWriter};
//!
//! let rec = PcapRecord {
//!     timestamp: Timestamp::from_millis(1500),
//!     direction: Direction::Uplink,
//!     medium: Medium::Radio { address: [0xE7, 0xE7, 0xE7, 0xE7, 0x01], channel: 80 },
//!     device: 0,
//!     data: vec![0xF3],
//! };
//! let epoch = Duration::from_secs(1_700_000_000);
//! let mut w = PcapWriter::new(Vec::new(), epoch).unwrap();
//! w.write(&rec).unwrap();
//! let bytes = w.into_inner();
//! let back: Vec<_> = PcapReader::with_epoch(&bytes[..], epoch).unwrap().collect();
//! assert_eq!(back.len(), 1);
//! assert_eq!(back[0].as_ref().unwrap(), &rec);
//! ```

use std::io::{self, Read, Write};
use std::time::Duration;

use streamline_core::Timestamp;
use thiserror::Error;

/// Magic number for little-endian, microsecond-resolution PCAP, as stored on disk.
pub const MAGIC_LE_MICROS: [u8; 4] = [0xD4, 0xC3, 0xB2, 0xA1];
/// PCAP format version written (2.4).
pub const VERSION: (u16, u16) = (2, 4);
/// Snapshot length written, bytes.
pub const SNAPLEN: u32 = 65_535;
/// Link-layer type: `LINKTYPE_USER15`.
pub const LINKTYPE_USER15: u32 = 162;
/// Size of the global header, bytes.
pub const GLOBAL_HEADER_LEN: usize = 24;
/// Size of a record header, bytes.
pub const RECORD_HEADER_LEN: usize = 16;
/// Bytes of a USB serial number in the pseudo-header.
pub const USB_SERIAL_LEN: usize = 12;

const MEDIUM_RADIO: u8 = 1;
const MEDIUM_USB: u8 = 2;

/// Who sent the packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Host to Crazyflie (byte 0).
    Uplink,
    /// Crazyflie to host (byte 1).
    Downlink,
}

impl Direction {
    const fn byte(self) -> u8 {
        match self {
            Direction::Uplink => 0,
            Direction::Downlink => 1,
        }
    }
}

/// The link a packet travelled over, with its addressing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Medium {
    /// Crazyradio.
    Radio {
        /// radio address, URI order (most significant byte first): E7E7E7E701 is `[E7, E7, E7, E7, 01]`
        address: [u8; 5],
        /// radio channel, 0..=125
        channel: u8,
    },
    /// USB cable to the Crazyflie.
    Usb {
        /// serial number as bytes (the 24 hex digits of the USB serial string)
        serial: [u8; USB_SERIAL_LEN],
    },
}

impl Medium {
    /// Bytes of the pseudo-header for this medium (medium, direction, address, channel, device).
    pub const fn pseudo_header_len(&self) -> usize {
        match self {
            Medium::Radio { .. } => 4 + 5,
            Medium::Usb { .. } => 4 + USB_SERIAL_LEN,
        }
    }
}

/// One captured packet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PcapRecord {
    /// when, on the caller's time line (see the module docs on time)
    pub timestamp: Timestamp,
    /// who sent it
    pub direction: Direction,
    /// link and addressing
    pub medium: Medium,
    /// dongle index (radio) or USB port number
    pub device: u8,
    /// CRTP bytes, header first, as on the wire
    pub data: Vec<u8>,
}

/// Errors writing or reading a capture.
#[derive(Debug, Error)]
pub enum PcapError {
    /// The underlying reader or writer failed.
    #[error("I/O error at byte {offset}: {source}")]
    Io {
        /// byte offset in the capture where the operation started
        offset: u64,
        /// the error
        #[source]
        source: io::Error,
    },
    /// Not a little-endian microsecond PCAP file.
    #[error(
        "not a CRTP capture: magic bytes {found:02x?} at offset 0, expected d4 c3 b2 a1 (little-endian, microsecond PCAP)"
    )]
    BadMagic {
        /// the first four bytes
        found: [u8; 4],
    },
    /// A PCAP version other than 2.x.
    #[error("unsupported PCAP version {major}.{minor} at offset 4, expected 2.4")]
    UnsupportedVersion {
        /// major version
        major: u16,
        /// minor version
        minor: u16,
    },
    /// The file holds another link-layer type than cflib's CRTP records.
    #[error("PCAP link type {found} at offset 20 is not CRTP (expected 162, LINKTYPE_USER15)")]
    WrongLinkType {
        /// link type found
        found: u32,
    },
    /// The input ended inside a header or record.
    #[error("truncated {what} at byte {offset}: needs {needed} bytes, {available} left")]
    Truncated {
        /// what was being read
        what: &'static str,
        /// byte offset where it starts
        offset: u64,
        /// bytes it needs
        needed: usize,
        /// bytes that were left
        available: usize,
    },
    /// A record header that cannot be right.
    #[error("bad record header at byte {offset}: {reason}")]
    BadRecordHeader {
        /// byte offset of the record header
        offset: u64,
        /// what is wrong
        reason: &'static str,
    },
    /// A record body that does not follow cflib's pseudo-header layout.
    #[error("bad record body at byte {offset}: {reason} (byte 0x{byte:02x})")]
    BadRecord {
        /// byte offset of the offending byte
        offset: u64,
        /// what is wrong
        reason: &'static str,
        /// the offending byte
        byte: u8,
    },
    /// A record body too short for its pseudo-header.
    #[error("record at byte {offset} has {len} body bytes, its pseudo-header alone needs {needed}")]
    ShortRecord {
        /// byte offset of the record body
        offset: u64,
        /// body bytes
        len: usize,
        /// bytes the pseudo-header needs
        needed: usize,
    },
    /// A time stamp that PCAP cannot store (before the Unix epoch or after 2106).
    #[error("time stamp out of PCAP range (seconds since 1970 must fit in 32 bits)")]
    TimeOutOfRange,
    /// A record larger than the snapshot length.
    #[error("record body of {len} bytes exceeds the snapshot length 65535")]
    TooLong {
        /// body length
        len: usize,
    },
}

/// Writes a capture to a caller-supplied [`Write`]. No file is opened here.
#[derive(Debug)]
pub struct PcapWriter<W: Write> {
    out: W,
    epoch: Duration,
    offset: u64,
}

impl<W: Write> PcapWriter<W> {
    /// Write the global header to `out`. `epoch` is the Unix time of `Timestamp::ZERO`.
    pub fn new(mut out: W, epoch: Duration) -> Result<Self, PcapError> {
        let mut h = [0u8; GLOBAL_HEADER_LEN];
        h[0..4].copy_from_slice(&MAGIC_LE_MICROS);
        h[4..6].copy_from_slice(&VERSION.0.to_le_bytes());
        h[6..8].copy_from_slice(&VERSION.1.to_le_bytes());
        // 8..16: time zone correction and accuracy, both 0.
        h[16..20].copy_from_slice(&SNAPLEN.to_le_bytes());
        h[20..24].copy_from_slice(&LINKTYPE_USER15.to_le_bytes());
        out.write_all(&h)
            .map_err(|source| PcapError::Io { offset: 0, source })?;
        Ok(PcapWriter {
            out,
            epoch,
            offset: GLOBAL_HEADER_LEN as u64,
        })
    }

    /// Append one record.
    pub fn write(&mut self, record: &PcapRecord) -> Result<(), PcapError> {
        let wall = self
            .epoch
            .checked_add(Duration::from_nanos(record.timestamp.as_nanos()))
            .ok_or(PcapError::TimeOutOfRange)?;
        let secs = u32::try_from(wall.as_secs()).map_err(|_| PcapError::TimeOutOfRange)?;
        let micros = wall.subsec_micros();

        let mut body = Vec::with_capacity(record.medium.pseudo_header_len() + record.data.len());
        let (medium, channel) = match &record.medium {
            Medium::Radio { channel, .. } => (MEDIUM_RADIO, *channel),
            Medium::Usb { .. } => (MEDIUM_USB, 0),
        };
        body.push(medium);
        body.push(record.direction.byte());
        match &record.medium {
            Medium::Radio { address, .. } => body.extend_from_slice(address),
            Medium::Usb { serial } => body.extend_from_slice(serial),
        }
        body.push(channel);
        body.push(record.device);
        body.extend_from_slice(&record.data);
        let len = u32::try_from(body.len())
            .ok()
            .filter(|&l| l <= SNAPLEN)
            .ok_or(PcapError::TooLong { len: body.len() })?;

        let mut h = [0u8; RECORD_HEADER_LEN];
        h[0..4].copy_from_slice(&secs.to_le_bytes());
        h[4..8].copy_from_slice(&micros.to_le_bytes());
        h[8..12].copy_from_slice(&len.to_le_bytes());
        h[12..16].copy_from_slice(&len.to_le_bytes());
        let offset = self.offset;
        self.out
            .write_all(&h)
            .and_then(|()| self.out.write_all(&body))
            .map_err(|source| PcapError::Io { offset, source })?;
        self.offset += (RECORD_HEADER_LEN + body.len()) as u64;
        Ok(())
    }

    /// Flush the underlying writer.
    pub fn flush(&mut self) -> Result<(), PcapError> {
        let offset = self.offset;
        self.out
            .flush()
            .map_err(|source| PcapError::Io { offset, source })
    }

    /// Bytes written so far, global header included.
    pub fn bytes_written(&self) -> u64 {
        self.offset
    }

    /// The underlying writer.
    pub fn into_inner(self) -> W {
        self.out
    }
}

/// Reads a capture from any [`Read`] (a `&[u8]` is one). Yields records until the input ends
/// cleanly at a record boundary; after the first error it yields nothing more.
#[derive(Debug)]
pub struct PcapReader<R: Read> {
    input: R,
    epoch: Duration,
    offset: u64,
    done: bool,
}

impl<R: Read> PcapReader<R> {
    /// Check the global header; time stamps are read as time since the Unix epoch.
    pub fn new(input: R) -> Result<Self, PcapError> {
        PcapReader::with_epoch(input, Duration::ZERO)
    }

    /// Check the global header; `epoch` (the Unix time of `Timestamp::ZERO`) is subtracted from
    /// every record's time, saturating at `Timestamp::ZERO`.
    pub fn with_epoch(input: R, epoch: Duration) -> Result<Self, PcapError> {
        let mut r = PcapReader {
            input,
            epoch,
            offset: 0,
            done: false,
        };
        let mut h = [0u8; GLOBAL_HEADER_LEN];
        let got = r.fill(&mut h)?;
        let magic = [h[0], h[1], h[2], h[3]];
        if got >= 4 && magic != MAGIC_LE_MICROS {
            return Err(PcapError::BadMagic { found: magic });
        }
        if got < GLOBAL_HEADER_LEN {
            return Err(PcapError::Truncated {
                what: "global header",
                offset: 0,
                needed: GLOBAL_HEADER_LEN,
                available: got,
            });
        }
        let major = u16::from_le_bytes([h[4], h[5]]);
        let minor = u16::from_le_bytes([h[6], h[7]]);
        if major != VERSION.0 {
            return Err(PcapError::UnsupportedVersion { major, minor });
        }
        let link = u32::from_le_bytes([h[20], h[21], h[22], h[23]]);
        if link != LINKTYPE_USER15 {
            return Err(PcapError::WrongLinkType { found: link });
        }
        r.offset = GLOBAL_HEADER_LEN as u64;
        Ok(r)
    }

    /// Byte offset of the next record.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    /// Read until `buf` is full or the input ends; returns the bytes read.
    fn fill(&mut self, buf: &mut [u8]) -> Result<usize, PcapError> {
        let mut n = 0;
        while n < buf.len() {
            let Some(rest) = buf.get_mut(n..) else { break };
            match self.input.read(rest) {
                Ok(0) => break,
                Ok(k) => n += k,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(PcapError::Io {
                        offset: self.offset + n as u64,
                        source,
                    });
                }
            }
        }
        Ok(n)
    }

    fn read_record(&mut self) -> Result<Option<PcapRecord>, PcapError> {
        let start = self.offset;
        let mut h = [0u8; RECORD_HEADER_LEN];
        let got = self.fill(&mut h)?;
        if got == 0 {
            return Ok(None);
        }
        if got < RECORD_HEADER_LEN {
            return Err(PcapError::Truncated {
                what: "record header",
                offset: start,
                needed: RECORD_HEADER_LEN,
                available: got,
            });
        }
        let word = |i: usize| u32::from_le_bytes([h[i], h[i + 1], h[i + 2], h[i + 3]]);
        let (secs, micros, incl, orig) = (word(0), word(4), word(8), word(12));
        if micros >= 1_000_000 {
            return Err(PcapError::BadRecordHeader {
                offset: start,
                reason: "microseconds field is 1000000 or more",
            });
        }
        if incl > SNAPLEN {
            return Err(PcapError::BadRecordHeader {
                offset: start,
                reason: "stored length exceeds the snapshot length 65535",
            });
        }
        if incl > orig {
            return Err(PcapError::BadRecordHeader {
                offset: start,
                reason: "stored length exceeds the original length",
            });
        }
        let body_at = start + RECORD_HEADER_LEN as u64;
        let len = incl as usize;
        let mut body = vec![0u8; len];
        self.offset = body_at;
        let got = self.fill(&mut body)?;
        if got < len {
            return Err(PcapError::Truncated {
                what: "record body",
                offset: body_at,
                needed: len,
                available: got,
            });
        }
        self.offset = body_at + len as u64;

        let wall = Duration::from_secs(u64::from(secs)) + Duration::from_micros(u64::from(micros));
        let since = wall.saturating_sub(self.epoch);
        let timestamp = Timestamp::from_nanos(u64::try_from(since.as_nanos()).unwrap_or(u64::MAX));
        parse_body(&body, body_at, timestamp).map(Some)
    }
}

fn parse_body(body: &[u8], at: u64, timestamp: Timestamp) -> Result<PcapRecord, PcapError> {
    let short = |needed: usize| PcapError::ShortRecord {
        offset: at,
        len: body.len(),
        needed,
    };
    let (&medium_byte, rest) = body.split_first().ok_or(short(2))?;
    let addr_len = match medium_byte {
        MEDIUM_RADIO => 5,
        MEDIUM_USB => USB_SERIAL_LEN,
        byte => {
            return Err(PcapError::BadRecord {
                offset: at,
                reason: "unknown medium, expected 1 (radio) or 2 (USB)",
                byte,
            });
        }
    };
    let needed = 4 + addr_len;
    let (&dir_byte, rest) = rest.split_first().ok_or(short(needed))?;
    let direction = match dir_byte {
        0 => Direction::Uplink,
        1 => Direction::Downlink,
        byte => {
            return Err(PcapError::BadRecord {
                offset: at + 1,
                reason: "unknown direction, expected 0 (uplink) or 1 (downlink)",
                byte,
            });
        }
    };
    let (addr, rest) = rest.split_at_checked(addr_len).ok_or(short(needed))?;
    let (&channel, rest) = rest.split_first().ok_or(short(needed))?;
    let (&device, data) = rest.split_first().ok_or(short(needed))?;
    let medium = if medium_byte == MEDIUM_RADIO {
        let mut address = [0u8; 5];
        address.copy_from_slice(addr);
        Medium::Radio { address, channel }
    } else {
        let mut serial = [0u8; USB_SERIAL_LEN];
        serial.copy_from_slice(addr);
        Medium::Usb { serial }
    };
    Ok(PcapRecord {
        timestamp,
        direction,
        medium,
        device,
        data: data.to_vec(),
    })
}

impl<R: Read> Iterator for PcapReader<R> {
    type Item = Result<PcapRecord, PcapError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.read_record() {
            Ok(Some(r)) => Some(Ok(r)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }
}
