//! Our recording format for pose streams (`streamline mocap record`, `replay://FILE`).
//!
//! A recording holds [`PoseFrame`]s exactly as a source published them, already in the
//! station's frame (metres, z up, quaternion x, y, z, w). All fields little-endian.
//!
//! ```text
//! file    := header record*
//! header  := "SLMOCAP\0" (8 bytes)  u16 format version (= 1)  u16 reserved (= 0)
//! record  := u32 n (bytes that follow in this record)  frame
//! frame   := u64 received_ns       our receive time, ns on the recorder's time line
//!            u64 frame_number      u64::MAX = the protocol has none (VRPN)
//!            f64 mocap_time_s      the mocap's time stamp, seconds (see BodyPose::mocap_time_s)
//!            u16 body_count
//!            body*
//! body    := u16 name_len  name (UTF-8)  i32 sensor
//!            f64 x  f64 y  f64 z                   metres, world frame, z up
//!            f64 qx f64 qy f64 qz f64 qw           unit quaternion, x-y-z-w order
//!            u8 flags                               bit 0 tracked, bit 1 has error, bit 2 has latency
//!            f64 mean_error_m                       0 unless bit 1
//!            u64 mocap_latency_ns                   0 unless bit 2
//! ```
//!
//! Bodies share their frame's receive time, frame number and mocap time. Records are
//! length-prefixed so a reader can tell a file cut short by a crash ([`DecodeError::Truncated`]
//! naming the offset of the last, incomplete record) from corruption inside a record.

use std::io::{self, Write};
use std::time::Duration;

use streamline_core::Timestamp;
use streamline_core::pose::{BodyPose, NamedPose, PoseFrame, Quaternion, Vec3};

use crate::error::DecodeError;
use crate::wire::{Endian, Reader, Writer};

/// First bytes of every recording.
pub const MAGIC: &[u8; 8] = b"SLMOCAP\0";
/// The format version written.
pub const FORMAT_VERSION: u16 = 1;
/// Bytes of the file header.
pub const HEADER_LEN: usize = 12;

/// The file header.
pub fn header() -> [u8; HEADER_LEN] {
    let mut h = [0u8; HEADER_LEN];
    h[..8].copy_from_slice(MAGIC);
    h[8..10].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    h
}

/// Append one frame as a record to `out`.
pub fn encode_frame(frame: &PoseFrame, out: &mut Vec<u8>) {
    let mut w = Writer::new(Endian::Little);
    w.u64(frame.received.as_nanos())
        .u64(frame.frame.unwrap_or(u64::MAX))
        .f64(frame.mocap_time_s)
        .u16(u16::try_from(frame.bodies.len()).unwrap_or(u16::MAX));
    for b in frame.bodies.iter().take(usize::from(u16::MAX)) {
        let name = b.name.as_bytes();
        let name = name
            .get(..name.len().min(usize::from(u16::MAX)))
            .unwrap_or(&[]);
        let p = &b.pose;
        let flags = u8::from(p.tracked)
            | u8::from(p.mean_error_m.is_some()) << 1
            | u8::from(p.mocap_latency.is_some()) << 2;
        w.u16(name.len() as u16)
            .bytes(name)
            .i32(b.sensor)
            .f64(p.position.x)
            .f64(p.position.y)
            .f64(p.position.z)
            .f64(p.orientation.x)
            .f64(p.orientation.y)
            .f64(p.orientation.z)
            .f64(p.orientation.w)
            .u8(flags)
            .f64(p.mean_error_m.unwrap_or(0.0))
            .u64(
                p.mocap_latency
                    .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
            );
    }
    let body = w.into_vec();
    out.extend_from_slice(&u32::try_from(body.len()).unwrap_or(u32::MAX).to_le_bytes());
    out.extend_from_slice(&body);
}

/// Decode a whole recording. Errors name the file offset; a file cut inside a record is
/// [`DecodeError::Truncated`] at that record (see [`decode_whole_records`] to keep the rest).
pub fn decode(file: &[u8]) -> Result<Vec<PoseFrame>, DecodeError> {
    match decode_whole_records(file)? {
        (frames, None) => Ok(frames),
        (_, Some(cut)) => Err(cut),
    }
}

/// Decode the whole records of a recording that may have been cut short (the recorder was
/// killed, the disk filled up): the frames before the cut, and the cut as
/// [`DecodeError::Truncated`] naming the offset of the incomplete record (`None` when the file
/// ends on a record boundary). A bad header, or damage inside a complete record, is an error.
pub fn decode_whole_records(
    file: &[u8],
) -> Result<(Vec<PoseFrame>, Option<DecodeError>), DecodeError> {
    let mut r = Reader::new(file, Endian::Little, "recording header");
    let magic = r.bytes(8)?;
    if magic != MAGIC {
        return Err(r.invalid(0, "not a streamline-mocap recording (bad magic)"));
    }
    let version = r.u16()?;
    if version != FORMAT_VERSION {
        return Err(DecodeError::UnsupportedVersion {
            what: "recording format",
            version: version.to_string(),
            offset: 8,
        });
    }
    r.u16()?;
    let mut frames = Vec::new();
    while r.remaining() > 0 {
        r.context("recording record");
        let at = r.offset();
        let available = file.len() - at;
        // The length prefix itself may be what was cut.
        let n = match r.u32() {
            Ok(n) => n as usize,
            Err(_) => {
                let cut = DecodeError::Truncated {
                    what: "recording record",
                    offset: at,
                    needed: 4,
                    available,
                };
                return Ok((frames, Some(cut)));
            }
        };
        let Ok(body) = r.bytes(n) else {
            let cut = DecodeError::Truncated {
                what: "recording record",
                offset: at,
                needed: n.saturating_add(4),
                available,
            };
            return Ok((frames, Some(cut)));
        };
        let frame = decode_record(body).map_err(|e| e.shifted(at + 4))?;
        frames.push(frame);
    }
    Ok((frames, None))
}

