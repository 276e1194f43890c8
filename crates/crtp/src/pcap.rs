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
    ///
    /// The IO error is part of the message and deliberately not the [`std::error::Error::source`]:
    /// a reporter that prints the chain (anyhow's `{:#}`) would say it twice.
    #[error("I/O error at byte {offset}: {error}")]
    Io {
        /// byte offset in the capture where the operation started
        offset: u64,
        /// the error
        error: io::Error,
    },
    /// Not a little-endian microsecond PCAP file.
    #[error(
        "not a CRTP capture: magic bytes {} at offset 0, expected d4 c3 b2 a1 (little-endian, microsecond PCAP)",
        hex_bytes(found)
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

/// `d4 c3 b2 a1`: bytes as the message's "expected" spells them.
fn hex_bytes(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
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
            .map_err(|error| PcapError::Io { offset: 0, error })?;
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
            .map_err(|error| PcapError::Io { offset, error })?;
        self.offset += (RECORD_HEADER_LEN + body.len()) as u64;
        Ok(())
    }

    /// Flush the underlying writer.
    pub fn flush(&mut self) -> Result<(), PcapError> {
        let offset = self.offset;
        self.out
            .flush()
            .map_err(|error| PcapError::Io { offset, error })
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
                Err(error) => {
                    return Err(PcapError::Io {
                        offset: self.offset + n as u64,
                        error,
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const EPOCH: Duration = Duration::from_secs(1_700_000_000);
    const CF_ADDR: [u8; 5] = [0xE7, 0xE7, 0xE7, 0xE7, 0x01];
    const SERIAL: [u8; 12] = [
        0x01, 0x23, 0x45, 0x67, 0x89, 0xAB, 0xCD, 0xEF, 0x01, 0x23, 0x45, 0x67,
    ];

    /// The three records the cflib reference script below logs.
    fn sample_records() -> Vec<PcapRecord> {
        vec![
            PcapRecord {
                timestamp: Timestamp::from_millis(250),
                direction: Direction::Uplink,
                medium: Medium::Radio {
                    address: CF_ADDR,
                    channel: 80,
                },
                device: 0,
                data: vec![0x3C, 0x00, 0x01],
            },
            PcapRecord {
                timestamp: Timestamp::from_millis(500),
                direction: Direction::Downlink,
                medium: Medium::Radio {
                    address: CF_ADDR,
                    channel: 80,
                },
                device: 0,
                data: vec![0xF7],
            },
            PcapRecord {
                timestamp: Timestamp::from_millis(1125),
                direction: Direction::Downlink,
                medium: Medium::Usb { serial: SERIAL },
                device: 3,
                data: vec![0x00, 0x68, 0x69],
            },
        ]
    }

    fn write_all(records: &[PcapRecord]) -> Vec<u8> {
        let mut w = PcapWriter::new(Vec::new(), EPOCH).unwrap();
        for r in records {
            w.write(r).unwrap();
        }
        w.into_inner()
    }

    /// The same capture laid out by hand from cflib's `PCAPLog` (cflib/crtp/pcap.py).
    fn golden() -> Vec<u8> {
        let mut g: Vec<u8> = Vec::new();
        // Global header.
        g.extend([0xD4, 0xC3, 0xB2, 0xA1]); // magic 0xA1B2C3D4, little-endian
        g.extend([0x02, 0x00]); // version major 2
        g.extend([0x04, 0x00]); // version minor 4
        g.extend([0x00, 0x00, 0x00, 0x00]); // thiszone 0
        g.extend([0x00, 0x00, 0x00, 0x00]); // sigfigs 0
        g.extend([0xFF, 0xFF, 0x00, 0x00]); // snaplen 65535
        g.extend([0xA2, 0x00, 0x00, 0x00]); // network 162 = LINKTYPE_USER15
        // Record 1: radio uplink at 1700000000.250000.
        g.extend(1_700_000_000u32.to_le_bytes()); // ts_sec
        g.extend(250_000u32.to_le_bytes()); // ts_usec
        g.extend(12u32.to_le_bytes()); // incl_len: 1 + 1 + 5 + 1 + 1 + 3
        g.extend(12u32.to_le_bytes()); // orig_len, same
        g.push(0x01); // link type: RADIO
        g.push(0x00); // receive = False (host to Crazyflie)
        g.extend([0xE7, 0xE7, 0xE7, 0xE7, 0x01]); // address, URI order
        g.push(80); // channel
        g.push(0); // devid (dongle index)
        g.extend([0x3C, 0x00, 0x01]); // CRTP bytes
        // Record 2: radio downlink (an empty-ack marker) at 1700000000.500000.
        g.extend(1_700_000_000u32.to_le_bytes()); // ts_sec
        g.extend(500_000u32.to_le_bytes()); // ts_usec
        g.extend(10u32.to_le_bytes()); // incl_len: 9 + 1
        g.extend(10u32.to_le_bytes()); // orig_len
        g.push(0x01); // RADIO
        g.push(0x01); // receive = True
        g.extend([0xE7, 0xE7, 0xE7, 0xE7, 0x01]); // address
        g.push(80); // channel
        g.push(0); // devid
        g.push(0xF7); // CRTP bytes
        // Record 3: USB downlink at 1700000001.125000.
        g.extend(1_700_000_001u32.to_le_bytes()); // ts_sec
        g.extend(125_000u32.to_le_bytes()); // ts_usec
        g.extend(19u32.to_le_bytes()); // incl_len: 1 + 1 + 12 + 1 + 1 + 3
        g.extend(19u32.to_le_bytes()); // orig_len
        g.push(0x02); // link type: USB
        g.push(0x01); // receive = True
        g.extend(SERIAL); // "address": the USB serial number as bytes
        g.push(0); // channel, 0 over USB
        g.push(3); // devid: USB port number
        g.extend([0x00, 0x68, 0x69]); // CRTP bytes: console "hi"
        g
    }

    #[test]
    fn writer_matches_hand_built_cflib_layout() {
        assert_eq!(write_all(&sample_records()), golden());
    }

    #[test]
    fn reader_reads_the_golden_capture() {
        let g = golden();
        let recs: Vec<PcapRecord> = PcapReader::with_epoch(&g[..], EPOCH)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(recs, sample_records());
        // Without an epoch the time line is Unix time.
        let first = PcapReader::new(&g[..]).unwrap().next().unwrap().unwrap();
        assert_eq!(
            first.timestamp,
            Timestamp::from_nanos(1_700_000_000_250_000_000)
        );
    }

    /// cflib's own writer, run once when `target/venv` has cflib (see the task notes).
    #[test]
    fn writer_matches_cflib_when_available() {
        let python =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/venv/bin/python");
        if !python.exists() {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI must run the cflib pcap comparison: run .ci/install-cflib"
            );
            eprintln!(
                "SKIP writer_matches_cflib_when_available: no cflib venv at {} \
                 (python3 -m venv target/venv && target/venv/bin/pip install cflib==0.1.34)",
                python.display()
            );
            return;
        }
        let out =
            std::env::temp_dir().join(format!("streamline-cflib-ref-{}.pcap", std::process::id()));
        // Fixed clock so the stamps are exact in binary floating point.
        let script = r#"
import os, sys
os.environ['CRTP_PCAP_LOG'] = sys.argv[1]
import cflib.crtp.pcap as pcap
times = iter([1700000000.25, 1700000000.5, 1700000001.125])
pcap.time.time = lambda: next(times)
log = pcap.PCAPLog.instance()
log.logCRTP(log.LinkType.RADIO, False, 0, (0xE7, 0xE7, 0xE7, 0xE7, 0x01), 80, bytearray([0x3C, 0x00, 0x01]))
log.logCRTP(log.LinkType.RADIO, True, 0, (0xE7, 0xE7, 0xE7, 0xE7, 0x01), 80, bytearray([0xF7]))
log.logCRTP(log.LinkType.USB, True, 3, bytearray.fromhex('0123456789ABCDEF01234567'), 0, bytearray([0x00, 0x68, 0x69]))
log._log.close()
"#;
        let status = std::process::Command::new(&python)
            .arg("-c")
            .arg(script)
            .arg(&out)
            .stdout(std::process::Stdio::null())
            .status()
            .unwrap();
        assert!(
            status.success() || std::env::var_os("CI").is_none(),
            "CI must run the cflib pcap comparison: the venv's cflib failed"
        );
        if !status.success() {
            eprintln!("SKIP writer_matches_cflib_when_available: the venv has no working cflib");
            return;
        }
        let reference = std::fs::read(&out).unwrap();
        let _ = std::fs::remove_file(&out);
        assert_eq!(write_all(&sample_records()), reference);
        assert_eq!(reference, golden());
    }

    #[test]
    fn wrong_magic_and_link_type_are_rejected() {
        let mut g = golden();
        g[0] = 0xA1; // big-endian magic A1 B2 C3 D4
        g[1..4].copy_from_slice(&[0xB2, 0xC3, 0xD4]);
        let err = PcapReader::new(&g[..]).unwrap_err();
        assert!(matches!(
            err,
            PcapError::BadMagic {
                found: [0xA1, 0xB2, 0xC3, 0xD4]
            }
        ));
        assert_eq!(
            err.to_string(),
            "not a CRTP capture: magic bytes a1 b2 c3 d4 at offset 0, expected d4 c3 b2 a1 \
             (little-endian, microsecond PCAP)"
        );

        let mut g = golden();
        g[20] = 1; // Ethernet
        let err = PcapReader::new(&g[..]).unwrap_err();
        assert!(matches!(err, PcapError::WrongLinkType { found: 1 }));
        assert!(err.to_string().contains("162"));

        let mut g = golden();
        g[4] = 1;
        assert!(matches!(
            PcapReader::new(&g[..]),
            Err(PcapError::UnsupportedVersion { major: 1, minor: 4 })
        ));
    }

    #[test]
    fn truncation_names_the_offset() {
        let g = golden();
        assert!(matches!(
            PcapReader::new(&g[..10]),
            Err(PcapError::Truncated {
                what: "global header",
                offset: 0,
                needed: 24,
                available: 10
            })
        ));
        assert!(matches!(
            PcapReader::new(&g[..2]),
            Err(PcapError::Truncated { available: 2, .. })
        ));
        // Cut inside the second record's header (it starts at 24 + 16 + 12 = 52).
        let mut r = PcapReader::new(&g[..60]).unwrap();
        assert!(r.next().unwrap().is_ok());
        let err = r.next().unwrap().unwrap_err();
        assert!(matches!(
            err,
            PcapError::Truncated {
                what: "record header",
                offset: 52,
                needed: 16,
                available: 8
            }
        ));
        assert!(err.to_string().contains("byte 52"));
        assert!(r.next().is_none(), "nothing after an error");
        // Cut inside the second record's body (it starts at 68).
        let mut r = PcapReader::new(&g[..70]).unwrap();
        r.next().unwrap().unwrap();
        assert!(matches!(
            r.next().unwrap(),
            Err(PcapError::Truncated {
                what: "record body",
                offset: 68,
                needed: 10,
                available: 2
            })
        ));
        // A clean end at a record boundary is just the end.
        let r = PcapReader::new(&g[..52]).unwrap();
        assert_eq!(r.count(), 1);
    }

    #[test]
    fn garbage_records_name_the_offset() {
        let mut g = golden();
        g[24 + 16] = 7; // medium of the first record
        let err = PcapReader::new(&g[..])
            .unwrap()
            .next()
            .unwrap()
            .unwrap_err();
        assert!(matches!(
            err,
            PcapError::BadRecord {
                offset: 40,
                byte: 7,
                ..
            }
        ));
        let mut g = golden();
        g[24 + 16 + 1] = 2; // direction
        let err = PcapReader::new(&g[..])
            .unwrap()
            .next()
            .unwrap()
            .unwrap_err();
        assert!(matches!(
            err,
            PcapError::BadRecord {
                offset: 41,
                byte: 2,
                ..
            }
        ));
        let mut g = golden();
        g[24 + 4..24 + 8].copy_from_slice(&1_000_000u32.to_le_bytes());
        let err = PcapReader::new(&g[..])
            .unwrap()
            .next()
            .unwrap()
            .unwrap_err();
        assert!(matches!(err, PcapError::BadRecordHeader { offset: 24, .. }));
        // A radio record whose length leaves no room for the pseudo-header.
        let mut g = golden();
        g.truncate(24);
        g.extend(0u32.to_le_bytes());
        g.extend(0u32.to_le_bytes());
        g.extend(3u32.to_le_bytes());
        g.extend(3u32.to_le_bytes());
        g.extend([1, 0, 0xE7]);
        let err = PcapReader::new(&g[..])
            .unwrap()
            .next()
            .unwrap()
            .unwrap_err();
        assert!(matches!(
            err,
            PcapError::ShortRecord {
                offset: 40,
                len: 3,
                needed: 9
            }
        ));
    }

    #[test]
    fn writer_refuses_times_pcap_cannot_hold() {
        let mut w = PcapWriter::new(Vec::new(), Duration::from_secs(u64::from(u32::MAX))).unwrap();
        let mut r = sample_records().remove(0);
        r.timestamp = Timestamp::from_millis(1000);
        assert!(matches!(w.write(&r), Err(PcapError::TimeOutOfRange)));
        r.timestamp = Timestamp::ZERO;
        r.data = vec![0; 70_000];
        let mut w = PcapWriter::new(Vec::new(), EPOCH).unwrap();
        assert!(matches!(
            w.write(&r),
            Err(PcapError::TooLong { len: 70_009 })
        ));
        assert_eq!(w.bytes_written(), 24);
    }

    #[test]
    fn io_errors_carry_the_offset() {
        struct FailAfter(usize);
        impl Write for FailAfter {
            fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
                if self.0 == 0 {
                    return Err(io::Error::other("disk full"));
                }
                let n = buf.len().min(self.0);
                self.0 -= n;
                Ok(n)
            }
            fn flush(&mut self) -> io::Result<()> {
                Ok(())
            }
        }
        let mut w = PcapWriter::new(FailAfter(30), EPOCH).unwrap();
        let err = w.write(&sample_records()[0]).unwrap_err();
        assert!(matches!(err, PcapError::Io { offset: 24, .. }));
        // The cause is in the message once, not again as the source (issue 10 item 17).
        assert_eq!(err.to_string(), "I/O error at byte 24: disk full");
        assert!(std::error::Error::source(&err).is_none());
    }

    fn record_strategy() -> impl Strategy<Value = PcapRecord> {
        let medium = prop_oneof![
            (any::<[u8; 5]>(), any::<u8>())
                .prop_map(|(address, channel)| Medium::Radio { address, channel }),
            any::<[u8; 12]>().prop_map(|serial| Medium::Usb { serial }),
        ];
        (
            0u64..2_500_000_000_000_000,
            any::<bool>(),
            medium,
            any::<u8>(),
            proptest::collection::vec(any::<u8>(), 0..64),
        )
            .prop_map(|(micros, down, medium, device, data)| PcapRecord {
                // PCAP keeps microseconds: generate on that grid.
                timestamp: Timestamp::from_micros(micros),
                direction: if down {
                    Direction::Downlink
                } else {
                    Direction::Uplink
                },
                medium,
                device,
                data,
            })
    }

    proptest! {
        #[test]
        fn round_trip(records in proptest::collection::vec(record_strategy(), 0..8)) {
            let bytes = write_all(&records);
            let back: Vec<PcapRecord> = PcapReader::with_epoch(&bytes[..], EPOCH)
                .unwrap()
                .collect::<Result<_, _>>()
                .unwrap();
            prop_assert_eq!(back, records);
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            if let Ok(r) = PcapReader::new(&bytes[..]) {
                for rec in r {
                    let _ = rec;
                }
            }
        }

        #[test]
        fn arbitrary_records_after_a_valid_header_never_panic(
            tail in proptest::collection::vec(any::<u8>(), 0..200),
            cut in 0usize..400,
        ) {
            let mut bytes = golden();
            bytes.extend(tail);
            bytes.truncate(cut.max(24));
            let mut n = 0;
            for rec in PcapReader::new(&bytes[..]).unwrap() {
                n += 1;
                if let Err(e) = rec {
                    // Every error names a position inside the input.
                    let msg = e.to_string();
                    prop_assert!(msg.contains("byte"), "{}", msg);
                }
            }
            prop_assert!(n <= bytes.len() / RECORD_HEADER_LEN + 1);
        }
    }
}