fn decode_record(body: &[u8]) -> Result<PoseFrame, DecodeError> {
    let mut r = Reader::new(body, Endian::Little, "recording frame");
    let received = Timestamp::from_nanos(r.u64()?);
    let frame = Some(r.u64()?).filter(|&f| f != u64::MAX);
    let mocap_time_s = r.f64()?;
    let n = usize::from(r.u16()?);
    let mut bodies = Vec::with_capacity(n.min(r.remaining() / 90));
    for _ in 0..n {
        r.context("recording body");
        let len = usize::from(r.u16()?);
        let at = r.offset();
        let name = std::str::from_utf8(r.bytes(len)?)
            .map_err(|_| r.invalid(at, "body name is not UTF-8"))?
            .to_string();
        let sensor = r.i32()?;
        let position = Vec3::new(r.f64()?, r.f64()?, r.f64()?);
        let orientation = Quaternion::new(r.f64()?, r.f64()?, r.f64()?, r.f64()?);
        let flag_at = r.offset();
        let flags = r.u8()?;
        if flags & !0x07 != 0 {
            return Err(r.invalid(flag_at, format!("unknown flag bits {flags:#04x}")));
        }
        let err = r.f64()?;
        let lat = r.u64()?;
        bodies.push(NamedPose {
            name,
            sensor,
            pose: BodyPose {
                position,
                orientation,
                mocap_time_s,
                received,
                frame,
                tracked: flags & 1 != 0,
                mean_error_m: (flags & 2 != 0).then_some(err),
                mocap_latency: (flags & 4 != 0).then_some(Duration::from_nanos(lat)),
            },
        });
    }
    r.context("recording frame");
    r.finish()?;
    Ok(PoseFrame {
        received,
        frame,
        mocap_time_s,
        bodies,
    })
}

/// Writes a recording to any [`Write`] (a file the CLI opened, a buffer).
#[derive(Debug)]
pub struct Recorder<W: Write> {
    out: W,
    buf: Vec<u8>,
    frames: u64,
}

impl<W: Write> Recorder<W> {
    /// Start a recording: writes the header.
    pub fn new(mut out: W) -> io::Result<Recorder<W>> {
        out.write_all(&header())?;
        Ok(Recorder {
            out,
            buf: Vec::new(),
            frames: 0,
        })
    }

    /// Append a frame.
    pub fn write_frame(&mut self, frame: &PoseFrame) -> io::Result<()> {
        self.buf.clear();
        encode_frame(frame, &mut self.buf);
        self.out.write_all(&self.buf)?;
        self.frames += 1;
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Flush and give back the writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sample() -> Vec<PoseFrame> {
        let mut p = BodyPose::tracked(
            Vec3::new(1.0, -2.0, 0.5),
            Quaternion::new(0.0, 0.0, 0.6, 0.8),
            Timestamp::from_millis(3),
        );
        p.mocap_time_s = 1356.117;
        p.frame = Some(162_734);
        p.mean_error_m = Some(0.0005);
        p.mocap_latency = Some(Duration::from_micros(5495));
        let mut q = p;
        q.tracked = false;
        q.mean_error_m = None;
        let f1 = PoseFrame {
            received: p.received,
            frame: p.frame,
            mocap_time_s: p.mocap_time_s,
            bodies: vec![
                NamedPose {
                    name: "cf1".into(),
                    sensor: 0,
                    pose: p,
                },
                NamedPose {
                    name: "Tracker0".into(),
                    sensor: 1,
                    pose: q,
                },
            ],
        };
        let mut v = BodyPose::tracked(
            Vec3::default(),
            Quaternion::IDENTITY,
            Timestamp::from_millis(13),
        );
        v.mocap_time_s = 1.7e9;
        vec![f1, PoseFrame::single("cf2", v)]
    }

    #[test]
    fn round_trip() {
        let mut rec = Recorder::new(Vec::new()).unwrap();
        for f in sample() {
            rec.write_frame(&f).unwrap();
        }
        assert_eq!(rec.frames(), 2);
        let bytes = rec.finish().unwrap();
        assert_eq!(&bytes[..12], b"SLMOCAP\0\x01\0\0\0");
        assert_eq!(decode(&bytes).unwrap(), sample());
    }

    #[test]
    fn cut_file_names_the_last_record() {
        let mut bytes = header().to_vec();
        let frames = sample();
        encode_frame(&frames[0], &mut bytes);
        let second = bytes.len();
        encode_frame(&frames[1], &mut bytes);
        let e = decode(&bytes[..bytes.len() - 5]).unwrap_err();
        assert!(
            matches!(e, DecodeError::Truncated { offset, .. } if offset == second),
            "{e}"
        );
        // The whole records before the cut survive it (issue 10 item 19), wherever it falls
        // in the last record, its length prefix included.
        for end in second + 1..bytes.len() {
            let (whole, cut) = decode_whole_records(&bytes[..end]).unwrap();
            assert_eq!(whole, frames[..1], "cut at {end}");
            let cut = cut.unwrap();
            assert_eq!(cut.offset(), second, "cut at {end}");
            assert!(
                cut.to_string()
                    .starts_with(&format!("recording record: truncated at offset {second}")),
                "{cut}"
            );
        }
        assert_eq!(
            decode_whole_records(&bytes[..second]).unwrap(),
            (frames[..1].to_vec(), None)
        );
        assert!(
            decode(b"NOTMOCAP\x01\0\0\0")
                .unwrap_err()
                .to_string()
                .contains("magic")
        );
    }
}
